#include "field/st_trainer.h"

/* Iterations the medium is fitted before `--medium auto` may decide under a
 * time budget: by 80 the simulated scenes' medium has left its init (equal
 * channels, read as fog) - water's B_inf within 3% of the truth, air's at
 * 1e-5 (session 6) - so 100 leaves short budgets a decision. */
#define ST_AUTO_MIN_ITERATIONS 100
/* rays marched per early-termination chunk (st_trainer_step): few rays
 * marched past a full sample budget (1024 doubled the young field's pre-pass) */
#define MARCH_CHUNK ((size_t)256)

#include "colmap_ext/st_bounds.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_depth.h"
#include "field/st_loss.h"
#include "field/st_prepass.h"
#include "field/st_render.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

/* ---- names ---- */

int st_medium_kind_from_name(const char *s) {
  if (!s || !strcmp(s, "auto")) return ST_MEDIUM_AUTO;
  if (!strcmp(s, "none") || !strcmp(s, "0")) return ST_MEDIUM_NONE;
  if (!strcmp(s, "1")) return ST_MEDIUM_1;
  if (!strcmp(s, "3")) return ST_MEDIUM_3;
  if (!strcmp(s, "6")) return ST_MEDIUM_6;
  return -2;
}

const char *st_medium_kind_name(int k) {
  switch (k) {
  case ST_MEDIUM_AUTO: return "auto";
  case ST_MEDIUM_NONE: return "none";
  case ST_MEDIUM_1: return "1";
  case ST_MEDIUM_3: return "3";
  case ST_MEDIUM_6: return "6";
  }
  return "?";
}

int st_loss_kind_from_name(const char *s) {
  if (!s || !strcmp(s, "auto")) return ST_LOSS_AUTO;
  if (!strcmp(s, "rawnerf")) return ST_LOSS_RAWNERF;
  if (!strcmp(s, "mse")) return ST_LOSS_MSE;
  if (!strcmp(s, "mse_srgb")) return ST_LOSS_MSE_SRGB;
  return -1;
}

const char *st_loss_kind_name(int k) {
  switch (k) {
  case ST_LOSS_AUTO: return "auto";
  case ST_LOSS_RAWNERF: return "rawnerf";
  case ST_LOSS_MSE: return "mse";
  case ST_LOSS_MSE_SRGB: return "mse_srgb";
  }
  return "?";
}

void st_train_config_default(st_train_config *c) {
  memset(c, 0, sizeof *c);
  /* Long enough for every converged reference the benchmarks compare with
   * (reef-b-eq7's 4000-iteration runs); longer runs of the 1e-2 -> 1e-3
   * schedule gave way to fog on reef-b-eq7 (at ~3900 of 8000 and ~4100 of
   * 20000 iterations before session 19, ~5900 of 8000 since), docs/training.md,
   * session 19 and "Known limits". */
  c->max_iterations = 4000;
  c->batch_rays = 4096;
  c->medium = ST_MEDIUM_AUTO;
  c->loss = ST_LOSS_AUTO;
  c->lr_init = 1e-2;
  c->lr_final = 1e-3;
  c->lr_warmup = 100;
  c->prior_weight = 1e-3;
  c->end_prior_weight = 1e-1;
  c->prior_per_ray = 1; /* docs/training.md, session 19 */
  c->water_weight = 0.0;
  c->distortion_weight = 0.0;
  c->depth_weight = -1; /* auto: st_train_depth_weight */
  c->depth_kappa = 0.05;
  c->depth_rays = 1.0 / 16.0;
  c->depth_force = 0.1; /* docs/training.md, session 16 */
  c->auto_isotropic_spread = 0.15;
  c->water_kappa = 0.1;
  c->seed_iterations = 0;
  c->grad_clip = 0;
  c->mlp_weight_decay = 0;
  c->adam_beta2 = 0.99;
  c->medium_hold = 0;
  c->prior_until = 0;
  c->sample_prior_until = 0;
  c->occ_resolution = 0; /* auto: st_train_occ_resolution */
  c->occ_update_every = 0; /* auto: st_train_occ_update_every */
  c->occ_warmup = 4;
  c->occ_clamp_until = -1;
  c->occ_decay = 0.95f;
  c->occ_threshold = 0.01f;
  c->t_min = 1e-4;
  c->prepass_stage = ST_PREPASS_STAGE;
  c->coarse_to_fine = 0.0;
  c->coarse_levels = 4.0;
  c->checkpoint_every = 1000;
  c->log_every = 100;
  c->progress = 1;
  st_field_config_default(&c->field);
  c->field.medium_sigma_init = 0.0f; /* auto: 1 / st_dataset_scene_depth */
  c->field.medium_cmed_init = 0.0f;  /* auto: 2 x the pixels' per-channel median, at most 0.2 */
  st_march_config_default(&c->march);
}

double st_train_lr(const st_train_config *c, int64_t step) {
  double T = c->max_iterations > 0 ? (double)c->max_iterations : 1.0;
  return st_train_lr_progress(c, step, (double)step / T);
}

double st_train_lr_progress(const st_train_config *c, int64_t step, double progress) {
  double p = fmin(fmax(progress, 0.0), 1.0);
  double lr = exp(log(c->lr_init) * (1.0 - p) + log(c->lr_final) * p);
  /* a short run keeps most of its steps: the warm-up is at most 1/8 of it */
  int64_t warm = c->lr_warmup < c->max_iterations / 8 ? c->lr_warmup : c->max_iterations / 8;
  /* ... and at most 1/8 of the progress: under a time budget the decay runs
   * on the clock, and a 120 s run on one core (~100 iterations) spent its
   * whole length in a 100-step warm-up under the decay, never above 7e-4 */
  double w = warm > 0 ? fmax((double)step / (double)warm, 8.0 * p) : 1.0;
  if (w < 1.0) {
    /* multinerf's delayed start: from 1% of the rate up to it along a
     * quarter sine, so the early hash-grid updates cannot overshoot */
    lr *= 0.01 + 0.99 * sin(0.5 * M_PI * w);
  }
  return lr;
}

/* ---- sRGB transfer for PSNR in the input encoding ---- */
static inline float srgb_encode(float x) {
  x = fminf(fmaxf(x, 0.0f), 1.0f);
  return x <= 0.0031308f ? 12.92f * x : 1.055f * powf(x, 1.0f / 2.4f) - 0.055f;
}

/* ---- trainer ---- */

enum { RNG_BATCH = 0, RNG_MARCH = 1, RNG_OCC = 2, NRNG = 3 };

struct st_trainer {
  const st_dataset *ds;
  st_train_config cfg;
  int loss_kind;
  st_field *field;
  st_field_ws *ws;
  st_occupancy *occ;
  st_march_config mcfg;
  st_rng rng[NRNG];
  int64_t iteration;
  int medium_kind;
  int auto_pending; /* medium auto: decision not made yet */
  st_ray_batch batch;
  st_samples samples;
  size_t sample_cap;
  st_samples chunk; /* the kept samples of one chunk of rays */
  /* hash-grid features of the kept samples of the whole batch
   * ([enc_dim][sample_budget]): encoded once by the pre-pass, reused by the
   * forward */
  float *enc_keep;
  st_prepass *pre; /* early termination (cfg.t_min > 0) */
  /* per-iteration buffers */
  float *sdx, *sdy, *sdz;               /* per-sample directions (view-dependent colour) */
  float *sigma, *r, *g, *b;             /* per sample */
  float *d_sigma, *d_r, *d_g, *d_b;     /* per sample */
  float *med, *d_med;                   /* [NCH][batch] */
  float *pred, *target, *d_pred;        /* [3][batch] */
  float *target_t;                      /* [batch] SfM depth rays' target distance, NaN: none */
  float *force_g;                       /* [3][force_cap] grid points of the SfM depth rays' forced windows */
  size_t force_cap;
  double t_start, elapsed_before;
  int64_t pause_iteration; /* st_trainer_set_pause, 0: none */
  double pause_time_s;
  uint8_t *visible;
};

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

double st_trainer_elapsed(const st_trainer *t) { return t->elapsed_before + now_s() - t->t_start; }

static int alloc_f(float **p, size_t n) {
  free(*p);
  *p = malloc((n ? n : 1) * sizeof **p);
  return *p ? ST_OK : st_error_set(ST_ERR_NOMEM, "trainer: out of memory (%zu floats)", n);
}

void st_trainer_free(st_trainer *t) {
  if (!t) return;
  st_field_ws_free(t->ws);
  st_field_free(t->field);
  st_occ_free(t->occ);
  st_ray_batch_free(&t->batch);
  st_samples_free(&t->samples);
  st_samples_free(&t->chunk);
  st_prepass_free(t->pre);
  float *bufs[] = {t->sdx, t->sdy, t->sdz, t->sigma, t->r, t->g, t->b, t->d_sigma, t->d_r, t->d_g, t->d_b,
                   t->med, t->d_med, t->pred, t->target, t->d_pred, t->target_t};
  for (size_t i = 0; i < sizeof bufs / sizeof bufs[0]; i++) free(bufs[i]);
  free(t->visible);
  free(t->enc_keep);
  free(t->force_g);
  free(t);
}

/* The SfM depth loss pulls a keypoint ray's weight to its point, but only
 * through samples: where the young field put a textureless patch too deep
 * (reef-b-cycles' sand, docs/depth.md) and the update then emptied the cells
 * at the true depth, the ray has no sample there and the loss can only thin
 * the wrong layer.  For this iteration's march the cells of each depth ray's
 * window [t (1 - h), t (1 + h)] are switched on (points half a cell apart),
 * and switched off again after the march (st_occ_unforce). */
