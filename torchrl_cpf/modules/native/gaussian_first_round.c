/* The first round of CPFFilter's exact fast path on a Gaussian grid, in one native call.
 *
 * Built at first use by torchrl_cpf/modules/native_first_round.py (gcc -O3 -shared) and
 * called through ctypes with raw pointers to contiguous CPU tensors; no Python or torch
 * headers, so it builds in about a second. The Python side keeps the exact semantics: every
 * row that this kernel does not decide is decided by the eager filter, continuing from this
 * round (its candidates and their decisions).
 *
 * Estimator: d(s, a) = max_h [ r tanh(f_h / r) + current_h ]  (r = inf: f_h; no residual:
 * current = 0), f = trunk(W_a a + (W_s (s - mu) / sigma + b)), trunk = ReLU, (Linear, ReLU)*,
 * Linear, all float32, in the order of operations of the PyTorch module.
 *
 * Returns 1 if every row was decided; 0 if some row was not: then every row's k candidates
 * (flat indices, in draw order or by descending mass) and their decisions are in out_draws /
 * out_safe for the eager path to continue from (DETERMINISTIC: candidates it did not need to
 * evaluate read unsafe); 2 where the grid is too small for the chunk, -1 on a non-finite
 * input (both: the eager path decides from scratch and raises the clear error); 3 when
 * DETERMINISTIC was called without the axis log masses (centre first) and some centre is
 * unsafe (the caller calls again with them). With out_swept, the rows the round leaves are
 * decided over the whole grid in the same call (decide_row, each right after its round):
 * 4 where that decided every left row (out_swept and out_infeasible say which), else 0 as
 * above with the round's outputs unchanged.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "parallel_parts.h"

typedef struct {
    int64_t obs_dim, action_dim, num_layers; /* num_layers: trunk Linear layers */
    const int64_t *widths; /* [num_layers + 1]: widths[0] = first hidden, last = heads */
    const float *obs_loc, *obs_scale, *w_state, *w_action, *b_first;
    const float *const *weights, *const *biases; /* trunk Linear layers */
    float max_change; /* inf: unbounded */
    const float *bias; /* the calibration bias (a one-element buffer) */
} Estimator;

#define BLOCK 16 /* candidates per vector of accumulators (one AVX-512 register) */
#define PART_PAIRS 128 /* the fewest candidates of a call's part on a thread of its own */

/* out[j][c] = act(b[j] + sum_i w[j][i] in[i][c]) for feature-major activations with m a
 * multiple of BLOCK: BLOCK candidates by 4 outputs of accumulators per pass over the inputs
 * (fixed trip counts, so the compiler keeps them in registers). ReLU keeps NaN. */
static void linear_layer(const float *restrict w, const float *restrict bias, int64_t width,
                         int64_t next, const float *restrict in, float *restrict out, int64_t m,
                         int relu) {
    for (int64_t c0 = 0; c0 < m; c0 += BLOCK) {
        int64_t j = 0;
        for (; j + 4 <= next; j += 4) {
            float acc[4][BLOCK] = {{0.0f}};
            const float *w0 = w + j * width, *w1 = w0 + width, *w2 = w1 + width,
                        *w3 = w2 + width;
            for (int64_t i = 0; i < width; ++i) {
                const float *restrict x = in + i * m + c0;
                const float a0 = w0[i], a1 = w1[i], a2 = w2[i], a3 = w3[i];
                for (int c = 0; c < BLOCK; ++c) {
                    acc[0][c] += a0 * x[c]; acc[1][c] += a1 * x[c];
                    acc[2][c] += a2 * x[c]; acc[3][c] += a3 * x[c];
                }
            }
            for (int q = 0; q < 4; ++q)
                for (int c = 0; c < BLOCK; ++c) {
                    const float v = acc[q][c] + bias[j + q];
                    out[(j + q) * m + c0 + c] = !relu || v > 0.0f ? v : (v != v ? v : 0.0f);
                }
        }
        for (; j < next; ++j) {
            float acc[BLOCK] = {0.0f};
            const float *w0 = w + j * width;
            for (int64_t i = 0; i < width; ++i) {
                const float *restrict x = in + i * m + c0;
                const float a0 = w0[i];
                for (int c = 0; c < BLOCK; ++c) acc[c] += a0 * x[c];
            }
            for (int c = 0; c < BLOCK; ++c) {
                const float v = acc[c] + bias[j];
                out[j * m + c0 + c] = !relu || v > 0.0f ? v : (v != v ? v : 0.0f);
            }
        }
    }
}

/* The state's part of the first layer, W_s (s - mu) / sigma + b, into state_part [h0]
 * (normalized [obs_dim] is scratch). */
static void state_part_of(const Estimator *e, const float *restrict observation,
                          float *restrict normalized, float *restrict state_part) {
    const int64_t O = e->obs_dim;
    for (int64_t i = 0; i < O; ++i)
        normalized[i] = (observation[i] - e->obs_loc[i]) / e->obs_scale[i];
    for (int64_t j = 0; j < e->widths[0]; ++j) {
        const float *w = e->w_state + j * O;
        float s = 0.0f;
        for (int64_t i = 0; i < O; ++i) s += w[i] * normalized[i];
        state_part[j] = s + e->b_first[j];
    }
}

/* state_part_of from W_s transposed ([obs][h0]): each unit's float32 sum over the inputs in
 * the same order, vectorised across the units. Its last bits can differ from state_part_of's
 * (which the compiler contracts into FMAs for some inputs only), as PyTorch's own differ
 * between batch sizes: decisions within float32 rounding of the threshold may differ. */
static void state_part_transposed(const Estimator *e, const float *restrict wst,
                                  const float *restrict observation, float *restrict normalized,
                                  float *restrict state_part) {
    const int64_t O = e->obs_dim, H = e->widths[0];
    for (int64_t i = 0; i < O; ++i)
        normalized[i] = (observation[i] - e->obs_loc[i]) / e->obs_scale[i];
    for (int64_t j = 0; j < H; ++j) state_part[j] = 0.0f;
    for (int64_t i = 0; i < O; ++i) {
        const float x = normalized[i];
        const float *restrict row = wst + i * H;
        for (int64_t j = 0; j < H; ++j) state_part[j] += row[j] * x;
    }
    for (int64_t j = 0; j < H; ++j) state_part[j] += e->b_first[j];
}

/* The trunk's Linear layers from layer `first` on feature-major activations ([width][m] in
 * *in, *out the other buffer; ReLU between them, none after the last). On return *in holds the
 * heads [heads][m] and *width their number. */
static void trunk_from(const Estimator *e, int64_t first, float **in, float **out,
                       int64_t *width, int64_t m) {
    for (int64_t l = first; l < e->num_layers; ++l) {
        const int64_t next = e->widths[l + 1];
        const int last = l == e->num_layers - 1;
        linear_layer(e->weights[l], e->biases[l], *width, next, *in, *out, m, !last);
        float *t = *in; *in = *out; *out = t;
        *width = next;
    }
}

/* d = max_h [r tanh(f_h / r) + current_h] of count candidates from their head values f
 * (feature-major [width][m]), d into logit [count] and d + b <= 0 into safe [count]. Returns
 * the number of safe candidates. */
static int64_t heads_decide(const Estimator *e, const float *restrict in, int64_t width,
                            int64_t m, const float *restrict current, int64_t count,
                            float *restrict logit, unsigned char *restrict safe) {
    int64_t num_safe = 0;
    const float bias = e->bias[0];
    const float r = e->max_change;
    const int bounded = isfinite(r);
    /* heads by descending current margin: with the bounded change a head's value is at most
     * fl(current + r), so once that is <= the best value so far no later head can raise the
     * maximum and their tanh is skipped (the same maximum; NaN still propagates) */
    int64_t order[width];
    for (int64_t h = 0; h < width; ++h) {
        int64_t at = h;
        const float v = current ? current[h] : 0.0f;
        while (at > 0 && (current ? current[order[at - 1]] : 0.0f) < v) {
            order[at] = order[at - 1];
            --at;
        }
        order[at] = h;
    }
    for (int64_t c = 0; c < count; ++c) {
        float d = -INFINITY;
        int nan = 0;
        int64_t q = 0;
        for (; q < width; ++q) {
            const int64_t h = order[q];
            const float cur = current ? current[h] : 0.0f;
            float f = in[h * m + c];
            if (bounded) {
                if (cur + r <= d) break;
                f = tanhf(f / r) * r;
            }
            f = f + cur;
            if (f != f) nan = 1;
            else if (f > d) d = f;
        }
        for (; q < width; ++q) /* skipped heads: only a NaN would change the maximum */
            if (in[order[q] * m + c] != in[order[q] * m + c]) nan = 1;
        if (nan) d = NAN;
        logit[c] = d;
        const float total = d + bias;
        safe[c] = total <= 0.0f; /* False for NaN: predicted unsafe */
        num_safe += safe[c];
    }
    return num_safe;
}

/* d + b <= 0 for count candidates (actions [count, A]) of one state given its state part;
 * d into logit [count]. The activations are kept feature-major ([width][m]) so that every
 * product is a scalar weight times a contiguous row of candidates (vectorised, no reductions
 * to reorder). work holds 2 * max_width * (count rounded up to BLOCK) floats. Returns the
 * number of safe candidates. */
static int64_t evaluate(const Estimator *e, const float *restrict state_part,
                        const float *restrict current, const float *restrict actions,
                        int64_t count, float *restrict logit, unsigned char *restrict safe,
                        float *work, int64_t max_width) {
    const int64_t h0 = e->widths[0], A = e->action_dim;
    const int64_t m = (count + BLOCK - 1) / BLOCK * BLOCK; /* padded: the last action repeats */
    float *in = work, *out = work + max_width * m;
    /* first layer: relu(W_a a + state_part), feature-major */
    for (int64_t j = 0; j < h0; ++j) {
        float *restrict o = in + j * m;
        for (int64_t c = 0; c < m; ++c) o[c] = 0.0f;
        for (int64_t k = 0; k < A; ++k) {
            const float w = e->w_action[j * A + k];
            for (int64_t c = 0; c < m; ++c)
                o[c] += w * actions[(c < count ? c : count - 1) * A + k];
        }
        const float sp = state_part[j];
        for (int64_t c = 0; c < m; ++c) {
            const float v = o[c] + sp;
            o[c] = v > 0.0f ? v : (v != v ? v : 0.0f); /* ReLU, NaN kept */
        }
    }
    int64_t width = h0;
    trunk_from(e, 0, &in, &out, &width, m);
    return heads_decide(e, in, width, m, current, count, logit, safe);
}

/* The per-axis indices of a row-major flat index (the last axis fastest) into index[num_axes]. */
static void axis_indices(int64_t flat, int64_t num_axes, int64_t points, int64_t *index) {
    for (int64_t d = num_axes - 1; d >= 0; --d) {
        index[d] = flat % points;
        flat /= points;
    }
}

static int64_t max_width(const Estimator *e) {
    int64_t w = e->widths[0];
    for (int64_t l = 1; l <= e->num_layers; ++l) w = e->widths[l] > w ? e->widths[l] : w;
    return w;
}

static double normal_cdf(double x) { return 0.5 * erfc(-x * M_SQRT1_2); }

/* The two edges of the last cell and their function values: adjacent cells share an edge
 * (where its two roundings agree), so each call computes only a new edge's value. The same
 * values as computing every edge (the function of the same argument), half the calls. */
typedef struct { double x[2], v[2]; } EdgeMemo;
#define EDGE_MEMO_EMPTY {{NAN, NAN}, {0.0, 0.0}}

static double memo_value(double x, const EdgeMemo *m, double (*f)(double)) {
    return x == m->x[0] ? m->v[0] : (x == m->x[1] ? m->v[1] : f(x));
}

/* f(b) and f(a) of a cell's (mirrored) edges a < b, through the memo of the last cell's. */
static void cell_edges(double a, double b, EdgeMemo *m, double (*f)(double), double *fa,
                       double *fb) {
    *fa = memo_value(a, m, f);
    *fb = memo_value(b, m, f);
    m->x[0] = a; m->v[0] = *fa; m->x[1] = b; m->v[1] = *fb;
}

/* Phi(hi) - Phi(lo), mirrored to the left tail where it is accurate (as the grid's masses);
 * m: the memo of the last cell's edges. */
static double cell_mass(double lo, double hi, EdgeMemo *m) {
    if (lo > 0.0) { double t = lo; lo = -hi; hi = -t; }
    double flo, fhi;
    cell_edges(lo, hi, m, normal_cdf, &flo, &fhi);
    return fhi - flo;
}

/* log of the grid's mass on one axis, log(1 - outside), from the two tails. */
static double inside_log_mass(const double *offsets, int64_t points, double half_step,
                              double sigma) {
    const double outside = normal_cdf((offsets[0] - half_step) / sigma)
                           + normal_cdf(-(offsets[points - 1] + half_step) / sigma);
    return log1p(-outside);
}

/* log Phi(x), accurate in the lower tail: log(Phi) from erfc down to x = -37 (erfc stays a
 * normal float64 there), the asymptotic series below (its first omitted term is below 1e-15
 * there); log1p(-Phi(-x)) above 1. */
static double log_ndtr(double x) {
    if (x > 1.0) return log1p(-normal_cdf(-x));
    if (x > -37.0) return log(normal_cdf(x));
    const double y = 1.0 / (x * x);
    const double series = 1.0 + y * (-1.0 + y * (3.0 + y * (-15.0 + y * (105.0 + y * -945.0))));
    return -0.5 * x * x - log(-x) - 0.5 * log(2.0 * M_PI) + log(series);
}

/* log(Phi(upper) - Phi(lower)) of a cell, as the grid's log_normal_cell_mass computes it:
 * cells right of zero mirrored to the left, then
 * log Phi(hi) + log(-expm1(log Phi(lo) - log Phi(hi))). */
static double log_cell_mass(double lower, double upper, EdgeMemo *m) {
    const int flip = lower > 0.0;
    const double lo = flip ? -upper : lower, hi = flip ? -lower : upper;
    double log_lo, log_hi;
    cell_edges(lo, hi, m, log_ndtr, &log_lo, &log_hi);
    return log_hi + log(-expm1(log_lo - log_hi));
}

/* Rank tuples r with prod_d (r_d + 1) <= k over the axes sorted by descending log mass: every
 * other candidate has at least k of them with a mass at least its own, so the k largest of
 * these are k largest of the grid. Inserts each into the descending list top[0..count). */
