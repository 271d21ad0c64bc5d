/* apmpc-node: the C twin of `apmpc plant` -- the plant node of apmpc_node.c on a UDP socket,
 * driving the scenario's model (integrated here, RK4 between events) or, built with
 * -DAPMPC_ADAPTER, the user's read_state() and write_input() (apmpc_adapter.h).
 *
 *   apmpc-node --controller HOST:PORT --key-file F [--time-scale S] [--log F] [--plant-id N]
 *              [--silence S] [--on-fault stop|continue]
 *
 * Scenario time runs with the wall clock, t = S (monotonic() - start); the log is the JSON
 * lines of `apmpc plant --log`, so `apmpc summarize LOG` reads it.  As `apmpc plant` it
 * watches the loop's assumptions (apmpc.loop.watch): it warns (one line on stderr, a
 * ``warning`` event) when a round trip exceeds tau_d, a packet arrives after its start or the
 * retries exceed what the channel's loss explains, and says once that the controller does not
 * answer.  It times the controller's share of every exchange (from the report's departure to
 * the answer's authenticated send time, on this clock: the round trip less the downlink) and
 * its own steps (one pass of its loop), both against half of tau_d (warned: the controller's;
 * counted: its own); a fault -- the state diverges (||x - x_s|| over 10 times the run's scale), violates
 * its hard constraints, or the controller is silent for --silence scenario seconds while a
 * report is unanswered -- stops the run (exit 1, one line "stopped: REASON") or, with
 * --on-fault continue, is logged and warned.  With output feedback the simulated sensor
 * gives y = C x + D u + v every h (v of the scenario's kind and level, its own sequence). */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <math.h>
#include <netdb.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>

#include "apmpc_adapter.h"
#include "apmpc_node.h"
#include "apmpc_sim.h"
#ifndef APMPC_ADAPTER
#include "apmpc_model.h"
#endif

static const char *DROP_NAMES[APMPC_RX_COUNT] = {
    "applied", "stale", "oversized", "malformed", "unknown-plant", "unauthenticated",
    "out-of-window", "replayed", "undecodable", "unexpected", "invalid"};
static const char *REASONS[5] = {"initial", "scheduled", "event", "schedule-end", "retry"};

static FILE *logf_;
static double t0_mono, scale = 1.0;
static apmpc_node node;
static int has_pid;
static uint64_t pid;

