/* main.c: soc_hil_estimator, the generated estimator as a program.
 *
 *   soc_hil_estimator --replay CSV [--initial-soc X]     one SOC per data row, %.17g
 *   soc_hil_estimator --bench [CSV] [--repeat N]         step cost [ns] and memory
 *   soc_hil_estimator --decode measurement|run           hex payloads on stdin, one a line:
 *                                                        what the decoder makes of each
 *   soc_hil_estimator [--udp-port-base B] [--udp-listen STREAM=HOST:PORT]...
 *                     [--udp-peer STREAM=HOST:PORT]... [--initial-soc X] [--runs N]
 *                                                        the estimator peer over raw UDP
 *
 * The peer behaves as `soc-hil estimator --transport udp` (nodes/estimator/peer.py): it answers
 * each measurement of a started run with one estimate (same seq), answers a repeated seq from
 * cache without stepping, drops an older one, refuses a run of the other level (cell or pack),
 * and counts, logs (at most once a second per kind) and skips malformed datagrams, datagrams
 * from unknown sources and oversized ones. Raw UDP has no authentication: only the source
 * address filter of --udp-peer. SIGINT/SIGTERM end it with its counters on stderr.
 */
#define _POSIX_C_SOURCE 200809L

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netdb.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "soc_estimator.h"
#include "wire.h"

#define MAX_ADDRS 8
#define RCVBUF_BYTES (4 * 1024 * 1024)
/* a step over this many sample periods is a gap (file) or a time jump (wire): as
 * nodes.dataset.MAX_STEP_FACTOR */
#define MAX_STEP_FACTOR 10.0

static const char *PROG = "soc_hil_estimator";

static void die(const char *fmt, const char *value)
{
    fprintf(stderr, "%s: error: ", PROG);
    fprintf(stderr, fmt, value);
    fputc('\n', stderr);
    exit(2);
}

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static double parse_double(const char *text, const char *what)
{
    char *end;
    double v;
    errno = 0;
    v = strtod(text, &end);
    if (end == text || *end || errno || !isfinite(v)) die(what, text);
    return v;
}

/* a whole number in lo..hi (a count, a port): no fraction, no exponent out of range */
static long parse_long(const char *text, long lo, long hi, const char *what)
{
    double v = parse_double(text, what);
    if (v != floor(v) || v < (double)lo || v > (double)hi) die(what, text);
    return (long)v;
}

/* ---- replay and bench: a CSV with a header naming its columns ----------------------------- */

typedef struct {
    double *time_s, *current_A, *voltage_V, *temperature_C, *soc, *dt_s;
    size_t n, cap;
    int has_soc, has_dt;
} series;

static int column_of(char **names, int count, const char *name)
{
    int k;
    for (k = 0; k < count; k++)
        if (!strcmp(names[k], name)) return k;
    return -1;
}