#define FORCE_POINTS_PER_RAY 64
static int force_windows(st_trainer *t, size_t K) {
  const double h = t->cfg.depth_force;
  /* water only: in air (fern, 600 s) the windows cost 30% more samples an
   * iteration and 0.15 dB (docs/training.md, session 16) */
  if (!(h > 0) || K == 0 || t->medium_kind == ST_MEDIUM_NONE) return ST_OK;
  const st_ray_batch *rb = &t->batch;
  if (t->force_cap < K * FORCE_POINTS_PER_RAY) {
    size_t cap = K * FORCE_POINTS_PER_RAY;
    float *p = realloc(t->force_g, 3 * cap * sizeof *p);
    if (!p) return st_error_set(ST_ERR_NOMEM, "trainer: %zu forced window points", cap);
    t->force_g = p, t->force_cap = cap;
  }
  const size_t cap = t->force_cap;
  float *gx = t->force_g, *gy = gx + cap, *gz = gx + 2 * cap;
  const double step = 2.0 / (double)st_occ_resolution(t->occ); /* half a unit-box cell (4 / res) */
  size_t n = 0;
  for (size_t i = 0; i < K; i++) {
    double ts = t->target_t[i];
    if (!(ts > 0) || !isfinite(ts)) continue;
    double a = fmax(ts * (1.0 - h), (double)rb->near[i]), b = fmin(ts * (1.0 + h), (double)rb->far[i]);
    if (!(b > a)) continue;
    /* b > a: at least 2 points, both ends included */
    int m = (int)fmin((double)FORCE_POINTS_PER_RAY, ceil((b - a) / step) + 1.0);
    for (int j = 0; j < m; j++) {
      double tt = a + (b - a) * j / (m - 1), g[3];
      st_occ_contract(rb->ox[i] + tt * rb->dx[i], rb->oy[i] + tt * rb->dy[i], rb->oz[i] + tt * rb->dz[i], g);
      gx[n] = (float)g[0], gy[n] = (float)g[1], gz[n] = (float)g[2];
      n++;
    }
  }
  return st_occ_force_cells(t->occ, n, gx, gy, gz);
}

/* Inverse of st_field_contract for a grid point: grid [0,1] -> y in [-2,2],
 * x = y where |y|_inf <= 1, else y / |y|_inf * 1 / (2 - |y|_inf). */
static void uncontract(const double g[3], double x[3]) {
  double y[3], m = 0;
  for (int k = 0; k < 3; k++) y[k] = 4.0 * g[k] - 2.0, m = fmax(m, fabs(y[k]));
  if (m <= 1) {
    for (int k = 0; k < 3; k++) x[k] = y[k];
    return;
  }
  double r = 1.0 / fmax(2.0 - m, 1e-6);
  for (int k = 0; k < 3; k++) x[k] = y[k] / m * r;
}

/* The summary's directions: a batch of training rays from its own stream
 * (the summary must not shift the training draws), the same every call. */
static int summary_batch(st_trainer *t, st_ray_batch *rb) {
  st_rng rng;
  st_rng_seed(&rng, t->cfg.seed ^ 0x5eed5eedULL, 77);
  return st_dataset_sample_batch(t->ds, &rng, (size_t)t->cfg.batch_rays, rb);
}

/* The frame of the medium's origin features (cfg.medium_origin): the mean
 * training camera centre (normalised frame) and 1 / the largest per-axis
 * spread of the centres, so that the training cameras' features are O(1)
 * whatever the scene's size.  Cameras all in one place (spread ~0) give the
 * features ~0: a medium that cannot tell them apart. */
static void medium_origin_frame(const st_dataset *ds, float center[3], float *scale) {
  const st_model *m = st_dataset_model(ds);
  const st_dataset_norm *nm = st_dataset_get_norm(ds);
  size_t n = st_dataset_num_train(ds);
  double sum[3] = {0}, sq[3] = {0};
  for (size_t i = 0; i < n; i++) {
    double c[3], x[3];
    st_image_center(&m->images[st_dataset_train_image(ds, i)], c);
    for (int a = 0; a < 3; a++) {
      x[a] = 0;
      for (int b = 0; b < 3; b++) x[a] += nm->R[3 * a + b] * (c[b] - nm->center[b]);
      x[a] *= nm->scale;
      sum[a] += x[a], sq[a] += x[a] * x[a];
    }
  }
  double spread = 0;
  for (int a = 0; a < 3; a++) {
    double mu = n ? sum[a] / (double)n : 0.0;
    center[a] = (float)mu;
    double var = n ? sq[a] / (double)n - mu * mu : 0.0;
    if (var > spread * spread) spread = sqrt(var);
  }
  *scale = spread > 1e-6 ? (float)(1.0 / spread) : 1.0f;
}

/* --medium_path: known water, COLMAP units -> normalised (sigma / scale, as
 * `render --medium_path`), written into the medium network's head. */
static int apply_fixed_medium(st_trainer *t) {
  if (!t->cfg.medium_fixed) return ST_OK;
  const double scale = st_dataset_get_norm(t->ds)->scale;
  float med[ST_MED_NCH];
  for (int c = 0; c < ST_MED_NCH; c++)
    med[c] = (float)(c >= ST_MED_BS_R ? t->cfg.medium_const[c] / scale : t->cfg.medium_const[c]);
  return st_field_set_medium_constant(t->field, med);
}

/* Twice the per-channel median of ST_CMED_RAYS training pixels, drawn with
 * their own rng stream (the training batches are unchanged), capped at
 * ST_CMED_MAX and clamped below at 0.002 so that the logit stays finite. */
#define ST_CMED_RAYS 65536
#define ST_CMED_MAX 0.2f
static int pixel_median_capped(const st_dataset *ds, uint64_t seed, float rgb[3]) {
  st_rng r;
  st_rng_seed(&r, seed, 101);
  st_ray_batch b;
  st_ray_batch_init(&b);
  int rc = st_ray_batch_reserve(&b, ST_CMED_RAYS);
  if (!rc) rc = st_dataset_sample_batch(ds, &r, ST_CMED_RAYS, &b);
  double *v = rc ? NULL : malloc(sizeof(double) * (b.n ? b.n : 1));
  if (!rc && !v) rc = st_error_set(ST_ERR_NOMEM, "trainer: out of memory");
  for (int c = 0; !rc && c < 3; c++) {
    size_t n = 0;
    for (size_t i = 0; i < b.n; i++) {
      float x = b.rgb[(size_t)c * b.cap + i];
      if (isfinite(x)) v[n++] = x;
    }
    const float q = n ? (float)st_percentile(v, n, 50.0) : ST_CMED_MAX;
    rgb[c] = fminf(fmaxf(2.0f * q, 0.002f), ST_CMED_MAX);
  }
  free(v);
  st_ray_batch_free(&b);
  return rc;
}

static double object_radius(const st_trainer *t) {
  if (t->cfg.object_radius > 0) return fmin(t->cfg.object_radius, 2.0);
  /* In water the far shell is open water: an object there would be a
   * backdrop painted with the water colour that competes with the medium
   * (the paper disables Mip-NeRF 360's infinite last interval for this
   * reason).  The object field keeps a margin beyond the box (radius 1.5 in
   * contracted units = twice the box) for reef the SfM points did not
   * reach; in air the whole contracted space holds the background. */
  return t->medium_kind == ST_MEDIUM_NONE ? 2.0 : 1.5;
}

/* A cell is visible if its centre projects inside some training image in
 * front of the camera: the field stays empty where no camera could have
 * constrained it (floaters behind the cameras cost samples and nothing else). */
static int compute_visibility(st_trainer *t) {
  int res = st_occ_resolution(t->occ);
  const double rad = object_radius(t);
  size_t nc = (size_t)res * res * res;
  free(t->visible);
  t->visible = calloc(nc, 1);
  if (!t->visible) return st_error_set(ST_ERR_NOMEM, "trainer: out of memory");
  const st_model *m = st_dataset_model(t->ds);
  const st_dataset_norm *nm = st_dataset_get_norm(t->ds);
  size_t ntr = st_dataset_num_train(t->ds);
#pragma omp parallel for schedule(static)
  for (int64_t c = 0; c < (int64_t)nc; c++) {
    int ix = (int)(c % res), iy = (int)((c / res) % res), iz = (int)(c / ((int64_t)res * res));
    double g[3] = {(ix + 0.5) / res, (iy + 0.5) / res, (iz + 0.5) / res}, xn[3], xw[3];
    double cinf = fmax(fabs(4.0 * g[0] - 2.0), fmax(fabs(4.0 * g[1] - 2.0), fabs(4.0 * g[2] - 2.0)));
    if (cinf > rad) continue;
    uncontract(g, xn);
    st_norm_invert_point(nm, xn, xw);
    for (size_t v = 0; v < ntr && !t->visible[c]; v++) {
      const st_image_rec *im = &m->images[st_dataset_train_image(t->ds, v)];
      const st_camera *cam = st_model_find_camera(m, im->camera_id);
      double xc[3], uv[2];
      st_image_world_to_cam(im, xw, xc);
      if (!st_camera_model_is_fisheye(cam->model_id) && xc[2] <= 0) continue;
      if (st_camera_project(cam, xc, uv)) continue;
      /* a cell spans several pixels far away: accept a margin of 10% */
      double mw = 0.1 * (double)cam->width, mh = 0.1 * (double)cam->height;
      if (uv[0] >= -mw && uv[0] <= (double)cam->width + mw && uv[1] >= -mh && uv[1] <= (double)cam->height + mh)
        t->visible[c] = 1;
    }
  }
  st_occ_mark_visible(t->occ, t->visible);
  return ST_OK;
}

/* The cell of a contracted grid point g in [0,1]^3, clamped into the grid. */
static void grid_cell(int res, const float g[3], int c[3]) {
  for (int k = 0; k < 3; k++) c[k] = (int)fminf(fmaxf(g[k] * (float)res, 0.f), (float)(res - 1));
}

/* Seeds the object density from the SfM points before the first iteration
 * (water only): log sigma is fitted for seed_iterations Adam steps to a
 * dense slab around the points (half the samples) and to near-empty space at
 * uniform points of the contracted grid in visible cells farther than two
 * cells from any point (most of them in the shell outside the unit box,
 * where the open water's rays end).  The default start (sigma ~ 1 per unit
 * everywhere) leaves open-water rays with T_n ~ 0.1, inside the end prior's
 * basin at T_n = 0, and they keep an opaque wall that renders as open water
 * does; seeded, most of them start in the T_n = 1 basin.  Emptying the box
 * harder (cells drawn box-first, or only the cells the tracks carve) also
 * empties the seabed between sparse points and costs 7-8 dB (docs/training.md,
 * "The open-water wall"). */
