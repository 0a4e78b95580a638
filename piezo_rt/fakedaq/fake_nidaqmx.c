/*
 * fake_nidaqmx.c - a stand-in for NI-DAQmx (libnidaqmx.so.1) for CI.
 *
 * Implements the subset of the NI-DAQmx C API that the unmodified nidaqmx
 * Python package (1.7.0) and piezo_rt.runtime.daqmx call for a hardware-timed
 * single point (HWTSP) AI/AO session, device checks and an on-demand 0 V write.
 *
 * One simulated device (default "Dev1", product "PCIe-6346", ai0..ai7,
 * ao0..ao1, internal channels _aoN_vs_aognd readable as AI, DO lines
 * port0/line0..7 (hardware-timed, as on X Series) and port1..2/line0..7 (the
 * PFI lines: static only, a sample clock on them is refused)).
 *
 * A DO line (the trigger line of daq.trigger) written in HWTSP becomes active at
 * the next clock edge, as the AO. Every DO write is counted; every change of a
 * line's written level is recorded with the clock cycle it was written in (the
 * loop's sample k: FakeDAQmx_DOEdges, and FAKE_DAQMX_DO_LOG; fake_do.c).
 *
 * Clock edge semantics (DAQmxWaitForNextSampleClock on the AI task):
 *   1. the plant is advanced by one sample period with the AO value that was
 *      active during that period (cb(p, s, ao_active) -> AI volts at the edge),
 *   2. the AO value written during the last cycle becomes active (one sample
 *      of delay),
 *   3. the AI sample is taken (plant output; without a plant the AI reads
 *      back the AO value that is active after step 2: loopback).
 *
 * Environment (read at CreateTask/StartTask):
 *   FAKE_DAQMX_CLOCK=virtual|realtime   (default virtual)
 *   FAKE_DAQMX_FAULTS=kind@N[:code],... kinds: late_warning, late_error,
 *       missed3, read_error, write_error, remove, timeout
 *   FAKE_DAQMX_AO_LOG=path              every AO write appends a float64
 *   FAKE_DAQMX_DO_LOG=path              every change of a DO line's level appends
 *       three int64: the cycle it was written in, the level (0/1), port * 32 + line
 *   FAKE_DAQMX_DEVICE=Dev1  FAKE_DAQMX_PRODUCT_TYPE=PCIe-6346
 *   FAKE_DAQMX_AO_INITIAL=volts         DAC value at library load
 *   FAKE_DAQMX_NO_INTERNAL=1            internal channels do not exist
 *   FAKE_DAQMX_PLANT=key=value,...      the driver's own stage (fake_plant.c), read when the AI task
 *       starts; it answers the AI channel instead of any plant attached with FakeDAQmx_SetPlant
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

typedef int32_t int32;
typedef uint32_t uInt32;
typedef uint64_t uInt64;
typedef double float64;
typedef uint32_t bool32;
typedef void *TaskHandle;

#define EXPORT __attribute__((visibility("default")))

#include "fake_codes.h"

#define VAL_HWTSP 12522
#define VAL_WAIT_FOR_INTERRUPT 12523
#define VAL_POLL 12524

#define ATTR_TASK_NAME 0x1276
#define ATTR_TASK_CHANNELS 0x1273
#define ATTR_TASK_NUM_CHANS 0x2181
#define ATTR_SYS_DEV_NAMES 0x193B
#define ATTR_SYS_VER_MAJOR 0x1272
#define ATTR_SYS_VER_MINOR 0x1923
#define ATTR_SYS_VER_UPDATE 0x2F22
#define ATTR_DEV_PRODUCT_TYPE 0x0631
#define ATTR_DEV_SERIAL 0x0632
#define ATTR_DEV_PRODUCT_NUM 0x231D
#define ATTR_DEV_IS_SIMULATED 0x22CA
#define ATTR_DEV_PRODUCT_CATEGORY 0x29A9
#define ATTR_DEV_AI_PHYS 0x231E
#define ATTR_DEV_AO_PHYS 0x231F
#define ATTR_DEV_DO_LINES 0x2322
#define ATTR_DEV_AI_MAX_SINGLE_RATE 0x298C
#define ATTR_DEV_AI_MAX_MULTI_RATE 0x298D
#define ATTR_DEV_AO_MAX_RATE 0x2997
#define ATTR_RT_WARMUP 0x22ED
#define ATTR_RT_CONV_LATE 0x22EE
#define ATTR_RT_WAIT_MODE 0x22EF
#define ATTR_RT_REPORT_MISSED 0x2319

#define FAKE_VER_MAJOR 25
#define FAKE_VER_MINOR 5
#define FAKE_VER_UPDATE 0

#define N_AI 8
#define N_AO 2
#define MAX_TASKS 64
#define MAX_FAULTS 32
#define HIST_CAP (1 << 20)

/* fake_messages.c: the driver's text for a status code (NULL: none) */
const char *fake_lookup_message(int32 code);

