/* Volume rendering with a medium: paper eq. 22, forward and backward.
 *
 * A ray is a sorted list of disjoint sample intervals [t0_i, t1_i] (distance
 * along the unit ray direction from the camera centre, normalised units) with
 * object density sigma_i and colour c_i.  Everything between intervals
 * (before the first, between two, after the last up to `far`) is empty of
 * objects, and because the medium is constant along the ray its contribution
 * there is closed-form:  T (e^{-sigma_bs a} - e^{-sigma_bs b}) c_med.  The
 * medium starts at the camera (t = 0).  `far` may be INFINITY: a ray that hits
 * nothing then renders exactly c_med = B_inf.
 *
 * With tau_i = sigma_i (t1_i - t0_i), T_i = exp(-sum_{j<i} tau_j),
 * alpha_i = 1 - e^{-tau_i} (computed as -expm1(-tau_i)), s_i = t0_i:
 *   direct      = sum_i T_i alpha_i e^{-sigma_attn s_i} c_i
 *   backscatter = sum over intervals and gaps [a,b] of T (e^{-sigma_bs a} - e^{-sigma_bs b}) c_med
 *   rgb = direct + backscatter;  clean J = sum_i T_i alpha_i c_i
 * (on a sample interval e^{-sigma_bs s_i}(1 - e^{-sigma_bs delta_i}) equals
 * e^{-sigma_bs t0} - e^{-sigma_bs t1}, so this is eq. 22 exactly).
 * Per channel sigma_bs / sigma_attn / c_med come from the medium network
 * (st_field.h, ST_MED_* channels).  All per-ray work is O(samples). */
#ifndef ST_RENDER_H
#define ST_RENDER_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  size_t nrays;
  const int64_t *ray_start; /* nrays + 1 offsets into the sample arrays */
  const float *t0, *t1;     /* sample intervals */
  const float *sigma;       /* object density */
  const float *r, *g, *b;   /* object colour */
  const float *med;         /* [ST_MED_NCH][nrays], NULL = no medium */
  const float *far;         /* per ray end of the medium integral; NULL = INFINITY for all */
} st_render_input;

typedef struct {
  /* each [3][nrays] (channel-major) unless said otherwise; any may be NULL */
  float *rgb;         /* image with the medium */
  float *clean;       /* J, no medium */
  float *direct;      /* object term with attenuation */
  float *backscatter; /* medium term */
  float *trans;       /* [nrays] object transmittance after the last sample */
  float *depth;       /* [nrays] expected distance sum w_i tmid_i / sum w_i (0 if sum w = 0) */
  float *depth_median;/* [nrays] distance where the accumulated weight reaches 0.5 (0 if never) */
  float *opacity;     /* [nrays] 1 - trans */
  float *contrast;    /* [nrays] water contrast (below); 0 if the weight never reaches the onset */
} st_render_output;

/* Water contrast of a ray: how much the rendered colour changes when
 * everything from the surface onset on (the first sample where the
 * accumulated object weight reaches ST_CONTRAST_ONSET) is replaced by open
 * water, max over channels of |change| / (rgb + 0.01).  An opaque surface
 * of colour B_inf e^{(beta_D - beta_B) s} renders exactly as water (the tie
 * behind the "open-water wall", docs/training.md), so its contrast is ~0;
 * a surface the camera really sees has the contrast of its direct signal.
 * INFINITY without a medium (nothing could stand in for the object). */
#define ST_CONTRAST_ONSET 0.05
/* The products' default threshold (render, depth, eval, exports): on the
 * simulated scene it removes the open-water wall (false surface 1.00 ->
 * 0.003) and keeps 99.3% of the true surface (docs/depth.md). */
#define ST_MIN_WATER_CONTRAST_DEFAULT 0.05
/* The exports' default (export_mesh, export_points): measured geometry, so
 * the faint surfaces nearest the water's colour, where the open-water wall
 * and the medium's errors live, are left out. On reef-b-eq7 the wall above
 * the cameras has contrast 0.05-0.15 and held 36% of the default mesh's
 * vertices 0.9 m (the benchmark's cap) from any true surface; at 0.15 the
 * mesh's Chamfer distance went 0.88% -> 0.40% of the extent, completeness
 * 0.876 -> 0.858 (docs/meshes.md, session 17). */
