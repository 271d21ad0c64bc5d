/* The apmpc plant node (see apmpc_node.h): the envelope of apmpc.net.secure, the wire
 * format of apmpc.loop.wire and the node of apmpc.loop.plant_node, operation for operation
 * (compile with -ffp-contract=off: a fused multiply-add would change the last bits). */
#include "apmpc_node.h"
#if APMPC_ESTIMATOR == APMPC_EST_EKF
#include "apmpc_ekf.h"
#include "apmpc_ekf_work.h"
#endif

#include <math.h>
#include <string.h>

#define EPS 1e-10               /* apmpc.loop.protocol.TIME_TOLERANCE */
#define REPLAY_BITS 64

/* ---- bytes ---------------------------------------------------------------------------- */
static uint64_t rd_le(const uint8_t *p, int size)
{
    uint64_t v = 0;
    int j;
    for (j = size - 1; j >= 0; --j)
        v = v << 8 | p[j];
    return v;
}

static void wr_le(uint8_t *p, uint64_t v, int size)
{
    int j;
    for (j = 0; j < size; ++j, v >>= 8)
        p[j] = (uint8_t)v;
}

static double rd_f64(const uint8_t *p)
{
    uint64_t v = rd_le(p, 8);
    double d;
    memcpy(&d, &v, 8);
    return d;
}

static void wr_f64(uint8_t *p, double d)
{
    uint64_t v;
    memcpy(&v, &d, 8);
    wr_le(p, v, 8);
}

/* element j of the f64 array at ``off`` of a packet */
#define F(pk, off, j) rd_f64((pk)->bytes + (off) + 8 * (uint32_t)(j))

typedef struct {
    const uint8_t *d;
    uint32_t len, pos;
    int bad;
} reader;

static uint32_t take(reader *r, uint64_t size)
{
    uint32_t at = r->pos;
    if (r->bad || (uint64_t)r->pos + size > r->len) {
        r->bad = 1;
        return 0;
    }
    r->pos += (uint32_t)size;
    return at;
}

static unsigned rd_u8(reader *r) { uint32_t at = take(r, 1); return r->bad ? 0 : r->d[at]; }
static unsigned rd_u16(reader *r)
{
    uint32_t at = take(r, 2);
    return r->bad ? 0 : (unsigned)rd_le(r->d + at, 2);
}
static double rd_double(reader *r)
{
    uint32_t at = take(r, 8);
    return r->bad ? 0.0 : rd_f64(r->d + at);
}
static uint32_t rd_floats(reader *r, uint64_t count) { return take(r, 8 * count); }

/* an optional vector: size u16 (0: None), then f64[size] */
static uint32_t rd_optional(reader *r, uint16_t *size)
{
    *size = (uint16_t)rd_u16(r);
    return rd_floats(r, *size);
}

/* strict UTF-8, as Python's bytes.decode() */
static int utf8_ok(const uint8_t *s, uint32_t len)
{
    uint32_t i = 0;
    while (i < len) {
        uint8_t c = s[i];
        uint32_t need, cp, j;
        if (c < 0x80) { ++i; continue; }
        if (c >= 0xc2 && c <= 0xdf) { need = 1; cp = c & 0x1fu; }
        else if (c >= 0xe0 && c <= 0xef) { need = 2; cp = c & 0x0fu; }
        else if (c >= 0xf0 && c <= 0xf4) { need = 3; cp = c & 0x07u; }
        else return 0;
        if (i + need >= len) return 0;
        for (j = 1; j <= need; ++j) {
            if ((s[i + j] & 0xc0) != 0x80) return 0;
            cp = cp << 6 | (s[i + j] & 0x3fu);
        }
        if ((need == 2 && (cp < 0x800 || (cp >= 0xd800 && cp <= 0xdfff)))
            || (need == 3 && (cp < 0x10000 || cp > 0x10ffff)))
            return 0;
        i += need + 1;
    }
    return 1;
}

/* ---- numerics ------------------------------------------------------------------------- */
static double pairwise(const apmpc_packet *pk, uint32_t off, uint32_t n)
{
    /* numpy's pairwise summation (loops_utils.h.src, PW_BLOCKSIZE 128) */
    uint32_t i;
    if (n < 8) {
        double res = 0.;
        for (i = 0; i < n; ++i)
            res += F(pk, off, i);
        return res;
    }
    if (n <= 128) {
        double r[8], res;
        int j;
        for (j = 0; j < 8; ++j)
            r[j] = F(pk, off, j);
        for (i = 8; i < n - (n % 8); i += 8)
            for (j = 0; j < 8; ++j)
                r[j] += F(pk, off, i + (uint32_t)j);
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; ++i)
            res += F(pk, off, i);
        return res;
    } else {
        uint32_t n2 = n / 2;
        n2 -= n2 % 8;
        return pairwise(pk, off, n2) + pairwise(pk, off + 8 * n2, n - n2);
    }
}

/* float(np.sum(a)) of the f64 array at ``off`` */
static double np_sum(const apmpc_packet *pk, uint32_t off, uint32_t n)
{
    return pairwise(pk, off, n);
}

double apmpc_sum(const double *a, size_t n)
{
    static apmpc_packet scratch;        /* a host helper for the tests, not for the node */
    size_t j;
    if (n > APMPC_MAX_PAYLOAD / 8)
        return NAN;
    for (j = 0; j < n; ++j)
        wr_f64(scratch.bytes + 8 * j, a[j]);
    return np_sum(&scratch, 0, (uint32_t)n);
}

static int finite_all(const apmpc_packet *pk, uint32_t off, uint64_t count)
{
    uint64_t j;
    for (j = 0; j < count; ++j)
        if (!isfinite(F(pk, off, j)))
            return 0;
    return 1;
}

static double dmax(double a, double b) { return b > a ? b : a; }    /* Python's max(a, b) */
static double dmin(double a, double b) { return b < a ? b : a; }    /* Python's min(a, b) */

/* ---- the wire format: decoding ------------------------------------------------------- */
enum { K_NONE = 0, K_SAH = 1, K_GRID = 2, K_LF = 3, K_HOLDLAST = 4 };

static int plan_kind(uint8_t tag)
{
    switch (tag) {
    case 1: return K_SAH;
    case 2: return K_GRID;
    case 3: case 5: case 6: case 7: return K_LF;
    case 4: return K_HOLDLAST;
    default: return K_NONE;
    }
}

/* a tagged input plan; ``fallback``: the role (schedules 1 2 3 5 6 7, fallbacks 3 4 5 6 7) */
static void decode_plan(reader *r, apmpc_plan *p, int fallback)
{
    int kind;
    memset(p, 0, sizeof *p);
    p->tag = (uint8_t)rd_u8(r);
    if (r->bad) return;
    kind = plan_kind(p->tag);
    if (kind == K_NONE || (fallback && (kind == K_SAH || kind == K_GRID))
        || (!fallback && kind == K_HOLDLAST)) {
        r->bad = 1;
        return;
    }
    if (kind == K_SAH) {
        p->rows = (uint16_t)rd_u16(r);
        p->cols = (uint16_t)rd_u16(r);
        p->off_a = rd_floats(r, (uint64_t)p->rows * p->cols);
        p->off_b = rd_floats(r, p->rows);
    } else if (kind == K_GRID) {
        p->rows = (uint16_t)rd_u16(r);
        p->cols = (uint16_t)rd_u16(r);
        p->interp = (uint8_t)rd_u8(r);
        if (!r->bad && p->interp > 1) { r->bad = 1; return; }
        p->off_a = rd_floats(r, p->rows);
        p->off_b = rd_floats(r, (uint64_t)p->rows * p->cols);
    } else if (kind == K_LF) {
        if (p->tag == 5 || p->tag == 7) {
            uint32_t at;
            p->name_len = (uint16_t)rd_u16(r);
            at = take(r, p->name_len);
            if (!r->bad && !utf8_ok(r->d + at, p->name_len)) { r->bad = 1; return; }
        } else {
            p->rows = (uint16_t)rd_u16(r);
            p->cols = (uint16_t)rd_u16(r);
            p->off_a = rd_floats(r, (uint64_t)p->rows * p->cols);
        }
        p->period = rd_double(r);
        p->duration = rd_double(r);
        if (p->tag == 6 || p->tag == 7) {
            p->off_x_ref = rd_optional(r, &p->nx_ref);
            p->off_u_ref = rd_optional(r, &p->nu_ref);
            if (!r->bad && p->nx_ref == 0 && p->nu_ref == 0) r->bad = 1;
        }
    }
}

