/* skyfw: sampling, averaging and the $PSKYR / $PSKYA encoders (see skyfw.h). */
#include "skyfw.h"

#include <math.h>

#include "hal.h"

/* ------------------------------------------------------------------ text without printf */
/* Hand-written: newlib-nano's printf has no floats by default and costs ~20 kB of flash;
 * the sentences need only unsigned integers and fixed-point decimals. */

static char *put_str(char *p, const char *s) {
    while (*s) *p++ = *s++;
    return p;
}

static char *put_uint(char *p, uint32_t v) {
    char tmp[10];
    int n = 0;
    do {
        tmp[n++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    while (n) *p++ = tmp[--n];
    return p;
}

/* A fixed-point decimal: `v` / 10^decimals, written with exactly `decimals` places. */
static char *put_fixed(char *p, int32_t v, int decimals) {
    uint32_t scale = 1, mag;
    int k;
    for (k = 0; k < decimals; k++) scale *= 10u;
    if (v < 0) {
        *p++ = '-';
        mag = (uint32_t)(-(int64_t)v);
    } else {
        mag = (uint32_t)v;
    }
    p = put_uint(p, mag / scale);
    if (decimals > 0) {
        uint32_t frac = mag % scale;
        *p++ = '.';
        for (k = decimals - 1; k >= 0; k--) {
            uint32_t d = 1;
            int j;
            for (j = 0; j < k; j++) d *= 10u;
            *p++ = (char)('0' + (frac / d) % 10u);
        }
    }
    return p;
}

static const char HEX[] = "0123456789ABCDEF";

/* `out` holds "$" + body; append "*hh\r\n" (XOR of the body) and return the length. */
static int finish(char *out, char *end) {
    uint8_t x = 0;
    const char *q;
    for (q = out + 1; q < end; q++) x ^= (uint8_t)*q;
    *end++ = '*';
    *end++ = HEX[x >> 4];
    *end++ = HEX[x & 15u];
    *end++ = '\r';
    *end++ = '\n';
    return (int)(end - out);
}

int skyfw_encode_pskyr(char *out, uint32_t t_ms, uint8_t unit, const uint16_t counts[4]) {
    char *p = out;
    int a;
    if (unit >= SKYFW_MAX_UNITS) return -1;
    p = put_str(p, "$PSKYR,");
    p = put_uint(p, t_ms);
    *p++ = ',';
    p = put_uint(p, unit);
    for (a = 0; a < 4; a++) {
        *p++ = ',';
        p = put_uint(p, counts[a]); /* uint16: always inside the protocol's 0..65535 */
    }
    return finish(out, p);
}

int skyfw_encode_pskya(char *out, uint32_t t_ms, uint8_t unit, int32_t aop_mdeg,
                       int32_t dop_e4, uint8_t status) {
    char *p = out;
    if (unit >= SKYFW_MAX_UNITS || aop_mdeg < -90000 || aop_mdeg > 90000 || dop_e4 < 0 ||
        dop_e4 > 15000)
        return -1;
    p = put_str(p, "$PSKYA,");
    p = put_uint(p, t_ms);
    *p++ = ',';
    p = put_uint(p, unit);
    *p++ = ',';
    p = put_fixed(p, aop_mdeg, 3);
    *p++ = ',';
    p = put_fixed(p, dop_e4, 4);
    *p++ = ',';
    p = put_uint(p, status);
    return finish(out, p);
}

/* ------------------------------------------------------------------ polarization */
uint8_t skyfw_aop_dop(const float i[4], int32_t *aop_mdeg, int32_t *dop_e4) {
    const float s0 = 0.5f * (i[0] + i[1] + i[2] + i[3]);
    const float s1 = i[0] - i[2];
    const float s2 = i[1] - i[3];
    float aop_deg, dop;
    long mdeg;
    if (!(s0 > 0.0f)) {
        *aop_mdeg = 0;
        *dop_e4 = 0;
        return SKYFW_STATUS_DARK;
    }
    aop_deg = 0.5f * atan2f(s2, s1) * (180.0f / 3.14159265358979f);
    mdeg = lroundf(aop_deg * 1000.0f);
    if (mdeg <= -90000L) mdeg = 90000L; /* -90° is the same axis as +90° */
    if (mdeg > 90000L) mdeg = 90000L;
    *aop_mdeg = (int32_t)mdeg;
    dop = sqrtf(s1 * s1 + s2 * s2) / s0;
    *dop_e4 = dop >= 1.5f ? 15000 : (int32_t)lroundf(dop * 10000.0f);
    return 0;
}

/* ------------------------------------------------------------------ configuration */
void skyfw_default_config(skyfw_config *cfg) {
    int u, a;
    cfg->n_units = 5;
    cfg->rate_hz = 10;
    cfg->oversample = 4;
    cfg->mode = SKYFW_MODE_RAW;
    for (a = 0; a < 4; a++) cfg->channel_of_analyser[a] = (uint8_t)a;
    cfg->saturation_counts = 32767; /* ADS1115 single-ended full scale */
    for (u = 0; u < SKYFW_MAX_UNITS; u++)
        for (a = 0; a < 4; a++) {
            cfg->offsets[u][a] = 0.0f;
            cfg->gains[u][a] = 1.0f;
        }
}

int skyfw_check_config(const skyfw_config *cfg) {
    int a, b;
    if (cfg->n_units < 1 || cfg->n_units > SKYFW_MAX_UNITS) return -1;
    if (cfg->rate_hz < 1 || cfg->rate_hz > 100) return -2;
    if (cfg->oversample < 1 || cfg->oversample > 64) return -3;
    if (cfg->mode != SKYFW_MODE_RAW && cfg->mode != SKYFW_MODE_AOP) return -4;
    for (a = 0; a < 4; a++) {
        if (cfg->channel_of_analyser[a] > 3) return -5;
        for (b = 0; b < a; b++)
            if (cfg->channel_of_analyser[a] == cfg->channel_of_analyser[b]) return -5;
    }
    if (cfg->saturation_counts < 1) return -6;
    return 0;
}

int skyfw_init(skyfw_state *st, const skyfw_config *cfg, uint32_t now_ms) {
    int rc = skyfw_check_config(cfg);
    if (rc) return rc;
    st->cfg = *cfg;
    st->next_ms = now_ms;
    st->samples = 0;
    st->bus_faults = 0;
    st->overruns = 0;
    return 0;
}

/* ------------------------------------------------------------------ sampling */
/* Average `oversample` conversions of every unit into analyser order (I0, I45, I90, I135).
 * Returns a bit per unit whose converter failed in any of them. */
static uint32_t read_all(skyfw_state *st, uint32_t t_ms, float mean[][4]) {
    static uint32_t sum[SKYFW_MAX_UNITS][4];
    static uint16_t raw[SKYFW_MAX_UNITS][4];
    const skyfw_config *c = &st->cfg;
    uint32_t failed = 0;
    int k, u, a;
    for (u = 0; u < c->n_units; u++)
        for (a = 0; a < 4; a++) sum[u][a] = 0;
    for (k = 0; k < c->oversample; k++) {
        uint32_t bad = hal_adc_read(c->n_units, t_ms, raw);
        failed |= bad;
        for (u = 0; u < c->n_units; u++)
            for (a = 0; a < 4; a++) sum[u][a] += raw[u][c->channel_of_analyser[a]];
    }
    for (u = 0; u < c->n_units; u++) {
        if (failed & (1u << u)) st->bus_faults++;
        for (a = 0; a < 4; a++) mean[u][a] = (float)sum[u][a] / (float)c->oversample;
    }
    return failed;
}

int skyfw_sample(skyfw_state *st, uint32_t t_ms) {
    const skyfw_config *c = &st->cfg;
    char line[SKYFW_MAX_SENTENCE + 8];
    uint32_t period = 1000u / c->rate_hz;
    int written = 0;
    uint8_t u;
    static float means[SKYFW_MAX_UNITS][4];
    uint32_t failed = read_all(st, t_ms, means);
    for (u = 0; u < c->n_units; u++) {
        const float *mean = means[u];
        uint8_t status = (failed >> u) & 1u ? SKYFW_STATUS_BUS_FAULT : 0;
        int n, a;
        if (c->mode == SKYFW_MODE_RAW) {
            uint16_t counts[4];
            if (status) continue; /* a raw sentence cannot carry a fault: send none */
            for (a = 0; a < 4; a++) counts[a] = (uint16_t)lroundf(mean[a]);
            n = skyfw_encode_pskyr(line, t_ms, u, counts);
        } else {
            float cal[4];
            int32_t aop = 0, dop = 0;
            if (!status) {
                for (a = 0; a < 4; a++) {
                    if (mean[a] >= (float)c->saturation_counts) status |= SKYFW_STATUS_SATURATED;
                    cal[a] = (mean[a] - c->offsets[u][a]) * c->gains[u][a];
                    if (!(cal[a] > 0.0f)) status |= SKYFW_STATUS_DARK;
                }
                status |= skyfw_aop_dop(cal, &aop, &dop);
            }
            n = skyfw_encode_pskya(line, t_ms, u, aop, dop, status);
        }
        if (n > 0) {
            hal_uart_write(line, (size_t)n);
            written++;
        }
    }
    st->samples++;
    /* Keep a fixed grid; after a stall (e.g. a slow bus), skip ahead instead of bursting. */
    st->next_ms += period;
    if ((int32_t)(t_ms - st->next_ms) >= (int32_t)period) {
        st->overruns++;
        st->next_ms = t_ms + period;
    }
    return written;
}

int skyfw_run_once(skyfw_state *st) {
    hal_sleep_until(st->next_ms);
    return skyfw_sample(st, hal_millis());
}