static void grow(double **a, size_t cap)
{
    double *p = realloc(*a, cap * sizeof **a);
    if (!p) die("out of memory reading %s", "the CSV");
    *a = p;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* Columns time_s, current_A, voltage_V, temperature_C (required), soc and dt_s (optional):
 * a dataset CSV of `soc-hil datasets`, or the estimates CSV of `soc-hil evaluate
 * --estimates-out`. Without dt_s: the time differences, the first one the median step
 * (nodes.dataset.sample_dt_s). */
static series read_csv(const char *path)
{
    series s;
    FILE *fh = fopen(path, "r");
    char *line = NULL, *names[64], *header;
    size_t cap = 0;
    ssize_t got;
    int count = 0, col[6], k;
    static const char *wanted[6] = {"time_s", "current_A", "voltage_V", "temperature_C", "soc",
                                    "dt_s"};
    memset(&s, 0, sizeof s);
    if (!fh) die("cannot read %s", path);
    if ((got = getline(&line, &cap, fh)) <= 0) die("%s is empty", path);
    header = strdup(line);
    header[strcspn(header, "\r\n")] = '\0';
    if (!strncmp(header, "\xef\xbb\xbf", 3)) memmove(header, header + 3, strlen(header) - 2);
    /* every field, empty ones too (e.g. the index column of a pandas CSV): positions count */
    for (char *tok = header; tok && count < 64;) {
        char *comma = strchr(tok, ',');
        if (comma) *comma = '\0';
        names[count++] = tok;
        tok = comma ? comma + 1 : NULL;
    }
    for (k = 0; k < 6; k++) col[k] = column_of(names, count, wanted[k]);
    for (k = 0; k < 4; k++)
        if (col[k] < 0) {
            fprintf(stderr, "%s: error: %s has no column %s (needs time_s, current_A, "
                    "voltage_V, temperature_C)\n", PROG, path, wanted[k]);
            exit(2);
        }
    s.has_soc = col[4] >= 0;
    s.has_dt = col[5] >= 0;
    while ((got = getline(&line, &cap, fh)) > 0) {
        double v[6] = {0, 0, 0, 0, 0, 0};
        char *p = line, *end;
        int c = 0;
        if (line[strspn(line, " \r\n")] == '\0') continue;
        if (s.n == s.cap) {
            s.cap = s.cap ? 2 * s.cap : 4096;
            grow(&s.time_s, s.cap); grow(&s.current_A, s.cap); grow(&s.voltage_V, s.cap);
            grow(&s.temperature_C, s.cap); grow(&s.soc, s.cap); grow(&s.dt_s, s.cap);
        }
        for (c = 0; c < count; c++) {
            for (k = 0; k < 6; k++) {
                if (col[k] != c) continue;
                v[k] = strtod(p, &end);
                if (end == p || (*end != ',' && *end != '\r' && *end != '\n' && *end != '\0')) {
                    fprintf(stderr, "%s: error: %s row %zu: bad %s value\n", PROG, path,
                            s.n + 1, wanted[k]);
                    exit(2);
                }
                if (!isfinite(v[k])) { /* as the Python reader: never a silent hold */
                    fprintf(stderr, "%s: error: %s row %zu: %s is not finite\n", PROG, path,
                            s.n + 1, wanted[k]);
                    exit(2);
                }
            }
            p = strchr(p, ',');
            if (!p) break;
            p++;
        }
        if (c < count - 1 && count > 1 && !p) {
            fprintf(stderr, "%s: error: %s row %zu: too few columns\n", PROG, path, s.n + 1);
            exit(2);
        }
        if (s.n && !(v[0] > s.time_s[s.n - 1])) {
            fprintf(stderr, "%s: error: %s row %zu: time_s does not increase (%.17g -> %.17g)\n",
                    PROG, path, s.n + 1, s.time_s[s.n - 1], v[0]);
            exit(2);
        }
        if (s.has_dt && !(v[5] > 0.0)) {
            fprintf(stderr, "%s: error: %s row %zu: dt_s must be > 0\n", PROG, path, s.n + 1);
            exit(2);
        }
        s.time_s[s.n] = v[0]; s.current_A[s.n] = v[1]; s.voltage_V[s.n] = v[2];
        s.temperature_C[s.n] = v[3]; s.soc[s.n] = v[4]; s.dt_s[s.n] = v[5];
        s.n++;
    }
    free(line);
    free(header);
    fclose(fh);
    if (s.n == 0) die("%s has no data rows", path);
    {   /* the level, by the Python reader's rule: a cell file never exceeds 5 V */
        double vmax = s.voltage_V[0];
        int cell_file;
        for (size_t i = 1; i < s.n; i++) if (s.voltage_V[i] > vmax) vmax = s.voltage_V[i];
        cell_file = vmax <= 5.0;
        if (cell_file != !strcmp(SOC_EST_LEVEL, "cell")) {
            fprintf(stderr, "%s: error: %s is a %s-level file and model %s is %s-level\n", PROG,
                    path, cell_file ? "cell" : "pack", SOC_EST_MODEL_ID, SOC_EST_LEVEL);
            exit(2);
        }
    }
    if (!s.has_dt) {
        double *d;
        size_t m = s.n - 1;
        if (s.n < 2) die("%s: needs at least 2 rows to know the sample period", path);
        d = malloc(m * sizeof *d);
        for (size_t i = 1; i < s.n; i++) s.dt_s[i] = d[i - 1] = s.time_s[i] - s.time_s[i - 1];
        qsort(d, m, sizeof *d, cmp_double);
        s.dt_s[0] = (m % 2) ? d[m / 2] : (d[m / 2 - 1] + d[m / 2]) / 2.0;
        free(d);
        for (size_t i = 1; i < s.n; i++)
            if (s.dt_s[i] > MAX_STEP_FACTOR * s.dt_s[0]) { /* as the Python reader */
                fprintf(stderr, "%s: error: %s row %zu: a gap of %.17g s after %.17g s, over "
                        "%g median steps (%.17g s): split the file there\n", PROG, path, i + 1,
                        s.dt_s[i], s.time_s[i - 1], MAX_STEP_FACTOR, s.dt_s[0]);
                exit(2);
            }
    }
    return s;
}

static double initial_soc_of(const series *s, double given, const char *path)
{
    if (!isnan(given)) return given;
    if (!s->has_soc) die("%s has no soc column: pass --initial-soc X", path);
    return s->soc[0];
}

static int replay(const char *path, double soc0_given)
{
    series s = read_csv(path);
    soc_est_state st;
    double soc0 = initial_soc_of(&s, soc0_given, path);
    char buf[32];
    if (soc_est_reset(&st, soc0)) {
        snprintf(buf, sizeof buf, "%.17g", soc0);
        die("bad initial SOC %s: expected 0..1", buf);
    }
    for (size_t i = 0; i < s.n; i++)
        printf("%.17g\n",
               soc_est_step(&st, s.current_A[i], s.voltage_V[i], s.temperature_C[i], s.dt_s[i]));
    return 0;
}

/* steps over the CSV's inputs (or synthetic ones: a seeded drive-like current) */
static int bench(const char *path, long repeat)
{
    series s;
    soc_est_state st;
    double t0, t1, sink = 0.0, best = 1e300;
    long r;
    if (path) {
        s = read_csv(path);
    } else {
        uint64_t x = 12345; /* LCG seed: the same inputs on every run */
        memset(&s, 0, sizeof s);
        s.n = 20000;
        grow(&s.current_A, s.n); grow(&s.voltage_V, s.n); grow(&s.temperature_C, s.n);
        grow(&s.dt_s, s.n);
        for (size_t i = 0; i < s.n; i++) {
            x = x * 6364136223846793005ULL + 1442695040888963407ULL;
            s.current_A[i] = 40.0 * sin(1e-3 * (double)i) + 20.0 * ((double)(x >> 11) / 9007199254740992.0 - 0.5);
            s.voltage_V[i] = !strcmp(SOC_EST_LEVEL, "cell") ? 3.7 - 0.001 * s.current_A[i]
                                                             : 51.2 - 0.01 * s.current_A[i];
            if (!strcmp(SOC_EST_LEVEL, "cell")) s.current_A[i] /= 10.0;
            s.temperature_C[i] = 25.0;
            s.dt_s[i] = !strcmp(SOC_EST_LEVEL, "cell") ? 1.0 : 0.1;
        }
    }
    for (r = 0; r < repeat; r++) {
        soc_est_reset(&st, 0.7);
        t0 = now_s();
        for (size_t i = 0; i < s.n; i++)
            sink += soc_est_step(&st, s.current_A[i], s.voltage_V[i], s.temperature_C[i],
                                 s.dt_s[i]);
        t1 = now_s();
        if (t1 - t0 < best) best = t1 - t0;
    }
    printf("{\"model\": \"%s\", \"steps\": %zu, \"repeat\": %ld, \"ns_per_step\": %.2f, "
           "\"state_bytes\": %zu, \"const_bytes\": %lu, \"checksum\": %.17g}\n",
           SOC_EST_MODEL_ID, s.n, repeat, 1e9 * best / (double)s.n, sizeof(soc_est_state),
           soc_est_const_bytes(), sink);
    return 0;
}

/* ---- --decode: the wire decoder on its own (checks a client's encoder) -------------------- */

static int hexval(int ch)
{
    if (ch >= '0' && ch <= '9') return ch - '0';
    if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
    if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
    return -1;
}

static int decode_lines(const char *stream)
{
    char *line = NULL, err[160];
    size_t cap = 0;
    ssize_t got;
    uint8_t buf[4 * WIRE_MAX_PAYLOAD];
    int is_run = !strcmp(stream, "run");
    if (!is_run && strcmp(stream, "measurement")) die("bad --decode %s: measurement or run", stream);
    while ((got = getline(&line, &cap, stdin)) >= 0) {
        size_t n = 0, k, len = strcspn(line, "\r\n");
        int bad = len % 2 != 0 || len / 2 > sizeof buf;
        for (k = 0; !bad && k < len; k += 2) {
            int hi = hexval(line[k]), lo = hexval(line[k + 1]);
            if (hi < 0 || lo < 0) bad = 1;
            else buf[n++] = (uint8_t)(hi << 4 | lo);
        }
        if (bad) { printf("error: not hex\n"); continue; }
        if (is_run) {
            wire_run m;
            if (wire_decode_run(buf, n, &m, err, sizeof err)) printf("error: %s\n", err);
            else
                printf("ok run seq=%llu event=%s run_id=%s dataset=%s samples=%llu "
                       "sample_period_s=%.17g initial_soc=%.17g level=%s\n",
                       (unsigned long long)m.seq, m.event, m.run_id, m.dataset,
                       (unsigned long long)m.samples, m.sample_period_s, m.initial_soc, m.level);
        } else {
            wire_measurement m;
            if (wire_decode_measurement(buf, n, &m, err, sizeof err)) printf("error: %s\n", err);
            else
                printf("ok measurement seq=%llu time_s=%.17g current_A=%.17g voltage_V=%.17g "
                       "temperature_C=%.17g\n",
                       (unsigned long long)m.seq, m.time_s, m.current_A, m.voltage_V,
                       m.temperature_C);
        }
        fflush(stdout);
    }
    free(line);
    return 0;
}

/* ---- the UDP estimator peer ----------------------------------------------------------------- */

typedef struct {
    struct sockaddr_in a[MAX_ADDRS];
    int n;
    int given; /* set by a flag: replaces the defaults */
} addr_list;

static volatile sig_atomic_t stopping = 0;

static void on_signal(int sig)
{
    (void)sig;
    stopping = 1;
}

static struct sockaddr_in parse_addr(const char *text, const char *flag)
{
    struct sockaddr_in a;
    struct addrinfo hints, *res;
    char host[256];
    const char *colon = strrchr(text, ':');
    char *end;
    long port;
    memset(&a, 0, sizeof a);
    if (!colon || colon == text || (size_t)(colon - text) >= sizeof host) die(flag, text);
    port = strtol(colon + 1, &end, 10);
    if (!colon[1] || *end || port < 0 || port > 65535) die(flag, text);
    memcpy(host, text, (size_t)(colon - text));
    host[colon - text] = '\0';
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_INET;
    hints.ai_socktype = SOCK_DGRAM;
    if (getaddrinfo(host, NULL, &hints, &res) || !res) die(flag, text);
    memcpy(&a, res->ai_addr, sizeof a);
    freeaddrinfo(res);
    a.sin_port = htons((uint16_t)port);
    return a;
}

static struct sockaddr_in loopback(int port)
{
    struct sockaddr_in a;
    memset(&a, 0, sizeof a);
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons((uint16_t)port);
    return a;
}

static void add_addr(addr_list *l, struct sockaddr_in a, int given, const char *text)
{
    if (given && !l->given) { l->n = 0; l->given = 1; }
    if (l->n == MAX_ADDRS) die("too many addresses for one stream: %s", text);
    l->a[l->n++] = a;
}

static int accepts(const addr_list *l, const struct sockaddr_in *src)
{
    for (int k = 0; k < l->n; k++) {
        const struct sockaddr_in *p = &l->a[k];
        if ((p->sin_addr.s_addr == htonl(INADDR_ANY) || p->sin_addr.s_addr == src->sin_addr.s_addr)
            && (p->sin_port == 0 || p->sin_port == src->sin_port))
            return 1;
    }
    return 0;
}

static int bound_socket(const struct sockaddr_in *local, const char *stream)
{
    int fd = socket(AF_INET, SOCK_DGRAM, 0), size = RCVBUF_BYTES;
    struct sockaddr_in any;
    char text[64];
    if (fd < 0) die("cannot open a UDP socket for %s", stream);
    setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &size, sizeof size);
    if (!local) {
        memset(&any, 0, sizeof any);
        any.sin_family = AF_INET;
        local = &any;
    }
    if (bind(fd, (const struct sockaddr *)local, sizeof *local)) {
        snprintf(text, sizeof text, "%s on %s:%d", stream, inet_ntoa(local->sin_addr),
                 ntohs(local->sin_port));
        die("cannot bind UDP socket %s", text);
    }
    return fd;
}