static void decode_rule(reader *r, apmpc_rule *q)
{
    memset(q, 0, sizeof *q);
    q->tag = (uint8_t)rd_u8(r);
    q->deadline = INFINITY;
    if (r->bad) return;
    switch (q->tag) {
    case 1:
        q->t = rd_double(r);
        break;
    case 2:
        break;
    case 3: case 5: case 7:
        q->n = (uint16_t)rd_u16(r);
        q->off_x_ref = rd_floats(r, q->n);
        q->sigma = rd_double(r);
        q->check_period = rd_double(r);
        q->max_interval = rd_double(r);
        if (q->tag == 3) break;
        q->off_origin = rd_optional(r, &q->n_origin);
        q->deadline = rd_double(r);
        if (q->tag == 7) {
            q->epsilon = rd_double(r);
            if (!r->bad && q->epsilon == 0) r->bad = 1;
        } else if (!r->bad && q->n_origin == 0 && !isfinite(q->deadline)) {
            r->bad = 1;
        }
        break;
    case 4: case 6:
        q->rows = (uint16_t)rd_u16(r);
        q->cols = (uint16_t)rd_u16(r);
        q->off_pred = rd_floats(r, (uint64_t)q->rows * q->cols);
        q->off_W = rd_floats(r, (uint64_t)q->cols * q->cols);
        q->check_period = rd_double(r);
        q->threshold = rd_double(r);
        if (q->tag == 6) {
            q->deadline = rd_double(r);
            if (!r->bad && !isfinite(q->deadline)) r->bad = 1;
        }
        break;
    default:
        r->bad = 1;
    }
}

static int rule_is_event(const apmpc_rule *q) { return q->tag >= 3; }

/* decode the payload in ``pk``: 0 a control packet, 1 a valid state report, -1 undecodable */
static int decode_packet(apmpc_packet *pk)
{
    reader r = {pk->bytes, pk->len, 0, 0};
    unsigned kind, flags;
    if (pk->len < APMPC_WIRE_HEADER || pk->bytes[0] != 'A' || pk->bytes[1] != 'P'
        || pk->bytes[2] != APMPC_WIRE_VERSION)
        return -1;
    kind = pk->bytes[3];
    pk->seq = (uint32_t)rd_le(pk->bytes + 4, 4);
    pk->t = rd_f64(pk->bytes + 8);
    r.pos = APMPC_WIRE_HEADER;
    if (kind == 1) {
        unsigned byte = rd_u8(&r), n = rd_u16(&r);
        if (r.bad || (byte & 7u) >= 5 || (byte >> 3) >> 5) return -1;
        rd_floats(&r, n);
        return r.bad || r.pos != r.len ? -1 : 1;
    }
    if (kind != 2) return -1;
    {
        uint32_t at = take(&r, 4);
        pk->reply_to = r.bad ? 0 : (int32_t)(uint32_t)rd_le(pk->bytes + at, 4);
    }
    pk->start = rd_double(&r);
    pk->mode = (uint8_t)rd_u8(&r);
    flags = rd_u8(&r);
    if (r.bad || pk->mode > 1 || flags > 1) return -1;
    if (flags & 1) return -1;       /* a certificate (JSON): not parsed here; never sent */
    decode_plan(&r, &pk->schedule, 0);
    decode_rule(&r, &pk->rule);
    decode_plan(&r, &pk->fallback, 1);
    if (r.bad || r.pos != r.len) return -1;
    return 0;
}

/* ---- packet_problem (apmpc.loop.protocol) -------------------------------------------- */
static int plan_problem(const apmpc_packet *pk, const apmpc_plan *p)
{
    uint32_t j;
    switch (plan_kind(p->tag)) {
    case K_SAH:
        if (!(APMPC_PLANS & APMPC_PLAN_SAMPLE_AND_HOLD)) return 1;
        if (p->rows == 0 || p->cols != APMPC_M || !finite_all(pk, p->off_a, (uint64_t)p->rows * p->cols)
            || !finite_all(pk, p->off_b, p->rows))
            return 1;
        for (j = 0; j < p->rows; ++j)
            if (F(pk, p->off_b, j) <= 0) return 1;
        return 0;
    case K_GRID:
        if (!(APMPC_PLANS & APMPC_PLAN_GRID)) return 1;
        if (p->rows < 2 || p->cols != APMPC_M || !finite_all(pk, p->off_a, p->rows)
            || !finite_all(pk, p->off_b, (uint64_t)p->rows * p->cols) || F(pk, p->off_a, 0) != 0)
            return 1;
        for (j = 0; j + 1 < p->rows; ++j)
            if (F(pk, p->off_a, j + 1) - F(pk, p->off_a, j) < 0) return 1;
        return 0;
    case K_LF:
        if (!(APMPC_PLANS & APMPC_PLAN_LOCAL_FEEDBACK)) return 1;
        if (p->tag == 5 || p->tag == 7) return 1;           /* no named local controllers */
        if (p->rows != APMPC_M || p->cols != APMPC_N || !finite_all(pk, p->off_a, (uint64_t)APMPC_M * APMPC_N))
            return 1;
        if (!isnan(p->period) && !(isfinite(p->period) && p->period > 0)) return 1;
        if (!(p->duration > 0)) return 1;
        if (p->nx_ref && (p->nx_ref != APMPC_N || !finite_all(pk, p->off_x_ref, p->nx_ref))) return 1;
        if (p->nu_ref && (p->nu_ref != APMPC_M || !finite_all(pk, p->off_u_ref, p->nu_ref))) return 1;
        return 0;
    default:                                                /* HoldLast */
        return 0;
    }
}

static int rule_problem(const apmpc_packet *pk, const apmpc_rule *q)
{
    if (q->tag == 1)
        return !(APMPC_RULES & APMPC_RULE_REPORT_AT) || !isfinite(q->t);
    if (q->tag == 2)
        return !(APMPC_RULES & APMPC_RULE_NO_REPORT);
    if (!(isfinite(q->check_period) && q->check_period > 0)) return 1;
    if (!(q->deadline > -INFINITY)) return 1;
    if (q->tag == 4 || q->tag == 6) {
        if (!(APMPC_RULES & APMPC_RULE_PREDICTION_ERROR)) return 1;
        if (q->cols != APMPC_N || !finite_all(pk, q->off_pred, (uint64_t)q->rows * q->cols)
            || !finite_all(pk, q->off_W, (uint64_t)q->cols * q->cols))
            return 1;
        return 0;
    }
    if (!(APMPC_RULES & APMPC_RULE_RELATIVE_ERROR)) return 1;
    if (q->n != APMPC_N || (q->n_origin && q->n_origin != APMPC_N)) return 1;
    if (!(isfinite(q->epsilon) && q->epsilon >= 0)) return 1;
    return 0;
}

