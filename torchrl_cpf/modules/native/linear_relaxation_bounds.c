/* Linear-relaxation bounds of a ReLU MLP over boxes of its second input, in float64: the
 * arithmetic of torchrl_cpf.modules.linear_relaxation_bounds.split_mlp_bounds in one call.
 *
 * The network is first(fixed, x) = W0 fixed + W1 x + b0 followed by a trunk of ReLU and linear
 * layers. Every neuron carries a lower and an upper affine form in the box coordinates
 * t in [-1, 1]^A (x = mid + rad * t), A coefficient rows then the constant row; a linear layer
 * maps the pair by W (C) and |W| (R), a ReLU by the chord and the lambda relaxation, and each
 * layer's range is the tighter of the forms' extremes and interval propagation. With rounding,
 * the bound on |float32 output - exact output| is carried as in the Python function (Higham's
 * gamma_{k+1} (|W| |x| + |b|) per layer, plus the inputs' error through |W|). The Python
 * module's docstring has the derivation; this file keeps its operations and their NaN
 * behaviour (torch.minimum / maximum propagate NaN; a NaN error widens to the whole line), in
 * another summation order, which its float64 rounding argument covers.
 *
 * Matrices come transposed ([in, out], row-major), so a product is a sum of rows of W^T scaled
 * by the inputs (rows_times).
 *
 * cpf_interval_mlp_bounds is the interval counterpart (BCQPerturbation.bounds). At the end,
 * two calls make the Python steps around these kernels in C: cpf_latent_action_boxes (BCQ's
 * proof boxes, decoder then perturbation) and cpf_margin_bounds (the estimator's d after its
 * trunk). These two split a call's boxes into parts on threads (parallel_parts.c): a box's
 * bounds depend on its state and box only (a product's skipped inputs are exact zeros), so
 * they do not depend on the number of threads. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "parallel_parts.h"

typedef double Lanes4 __attribute__((vector_size(32))); /* 4 doubles: one AVX2 register */

static inline Lanes4 load4(const double *p) {
    Lanes4 v;
    memcpy(&v, p, sizeof v);
    return v;
}
static inline void store4(double *p, Lanes4 v) { memcpy(p, &v, sizeof v); }
static inline Lanes4 splat4(double x) { return (Lanes4){x, x, x, x}; }

/* out[i, :] = X[i, :] @ WT (+ bias) for the rows i of one panel (at most PANEL_ROWS, so that
 * they stay in the cache): 8 output columns by 6 rows per block (12 accumulators), the
 * columns' slice of WT reused from the cache by every block of rows. With `skip`, the inputs
 * k that are zero in every row of a block are left out of its sums (ReLUs off on the whole
 * box, forms that do not depend on a unit): exact where WT is finite (0 * w = 0). */
#define PANEL_ROWS 48
#define PART_BOXES 2 /* the fewest boxes of a call's part on a thread of its own */
#define PANEL_GROUPS (PANEL_ROWS / 6 + 5)

static void panel_times(const double *restrict X, int64_t rows, int64_t n_in,
                        const double *restrict WT, int64_t n_out, const double *restrict bias,
                        double *restrict out, int skip, int32_t *restrict active) {
    const int64_t blocks = rows / 6, groups = blocks + rows % 6;
    int64_t count[PANEL_GROUPS];
    for (int64_t g = 0; g < groups; g++) { /* group g: rows 6g..6g+5, then single rows */
        const int64_t first = g < blocks ? 6 * g : 6 * blocks + (g - blocks);
        const int64_t size = g < blocks ? 6 : 1;
        int32_t *list = active + g * n_in;
        int64_t c = 0;
        for (int64_t k = 0; k < n_in; k++) {
            int nonzero = !skip;
            for (int64_t r = 0; r < size && !nonzero; r++) nonzero = X[(first + r) * n_in + k] != 0.0;
            if (nonzero) list[c++] = (int32_t)k;
        }
        count[g] = c;
    }
    int64_t o = 0;
    for (; o + 8 <= n_out; o += 8) {
        const Lanes4 b0 = bias ? load4(bias + o) : splat4(0.0);
        const Lanes4 b1 = bias ? load4(bias + o + 4) : splat4(0.0);
        for (int64_t g = 0; g < blocks; g++) {
            const int64_t i = 6 * g;
            const int32_t *list = active + g * n_in;
            Lanes4 a[6][2];
            for (int r = 0; r < 6; r++) {
                a[r][0] = b0;
                a[r][1] = b1;
            }
            const double *x = X + i * n_in;
            for (int64_t kk = 0; kk < count[g]; kk++) {
                const int64_t k = list[kk];
                const double *wp = WT + k * n_out + o;
                const Lanes4 w0 = load4(wp), w1 = load4(wp + 4);
                for (int r = 0; r < 6; r++) {
                    const Lanes4 s = splat4(x[r * n_in + k]);
                    a[r][0] += s * w0;
                    a[r][1] += s * w1;
                }
            }
            for (int r = 0; r < 6; r++) {
                store4(out + (i + r) * n_out + o, a[r][0]);
                store4(out + (i + r) * n_out + o + 4, a[r][1]);
            }
        }
        for (int64_t g = blocks; g < groups; g++) {
            const int64_t i = 6 * blocks + (g - blocks);
            const int32_t *list = active + g * n_in;
            Lanes4 a0 = b0, a1 = b1;
            const double *x = X + i * n_in;
            for (int64_t kk = 0; kk < count[g]; kk++) {
                const int64_t k = list[kk];
                const Lanes4 s = splat4(x[k]);
                a0 += s * load4(WT + k * n_out + o);
                a1 += s * load4(WT + k * n_out + o + 4);
            }
            store4(out + i * n_out + o, a0);
            store4(out + i * n_out + o + 4, a1);
        }
    }
    for (; o < n_out; o++)
        for (int64_t i = 0; i < rows; i++) {
            const int64_t g = i < 6 * blocks ? i / 6 : blocks + (i - 6 * blocks);
            const int32_t *list = active + g * n_in;
            double a = bias ? bias[o] : 0.0;
            const double *x = X + i * n_in;
            for (int64_t kk = 0; kk < count[g]; kk++) a += x[list[kk]] * WT[list[kk] * n_out + o];
            out[i * n_out + o] = a;
        }
}

