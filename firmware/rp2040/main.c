/* The RP2040 image: the configuration of the compass as built (docs/hardware.md), then the
 * sampling loop for ever. Edit the configuration here to match your build. */
#include "../src/skyfw.h"

void hal_rp2040_init(void);

int main(void) {
    static skyfw_config cfg;
    static skyfw_state st;
    hal_rp2040_init();
    skyfw_default_config(&cfg);
    cfg.n_units = 5;      /* a zenith unit and four on the ring: systemd/skynav.toml's units */
    cfg.rate_hz = 10;     /* per unit; each sample takes oversample x ~6 ms of conversions */
    cfg.oversample = 4;
    cfg.mode = SKYFW_MODE_RAW; /* the daemon calibrates and solves; SKYFW_MODE_AOP on the unit */
    if (skyfw_init(&st, &cfg, hal_millis()) != 0)
        for (;;) {
        }
    for (;;) skyfw_run_once(&st);
}