static void enumerate_top(int64_t num_axes, int64_t points, int64_t k, const double *lm,
                          const int64_t *order, int64_t *rank, double *top, int64_t *top_index,
                          int64_t *count) {
    for (int64_t d = 0; d < num_axes; ++d) rank[d] = 0;
    for (;;) {
        double value = 0.0;
        int64_t flat = 0;
        for (int64_t d = 0; d < num_axes; ++d) {
            int64_t j = order[d * points + rank[d]];
            value = d == 0 ? lm[j] : value + lm[d * points + j];
            flat = flat * points + j;
        }
        if (*count < k || value > top[k - 1]) {
            int64_t at = *count < k ? (*count)++ : k - 1;
            while (at > 0 && value > top[at - 1]) {
                top[at] = top[at - 1]; top_index[at] = top_index[at - 1]; --at;
            }
            top[at] = value; top_index[at] = flat;
        }
        /* next tuple (odometer, last axis fastest) with prod (rank + 1) <= k */
        int64_t d = num_axes - 1;
        for (; d >= 0; --d) {
            rank[d] += 1;
            int64_t product = 1;
            for (int64_t e = 0; e < num_axes; ++e) product *= rank[e] + 1;
            if (rank[d] < points && product <= k) break;
            rank[d] = 0;
        }
        if (d < 0) return;
    }
}

/* RANDOM (uniforms != NULL): k i.i.d. draws per row from the grid's base mass (each axis by
 * inverse CDF of its cells' Gaussian masses), the first predicted-safe one is the answer; also
 * the fraction of safe draws. DETERMINISTIC: the k highest masses (outer sums of the grid's
 * axis log masses, row-major), decided iff the best safe mass exceeds the k-th largest; the
 * answer is the lowest index among the safe ones of that mass. Both: alpha = 1 - grid mass.
 * The statistics are written in float32 as the filter reports them (RANDOM: the safe share of
 * the draws and that times 1 - alpha; NaN under DETERMINISTIC). With num_uniform > 0 every
 * row also evaluates the given uniform grid draws: their safe share is out_accept_rate.
 * With out_swept (and out_accept_rate), each left row is swept (the u-th left row, in row
 * order, RANDOM's draw sweep_uniforms[u]) and, once all are, merged: its decision and grid
 * statistics, num_evaluated plus the grid's candidates, out_swept set, out_infeasible where no
 * candidate is safe, with keep_action's row (the actor's action) as its action where given;
 * out_accept_rate is NaN in unswept rows without uniform draws. */
struct Sweep;
/* decide_row's buffers for a grid of n candidates, P points on each of its A axes. */
/* The current margins' columns match the network's heads (0), else the kernel declines (2):
 * an estimator whose heads setting changed after construction (the eager path names it). */
static int current_fits(const Estimator *e, const float *current, int64_t num_current) {
    return current && num_current != e->widths[e->num_layers] ? 2 : 0;
}

/* Each row's current margins [rows, num_segments]: segment h (start, size) over the safety
 * components is max_i (observation[index[i]] - threshold[i]) over its entries, a NaN spreading
 * (as the estimator's float32 index_select, subtraction and amax: the same values). */
static int current_margins(int64_t rows, int64_t obs_dim, const float *observation,
                           const int64_t *index, const float *threshold,
                           const int64_t *segments, int64_t num_segments, float *out) {
    for (int64_t h = 0; h < num_segments; ++h) /* the caller checked the segments' bounds */
        for (int64_t i = segments[2 * h]; i < segments[2 * h] + segments[2 * h + 1]; ++i)
            if (index[i] < 0 || index[i] >= obs_dim) return 2; /* PyTorch's index error */
    for (int64_t r = 0; r < rows; ++r) {
        const float *obs = observation + r * obs_dim;
        for (int64_t h = 0; h < num_segments; ++h) {
            const int64_t start = segments[2 * h], size = segments[2 * h + 1];
            float m = obs[index[start]] - threshold[start];
            for (int64_t i = start + 1; i < start + size; ++i) {
                const float v = obs[index[i]] - threshold[i];
                if (v > m || v != v) m = m != m ? m : v;
            }
            out[r * num_segments + h] = m;
        }
    }
    return 0;
}

typedef struct DecideScratch {
    double *lm, *own_mass, *line_value, *line_parts, *line_weight, *line_scale, *point_weight;
    unsigned char *row_safe;
} DecideScratch;
static struct Sweep *root_box_new(const Estimator *e, int64_t points);
static void root_box_free(struct Sweep *w);
static int root_box_applies(const struct Sweep *w);
static const float *sweep_wst(const struct Sweep *w);
static int sweep_refreshed(struct Sweep *w, const Estimator *e, int64_t points);
static int root_box_of_row(struct Sweep *w, const float *sp32, const float *row_current,
                           const float *table);
static int64_t root_box_evaluate(struct Sweep *w, const float *actions, int64_t count,
                                 unsigned char *safe);

static int root_box_pays(const struct Sweep *w);

/* A row's root box for the first round: set up at the row's first evaluation of at least
 * BLOCK candidates (state 0: not yet; 1: in use; -1: the trunk instead, where its reduced
 * network is not much cheaper than the trunk, e.g. an untrained estimator's, or its values
 * leave SWEEP_RANGE). */
typedef struct {
    struct Sweep *sweep;
    const float *table;
    int state;
    int settled; /* >= 0: the sweep's level 0 is this row's root box, so classified */
} RowRoot;

/* d + b <= 0 of count candidates: through the row's root box where it is in use, else
 * through the trunk (evaluate). */
static int64_t row_evaluate(const Estimator *e, RowRoot *root, const float *state_part,
                            const float *current, const float *actions, int64_t count,
                            float *logit, unsigned char *safe, float *work, int64_t width);
static int decide_scratch_init(DecideScratch *s, int64_t n, int64_t A, int64_t P);
static void decide_scratch_free(DecideScratch *s);
static int decide_row(struct Sweep *w, DecideScratch *s, int64_t r, const float *observation,
                      const float *current, int64_t num_current, const float *axis_actions,
                      const double *row_log_mass, const double *offsets, double half_step,
                      const float *scale, const double *uniform, int root_settled,
                      int need_mode, int64_t *out_index, float *out_action,
                      float *out_accept_rate, float *out_safe_mass, float *out_fraction);
void *cpf_sweep_new(const Estimator *e, int64_t points);
void cpf_sweep_free(void *handle);

int cpf_gaussian_first_round(
    int64_t rows, int64_t num_axes, int64_t points, int64_t k, const Estimator *e,
    const float *observation, const float *current, int64_t num_current,
    const double *offsets, double half_step, const float *loc, const float *scale,
    const double *axis_log_mass, const float *axis_actions, const double *uniforms,
    int64_t *out_index, float *out_action, float *out_fraction, float *out_safe_mass,
    float *out_alpha, int64_t *out_evaluated, int64_t *out_draws, unsigned char *out_safe,
    unsigned char *out_decided, int64_t num_uniform, const int64_t *uniform_index,
    float *out_accept_rate, struct Sweep *cached, const double *sweep_uniforms,
    const float *keep_action, unsigned char *out_swept, unsigned char *out_infeasible,
    const int64_t *current_index, const float *current_threshold,
    const int64_t *current_segments, int64_t num_segments) {
    const int64_t A = e->action_dim, width = max_width(e);
    /* the heads' current margins from the observation where the caller did not pass them */
    float *own_current = NULL;
    if (!current && num_segments > 0) {
        own_current = (float *)malloc(sizeof(float) * (size_t)(rows * num_segments));
        if (!own_current) return 2;
        if (current_margins(rows, e->obs_dim, observation, current_index, current_threshold,
                            current_segments, num_segments, own_current) != 0) {
            free(own_current);
            return 2;
        }
        current = own_current;
        num_current = num_segments;
    }
    if (current_fits(e, current, num_current) != 0) { free(own_current); return 2; }
    const int64_t most = k > num_uniform ? k : num_uniform;
    float *work = (float *)malloc(sizeof(float) * (size_t)(2 * width * ((most + BLOCK - 1) / BLOCK * BLOCK)));
    float *uniform_actions = (float *)malloc(sizeof(float) * (size_t)(num_uniform * A + 1));
    unsigned char *uniform_safe = (unsigned char *)malloc((size_t)num_uniform + 1);
    float *uniform_logit = (float *)malloc(sizeof(float) * (size_t)(num_uniform + 1));
    float *scratch = (float *)malloc(sizeof(float) * (size_t)(e->obs_dim + e->widths[0]));
    float *actions = (float *)malloc(sizeof(float) * (size_t)(k * A));
    float *logit = (float *)malloc(sizeof(float) * (size_t)k);
    unsigned char *safe = (unsigned char *)malloc((size_t)k);
    int64_t *chosen = (int64_t *)malloc(sizeof(int64_t) * (size_t)(k * num_axes));
    double *cdf = (double *)malloc(sizeof(double) * (size_t)points);
    double *top = (double *)malloc(sizeof(double) * (size_t)k);
    int64_t *top_index = (int64_t *)malloc(sizeof(int64_t) * (size_t)k);
    int64_t *order = (int64_t *)malloc(sizeof(int64_t) * (size_t)(num_axes * points));
    int64_t *rank = (int64_t *)malloc(sizeof(int64_t) * (size_t)num_axes);
    int status = 1, all_decided = 1;
    /* the caller's cached sweep state (cpf_sweep_new), else this call's own */
    struct Sweep *valid = cached && sweep_refreshed(cached, e, points) ? cached : NULL;
    struct Sweep *root = cached ? (valid && root_box_applies(valid) ? valid : NULL)
                                : root_box_new(e, points);
    if (!work || !uniform_actions || !uniform_safe || !uniform_logit || !scratch || !actions
        || !logit || !safe || !chosen || !cdf || !top || !top_index || !order || !rank)
        status = 2; /* out of memory: the eager path */
    /* the sweep of the rows the round leaves (out_swept given): each row right after its
     * round, so the round's root box serves it; merged once every left row is decided */
    int64_t n = 1;
    for (int64_t d = 0; d < num_axes; ++d) n *= points;
    int sweeping = out_swept != NULL && out_accept_rate != NULL && status == 1;
    int64_t num_left = 0;
    struct Sweep *sweeper = cached ? valid : root, *own_sweeper = NULL;
    DecideScratch decide_scratch = {0};
    int64_t *left_rows = NULL, *left_index = NULL;
    float *left_action = NULL, *left_rate = NULL, *left_mass = NULL, *left_fraction = NULL;
    for (int64_t r = 0; r < rows; ++r) out_index[r] = -1; /* where no row's round decides */
    if (sweeping) {
        for (int64_t r = 0; r < rows; ++r) { out_swept[r] = 0; out_infeasible[r] = 0; }
        if (num_uniform == 0)
            for (int64_t r = 0; r < rows; ++r) out_accept_rate[r] = NAN;
    }
    for (int64_t r = 0; r < rows && status == 1; ++r) {
        const float *obs = observation + r * e->obs_dim;
        const float *table = axis_actions + r * num_axes * points;
        for (int64_t i = 0; i < e->obs_dim; ++i)
            if (!isfinite(obs[i])) status = -1;
        for (int64_t d = 0; d < num_axes; ++d) {
            const float s = scale[r * num_axes + d];
            if (!isfinite(loc[r * num_axes + d]) || !(s > 0.0f && isfinite(s))) status = -1;
            /* scales far outside a policy's: the grid's own float64 log masses decide */
            else if (s < 1e-6f || s > 1e4f) status = 2;
        }
        if (status != 1) break;
        double inside = 0.0;
        if (uniforms) {
            for (int64_t d = 0; d < num_axes && status == 1; ++d) {
                const double sigma = (double)scale[r * num_axes + d];
                double total = 0.0;
                EdgeMemo memo = EDGE_MEMO_EMPTY;
                for (int64_t j = 0; j < points; ++j) {
                    total += cell_mass((offsets[j] - half_step) / sigma,
                                              (offsets[j] + half_step) / sigma, &memo);
                    cdf[j] = total;
                }
                if (!(total > 0.0) || !isfinite(total)) { status = -1; break; }
                inside += inside_log_mass(offsets, points, half_step, sigma);
                int64_t last = points - 1;
                while (last > 0 && cdf[last] == cdf[last - 1]) --last; /* last cell of mass */
                const double *u = uniforms + (r * num_axes + d) * k;
                for (int64_t c = 0; c < k; ++c) {
                    const double target = u[c] * total;
                    int64_t lo = 0, hi = last; /* the first j with cdf[j] > target */
                    while (lo < hi) {
                        const int64_t mid = (lo + hi) / 2;
                        if (cdf[mid] > target) hi = mid; else lo = mid + 1;
                    }
                    chosen[c * num_axes + d] = lo;
                }
            }
        } else if (!axis_log_mass) {
            /* DETERMINISTIC, centre first: the centre cell (offset 0 on every axis) has the
             * strictly largest mass of a centred Gaussian grid, so if it is safe it is the
             * answer, and no other mass is needed */
            for (int64_t d = 0; d < num_axes; ++d) {
                const double sigma = (double)scale[r * num_axes + d];
                /* beyond 1000 grid steps the centre's lead (about step^2 / 2 sigma^2 in log
                 * mass, >= 5e-7 here) could come near the masses' rounding: use them */
                if (sigma > 2000.0 * half_step) status = 3;
                inside += inside_log_mass(offsets, points, half_step, sigma);
            }
            if (status != 1) break;
            for (int64_t c = 0; c < k; ++c)
                for (int64_t d = 0; d < num_axes; ++d) chosen[c * num_axes + d] = points / 2;
        } else {
            const double *lm = axis_log_mass + r * num_axes * points;
            for (int64_t d = 0; d < num_axes && status == 1; ++d) {
                const double *row = lm + d * points;
                int64_t *o = order + d * points;
                double top_value = -INFINITY;
                for (int64_t j = 0; j < points; ++j) {
                    if (row[j] != row[j]) { status = -1; break; }
                    if (row[j] > top_value) top_value = row[j];
                    /* insertion sort by descending log mass */
                    int64_t at = j;
                    while (at > 0 && row[o[at - 1]] < row[j]) { o[at] = o[at - 1]; --at; }
                    o[at] = j;
                }
                if (status != 1 || top_value == -INFINITY) { status = -1; break; }
                double total = 0.0;
                for (int64_t j = 0; j < points; ++j) total += exp(row[j] - top_value);
                inside += top_value + log(total);
            }
            if (status != 1) break;
            int64_t count = 0;
            enumerate_top(num_axes, points, k, lm, order, rank, top, top_index, &count);
            if (count < k) { status = 2; break; } /* a grid this small: the eager path */
            for (int64_t c = 0; c < k; ++c)
                axis_indices(top_index[c], num_axes, points, chosen + c * num_axes);
        }
        if (status != 1) break;
        double alpha = -expm1(inside);
        alpha = (alpha < 0.0 ? 0.0 : (alpha > 1.0 ? 1.0 : alpha)) + 0.0;
        out_alpha[r] = (float)alpha;
        for (int64_t c = 0; c < k; ++c)
            for (int64_t d = 0; d < num_axes; ++d)
                actions[c * A + d] = table[d * points + chosen[c * num_axes + d]];
        for (int64_t c = 0; c < k; ++c) {
            int64_t flat = 0;
            for (int64_t d = 0; d < num_axes; ++d) flat = flat * points + chosen[c * num_axes + d];
            out_draws[r * k + c] = flat;
        }
        unsigned char *row_safe = out_safe + r * k;
        out_decided[r] = 0;
        const float *row_current = current ? current + r * num_current : NULL;
        if (valid || root) /* the sweep state's transposed W_s: vectorised */
            state_part_transposed(e, sweep_wst(valid ? valid : root), obs, scratch,
                                  scratch + e->obs_dim);
        else
            state_part_of(e, obs, scratch, scratch + e->obs_dim);
        const float *state_part = scratch + e->obs_dim;
        RowRoot row_root_state = {root, table, root ? 0 : -1, -1}, *row_root = &row_root_state;
        if (num_uniform > 0) { /* the accept rate's uniform draws, for every row */
            for (int64_t c = 0; c < num_uniform; ++c) {
                int64_t index[num_axes];
                axis_indices(uniform_index[r * num_uniform + c], num_axes, points, index);
                for (int64_t d = 0; d < num_axes; ++d)
                    uniform_actions[c * A + d] = table[d * points + index[d]];
            }
            const int64_t num_safe = row_evaluate(e, row_root, state_part, row_current,
                                                  uniform_actions, num_uniform, uniform_logit,
                                                  uniform_safe, work, width);
            out_accept_rate[r] = (float)((double)num_safe / (double)num_uniform);
        }
        int64_t pick = -1;
        if (uniforms) {
            const int64_t num_safe = row_evaluate(e, row_root, state_part, row_current, actions,
                                                  k, logit, row_safe, work, width);
            out_evaluated[r] = k;
            if (num_safe == 0) goto left; /* the sweep's, or the eager rounds' */
            const unsigned char *safe = row_safe;
            for (int64_t c = 0; c < k; ++c) if (safe[c]) { pick = c; break; }
            const double fraction = (double)num_safe / (double)k;
            out_fraction[r] = (float)fraction;
            out_safe_mass[r] = (float)(fraction * (1.0 - alpha));
        } else if (!axis_log_mass) {
            row_evaluate(e, row_root, state_part, row_current, actions, 1, logit, safe, work,
                         width);
            out_evaluated[r] = 1;
            if (!safe[0]) { status = 3; break; } /* the caller passes the masses and calls again */
            pick = 0;
            out_fraction[r] = NAN;
            out_safe_mass[r] = NAN;
        } else {
            /* highest masses first, BLOCK at a time: once the best safe mass so far exceeds
             * the smallest mass evaluated, no later candidate can beat it (the same answer
             * as the whole chunk, with fewer evaluations) */
            double best = -INFINITY;
            int64_t end = 0;
            while (end < k) {
                const int64_t start = end;
                end = start + BLOCK < k ? start + BLOCK : k;
                row_evaluate(e, row_root, state_part, row_current, actions + start * A,
                             end - start, logit + start, safe + start, work, width);
                for (int64_t c = start; c < end; ++c) if (safe[c] && top[c] > best) best = top[c];
                if (best > -INFINITY && best > top[end - 1]) break;
            }
            out_evaluated[r] = end;
            /* the candidates not evaluated count as unsafe: none of them can be the answer */
            for (int64_t c = 0; c < k; ++c) row_safe[c] = c < end ? safe[c] : 0;
            if (!(best > -INFINITY && best > top[end - 1])) goto left;
            for (int64_t c = 0; c < end; ++c)
                if (safe[c] && top[c] == best && (pick < 0 || top_index[c] < top_index[pick]))
                    pick = c;
            out_fraction[r] = NAN;
            out_safe_mass[r] = NAN;
        }
        out_decided[r] = 1;
        out_index[r] = out_draws[r * k + pick];
        for (int64_t d = 0; d < A; ++d) out_action[r * A + d] = actions[pick * A + d];
        continue;
    left:
        all_decided = 0;
        if (!sweeping) continue;
        if (num_left == 0) { /* the first left row: the sweep's state and buffers */
            if (!sweeper && !cached) sweeper = own_sweeper = (struct Sweep *)cpf_sweep_new(e, points);
            left_rows = (int64_t *)malloc(sizeof(int64_t) * (size_t)rows);
            left_index = (int64_t *)malloc(sizeof(int64_t) * (size_t)rows);
            left_action = (float *)malloc(sizeof(float) * (size_t)(rows * A));
            left_rate = (float *)malloc(sizeof(float) * (size_t)(3 * rows));
            left_mass = left_rate ? left_rate + rows : NULL;
            left_fraction = left_rate ? left_rate + 2 * rows : NULL;
            if (!sweeper || !left_rows || !left_index || !left_action || !left_rate
                || decide_scratch_init(&decide_scratch, n, num_axes, points) != 0) {
                sweeping = 0;
                continue;
            }
        }
        {
            const int64_t u = num_left;
            const int reuse = sweeper == root && row_root_state.settled >= 0
                              ? row_root_state.settled : -1;
            if (decide_row(sweeper, &decide_scratch, r, observation, current, num_current,
                           axis_actions,
                           axis_log_mass ? axis_log_mass + r * num_axes * points : NULL,
                           offsets, half_step, scale, uniforms ? sweep_uniforms + u : NULL,
                           reuse, keep_action == NULL, left_index + u, left_action + u * A,
                           left_rate + u,
                           left_mass + u, left_fraction + u) != 0)
                sweeping = 0; /* declined: every left row goes to the eager path */
            else
                left_rows[num_left++] = r;
        }
    }
    int swept = 0;
    if (status == 1 && !all_decided && sweeping) { /* every left row swept: merge */
        for (int64_t u = 0; u < num_left; ++u) {
            const int64_t r = left_rows[u];
            const int infeasible = left_index[u] < 0;
            const float *from = infeasible && keep_action ? keep_action + r * A
                                                          : left_action + u * A;
            out_index[r] = left_index[u];
            for (int64_t d = 0; d < A; ++d) out_action[r * A + d] = from[d];
            out_accept_rate[r] = left_rate[u];
            out_safe_mass[r] = left_mass[u];
            out_fraction[r] = left_fraction[u];
            out_evaluated[r] += n;
            out_swept[r] = 1;
            out_infeasible[r] = (unsigned char)infeasible;
            out_decided[r] = 1;
        }
        all_decided = 1;
        swept = num_left > 0;
    }
    decide_scratch_free(&decide_scratch);
    free(left_rows); free(left_index); free(left_action); free(left_rate);
    if (own_sweeper) cpf_sweep_free(own_sweeper);
    free(work); free(scratch); free(actions); free(logit); free(safe); free(chosen); free(cdf);
    free(top); free(top_index); free(order); free(rank);
    free(uniform_actions); free(uniform_safe); free(uniform_logit); free(own_current);
    if (!cached) root_box_free(root);
    if (status == 1 && !all_decided) return 0;
    return status == 1 && swept ? 4 : status;
}