/* out[i, :] = X[i, :] @ WT (+ bias), rows i < rows; X [rows, n_in], WT [n_in, n_out];
 * `active`: scratch of PANEL_GROUPS * n_in indices. */
static void rows_times(const double *restrict X, int64_t rows, int64_t n_in,
                       const double *restrict WT, int64_t n_out, const double *restrict bias,
                       double *restrict out, int skip, int32_t *restrict active) {
    for (int64_t p = 0; p < rows; p += PANEL_ROWS)
        panel_times(X + p * n_in, rows - p < PANEL_ROWS ? rows - p : PANEL_ROWS, n_in, WT,
                    n_out, bias, out + p * n_out, skip, active);
}

/* A call's scratch: `doubles` values and the products' index lists for inputs of at most
 * `width`. Returns 0, or -1 (nothing allocated) when out of memory. */
static int scratch_new(size_t doubles, int64_t width, double **buf, int32_t **active) {
    *buf = malloc(sizeof(double) * doubles);
    *active = malloc(sizeof(int32_t) * PANEL_GROUPS * (size_t)(width > 0 ? width : 1));
    if (*buf && *active) return 0;
    free(*buf);
    free(*active);
    return -1;
}

/* torch.minimum / torch.maximum: NaN if either is NaN. */
static inline double nan_min(double a, double b) {
    return (isnan(a) || isnan(b)) ? NAN : (a < b ? a : b);
}
static inline double nan_max(double a, double b) {
    return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b);
}
/* clamp_min(x, 0): NaN stays NaN. */
static inline double clamp0(double x) { return x < 0.0 ? 0.0 : x; }
/* interval_bounds.widen's error: NaN and infinities make the whole line. */
static inline double whole_line(double e) { return (isnan(e) || isinf(e)) ? INFINITY : e; }

static inline double gamma_of(int64_t n, double u) {
    double nu = (double)n * u;
    return nu < 1.0 ? nu / (1.0 - nu) : INFINITY;
}

/* interval_bounds.rounding_error for a float32 sum of `terms` products of absolute sum `size`. */
static inline double rounding_error(double size, double g, int64_t terms, double tiny_eps,
                                    double dtype_max) {
    double error = g * size + (double)terms * tiny_eps;
    return size * (1.0 + g) >= dtype_max ? INFINITY : error;
}

/* Bounds [R, m, n_out] of trunk(first(fixed, x)) over each box [lower, upper] (as
 * split_mlp_bounds). fixed [R, d0]; fixed_radius [R, d0] or NULL; lower, upper [R, m, A];
 * w0t, abs_w0t [d0, n0]; w1t, abs_w1t [A, n0]; b0, abs_b0 [n0]. The trunk: num_ops entries,
 * ops[i] = 0 for a ReLU, else the output width of a linear layer whose transposed weights,
 * their absolute values, bias and absolute bias (NULL for none) are the next entries of wt, abs_wt,
 * bias, abs_bias. rounding: carry the float32 network's rounding (u: its products' unit
 * roundoff; tiny_eps = smallest normal * eps and dtype_max of its dtype); finite_weights: every
 * weight is finite, so the products may leave out inputs that are zero (exact then: 0 * w = 0;
 * biases are added, never multiplied). Returns 0, or -1 when out of memory. */
