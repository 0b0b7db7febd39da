/* TREND: an actor's segment written straight to its wire bytes (proto/trend.proto: Segment with
 * Steps and packed Physics), from the recorder's own arrays, without building a protobuf message.
 *
 * The output is byte for byte what services/bus/codec.py:encode_segment(...).SerializeToString()
 * gives for the same segment (tests/test_segment_write.py holds it to that): fields in number order,
 * proto3 defaults (0, "", false) left out, the Steps and Physics sub-messages always written (the
 * Python encoder assigns their fields, which marks them present). So a receiver cannot tell the
 * two apart and nothing about the wire changes.
 *
 * The physics comes as the recorder keeps it: one row per step of qpos | qvel | mocap_pos |
 * mocap_quat side by side (MuJoCo's mj_getState), `state_stride` doubles apart; the wire wants each
 * field as its own block over the steps, so each row is cut into four pieces here (the copies the
 * Python path made with numpy slicing and a join).
 *
 * Little-endian hosts only (the wire's floats are little-endian; the loader checks). Ours; no code
 * from elsewhere.
 */
#include <stdint.h>
#include <string.h>

struct trend_segment_src {
    const uint8_t *run, *actor, *task; /* UTF-8, already checked by Python's str.encode */
    int64_t run_len, actor_len, task_len;
    uint64_t episode, t0, policy_version, seq, episode_end;
    int64_t h, od, ad;  /* steps, obs and action sizes */
    const float *obs;   /* (h + 1, od) C order */
    const float *act;   /* (h, ad) */
    const float *rew;   /* (h,) */
    const uint8_t *succ; /* (h,) bytes 0/1 */
    const uint8_t *term; /* (h,) bytes 0/1, or NULL: all false */
    const double *state; /* (h + 1) rows state_stride apart, or NULL: no physics */
    int64_t state_stride, nq, nv, nmocap;
    const double *body, *site; /* (nbody, 3), (nsite, 3) */
    int64_t nbody, nsite;
};

static uint64_t varint_size(uint64_t v) {
    uint64_t n = 1;
    while (v >= 0x80) {
        v >>= 7;
        n++;
    }
    return n;
}

static uint8_t *put_varint(uint8_t *p, uint64_t v) {
    while (v >= 0x80) {
        *p++ = (uint8_t)(v | 0x80);
        v >>= 7;
    }
    *p++ = (uint8_t)v;
    return p;
}

/* A varint field (wire type 0); left out when 0, as proto3 does. */
static uint64_t uint_size(unsigned num, uint64_t v) { return v ? varint_size(num << 3) + varint_size(v) : 0; }
static uint8_t *put_uint(uint8_t *p, unsigned num, uint64_t v) {
    return v ? put_varint(put_varint(p, num << 3), v) : p;
}

/* A length-delimited field (wire type 2) of n bytes; `always`: written even when empty (sub-messages). */
static uint64_t len_size(unsigned num, uint64_t n, int always) {
    return (n || always) ? varint_size((num << 3) | 2) + varint_size(n) + n : 0;
}
static uint8_t *put_len(uint8_t *p, unsigned num, uint64_t n) { return put_varint(put_varint(p, (num << 3) | 2), n); }

static uint8_t *put_bytes(uint8_t *p, unsigned num, const void *src, uint64_t n) {
    if (!n) return p;
    p = put_len(p, num, n);
    memcpy(p, src, n);
    return p + n;
}

/* Writes the segment into out[0, cap) and returns its size; or, when cap is too small, minus the size
 * it needs (nothing written); or 0 where a value does not fit its field (a uint32 above 2^32 - 1, a
 * negative size): the Python encoder then raises its own error. */
