/* skyfw_vectors calls no board function; these satisfy the linker. */
#include "../src/hal.h"

uint32_t hal_millis(void) { return 0; }
void hal_sleep_until(uint32_t t_ms) { (void)t_ms; }
uint32_t hal_adc_read(uint8_t n_units, uint32_t t_ms, uint16_t counts[][4]) {
    (void)n_units;
    (void)t_ms;
    (void)counts;
    return 0xFFFFu;
}
void hal_uart_write(const char *data, size_t len) {
    (void)data;
    (void)len;
}
