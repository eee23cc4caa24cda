/* A stub board for the optional cross-build (make cross): links the portable logic for the
 * RP2040's Cortex-M0+ against newlib-nano without the Pico SDK, to show that it compiles with
 * -Werror for the target, fits, and needs only what newlib and libm provide. It is not an image
 * to flash: the real board is hal_rp2040.c. */
#include "../src/hal.h"
#include "../src/skyfw.h"

static volatile uint32_t ticks;
static volatile uint8_t sink;

uint32_t hal_millis(void) { return ticks; }
void hal_sleep_until(uint32_t t_ms) { ticks = t_ms; }
uint32_t hal_adc_read(uint8_t n_units, uint32_t t_ms, uint16_t counts[][4]) {
    uint8_t u, c;
    for (u = 0; u < n_units; u++)
        for (c = 0; c < 4; c++) counts[u][c] = (uint16_t)(t_ms + 100u * c + u);
    return 0;
}
void hal_uart_write(const char *data, size_t len) {
    while (len--) sink = (uint8_t)*data++;
}

int main(void) {
    static skyfw_config cfg;
    static skyfw_state st;
    skyfw_default_config(&cfg);
    cfg.mode = SKYFW_MODE_AOP;
    if (skyfw_init(&st, &cfg, 0) != 0) return 1;
    for (;;) skyfw_run_once(&st);
}