/* ---- state --------------------------------------------------------------- */
typedef double (*plant_cb)(double *p, double *s, double ao_v);

enum { T_NONE = 0, T_AI, T_AO, T_DO };
enum { F_LATE_WARNING = 1, F_LATE_ERROR, F_MISSED3, F_READ_ERROR, F_WRITE_ERROR, F_REMOVE,
       F_TIMEOUT };

struct fault { int kind; long long cycle; int32 code; };

struct task {
    int used;
    char name[128];
    int type;
    char chan[128];
    int ao_index;     /* AO: index of DAC; AI internal channel: index of DAC or -1 */
    int ai_index;
    double min_v, max_v;
    int32 terminal;
    int hwtsp;
    double rate;
    char clk_src[128];
    int started;
    int pending_valid;
    double pending;
    bool32 conv_late;
    int32 wait_mode;
    uInt32 warmup;
    bool32 report_missed;
    int32 read_wait_mode;
    int do_port, do_line;   /* DO: the line */
    int do_last;            /* DO: the level last written (-1: none yet) */
};

static struct task g_tasks[MAX_TASKS];
static int g_unnamed = 0;
static char g_last_chan[128] = "";
static int32 g_last_code = 0;
static char g_last_ext[2048] = "";

static double g_dac[N_AO];
static int g_dac_init = 0;
static double g_ai_sample = 0.0;
static int g_sample_fresh = 0;
static long long g_cycle = -1;      /* index of the last clock edge waited for */
static long long g_edges = 0;       /* clock edges since AI start */

static plant_cb g_plant = NULL;
static double *g_plant_p = NULL, *g_plant_s = NULL;

static struct fault g_faults[MAX_FAULTS];
static int g_nfaults = 0;
static int g_removed = 0;

static int g_realtime = 0;
static struct timespec g_t0;
static double g_period_ns = 0.0;

static double *g_hist = NULL;
static long long g_nhist = 0;
static double g_last_ao = 0.0;
static int g_log_fd = -1;
static char g_log_path[1024] = "";

/* fake_do.c: the DO lines, their levels and the record of their edges */
int fake_do_parse(const char *dev, const char *phys, int *port, int *line);
void fake_do_list(const char *dev, char *out, size_t cap);
void fake_do_record(long long cycle, int port, int line, int level, int *last);
void fake_do_set(int port, int line, int level);
void fake_do_log(const char *path);
void fake_do_reset(void);

/* fake_plant.c: the driver's own stage */
int fake_plant_init(const char *spec, double period_s);
int fake_plant_active(void);
double fake_plant_step(double ao_v);
const char *fake_plant_error(void);

static const char *env_or(const char *name, const char *dflt) {
    const char *v = getenv(name);
    return (v && *v) ? v : dflt;
}
static const char *dev_name(void) { return env_or("FAKE_DAQMX_DEVICE", "Dev1"); }
static const char *product_type(void) { return env_or("FAKE_DAQMX_PRODUCT_TYPE", "PCIe-6346"); }

static void init_dac(void) {
    if (g_dac_init) return;
    double v0 = atof(env_or("FAKE_DAQMX_AO_INITIAL", "0"));
    for (int i = 0; i < N_AO; ++i) g_dac[i] = v0;
    g_dac_init = 1;
}

static int32 fail(int32 code, const char *detail, const struct task *t) {
    const char *m = fake_lookup_message(code);
    g_last_code = code;
    snprintf(g_last_ext, sizeof g_last_ext, "%s%s%s\nDevice: %s%s%s\n\nStatus Code: %d",
             m ? m : "Unknown fake NI-DAQmx status code.", detail ? "\n" : "",
             detail ? detail : "", dev_name(), t ? "\nTask Name: " : "", t ? t->name : "",
             (int)code);
    return code;
}

static struct task *get_task(TaskHandle h) {
    struct task *t = (struct task *)h;
    if (t < g_tasks || t >= g_tasks + MAX_TASKS || !t->used) return NULL;
    return t;
}

static int32 copy_string(const char *s, char *buf, uInt32 size) {
    uInt32 need = (uInt32)strlen(s) + 1;
    if (size == 0 || buf == NULL) return (int32)need;
    if (size < need) return fail(E_BUF_TOO_SMALL_STR, NULL, NULL);
    memcpy(buf, s, need);
    return 0;
}

