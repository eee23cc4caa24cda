/* skyfw_vectors: the firmware's encoders and Stokes solver, one test vector per input line, so
 * the host tests can compare them with skynav's reference implementation:
 *
 *   "R <t_ms> <unit> <c0> <c1> <c2> <c3>"   -> the $PSKYR sentence, or "ERR"
 *   "A <t_ms> <unit> <aop_mdeg> <dop_e4> <status>" -> the $PSKYA sentence, or "ERR"
 *   "P <i0> <i45> <i90> <i135>"            -> "<aop_mdeg> <dop_e4> <status>"
 */
#include <stdio.h>
#include <string.h>

#include "../src/skyfw.h"

int main(void) {
    char line[256], out[SKYFW_MAX_SENTENCE + 8];
    while (fgets(line, sizeof line, stdin)) {
        unsigned long t;
        unsigned unit, c[4], status;
        long aop, dop;
        float in[4];
        int n = -1;
        if (line[0] == 'R' &&
            sscanf(line + 1, "%lu %u %u %u %u %u", &t, &unit, &c[0], &c[1], &c[2], &c[3]) == 6) {
            uint16_t counts[4] = {(uint16_t)c[0], (uint16_t)c[1], (uint16_t)c[2], (uint16_t)c[3]};
            n = skyfw_encode_pskyr(out, (uint32_t)t, (uint8_t)unit, counts);
        } else if (line[0] == 'A' &&
                   sscanf(line + 1, "%lu %u %ld %ld %u", &t, &unit, &aop, &dop, &status) == 5) {
            n = skyfw_encode_pskya(out, (uint32_t)t, (uint8_t)unit, (int32_t)aop, (int32_t)dop,
                                   (uint8_t)status);
        } else if (line[0] == 'P' &&
                   sscanf(line + 1, "%f %f %f %f", &in[0], &in[1], &in[2], &in[3]) == 4) {
            int32_t a, d;
            uint8_t s = skyfw_aop_dop(in, &a, &d);
            printf("%ld %ld %u\n", (long)a, (long)d, (unsigned)s);
            continue;
        }
        if (n < 0) {
            puts("ERR");
        } else {
            fwrite(out, 1, (size_t)n, stdout);
        }
    }
    return 0;
}
