/*
 * fake_plant.c - the fake NI-DAQmx driver's own stage: a plant piezo_rt does not contain.
 *
 * piezo_rt's simulator (piezo_rt/plant/stage.py) is the model class the project identifies and tunes
 * for. This plant is deliberately of another class, so that identify -> tune -> verify -> track can be
 * tested on a stage the project has never seen. Its parameters come from the environment only
 * (FAKE_DAQMX_PLANT), never from a piezo_rt config, so nothing in a config can leak its truth.
 *
 * Signal path per sample (AO volts u -> AI volts), integrated with `substeps` exact steps per period:
 *   delay      u is applied `delay_samples` samples late (beyond HWTSP's own one sample)
 *   amplifier  first-order lag at amp_hz, gain amp_gain V/V: piezo volts v
 *   hysteresis n play operators whose thresholds change along the stroke, so that the loop is not
 *              point-symmetric as a Prandtl-Ishlinskii loop is: r_i (1 + asym (1 - 2 l)), l = v / droop_ref_v
 *              in [0, 1]: wider by (1 + asym) at the bottom, narrower by (1 - asym) at the top (thresholds
 *              that differ only between rising and falling inputs would just shift the loop);
 *              w = (1 - hyst) v + hyst/n sum z_i, r_i = i/n * hyst_span_v
 *   droop      w_d = w (1 - droop (w / droop_ref_v)^2): the secant gain drops by `droop` at droop_ref_v
 *              (100 V at the piezo: 10 V at the amplifier input)
 *   creep      one lag of time constant creep_tau_s and gain creep_gain: q = w_d + c, c -> creep_gain w_d
 *   gain       x_in = q * gain_nm_per_v / amp_gain (gain_nm_per_v: nm per AO volt, creep-free, small droop)
 *   mechanics  resonance_hz > 0: mode 1 (resonance_hz, zeta) weighted 1 - mode2_gain plus mode 2
 *              (mode2_ratio * resonance_hz, mode2_zeta) weighted mode2_gain; resonance_hz = 0: no mode.
 *              lag_hz > 0 adds a first-order lag (a first-order stage: resonance_hz=0, lag_hz=2000)
 *   sensor     first-order lag at sensor_hz, sensor_nm_per_v; a cubic nonlinearity of
 *              sensor_cubic * 10 V at full scale (v + c 10 (v/10)^3), white noise of noise_nm rms,
 *              clipped to +-10 V (the AI range)
 *
 * FAKE_DAQMX_PLANT="key=value,key=value,..." with the keys of struct plant below; unset: no own plant.
 */
#define _GNU_SOURCE
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* the interface used by fake_nidaqmx.c (declared there too) */
int fake_plant_init(const char *spec, double period_s);
int fake_plant_active(void);
double fake_plant_step(double ao_v);
const char *fake_plant_error(void);

#define N_PLAY 8
#define MAX_DELAY 8

struct plant {
    /* parameters (FAKE_DAQMX_PLANT keys) */
    double gain_nm_per_v, amp_gain, amp_hz, resonance_hz, zeta, mode2_ratio, mode2_gain, mode2_zeta, lag_hz;
    double sensor_hz, sensor_nm_per_v, sensor_cubic, noise_nm, hyst, hyst_span_v, asym, droop, droop_ref_v;
    double creep_tau_s, creep_gain, delay_samples, substeps, seed;
    /* discretisation */
    double h, a_amp, a_lag, a_sen, a_creep;
    double phi1[4], gam1[2], phi2[4], gam2[2];
    /* state */
    double v, z[N_PLAY], c, lag, x1[2], x2[2], ys;
    double queue[MAX_DELAY + 1];
    int nq;
    unsigned long long rng;
    int have_spare;
    double spare;
};

static struct plant g_p;
static int g_active = 0;

static const struct { const char *name; size_t off; double dflt; } KEYS[] = {
#define K(n, d) {#n, offsetof(struct plant, n), d}
    K(gain_nm_per_v, 10000.0), K(amp_gain, 10.0), K(amp_hz, 3000.0), K(resonance_hz, 700.0), K(zeta, 0.05),
    K(mode2_ratio, 2.5), K(mode2_gain, 0.0), K(mode2_zeta, 0.03), K(lag_hz, 0.0), K(sensor_hz, 5000.0),
    K(sensor_nm_per_v, 10000.0), K(sensor_cubic, 0.0), K(noise_nm, 2.0), K(hyst, 0.15), K(hyst_span_v, 40.0),
    K(asym, 0.0), K(droop, 0.0), K(droop_ref_v, 100.0), K(creep_tau_s, 0.3), K(creep_gain, 0.0),
    K(delay_samples, 0.0), K(substeps, 4.0), K(seed, 1.0),
#undef K
};
#define N_KEYS (sizeof KEYS / sizeof KEYS[0])

