/* The SeaThru object field and medium network on the CPU (st_field.h).
 *
 * Forward and backward run per thread over a contiguous sample range, tile by
 * tile (ST_TILE samples), through the hash encoding and all layers, with the
 * activations stored [channel][n] in the workspace.  MLP weight gradients are
 * accumulated per thread and reduced in thread order; hash-table gradients
 * are scattered with one thread per level, so there are no atomics and the
 * result depends only on the seed and the thread count. */
#include <math.h>
#include <omp.h>
#if defined(__x86_64__)
#include <immintrin.h>
#endif
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_mem.h"
#include "core/st_rng.h"
#include "field/st_field_priv.h"
#include "field/st_mlp.h"
#include "field/st_sh.h"

/* Head weights start this much smaller than Glorot so that the initial medium
 * outputs are within ~1% of medium_sigma_init / medium_cmed_init. */
#define ST_MED_HEAD_SCALE 0.01f

struct st_field_ws {
  size_t max_samples, max_rays;
  size_t shape[8]; /* network sizes the buffers were made for */
  int nthreads;
  size_t last_n, last_rays; /* sizes of the last forward, for backward */
  int have_fwd, have_med;
  int maxdim;
  /* object activations, [ch][last_n] */
  float *pos;  /* [3] */
  float *enc;  /* [enc_dim] */
  float *h1;   /* [density_hidden] after ReLU */
  float *dout; /* [1 + geo + sh]: raw density, geo features, SH(dir) = colour input rows 1.. */
  float *hc;   /* [color_layers][color_hidden] after ReLU */
  float *rgb;  /* [3] after sigmoid */
  float *d_enc;
  /* medium activations, [ch][last_rays] */
  float *m_sh, *m_z, *m_a, *m_raw, *m_draw, *m_da;
  /* per-thread scratch: 2 x [maxdim][ST_TILE_LD] */
  float *scratch;
  /* per-thread partial gradients of groups 1..3, and transposed weights */
  float *partial;
  size_t partial_stride;
  float *wt[ST_NGROUPS];
};

/* ------------------------------------------------------------------ config */

void st_field_config_default(st_field_config *c) {
  memset(c, 0, sizeof *c);
  c->n_levels = 16;
  c->n_features = 2;
  c->log2_table_size = 19;
  c->base_resolution = 16;
  c->max_resolution = 2048;
  c->density_hidden = 64;
  c->geo_features = 15;
  c->color_hidden = 64;
  c->color_layers = 2;
  c->view_dependent = 0;
  c->dir_sh_degree = 4;
  c->medium_kind = ST_MEDIUM_6;
  c->medium_hidden = 128;
  c->medium_sigma_init = 0.1f;
  c->medium_cmed_init = 0.2f;
  c->density_bias_init = 0.0f;
  c->medium_origin = 0;
  c->medium_origin_scale = 1.0f;
  c->seed = 0;
}

static int valid_medium_kind(int k) { return k == 0 || k == 1 || k == 3 || k == 6; }

static int check_config(const st_field_config *c) {
  if (c->density_hidden < 1 || c->density_hidden > 1024 || c->color_hidden < 1 || c->color_hidden > 1024 ||
      c->medium_hidden < 1 || c->medium_hidden > 1024)
    return st_error_set(ST_ERR_ARG, "field config: hidden widths %d/%d/%d out of 1..1024", c->density_hidden,
                        c->color_hidden, c->medium_hidden);
  if (c->geo_features < 0 || c->geo_features > 256)
    return st_error_set(ST_ERR_ARG, "field config: geo_features %d out of 0..256", c->geo_features);
  if (c->color_layers < 1 || c->color_layers > ST_MAX_LAYERS - 3)
    return st_error_set(ST_ERR_ARG, "field config: color_layers %d out of 1..%d", c->color_layers, ST_MAX_LAYERS - 3);
  if (c->dir_sh_degree < 1 || c->dir_sh_degree > ST_SH_MAX_DEGREE)
    return st_error_set(ST_ERR_ARG, "field config: dir_sh_degree %d out of 1..%d", c->dir_sh_degree, ST_SH_MAX_DEGREE);
  if (!valid_medium_kind(c->medium_kind))
    return st_error_set(ST_ERR_ARG, "field config: medium_kind %d (0, 1, 3 or 6)", c->medium_kind);
  if (!(c->medium_sigma_init > 0 && c->medium_sigma_init < 1e6f))
    return st_error_set(ST_ERR_ARG, "field config: medium_sigma_init %g must be > 0", (double)c->medium_sigma_init);
  if (!(c->medium_cmed_init > 0 && c->medium_cmed_init < 1))
    return st_error_set(ST_ERR_ARG, "field config: medium_cmed_init %g must be in (0,1)", (double)c->medium_cmed_init);
  if (c->medium_origin != 0 && c->medium_origin != 1)
    return st_error_set(ST_ERR_ARG, "field config: medium_origin %d (0 or 1)", c->medium_origin);
  if (!(c->medium_origin_scale > 0 && c->medium_origin_scale < 1e9f) ||
      !isfinite(c->medium_origin_center[0] + c->medium_origin_center[1] + c->medium_origin_center[2]))
    return st_error_set(ST_ERR_ARG, "field config: medium origin frame (scale %g) not finite and positive",
                        (double)c->medium_origin_scale);
  if (!c->view_dependent && c->geo_features == 0)
    return st_error_set(ST_ERR_ARG, "field config: the colour MLP has no input (geo_features 0, not view dependent)");
  return ST_OK;
}

/* ------------------------------------------------------------------ create */

static void *xcalloc(size_t n, size_t sz) { return st_mem_calloc(n, sz); }

static st_layer_desc add_layer(size_t *cursor, int group, int O, int I) {
  st_layer_desc d = {O, I, group, *cursor, *cursor + (size_t)O * I};
  *cursor += (size_t)O * I + O;
  return d;
}

static void init_uniform(st_rng *r, float *w, size_t n, float a) {
  for (size_t k = 0; k < n; k++) w[k] = (2.0f * st_rng_f32(r) - 1.0f) * a;
}

/* He-uniform for layers followed by ReLU, Glorot-uniform otherwise; bias 0. */
static void init_layer(st_field *f, const st_layer_desc *d, st_rng *r, int relu, float scale) {
  float a = relu ? sqrtf(6.0f / d->I) : sqrtf(6.0f / (d->I + d->O));
  init_uniform(r, f->p[d->group] + d->w, (size_t)d->O * d->I, a * scale);
  memset(f->p[d->group] + d->b, 0, sizeof(float) * d->O);
}

/* The medium head's inverse activations, for biases that make it output a
 * given c_med (sigmoid) or sigma (softplus): logit(v), and softplus^-1(v) =
 * log(expm1(v)), written v + log(-expm1(-v)) for large v so that expm1
 * cannot overflow. */
static float inv_sigmoid(double v) { return (float)log(v / (1.0 - v)); }
static float inv_softplus(double v) { return (float)(v > 20 ? v + log(-expm1(-v)) : log(expm1(v))); }

/* The network's shape from the config: what st_field_create allocates and
 * what a checkpoint must hold, computed without allocating. */
