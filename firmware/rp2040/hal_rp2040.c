/* The RP2040 board (Raspberry Pi Pico): up to 8 ADS1115 16-bit converters, four on each of the
 * two I2C buses (addresses 0x48..0x4B set by each chip's ADDR pin), one converter per unit with
 * the unit's four photodiode amplifiers on AIN0..AIN3; the sentences go out over USB CDC (the
 * host sees /dev/ttyACM0) and, mirrored, on UART0 (GP0 TX) for a wired link.
 *
 *   unit 0..3 -> i2c0 (SDA GP4, SCL GP5), address 0x48 + unit
 *   unit 4..7 -> i2c1 (SDA GP6, SCL GP7), address 0x48 + unit - 4
 *
 * Register use follows the ADS1115 datasheet (TI SBAS444): config register 0x01, single-shot
 * (MODE = 1), single-ended AINx against GND (MUX = 0b100 + x), PGA +-4.096 V, 860 SPS,
 * comparator off; conversion register 0x00, signed 16 bit (single-ended: 0 .. 32767).
 * Built with the Raspberry Pi Pico SDK (CMakeLists.txt beside this file). */
#include <stdio.h>

#include "hardware/gpio.h"
#include "hardware/i2c.h"
#include "hardware/uart.h"
#include "pico/stdlib.h"

#include "../src/hal.h"

#define ADS_REG_CONVERSION 0x00
#define ADS_REG_CONFIG 0x01
/* OS (start) | PGA 4.096 V | single-shot | 860 SPS | comparator disabled; MUX added per channel */
#define ADS_CONFIG_BASE ((1u << 15) | (1u << 9) | (1u << 8) | (7u << 5) | 3u)
#define ADS_CONVERSION_US 1200 /* 1/860 s plus the oscillator's 10 % tolerance */

static i2c_inst_t *bus_of(uint8_t unit) { return unit < 4 ? i2c0 : i2c1; }
static uint8_t addr_of(uint8_t unit) { return (uint8_t)(0x48 + (unit & 3u)); }

void hal_rp2040_init(void) {
    stdio_init_all();
    i2c_init(i2c0, 400 * 1000);
    i2c_init(i2c1, 400 * 1000);
    gpio_set_function(4, GPIO_FUNC_I2C);
    gpio_set_function(5, GPIO_FUNC_I2C);
    gpio_set_function(6, GPIO_FUNC_I2C);
    gpio_set_function(7, GPIO_FUNC_I2C);
    uart_init(uart0, 115200);
    gpio_set_function(0, GPIO_FUNC_UART);
}

uint32_t hal_millis(void) { return to_ms_since_boot(get_absolute_time()); }

void hal_sleep_until(uint32_t t_ms) {
    int32_t wait = (int32_t)(t_ms - hal_millis());
    if (wait > 0) sleep_ms((uint32_t)wait);
}

static int start_conversion(uint8_t unit, uint8_t channel) {
    uint16_t cfg = (uint16_t)(ADS_CONFIG_BASE | ((4u + channel) << 12));
    uint8_t msg[3] = {ADS_REG_CONFIG, (uint8_t)(cfg >> 8), (uint8_t)cfg};
    return i2c_write_timeout_us(bus_of(unit), addr_of(unit), msg, 3, false, 2000) == 3 ? 0 : 1;
}

static int read_conversion(uint8_t unit, uint16_t *out) {
    uint8_t reg = ADS_REG_CONVERSION, buf[2];
    int16_t v;
    if (i2c_write_timeout_us(bus_of(unit), addr_of(unit), &reg, 1, true, 2000) != 1) return 1;
    if (i2c_read_timeout_us(bus_of(unit), addr_of(unit), buf, 2, false, 2000) != 2) return 1;
    v = (int16_t)((buf[0] << 8) | buf[1]);
    *out = v < 0 ? 0 : (uint16_t)v; /* single-ended: a negative reading is offset noise at 0 V */
    return 0;
}

uint32_t hal_adc_read(uint8_t n_units, uint32_t t_ms, uint16_t counts[][4]) {
    uint32_t failed = 0;
    uint8_t ch, u;
    (void)t_ms;
    /* Channel by channel, every converter at once: the units sample the same moment. */
    for (ch = 0; ch < 4; ch++) {
        for (u = 0; u < n_units; u++)
            if (!(failed & (1u << u)) && start_conversion(u, ch)) failed |= 1u << u;
        sleep_us(ADS_CONVERSION_US);
        for (u = 0; u < n_units; u++)
            if (!(failed & (1u << u)) && read_conversion(u, &counts[u][ch])) failed |= 1u << u;
    }
    return failed;
}

void hal_uart_write(const char *data, size_t len) {
    fwrite(data, 1, len, stdout); /* USB CDC; drops when no host has the port open */
    fflush(stdout);
    uart_write_blocking(uart0, (const uint8_t *)data, len);
}