static int seed_density(st_trainer *t) {
  const st_model *m = st_dataset_model(t->ds);
  int64_t K = t->cfg.seed_iterations;
  if (K <= 0 || t->medium_kind == ST_MEDIUM_NONE || m->num_points < 8) return ST_OK;
  const st_dataset_norm *nm = st_dataset_get_norm(t->ds);
  const int res = st_occ_resolution(t->occ), dil = 2;
  size_t nc = (size_t)res * res * res, np = m->num_points;
  size_t n = (size_t)t->cfg.sample_budget < 8192 ? (size_t)t->cfg.sample_budget : 8192;
  float *pg = malloc(3 * np * sizeof *pg);
  uint8_t *near = calloc(nc, 1);
  float *dir = calloc(3 * n, sizeof *dir); /* any unit direction: the colour gets no gradient */
  int rc = ST_OK;
  if (!pg || !near || !dir) {
    rc = st_error_set(ST_ERR_NOMEM, "trainer: density seeding for %zu points", np);
    goto done;
  }
  for (size_t i = 0; i < np; i++) {
    double xn[3];
    st_norm_apply_point(nm, m->points[i].xyz, xn);
    float x = (float)xn[0], y = (float)xn[1], z = (float)xn[2];
    st_field_contract(1, &x, &y, &z, pg + 3 * i, pg + 3 * i + 1, pg + 3 * i + 2);
    int c[3];
    grid_cell(res, pg + 3 * i, c);
    for (int dz = -dil; dz <= dil; dz++)
      for (int dy = -dil; dy <= dil; dy++)
        for (int dx = -dil; dx <= dil; dx++) {
          int ix = c[0] + dx, iy = c[1] + dy, iz = c[2] + dz;
          if (ix < 0 || iy < 0 || iz < 0 || ix >= res || iy >= res || iz >= res) continue;
          near[((size_t)iz * res + iy) * res + ix] = 1;
        }
  }
  for (size_t i = 0; i < n; i++) dir[2 * n + i] = 1.0f;
  /* slab: 1.5 cells of jitter around each point, tau ~ 5 across it */
  const float jit = 1.5f / (float)res, ln_hi = logf(50.f), ln_lo = logf(0.01f);
  st_rng rng;
  st_rng_seed(&rng, t->cfg.seed, 1000);
  float *gx = t->sdx, *gy = t->sdy, *gz = t->sdz;
  float *target = t->d_sigma; /* ln sigma wanted, overwritten by dL/dsigma */
  st_adam_config ac;
  st_adam_config_default(&ac);
  ac.lr = 1e-2f;
  for (int64_t it = 0; it < K && !rc; it++) {
    size_t k = 0, tries = 0;
    while (k < n) {
      /* the empty half gives up after 64 n draws (no visible cell far from
       * the points): slab samples fill the rest */
      if (k < n / 2 || ++tries > 64 * n) {
        size_t i = st_rng_below(&rng, (uint32_t)np);
        gx[k] = pg[3 * i] + jit * (float)st_rng_normal(&rng);
        gy[k] = pg[3 * i + 1] + jit * (float)st_rng_normal(&rng);
        gz[k] = pg[3 * i + 2] + jit * (float)st_rng_normal(&rng);
        target[k] = ln_hi;
      } else {
        gx[k] = (float)st_rng_f64(&rng), gy[k] = (float)st_rng_f64(&rng), gz[k] = (float)st_rng_f64(&rng);
        float g[3] = {gx[k], gy[k], gz[k]};
        int q[3];
        grid_cell(res, g, q);
        size_t c = ((size_t)q[2] * res + q[1]) * res + q[0];
        if (near[c] || !t->visible[c]) continue;
        target[k] = ln_lo;
      }
      gx[k] = fminf(fmaxf(gx[k], 0.f), 1.f), gy[k] = fminf(fmaxf(gy[k], 0.f), 1.f), gz[k] = fminf(fmaxf(gz[k], 0.f), 1.f);
      k++;
    }
    /* density only: the colour heads get zero gradients */
    if ((rc = st_field_forward(t->field, t->ws, n, gx, gy, gz, dir, dir + n, dir + 2 * n, t->sigma, t->r, t->g,
                                t->b))) break;
    for (size_t i = 0; i < n; i++) {
      /* (ln sigma - ln target)^2, mean over the samples */
      double s = (double)t->sigma[i] + 1e-6;
      t->d_sigma[i] = (float)(2.0 * (log(s) - (double)target[i]) / s / (double)n);
    }
    memset(t->d_r, 0, n * sizeof *t->d_r);
    memset(t->d_g, 0, n * sizeof *t->d_g);
    memset(t->d_b, 0, n * sizeof *t->d_b);
    if ((rc = st_field_backward(t->field, t->ws, n, t->d_sigma, t->d_r, t->d_g, t->d_b))) break;
    if ((rc = st_field_adam_step(t->field, &ac))) break;
  }
  st_field_adam_reset(t->field);
done:
  free(pg);
  free(near);
  free(dir);
  return rc;
}

/* The kept samples' features for the whole batch ([enc_dim][sample_budget]),
 * sized by the current field (a resumed checkpoint's width may differ from
 * the config's); the chunk buffers regrow on first use. */
static int alloc_encodings(st_trainer *t) {
  if (t->cfg.t_min <= 0) return ST_OK;
  return alloc_f(&t->enc_keep, (size_t)t->cfg.sample_budget * st_field_enc_dim(t->field));
}

static int ensure_sample_cap(st_trainer *t, size_t ns) {
  if (ns <= t->sample_cap) return ST_OK;
  size_t cap = ns + ns / 4;
  float **ps[] = {&t->sigma, &t->r, &t->g, &t->b, &t->d_sigma, &t->d_r, &t->d_g, &t->d_b, &t->sdx, &t->sdy, &t->sdz};
  for (size_t i = 0; i < sizeof ps / sizeof ps[0]; i++) {
    int rc = alloc_f(ps[i], cap);
    if (rc) return rc;
  }
  t->sample_cap = cap;
  return ST_OK;
}

int st_trainer_create(st_trainer **out, const st_dataset *ds, const st_train_config *cfg) {
  *out = NULL;
  if (cfg->batch_rays <= 0 || cfg->batch_rays > (1 << 24))
    return st_error_set(ST_ERR_ARG, "trainer: batch_rays %d out of range [1, 2^24]", cfg->batch_rays);
  if (cfg->max_iterations <= 0) return st_error_set(ST_ERR_ARG, "trainer: max_iterations must be positive");
  if (!(cfg->lr_init > 0) || !(cfg->lr_final > 0))
    return st_error_set(ST_ERR_ARG, "trainer: learning rates must be positive");
  if (!(cfg->adam_beta2 > 0 && cfg->adam_beta2 < 1))
    return st_error_set(ST_ERR_ARG, "trainer: adam_beta2 %g outside (0, 1)", cfg->adam_beta2);
  if (!(cfg->prior_scale >= 0 && cfg->prior_scale < 1e6))
    return st_error_set(ST_ERR_ARG, "trainer: prior_scale %g outside [0, 1e6) (0: auto)", cfg->prior_scale);
  if (!isfinite(cfg->depth_weight))
    return st_error_set(ST_ERR_ARG, "trainer: depth_weight %g is not finite (< 0: auto)", cfg->depth_weight);
  const struct {
    const char *name;
    double at;
  } cuts[] = {{"medium_hold", cfg->medium_hold},
              {"prior_until", cfg->prior_until},
              {"sample_prior_until", cfg->sample_prior_until}};
  for (size_t i = 0; i < sizeof cuts / sizeof cuts[0]; i++)
    if (!(cuts[i].at >= 0 && cuts[i].at <= 1))
      return st_error_set(ST_ERR_ARG, "trainer: %s %g outside [0, 1]", cuts[i].name, cuts[i].at);
  st_trainer *t = calloc(1, sizeof *t);
  if (!t) return st_error_set(ST_ERR_NOMEM, "trainer: out of memory");
  t->ds = ds;
  t->cfg = *cfg;
  if (t->cfg.sample_budget <= 0) t->cfg.sample_budget = 64 * (int64_t)cfg->batch_rays;
  t->cfg.occ_update_every = st_train_occ_update_every(&t->cfg);
  if (cfg->medium_fixed && cfg->medium != ST_MEDIUM_AUTO && cfg->medium != ST_MEDIUM_6) {
    free(t);
    return st_error_set(ST_ERR_ARG, "trainer: a fixed medium is the 6-parameter model (--medium 6 or auto)");
  }
  t->medium_kind = cfg->medium == ST_MEDIUM_AUTO || cfg->medium_fixed ? ST_MEDIUM_6 : cfg->medium;
  t->auto_pending = cfg->medium == ST_MEDIUM_AUTO && !cfg->medium_fixed;
  t->loss_kind = cfg->loss;
  if (t->loss_kind == ST_LOSS_AUTO)
    t->loss_kind = st_dataset_encoding(ds) == ST_ENC_SRGB && cfg->medium == ST_MEDIUM_NONE ? ST_LOSS_MSE_SRGB
                                                                                         : ST_LOSS_RAWNERF;
  st_field_config fc = cfg->field;
  fc.medium_kind = t->medium_kind;
  fc.seed = cfg->seed;
  int rc;
  size_t B = (size_t)cfg->batch_rays;
  /* Medium coefficients start where the water matters at the scene's own
   * distance, sigma = 1 / typical depth (e^{-1} of the direct signal left):
   * a medium 20x too weak at the start lets object fog take over the water
   * before the medium network has moved (docs/training.md). */
  if (!(fc.medium_sigma_init > 0)) {
    double sd = st_dataset_scene_depth(ds);
    fc.medium_sigma_init = (float)fmin(fmax(1.0 / (sd > 0 ? sd : 1.0), 1e-3), 1e3);
  }
  /* B_inf starts at twice the per-channel median of the training pixels, at
   * most 0.2 (the old fixed start).  In dark water 0.2 was 4-20x the water
   * (reef-b-cycles: median 0.010 0.038 0.046): the object field darkened the
   * open water with walls first and kept them (test 39.2 dB, depth AbsRel
   * 0.31 at 600 s); started near or below the water it makes the surfaces
   * opaque and the medium fills the rest (44-46.6 dB, AbsRel 0.09-0.11).
   * Starts below 0.2 cost ~1 dB on sim-underwater (pixels' median 0.11 0.25
   * 0.30), so brighter scenes keep 0.2 (docs/training.md, session 11). */
  float cmed[3] = {0};
  /* (a held medium replaces the head's start: no pixels to draw) */
  const int cmed_auto = !(fc.medium_cmed_init > 0) && t->medium_kind != ST_MEDIUM_NONE && !cfg->medium_fixed;
  if (cmed_auto) {
    if ((rc = pixel_median_capped(ds, cfg->seed, cmed))) goto fail;
    fc.medium_cmed_init = (cmed[0] + cmed[1] + cmed[2]) / 3.0f;
  } else if (!(fc.medium_cmed_init > 0)) {
    fc.medium_cmed_init = 0.2f; /* in air: unused */
  }
  if (fc.medium_origin) medium_origin_frame(ds, fc.medium_origin_center, &fc.medium_origin_scale);
  if ((rc = st_field_create(&t->field, &fc))) goto fail;
  if (cmed_auto && (rc = st_field_set_medium_color(t->field, cmed))) goto fail;
  if ((rc = apply_fixed_medium(t))) goto fail;
  if (cfg->progress && t->medium_kind != ST_MEDIUM_NONE) {
    /* the start moves the fitted water (docs/training.md, session 12): say where it is */
    const double sc = st_dataset_get_norm(ds)->scale;
    double m[ST_MED_NCH];
    for (int c = 0; c < ST_MED_NCH; c++)
      m[c] = cfg->medium_fixed ? cfg->medium_const[c]
             : c >= ST_MED_BS_R                     ? fc.medium_sigma_init * sc
             : cmed_auto                            ? cmed[c]
                                                    : fc.medium_cmed_init;
    fprintf(stderr,
            "seathru train: medium %s beta_D %.3g %.3g %.3g, beta_B %.3g %.3g %.3g, B_inf %.3g %.3g %.3g (1/COLMAP "
            "unit)\n",
            cfg->medium_fixed ? "held at" : "starts at", m[ST_MED_ATTN_R], m[ST_MED_ATTN_G], m[ST_MED_ATTN_B],
            m[ST_MED_BS_R], m[ST_MED_BS_G], m[ST_MED_BS_B], m[ST_MED_CMED_R], m[ST_MED_CMED_G], m[ST_MED_CMED_B]);
  }
  const double prior_scale = st_train_prior_scale(cfg, t->loss_kind);
  if (cfg->progress && prior_scale != 1.0)
    fprintf(stderr, "seathru train: %s loss: transmittance priors x%g (%g per sample, %g on the ray's end; --prior_scale)\n",
            st_loss_kind_name(t->loss_kind), prior_scale, cfg->prior_weight * prior_scale,
            cfg->end_prior_weight * prior_scale);
  const double depth_weight = st_train_depth_weight(cfg, t->loss_kind);
  if (cfg->progress && depth_weight > 0) {
    size_t no = st_dataset_num_sfm(ds);
    if (no)
      fprintf(stderr, "seathru train: SfM depth loss on %zu keypoints of the training views (--depth_weight %g%s)\n",
              no, depth_weight, cfg->depth_weight < 0 ? ", auto" : "");
    else
      fprintf(stderr, "seathru train: no SfM points observed in the training views: no SfM depth loss\n");
  }
  if ((rc = st_field_ws_create(&t->ws, t->field, (size_t)t->cfg.sample_budget, B))) goto fail;
  if ((rc = st_occ_create(&t->occ, st_train_occ_resolution(cfg)))) goto fail;
  st_occ_set_min_step(t->occ, cfg->march.dt_min);
  if ((size_t)t->cfg.sample_budget < st_occ_batch(t->occ)) st_occ_set_batch(t->occ, (size_t)t->cfg.sample_budget);
  t->mcfg = cfg->march;
  t->mcfg.jitter = 1;
  for (int i = 0; i < NRNG; i++) st_rng_seed(&t->rng[i], cfg->seed, (uint64_t)i + 1);
  st_ray_batch_init(&t->batch);
  st_samples_init(&t->samples);
  st_samples_init(&t->chunk);
  if ((rc = st_ray_batch_reserve(&t->batch, B))) goto fail;
  if ((rc = alloc_f(&t->med, ST_MED_NCH * B)) || (rc = alloc_f(&t->d_med, ST_MED_NCH * B)) ||
      (rc = alloc_f(&t->pred, 3 * B)) || (rc = alloc_f(&t->target, 3 * B)) || (rc = alloc_f(&t->d_pred, 3 * B)) ||
      (rc = alloc_f(&t->target_t, B)))
    goto fail;
  if ((rc = ensure_sample_cap(t, (size_t)t->cfg.sample_budget))) goto fail;
  if ((rc = alloc_encodings(t))) goto fail;
  if (t->cfg.t_min > 0 && (rc = st_prepass_create(&t->pre))) goto fail;
  if ((rc = compute_visibility(t))) goto fail;
  if ((rc = seed_density(t))) goto fail;
  t->t_start = now_s();
  *out = t;
  return ST_OK;
fail:
  st_trainer_free(t);
  return rc;
}

