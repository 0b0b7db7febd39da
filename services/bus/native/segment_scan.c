/* TREND: a receiver's check of packed segments (proto/trend.proto, Segment with Steps and packed
 * Physics) straight from the wire bytes, without building protobuf messages.
 *
 * For each payload this either accepts it -- the message is in the form current senders write and
 * passes every check services/bus/codec.py:decode_segment makes -- and copies its float32 block and
 * flag bytes into `out`, or says "not here" and leaves it to the Python decoder, which then gives
 * exactly the result or the error it always gave. So this file never names an error and never has to
 * agree with protobuf about a malformed message: anything unusual (an unknown or repeated field, a
 * wire type other than the schema's, a varint past 64 bits, a value that does not fit its field,
 * the earlier one-Array-per-field layout, a check that fails) goes the Python way.
 *
 * Little-endian hosts only (the wire's floats are little-endian; the loader checks). Ours; no code
 * from elsewhere.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_ARRAY_BYTES (16ull * 1024 * 1024) /* codec.MAX_ARRAY_BYTES */
#define MAX_DIM (1ull << 24)                  /* larger sizes go the Python way (no overflow here) */

struct trend_expect {
    const uint8_t *run;
    int64_t run_len;
    const uint8_t *task; /* NULL: any task */
    int64_t task_len;
    int64_t obs_dim, act_dim, seg_len; /* -1: any */
};

/* one row of uint64 per payload */
enum { R_OK, R_H, R_OD, R_AD, R_EPISODE, R_T0, R_VERSION, R_SEQ, R_END, R_ACTOR_OFF, R_ACTOR_LEN,
       R_PHYS, R_PHYS_OFF, R_PHYS_LEN, R_F32_OUT, R_FLAGS_OUT, R_TASK_OFF, R_TASK_LEN, R_COLS };

struct span {
    const uint8_t *p;
    uint64_t n;
};

static int varint(const uint8_t **p, const uint8_t *end, uint64_t *v) {
    uint64_t r = 0;
    const uint8_t *q = *p;
    for (int i = 0; i < 10; i++) {
        if (q >= end) return 0;
        uint8_t b = *q++;
        if (i == 9 && b > 1) return 0; /* past 64 bits */
        r |= (uint64_t)(b & 0x7f) << (7 * i);
        if (!(b & 0x80)) {
            *p = q;
            *v = r;
            return 1;
        }
    }
    return 0;
}

/* Reads one field of a message whose fields are all numbered below 16: its number, and its value
 * (varint) or its bytes (length-delimited). 0 for anything else or a field seen before. */
static int field(const uint8_t **p, const uint8_t *end, unsigned *seen, unsigned *num, uint64_t *v,
                 struct span *s) {
    uint64_t key;
    if (!varint(p, end, &key)) return 0;
    uint64_t f = key >> 3, wt = key & 7;
    if (f == 0 || f > 15 || (*seen >> f) & 1u) return 0;
    *seen |= 1u << f;
    *num = (unsigned)f;
    if (wt == 0) {
        s->p = NULL;
        return varint(p, end, v);
    }
    if (wt == 2) {
        uint64_t n;
        if (!varint(p, end, &n) || n > (uint64_t)(end - *p)) return 0;
        s->p = *p;
        s->n = n;
        *p += n;
        return 1;
    }
    return 0;
}

#define WANT_VARINT(max) do { if (s.p != NULL || v > (max)) return 0; } while (0)
#define WANT_BYTES() do { if (s.p == NULL) return 0; } while (0)

struct steps {
    uint64_t h, od, ad;
    struct span f32, flags;
};

static int scan_steps(struct span m, struct steps *st) {
    const uint8_t *p = m.p, *end = m.p + m.n;
    unsigned seen = 0, num;
    uint64_t v;
    struct span s;
    memset(st, 0, sizeof *st);
    while (p < end) {
        if (!field(&p, end, &seen, &num, &v, &s)) return 0;
        switch (num) {
        case 1: WANT_VARINT(0xffffffffu); st->h = v; break;
        case 2: WANT_VARINT(0xffffffffu); st->od = v; break;
        case 3: WANT_VARINT(0xffffffffu); st->ad = v; break;
        case 4: WANT_BYTES(); st->f32 = s; break;
        case 5: WANT_BYTES(); st->flags = s; break;
        default: return 0;
        }
    }
    return 1;
}

