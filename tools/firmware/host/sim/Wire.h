/* Host stand-in for the Arduino Wire library; the devices behind it live in sim_main.cpp. */
#ifndef HMCS_SIM_WIRE_H
#define HMCS_SIM_WIRE_H

#include <stdint.h>

class TwoWire {
public:
    void begin() {}
    void setClock(uint32_t) {}
    void beginTransmission(uint8_t addr);
    size_t write(uint8_t value);
    uint8_t endTransmission(bool stop = true);
    uint8_t requestFrom(uint8_t addr, uint8_t n);
    int available();
    int read();

private:
    uint8_t addr_ = 0;
    uint8_t tx_[32];
    uint8_t tx_len_ = 0;
    uint8_t rx_[32];
    uint8_t rx_len_ = 0;
    uint8_t rx_pos_ = 0;
};

extern TwoWire Wire;

#endif