static int packet_problem(apmpc_packet *pk)
{
    if (!isfinite(pk->t) || (!isnan(pk->start) && !isfinite(pk->start)))
        return 1;
    return plan_problem(pk, &pk->schedule) || plan_problem(pk, &pk->fallback)
        || rule_problem(pk, &pk->rule);
}

/* ---- the rules (apmpc.loop.protocol.NextReport) --------------------------------------- */
static double report_time(const apmpc_rule *q, double activated_at)
{
    if (q->tag == 1) return dmax(q->t, activated_at);
    if (rule_is_event(q) && isfinite(q->deadline)) return dmax(q->deadline, activated_at);
    return INFINITY;
}

static double first_check(const apmpc_rule *q, double start, double t)
{
    double j;
    if (!rule_is_event(q)) return INFINITY;
    j = floor((t - start) / q->check_period + EPS) + 1;
    j = j > 1 ? j : 1;
    return start + j * q->check_period;
}

static int violated(const apmpc_packet *pk, double t, double start, const double *x)
{
    const apmpc_rule *q = &pk->rule;
    /* (the masks are constants: the code of a rule this node is not generated for goes) */
    if ((APMPC_RULES & APMPC_RULE_PREDICTION_ERROR) && (q->tag == 4 || q->tag == 6)) {
        double mm = rint((t - start) / q->check_period), s = 0.0;
        uint32_t m, i, k;
        double e[APMPC_N];
        if (mm >= q->rows || mm < 1) return 1;
        m = (uint32_t)mm;
        for (i = 0; i < APMPC_N; ++i)
            e[i] = x[i] - F(pk, q->off_pred, (m - 1) * APMPC_N + i);
        for (i = 0; i < APMPC_N; ++i) {
            double row = 0.0;       /* (e @ W)[i] */
            for (k = 0; k < APMPC_N; ++k)
                row += e[k] * F(pk, q->off_W, k * APMPC_N + i);
            s += row * e[i];
        }
        return sqrt(s > 0.0 ? s : 0.0) >= q->threshold;
    }
    if (!(APMPC_RULES & APMPC_RULE_RELATIVE_ERROR) || t - start >= q->max_interval - 1e-12)
        return 1;
    {
        double radius = 0.0, dist = 0.0;
        int i;
        for (i = 0; i < APMPC_N; ++i) {
            double ref = F(pk, q->off_x_ref, i);
            double rad = q->n_origin ? ref - F(pk, q->off_origin, i) : ref;
            double e = x[i] - ref;
            radius += rad * rad;
            dist += e * e;
        }
        return sqrt(dist) > q->sigma * sqrt(radius) + q->epsilon;
    }
}

/* ---- the node (apmpc.loop.plant_node.PlantNode) --------------------------------------- */
static apmpc_packet *active(apmpc_node *nd) { return nd->active < 0 ? NULL : &nd->slots[nd->active]; }

static void set_hold(apmpc_source *s, const double *u, double end)
{
    s->kind = 2;
    memcpy(s->u, u, sizeof s->u);
    s->end = end;
}

static void feedback_u(const apmpc_packet *pk, const apmpc_plan *p, const double *x, double *u)
{
    int i, k;
    double e[APMPC_N];
    for (k = 0; k < APMPC_N; ++k)
        e[k] = p->nx_ref ? x[k] - F(pk, p->off_x_ref, k) : x[k];
    for (i = 0; i < APMPC_M; ++i) {
        double s = 0.0;
        for (k = 0; k < APMPC_N; ++k)
            s += F(pk, p->off_a, i * APMPC_N + k) * e[k];
        u[i] = p->nu_ref ? F(pk, p->off_u_ref, i) + s : s;
    }
}

/* the source of a schedule or fallback starting at ``start``, ending at ``end``, activated
 * at ``t`` (PlantNode._source_of) */
static void source_of(apmpc_node *nd, int slot, const apmpc_plan *p, double start, double end,
                      double t)
{
    apmpc_source *s = &nd->source;
    const apmpc_packet *pk = &nd->slots[slot];
    int kind = plan_kind(p->tag);
    memset(s, 0, sizeof *s);
    s->end = end;
    if (kind == K_SAH || kind == K_GRID) {
        s->kind = 0;
        s->slot = (int8_t)slot;
        s->plan = p;
        s->index = 0;
        s->piece_t = start;
        if (kind == K_SAH) {        /* skip the pieces that end by t (the others are ahead) */
            while (s->index < p->rows && s->piece_t + F(pk, p->off_b, s->index) <= t + EPS) {
                s->piece_t = s->piece_t + F(pk, p->off_b, s->index);
                ++s->index;
            }
        }
        (void)t;
        return;
    }
    if (kind == K_LF) {
        s->kind = 1;
        s->slot = (int8_t)slot;
        s->plan = p;
        s->period = !isnan(p->period) ? p->period : APMPC_SAMPLE_PERIOD;
        s->next_tick = t;
        s->has_held = 0;
        return;
    }
    set_hold(s, nd->last_u, end);
}

/* the grid piece j of a GridTrajectory source: 1 if it is not empty */
static int grid_piece(const apmpc_packet *pk, const apmpc_plan *p, double start, uint32_t j,
                      double *ta, double *tb)
{
    *ta = start + F(pk, p->off_a, j);
    *tb = start + F(pk, p->off_a, j + 1);
    return *tb > *ta;
}

static void note_fallback(apmpc_node *nd, double t)
{
    if (nd->has_fallback_since && t > nd->fallback_since + EPS)
        nd->faults |= APMPC_FAULT_FALLBACK;
}

static void activate(apmpc_node *nd, int slot, double t)
{
    apmpc_packet *pk = &nd->slots[slot];
    if (t > pk->start + EPS)
        nd->faults |= APMPC_FAULT_LATE_PACKET;
    note_fallback(nd, t);
    nd->has_fallback_since = 0;
    nd->pending = -1;
    nd->active = (int8_t)slot;
    nd->activated_at = t;
    nd->reported = 0;
    nd->in_fallback = 0;
    source_of(nd, slot, &pk->schedule, pk->start, pk->start + pk->length, t);
    nd->next_check = first_check(&pk->rule, pk->start, t);
}

static void start_fallback(apmpc_node *nd, double t)
{
    apmpc_packet *pk = active(nd);
    double length = plan_kind(pk->fallback.tag) == K_LF ? pk->fallback.duration : INFINITY;
    if (!nd->has_fallback_since) {
        nd->has_fallback_since = 1;
        nd->fallback_since = t;
    }
    nd->in_fallback = 1;
    source_of(nd, nd->active, &pk->fallback, t, t + length, t);
}

