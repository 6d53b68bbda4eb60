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

int cpf_interval_mlp_bounds(int64_t R, int64_t m, int64_t d0, int64_t A, const double *fixed,
                            const double *lower, const double *upper, int64_t n0,
                            const double *w0t, const double *abs_w0t, const double *w1t,
                            const double *abs_w1t, const double *b0, const double *abs_b0,
                            int64_t num_layers, const int64_t *widths, const double *const *wt,
                            const double *const *abs_wt, const double *const *bias,
                            const double *const *abs_bias, int relu_hidden, double u_matmul,
                            double u_elem, int64_t ulps, double tiny, double tiny_eps,
                            double dtype_max, int finite_weights, double *low_out,
                            double *high_out);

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

/* torch.maximum: NaN if either is NaN. */
static inline double nan_max2(double a, double b) {
    return (isnan(a) || isnan(b)) ? NAN : (a > b ? a : b);
}
/* interval_bounds.widen's error: NaN and infinities make the whole line. */
static inline double whole_line(double e) { return (isnan(e) || isinf(e)) ? INFINITY : e; }

/* Boxes [R, m, A] (low_out, high_out) holding the perturbed decoded action of every latent
 * point of each box [z_low, z_high] ([R, m, L]) at the state fixed [R, d0]. Returns 0, the
 * kernels' status, or -1 when out of memory. */
int cpf_latent_action_boxes(int64_t R, int64_t m, int64_t d0, int64_t L, int64_t A,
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
        const double e = whole_line(elem * nan_max2(fabs(l), fabs(h)) + elem_tiny);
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
        const double e = whole_line((one * nan_max2(fabs(lower), fabs(upper)) + tiny) +
                                    (one * nan_max2(fabs(sl), fabs(sh)) + tiny));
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
