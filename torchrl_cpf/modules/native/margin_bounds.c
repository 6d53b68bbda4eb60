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
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

int cpf_split_mlp_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                         const double *fixed_radius, const double *lower, const double *upper,
                         int64_t n0, const double *w0t, const double *abs_w0t, const double *w1t,
                         const double *abs_w1t, const double *b0, const double *abs_b0,
                         int64_t num_ops, const int64_t *ops, const double *const *wt,
                         const double *const *abs_wt, const double *const *bias,
                         const double *const *abs_bias, int rounding, double u,
                         double tiny_eps, double dtype_max, int finite_weights,
                         double *low_out, double *high_out);

/* CpfNetwork of latent_action_boxes.c (the same layout): a network's arguments to the
 * split-MLP bounds kernel. */
typedef struct {
    int64_t n0;
    const double *w0t, *abs_w0t, *w1t, *abs_w1t, *b0, *abs_b0;
    int64_t count;
    const int64_t *shape;
    const double *const *wt, *const *abs_wt, *const *bias, *const *abs_bias;
    int64_t finite;
} CpfTrunk;

static inline double nan_max3(double a, double b) {
    return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b);
}
static inline double line_error(double e) { return (isnan(e) || isinf(e)) ? INFINITY : e; }

/* lower_out, upper_out [R, m]: bounds of d over the action boxes [lower, upper] ([R, m, A])
 * at the normalised states fixed [R, d0] (within fixed_radius [R, d0]); `current` [R, H]
 * (NULL: no residual) and the change's bound `radius` (0: unbounded). Returns 0, the
 * kernel's status, or -1 when out of memory. */
int cpf_margin_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                      const double *fixed_radius, const double *lower, const double *upper,
                      const CpfTrunk *trunk, int64_t H, double u_matmul, double tiny_eps,
                      double dtype_max, const double *current, double radius, double u,
                      int64_t ulps, double tiny, double *lower_out, double *upper_out) {
    const size_t n = (size_t)R * (size_t)m * (size_t)H;
    double *buf = malloc(sizeof(double) * 2 * (n > 0 ? n : 1));
    if (!buf) return -1;
    double *lo = buf, *hi = buf + n;
    const CpfTrunk *t = trunk;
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
                        double spread = u * nan_max3(fabs(l), fabs(g));
                        spread = spread > 2.0 * radius ? 2.0 * radius : spread;
                        l = tanh(l / radius) * radius;
                        g = tanh(g / radius) * radius;
                        const double e = line_error(
                            (spread + (elem * nan_max3(fabs(l), fabs(g)) + elem_tiny)) +
                            u * radius);
                        l = l - e;
                        g = g + e;
                    }
                    const double c = current[r * H + h];
                    l = l + c;
                    g = g + c;
                    double e = line_error(u * fabs(c));
                    l = l - e;
                    g = g + e;
                    e = line_error(one * nan_max3(fabs(l), fabs(g)) + tiny);
                    l = l - e;
                    g = g + e;
                }
                best_lo = h == 0 ? l : nan_max3(best_lo, l);
                best_hi = h == 0 ? g : nan_max3(best_hi, g);
            }
            lower_out[r * m + j] = best_lo;
            upper_out[r * m + j] = best_hi;
        }
    free(buf);
    return 0;
}
