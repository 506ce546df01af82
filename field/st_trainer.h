/* SeaThru-NeRF training loop on a st_dataset: per iteration
 *   sample B rays -> march through the occupancy grid -> medium network once
 *   per ray -> field on all samples -> render (eq. 22) -> loss -> backward
 *   (renderer with the transmittance prior, field, medium) -> Adam with the
 *   warm-up + log-linear learning-rate schedule; occupancy-grid updates every
 *   16 iterations; periodic atomic checkpoints with the full trainer state so
 *   `resume` continues bit for bit.
 *
 * Determinism: every random draw comes from the trainer's st_rng streams and
 * the field's reductions run in a fixed order, so a run depends only on the
 * seed, the data and the thread count (and on max_time_s, which stops it at a
 * wall-clock dependent iteration). */
#ifndef ST_TRAINER_H
#define ST_TRAINER_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "colmap_ext/st_dataset.h"
#include "field/st_field.h"
#include "field/st_sampler.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { ST_LOSS_AUTO = 0, ST_LOSS_RAWNERF = 1, ST_LOSS_MSE = 2, ST_LOSS_MSE_SRGB = 3 } st_loss_kind;
#define ST_MEDIUM_AUTO (-1)

/* Parses "auto|none|1|3|6" -> ST_MEDIUM_AUTO or st_medium_kind; -2 if unknown. */
int st_medium_kind_from_name(const char *s);
const char *st_medium_kind_name(int kind);
/* "auto|rawnerf|mse|mse_srgb"; -1 if unknown. */
int st_loss_kind_from_name(const char *s);
const char *st_loss_kind_name(int kind);

typedef struct {
  int64_t max_iterations;   /* 4000 (docs/training.md, session 19) */
  double max_time_s;        /* 0: no limit */
  int64_t stop_at_iteration;/* 0: off; stop (checkpointed) at this iteration as if killed, for resume tests */
  int batch_rays;           /* 4096 */
  int64_t sample_budget;    /* samples per iteration (rays beyond it are dropped), 0: 64 * batch_rays */
  uint64_t seed;            /* 0 */
  int medium;               /* ST_MEDIUM_AUTO or st_medium_kind (default auto) */
  int medium_fixed;         /* 1: the medium is held at medium_const (COLMAP units, ST_MED_* order), kind 6 */
  double medium_const[ST_MED_NCH];
  int loss;                 /* st_loss_kind (auto: rawnerf, mse_srgb for sRGB inputs with medium none) */
  double lr_init, lr_final; /* 1e-2 -> 1e-3 */
  int64_t lr_warmup;        /* 100 (capped at max_iterations / 8) */
  double prior_weight;      /* 1e-3 (eq. 24 lambda; the official 1e-4 averages over samples spread through empty space too) */
  double end_prior_weight;  /* 1e-1: the same prior on each ray's final object transmittance (st_render_prior) */
  double prior_scale;       /* 0: auto (st_train_prior_scale): both prior weights are multiplied by it; they are set
                               against the RawNeRF loss, and an sRGB MSE of the same colour error is 6-60x smaller,
                               so under mse_srgb they take 0.1 (fern +1.2 dB, docs/training.md, session 26) */
  int prior_per_ray;        /* 1: the per-sample prior is a mean over each ray's samples, then over the rays, as
                               the official code's fixed samples per ray make it; 0: over all samples of the batch */
  double water_weight;      /* 0 (off): the water term (st_render_water_loss) on the medium, against the open-water wall */
  double water_kappa;       /* 0.1: its Geman-McClure scale (relative colour error) */
  double distortion_weight; /* 0 (off): mip-NeRF 360's distortion loss on the object weights (st_render_distortion_loss) */
  double depth_weight;      /* < 0: auto (st_train_depth_weight: 0.03, 0.003 under mse_srgb): the SfM depth loss
                               (st_render_depth_loss) on rays through SfM keypoints; nothing without SfM
                               observations in the training views; 0: off */
  double depth_kappa;       /* 0.05: its kernel's width, relative to the point's distance */
  double depth_rays;        /* 1/16: the batch's share of SfM keypoint rays (with depth_weight > 0) */
  double depth_force;       /* 0.1: in water, each SfM depth ray's cells within [t (1 - h), t (1 + h)] of its point
                               are occupied for its march (st_occ_force_cells); 0: off */
  int64_t seed_iterations;  /* 0: Adam steps fitting the initial density to the SfM points (water only, seed_density) */
  double grad_clip;         /* global-norm clip, 0: off */
  double mlp_weight_decay;  /* 0 (off): L2 on the object MLPs' weight matrices in Adam's gradient
                               (st_adam_config.weight_decay_mlp); 1e-5 holds long runs that collapse without it, at a
                               cost in every test-view measure (docs/training.md, session 21) */
  double adam_beta2;        /* 0.99 (instant-ngp's): Adam's second-moment decay; 0.999 remembers the early, larger
                               gradients ~1000 steps, so the late, vanishing ones take smaller steps: it held the
                               8000-iteration runs that collapse with 0.99, not the 20000-iteration schedule, and costs
                               0.3-0.4 dB at 4000 (docs/training.md, session 22) */
  double prior_until;       /* 0 (off): from this fraction of the schedule on (run progress, as the lr decay) both
                               transmittance priors are off; 0.5 held reef-b-eq7's 8000-iteration runs, 0.25 its 20000
                               (the cut must come before its collapse at ~6000 iterations; 0.5 of 20000 did
                               not), both gaining on every measure (docs/training.md, sessions 23-24) */
  double sample_prior_until; /* 0 (off): as prior_until for the per-sample prior only; the end prior stays.  Worse
                               than prior_until: the end prior alone keeps neither the sunlit open water nor the
                               water by the cameras clear of walls (docs/training.md, session 24) */
  double medium_hold;       /* 0 (off): from this fraction of the schedule on the medium network takes no step; the
                               object field trains on.  Delays the long-run collapse only (session 23) */
  int occ_resolution;       /* 0: auto (st_train_occ_resolution: 64 with medium none, else 128) */
  int occ_update_every;     /* 0: auto (st_train_occ_update_every: 4 at 64^3 or coarser, else 16) */
  int64_t occ_clamp_until;  /* -1 (never): iteration from which the occupancy threshold is absolute (st_occ_set_mean_clamp) */
  int64_t occ_warmup;       /* 4: first grid update (before it all cells are occupied), then every occ_update_every */
  float occ_decay, occ_threshold; /* 0.95, 0.01 */
  double object_radius;     /* 0: auto (2 = all contracted space in air, 1.5 in water); contracted |x|_inf where object cells may be */
  double t_min;             /* 1e-4: early ray termination in training (density pre-pass), 0: off */
  double coarse_to_fine;    /* 0 (off): fraction of the run over which the hash-grid levels fade in */
  double coarse_levels;     /* 4: levels on from the start of a coarse-to-fine schedule */
  int prepass_stage;        /* 16: samples a ray per round of the staged pre-pass (st_prepass.h); 0: march to far, then cut */
  int64_t auto_decide_iteration; /* medium auto: decision point, 0: max_iterations / 4 (or a quarter of max_time_s, after >= 100 iterations) */
  double auto_isotropic_spread; /* medium auto: at the decision, water whose B_inf varies by less than this (rms / mean,
                                   every channel) over the training directions becomes isotropic
                                   (st_field_set_medium_isotropic); 0: never */
  int64_t checkpoint_every; /* 1000 (and at the end) */
  int64_t log_every;        /* 100 (plain log lines when stderr is not a terminal) */
  int progress;             /* 1: progress on stderr, 0: silent */
  st_field_config field;    /* st_field_config_default */
  st_march_config march;    /* st_march_config_default (jitter forced on for training) */
} st_train_config;