typedef struct {
    unsigned long answered, resent, stale, out_of_run, time_jumps, before_start, clipped,
        refused_runs, malformed, strangers, oversized, probes, errors, runs_ended;
} counters;

/* at most one message a second per kind; the ones left out are counted in the next */
static void warn_limited(int kind, const char *fmt, const char *a, const char *b)
{
    static double last[8];
    static unsigned long suppressed[8];
    double t = now_s();
    if (t - last[kind] < 1.0) { suppressed[kind]++; return; }
    last[kind] = t;
    fprintf(stderr, "%s: ", PROG);
    fprintf(stderr, fmt, a, b);
    if (suppressed[kind]) fprintf(stderr, " (%lu more since the last report)", suppressed[kind]);
    fputc('\n', stderr);
    suppressed[kind] = 0;
}

typedef struct {
    soc_est_state est;
    int active;
    char run_id[WIRE_MAX_STR + 1];
    char refused_run_id[WIRE_MAX_STR + 1];
    double sample_period_s;
    uint64_t samples;                 /* the run's announced samples: seq is below it */
    unsigned long answered_at_start;  /* counters.answered when the run started */
    int have_last;
    uint64_t last_seq;
    double last_time_s;
    uint8_t last_reply[WIRE_MAX_PAYLOAD];
    size_t last_reply_len;
} rig_state;