static void parse_faults(void) {
    const char *env = getenv("FAKE_DAQMX_FAULTS");
    g_nfaults = 0;
    if (!env || !*env) return;
    char buf[2048];
    snprintf(buf, sizeof buf, "%s", env);
    char *save = NULL;
    for (char *tok = strtok_r(buf, ",", &save); tok && g_nfaults < MAX_FAULTS;
         tok = strtok_r(NULL, ",", &save)) {
        while (*tok == ' ') ++tok;
        char *at = strchr(tok, '@');
        if (!at) continue;
        *at = 0;
        char *colon = strchr(at + 1, ':');
        int32 code = 0;
        if (colon) { *colon = 0; code = (int32)strtol(colon + 1, NULL, 10); }
        long long n = strtoll(at + 1, NULL, 10);
        int kind = 0;
        int32 dflt = 0;
        if (!strcmp(tok, "late_warning")) { kind = F_LATE_WARNING; dflt = W_MISSED_SAMP_CLK; }
        else if (!strcmp(tok, "late_error")) { kind = F_LATE_ERROR; dflt = E_MISSED_SAMP_CLK; }
        else if (!strcmp(tok, "missed3")) { kind = F_MISSED3; dflt = E_MISSED_3_SAMP_CLKS; }
        else if (!strcmp(tok, "read_error")) { kind = F_READ_ERROR; dflt = E_SAMPLES_NO_LONGER; }
        else if (!strcmp(tok, "write_error")) { kind = F_WRITE_ERROR; dflt = E_WRITE_NOT_COMPLETE; }
        else if (!strcmp(tok, "remove")) { kind = F_REMOVE; dflt = E_DEVICE_REMOVED; }
        else if (!strcmp(tok, "timeout")) { kind = F_TIMEOUT; dflt = E_TIMED_OUT; }
        else { fprintf(stderr, "fake_nidaqmx: unknown fault '%s' ignored\n", tok); continue; }
        g_faults[g_nfaults].kind = kind;
        g_faults[g_nfaults].cycle = n;
        g_faults[g_nfaults].code = code ? code : dflt;
        ++g_nfaults;
    }
}

static const struct fault *fault_at(int kind, long long cycle) {
    for (int i = 0; i < g_nfaults; ++i)
        if (g_faults[i].kind == kind && g_faults[i].cycle == cycle) return &g_faults[i];
    return NULL;
}

static int32 check_removed(const struct task *t, long long cycle) {
    if (g_removed) return fail(g_removed, NULL, t);
    for (int i = 0; i < g_nfaults; ++i)
        if (g_faults[i].kind == F_REMOVE && cycle >= g_faults[i].cycle) {
            g_removed = g_faults[i].code;
            return fail(g_removed, NULL, t);
        }
    return 0;
}

static void read_env(void) {
    parse_faults();
    g_realtime = !strcmp(env_or("FAKE_DAQMX_CLOCK", "virtual"), "realtime");
    const char *log = getenv("FAKE_DAQMX_AO_LOG");
    if (log && *log && strcmp(log, g_log_path) != 0) {
        if (g_log_fd >= 0) close(g_log_fd);
        g_log_fd = open(log, O_WRONLY | O_APPEND | O_CREAT | O_CLOEXEC, 0644);
        snprintf(g_log_path, sizeof g_log_path, "%s", log);
    }
    fake_do_log(getenv("FAKE_DAQMX_DO_LOG"));
}

static void record_ao(double v) {
    if (!g_hist) g_hist = (double *)malloc(sizeof(double) * HIST_CAP);
    if (g_hist) g_hist[g_nhist % HIST_CAP] = v;
    ++g_nhist;
    g_last_ao = v;
    if (g_log_fd >= 0) {
        ssize_t r = write(g_log_fd, &v, sizeof v); /* unbuffered: survives SIGKILL */
        (void)r;
    }
}

/* physical channel "Dev1/ai3" -> 3 for prefix "ai"; -1 if not ours */
static int parse_chan(const char *phys, const char *kind, int n) {
    const char *d = dev_name();
    size_t dl = strlen(d);
    if (phys[0] == '/') ++phys;
    if (strncmp(phys, d, dl) != 0 || phys[dl] != '/') return -1;
    const char *c = phys + dl + 1;
    size_t kl = strlen(kind);
    if (strncmp(c, kind, kl) != 0) return -1;
    char *end = NULL;
    long idx = strtol(c + kl, &end, 10);
    if (end == c + kl || (end && *end) || idx < 0 || idx >= n) return -1;
    return (int)idx;
}

static int parse_internal_ao(const char *phys) {
    /* Dev1/_ao0_vs_aognd */
    if (getenv("FAKE_DAQMX_NO_INTERNAL") && *getenv("FAKE_DAQMX_NO_INTERNAL") == '1') return -1;
    const char *d = dev_name();
    size_t dl = strlen(d);
    if (phys[0] == '/') ++phys;
    if (strncmp(phys, d, dl) != 0 || phys[dl] != '/') return -1;
    int idx = -1;
    char tail[64];
    if (sscanf(phys + dl + 1, "_ao%d_vs_aogn%63s", &idx, tail) == 2 && !strcmp(tail, "d") &&
        idx >= 0 && idx < N_AO)
        return idx;
    return -1;
}