void st_train_config_default(st_train_config *c);
/* The factor on both transmittance priors' weights for a resolved loss kind
 * (st_loss_kind): prior_scale when set (> 0), else 1 with the RawNeRF loss
 * and 0.1 with mse_srgb (mse, linear, keeps 1: not measured). */
double st_train_prior_scale(const st_train_config *c, int loss_kind);
/* The SfM depth loss's weight a config trains with under a loss kind:
 * depth_weight when >= 0, else 0.03 x the same loss scale the priors take
 * (0.1 under mse_srgb, docs/training.md, session 27). */
double st_train_depth_weight(const st_train_config *c, int loss_kind);
/* The occupancy grid resolution a config trains with (occ_resolution, or
 * its auto value). */
int st_train_occ_resolution(const st_train_config *c);
/* Iterations between occupancy grid updates a config trains with
 * (occ_update_every, or its auto value: 4 for grids of 64^3 cells or fewer,
 * else 16). */
int st_train_occ_update_every(const st_train_config *c);

typedef struct {
  int64_t iteration;   /* completed iterations */
  double loss, psnr;   /* of the last batch (psnr in the input encoding) */
  double lr;
  double elapsed_s;
  size_t rays, samples;   /* rays rendered, samples through the full field (forward + backward) */
  size_t prepass_samples; /* marched samples encoded and run through the density pre-pass (0 without t_min) */
  double occ_fraction;
  int medium_kind;
} st_train_stats;

typedef struct st_trainer st_trainer;

/* The trainer keeps a pointer to the dataset (must outlive it). */
int st_trainer_create(st_trainer **out, const st_dataset *ds, const st_train_config *cfg);
void st_trainer_free(st_trainer *t);
/* One iteration; ST_ERR_NUMERIC with a clear message on NaN/Inf (parameters
 * stay those of the last good step). */
int st_trainer_step(st_trainer *t, st_train_stats *stats);
/* Trains until max_iterations / max_time_s / stop_at_iteration; writes a
 * checkpoint to ckpt_path (if not NULL) every checkpoint_every iterations and
 * at the end; one CSV row per log_every iterations to csv (may be NULL). */