static double mono(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static double wall(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static double now(void) { return scale * (mono() - t0_mono); }

static void fail(const char *key, const char *what)
{
    fprintf(stderr, "error: %s: %s\n", key, what);
    exit(2);
}

/* ---- the log ---------------------------------------------------------------------------- */
static void num(double v)
{
    if (isfinite(v)) fprintf(logf_, "%.17g", v);
    else fputs("null", logf_);
}

static void vec(const double *v, int n)
{
    int i;
    fputc('[', logf_);
    for (i = 0; i < n; ++i) {
        if (i) fputc(',', logf_);
        num(v[i]);
    }
    fputc(']', logf_);
}

static void str(const char *s)
{
    fputc('"', logf_);
    for (; *s; ++s) {
        if (*s == '"' || *s == '\\') fputc('\\', logf_);
        fputc(*s, logf_);
    }
    fputc('"', logf_);
}

static void head(const char *event)
{
    fprintf(logf_, "{\"event\":\"%s\",\"wall\":", event);
    num(wall());
}

static void tail(void)
{
    fputs("}\n", logf_);
    fflush(logf_);
}

static void log_sample(double t, const double *x, const double *u)
{
    if (!logf_) return;
    head("sample");
    fputs(",\"t\":", logf_); num(t);
    fputs(",\"x\":", logf_); vec(x, APMPC_N);
    fputs(",\"u\":", logf_); vec(u, APMPC_M);
    tail();
}

/* ---- the key ---------------------------------------------------------------------------- */
static size_t load_key(const char *path, uint8_t *key, size_t cap)
{
    struct stat st;
    size_t len, a = 0;
    int fd = open(path, O_RDONLY);
    ssize_t got;
    if (fd < 0) fail("--key-file", strerror(errno));
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) fail("--key-file", "is not a regular file; expected a key file");
    if (st.st_mode & 077) fail("--key-file", "the key file's permissions are too open: it must not be accessible by group or others (chmod 600)");
    got = read(fd, key, cap);
    close(fd);
    if (got < 0) fail("--key-file", strerror(errno));
    len = (size_t)got;
    if (len == cap) fail("--key-file", "the key file holds more than 4096 bytes; expected a key");
    while (len > 0 && strchr(" \t\n\r\v\f", key[len - 1]) && key[len - 1]) --len;
    while (a < len && strchr(" \t\n\r\v\f", key[a]) && key[a]) ++a;
    memmove(key, key + a, len - a);
    len -= a;
    if (len < 16) fail("--key-file", "the key has fewer than 16 bytes; expected at least 16");
    return len;
}

/* ---- the simulated plant ---------------------------------------------------------------- */
#ifndef APMPC_ADAPTER
static double sim_x[APMPC_N];

static void rhs(double t, const double *x, double *xdot)
{
    static const double *arg[APMPC_SZ_ARG > 2 ? APMPC_SZ_ARG : 2];
    static double *res[APMPC_SZ_RES > 1 ? APMPC_SZ_RES : 1];
    static long long int iw[APMPC_SZ_IW + 1];
    static double w[APMPC_SZ_W + 1];
    double u[APMPC_M];
    node_input(&node, t, x, u);
    arg[0] = x;
    arg[1] = u;
    res[0] = xdot;
    apmpc_model_f(arg, res, iw, w, 0);
}

/* x from a to b under the law planned last (RK4, steps of at most output_step / 20) */
static void integrate(double a, double b)
{
    double span = b - a, h, k1[APMPC_N], k2[APMPC_N], k3[APMPC_N], k4[APMPC_N], y[APMPC_N];
    int steps, s, i;
    if (!(span > 0)) return;
    steps = (int)ceil(span / (APMPC_OUTPUT_STEP / 20.0));
    if (steps < 1) steps = 1;
    h = span / steps;
    for (s = 0; s < steps; ++s) {
        double t = a + s * h;
        rhs(t, sim_x, k1);
        for (i = 0; i < APMPC_N; ++i) y[i] = sim_x[i] + 0.5 * h * k1[i];
        rhs(t + 0.5 * h, y, k2);
        for (i = 0; i < APMPC_N; ++i) y[i] = sim_x[i] + 0.5 * h * k2[i];
        rhs(t + 0.5 * h, y, k3);
        for (i = 0; i < APMPC_N; ++i) y[i] = sim_x[i] + h * k3[i];
        rhs(t + h, y, k4);
        for (i = 0; i < APMPC_N; ++i)
            sim_x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

void read_state(double t, double *x) { (void)t; memcpy(x, sim_x, sizeof sim_x); }
void write_input(double t, const double *u) { (void)t; (void)u; }
#endif

/* ---- the measurement ---------------------------------------------------------------------- */
#if APMPC_ESTIMATOR
#define APMPC_MEASURED APMPC_P
#else
#define APMPC_MEASURED APMPC_N
#endif
#if APMPC_OUTPUT_FEEDBACK
static uint64_t noise_state = 0x9e3779b97f4a7c15ull * (APMPC_NOISE_SEED + 1u);

static double uniform01(void)           /* splitmix64: (0, 1) */
{
    uint64_t z = (noise_state += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    return ((double)(z >> 11) + 0.5) * 0x1.0p-53;
}
#endif

/* what the node is given at t: the state x, or the sensor's y = C x + D u + v (u: the input
 * applied up to t) */
static void measure(double t, const double *x, double *y)
{
#if APMPC_OUTPUT_FEEDBACK
    static const double level[APMPC_MEASURED] = APMPC_NOISE_LEVEL;
    int i;
#if APMPC_ESTIMATOR
    static const double C[APMPC_P * APMPC_N] = APMPC_EST_C;
    int k;
    for (i = 0; i < APMPC_P; ++i) {
        double s = 0.0;
        for (k = 0; k < APMPC_N; ++k) s += C[i * APMPC_N + k] * x[k];
        y[i] = s;
    }
#if APMPC_EST_HAS_D
    {
        static const double D[APMPC_P * APMPC_M] = APMPC_EST_D;
        double u[APMPC_M];
        node_input(&node, t, x, u);
        for (i = 0; i < APMPC_P; ++i)
            for (k = 0; k < APMPC_M; ++k) y[i] += D[i * APMPC_M + k] * u[k];
    }
#endif
#else
    memcpy(y, x, sizeof(double) * APMPC_N);
#endif
    for (i = 0; i < APMPC_MEASURED; ++i) {
        double v = 0.0;
        if (APMPC_NOISE_KIND == 1)
            v = (2.0 * uniform01() - 1.0) * level[i];
        else if (APMPC_NOISE_KIND == 2)  /* Box-Muller */
            v = sqrt(-2.0 * log(uniform01())) * cos(6.283185307179586 * uniform01()) * level[i];
        y[i] += v;
    }
    (void)t;
#else
    (void)t;
    memcpy(y, x, sizeof(double) * APMPC_N);
#endif
}

/* the plant from t to b: on the output grid, samples are logged */
static double grid_next;

static void advance(double t, double b, double *x)
{
    double u[APMPC_M];
#ifndef APMPC_ADAPTER
    while (grid_next < b - 1e-10) {
        integrate(t, grid_next);
        t = grid_next;
        read_state(t, x);
        node_input(&node, t, x, u);
        log_sample(t, x, u);
        grid_next += APMPC_OUTPUT_STEP;
    }
    integrate(t, b);
#else
    while (grid_next < b - 1e-10) {     /* read and write every output step */
        read_state(grid_next, x);
        node_input(&node, grid_next, x, u);
        write_input(grid_next, u);
        log_sample(grid_next, x, u);
        grid_next += APMPC_OUTPUT_STEP;
    }
#endif
    read_state(b, x);
}

/* ---- the network ------------------------------------------------------------------------ */
static int sock = -1;
static struct sockaddr_storage ctrl_addr;
static socklen_t ctrl_len;
static char ctrl_host[256], local_host[64];
static int ctrl_port, local_port;
static int64_t answered = -1;

/* ---- the assumption watch (apmpc.loop.watch.AssumptionWatch) ---------------------------- */
#define TOL 1e-10                       /* apmpc.loop.protocol.TIME_TOLERANCE */
#define RING 256                        /* send times of the newest reports, by seq */
#define MAX_RTT 65536                   /* round trips (controller shares) whose median and p99
                                           are reported */
#define STEP_SAMPLES 65536              /* the newest steps whose median and p99 are reported */
#define COMPUTE_SHARE 0.5               /* apmpc.loop.watch.COMPUTE_SHARE */
#define MAX_WARNINGS 64
static double silence = NAN, divergence = 10.0, run_scale;
static int on_fault_stop = 1;
static double sent_t[RING], left_t[RING], unanswered_since = NAN, last_packet_t = 0.0, fault_t;
static int64_t newest_sent = -1, newest_answer = -1;
static double rtts[MAX_RTT], max_lateness, fallback_time, last_state_t = NAN;
static double computes[MAX_RTT], steps_w[STEP_SAMPLES], step_max;
static uint32_t n_rtt, exchanges, late_packets, reports_w, retries_w, over_rtt, n_warnings;
static uint32_t n_compute, compute_unmeasured, over_compute, step_count, over_step, warned_compute;
static int was_fallback, has_fault, no_answer_noticed;
static double first_report_wall = NAN;
static char fault_reason[512], warnings[MAX_WARNINGS][512];
static uint32_t warned_rtt, warned_late, warned_retries;

static void peer(char *out, size_t cap)
{
    snprintf(out, cap, strchr(ctrl_host, ':') ? "[%s]:%d" : "%s:%d", ctrl_host, ctrl_port);
}

static void notice(const char *text)
{
    fprintf(stderr, "warning: %s\n", text);
}

/* AssumptionWatch._say: warn the first time and whenever ``count`` doubles */
static void say(uint32_t *last, uint32_t count, const char *text)
{
    if (*last && count < 2 * *last) return;
    *last = count > 1 ? count : 1;
    if (n_warnings < MAX_WARNINGS)
        snprintf(warnings[n_warnings++], sizeof warnings[0], "%s", text);
    if (logf_) {
        head("warning"); fputs(",\"t\":", logf_); num(now());
        fputs(",\"text\":", logf_); str(text); tail();
    }
    notice(text);
}

/* a report of the state at t left at ``left`` (this clock's scenario time) */
static void watch_report(double t, uint32_t seq, int reason, double left)
{
    reports_w++;
    sent_t[seq % RING] = t;
    left_t[seq % RING] = left;
    newest_sent = seq;
    if (reason == APMPC_RETRY) {        /* more retries than the loss explains */
        double p = 1.0 - (1.0 - APMPC_LOSS_UP) * (1.0 - APMPC_LOSS_DOWN), r = reports_w;
        retries_w++;
        if (retries_w > r * p + 3.0 * sqrt(r * p * (1.0 - p)) + 2.0) {
            char text[512];
            snprintf(text, sizeof text, "%" PRIu32 " retries among %" PRIu32 " reports, more than a loss of "
                     "%.3g %% explains: the controller answers later than the timeout %.3g s (raise "
                     "[channel] timeout, or lower --time-scale)", retries_w, reports_w, 100 * p, APMPC_TIMEOUT);
            say(&warned_retries, retries_w, text);
        }
    }
    if (isnan(unanswered_since)) unanswered_since = t;
}

/* AssumptionWatch._controller_share: the controller's share c of an exchange whose report
 * left ``span`` before its answer arrived */
static void controller_share(double c, double span)
{
    char text[512];
    double budget = COMPUTE_SHARE * APMPC_TAU_D;
    if (!(c >= -TOL && c <= span + TOL)) {     /* the two clocks disagree */
        compute_unmeasured++;
        return;
    }
    c = fmin(fmax(c, 0.0), span);
    if (n_compute < MAX_RTT) computes[n_compute++] = c;
    if (budget > 0 && c > budget * (1 + 1e-9) + TOL) {
        over_compute++;
        snprintf(text, sizeof text, "the controller answered %.3g s (scenario time) after the report "
                 "left, %.3g %% of tau_d = %.3g s, more than the %.3g %% its compute time may take "
                 "(%" PRIu32 " of %" PRIu32 " exchanges): lower --time-scale, or give the controller a "
                 "faster machine", c, 100 * c / APMPC_TAU_D, APMPC_TAU_D, 100 * COMPUTE_SHARE,
                 over_compute, n_compute);
        say(&warned_compute, over_compute, text);
    }
}

/* AssumptionWatch.plant_step: one pass of the loop took ``seconds`` of scenario time */
static void watch_step(double seconds)
{
    steps_w[step_count++ % STEP_SAMPLES] = seconds;
    step_max = fmax(step_max, seconds);
    if (APMPC_TAU_D > 0 && seconds > COMPUTE_SHARE * APMPC_TAU_D * (1 + 1e-9) + TOL) over_step++;
}

/* a packet arrived at t (``arrived`` on this clock), sent by the controller at ``answered`` */
static void watch_packet(double t, int32_t reply_to, uint32_t seq, double start, double arrived,
                         double answered_at)
{
    char text[512];
    last_packet_t = t;
    if (reply_to > newest_answer) {     /* the first answer to this report: a round trip */
        double rtt = t - sent_t[reply_to % RING], left = left_t[reply_to % RING];
        newest_answer = reply_to;
        unanswered_since = newest_answer < newest_sent ? sent_t[(newest_answer + 1) % RING] : NAN;
        exchanges++;
        if (n_rtt < MAX_RTT) rtts[n_rtt++] = rtt;
        if (APMPC_TAU_D > 0 && rtt > APMPC_TAU_D * (1 + 1e-9) + TOL) {
            over_rtt++;
            snprintf(text, sizeof text, "round trip %.3g s (scenario time) exceeds the strategy's "
                     "tau_d = %.3g s (%" PRIu32 " of %" PRIu32 " exchanges): lower --time-scale, or raise "
                     "[controller] tau_d", rtt, APMPC_TAU_D, over_rtt, exchanges);
            say(&warned_rtt, over_rtt, text);
        }
        controller_share(answered_at - left, arrived - left);
    }
    if (t - start > TOL) {
        late_packets++;
        max_lateness = fmax(max_lateness, t - start);
        snprintf(text, sizeof text, "packet %" PRIu32 " arrived %.3g s after its start (%" PRIu32 " late so "
                 "far; the strategy compensates tau_d = %.3g s): raise [controller] tau_d, or lower "
                 "--time-scale", seq, t - start, late_packets, APMPC_TAU_D);
        say(&warned_late, late_packets, text);
    }
}

/* AssumptionWatch.check: the reason of a fault that begins at t (0: none) */
static int watch_check(double t, const double *x, int in_fallback)
{
    static const double tt[APMPC_TARGETS] = APMPC_TARGET_T, xs[APMPC_TARGETS * APMPC_N] = APMPC_TARGET_X;
#if APMPC_STATE_ROWS
    static const double H[APMPC_STATE_ROWS * APMPC_N] = APMPC_STATE_H, hb[APMPC_STATE_ROWS] = APMPC_STATE_HB;
    double worst = -INFINITY, excess_j = 0.0, tol_j = 0.0;
#endif
    double d = 0.0, silent;
    int i, k, seg = 0, finite = 1;
    if (!isnan(last_state_t) && was_fallback) fallback_time += fmax(t - last_state_t, 0.0);
    last_state_t = t;
    was_fallback = in_fallback;
    if (has_fault) return 0;
    for (k = 1; k < APMPC_TARGETS; ++k)
        if (t >= tt[k] - TOL) seg = k;
    for (i = 0; i < APMPC_N; ++i) {
        finite &= isfinite(x[i]) != 0;
        d += (x[i] - xs[seg * APMPC_N + i]) * (x[i] - xs[seg * APMPC_N + i]);
    }
    d = sqrt(d);
    if (!finite)
        snprintf(fault_reason, sizeof fault_reason, "the state is not finite at t = %g", t);
    else if (d > divergence * run_scale)
        snprintf(fault_reason, sizeof fault_reason, "the state diverges: ||x - x_s|| = %.3g at t = %g, "
                 "over %g times the run's scale %.3g", d, t, divergence, run_scale);
#if APMPC_STATE_ROWS
    else {
        for (k = 0; k < APMPC_STATE_ROWS; ++k) {   /* the row of the largest tolerated excess */
            double e = -hb[k], tol = 0.01 * fmax(1.0, fabs(hb[k]));
            for (i = 0; i < APMPC_N; ++i) e += H[k * APMPC_N + i] * x[i];
            if (e - tol > worst) { worst = e - tol; excess_j = e; tol_j = tol; }
        }
        if (excess_j > tol_j)
            snprintf(fault_reason, sizeof fault_reason, "the state violates its constraints by %.3g at t = %g",
                     excess_j, t);
    }
#endif
    if (!fault_reason[0] && !isnan(unanswered_since)
        && (silent = t - fmax(unanswered_since, last_packet_t)) > silence)
        snprintf(fault_reason, sizeof fault_reason, "the controller has not answered for %.3g s of scenario "
                 "time (last packet at t = %g): is it still running?", silent, last_packet_t);
    if (!fault_reason[0]) return 0;
    has_fault = 1;
    fault_t = t;
    return 1;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

/* numpy's quantile (linear) of ``count`` sorted times */
static double quantile(const double *a, uint32_t count, double q)
{
    double pos = q * (count - 1), lo = floor(pos);
    size_t j = (size_t)lo;
    return j + 1 < count ? a[j] + (a[j + 1] - a[j]) * (pos - lo) : a[j];
}

/* watch.spread: "median", "p99" and "max" of ``count`` times, sorted here (null: none);
 * ``top``: the max instead (NAN: theirs) */
static void log_spread(double *a, uint32_t count, double top)
{
    qsort(a, count, sizeof a[0], cmp_double);
    fputs("\"median\":", logf_);
    if (count) num(count % 2 ? a[count / 2] : 0.5 * (a[count / 2 - 1] + a[count / 2])); else fputs("null", logf_);
    fputs(",\"p99\":", logf_);
    if (count) num(quantile(a, count, 0.99)); else fputs("null", logf_);
    fputs(",\"max\":", logf_);
    if (count) num(isnan(top) ? a[count - 1] : top); else fputs("null", logf_);
}

/* AssumptionWatch.summary: the end event's ``assumptions`` */
static void log_assumptions(double duration)
{
    uint32_t j;
    int kept = !warned_rtt && !warned_late && !warned_retries && !has_fault;
    uint32_t steps = step_count < STEP_SAMPLES ? step_count : STEP_SAMPLES;
    fprintf(logf_, ",\"assumptions\":{\"kept\":%s,\"tau_d\":", kept ? "true" : "false");
    num(APMPC_TAU_D);
    fputs(",\"round_trip\":{", logf_);
    log_spread(rtts, n_rtt, NAN);
    fputs("},\"compute\":{", logf_);
    log_spread(computes, n_compute, NAN);
    fprintf(logf_, ",\"over_share\":%" PRIu32 ",\"source\":\"plant\"},\"compute_share\":", over_compute);
    num(COMPUTE_SHARE);
    fprintf(logf_, ",\"compute_unmeasured\":%" PRIu32 ",\"plant_step\":{", compute_unmeasured);
    log_spread(steps_w, steps, step_max);   /* the largest of all steps, not of the newest */
    fprintf(logf_, ",\"over_share\":%" PRIu32 "},\"exchanges\":%" PRIu32 ",\"late_packets\":%" PRIu32
            ",\"max_lateness\":", over_step, exchanges, late_packets);
    num(max_lateness);
    fprintf(logf_, ",\"reports\":%" PRIu32 ",\"retries\":%" PRIu32 ",\"fallback_time\":", reports_w, retries_w);
    num(fallback_time);
    fputs(",\"fallback_fraction\":", logf_);
    num(duration > 0 ? fallback_time / duration : 0.0);
    fputs(",\"warnings\":[", logf_);
    for (j = 0; j < n_warnings; ++j) {
        if (j) fputc(',', logf_);
        str(warnings[j]);
    }
    fputs("],\"fault\":", logf_);
    if (has_fault) {
        fputs("{\"t\":", logf_); num(fault_t);
        fputs(",\"reason\":", logf_); str(fault_reason); fputc('}', logf_);
    } else {
        fputs("null", logf_);
    }
    fprintf(logf_, ",\"on_fault\":\"%s\"}", on_fault_stop ? "stop" : "continue");
}

/* PlantProcess._check_answered: say once that the controller does not answer */
static void check_answered(void)
{
    double w = mono();
    char where[300], text[700];
    if (isnan(first_report_wall)) first_report_wall = w;
    if (no_answer_noticed || node.ledger.packets_received || node.ledger.reports_sent < 3
        || w - first_report_wall < 1.0)
        return;
    no_answer_noticed = 1;
    peer(where, sizeof where);
    if (has_pid)
        snprintf(text, sizeof text, "no answer from %s after %" PRIu32 " reports: is the controller running, "
                 "and does it have this plant's key (%" PRIu64 ".key in its --key-dir)?", where,
                 node.ledger.reports_sent, pid);
    else
        snprintf(text, sizeof text, "no answer from %s after %" PRIu32 " reports: is the controller running, "
                 "and does it use the same key?", where, node.ledger.reports_sent);
    if (logf_) {
        head("no-answer"); fputs(",\"t\":", logf_); num(now());
        fprintf(logf_, ",\"reports\":%" PRIu32 ",\"wall_seconds\":", node.ledger.reports_sent);
        num(w - first_report_wall); tail();
    }
    notice(text);
}

static void send_reports(void)
{
    uint8_t buf[APMPC_REPORT_DATAGRAM];
    size_t len;
    for (;;) {
        const apmpc_report *r = &node.polled;
        if (!node.queued) break;
        check_answered();               /* before another report goes out */
        if (!node_poll_report(&node, buf, sizeof buf, &len, wall())) break;
        watch_report(r->t, r->seq, r->reason, now());
        if (logf_) {                    /* logged before it leaves */
            head("report");
            fputs(",\"t\":", logf_); num(r->t);
            fprintf(logf_, ",\"seq\":%" PRIu32 ",\"reason\":\"%s\",\"x\":", r->seq, REASONS[r->reason]);
            vec(r->x, APMPC_N);
            fprintf(logf_, ",\"bytes\":%d", APMPC_REPORT_PAYLOAD);
            tail();
        }
        sendto(sock, buf, len, 0, (struct sockaddr *)&ctrl_addr, ctrl_len);
    }
}

static void on_datagram(const uint8_t *buf, size_t len, double t, double arrived, int late)
{
    int rc = node_on_datagram(&node, buf, len, t, wall());
    const apmpc_received *p = &node.received;
    /* when the controller sent it, on this clock: its authenticated send time (Unix) */
    double answered_at = arrived - scale * (wall() - p->sent_at);
    if (rc == APMPC_RX_APPLIED || rc == APMPC_RX_STALE) {
        if (p->reply_to > answered) answered = p->reply_to;
        if (!late) watch_packet(t, p->reply_to, p->seq, p->start, arrived, answered_at);
    }
    if (!logf_) return;
    if (rc == APMPC_RX_APPLIED || rc == APMPC_RX_STALE) {
        head("packet");
        fputs(",\"t\":", logf_); num(t);
        fprintf(logf_, ",\"seq\":%" PRIu32 ",\"reply_to\":%" PRId32 ",\"start\":", p->seq, p->reply_to);
        num(p->start);
        fputs(",\"end\":", logf_); num(p->end);
        fprintf(logf_, ",\"bytes\":%" PRIu32 ",\"applied\":%s,\"arrived\":", p->bytes,
                rc == APMPC_RX_APPLIED && !late ? "true" : "false");
        num(arrived);
        fputs(",\"answered\":", logf_);
        num(answered_at);
        fprintf(logf_, ",\"controller_session\":%" PRIu64 "%s", p->session, late ? ",\"late\":true" : "");
        tail();
    } else {
        head("drop");
        fprintf(logf_, ",\"reason\":\"%s\",\"peer\":[\"%s\",%d],\"bytes\":%zu,\"count\":1,\"t\":",
                DROP_NAMES[rc], ctrl_host, ctrl_port, len);
        num(t);
        tail();
    }
}

/* wait until scenario time t_next or a datagram; the datagram's length (0: none) */
static size_t wait_until(double t_next, uint8_t *buf, size_t cap)
{
    for (;;) {
        double left = (t_next - now()) / scale;
        struct timeval tv;
        fd_set rd;
        ssize_t got;
        if (left < 0) left = 0;
        tv.tv_sec = (time_t)left;
        tv.tv_usec = (suseconds_t)((left - (double)tv.tv_sec) * 1e6);
        FD_ZERO(&rd);
        FD_SET(sock, &rd);
        if (select(sock + 1, &rd, NULL, NULL, &tv) < 0) {
            if (errno == EINTR) continue;
            return 0;
        }
        if (!FD_ISSET(sock, &rd)) return 0;
        got = recv(sock, buf, cap, 0);
        if (got >= 0) return (size_t)got;
        if (errno != EINTR && errno != EAGAIN && errno != ECONNREFUSED) return 0;
        if (now() >= t_next) return 0;
    }
}

static uint64_t random_session(void)
{
    uint64_t s = 0;
    int fd = open("/dev/urandom", O_RDONLY);
    if (fd < 0 || read(fd, &s, sizeof s) != (ssize_t)sizeof s) fail("session", "cannot read /dev/urandom");
    close(fd);
    return s;
}

int main(int argc, char **argv)
{
    const char *controller = NULL, *key_file = NULL, *log_path = NULL;
    int i, completed = 1;
    static uint8_t key[4097], buf[APMPC_MAX_DATAGRAM + 1];
    size_t key_len;
    double x[APMPC_N] = APMPC_X0, u[APMPC_M], t = 0.0, t_next, max_lag = 0.0, step;
    double meas[APMPC_MEASURED];
    struct addrinfo hints, *res;
    struct sockaddr_storage local;
    socklen_t local_len = sizeof local;
    char port[16], *colon;

    for (i = 1; i < argc; ++i) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!v) fail(a, "expected a value");
        if (!strcmp(a, "--controller")) controller = v;
        else if (!strcmp(a, "--key-file")) key_file = v;
        else if (!strcmp(a, "--log")) log_path = v;
        else if (!strcmp(a, "--time-scale")) {
            char *end;
            scale = strtod(v, &end);
            if (*end || !(isfinite(scale) && scale > 0)) fail("--time-scale", "expected a positive number");
        } else if (!strcmp(a, "--plant-id")) {
            char *end;
            if (!*v || v[0] == '-' || (v[0] == '0' && v[1]) || strlen(v) > 20) fail("--plant-id", "expected a plant id, a decimal integer without leading zeros");
            errno = 0;
            pid = strtoull(v, &end, 10);
            if (*end || errno) fail("--plant-id", "expected a plant id, a decimal integer from 0 to 18446744073709551615");
            has_pid = 1;
        } else if (!strcmp(a, "--silence")) {
            char *end;
            silence = strtod(v, &end);
            if (*end || !(isfinite(silence) && silence > 0)) fail("--silence", "expected a positive number of seconds");
        } else if (!strcmp(a, "--on-fault")) {
            if (strcmp(v, "stop") && strcmp(v, "continue")) fail("--on-fault", "expected stop or continue");
            on_fault_stop = !strcmp(v, "stop");
        } else fail(a, "unknown option (expected --controller, --key-file, --time-scale, --log, --plant-id, --silence, --on-fault)");
        ++i;
    }
#if APMPC_SIM_DISTURBED && !defined(APMPC_ADAPTER)
    fail("disturbance", "the scenario's [disturbance] is not simulated by node_posix.c: build it with make ADAPTER=rig.c");
#endif
#if defined(APMPC_ADAPTER) && APMPC_OUTPUT_FEEDBACK
#error "output feedback ([measurement], [estimator]) runs on the simulated model: an adapter reads the full state"
#endif
    if (isnan(silence))                 /* 10 retry timeouts, at least 5 s of wall time */
        silence = fmax(10.0 * APMPC_TIMEOUT, 5.0 * scale);
    {   /* the run's scale: the largest distance it starts from or is asked to travel */
        static const double xs[APMPC_TARGETS * APMPC_N] = APMPC_TARGET_X;
        int k, j;
        run_scale = APMPC_RADIUS;
        for (k = 0; k < APMPC_TARGETS; ++k) {
            const double *a = k ? xs + (k - 1) * APMPC_N : x, *b = xs + k * APMPC_N;
            double d = 0.0;
            for (j = 0; j < APMPC_N; ++j) d += (a[j] - b[j]) * (a[j] - b[j]);
            run_scale = fmax(run_scale, sqrt(d));
        }
    }
    if (!controller) fail("--controller", "expected HOST:PORT of the controller process");
    if (!key_file && !(key_file = getenv("APMPC_KEY_FILE"))) fail("--key-file", "no key: give --key-file PATH or set APMPC_KEY_FILE");
    key_len = load_key(key_file, key, sizeof key);
    colon = strrchr(controller, ':');
    if (!colon || colon == controller || !colon[1]) fail("--controller", "expected HOST:PORT");
    snprintf(ctrl_host, sizeof ctrl_host, "%.*s", (int)(colon - controller), controller);
    if (ctrl_host[0] == '[') {
        memmove(ctrl_host, ctrl_host + 1, strlen(ctrl_host));
        ctrl_host[strcspn(ctrl_host, "]")] = 0;
    }
    snprintf(port, sizeof port, "%s", colon + 1);
    ctrl_port = atoi(port);
    memset(&hints, 0, sizeof hints);
    hints.ai_socktype = SOCK_DGRAM;
    if (getaddrinfo(ctrl_host, port, &hints, &res) != 0) fail("--controller", "cannot resolve the controller's address");
    memcpy(&ctrl_addr, res->ai_addr, res->ai_addrlen);
    ctrl_len = (socklen_t)res->ai_addrlen;
    sock = socket(res->ai_family, SOCK_DGRAM, 0);
    freeaddrinfo(res);
    if (sock < 0) fail("socket", strerror(errno));
    if (log_path && !(logf_ = fopen(log_path, "w"))) fail("--log", strerror(errno));
    {   /* bind any port (sendto would bind it too; the log names it) */
        struct sockaddr_storage any;
        memset(&any, 0, sizeof any);
        any.ss_family = ctrl_addr.ss_family;
        if (bind(sock, (struct sockaddr *)&any, ctrl_len) != 0) fail("bind", strerror(errno));
        getsockname(sock, (struct sockaddr *)&local, &local_len);
        getnameinfo((struct sockaddr *)&local, local_len, local_host, sizeof local_host, port,
                    sizeof port, NI_NUMERICHOST | NI_NUMERICSERV);
        local_port = atoi(port);
    }
    node_init(&node, key, key_len, has_pid, pid, random_session(), wall());
    if (logf_) {
        head("start");
        fprintf(logf_, ",%s,\"time_scale\":", APMPC_START_FIELDS);
        num(scale);
        fprintf(logf_, ",\"local\":[\"%s\",%d],\"controller\":[\"%s\",%d],\"session\":%" PRIu64 ",\"plant_id\":",
                local_host, local_port, ctrl_host, ctrl_port, node.session);
        if (has_pid) fprintf(logf_, "%" PRIu64, pid); else fputs("null", logf_);
        tail();
    }
#ifndef APMPC_ADAPTER
    memcpy(sim_x, x, sizeof sim_x);
#endif
    grid_next = 0.0;
    t0_mono = mono();
    read_state(0.0, x);
    step = mono();                      /* the node's own step: a pass of this loop */
    for (;;) {
        size_t got;
        double reached;
        const double *seen;
        measure(t, x, meas);
        t_next = node_step(&node, t, meas, u);
        write_input(t, u);
        send_reports();
        if (node.fell_back && logf_) {
            head("fallback"); fputs(",\"t\":", logf_); num(t); tail();
        }
        if (fabs(grid_next - t) <= 1e-10) {     /* a point of the output grid */
            log_sample(t, x, u);
            grid_next += APMPC_OUTPUT_STEP;
        }
        seen = node_state(&node) ? node_state(&node) : meas;   /* what the node acts on */
        if (watch_check(t, seen, node_in_fallback(&node) && node.active >= 0)) {
            if (logf_) {
                head("fault"); fputs(",\"t\":", logf_); num(t);
                fputs(",\"reason\":", logf_); str(fault_reason);
                fprintf(logf_, ",\"action\":\"%s\"", on_fault_stop ? "stop" : "continue"); tail();
            }
            if (on_fault_stop) {
                completed = 0;
                break;
            } else {
                char text[600];
                snprintf(text, sizeof text, "fault (going on, --on-fault continue): %s", fault_reason);
                if (logf_) {
                    head("warning"); fputs(",\"t\":", logf_); num(now());
                    fputs(",\"text\":", logf_); str(text); tail();
                }
                notice(text);
            }
        }
        if (t >= APMPC_DURATION - 1e-10) break;
        if (t_next > APMPC_DURATION) t_next = APMPC_DURATION;
        watch_step(scale * (mono() - step));
        got = wait_until(t_next, buf, sizeof buf);
        step = mono();
        reached = got ? fmin(fmax(now(), t), t_next) : t_next;
        if (!got && now() > t_next && (now() - t_next) / scale > max_lag) max_lag = (now() - t_next) / scale;
        advance(t, reached, x);
        t = reached;
        if (got) on_datagram(buf, got, t, now(), 0);
    }
    {   /* the packets still arriving after the end are counted, not applied */
        double wait = fmin(fmax(APMPC_TIMEOUT / scale, 1.0), 2.0), until = mono() + wait;
        while (answered < node.last_report && mono() < until) {
            size_t got = wait_until(now() + (until - mono()) * scale, buf, sizeof buf);
            if (got) on_datagram(buf, got, t, now(), 1);
        }
    }
    if (logf_) {
        const apmpc_ledger *l = &node.ledger;
        int r, first = 1;
        log_sample(t, x, u);
        head("end");
        fputs(",\"t\":", logf_); num(t);
        fprintf(logf_, ",\"ledger\":{\"reports_sent\":%" PRIu32 ",\"reports_received\":0,\"reports_lost\":0,"
                "\"reports_stale\":0,\"report_retries\":%" PRIu32 ",\"packets_sent\":0,\"packets_received\":%" PRIu32
                ",\"packets_lost\":0,\"packets_stale\":%" PRIu32 ",\"measurements\":%" PRIu32 ",\"sensor_samples\":%" PRIu32 ",\"ocp_solves\":0,"
                "\"bytes_up\":%" PRIu32 ",\"bytes_down\":%" PRIu32 "},\"dropped\":{",
                l->reports_sent, l->report_retries, l->packets_received, l->packets_stale,
                l->measurements, l->sensor_samples, l->bytes_up, l->bytes_down);
        for (r = APMPC_DROP_FIRST; r < APMPC_RX_COUNT; ++r) {
            fprintf(logf_, "%s\"%s\":%" PRIu32, first ? "" : ",", DROP_NAMES[r], l->dropped[r]);
            first = 0;
        }
        fprintf(logf_, "},\"completed\":%s,\"max_lag\":", completed ? "true" : "false");
        num(max_lag);
        fputs(",\"failures\":[", logf_);
        if (!completed) {
            char reason[600];
            snprintf(reason, sizeof reason, "stopped: %s", fault_reason);
            fputs("{\"t\":", logf_); num(t);
            fputs(",\"reason\":", logf_); str(reason);
            fputs(",\"fallback\":\"run stopped; the log up to t is kept\"}", logf_);
        }
        if (!l->packets_received && l->reports_sent) {
            char reason[700], where[300];
            peer(where, sizeof where);
            if (has_pid)
                snprintf(reason, sizeof reason, "no packet received from %s (%" PRIu32 " reports sent, none "
                         "answered): is the controller running, and does it have this plant's key (%" PRIu64
                         ".key in its --key-dir)?", where, l->reports_sent, pid);
            else
                snprintf(reason, sizeof reason, "no packet received from %s (%" PRIu32 " reports sent, none "
                         "answered): is the controller running, and does it use the same key?", where,
                         l->reports_sent);
            fputs(completed ? "{\"t\":" : ",{\"t\":", logf_); num(t);
            fputs(",\"reason\":", logf_); str(reason);
            fputs(",\"fallback\":\"the initial input was applied throughout\"}", logf_);
        }
        fprintf(logf_, "],\"no_packet\":%s,\"cost\":null", l->packets_received ? "false" : "true");
        log_assumptions(t);
        tail();
        fclose(logf_);
    }
    if (!completed) {
        fprintf(stderr, "stopped: %s\n", fault_reason);
        return 1;
    }
    return 0;
}