/* One clock edge: advance plant, make pending AO active, take AI sample. */
static void clock_edge(void) {
    double active = g_dac[0];
    struct task *ao = NULL;
    for (int i = 0; i < MAX_TASKS; ++i)
        if (g_tasks[i].used && g_tasks[i].type == T_AO && g_tasks[i].hwtsp && g_tasks[i].started) {
            ao = &g_tasks[i];
            break;
        }
    if (ao) active = g_dac[ao->ao_index];
    double ai = 0.0;
    if (fake_plant_active()) ai = fake_plant_step(active);
    else if (g_plant) ai = g_plant(g_plant_p, g_plant_s, active);
    if (ao && ao->pending_valid) {
        g_dac[ao->ao_index] = ao->pending;
        ao->pending_valid = 0;
    }
    for (int i = 0; i < MAX_TASKS; ++i) {
        struct task *d = &g_tasks[i];
        if (d->used && d->type == T_DO && d->hwtsp && d->started && d->pending_valid) {
            fake_do_set(d->do_port, d->do_line, d->pending != 0.0);
            d->pending_valid = 0;
        }
    }
    if (!g_plant && !fake_plant_active()) ai = ao ? g_dac[ao->ao_index] : g_dac[0];
    g_ai_sample = ai;
    g_sample_fresh = 1;
    ++g_edges;
}

static double ts_ns(const struct timespec *t) { return (double)t->tv_sec * 1e9 + (double)t->tv_nsec; }

/* ---- exported fake-only API ------------------------------------------------ */
EXPORT int32 FakeDAQmx_SetPlant(void *cb, double *p, double *s) {
    g_plant = (plant_cb)cb;
    g_plant_p = p;
    g_plant_s = s;
    return 0;
}

/* C default plant: first-order low-pass y += a*(u - y), p[0] = a, s[0] = y. */
EXPORT double FakeDAQmx_LowPassPlant(double *p, double *s, double ao_v) {
    s[0] += p[0] * (ao_v - s[0]);
    return s[0];
}

EXPORT int32 FakeDAQmx_GetAOHistory(double *buf, int32 n) {
    long long have = g_nhist < HIST_CAP ? g_nhist : HIST_CAP;
    long long k = n < have ? n : have;
    for (long long i = 0; i < k; ++i) buf[i] = g_hist[(g_nhist - k + i) % HIST_CAP];
    return (int32)k; /* the last k values, oldest first */
}

/* 1 when FAKE_DAQMX_PLANT gave the driver a stage of its own (known once the environment is set) */
EXPORT int32 FakeDAQmx_OwnPlant(void) {
    const char *v = getenv("FAKE_DAQMX_PLANT");
    return v && *v ? 1 : 0;
}

EXPORT long long FakeDAQmx_AOCount(void) { return g_nhist; }
EXPORT double FakeDAQmx_LastAO(void) { return g_last_ao; }
EXPORT double FakeDAQmx_DacValue(int32 i) { init_dac(); return (i >= 0 && i < N_AO) ? g_dac[i] : NAN; }
EXPORT int32 FakeDAQmx_SetDacValue(int32 i, double v) {
    init_dac();
    if (i < 0 || i >= N_AO) return -1;
    g_dac[i] = v;
    return 0;
}
EXPORT long long FakeDAQmx_Cycle(void) { return g_cycle; }


EXPORT int32 FakeDAQmx_Reset(void) {
    for (int i = 0; i < MAX_TASKS; ++i) memset(&g_tasks[i], 0, sizeof g_tasks[i]);
    g_nhist = 0; g_last_ao = 0.0; g_cycle = -1; g_edges = 0; g_removed = 0;
    g_plant = NULL; g_plant_p = g_plant_s = NULL; g_dac_init = 0; g_sample_fresh = 0;
    fake_do_reset();
    init_dac();
    return 0;
}

/* ---- NI-DAQmx API ------------------------------------------------------------ */
EXPORT int32 DAQmxSetRuntimeEnvironment(const char *env, const char *ver, const char *r1,
                                        const char *r2) {
    (void)env; (void)ver; (void)r1; (void)r2;
    return 0;
}

EXPORT int32 DAQmxGetSystemInfoAttribute(int32 attribute, void *value, ...) {
    va_list ap;
    switch (attribute) {
    case ATTR_SYS_VER_MAJOR: *(uInt32 *)value = FAKE_VER_MAJOR; return 0;
    case ATTR_SYS_VER_MINOR: *(uInt32 *)value = FAKE_VER_MINOR; return 0;
    case ATTR_SYS_VER_UPDATE: *(uInt32 *)value = FAKE_VER_UPDATE; return 0;
    case ATTR_SYS_DEV_NAMES: {
        va_start(ap, value);
        uInt32 size = va_arg(ap, uInt32);
        va_end(ap);
        return copy_string(dev_name(), (char *)value, size);
    }
    default: return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: system attribute not implemented.", NULL);
    }
}