/* PlantNode.receive: 1 applied (or pending), 0 stale */
static int receive(apmpc_node *nd, int slot, double t)
{
    apmpc_packet *pk = &nd->slots[slot];
    int32_t newest = -1;
    if (nd->active >= 0 && nd->slots[nd->active].reply_to > newest)
        newest = nd->slots[nd->active].reply_to;
    if (nd->pending >= 0 && nd->slots[nd->pending].reply_to > newest)
        newest = nd->slots[nd->pending].reply_to;
    if (pk->reply_to <= newest) {
        nd->ledger.packets_stale++;
        nd->faults |= APMPC_FAULT_STALE_PACKET;
        return 0;
    }
    if (nd->awaiting && (int64_t)pk->reply_to >= (int64_t)nd->awaiting_seq)
        nd->awaiting = 0;
    if (pk->start > t + EPS)
        nd->pending = (int8_t)slot;
    else
        activate(nd, slot, t);
    return 1;
}

static void make_report(apmpc_node *nd, double t, const double *x, int reason)
{
    apmpc_report *rep;
    note_fallback(nd, t);
    if (reason == APMPC_RETRY)
        nd->faults |= APMPC_FAULT_RETRY;
    rep = &nd->queue[(nd->queue_head + nd->queued) % APMPC_QUEUE];
    if (nd->queued < APMPC_QUEUE)
        nd->queued++;
    else                                        /* full: the oldest is overwritten */
        nd->queue_head = (uint8_t)((nd->queue_head + 1) % APMPC_QUEUE);
    rep->seq = nd->seq;
    rep->t = t;
    rep->reason = (uint8_t)reason;
    rep->faults = nd->faults;
    memcpy(rep->x, x, sizeof rep->x);
    nd->faults = APMPC_STANDING_FAULTS;
    if (nd->has_fallback_since)
        nd->fallback_since = t;
    nd->retry_wait = reason == APMPC_RETRY
        ? dmin(nd->retry_wait * APMPC_BACKOFF, APMPC_MAX_BACKOFF * APMPC_TIMEOUT) : APMPC_TIMEOUT;
    nd->last_report = nd->seq;
    nd->awaiting = 1;
    nd->awaiting_seq = nd->seq;
    nd->seq++;
    nd->last_report_t = t;
    nd->reported = 1;
    nd->next_check = INFINITY;
}

/* PlantNode._due_report: 1 if a report was made */
static int due_report(apmpc_node *nd, double t, const double *x)
{
    apmpc_packet *pk = active(nd);
    if (pk && !nd->reported) {
        if (t >= report_time(&pk->rule, nd->activated_at) - EPS) {
            make_report(nd, t, x, APMPC_SCHEDULED);
            return 1;
        }
        if (t >= nd->next_check - EPS) {
            if (violated(pk, t, pk->start, x)) {
                make_report(nd, t, x, APMPC_EVENT);
                return 1;
            }
            nd->ledger.measurements++;
            nd->next_check += pk->rule.check_period;
        }
        if (pk->rule.tag != 2 && !nd->in_fallback && t >= nd->source.end - EPS) {
            make_report(nd, t, x, APMPC_SCHEDULE_END);
            return 1;
        }
    }
    if (nd->awaiting && t >= nd->last_report_t + nd->retry_wait - EPS) {
        nd->ledger.report_retries++;
        make_report(nd, t, x, APMPC_RETRY);
        return 1;
    }
    return 0;
}

static void clip(double *u)
{
#if APMPC_HAS_INPUT_BOX
    static const double lo[APMPC_M] = APMPC_U_MIN, hi[APMPC_M] = APMPC_U_MAX;
    int i;
    for (i = 0; i < APMPC_M; ++i) {    /* np.clip: min(max(u, lo), hi) */
        double v = u[i] < lo[i] ? lo[i] : u[i];
        u[i] = v > hi[i] ? hi[i] : v;
    }
#else
    (void)u;
#endif
}

/* PlantNode.act: 1 if a report was made */
static int act(apmpc_node *nd, double t, const double *x)
{
    int report, measured;
    apmpc_source *src = &nd->source;
    if (nd->pending >= 0 && t >= nd->slots[nd->pending].start - EPS)
        activate(nd, nd->pending, t);
    report = due_report(nd, t, x);
    measured = fabs(t - nd->last_report_t) <= EPS;
    if (t >= src->end - EPS) {
        if (nd->active >= 0)
            start_fallback(nd, t);
        else
            set_hold(src, nd->last_u, INFINITY);
    }
    if (src->kind == 1 && !isnan(src->period) && t >= src->next_tick - EPS) {
        feedback_u(&nd->slots[src->slot], src->plan, x, src->held);
        clip(src->held);
        src->has_held = 1;
        src->next_tick = t + src->period;
        if (!measured)
            nd->ledger.measurements++;
    }
    return report;
}

/* PlantNode.law: the law from t on (into nd->law) and until when it holds */
static double plan_law(apmpc_node *nd, double t)
{
    apmpc_source *src = &nd->source;
    apmpc_law *law = &nd->law;
    law->kind = 0;
    if (src->kind == 0) {
        const apmpc_packet *pk = &nd->slots[src->slot];
        const apmpc_plan *p = src->plan;
        int i;
        if (plan_kind(p->tag) == K_SAH) {
            while (src->index < p->rows && src->piece_t + F(pk, p->off_b, src->index) <= t + EPS) {
                src->piece_t = src->piece_t + F(pk, p->off_b, src->index);
                ++src->index;
            }
            if (src->index < p->rows) {
                for (i = 0; i < APMPC_M; ++i)
                    law->u[i] = F(pk, p->off_a, src->index * APMPC_M + i);
                return src->piece_t + F(pk, p->off_b, src->index);
            }
        } else if (APMPC_PLANS & APMPC_PLAN_GRID) {
            double start = pk->start, ta, tb;
            while (src->index + 1 < p->rows
                   && (!grid_piece(pk, p, start, src->index, &ta, &tb) || tb <= t + EPS))
                ++src->index;
            if (src->index + 1 < p->rows) {
                uint32_t j = src->index;
                grid_piece(pk, p, start, j, &ta, &tb);
                for (i = 0; i < APMPC_M; ++i)
                    law->u[i] = F(pk, p->off_b, j * APMPC_M + i);
                if (p->interp == 0) {
                    law->kind = 1;
                    law->t0 = ta;
                    for (i = 0; i < APMPC_M; ++i)
                        law->slope[i] = (F(pk, p->off_b, (j + 1) * APMPC_M + i) - law->u[i]) / (tb - ta);
                }
                return tb;
            }
        }
        memcpy(law->u, nd->last_u, sizeof law->u);
        return src->end;
    }
    if (src->kind == 1) {
        if (isnan(src->period)) {
            const apmpc_packet *pk = &nd->slots[src->slot];
            const apmpc_plan *p = src->plan;
            int i;
            law->kind = 2;
            for (i = 0; i < APMPC_M * APMPC_N; ++i)
                law->K[i] = F(pk, p->off_a, i);
            law->has_x_ref = p->nx_ref != 0;
            law->has_u_ref = p->nu_ref != 0;
            for (i = 0; i < APMPC_N && p->nx_ref; ++i)
                law->x_ref[i] = F(pk, p->off_x_ref, i);
            for (i = 0; i < APMPC_M && p->nu_ref; ++i)
                law->u_ref[i] = F(pk, p->off_u_ref, i);
            return src->end;
        }
        memcpy(law->u, src->has_held ? src->held : nd->last_u, sizeof law->u);
        return dmin(src->next_tick, src->end);
    }
    memcpy(law->u, src->u, sizeof law->u);
    return src->end;
}