/* One cpf_predicted_safe call's inputs, shared read-only by its parts. */
typedef struct {
    int64_t m, num_current;
    const Estimator *e;
    const float *observation, *current, *actions;
    unsigned char *out_safe;
} SafeCall;

/* The rows [begin, end) of a cpf_predicted_safe call, with their own scratch. */
static int predicted_safe_rows(void *context, int64_t begin, int64_t end) {
    const SafeCall *c = context;
    const Estimator *e = c->e;
    const int64_t A = e->action_dim, width = max_width(e), pass = BLOCK * 16, m = c->m;
    float *work = (float *)malloc(sizeof(float) * (size_t)(2 * width * pass));
    float *scratch = (float *)malloc(sizeof(float) * (size_t)(e->obs_dim + e->widths[0]));
    float *logit = (float *)malloc(sizeof(float) * (size_t)pass);
    int status = (!work || !scratch || !logit) ? -1 : 0;
    for (int64_t r = begin; r < end && status == 0; ++r) {
        const float *obs = c->observation + r * e->obs_dim;
        for (int64_t i = 0; i < e->obs_dim; ++i)
            if (!isfinite(obs[i])) status = -1;
        if (status) break;
        state_part_of(e, obs, scratch, scratch + e->obs_dim);
        const float *row_current = c->current ? c->current + r * c->num_current : NULL;
        for (int64_t start = 0; start < m; start += pass) {
            const int64_t count = m - start < pass ? m - start : pass;
            evaluate(e, scratch + e->obs_dim, row_current, c->actions + (r * m + start) * A,
                     count, logit, c->out_safe + r * m + start, work, width);
        }
    }
    free(work); free(scratch); free(logit);
    return status;
}

/* d + b <= 0 of m candidates per state (actions [rows, m, A]) into out_safe [rows, m]; the
 * estimator as in the first round, BLOCK * 16 candidates per pass; the rows in at most
 * `threads` parts of at least PART_PAIRS candidates (the same decisions for any number).
 * Returns 0, or -1 for a non-finite observation (the caller's eager path raises the clear
 * error). */
int cpf_predicted_safe(int64_t rows, int64_t m, const Estimator *e, const float *observation,
                       const float *current, int64_t num_current, const float *actions,
                       int64_t threads, unsigned char *out_safe) {
    if (current_fits(e, current, num_current) != 0) return 2;
    const SafeCall call = {m, num_current, e, observation, current, actions, out_safe};
    const int64_t min_rows = m > 0 ? (PART_PAIRS + m - 1) / m : 1;
    return cpf_run_parts(threads, rows, min_rows, 1, predicted_safe_rows, (void *)&call);
}

#define LANES 8 /* float64 partial sums per reduction (one AVX-512 register) */

/* The first index i of xs[0..n) (non-decreasing) where a * xs[i] + b > 0 is `want` (n if
 * none); the predicate is monotone in i for a fixed sign of a (rounding is monotone). A
 * branch-free bisection: the switch points are unpredictable. */
static int64_t first_with(double a, double b, const float *xs, int64_t n, int want) {
    const float *base = xs;
    int64_t len = n;
    while (len > 1) {
        const int64_t half = len / 2;
        base += (((a * (double)base[half - 1] + b) > 0.0) != want) ? half : 0;
        len -= half;
    }
    return (base - xs) + (n > 0 && (((a * (double)base[0] + b) > 0.0) != want));
}

/* The sweep's per-call state: W2's columns and the heads' weights in float64, scratch. */
typedef struct Sweep {
    const Estimator *e;
    int64_t A, h0, h1, heads, direct, P, m, width, lines;
    double *w2t, *w3, *alpha, *beta, *pv, *qv, *base, *gamma, *s0, *qy0, *qx0;
    int64_t *change, *bucket, *sorted;
    unsigned char *active0, *act2; /* activity at a line's first point; at a run's */
    int64_t *change2, *bucket2, *sorted2, *at2; /* the second layer's switches on a run */
    unsigned char *differs, *first, *crosses, *toggled; /* per unit of a line */
    int64_t *at1; /* the first layer's switch points on a line */
    double *ah, *bh; /* the heads' slope and offset on a run */
    int out_of_range; /* a value beyond SWEEP_RANGE: the row is declined */
    float *work, *scratch;
    struct BoxLevel *levels; /* the boxes' per-level state (two trunk layers) */
    int64_t box_depth;
    double *wa, *u; /* W_a in float64 [h0][A]; scratch of the boxes */
    double *spd; /* a row's state part in float64 [h0] (the first round's root box) */
    int64_t *active_units; /* box_level's units active on a box [h0] */
    float *wst; /* W_s transposed [obs][h0]: the state part vectorised over units */
    float *snapshot; /* every weight and bias as copied (NULL until set up): a kept state is
                      * rebuilt when the estimator's tensors no longer match it */
    int64_t snapshot_size;
    float *limit; /* its heads' thresholds [heads] */
    int root_settled; /* box_level's classification of the last root_box_of_row's root */
} Sweep;

static int box_levels_init(Sweep *w);
static void box_levels_free(Sweep *w);
static int sweep_snapshot(Sweep *w);

static void sweep_free(Sweep *w) {
    free(w->w2t); free(w->w3); free(w->alpha); free(w->beta); free(w->pv); free(w->qv);
    free(w->change); free(w->bucket); free(w->sorted); free(w->work); free(w->scratch);
    free(w->base); free(w->gamma); free(w->s0); free(w->qy0); free(w->qx0);
    free(w->active0); free(w->act2); free(w->change2); free(w->bucket2); free(w->sorted2);
    free(w->ah); free(w->bh); free(w->at2); free(w->differs); free(w->first);
    free(w->crosses); free(w->toggled); free(w->at1); free(w->wst); free(w->snapshot);
    box_levels_free(w);
}

/* 0, or 2 where the kernel declines: a non-finite first-layer action weight or second-layer
 * weight (the eager network propagates their NaN products through inactive units), fewer
 * than one trunk layer after the first, or out of memory. */