struct physics {
    uint64_t nq, nv, nm, nb, ns;
    struct span f64;
};

static int scan_physics(struct span m, struct physics *ph) {
    const uint8_t *p = m.p, *end = m.p + m.n;
    unsigned seen = 0, num;
    uint64_t v;
    struct span s;
    memset(ph, 0, sizeof *ph);
    while (p < end) {
        if (!field(&p, end, &seen, &num, &v, &s)) return 0;
        switch (num) {
        case 7: WANT_VARINT(0xffffffffu); ph->nq = v; break;
        case 8: WANT_VARINT(0xffffffffu); ph->nv = v; break;
        case 9: WANT_VARINT(0xffffffffu); ph->nm = v; break;
        case 10: WANT_VARINT(0xffffffffu); ph->nb = v; break;
        case 11: WANT_VARINT(0xffffffffu); ph->ns = v; break;
        case 12: WANT_BYTES(); ph->f64 = s; break;
        default: return 0; /* 1-6: earlier senders' physics */
        }
    }
    return 1;
}

/* Branch-free loops over unaligned little-endian words: the compiler vectorises them. */
static int finite32(const uint8_t *p, uint64_t n) {
    uint32_t bad = 0;
    for (uint64_t i = 0; i < n; i++) {
        uint32_t u;
        memcpy(&u, p + 4 * i, 4);
        bad |= (u & 0x7f800000u) == 0x7f800000u;
    }
    return !bad;
}

static int finite64(const uint8_t *p, uint64_t n) {
    uint32_t bad = 0;
    for (uint64_t i = 0; i < n; i++) {
        uint64_t u;
        memcpy(&u, p + 8 * i, 8);
        bad |= (u & 0x7ff0000000000000ull) == 0x7ff0000000000000ull;
    }
    return !bad;
}

/* |a| <= 1 + 1e-6 for every action, as the Python check has it: for a float32 that is |a| <= 1 + 2^-20,
 * the largest float32 not above 1 + 1e-6 (values already known finite). */
static int in_unit_box(const uint8_t *p, uint64_t n) {
    uint32_t bad = 0;
    for (uint64_t i = 0; i < n; i++) {
        float a;
        memcpy(&a, p + 4 * i, 4);
        bad |= fabsf(a) > 1.0f + 0x1p-20f;
    }
    return !bad;
}

static int same(struct span s, const uint8_t *want, int64_t len) {
    return s.n == (uint64_t)len && (len == 0 || memcmp(s.p, want, (size_t)len) == 0);
}

/* 1 and the row filled (the float32 block copied to f32 + *used32 values, the flags to flags + *used_fl)
 * if the payload is accepted, else 0. */