int64_t st_trainer_iteration(const st_trainer *t) { return t->iteration; }
st_field *st_trainer_field(st_trainer *t) { return t->field; }
const st_occupancy *st_trainer_occupancy(const st_trainer *t) { return t->occ; }
int st_trainer_medium_kind(const st_trainer *t) { return t->medium_kind; }

static int check_finite(const float *v, size_t n) {
  for (size_t i = 0; i < n; i++)
    if (!isfinite(v[i])) return 0;
  return 1;
}

/* The regularisers' weights (the transmittance priors, the SfM depth loss)
 * were tuned against the RawNeRF loss (the official code's), whose squared
 * relative error weighs a linear colour error e as (e / C)^2; the sRGB MSE
 * weighs it as (e * dsRGB/dC)^2, 6x less at C = 0.5 and 60x less at
 * C = 0.05, so at the same weights they outweigh the colours ~10x more.
 * One scale a loss kind for all of them. */
static double loss_regulariser_scale(int loss_kind) { return loss_kind == ST_LOSS_MSE_SRGB ? 0.1 : 1.0; }

double st_train_prior_scale(const st_train_config *c, int loss_kind) {
  if (c->prior_scale > 0) return c->prior_scale;
  /* Fern (sRGB, in air), 2200 iterations: 23.87 dB at 1, 25.05 at 0.1
   * (docs/training.md, session 26). */
  return loss_regulariser_scale(loss_kind);
}

double st_train_depth_weight(const st_train_config *c, int loss_kind) {
  if (c->depth_weight >= 0) return c->depth_weight;
  /* 0.03 under RawNeRF (session 13).  Fern (sRGB, in air), 2200 iterations,
   * priors x0.1: 25.05 dB at 0.03, 25.54 at 0.003, 25.24 at 0.001, 25.05
   * without (docs/training.md, session 27). */
  return 0.03 * loss_regulariser_scale(loss_kind);
}

int st_train_occ_resolution(const st_train_config *c) {
  if (c->occ_resolution > 0) return c->occ_resolution;
  /* Session 9 (docs/training.md, 600 s on one core): 128^3 in water cuts the
   * samples a ray from ~55 to ~36 (cells of 0.03 instead of 0.06 normalised
   * units hug the seabed), so more iterations fit and the field is better
   * for it (sim-underwater test PSNR 29.9 -> 32.4 dB, clean 18.4 -> 20.9,
   * open water resolved 0.54 -> 0.86; reef-b-eq7 clean on the surface
   * 16.9 -> 17.9); in air the whole contracted space is visible and the
   * finer grid's updates cost what it saves (fern 21.98 -> 21.73 dB). */
  return c->medium == ST_MEDIUM_NONE ? 64 : 128;
}

int st_train_occ_update_every(const st_train_config *c) {
  if (c->occ_update_every > 0) return (int)c->occ_update_every;
  /* Session 10 (docs/training.md, 600 s on one core beside another run): an
   * update evaluates about half the grid's cells, so its cost grows with
   * res^3.  At 64^3 (air: 131k-262k density samples an update, under one
   * iteration's ~300k pre-pass samples) updating every 4 iterations let the
   * march shed the young field's empty cells sooner (all 4096 rays of a
   * batch inside the sample budget by iteration 300 instead of 400); one
   * binary, side by side: fern 22.66 dB / SSIM 0.650 against 22.33 / 0.633
   * at 1008 against 998 iterations; at 128^3 (water) it cost more than it
   * saved (sim-underwater 1174 against 1277 iterations, test 33.98 against
   * 34.42 dB, clean 21.37 against 22.11): every 16 there, as instant-ngp. */
  return st_train_occ_resolution(c) <= 64 ? 4 : 16;
}

/* How far along the schedule a step is: whichever of the iteration count and
 * the wall clock is further (a run stopped by --max_time_s still ends its
 * schedules instead of stopping mid-way). */
static double run_progress(const st_trainer *t) {
  double p = t->cfg.max_iterations > 0 ? (double)t->iteration / (double)t->cfg.max_iterations : 0.0;
  if (t->cfg.max_time_s > 0) p = fmax(p, st_trainer_elapsed(t) / t->cfg.max_time_s);
  return p;
}

/* The schedule cuts (medium_hold, prior_until, sample_prior_until): 0 is off,
 * otherwise the cut holds from that fraction of the run on. */
static int past_cut(double at, double progress) { return at > 0 && progress >= at; }