static int sweep_init(Sweep *w, const Estimator *e, int64_t points) {
    memset(w, 0, sizeof(*w));
    w->e = e;
    const int64_t A = e->action_dim, h0 = e->widths[0], P = points;
    if (e->num_layers < 1 || P < 1 || A < 1) return 2;
    w->A = A; w->h0 = h0; w->P = P;
    w->h1 = e->widths[1];
    w->direct = e->num_layers == 2; /* ReLU, W2, ReLU, heads: the heads in float64 too */
    w->heads = e->widths[e->num_layers];
    w->m = (P + BLOCK - 1) / BLOCK * BLOCK;
    w->width = max_width(e);
    w->lines = 1;
    for (int64_t d = 0; d + 1 < A; ++d) w->lines *= P;
    const int64_t h1 = w->h1;
    w->w2t = (double *)malloc(sizeof(double) * (size_t)(h0 * h1));
    w->w3 = (double *)malloc(sizeof(double) * (size_t)(w->direct ? w->heads * h1 : 1));
    w->alpha = (double *)malloc(sizeof(double) * (size_t)h0);
    w->beta = (double *)malloc(sizeof(double) * (size_t)h0);
    w->pv = (double *)malloc(sizeof(double) * (size_t)h1);
    w->qv = (double *)malloc(sizeof(double) * (size_t)h1);
    w->change = (int64_t *)malloc(sizeof(int64_t) * (size_t)h0);
    w->bucket = (int64_t *)malloc(sizeof(int64_t) * (size_t)(P + 1));
    w->sorted = (int64_t *)malloc(sizeof(int64_t) * (size_t)h0);
    w->work = (float *)malloc(sizeof(float) * (size_t)(2 * w->width * w->m));
    w->scratch = (float *)malloc(sizeof(float) * (size_t)(e->obs_dim + h0));
    w->base = (double *)malloc(sizeof(double) * (size_t)h0);
    w->gamma = (double *)malloc(sizeof(double) * (size_t)h0);
    w->s0 = (double *)malloc(sizeof(double) * (size_t)h1);
    w->qy0 = (double *)malloc(sizeof(double) * (size_t)h1);
    w->qx0 = (double *)malloc(sizeof(double) * (size_t)h1);
    w->active0 = (unsigned char *)malloc((size_t)h0);
    w->act2 = (unsigned char *)malloc((size_t)h1);
    w->change2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h1);
    w->bucket2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)(P + 1));
    w->sorted2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h1);
    w->at2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h1);
    w->differs = (unsigned char *)malloc((size_t)h1);
    w->first = (unsigned char *)malloc((size_t)h0);
    w->crosses = (unsigned char *)malloc((size_t)h0);
    w->toggled = (unsigned char *)malloc((size_t)h0);
    w->at1 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h0);
    w->ah = (double *)malloc(sizeof(double) * (size_t)w->heads);
    w->bh = (double *)malloc(sizeof(double) * (size_t)w->heads);
    if (!w->base || !w->gamma || !w->s0 || !w->qy0 || !w->qx0 || !w->active0 || !w->act2
        || !w->change2 || !w->bucket2 || !w->sorted2 || !w->ah || !w->bh || !w->at2
        || !w->differs || !w->first || !w->crosses || !w->toggled || !w->at1)
        return 2;
    if (!w->w2t || !w->w3 || !w->alpha || !w->beta || !w->pv || !w->qv || !w->change
        || !w->bucket || !w->sorted || !w->work || !w->scratch)
        return 2;
    for (int64_t i = 0; i < h0 * A; ++i)
        if (!isfinite(e->w_action[i])) return 2;
    w->wst = (float *)malloc(sizeof(float) * (size_t)(e->obs_dim * h0));
    if (!w->wst) return 2;
    for (int64_t j = 0; j < h0; ++j)
        for (int64_t i = 0; i < e->obs_dim; ++i)
            w->wst[i * h0 + j] = e->w_state[j * e->obs_dim + i];
    const float *w2 = e->weights[0];
    for (int64_t j = 0; j < h1; ++j)
        for (int64_t k = 0; k < h0; ++k) {
            const float v = w2[j * h0 + k];
            if (!isfinite(v)) return 2;
            w->w2t[k * h1 + j] = (double)v;
        }
    if (w->direct)
        for (int64_t i = 0; i < w->heads * h1; ++i) w->w3[i] = (double)e->weights[1][i];
    /* every other weight and bias finite too: the sweep skips inactive units and zero
     * weights, through which PyTorch's products would spread a NaN (NaN * 0, or ReLU(NaN)) */
    for (int64_t l = 0; l < e->num_layers; ++l) {
        const int64_t rows_l = e->widths[l + 1], cols_l = e->widths[l];
        for (int64_t i = 0; i < rows_l * cols_l; ++i)
            if (!isfinite(e->weights[l][i])) return 2;
        for (int64_t i = 0; i < rows_l; ++i)
            if (!isfinite(e->biases[l][i])) return 2;
    }
    const int status = w->direct ? box_levels_init(w) : 0;
    return status == 0 ? sweep_snapshot(w) : status;
}

/* The tensors a kept state was set up from, in a fixed order: (pointer, count) pairs. */
static int64_t sweep_tensors(const Sweep *w, const float **data, int64_t *count) {
    const Estimator *e = w->e;
    int64_t n = 0;
    data[n] = e->w_state; count[n++] = e->widths[0] * e->obs_dim;
    data[n] = e->w_action; count[n++] = e->widths[0] * e->action_dim;
    data[n] = e->b_first; count[n++] = e->widths[0];
    for (int64_t l = 0; l < e->num_layers; ++l) {
        data[n] = e->weights[l]; count[n++] = e->widths[l + 1] * e->widths[l];
        data[n] = e->biases[l]; count[n++] = e->widths[l + 1];
    }
    return n;
}

/* A copy of every weight and bias (0; 2 out of memory). */
static int sweep_snapshot(Sweep *w) {
    const float *data[3 + 2 * w->e->num_layers];
    int64_t count[3 + 2 * w->e->num_layers], total = 0;
    const int64_t n = sweep_tensors(w, data, count);
    for (int64_t i = 0; i < n; ++i) total += count[i];
    w->snapshot = (float *)malloc(sizeof(float) * (size_t)(total > 0 ? total : 1));
    if (!w->snapshot) return 2;
    float *at = w->snapshot;
    for (int64_t i = 0; i < n; ++i) {
        memcpy(at, data[i], sizeof(float) * (size_t)count[i]);
        at += count[i];
    }
    w->snapshot_size = total;
    return 0;
}

/* A kept state (cpf_sweep_new) for this call: as it is where every weight and bias still
 * equals its copy (bit for bit: in-place writes of any kind, through .data or numpy too, are
 * seen), else set up again. Returns 0, or sweep_init's status where that declines. */
static int sweep_refresh(Sweep *w, const Estimator *e, int64_t points) {
    if (w->snapshot && w->e == e && w->P == points) {
        const float *data[3 + 2 * e->num_layers];
        int64_t count[3 + 2 * e->num_layers];
        const int64_t n = sweep_tensors(w, data, count);
        const float *at = w->snapshot;
        int same = 1;
        for (int64_t i = 0; i < n && same; ++i) {
            same = memcmp(at, data[i], sizeof(float) * (size_t)count[i]) == 0;
            at += count[i];
        }
        if (same) return 0;
    }
    sweep_free(w);
    return sweep_init(w, e, points);
}

/* Where the sweep's float64 values leave the range in which PyTorch's float32 network computes
 * the same numbers (|value| > 1e30: a float32 product or sum could overflow to inf or NaN),
 * it declines the row. */
#define SWEEP_RANGE 1e30

/* Each head's float32 threshold: r tanh(f_h / r) + current_h + b <= 0 iff f_h <= limit_h
 * (heads_safe). */
static void head_limits(const Estimator *e, const float *restrict current, int64_t width,
                        float *restrict limit) {
    const double bias = (double)e->bias[0], r = (double)e->max_change;
    const int bounded = isfinite(e->max_change);
    for (int64_t h = 0; h < width; ++h) {
        const double rest = -bias - (current ? (double)current[h] : 0.0);
        double value;
        if (!bounded) value = rest;
        else if (rest / r >= 1.0) value = INFINITY;
        else if (rest / r <= -1.0) value = -INFINITY;
        else value = r * atanh(rest / r);
        /* f (float32) <= value iff f <= the largest float32 not above value */
        float f = (float)value;
        if ((double)f > value) f = nextafterf(f, -INFINITY);
        limit[h] = (value == INFINITY || value != value) ? (value != value ? -INFINITY : INFINITY) : f;
    }
}

/* d + b <= 0 of count candidates from their head values f (feature-major [width][m]) without
 * computing d: r tanh(f_h / r) + current_h + b <= 0 iff f_h <= r atanh((-b - current_h) / r),
 * a threshold per head computed once (in float64; every f_h when the ratio is >= 1, none
 * when it is <= -1; f_h <= -b - current_h for an unbounded change), so the tanh of every
 * candidate is skipped. It decides as heads_decide except where d + b is within float32
 * rounding of 0 (heads_decide rounds tanh and the sums in float32). NaN: unsafe. Returns the
 * number of safe candidates. */
static int64_t heads_safe(const Estimator *e, const float *restrict in, int64_t width,
                          int64_t m, const float *restrict current, int64_t count,
                          unsigned char *restrict safe) {
    float limit[width];
    head_limits(e, current, width, limit);
    for (int64_t c = 0; c < count; ++c) safe[c] = 1;
    for (int64_t h = 0; h < width; ++h) {
        const float *row = in + h * m, bound = limit[h];
        for (int64_t c = 0; c < count; ++c) safe[c] &= (unsigned char)(row[c] <= bound);
    }
    int64_t num_safe = 0;
    for (int64_t c = 0; c < count; ++c) num_safe += safe[c];
    return num_safe;
}

#define RUN_MIN 4 /* points from which a run is cheaper through its second-layer switches */

/* One point's second layer from (P, Q) into in[:, i]: with two trunk layers the heads, in
 * float64; else the second layer's output (ReLU unless it is the last). */
static void heads_of_point(Sweep *w, double x, int64_t i, float *in) {
    const Estimator *e = w->e;
    const int64_t h1 = w->h1, m = w->m;
    const double *pv = w->pv, *qv = w->qv;
    if (w->direct) {
        for (int64_t h = 0; h < w->heads; ++h) {
            const double *wh = w->w3 + h * h1;
            double acc[LANES] = {0.0}; /* independent sums: vectorised */
            int64_t j = 0;
            for (; j + LANES <= h1; j += LANES)
                for (int l = 0; l < LANES; ++l) {
                    const double z = pv[j + l] + x * qv[j + l];
                    acc[l] += wh[j + l] * (z > 0.0 ? z : 0.0);
                }
            for (; j < h1; ++j) {
                const double z = pv[j] + x * qv[j];
                acc[0] += wh[j] * (z > 0.0 ? z : 0.0);
            }
            double total = (double)e->biases[1][h];
            for (int l = 0; l < LANES; ++l) total += acc[l];
            w->out_of_range |= !(fabs(total) <= SWEEP_RANGE);
            in[h * m + i] = (float)total;
        }
        for (int64_t j = 0; j < h1; ++j) w->out_of_range |= !(fabs(pv[j] + x * qv[j]) <= SWEEP_RANGE);
    } else {
        const int relu = e->num_layers > 1;
        for (int64_t j = 0; j < h1; ++j) {
            const double z = pv[j] + x * qv[j];
            w->out_of_range |= !(fabs(z) <= SWEEP_RANGE);
            in[j * m + i] = (float)(relu && !(z > 0.0) ? 0.0 : z);
        }
    }
}

/* The heads of the points i0..i1 of a run (P and Q fixed; two trunk layers) into in[:, i]:
 * the second layer's units z_j(x) = P_j + x Q_j switch at most once on the run, so each head
 * f_h(x) = x A_h + B_h between switches (A_h = sum_{j active} W3[h, j] Q_j, B_h = b3_h +
 * sum_{j active} W3[h, j] P_j): the run's ends settle the units that do not switch, a
 * bisection places the others, and each point then costs one product per head. */
static void heads_of_run(Sweep *w, const float *xs, int64_t i0, int64_t i1, float *in) {
    const Estimator *e = w->e;
    const int64_t h1 = w->h1, heads = w->heads, m = w->m, L = i1 - i0;
    const double *pv = w->pv, *qv = w->qv;
    const double xa = (double)xs[i0], xb = (double)xs[i1 - 1];
    unsigned char *act = w->act2;
    int64_t *bucket = w->bucket2, *sorted = w->sorted2, *change = w->change2;
    unsigned char *differs = w->differs;
    double largest = 0.0; /* |z| on the run is largest at one of its ends (z is affine) */
    for (int64_t j = 0; j < h1; ++j) { /* branch-free, vectorised: the run's two ends */
        const double za = qv[j] * xa + pv[j], zb = qv[j] * xb + pv[j];
        const int a = za > 0.0, b = zb > 0.0;
        act[j] = (unsigned char)a;
        differs[j] = (unsigned char)(a != b);
        const double big = fabs(za) > fabs(zb) ? fabs(za) : fabs(zb);
        largest = big > largest ? big : largest;
    }
    w->out_of_range |= !(largest <= SWEEP_RANGE);
    int64_t count = 0; /* the units that switch on the run, listed without branches */
    for (int64_t j = 0; j < h1; ++j) { change[count] = j; count += differs[j]; }
    for (int64_t q = 0; q <= L; ++q) bucket[q] = 0;
    int64_t kept = 0;
    for (int64_t c = 0; c < count; ++c) { /* the first point of the other activity */
        const int64_t j = change[c];
        const int64_t t = first_with(qv[j], pv[j], xs + i0, L, !act[j]);
        if (t < L) { change[kept] = j; w->at2[kept++] = t; bucket[t + 1] += 1; } /* L: rounding */
    }
    for (int64_t q = 1; q <= L; ++q) bucket[q] += bucket[q - 1];
    for (int64_t c = 0; c < kept; ++c) sorted[bucket[w->at2[c]]++] = change[c];
    for (int64_t h = 0; h < heads; ++h) {
        const double *wh = w->w3 + h * h1;
        double sa[LANES] = {0.0}, sb[LANES] = {0.0};
        int64_t j = 0;
        for (; j + LANES <= h1; j += LANES)
            for (int l = 0; l < LANES; ++l) {
                const double on = act[j + l] ? wh[j + l] : 0.0;
                sa[l] += on * qv[j + l]; sb[l] += on * pv[j + l];
            }
        for (; j < h1; ++j) {
            const double on = act[j] ? wh[j] : 0.0;
            sa[0] += on * qv[j]; sb[0] += on * pv[j];
        }
        double ah = 0.0, bh = (double)e->biases[1][h];
        for (int l = 0; l < LANES; ++l) { ah += sa[l]; bh += sb[l]; }
        w->ah[h] = ah; w->bh[h] = bh;
    }
    int64_t next = 0;
    for (int64_t q = 0; q < L; ++q) {
        for (; next < bucket[q]; ++next) {
            const int64_t j = sorted[next];
            const double sign = act[j] ? -1.0 : 1.0; /* it switches off, or on */
            for (int64_t h = 0; h < heads; ++h) {
                const double wj = sign * w->w3[h * h1 + j];
                w->ah[h] += wj * qv[j]; w->bh[h] += wj * pv[j];
            }
        }
        const double x = (double)xs[i0 + q];
        for (int64_t h = 0; h < heads; ++h) {
            const double value = w->ah[h] * x + w->bh[h];
            w->out_of_range |= !(fabs(value) <= SWEEP_RANGE);
            in[h * m + i0 + q] = (float)value;
        }
    }
}