#define ST_EXPORT_MIN_WATER_CONTRAST_DEFAULT 0.15

/* The forward with rays resolved as water: a ray whose water contrast is
 * below water_min_contrast (> 0) renders as open water from the onset on:
 * the object there leaves the clean image J and the direct term, the
 * backscatter takes its place (rgb moves by less than the threshold), the
 * object opacity is what lay before the onset (< ST_CONTRAST_ONSET) and
 * depth and median are 0 (no surface).  0 is st_render_forward.  For
 * products (render, depth, meshes), never training: the backward knows
 * nothing of it. */
int st_render_forward_ex(const st_render_input *in, st_render_output *out, double water_min_contrast);

int st_render_forward(const st_render_input *in, st_render_output *out);

/* Gradients of L = sum_rays d_rgb . rgb + prior_weight * mean_i P(T_i) where
 * P(T) = -log(6 e^{-|1-T|/0.1} + e^{-|T|/0.1}) is the transmittance prior of
 * the official code (mean over all samples of the batch).  Outputs
 * d_sigma[nsamples], d_r/d_g/d_b[nsamples], d_med[ST_MED_NCH][nrays] (may be
 * NULL when in->med is NULL); returns the prior loss through *prior_loss. */
typedef struct {
  float *d_sigma, *d_r, *d_g, *d_b, *d_med;
} st_render_grads;

int st_render_backward(const st_render_input *in, const float *d_rgb, float prior_weight, st_render_grads *grads,
                       double *prior_loss);

/* Both transmittance priors: the official code's mean over samples
 * (sample_weight, the call above's prior_weight) and the same mixture on each
 * ray's final object transmittance T_n, weighted end_weight / nrays.  The
 * official sampler spreads samples over [near, far], so about half of them
 * lie behind the surface and its per-sample prior acts on T_n too; the
 * occupancy marcher puts none there, so without the end term nothing keeps a
 * surface from staying semi-transparent and showing B_inf through it (which
 * mimics the attenuation e^{-beta z} and lets the medium collapse). */
typedef struct {
  double sample_weight, end_weight;
  /* 0: sample_weight times the mean over all samples of the batch; 1: the
   * mean over each ray's samples, then over the rays.  The two agree when
   * every ray has as many samples as the others (the official code's
   * sampler); with early termination a ray that turns semi-transparent
   * takes many more samples, and under 0 its share of the prior grows with
   * them (docs/training.md, session 19). */
  int per_ray;
} st_render_prior;
int st_render_backward_ex(const st_render_input *in, const float *d_rgb, const st_render_prior *prior,
                          st_render_grads *grads, double *prior_loss);

/* The water term (training, --water_weight): per ray with an onset (as in
 * the water contrast), the water-resolved render C_w (everything from the
 * onset on replaced by the medium to `far`) against the target pixel y,
 *   L = weight / nrays * sum_rays sum_c rho((C_w - y) / (C_w + 1e-3)),
 *   rho(e) = e^2 / (e^2 + kappa^2)   (Geman-McClure),
 * so the medium is pulled to explain by itself the rays that water nearly
 * explains already (an open-water wall: B_inf goes to the open-water colour)
 * while rays with a visible surface saturate rho and pull on nothing.
 * Gradients go to the medium only: d_med ([ST_MED_NCH][nrays]) is ADDED to
 * (the backward's d_med is its input).  The object samples' values enter as
 * constants. */
int st_render_water_loss(const st_render_input *in, const float *target, double weight, double kappa, float *d_med,
                         double *loss);

/* The distortion loss of mip-NeRF 360 (Barron et al. 2022, eq. 15) on the
 * object weights w_i = T_i (1 - e^{-sigma_i delta_i}) (the clean image's;
 * the medium is closed-form and has no samples to spread):
 *   L = weight / nrays * sum_rays [ sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 du_i ],
 * with the sample intervals mapped by u(t) = t (t <= 1), 2 - 1/t (t > 1) of
 * the normalised ray distance (m_i the interval's midpoint in u, du_i its
 * length), so the contracted shell's long far intervals count as their share
 * of [0, 2), not their length.  It pulls each ray's weight into one compact
 * interval: floaters and semi-transparent fog in front of a surface cost.
 * d_sigma [nsamples] is ADDED to (may be NULL: loss only); O(n) per ray by
 * prefix sums; weight 0 returns loss 0 and touches nothing. */