static void chan_list(const char *kind, int n, char *out, size_t cap) {
    out[0] = 0;
    for (int i = 0; i < n; ++i) {
        char one[96];
        snprintf(one, sizeof one, "%s%s/%s%d", i ? ", " : "", dev_name(), kind, i);
        strncat(out, one, cap - strlen(out) - 1);
    }
}

EXPORT int32 DAQmxGetDeviceAttribute(const char *device, int32 attribute, void *value, ...) {
    va_list ap;
    if (!device || strcmp(device, dev_name()) != 0)
        return fail(E_INVALID_DEVICE_ID, device, NULL);
    char buf[1024];
    uInt32 size;
    switch (attribute) {
    case ATTR_DEV_PRODUCT_TYPE:
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(product_type(), (char *)value, size);
    case ATTR_DEV_AI_PHYS:
        chan_list("ai", N_AI, buf, sizeof buf);
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(buf, (char *)value, size);
    case ATTR_DEV_AO_PHYS:
        chan_list("ao", N_AO, buf, sizeof buf);
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(buf, (char *)value, size);
    case ATTR_DEV_DO_LINES:
        fake_do_list(dev_name(), buf, sizeof buf);
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(buf, (char *)value, size);
    case ATTR_DEV_AI_MAX_SINGLE_RATE: *(double *)value = 500e3; return 0;
    case ATTR_DEV_AI_MAX_MULTI_RATE: *(double *)value = 500e3; return 0;
    case ATTR_DEV_AO_MAX_RATE: *(double *)value = 3.33e6; return 0;
    case ATTR_DEV_SERIAL: *(uInt32 *)value = 0x0FA4E000u; return 0;
    case ATTR_DEV_PRODUCT_NUM: *(uInt32 *)value = 0x7827u; return 0;
    case ATTR_DEV_IS_SIMULATED: *(bool32 *)value = 0; return 0;
    case ATTR_DEV_PRODUCT_CATEGORY: *(int32 *)value = 15858; return 0; /* X Series DAQ */
    default: return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: device attribute not implemented.", NULL);
    }
}

EXPORT int32 DAQmxCreateTask(const char *name, TaskHandle *handle) {
    read_env();
    init_dac();
    char nm[128];
    if (name && *name) snprintf(nm, sizeof nm, "%s", name);
    else snprintf(nm, sizeof nm, "_unnamedTask<%d>", g_unnamed++);
    for (int i = 0; i < MAX_TASKS; ++i)
        if (g_tasks[i].used && !strcmp(g_tasks[i].name, nm)) return fail(E_DUPLICATE_TASK, nm, NULL);
    for (int i = 0; i < MAX_TASKS; ++i) {
        if (!g_tasks[i].used) {
            memset(&g_tasks[i], 0, sizeof g_tasks[i]);
            g_tasks[i].used = 1;
            snprintf(g_tasks[i].name, sizeof g_tasks[i].name, "%s", nm);
            g_tasks[i].ao_index = -1;
            g_tasks[i].ai_index = -1;
            g_tasks[i].wait_mode = VAL_WAIT_FOR_INTERRUPT;
            g_tasks[i].warmup = 100;
            *handle = &g_tasks[i];
            return 0;
        }
    }
    return fail(E_INVALID_TASK, "Fake NI-DAQmx: too many tasks.", NULL);
}

EXPORT int32 DAQmxGetTaskAttribute(TaskHandle h, int32 attribute, void *value, ...) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    va_list ap;
    uInt32 size;
    switch (attribute) {
    case ATTR_TASK_NAME:
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(t->name, (char *)value, size);
    case ATTR_TASK_CHANNELS:
        va_start(ap, value); size = va_arg(ap, uInt32); va_end(ap);
        return copy_string(t->chan, (char *)value, size);
    case ATTR_TASK_NUM_CHANS: *(uInt32 *)value = t->type ? 1 : 0; return 0;
    default: return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: task attribute not implemented.", t);
    }
}