/* ---- Boxes: the safe set of a grid's sub-boxes from bounds (two trunk layers, no d) ----
 *
 * Over a box of the action space (per axis an interval of grid indices) a first-layer unit
 * z_k(a) = sp_k + alpha_k . a is affine, so its range is exact: units active on the whole box
 * fold into an affine part of the second layer, L(a) = L0 + Lg a (the inactive ones drop),
 * and only the units that cross the box (C1) stay ReLUs. Each second-layer unit is then
 * bounded by L's exact range plus W2[j, k] [0, max z_k] for k in C1; units active on the whole
 * box fold into each head's affine part F0 + Fg a and coefficients v_k of relu(z_k), the
 * others that may switch (C2) are bounded by [0, max z2_j]. A box whose heads' bounds put
 * every point beyond a threshold (by a guard of float32 rounding) is unsafe without visiting a
 * point; one within every threshold is safe; otherwise it is split in two along every axis
 * longer than BOX_LEAF points, and a leaf's points are evaluated through its reduced network
 * (C1 and C2 only). A child inherits its parent's settled units (a sub-box of the same
 * signs), so each level costs O(h1 (A + |C1|)) and the root O(h0 h1 A). In float64 as the
 * sweep; the same decisions as the sweep except within float32 rounding of a threshold. */
#define BOX_LEAF 16 /* points per axis below which a box is evaluated point by point */

typedef struct BoxLevel {
    double *l0, *lg;   /* the second layer's affine part: [h1], [A][h1] */
    int64_t *c1, n1;   /* the first-layer units crossing the box */
    double *zmax1;     /* their largest value on it, by position in c1 */
    int64_t *c2, n2;   /* the second-layer units that may switch on it */
    double *z2max;     /* their largest value, by position in c2 */
    int64_t *on2, non2; /* the second-layer units active on the whole box */
    double *f0, *fg, *v; /* per head: affine part [heads], [heads][A]; the coefficients of
                          * relu(z_k) [heads][h0] */
} BoxLevel;

static int box_levels_init(Sweep *w) {
    const int64_t A = w->A, h0 = w->h0, h1 = w->h1, heads = w->heads;
    int64_t depth = 2;
    for (int64_t len = w->P; len > BOX_LEAF; len = (len + 1) / 2) ++depth;
    w->box_depth = depth;
    w->levels = (BoxLevel *)calloc((size_t)depth, sizeof(BoxLevel));
    w->wa = (double *)malloc(sizeof(double) * (size_t)(h0 * A));
    w->u = (double *)malloc(sizeof(double) * (size_t)(2 * h1 + (h0 + h1 + 1) * BOX_LEAF));
    w->spd = (double *)malloc(sizeof(double) * (size_t)h0);
    w->limit = (float *)malloc(sizeof(float) * (size_t)heads);
    w->active_units = (int64_t *)malloc(sizeof(int64_t) * (size_t)h0);
    if (!w->levels || !w->wa || !w->u || !w->spd || !w->limit || !w->active_units) return 2;
    for (int64_t k = 0; k < h0 * A; ++k) w->wa[k] = (double)w->e->w_action[k];
    for (int64_t l = 0; l < depth; ++l) {
        BoxLevel *b = w->levels + l;
        b->l0 = (double *)malloc(sizeof(double) * (size_t)h1);
        b->lg = (double *)malloc(sizeof(double) * (size_t)(h1 * A));
        b->c1 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h0);
        b->zmax1 = (double *)malloc(sizeof(double) * (size_t)h0);
        b->c2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h1);
        b->z2max = (double *)malloc(sizeof(double) * (size_t)h1);
        b->on2 = (int64_t *)malloc(sizeof(int64_t) * (size_t)h1);
        b->f0 = (double *)malloc(sizeof(double) * (size_t)heads);
        b->fg = (double *)malloc(sizeof(double) * (size_t)(heads * A));
        b->v = (double *)malloc(sizeof(double) * (size_t)(heads * h0));
        if (!b->l0 || !b->lg || !b->c1 || !b->zmax1 || !b->c2 || !b->z2max || !b->on2
            || !b->f0 || !b->fg || !b->v)
            return 2;
    }
    return 0;
}

static void box_levels_free(Sweep *w) {
    if (w->levels)
        for (int64_t l = 0; l < w->box_depth; ++l) {
            BoxLevel *b = w->levels + l;
            free(b->l0); free(b->lg); free(b->c1); free(b->zmax1); free(b->c2); free(b->z2max);
            free(b->on2); free(b->f0); free(b->fg); free(b->v);
        }
    free(w->levels); free(w->wa); free(w->u); free(w->spd); free(w->limit);
    free(w->active_units);
}

/* The centre and half-width of each axis's range over the box [lo, hi) (the grid's squashed
 * points table [A, P], each axis non-decreasing). */
static void box_extent(const float *table, int64_t A, int64_t P, const int64_t *lo,
                       const int64_t *hi, double *c, double *half) {
    for (int64_t d = 0; d < A; ++d) {
        const double x0 = (double)table[d * P + lo[d]], x1 = (double)table[d * P + hi[d] - 1];
        c[d] = 0.5 * (x0 + x1);
        half[d] = 0.5 * (x1 - x0);
    }
}

/* First-layer unit k's value at the box's centre and its largest change over the box: its
 * range is [zc - zr, zc + zr] (the unit is affine in the action). */
static void unit_range(const Sweep *w, int64_t k, const double *sp, const double *c,
                       const double *half, double *zc, double *zr) {
    double centre = sp[k], radius = 0.0;
    for (int64_t d = 0; d < w->A; ++d) {
        centre += w->wa[k * w->A + d] * c[d];
        radius += fabs(w->wa[k * w->A + d]) * half[d];
    }
    *zc = centre;
    *zr = radius;
}

/* The first `axes` axes of the points table [., P] are non-decreasing. */
static int axes_sorted(const float *table, int64_t axes, int64_t P) {
    for (int64_t d = 0; d < axes; ++d)
        for (int64_t i = 1; i < P; ++i)
            if (table[d * P + i] < table[d * P + i - 1]) return 0;
    return 1;
}

/* A box's lines (every axis fixed but the last) in row-major order: box_line is the flat
 * index of the line at the fixed indices index[0..A-1) (each in [lo, hi)), box_next_line
 * steps to the next line (0 after the last). */
static int64_t box_line(const int64_t *index, int64_t A, int64_t P) {
    int64_t flat = 0;
    for (int64_t d = 0; d + 1 < A; ++d) flat = flat * P + index[d];
    return flat;
}

static int box_next_line(int64_t *index, const int64_t *lo, const int64_t *hi, int64_t A) {
    for (int64_t d = A - 2; d >= 0; --d) {
        if (++index[d] < hi[d]) return 1;
        index[d] = lo[d];
    }
    return 0;
}

/* Every point of the box [lo, hi) (grid indices per axis) set to value in safe. */
static void box_fill(const Sweep *w, const int64_t *lo, const int64_t *hi, unsigned char value,
                     unsigned char *safe) {
    const int64_t A = w->A, P = w->P;
    int64_t index[A];
    for (int64_t d = 0; d < A; ++d) index[d] = lo[d];
    do {
        memset(safe + box_line(index, A, P) * P + lo[A - 1], value,
               (size_t)(hi[A - 1] - lo[A - 1]));
    } while (box_next_line(index, lo, hi, A));
}

/* The reduced network's tail on BOX_LEAF lanes (feature-major, box_points' and
 * box_evaluate's): second-layer unit j of the box's crossing set, its lanes rq already holding
 * its affine part, plus the crossing first-layer units' relu values u [n1][BOX_LEAF], then
 * checked against SWEEP_RANGE and put through its ReLU. */
static void lanes_second_unit(Sweep *w, const BoxLevel *b, int64_t j, const double *u,
                              double *restrict rq) {
    const int64_t h1 = w->h1, L = BOX_LEAF;
    for (int64_t p = 0; p < b->n1; ++p) {
        const double wjk = w->w2t[b->c1[p] * h1 + j];
        const double *restrict up = u + p * L;
        for (int64_t i = 0; i < L; ++i) rq[i] += wjk * up[i];
    }
    for (int64_t i = 0; i < L; ++i) {
        w->out_of_range |= !(fabs(rq[i]) <= SWEEP_RANGE);
        rq[i] = rq[i] > 0.0 ? rq[i] : 0.0;
    }
}

/* Head h on BOX_LEAF lanes, f already holding its affine part: plus its coefficients on the
 * crossing units u and the switching second-layer units r [n2][BOX_LEAF], checked against
 * SWEEP_RANGE, and each lane's ok cleared where f exceeds the head's float32 bound. */
static void lanes_head(Sweep *w, const BoxLevel *b, int64_t h, const double *u,
                       const double *r, double *restrict f, float bound, unsigned char *ok) {
    const int64_t h0 = w->h0, h1 = w->h1, L = BOX_LEAF;
    for (int64_t p = 0; p < b->n1; ++p) {
        const double v = b->v[h * h0 + p];
        const double *restrict up = u + p * L;
        for (int64_t i = 0; i < L; ++i) f[i] += v * up[i];
    }
    for (int64_t q = 0; q < b->n2; ++q) {
        const double v = w->w3[h * h1 + b->c2[q]];
        const double *restrict rq = r + q * L;
        for (int64_t i = 0; i < L; ++i) f[i] += v * rq[i];
    }
    for (int64_t i = 0; i < L; ++i) {
        w->out_of_range |= !(fabs(f[i]) <= SWEEP_RANGE);
        ok[i] &= (unsigned char)((float)f[i] <= bound);
    }
}

/* The points of a leaf box through its level's reduced network, line by line (every axis
 * fixed but the last), BOX_LEAF points of the line at a time, feature-major (vectorised). */
static void box_points(Sweep *w, const BoxLevel *b, const double *sp, const float *table,
                       const float *limit, const int64_t *lo, const int64_t *hi,
                       unsigned char *safe) {
    const int64_t A = w->A, P = w->P, h0 = w->h0, heads = w->heads, h1 = w->h1;
    const int64_t n1 = b->n1, n2 = b->n2, L = BOX_LEAF;
    double *u = w->u + 2 * h1, *r = u + h0 * L, *f = r + h1 * L;
    double x[BOX_LEAF];
    int64_t index[A];
    for (int64_t d = 0; d < A; ++d) index[d] = lo[d];
    do {
        /* the fixed axes' part of every unit on this line */
        double base1[n1 > 0 ? n1 : 1], base2[n2 > 0 ? n2 : 1], basef[heads];
        for (int64_t p = 0; p < n1; ++p) {
            const int64_t k = b->c1[p];
            double z = sp[k];
            for (int64_t d = 0; d + 1 < A; ++d)
                z += w->wa[k * A + d] * (double)table[d * P + index[d]];
            base1[p] = z;
        }
        for (int64_t q = 0; q < n2; ++q) {
            const int64_t j = b->c2[q];
            double z = b->l0[j];
            for (int64_t d = 0; d + 1 < A; ++d)
                z += b->lg[d * h1 + j] * (double)table[d * P + index[d]];
            base2[q] = z;
        }
        for (int64_t h = 0; h < heads; ++h) {
            double z = b->f0[h];
            for (int64_t d = 0; d + 1 < A; ++d)
                z += b->fg[h * A + d] * (double)table[d * P + index[d]];
            basef[h] = z;
        }
        const int64_t flat = box_line(index, A, P);
        for (int64_t i0 = lo[A - 1]; i0 < hi[A - 1]; i0 += L) {
            const int64_t m = hi[A - 1] - i0 < L ? hi[A - 1] - i0 : L;
            for (int64_t i = 0; i < L; ++i)
                x[i] = (double)table[(A - 1) * P + i0 + (i < m ? i : m - 1)];
            for (int64_t p = 0; p < n1; ++p) {
                const double g = w->wa[b->c1[p] * A + A - 1], z0 = base1[p];
                double *up = u + p * L;
                for (int64_t i = 0; i < L; ++i) {
                    const double z = z0 + g * x[i];
                    up[i] = z > 0.0 ? z : 0.0;
                }
            }
            for (int64_t q = 0; q < n2; ++q) {
                const int64_t j = b->c2[q];
                const double g = b->lg[(A - 1) * h1 + j], z0 = base2[q];
                double *rq = r + q * L;
                for (int64_t i = 0; i < L; ++i) rq[i] = z0 + g * x[i];
                lanes_second_unit(w, b, j, u, rq);
            }
            unsigned char ok[BOX_LEAF];
            for (int64_t i = 0; i < L; ++i) ok[i] = 1;
            for (int64_t h = 0; h < heads; ++h) {
                const double g = b->fg[h * A + A - 1], z0 = basef[h];
                for (int64_t i = 0; i < L; ++i) f[i] = z0 + g * x[i];
                lanes_head(w, b, h, u, r, f, limit[h], ok);
            }
            memcpy(safe + flat * P + i0, ok, (size_t)m);
        }
    } while (box_next_line(index, lo, hi, A));
}

/* d + b <= 0 of count candidates (actions [count, A], inside the box of `b`) through the
 * level's reduced network, as box_points decides a point, BOX_LEAF candidates at a time,
 * feature-major (vectorised over the candidates; each candidate's sums in the order of a
 * candidate-by-candidate pass). Returns the number safe. */
static int64_t box_evaluate(Sweep *w, const BoxLevel *b, const double *sp, const float *limit,
                            const float *actions, int64_t count, unsigned char *safe) {
    const int64_t A = w->A, h0 = w->h0, h1 = w->h1, heads = w->heads, L = BOX_LEAF;
    const int64_t n1 = b->n1, n2 = b->n2;
    double *u = w->u + 2 * h1, *r = u + h0 * L, *f = r + h1 * L;
    double ad[A][BOX_LEAF];
    int64_t num_safe = 0;
    for (int64_t c0 = 0; c0 < count; c0 += L) {
        const int64_t m = count - c0 < L ? count - c0 : L;
        for (int64_t d = 0; d < A; ++d) /* the padding repeats the last candidate */
            for (int64_t i = 0; i < L; ++i)
                ad[d][i] = (double)actions[(c0 + (i < m ? i : m - 1)) * A + d];
        for (int64_t p = 0; p < n1; ++p) {
            const int64_t k = b->c1[p];
            double *restrict up = u + p * L;
            for (int64_t i = 0; i < L; ++i) up[i] = sp[k];
            for (int64_t d = 0; d < A; ++d) {
                const double g = w->wa[k * A + d];
                for (int64_t i = 0; i < L; ++i) up[i] += g * ad[d][i];
            }
            for (int64_t i = 0; i < L; ++i) up[i] = up[i] > 0.0 ? up[i] : 0.0;
        }
        for (int64_t q = 0; q < n2; ++q) {
            const int64_t j = b->c2[q];
            double *restrict rq = r + q * L;
            for (int64_t i = 0; i < L; ++i) rq[i] = b->l0[j];
            for (int64_t d = 0; d < A; ++d) {
                const double g = b->lg[d * h1 + j];
                for (int64_t i = 0; i < L; ++i) rq[i] += g * ad[d][i];
            }
            lanes_second_unit(w, b, j, u, rq);
        }
        unsigned char ok[BOX_LEAF];
        for (int64_t i = 0; i < L; ++i) ok[i] = 1;
        for (int64_t h = 0; h < heads; ++h) {
            for (int64_t i = 0; i < L; ++i) f[i] = b->f0[h];
            for (int64_t d = 0; d < A; ++d) {
                const double g = b->fg[h * A + d];
                for (int64_t i = 0; i < L; ++i) f[i] += g * ad[d][i];
            }
            lanes_head(w, b, h, u, r, f, limit[h], ok);
        }
        for (int64_t i = 0; i < m; ++i) {
            safe[c0 + i] = ok[i];
            num_safe += ok[i];
        }
    }
    return num_safe;
}