static void send_all(int fd, const addr_list *to, const uint8_t *data, size_t len, counters *c)
{
    for (int k = 0; k < to->n; k++)
        if (sendto(fd, data, len, 0, (const struct sockaddr *)&to->a[k], sizeof to->a[k]) < 0)
            c->errors++;
}

static void on_run(rig_state *r, const wire_run *m, double soc0_override, counters *c)
{
    if (!strcmp(m->event, "start")) {
        double soc0 = isnan(soc0_override) ? m->initial_soc : soc0_override;
        if (r->active && !strcmp(m->run_id, r->run_id)) return; /* a repeated announcement */
        if (strcmp(m->level, SOC_EST_LEVEL)) {
            r->active = 0;
            if (strcmp(r->refused_run_id, m->run_id)) {
                c->refused_runs++;
                strcpy(r->refused_run_id, m->run_id);
                fprintf(stderr, "%s: run %s refused: its data is %s-level and model %s is "
                        "%s-level\n", PROG, m->run_id, m->level, SOC_EST_MODEL_ID, SOC_EST_LEVEL);
            }
            return;
        }
        if (soc_est_reset(&r->est, soc0)) {
            c->errors++;
            fprintf(stderr, "%s: run %s: initial SOC %g outside 0..1: ignored\n", PROG,
                    m->run_id, soc0);
            return;
        }
        r->active = 1;
        strcpy(r->run_id, m->run_id);
        r->sample_period_s = m->sample_period_s;
        r->samples = m->samples;
        r->answered_at_start = c->answered;
        r->have_last = 0;
        r->last_reply_len = 0;
        fprintf(stderr, "%s: run %s started (%s, initial SOC %.4f)\n", PROG, m->run_id,
                m->dataset, soc0);
    } else if (r->active && !strcmp(m->run_id, r->run_id)) {
        r->active = 0;
        c->runs_ended++;
        fprintf(stderr, "%s: run %s ended after %lu estimates\n", PROG, m->run_id,
                c->answered - r->answered_at_start);
    }
}