int cpf_split_mlp_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                         const double *fixed_radius, const double *lower, const double *upper,
                         int64_t n0, const double *w0t, const double *abs_w0t, const double *w1t,
                         const double *abs_w1t, const double *b0, const double *abs_b0,
                         int64_t num_ops, const int64_t *ops, const double *const *wt,
                         const double *const *abs_wt, const double *const *bias,
                         const double *const *abs_bias, int rounding, double u,
                         double tiny_eps, double dtype_max, int finite_weights,
                         double *low_out, double *high_out) {
    const int64_t boxes = R * m, P = A + 1;
    int64_t width = n0;
    for (int64_t i = 0; i < num_ops; i++)
        if (ops[i] > width) width = ops[i];
    const int carry = rounding || fixed_radius != NULL;
    /* forms [boxes][P][width] (lower, upper), low / high / error [boxes][width], the products'
     * inputs and outputs ([boxes][P + 1] rows through W, [boxes][P + 3] through |W|), the
     * first layer's per-row parts */
    size_t n_forms = (size_t)boxes * P * width, n_vec = (size_t)boxes * width;
    size_t n_rows = (size_t)boxes * (2 * P + 4) * width;
    double *buf;
    int32_t *active;
    if (scratch_new(2 * n_forms + 3 * n_vec + 2 * n_rows + 3 * (size_t)n0 + (size_t)d0,
                    width > d0 ? width : d0, &buf, &active))
        return -1;
    const int skip = finite_weights;
    double *fl = buf, *fu = fl + n_forms, *low = fu + n_forms, *high = low + n_vec;
    double *err = high + n_vec, *xin = err + n_vec, *xout = xin + n_rows;
    double *state = xout + n_rows, *fixed_err = state + n0, *fixed_size = fixed_err + n0;
    double *fmag = fixed_size + n0;

    /* the first layer: exact affine forms, and its error (split_linear_error) */
    const double g_first = gamma_of(d0 + A + 2, u);
    for (int64_t r = 0; r < R; r++) {
        const double *s = fixed + r * d0;
        rows_times(s, 1, d0, w0t, n0, b0, state, skip, active);
        if (carry) {
            for (int64_t j = 0; j < n0; j++) fixed_err[j] = 0.0;
            for (int64_t k = 0; k < d0; k++) fmag[k] = fabs(s[k]);
            if (fixed_radius) {
                const double *radius = fixed_radius + r * d0;
                rows_times(radius, 1, d0, abs_w0t, n0, NULL, fixed_err, skip, active);
                for (int64_t k = 0; k < d0; k++) fmag[k] += radius[k];
            }
            if (rounding) /* the first layer's rounding needs the state's magnitude */
                rows_times(fmag, 1, d0, abs_w0t, n0, abs_b0, fixed_size, skip, active);
        }
        for (int64_t j = 0; j < m; j++) {
            const int64_t bx = r * m + j;
            const double *lo = lower + bx * A, *hi = upper + bx * A;
            double *fL = fl + bx * P * width, *fU = fu + bx * P * width;
            double *cst = fL + A * width;
            for (int64_t n = 0; n < n0; n++) cst[n] = state[n];
            for (int64_t k = 0; k < A; k++) {
                const double mid = (lo[k] + hi[k]) / 2, rad = (hi[k] - lo[k]) / 2;
                const double *wk = w1t + k * n0;
                double *row = fL + k * width;
                for (int64_t n = 0; n < n0; n++) {
                    row[n] = rad * wk[n];
                    cst[n] += mid * wk[n];
                }
            }
            memcpy(fU, fL, sizeof(double) * P * width);
            double *lw = low + bx * width, *hg = high + bx * width, *e = err + bx * width;
            for (int64_t n = 0; n < n0; n++) {
                double spread = 0.0;
                for (int64_t k = 0; k < A; k++) spread += fabs(fL[k * width + n]);
                lw[n] = cst[n] - spread;
                hg[n] = cst[n] + spread;
            }
            if (carry) {
                for (int64_t n = 0; n < n0; n++) e[n] = fixed_radius ? fixed_err[n] : 0.0;
                if (rounding) {
                    for (int64_t n = 0; n < n0; n++) {
                        double size = fixed_size[n];
                        for (int64_t k = 0; k < A; k++)
                            size += nan_max(fabs(lo[k]), fabs(hi[k])) * abs_w1t[k * n0 + n];
                        e[n] += rounding_error(size, g_first, d0 + A + 2, tiny_eps, dtype_max);
                    }
                }
            }
        }
    }

    int64_t n_in = n0, layer = 0;
    int nonnegative = 0;
    for (int64_t op = 0; op < num_ops; op++) {
        if (ops[op] == 0) { /* ReLU */
            for (int64_t bx = 0; bx < boxes; bx++) {
                double *lw = low + bx * width, *hg = high + bx * width, *e = err + bx * width;
                double *fL = fl + bx * P * width, *fU = fu + bx * P * width;
                for (int64_t n = 0; n < n_in; n++) {
                    const double l = lw[n], h = hg[n];
                    const int on = l >= 0, off = h <= 0, unstable = !(on || off);
                    const double chord = unstable ? h / (h - l < 1e-300 ? 1e-300 : h - l)
                                                  : (double)on;
                    const double lam = unstable ? (double)(h >= -l) : (double)on;
                    for (int64_t k = 0; k < P; k++) {
                        fL[k * width + n] *= lam;
                        fU[k * width + n] *= chord;
                    }
                    fU[A * width + n] -= unstable ? chord * l : 0.0;
                    if (carry) e[n] = nan_min(e[n], clamp0(h + e[n]));
                    lw[n] = clamp0(l);
                    hg[n] = clamp0(h);
                }
            }
            nonnegative = 1;
            continue;
        }
        const int64_t n_out = ops[op];
        const double *W = wt[layer], *Wa = abs_wt[layer], *b = bias[layer], *ba = abs_bias[layer];
        layer++;
        /* rows through W: P centre forms, then the box centre; through |W|: P radius forms,
         * the box radius, then (carried) the error and the values' magnitude */
        const int64_t through_w = P + 1, through_abs = P + 1 + (carry ? 1 : 0) +
                                                      (carry && rounding ? 1 : 0);
        double *xa = xin, *xb = xin + boxes * through_w * n_in;
        for (int64_t bx = 0; bx < boxes; bx++) {
            const double *fL = fl + bx * P * width, *fU = fu + bx * P * width;
            const double *lw = low + bx * width, *hg = high + bx * width, *e = err + bx * width;
            double *ra = xa + bx * through_w * n_in, *rb = xb + bx * through_abs * n_in;
            for (int64_t k = 0; k < P; k++)
                for (int64_t n = 0; n < n_in; n++) {
                    ra[k * n_in + n] = (fL[k * width + n] + fU[k * width + n]) * 0.5;
                    rb[k * n_in + n] = (fU[k * width + n] - fL[k * width + n]) * 0.5;
                }
            for (int64_t n = 0; n < n_in; n++) {
                ra[P * n_in + n] = (lw[n] + hg[n]) / 2;
                rb[P * n_in + n] = (hg[n] - lw[n]) / 2;
            }
            if (carry) {
                for (int64_t n = 0; n < n_in; n++) rb[(P + 1) * n_in + n] = e[n];
                if (rounding)
                    for (int64_t n = 0; n < n_in; n++)
                        rb[(P + 2) * n_in + n] =
                            nonnegative ? hg[n] + e[n]
                                        : nan_max(fabs(lw[n] - e[n]), fabs(hg[n] + e[n]));
            }
        }
        double *ya = xout, *yb = xout + boxes * through_w * n_out;
        rows_times(xa, boxes * through_w, n_in, W, n_out, NULL, ya, skip, active);
        rows_times(xb, boxes * through_abs, n_in, Wa, n_out, NULL, yb, skip, active);
        const double g = gamma_of(n_in + 1, u);
        for (int64_t bx = 0; bx < boxes; bx++) {
            double *fL = fl + bx * P * width, *fU = fu + bx * P * width;
            double *lw = low + bx * width, *hg = high + bx * width, *e = err + bx * width;
            const double *ca = ya + bx * through_w * n_out, *cb = yb + bx * through_abs * n_out;
            for (int64_t k = 0; k < P; k++)
                for (int64_t n = 0; n < n_out; n++) {
                    const double c = ca[k * n_out + n], rr = cb[k * n_out + n];
                    fL[k * width + n] = c - rr;
                    fU[k * width + n] = c + rr;
                }
            if (b)
                for (int64_t n = 0; n < n_out; n++) {
                    fL[A * width + n] += b[n];
                    fU[A * width + n] += b[n];
                }
            for (int64_t n = 0; n < n_out; n++) {
                double spread_l = 0.0, spread_u = 0.0;
                for (int64_t k = 0; k < A; k++) {
                    spread_l += fabs(fL[k * width + n]);
                    spread_u += fabs(fU[k * width + n]);
                }
                const double form_low = fL[A * width + n] - spread_l;
                const double form_high = fU[A * width + n] + spread_u;
                const double centre = ca[P * n_out + n] + (b ? b[n] : 0.0);
                const double radius = cb[P * n_out + n];
                if (carry) {
                    double carried = cb[(P + 1) * n_out + n];
                    if (rounding) {
                        const double size = cb[(P + 2) * n_out + n] + (ba ? ba[n] : 0.0);
                        carried += rounding_error(size, g, n_in + 1, tiny_eps, dtype_max);
                    }
                    e[n] = carried;
                }
                lw[n] = nan_max(form_low, centre - radius);
                hg[n] = nan_min(form_high, centre + radius);
            }
        }
        n_in = n_out;
        nonnegative = 0;
    }
    for (int64_t bx = 0; bx < boxes; bx++)
        for (int64_t n = 0; n < n_in; n++) {
            double l = low[bx * width + n], h = high[bx * width + n];
            if (carry) { /* widen: a NaN or infinite error gives the whole line */
                const double e = whole_line(err[bx * width + n]);
                l -= e;
                h += e;
            }
            low_out[bx * n_in + n] = l;
            high_out[bx * n_in + n] = h;
        }
    free(buf);
    free(active);
    return 0;
}