/* One vector register of doubles: 8 with AVX-512, else 4 (AVX2's width). A 64-byte vector
 * on an AVX2 build is not kept in registers: the fold below took 46 us against 3.1 us with
 * 4 lanes (100 active units, h1 = 128, a scratch benchmark on an AVX2 EPYC). The lanes only
 * group outputs: every output's sum is the same in either width. */
#if defined(__AVX512F__)
#define FOLD_LANES 8
#else
#define FOLD_LANES 4
#endif
typedef double Lanes __attribute__((vector_size(FOLD_LANES * sizeof(double))));
#define FOLD_VECTORS 4 /* FOLD_VECTORS * FOLD_LANES outputs per block, in registers */

/* Two axes: L += each active unit's column times sp_k (l0) and times W_a's row k (lg), unit
 * by unit in `active`'s order (each output's sum in that order, as a column-by-column pass),
 * FOLD_VECTORS * FOLD_LANES outputs at a time with the block's sums held in registers. */
static void fold_two_axes(const Sweep *w, BoxLevel *b, const double *sp,
                          const int64_t *active, int64_t count) {
    const int64_t h1 = w->h1, block = FOLD_VECTORS * FOLD_LANES;
    const double *w2t = w->w2t, *wa = w->wa;
    double *l0 = b->l0, *g0 = b->lg, *g1 = b->lg + h1;
    int64_t j0 = 0;
    for (; j0 + block <= h1; j0 += block) {
        Lanes l[FOLD_VECTORS], x0[FOLD_VECTORS], x1[FOLD_VECTORS];
        for (int v = 0; v < FOLD_VECTORS; ++v) {
            memcpy(&l[v], l0 + j0 + v * FOLD_LANES, sizeof(Lanes));
            memcpy(&x0[v], g0 + j0 + v * FOLD_LANES, sizeof(Lanes));
            memcpy(&x1[v], g1 + j0 + v * FOLD_LANES, sizeof(Lanes));
        }
        for (int64_t t = 0; t < count; ++t) {
            const int64_t k = active[t];
            const double *col = w2t + k * h1 + j0;
            const double s = sp[k], a0 = wa[k * 2], a1 = wa[k * 2 + 1];
            for (int v = 0; v < FOLD_VECTORS; ++v) {
                Lanes cj;
                memcpy(&cj, col + v * FOLD_LANES, sizeof(Lanes));
                l[v] += s * cj; x0[v] += a0 * cj; x1[v] += a1 * cj;
            }
        }
        for (int v = 0; v < FOLD_VECTORS; ++v) {
            memcpy(l0 + j0 + v * FOLD_LANES, &l[v], sizeof(Lanes));
            memcpy(g0 + j0 + v * FOLD_LANES, &x0[v], sizeof(Lanes));
            memcpy(g1 + j0 + v * FOLD_LANES, &x1[v], sizeof(Lanes));
        }
    }
    for (int64_t t = 0; t < count && j0 < h1; ++t) { /* the rest, column by column */
        const int64_t k = active[t];
        const double *col = w2t + k * h1;
        const double s = sp[k], a0 = wa[k * 2], a1 = wa[k * 2 + 1];
        for (int64_t j = j0; j < h1; ++j) {
            const double cj = col[j];
            l0[j] += s * cj; g0[j] += a0 * cj; g1[j] += a1 * cj;
        }
    }
}

/* The box [lo, hi)'s level data (its parent's settled units at level - 1; level 0: the
 * grid): the units classified and the heads bounded. Returns 1 where every point is unsafe,
 * 2 where every point is safe, 0 otherwise; out_of_range set at level 0 where a bound leaves
 * SWEEP_RANGE. */
static int box_level(Sweep *w, int64_t level, const double *sp, const float *table,
                     const float *limit, const int64_t *lo, const int64_t *hi) {
    const Estimator *e = w->e;
    const int64_t A = w->A, P = w->P, h0 = w->h0, h1 = w->h1, heads = w->heads;
    const double *w2t = w->w2t, *w3 = w->w3;
    BoxLevel *b = w->levels + level;
    double c[A], half[A];
    box_extent(table, A, P, lo, hi, c, half);
    /* the first layer: the parent's crossing units (every unit at the root) settle or stay */
    b->n1 = 0;
    if (level == 0) {
        for (int64_t j = 0; j < h1; ++j) b->l0[j] = (double)e->biases[0][j];
        for (int64_t i = 0; i < h1 * A; ++i) b->lg[i] = 0.0;
    } else {
        const BoxLevel *parent = b - 1;
        memcpy(b->l0, parent->l0, sizeof(double) * (size_t)h1);
        memcpy(b->lg, parent->lg, sizeof(double) * (size_t)(h1 * A));
    }
    const int64_t n1_parent = level == 0 ? h0 : (b - 1)->n1;
    double largest = 0.0;
    int64_t *active = w->active_units, num_active = 0;
    for (int64_t p = 0; p < n1_parent; ++p) {
        const int64_t k = level == 0 ? p : (b - 1)->c1[p];
        double zc, zr;
        unit_range(w, k, sp, c, half, &zc, &zr);
        largest = fabs(zc) + zr > largest ? fabs(zc) + zr : largest;
        if (zc - zr > 0.0 && A == 2) {
            active[num_active++] = k; /* folded below, in this order */
        } else if (zc - zr > 0.0) { /* active on the whole box: into L */
            const double *restrict col = w2t + k * h1;
            const double s = sp[k];
            {
                for (int64_t j = 0; j < h1; ++j) b->l0[j] += s * col[j];
                for (int64_t d = 0; d < A; ++d) {
                    const double g = w->wa[k * A + d];
                    double *restrict lg = b->lg + d * h1;
                    for (int64_t j = 0; j < h1; ++j) lg[j] += g * col[j];
                }
            }
        } else if (zc + zr > 0.0) {
            b->c1[b->n1] = k;
            b->zmax1[b->n1++] = zc + zr;
        }
    }
    if (A == 2) fold_two_axes(w, b, sp, active, num_active);
    /* the second layer: the parent's undecided units (every unit at the root) */
    b->n2 = 0;
    b->non2 = 0;
    if (level > 0) {
        memcpy(b->on2, (b - 1)->on2, sizeof(int64_t) * (size_t)(b - 1)->non2);
        b->non2 = (b - 1)->non2;
    }
    const int64_t n2_parent = level == 0 ? h1 : (b - 1)->n2;
    const int64_t *c2_parent = level == 0 ? NULL : (b - 1)->c2;
    double *zlo = w->u, *zhi = w->u + h1; /* by position among the parent's undecided units */
    for (int64_t q = 0; q < n2_parent; ++q) {
        const int64_t j = c2_parent ? c2_parent[q] : q;
        double zc = b->l0[j], zr = 0.0;
        for (int64_t d = 0; d < A; ++d) {
            zc += b->lg[d * h1 + j] * c[d];
            zr += fabs(b->lg[d * h1 + j]) * half[d];
        }
        zlo[q] = zc - zr;
        zhi[q] = zc + zr;
    }
    for (int64_t p = 0; p < b->n1; ++p) { /* W2[j, k] [0, max z_k] of each crossing unit */
        const double *col = w2t + b->c1[p] * h1, top = b->zmax1[p];
        if (!c2_parent)
            for (int64_t j = 0; j < h1; ++j) {
                const double t = col[j] * top;
                zlo[j] += t < 0.0 ? t : 0.0;
                zhi[j] += t > 0.0 ? t : 0.0;
            }
        else
            for (int64_t q = 0; q < n2_parent; ++q) {
                const double t = col[c2_parent[q]] * top;
                zlo[q] += t < 0.0 ? t : 0.0;
                zhi[q] += t > 0.0 ? t : 0.0;
            }
    }
    for (int64_t q = 0; q < n2_parent; ++q) {
        const int64_t j = c2_parent ? c2_parent[q] : q;
        const double zmin = zlo[q], zmax = zhi[q];
        largest = fabs(zmin) > largest ? fabs(zmin) : largest;
        largest = fabs(zmax) > largest ? fabs(zmax) : largest;
        if (zmin > 0.0) b->on2[b->non2++] = j;
        else if (zmax > 0.0) { b->c2[b->n2] = j; b->z2max[b->n2++] = zmax; }
    }
    /* the heads: affine part and coefficients from the active units, then the bounds */
    int unsafe = 0, all_safe = 1;
    for (int64_t h = 0; h < heads; ++h) {
        const double *wh = w3 + h * h1;
        double f0 = (double)e->biases[1][h];
        double *fg = b->fg + h * A, *v = b->v + h * h0;
        for (int64_t d = 0; d < A; ++d) fg[d] = 0.0;
        for (int64_t p = 0; p < b->n1; ++p) v[p] = 0.0;
        for (int64_t q = 0; q < b->non2; ++q) {
            const int64_t j = b->on2[q];
            f0 += wh[j] * b->l0[j];
            for (int64_t d = 0; d < A; ++d) fg[d] += wh[j] * b->lg[d * h1 + j];
            for (int64_t p = 0; p < b->n1; ++p) v[p] += wh[j] * w2t[b->c1[p] * h1 + j];
        }
        b->f0[h] = f0;
        double fc = f0, fr = 0.0, up = 0.0, down = 0.0, size = fabs(f0);
        for (int64_t d = 0; d < A; ++d) {
            fc += fg[d] * c[d];
            fr += fabs(fg[d]) * half[d];
            size += fabs(fg[d]) * (fabs(c[d]) + half[d]);
        }
        for (int64_t p = 0; p < b->n1; ++p) {
            const double t = v[p] * b->zmax1[p];
            if (t > 0.0) up += t; else down += t;
        }
        for (int64_t q = 0; q < b->n2; ++q) {
            const double t = wh[b->c2[q]] * b->z2max[q];
            if (t > 0.0) up += t; else down += t;
        }
        const double fmin = fc - fr + down, fmax = fc + fr + up;
        largest = fabs(fmin) > largest ? fabs(fmin) : largest;
        largest = fabs(fmax) > largest ? fabs(fmax) : largest;
        /* the guard: float64 rounding of these sums (far below 1e-9 of their size) and the
         * float32 rounding of a point's value before its comparison with the threshold */
        const double lim = (double)limit[h];
        if (lim == INFINITY) continue; /* this head never rejects */
        if (lim == -INFINITY) { unsafe = 1; continue; }
        const double guard =
            1e-9 * (size + up - down + fr) + 4.0 * 1.1920929e-7 * fabs(lim) + 1e-30;
        if (fmin > lim + guard) unsafe = 1;
        if (!(fmax <= lim - guard)) all_safe = 0;
    }
    if (level == 0 && !(largest <= SWEEP_RANGE)) w->out_of_range = 1;
    return unsafe ? 1 : (all_safe ? 2 : 0);
}

/* The box [lo, hi) at `level`: its level data, then filled, evaluated or split. */
static void box_node(Sweep *w, int64_t level, const double *sp, const float *table,
                     const float *limit, const int64_t *lo, const int64_t *hi,
                     unsigned char *safe, int known) {
    const int64_t A = w->A;
    /* known >= 0: this level's data is already the box's (the first round's root box of the
     * same row), with that classification */
    const int settled = known >= 0 ? known : box_level(w, level, sp, table, limit, lo, hi);
    if (w->out_of_range) return;
    if (settled) { box_fill(w, lo, hi, (unsigned char)(settled == 2), safe); return; }
    const BoxLevel *b = w->levels + level;
    int split = 0;
    for (int64_t d = 0; d < A; ++d) split |= hi[d] - lo[d] > BOX_LEAF;
    if (!split || level + 1 >= w->box_depth) {
        box_points(w, b, sp, table, limit, lo, hi, safe);
        return;
    }
    /* the children in row-major order of their halves */
    int64_t mid[A], clo[A], chi[A], choice[A];
    for (int64_t d = 0; d < A; ++d) {
        mid[d] = hi[d] - lo[d] > BOX_LEAF ? lo[d] + (hi[d] - lo[d]) / 2 : hi[d];
        choice[d] = 0;
    }
    for (;;) {
        for (int64_t d = 0; d < A; ++d) {
            clo[d] = choice[d] ? mid[d] : lo[d];
            chi[d] = choice[d] ? hi[d] : mid[d];
        }
        box_node(w, level + 1, sp, table, limit, clo, chi, safe, -1);
        if (w->out_of_range) return;
        int64_t d = A - 1;
        for (; d >= 0; --d) {
            if (!choice[d] && mid[d] < hi[d]) { choice[d] = 1; break; }
            choice[d] = 0;
        }
        if (d < 0) return;
    }
}

/* sweep_row's result for two trunk layers without d, from boxes: the number of safe
 * candidates; -2 where the values leave SWEEP_RANGE. root_settled >= 0: the root box's level
 * data is this row's already (the first round's, root_box_of_row), with that classification. */
static int64_t boxes_row(Sweep *w, const float *sp32, const float *row_current,
                         const float *table, unsigned char *safe_out, int root_settled) {
    const int64_t A = w->A, P = w->P, h0 = w->h0, heads = w->heads;
    double sp[h0];
    for (int64_t k = 0; k < h0; ++k) sp[k] = (double)sp32[k];
    float limit[heads];
    head_limits(w->e, row_current, heads, limit);
    int64_t lo[A], hi[A];
    for (int64_t d = 0; d < A; ++d) { lo[d] = 0; hi[d] = P; }
    w->out_of_range = 0;
    box_node(w, 0, sp, table, limit, lo, hi, safe_out, root_settled);
    if (w->out_of_range) return -2;
    int64_t num_safe = 0;
    for (int64_t i = 0; i < w->lines * P; ++i) num_safe += safe_out[i];
    return num_safe;
}