static char g_error[256] = "";

const char *fake_plant_error(void) { return g_error; }
int fake_plant_active(void) { return g_active; }

/* exp(A h) and the zero-order-hold input column of x'' + 2 zeta w x' + w^2 x = w^2 u, state [x, x'] */
static void mode_zoh(double f_hz, double zeta, double h, double *phi, double *gam) {
    double w = 2.0 * M_PI * f_hz, s = zeta * w, e = exp(-s * h);
    double c, sn_wd;          /* cos(wd h), sin(wd h)/wd, for under-, critically and over-damped alike */
    double wd2 = w * w * (1.0 - zeta * zeta);
    if (wd2 > 1e-12) {
        double wd = sqrt(wd2);
        c = cos(wd * h);
        sn_wd = sin(wd * h) / wd;
    } else if (wd2 < -1e-12) {
        double wd = sqrt(-wd2);
        c = cosh(wd * h);
        sn_wd = sinh(wd * h) / wd;
    } else {
        c = 1.0;
        sn_wd = h;
    }
    /* e^{Ah} = e^{-s h} [c I + sn_wd (A + s I)], A = [[0, 1], [-w^2, -2 s]] */
    phi[0] = e * (c + sn_wd * s);
    phi[1] = e * sn_wd;
    phi[2] = e * sn_wd * (-w * w);
    phi[3] = e * (c - sn_wd * s);
    /* gam = A^{-1} (phi - I) B with B = [0, w^2]: A^{-1} = [[-2s/w^2, -1/w^2], [1, 0]] */
    gam[0] = -2.0 * s * phi[1] - (phi[3] - 1.0);
    gam[1] = w * w * phi[1];
}

static double uniform(struct plant *p) {
    p->rng ^= p->rng << 13;
    p->rng ^= p->rng >> 7;
    p->rng ^= p->rng << 17;
    return ((double)(p->rng >> 11) + 0.5) / 9007199254740992.0;
}

static double gauss(struct plant *p) {
    if (p->have_spare) {
        p->have_spare = 0;
        return p->spare;
    }
    double u1 = uniform(p), u2 = uniform(p), r = sqrt(-2.0 * log(u1));
    p->spare = r * sin(2.0 * M_PI * u2);
    p->have_spare = 1;
    return r * cos(2.0 * M_PI * u2);
}

static int parse(const char *spec, struct plant *p) {
    for (size_t i = 0; i < N_KEYS; ++i) *(double *)((char *)p + KEYS[i].off) = KEYS[i].dflt;
    char buf[2048];
    if (strlen(spec) >= sizeof buf) {
        snprintf(g_error, sizeof g_error, "FAKE_DAQMX_PLANT longer than %zu characters", sizeof buf - 1);
        return -1;
    }
    strcpy(buf, spec);
    for (char *tok = strtok(buf, ", "); tok; tok = strtok(NULL, ", ")) {
        char *eq = strchr(tok, '=');
        if (!eq) {
            snprintf(g_error, sizeof g_error, "FAKE_DAQMX_PLANT: '%s' is not key=value", tok);
            return -1;
        }
        *eq = '\0';
        size_t i = 0;
        while (i < N_KEYS && strcmp(KEYS[i].name, tok)) ++i;
        char *end = NULL;
        double v = strtod(eq + 1, &end);
        if (i == N_KEYS || end == eq + 1 || *end || !isfinite(v)) {
            snprintf(g_error, sizeof g_error, "FAKE_DAQMX_PLANT: bad key or value '%s=%s'", tok, eq + 1);
            return -1;
        }
        *(double *)((char *)p + KEYS[i].off) = v;
    }
    if (p->delay_samples < 0 || p->delay_samples > MAX_DELAY || p->substeps < 1 || p->substeps > 64 ||
        p->amp_hz <= 0 || p->sensor_hz <= 0 || p->resonance_hz < 0 || p->lag_hz < 0 || p->zeta <= 0 ||
        p->sensor_nm_per_v <= 0 || p->amp_gain <= 0 || p->hyst < 0 || p->hyst >= 1 || fabs(p->asym) >= 1 ||
        p->creep_tau_s <= 0 || p->droop_ref_v <= 0) {
        snprintf(g_error, sizeof g_error, "FAKE_DAQMX_PLANT: a value is out of range");
        return -1;
    }
    return 0;
}