static void law_value(const apmpc_law *law, double t, const double *x, double *u)
{
    int i, k;
    if (law->kind == 0) {
        memcpy(u, law->u, sizeof law->u);
    } else if (law->kind == 1) {
        for (i = 0; i < APMPC_M; ++i)
            u[i] = law->u[i] + law->slope[i] * (t - law->t0);
    } else {
        double e[APMPC_N];
        for (k = 0; k < APMPC_N; ++k)
            e[k] = law->has_x_ref ? x[k] - law->x_ref[k] : x[k];
        for (i = 0; i < APMPC_M; ++i) {
            double s = 0.0;
            for (k = 0; k < APMPC_N; ++k)
                s += law->K[i * APMPC_N + k] * e[k];
            u[i] = law->has_u_ref ? law->u_ref[i] + s : s;
        }
    }
}

/* PlantNode.next_action */
static double next_action(apmpc_node *nd)
{
    double t = dmin(nd->next_check, nd->source.end);
    apmpc_packet *pk = active(nd);
    if (nd->pending >= 0)
        t = dmin(t, nd->slots[nd->pending].start);
    if (nd->source.kind == 1 && !isnan(nd->source.period))
        t = dmin(t, nd->source.next_tick);
    if (pk && !nd->reported)
        t = dmin(t, report_time(&pk->rule, nd->activated_at));
    if (nd->awaiting && isfinite(APMPC_TIMEOUT))
        t = dmin(t, nd->last_report_t + nd->retry_wait);
    return t;
}

/* ---- the envelope (apmpc.net.secure.Opener) ------------------------------------------ */
static int accept_window(apmpc_node *nd, uint64_t session, uint64_t seq, double sent_at)
{
    apmpc_window *w = NULL, *oldest = NULL;
    int j;
    for (j = 0; j < APMPC_MAX_SESSIONS; ++j)
        if (nd->windows[j].live && nd->windows[j].session == session)
            w = &nd->windows[j];
    if (w == NULL) {
        if (sent_at <= nd->floor)
            return APMPC_DROP_REPLAYED;
        for (j = 0; j < APMPC_MAX_SESSIONS; ++j) {
            if (!nd->windows[j].live) { w = &nd->windows[j]; break; }
            if (!oldest || nd->windows[j].used < oldest->used) oldest = &nd->windows[j];
        }
        if (w == NULL) {                /* forget the least recently active session */
            nd->floor = dmax(nd->floor, oldest->newest);
            w = oldest;
        }
        w->live = 1;
        w->session = session;
        w->high = seq;
        w->bits = 1;
        w->newest = sent_at;
        w->used = ++nd->window_clock;
        return 0;
    }
    if (seq > w->high) {
        uint64_t shift = seq - w->high;
        w->bits = shift < REPLAY_BITS ? (w->bits << shift) | 1u : 1u;
        w->high = seq;
    } else {
        uint64_t back = w->high - seq;
        if (back >= REPLAY_BITS || (w->bits >> back & 1u))
            return APMPC_DROP_REPLAYED;
        w->bits |= (uint64_t)1 << back;
    }
    w->newest = dmax(w->newest, sent_at);
    w->used = ++nd->window_clock;
    return 0;
}

/* the payload of an acceptable datagram (offset and length), or a drop reason */
static int open_envelope(apmpc_node *nd, const uint8_t *buf, size_t len, double wall,
                         size_t *off, uint64_t *session_out, double *sent_out)
{
    uint64_t session, seq;
    double sent_at;
    size_t head;
    uint8_t tag[APMPC_TAG_SIZE];
    int version;
    if (len > APMPC_MAX_DATAGRAM) return APMPC_DROP_OVERSIZED;
    if (len < APMPC_ENVELOPE_HEADER + APMPC_TAG_SIZE) return APMPC_DROP_MALFORMED;
    version = buf[2];
    if (buf[0] != 'A' || buf[1] != 'N' || (version != 1 && version != 2))
        return APMPC_DROP_MALFORMED;
    if (version == 1) {
        head = APMPC_ENVELOPE_HEADER;
        session = rd_le(buf + 4, 8);
        seq = rd_le(buf + 12, 8);
        sent_at = rd_f64(buf + 20);
        if (nd->has_plant_id) return APMPC_DROP_UNKNOWN_PLANT;
    } else {
        head = APMPC_ENVELOPE_HEADER_PLANT;
        if (len < APMPC_ENVELOPE_HEADER_PLANT + APMPC_TAG_SIZE || buf[3])
            return APMPC_DROP_MALFORMED;
        if (!nd->has_plant_id || rd_le(buf + 4, 8) != nd->plant_id)
            return APMPC_DROP_UNKNOWN_PLANT;
        session = rd_le(buf + 12, 8);
        seq = rd_le(buf + 20, 8);
        sent_at = rd_f64(buf + 28);
    }
    apmpc_hmac_sha256(&nd->key, buf, len - APMPC_TAG_SIZE, tag);
    if (!apmpc_tag_equal(tag, buf + len - APMPC_TAG_SIZE, APMPC_TAG_SIZE))
        return APMPC_DROP_UNAUTHENTICATED;
    if (!(fabs(wall - sent_at) <= APMPC_WINDOW)) return APMPC_DROP_OUT_OF_WINDOW;
    if (sent_at < nd->not_before) return APMPC_DROP_OUT_OF_WINDOW;
    *off = head;
    *session_out = session;
    *sent_out = sent_at;
    return accept_window(nd, session, seq, sent_at);
}

/* ---- the estimator (apmpc.loop.sensing.ObservedDrive, apmpc.numerics.estimation) ------- */
#if APMPC_ESTIMATOR
/* C = A B (q x q, row-major, stride q) */
static void mat_mul(double *c, const double *a, const double *b, int q)
{
    int i, j, k;
    for (i = 0; i < q; ++i)
        for (j = 0; j < q; ++j) {
            double s = 0.0;
            for (k = 0; k < q; ++k)
                s += a[i * q + k] * b[k * q + j];
            c[i * q + j] = s;
        }
}

/* solve A X = B in place (A: q x q, overwritten by its LU factors; B: q x r, by X), partial
 * pivoting as LAPACK's dgesv */
static void lu_solve(double *a, double *b, int q, int r)
{
    int i, j, k;
    for (k = 0; k < q; ++k) {
        int piv = k;
        for (i = k + 1; i < q; ++i)
            if (fabs(a[i * q + k]) > fabs(a[piv * q + k]))
                piv = i;
        if (piv != k) {
            for (j = 0; j < q; ++j) { double v = a[k * q + j]; a[k * q + j] = a[piv * q + j]; a[piv * q + j] = v; }
            for (j = 0; j < r; ++j) { double v = b[k * r + j]; b[k * r + j] = b[piv * r + j]; b[piv * r + j] = v; }
        }
        for (i = k + 1; i < q; ++i) {
            double f = a[i * q + k] / a[k * q + k];
            a[i * q + k] = f;
            for (j = k + 1; j < q; ++j)
                a[i * q + j] -= f * a[k * q + j];
            for (j = 0; j < r; ++j)
                b[i * r + j] -= f * b[k * r + j];
        }
    }
    for (k = q - 1; k >= 0; --k)
        for (j = 0; j < r; ++j) {
            double s = b[k * r + j];
            for (i = k + 1; i < q; ++i)
                s -= a[k * q + i] * b[i * r + j];
            b[k * r + j] = s / a[k * q + k];
        }
}

/* e^{F} of the q x q matrix in w[0] (overwritten), into the returned buffer: scaling and
 * squaring with the [13/13] Pade approximant (Higham 2005) -- apmpc.numerics.node_arithmetic.
 * node_expm, operation for operation (the estimator's arithmetic below is that module's
 * "node's arithmetic": the same IEEE operations in the same order, so the same bits) */