static int scan_one(const uint8_t *buf, uint64_t len, const struct trend_expect *e, uint64_t *row, float *f32_out,
                    uint64_t cap32, uint64_t *used32, uint8_t *flags_out, uint64_t cap_fl, uint64_t *used_fl) {
    const uint8_t *p = buf, *end = buf + len;
    unsigned seen = 0, num;
    uint64_t v, episode = 0, t0 = 0, version = 0, seq = 0, ep_end = 0;
    struct span s, run = {buf, 0}, actor = {buf, 0}, task = {buf, 0}, steps_m = {0}, phys_m = {0};
    while (p < end) {
        if (!field(&p, end, &seen, &num, &v, &s)) return 0;
        switch (num) {
        case 1: WANT_BYTES(); run = s; break;
        case 2: WANT_BYTES(); actor = s; break;
        case 3: WANT_VARINT(UINT64_MAX); episode = v; break;
        case 4: WANT_VARINT(0xffffffffu); t0 = v; break;
        case 5: WANT_VARINT(UINT64_MAX); version = v; break;
        case 6: WANT_BYTES(); task = s; break;
        case 12: WANT_BYTES(); phys_m = s; break;
        case 13: WANT_VARINT(1); ep_end = v; break;
        case 14: WANT_VARINT(UINT64_MAX); seq = v; break;
        case 15: WANT_BYTES(); steps_m = s; break;
        default: return 0; /* 7-11: earlier senders' steps; anything unknown */
        }
    }
    if (!same(run, e->run, e->run_len) || (e->task != NULL && !same(task, e->task, e->task_len)) || actor.n == 0
        || steps_m.p == NULL)
        return 0;
    struct steps st;
    if (!scan_steps(steps_m, &st)) return 0;
    uint64_t h = st.h, od = st.od, ad = st.ad;
    if (h == 0 || h > MAX_DIM || od > MAX_DIM || ad > MAX_DIM || (e->seg_len >= 0 && h != (uint64_t)e->seg_len)
        || (e->obs_dim >= 0 && od != (uint64_t)e->obs_dim) || (e->act_dim >= 0 && ad != (uint64_t)e->act_dim))
        return 0;
    uint64_t n_obs = (h + 1) * od, n_act = h * ad, n32 = n_obs + n_act + h;
    if (4 * n32 > MAX_ARRAY_BYTES || st.f32.n != 4 * n32 || st.flags.n != 2 * h) return 0;
    const uint8_t *f32 = st.f32.p, *flags = st.flags.p;
    for (uint64_t i = 0; i < 2 * h; i++)
        if (flags[i] > 1) return 0;
    if (!finite32(f32, n32) || !in_unit_box(f32 + 4 * n_obs, n_act)) return 0;
    if (phys_m.p != NULL) {
        struct physics ph;
        if (!scan_physics(phys_m, &ph)) return 0;
        if (ph.nq == 0 || ph.nv == 0 || ph.nq > MAX_DIM || ph.nv > MAX_DIM || ph.nm > MAX_DIM || ph.nb > MAX_DIM
            || ph.ns > MAX_DIM)
            return 0;
        uint64_t n64 = (h + 1) * (ph.nq + ph.nv + 7 * ph.nm) + 3 * (ph.nb + ph.ns);
        if (8 * n64 > MAX_ARRAY_BYTES || ph.f64.n != 8 * n64 || !finite64(ph.f64.p, n64)) return 0;
    }
    if (*used32 + n32 > cap32 || *used_fl + 2 * h > cap_fl) return 0;
    /* back to back: segments of one layout are then rows of one array */
    memcpy(f32_out + *used32, f32, 4 * n32);
    memcpy(flags_out + *used_fl, flags, 2 * h);
    row[R_H] = h;
    row[R_OD] = od;
    row[R_AD] = ad;
    row[R_EPISODE] = episode;
    row[R_T0] = t0;
    row[R_VERSION] = version;
    row[R_SEQ] = seq;
    row[R_END] = ep_end;
    row[R_ACTOR_OFF] = (uint64_t)(actor.p - buf);
    row[R_ACTOR_LEN] = actor.n;
    row[R_PHYS] = phys_m.p != NULL;
    row[R_PHYS_OFF] = phys_m.p != NULL ? (uint64_t)(phys_m.p - buf) : 0;
    row[R_PHYS_LEN] = phys_m.n;
    row[R_F32_OUT] = *used32;
    row[R_FLAGS_OUT] = *used_fl;
    row[R_TASK_OFF] = (uint64_t)(task.p - buf);
    row[R_TASK_LEN] = task.n;
    *used32 += n32;
    *used_fl += 2 * h;
    return 1;
}

/* Scans n payloads; rows is n x R_COLS, its R_OK column 1 where accepted; f32_out holds cap32 floats,
 * flags_out cap_fl bytes. Returns the columns per row (the caller checks it against its own layout). */
int trend_scan_segments(int64_t n, const uint8_t *const *bufs, const int64_t *lens, const struct trend_expect *e,
                        uint64_t *rows, float *f32_out, int64_t cap32, uint8_t *flags_out, int64_t cap_fl) {
    uint64_t used32 = 0, used_fl = 0;
    for (int64_t i = 0; i < n; i++) {
        uint64_t *row = rows + i * R_COLS;
        memset(row, 0, R_COLS * sizeof *row);
        row[R_OK] = lens[i] >= 0 && scan_one(bufs[i], (uint64_t)lens[i], e, row, f32_out, (uint64_t)cap32, &used32,
                                             flags_out, (uint64_t)cap_fl, &used_fl);
    }
    return R_COLS;
}
