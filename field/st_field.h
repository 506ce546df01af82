/* The SeaThru field: object density and colour from a multiresolution hash
 * grid + small MLPs, and the direction-only medium network (paper eq. 22).
 *
 * Layout: every batch is struct-of-arrays, one contiguous float array per
 * channel ([channel][n]), so the MLP kernels vectorise over samples.  The
 * functions below take a whole batch and parallelise internally (OpenMP);
 * reductions run in a fixed order, so results depend only on the seed and the
 * thread count.  This header is the backend contract: a CUDA backend later
 * implements the same calls.
 *
 * Coordinates: positions are in the field's grid frame, [0,1]^3, i.e. after
 * normalisation (colmap_ext/st_bounds.h) and contraction (st_field_contract).
 * Directions are unit vectors in the normalised frame. */
#ifndef ST_FIELD_H
#define ST_FIELD_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Medium model variants (paper Table 1 ablation). */
typedef enum {
  ST_MEDIUM_NONE = 0, /* in air: no medium branch at all */
  ST_MEDIUM_1 = 1,    /* one scalar beta for all channels, beta_D = beta_B (fog) */
  ST_MEDIUM_3 = 3,    /* beta_D = beta_B per channel */
  ST_MEDIUM_6 = 6     /* full model: beta_D, beta_B per channel (default) */
} st_medium_kind;

/* Channels of the medium output, [ST_MED_NCH][nrays]. */
enum {
  ST_MED_CMED_R = 0, ST_MED_CMED_G, ST_MED_CMED_B,       /* c_med = B_inf, sigmoid */
  ST_MED_BS_R, ST_MED_BS_G, ST_MED_BS_B,                 /* sigma_bs = beta_B, softplus */
  ST_MED_ATTN_R, ST_MED_ATTN_G, ST_MED_ATTN_B,           /* sigma_attn = beta_D, softplus */
  ST_MED_NCH
};

typedef struct {
  /* hash grid (instant-ngp) */
  int n_levels;          /* 16 */
  int n_features;        /* features per level, 2 */
  int log2_table_size;   /* 19 */
  int base_resolution;   /* 16 */
  int max_resolution;    /* 2048; per-level growth b = exp(ln(max/base)/(L-1)) */
  /* object MLPs */
  int density_hidden;    /* 64, one hidden layer, ReLU */
  int geo_features;      /* 15 features passed from the density MLP to the colour MLP */
  int color_hidden;      /* 64 */
  int color_layers;      /* hidden layers in the colour MLP, 2 */
  int view_dependent;    /* 0: colour from position only (official code default) */
  int dir_sh_degree;     /* 4: spherical harmonics of the view direction (16 coeffs) */
  /* medium network: direction only, once per ray */
  int medium_kind;       /* st_medium_kind */
  int medium_hidden;     /* 128, one softplus layer as in the official code */
  float medium_sigma_init; /* initial sigma_bs/sigma_attn (per normalised unit) */
  float medium_cmed_init;  /* initial c_med */
  /* 1: the medium network also sees where the ray starts, so the water may
   * differ between cameras (downwelling light fades with depth, so B_inf
   * does; docs/field.md).  Still constant along each ray, so eq. 22's
   * closed forms hold.  The origin enters as clamp((o - center) * scale,
   * +-ST_MEDIUM_ORIGIN_CLAMP) per axis, center and scale from the training
   * cameras (normalised frame), so the features are O(1) for any scene. */
  int medium_origin;
  float medium_origin_center[3];
  float medium_origin_scale;
  /* Bias of the density pre-activation: the initial object density is about
   * e^b per normalised unit (default 0: instant-ngp's e^0 = 1).  A negative
   * value starts the field nearly transparent (an experiment against the
   * medium collapse, docs/training.md; initialisation only, not stored in
   * checkpoints). */
  float density_bias_init;
  uint64_t seed;
} st_field_config;

void st_field_config_default(st_field_config *cfg);

typedef struct st_field st_field;       /* parameters, gradients, optimiser state */
typedef struct st_field_ws st_field_ws; /* activations of one batch, for backward */