/* the encoded estimate answering m into r->last_reply; 0 when nothing is to be sent */
static size_t on_measurement(rig_state *r, const wire_measurement *m, counters *c)
{
    double dt_s, t0, soc, compute_us;
    size_t len;
    if (!r->active) { c->before_start++; return 0; }
    if (r->have_last) {
        if (m->seq == r->last_seq) { c->resent++; return r->last_reply_len; }
        if (m->seq < r->last_seq) { c->stale++; return 0; }
    }
    if (m->seq >= r->samples) { c->out_of_run++; return 0; }
    dt_s = r->have_last ? m->time_s - r->last_time_s : r->sample_period_s;
    if (!(dt_s > 0.0 && dt_s <= MAX_STEP_FACTOR * r->sample_period_s)) {
        c->time_jumps++; /* the estimate held, as nodes.estimator.base.measured_step_s */
        dt_s = NAN;
    }
    t0 = now_s();
    soc = soc_est_step(&r->est, m->current_A, m->voltage_V, m->temperature_C, dt_s);
    compute_us = (now_s() - t0) * 1e6;
    if (!isfinite(soc)) { c->errors++; return 0; }
    if (soc < -1.0 || soc > 2.0) { /* a diverged estimate must still reach the evaluator */
        c->clipped++;
        soc = soc < -1.0 ? -1.0 : 2.0;
    }
    if (compute_us < 0.0) compute_us = 0.0;
    len = wire_encode_estimate(m->seq, m->time_s, soc, SOC_EST_MODEL_ID, compute_us,
                               r->last_reply);
    if (!len) { c->errors++; return 0; }
    r->have_last = 1;
    r->last_seq = m->seq;
    r->last_time_s = m->time_s;
    r->last_reply_len = len;
    c->answered++;
    return len;
}

