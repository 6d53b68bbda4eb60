/* BCQ's latent-grid candidates in float32: the actions xi(s, D(s, z)) of ConditionalVAE.decode
 * followed by BCQPerturbation.forward, for k latent points per state, in one call.
 *
 * The decoder is first(s, z) = W0 s + W1 z + b0, ReLU, a hidden Linear, ReLU, a head Linear and
 * tanh; the perturbation is first(s, a) = P0 s + P1 a + c0, an activation (tanh or ReLU), hidden
 * Linears each followed by it, an output Linear, tanh, then clamp(a + scale * delta, -max, max).
 * Each state's parts (W0 s + b0, P0 s + c0) are computed once per state.
 *
 * Every product sums its inputs in increasing index order, one float32 accumulator per output
 * and candidate, and leaves out the inputs that are zero for every candidate of a block of 16
 * (ReLUs off): exact where the weights are finite (fma(0, w, acc) = acc), so a candidate's
 * action depends on its state and latent point only, never on the other candidates of the
 * call. The sums run in another order than PyTorch's, so the actions can differ from the eager
 * path's in their last bits; the filter's infeasibility proofs bound the float32 networks in
 * any summation order (Higham's gamma bound) and tanh within ELEMENTWISE_ULPS, and this tanh is
 * within 2 ulps (cpf_tanh_float, checked over every float32 against float64 tanh).
 *
 * Layout: activations are feature-major ([width][m], m candidates padded to CB), in chunks of
 * CHUNK candidates so that the buffers stay in the cache. A call's candidates are split into
 * parts on threads (parallel_parts.c) at multiples of CB: the blocks are those of one part,
 * so the actions do not depend on the number of threads. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "parallel_parts.h"

typedef float F8 __attribute__((vector_size(32)));

#define CB 16      /* candidates per block of accumulators */
#define CHUNK 512  /* candidates per chunk (a multiple of CB) */
#define PART_CANDIDATES 16 /* the fewest candidates of a call's part on a thread of its own */

/* tanh of 8 floats, in float32: |x| < 0.5625 by x + x^3 P(x^2) (P of degree 4, fitted to
 * tanh on that interval: relative error 2.8e-9 with its float coefficients), below 9.1 as
 * (1 - e) / (1 + e) with e = exp(-2|x|) (a Cody-Waite reduction and a degree-7 Taylor
 * polynomial, 2^n by integer operations), and 1 from 9.1 on (tanh(9.1) rounds to 1). The sign
 * is x's (tanh(-0) = -0) and NaN stays NaN. Checked against float64 tanh rounded to float32
 * over all 2^32 float32 values: at most 2 ulps (6 values at 2, 33 million at 1), within the
 * infeasibility proofs' ELEMENTWISE_ULPS. `in` and `out` may be the same: the 8 inputs are
 * read into registers before any write. */
typedef int32_t I8 __attribute__((vector_size(32)));

static inline F8 select8(I8 mask, F8 yes, F8 no) { /* mask lanes: -1 or 0 */
    I8 y, n;
    memcpy(&y, &yes, sizeof y);
    memcpy(&n, &no, sizeof n);
    I8 v = (mask & y) | (~mask & n);
    F8 out;
    memcpy(&out, &v, sizeof out);
    return out;
}

static inline F8 splat8(float x) { return (F8){x, x, x, x, x, x, x, x}; }

static inline void tanh8(const float *in, float *out) {
    F8 x;
    memcpy(&x, in, sizeof x);
    I8 xb;
    memcpy(&xb, &x, sizeof xb);
    const I8 sign = xb & (I8){INT32_MIN, INT32_MIN, INT32_MIN, INT32_MIN,
                              INT32_MIN, INT32_MIN, INT32_MIN, INT32_MIN};
    const I8 ab = xb & ~sign;
    F8 a; /* |x|; NaN stays NaN */
    memcpy(&a, &ab, sizeof a);
    const F8 s = a * a;
    F8 p = s * -0.006169444881379604f + 0.020999180153012276f;
    p = p * s + -0.05383512005209923f;
    p = p * s + 0.1333242654800415f;
    p = p * s + -0.3333331346511841f;
    const F8 small = a + (a * s) * p;
    const I8 below_cap = a < splat8(9.1f); /* false for NaN */
    const F8 t = -2.0f * select8(below_cap, a, splat8(9.1f));
    const float SHIFT = 12582912.0f; /* 1.5 * 2^23: n = round(t log2 e) in the low bits */
    const F8 shifted = t * 1.44269504088896341f + SHIFT;
    const F8 n = shifted - SHIFT;
    F8 r = n * -0.693359375f + t; /* ln 2 = 0.693359375 - 2.12194440e-4 */
    r = n * 2.12194440e-4f + r;
    F8 q = r * (1.0f / 5040.0f) + (1.0f / 720.0f);
    q = q * r + (1.0f / 120.0f);
    q = q * r + (1.0f / 24.0f);
    q = q * r + (1.0f / 6.0f);
    q = q * r + 0.5f;
    q = q * r + 1.0f;
    q = q * r + 1.0f;
    I8 nb, sb;
    const F8 shift = splat8(SHIFT);
    memcpy(&nb, &shifted, sizeof nb);
    memcpy(&sb, &shift, sizeof sb);
    const I8 bits = (nb - sb + 127) << 23; /* 2^n, n in [-27, -1] */
    F8 two_n;
    memcpy(&two_n, &bits, sizeof two_n);
    const F8 e = q * two_n; /* exp(t), t in [-18.2, -1.125] */
    const F8 big = (1.0f - e) / (1.0f + e);
    F8 mag = select8(a < splat8(0.5625f), small, select8(below_cap, big, splat8(1.0f)));
    mag = select8(a != a, a, mag); /* NaN */
    I8 mb;
    memcpy(&mb, &mag, sizeof mb);
    mb |= sign;
    memcpy(out, &mb, sizeof mb);
}

