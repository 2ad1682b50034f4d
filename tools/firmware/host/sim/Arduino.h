/* Host stand-in for the Arduino core, just enough to run hmcs_node.ino against simulated chips
 * (sim_main.cpp). Time is simulated: it advances with delay() and with every I2C transaction. */
#ifndef HMCS_SIM_ARDUINO_H
#define HMCS_SIM_ARDUINO_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

typedef uint8_t byte;

extern uint64_t sim_now_us;

inline uint32_t micros() { return (uint32_t)sim_now_us; }
inline uint32_t millis() { return (uint32_t)(sim_now_us / 1000u); }
inline void delay(uint32_t ms) { sim_now_us += 1000ull * ms; }
inline void delayMicroseconds(uint32_t us) { sim_now_us += us; }

#define INPUT 0
#define RISING 3
inline void pinMode(int, int) {}
inline int digitalPinToInterrupt(int pin) { return pin; }
inline void attachInterrupt(int, void (*)(void), int) {}
inline void noInterrupts() {}
inline void interrupts() {}

class SimSerial {
public:
    void begin(long) {}
    int availableForWrite();
    size_t write(const uint8_t *data, size_t n);
    void println(const char *msg) { fprintf(stderr, "# %s\n", msg); }
};

extern SimSerial Serial;
extern SimSerial Serial1;

#endif