int st_trainer_step(st_trainer *t, st_train_stats *st) {
  const size_t B = (size_t)t->cfg.batch_rays;
  int rc;
  /* Coarse-to-fine: the fine levels stay off while the coarse ones settle
   * the geometry (meant for surfaces the views barely constrain; on the far
   * seabed of sim-underwater it moved the depth error rather than removing
   * it, docs/training.md, hence off by default).  Set before the march: the
   * pre-pass, the forward, the backward and the occupancy update all see one
   * field. */
  if (t->cfg.coarse_to_fine > 0)
    st_field_set_coarse_to_fine(t->field, t->cfg.coarse_levels, run_progress(t) / t->cfg.coarse_to_fine);
  st_ray_batch *rb = &t->batch;
  /* SfM depth rays first (the sample budget keeps a prefix of the batch),
   * then B - K uniform rays */
  /* from the loss in use, as the priors' scale: a resumed run's is its checkpoint's */
  const double depth_weight = st_train_depth_weight(&t->cfg, t->loss_kind);
  const int depth_on = depth_weight > 0 && st_dataset_num_sfm(t->ds) > 0 && B > 1;
  const size_t K = depth_on ? (size_t)fmax(1.0, fmin((double)B - 1, ceil(t->cfg.depth_rays * (double)B))) : 0;
  if ((rc = st_dataset_sample_batch(t->ds, &t->rng[RNG_BATCH], B - K, rb))) return rc;
  if (depth_on) {
    for (size_t i = 0; i < B; i++) t->target_t[i] = NAN;
    if ((rc = st_dataset_sample_sfm(t->ds, &t->rng[RNG_BATCH], K, rb, t->target_t))) return rc;
    if ((rc = force_windows(t, K))) return rc;
  }
  st_samples *s = &t->samples;
  size_t nr, marched = 0; /* samples through the pre-pass (st_train_stats.prepass_samples) */
  if (t->cfg.t_min > 0) {
    /* Staged early termination (st_prepass.h): each chunk is marched in
     * rounds of a few samples a ray, the density runs on each round, and
     * only rays still transparent go on; the kept samples come back with
     * their features.  Behind an opaque surface nothing (object or medium)
     * reaches the camera, so the cut changes the render by < t_min while the
     * budget goes to more rays.  Chunks are appended until the sample budget
     * is full (rays are in random order, so the rest of the batch is a
     * random subset dropped unmarched).  prepass_stage 0 is one round of the
     * whole ray: every ray marched to its far bound, then cut (the pre-pass
     * of instant-ngp's training, kept for comparisons). */
    s->nrays = s->nsamples = 0;
    size_t budget = (size_t)t->cfg.sample_budget, full = 0;
    const int stage = t->cfg.prepass_stage > 0 ? t->cfg.prepass_stage
                      : t->mcfg.max_samples_per_ray > 0 ? t->mcfg.max_samples_per_ray
                                                         : 1;
    for (size_t r0 = 0; r0 < B && !full; r0 += MARCH_CHUNK) {
      size_t m = B - r0 < MARCH_CHUNK ? B - r0 : MARCH_CHUNK, mk = 0;
      st_samples *c = &t->chunk;
      if ((rc = st_prepass_march(t->pre, t->field, t->ws, t->occ, &t->mcfg, stage, m, rb->ox + r0, rb->oy + r0,
                                 rb->oz + r0, rb->dx + r0, rb->dy + r0, rb->dz + r0, rb->near + r0, rb->far + r0,
                                 (float)t->cfg.t_min, &t->rng[RNG_MARCH], c, &mk)))
        return st_error_wrap(rc, "iteration %lld: ray marching", (long long)t->iteration + 1);
      marched += mk;
      /* the longest prefix of this chunk that still fits */
      size_t take = c->nrays;
      while (take > 0 && s->nsamples + (size_t)c->ray_start[take] > budget) take--;
      if (take < c->nrays) full = 1;
      const float *F = st_prepass_features(t->pre);
      const size_t E = st_field_enc_dim(t->field), len = (size_t)c->ray_start[take];
      const long long EE = (long long)E;
#pragma omp parallel for schedule(static)
      for (long long e = 0; e < EE; e++)
        memcpy(t->enc_keep + (size_t)e * budget + s->nsamples, F + (size_t)e * c->nsamples, len * sizeof(float));
      if ((rc = st_samples_append(s, c, take, (uint32_t)r0))) return rc;
    }
    nr = s->nrays;
  } else {
    if ((rc = st_march_rays(t->occ, &t->mcfg, B, rb->ox, rb->oy, rb->oz, rb->dx, rb->dy, rb->dz, rb->near, rb->far,
                            &t->rng[RNG_MARCH], s)))
      return st_error_wrap(rc, "iteration %lld: ray marching", (long long)t->iteration + 1);
    /* fixed sample budget: keep the longest prefix of rays that fits */
    nr = s->nrays;
    while (nr > 0 && (size_t)s->ray_start[nr] > (size_t)t->cfg.sample_budget) nr--;
  }
  /* (an error return above leaves them on until the next unforce or grid
   * update clears them; checkpoints hold only the densities) */
  st_occ_unforce(t->occ);
  if (nr == 0) return st_error_set(ST_ERR_STATE, "iteration %lld: no ray fits the sample budget %lld",
                                   (long long)t->iteration + 1, (long long)t->cfg.sample_budget);
  size_t ns = (size_t)s->ray_start[nr];
  s->nrays = nr;
  s->nsamples = ns;
  if ((rc = ensure_sample_cap(t, ns))) return rc;

  const int view_dep = st_field_get_config(t->field)->view_dependent;
  if (view_dep)
    for (size_t i = 0; i < ns; i++) {
      uint32_t ri = s->ray_index[i];
      t->sdx[i] = rb->dx[ri], t->sdy[i] = rb->dy[ri], t->sdz[i] = rb->dz[ri];
    }
  const int has_med = t->medium_kind != ST_MEDIUM_NONE;
  if (has_med &&
      (rc = st_medium_forward(t->field, t->ws, nr, rb->ox, rb->oy, rb->oz, rb->dx, rb->dy, rb->dz, t->med)))
    return rc;
  if (ns && t->cfg.t_min > 0) {
    /* the kept samples' features, from [E][budget] to the forward's [E][ns] */
    if ((rc = st_field_ws_set_encoding(t->field, t->ws, ns, t->enc_keep, (size_t)t->cfg.sample_budget)))
      return st_error_wrap(rc, "iteration %lld", (long long)t->iteration + 1);
    if ((rc = st_field_forward_encoded(t->field, t->ws, ns, s->gx, s->gy, s->gz, view_dep ? t->sdx : NULL,
                                       view_dep ? t->sdy : NULL, view_dep ? t->sdz : NULL, t->sigma, t->r, t->g,
                                       t->b)))
      return rc;
  } else if (ns && (rc = st_field_forward(t->field, t->ws, ns, s->gx, s->gy, s->gz, view_dep ? t->sdx : NULL,
                                          view_dep ? t->sdy : NULL, view_dep ? t->sdz : NULL, t->sigma, t->r, t->g,
                                          t->b)))
    return rc;
  st_render_input in = {.nrays = nr,
                        .ray_start = s->ray_start,
                        .t0 = s->t0,
                        .t1 = s->t1,
                        .sigma = t->sigma,
                        .r = t->r,
                        .g = t->g,
                        .b = t->b,
                        .med = has_med ? t->med : NULL,
                        .far = rb->far};
  /* the medium arrays are [NCH][nr] with stride nr (st_medium_forward wrote
   * them for nr rays), the colour planes [3][nr] */
  st_render_output ro = {.rgb = t->pred};
  if ((rc = st_render_forward(&in, &ro))) return rc;
  for (int c = 0; c < 3; c++)
    for (size_t i = 0; i < nr; i++) t->target[c * nr + i] = rb->rgb[(size_t)c * rb->cap + i];
  double loss;
  switch (t->loss_kind) {
  case ST_LOSS_MSE: loss = st_loss_mse(nr, t->pred, t->target, t->d_pred); break;
  case ST_LOSS_MSE_SRGB: loss = st_loss_mse_srgb(nr, t->pred, t->target, t->d_pred); break;
  default: loss = st_loss_rawnerf(nr, t->pred, t->target, 1e-3f, 1.0f, t->d_pred); break;
  }
  if (!isfinite(loss) || !check_finite(t->pred, 3 * nr))
    return st_error_set(ST_ERR_NUMERIC,
                        "iteration %lld: the loss is %g (NaN/Inf in the rendered colours); training stopped, the "
                        "last checkpoint is the last good state (try a lower --lr_init)",
                        (long long)t->iteration + 1, loss);
  st_render_grads gr = {.d_sigma = t->d_sigma, .d_r = t->d_r, .d_g = t->d_g, .d_b = t->d_b,
                        .d_med = has_med ? t->d_med : NULL};
  /* A time budget is a length too: the decay follows whichever of the
   * iteration count and the wall clock is further along, so a run stopped by
   * --max_time_s still ends at lr_final instead of mid-schedule. */
  double progress = run_progress(t);
  double prior = 0;
  /* from the loss in use (a resumed run's is the checkpoint's) */
  const double ps = st_train_prior_scale(&t->cfg, t->loss_kind);
  st_render_prior rp = {t->cfg.prior_weight * ps, t->cfg.end_prior_weight * ps, t->cfg.prior_per_ray};
  /* The transmittance priors make the surfaces early; once they stand, the
   * mixture's pull towards T = 1 on every sample past T = 0.41 is what erodes
   * low-contrast ones (far seabed, nearly the water's colour, whose images
   * pull on their transmittance far less than the end prior does): with it
   * off from half-way, reef-b-eq7's 8000-iteration runs held on every seed
   * and gained on all (docs/training.md, session 23). */
  if (past_cut(t->cfg.prior_until, progress)) rp.sample_weight = rp.end_weight = 0;
  /* The replays from 6400 (session 23) had the per-sample prior as the
   * eroder (it off: mean opacity 0.985, the end prior off: 0.700).  Whole
   * runs with only it cut (session 24) showed it is also what keeps the water
   * clear: the end prior alone let walls into reef-b-cycles' sunlit water and
   * one in front of a reef-b-eq7 test camera. */
  if (past_cut(t->cfg.sample_prior_until, progress)) rp.sample_weight = 0;
  if ((rc = st_render_backward_ex(&in, t->d_pred, &rp, &gr, &prior))) return rc;
  if (has_med && t->cfg.water_weight > 0) {
    double wl = 0;
    if ((rc = st_render_water_loss(&in, t->target, t->cfg.water_weight, t->cfg.water_kappa, t->d_med, &wl)))
      return rc;
    prior += wl;
  }
  if (depth_on) {
    double dl = 0;
    if ((rc = st_render_depth_loss(&in, t->target_t, depth_weight, t->cfg.depth_kappa, t->d_sigma, &dl)))
      return rc;
    prior += dl;
  }
  if (t->cfg.distortion_weight > 0) {
    double dl = 0;
    if ((rc = st_render_distortion_loss(&in, t->cfg.distortion_weight, t->d_sigma, &dl))) return rc;
    prior += dl;
  }
  if (ns && (rc = st_field_backward(t->field, t->ws, ns, t->d_sigma, t->d_r, t->d_g, t->d_b))) return rc;
  /* The held medium: the water is fitted on every pixel long before the
   * field is.  Left free, Adam moves it ~lr a step however small its
   * gradient, and in water where distant seabed and open water look alike
   * that walk can tip surfaces over: reef-b-eq7's 20000-iteration run gave
   * way when its medium moved ~10% in 40 steps (B_inf blue -5%, beta_B green
   * +7%).  Held, the same state trained 1350 iterations further before it
   * collapsed all the same: a trigger, not the cause (docs/training.md,
   * session 23; prior_until is what held). */
  const int med_hold = past_cut(t->cfg.medium_hold, progress);
  /* a held medium (--medium_path, medium_hold) takes no gradient: a fixed one's head is re-set below anyway */
  if (has_med && !t->cfg.medium_fixed && !med_hold && (rc = st_medium_backward(t->field, t->ws, nr, t->d_med)))
    return rc;
  st_adam_config ac;
  st_adam_config_default(&ac);
  ac.medium_lr_scale = med_hold ? 0.0f : 1.0f;
  double lr = st_train_lr_progress(&t->cfg, t->iteration, progress);
  ac.lr = (float)lr;
  ac.clip_norm = (float)t->cfg.grad_clip;
  ac.weight_decay_mlp = (float)t->cfg.mlp_weight_decay;
  ac.beta2 = (float)t->cfg.adam_beta2;
  rc = st_field_adam_step(t->field, &ac);
  if (rc == ST_ERR_NUMERIC)
    return st_error_wrap(rc, "iteration %lld: NaN/Inf gradient; training stopped, parameters not updated",
                         (long long)t->iteration + 1);
  if (rc) return rc;
  /* the held head takes no gradient and no decay; set it again so nothing can move it */
  if ((rc = apply_fixed_medium(t))) return rc;
  t->iteration++;

  if (t->cfg.occ_clamp_until >= 0 && t->iteration == t->cfg.occ_clamp_until) st_occ_set_mean_clamp(t->occ, 0);
  if (t->iteration == t->cfg.occ_warmup ||
      (t->iteration > t->cfg.occ_warmup && t->iteration % t->cfg.occ_update_every == 0)) {
    if ((rc = st_occ_update(t->occ, t->field, t->ws, &t->rng[RNG_OCC], t->cfg.occ_decay, t->cfg.occ_threshold)))
      return rc;
  }

  if (t->auto_pending) {
    int64_t at = t->cfg.auto_decide_iteration > 0 ? t->cfg.auto_decide_iteration : t->cfg.max_iterations / 4;
    double el = st_trainer_elapsed(t);
    /* A time budget may decide earlier than the iteration point, but never
     * before the medium has been fitted for ST_AUTO_MIN_ITERATIONS: the
     * untrained medium network outputs equal channels (its init), which the
     * rule would read as fog. */
    int due = t->iteration >= at ||
              (t->cfg.max_time_s > 0 && el >= 0.25 * t->cfg.max_time_s && t->iteration >= ST_AUTO_MIN_ITERATIONS);
    if (due) {
      st_medium_summary sm;
      if ((rc = st_trainer_medium_summary(t, &sm))) return rc;
      int k = st_medium_choose(&sm);
      if (k != t->medium_kind) {
        if ((rc = st_field_set_medium_kind(t->field, k))) return rc;
        double r0 = object_radius(t);
        t->medium_kind = k;
        /* in air the far shell becomes the background's place */
        if (object_radius(t) != r0 && (rc = compute_visibility(t))) return rc;
      }
      int iso = k != ST_MEDIUM_NONE && !st_field_medium_isotropic(t->field) &&
                st_medium_choose_isotropic(&sm, t->cfg.auto_isotropic_spread);
      if (iso) {
        st_ray_batch rb;
        st_ray_batch_init(&rb);
        if (!(rc = summary_batch(t, &rb))) rc = st_field_set_medium_isotropic(t->field, rb.n, rb.dx, rb.dy, rb.dz);
        st_ray_batch_free(&rb);
        if (rc) return rc;
      }
      t->auto_pending = 0;
      if (t->cfg.progress)
        fprintf(stderr, "seathru train: iteration %lld: medium auto -> %s%s (beta_D %.3g %.3g %.3g, beta_B %.3g %.3g %.3g"
                        " per normalised unit; B_inf %.3g %.3g %.3g, relative spread over the training rays %.2f %.2f %.2f)\n",
                (long long)t->iteration, st_medium_kind_name(k), iso ? ", isotropic" : "", sm.beta_D[0], sm.beta_D[1], sm.beta_D[2],
                sm.beta_B[0], sm.beta_B[1], sm.beta_B[2], sm.B_inf[0], sm.B_inf[1], sm.B_inf[2],
                sm.B_inf_std[0] / fmax(sm.B_inf[0], 1e-12), sm.B_inf_std[1] / fmax(sm.B_inf[1], 1e-12),
                sm.B_inf_std[2] / fmax(sm.B_inf[2], 1e-12));
    }
  }

  if (st) {
    double mse = 0;
    int srgb = st_dataset_encoding(t->ds) == ST_ENC_SRGB;
    for (size_t i = 0; i < 3 * nr; i++) {
      float p = fminf(fmaxf(t->pred[i], 0.0f), 1.0f), y = fminf(fmaxf(t->target[i], 0.0f), 1.0f);
      if (srgb) p = srgb_encode(p), y = srgb_encode(y);
      mse += (double)(p - y) * (p - y);
    }
    mse /= (double)(3 * nr);
    st->iteration = t->iteration;
    st->loss = loss;
    st->psnr = mse > 0 ? -10.0 * log10(mse) : 99.0;
    st->lr = lr;
    st->elapsed_s = st_trainer_elapsed(t);
    st->rays = nr;
    st->samples = ns;
    st->prepass_samples = marched;
    st->occ_fraction = st_occ_fraction(t->occ);
    st->medium_kind = t->medium_kind;
  }
  return ST_OK;
}