/* in place over n floats (n a multiple of 8) */
static void tanh_array(float *v, int64_t n) {
    for (int64_t i = 0; i < n; i += 8) tanh8(v + i, v + i);
}

/* tanh of n floats into out (any n); for the tests' reference check. */
void cpf_tanh_float(int64_t n, const float *in, float *out) {
    int64_t i = 0;
    for (; i + 8 <= n; i += 8) tanh8(in + i, out + i);
    if (i < n) {
        float a[8] = {0}, b[8];
        for (int64_t j = i; j < n; j++) a[j - i] = in[j];
        tanh8(a, b);
        for (int64_t j = i; j < n; j++) out[j] = b[j - i];
    }
}

static inline F8 load8(const float *p) {
    F8 v;
    memcpy(&v, p, sizeof v);
    return v;
}

/* Q outputs from j of one block of CB candidates at c0 (2Q accumulators of 8 lanes) */
#define OUTPUT_GROUP(Q)                                                                     \
    static inline void outputs_##Q(const float *restrict w, const float *restrict bias,     \
                                   int64_t n_in, int64_t j, const float *restrict in,       \
                                   float *restrict out, int64_t m, int64_t c0, int relu,     \
                                   const int32_t *restrict list, int64_t count) {           \
        F8 acc[Q][2];                                                                       \
        for (int q = 0; q < Q; q++) acc[q][0] = acc[q][1] = (F8){0};                        \
        const float *wj = w + j * n_in;                                                     \
        for (int64_t kk = 0; kk < count; kk++) {                                            \
            const int64_t i = list[kk];                                                     \
            const float *x = in + i * m + c0;                                               \
            const F8 x0 = load8(x), x1 = load8(x + 8);                                      \
            for (int q = 0; q < Q; q++) {                                                   \
                const float a = wj[q * n_in + i];                                           \
                acc[q][0] += a * x0;                                                        \
                acc[q][1] += a * x1;                                                        \
            }                                                                               \
        }                                                                                   \
        for (int q = 0; q < Q; q++) {                                                       \
            const float b = bias ? bias[j + q] : 0.0f;                                      \
            float v[CB];                                                                    \
            memcpy(v, &acc[q][0], sizeof acc[q][0]);                                        \
            memcpy(v + 8, &acc[q][1], sizeof acc[q][1]);                                    \
            for (int c = 0; c < CB; c++) {                                                  \
                const float y = v[c] + b;                                                   \
                out[(j + q) * m + c0 + c] = !relu || y > 0.0f ? y : (y != y ? y : 0.0f);    \
            }                                                                               \
        }                                                                                   \
    }
OUTPUT_GROUP(6)
OUTPUT_GROUP(1)

/* out[j][c] = bias[j] + sum_i w[j][i] in[i][c] over the candidate blocks of m (feature-major,
 * m a multiple of CB), the inputs zero in a whole block left out when `skip`; then ReLU
 * (relu = 1, NaN kept). `list`: scratch of n_in indices. */
static void linear(const float *restrict w, const float *restrict bias, int64_t n_in,
                   int64_t n_out, const float *restrict in, float *restrict out, int64_t m,
                   int relu, int skip, int32_t *restrict list) {
    for (int64_t c0 = 0; c0 < m; c0 += CB) {
        int64_t count = 0;
        for (int64_t i = 0; i < n_in; i++) {
            const float *x = in + i * m + c0;
            int nonzero = !skip;
            for (int c = 0; c < CB && !nonzero; c++) nonzero = x[c] != 0.0f;
            if (nonzero) list[count++] = (int32_t)i;
        }
        int64_t j = 0;
        for (; j + 6 <= n_out; j += 6) outputs_6(w, bias, n_in, j, in, out, m, c0, relu, list, count);
        for (; j < n_out; j++) outputs_1(w, bias, n_in, j, in, out, m, c0, relu, list, count);
    }
}