EXPORT int32 DAQmxCreateAIVoltageChan(TaskHandle h, const char *phys, const char *name,
                                      int32 terminal, float64 min_v, float64 max_v, int32 units,
                                      const char *scale) {
    (void)units; (void)scale;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type) return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: one channel per task.", t);
    int ai = parse_chan(phys, "ai", N_AI);
    int internal = -1;
    if (ai < 0) internal = parse_internal_ao(phys);
    if (ai < 0 && internal < 0) {
        char d[256];
        snprintf(d, sizeof d, "Physical Channel: %s", phys);
        return fail(E_PHYS_CHAN_NOT_EXIST, d, t);
    }
    if (terminal != -1 && terminal != 10083 && terminal != 10078 && terminal != 10106 &&
        terminal != 12529)
        return fail(E_INVALID_ATTR_VALUE, "Property: AI.TermCfg", t);
    if (!(min_v < max_v) || min_v < -10.0 || max_v > 10.0)
        return fail(E_INVALID_ATTR_VALUE, "Property: AI.Min/AI.Max (range -10..10 V)", t);
    t->type = T_AI;
    t->ai_index = ai;
    t->ao_index = internal;
    t->terminal = terminal;
    t->min_v = min_v;
    t->max_v = max_v;
    snprintf(t->chan, sizeof t->chan, "%s", (name && *name) ? name : phys);
    snprintf(g_last_chan, sizeof g_last_chan, "%s", t->chan);
    return 0;
}

EXPORT int32 DAQmxCreateAOVoltageChan(TaskHandle h, const char *phys, const char *name,
                                      float64 min_v, float64 max_v, int32 units, const char *scale) {
    (void)units; (void)scale;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type) return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: one channel per task.", t);
    int ao = parse_chan(phys, "ao", N_AO);
    if (ao < 0) {
        char d[256];
        snprintf(d, sizeof d, "Physical Channel: %s", phys);
        return fail(E_PHYS_CHAN_NOT_EXIST, d, t);
    }
    if (!(min_v < max_v) || min_v < -10.0 || max_v > 10.0)
        return fail(E_INVALID_ATTR_VALUE, "Property: AO.Min/AO.Max (range -10..10 V)", t);
    t->type = T_AO;
    t->ao_index = ao;
    t->min_v = min_v;
    t->max_v = max_v;
    snprintf(t->chan, sizeof t->chan, "%s", (name && *name) ? name : phys);
    snprintf(g_last_chan, sizeof g_last_chan, "%s", t->chan);
    return 0;
}

EXPORT int32 DAQmxCreateDOChan(TaskHandle h, const char *lines, const char *name, int32 grouping) {
    (void)grouping;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type) return fail(E_ATTR_NOT_SUPPORTED, "Fake NI-DAQmx: one channel per task.", t);
    int port, line;
    if (!lines || fake_do_parse(dev_name(), lines, &port, &line) < 0) {
        char d[256];
        snprintf(d, sizeof d, "Physical Channel: %s (the fake has one-line DO channels only)", lines ? lines : "");
        return fail(E_PHYS_CHAN_NOT_EXIST, d, t);
    }
    t->type = T_DO;
    t->do_port = port;
    t->do_line = line;
    t->do_last = -1;
    snprintf(t->chan, sizeof t->chan, "%s", (name && *name) ? name : lines);
    snprintf(g_last_chan, sizeof g_last_chan, "%s", t->chan);
    return 0;
}

EXPORT int32 DAQmxWriteDigitalLines(TaskHandle h, int32 nsamps, bool32 auto_start, float64 timeout,
                                    bool32 layout, const uint8_t *data, int32 *written, bool32 *reserved) {
    (void)timeout; (void)layout; (void)reserved;
    struct task *t = get_task(h);
    if (written) *written = 0;
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type != T_DO) return fail(E_INVALID_ATTR_VALUE, "Fake NI-DAQmx: not a DO task.", t);
    if (nsamps != 1 || !data)
        return fail(E_INVALID_ATTR_VALUE, "Fake NI-DAQmx: one sample of one line per DO write.", t);
    int32 st = check_removed(t, t->hwtsp ? g_cycle : -1);
    if (st) return st;
    int level = data[0] != 0;
    fake_do_record(g_cycle, t->do_port, t->do_line, level, &t->do_last);
    if (t->hwtsp) {
        t->pending = level;
        t->pending_valid = 1;
    } else {
        fake_do_set(t->do_port, t->do_line, level); /* on demand: the line changes now */
        if (auto_start) t->started = 1;
    }
    if (written) *written = 1;
    return 0;
}

EXPORT int32 DAQmxInternalGetLastCreatedChan(char *buf, uInt32 size) {
    return copy_string(g_last_chan, buf, size);
}

EXPORT int32 DAQmxCfgSampClkTiming(TaskHandle h, const char *source, float64 rate, int32 edge,
                                   int32 mode, uInt64 samps) {
    (void)edge; (void)samps;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->started) return fail(E_TASK_RUNNING, NULL, t);
    if (mode != VAL_HWTSP)
        return fail(E_INVALID_ATTR_VALUE,
                    "Fake NI-DAQmx: only hardware-timed single point is implemented.", t);
    if (t->type == T_DO && t->do_port != 0)
        return fail(E_ATTR_NOT_SUPPORTED,
                    "Fake NI-DAQmx: only port0 is hardware-timed (X Series); port1 and port2 are the static PFI lines.", t);
    if (!(rate > 0.0) || (t->type == T_AI && rate > 500e3))
        return fail(E_INVALID_ATTR_VALUE, "Property: SampClk.Rate", t);
    t->hwtsp = 1;
    t->rate = rate;
    snprintf(t->clk_src, sizeof t->clk_src, "%s", source ? source : "");
    return 0;
}

