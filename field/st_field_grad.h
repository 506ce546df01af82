/* Gradients of the field and the medium network with respect to their
 * INPUTS (positions and directions), for pose refinement (field/st_pose.h):
 * the parameters are frozen, only where a sample is and which way the ray
 * looks change.
 *
 * Object field, per sample, given dL/dsigma and dL/drgb:
 *   back through the colour MLP (sigmoid head, ReLU layers) to the geo
 *   features and, when view_dependent, to the SH of the direction;
 *   back through the density MLP (trunc_exp head, ReLU) to the encoding;
 *   through the hash grid's trilinear interpolation: at level l with
 *   resolution N_l the weight of corner (bx,by,bz) is prod_k w_k with
 *   w_k = fr_k or 1 - fr_k and fr_k = N_l p_k - floor(N_l p_k), so
 *   d w / d p_k = N_l * (+-1) * (the other two factors).
 * The encoding is piecewise trilinear: the gradient jumps across cell faces
 * (one-sided value of the cell the point is in) and is 0 where a coordinate
 * is clamped (outside [0,1]).
 *
 * Contraction (st_field_contract): g = (c(x) + 2) / 4 with c = x inside the
 * unit box and c = s(m) x, s(m) = 2/m - 1/m^2, m = |x|_inf outside, so
 *   dc_i/dx_j = s delta_ij + x_i s'(m) sign(x_k) delta_jk,  k = argmax |x|.
 *
 * Threading: the batch calls parallelise over samples with OpenMP; each
 * sample's result depends only on its own inputs. */
#ifndef ST_FIELD_GRAD_H
#define ST_FIELD_GRAD_H

#include <stddef.h>

#include "field/st_field.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Object field input gradient of L = sum_n d_sigma[n] sigma_n + sum_c d_c[n] rgb_c,n
 * at grid-frame points (gx, gy, gz).  Writes g_gx/g_gy/g_gz (dL/d grid
 * position).  g_dx/g_dy/g_dz receive dL/d direction (0 unless the colour is
 * view dependent; may be NULL).  dx/dy/dz may be NULL when not view
 * dependent.  Any of d_sigma, d_r, d_g, d_b may be NULL (= 0).  If sigma/r/g/b
 * are not NULL the forward values are written too (the same numbers as
 * st_field_forward up to float rounding order).  Needs no workspace. */
int st_field_input_grad(const st_field *f, size_t n, const float *gx, const float *gy, const float *gz,
                        const float *dx, const float *dy, const float *dz, const float *d_sigma, const float *d_r,
                        const float *d_g, const float *d_b, float *g_gx, float *g_gy, float *g_gz, float *g_dx,
                        float *g_dy, float *g_dz, float *sigma, float *r, float *g, float *b);

/* Medium network input gradient: d_med [ST_MED_NCH][nrays] (channel-major,
 * as st_render_backward writes it) -> dL/d direction per ray, through the SH
 * polynomials of the direction as given (not renormalised, like st_sh_eval),
 * and with cfg.medium_origin dL/d origin into g_ox/g_oy/g_oz (0 on a clamped
 * axis; the origins and g_o* may be NULL without it, g_o* also with it).
 * Writes zeros for ST_MEDIUM_NONE. */
int st_medium_input_grad(const st_field *f, size_t nrays, const float *ox, const float *oy, const float *oz,
                         const float *dx, const float *dy, const float *dz, const float *d_med, float *g_ox,
                         float *g_oy, float *g_oz, float *g_dx, float *g_dy, float *g_dz);

/* Vector-Jacobian product of st_field_contract at normalised points
 * (x, y, z): given dL/dg, writes dL/dx (in place allowed: gx may alias ox). */
void st_field_contract_vjp(size_t n, const float *x, const float *y, const float *z, const float *ggx,
                           const float *ggy, const float *ggz, float *ox, float *oy, float *oz);

/* Gradient of the real SH basis (st_sh.h) of a direction: for coefficient
 * k, dY_k/dx, dY_k/dy, dY_k/dz in out[3k + 0..2].  Double and float. */
void st_sh_grad_f64(int degree, double x, double y, double z, double *out);

/* ---- double-precision references of the same formulas (tests) ----
 * The field's float parameters are read as doubles; everything else is
 * double.  One point / one direction per call. */
/* sigma and rgb[3] at grid point p[3], direction dir[3] (may be NULL when
 * not view dependent). */
void st_field_eval_f64(const st_field *f, const double p[3], const double *dir, double *sigma, double rgb[3]);
/* dL/dp[3] and dL/ddir[3] (ddir may be NULL) for L = d_sigma sigma + d_rgb . rgb */
void st_field_input_grad_f64(const st_field *f, const double p[3], const double *dir, double d_sigma,
                             const double d_rgb[3], double dp[3], double *ddir);
/* orig[3] (normalised frame) is read only with cfg.medium_origin (else
 * may be NULL); dorig (may be NULL) receives dL/d origin. */
void st_medium_eval_f64(const st_field *f, const double *orig, const double dir[3], double med[ST_MED_NCH]);
void st_medium_input_grad_f64(const st_field *f, const double *orig, const double dir[3],
                              const double d_med[ST_MED_NCH], double ddir[3], double *dorig);
/* Contraction to the grid frame and its VJP in double. */
void st_field_contract_f64(const double x[3], double g[3]);
void st_field_contract_vjp_f64(const double x[3], const double gg[3], double gx[3]);

#ifdef __cplusplus
}
#endif
#endif