/* ---- medium summary and the auto rule ---- */

int st_trainer_medium_summary(st_trainer *t, st_medium_summary *s) {
  memset(s, 0, sizeof *s);
  s->kind = t->medium_kind;
  if (t->medium_kind == ST_MEDIUM_NONE) return ST_OK;
  size_t n = (size_t)t->cfg.batch_rays;
  st_ray_batch rb;
  st_ray_batch_init(&rb);
  int rc = summary_batch(t, &rb);
  float *med = NULL;
  if (!rc) {
    med = malloc(ST_MED_NCH * n * sizeof *med);
    if (!med) rc = st_error_set(ST_ERR_NOMEM, "medium summary: out of memory");
  }
  if (!rc) rc = st_medium_forward(t->field, t->ws, n, rb.ox, rb.oy, rb.oz, rb.dx, rb.dy, rb.dz, med);
  if (!rc) {
    double mean[ST_MED_NCH] = {0}, sq[ST_MED_NCH] = {0};
    for (int c = 0; c < ST_MED_NCH; c++) {
      for (size_t i = 0; i < n; i++) mean[c] += med[c * n + i];
      mean[c] /= (double)n;
      for (size_t i = 0; i < n; i++) sq[c] += (med[c * n + i] - mean[c]) * (med[c * n + i] - mean[c]);
      sq[c] = sqrt(sq[c] / (double)n);
    }
    for (int k = 0; k < 3; k++) {
      s->B_inf[k] = mean[ST_MED_CMED_R + k], s->B_inf_std[k] = sq[ST_MED_CMED_R + k];
      s->beta_B[k] = mean[ST_MED_BS_R + k], s->beta_B_std[k] = sq[ST_MED_BS_R + k];
      s->beta_D[k] = mean[ST_MED_ATTN_R + k], s->beta_D_std[k] = sq[ST_MED_ATTN_R + k];
    }
    s->num_directions = n;
  }
  free(med);
  st_ray_batch_free(&rb);
  return rc;
}

/* Rule (docs/training.md): with the scene in [-1,1]^3, a coefficient below
 * 0.02 per normalised unit attenuates by < 4% over the scene: negligible.
 * No backscatter light (B_inf below 0.005 in every channel, linear) is air
 * too: the medium can then only dim the objects, which their colours can
 * take over.  In air the fit drives B_inf to ~1e-5 within 80 iterations
 * while beta_D still fakes an attenuation of 0.2-0.5 per unit; in water and
 * fog B_inf is 0.05-0.6 by then (session 6, docs/training.md).
 * Channels "agree" within 15% of the larger value (plus 0.01 absolute). */
int st_medium_choose(const st_medium_summary *s) {
  const double neg = 0.02, rel = 0.15, abs_tol = 0.01, dark = 0.005;
  double mx = 0, bmax = 0;
  for (int k = 0; k < 3; k++) mx = fmax(mx, fmax(s->beta_D[k], s->beta_B[k])), bmax = fmax(bmax, s->B_inf[k]);
  if (mx < neg || bmax < dark) return ST_MEDIUM_NONE;
#define ST_CLOSE(a, b) (fabs((a) - (b)) <= rel * fmax(fabs(a), fabs(b)) + abs_tol)
  int tied = 1;
  for (int k = 0; k < 3; k++) tied &= ST_CLOSE(s->beta_D[k], s->beta_B[k]);
  if (!tied) return ST_MEDIUM_6;
  int gray = 1;
  for (int k = 1; k < 3; k++) gray &= ST_CLOSE(s->beta_D[k], s->beta_D[0]) && ST_CLOSE(s->beta_B[k], s->beta_B[0]);
#undef ST_CLOSE
  return gray ? ST_MEDIUM_1 : ST_MEDIUM_3;
}

/* Session 17 (docs/training.md): on reef-b-eq7, whose water is one for
 * every direction, the fitted B_inf varies 1-3% rms over the training
 * directions at the decision (3-8% by the end), and those few per cent in
 * the upper views' directions are what keeps the open-water wall from being
 * resolved as water; on reef-b-cycles' path-traced sunlit water it varies
 * 28% at the decision, and an isotropic medium costs 0.9 dB there. */
int st_medium_choose_isotropic(const st_medium_summary *s, double max_spread) {
  if (s->kind == ST_MEDIUM_NONE || !(max_spread > 0)) return 0;
  for (int k = 0; k < 3; k++)
    if (!(s->B_inf_std[k] < max_spread * s->B_inf[k])) return 0;
  return 1;
}

/* ---- checkpoints ---- */

#define ST_TRAINER_MAGIC 0x52545453u /* "STTR" */
#define ST_TRAINER_VERSION 1u

typedef struct {
  uint32_t magic, version;
  int64_t iteration;
  uint64_t rng[2 * NRNG];
  int32_t medium_kind, auto_pending, occ_updates, encoding;
  int32_t loss_kind, occ_resolution;
  float dt_min, occ_threshold;
  double center[3], scale, R[9];
  uint64_t signature;
  double elapsed_s;
  uint64_t occ_cells;
} st_trainer_blob;

