/* Host stand-in for the Arduino core, just enough to run hmcs_node.ino against simulated chips
 * (sim_main.cpp). Time is simulated: it advances with delay() and with every I2C transaction. */
#ifndef HMCS_SIM_ARDUINO_H
#define HMCS_SIM_ARDUINO_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

typedef uint8_t byte;

/* Flash strings: plain strings on the host. */
class __FlashStringHelper;
#define F(s) (reinterpret_cast<const __FlashStringHelper *>(s))

extern uint64_t sim_now_us;

inline uint32_t micros() { return (uint32_t)sim_now_us; }
inline uint32_t millis() { return (uint32_t)(sim_now_us / 1000u); }
inline void delay(uint32_t ms) { sim_now_us += 1000ull * ms; }
inline void delayMicroseconds(uint32_t us) { sim_now_us += us; }

#define INPUT 0
#define OUTPUT 1
#define LOW 0
#define HIGH 1
#define RISING 3
inline void pinMode(int, int) {}
inline void digitalWrite(int, int) {}
inline int digitalPinToInterrupt(int pin) { return pin; }
inline void attachInterrupt(int, void (*)(void), int) {}
inline void noInterrupts() {}
inline void interrupts() {}

class SimSerial {
public:
    void begin(long) {}
    int availableForWrite();
    size_t write(const uint8_t *data, size_t n);
    /* the console: "# " lines on stderr */
    void print(const __FlashStringHelper *msg) { print(reinterpret_cast<const char *>(msg)); }
    void print(const char *msg) { if (!line_) fputs("# ", stderr); fputs(msg, stderr); line_ = true; }
    void println(const __FlashStringHelper *msg) { println(reinterpret_cast<const char *>(msg)); }
    void println(const char *msg) { print(msg); fputc('\n', stderr); line_ = false; }

private:
    bool line_ = false;
};

extern SimSerial Serial;
extern SimSerial Serial1;

#endif
