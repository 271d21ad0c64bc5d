/* The apmpc plant node: portable C99, no heap, no OS calls.
 *
 * The same node as the Python apmpc.loop.plant_node.PlantNode behind the datagram checks of
 * apmpc.net.plant / apmpc.net.secure: every datagram is checked (size, envelope, HMAC-SHA256
 * tag, time window, replay window), decoded (wire version 1), checked against the plant
 * (packet_problem) and given to the node, which applies its schedule from its start time,
 * decides when to report (ReportAt, RelativeErrorRule, PredictionErrorRule, NoReport),
 * retries unanswered reports with back-off, drops stale packets and falls back to the
 * packet's fallback (saturated local feedback or hold the last input).
 *
 * The application drives it with two clocks: ``t``, the scenario time (seconds since the
 * first node_step), and ``wall``, the Unix time of the envelope's time window.
 *
 *   node_init(node, key, key_len, has_plant_id, plant_id, session, wall)
 *   node_on_datagram(node, buf, len, t, wall)   -> APMPC_RX_* (accepted, stale, or dropped)
 *   node_step(node, t, x or y, u)                -> the next time the node must be stepped
 *   node_poll_report(node, buf, cap, &len, wall) -> 1 when a sealed report is in buf
 */
#ifndef APMPC_NODE_H
#define APMPC_NODE_H

#include <stddef.h>
#include <stdint.h>

/* the input plans and next-report rules a node may be generated for (APMPC_PLANS, APMPC_RULES
 * of apmpc_config.h): a packet with another kind is invalid for this node */
#define APMPC_PLAN_SAMPLE_AND_HOLD 1u
#define APMPC_PLAN_GRID 2u
#define APMPC_PLAN_LOCAL_FEEDBACK 4u
#define APMPC_PLAN_HOLD_LAST 8u
#define APMPC_RULE_REPORT_AT 1u
#define APMPC_RULE_NO_REPORT 2u
#define APMPC_RULE_RELATIVE_ERROR 4u
#define APMPC_RULE_PREDICTION_ERROR 8u

#include "apmpc_config.h"
#include "sha256.h"

/* the estimators (APMPC_ESTIMATOR of apmpc_config.h): output feedback, the node sees x^ */
#define APMPC_EST_NONE 0            /* the state (or y = x + v) is measured */
#define APMPC_EST_CONSTANT 1        /* a constant gain: steady-state Kalman, Luenberger */
#define APMPC_EST_KALMAN 2          /* the time-varying Kalman filter (Joseph form) */
#define APMPC_EST_EKF 3             /* the extended Kalman filter (apmpc_ekf.c: RK4, df/dx) */
#if APMPC_ESTIMATOR == APMPC_EST_EKF
/* the EKF's Van Loan block [[-A, W], [0, A']] h (2n x 2n) */
#define APMPC_LIFT (2 * APMPC_N)
#elif APMPC_ESTIMATOR
/* the lifted generator of a ramp, z = [x; u; du/dt] (a hold uses its first n + m rows) */
#define APMPC_LIFT (APMPC_N + 2 * APMPC_M)
#endif

/* what node_on_datagram did with a datagram */
enum {
    APMPC_RX_APPLIED = 0,       /* a packet, applied now or waiting for its start */
    APMPC_RX_STALE = 1,         /* a packet answering an older report: dropped as stale */
    APMPC_DROP_OVERSIZED = 2,   /* the drop reasons of apmpc.net.transport, in this order */
    APMPC_DROP_MALFORMED,
    APMPC_DROP_UNKNOWN_PLANT,
    APMPC_DROP_UNAUTHENTICATED,
    APMPC_DROP_OUT_OF_WINDOW,
    APMPC_DROP_REPLAYED,
    APMPC_DROP_UNDECODABLE,
    APMPC_DROP_UNEXPECTED,
    APMPC_DROP_INVALID,
    APMPC_RX_COUNT
};
#define APMPC_DROP_FIRST APMPC_DROP_OVERSIZED