int fake_plant_init(const char *spec, double period_s) {
    struct plant *p = &g_p;
    g_active = 0;
    g_error[0] = '\0';
    if (!spec || !*spec) return 0;
    memset(p, 0, sizeof *p);
    if (parse(spec, p) < 0 || !(period_s > 0)) return -1;
    p->h = period_s / p->substeps;
    p->a_amp = exp(-2.0 * M_PI * p->amp_hz * p->h);
    p->a_sen = exp(-2.0 * M_PI * p->sensor_hz * p->h);
    p->a_lag = p->lag_hz > 0 ? exp(-2.0 * M_PI * p->lag_hz * p->h) : 0.0;
    p->a_creep = exp(-p->h / p->creep_tau_s);
    if (p->resonance_hz > 0) {
        mode_zoh(p->resonance_hz, p->zeta, p->h, p->phi1, p->gam1);
        mode_zoh(p->resonance_hz * p->mode2_ratio, p->mode2_zeta, p->h, p->phi2, p->gam2);
    }
    p->nq = (int)p->delay_samples;
    p->rng = 0x9E3779B97F4A7C15ULL ^ (unsigned long long)(p->seed * 2654435761.0 + 1.0);
    g_active = 1;
    return 0;
}

double fake_plant_step(double ao_v) {
    struct plant *p = &g_p;
    /* the delay line: queue[0] is the value applied now */
    for (int i = 0; i < p->nq; ++i) p->queue[i] = p->queue[i + 1];
    p->queue[p->nq] = ao_v;
    double u = p->queue[0];
    double k = p->gain_nm_per_v / p->amp_gain;
    for (int s = 0; s < (int)p->substeps; ++s) {
        p->v = p->a_amp * p->v + (1.0 - p->a_amp) * p->amp_gain * u;
        double sum = 0.0, lev = fmin(fmax(p->v / p->droop_ref_v, 0.0), 1.0);
        for (int i = 0; i < N_PLAY; ++i) {
            double r = (i + 1) * p->hyst_span_v / N_PLAY;
            double up = r * (1.0 + p->asym * (1.0 - 2.0 * lev)), dn = up;
            if (p->v - p->z[i] > up) p->z[i] = p->v - up;
            else if (p->z[i] - p->v > dn) p->z[i] = p->v + dn;
            sum += p->z[i];
        }
        double w = (1.0 - p->hyst) * p->v + p->hyst / N_PLAY * sum;
        double wr = w / p->droop_ref_v;
        double wd = w * (1.0 - p->droop * wr * wr);
        p->c = p->a_creep * p->c + (1.0 - p->a_creep) * p->creep_gain * wd;
        double xin = k * (wd + p->c);
        if (p->lag_hz > 0) {
            p->lag = p->a_lag * p->lag + (1.0 - p->a_lag) * xin;
            xin = p->lag;
        }
        double x;
        if (p->resonance_hz > 0) {
            double g2 = p->mode2_gain, u1 = (1.0 - g2) * xin, u2 = g2 * xin;
            double a0 = p->phi1[0] * p->x1[0] + p->phi1[1] * p->x1[1] + p->gam1[0] * u1;
            double a1 = p->phi1[2] * p->x1[0] + p->phi1[3] * p->x1[1] + p->gam1[1] * u1;
            double b0 = p->phi2[0] * p->x2[0] + p->phi2[1] * p->x2[1] + p->gam2[0] * u2;
            double b1 = p->phi2[2] * p->x2[0] + p->phi2[3] * p->x2[1] + p->gam2[1] * u2;
            p->x1[0] = a0; p->x1[1] = a1; p->x2[0] = b0; p->x2[1] = b1;
            x = a0 + b0;
        } else {
            x = xin;
        }
        p->ys = p->a_sen * p->ys + (1.0 - p->a_sen) * x;
    }
    double vs = p->ys / p->sensor_nm_per_v + p->noise_nm / p->sensor_nm_per_v * gauss(p);
    double q = vs / 10.0;
    vs += p->sensor_cubic * 10.0 * q * q * q;
    return vs > 10.0 ? 10.0 : (vs < -10.0 ? -10.0 : vs);
}

/* Run the plant alone (tests): init from spec at period_s, then n samples of ao_v into ai_v (no HWTSP
 * delay: the value of sample k drives sample k). Returns 0, or -1 with fake_plant_error() set. */
__attribute__((visibility("default"))) int FakeDAQmx_PlantRun(const char *spec, double period_s,
                                                             const double *ao_v, double *ai_v, long long n) {
    if (fake_plant_init(spec, period_s) < 0) return -1;
    if (!g_active) {
        snprintf(g_error, sizeof g_error, "FAKE_DAQMX_PLANT: empty specification");
        return -1;
    }
    for (long long i = 0; i < n; ++i) ai_v[i] = fake_plant_step(ao_v[i]);
    g_active = 0;
    return 0;
}

__attribute__((visibility("default"))) const char *FakeDAQmx_PlantError(void) { return g_error; }