int st_field_create(st_field **out, const st_field_config *cfg);
void st_field_free(st_field *f);
const st_field_config *st_field_get_config(const st_field *f);
size_t st_field_num_params(const st_field *f);
/* Switches the medium variant in place (the `auto` model selection). */
int st_field_set_medium_kind(st_field *f, int kind);
/* Makes the medium network output the constants med[ST_MED_NCH] (normalised
 * units: B_inf in (0,1), beta_B and beta_D > 0) for every direction: head
 * weights 0, head biases the inverse activations (logit, log(expm1)).  The
 * field's kind must be 6.  For water known beforehand (`train
 * --medium_path`): the trainer re-applies it after every step. */
int st_field_set_medium_constant(st_field *f, const float med[ST_MED_NCH]);
/* Where |features| of the origin are clamped (in training-camera spreads):
 * a view rendered far from every training camera gets the water of the
 * nearest edge of their range, not an extrapolation. */
#define ST_MEDIUM_ORIGIN_CLAMP 3.0f
/* The origin features of one point (cfg.medium_origin), u[3]. */
void st_medium_origin_features(const st_field_config *c, float ox, float oy, float oz, float u[3]);
/* Makes the medium the same water in every direction (the `auto` rule,
 * docs/training.md): the direction's SH features beyond the constant are
 * replaced by their mean over the n directions given (folded into the
 * hidden layer's bias) and their weights set to 0, then held there by every
 * Adam step. A checkpoint whose direction weights are all 0 loads isotropic.
 * A no-op without a medium; with dir_sh_degree 1 the medium is isotropic
 * already. */
int st_field_set_medium_isotropic(st_field *f, size_t n, const float *dx, const float *dy, const float *dz);
/* 1 when the medium cannot vary with the direction (the call above, or
 * dir_sh_degree 1). */
int st_field_medium_isotropic(const st_field *f);
/* 1 when every direction weight of the medium network is exactly 0. */
int st_field_medium_weights_isotropic(const st_field *f);
/* Sets where c_med (B_inf) starts, per channel (each in (0, 1)): the head
 * biases of the three c_med outputs become logit(rgb); weights are kept.
 * For a fresh field (the trainer's data-driven start). */
int st_field_set_medium_color(st_field *f, const float rgb[3]);
/* Coarse-to-fine over the hash grid's levels (st_hashgrid_coarse_to_fine:
 * `start_levels` on at progress 0, all at progress 1): every encoding, the
 * forward, density, backward and input gradients, sees the weighted levels
 * until the next call.  Training only; a loaded field has every level at 1. */
void st_field_set_coarse_to_fine(st_field *f, double start_levels, double progress);
/* The current weight of level l (1 outside a schedule; 0 for l out of range). */
float st_field_level_weight(const st_field *f, int l);

/* Workspace for up to max_samples samples and max_rays rays per call. */
int st_field_ws_create(st_field_ws **out, const st_field *f, size_t max_samples, size_t max_rays);
void st_field_ws_free(st_field_ws *ws);

/* Mip-NeRF 360 style contraction (L-infinity norm, so the grid stays a box):
 * x if |x|_inf <= 1, else (2 - 1/|x|_inf) x/|x|_inf; then mapped from
 * [-2,2]^3 to [0,1]^3.  n points, in place allowed. */
void st_field_contract(size_t n, const float *x, const float *y, const float *z, float *gx, float *gy, float *gz);

/* Density only (occupancy-grid updates, mesh extraction): no activations kept. */
int st_field_density(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                     float *sigma);
/* Object field forward for training or rendering.  dx/dy/dz may be NULL when
 * the colour is not view dependent.  Keeps activations in ws for backward. */
int st_field_forward(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                     const float *dx, const float *dy, const float *dz, float *sigma, float *r, float *g, float *b);
/* The same forward split in two, so that an encoding computed once serves
 * both a density pre-pass and the forward (the trainer's early ray
 * termination): st_field_encode writes the hash-grid features of n samples
 * to enc ([st_field_enc_dim][ld], ld >= n), st_field_density_encoded is
 * st_field_density from such features (bit-identical values), and
 * st_field_forward_encoded is st_field_forward with the features already in
 * st_field_ws_encoding(ws, n) ([enc_dim][st_field_ws_ld(n)]; NULL when n
 * exceeds the workspace) instead of computed.  gx/gy/gz must be the samples
 * the features came from (backward scatters to their cells). */