static double *expm(double w[7][APMPC_LIFT * APMPC_LIFT], int q)
{
    static const double b[14] = {
        64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
        129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
        40840800.0, 960960.0, 16380.0, 182.0, 1.0};
    double *A = w[0], *A2 = w[1], *A4 = w[2], *A6 = w[3], *T = w[4], *U = w[5], *V = w[6];
    double norm = 0.0, scale = 1.0;
    int i, j, s = 0, qq = q * q;
    for (j = 0; j < q; ++j) {            /* the 1-norm: the largest column sum */
        double c = 0.0;
        for (i = 0; i < q; ++i)
            c += fabs(A[i * q + j]);
        norm = dmax(norm, c);
    }
    while (norm * scale > 5.371920351148152) {
        scale *= 0.5;
        ++s;
    }
    for (i = 0; i < qq; ++i)
        A[i] *= scale;
    mat_mul(A2, A, A, q);
    mat_mul(A4, A2, A2, q);
    mat_mul(A6, A4, A2, q);
    for (i = 0; i < qq; ++i) {
        T[i] = b[13] * A6[i] + b[11] * A4[i] + b[9] * A2[i];
        V[i] = b[12] * A6[i] + b[10] * A4[i] + b[8] * A2[i];
    }
    mat_mul(U, A6, T, q);
    mat_mul(T, A6, V, q);
    for (i = 0; i < qq; ++i) {
        int diag = i % (q + 1) == 0;
        U[i] += b[7] * A6[i] + b[5] * A4[i] + b[3] * A2[i] + (diag ? b[1] : 0.0);
        V[i] = T[i] + b[6] * A6[i] + b[4] * A4[i] + b[2] * A2[i] + (diag ? b[0] : 0.0);
    }
    mat_mul(T, A, U, q);                 /* U = A (...) */
    for (i = 0; i < qq; ++i) {
        A2[i] = V[i] - T[i];             /* (V - U) R = V + U */
        A4[i] = V[i] + T[i];
    }
    lu_solve(A2, A4, q, q);
    for (; s > 0; --s) {                 /* R^(2^s) */
        mat_mul(A6, A4, A4, q);
        T = A4; A4 = A6; A6 = T;
    }
    return A4;
}

#if APMPC_ESTIMATOR == APMPC_EST_EKF
/* x^ from est_t to t under the law planned last: ceil(APMPC_EKF_STEPS tau / h) classical
 * Runge-Kutta steps of x' = f(x, u(est_t) + s (t' - est_t)) (s: a ramp's slope, else 0),
 * apmpc_ekf_step of apmpc_ekf.c (ExtendedKalmanFilter.predict: the CasADi Function this C
 * is generated from) */
static void propagate(apmpc_node *nd, double t)
{
    const apmpc_law *law = &nd->law;
    double tau = t - nd->est_t, u0[APMPC_M], u[APMPC_M], s[APMPC_M], x[APMPC_N], dt;
    double w[APMPC_EKF_SZ_W];
    long long int iw[APMPC_EKF_SZ_IW];
    const double *arg[APMPC_EKF_SZ_ARG];
    double *res[APMPC_EKF_SZ_RES];
    int steps = (int)dmax(1.0, ceil(APMPC_EKF_STEPS * tau / APMPC_SAMPLE_PERIOD - 1e-6)), i, k;
    law_value(law, nd->est_t, nd->x_hat, u0);
    for (k = 0; k < APMPC_M; ++k)
        s[k] = law->kind == 1 ? law->slope[k] : 0.0;
    dt = tau / steps;
    arg[0] = x;
    arg[1] = u;
    arg[2] = s;
    arg[3] = &dt;
    res[0] = nd->x_hat;
    for (i = 0; i < steps; ++i) {
        memcpy(x, nd->x_hat, sizeof x);
        for (k = 0; k < APMPC_M; ++k)
            u[k] = u0[k] + s[k] * (i * dt);
        apmpc_ekf_step(arg, res, iw, w, 0);
    }
}

/* the EKF's F = e^{A h} and W_h = int_0^h e^{A r} W e^{A' r} dr at its last estimate, A =
 * df/dx (x^_{j-1}, u_{j-1}) of apmpc_ekf_jac: Van Loan's e^{[[-A, W], [0, A']] h}
 * (apmpc.numerics.discretization.van_loan; F is its lower right block transposed) */
static void transition(apmpc_node *nd, double *Ah, double *Wh)
{
    static const double W[APMPC_N * APMPC_N] = APMPC_EST_W;
    const double h = APMPC_SAMPLE_PERIOD;
    double A[APMPC_N * APMPC_N], w[APMPC_EKF_SZ_W], *E, *M = nd->work[0];
    long long int iw[APMPC_EKF_SZ_IW];
    const double *arg[APMPC_EKF_SZ_ARG];
    double *res[APMPC_EKF_SZ_RES];
    int i, j, k, n = APMPC_N, q = 2 * APMPC_N;
    arg[0] = nd->x_last;
    arg[1] = nd->u_last;
    res[0] = A;                          /* column-major: A[i + j n] = df_i/dx_j */
    apmpc_ekf_jac(arg, res, iw, w, 0);
    memset(M, 0, sizeof nd->work[0]);
    for (i = 0; i < n; ++i)
        for (j = 0; j < n; ++j) {
            M[i * q + j] = -A[i + j * n] * h;
            M[i * q + n + j] = W[i * n + j] * h;
            M[(n + i) * q + n + j] = A[j + i * n] * h;
        }
    E = expm(nd->work, q);
    for (i = 0; i < n; ++i)              /* G = Phi' E_12, Phi = e^{A' h} */
        for (j = 0; j < n; ++j) {
            double g = 0.0;
            for (k = 0; k < n; ++k)
                g += E[(n + k) * q + n + i] * E[k * q + n + j];
            Wh[i * n + j] = g;
            Ah[i * n + j] = E[(n + j) * q + n + i];
        }
    for (i = 0; i < n; ++i)              /* symmetrised */
        for (j = 0; j < i; ++j)
            Wh[i * n + j] = Wh[j * n + i] = 0.5 * (Wh[i * n + j] + Wh[j * n + i]);
}
#else
/* x^ from est_t to t under the law planned last: exactly, z(t) = e^{F (t - est_t)} z (the
 * plant and its input generator, apmpc.loop.propagation.LinearPropagator, w = 0) */
static void propagate(apmpc_node *nd, double t)
{
    static const double A[APMPC_N * APMPC_N] = APMPC_EST_A, B[APMPC_N * APMPC_M] = APMPC_EST_B;
    const apmpc_law *law = &nd->law;
    double tau = t - nd->est_t, z[APMPC_LIFT], *E, *F = nd->work[0];
    int ramp = law->kind == 1, q = APMPC_N + (ramp ? 2 : 1) * APMPC_M, i, k;
    memset(F, 0, sizeof nd->work[0]);
    for (i = 0; i < APMPC_N; ++i) {
        for (k = 0; k < APMPC_N; ++k)
            F[i * q + k] = A[i * APMPC_N + k] * tau;
        for (k = 0; k < APMPC_M; ++k)
            F[i * q + APMPC_N + k] = B[i * APMPC_M + k] * tau;
    }
    memcpy(z, nd->x_hat, sizeof nd->x_hat);
    law_value(law, nd->est_t, nd->x_hat, z + APMPC_N);
    if (ramp)
        for (k = 0; k < APMPC_M; ++k) {
            F[(APMPC_N + k) * q + APMPC_N + APMPC_M + k] = tau;
            z[APMPC_N + APMPC_M + k] = law->slope[k];
        }
    E = expm(nd->work, q);
    for (i = 0; i < APMPC_N; ++i) {
        double s = 0.0;
        for (k = 0; k < q; ++k)
            s += E[i * q + k] * z[k];
        nd->x_hat[i] = s;
    }
}
#endif