/* A sweep state with boxes (two trunk layers): its root box can serve the first round. */
static int root_box_applies(const Sweep *w) { return w->e->num_layers == 2 && w->levels; }

static const float *sweep_wst(const Sweep *w) { return w->wst; }

static int sweep_refreshed(Sweep *w, const Estimator *e, int64_t points) {
    return sweep_refresh(w, e, points) == 0;
}

/* The sweep's per-estimator state (W2 and the heads in float64, W_a, scratch) for a caller to
 * keep across calls (each call checks it against the estimator's tensors: sweep_refresh);
 * NULL where the sweep declines (non-finite weights, out of memory: each call then sets up
 * and declines itself). */
void *cpf_sweep_new(const Estimator *e, int64_t points) {
    Sweep *w = (Sweep *)malloc(sizeof(Sweep));
    if (!w) return NULL;
    if (sweep_init(w, e, points) != 0) { sweep_free(w); free(w); return NULL; }
    return w;
}

void cpf_sweep_free(void *handle) {
    Sweep *w = (Sweep *)handle;
    if (w) { sweep_free(w); free(w); }
}

/* The first round's evaluations through the grid's root box (two trunk layers, finite
 * weights): the grid's first-layer units active on the whole grid fold into the second layer
 * and the settled second-layer units into the heads (box_level), so a candidate costs its
 * reduced network (the crossing units) instead of the whole trunk. NULL where it does not
 * apply (the first round then evaluates the trunk, as PyTorch). */
static Sweep *root_box_new(const Estimator *e, int64_t points) {
    return e->num_layers == 2 ? (Sweep *)cpf_sweep_new(e, points) : NULL;
}

static void root_box_free(Sweep *w) { cpf_sweep_free(w); }

/* The root box of one row (state part sp32 [h0], the grid's squashed points table [A, P],
 * each axis non-decreasing); 0 where its values stay within SWEEP_RANGE, else -1 (the row's
 * candidates then go through the trunk). */
static int root_box_of_row(Sweep *w, const float *sp32, const float *row_current,
                           const float *table) {
    const int64_t A = w->A, P = w->P;
    if (!axes_sorted(table, A, P)) return -1;
    for (int64_t k = 0; k < w->h0; ++k) { /* a NaN unit: the trunk spreads it (PyTorch's) */
        if (!isfinite(sp32[k])) return -1;
        w->spd[k] = (double)sp32[k];
    }
    /* more than a fifth of the first layer crossing the grid (an untrained estimator's 36 of
     * 128, against at most 18 of a trained PointGoal1 estimator's): its reduced network would
     * not pay (root_box_pays), and this count costs O(h0 A) against the fold's O(h0 h1 A) */
    int64_t lo[A], hi[A], crossing = 0;
    for (int64_t d = 0; d < A; ++d) { lo[d] = 0; hi[d] = P; }
    double c[A], half[A];
    box_extent(table, A, P, lo, hi, c, half);
    for (int64_t k = 0; k < w->h0; ++k) {
        double zc, zr;
        unit_range(w, k, w->spd, c, half, &zc, &zr);
        crossing += zc - zr <= 0.0 && zc + zr > 0.0;
    }
    if (5 * crossing > w->h0) return -1;
    head_limits(w->e, row_current, w->heads, w->limit);
    w->out_of_range = 0;
    w->root_settled = box_level(w, 0, w->spd, table, w->limit, lo, hi);
    return w->out_of_range ? -1 : 0;
}

/* The candidates' decisions through the row's root box; -1 where a value left SWEEP_RANGE
 * (the caller evaluates them through the trunk instead). */
static int64_t root_box_evaluate(Sweep *w, const float *actions, int64_t count,
                                 unsigned char *safe) {
    const int64_t found = box_evaluate(w, w->levels, w->spd, w->limit, actions, count, safe);
    return w->out_of_range ? -1 : found;
}

static int64_t row_evaluate(const Estimator *e, RowRoot *root, const float *state_part,
                            const float *current, const float *actions, int64_t count,
                            float *logit, unsigned char *safe, float *work, int64_t width) {
    if (root->state == 0 && count >= BLOCK) {
        const int ready = root_box_of_row(root->sweep, state_part, current, root->table) == 0;
        root->settled = ready ? root->sweep->root_settled : -1;
        root->state = ready && root_box_pays(root->sweep) ? 1 : -1;
    }
    if (root->state == 1) {
        const int64_t found = root_box_evaluate(root->sweep, actions, count, safe);
        if (found >= 0) return found;
        root->state = -1;
    }
    return evaluate(e, state_part, current, actions, count, logit, safe, work, width);
}

/* The root box's reduced network costs a candidate n1 A + n2 (A + n1) + heads (A + n1 + n2)
 * scalar products; the trunk h0 h1 + h1 heads, vectorised (taken as 8 per product): the root
 * box is used where it is the cheaper. */
static int root_box_pays(const Sweep *w) {
    const BoxLevel *b = w->levels;
    const int64_t A = w->A, n1 = b->n1, n2 = b->n2;
    const int64_t reduced = n1 * A + n2 * (A + n1) + w->heads * (A + n1 + n2);
    return 8 * reduced < w->h0 * w->h1 + w->h1 * w->heads;
}

/* d + b <= 0 of every candidate of one state (flat index row-major, the last axis fastest)
 * into safe [P^A], d into logit [P^A] where it is not NULL (table [A, P]: each axis's
 * squashed points, the last non-decreasing). Returns the number of safe candidates; -1 for a
 * non-finite observation; -2 where the kernel declines (a non-finite point or state part, an
 * unsorted last axis).
 *
 * Along a line of the grid (every axis fixed but the last, which takes its P points x_i) the
 * first layer is z_k(x) = alpha_k x + beta_k, so a ReLU unit is active on one interval of i
 * (found by bisection) and the second Linear layer is affine in x between the points where a
 * unit switches: W2 relu(z(x)) = x Q + P with Q = sum_{k active} alpha_k W2[:, k] and
 * P = sum_{k active} beta_k W2[:, k]. Each line costs one update of (P, Q) per unit active at
 * its start or switching on it and one vector per point, instead of a product by the whole of
 * W2 per candidate. P, Q and (with two trunk layers) the heads run in float64 where the eager
 * network runs float32: d is at least as accurate (it can differ from PyTorch's in its
 * float32 last bits, as PyTorch's does between batch sizes). */
static int64_t sweep_row(Sweep *w, const float *obs, const float *row_current,
                         const float *table, unsigned char *safe_out, float *logit_out,
                         int root_settled) {
    const Estimator *e = w->e;
    const int64_t A = w->A, h0 = w->h0, h1 = w->h1, heads = w->heads, P = w->P, m = w->m;
    const float *xs = table + (A - 1) * P;
    for (int64_t i = 0; i < e->obs_dim; ++i)
        if (!isfinite(obs[i])) return -1;
    for (int64_t i = 0; i < A * P; ++i) if (!isfinite(table[i])) return -2;
    for (int64_t i = 1; i < P; ++i) if (xs[i] < xs[i - 1]) return -2;
    state_part_transposed(e, w->wst, obs, w->scratch, w->scratch + e->obs_dim);
    const float *sp = w->scratch + e->obs_dim;
    for (int64_t k = 0; k < h0; ++k) if (!isfinite(sp[k])) return -2;
    /* the boxes read each axis's range from its end points (the last axis is sorted) */
    if (w->direct && !logit_out && w->levels && axes_sorted(table, A - 1, P))
        return boxes_row(w, sp, row_current, table, safe_out, root_settled);
    double *alpha = w->alpha, *beta = w->beta, *pv = w->pv, *qv = w->qv;
    int64_t *change = w->change, *bucket = w->bucket, *sorted = w->sorted;
    int64_t num_safe = 0;
    w->out_of_range = 0;
    /* Consecutive lines differ in the second-to-last axis's point y only: the units active at
     * a line's first point change little from line to line, so their sums (S = sum beta0_k
     * W2[:, k], Qy = sum gamma_k W2[:, k], Qx = sum alpha_k W2[:, k], with
     * beta_k = beta0_k + gamma_k y) are kept and updated where a unit's activity at the first
     * point (the bisection's own) changed; a line starts with P = b2 + y Qy + S, Q = Qx. */
    double *base = w->base, *gamma = w->gamma, *s0 = w->s0, *qy0 = w->qy0, *qx0 = w->qx0;
    unsigned char *active0 = w->active0;
    for (int64_t k = 0; k < h0; ++k) alpha[k] = (double)e->w_action[k * A + A - 1];
    for (int64_t line = 0; line < w->lines; ++line) {
        const int64_t inner = A >= 2 ? line % P : 0; /* the second-to-last axis's index */
        if (inner == 0) { /* a new block of lines: the other fixed axes' points */
            for (int64_t k = 0; k < h0; ++k) {
                double b = (double)sp[k];
                int64_t rest = line / P;
                for (int64_t d = A - 3; d >= 0; --d) {
                    b += (double)e->w_action[k * A + d] * (double)table[d * P + rest % P];
                    rest /= P;
                }
                base[k] = b;
                gamma[k] = A >= 2 ? (double)e->w_action[k * A + A - 2] : 0.0;
                active0[k] = 0;
            }
            for (int64_t j = 0; j < h1; ++j) { s0[j] = 0.0; qy0[j] = 0.0; qx0[j] = 0.0; }
        }
        const double y = A >= 2 ? (double)table[(A - 2) * P + inner] : 0.0;
        /* every unit at the line's two ends, branch-free (vectorised): a unit whose hyperplane
         * misses the line (the same activity at both ends: most units of a trained estimator
         * on most lines) is settled without a bisection; its activity at the first point is
         * the predicate there whatever the slope's sign */
        const double x_first = (double)xs[0], x_last = (double)xs[P - 1];
        double largest = 0.0; /* |z| on the line is largest at one of its ends */
        unsigned char *first = w->first, *crosses = w->crosses, *toggled = w->toggled;
        for (int64_t k = 0; k < h0; ++k) {
            const double a = alpha[k], b = base[k] + gamma[k] * y;
            beta[k] = b;
            const double zf = a * x_first + b, zl = a * x_last + b;
            const int f = zf > 0.0, l = zl > 0.0;
            first[k] = (unsigned char)f;
            crosses[k] = (unsigned char)(f != l);
            largest = fabs(zf) > largest ? fabs(zf) : largest;
            largest = fabs(zl) > largest ? fabs(zl) : largest;
        }
        w->out_of_range |= !(largest <= SWEEP_RANGE);
        int64_t count = 0; /* the units that cross the line, listed without branches */
        for (int64_t k = 0; k < h0; ++k) { sorted[count] = k; count += crosses[k]; }
        for (int64_t i = 0; i <= P; ++i) bucket[i] = 0;
        int64_t kept = 0;
        for (int64_t c = 0; c < count; ++c) { /* the first point of the other activity */
            const int64_t k = sorted[c];
            const int64_t t = first_with(alpha[k], beta[k], xs, P, !first[k]);
            if (t == 0) first[k] = !first[k]; /* rounding between the two evaluations: */
            else if (t < P) { change[kept] = k; w->at1[kept++] = t; bucket[t + 1] += 1; }
        }
        /* the units active at the first point, where they changed since the last line */
        for (int64_t k = 0; k < h0; ++k) toggled[k] = (unsigned char)(first[k] != active0[k]);
        count = 0;
        for (int64_t k = 0; k < h0; ++k) { sorted[count] = k; count += toggled[k]; }
        for (int64_t c = 0; c < count; ++c) {
            const int64_t k = sorted[c];
            active0[k] = first[k];
            const double sign = first[k] ? 1.0 : -1.0;
            const double sb = sign * base[k], sg = sign * gamma[k], sa = sign * alpha[k];
            const double *col = w->w2t + k * h1;
            for (int64_t j = 0; j < h1; ++j) {
                s0[j] += sb * col[j]; qy0[j] += sg * col[j]; qx0[j] += sa * col[j];
            }
        }
        for (int64_t j = 0; j < h1; ++j) {
            pv[j] = (double)e->biases[0][j] + (y * qy0[j] + s0[j]);
            qv[j] = qx0[j];
        }
        for (int64_t i = 1; i <= P; ++i) bucket[i] += bucket[i - 1]; /* starts by index */
        for (int64_t c = 0; c < kept; ++c) sorted[bucket[w->at1[c]]++] = change[c];
        /* bucket[i] is now the end of index i's switches (they start where i - 1's end) */
        float *in = w->work, *out = w->work + w->width * m;
        int64_t next = 0;
        for (int64_t i = 0; i < P;) {
            for (; next < bucket[i]; ++next) {
                const int64_t k = sorted[next];
                const double sign = active0[k] ? -1.0 : 1.0; /* it switches off, or on */
                const double a = sign * alpha[k], b = sign * beta[k];
                const double *c = w->w2t + k * h1;
                for (int64_t j = 0; j < h1; ++j) { pv[j] += b * c[j]; qv[j] += a * c[j]; }
            }
            int64_t end = i + 1; /* the run of points up to the next switch of the first layer */
            while (end < P && bucket[end] == bucket[end - 1]) ++end;
            if (w->direct && end - i >= RUN_MIN) {
                heads_of_run(w, xs, i, end, in);
            } else {
                for (int64_t q = i; q < end; ++q) heads_of_point(w, (double)xs[q], q, in);
            }
            i = end;
        }
        int64_t width = w->direct ? heads : h1;
        for (int64_t f = 0; f < width; ++f) /* the padding repeats the last point */
            for (int64_t i = P; i < m; ++i) in[f * m + i] = in[f * m + P - 1];
        if (!w->direct) { /* float32 layers as PyTorch's: decline where they overflowed */
            trunk_from(e, 1, &in, &out, &width, m);
            for (int64_t f = 0; f < width; ++f)
                for (int64_t i = 0; i < P; ++i) w->out_of_range |= !isfinite(in[f * m + i]);
        }
        num_safe += logit_out
            ? heads_decide(e, in, width, m, row_current, P, logit_out + line * P, safe_out + line * P)
            : heads_safe(e, in, width, m, row_current, P, safe_out + line * P);
    }
    return w->out_of_range ? -2 : num_safe;
}

/* d + b <= 0 of every candidate of a product grid for each state (axis_actions [rows, A, P])
 * into out_safe [rows, P^A], and d into out_logit where it is not NULL (sweep_row). Returns 0;
 * -1 for a non-finite observation; 2 where the kernel declines. */
