/* The hardware the firmware needs, as four calls. Each board provides them:
 * rp2040/hal_rp2040.c (ADS1115 converters on I2C, USB CDC) and host/hal_host.c (a simulated ADC
 * on standard input and output, the UART on a file descriptor: the host tests and the HIL). */
#ifndef SKYFW_HAL_H
#define SKYFW_HAL_H

#include <stddef.h>
#include <stdint.h>

/* Milliseconds since boot from the board's crystal; wraps at 2^32 (the protocol's t_ms). */
uint32_t hal_millis(void);

/* Sleep until hal_millis() reaches `t_ms` (modulo 2^32; returns at once if it has passed). */
void hal_sleep_until(uint32_t t_ms);

/* One conversion of the four photodiode channels of units 0 .. n_units-1, in counts (0 .. full
 * scale), counts[u][channel] in the board's wiring order (skyfw_config.channel_of_analyser maps
 * analysers to channels). All units at once, so a board can convert them in parallel (the
 * RP2040 board starts every converter, then reads them: the units see the same sky moment).
 * `t_ms` is when the conversion starts. Returns 0, or a bit per failed unit (bit u = unit u). */
uint32_t hal_adc_read(uint8_t n_units, uint32_t t_ms, uint16_t counts[][4]);

/* Write `len` bytes to the serial line. Never blocks for long: a full buffer loses bytes, as a
 * UART with nobody listening does. */
void hal_uart_write(const char *data, size_t len);

#endif