EXPORT int32 DAQmxSetReadAttribute(TaskHandle h, int32 attribute, ...) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (attribute == 0x2232) { /* Read.WaitMode */
        va_list ap;
        va_start(ap, attribute);
        t->read_wait_mode = va_arg(ap, int32);
        va_end(ap);
    }
    return 0;
}

EXPORT int32 DAQmxSetWriteAttribute(TaskHandle h, int32 attribute, ...) {
    (void)attribute;
    return get_task(h) ? 0 : fail(E_INVALID_TASK, NULL, NULL);
}

EXPORT int32 DAQmxTaskControl(TaskHandle h, int32 action) {
    (void)action;
    return get_task(h) ? 0 : fail(E_INVALID_TASK, NULL, NULL);
}

EXPORT int32 DAQmxStartTask(TaskHandle h) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    read_env();
    if (g_removed) return fail(g_removed, NULL, t);
    if (t->started) return 0;
    t->started = 1;
    if (t->type == T_AI && t->hwtsp) {
        g_cycle = -1;
        g_edges = 0;
        g_sample_fresh = 0;
        g_period_ns = 1e9 / t->rate;
        clock_gettime(CLOCK_MONOTONIC, &g_t0);
        if (fake_plant_init(getenv("FAKE_DAQMX_PLANT"), 1.0 / t->rate) < 0) {
            t->started = 0;
            return fail(E_INVALID_ATTR_VALUE, fake_plant_error(), t);
        }
    }
    return 0;
}

EXPORT int32 DAQmxStopTask(TaskHandle h) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    t->started = 0;
    return 0;
}

EXPORT int32 DAQmxClearTask(TaskHandle h) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    memset(t, 0, sizeof *t);
    return 0;
}

EXPORT int32 DAQmxIsTaskDone(TaskHandle h, bool32 *done) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    *done = !t->started;
    return 0;
}

EXPORT int32 DAQmxWaitForNextSampleClock(TaskHandle h, float64 timeout, bool32 *is_late) {
    (void)timeout;
    struct task *t = get_task(h);
    if (is_late) *is_late = 0;
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (!t->started || !t->hwtsp)
        return fail(E_INVALID_ATTR_VALUE, "Fake NI-DAQmx: task is not a running HWTSP task.", t);
    long long cycle = g_cycle + 1;
    int32 st = check_removed(t, cycle);
    if (st) { g_cycle = cycle; return st; }
    const struct fault *f;
    if ((f = fault_at(F_TIMEOUT, cycle))) return fail(f->code, NULL, t); /* no edge consumed */
    g_cycle = cycle;
    int32 status = 0;
    if ((f = fault_at(F_LATE_WARNING, cycle)) || (f = fault_at(F_LATE_ERROR, cycle)) ||
        (f = fault_at(F_MISSED3, cycle))) {
        if (is_late) *is_late = 1;
        status = f->code;
    }
    if (g_realtime && g_period_ns > 0.0) {
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        double elapsed = ts_ns(&now) - ts_ns(&g_t0);
        long long due = (long long)floor(elapsed / g_period_ns); /* edges passed by now */
        long long next = g_edges + 1;
        if (due >= next) {
            /* late: edge `next` had already passed when we were called; the
               clock kept running, so catch up to the latest edge */
            long long missed = due - next + 1;
            if ((uInt64)cycle >= t->warmup && status == 0) {
                if (is_late) *is_late = 1;
                if (t->conv_late) status = W_MISSED_SAMP_CLK;
                else status = missed >= 3 ? E_MISSED_3_SAMP_CLKS : E_MISSED_SAMP_CLK;
            }
            while (g_edges < due - 1) clock_edge();
        } else {
            double target = ts_ns(&g_t0) + (double)next * g_period_ns;
            struct timespec ts;
            ts.tv_sec = (time_t)(target / 1e9);
            ts.tv_nsec = (long)(target - (double)ts.tv_sec * 1e9);
            while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
        }
    }
    clock_edge();
    if (status < 0) return fail(status, NULL, t);
    if (status > 0) fail(status, NULL, t);
    return status;
}