static int field_layout(st_field *f, const st_field_config *cfg) {
  int rc = check_config(cfg);
  if (rc) return rc;
  f->cfg = *cfg;
  rc = st_hashgrid_init(&f->hg, cfg->n_levels, cfg->n_features, cfg->log2_table_size, cfg->base_resolution,
                        cfg->max_resolution);
  if (rc) return rc;
  f->enc_dim = cfg->n_levels * cfg->n_features;
  f->dens_out = 1 + cfg->geo_features;
  f->sh_dim = st_sh_num_coeffs(cfg->dir_sh_degree);
  f->col_in = cfg->geo_features + (cfg->view_dependent ? f->sh_dim : 0);

  size_t c1 = 0, c2 = 0, c3 = 0;
  f->layer[0] = add_layer(&c1, 1, cfg->density_hidden, f->enc_dim);
  f->layer[1] = add_layer(&c1, 1, f->dens_out, cfg->density_hidden);
  f->layer[2] = add_layer(&c2, 2, cfg->color_hidden, f->col_in);
  for (int k = 1; k < cfg->color_layers; k++) f->layer[2 + k] = add_layer(&c2, 2, cfg->color_hidden, cfg->color_hidden);
  f->layer[2 + cfg->color_layers] = add_layer(&c2, 2, 3, cfg->color_hidden);
  f->n_layers = 3 + cfg->color_layers;
  f->med_in = f->sh_dim + (cfg->medium_origin ? 3 : 0);
  f->med_hidden = add_layer(&c3, 3, cfg->medium_hidden, f->med_in);
  f->med_head = add_layer(&c3, 3, ST_MED_NCH, cfg->medium_hidden);
  f->count[0] = st_hashgrid_num_params(&f->hg);
  f->count[1] = c1;
  f->count[2] = c2;
  f->count[3] = c3;
  return ST_OK;
}

int st_field_config_param_counts(const st_field_config *cfg, size_t count[ST_NGROUPS]) {
  st_field *f = calloc(1, sizeof *f);
  if (!f) return st_error_set(ST_ERR_NOMEM, "field: out of memory");
  int rc = field_layout(f, cfg);
  if (!rc) memcpy(count, f->count, sizeof f->count);
  free(f);
  return rc;
}

int st_field_create(st_field **out, const st_field_config *cfg) {
  *out = NULL;
  st_field *f = calloc(1, sizeof *f);
  if (!f) return st_error_set(ST_ERR_NOMEM, "field: out of memory");
  int rc = field_layout(f, cfg);
  if (rc) {
    free(f);
    return rc;
  }
  f->simd = st_cpu_simd_level();
  for (int g = 0; g < ST_NGROUPS; g++) {
    f->p[g] = xcalloc(f->count[g], sizeof(float));
    f->g[g] = xcalloc(f->count[g], sizeof(float));
    f->m[g] = xcalloc(f->count[g], sizeof(float));
    f->v[g] = xcalloc(f->count[g], sizeof(float));
    if (!f->p[g] || !f->g[g] || !f->m[g] || !f->v[g]) {
      size_t cnt = f->count[g];
      st_field_free(f);
      return st_error_set(ST_ERR_NOMEM, "field: out of memory for %zu parameters", cnt);
    }
  }
  size_t rows = f->hg.row_offset[f->hg.n_levels];
  f->touched = xcalloc(rows, 1);
  f->list = xcalloc(rows, sizeof(uint32_t));
  if (!f->touched || !f->list) {
    st_field_free(f);
    return st_error_set(ST_ERR_NOMEM, "field: out of memory for %zu table rows", rows);
  }

  /* Independent streams per group so that changing one part of the config
   * does not reshuffle the initial values of the others. */
  st_rng r;
  st_rng_seed(&r, cfg->seed, 1);
  init_uniform(&r, f->p[0], f->count[0], 1e-4f);
  st_rng_seed(&r, cfg->seed, 2);
  init_layer(f, &f->layer[0], &r, 1, 1.0f);
  init_layer(f, &f->layer[1], &r, 0, 1.0f);
  f->p[f->layer[1].group][f->layer[1].b] = cfg->density_bias_init; /* row 0 of the density head is log sigma */
  st_rng_seed(&r, cfg->seed, 3);
  for (int k = 2; k < f->n_layers; k++) init_layer(f, &f->layer[k], &r, k < f->n_layers - 1, 1.0f);
  st_rng_seed(&r, cfg->seed, 4);
  init_layer(f, &f->med_hidden, &r, 0, 1.0f);
  init_layer(f, &f->med_head, &r, 0, ST_MED_HEAD_SCALE);
  float *bh = f->p[3] + f->med_head.b;
  for (int c = 0; c < 3; c++) {
    bh[ST_MED_CMED_R + c] = inv_sigmoid(cfg->medium_cmed_init);
    bh[ST_MED_BS_R + c] = bh[ST_MED_ATTN_R + c] = inv_softplus(cfg->medium_sigma_init);
  }
  *out = f;
  return ST_OK;
}

void st_field_free(st_field *f) {
  if (!f) return;
  for (int g = 0; g < ST_NGROUPS; g++) {
    free(f->p[g]);
    free(f->g[g]);
    free(f->m[g]);
    free(f->v[g]);
  }
  free(f->touched);
  free(f->list);
  free(f);
}

const st_field_config *st_field_get_config(const st_field *f) { return &f->cfg; }

size_t st_field_num_params(const st_field *f) {
  size_t n = 0;
  for (int g = 0; g < ST_NGROUPS; g++) n += f->count[g];
  return n;
}

int st_field_set_medium_kind(st_field *f, int kind) {
  if (!valid_medium_kind(kind)) return st_error_set(ST_ERR_ARG, "medium kind %d (0, 1, 3 or 6)", kind);
  f->cfg.medium_kind = kind;
  return ST_OK;
}

void st_field_set_coarse_to_fine(st_field *f, double start_levels, double progress) {
  st_hashgrid_coarse_to_fine(&f->hg, start_levels, progress);
}

float st_field_level_weight(const st_field *f, int l) {
  return l >= 0 && l < f->hg.n_levels ? f->hg.level_weight[l] : 0.0f;
}

int st_field_set_medium_constant(st_field *f, const float med[ST_MED_NCH]) {
  if (f->cfg.medium_kind != ST_MEDIUM_6)
    return st_error_set(ST_ERR_ARG, "field: a constant medium needs the 6-parameter medium (kind %d)",
                        f->cfg.medium_kind);
  for (int c = 0; c < ST_MED_NCH; c++) {
    double v = med[c];
    int ok = c < ST_MED_BS_R ? (v > 0 && v < 1) : (v > 0 && isfinite(v));
    if (!ok) return st_error_set(ST_ERR_RANGE, "field: constant medium channel %d = %g out of range", c, v);
  }
  float *W1 = f->p[3] + f->med_head.w, *b1 = f->p[3] + f->med_head.b;
  memset(W1, 0, (size_t)f->med_head.O * f->med_head.I * sizeof *W1);
  for (int c = 0; c < ST_MED_NCH; c++) b1[c] = c < ST_MED_BS_R ? inv_sigmoid(med[c]) : inv_softplus(med[c]);
  return ST_OK;
}

/* The direction weights W0[h][k], 1 <= k < sh_dim (column 0 is the
 * constant Y00; the origin's columns, after the SH, are not direction). */
static void medium_zero_direction(st_field *f) {
  const int S = f->sh_dim, I = f->med_in, M = f->cfg.medium_hidden;
  float *bufs[3] = {f->p[3], f->m[3], f->v[3]};
  for (int b = 0; b < 3; b++)
    for (int h = 0; h < M; h++) memset(bufs[b] + f->med_hidden.w + (size_t)h * I + 1, 0, (size_t)(S - 1) * sizeof(float));
}

int st_field_medium_weights_isotropic(const st_field *f) {
  const int S = f->sh_dim, I = f->med_in, M = f->cfg.medium_hidden;
  const float *W0 = f->p[3] + f->med_hidden.w;
  for (int h = 0; h < M; h++)
    for (int k = 1; k < S; k++)
      if (W0[(size_t)h * I + k] != 0.0f) return 0;
  return 1;
}

void st_medium_origin_features(const st_field_config *c, float ox, float oy, float oz, float u[3]) {
  const float o[3] = {ox, oy, oz};
  for (int k = 0; k < 3; k++) {
    float v = (o[k] - c->medium_origin_center[k]) * c->medium_origin_scale;
    u[k] = v > ST_MEDIUM_ORIGIN_CLAMP ? ST_MEDIUM_ORIGIN_CLAMP : v < -ST_MEDIUM_ORIGIN_CLAMP ? -ST_MEDIUM_ORIGIN_CLAMP : v;
  }
}

