/* The actor network's forward pass and squashed Gaussian head for the few rows an actor steps at once
 * (one per env), compiled on first use by trend_core/native_policy.py.
 *
 * Why not BLAS: on a (4, 256) x (256, 256) product the libraries we measured (OpenBLAS, MKL, oneDNN)
 * read the weights about once per row, so 4 rows cost nearly 4 rows' memory traffic. Here each block of
 * 16 output columns is computed for 4 rows at once: the weights are read once per 4 rows, the 8
 * accumulators stay in registers, and the bias, ReLU, tanh squashing and noise are applied in the same
 * call (no numpy temporaries). GCC/Clang vector extensions keep it portable: AVX2 + FMA on x86 with
 * -march=native, two 128-bit halves elsewhere.
 *
 * Layout (prepared by the Python side): layer l's weights are (K_l, N_l) row-major, N_l padded with zero
 * columns to a multiple of 16 and K_l = N_{l-1} (the padded width of the layer before; the first layer's
 * K is the observation size); biases are padded with zeros, so padded units stay 0 through ReLU.
 */
#include <math.h>
#include <stddef.h>

typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4))); /* unaligned loads and stores */
typedef int v8i __attribute__((vector_size(32)));

#define ROWS 4
#define COLS 16
#define RELU(v) ((v) = (v8)((v8i)(v) & ((v) > zero)))

/* One row: out[n] = b[n] + sum_k x[k] w[k, n], 64 columns at a time (8 independent accumulators keep
 * the FMA units busy where 4 rows would), then 16. Each output is summed in the same order as in the
 * 4-row blocks below (from the bias, k ascending, one FMA each), so a row's result does not depend on
 * which path computed it. */
static void dense_row(const float *restrict x, int K, const float *restrict w, const float *restrict b, int N,
                      float *restrict out, int relu) {
    const v8 zero = {0};
    int n0 = 0;
    for (; n0 + 64 <= N; n0 += 64) {
        v8 a[8];
        for (int j = 0; j < 8; j++) a[j] = *(const v8u *)(b + n0 + 8 * j);
        for (int k = 0; k < K; k++) {
            const float *wk = w + (size_t)k * N + n0;
            const v8 s = zero + x[k];
            for (int j = 0; j < 8; j++) a[j] += s * *(const v8u *)(wk + 8 * j);
        }
        for (int j = 0; j < 8; j++) {
            if (relu) RELU(a[j]);
            *(v8u *)(out + n0 + 8 * j) = a[j];
        }
    }
    for (; n0 < N; n0 += COLS) {
        v8 a0 = *(const v8u *)(b + n0), a1 = *(const v8u *)(b + n0 + 8);
        for (int k = 0; k < K; k++) {
            const float *wk = w + (size_t)k * N + n0;
            const v8 s = zero + x[k];
            a0 += s * *(const v8u *)wk;
            a1 += s * *(const v8u *)(wk + 8);
        }
        if (relu) { RELU(a0); RELU(a1); }
        *(v8u *)(out + n0) = a0;
        *(v8u *)(out + n0 + 8) = a1;
    }
}

/* out[m, n] = b[n] + sum_k x[m, k] w[k, n], for m < M and n < N (a multiple of COLS): blocks of ROWS
 * rows, the last M % ROWS rows one at a time. */
