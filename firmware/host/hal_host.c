/* The board for host builds: the clock is CLOCK_MONOTONIC, the UART a file descriptor (a
 * pseudo-terminal in the HIL), and the ADC is simulated by whoever runs the program. For every
 * conversion the firmware writes a request on `adc_req` and reads the reply on `adc_rep`:
 *
 *   request  "A <t_ms> <n_units>\n"
 *   reply    n_units x 4 counts separated by spaces: unit 0's channels 0..3 (wiring order), then
 *            unit 1's, ...; "E" in place of a count is a bus fault of that unit
 *
 * The test harness answers from the HIL's sky model (tests/test_firmware.py, hil/firmware_sensor.py).
 * End of file on the reply stream stops the program (hal_host_stopped); the sample it interrupts
 * counts as a bus fault of every unit in the final report. */
#define _POSIX_C_SOURCE 200809L
#include "hal_host.h"

#define SKYFW_HOST_MAX_UNITS 16

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

static int uart_fd = 1;
static FILE *adc_req;
static FILE *adc_rep;
static int stopped;
static struct timespec t_boot;

void hal_host_init(int uart, FILE *req, FILE *rep) {
    uart_fd = uart;
    adc_req = req;
    adc_rep = rep;
    clock_gettime(CLOCK_MONOTONIC, &t_boot);
}

int hal_host_stopped(void) { return stopped; }

uint32_t hal_millis(void) {
    struct timespec now;
    int64_t ms;
    clock_gettime(CLOCK_MONOTONIC, &now);
    ms = (int64_t)(now.tv_sec - t_boot.tv_sec) * 1000 + (now.tv_nsec - t_boot.tv_nsec) / 1000000;
    return (uint32_t)ms; /* wraps at 2^32, as the protocol's t_ms */
}

void hal_sleep_until(uint32_t t_ms) {
    int32_t wait = (int32_t)(t_ms - hal_millis());
    if (wait > 0) {
        struct timespec d = {wait / 1000, (long)(wait % 1000) * 1000000L};
        while (nanosleep(&d, &d) != 0 && errno == EINTR) {
        }
    }
}

uint32_t hal_adc_read(uint8_t n_units, uint32_t t_ms, uint16_t counts[][4]) {
    char line[64 + SKYFW_HOST_MAX_UNITS * 4 * 8];
    char *p, *end;
    uint32_t failed = 0;
    int u, k;
    if (stopped) return 0xFFFFu;
    fprintf(adc_req, "A %lu %u\n", (unsigned long)t_ms, (unsigned)n_units);
    fflush(adc_req);
    if (!fgets(line, sizeof line, adc_rep)) {
        stopped = 1;
        return 0xFFFFu;
    }
    p = line;
    for (u = 0; u < n_units; u++) {
        for (k = 0; k < 4; k++) {
            long v;
            while (*p == ' ') p++;
            if (*p == 'E') { /* this unit's converter did not answer */
                failed |= 1u << u;
                counts[u][k] = 0;
                p++;
                continue;
            }
            v = strtol(p, &end, 10);
            if (end == p || v < 0 || v > 65535) {
                failed |= 1u << u;
                v = 0;
            }
            counts[u][k] = (uint16_t)v;
            p = end == p ? p + 1 : end;
        }
    }
    return failed;
}

void hal_uart_write(const char *data, size_t len) {
    /* A serial line never blocks its sender: with the descriptor non-blocking, bytes that do
     * not fit are lost (counted by the daemon's parser as a broken sentence, if any). */
    while (len > 0) {
        ssize_t n = write(uart_fd, data, len);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) return;
        data += n;
        len -= (size_t)n;
    }
}