/* Estimator.correct at sample j: x^ = x^- + L (y - C x^- - D u) */
static void correct(apmpc_node *nd, const double *y, const double *u)
{
    static const double C[APMPC_P * APMPC_N] = APMPC_EST_C;
#if APMPC_EST_HAS_D
    static const double D[APMPC_P * APMPC_M] = APMPC_EST_D;
#endif
    double innov[APMPC_P];
    int i, k;
#if APMPC_ESTIMATOR >= APMPC_EST_KALMAN
#if APMPC_ESTIMATOR == APMPC_EST_KALMAN
    static const double Ah[APMPC_N * APMPC_N] = APMPC_EST_A_H, Wh[APMPC_N * APMPC_N] = APMPC_EST_W_H;
#else
    double Ah[APMPC_N * APMPC_N], Wh[APMPC_N * APMPC_N];
#endif
    static const double Vn[APMPC_P * APMPC_P] = APMPC_EST_V;
    double Pp[APMPC_N * APMPC_N], T[APMPC_N * APMPC_N], S[APMPC_P * APMPC_P];
    double CP[APMPC_P * APMPC_N], L[APMPC_N * APMPC_P], G[APMPC_N * APMPC_N];
    int j;
    if (nd->est_first) {                 /* P^-_0 = P0 */
        nd->est_first = 0;
        memcpy(Pp, nd->P, sizeof Pp);
    } else {                             /* P^-_j = A_h P A_h' + W_h */
#if APMPC_ESTIMATOR == APMPC_EST_EKF
        transition(nd, Ah, Wh);
#endif
        for (i = 0; i < APMPC_N; ++i)
            for (j = 0; j < APMPC_N; ++j) {
                double s = 0.0;
                for (k = 0; k < APMPC_N; ++k)
                    s += Ah[i * APMPC_N + k] * nd->P[k * APMPC_N + j];
                T[i * APMPC_N + j] = s;
            }
        for (i = 0; i < APMPC_N; ++i)
            for (j = 0; j < APMPC_N; ++j) {
                double s = 0.0;
                for (k = 0; k < APMPC_N; ++k)
                    s += T[i * APMPC_N + k] * Ah[j * APMPC_N + k];
                Pp[i * APMPC_N + j] = s + Wh[i * APMPC_N + j];
            }
    }
    for (i = 0; i < APMPC_P; ++i)        /* C P^- */
        for (j = 0; j < APMPC_N; ++j) {
            double s = 0.0;
            for (k = 0; k < APMPC_N; ++k)
                s += C[i * APMPC_N + k] * Pp[k * APMPC_N + j];
            CP[i * APMPC_N + j] = s;
        }
    for (i = 0; i < APMPC_P; ++i)        /* S = C P^- C' + V */
        for (j = 0; j < APMPC_P; ++j) {
            double s = 0.0;
            for (k = 0; k < APMPC_N; ++k)
                s += CP[i * APMPC_N + k] * C[j * APMPC_N + k];
            S[i * APMPC_P + j] = s + Vn[i * APMPC_P + j];
        }
    lu_solve(S, CP, APMPC_P, APMPC_N);   /* L' = S^{-1} C P^- */
    for (i = 0; i < APMPC_N; ++i)
        for (j = 0; j < APMPC_P; ++j)
            L[i * APMPC_P + j] = CP[j * APMPC_N + i];
    for (i = 0; i < APMPC_N; ++i)        /* G = I - L C */
        for (j = 0; j < APMPC_N; ++j) {
            double s = 0.0;
            for (k = 0; k < APMPC_P; ++k)
                s += L[i * APMPC_P + k] * C[k * APMPC_N + j];
            G[i * APMPC_N + j] = (i == j ? 1.0 : 0.0) - s;
        }
    for (i = 0; i < APMPC_N; ++i)        /* P = G P^- G' + L V L' (Joseph form) */
        for (j = 0; j < APMPC_N; ++j) {
            double s = 0.0;
            for (k = 0; k < APMPC_N; ++k)
                s += G[i * APMPC_N + k] * Pp[k * APMPC_N + j];
            T[i * APMPC_N + j] = s;
        }
    for (i = 0; i < APMPC_N; ++i)
        for (j = 0; j < APMPC_N; ++j) {
            double s = 0.0, r = 0.0;
            int l;
            for (k = 0; k < APMPC_N; ++k)
                s += T[i * APMPC_N + k] * G[j * APMPC_N + k];
            for (k = 0; k < APMPC_P; ++k) {
                double lv = 0.0;
                for (l = 0; l < APMPC_P; ++l)
                    lv += L[i * APMPC_P + l] * Vn[l * APMPC_P + k];
                r += lv * L[j * APMPC_P + k];
            }
            nd->P[i * APMPC_N + j] = s + r;
        }
#else
    static const double L[APMPC_N * APMPC_P] = APMPC_EST_GAIN;
#endif
    for (i = 0; i < APMPC_P; ++i) {      /* y - (C x^- + D u) */
        double s = 0.0;
        for (k = 0; k < APMPC_N; ++k)
            s += C[i * APMPC_N + k] * nd->x_hat[k];
#if APMPC_EST_HAS_D
        {
            double d = 0.0;
            for (k = 0; k < APMPC_M; ++k)
                d += D[i * APMPC_M + k] * u[k];
            s += d;
        }
#else
        (void)u;
#endif
        innov[i] = y[i] - s;
    }
    for (i = 0; i < APMPC_N; ++i) {
        double s = 0.0;
        for (k = 0; k < APMPC_P; ++k)
            s += L[i * APMPC_P + k] * innov[k];
        nd->x_hat[i] += s;
    }
#if APMPC_ESTIMATOR == APMPC_EST_EKF
    memcpy(nd->x_last, nd->x_hat, sizeof nd->x_last);
    memcpy(nd->u_last, u, sizeof nd->u_last);
#endif
    nd->ledger.sensor_samples++;
}

/* ObservedDrive.advance: x^ predicted to t and, at a sensor instant t_j = j h, corrected */
static const double *estimate(apmpc_node *nd, double t, const double *y)
{
    double u[APMPC_M];
    if (!nd->est_started) {              /* sample 0 corrects the prior x^-_0, u = 0 */
        nd->est_started = 1;
        nd->est_t = t;
        memset(u, 0, sizeof u);
        correct(nd, y, u);
        return nd->x_hat;
    }
    if (t <= nd->est_t + EPS)
        return nd->x_hat;
    if (nd->has_law)
        propagate(nd, t);
    nd->est_t = t;
    if (fabs(t - (nd->sample + 1) * APMPC_SAMPLE_PERIOD) <= EPS * dmax(1.0, t)) {
        nd->sample++;
        if (nd->has_law)
            law_value(&nd->law, t, nd->x_hat, u);
        else
            memset(u, 0, sizeof u);
        correct(nd, y, u);
    }
    return nd->x_hat;
}
#endif