/* the report reasons (wire order) */
enum { APMPC_INITIAL = 0, APMPC_SCHEDULED, APMPC_EVENT, APMPC_SCHEDULE_END, APMPC_RETRY };

/* the plant faults, bit j of apmpc.loop.faults.PLANT_FAULTS */
#define APMPC_FAULT_LATE_PACKET 1u
#define APMPC_FAULT_FALLBACK 2u
#define APMPC_FAULT_RETRY 4u
#define APMPC_FAULT_STALE_PACKET 8u
#define APMPC_FAULT_DISTURBANCE 16u

/* the sizes of the envelope (apmpc.net.secure) and of the wire header (apmpc.loop.wire) */
#define APMPC_ENVELOPE_HEADER 28
#define APMPC_ENVELOPE_HEADER_PLANT 36
#define APMPC_TAG_SIZE 32
#define APMPC_WIRE_HEADER 16
#define APMPC_REPORT_PAYLOAD (APMPC_WIRE_HEADER + 3 + 8 * APMPC_N)
#define APMPC_REPORT_DATAGRAM (APMPC_ENVELOPE_HEADER_PLANT + APMPC_REPORT_PAYLOAD + APMPC_TAG_SIZE)

/* an input plan (schedule or fallback) of a received packet: offsets into its bytes */
typedef struct {
    uint8_t tag;                /* the wire tag (0: none) */
    uint8_t interp;             /* GridTrajectory: 0 linear, 1 hold */
    uint16_t rows, cols;        /* SampleAndHold N, m; GridTrajectory K, m; LocalFeedback m, n */
    uint32_t off_a, off_b;      /* SampleAndHold values, durations; Grid times, values; K */
    uint16_t name_len;          /* LocalFeedback with a named law */
    double period, duration;    /* LocalFeedback (period NaN: continuous) */
    uint16_t nx_ref, nu_ref;
    uint32_t off_x_ref, off_u_ref;
} apmpc_plan;

typedef struct {
    uint8_t tag;
    double t;                   /* ReportAt */
    uint16_t n, n_origin;       /* RelativeErrorRule */
    uint32_t off_x_ref, off_origin;
    double sigma, check_period, max_interval, deadline, epsilon;
    uint16_t rows, cols;        /* PredictionErrorRule M, n */
    uint32_t off_pred, off_W;
    double threshold;
} apmpc_rule;

typedef struct {
    uint8_t bytes[APMPC_MAX_PAYLOAD];
    uint32_t len;
    uint32_t seq;
    int32_t reply_to;
    double t, start;            /* start: the schedule's start (t when the wire says NaN) */
    uint8_t mode;
    apmpc_plan schedule, fallback;
    apmpc_rule rule;
    double length;              /* the schedule's length */
} apmpc_packet;

/* the input law applied from a node_step on */
typedef struct {
    uint8_t kind;               /* 0 hold, 1 ramp, 2 continuous feedback */
    double t0;
    double u[APMPC_M], slope[APMPC_M];
    double K[APMPC_M * APMPC_N], x_ref[APMPC_N], u_ref[APMPC_M];
    uint8_t has_x_ref, has_u_ref;
} apmpc_law;

typedef struct {
    uint8_t kind;               /* 0 pieces, 1 feedback, 2 hold */
    double end;
    /* pieces */
    int8_t slot;
    uint16_t index;
    double piece_t;             /* SampleAndHold: the start of piece ``index`` */
    /* feedback */
    const apmpc_plan *plan;
    double period, next_tick;   /* period NaN: continuous */
    uint8_t has_held;
    double held[APMPC_M];
    /* hold */
    double u[APMPC_M];
} apmpc_source;

typedef struct {
    uint64_t session, high, bits;
    double newest;
    uint32_t used;              /* last use (least recently used is forgotten first) */
    uint8_t live;
} apmpc_window;

typedef struct {
    uint32_t seq;
    double t;
    uint8_t reason, faults;
    double x[APMPC_N];
} apmpc_report;