enum { S_MEASUREMENT, S_RUN, S_ESTIMATE, N_STREAMS };
static const char *STREAMS[N_STREAMS] = {"measurement", "run", "estimate"};

static int stream_of(const char *text, const char **rest, const char *flag)
{
    const char *eq = strchr(text, '=');
    for (int k = 0; eq && k < N_STREAMS; k++) {
        if ((size_t)(eq - text) == strlen(STREAMS[k]) && !strncmp(text, STREAMS[k], eq - text)) {
            *rest = eq + 1;
            return k;
        }
    }
    die(flag, text);
    return -1;
}

/* one datagram of a listened socket: 1 when it was a message handed to the estimator */
static void receive(int fd, int stream, const addr_list *from, rig_state *r, double soc0,
                    counters *c, int est_fd, const addr_list *est_to)
{
    uint8_t buf[WIRE_MAX_PAYLOAD + 1];
    struct sockaddr_in src;
    socklen_t slen = sizeof src;
    char err[160], who[64];
    ssize_t n = recvfrom(fd, buf, sizeof buf, 0, (struct sockaddr *)&src, &slen);
    if (n < 0) return;
    snprintf(who, sizeof who, "%s:%d", inet_ntoa(src.sin_addr), ntohs(src.sin_port));
    if (!accepts(from, &src)) {
        c->strangers++;
        warn_limited(0, "%s: dropped a datagram from %s (not a configured peer)",
                     STREAMS[stream], who);
        return;
    }
    if (n == 0) { /* a subscriber probe: answer it */
        c->probes++;
        sendto(fd, "", 0, 0, (struct sockaddr *)&src, slen);
        return;
    }
    if (n > WIRE_MAX_PAYLOAD) {
        c->oversized++;
        warn_limited(1, "%s: dropped an oversized datagram from %s", STREAMS[stream], who);
        return;
    }
    if (stream == S_RUN) {
        wire_run m;
        if (wire_decode_run(buf, (size_t)n, &m, err, sizeof err)) {
            c->malformed++;
            warn_limited(2, "run: dropped a bad message: %s%s", err, "");
            return;
        }
        on_run(r, &m, soc0, c);
    } else {
        wire_measurement m;
        size_t len;
        if (wire_decode_measurement(buf, (size_t)n, &m, err, sizeof err)) {
            c->malformed++;
            warn_limited(3, "measurement: dropped a bad message: %s%s", err, "");
            return;
        }
        len = on_measurement(r, &m, c);
        if (len) send_all(est_fd, est_to, r->last_reply, len, c);
    }
}