int64_t trend_write_segment(const struct trend_segment_src *s, uint8_t *out, int64_t cap) {
    if (s->h < 0 || s->od < 0 || s->ad < 0 || s->nq < 0 || s->nv < 0 || s->nmocap < 0 || s->nbody < 0 ||
        s->nsite < 0)
        return 0;
    if ((uint64_t)s->h > UINT32_MAX || (uint64_t)s->od > UINT32_MAX || (uint64_t)s->ad > UINT32_MAX ||
        s->t0 > UINT32_MAX || (uint64_t)s->nq > UINT32_MAX || (uint64_t)s->nv > UINT32_MAX ||
        (uint64_t)s->nmocap > UINT32_MAX || (uint64_t)s->nbody > UINT32_MAX || (uint64_t)s->nsite > UINT32_MAX)
        return 0;
    const uint64_t h = (uint64_t)s->h, rows = h + 1;
    const uint64_t n_obs = rows * (uint64_t)s->od, n_act = h * (uint64_t)s->ad;
    const uint64_t f32_bytes = 4 * (n_obs + n_act + h), flag_bytes = 2 * h;
    const uint64_t steps_size = uint_size(1, h) + uint_size(2, (uint64_t)s->od) + uint_size(3, (uint64_t)s->ad) +
                                len_size(4, f32_bytes, 0) + len_size(5, flag_bytes, 0);
    const uint64_t nq = (uint64_t)s->nq, nv = (uint64_t)s->nv, nm = (uint64_t)s->nmocap;
    const uint64_t f64_bytes = 8 * (rows * (nq + nv + 7 * nm) + 3 * (uint64_t)(s->nbody + s->nsite));
    uint64_t phys_size = 0;
    if (s->state)
        phys_size = uint_size(7, nq) + uint_size(8, nv) + uint_size(9, nm) + uint_size(10, (uint64_t)s->nbody) +
                    uint_size(11, (uint64_t)s->nsite) + len_size(12, f64_bytes, 0);
    const uint64_t size = len_size(1, (uint64_t)s->run_len, 0) + len_size(2, (uint64_t)s->actor_len, 0) +
                          uint_size(3, s->episode) + uint_size(4, s->t0) + uint_size(5, s->policy_version) +
                          len_size(6, (uint64_t)s->task_len, 0) + (s->state ? len_size(12, phys_size, 1) : 0) +
                          uint_size(13, s->episode_end ? 1 : 0) + uint_size(14, s->seq) + len_size(15, steps_size, 1);
    if (size > (uint64_t)INT64_MAX) return 0;
    if ((int64_t)size > cap) return -(int64_t)size;

    uint8_t *p = out;
    p = put_bytes(p, 1, s->run, (uint64_t)s->run_len);
    p = put_bytes(p, 2, s->actor, (uint64_t)s->actor_len);
    p = put_uint(p, 3, s->episode);
    p = put_uint(p, 4, s->t0);
    p = put_uint(p, 5, s->policy_version);
    p = put_bytes(p, 6, s->task, (uint64_t)s->task_len);
    if (s->state) {
        p = put_len(p, 12, phys_size);
        p = put_uint(p, 7, nq);
        p = put_uint(p, 8, nv);
        p = put_uint(p, 9, nm);
        p = put_uint(p, 10, (uint64_t)s->nbody);
        p = put_uint(p, 11, (uint64_t)s->nsite);
        if (f64_bytes) {
            p = put_len(p, 12, f64_bytes);
            /* each field's block over the steps: the row's piece at its offset, row after row */
            const uint64_t offs[4] = {0, nq, nq + nv, nq + nv + 3 * nm}, widths[4] = {nq, nv, 3 * nm, 4 * nm};
            for (int f = 0; f < 4; f++) {
                const uint64_t w = 8 * widths[f];
                for (uint64_t t = 0; t < rows; t++, p += w) memcpy(p, s->state + t * (uint64_t)s->state_stride + offs[f], w);
            }
            memcpy(p, s->body, 24 * (uint64_t)s->nbody);
            p += 24 * (uint64_t)s->nbody;
            memcpy(p, s->site, 24 * (uint64_t)s->nsite);
            p += 24 * (uint64_t)s->nsite;
        }
    }
    p = put_uint(p, 13, s->episode_end ? 1 : 0);
    p = put_uint(p, 14, s->seq);
    p = put_len(p, 15, steps_size);
    p = put_uint(p, 1, h);
    p = put_uint(p, 2, (uint64_t)s->od);
    p = put_uint(p, 3, (uint64_t)s->ad);
    if (f32_bytes) {
        p = put_len(p, 4, f32_bytes);
        memcpy(p, s->obs, 4 * n_obs);
        p += 4 * n_obs;
        memcpy(p, s->act, 4 * n_act);
        p += 4 * n_act;
        memcpy(p, s->rew, 4 * h);
        p += 4 * h;
    }
    if (flag_bytes) {
        p = put_len(p, 5, flag_bytes);
        memcpy(p, s->succ, h);
        if (s->term) memcpy(p + h, s->term, h);
        else memset(p + h, 0, h);
        p += 2 * h;
    }
    return (int64_t)(p - out);
}