int st_render_distortion_loss(const st_render_input *in, double weight, float *d_sigma, double *loss);

/* The SfM depth loss (training, --depth_weight): rays with a target
 * distance target_t[r] > 0 (normalised units, finite; anything else: no
 * target) should end there:
 *   L = weight / n_targets * sum_{rays with a target} (1 - sum_i w_i k(e_i)),
 *   k(e) = 1 / (1 + e^2),  e_i = (m_i - t*) / (kappa t*),
 * m_i the sample interval's midpoint, w_i the object weights.  L_ray is the
 * share of the ray's light that does NOT come from within ~kappa t* of the
 * point (transmitted light counts as missed), in [0, 1]: bounded, so a wrong
 * SfM point pulls no harder than a right one.  d_sigma [nsamples] is ADDED
 * to (may be NULL); weight 0 returns 0 and touches nothing. */
int st_render_depth_loss(const st_render_input *in, const float *target_t, double weight, double kappa,
                         float *d_sigma, double *loss);

/* Transmittance prior value and derivative for one T (exposed for tests). */
double st_prior_value(double T, double *dP_dT);

/* Notes on the calls above (docs/rendering.md has the derivation):
 * - Samples of ray r are ray_start[r] .. ray_start[r+1]-1; intervals must
 *   satisfy 0 <= t0 <= t1, t0 >= the previous t1, finite; sigma >= 0 (+inf
 *   allowed), colours finite, sigma_bs/sigma_attn finite >= 0, c_med finite,
 *   far >= 0 or +inf (far below the last t1 means no medium after it).
 *   Anything else returns ST_ERR_NUMERIC (NaN) or ST_ERR_RANGE, naming the
 *   ray and sample, and the outputs are then unspecified.
 * - Per ray everything is accumulated in double; outputs are rounded once.
 * - backward: every gradient output is written (not accumulated); any may be
 *   NULL; d_rgb may be NULL (prior only).  *prior_loss (may be NULL) is the
 *   prior's contribution to L, prior_weight * mean_i P(T_i), the mean over
 *   all samples of the batch; prior_weight == 0 skips the prior entirely.
 *   The medium gradient of sigma_bs is 0 where sigma_bs == 0 and far is
 *   infinite (the rendered value jumps there; the limit is unbounded). */

/* Double-precision twins of the calls above, for finite-difference tests and
 * as a reference: the same code path (the float calls convert per value). */
typedef struct {
  size_t nrays;
  const int64_t *ray_start;
  const double *t0, *t1, *sigma, *r, *g, *b, *med, *far;
} st_render_input_d;
typedef struct {
  double *rgb, *clean, *direct, *backscatter, *trans, *depth, *depth_median, *opacity, *contrast;
} st_render_output_d;
typedef struct {
  double *d_sigma, *d_r, *d_g, *d_b, *d_med;
} st_render_grads_d;
int st_render_forward_d(const st_render_input_d *in, st_render_output_d *out);
int st_render_forward_ex_d(const st_render_input_d *in, st_render_output_d *out, double water_min_contrast);
int st_render_water_loss_d(const st_render_input_d *in, const double *target, double weight, double kappa,
                           double *d_med, double *loss);
int st_render_distortion_loss_d(const st_render_input_d *in, double weight, double *d_sigma, double *loss);
int st_render_depth_loss_d(const st_render_input_d *in, const double *target_t, double weight, double kappa,
                           double *d_sigma, double *loss);
int st_render_backward_d(const st_render_input_d *in, const double *d_rgb, double prior_weight, st_render_grads_d *grads,
                         double *prior_loss);
int st_render_backward_ex_d(const st_render_input_d *in, const double *d_rgb, const st_render_prior *prior,
                            st_render_grads_d *grads, double *prior_loss);

#ifdef __cplusplus
}
#endif
#endif