int st_field_set_medium_isotropic(st_field *f, size_t n, const float *dx, const float *dy, const float *dz) {
  if (f->cfg.medium_kind == ST_MEDIUM_NONE) return ST_OK;
  const int S = f->sh_dim, I = f->med_in, M = f->cfg.medium_hidden;
  if (S > 1) {
    if (n == 0) return st_error_set(ST_ERR_ARG, "field: an isotropic medium needs directions to average over");
    double *mean = calloc((size_t)S, sizeof *mean);
    float *sh = malloc((size_t)S * sizeof *sh);
    if (!mean || !sh) {
      free(mean), free(sh);
      return st_error_set(ST_ERR_NOMEM, "field: out of memory");
    }
    for (size_t i = 0; i < n; i++) {
      st_sh_eval(f->cfg.dir_sh_degree, 1, dx + i, dy + i, dz + i, sh, 1);
      for (int k = 0; k < S; k++) mean[k] += sh[k];
    }
    /* the hidden layer at the mean features: b0 += W0[:, 1:] mean[1:], so
     * the medium becomes what the network gave the average direction's
     * features, without a jump the field would have to absorb */
    float *W0 = f->p[3] + f->med_hidden.w, *b0 = f->p[3] + f->med_hidden.b;
    for (int h = 0; h < M; h++) {
      double acc = 0;
      for (int k = 1; k < S; k++) acc += (double)W0[(size_t)h * I + k] * (mean[k] / (double)n);
      b0[h] += (float)acc;
    }
    free(mean), free(sh);
    medium_zero_direction(f);
  }
  f->med_iso = 1;
  return ST_OK;
}

int st_field_medium_isotropic(const st_field *f) { return f->med_iso || f->sh_dim == 1; }

int st_field_set_medium_color(st_field *f, const float rgb[3]) {
  for (int c = 0; c < 3; c++)
    if (!(rgb[c] > 0 && rgb[c] < 1))
      return st_error_set(ST_ERR_RANGE, "field: medium colour channel %d = %g outside (0, 1)", c, (double)rgb[c]);
  float *b1 = f->p[3] + f->med_head.b;
  for (int c = 0; c < 3; c++) b1[ST_MED_CMED_R + c] = inv_sigmoid(rgb[c]);
  return ST_OK;
}

size_t st_field_param_count(const st_field *f, int group) {
  return group >= 0 && group < ST_NGROUPS ? f->count[group] : 0;
}
float *st_field_params(st_field *f, int group) { return group >= 0 && group < ST_NGROUPS ? f->p[group] : NULL; }
float *st_field_grads(st_field *f, int group) { return group >= 0 && group < ST_NGROUPS ? f->g[group] : NULL; }

/* ------------------------------------------------------------------ workspace */

static int imax(int a, int b) { return a > b ? a : b; }

static void ws_shape(const st_field *f, size_t shape[8]) {
  const st_field_config *c = &f->cfg;
  size_t s[8] = {(size_t)f->enc_dim, (size_t)c->density_hidden, (size_t)c->geo_features, (size_t)f->sh_dim,
                 (size_t)c->color_hidden, (size_t)c->color_layers, (size_t)c->medium_hidden,
                 f->count[1] + f->count[2] + f->count[3]};
  memcpy(shape, s, sizeof s);
}

/* A workspace made for another network shape would overrun its buffers. */
static int ws_check(const st_field *f, const st_field_ws *ws, const char *what) {
  size_t s[8];
  ws_shape(f, s);
  if (memcmp(s, ws->shape, sizeof s))
    return st_error_set(ST_ERR_ARG, "%s: workspace was created for a field of another shape", what);
  return ST_OK;
}

int st_field_ws_create(st_field_ws **out, const st_field *f, size_t max_samples, size_t max_rays) {
  *out = NULL;
  const st_field_config *c = &f->cfg;
  if (max_samples > ((size_t)1 << 31) || max_rays > ((size_t)1 << 31))
    return st_error_set(ST_ERR_ARG, "field workspace: %zu samples / %zu rays is too many", max_samples, max_rays);
  st_field_ws *w = calloc(1, sizeof *w);
  if (!w) return st_error_set(ST_ERR_NOMEM, "field workspace: out of memory");
  w->max_samples = max_samples;
  w->max_rays = max_rays;
  ws_shape(f, w->shape);
  w->nthreads = omp_get_max_threads();
  if (w->nthreads < 1) w->nthreads = 1;
  int md = imax(f->enc_dim, imax(c->density_hidden, imax(1 + c->geo_features + f->sh_dim, c->color_hidden)));
  md = imax(md, imax(c->medium_hidden, imax(ST_MED_NCH, f->med_in)));
  w->maxdim = md;
  size_t S = st_field_ws_ld(max_samples), R = max_rays;
  int ok = 1;
#define WS_ALLOC(ptr, n) ok &= ((ptr) = xcalloc((n), sizeof(float))) != NULL
  WS_ALLOC(w->pos, 3 * S);
  WS_ALLOC(w->enc, (size_t)f->enc_dim * S);
  WS_ALLOC(w->h1, (size_t)c->density_hidden * S);
  WS_ALLOC(w->dout, (size_t)(1 + c->geo_features + f->sh_dim) * S);
  WS_ALLOC(w->hc, (size_t)c->color_layers * c->color_hidden * S);
  WS_ALLOC(w->rgb, 3 * S);
  WS_ALLOC(w->d_enc, (size_t)f->enc_dim * S);
  WS_ALLOC(w->m_sh, (size_t)f->med_in * R);
  WS_ALLOC(w->m_z, (size_t)c->medium_hidden * R);
  WS_ALLOC(w->m_a, (size_t)c->medium_hidden * R);
  WS_ALLOC(w->m_raw, (size_t)ST_MED_NCH * R);
  WS_ALLOC(w->m_draw, (size_t)ST_MED_NCH * R);
  WS_ALLOC(w->m_da, (size_t)c->medium_hidden * R);
  WS_ALLOC(w->scratch, (size_t)w->nthreads * 2 * md * ST_TILE_LD);
  w->partial_stride = f->count[1] + f->count[2] + f->count[3];
  WS_ALLOC(w->partial, (size_t)w->nthreads * w->partial_stride);
  for (int g = 1; g < ST_NGROUPS; g++) WS_ALLOC(w->wt[g], f->count[g]);
#undef WS_ALLOC
  if (!ok) {
    st_field_ws_free(w);
    return st_error_set(ST_ERR_NOMEM, "field workspace: out of memory for %zu samples", max_samples);
  }
  *out = w;
  return ST_OK;
}

void st_field_ws_free(st_field_ws *w) {
  if (!w) return;
  free(w->pos);
  free(w->enc);
  free(w->h1);
  free(w->dout);
  free(w->hc);
  free(w->rgb);
  free(w->d_enc);
  free(w->m_sh);
  free(w->m_z);
  free(w->m_a);
  free(w->m_raw);
  free(w->m_draw);
  free(w->m_da);
  free(w->scratch);
  free(w->partial);
  for (int g = 1; g < ST_NGROUPS; g++) free(w->wt[g]);
  free(w);
}

size_t st_field_ws_ld(size_t n) {
  /* whole 64-byte lines, their count = 33 (mod 64) as the tile scratch's
   * 528 floats: an odd count keeps the rows out of one cache set, and one
   * near the middle of the 64 lines of a 4 KiB page keeps consecutive rows
   * apart within the page (a count of 1 (mod 64), which the earlier "next
   * odd count" rule gave for every power-of-two batch, ran the 64x64 layer
   * at 35-47 GFLOP/s against 56-69 for counts of 15-47, AVX2, AMD EPYC) */
  size_t lines = (n + 15) / 16;
  lines += (33 + 64 - lines % 64) % 64;
  return lines * 16;
}

/* Thread t of T gets [*n0, *n1); boundaries are multiples of 16 so that every
 * tile but the last of the batch is a whole number of vectors. */
