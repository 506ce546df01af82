/* Dense-layer kernels and activations for the field MLPs.
 *
 * Layout: activations are struct-of-arrays, channel c of sample n at
 * x[c * ld + n] (samples contiguous), weights row-major W[o * I + i].  Each
 * kernel exists as a scalar reference, an AVX2+FMA and an AVX-512 variant;
 * the `level` argument picks one (capped by what the hardware has), so tests
 * can compare the paths directly.  The *_f64 kernels are a double-precision
 * reference of the same formulas, used by the gradient tests only. */
#ifndef ST_MLP_H
#define ST_MLP_H

#include <math.h>
#include <stddef.h>

#include "core/st_cpu.h"

#ifdef __cplusplus
extern "C" {
#endif

/* out[o][n] = b[o] + sum_i W[o][i] in[i][n] for n < ns (b may be NULL = 0).
 * The backward data pass d_in = W^T d_out is the same kernel on W^T. */
void st_layer_fwd(st_simd_level level, int O, int I, const float *W, const float *b, const float *in, size_t ldi,
                  float *out, size_t ldo, size_t ns);
/* dW[o][i] += sum_n d_out[o][n] in[i][n];  db[o] += sum_n d_out[o][n] (db may be NULL).
 * Sums run in a fixed order for a given level and ns. */
void st_layer_bwd_w(st_simd_level level, int O, int I, const float *dout, size_t ldd, const float *in, size_t ldi,
                    size_t ns, float *dW, float *db);
/* out[n] = b1 + sum_o w1[o] relu(b0[o] + sum_i W0[o][i] in[i][n]) without
 * storing the hidden layer, for the leading samples it handles (a multiple
 * of 32; 0 below AVX-512 or when H is not a multiple of 8): returns how many.
 * Bit for bit st_layer_fwd(H, I) -> relu -> st_layer_fwd(1, H) at the same
 * level.  out may alias row 0 of in: a block's outputs are written after its
 * inputs are read. */
size_t st_layer_fwd_relu_dot(st_simd_level level, int H, int I, const float *W0, const float *b0, const float *w1,
                             float b1, const float *in, size_t ldi, float *out, size_t ns);
/* st_layer_fwd, then max(out, 0) on what it stores (NaN and -0 -> +0):
 * the same bits as st_layer_fwd followed by a ReLU pass over out. */
void st_layer_fwd_relu(st_simd_level level, int O, int I, const float *W, const float *b, const float *in,
                       size_t ldi, float *out, size_t ldo, size_t ns);
/* st_layer_fwd, then out[o][n] = act[o][n] > 0 ? out[o][n] : 0 (the ReLU's
 * backward: act is the stored activation [O][lda]). */
void st_layer_fwd_mask(st_simd_level level, int O, int I, const float *W, const float *b, const float *in,
                       size_t ldi, const float *act, size_t lda, float *out, size_t ldo, size_t ns);
/* Element-wise on n contiguous floats (y may be x): st_sigmoidf, st_trunc_expf,
 * and y = d * st_trunc_exp_gradf(x) (d NULL: y = 0).  The scalar level calls
 * those functions (libm's expf); AVX2 and AVX-512 share one polynomial exp,
 * within 2 ulp of it and the same bits on both levels. */
void st_sigmoid_row(st_simd_level level, const float *x, float *y, size_t n);
void st_trunc_exp_row(st_simd_level level, const float *x, float *y, size_t n);
void st_trunc_exp_grad_row(st_simd_level level, const float *x, const float *d, float *y, size_t n);
/* Transposes W[O][I] into Wt[I][O]. */
void st_transpose(int O, int I, const float *W, float *Wt);

void st_layer_fwd_f64(int O, int I, const double *W, const double *b, const double *in, size_t ldi, double *out,
                      size_t ldo, size_t ns);
void st_layer_bwd_f64(int O, int I, const double *W, const double *dout, size_t ldd, const double *in, size_t ldi,
                      size_t ns, double *dW, double *db, double *din /* may be NULL */);

/* The level the dispatcher really runs for a request (min of it and the hardware). */
st_simd_level st_mlp_effective_level(st_simd_level want);

/* Activations.  softplus(x) = max(x,0) + log1p(exp(-|x|)): never overflows,
 * exact to rounding for large |x|.  Its derivative is sigmoid(x). */
static inline float st_softplusf(float x) { return fmaxf(x, 0.0f) + log1pf(expf(-fabsf(x))); }
static inline double st_softplus(double x) { return fmax(x, 0.0) + log1p(exp(-fabs(x))); }
/* sigmoid without overflow: exp of a non-positive argument only. */
static inline float st_sigmoidf(float x) {
  float e = expf(-fabsf(x));
  return x >= 0 ? 1.0f / (1.0f + e) : e / (1.0f + e);
}
static inline double st_sigmoid(double x) {
  double e = exp(-fabs(x));
  return x >= 0 ? 1.0 / (1.0 + e) : e / (1.0 + e);
}
/* trunc_exp: sigma = exp(clamp(x, -ST_TRUNC_EXP_MAX, ST_TRUNC_EXP_MAX)).
 * exp(15) = 3.3e6 per normalised unit is opaque over any sample interval
 * longer than ~1e-5 yet sigma * delta * (a few thousand samples) stays far
 * from float overflow; exp(-15) = 3e-7 is empty over any ray.
 * Its derivative is the true one, exp(x) inside the bound and 0 outside
 * (st_trunc_exp_grad), not instant-ngp's clamped exponential everywhere:
 * with that, the transmittance prior's push on empty space kept reaching
 * samples already at the floor, and Adam, whose steps do not shrink with
 * the gradient, turned those vanishing pushes into full-size steps of the
 * shared hash entries and weights, the same sign every iteration, until the
 * surfaces thinned and a long run gave way to fog (docs/training.md,
 * session 20). */
#define ST_TRUNC_EXP_MAX 15.0f
static inline float st_trunc_expf(float x) {
  return expf(fminf(fmaxf(x, -ST_TRUNC_EXP_MAX), ST_TRUNC_EXP_MAX));
}
static inline double st_trunc_exp(double x) {
  return exp(fmin(fmax(x, -(double)ST_TRUNC_EXP_MAX), (double)ST_TRUNC_EXP_MAX));
}
/* d trunc_exp / dx; NaN stays NaN */
static inline float st_trunc_exp_gradf(float x) {
  return fabsf(x) > ST_TRUNC_EXP_MAX ? 0.0f : expf(x);
}
static inline double st_trunc_exp_grad(double x) {
  return fabs(x) > (double)ST_TRUNC_EXP_MAX ? 0.0 : exp(x);
}

#ifdef __cplusplus
}
#endif
#endif