int st_trainer_run(st_trainer *t, const char *ckpt_path, FILE *csv, st_train_stats *stats);
/* Atomic checkpoint: field + trainer state (iteration, rng, occupancy grid,
 * normalisation, medium kind, dataset signature). */
int st_trainer_save(const st_trainer *t, const char *path);
/* Restores a checkpoint written by st_trainer_save for the same dataset
 * (signature checked) and continues from its iteration. */
int st_trainer_resume(st_trainer *t, const char *path);

/* Makes st_trainer_run return (checkpoint written) once the iteration
 * reaches `iteration` or the elapsed time reaches `time_s` (0: no such
 * pause), ahead of the configured end: the break a caller takes between
 * rounds of pose refinement.  The schedules still run on the configured
 * budget, and the time between runs counts as elapsed. */
void st_trainer_set_pause(st_trainer *t, int64_t iteration, double time_s);
/* The dataset's poses were replaced (st_dataset_set_poses): recomputes what
 * the trainer derived from them (which grid cells the cameras see). */
int st_trainer_poses_changed(st_trainer *t);
/* Seconds of training so far (a resumed run's earlier ones included). */
double st_trainer_elapsed(const st_trainer *t);
int64_t st_trainer_iteration(const st_trainer *t);
st_field *st_trainer_field(st_trainer *t);
const st_occupancy *st_trainer_occupancy(const st_trainer *t);
int st_trainer_medium_kind(const st_trainer *t);
/* Learning rate at a step: quarter-sine warm-up from 1% over min(lr_warmup,
 * max_iterations / 8) steps, times the
 * log-linear decay lr_init -> lr_final at max_iterations. */
double st_train_lr(const st_train_config *c, int64_t step);
/* The same with the decay at a given training progress in [0,1] (the
 * trainer uses max(step / max_iterations, elapsed / max_time_s)). */
double st_train_lr_progress(const st_train_config *c, int64_t step, double progress);

/* Medium coefficients over the training directions (normalised units, per
 * channel): mean and standard deviation of beta_D, beta_B, B_inf. */
typedef struct {
  int kind;
  double beta_D[3], beta_B[3], B_inf[3];
  double beta_D_std[3], beta_B_std[3], B_inf_std[3];
  size_t num_directions;
} st_medium_summary;
int st_trainer_medium_summary(st_trainer *t, st_medium_summary *s);
/* The auto rule on a summary (see docs/training.md); returns a st_medium_kind. */
int st_medium_choose(const st_medium_summary *s);
/* The auto rule's second half: 1 when the summary's water is the same in
 * every direction to within max_spread (B_inf's rms over its mean, every
 * channel); 0 without a medium or with max_spread <= 0. */
int st_medium_choose_isotropic(const st_medium_summary *s, double max_spread);

/* ---- a trained model on disk (render / eval) ---- */
typedef struct {
  uint64_t signature;
  int64_t iteration;
  int medium_kind;
  int encoding;
  st_dataset_norm norm;
} st_model_state;

/* Loads M/field.ckpt: the field, the occupancy grid and the state. */
int st_trained_load(const char *ckpt_path, st_field **field, st_occupancy **occ, st_model_state *state);

/* ---- rendering whole views with a trained field (render, eval) ---- */
typedef struct {
  int width, height;
  /* [3][w*h] linear planes; depth and opacity [w*h] */
  float *rgb, *clean, *direct, *backscatter;
  float *depth;   /* z-depth along the optical axis, COLMAP units, 0 = no surface */
  float *opacity; /* 1 - object transmittance */
  float *spread;  /* weighted sd of the sample midpoints along the ray, as z, COLMAP units (st_depth_ray_stats) */
  float *contrast; /* water contrast (field/st_render.h), INFINITY in air */
} st_view_image;

void st_view_image_free(st_view_image *v);

typedef struct {
  const float *medium_const; /* NULL: the medium network; else [ST_MED_NCH] constants (normalised units) */
  int medium_kind;           /* of the field (NONE renders no medium) */
  float opacity_threshold;   /* 0.5: below it the depth is 0 ("no surface") */
  float min_contrast;        /* 0 (off): rays with a water contrast below it render as open water: no depth,
                                the surface gone from clean and direct (st_render_forward_ex) */
  float t_min;               /* early ray termination: 1e-4 */
  size_t tile_rays;          /* 1024 rays per tile (64 samples a ray on average before a split) */
  int progress;              /* print a progress line on stderr */
} st_view_config;
void st_view_config_default(st_view_config *c);

int st_render_view(const st_field *f, const st_occupancy *occ, const st_dataset_norm *norm, const st_camera *cam,
                   const st_image_rec *im, float near, float far, const st_view_config *vc, st_view_image *out);

#ifdef __cplusplus
}
#endif
#endif