/* Interval bounds [R, m, n_out] of an MLP whose hidden activations are tanh (or ReLU) and
 * whose output goes through tanh, over boxes of its second input, float32 rounding included:
 * the operations of interval_bounds.split_linear_bounds, linear_bounds and monotone_bounds
 * (BCQPerturbation.bounds before its final scale and clamp). fixed [R, d0]; lower, upper
 * [R, m, A]; the first layer as in cpf_split_mlp_bounds; then num_layers linear layers of
 * output widths widths[i] (transposed weights, absolute values, bias, absolute bias or NULL),
 * each followed by tanh (the last always; the others ReLU when relu_hidden). u_matmul: the
 * products' unit roundoff; u_elem: the dtype's (elementwise functions, ulps of them each);
 * tiny: its smallest normal; tiny_eps = tiny * eps; dtype_max: its largest finite value;
 * finite_weights as in cpf_split_mlp_bounds. Returns 0, or -1 when out of memory. */
int cpf_interval_mlp_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                            const double *lower, const double *upper, int64_t n0,
                            const double *w0t, const double *abs_w0t, const double *w1t,
                            const double *abs_w1t, const double *b0, const double *abs_b0,
                            int64_t num_layers, const int64_t *widths, const double *const *wt,
                            const double *const *abs_wt, const double *const *bias,
                            const double *const *abs_bias, int relu_hidden, double u_matmul,
                            double u_elem, int64_t ulps, double tiny, double tiny_eps,
                            double dtype_max, int finite_weights, double *low_out,
                            double *high_out) {
    const int64_t boxes = R * m;
    int64_t width = n0 > A ? n0 : A;
    for (int64_t i = 0; i < num_layers; i++)
        if (widths[i] > width) width = widths[i];
    /* per box: low, high; the products' inputs (centre | radius, magnitude) and outputs */
    size_t n_vec = (size_t)boxes * width;
    double *buf;
    int32_t *active;
    if (scratch_new(2 * n_vec + 6 * n_vec + 3 * (size_t)n0 + (size_t)d0, width > d0 ? width : d0,
                    &buf, &active))
        return -1;
    const int skip = finite_weights;
    double *low = buf, *high = low + n_vec, *xw = high + n_vec, *xa = xw + n_vec;
    double *yw = xa + 2 * n_vec, *ya = yw + n_vec, *state = ya + 2 * n_vec;
    double *fixed_size = state + n0;
    const double g_first = gamma_of(d0 + A + 2, u_matmul);
    const double elem = 2.0 * (double)ulps * u_elem, elem_tiny = (double)ulps * tiny;
    /* first layer: exact interval of W1 x plus the state's part, widened by its rounding */
    for (int64_t r = 0; r < R; r++) {
        const double *s = fixed + r * d0;
        double *mag = fixed_size + n0; /* d0 doubles of scratch */
        rows_times(s, 1, d0, w0t, n0, b0, state, skip, active);
        for (int64_t k = 0; k < d0; k++) mag[k] = fabs(s[k]);
        rows_times(mag, 1, d0, abs_w0t, n0, abs_b0, fixed_size, skip, active);
        for (int64_t j = 0; j < m; j++) {
            const int64_t bx = r * m + j;
            const double *lo = lower + bx * A, *hi = upper + bx * A;
            double *lw = low + bx * width, *hg = high + bx * width;
            for (int64_t n = 0; n < n0; n++) {
                double c = 0.0, rad = 0.0, size = fixed_size[n];
                for (int64_t k = 0; k < A; k++) {
                    const double w = w1t[k * n0 + n], wa = abs_w1t[k * n0 + n];
                    c += (lo[k] + hi[k]) / 2 * w;
                    rad += (hi[k] - lo[k]) / 2 * wa;
                    size += nan_max(fabs(lo[k]), fabs(hi[k])) * wa;
                }
                const double e =
                    whole_line(rounding_error(size, g_first, d0 + A + 2, tiny_eps, dtype_max));
                lw[n] = (c - rad) + state[n] - e;
                hg[n] = (c + rad) + state[n] + e;
            }
        }
    }
    int64_t n_in = n0;
    for (int64_t layer = -1; layer < num_layers; layer++) {
        if (layer >= 0) { /* linear layer: centre and radius, widened by its rounding */
            const int64_t n_out = widths[layer];
            for (int64_t bx = 0; bx < boxes; bx++) {
                const double *lw = low + bx * width, *hg = high + bx * width;
                double *cw = xw + bx * n_in, *ca = xa + 2 * bx * n_in;
                for (int64_t n = 0; n < n_in; n++) {
                    cw[n] = (lw[n] + hg[n]) / 2;
                    ca[n] = (hg[n] - lw[n]) / 2;
                    ca[n_in + n] = nan_max(fabs(lw[n]), fabs(hg[n]));
                }
            }
            rows_times(xw, boxes, n_in, wt[layer], n_out, bias[layer], yw, skip, active);
            rows_times(xa, 2 * boxes, n_in, abs_wt[layer], n_out, NULL, ya, skip, active);
            const double g = gamma_of(n_in + 1, u_matmul);
            const double *ba = abs_bias[layer];
            for (int64_t bx = 0; bx < boxes; bx++) {
                double *lw = low + bx * width, *hg = high + bx * width;
                const double *c = yw + bx * n_out, *rr = ya + 2 * bx * n_out;
                for (int64_t n = 0; n < n_out; n++) {
                    const double size = rr[n_out + n] + (ba ? ba[n] : 0.0);
                    const double e =
                        whole_line(rounding_error(size, g, n_in + 1, tiny_eps, dtype_max));
                    lw[n] = (c[n] - rr[n]) - e;
                    hg[n] = (c[n] + rr[n]) + e;
                }
            }
            n_in = n_out;
        }
        const int last = layer == num_layers - 1;
        for (int64_t bx = 0; bx < boxes; bx++) {
            double *lw = low + bx * width, *hg = high + bx * width;
            for (int64_t n = 0; n < n_in; n++) {
                if (relu_hidden && !last) { /* exact */
                    lw[n] = clamp0(lw[n]);
                    hg[n] = clamp0(hg[n]);
                    continue;
                }
                const double l = tanh(lw[n]), h = tanh(hg[n]);
                const double e = whole_line(elem * nan_max(fabs(l), fabs(h)) + elem_tiny);
                lw[n] = l - e;
                hg[n] = h + e;
            }
        }
    }
    for (int64_t bx = 0; bx < boxes; bx++)
        for (int64_t n = 0; n < n_in; n++) {
            low_out[bx * n_in + n] = low[bx * width + n];
            high_out[bx * n_in + n] = high[bx * width + n];
        }
    free(buf);
    free(active);
    return 0;
}