static void thread_range(size_t n, int t, int T, size_t *n0, size_t *n1) {
  size_t chunk = (n + (size_t)T - 1) / (size_t)T;
  chunk = (chunk + 15) & ~(size_t)15;
  size_t a = (size_t)t * chunk, b = a + chunk;
  if (a > n) a = n;
  if (b > n) b = n;
  *n0 = a;
  *n1 = b;
}

/* ------------------------------------------------------------------ contraction */

void st_field_contract(size_t n, const float *x, const float *y, const float *z, float *gx, float *gy, float *gz) {
#pragma omp parallel for schedule(static)
  for (size_t k = 0; k < n; k++) {
    float a = x[k], b = y[k], c = z[k];
    float m = fmaxf(fabsf(a), fmaxf(fabsf(b), fabsf(c)));
    if (m > 1.0f) {
      if (isinf(m)) {
        /* the limit of (2 - 1/m) x/m: +-2 on infinite axes, 0 elsewhere */
        a = isinf(a) ? copysignf(2.0f, a) : 0.0f;
        b = isinf(b) ? copysignf(2.0f, b) : 0.0f;
        c = isinf(c) ? copysignf(2.0f, c) : 0.0f;
      } else {
        float s = (2.0f - 1.0f / m) / m;
        a *= s;
        b *= s;
        c *= s;
      }
    }
    gx[k] = (a + 2.0f) * 0.25f;
    gy[k] = (b + 2.0f) * 0.25f;
    gz[k] = (c + 2.0f) * 0.25f;
  }
}

/* ------------------------------------------------------------------ object forward */

static const float *LW(const st_field *f, int k) { return f->p[f->layer[k].group] + f->layer[k].w; }
static const float *LB(const st_field *f, int k) { return f->p[f->layer[k].group] + f->layer[k].b; }

/* The density MLP on one tile of features (enc, leading dimension ld): B
 * holds the hidden layer, A the output (it may be the features' own buffer:
 * the first layer has read them by then).  Only the density row of the
 * second layer is computed. */
static void density_tile(const st_field *f, const float *enc, size_t ld, float *A, float *B, size_t ns,
                         float *sigma) {
  const int E = f->enc_dim, H = f->cfg.density_hidden;
  /* fused where the kernel exists (AVX-512), the same bits either way */
  size_t d = st_layer_fwd_relu_dot(f->simd, H, E, LW(f, 0), LB(f, 0), LW(f, 1), LB(f, 1)[0], enc, ld, A, ns);
  if (d < ns) {
    st_layer_fwd_relu(f->simd, H, E, LW(f, 0), LB(f, 0), enc + d, ld, B, ST_TILE_LD, ns - d);
    st_layer_fwd(f->simd, 1, H, LW(f, 1), LB(f, 1), B, ST_TILE_LD, A + d, ST_TILE_LD, ns - d);
  }
  st_trunc_exp_row(f->simd, A, sigma, ns);
}

int st_field_density(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                     float *sigma) {
  if (n == 0) return ST_OK;
  if (ws_check(f, ws, "field density")) return ST_ERR_ARG;
  /* the density pass keeps nothing: chunks of ST_TILE go to threads dynamically
   * (every sample's value is independent of the split). */
  size_t ntiles = (n + ST_TILE - 1) / ST_TILE;
#pragma omp parallel num_threads(ws->nthreads)
  {
    int t = omp_get_thread_num();
    float *A = ws->scratch + (size_t)t * 2 * ws->maxdim * ST_TILE_LD, *B = A + (size_t)ws->maxdim * ST_TILE_LD;
#pragma omp for schedule(dynamic, 1)
    for (size_t k = 0; k < ntiles; k++) {
      size_t n0 = k * ST_TILE, ns = n - n0 < ST_TILE ? n - n0 : ST_TILE;
      /* encode into A with the tile as its own frame (ld = ST_TILE_LD) */
      st_hashgrid_encode_level(f->simd, &f->hg, f->p[0], gx + n0, gy + n0, gz + n0, 0, ns, A, ST_TILE_LD);
      density_tile(f, A, ST_TILE_LD, A, B, ns, sigma + n0);
    }
  }
  return ST_OK;
}

size_t st_field_enc_dim(const st_field *f) { return (size_t)f->enc_dim; }

float *st_field_ws_encoding(st_field_ws *ws, size_t n) { return ws && n <= ws->max_samples ? ws->enc : NULL; }

int st_field_ws_set_encoding(const st_field *f, st_field_ws *ws, size_t n, const float *enc, size_t ld) {
  if (ws_check(f, ws, "field encoding")) return ST_ERR_ARG;
  if (n > ws->max_samples || ld < n)
    return st_error_set(ST_ERR_ARG, "field encoding: %zu samples (leading dimension %zu) for a workspace of %zu", n, ld,
                        ws->max_samples);
  const size_t wld = st_field_ws_ld(n);
  /* 32 rows of up to a few MB each: copied by the workspace's threads (one
   * thread alone left the others waiting; st_prepass.c, assembly) */
#pragma omp parallel for schedule(static) num_threads(ws->nthreads)
  for (int e = 0; e < f->enc_dim; e++) memcpy(ws->enc + (size_t)e * wld, enc + (size_t)e * ld, n * sizeof(float));
  return ST_OK;
}

int st_field_encode(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                    float *enc, size_t ld) {
  if (n == 0) return ST_OK;
  if (ws_check(f, ws, "field encode")) return ST_ERR_ARG;
  if (ld < n) return st_error_set(ST_ERR_ARG, "field encode: leading dimension %zu < %zu samples", ld, n);
  size_t ntiles = (n + ST_TILE - 1) / ST_TILE;
  /* one tile (512 samples, ~0.1 ms) at a time: the pre-pass's late rounds
   * hold a few tiles, which chunks of 4 gave to one thread */
#pragma omp parallel for schedule(dynamic, 1) num_threads(ws->nthreads)
  for (size_t k = 0; k < ntiles; k++) {
    size_t n0 = k * ST_TILE, ns = n - n0 < ST_TILE ? n - n0 : ST_TILE;
    st_hashgrid_encode_level(f->simd, &f->hg, f->p[0], gx, gy, gz, n0, n0 + ns, enc, ld);
  }
  return ST_OK;
}

int st_field_density_encoded(const st_field *f, st_field_ws *ws, size_t n, const float *enc, size_t ld, float *sigma) {
  if (n == 0) return ST_OK;
  if (ws_check(f, ws, "field density")) return ST_ERR_ARG;
  size_t ntiles = (n + ST_TILE - 1) / ST_TILE;
#pragma omp parallel num_threads(ws->nthreads)
  {
    int t = omp_get_thread_num();
    float *A = ws->scratch + (size_t)t * 2 * ws->maxdim * ST_TILE_LD, *B = A + (size_t)ws->maxdim * ST_TILE_LD;
#pragma omp for schedule(dynamic, 1)
    for (size_t k = 0; k < ntiles; k++) {
      size_t n0 = k * ST_TILE, ns = n - n0 < ST_TILE ? n - n0 : ST_TILE;
      density_tile(f, enc + n0, ld, A, B, ns, sigma + n0);
    }
  }
  return ST_OK;
}

