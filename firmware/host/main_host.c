/* skyfw_host: the firmware's main loop on a PC, with the simulated ADC of hal_host.c.
 *
 *   skyfw_host [--units N] [--rate-hz R] [--oversample K] [--mode raw|aop]
 *              [--map A0,A45,A90,A135] [--saturation C] [--cal U:o0,o1,o2,o3:g0,g1,g2,g3]...
 *              [--uart-fd FD] [--samples N]
 *
 * Sentences go to --uart-fd (default 1, standard output). The simulated ADC's requests go to
 * standard output when the UART is another descriptor, else to descriptor 3; its replies are
 * read from standard input. It stops at end of input or after --samples samples. */
#define _POSIX_C_SOURCE 200809L
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../src/skyfw.h"
#include "hal_host.h"

static int usage(const char *why) {
    fprintf(stderr, "skyfw_host: %s\n", why);
    return 2;
}

static int parse_floats(const char *s, float out[4]) {
    return sscanf(s, "%f,%f,%f,%f", &out[0], &out[1], &out[2], &out[3]) == 4 ? 0 : -1;
}

int main(int argc, char **argv) {
    skyfw_config cfg;
    skyfw_state st;
    int uart_fd = 1, i, rc;
    long max_samples = -1;
    FILE *req;
    skyfw_default_config(&cfg);
    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!v) return usage("every option takes a value");
        i++;
        if (!strcmp(a, "--units")) cfg.n_units = (uint8_t)atoi(v);
        else if (!strcmp(a, "--rate-hz")) cfg.rate_hz = (uint16_t)atoi(v);
        else if (!strcmp(a, "--oversample")) cfg.oversample = (uint8_t)atoi(v);
        else if (!strcmp(a, "--saturation")) cfg.saturation_counts = (uint16_t)atoi(v);
        else if (!strcmp(a, "--uart-fd")) uart_fd = atoi(v);
        else if (!strcmp(a, "--samples")) max_samples = atol(v);
        else if (!strcmp(a, "--mode")) {
            if (!strcmp(v, "raw")) cfg.mode = SKYFW_MODE_RAW;
            else if (!strcmp(v, "aop")) cfg.mode = SKYFW_MODE_AOP;
            else return usage("--mode is raw or aop");
        } else if (!strcmp(a, "--map")) {
            unsigned m[4];
            int k;
            if (sscanf(v, "%u,%u,%u,%u", &m[0], &m[1], &m[2], &m[3]) != 4)
                return usage("--map takes four channel numbers");
            for (k = 0; k < 4; k++) cfg.channel_of_analyser[k] = (uint8_t)m[k];
        } else if (!strcmp(a, "--cal")) {
            char off[64], gain[64];
            unsigned u;
            if (sscanf(v, "%u:%63[^:]:%63s", &u, off, gain) != 3 || u >= SKYFW_MAX_UNITS ||
                parse_floats(off, cfg.offsets[u]) || parse_floats(gain, cfg.gains[u]))
                return usage("--cal takes UNIT:o0,o1,o2,o3:g0,g1,g2,g3");
        } else {
            return usage("unknown option");
        }
    }
    /* The ADC requests share no stream with the sentences. */
    req = uart_fd == 1 ? fdopen(3, "w") : stdout;
    if (!req) return usage("with the UART on standard output, descriptor 3 must be open");
    hal_host_init(uart_fd, req, stdin);
    rc = skyfw_init(&st, &cfg, hal_millis());
    if (rc) {
        fprintf(stderr, "skyfw_host: invalid configuration (code %d)\n", rc);
        return 2;
    }
    while (!hal_host_stopped() && (max_samples < 0 || (long)st.samples < max_samples))
        skyfw_run_once(&st);
    fprintf(stderr, "skyfw_host: samples=%lu bus_faults=%lu overruns=%lu\n",
            (unsigned long)st.samples, (unsigned long)st.bus_faults,
            (unsigned long)st.overruns);
    return 0;
}
