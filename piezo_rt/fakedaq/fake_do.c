/*
 * fake_do.c - the fake NI-DAQmx driver's digital output lines (fake_nidaqmx.c owns the tasks).
 *
 * Lines <device>/port0..2/line0..7 (port0 hardware-timed, port1..2 the static PFI lines, as on X
 * Series); their active levels; every DO write counted; every change of a task's written level
 * recorded with the clock cycle it was written in (FakeDAQmx_DOEdges, and FAKE_DAQMX_DO_LOG: three
 * int64 per change, the cycle, the level, port * 32 + line; unbuffered, so a SIGKILL loses nothing).
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#define EXPORT __attribute__((visibility("default")))
#define N_DO_PORTS 3
#define N_DO_LINES 8
#define DO_EDGE_CAP (1 << 20)

static int g_level[N_DO_PORTS][N_DO_LINES];
static long long g_writes = 0;
static long long *g_edge_cycle = NULL;
static int32_t *g_edge_level = NULL;
static long long g_nedges = 0;
static int g_log_fd = -1;
static char g_log_path[1024] = "";

/* "Dev1/port0/line3" -> port 0, line 3 (0); -1 if not a line of device dev */
int fake_do_parse(const char *dev, const char *phys, int *port, int *line) {
    size_t dl = strlen(dev);
    if (phys[0] == '/') ++phys;
    if (strncmp(phys, dev, dl) != 0 || phys[dl] != '/') return -1;
    int p = -1, l = -1, n = 0;
    if (sscanf(phys + dl + 1, "port%d/line%d%n", &p, &l, &n) != 2 || phys[dl + 1 + n] != 0) return -1;
    if (p < 0 || p >= N_DO_PORTS || l < 0 || l >= N_DO_LINES) return -1;
    *port = p;
    *line = l;
    return 0;
}

/* the device's DO lines, comma separated (DAQmx_Dev_DO_Lines) */
void fake_do_list(const char *dev, char *out, size_t cap) {
    out[0] = 0;
    for (int p = 0; p < N_DO_PORTS; ++p)
        for (int l = 0; l < N_DO_LINES; ++l) {
            char one[128];
            snprintf(one, sizeof one, "%s%s/port%d/line%d", (p || l) ? ", " : "", dev, p, l);
            strncat(out, one, cap - strlen(out) - 1);
        }
}

/* a DO write of `level` in cycle `cycle`: counted; a change from *last recorded */
void fake_do_record(long long cycle, int port, int line, int level, int *last) {
    ++g_writes;
    if (level == *last) return;
    *last = level;
    if (!g_edge_cycle) {
        g_edge_cycle = (long long *)malloc(sizeof(long long) * DO_EDGE_CAP);
        g_edge_level = (int32_t *)malloc(sizeof(int32_t) * DO_EDGE_CAP);
    }
    if (g_edge_cycle && g_edge_level && g_nedges < DO_EDGE_CAP) {
        g_edge_cycle[g_nedges] = cycle;
        g_edge_level[g_nedges] = level;
    }
    ++g_nedges;
    if (g_log_fd >= 0) {
        long long rec[3] = {cycle, level, (long long)port * 32 + line};
        ssize_t r = write(g_log_fd, rec, sizeof rec);
        (void)r;
    }
}

void fake_do_set(int port, int line, int level) { g_level[port][line] = level != 0; }

/* (re)open the log at `path` (FAKE_DAQMX_DO_LOG; NULL or empty: keep what is open) */
void fake_do_log(const char *path) {
    if (!path || !*path || strcmp(path, g_log_path) == 0) return;
    if (g_log_fd >= 0) close(g_log_fd);
    g_log_fd = open(path, O_WRONLY | O_APPEND | O_CREAT | O_CLOEXEC, 0644);
    snprintf(g_log_path, sizeof g_log_path, "%s", path);
}

void fake_do_reset(void) {
    memset(g_level, 0, sizeof g_level);
    g_writes = 0;
    g_nedges = 0;
}

/* ---- fake-only API -------------------------------------------------------- */
/* DO writes so far */
EXPORT long long FakeDAQmx_DOWrites(void) { return g_writes; }
/* the changes of the DO lines' written levels, oldest first: the cycle each was written in and the level;
   returns how many there were (only the first n are copied, up to DO_EDGE_CAP) */
EXPORT long long FakeDAQmx_DOEdges(long long *cycles, int32_t *levels, int32_t n) {
    long long have = g_nedges < DO_EDGE_CAP ? g_nedges : DO_EDGE_CAP;
    for (long long i = 0; i < have && i < n; ++i) {
        if (cycles) cycles[i] = g_edge_cycle[i];
        if (levels) levels[i] = g_edge_level[i];
    }
    return g_nedges;
}
/* the active level of a DO line (-1: no such line) */
EXPORT int32_t FakeDAQmx_DOLevel(int32_t port, int32_t line) {
    if (port < 0 || port >= N_DO_PORTS || line < 0 || line >= N_DO_LINES) return -1;
    return g_level[port][line];
}