static int forward_impl(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                        const float *dx, const float *dy, const float *dz, float *sigma, float *r, float *g, float *b,
                        int encoded) {
  const st_field_config *c = &f->cfg;
  if (ws_check(f, ws, "field forward")) return ST_ERR_ARG;
  if (n > ws->max_samples)
    return st_error_set(ST_ERR_ARG, "field forward: %zu samples > workspace %zu", n, ws->max_samples);
  if (c->view_dependent && (!dx || !dy || !dz))
    return st_error_set(ST_ERR_ARG, "field forward: view-dependent colour needs directions");
  ws->last_n = n;
  ws->have_fwd = 1;
  if (n == 0) return ST_OK;
  const int E = f->enc_dim, H = c->density_hidden, D = f->dens_out, G = c->geo_features, CH = c->color_hidden;
  const int CL = c->color_layers;
  const size_t ld = st_field_ws_ld(n);
  memcpy(ws->pos, gx, n * sizeof(float));
  memcpy(ws->pos + ld, gy, n * sizeof(float));
  memcpy(ws->pos + 2 * ld, gz, n * sizeof(float));
  int T = ws->nthreads;
#pragma omp parallel num_threads(T)
  {
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
    size_t a, e;
    thread_range(n, t, nt, &a, &e);
    for (size_t n0 = a; n0 < e; n0 += ST_TILE) {
      size_t ns = e - n0 < ST_TILE ? e - n0 : ST_TILE;
      if (!encoded) st_hashgrid_encode_level(f->simd, &f->hg, f->p[0], gx, gy, gz, n0, n0 + ns, ws->enc, ld);
      /* the ReLUs applied as the layers store, the output activations in
       * SIMD passes: each was a scalar pass over the tile (the sigmoid's
       * libm expf alone a seventh of this loop's time) */
      st_layer_fwd_relu(f->simd, H, E, LW(f, 0), LB(f, 0), ws->enc + n0, ld, ws->h1 + n0, ld, ns);
      st_layer_fwd(f->simd, D, H, LW(f, 1), LB(f, 1), ws->h1 + n0, ld, ws->dout + n0, ld, ns);
      st_trunc_exp_row(f->simd, ws->dout + n0, sigma + n0, ns);
      if (c->view_dependent)
        st_sh_eval(c->dir_sh_degree, ns, dx + n0, dy + n0, dz + n0, ws->dout + (size_t)(1 + G) * ld + n0, ld);
      const float *in = ws->dout + ld + n0;
      for (int k = 0; k < CL; k++) {
        float *o = ws->hc + (size_t)k * CH * ld + n0;
        st_layer_fwd_relu(f->simd, CH, f->layer[2 + k].I, LW(f, 2 + k), LB(f, 2 + k), in, ld, o, ld, ns);
        in = o;
      }
      float *o = ws->rgb + n0;
      st_layer_fwd(f->simd, 3, CH, LW(f, 2 + CL), LB(f, 2 + CL), in, ld, o, ld, ns);
      float *outs[3] = {r, g, b};
      for (int ch = 0; ch < 3; ch++) {
        st_sigmoid_row(f->simd, o + (size_t)ch * ld, o + (size_t)ch * ld, ns);
        memcpy(outs[ch] + n0, o + (size_t)ch * ld, ns * sizeof(float));
      }
    }
  }
  return ST_OK;
}

int st_field_forward(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy, const float *gz,
                     const float *dx, const float *dy, const float *dz, float *sigma, float *r, float *g, float *b) {
  return forward_impl(f, ws, n, gx, gy, gz, dx, dy, dz, sigma, r, g, b, 0);
}

int st_field_forward_encoded(const st_field *f, st_field_ws *ws, size_t n, const float *gx, const float *gy,
                             const float *gz, const float *dx, const float *dy, const float *dz, float *sigma, float *r,
                             float *g, float *b) {
  return forward_impl(f, ws, n, gx, gy, gz, dx, dy, dz, sigma, r, g, b, 1);
}

/* ------------------------------------------------------------------ object backward */

/* Sums per-thread partial gradients into the field's gradient in thread
 * order (deterministic), and clears the partials. */
static void reduce_partials(st_field *f, st_field_ws *ws, int nt, int g0, int g1) {
  size_t off = 0;
  for (int g = 1; g < g0; g++) off += f->count[g];
  for (int g = g0; g <= g1; g++) {
    size_t cnt = f->count[g];
    float *dst = f->g[g];
#pragma omp parallel for schedule(static) num_threads(ws->nthreads)
    for (size_t k = 0; k < cnt; k++) {
      float s = dst[k];
      for (int t = 0; t < nt; t++) {
        float *p = ws->partial + (size_t)t * ws->partial_stride + off + k;
        s += *p;
        *p = 0.0f;
      }
      dst[k] = s;
    }
    off += cnt;
  }
}

static float *partial_of(st_field_ws *ws, const st_field *f, int t, int group, size_t off) {
  size_t base = 0;
  for (int g = 1; g < group; g++) base += f->count[g];
  return ws->partial + (size_t)t * ws->partial_stride + base + off;
}

int st_field_backward(st_field *f, st_field_ws *ws, size_t n, const float *d_sigma, const float *d_r, const float *d_g,
                      const float *d_b) {
  if (ws_check(f, ws, "field backward")) return ST_ERR_ARG;
  if (!ws->have_fwd || n != ws->last_n)
    return st_error_set(ST_ERR_STATE, "field backward: %zu samples but the last forward had %zu", n, ws->last_n);
  if (n == 0) return ST_OK;
  const st_field_config *c = &f->cfg;
  const int E = f->enc_dim, H = c->density_hidden, D = f->dens_out, G = c->geo_features, CH = c->color_hidden;
  const int CL = c->color_layers;
  const size_t ld = st_field_ws_ld(n);
  for (int k = 0; k < f->n_layers; k++) {
    const st_layer_desc *L = &f->layer[k];
    st_transpose(L->O, L->I, f->p[L->group] + L->w, ws->wt[L->group] + L->w);
  }
  int T = ws->nthreads, used = T;
#pragma omp parallel num_threads(T)
  {
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
#pragma omp single
    used = nt;
    size_t a, e;
    thread_range(n, t, nt, &a, &e);
    float *A = ws->scratch + (size_t)t * 2 * ws->maxdim * ST_TILE_LD, *B = A + (size_t)ws->maxdim * ST_TILE_LD;
    const float *dc[3] = {d_r, d_g, d_b};
    for (size_t n0 = a; n0 < e; n0 += ST_TILE) {
      size_t ns = e - n0 < ST_TILE ? e - n0 : ST_TILE;
      /* colour head: d raw = d rgb * s (1 - s) */
      for (int ch = 0; ch < 3; ch++) {
        const float *sv = ws->rgb + (size_t)ch * ld + n0;
        float *d = A + (size_t)ch * ST_TILE_LD;
        for (size_t s = 0; s < ns; s++) d[s] = dc[ch] ? dc[ch][n0 + s] * sv[s] * (1.0f - sv[s]) : 0.0f;
      }
      float *cur = A, *nxt = B;
      for (int k = CL; k >= 0; k--) {
        const st_layer_desc *L = &f->layer[2 + k];
        const float *in = k > 0 ? ws->hc + (size_t)(k - 1) * CH * ld + n0 : ws->dout + ld + n0;
        float *pw = partial_of(ws, f, t, 2, L->w), *pb = partial_of(ws, f, t, 2, L->b);
        st_layer_bwd_w(f->simd, L->O, L->I, cur, ST_TILE_LD, in, ld, ns, pw, pb);
        if (k > 0) {
          st_layer_fwd_mask(f->simd, L->I, L->O, ws->wt[2] + L->w, NULL, cur, ST_TILE_LD, in, ld, nxt, ST_TILE_LD, ns);
        } else if (G > 0) {
          /* only the geo-feature rows of the colour input need a gradient;
           * they land in rows 1..G of nxt, row 0 is the density */
          st_layer_fwd(f->simd, G, L->O, ws->wt[2] + L->w, NULL, cur, ST_TILE_LD, nxt + ST_TILE_LD, ST_TILE_LD, ns);
        }
        float *tmp = cur;
        cur = nxt;
        nxt = tmp;
      }
      /* cur = d(density MLP output) [D][TILE]; row 0 through trunc_exp */
      st_trunc_exp_grad_row(f->simd, ws->dout + n0, d_sigma ? d_sigma + n0 : NULL, cur, ns);
      const st_layer_desc *L1 = &f->layer[1], *L0 = &f->layer[0];
      st_layer_bwd_w(f->simd, D, H, cur, ST_TILE_LD, ws->h1 + n0, ld, ns, partial_of(ws, f, t, 1, L1->w),
                     partial_of(ws, f, t, 1, L1->b));
      st_layer_fwd_mask(f->simd, H, D, ws->wt[1] + L1->w, NULL, cur, ST_TILE_LD, ws->h1 + n0, ld, nxt, ST_TILE_LD, ns);
      st_layer_bwd_w(f->simd, H, E, nxt, ST_TILE_LD, ws->enc + n0, ld, ns, partial_of(ws, f, t, 1, L0->w),
                     partial_of(ws, f, t, 1, L0->b));
      st_layer_fwd(f->simd, E, H, ws->wt[1] + L0->w, NULL, nxt, ST_TILE_LD, ws->d_enc + n0, ld, ns);
    }
  }
  reduce_partials(f, ws, used, 1, 2);
  /* table scatter: one level per thread, so no two threads write one row */
  const st_hashgrid *hg = &f->hg;
#pragma omp parallel for schedule(dynamic, 1) num_threads(T)
  for (int l = 0; l < hg->n_levels; l++) {
    /* When this batch could touch more than 1/8 of the level (8 corners per
     * sample), the optimiser will scan the flags anyway: skip the list. */
    size_t rows = hg->rows[l];
    int scan = f->list_count[l] == ST_LIST_SCAN || (f->list_count[l] + 8 * n) > rows / 8;
    if (scan && f->list_count[l] != ST_LIST_SCAN) f->list_count[l] = ST_LIST_SCAN;
    size_t dummy = 0;
    st_hashgrid_backward_level_at(f->simd, hg, l, ws->pos, ws->pos + ld, ws->pos + 2 * ld, n, ws->d_enc, ld, f->g[0],
                                  f->touched, scan ? NULL : f->list + hg->row_offset[l],
                                  scan ? &dummy : &f->list_count[l]);
  }
  return ST_OK;
}