size_t st_field_enc_dim(const st_field *f);
float *st_field_ws_encoding(st_field_ws *ws, size_t n);
/* Leading dimension of the workspace's per-sample activations ([ch][ld]) for
 * a batch of n samples: n rounded up to whole 64-byte lines, padded to a
 * count of lines = 33 (mod 64) (at most 4 KiB a row more).  With ld = n a
 * power-of-two batch (65,536 samples: rows 256 KiB apart) put every channel
 * row in one cache set and the forward MLPs ran 1.7x slower (17.9 -> 10.7
 * ms, bench_roofline, AMD EPYC); a count of 1 (mod 64) still cost up to 2x
 * on the AVX2 kernels (docs/benchmarks.md, session 10). */
size_t st_field_ws_ld(size_t n);
/* Copies the features of n samples, enc[e * ld + i] (ld >= n), into
 * st_field_ws_encoding(ws, n) at the workspace's own stride, ready for
 * st_field_forward_encoded. */
int st_field_ws_set_encoding(const st_field *f, st_field_ws *ws, size_t n, const float *enc, size_t ld);
int st_field_encode(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                    float *enc, size_t ld);
int st_field_density_encoded(const st_field *f, st_field_ws *ws, size_t n, const float *enc, size_t ld, float *sigma);
int st_field_forward_encoded(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy,
                             const float *gz, const float *dx, const float *dy, const float *dz, float *sigma, float *r,
                             float *g, float *b);
/* Accumulates parameter gradients from dL/dsigma and dL/drgb of the last
 * st_field_forward on ws. */
int st_field_backward(st_field *f, st_field_ws *ws, size_t n, const float *d_sigma, const float *d_r, const float *d_g,
                      const float *d_b);

/* Medium network: nrays ray origins (normalised frame) and unit directions
 * -> med[ST_MED_NCH * nrays] (SoA, channel c of ray i at med[c * nrays + i]).
 * The origins are read only with cfg.medium_origin (else they may be NULL).
 * For ST_MEDIUM_NONE it writes zeros.  Variants 1 and 3 tie the channels as
 * their names say. */
int st_medium_forward(const st_field *f, st_field_ws *ws, size_t nrays, const float *ox, const float *oy,
                      const float *oz, const float *dx, const float *dy, const float *dz, float *med);
int st_medium_backward(st_field *f, st_field_ws *ws, size_t nrays, const float *d_med);

/* Optimiser: Adam with lr given per step (the trainer owns the schedule).
 * Hash-table rows are updated sparsely (only rows touched since the last
 * step); MLP weights densely.  Gradients are clipped to a global norm
 * (clip <= 0: off).  Zeroes the gradients afterwards.  Returns ST_ERR_NUMERIC
 * and leaves the parameters unchanged if a gradient is NaN/Inf. */
typedef struct {
  float lr, beta1, beta2, eps, clip_norm;
  float weight_decay_mlp; /* L2 on the object MLPs' weight matrices (not biases, not the medium), 0 = off */
  float medium_lr_scale;  /* the medium network's step size is lr x this; 0 holds it (its moments too), 1 = default */
} st_adam_config;
void st_adam_config_default(st_adam_config *c); /* lr 1e-2, 0.9, 0.99, 1e-15 as instant-ngp; clip 0; medium 1 */
int st_field_adam_step(st_field *f, const st_adam_config *c);
void st_field_zero_grad(st_field *f);
/* Forgets the optimiser's moments and step count (a pre-fit hands a fresh
 * Adam to the main run). */
void st_field_adam_reset(st_field *f);
/* Global L2 norm of the current gradients (for logs and clipping). */
double st_field_grad_norm(const st_field *f);

/* Checkpoints: versioned binary with the config, parameters, optimiser state
 * and an opaque trainer blob; written atomically. */
int st_field_save(const st_field *f, const char *path, const void *extra, size_t extra_size);
int st_field_load(st_field **out, const char *path, void **extra, size_t *extra_size);

/* Parameter access for tests (finite differences) and other backends:
 * group 0 = hash table, 1 = density MLP, 2 = colour MLP, 3 = medium MLP. */
size_t st_field_param_count(const st_field *f, int group);
float *st_field_params(st_field *f, int group);
float *st_field_grads(st_field *f, int group);

#ifdef __cplusplus
}
#endif
#endif