/* The action boxes of BCQ's latent sub-boxes in one call: the arithmetic of
 * LatentGridCandidates.grid_action_boxes (ConditionalVAE.decode_bounds, then
 * BCQPerturbation.bounds) without the Python operations between its two kernels.
 *
 * 1. The decoder before its tanh over each latent box: cpf_split_mlp_bounds (linear
 *    relaxation, the float32 decoder's rounding included).
 * 2. tanh of both ends, widened by `ulps` units in the last place of float32
 *    (interval_bounds.monotone_bounds with elementwise_error): the decoded action's box.
 * 3. tanh(f) of the perturbation network over that box: cpf_interval_mlp_bounds.
 * 4. a + scale * tanh(f) at both ends, widened by one rounding of the product and one of the
 *    sum, then clamped to [-max_action, max_action] (BCQPerturbation.bounds).
 *
 * Every step keeps the Python functions' float64 operations in their order (NaN propagates as
 * torch.maximum does, and a NaN or infinite widening makes the whole line), so the boxes are
 * theirs up to the last bit of libm's tanh against torch's. */

/* A network as the two kernels take it: the split first layer's transposed float64 weights,
 * then `count` entries of `shape` (split_mlp: ops, 0 for a ReLU; interval: layer widths) and
 * the linear layers' transposed weights, |weights|, biases and |biases|. */