static void dense(const float *restrict x, int M, int K, const float *restrict w, const float *restrict b,
                  int N, float *restrict out, int relu) {
    const v8 zero = {0};
    const int full = M - M % ROWS;
    for (int m = full; m < M; m++) dense_row(x + (size_t)m * K, K, w, b, N, out + (size_t)m * N, relu);
    for (int m0 = 0; m0 < full; m0 += ROWS) {
        const float *x0 = x + (size_t)m0 * K, *x1 = x0 + K, *x2 = x1 + K, *x3 = x2 + K;
        for (int n0 = 0; n0 < N; n0 += COLS) {
            const v8 b0 = *(const v8u *)(b + n0), b1 = *(const v8u *)(b + n0 + 8);
            v8 a00 = b0, a01 = b1, a10 = b0, a11 = b1, a20 = b0, a21 = b1, a30 = b0, a31 = b1;
            for (int k = 0; k < K; k++) {
                const float *wk = w + (size_t)k * N + n0;
                const v8 w0 = *(const v8u *)wk, w1 = *(const v8u *)(wk + 8);
                v8 s;
                s = zero + x0[k]; a00 += s * w0; a01 += s * w1;
                s = zero + x1[k]; a10 += s * w0; a11 += s * w1;
                s = zero + x2[k]; a20 += s * w0; a21 += s * w1;
                s = zero + x3[k]; a30 += s * w0; a31 += s * w1;
            }
            if (relu) {
                RELU(a00); RELU(a01); RELU(a10); RELU(a11); RELU(a20); RELU(a21); RELU(a30); RELU(a31);
            }
            float *o = out + (size_t)m0 * N + n0;
            *(v8u *)o = a00; *(v8u *)(o + 8) = a01; o += N;
            *(v8u *)o = a10; *(v8u *)(o + 8) = a11; o += N;
            *(v8u *)o = a20; *(v8u *)(o + 8) = a21; o += N;
            *(v8u *)o = a30; *(v8u *)(o + 8) = a31;
        }
    }
}

/* The network, laid out once per set of weights. */
struct trend_net {
    int L;                /* layers */
    const int *dims;      /* L + 1 widths: the observation size, then each layer's padded width */
    const float *const *w, *const *b;
    int act_dim;
    float log_std_min, log_std_max;
};

/* One row count's buffers: x (rows x obs_dim), the ping-pong hidden buffers h0, h1 (rows of the
 * widest layer) and out (rows x act_dim, or 2 act_dim for mode 0). */
struct trend_rows {
    int rows;
    float *x, *h0, *h1, *out;
};

/* Runs the layers on c->x and writes, for each of its c->rows rows, c->out[r, :] per mode:
 *   0: mu (act_dim) then log_std (act_dim), log_std squashed into [log_std_min, log_std_max];
 *   1: tanh(mu), the deterministic action;
 *   2: tanh(mu + exp(log_std) * noise[r, :]), a sampled action.
 * The head's output columns are mu = [0, act_dim), raw log_std = [act_dim, 2 act_dim). */
int trend_policy(const struct trend_net *net, const struct trend_rows *c, const float *noise, int mode) {
    const int L = net->L, act_dim = net->act_dim;
    const int *dims = net->dims;
    if (act_dim < 1 || 2 * act_dim > dims[L]) return -1;
    for (int l = 1; l <= L; l++) if (dims[l] % COLS) return -1;
    const float *h = c->x;
    float *bufs[2] = {c->h0, c->h1};
    for (int l = 0; l < L; l++) {
        dense(h, c->rows, dims[l], net->w[l], net->b[l], dims[l + 1], bufs[l & 1], l < L - 1);
        h = bufs[l & 1];
    }
    const int N = dims[L];
    const float lo = net->log_std_min, half_range = 0.5f * (net->log_std_max - net->log_std_min);
    float *out = c->out;
    for (int r = 0; r < c->rows; r++) {
        const float *mu = h + (size_t)r * N, *raw = mu + act_dim;
        if (mode == 1) {
            for (int j = 0; j < act_dim; j++) out[r * act_dim + j] = tanhf(mu[j]);
            continue;
        }
        for (int j = 0; j < act_dim; j++) {
            const float log_std = lo + half_range * (tanhf(raw[j]) + 1.0f);
            if (mode == 0) {
                out[r * 2 * act_dim + j] = mu[j];
                out[r * 2 * act_dim + act_dim + j] = log_std;
            } else {
                out[r * act_dim + j] = tanhf(mu[j] + expf(log_std) * noise[r * act_dim + j]);
            }
        }
    }
    return 0;
}