/* ------------------------------------------------------------------ medium */

int st_medium_forward(const st_field *f, st_field_ws *ws, size_t nrays, const float *ox, const float *oy,
                      const float *oz, const float *dx, const float *dy, const float *dz, float *med) {
  const st_field_config *c = &f->cfg;
  if (ws_check(f, ws, "medium forward")) return ST_ERR_ARG;
  if (c->medium_origin && c->medium_kind != ST_MEDIUM_NONE && nrays && (!ox || !oy || !oz))
    return st_error_set(ST_ERR_ARG, "medium forward: the medium depends on the ray origin, none given");
  if (nrays > ws->max_rays)
    return st_error_set(ST_ERR_ARG, "medium forward: %zu rays > workspace %zu", nrays, ws->max_rays);
  ws->last_rays = nrays;
  ws->have_med = 1;
  if (c->medium_kind == ST_MEDIUM_NONE) {
    memset(med, 0, sizeof(float) * ST_MED_NCH * nrays);
    return ST_OK;
  }
  if (nrays == 0) return ST_OK;
  const int S = f->sh_dim, I = f->med_in, M = c->medium_hidden, kind = c->medium_kind;
  const size_t ld = nrays;
  const float *W0 = f->p[3] + f->med_hidden.w, *b0 = f->p[3] + f->med_hidden.b;
  const float *W1 = f->p[3] + f->med_head.w, *b1 = f->p[3] + f->med_head.b;
#pragma omp parallel num_threads(ws->nthreads)
  {
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
    size_t a, e;
    thread_range(nrays, t, nt, &a, &e);
    for (size_t n0 = a; n0 < e; n0 += ST_TILE) {
      size_t ns = e - n0 < ST_TILE ? e - n0 : ST_TILE;
      st_sh_eval(c->dir_sh_degree, ns, dx + n0, dy + n0, dz + n0, ws->m_sh + n0, ld);
      if (I > S)
        for (size_t s = n0; s < n0 + ns; s++) {
          float u[3];
          st_medium_origin_features(c, ox[s], oy[s], oz[s], u);
          for (int k = 0; k < 3; k++) ws->m_sh[(size_t)(S + k) * ld + s] = u[k];
        }
      st_layer_fwd(f->simd, M, I, W0, b0, ws->m_sh + n0, ld, ws->m_z + n0, ld, ns);
      for (int h = 0; h < M; h++)
        for (size_t s = 0; s < ns; s++) ws->m_a[(size_t)h * ld + n0 + s] = st_softplusf(ws->m_z[(size_t)h * ld + n0 + s]);
      st_layer_fwd(f->simd, ST_MED_NCH, M, W1, b1, ws->m_a + n0, ld, ws->m_raw + n0, ld, ns);
      const float *raw = ws->m_raw;
      for (size_t s = n0; s < n0 + ns; s++) {
        for (int ch = 0; ch < 3; ch++) {
          med[(size_t)(ST_MED_CMED_R + ch) * ld + s] = st_sigmoidf(raw[(size_t)(ST_MED_CMED_R + ch) * ld + s]);
          float bs, at;
          if (kind == ST_MEDIUM_1) {
            bs = at = st_softplusf(raw[(size_t)ST_MED_BS_R * ld + s]);
          } else if (kind == ST_MEDIUM_3) {
            bs = at = st_softplusf(raw[(size_t)(ST_MED_BS_R + ch) * ld + s]);
          } else {
            bs = st_softplusf(raw[(size_t)(ST_MED_BS_R + ch) * ld + s]);
            at = st_softplusf(raw[(size_t)(ST_MED_ATTN_R + ch) * ld + s]);
          }
          med[(size_t)(ST_MED_BS_R + ch) * ld + s] = bs;
          med[(size_t)(ST_MED_ATTN_R + ch) * ld + s] = at;
        }
      }
    }
  }
  return ST_OK;
}

int st_medium_backward(st_field *f, st_field_ws *ws, size_t nrays, const float *d_med) {
  const st_field_config *c = &f->cfg;
  if (ws_check(f, ws, "medium backward")) return ST_ERR_ARG;
  if (!ws->have_med || nrays != ws->last_rays)
    return st_error_set(ST_ERR_STATE, "medium backward: %zu rays but the last medium forward had %zu", nrays,
                        ws->last_rays);
  if (c->medium_kind == ST_MEDIUM_NONE || nrays == 0) return ST_OK;
  const int I = f->med_in, M = c->medium_hidden, kind = c->medium_kind;
  const size_t ld = nrays;
  st_transpose(ST_MED_NCH, M, f->p[3] + f->med_head.w, ws->wt[3] + f->med_head.w);
  int T = ws->nthreads, used = T;
#pragma omp parallel num_threads(T)
  {
    int t = omp_get_thread_num(), nt = omp_get_num_threads();
#pragma omp single
    used = nt;
    size_t a, e;
    thread_range(nrays, t, nt, &a, &e);
    for (size_t n0 = a; n0 < e; n0 += ST_TILE) {
      size_t ns = e - n0 < ST_TILE ? e - n0 : ST_TILE;
      const float *raw = ws->m_raw;
      float *dr = ws->m_draw;
      for (size_t s = n0; s < n0 + ns; s++) {
#define RAW(k) raw[(size_t)(k) * ld + s]
#define DM(k) d_med[(size_t)(k) * ld + s]
#define DR(k) dr[(size_t)(k) * ld + s]
        for (int ch = 0; ch < 3; ch++) {
          float sg = st_sigmoidf(RAW(ST_MED_CMED_R + ch));
          DR(ST_MED_CMED_R + ch) = DM(ST_MED_CMED_R + ch) * sg * (1.0f - sg);
        }
        /* softplus' = sigmoid; tied channels sum the gradients of their copies */
        if (kind == ST_MEDIUM_1) {
          float sum = 0.0f;
          for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) sum += DM(k);
          for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) DR(k) = 0.0f;
          DR(ST_MED_BS_R) = sum * st_sigmoidf(RAW(ST_MED_BS_R));
        } else if (kind == ST_MEDIUM_3) {
          for (int ch = 0; ch < 3; ch++) {
            DR(ST_MED_BS_R + ch) = (DM(ST_MED_BS_R + ch) + DM(ST_MED_ATTN_R + ch)) * st_sigmoidf(RAW(ST_MED_BS_R + ch));
            DR(ST_MED_ATTN_R + ch) = 0.0f;
          }
        } else {
          for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) DR(k) = DM(k) * st_sigmoidf(RAW(k));
        }
#undef RAW
#undef DM
#undef DR
      }
      st_layer_bwd_w(f->simd, ST_MED_NCH, M, dr + n0, ld, ws->m_a + n0, ld, ns, partial_of(ws, f, t, 3, f->med_head.w),
                     partial_of(ws, f, t, 3, f->med_head.b));
      float *da = ws->m_da + n0;
      st_layer_fwd(f->simd, M, ST_MED_NCH, ws->wt[3] + f->med_head.w, NULL, dr + n0, ld, da, ld, ns);
      for (int h = 0; h < M; h++)
        for (size_t s = 0; s < ns; s++) da[(size_t)h * ld + s] *= st_sigmoidf(ws->m_z[(size_t)h * ld + n0 + s]);
      st_layer_bwd_w(f->simd, M, I, da, ld, ws->m_sh + n0, ld, ns, partial_of(ws, f, t, 3, f->med_hidden.w),
                     partial_of(ws, f, t, 3, f->med_hidden.b));
    }
  }
  reduce_partials(f, ws, used, 3, 3);
  return ST_OK;
}