/* ---- the interface -------------------------------------------------------------------- */
void node_init(apmpc_node *nd, const uint8_t *key, size_t key_len, int has_plant_id,
               uint64_t plant_id, uint64_t session, double wall)
{
    memset(nd, 0, sizeof *nd);
    apmpc_hmac_prepare(&nd->key, key, key_len);
    nd->has_plant_id = (uint8_t)(has_plant_id != 0);
    nd->plant_id = plant_id;
    nd->session = session;
    nd->not_before = wall - APMPC_MAX_SKEW;
    nd->floor = -INFINITY;
    nd->active = nd->pending = -1;
    nd->source.kind = 2;
    nd->source.end = INFINITY;
    nd->in_fallback = 1;
    nd->reported = 1;
    nd->activated_at = -INFINITY;
    nd->next_check = INFINITY;
    nd->last_report_t = -INFINITY;
    nd->retry_wait = APMPC_TIMEOUT;
    nd->last_report = -1;
    nd->faults = APMPC_STANDING_FAULTS;
#if APMPC_ESTIMATOR
    {
        static const double x_hat0[APMPC_N] = APMPC_EST_X0;
        memcpy(nd->x_hat, x_hat0, sizeof nd->x_hat);
    }
    nd->est_first = 1;
#if APMPC_ESTIMATOR >= APMPC_EST_KALMAN
    {
        static const double P0[APMPC_N * APMPC_N] = APMPC_EST_P0;
        memcpy(nd->P, P0, sizeof nd->P);
    }
#endif
#endif
}

int node_on_datagram(apmpc_node *nd, const uint8_t *buf, size_t len, double t, double wall)
{
    size_t off = 0;
    uint64_t session = 0;
    double sent_at = NAN;
    int rc = open_envelope(nd, buf, len, wall, &off, &session, &sent_at), slot, kind;
    apmpc_packet *pk;
    if (rc == 0) {
        for (slot = 0; slot < 3 && (slot == nd->active || slot == nd->pending); ++slot)
            ;
        pk = &nd->slots[slot];
        if (len - off - APMPC_TAG_SIZE > APMPC_MAX_PAYLOAD) {
            rc = APMPC_DROP_OVERSIZED;         /* larger than this node's packet buffer */
        } else {
            pk->len = (uint32_t)(len - off - APMPC_TAG_SIZE);
            memcpy(pk->bytes, buf + off, pk->len);
            kind = decode_packet(pk);
            if (kind < 0)
                rc = APMPC_DROP_UNDECODABLE;
            else if (kind == 1 || (int64_t)pk->reply_to > nd->last_report)
                rc = APMPC_DROP_UNEXPECTED;
            else if (packet_problem(pk))
                rc = APMPC_DROP_INVALID;
            else {
                pk->start = isnan(pk->start) ? pk->t : pk->start;
                pk->length = plan_kind(pk->schedule.tag) == K_SAH
                    ? np_sum(pk, pk->schedule.off_b, pk->schedule.rows)
                    : plan_kind(pk->schedule.tag) == K_GRID
                    ? F(pk, pk->schedule.off_a, pk->schedule.rows - 1) : pk->schedule.duration;
                nd->received.seq = pk->seq;
                nd->received.reply_to = pk->reply_to;
                nd->received.start = pk->start;
                nd->received.end = pk->start + pk->length;
                nd->received.bytes = pk->len;
                nd->received.session = session;
                nd->received.sent_at = sent_at;
                nd->ledger.packets_received++;
                nd->ledger.bytes_down += pk->len;
                rc = receive(nd, slot, t) ? APMPC_RX_APPLIED : APMPC_RX_STALE;
            }
        }
    }
    nd->ledger.dropped[rc]++;
    return rc;
}

double node_step(apmpc_node *nd, double t, const double *measurement, double *u)
{
    int round;
    double t_law, t_next;
#if APMPC_ESTIMATOR
    const double *x = estimate(nd, t, measurement);
#else
    const double *x = measurement;
#endif
    if (nd->has_law && t > nd->prev_t + EPS)        /* PlantLoop.advance: node.applied */
        law_value(&nd->law, t, x, nd->last_u);
    nd->prev_t = t > nd->prev_t ? t : nd->prev_t;
    if (!nd->started) {                             /* PlantLoop.start: the initial report */
        nd->started = 1;
        nd->prev_t = t;
        make_report(nd, t, x, APMPC_INITIAL);
    }
    nd->fell_back = 0;
    for (round = 0; round < 100; ++round) {         /* PlantLoop.settle */
        int was_fallback = nd->in_fallback, reported = act(nd, t, x);
        if (nd->in_fallback && !was_fallback)
            nd->fell_back = 1;
        if (!reported)
            break;
    }
    t_law = plan_law(nd, t);                        /* PlantLoop.plan */
    nd->has_law = 1;
    law_value(&nd->law, t, x, u);
    t_next = dmin(t_law, next_action(nd));
#if APMPC_ESTIMATOR
    t_next = dmin(t_next, (nd->sample + 1) * APMPC_SAMPLE_PERIOD);   /* the next sample */
#endif
    return t_next > t ? t_next : t;
}

int node_poll_report(apmpc_node *nd, uint8_t *buf, size_t cap, size_t *len, double wall)
{
    const apmpc_report *rep;
    size_t head, at;
    int i;
    if (!nd->queued || cap < APMPC_REPORT_DATAGRAM)
        return 0;
    rep = &nd->queue[nd->queue_head];
    nd->queue_head = (uint8_t)((nd->queue_head + 1) % APMPC_QUEUE);
    nd->queued--;
    nd->polled = *rep;
    buf[0] = 'A';
    buf[1] = 'N';
    buf[2] = nd->has_plant_id ? 2 : 1;
    buf[3] = 0;
    if (nd->has_plant_id) {
        wr_le(buf + 4, nd->plant_id, 8);
        head = 12;
    } else {
        head = 4;
    }
    wr_le(buf + head, nd->session, 8);
    wr_le(buf + head + 8, nd->send_seq++, 8);
    wr_f64(buf + head + 16, wall);
    at = head + 24;
    buf[at] = 'A';                                  /* the wire header */
    buf[at + 1] = 'P';
    buf[at + 2] = APMPC_WIRE_VERSION;
    buf[at + 3] = 1;
    wr_le(buf + at + 4, rep->seq, 4);
    wr_f64(buf + at + 8, rep->t);
    buf[at + 16] = (uint8_t)(rep->reason | rep->faults << 3);
    wr_le(buf + at + 17, APMPC_N, 2);
    for (i = 0; i < APMPC_N; ++i)
        wr_f64(buf + at + 19 + 8 * i, rep->x[i]);
    at += APMPC_REPORT_PAYLOAD;
    apmpc_hmac_sha256(&nd->key, buf, at, buf + at);
    *len = at + APMPC_TAG_SIZE;
    nd->ledger.reports_sent++;
    nd->ledger.bytes_up += APMPC_REPORT_PAYLOAD;
    return 1;
}

void node_input(const apmpc_node *nd, double t, const double *x, double *u)
{
    law_value(&nd->law, t, x, u);
}

int node_in_fallback(const apmpc_node *nd) { return nd->in_fallback; }

const apmpc_ledger *node_ledger(const apmpc_node *nd) { return &nd->ledger; }

const double *node_state(const apmpc_node *nd)
{
#if APMPC_ESTIMATOR
    return nd->x_hat;
#else
    (void)nd;
    return NULL;                /* no estimator: the application measures the state */
#endif
}

size_t node_sizeof(void) { return sizeof(apmpc_node); }