typedef struct {
    int64_t n0;
    const double *w0t, *abs_w0t, *w1t, *abs_w1t, *b0, *abs_b0;
    int64_t count;
    const int64_t *shape;
    const double *const *wt, *const *abs_wt, *const *bias, *const *abs_bias;
    int64_t finite;
} CpfNetwork;

/* Boxes [R, m, A] (low_out, high_out) holding the perturbed decoded action of every latent
 * point of each box [z_low, z_high] ([R, m, L]) at the state fixed [R, d0]. Returns 0, the
 * kernels' status, or -1 when out of memory. */
static int latent_action_boxes(int64_t R, int64_t m, int64_t d0, int64_t L, int64_t A,
                             const double *fixed, const double *z_low, const double *z_high,
                             const CpfNetwork *decoder, const CpfNetwork *perturbation,
                             int relu_hidden, double u_matmul, double u_elem, int64_t ulps,
                             double tiny, double tiny_eps, double dtype_max, double scale,
                             double max_action, double *low_out, double *high_out) {
    const size_t n = (size_t)R * (size_t)m * (size_t)A;
    double *buf = malloc(sizeof(double) * 4 * (n > 0 ? n : 1));
    if (!buf) return -1;
    double *dl = buf, *dh = buf + n, *tl = buf + 2 * n, *th = buf + 3 * n;
    const CpfNetwork *d = decoder, *p = perturbation;
    int status = cpf_split_mlp_bounds(R, m, d0, L, fixed, NULL, z_low, z_high, d->n0, d->w0t,
                                      d->abs_w0t, d->w1t, d->abs_w1t, d->b0, d->abs_b0, d->count,
                                      d->shape, d->wt, d->abs_wt, d->bias, d->abs_bias, 1,
                                      u_matmul, tiny_eps, dtype_max, (int)d->finite, dl, dh);
    if (status != 0) {
        free(buf);
        return status;
    }
    /* the decoder's tanh, ulps of float32 (elementwise_error: 2 ulps u |y| + ulps tiny) */
    const double elem = 2.0 * (double)ulps * u_elem, elem_tiny = (double)ulps * tiny;
    for (size_t i = 0; i < n; i++) {
        const double l = tanh(dl[i]), h = tanh(dh[i]);
        const double e = whole_line(elem * nan_max(fabs(l), fabs(h)) + elem_tiny);
        dl[i] = l - e;
        dh[i] = h + e;
    }
    status = cpf_interval_mlp_bounds(R, m, d0, A, fixed, dl, dh, p->n0, p->w0t, p->abs_w0t,
                                     p->w1t, p->abs_w1t, p->b0, p->abs_b0, p->count, p->shape,
                                     p->wt, p->abs_wt, p->bias, p->abs_bias, relu_hidden,
                                     u_matmul, u_elem, ulps, tiny, tiny_eps, dtype_max,
                                     (int)p->finite, tl, th);
    if (status != 0) {
        free(buf);
        return status;
    }
    /* a + scale tanh(f), each end: one rounding of the product and one of the sum (one ulp) */
    const double one = 2.0 * u_elem;
    for (size_t i = 0; i < n; i++) {
        const double sl = scale * tl[i], sh = scale * th[i];
        double lower = dl[i] + sl, upper = dh[i] + sh;
        const double e = whole_line((one * nan_max(fabs(lower), fabs(upper)) + tiny) +
                                    (one * nan_max(fabs(sl), fabs(sh)) + tiny));
        lower = lower - e;
        upper = upper + e;
        /* torch.clamp: NaN stays NaN */
        lower = lower < -max_action ? -max_action : lower;
        lower = lower > max_action ? max_action : lower;
        upper = upper < -max_action ? -max_action : upper;
        upper = upper > max_action ? max_action : upper;
        low_out[i] = lower;
        high_out[i] = upper;
    }
    free(buf);
    return 0;
}