/* 1 where the n floats are all finite (inf * 0 and NaN * 0 are NaN) */
static int all_finite(const float *restrict w, int64_t n) {
    float acc[8] = {0.0f};
    int64_t i = 0;
    for (; i + 8 <= n; i += 8)
        for (int c = 0; c < 8; c++) acc[c] += w[i + c] * 0.0f;
    for (; i < n; i++) acc[0] += w[i] * 0.0f;
    float total = 0.0f;
    for (int c = 0; c < 8; c++) total += acc[c];
    return total == 0.0f;
}

/* part[r][j] = bias[j] + sum_i w[j][i] s[r][i] (each state's part of a first layer): eight
 * partial sums over i mod 8, then their sum and the tail, a fixed order per state */
static void state_parts(const float *restrict w, const float *restrict bias, int64_t n_in,
                        int64_t n_out, const float *restrict s, int64_t R, float *restrict part) {
    for (int64_t r = 0; r < R; r++)
        for (int64_t j = 0; j < n_out; j++) {
            const float *wj = w + j * n_in, *sr = s + r * n_in;
            F8 acc8 = {0};
            int64_t i = 0;
            for (; i + 8 <= n_in; i += 8) acc8 += load8(wj + i) * load8(sr + i);
            float acc = ((acc8[0] + acc8[1]) + (acc8[2] + acc8[3])) +
                        ((acc8[4] + acc8[5]) + (acc8[6] + acc8[7]));
            for (; i < n_in; i++) acc += wj[i] * sr[i];
            part[r * n_out + j] = acc + (bias ? bias[j] : 0.0f);
        }
}

/* out[j][c] = part[rows[c]][j] + sum_l w[j][l] x[l][c] for the m candidates of a chunk
 * (rows[c]: candidate c's state; x feature-major [L][m]); ReLU or tanh after. */
static void first_layer(const float *restrict w, int64_t L, int64_t n_out,
                        const float *restrict part, const float *restrict x, float *restrict out,
                        int64_t m, int act, const int64_t *restrict rows) {
    for (int64_t j = 0; j < n_out; j++) {
        const float *wj = w + j * L;
        float *o = out + j * m;
        for (int64_t c = 0; c < m; c++) o[c] = part[rows[c] * n_out + j];
        for (int64_t l = 0; l < L; l++) {
            const float wl = wj[l];
            const float *xl = x + l * m;
            for (int64_t c = 0; c < m; c++) o[c] += wl * xl[c];
        }
        if (act == 1)
            for (int64_t c = 0; c < m; c++) o[c] = o[c] > 0.0f ? o[c] : (o[c] != o[c] ? o[c] : 0.0f);
        else if (act == 2)
            tanh_array(o, m);
    }
}

/* One call's inputs (cpf_bcq_candidate_actions), shared read-only by its parts. */
typedef struct {
    int64_t k, O, L, A, H, H2, G, num_hidden, width, last;
    const float *z, *dec_w1, *dec_hidden, *dec_hidden_b, *dec_head, *dec_head_b, *per_p1;
    const int64_t *per_widths;
    const float *const *per_w, *const *per_b;
    const float *per_out, *per_out_b, *dec_part, *per_part;
    int per_relu, dec_skip, per_skip;
    float scale, max_action;
    float *actions;
} CandidateCall;

/* The candidates [begin, end) of the flat R * k (begin a multiple of CB: the blocks of 16
 * are those of a call in one part), in chunks of CHUNK with their own scratch. */