/* ------------------------------------------------------------------ Adam */

void st_adam_config_default(st_adam_config *c) {
  c->lr = 1e-2f;
  c->beta1 = 0.9f;
  c->beta2 = 0.99f;
  c->eps = 1e-15f;
  c->clip_norm = 0.0f;
  c->weight_decay_mlp = 0.0f;
  c->medium_lr_scale = 1.0f;
}

/* Whether level l's touched rows are found by scanning its flags (the
 * scatter marked it, or its list covers more than 1/8 of the rows) rather
 * than through its list.  When many rows of a level are touched (common for
 * the fine hashed levels) a sequential scan of the flags beats the list,
 * whose first-touch order is random in memory. */
static inline int level_scans(const st_field *f, int l) {
  size_t rows = f->hg.row_offset[l + 1] - f->hg.row_offset[l];
  return f->list_count[l] == ST_LIST_SCAN || f->list_count[l] * 8 > rows;
}

/* Visits the touched rows of level l (see level_scans). */
#define FOR_TOUCHED_ROWS(f, l, r, BODY)                                            \
  do {                                                                             \
    size_t lo_ = (f)->hg.row_offset[l], hi_ = (f)->hg.row_offset[(l) + 1];         \
    if (level_scans((f), (l))) {                                                   \
      for (size_t r = lo_; r < hi_; r++)                                           \
        if ((f)->touched[r]) BODY                                                  \
    } else {                                                                       \
      const uint32_t *list_ = (f)->list + lo_;                                     \
      for (size_t k_ = 0; k_ < (f)->list_count[l]; k_++) {                         \
        size_t r = list_[k_];                                                      \
        BODY                                                                       \
      }                                                                            \
    }                                                                              \
  } while (0)

void st_field_adam_reset(st_field *f) {
  for (int g = 0; g < ST_NGROUPS; g++) {
    memset(f->m[g], 0, sizeof(float) * f->count[g]);
    memset(f->v[g], 0, sizeof(float) * f->count[g]);
  }
  f->step = 0;
}

void st_field_zero_grad(st_field *f) {
  for (int g = 1; g < ST_NGROUPS; g++) memset(f->g[g], 0, sizeof(float) * f->count[g]);
  const int F = f->hg.n_features;
#pragma omp parallel for schedule(dynamic, 1)
  for (int l = 0; l < f->hg.n_levels; l++) {
    FOR_TOUCHED_ROWS(f, l, r, {
      memset(f->g[0] + r * F, 0, sizeof(float) * F);
      f->touched[r] = 0;
    });
    f->list_count[l] = 0;
  }
}

/* Sum of squares of g[0, n) in double with 8 running sums in a fixed order
 * (the result does not depend on the SIMD level or the thread count).  Eight
 * independent chains instead of one: a single double add chain costs its
 * 4-cycle latency per element, 12 M elements ~13 ms. */
static double sq_sum(const float *g, size_t n) {
  double a[8] = {0};
  size_t k = 0;
  for (; k + 8 <= n; k += 8)
    for (int j = 0; j < 8; j++) a[j] += (double)g[k + (size_t)j] * g[k + (size_t)j];
  for (int j = 0; k < n; k++, j++) a[j] += (double)g[k] * g[k];
  return ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
}

/* Sum of squares in double, in a fixed order; *finite = 0 on NaN/Inf (a NaN
 * or Inf gradient makes its square and the sum NaN/Inf: a float squared
 * stays below 1.2e77, no finite gradient overflows the double sum). */
static double grad_sq(const st_field *f, int *finite) {
  double per_level[ST_HG_MAX_LEVELS] = {0};
  int bad[ST_HG_MAX_LEVELS] = {0};
  const int F = f->hg.n_features;
#pragma omp parallel for schedule(dynamic, 1)
  for (int l = 0; l < f->hg.n_levels; l++) {
    size_t lo = f->hg.row_offset[l], hi = f->hg.row_offset[l + 1];
    double s = 0.0;
    if (level_scans(f, l)) {
      /* Most rows touched: sum the whole level, branch-free.  Only the
       * backward scatter writes the table's gradient and it flags every row
       * it writes, so an untouched row's gradient is 0 and adds nothing.
       * The per-row flag test this replaces mispredicted on the ~40% of
       * untouched rows scattered at random, and took 3x the Adam update
       * itself (docs/benchmarks.md, "Roofline", session 28). */
      s = sq_sum(f->g[0] + lo * (size_t)F, (hi - lo) * (size_t)F);
    } else {
      FOR_TOUCHED_ROWS(f, l, r, {
        const float *g = f->g[0] + r * F;
        for (int j = 0; j < F; j++) s += (double)g[j] * g[j];
      });
    }
    per_level[l] = s;
    bad[l] = !isfinite(s);
  }
  double s = 0.0;
  int ok = 1;
  for (int l = 0; l < f->hg.n_levels; l++) {
    s += per_level[l];
    ok &= !bad[l];
  }
  for (int g = 1; g < ST_NGROUPS; g++) {
    double sg = 0.0;
    for (size_t k = 0; k < f->count[g]; k++) sg += (double)f->g[g][k] * f->g[g][k];
    ok &= isfinite(sg) != 0;
    s += sg;
  }
  if (finite) *finite = ok && isfinite(s);
  return s;
}

double st_field_grad_norm(const st_field *f) { return sqrt(grad_sq(f, NULL)); }

static inline void adam_update(float *p, float *m, float *v, float g, float b1, float b2, float lr_t, float eps_t) {
  float mm = b1 * *m + (1.0f - b1) * g;
  float vv = b2 * *v + (1.0f - b2) * g * g;
  *m = mm;
  *v = vv;
  *p -= lr_t * mm / (sqrtf(vv) + eps_t);
}

/* Adam over the rows [lo, hi) of one hash-grid level in scan mode: only
 * rows whose flag is set move (instant-ngp's sparse update: an untouched
 * row keeps its moments and parameters), and every gradient of the range is
 * left 0 (untouched rows' gradients are 0 already).  The scalar reference;
 * the AVX-512 twin below does the same arithmetic 16 floats at a time. */
static void adam_scan_scalar(int F, size_t lo, size_t hi, float *p, float *m, float *v, float *g,
                             const uint8_t *touched, float scale, float b1, float b2, float lr_t, float eps_t) {
  for (size_t r = lo; r < hi; r++)
    if (touched[r])
      for (int j = 0; j < F; j++) {
        size_t k = r * (size_t)F + (size_t)j;
        adam_update(p + k, m + k, v + k, g[k] * scale, b1, b2, lr_t, eps_t);
        g[k] = 0.0f;
      }
}