/* A call's boxes [begin, end) of the flat R * m in at most three calls of `run` (the rest of a
 * first state's boxes, whole states, the start of a last state's): a state's part of the first
 * layer is computed once per call, and each box's bounds depend on its state and box only. */
static int box_segments(int64_t m, int64_t begin, int64_t end,
                        int (*run)(const void *call, int64_t r, int64_t states, int64_t j,
                                   int64_t boxes),
                        const void *call) {
    int64_t r = begin / m, j = begin % m;
    int status = 0;
    if (j > 0 && status == 0) { /* the rest of the first state's boxes */
        const int64_t stop = end - r * m < m ? end - r * m : m;
        status = run(call, r, 1, j, stop - j);
        r++;
        j = 0;
    }
    const int64_t whole = end / m - r; /* states whose boxes all lie in [r m, end) */
    if (whole > 0 && status == 0) {
        status = run(call, r, whole, 0, m);
        r += whole;
    }
    if (r * m < end && status == 0) status = run(call, r, 1, 0, end - r * m);
    return status;
}

/* One cpf_latent_action_boxes call's inputs, shared read-only by its parts. */
typedef struct {
    int64_t m, d0, L, A;
    const double *fixed, *z_low, *z_high;
    const CpfNetwork *decoder, *perturbation;
    int relu_hidden;
    double u_matmul, u_elem;
    int64_t ulps;
    double tiny, tiny_eps, dtype_max, scale, max_action;
    double *low_out, *high_out;
} LatentBoxCall;

/* states [r, r + states), boxes [j, j + boxes) of each */
static int latent_box_run(const void *context, int64_t r, int64_t states, int64_t j,
                          int64_t boxes) {
    const LatentBoxCall *c = context;
    const int64_t first = r * c->m + j;
    return latent_action_boxes(states, boxes, c->d0, c->L, c->A, c->fixed + r * c->d0,
                               c->z_low + first * c->L, c->z_high + first * c->L, c->decoder,
                               c->perturbation, c->relu_hidden, c->u_matmul, c->u_elem, c->ulps,
                               c->tiny, c->tiny_eps, c->dtype_max, c->scale, c->max_action,
                               c->low_out + first * c->A, c->high_out + first * c->A);
}

static int latent_box_part(void *context, int64_t begin, int64_t end) {
    return box_segments(((const LatentBoxCall *)context)->m, begin, end, latent_box_run, context);
}

/* Boxes [R, m, A] (low_out, high_out) holding the perturbed decoded action of every latent
 * point of each box [z_low, z_high] ([R, m, L]) at the state fixed [R, d0], in at most
 * `threads` parts of at least PART_BOXES boxes (the same boxes for any number). Returns 0, the
 * kernels' status, or -1 when out of memory. */
int cpf_latent_action_boxes(int64_t R, int64_t m, int64_t d0, int64_t L, int64_t A,
                            const double *fixed, const double *z_low, const double *z_high,
                            const CpfNetwork *decoder, const CpfNetwork *perturbation,
                            int relu_hidden, double u_matmul, double u_elem, int64_t ulps,
                            double tiny, double tiny_eps, double dtype_max, double scale,
                            double max_action, int64_t threads, double *low_out,
                            double *high_out) {
    if (R <= 0 || m <= 0)
        return latent_action_boxes(R, m, d0, L, A, fixed, z_low, z_high, decoder, perturbation,
                                   relu_hidden, u_matmul, u_elem, ulps, tiny, tiny_eps,
                                   dtype_max, scale, max_action, low_out, high_out);
    const LatentBoxCall call = {m, d0, L, A, fixed, z_low, z_high, decoder, perturbation,
                                relu_hidden, u_matmul, u_elem, ulps, tiny, tiny_eps, dtype_max,
                                scale, max_action, low_out, high_out};
    return cpf_run_parts(threads, R * m, PART_BOXES, 1, latent_box_part, (void *)&call);
}

/* Bounds of the safety-margin estimator's d over action boxes in one call: the arithmetic of
 * SafetyMarginEstimator.unchecked_unsafe_logit_bounds after its inputs' normalisation, for
 * linear relaxation and the max over heads.
 *
 * 1. The trunk's heads over each box: cpf_split_mlp_bounds (the normalised state within its
 *    rounding radius, the float32 network's rounding included).
 * 2. With a residual: the bounded change r tanh(f / r) (the argument's rounding u |f| at most
 *    2 r, tanh's ulps and the product's), then the state's own margins o_h(s) - m_h added (one
 *    rounding each), then the sum's rounding (one ulp of float32).
 * 3. d: the max over heads of both ends (NaN propagates, as torch.max).
 *
 * Every step keeps the Python function's float64 operations in their order, and a NaN or
 * infinite widening makes the whole line (interval_bounds.widen), so the bounds are its own up
 * to the last bit of libm's tanh against torch's. */

/* lower_out, upper_out [R, m]: bounds of d over the action boxes [lower, upper] ([R, m, A])
 * at the normalised states fixed [R, d0] (within fixed_radius [R, d0]); `current` [R, H]
 * (NULL: no residual) and the change's bound `radius` (0: unbounded). Returns 0, the
 * kernel's status, or -1 when out of memory. */
