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
 * unsafe (the caller calls again with them).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    int64_t obs_dim, action_dim, num_layers; /* num_layers: trunk Linear layers */
    const int64_t *widths; /* [num_layers + 1]: widths[0] = first hidden, last = heads */
    const float *obs_loc, *obs_scale, *w_state, *w_action, *b_first;
    const float *const *weights, *const *biases; /* trunk Linear layers */
    float max_change; /* inf: unbounded */
    const float *bias; /* the calibration bias (a one-element buffer) */
} Estimator;

#define BLOCK 16 /* candidates per vector of accumulators (one AVX-512 register) */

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
    for (int64_t l = 0; l < e->num_layers; ++l) {
        const int64_t next = e->widths[l + 1];
        const int last = l == e->num_layers - 1;
        linear_layer(e->weights[l], e->biases[l], width, next, in, out, m, !last);
        float *t = in; in = out; out = t;
        width = next;
    }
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

static int64_t max_width(const Estimator *e) {
    int64_t w = e->widths[0];
    for (int64_t l = 1; l <= e->num_layers; ++l) w = e->widths[l] > w ? e->widths[l] : w;
    return w;
}

static double normal_cdf(double x) { return 0.5 * erfc(-x * M_SQRT1_2); }

/* Phi(hi) - Phi(lo), mirrored to the left tail where it is accurate (as the grid's masses). */
static double cell_mass(double lo, double hi) {
    if (lo > 0.0) { double t = lo; lo = -hi; hi = -t; }
    return normal_cdf(hi) - normal_cdf(lo);
}

/* log of the grid's mass on one axis, log(1 - outside), from the two tails. */
static double inside_log_mass(const double *offsets, int64_t points, double half_step,
                              double sigma) {
    const double outside = normal_cdf((offsets[0] - half_step) / sigma)
                           + normal_cdf(-(offsets[points - 1] + half_step) / sigma);
    return log1p(-outside);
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
 * row also evaluates the given uniform grid draws: their safe share is out_accept_rate. */
int cpf_gaussian_first_round(
    int64_t rows, int64_t num_axes, int64_t points, int64_t k, const Estimator *e,
    const float *observation, const float *current, int64_t num_current,
    const double *offsets, double half_step, const float *loc, const float *scale,
    const double *axis_log_mass, const float *axis_actions, const double *uniforms,
    int64_t *out_index, float *out_action, float *out_fraction, float *out_safe_mass,
    float *out_alpha, int64_t *out_evaluated, int64_t *out_draws, unsigned char *out_safe,
    unsigned char *out_decided, int64_t num_uniform, const int64_t *uniform_index,
    float *out_accept_rate) {
    const int64_t A = e->action_dim, width = max_width(e);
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
    if (!work || !uniform_actions || !uniform_safe || !uniform_logit || !scratch || !actions
        || !logit || !safe || !chosen || !cdf || !top || !top_index || !order || !rank)
        status = 2; /* out of memory: the eager path */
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
                for (int64_t j = 0; j < points; ++j) {
                    total += cell_mass((offsets[j] - half_step) / sigma,
                                       (offsets[j] + half_step) / sigma);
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
            for (int64_t c = 0; c < k; ++c) {
                int64_t rest = top_index[c];
                for (int64_t d = num_axes - 1; d >= 0; --d) {
                    chosen[c * num_axes + d] = rest % points;
                    rest /= points;
                }
            }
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
        state_part_of(e, obs, scratch, scratch + e->obs_dim);
        const float *state_part = scratch + e->obs_dim;
        if (num_uniform > 0) { /* the accept rate's uniform draws, for every row */
            for (int64_t c = 0; c < num_uniform; ++c) {
                int64_t rest = uniform_index[r * num_uniform + c];
                for (int64_t d = num_axes - 1; d >= 0; --d) {
                    uniform_actions[c * A + d] = table[d * points + rest % points];
                    rest /= points;
                }
            }
            const int64_t num_safe = evaluate(e, state_part, row_current, uniform_actions,
                                              num_uniform, uniform_logit, uniform_safe, work,
                                              width);
            out_accept_rate[r] = (float)((double)num_safe / (double)num_uniform);
        }
        int64_t pick = -1;
        if (uniforms) {
            const int64_t num_safe = evaluate(e, state_part, row_current, actions, k, logit,
                                              row_safe, work, width);
            out_evaluated[r] = k;
            if (num_safe == 0) { all_decided = 0; continue; } /* handed to the eager rounds */
            const unsigned char *safe = row_safe;
            for (int64_t c = 0; c < k; ++c) if (safe[c]) { pick = c; break; }
            const double fraction = (double)num_safe / (double)k;
            out_fraction[r] = (float)fraction;
            out_safe_mass[r] = (float)(fraction * (1.0 - alpha));
        } else if (!axis_log_mass) {
            evaluate(e, state_part, row_current, actions, 1, logit, safe, work, width);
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
                evaluate(e, state_part, row_current, actions + start * A, end - start,
                         logit + start, safe + start, work, width);
                for (int64_t c = start; c < end; ++c) if (safe[c] && top[c] > best) best = top[c];
                if (best > -INFINITY && best > top[end - 1]) break;
            }
            out_evaluated[r] = end;
            /* the candidates not evaluated count as unsafe: none of them can be the answer */
            for (int64_t c = 0; c < k; ++c) row_safe[c] = c < end ? safe[c] : 0;
            if (!(best > -INFINITY && best > top[end - 1])) { all_decided = 0; continue; }
            for (int64_t c = 0; c < end; ++c)
                if (safe[c] && top[c] == best && (pick < 0 || top_index[c] < top_index[pick]))
                    pick = c;
            out_fraction[r] = NAN;
            out_safe_mass[r] = NAN;
        }
        out_decided[r] = 1;
        out_index[r] = out_draws[r * k + pick];
        for (int64_t d = 0; d < A; ++d) out_action[r * A + d] = actions[pick * A + d];
    }
    free(work); free(scratch); free(actions); free(logit); free(safe); free(chosen); free(cdf);
    free(top); free(top_index); free(order); free(rank);
    free(uniform_actions); free(uniform_safe); free(uniform_logit);
    return status == 1 && !all_decided ? 0 : status;
}