/* what a log says of an accepted packet */
typedef struct {
    uint32_t seq, bytes;
    int32_t reply_to;
    double start, end;
    uint64_t session;           /* the controller's session */
    double sent_at;             /* when the controller sent it (the envelope's Unix time) */
} apmpc_received;

typedef struct {
    uint32_t reports_sent, report_retries, packets_received, packets_stale, measurements;
    uint32_t sensor_samples;    /* corrections of the estimate (output feedback) */
    uint32_t bytes_up, bytes_down;
    uint32_t dropped[APMPC_RX_COUNT];
} apmpc_ledger;

typedef struct {
    /* security */
    apmpc_hmac_key key;
    uint8_t has_plant_id;
    uint64_t plant_id, session, send_seq;
    double not_before, floor;
    apmpc_window windows[APMPC_MAX_SESSIONS];
    uint32_t window_clock;
    uint64_t last_session;      /* the session of the last accepted datagram */
    /* packets: three slots (active, pending, the one being received) */
    apmpc_packet slots[3];
    int8_t active, pending;
    /* the node (apmpc.loop.plant_node.PlantNode) */
    double last_u[APMPC_M];
    apmpc_source source;
    uint8_t fell_back;          /* the last node_step started a fallback */
    uint8_t in_fallback, reported, awaiting, has_fallback_since, started, has_law;
    double activated_at, next_check, last_report_t, retry_wait, fallback_since, prev_t;
    uint32_t seq, awaiting_seq;
    int64_t last_report;        /* seq of the last report made (-1: none) */
    uint8_t faults;
    apmpc_law law;
    apmpc_report queue[APMPC_QUEUE];
    uint8_t queued, queue_head;
    apmpc_report polled;        /* the report node_poll_report sealed last */
    apmpc_received received;    /* the packet node_on_datagram accepted last */
    apmpc_ledger ledger;
#if APMPC_ESTIMATOR
    /* the estimator (apmpc.loop.sensing.ObservedDrive): x^ at est_t, sample j */
    double x_hat[APMPC_N], est_t;
    uint32_t sample;
    uint8_t est_started, est_first;
#if APMPC_ESTIMATOR >= APMPC_EST_KALMAN
    double P[APMPC_N * APMPC_N];    /* the a-posteriori covariance (P0 before sample 0) */
#endif
#if APMPC_ESTIMATOR == APMPC_EST_EKF
    double x_last[APMPC_N], u_last[APMPC_M];   /* the EKF's last x^_{j-1}, u_{j-1} */
#endif
    double work[7][APMPC_LIFT * APMPC_LIFT];   /* scratch of the matrix exponential */
#endif
} apmpc_node;

void node_init(apmpc_node *node, const uint8_t *key, size_t key_len, int has_plant_id,
               uint64_t plant_id, uint64_t session, double wall);
int node_on_datagram(apmpc_node *node, const uint8_t *buf, size_t len, double t, double wall);
/* ``measurement``: the state x (APMPC_N values) or, with an estimator, the sensor's y = C x +
 * D u + v (APMPC_P values), read only at the sensor instants t_j = j APMPC_SAMPLE_PERIOD
 * (node_step returns them among its wake-ups) */
double node_step(apmpc_node *node, double t, const double *measurement, double *u);
int node_poll_report(apmpc_node *node, uint8_t *buf, size_t cap, size_t *len, double wall);

/* the input of the law planned by the last node_step, at (t, x): what the actuator applies
 * until the time node_step returned (a ramp or a continuous local law changes with t, x) */
void node_input(const apmpc_node *node, double t, const double *x, double *u);
/* whether the node applies a fallback (or the initial input before any packet) */
int node_in_fallback(const apmpc_node *node);
/* the node's books (reports, retries, packets, measurements, drops by APMPC_RX_*) */
const apmpc_ledger *node_ledger(const apmpc_node *node);
/* the estimate x^ the node reports and acts on (NULL without an estimator) */
const double *node_state(const apmpc_node *node);
size_t node_sizeof(void);
/* numpy's sum of a vector (its pairwise summation), as SampleAndHold.length uses */
double apmpc_sum(const double *a, size_t n);

#endif