static int margin_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                         const double *fixed_radius, const double *lower, const double *upper,
                         const CpfNetwork *trunk, int64_t H, double u_matmul, double tiny_eps,
                         double dtype_max, const double *current, double radius, double u,
                         int64_t ulps, double tiny, double *lower_out, double *upper_out) {
    const size_t n = (size_t)R * (size_t)m * (size_t)H;
    double *buf = malloc(sizeof(double) * 2 * (n > 0 ? n : 1));
    if (!buf) return -1;
    double *lo = buf, *hi = buf + n;
    const CpfNetwork *t = trunk;
    const int status = cpf_split_mlp_bounds(R, m, d0, A, fixed, fixed_radius, lower, upper, t->n0,
                                            t->w0t, t->abs_w0t, t->w1t, t->abs_w1t, t->b0,
                                            t->abs_b0, t->count, t->shape, t->wt, t->abs_wt,
                                            t->bias, t->abs_bias, 1, u_matmul, tiny_eps,
                                            dtype_max, (int)t->finite, lo, hi);
    if (status != 0) {
        free(buf);
        return status;
    }
    const double elem = 2.0 * (double)ulps * u, elem_tiny = (double)ulps * tiny;
    const double one = 2.0 * u;
    for (int64_t r = 0; r < R; r++)
        for (int64_t j = 0; j < m; j++) {
            double best_lo = 0.0, best_hi = 0.0;
            for (int64_t h = 0; h < H; h++) {
                const size_t i = ((size_t)r * (size_t)m + (size_t)j) * (size_t)H + (size_t)h;
                double l = lo[i], g = hi[i];
                if (current) {
                    if (radius > 0.0) { /* r tanh(f / r), its argument's and its own rounding */
                        double spread = u * nan_max(fabs(l), fabs(g));
                        spread = spread > 2.0 * radius ? 2.0 * radius : spread;
                        l = tanh(l / radius) * radius;
                        g = tanh(g / radius) * radius;
                        const double e = whole_line(
                            (spread + (elem * nan_max(fabs(l), fabs(g)) + elem_tiny)) +
                            u * radius);
                        l = l - e;
                        g = g + e;
                    }
                    const double c = current[r * H + h];
                    l = l + c;
                    g = g + c;
                    double e = whole_line(u * fabs(c));
                    l = l - e;
                    g = g + e;
                    e = whole_line(one * nan_max(fabs(l), fabs(g)) + tiny);
                    l = l - e;
                    g = g + e;
                }
                best_lo = h == 0 ? l : nan_max(best_lo, l);
                best_hi = h == 0 ? g : nan_max(best_hi, g);
            }
            lower_out[r * m + j] = best_lo;
            upper_out[r * m + j] = best_hi;
        }
    free(buf);
    return 0;
}

/* One cpf_margin_bounds call's inputs, shared read-only by its parts. */
typedef struct {
    int64_t m, d0, A;
    const double *fixed, *fixed_radius, *lower, *upper;
    const CpfNetwork *trunk;
    int64_t H;
    double u_matmul, tiny_eps, dtype_max;
    const double *current;
    double radius, u;
    int64_t ulps;
    double tiny;
    double *lower_out, *upper_out;
} MarginBoundCall;

static int margin_bound_run(const void *context, int64_t r, int64_t states, int64_t j,
                            int64_t boxes) {
    const MarginBoundCall *c = context;
    const int64_t first = r * c->m + j;
    return margin_bounds(states, boxes, c->d0, c->A, c->fixed + r * c->d0,
                         c->fixed_radius ? c->fixed_radius + r * c->d0 : NULL,
                         c->lower + first * c->A, c->upper + first * c->A, c->trunk, c->H,
                         c->u_matmul, c->tiny_eps, c->dtype_max,
                         c->current ? c->current + r * c->H : NULL, c->radius, c->u, c->ulps,
                         c->tiny, c->lower_out + first, c->upper_out + first);
}

static int margin_bound_part(void *context, int64_t begin, int64_t end) {
    return box_segments(((const MarginBoundCall *)context)->m, begin, end, margin_bound_run,
                        context);
}

/* lower_out, upper_out [R, m]: bounds of d over the action boxes [lower, upper] ([R, m, A])
 * at the normalised states fixed [R, d0] (within fixed_radius [R, d0]); `current` [R, H]
 * (NULL: no residual) and the change's bound `radius` (0: unbounded); in at most `threads`
 * parts of at least PART_BOXES boxes (the same bounds for any number). Returns 0, the
 * kernel's status, or -1 when out of memory. */
int cpf_margin_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                      const double *fixed_radius, const double *lower, const double *upper,
                      const CpfNetwork *trunk, int64_t H, double u_matmul, double tiny_eps,
                      double dtype_max, const double *current, double radius, double u,
                      int64_t ulps, double tiny, int64_t threads, double *lower_out,
                      double *upper_out) {
    if (R <= 0 || m <= 0)
        return margin_bounds(R, m, d0, A, fixed, fixed_radius, lower, upper, trunk, H, u_matmul,
                             tiny_eps, dtype_max, current, radius, u, ulps, tiny, lower_out,
                             upper_out);
    const MarginBoundCall call = {m, d0, A, fixed, fixed_radius, lower, upper, trunk, H,
                                  u_matmul, tiny_eps, dtype_max, current, radius, u, ulps, tiny,
                                  lower_out, upper_out};
    return cpf_run_parts(threads, R * m, PART_BOXES, 1, margin_bound_part, (void *)&call);
}
