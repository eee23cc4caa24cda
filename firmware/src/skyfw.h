/* skyfw: the skylight compass firmware's logic, in portable C99 (no heap, no printf, no floats
 * unless the unit computes its own angle). It samples every analyser unit at a fixed rate,
 * averages `oversample` conversions per channel, and writes one sentence per unit:
 *
 *   $PSKYR,<t_ms>,<unit>,<i0>,<i45>,<i90>,<i135>*hh   (raw mode: the daemon solves the angle)
 *   $PSKYA,<t_ms>,<unit>,<aop_deg>,<dop>,<status>*hh  (angle mode: calibrated on the unit)
 *
 * The format is skynav's docs/serial-protocol.md; drivers/skylight_protocol.py is the reference
 * parser the host tests check every byte against. */
#ifndef SKYFW_H
#define SKYFW_H

#include <stddef.h>
#include <stdint.h>

#define SKYFW_MAX_UNITS 16     /* the protocol's unit field: 0..15 */
#define SKYFW_MAX_SENTENCE 96  /* the protocol's limit from '$' to the checksum, CR LF excluded */

typedef enum { SKYFW_MODE_RAW = 0, SKYFW_MODE_AOP = 1 } skyfw_mode;

/* Status bits of $PSKYA (docs/serial-protocol.md, Status). */
#define SKYFW_STATUS_SATURATED 1u
#define SKYFW_STATUS_DARK 2u
#define SKYFW_STATUS_BUS_FAULT 4u /* a sensor-defined fault: the ADC did not answer */

typedef struct {
    uint8_t n_units;        /* 1 .. SKYFW_MAX_UNITS; units are numbered 0 .. n_units-1 */
    uint16_t rate_hz;       /* samples per second per unit, 1 .. 100 (the protocol: 10 .. 100) */
    uint8_t oversample;     /* conversions averaged per channel and sample, 1 .. 64 */
    skyfw_mode mode;
    /* channel_of_analyser[a]: the ADC channel wired behind analyser a (0 = 0°, 1 = 45°,
     * 2 = 90°, 3 = 135°). */
    uint8_t channel_of_analyser[4];
    uint16_t saturation_counts; /* angle mode: a channel at or above this is saturated */
    /* Angle mode only: per unit and analyser, dark offset (counts) and gain; the corrected
     * intensity is (counts - offset) * gain, as skynav's [skylight] units offsets/gains. */
    float offsets[SKYFW_MAX_UNITS][4];
    float gains[SKYFW_MAX_UNITS][4];
} skyfw_config;

typedef struct {
    skyfw_config cfg;
    uint32_t next_ms;     /* when the next sample is due (sensor clock) */
    uint32_t samples;     /* samples taken (all units) */
    uint32_t bus_faults;  /* unit samples lost to a converter fault */
    uint32_t overruns;    /* samples started late by more than one period (skipped ahead) */
} skyfw_state;

/* Defaults: 5 units, 10 Hz, 4x oversampling, raw mode, identity wiring, no calibration. */
void skyfw_default_config(skyfw_config *cfg);

/* 0 if `cfg` is usable, else a negative code naming the first bad field (see skyfw.c). */
int skyfw_check_config(const skyfw_config *cfg);

/* Start at sensor time `now_ms`: the first sample is due at once. Returns skyfw_check_config. */
int skyfw_init(skyfw_state *st, const skyfw_config *cfg, uint32_t now_ms);

/* Take one sample of every unit at `t_ms`, write its sentences through hal_uart_write, and
 * schedule the next one. Returns the number of sentences written. */
int skyfw_sample(skyfw_state *st, uint32_t t_ms);

/* The main loop's body: sleep until the next sample is due, then take it. */
int skyfw_run_once(skyfw_state *st);

/* Sentence encoders (exposed for the tests). Each writes a whole sentence with CR LF into
 * `out` (at least SKYFW_MAX_SENTENCE + 3 bytes) and returns its length, or -1 for a value
 * outside the protocol's range. */
int skyfw_encode_pskyr(char *out, uint32_t t_ms, uint8_t unit, const uint16_t counts[4]);
/* aop_mdeg: angle in millidegrees (-90000 .. 90000); dop_e4: DoP x 10^4 (0 .. 15000). */
int skyfw_encode_pskya(char *out, uint32_t t_ms, uint8_t unit, int32_t aop_mdeg,
                       int32_t dop_e4, uint8_t status);

/* Angle (millidegrees, [-90000, 90000)) and DoP (x 10^4, capped at 15000) of four corrected
 * intensities (I0, I45, I90, I135): the linear Stokes parameters of an ideal four-analyser
 * unit, as drivers/skylight_protocol.raw_to_aop_dop. Returns SKYFW_STATUS_DARK when S0 <= 0. */
uint8_t skyfw_aop_dop(const float i[4], int32_t *aop_mdeg, int32_t *dop_e4);

#endif