int cpf_grid_predicted_safe(int64_t rows, int64_t points, const Estimator *e,
                            const float *observation, const float *current, int64_t num_current,
                            const float *axis_actions, unsigned char *out_safe,
                            float *out_logit, Sweep *cached) {
    if (current_fits(e, current, num_current) != 0) return 2;
    Sweep own, *w = cached ? cached : &own; /* the caller's cached state, else this call's */
    int status = cached ? sweep_refresh(cached, e, points) : sweep_init(&own, e, points);
    const int64_t n = w->lines * points;
    for (int64_t r = 0; r < rows && status == 0; ++r) {
        const int64_t found = sweep_row(w, observation + r * e->obs_dim,
                                        current ? current + r * num_current : NULL,
                                        axis_actions + r * w->A * points, out_safe + r * n,
                                        out_logit ? out_logit + r * n : NULL, -1);
        if (found < 0) status = found == -1 ? -1 : 2;
    }
    if (!cached) sweep_free(&own);
    return status;
}

/* The fixed axes' part of a candidate's log mass on a line: their log masses summed left to
 * right (the first axis slowest), as the grid's outer sum; 0 for one axis. */
static double line_part(const double *alm, int64_t line, int64_t A, int64_t P) {
    int64_t index[A > 1 ? A - 1 : 1];
    axis_indices(line, A - 1, P, index);
    double part = 0.0;
    for (int64_t d = 0; d + 1 < A; ++d)
        part = d == 0 ? alm[index[0]] : part + alm[d * P + index[d]];
    return part;
}


static void decide_scratch_free(DecideScratch *s) {
    free(s->lm); free(s->row_safe); free(s->own_mass); free(s->line_value);
    free(s->line_parts); free(s->line_weight); free(s->line_scale); free(s->point_weight);
}

/* 0, or 2 out of memory (then decide_scratch_free). */
static int decide_scratch_init(DecideScratch *s, int64_t n, int64_t A, int64_t P) {
    const int64_t num_lines = n / (P > 0 ? P : 1) + 1;
    s->lm = (double *)malloc(sizeof(double) * (size_t)(n > 0 ? n : 1));
    s->row_safe = (unsigned char *)malloc((size_t)(n > 0 ? n : 1));
    s->own_mass = (double *)malloc(sizeof(double) * (size_t)(A * P > 0 ? A * P : 1));
    s->line_value = (double *)malloc(sizeof(double) * (size_t)num_lines);
    s->line_parts = (double *)malloc(sizeof(double) * (size_t)num_lines);
    s->line_weight = (double *)malloc(sizeof(double) * (size_t)num_lines);
    s->line_scale = (double *)malloc(sizeof(double) * (size_t)num_lines);
    s->point_weight = (double *)malloc(sizeof(double) * (size_t)(P > 0 ? P : 1));
    return s->lm && s->row_safe && s->own_mass && s->line_value && s->line_parts
           && s->line_weight && s->line_scale && s->point_weight ? 0 : 2;
}

/* The full grid's decision of batch row r from the sweep's safe set (eq. 3): candidate log
 * masses lm = sum_d axis_log_mass[d][i_d] (left to right, as the grid's outer sum); RANDOM
 * (uniform not NULL) the first index whose running sum of exp(lm - M) over the safe
 * candidates exceeds *uniform times their total (M: their largest lm), DETERMINISTIC the safe
 * index of the largest lm, the lowest of equals. An infeasible row (no safe candidate): index
 * -1, the highest-mass candidate's action, zero safe mass. row_log_mass: the row's axis log
 * masses [A, P]; NULL (RANDOM): computed from its scales as the grid's log_normal_cell_mass.
 * root_settled >= 0: the sweep's root box is this row's already (the first round's). Without
 * need_mode an infeasible row's action is left unwritten (its caller's: the actor's), and so
 * no mass is computed for it. The outputs are the row's own: index, action [A], the safe share of the n candidates, the safe
 * mass exp(M) * total and its fraction of the grid's mass (float32, as the filter reports
 * them). Returns 0; -1 for a non-finite observation; 2 where the kernel declines. */
static int decide_row(Sweep *w, DecideScratch *s, int64_t r, const float *observation,
                      const float *current, int64_t num_current, const float *axis_actions,
                      const double *row_log_mass, const double *offsets, double half_step,
                      const float *scale, const double *uniform, int root_settled,
                      int need_mode, int64_t *out_index, float *out_action,
                      float *out_accept_rate, float *out_safe_mass, float *out_fraction) {
    const Estimator *e = w->e;
    const int64_t A = w->A, P = w->P, n = w->lines * w->P;
    double *lm = s->lm, *own_mass = s->own_mass, *line_value = s->line_value;
    double *line_parts = s->line_parts, *line_weight = s->line_weight;
    double *line_scale = s->line_scale, *point_weight = s->point_weight;
    unsigned char *row_safe = s->row_safe;
    const float *table = axis_actions + r * A * P;
    const int64_t found = sweep_row(w, observation + r * e->obs_dim,
                                    current ? current + r * num_current : NULL, table,
                                    row_safe, NULL, root_settled);
    if (found < 0) return found == -1 ? -1 : 2;
    if (found == 0 && !need_mode) { /* infeasible, its action the caller's: no mass needed */
        out_index[0] = -1;
        out_accept_rate[0] = 0.0f;
        out_safe_mass[0] = 0.0f;
        out_fraction[0] = 0.0f;
        return 0;
    }
    if (!row_log_mass) /* the cells' log masses from the row's scales (RANDOM) */
        for (int64_t d = 0; d < A; ++d) {
            const double sigma = (double)scale[r * A + d];
            if (!(sigma > 0.0) || !isfinite(sigma)) return 2;
            EdgeMemo memo = EDGE_MEMO_EMPTY;
            for (int64_t j = 0; j < P; ++j)
                own_mass[d * P + j] = log_cell_mass((offsets[j] - half_step) / sigma,
                                                    (offsets[j] + half_step) / sigma, &memo);
        }
    const double *alm = row_log_mass ? row_log_mass : own_mass;
    const double *last = alm + (A - 1) * P;
    /* a NaN (or +inf, which a log mass cannot be) goes to the eager path, whose check
     * names it */
    for (int64_t i = 0; i < A * P; ++i)
        if (alm[i] != alm[i] || alm[i] == INFINITY) return 2;
    /* the mode: a candidate's log mass is fl(part + last[i]) (the fixed axes' part summed
     * left to right, the first axis slowest), monotone in last[i], so each line's largest
     * is fl(part + max last) and the grid's largest M is the first line's that reaches
     * it; the mode is that line's first index of value M (the lowest flat index of M, as
     * a pass over every candidate finds) */
    double last_max = -INFINITY;
    for (int64_t i = 0; i < P; ++i) last_max = last[i] > last_max ? last[i] : last_max;
    const int64_t lines = n / P;
    double top = -INFINITY, top_safe = -INFINITY;
    int64_t mode = 0, best = -1, mode_line = 0;
    for (int64_t line = 0; line < lines; ++line) {
        line_parts[line] = line_part(alm, line, A, P);
        const double v = A == 1 ? last_max : line_parts[line] + last_max;
        if (v > top) { top = v; mode_line = line; }
    }
    for (int64_t i = 0; i < P; ++i)
        if ((A == 1 ? last[i] : line_parts[mode_line] + last[i]) == top) {
            mode = mode_line * P + i;
            break;
        }
    /* the safe mode (DETERMINISTIC's choice) line by line: a line's largest safe log mass
     * is fl(part + its largest safe last[i]) (monotone), the first line of the largest
     * wins, and in it the first safe index of that value: the lowest flat index of the
     * largest safe log mass, as a pass over every candidate finds */
    int64_t best_line = -1;
    for (int64_t line = 0; line < lines && found > 0; ++line) {
        const unsigned char *line_safe = row_safe + line * P;
        double safe_max = -INFINITY;
        for (int64_t i = 0; i < P; ++i)
            safe_max = line_safe[i] && last[i] > safe_max ? last[i] : safe_max;
        line_value[line] = -INFINITY;
        if (safe_max == -INFINITY) continue; /* no safe candidate of mass on this line */
        line_value[line] = A == 1 ? safe_max : line_parts[line] + safe_max;
        if (line_value[line] > top_safe) { top_safe = line_value[line]; best_line = line; }
    }
    if (best_line >= 0) {
        const unsigned char *line_safe = row_safe + best_line * P;
        for (int64_t i = 0; i < P; ++i)
            if (line_safe[i]
                && (A == 1 ? last[i] : line_parts[best_line] + last[i]) == top_safe) {
                best = best_line * P + i;
                break;
            }
    }
    if (top == -INFINITY) return 2; /* no mass: eager */
    /* the grid's log mass from its axes (a product), the safe weights over the safe set */
    double log_total = 0.0, safe_total = 0.0;
    for (int64_t d = 0; d < A; ++d) {
        double most = -INFINITY, sum = 0.0;
        for (int64_t i = 0; i < P; ++i) most = alm[d * P + i] > most ? alm[d * P + i] : most;
        for (int64_t i = 0; i < P; ++i) sum += exp(alm[d * P + i] - most);
        log_total += most + log(sum);
    }
    /* a safe candidate's weight exp(part + last[i] - M) (M: the largest safe log mass) is
     * exp(part + max last - M) exp(last[i] - max last): one exp per line and per point
     * instead of per candidate, equal to float64 rounding. Where a line's largest log
     * mass is more than 600 above M (a factor beyond float64's range in the first term),
     * each candidate's own exp instead. */
    const int product = best >= 0 && top - top_safe <= 600.0;
    if (product) {
        for (int64_t i = 0; i < P; ++i) point_weight[i] = exp(last[i] - last_max);
        for (int64_t line = 0; line < lines; ++line) {
            line_weight[line] = 0.0;
            if (line_value[line] == -INFINITY) continue;
            const unsigned char *line_safe = row_safe + line * P;
            double sum = 0.0;
            for (int64_t i = 0; i < P; ++i) sum += line_safe[i] ? point_weight[i] : 0.0;
            const double line_top = A == 1 ? last_max : line_parts[line] + last_max;
            line_scale[line] = exp(line_top - top_safe);
            line_weight[line] = line_scale[line] * sum;
            safe_total += line_weight[line];
        }
    } else if (best >= 0) {
        for (int64_t c = 0; c < n; ++c)
            if (row_safe[c]) { /* exp underflows to 0 below -745.2: skip it there */
                const double v = A == 1 ? last[c % P] : line_parts[c / P] + last[c % P];
                const double gap = v - top_safe;
                lm[c] = gap > -746.0 ? exp(gap) : 0.0;
                safe_total += lm[c];
            }
    }
    int64_t pick = best;
    if (best >= 0 && uniform) {
        /* the first safe index whose running weight exceeds u times the total */
        const double target = *uniform * safe_total;
        double running = 0.0;
        int64_t last_weighted = best;
        pick = -1;
        for (int64_t line = 0; line < lines && pick < 0; ++line) {
            const unsigned char *line_safe = row_safe + line * P;
            if (product) {
                if (!(line_weight[line] > 0.0)) continue;
                if (running + line_weight[line] <= target && line + 1 < lines) {
                    running += line_weight[line];
                    for (int64_t i = P - 1; i >= 0; --i)
                        if (line_safe[i] && line_scale[line] * point_weight[i] > 0.0) {
                            last_weighted = line * P + i;
                            break;
                        }
                    continue;
                }
                for (int64_t i = 0; i < P; ++i) {
                    if (!line_safe[i]) continue;
                    const double weight = line_scale[line] * point_weight[i];
                    if (weight > 0.0) last_weighted = line * P + i;
                    running += weight;
                    if (running > target) { pick = line * P + i; break; }
                }
            } else {
                for (int64_t i = 0; i < P; ++i) {
                    const int64_t c = line * P + i;
                    if (!line_safe[i]) continue;
                    if (lm[c] > 0.0) last_weighted = c;
                    running += lm[c];
                    if (running > target) { pick = c; break; }
                }
            }
        }
        if (pick < 0) pick = last_weighted; /* rounding: the last safe candidate of weight */
    }
    const int64_t chosen = best >= 0 ? pick : mode;
    out_index[0] = best >= 0 ? pick : -1;
    int64_t index[A];
    axis_indices(chosen, A, P, index);
    for (int64_t d = 0; d < A; ++d) out_action[d] = table[d * P + index[d]];
    out_accept_rate[0] = (float)((double)found / (double)n);
    if (best >= 0) {
        out_safe_mass[0] = (float)exp(top_safe + log(safe_total));
        out_fraction[0] = (float)exp(top_safe + log(safe_total) - log_total);
    } else {
        out_safe_mass[0] = 0.0f;
        out_fraction[0] = 0.0f;
    }
    return 0;
}

/* The full grid's decision (decide_row) of `count` rows: the batch rows row_list[u] (every
 * row 0..count-1 where it is NULL), whose axis_log_mass [count, A, P] (NULL: RANDOM's own from
 * the scales [rows, A]) and uniforms are the u-th, as are the outputs: out_index, out_action
 * [count, A], out_accept_rate, out_safe_mass, out_fraction. Returns as
 * cpf_grid_predicted_safe. */
int cpf_grid_decide(int64_t count, const int64_t *row_list, int64_t points, const Estimator *e,
                    const float *observation, const float *current, int64_t num_current,
                    const float *axis_actions, const double *axis_log_mass,
                    const double *offsets, double half_step, const float *scale,
                    const double *uniforms, int64_t *out_index, float *out_action,
                    float *out_accept_rate, float *out_safe_mass, float *out_fraction,
                    Sweep *cached) {
    if (current_fits(e, current, num_current) != 0) return 2;
    Sweep own, *w = cached ? cached : &own; /* the caller's cached state, else this call's */
    int status = cached ? sweep_refresh(cached, e, points) : sweep_init(&own, e, points);
    DecideScratch scratch = {0};
    if (status == 0) status = decide_scratch_init(&scratch, w->lines * points, w->A, points);
    const int64_t A = w->A, P = points;
    for (int64_t u = 0; u < count && status == 0; ++u)
        status = decide_row(w, &scratch, row_list ? row_list[u] : u, observation, current,
                            num_current, axis_actions,
                            axis_log_mass ? axis_log_mass + u * A * P : NULL, offsets,
                            half_step, scale, uniforms ? uniforms + u : NULL, -1, 1,
                            out_index + u, out_action + u * A, out_accept_rate + u,
                            out_safe_mass + u, out_fraction + u);
    decide_scratch_free(&scratch);
    if (!cached) sweep_free(&own);
    return status;
}