static int candidate_part(void *context, int64_t begin, int64_t end) {
    const CandidateCall *cc = context;
    const int64_t k = cc->k, L = cc->L, A = cc->A, H = cc->H, G = cc->G, width = cc->width;
    const int64_t size = end - begin < CHUNK ? (end - begin + CB - 1) / CB * CB : CHUNK;
    float *buf = malloc(sizeof(float) * (size_t)(3 * width * size + 2 * A * size));
    int32_t *list = malloc(sizeof(int32_t) * (size_t)width);
    int64_t *rows = malloc(sizeof(int64_t) * (size_t)size);
    if (!buf || !list || !rows) {
        free(buf);
        free(list);
        free(rows);
        return -1;
    }
    float *x = buf, *h = x + width * size, *g = h + width * size, *a = g + width * size;
    float *d = a + A * size;
    for (int64_t first = begin; first < end; first += CHUNK) {
        const int64_t count = end - first < CHUNK ? end - first : CHUNK;
        const int64_t m = (count + CB - 1) / CB * CB;
        for (int64_t l = 0; l < L; l++) /* the latent points, feature-major, zero padding */
            for (int64_t c = 0; c < m; c++)
                x[l * m + c] = c < count ? cc->z[(first + c) * L + l] : 0.0f;
        for (int64_t c = 0; c < m; c++) rows[c] = (first + (c < count ? c : 0)) / k; /* states */
        first_layer(cc->dec_w1, L, H, cc->dec_part, x, h, m, 1, rows);
        linear(cc->dec_hidden, cc->dec_hidden_b, H, cc->H2, h, g, m, 1, cc->dec_skip, list);
        linear(cc->dec_head, cc->dec_head_b, cc->H2, A, g, a, m, 0, 0, list);
        tanh_array(a, A * m); /* the decoded actions D(s, z) */
        first_layer(cc->per_p1, A, G, cc->per_part, a, h, m, cc->per_relu ? 1 : 2, rows);
        float *in = h, *out = g;
        int64_t n_in = G;
        for (int64_t i = 0; i < cc->num_hidden; i++) {
            const int64_t w_i = cc->per_widths[i];
            linear(cc->per_w[i], cc->per_b[i], n_in, w_i, in, out, m, cc->per_relu, cc->per_skip,
                   list);
            if (!cc->per_relu) tanh_array(out, w_i * m);
            float *t = in;
            in = out;
            out = t;
            n_in = w_i;
        }
        linear(cc->per_out, cc->per_out_b, cc->last, A, in, d, m, 0, 0, list);
        tanh_array(d, A * m);
        for (int64_t c = 0; c < count; c++)
            for (int64_t l = 0; l < A; l++) {
                const float v = a[l * m + c] + cc->scale * d[l * m + c];
                cc->actions[(first + c) * A + l] = v < -cc->max_action ? -cc->max_action
                                                   : (v > cc->max_action ? cc->max_action : v);
            }
    }
    free(buf);
    free(list);
    free(rows);
    return 0;
}

/* The actions [R, k, A] of latent points z [R, k, L] at states s [R, O] (see the top). dec_*:
 * the decoder (w0 [H, O], w1 [H, L], b0 [H], hidden [H2, H] + bias, head [A, H2] + bias);
 * per_*: the perturbation (p0 [G, O], p1 [G, A], c0 [G], num_hidden layers of widths
 * per_widths with weights and biases, output [A, G_last] + bias), per_relu: ReLU hidden units
 * instead of tanh; scale = phi * max_action. A hidden layer's products leave out zero inputs
 * only where its weights are all finite (checked at every call). The candidates are split
 * into at most `threads` parts of at least PART_CANDIDATES (cpf_run_parts; the same actions
 * for any number). Returns 0, or -1 when out of memory. */
int cpf_bcq_candidate_actions(int64_t R, int64_t k, int64_t O, int64_t L, int64_t A,
                              const float *s, const float *z, int64_t H, const float *dec_w0,
                              const float *dec_w1, const float *dec_b0, int64_t H2,
                              const float *dec_hidden, const float *dec_hidden_b,
                              const float *dec_head, const float *dec_head_b, int64_t G,
                              const float *per_p0, const float *per_p1, const float *per_c0,
                              int64_t num_hidden, const int64_t *per_widths,
                              const float *const *per_w, const float *const *per_b,
                              const float *per_out, const float *per_out_b, int per_relu,
                              float scale, float max_action, int64_t threads, float *actions) {
    int64_t width = H > H2 ? H : H2;
    if (G > width) width = G;
    int64_t last = G;
    for (int64_t i = 0; i < num_hidden; i++) {
        if (per_widths[i] > width) width = per_widths[i];
        last = per_widths[i];
    }
    if (A > width) width = A;
    if (L > width) width = L;
    float *dec_part = malloc(sizeof(float) * (size_t)(R * H + R * G));
    if (!dec_part) return -1;
    float *per_part = dec_part + R * H;
    int per_skip = 1;
    for (int64_t i = 0, n_in = G; i < num_hidden; n_in = per_widths[i], i++)
        per_skip = per_skip && all_finite(per_w[i], per_widths[i] * n_in);
    state_parts(dec_w0, dec_b0, O, H, s, R, dec_part);
    state_parts(per_p0, per_c0, O, G, s, R, per_part);
    const CandidateCall call = {
        k, O, L, A, H, H2, G, num_hidden, width, last, z, dec_w1, dec_hidden, dec_hidden_b,
        dec_head, dec_head_b, per_p1, per_widths, per_w, per_b, per_out, per_out_b, dec_part,
        per_part, per_relu, all_finite(dec_hidden, H2 * H), per_skip, scale, max_action, actions};
    const int status = cpf_run_parts(threads, R * k, PART_CANDIDATES, CB, candidate_part,
                                     (void *)&call);
    free(dec_part);
    return status;
}