int st_trainer_save(const st_trainer *t, const char *path) {
  size_t nc = st_occ_num_cells(t->occ);
  size_t sz = sizeof(st_trainer_blob) + nc * sizeof(float);
  uint8_t *buf = calloc(1, sz);
  if (!buf) return st_error_set(ST_ERR_NOMEM, "checkpoint: out of memory");
  st_trainer_blob h;
  memset(&h, 0, sizeof h);
  h.magic = ST_TRAINER_MAGIC;
  h.version = ST_TRAINER_VERSION;
  h.iteration = t->iteration;
  for (int i = 0; i < NRNG; i++) h.rng[2 * i] = t->rng[i].state, h.rng[2 * i + 1] = t->rng[i].inc;
  h.medium_kind = t->medium_kind;
  h.auto_pending = t->auto_pending;
  h.occ_updates = st_occ_update_count(t->occ);
  h.dt_min = t->mcfg.dt_min;
  h.occ_threshold = t->cfg.occ_threshold;
  h.encoding = st_dataset_encoding(t->ds);
  h.loss_kind = t->loss_kind;
  h.occ_resolution = st_occ_resolution(t->occ);
  const st_dataset_norm *nm = st_dataset_get_norm(t->ds);
  memcpy(h.center, nm->center, sizeof h.center);
  memcpy(h.R, nm->R, sizeof h.R);
  h.scale = nm->scale;
  h.signature = st_dataset_signature(t->ds);
  h.elapsed_s = st_trainer_elapsed(t);
  h.occ_cells = nc;
  memcpy(buf, &h, sizeof h);
  memcpy(buf + sizeof h, st_occ_density((st_occupancy *)t->occ), nc * sizeof(float));
  int rc = st_field_save(t->field, path, buf, sz);
  free(buf);
  return rc;
}

static int parse_blob(const void *extra, size_t size, const char *path, st_trainer_blob *h, const float **dens) {
  if (!extra || size < sizeof *h) return st_error_set(ST_ERR_FORMAT, "%s: no trainer state in the checkpoint", path);
  memcpy(h, extra, sizeof *h);
  if (h->magic != ST_TRAINER_MAGIC || h->version != ST_TRAINER_VERSION)
    return st_error_set(ST_ERR_FORMAT, "%s: unknown trainer state (magic %08x version %u)", path, h->magic,
                        h->version);
  if (h->occ_resolution <= 0 || h->occ_resolution > 1024 ||
      h->occ_cells != (uint64_t)h->occ_resolution * h->occ_resolution * h->occ_resolution ||
      size != sizeof *h + h->occ_cells * sizeof(float))
    return st_error_set(ST_ERR_FORMAT, "%s: trainer state has a bad occupancy grid", path);
  if (!(h->scale > 0) || !isfinite(h->scale))
    return st_error_set(ST_ERR_FORMAT, "%s: trainer state has a bad normalisation scale", path);
  *dens = (const float *)((const uint8_t *)extra + sizeof *h);
  return ST_OK;
}

static int zero_density(void *ctx, size_t n, const float *gx, const float *gy, const float *gz, float *sigma) {
  (void)ctx, (void)gx, (void)gy, (void)gz;
  memset(sigma, 0, n * sizeof *sigma);
  return ST_OK;
}

/* The grid's update counter is not settable, and it selects the update rule
 * (every cell for the first ST_OCC_FULL_UPDATES updates, then a random half):
 * replay that many no-op updates (decay 1, density 0: the EMA max keeps every
 * value) so the resumed grid continues exactly like the original. */
static int restore_occ(st_occupancy *o, const float *dens, const st_trainer_blob *h) {
  if (h->occ_updates <= 0) return ST_OK; /* still the fresh all-occupied grid */
  memcpy(st_occ_density(o), dens, h->occ_cells * sizeof(float));
  int n = h->occ_updates < ST_OCC_FULL_UPDATES ? h->occ_updates : ST_OCC_FULL_UPDATES;
  st_rng r;
  st_rng_seed(&r, 0, 1234);
  for (int i = 0; i < n; i++) {
    int rc = st_occ_update_fn(o, zero_density, NULL, &r, 1.0f, h->occ_threshold, 1.0);
    if (rc) return rc;
  }
  if (memcmp(st_occ_density(o), dens, h->occ_cells * sizeof(float)))
    return st_error_set(ST_ERR_STATE, "occupancy grid restore changed the densities");
  return ST_OK;
}

int st_trainer_resume(st_trainer *t, const char *path) {
  st_field *f = NULL;
  void *extra = NULL;
  size_t esz = 0;
  int rc = st_field_load(&f, path, &extra, &esz);
  if (rc) return rc;
  st_trainer_blob h;
  const float *dens;
  if ((rc = parse_blob(extra, esz, path, &h, &dens))) goto done;
  if (h.signature != st_dataset_signature(t->ds)) {
    rc = st_error_set(ST_ERR_STATE,
                      "%s: the checkpoint was trained on other data (images, cameras, poses, test list or "
                      "encoding differ); cannot resume",
                      path);
    goto done;
  }
  if ((size_t)h.occ_resolution != (size_t)st_occ_resolution(t->occ)) {
    rc = st_error_set(ST_ERR_STATE, "%s: occupancy resolution %d differs from %d", path, h.occ_resolution,
                      st_occ_resolution(t->occ));
    goto done;
  }
  st_field_ws *ws = NULL;
  if ((rc = st_field_ws_create(&ws, f, (size_t)t->cfg.sample_budget, (size_t)t->cfg.batch_rays))) goto done;
  st_field_ws_free(t->ws);
  st_field_free(t->field);
  t->field = f;
  t->ws = ws;
  f = NULL;
  if ((rc = alloc_encodings(t))) goto done;
  t->iteration = h.iteration;
  for (int i = 0; i < NRNG; i++) t->rng[i].state = h.rng[2 * i], t->rng[i].inc = h.rng[2 * i + 1];
  t->medium_kind = h.medium_kind;
  t->auto_pending = h.auto_pending;
  t->loss_kind = h.loss_kind;
  t->elapsed_before = h.elapsed_s;
  t->t_start = now_s();
  st_occ_set_mean_clamp(t->occ, t->cfg.occ_clamp_until < 0 || t->iteration < t->cfg.occ_clamp_until);
  if ((rc = compute_visibility(t))) goto done; /* the object radius follows the restored medium kind */
  if ((rc = restore_occ(t->occ, dens, &h))) goto done;
done:
  st_field_free(f);
  free(extra);
  return rc;
}

int st_trained_load(const char *path, st_field **field, st_occupancy **occ, st_model_state *state) {
  *field = NULL;
  *occ = NULL;
  void *extra = NULL;
  size_t esz = 0;
  st_field *f = NULL;
  int rc = st_field_load(&f, path, &extra, &esz);
  if (rc) return rc;
  st_trainer_blob h;
  const float *dens;
  st_occupancy *o = NULL;
  if ((rc = parse_blob(extra, esz, path, &h, &dens))) goto fail;
  if ((rc = st_occ_create(&o, h.occ_resolution))) goto fail;
  st_occ_set_min_step(o, h.dt_min);
  /* the grid as training left it: the absolute threshold after the warm-up */
  {
    st_train_config dc;
    st_train_config_default(&dc);
    st_occ_set_mean_clamp(o, dc.occ_clamp_until < 0 || h.iteration < dc.occ_clamp_until);
  }
  if ((rc = restore_occ(o, dens, &h))) goto fail;
  state->signature = h.signature;
  state->iteration = h.iteration;
  state->medium_kind = h.medium_kind;
  state->encoding = h.encoding;
  memcpy(state->norm.center, h.center, sizeof h.center);
  memcpy(state->norm.R, h.R, sizeof h.R);
  state->norm.scale = h.scale;
  free(extra);
  *field = f;
  *occ = o;
  return ST_OK;
fail:
  st_occ_free(o);
  st_field_free(f);
  free(extra);
  return rc;
}

/* ---- the loop with progress ---- */

static void fmt_eta(char *buf, size_t cap, double s) {
  if (!(s >= 0) || s > 1e7) {
    snprintf(buf, cap, "--");
    return;
  }
  int t = (int)(s + 0.5);
  if (t >= 3600)
    snprintf(buf, cap, "%dh%02dm", t / 3600, (t / 60) % 60);
  else
    snprintf(buf, cap, "%dm%02ds", t / 60, t % 60);
}

static void log_row(FILE *csv, const st_train_stats *st) {
  fprintf(csv, "%lld,%.3f,%.8g,%.4f,%.6g,%zu,%zu,%.5f,%s,%zu\n", (long long)st->iteration, st->elapsed_s, st->loss,
          st->psnr, st->lr, st->rays, st->samples, st->occ_fraction, st_medium_kind_name(st->medium_kind),
          st->prepass_samples);
  fflush(csv);
}

void st_trainer_set_pause(st_trainer *t, int64_t iteration, double time_s) {
  t->pause_iteration = iteration > 0 ? iteration : 0;
  t->pause_time_s = time_s > 0 ? time_s : 0;
}

int st_trainer_poses_changed(st_trainer *t) { return compute_visibility(t); }


int st_trainer_run(st_trainer *t, const char *ckpt_path, FILE *csv, st_train_stats *out) {
  const st_train_config *c = &t->cfg;
  int tty = c->progress && isatty(fileno(stderr));
  st_train_stats st;
  memset(&st, 0, sizeof st);
  int64_t logged = -1; /* iteration of the last CSV row */
  int rc = ST_OK;
  double last_print = 0, rays_window = 0, t_window = now_s();
  double rate = 0;
  int64_t end = c->max_iterations;
  if (c->stop_at_iteration > 0 && c->stop_at_iteration < end) end = c->stop_at_iteration;
  while (t->iteration < end) {
    double el = st_trainer_elapsed(t);
    if (c->max_time_s > 0 && el >= c->max_time_s) break;
    if ((t->pause_iteration > 0 && t->iteration >= t->pause_iteration) ||
        (t->pause_time_s > 0 && el >= t->pause_time_s))
      break;
    if ((rc = st_trainer_step(t, &st))) {
      if (tty) fputc('\n', stderr), tty = 0;
      rc = st_error_wrap(rc, "training stopped at iteration %lld%s", (long long)t->iteration + 1,
                         rc == ST_ERR_NUMERIC || rc == ST_ERR_RANGE ? " (non-finite values; the last checkpoint, if any, "
                                                                      "is the last good state)"
                                                                    : "");
      break;
    }
    rays_window += (double)st.rays;
    double now = now_s();
    if (now - t_window >= 1.0) {
      rate = rays_window / (now - t_window);
      rays_window = 0;
      t_window = now;
    }
    int log_it = c->log_every > 0 && (t->iteration % c->log_every == 0 || t->iteration == end);
    if (csv && log_it) log_row(csv, &st), logged = st.iteration;
    if (c->progress) {
      double r = rate > 0 ? rate : (st.elapsed_s > 0 ? (double)st.rays * (double)st.iteration / st.elapsed_s : 0);
      double per_it = st.elapsed_s / (double)(st.iteration > 0 ? st.iteration : 1);
      double eta = per_it * (double)(end - t->iteration);
      if (c->max_time_s > 0) eta = fmin(eta, c->max_time_s - st.elapsed_s);
      char e[32];
      fmt_eta(e, sizeof e, eta);
      if (tty && (now - last_print >= 0.2 || t->iteration == end)) {
        fprintf(stderr, "\r\033[Kiter %lld/%lld  %.1fk rays/s  loss %.5f  psnr %.2f dB  ETA %s", (long long)st.iteration,
                (long long)end, r / 1000.0, st.loss, st.psnr, e);
        fflush(stderr);
        last_print = now;
      } else if (!tty && log_it) {
        fprintf(stderr, "seathru train: iter %lld/%lld  %.1fk rays/s  loss %.6f  psnr %.2f dB  lr %.3g  occ %.3f  "
                        "ETA %s\n",
                (long long)st.iteration, (long long)end, r / 1000.0, st.loss, st.psnr, st.lr, st.occ_fraction, e);
      }
    }
    if (ckpt_path && c->checkpoint_every > 0 && t->iteration % c->checkpoint_every == 0 && t->iteration < end) {
      if ((rc = st_trainer_save(t, ckpt_path))) break;
    }
  }
  if (tty) fputc('\n', stderr);
  /* a run stopped by its time budget ends between log periods: its last
   * iteration gets a row too (the benchmark reads iterations from it) */
  if (csv && !rc && c->log_every > 0 && st.iteration > 0 && logged != st.iteration) log_row(csv, &st);
  if (!rc && ckpt_path) rc = st_trainer_save(t, ckpt_path);
  if (out) *out = st;
  return rc;
}