static int serve(int base, addr_list *listen, addr_list *peers, double soc0, long runs,
                 const char *ready_file)
{
    static rig_state r; /* one rig: the program's only state (the library has none) */
    counters c;
    struct sigaction sa;
    struct pollfd fds[2];
    int fd[N_STREAMS];
    memset(&c, 0, sizeof c);
    if (!listen[S_MEASUREMENT].n) add_addr(&listen[S_MEASUREMENT], loopback(base + 0), 0, "");
    if (!listen[S_RUN].n) add_addr(&listen[S_RUN], loopback(base + 1), 0, "");
    if (!peers[S_MEASUREMENT].n) add_addr(&peers[S_MEASUREMENT], loopback(0), 0, "");
    if (!peers[S_RUN].n) add_addr(&peers[S_RUN], loopback(0), 0, "");
    if (!peers[S_ESTIMATE].n) {
        add_addr(&peers[S_ESTIMATE], loopback(base + 11), 0, ""); /* the evaluator */
        add_addr(&peers[S_ESTIMATE], loopback(base + 20), 0, ""); /* the plant (lockstep) */
    }
    for (int k = 0; k < peers[S_ESTIMATE].n; k++)
        if (!peers[S_ESTIMATE].a[k].sin_port || !peers[S_ESTIMATE].a[k].sin_addr.s_addr)
            die("bad --udp-peer for %s: cannot send to port 0 or 0.0.0.0", "estimate");
    fd[S_MEASUREMENT] = bound_socket(&listen[S_MEASUREMENT].a[0], "measurement");
    fd[S_RUN] = bound_socket(&listen[S_RUN].a[0], "run");
    fd[S_ESTIMATE] = bound_socket(listen[S_ESTIMATE].n ? &listen[S_ESTIMATE].a[0] : NULL,
                                  "estimate");
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    if (ready_file) {
        FILE *fh = fopen(ready_file, "w"); /* as the Python peers': "ready\n" */
        if (!fh) die("cannot write --ready-file %s", ready_file);
        fputs("ready\n", fh);
        fclose(fh);
    }
    fprintf(stderr, "%s: estimator %s (%s level) over udp, measurement on %s:%d\n", PROG,
            SOC_EST_MODEL_ID, SOC_EST_LEVEL, inet_ntoa(listen[S_MEASUREMENT].a[0].sin_addr),
            ntohs(listen[S_MEASUREMENT].a[0].sin_port));
    fds[0].fd = fd[S_RUN];
    fds[1].fd = fd[S_MEASUREMENT];
    fds[0].events = fds[1].events = POLLIN;
    while (!stopping && !(runs && (long)c.runs_ended >= runs)) {
        int ready = poll(fds, 2, 200);
        if (ready <= 0) continue;
        /* the run stream first: a run's start must reach the estimator before its samples */
        if (fds[0].revents & POLLIN)
            receive(fd[S_RUN], S_RUN, &peers[S_RUN], &r, soc0, &c, fd[S_ESTIMATE],
                    &peers[S_ESTIMATE]);
        if (fds[1].revents & POLLIN)
            receive(fd[S_MEASUREMENT], S_MEASUREMENT, &peers[S_MEASUREMENT], &r, soc0, &c,
                    fd[S_ESTIMATE], &peers[S_ESTIMATE]);
    }
    fprintf(stderr,
            "%s: estimator done: {\"answered\": %lu, \"resent\": %lu, \"stale\": %lu, "
            "\"out_of_run\": %lu, \"time_jumps\": %lu, "
            "\"before_start\": %lu, \"clipped\": %lu, \"refused_runs\": %lu, \"malformed\": %lu, "
            "\"strangers\": %lu, \"oversized\": %lu, \"probes\": %lu, \"errors\": %lu}\n",
            PROG, c.answered, c.resent, c.stale, c.out_of_run, c.time_jumps, c.before_start,
            c.clipped, c.refused_runs, c.malformed, c.strangers, c.oversized, c.probes, c.errors);
    for (int k = 0; k < N_STREAMS; k++) close(fd[k]);
    return 0;
}

static void usage(FILE *to)
{
    fprintf(to,
            "usage: %s --replay CSV [--initial-soc X]\n"
            "       %s --bench [CSV] [--repeat N]\n"
            "       %s --decode measurement|run < HEX_LINES\n"
            "       %s [--udp-port-base B] [--udp-listen STREAM=HOST:PORT]...\n"
            "          [--udp-peer STREAM=HOST:PORT]... [--initial-soc X] [--runs N]\n"
            "          [--transport udp] [--rig NAME] [--ready-file PATH]\n\n"
            "The estimator %s (%s level), generated by soc-hil export-c.\n"
            "--replay: one SOC per data row of a CSV with columns time_s, current_A, voltage_V,\n"
            "  temperature_C (and soc, dt_s if present): a dataset CSV or the file of\n"
            "  soc-hil evaluate --estimates-out, of the model's level. Starts from\n"
            "  --initial-soc or the first soc. Values must be finite, time_s increasing.\n"
            "--bench: step cost [ns/step] and memory [bytes] as JSON.\n"
            "--decode: one hex payload a line on stdin; prints the decoded fields or the error.\n"
            "--model-id: prints the model id and level.\n"
            "Otherwise: the estimator peer over raw UDP, like soc-hil estimator --transport udp\n"
            "  (default ports from --udp-port-base, 47100: measurement B+0, run B+1, estimates\n"
            "  to B+11 and B+20 on 127.0.0.1). Raw UDP has no authentication: only datagrams\n"
            "  from the --udp-peer addresses of a stream are accepted (PORT 0 = any port).\n"
            "  --runs N: exit after N runs ended (default 0: until SIGINT/SIGTERM).\n"
            "  --ready-file PATH: written (\"ready\") once the sockets are bound.\n"
            "Positive current = discharge.\n",
            PROG, PROG, PROG, PROG, SOC_EST_MODEL_ID, SOC_EST_LEVEL);
}