#if defined(__x86_64__)
/* 2 features a row: 8 rows = 16 floats a step, the flags of the 8 rows
 * spread to a 16-lane mask (bits 2i and 2i+1 for row i).  Same operations
 * in the same order as adam_update, no FMA contraction (separate mul/add
 * intrinsics, fp-contract off), so the result matches the scalar path. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
__attribute__((target("avx512f,avx512bw,avx512vl"))) static void adam_scan_avx512_f2(
    size_t lo, size_t hi, float *p, float *m, float *v, float *g, const uint8_t *touched, float scale, float b1,
    float b2, float lr_t, float eps_t) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
  const __m512 vb1 = _mm512_set1_ps(b1), vb2 = _mm512_set1_ps(b2), va1 = _mm512_set1_ps(1.0f - b1);
  const __m512 va2 = _mm512_set1_ps(1.0f - b2), vlr = _mm512_set1_ps(lr_t), veps = _mm512_set1_ps(eps_t);
  const __m512 vsc = _mm512_set1_ps(scale), zero = _mm512_setzero_ps();
  size_t r = lo;
  for (; r + 8 <= hi; r += 8) {
    __m128i t8 = _mm_loadl_epi64((const __m128i *)(touched + r));
    __mmask16 rows = (__mmask16)(_mm_test_epi8_mask(t8, t8) & 0xff);
    size_t k = 2 * r;
    if (!rows) continue; /* nothing to move; the gradients are 0 already */
    /* bit i -> bits 2i, 2i+1 */
    uint32_t x = rows;
    x = (x | (x << 4)) & 0x0f0fu;
    x = (x | (x << 2)) & 0x3333u;
    x = (x | (x << 1)) & 0x5555u;
    __mmask16 km = (__mmask16)(x | (x << 1));
    __m512 gs = _mm512_mul_ps(_mm512_loadu_ps(g + k), vsc);
    __m512 mm = _mm512_add_ps(_mm512_mul_ps(vb1, _mm512_loadu_ps(m + k)), _mm512_mul_ps(va1, gs));
    __m512 vv = _mm512_add_ps(_mm512_mul_ps(vb2, _mm512_loadu_ps(v + k)), _mm512_mul_ps(_mm512_mul_ps(va2, gs), gs));
    __m512 step = _mm512_div_ps(_mm512_mul_ps(vlr, mm), _mm512_add_ps(_mm512_sqrt_ps(vv), veps));
    _mm512_mask_storeu_ps(m + k, km, mm);
    _mm512_mask_storeu_ps(v + k, km, vv);
    _mm512_mask_storeu_ps(p + k, km, _mm512_sub_ps(_mm512_loadu_ps(p + k), step));
    _mm512_storeu_ps(g + k, zero);
  }
  adam_scan_scalar(2, r, hi, p, m, v, g, touched, scale, b1, b2, lr_t, eps_t);
}
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
#endif

static void adam_scan(st_simd_level simd, int F, size_t lo, size_t hi, float *p, float *m, float *v, float *g,
                      const uint8_t *touched, float scale, float b1, float b2, float lr_t, float eps_t) {
#if defined(__x86_64__)
  if (simd >= ST_SIMD_AVX512 && F == 2) {
    adam_scan_avx512_f2(lo, hi, p, m, v, g, touched, scale, b1, b2, lr_t, eps_t);
    return;
  }
#endif
  adam_scan_scalar(F, lo, hi, p, m, v, g, touched, scale, b1, b2, lr_t, eps_t);
}

int st_field_adam_step(st_field *f, const st_adam_config *c) {
  int finite = 1;
  double sq = grad_sq(f, &finite);
  if (!finite) {
    st_field_zero_grad(f);
    return st_error_set(ST_ERR_NUMERIC, "adam step %llu: gradient has NaN/Inf; step skipped",
                        (unsigned long long)(f->step + 1));
  }
  double norm = sqrt(sq);
  float scale = (c->clip_norm > 0 && norm > c->clip_norm) ? (float)(c->clip_norm / norm) : 1.0f;
  f->step++;
  /* bias correction folded into the step size: p -= lr sqrt(1-b2^t)/(1-b1^t) m/(sqrt v + eps sqrt(1-b2^t)) */
  double bc1 = 1.0 - pow((double)c->beta1, (double)f->step), bc2 = 1.0 - pow((double)c->beta2, (double)f->step);
  float lr_t = (float)(c->lr * sqrt(bc2) / bc1), eps_t = (float)(c->eps * sqrt(bc2));
  float b1 = c->beta1, b2 = c->beta2, wd = c->weight_decay_mlp;
  /* The MLPs densely, layer by layer (their layers tile groups 1-3).  The
   * decay (an L2 term in the gradient) acts on the object MLPs' weight
   * matrices only.  Their biases hold levels the model needs away from 0
   * (the density head's bias is the log density of what the features do not
   * explain), and the medium network's biases are the water's coefficients:
   * decayed, both drift (reef-b-eq7, 4000 iterations, every
   * MLP parameter decayed at 1e-5: open water resolved as water on 71% of
   * its pixels against 97%, beta_B 2-4x further off; docs/training.md,
   * session 21). */
  for (int l = 0; l < f->n_layers + 2; l++) {
    const st_layer_desc *L = l < f->n_layers ? &f->layer[l] : l == f->n_layers ? &f->med_hidden : &f->med_head;
    float *p = f->p[L->group], *gr = f->g[L->group], *m = f->m[L->group], *v = f->v[L->group];
    const size_t w_end = L->w + (size_t)L->O * L->I, b_end = L->b + (size_t)L->O;
    const float lwd = l < f->n_layers ? wd : 0.0f;
    /* A held medium keeps its moments as well as its weights: with only a
     * zero gradient, Adam's momentum would still carry it on for ~10 steps. */
    if (l >= f->n_layers && c->medium_lr_scale == 0.0f) continue;
    const float llr = l < f->n_layers ? lr_t : lr_t * c->medium_lr_scale;
    for (size_t k = L->w; k < w_end; k++) adam_update(p + k, m + k, v + k, gr[k] * scale + lwd * p[k], b1, b2, llr, eps_t);
    for (size_t k = L->b; k < b_end; k++) adam_update(p + k, m + k, v + k, gr[k] * scale, b1, b2, llr, eps_t);
  }
  const int F = f->hg.n_features;
#pragma omp parallel for schedule(dynamic, 1)
  for (int l = 0; l < f->hg.n_levels; l++) {
    size_t lo = f->hg.row_offset[l], hi = f->hg.row_offset[l + 1];
    if (level_scans(f, l)) {
      /* most rows touched (the fine levels): a branch-free pass over the
       * level, vectorised, then the flags cleared at once */
      adam_scan(f->simd, F, lo, hi, f->p[0], f->m[0], f->v[0], f->g[0], f->touched, scale, b1, b2, lr_t, eps_t);
      memset(f->touched + lo, 0, hi - lo);
      f->list_count[l] = 0;
      continue;
    }
    /* update and clear in one pass over the listed rows */
    FOR_TOUCHED_ROWS(f, l, r, {
      size_t base = r * F;
      for (int j = 0; j < F; j++) {
        adam_update(f->p[0] + base + j, f->m[0] + base + j, f->v[0] + base + j, f->g[0][base + j] * scale, b1, b2, lr_t,
                    eps_t);
        f->g[0][base + j] = 0.0f;
      }
      f->touched[r] = 0;
    });
    f->list_count[l] = 0;
  }
  for (int g = 1; g < ST_NGROUPS; g++) memset(f->g[g], 0, sizeof(float) * f->count[g]);
  if (f->med_iso) medium_zero_direction(f);
  return ST_OK;
}