EXPORT int32 DAQmxReadAnalogScalarF64(TaskHandle h, float64 timeout, float64 *value,
                                      bool32 *reserved) {
    (void)timeout; (void)reserved;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type != T_AI) return fail(E_INVALID_ATTR_VALUE, "Fake NI-DAQmx: not an AI task.", t);
    if (!t->hwtsp) {
        /* on demand: internal channel reads the DAC, a real channel reads AO0 (loopback) */
        int32 st = check_removed(t, g_cycle);
        if (st) return st;
        *value = t->ao_index >= 0 ? g_dac[t->ao_index] : g_dac[0];
        return 0;
    }
    if (!t->started) t->started = 1;
    int32 st = check_removed(t, g_cycle);
    if (st) return st;
    const struct fault *f = fault_at(F_READ_ERROR, g_cycle);
    if (f && g_sample_fresh) {
        g_sample_fresh = 0;
        return fail(f->code, NULL, t);
    }
    if (!g_sample_fresh) { /* HWTSP read without a wait: waits for the next edge itself */
        ++g_cycle;
        clock_edge();
    }
    g_sample_fresh = 0;
    *value = g_ai_sample;
    return 0;
}

EXPORT int32 DAQmxWriteAnalogScalarF64(TaskHandle h, bool32 auto_start, float64 timeout,
                                       float64 value, bool32 *reserved) {
    (void)timeout; (void)reserved;
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    if (t->type != T_AO) return fail(E_INVALID_ATTR_VALUE, "Fake NI-DAQmx: not an AO task.", t);
    int32 st = check_removed(t, t->hwtsp ? g_cycle : -1);
    if (st) return st;
    if (t->hwtsp && t->started) {
        const struct fault *f = fault_at(F_WRITE_ERROR, g_cycle);
        if (f) return fail(f->code, NULL, t);
    }
    if (!(value >= t->min_v && value <= t->max_v)) {
        char d[128];
        snprintf(d, sizeof d, "Fake NI-DAQmx: value %g outside AO range [%g, %g].", value,
                 t->min_v, t->max_v);
        return fail(E_INVALID_ATTR_VALUE, d, t);
    }
    record_ao(value);
    if (t->hwtsp) {
        t->pending = value;
        t->pending_valid = 1;
    } else {
        g_dac[t->ao_index] = value; /* on demand: the DAC updates now */
        if (auto_start) t->started = 1;
    }
    return 0;
}

/* ---- real-time properties --------------------------------------------------- */
EXPORT int32 DAQmxSetRealTimeConvLateErrorsToWarnings(TaskHandle h, bool32 data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    t->conv_late = data ? 1 : 0;
    return 0;
}
EXPORT int32 DAQmxGetRealTimeConvLateErrorsToWarnings(TaskHandle h, bool32 *data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    *data = t->conv_late;
    return 0;
}
EXPORT int32 DAQmxSetRealTimeWaitForNextSampClkWaitMode(TaskHandle h, int32 data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    /* value set WaitMode3 (NIDAQmx.h / nidaqmx gRPC metadata): WaitForInterrupt, Poll */
    if (data != VAL_WAIT_FOR_INTERRUPT && data != VAL_POLL)
        return fail(E_INVALID_ATTR_VALUE, "Property: RealTime.WaitForNextSampClkWaitMode", t);
    t->wait_mode = data;
    return 0;
}
EXPORT int32 DAQmxGetRealTimeWaitForNextSampClkWaitMode(TaskHandle h, int32 *data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    *data = t->wait_mode;
    return 0;
}
EXPORT int32 DAQmxSetRealTimeNumOfWarmupIters(TaskHandle h, uInt32 data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    t->warmup = data;
    return 0;
}
EXPORT int32 DAQmxGetRealTimeNumOfWarmupIters(TaskHandle h, uInt32 *data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    *data = t->warmup;
    return 0;
}
EXPORT int32 DAQmxSetRealTimeReportMissedSamp(TaskHandle h, bool32 data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    t->report_missed = data ? 1 : 0;
    return 0;
}
EXPORT int32 DAQmxGetRealTimeReportMissedSamp(TaskHandle h, bool32 *data) {
    struct task *t = get_task(h);
    if (!t) return fail(E_INVALID_TASK, NULL, NULL);
    *data = t->report_missed;
    return 0;
}

/* ---- errors ------------------------------------------------------------------ */
EXPORT int32 DAQmxGetErrorString(int32 code, char *buf, uInt32 size) {
    const char *m = fake_lookup_message(code);
    char tmp[512];
    if (!m) {
        snprintf(tmp, sizeof tmp, "Error code %d is unknown to the fake NI-DAQmx driver.", (int)code);
        m = tmp;
    }
    uInt32 need = (uInt32)strlen(m) + 1;
    if (size == 0 || !buf) return (int32)need;
    snprintf(buf, size, "%s", m);
    return 0;
}

EXPORT int32 DAQmxGetExtendedErrorInfo(char *buf, uInt32 size) {
    uInt32 need = (uInt32)strlen(g_last_ext) + 1;
    if (size == 0 || !buf) return (int32)need;
    snprintf(buf, size, "%s", g_last_ext);
    return 0;
}