/* d + b <= 0 of m candidates per state (actions [rows, m, A]) into out_safe [rows, m]; the
 * estimator as in the first round, BLOCK * 16 candidates per pass. Returns 0, or -1 for a
 * non-finite observation (the caller's eager path raises the clear error). */
int cpf_predicted_safe(int64_t rows, int64_t m, const Estimator *e, const float *observation,
                       const float *current, int64_t num_current, const float *actions,
                       unsigned char *out_safe) {
    const int64_t A = e->action_dim, width = max_width(e), pass = BLOCK * 16;
    float *work = (float *)malloc(sizeof(float) * (size_t)(2 * width * pass));
    float *scratch = (float *)malloc(sizeof(float) * (size_t)(e->obs_dim + e->widths[0]));
    float *logit = (float *)malloc(sizeof(float) * (size_t)pass);
    int status = (!work || !scratch || !logit) ? -1 : 0;
    for (int64_t r = 0; r < rows && status == 0; ++r) {
        const float *obs = observation + r * e->obs_dim;
        for (int64_t i = 0; i < e->obs_dim; ++i)
            if (!isfinite(obs[i])) status = -1;
        if (status) break;
        state_part_of(e, obs, scratch, scratch + e->obs_dim);
        const float *row_current = current ? current + r * num_current : NULL;
        for (int64_t start = 0; start < m; start += pass) {
            const int64_t count = m - start < pass ? m - start : pass;
            evaluate(e, scratch + e->obs_dim, row_current, actions + (r * m + start) * A, count,
                     logit, out_safe + r * m + start, work, width);
        }
    }
    free(work); free(scratch); free(logit);
    return status;
}