int main(int argc, char **argv)
{
    const char *replay_path = NULL, *bench_path = NULL, *ready_file = NULL, *decode = NULL;
    const char *peer_flag = NULL; /* the first option only the UDP peer uses */
    int do_bench = 0, base = 47100;
    long runs = 0, repeat = 20;
    double soc0 = NAN;
    addr_list listen[N_STREAMS], peers[N_STREAMS];
    memset(listen, 0, sizeof listen);
    memset(peers, 0, sizeof peers);
    for (int k = 1; k < argc; k++) {
        const char *a = argv[k], *v = k + 1 < argc ? argv[k + 1] : NULL, *rest;
        if (!strcmp(a, "-h") || !strcmp(a, "--help")) { usage(stdout); return 0; }
        if (!strcmp(a, "--model-id")) { printf("%s %s\n", SOC_EST_MODEL_ID, SOC_EST_LEVEL); return 0; }
        if (!strcmp(a, "--bench")) {
            do_bench = 1;
            if (v && v[0] != '-') { bench_path = v; k++; }
            continue;
        }
        if (!v) {
            static const char *valued[] = {"--replay", "--decode", "--transport", "--rig",
                                           "--initial-soc", "--repeat", "--runs",
                                           "--udp-port-base", "--udp-listen", "--udp-peer",
                                           "--ready-file"};
            for (size_t j = 0; j < sizeof valued / sizeof *valued; j++)
                if (!strcmp(a, valued[j])) die("option %s needs a value", a);
            fprintf(stderr, "%s: error: unknown option %s (see --help)\n", PROG, a);
            return 2;
        }
        k++;
        if (!peer_flag && (!strcmp(a, "--runs") || !strncmp(a, "--udp-", 6)
                           || !strcmp(a, "--ready-file") || !strcmp(a, "--rig")))
            peer_flag = a;
        if ((!strcmp(a, "--replay") && replay_path) || (!strcmp(a, "--decode") && decode))
            die("%s given twice", a);
        if (!strcmp(a, "--replay")) replay_path = v;
        else if (!strcmp(a, "--decode")) decode = v;
        else if (!strcmp(a, "--transport")) { /* as soc-hil estimator's: only udp here */
            if (strcmp(v, "udp")) die("bad --transport %s: this program speaks raw UDP only", v);
        } else if (!strcmp(a, "--rig")) {
            /* informative, as on the Python UDP transport (streams are told by port), but
             * checked as there: 1-64 characters from A-Z a-z 0-9 _ . - */
            size_t n = strlen(v);
            if (n < 1 || n > 64 || strspn(v, "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"
                                            "0123456789_.-") != n)
                die("bad --rig %s: use 1-64 characters from A-Z a-z 0-9 _ . -", v);
        }
        else if (!strcmp(a, "--initial-soc")) {
            soc0 = parse_double(v, "bad --initial-soc %s: expected a number in 0..1");
            if (!(soc0 >= 0.0 && soc0 <= 1.0)) die("bad --initial-soc %s: expected 0..1", v);
        } else if (!strcmp(a, "--repeat")) {
            repeat = parse_long(v, 1, 1000000000L, "bad --repeat %s: expected a whole number >= 1");
        } else if (!strcmp(a, "--runs")) {
            runs = parse_long(v, 0, 1000000000L, "bad --runs %s: expected a whole number >= 0");
        } else if (!strcmp(a, "--udp-port-base")) {
            base = (int)parse_long(v, 1, 65535 - 21, "bad --udp-port-base %s: expected 1..65514");
        } else if (!strcmp(a, "--udp-listen")) {
            int s = stream_of(v, &rest, "bad --udp-listen %s: expected STREAM=HOST:PORT with "
                              "STREAM measurement, run or estimate");
            if (listen[s].given) die("--udp-listen %s given twice (one socket per stream)", v);
            add_addr(&listen[s], parse_addr(rest, "bad --udp-listen address %s"), 1, v);
        } else if (!strcmp(a, "--udp-peer")) {
            int s = stream_of(v, &rest, "bad --udp-peer %s: expected STREAM=HOST:PORT with "
                              "STREAM measurement, run or estimate");
            add_addr(&peers[s], parse_addr(rest, "bad --udp-peer address %s"), 1, v);
        } else if (!strcmp(a, "--ready-file")) ready_file = v;
        else {
            fprintf(stderr, "%s: error: unknown option %s (see --help)\n", PROG, a);
            return 2;
        }
    }
    if (peer_flag && (decode || replay_path || do_bench))
        die("%s is an option of the UDP peer: it does not go with --replay, --bench or --decode",
            peer_flag);
    if (decode) return decode_lines(decode);
    if (replay_path) return replay(replay_path, soc0);
    if (do_bench) return bench(bench_path, repeat);
    return serve(base, listen, peers, soc0, runs, ready_file);
}