/* ---- whole views ---- */

void st_view_config_default(st_view_config *c) {
  memset(c, 0, sizeof *c);
  c->medium_kind = ST_MEDIUM_6;
  c->opacity_threshold = 0.5f;
  c->min_contrast = (float)ST_MIN_WATER_CONTRAST_DEFAULT;
  c->t_min = 1e-4f;
  c->tile_rays = 1024;
}

void st_view_image_free(st_view_image *v) {
  free(v->rgb), free(v->clean), free(v->direct), free(v->backscatter), free(v->depth), free(v->opacity);
  free(v->spread), free(v->contrast);
  memset(v, 0, sizeof *v);
}

int st_render_view(const st_field *f, const st_occupancy *occ, const st_dataset_norm *norm, const st_camera *cam,
                   const st_image_rec *im, float near, float far, const st_view_config *vc, st_view_image *out) {
  memset(out, 0, sizeof *out);
  size_t npx = (size_t)(cam->width * cam->height);
  out->width = (int)cam->width;
  out->height = (int)cam->height;
  out->rgb = malloc(3 * npx * sizeof(float));
  out->clean = malloc(3 * npx * sizeof(float));
  out->direct = malloc(3 * npx * sizeof(float));
  out->backscatter = malloc(3 * npx * sizeof(float));
  out->depth = malloc(npx * sizeof(float));
  out->opacity = malloc(npx * sizeof(float));
  out->spread = malloc(npx * sizeof(float));
  out->contrast = malloc(npx * sizeof(float));
  size_t tile = vc->tile_rays ? vc->tile_rays : 1024;
  st_march_config mc;
  st_march_config_default(&mc);
  mc.jitter = 0;
  /* a tile whose rays need more samples than this is split in halves */
  size_t cap_samples = tile * 64;
  st_field_ws *ws = NULL;
  st_ray_batch rb;
  st_ray_batch_init(&rb);
  st_samples s;
  st_samples_init(&s);
  float *buf = NULL, *sd = NULL;
  st_prepass *pre = NULL;
  int rc = ST_OK;
  if (!out->rgb || !out->clean || !out->direct || !out->backscatter || !out->depth || !out->opacity ||
      !out->spread || !out->contrast) {
    rc = st_error_set(ST_ERR_NOMEM, "render %s: out of memory", im->name);
    goto done;
  }
  if ((rc = st_field_ws_create(&ws, f, cap_samples, tile))) goto done;
  /* per-tile scratch: sigma r g b (cap_samples each), med [NCH][tile], outputs */
  size_t nbuf = 4 * cap_samples + ST_MED_NCH * tile + 4 * 3 * tile + 4 * tile;
  buf = malloc(nbuf * sizeof(float));
  if (vc->t_min > 0 && (rc = st_prepass_create(&pre))) goto done;
  if (!buf) {
    rc = st_error_set(ST_ERR_NOMEM, "render %s: out of memory", im->name);
    goto done;
  }
  float *sig = buf, *cr = sig + cap_samples, *cg = cr + cap_samples, *cb = cg + cap_samples;
  float *med = cb + cap_samples, *o_rgb = med + ST_MED_NCH * tile, *o_clean = o_rgb + 3 * tile;
  float *o_dir = o_clean + 3 * tile, *o_bs = o_dir + 3 * tile, *o_dm = o_bs + 3 * tile, *o_op = o_dm + tile;
  float *o_tr = o_op + tile, *o_con = o_tr + tile;
  st_rng rng;
  st_rng_seed(&rng, 0, 99);
  const int has_med = vc->medium_kind != ST_MEDIUM_NONE;
  const int view_dep = st_field_get_config(f)->view_dependent;
  size_t pix = 0;
  size_t n = tile;
  int last_pct = -1;
  while (pix < npx) {
    if (n > npx - pix) n = npx - pix;
    if ((rc = st_rays_for_view(cam, im, norm, pix, n, near, far, &rb))) goto done;
    /* early ray termination (st_prepass.h): nothing behind T < t_min is
     * marched or evaluated; the kept samples come with their features */
    if (pre)
      rc = st_prepass_march(pre, f, ws, occ, &mc, ST_PREPASS_STAGE, n, rb.ox, rb.oy, rb.oz, rb.dx, rb.dy, rb.dz,
                            rb.near, rb.far, vc->t_min, &rng, &s, NULL);
    else
      rc = st_march_rays(occ, &mc, n, rb.ox, rb.oy, rb.oz, rb.dx, rb.dy, rb.dz, rb.near, rb.far, &rng, &s);
    if (rc) goto done;
    if (s.nsamples > cap_samples) {
      if (n == 1) {
        rc = st_error_set(ST_ERR_STATE, "render %s: one ray has %zu samples (> %zu)", im->name, s.nsamples,
                          cap_samples);
        goto done;
      }
      n /= 2;
      continue;
    }
    /* a ray whose distortion cannot be inverted has d = 0: no samples */
    size_t ns = s.nsamples;
    if (ns && pre && (rc = st_field_ws_set_encoding(f, ws, ns, st_prepass_features(pre), ns))) goto done;
    if (ns && view_dep) {
      float *nsd = realloc(sd, 3 * ns * sizeof(float));
      if (!nsd) {
        rc = st_error_set(ST_ERR_NOMEM, "render: out of memory");
        goto done;
      }
      sd = nsd;
      for (size_t i = 0; i < ns; i++) {
        uint32_t ri = s.ray_index[i];
        sd[i] = rb.dx[ri], sd[ns + i] = rb.dy[ri], sd[2 * ns + i] = rb.dz[ri];
      }
    }
    if (ns && (rc = (pre ? st_field_forward_encoded : st_field_forward)(f, ws, ns, s.gx, s.gy, s.gz,
                                                                        view_dep ? sd : NULL, view_dep ? sd + ns : NULL,
                                                                        view_dep ? sd + 2 * ns : NULL, sig, cr, cg, cb)))
      goto done;
    if (has_med) {
      if (vc->medium_const)
        for (int c = 0; c < ST_MED_NCH; c++)
          for (size_t i = 0; i < n; i++) med[c * n + i] = vc->medium_const[c];
      else if ((rc = st_medium_forward(f, ws, n, rb.ox, rb.oy, rb.oz, rb.dx, rb.dy, rb.dz, med)))
        goto done;
    }
    st_render_input in = {.nrays = n, .ray_start = s.ray_start, .t0 = s.t0, .t1 = s.t1, .sigma = sig,
                          .r = cr, .g = cg, .b = cb, .med = has_med ? med : NULL, .far = rb.far};
    st_render_output ro = {.rgb = o_rgb, .clean = o_clean, .direct = o_dir, .backscatter = o_bs,
                           .trans = o_tr, .depth_median = o_dm, .opacity = o_op, .contrast = o_con};
    /* rays whose surface the image cannot tell from water render as water
     * (no depth, J and direct without it; st_render_forward_ex) */
    if ((rc = st_render_forward_ex(&in, &ro, vc->min_contrast))) goto done;
    for (size_t i = 0; i < n; i++) {
      size_t p = pix + i;
      for (int c = 0; c < 3; c++) {
        out->rgb[c * npx + p] = o_rgb[c * n + i];
        out->clean[c * npx + p] = o_clean[c * n + i];
        out->direct[c * npx + p] = o_dir[c * n + i];
        out->backscatter[c * npx + p] = o_bs[c * n + i];
      }
      out->opacity[p] = o_op[i];
      /* distance along the unit ray (normalised units) -> z in COLMAP units */
      double zf = (double)rb.cam_z[i] / norm->scale;
      out->contrast[p] = o_con[i];
      out->depth[p] = o_op[i] >= vc->opacity_threshold && o_dm[i] > 0 ? (float)((double)o_dm[i] * zf) : 0.0f;
      int64_t a = s.ray_start[i], b = s.ray_start[i + 1];
      double op = 0, tmed = 0, sp = 0;
      if (b > a) st_depth_ray_stats((size_t)(b - a), s.t0 + a, s.t1 + a, sig + a, &op, &tmed, &sp);
      out->spread[p] = (float)(sp * zf);
    }
    pix += n;
    /* the tile only grows back while twice as many rays would still fit: a
     * split repeats the tile's pre-pass, so transparent rays (a young field,
     * a view into open air) must not split every tile again */
    if (n < tile && 2 * s.nsamples <= cap_samples) n = 2 * n < tile ? 2 * n : tile;
    if (vc->progress) {
      int pct = (int)(100.0 * (double)pix / (double)npx);
      if (pct != last_pct && isatty(fileno(stderr))) {
        fprintf(stderr, "\r\033[K  %s: %d%%", im->name, pct);
        fflush(stderr);
      }
      last_pct = pct;
    }
  }
  if (vc->progress && isatty(fileno(stderr))) fprintf(stderr, "\r\033[K");
done:
  free(sd);
  free(buf);
  st_prepass_free(pre);
  st_samples_free(&s);
  st_ray_batch_free(&rb);
  st_field_ws_free(ws);
  if (rc) st_view_image_free(out);
  return rc;
}
