/* The object field and the medium network.
 *
 * Gradients are checked three ways: (1) a double-precision reference of the
 * whole network, built from the library's double kernels (hash corners,
 * layers, activations, SH), against double central differences to ~1e-6;
 * (2) the production float forward/backward (every SIMD level) against that
 * reference to float tolerance; (3) the production backward against float
 * central differences of the production forward (~1e-2).  Plus Adam, clipping,
 * NaN handling, checkpoints, determinism, contraction, and a printed
 * samples/s figure at batch 65536. */
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <omp.h>

#include "core/st_cpu.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_field_priv.h"
#include "field/st_mlp.h"
#include "field/st_sh.h"
#include "tests/st_test.h"

/* > 0: small_config's dir_sh_degree (the medium's direction encoding) */
static int test_sh_degree = 0;
/* 1: small_config's medium also sees the ray origin, in a frame whose
 * clamp some of the batch's origins pass (make_batch) */
static int test_medium_origin = 0;
#define TEST_ORIGIN_CX 0.1f
#define TEST_ORIGIN_CY (-0.2f)
#define TEST_ORIGIN_CZ 0.3f
#define TEST_ORIGIN_SCALE 2.5f

static void small_config(st_field_config *c, int view_dependent) {
  st_field_config_default(c);
  c->n_levels = 4;
  c->n_features = 2;
  c->log2_table_size = 10; /* levels 4, 8 dense; 16, 32 hashed */
  c->base_resolution = 4;
  c->max_resolution = 32;
  c->density_hidden = 16;
  c->geo_features = 7;
  c->color_hidden = 12;
  c->color_layers = 2;
  c->view_dependent = view_dependent;
  c->medium_hidden = 10;
  c->seed = 42;
  if (test_sh_degree) c->dir_sh_degree = test_sh_degree;
  if (test_medium_origin) {
    c->medium_origin = 1;
    c->medium_origin_center[0] = TEST_ORIGIN_CX, c->medium_origin_center[1] = TEST_ORIGIN_CY;
    c->medium_origin_center[2] = TEST_ORIGIN_CZ, c->medium_origin_scale = TEST_ORIGIN_SCALE;
  }
}

/* Well-conditioned parameters for gradient checks: table entries O(1) (the
 * 1e-4 init makes the table gradient's effect vanish), MLP weights as created. */
static void condition_params(st_field *f, uint64_t seed) {
  st_rng r;
  st_rng_seed(&r, seed, 77);
  float *t = st_field_params(f, 0);
  for (size_t k = 0; k < st_field_param_count(f, 0); k++) t[k] = st_rng_f32(&r) - 0.5f;
  for (int g = 1; g < 4; g++) {
    float *p = st_field_params(f, g);
    for (size_t k = 0; k < st_field_param_count(f, g); k++) p[k] += 0.1f * (st_rng_f32(&r) - 0.5f);
  }
}

/* ---------------------------------------------------------------- double reference */

typedef struct {
  double *P[4], *G[4];
} ref_params;

static void ref_init(ref_params *R, st_field *f) {
  for (int g = 0; g < 4; g++) {
    size_t n = st_field_param_count(f, g);
    R->P[g] = malloc(sizeof(double) * (n ? n : 1));
    R->G[g] = calloc(n ? n : 1, sizeof(double));
    for (size_t k = 0; k < n; k++) R->P[g][k] = st_field_params(f, g)[k];
  }
}
static void ref_free(ref_params *R) {
  for (int g = 0; g < 4; g++) {
    free(R->P[g]);
    free(R->G[g]);
  }
}

#define MAXD 128

/* One sample through the object field in double; if dsig/drgb are given,
 * accumulates the parameter gradients into R->G. */
static void ref_object(const st_field *f, ref_params *R, double x, double y, double z, double dx, double dy, double dz,
                       double *sigma, double rgb[3], const double *dsig, const double *drgb) {
  const st_field_config *c = st_field_get_config(f);
  const st_hashgrid *hg = &f->hg;
  const int F = c->n_features, E = f->enc_dim, H = c->density_hidden, D = f->dens_out, G = c->geo_features;
  const int CH = c->color_hidden, CL = c->color_layers;
  double enc[MAXD], h1[MAXD], dout[MAXD], cin[MAXD], hc[8][MAXD], raw[3];
  uint32_t rows[32][8];
  double w[32][8];
  for (int l = 0; l < c->n_levels; l++) {
    st_hashgrid_corners_f64(hg, l, x, y, z, rows[l], w[l]);
    for (int q = 0; q < F; q++) {
      double s = 0;
      for (int k = 0; k < 8; k++) s += w[l][k] * R->P[0][(size_t)rows[l][k] * F + q];
      enc[l * F + q] = s * hg->level_weight[l];
    }
  }
  const st_layer_desc *L = f->layer;
  st_layer_fwd_f64(H, E, R->P[1] + L[0].w, R->P[1] + L[0].b, enc, 1, h1, 1, 1);
  for (int k = 0; k < H; k++) h1[k] = h1[k] > 0 ? h1[k] : 0;
  st_layer_fwd_f64(D, H, R->P[1] + L[1].w, R->P[1] + L[1].b, h1, 1, dout, 1, 1);
  *sigma = st_trunc_exp(dout[0]);
  for (int k = 0; k < G; k++) cin[k] = dout[1 + k];
  if (c->view_dependent) st_sh_eval_f64(c->dir_sh_degree, dx, dy, dz, cin + G);
  const double *in = cin;
  for (int k = 0; k < CL; k++) {
    st_layer_fwd_f64(CH, L[2 + k].I, R->P[2] + L[2 + k].w, R->P[2] + L[2 + k].b, in, 1, hc[k], 1, 1);
    for (int j = 0; j < CH; j++) hc[k][j] = hc[k][j] > 0 ? hc[k][j] : 0;
    in = hc[k];
  }
  st_layer_fwd_f64(3, CH, R->P[2] + L[2 + CL].w, R->P[2] + L[2 + CL].b, in, 1, raw, 1, 1);
  for (int k = 0; k < 3; k++) rgb[k] = st_sigmoid(raw[k]);
  if (!dsig) return;
  double da[MAXD], db[MAXD];
  for (int k = 0; k < 3; k++) da[k] = drgb[k] * rgb[k] * (1 - rgb[k]);
  for (int k = CL; k >= 0; k--) {
    const st_layer_desc *Lk = &L[2 + k];
    const double *inp = k > 0 ? hc[k - 1] : cin;
    st_layer_bwd_f64(Lk->O, Lk->I, R->P[2] + Lk->w, da, 1, inp, 1, 1, R->G[2] + Lk->w, R->G[2] + Lk->b, db);
    if (k > 0)
      for (int j = 0; j < Lk->I; j++) db[j] = inp[j] > 0 ? db[j] : 0;
    memcpy(da, db, sizeof(double) * Lk->I);
  }
  double dd[MAXD];
  dd[0] = *dsig * st_trunc_exp_grad(dout[0]);
  for (int k = 0; k < G; k++) dd[1 + k] = da[k];
  double dh[MAXD], de[MAXD];
  st_layer_bwd_f64(D, H, R->P[1] + L[1].w, dd, 1, h1, 1, 1, R->G[1] + L[1].w, R->G[1] + L[1].b, dh);
  for (int k = 0; k < H; k++) dh[k] = h1[k] > 0 ? dh[k] : 0;
  st_layer_bwd_f64(H, E, R->P[1] + L[0].w, dh, 1, enc, 1, 1, R->G[1] + L[0].w, R->G[1] + L[0].b, de);
  for (int l = 0; l < c->n_levels; l++)
    for (int k = 0; k < 8; k++)
      for (int q = 0; q < F; q++)
        R->G[0][(size_t)rows[l][k] * F + q] += hg->level_weight[l] * w[l][k] * de[l * F + q];
}

/* Medium network for one ray in double, kind as configured. */
static void ref_medium(const st_field *f, ref_params *R, double ox, double oy, double oz, double dx, double dy,
                       double dz, double med[9], const double *dmed) {
  const st_field_config *c = st_field_get_config(f);
  const int S = f->sh_dim, I = f->med_in, M = c->medium_hidden, kind = c->medium_kind;
  double sh[16 + 3], zz[MAXD], a[MAXD], raw[9];
  st_sh_eval_f64(c->dir_sh_degree, dx, dy, dz, sh);
  if (c->medium_origin) {
    /* the origin's features, clamped at +-3 training-camera spreads */
    const double o[3] = {ox, oy, oz};
    CHECK(I == S + 3);
    for (int k = 0; k < 3; k++)
      sh[S + k] = fmin(3.0, fmax(-3.0, (o[k] - c->medium_origin_center[k]) * c->medium_origin_scale));
  } else {
    CHECK(I == S);
  }
  st_layer_fwd_f64(M, I, R->P[3] + f->med_hidden.w, R->P[3] + f->med_hidden.b, sh, 1, zz, 1, 1);
  for (int k = 0; k < M; k++) a[k] = st_softplus(zz[k]);
  st_layer_fwd_f64(9, M, R->P[3] + f->med_head.w, R->P[3] + f->med_head.b, a, 1, raw, 1, 1);
  for (int ch = 0; ch < 3; ch++) {
    med[ch] = st_sigmoid(raw[ch]);
    int bi = kind == 1 ? 3 : 3 + ch, ai = kind == 6 ? 6 + ch : bi;
    med[3 + ch] = st_softplus(raw[bi]);
    med[6 + ch] = st_softplus(raw[ai]);
  }
  if (!dmed) return;
  double dr[9] = {0}, da[MAXD];
  for (int ch = 0; ch < 3; ch++) {
    dr[ch] = dmed[ch] * med[ch] * (1 - med[ch]);
    int bi = kind == 1 ? 3 : 3 + ch, ai = kind == 6 ? 6 + ch : bi;
    dr[bi] += dmed[3 + ch] * st_sigmoid(raw[bi]);
    dr[ai] += dmed[6 + ch] * st_sigmoid(raw[ai]);
  }
  st_layer_bwd_f64(9, M, R->P[3] + f->med_head.w, dr, 1, a, 1, 1, R->G[3] + f->med_head.w, R->G[3] + f->med_head.b, da);
  for (int k = 0; k < M; k++) da[k] *= st_sigmoid(zz[k]);
  st_layer_bwd_f64(M, I, R->P[3] + f->med_hidden.w, da, 1, sh, 1, 1, R->G[3] + f->med_hidden.w,
                   R->G[3] + f->med_hidden.b, NULL);
}

/* ---------------------------------------------------------------- batch fixtures */

enum { NB = 96, NR = 40 };
typedef struct {
  float x[NB], y[NB], z[NB], dx[NB], dy[NB], dz[NB];
  float ws[NB], wr[NB], wg[NB], wb[NB]; /* loss weights: L = sum ws sigma + wr r + wg g + wb b */
  float rdx[NR], rdy[NR], rdz[NR], wm[9 * NR];
  float rox[NR], roy[NR], roz[NR]; /* ray origins (read with medium_origin) */
} batch;

static void make_batch(batch *B, uint64_t seed) {
  st_rng r;
  st_rng_seed(&r, seed, 5);
  for (int k = 0; k < NB; k++) {
    B->x[k] = st_rng_f32(&r);
    B->y[k] = st_rng_f32(&r);
    B->z[k] = st_rng_f32(&r);
    double v[3] = {st_rng_normal(&r), st_rng_normal(&r), st_rng_normal(&r)};
    double n = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    B->dx[k] = (float)(v[0] / n);
    B->dy[k] = (float)(v[1] / n);
    B->dz[k] = (float)(v[2] / n);
    B->ws[k] = 0.3f * (st_rng_f32(&r) - 0.5f);
    B->wr[k] = st_rng_f32(&r) - 0.5f;
    B->wg[k] = st_rng_f32(&r) - 0.5f;
    B->wb[k] = st_rng_f32(&r) - 0.5f;
  }
  for (int k = 0; k < NR; k++) {
    double v[3] = {st_rng_normal(&r), st_rng_normal(&r), st_rng_normal(&r)};
    double n = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    B->rdx[k] = (float)(v[0] / n);
    B->rdy[k] = (float)(v[1] / n);
    B->rdz[k] = (float)(v[2] / n);
  }
  for (int k = 0; k < 9 * NR; k++) B->wm[k] = st_rng_f32(&r) - 0.5f;
  /* origins about the test frame's centre, 1.5 of its spreads each way:
   * a few features beyond the clamp of 3, and one ray far outside it */
  for (int k = 0; k < NR; k++) {
    B->rox[k] = TEST_ORIGIN_CX + 0.6f * (float)st_rng_normal(&r);
    B->roy[k] = TEST_ORIGIN_CY + 0.6f * (float)st_rng_normal(&r);
    B->roz[k] = TEST_ORIGIN_CZ + 0.6f * (float)st_rng_normal(&r);
  }
  B->roz[NR - 1] = TEST_ORIGIN_CZ + 4.0f;
}

static double ref_loss(const st_field *f, ref_params *R, const batch *B) {
  double L = 0, s, rgb[3], med[9];
  for (int k = 0; k < NB; k++) {
    ref_object(f, R, B->x[k], B->y[k], B->z[k], B->dx[k], B->dy[k], B->dz[k], &s, rgb, NULL, NULL);
    L += B->ws[k] * s + B->wr[k] * rgb[0] + B->wg[k] * rgb[1] + B->wb[k] * rgb[2];
  }
  if (st_field_get_config(f)->medium_kind)
    for (int k = 0; k < NR; k++) {
      ref_medium(f, R, B->rox[k], B->roy[k], B->roz[k], B->rdx[k], B->rdy[k], B->rdz[k], med, NULL);
      for (int c = 0; c < 9; c++) L += B->wm[c * NR + k] * med[c];
    }
  return L;
}

static void ref_grad(const st_field *f, ref_params *R, const batch *B) {
  double s, rgb[3], med[9], dmed[9];
  for (int k = 0; k < NB; k++) {
    double ds = B->ws[k], dc[3] = {B->wr[k], B->wg[k], B->wb[k]};
    ref_object(f, R, B->x[k], B->y[k], B->z[k], B->dx[k], B->dy[k], B->dz[k], &s, rgb, &ds, dc);
  }
  if (st_field_get_config(f)->medium_kind)
    for (int k = 0; k < NR; k++) {
      for (int c = 0; c < 9; c++) dmed[c] = B->wm[c * NR + k];
      ref_medium(f, R, B->rox[k], B->roy[k], B->roz[k], B->rdx[k], B->rdy[k], B->rdz[k], med, dmed);
    }
}

/* Production forward loss (double sum of float outputs) and backward. */
static double prod_loss(st_field *f, st_field_ws *ws, const batch *B, int backward) {
  float sg[NB], r[NB], g[NB], b[NB], med[9 * NR];
  CHECK_OK(st_field_forward(f, ws, NB, B->x, B->y, B->z, B->dx, B->dy, B->dz, sg, r, g, b));
  CHECK_OK(st_medium_forward(f, ws, NR, B->rox, B->roy, B->roz, B->rdx, B->rdy, B->rdz, med));
  double L = 0;
  for (int k = 0; k < NB; k++) L += (double)B->ws[k] * sg[k] + (double)B->wr[k] * r[k] + (double)B->wg[k] * g[k] + (double)B->wb[k] * b[k];
  for (int k = 0; k < 9 * NR; k++) L += (double)B->wm[k] * med[k];
  if (backward) {
    CHECK_OK(st_field_backward(f, ws, NB, B->ws, B->wr, B->wg, B->wb));
    CHECK_OK(st_medium_backward(f, ws, NR, B->wm));
  }
  return L;
}

/* >= 0: the checks below run with the hash grid's levels weighted by a
 * coarse-to-fine schedule at this progress (1.5 levels on at the start: at
 * 0.5 the 4 levels weigh 1, 1, 0.75, 0) */
static double c2f_progress = -1;
static void apply_c2f(st_field *f) {
  if (c2f_progress >= 0) st_field_set_coarse_to_fine(f, 1.5, c2f_progress);
}

/* (1) the double reference against double central differences */
static void check_reference_fd(int view_dependent, int kind) {
  st_field_config c;
  small_config(&c, view_dependent);
  c.medium_kind = kind;
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  condition_params(f, 3);
  apply_c2f(f);
  batch B;
  make_batch(&B, 11);
  ref_params R;
  ref_init(&R, f);
  ref_grad(f, &R, &B);
  const double h = 1e-6;
  double worst = 0;
  int n = 0;
  for (int g = 0; g < 4; g++) {
    size_t cnt = st_field_param_count(f, g);
    size_t stride = cnt / 40 + 1;
    for (size_t k = (size_t)g; k < cnt; k += stride) {
      if (g == 0 && R.G[0][k] == 0) continue; /* row no sample touches */
      double keep = R.P[g][k];
      R.P[g][k] = keep + h;
      double lp = ref_loss(f, &R, &B);
      R.P[g][k] = keep - h;
      double lm = ref_loss(f, &R, &B);
      R.P[g][k] = keep;
      double fd = (lp - lm) / (2 * h);
      double e = fabs(fd - R.G[g][k]) / (fabs(fd) + 1e-3);
      worst = fmax(worst, e);
      CHECK_MSG(fabs(fd - R.G[g][k]) <= 1e-6 * fabs(fd) + 1e-8, "vd %d kind %d group %d [%zu]: fd %.12g ref %.12g",
                view_dependent, kind, g, k, fd, R.G[g][k]);
      n++;
    }
  }
  printf("  double reference (view dep %d, medium %d) vs double central differences: %d params, max rel err %.3g\n",
         view_dependent, kind, n, worst);
  CHECK(n > 100);
  ref_free(&R);
  st_field_free(f);
}

ST_TEST(reference_gradients_double_fd) {
  check_reference_fd(0, 6);
  check_reference_fd(1, 3);
  check_reference_fd(0, 1);
}

/* (2) production float (every SIMD level) against the double reference */
static void check_production_vs_reference(int view_dependent, int kind) {
  st_field_config c;
  small_config(&c, view_dependent);
  c.medium_kind = kind;
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  condition_params(f, 4);
  apply_c2f(f);
  batch B;
  make_batch(&B, 12);
  ref_params R;
  ref_init(&R, f);
  ref_grad(f, &R, &B);
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  for (int lvl = 0; lvl <= (int)st_cpu_simd_hw(); lvl++) {
    f->simd = (st_simd_level)lvl;
    st_field_zero_grad(f);
    float sg[NB], r[NB], g[NB], b[NB], med[9 * NR];
    CHECK_OK(st_field_forward(f, ws, NB, B.x, B.y, B.z, B.dx, B.dy, B.dz, sg, r, g, b));
    CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
    double fw = 0;
    for (int k = 0; k < NB; k++) {
      double s, rgb[3];
      ref_object(f, &R, B.x[k], B.y[k], B.z[k], B.dx[k], B.dy[k], B.dz[k], &s, rgb, NULL, NULL);
      fw = fmax(fw, fabs(sg[k] - s) / s);
      fw = fmax(fw, fmax(fabs(r[k] - rgb[0]), fmax(fabs(g[k] - rgb[1]), fabs(b[k] - rgb[2]))));
    }
    for (int k = 0; k < NR; k++) {
      double m[9];
      ref_medium(f, &R, B.rox[k], B.roy[k], B.roz[k], B.rdx[k], B.rdy[k], B.rdz[k], m, NULL);
      for (int ch = 0; ch < 9; ch++) fw = fmax(fw, fabs(med[ch * NR + k] - m[ch]) / fmax(1.0, fabs(m[ch])));
    }
    CHECK_OK(st_field_backward(f, ws, NB, B.ws, B.wr, B.wg, B.wb));
    CHECK_OK(st_medium_backward(f, ws, NR, B.wm));
    double bw = 0;
    for (int gr = 0; gr < 4; gr++) {
      double gmax = 0;
      size_t cnt = st_field_param_count(f, gr);
      for (size_t k = 0; k < cnt; k++) gmax = fmax(gmax, fabs(R.G[gr][k]));
      for (size_t k = 0; k < cnt; k++) {
        double e = fabs(st_field_grads(f, gr)[k] - R.G[gr][k]) / (fabs(R.G[gr][k]) + 1e-3 * gmax + 1e-30);
        bw = fmax(bw, e);
        CHECK_MSG(e < 1e-3, "%s vd %d kind %d group %d [%zu]: prod %.8g ref %.8g", st_simd_name(lvl), view_dependent,
                  kind, gr, k, st_field_grads(f, gr)[k], R.G[gr][k]);
      }
    }
    printf("  production %s (view dep %d, medium %d) vs double reference: forward max rel %.3g, gradient max rel %.3g\n",
           st_simd_name(lvl), view_dependent, kind, fw, bw);
    CHECK(fw < 1e-5);
  }
  st_field_ws_free(ws);
  ref_free(&R);
  st_field_free(f);
}

ST_TEST(production_matches_double_reference) {
  check_production_vs_reference(0, 6);
  check_production_vs_reference(1, 6);
  check_production_vs_reference(0, 3);
  check_production_vs_reference(1, 1);
}

/* A small full-medium field with conditioned parameters, its workspace and
 * batch 13 (the float checks' fixture). */
static void open_conditioned(st_field **f, st_field_ws **ws, batch *B, int view_dependent) {
  st_field_config c;
  small_config(&c, view_dependent);
  CHECK_OK(st_field_create(f, &c));
  condition_params(*f, 5);
  make_batch(B, 13);
  CHECK_OK(st_field_ws_create(ws, *f, NB, NR));
}

/* train --direction_sh_degree 1: one SH coefficient (the constant Y00), so
 * the medium network gives the same water in every direction, exactly; its
 * gradients still check against the reference and central differences */
ST_TEST(medium_sh_degree_1_is_isotropic) {
  test_sh_degree = 1;
  st_field *f;
  st_field_ws *ws;
  batch B;
  open_conditioned(&f, &ws, &B, 0);
  float med[9 * NR];
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  double spread = 0;
  for (int ch = 0; ch < 9; ch++)
    for (int k = 1; k < NR; k++) spread = fmax(spread, fabs(med[ch * NR + k] - med[ch * NR]) / fabs(med[ch * NR]));
  printf("  medium, SH degree 1: max relative spread over %d directions %.3g\n", NR, spread);
  CHECK_MSG(spread <= 1e-6, "degree-1 medium varies by %.3g over directions", spread);
  st_field_ws_free(ws);
  st_field_free(f);
  check_reference_fd(0, 6);
  check_production_vs_reference(1, 6);
  test_sh_degree = 0;
}

/* The auto rule's isotropic switch: the direction's SH features beyond the
 * constant folded into the hidden bias at their mean, their weights 0 and
 * held there by Adam, the medium then one water for every direction; a
 * checkpoint keeps it (derived from the zero weights on load). */
static double medium_spread(st_field *f, st_field_ws *ws, const batch *B) {
  float med[9 * NR];
  CHECK_OK(st_medium_forward(f, ws, NR, B->rox, B->roy, B->roz, B->rdx, B->rdy, B->rdz, med));
  double spread = 0;
  for (int ch = 0; ch < 9; ch++)
    for (int k = 1; k < NR; k++) spread = fmax(spread, fabs(med[ch * NR + k] - med[ch * NR]) / fabs(med[ch * NR]));
  return spread;
}

/* f through a checkpoint in the test's folder `name`: the loaded field */
static st_field *save_and_load(const st_field *f, const char *name) {
  const char *dir = st_test_tmpdir(name);
  char path[512];
  snprintf(path, sizeof path, "%s/field.ckpt", dir);
  CHECK_OK(st_field_save(f, path, NULL, 0));
  st_field *g = NULL;
  CHECK_OK(st_field_load(&g, path, NULL, NULL));
  return g;
}

ST_TEST(medium_set_isotropic_folds_and_holds) {
  st_field *f;
  st_field_ws *ws;
  batch B;
  open_conditioned(&f, &ws, &B, 0);
  const int S = f->sh_dim, M = f->cfg.medium_hidden;
  CHECK(S == 16 && !st_field_medium_isotropic(f) && !st_field_medium_weights_isotropic(f));
  double before = medium_spread(f, ws, &B);
  CHECK_MSG(before > 1e-3, "the conditioned medium should vary with the direction (%.3g)", before);
  /* expected bias: b0 + W0[:, 1:] mean_k sh_k(d) over the batch's directions */
  double mean[16] = {0}, d[16];
  for (int k = 0; k < NR; k++) {
    st_sh_eval_f64(f->cfg.dir_sh_degree, B.rdx[k], B.rdy[k], B.rdz[k], d);
    for (int j = 0; j < S; j++) mean[j] += d[j] / NR;
  }
  const float *W0 = f->p[3] + f->med_hidden.w, *b0 = f->p[3] + f->med_hidden.b;
  double want[64], col0[64];
  CHECK(M <= 64);
  for (int h = 0; h < M; h++) {
    want[h] = b0[h], col0[h] = W0[(size_t)h * S];
    for (int j = 1; j < S; j++) want[h] += (double)W0[(size_t)h * S + j] * mean[j];
  }
  CHECK_OK(st_field_set_medium_isotropic(f, NR, B.rdx, B.rdy, B.rdz));
  CHECK(st_field_medium_isotropic(f) && st_field_medium_weights_isotropic(f));
  for (int h = 0; h < M; h++) {
    CHECK_CLOSE(b0[h], want[h], 1e-5, 1e-5);
    CHECK(W0[(size_t)h * S] == (float)col0[h]);
  }
  double after = medium_spread(f, ws, &B);
  printf("  isotropic switch: medium spread over %d directions %.3g -> %.3g\n", NR, before, after);
  CHECK(after <= 1e-6);
  /* training steps keep it so */
  st_adam_config ac;
  st_adam_config_default(&ac);
  for (int it = 0; it < 3; it++) {
    prod_loss(f, ws, &B, 1);
    CHECK_OK(st_field_adam_step(f, &ac));
  }
  CHECK(st_field_medium_weights_isotropic(f) && medium_spread(f, ws, &B) <= 1e-6);
  /* and so does a checkpoint */
  st_field *g = save_and_load(f, "field_iso");
  CHECK(st_field_medium_isotropic(g));
  st_field_ws *wg;
  CHECK_OK(st_field_ws_create(&wg, g, NB, NR));
  prod_loss(g, wg, &B, 1);
  CHECK_OK(st_field_adam_step(g, &ac));
  CHECK(st_field_medium_weights_isotropic(g) && medium_spread(g, wg, &B) <= 1e-6);
  st_field_ws_free(wg);
  st_field_free(g);
  st_field_ws_free(ws);
  st_field_free(f);
  /* a directional field's checkpoint loads directional */
  open_conditioned(&f, &ws, &B, 0);
  g = save_and_load(f, "field_iso");
  CHECK(!st_field_medium_isotropic(g));
  st_field_free(g);
  st_field_ws_free(ws);
  st_field_free(f);
}

/* the same two checks with coarse-to-fine level weights (a fractional level
 * and one switched off: its rows get no gradient) */
ST_TEST(coarse_to_fine_gradients) {
  c2f_progress = 0.5;
  st_field_config c;
  small_config(&c, 0);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  apply_c2f(f);
  CHECK(st_field_level_weight(f, 0) == 1.0f && st_field_level_weight(f, 1) == 1.0f);
  CHECK(fabsf(st_field_level_weight(f, 2) - 0.75f) < 1e-6f && st_field_level_weight(f, 3) == 0.0f);
  CHECK(st_field_level_weight(f, 4) == 0.0f && st_field_level_weight(f, -1) == 0.0f);
  st_field_free(f);
  check_reference_fd(0, 6);
  check_production_vs_reference(1, 6);
  check_production_vs_reference(0, 3);
  c2f_progress = -1;
}

/* (3) production backward against float central differences of the production forward */
static void check_float_fd(void) {
  st_field *f;
  st_field_ws *ws;
  batch B;
  open_conditioned(&f, &ws, &B, 1);
  prod_loss(f, ws, &B, 1);
  int n = 0, bad = 0;
  double worst = 0;
  for (int g = 0; g < 4; g++) {
    size_t cnt = st_field_param_count(f, g);
    size_t stride = cnt / 25 + 1;
    for (size_t k = 1; k < cnt; k += stride) {
      float *p = st_field_params(f, g), keep = p[k], an = st_field_grads(f, g)[k];
      if (g == 0 && an == 0) continue;
      const float h = 1e-3f;
      p[k] = keep + h;
      double lp = prod_loss(f, ws, &B, 0);
      p[k] = keep - h;
      double lm = prod_loss(f, ws, &B, 0);
      p[k] = keep;
      double fd = (lp - lm) / (2 * h);
      double e = fabs(fd - an) / (fabs(fd) + 1e-2);
      worst = fmax(worst, e);
      if (!(fabs(fd - an) <= 1e-2 * fabs(fd) + 3e-3)) {
        bad++;
        printf("  outside: group %d [%zu] fd %.6g analytic %.6g\n", g, k, fd, an);
      }
      n++;
    }
  }
  printf("  production float backward vs float central differences: %d params, max rel err %.3g, %d outside 1e-2\n", n,
         worst, bad);
  /* h is small enough that no ReLU kink of these fixed inputs falls inside [p-h, p+h] */
  CHECK(n > 60 && bad == 0);
  st_field_ws_free(ws);
  st_field_free(f);
}

ST_TEST(production_gradients_float_fd) { check_float_fd(); }

/* train --medium_origin 1: the medium also sees where the ray starts (water
 * that differs between cameras).  Its weights' gradients check like the
 * rest; it moves with the origin inside the clamp and not beyond it; the
 * isotropic switch drops the direction, not the origin; a checkpoint keeps
 * the origin frame. */
ST_TEST(medium_origin_gradients_and_clamp) {
  test_medium_origin = 1;
  check_reference_fd(0, 6);
  check_reference_fd(0, 1);
  check_production_vs_reference(0, 6);
  check_production_vs_reference(1, 3);
  check_float_fd();
  st_field *f;
  st_field_ws *ws;
  batch B;
  open_conditioned(&f, &ws, &B, 0);
  CHECK(f->med_in == f->sh_dim + 3);
  float med[9 * NR], moved[9 * NR];
  CHECK(st_medium_forward(f, ws, NR, NULL, NULL, NULL, B.rdx, B.rdy, B.rdz, med) == ST_ERR_ARG);
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  /* every origin 0.2 up (half a spread): each ray whose z feature stays
   * inside the clamp changes; the last, 10 spreads out, does not */
  batch C = B;
  for (int k = 0; k < NR; k++) C.roz[k] += 0.2f;
  CHECK_OK(st_medium_forward(f, ws, NR, C.rox, C.roy, C.roz, C.rdx, C.rdy, C.rdz, moved));
  int inside = 0;
  double least = 1e30;
  for (int k = 0; k < NR; k++) {
    double u0 = (B.roz[k] - TEST_ORIGIN_CZ) * TEST_ORIGIN_SCALE, u1 = (C.roz[k] - TEST_ORIGIN_CZ) * TEST_ORIGIN_SCALE;
    double ch = 0;
    for (int c = 0; c < 9; c++) ch = fmax(ch, fabs(moved[c * NR + k] - med[c * NR + k]) / fabs(med[c * NR + k]));
    if (u0 >= 3.0 && u1 >= 3.0) {
      CHECK_MSG(ch == 0.0, "ray %d beyond the clamp moved by %.3g", k, ch);
    } else if (u1 < 3.0) {
      inside++;
      least = fmin(least, ch);
    }
  }
  printf("  medium origin: %d rays inside the clamp, least change for half a spread %.3g\n", inside, least);
  CHECK(inside > NR / 2 && least > 1e-4);
  /* isotropic: one water for every direction from one origin, still
   * another water from another origin */
  CHECK_OK(st_field_set_medium_isotropic(f, NR, B.rdx, B.rdy, B.rdz));
  CHECK(st_field_medium_isotropic(f) && st_field_medium_weights_isotropic(f));
  C = B;
  for (int k = 0; k < NR; k++) C.rox[k] = B.rox[0], C.roy[k] = B.roy[0], C.roz[k] = B.roz[0];
  double dir_spread = medium_spread(f, ws, &C), org_spread = medium_spread(f, ws, &B);
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  printf("  isotropic with origin: spread over directions %.3g, over origins %.3g\n", dir_spread, org_spread);
  CHECK(dir_spread <= 1e-6 && org_spread > 1e-3);
  /* the checkpoint keeps the frame and the weights: the same medium */
  st_field *g = save_and_load(f, "field_origin");
  const st_field_config *gc = st_field_get_config(g);
  CHECK(gc->medium_origin == 1 && gc->medium_origin_scale == TEST_ORIGIN_SCALE);
  CHECK(gc->medium_origin_center[0] == TEST_ORIGIN_CX && gc->medium_origin_center[1] == TEST_ORIGIN_CY &&
        gc->medium_origin_center[2] == TEST_ORIGIN_CZ);
  CHECK(st_field_medium_isotropic(g));
  st_field_ws *wg;
  CHECK_OK(st_field_ws_create(&wg, g, NB, NR));
  CHECK_OK(st_medium_forward(g, wg, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, moved));
  CHECK(memcmp(med, moved, sizeof med) == 0);
  st_field_ws_free(wg);
  st_field_free(g);
  st_field_ws_free(ws);
  st_field_free(f);
  test_medium_origin = 0;
}

ST_TEST(parameter_counts_and_init) {
  st_field_config c;
  st_field_config_default(&c);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  CHECK(st_field_param_count(f, 1) == (size_t)(64 * 32 + 64 + 16 * 64 + 16));
  CHECK(st_field_param_count(f, 2) == (size_t)(64 * 15 + 64 + 64 * 64 + 64 + 3 * 64 + 3));
  CHECK(st_field_param_count(f, 3) == (size_t)(128 * 16 + 128 + 9 * 128 + 9));
  size_t rows = 0;
  for (int l = 0; l < 16; l++) rows += f->hg.rows[l];
  CHECK(st_field_param_count(f, 0) == rows * 2);
  CHECK(st_field_num_params(f) == rows * 2 + 3152 + 5379 + 3337);
  const float *t = st_field_params(f, 0);
  double mn = 1, mx = -1;
  for (size_t k = 0; k < st_field_param_count(f, 0); k++) {
    mn = fmin(mn, t[k]);
    mx = fmax(mx, t[k]);
  }
  CHECK(mn >= -1e-4 && mx <= 1e-4 && mx - mn > 1.9e-4);
  /* initial medium outputs are near the requested values */
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, 16, 64));
  batch B;
  make_batch(&B, 1);
  float med[9 * 64];
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  for (int k = 0; k < NR; k++) {
    for (int ch = 0; ch < 3; ch++) CHECK_CLOSE(med[ch * NR + k], c.medium_cmed_init, 0.03, 0);
    for (int ch = 3; ch < 9; ch++) CHECK_CLOSE(med[ch * NR + k], c.medium_sigma_init, 0.03, 0);
  }
  /* same seed, same parameters; another seed differs */
  st_field *f2, *f3;
  CHECK_OK(st_field_create(&f2, &c));
  c.seed = 1;
  CHECK_OK(st_field_create(&f3, &c));
  for (int g = 0; g < 4; g++) {
    size_t b = st_field_param_count(f, g) * sizeof(float);
    CHECK(!memcmp(st_field_params(f, g), st_field_params(f2, g), b));
    CHECK(memcmp(st_field_params(f, g), st_field_params(f3, g), b));
  }
  c.medium_kind = 2;
  st_field *bad;
  CHECK(st_field_create(&bad, &c) == ST_ERR_ARG && bad == NULL);
  CHECK(st_field_set_medium_kind(f, 4) == ST_ERR_ARG);
  st_field_ws_free(ws);
  st_field_free(f);
  st_field_free(f2);
  st_field_free(f3);
}

ST_TEST(medium_variants_tie_channels) {
  st_field_config c;
  small_config(&c, 0);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  condition_params(f, 6);
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  batch B;
  make_batch(&B, 2);
  float med[9 * NR];
  CHECK_OK(st_field_set_medium_kind(f, 3));
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  for (int k = 0; k < NR; k++)
    for (int ch = 0; ch < 3; ch++) CHECK(med[(3 + ch) * NR + k] == med[(6 + ch) * NR + k]);
  CHECK(med[3 * NR] != med[4 * NR]);
  CHECK_OK(st_field_set_medium_kind(f, 1));
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  for (int k = 0; k < NR; k++)
    for (int ch = 4; ch < 9; ch++) CHECK(med[ch * NR + k] == med[3 * NR + k]);
  CHECK_OK(st_field_set_medium_kind(f, 6));
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  CHECK(med[3 * NR] != med[6 * NR]);
  /* NONE: zeros, and backward adds nothing */
  CHECK_OK(st_field_set_medium_kind(f, 0));
  for (int k = 0; k < 9 * NR; k++) med[k] = 7;
  CHECK_OK(st_medium_forward(f, ws, NR, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  for (int k = 0; k < 9 * NR; k++) CHECK(med[k] == 0);
  st_field_zero_grad(f);
  CHECK_OK(st_medium_backward(f, ws, NR, B.wm));
  CHECK(st_field_grad_norm(f) == 0);
  CHECK(st_medium_backward(f, ws, NR - 1, B.wm) == ST_ERR_STATE);
  st_field_ws_free(ws);
  st_field_free(f);
}

ST_TEST(trunc_exp_bound_and_density) {
  st_field_config c;
  small_config(&c, 0);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  batch B;
  make_batch(&B, 3);
  float sg[NB], sd[NB], r[NB], g[NB], b[NB];
  CHECK_OK(st_field_forward(f, ws, NB, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b));
  CHECK_OK(st_field_density(f, ws, NB, B.x, B.y, B.z, sd));
  for (int k = 0; k < NB; k++) CHECK(sg[k] == sd[k]);
  /* a huge density bias saturates at exp(15); the colour still has a gradient */
  f->p[1][f->layer[1].b] = 1e6f;
  CHECK_OK(st_field_forward(f, ws, NB, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b));
  for (int k = 0; k < NB; k++) CHECK(sg[k] == expf(ST_TRUNC_EXP_MAX));
  CHECK_OK(st_field_backward(f, ws, NB, B.ws, B.wr, B.wg, B.wb));
  CHECK(isfinite(st_field_grad_norm(f)) && st_field_grad_norm(f) > 0);
  CHECK(st_field_backward(f, ws, NB - 1, B.ws, B.wr, B.wg, B.wb) == ST_ERR_STATE);
  /* past the bound, on either side, the density is constant: a loss on the
   * density alone moves nothing (the clamped exponential as a gradient would
   * hand Adam a vanishing push it scales to a full step every iteration) */
  float zero[NB] = {0};
  for (int side = 0; side < 3; side++) {
    f->p[1][f->layer[1].b] = side == 0 ? 1e6f : side == 1 ? -1e6f : 0.0f;
    CHECK_OK(st_field_forward(f, ws, NB, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b));
    st_field_zero_grad(f);
    CHECK_OK(st_field_backward(f, ws, NB, B.ws, zero, zero, zero));
    if (side < 2)
      CHECK(st_field_grad_norm(f) == 0);
    else /* inside the bound the same loss has a gradient */
      CHECK(st_field_grad_norm(f) > 0);
  }
  CHECK(st_field_forward(f, ws, NB + 1, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b) == ST_ERR_ARG);
  /* a workspace of another network shape is refused, not overrun */
  st_field_config c2 = c;
  c2.density_hidden = 32;
  st_field *f2;
  st_field_ws *ws2;
  CHECK_OK(st_field_create(&f2, &c2));
  CHECK_OK(st_field_ws_create(&ws2, f2, NB, NR));
  CHECK(st_field_forward(f, ws2, NB, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b) == ST_ERR_ARG);
  CHECK(st_field_density(f, ws2, NB, B.x, B.y, B.z, sg) == ST_ERR_ARG);
  st_field_ws_free(ws2);
  st_field_free(f2);
  st_field_ws_free(ws);
  st_field_free(f);
}

ST_TEST(encode_once_paths_match) {
  /* the trainer's split path (encode once, density pre-pass, forward from
   * the features) must give bit-identical values and gradients to the plain
   * calls: the gradient check above covers only the plain ones */
  st_field_config c;
  small_config(&c, 1);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  batch B;
  make_batch(&B, 5);
  size_t E = st_field_enc_dim(f), ld = NB + 7;
  float *enc = malloc(E * ld * sizeof *enc);
  float s0[NB], s1[NB], s2[NB], r0[NB], g0[NB], b0[NB], r1[NB], g1[NB], b1[NB];
  CHECK(enc != NULL);
  CHECK_OK(st_field_density(f, ws, NB, B.x, B.y, B.z, s0));
  CHECK_OK(st_field_encode(f, ws, NB, B.x, B.y, B.z, enc, ld));
  CHECK_OK(st_field_density_encoded(f, ws, NB, enc, ld, s1));
  for (int k = 0; k < NB; k++) CHECK(s0[k] == s1[k]);
  CHECK(st_field_encode(f, ws, NB, B.x, B.y, B.z, enc, NB - 1) == ST_ERR_ARG);
  CHECK(st_field_ws_encoding(ws, NB + 1) == NULL);
  size_t ng = st_field_param_count(f, 0);
  float *g_plain = malloc(ng * sizeof *g_plain);
  CHECK(g_plain != NULL);
  CHECK_OK(st_field_forward(f, ws, NB, B.x, B.y, B.z, B.dx, B.dy, B.dz, s0, r0, g0, b0));
  CHECK_OK(st_field_backward(f, ws, NB, B.ws, B.wr, B.wg, B.wb));
  memcpy(g_plain, st_field_grads(f, 0), ng * sizeof *g_plain);
  st_field_zero_grad(f);
  float *we = st_field_ws_encoding(ws, NB);
  CHECK(we != NULL);
  const size_t wld = st_field_ws_ld(NB);
  CHECK(wld >= NB && wld % 16 == 0 && (wld / 16) % 64 == 33 && wld < NB + 16 * 64);
  CHECK_OK(st_field_ws_set_encoding(f, ws, NB, enc, ld));
  for (size_t e = 0; e < E; e++) CHECK(memcmp(we + e * wld, enc + e * ld, NB * sizeof(float)) == 0);
  CHECK(st_field_ws_set_encoding(f, ws, NB + 1, enc, ld) == ST_ERR_ARG);
  CHECK(st_field_ws_set_encoding(f, ws, NB, enc, NB - 1) == ST_ERR_ARG);
  CHECK_OK(st_field_forward_encoded(f, ws, NB, B.x, B.y, B.z, B.dx, B.dy, B.dz, s2, r1, g1, b1));
  for (int k = 0; k < NB; k++) CHECK(s0[k] == s2[k] && r0[k] == r1[k] && g0[k] == g1[k] && b0[k] == b1[k]);
  CHECK_OK(st_field_backward(f, ws, NB, B.ws, B.wr, B.wg, B.wb));
  CHECK(memcmp(g_plain, st_field_grads(f, 0), ng * sizeof *g_plain) == 0);
  /* features from other samples give other outputs (the check can fail) */
  for (size_t e = 0; e < E; e++) memcpy(we + e * wld, enc + e * ld + 1, (NB - 1) * sizeof(float));
  CHECK_OK(st_field_forward_encoded(f, ws, NB, B.x, B.y, B.z, B.dx, B.dy, B.dz, s2, r1, g1, b1));
  int differ = 0;
  for (int k = 0; k < NB - 1; k++) differ |= s0[k] != s2[k];
  CHECK(differ);
  free(g_plain);
  free(enc);
  st_field_ws_free(ws);
  st_field_free(f);
}

/* A copy of group g's parameters (the caller frees it). */
static float *params_copy(st_field *f, int g) {
  size_t n = st_field_param_count(f, g);
  float *c = malloc(sizeof(float) * (n ? n : 1));
  if (c && n) memcpy(c, st_field_params(f, g), sizeof(float) * n);
  return c;
}

ST_TEST(adam_step_sparse_clip_and_nan) {
  st_field_config c;
  small_config(&c, 0);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  batch B;
  make_batch(&B, 4);
  size_t n0 = st_field_param_count(f, 0);
  float *before[4];
  for (int g = 0; g < 4; g++) before[g] = params_copy(f, g);
  /* only a few samples: most table rows stay untouched */
  float sg[8], r[8], g[8], b[8], med[9 * 8];
  CHECK_OK(st_field_forward(f, ws, 8, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b));
  CHECK_OK(st_field_backward(f, ws, 8, B.ws, B.wr, B.wg, B.wb));
  CHECK_OK(st_medium_forward(f, ws, 8, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  CHECK_OK(st_medium_backward(f, ws, 8, B.wm));
  float *grads[4];
  for (int gr = 0; gr < 4; gr++) {
    grads[gr] = malloc(sizeof(float) * st_field_param_count(f, gr));
    memcpy(grads[gr], st_field_grads(f, gr), sizeof(float) * st_field_param_count(f, gr));
  }
  /* NaN in one gradient: ST_ERR_NUMERIC, nothing changes, grads cleared */
  float keep = f->g[2][3];
  f->g[2][3] = NAN;
  st_adam_config ac;
  st_adam_config_default(&ac);
  CHECK(ac.lr == 1e-2f && ac.beta1 == 0.9f && ac.beta2 == 0.99f && ac.eps == 1e-15f && ac.clip_norm == 0);
  CHECK(st_field_adam_step(f, &ac) == ST_ERR_NUMERIC);
  for (int gr = 0; gr < 4; gr++)
    CHECK(!memcmp(before[gr], st_field_params(f, gr), sizeof(float) * st_field_param_count(f, gr)));
  CHECK(st_field_grad_norm(f) == 0 && f->step == 0);
  /* restore the gradients (the touched rows came back through backward) */
  CHECK_OK(st_field_forward(f, ws, 8, B.x, B.y, B.z, NULL, NULL, NULL, sg, r, g, b));
  CHECK_OK(st_field_backward(f, ws, 8, B.ws, B.wr, B.wg, B.wb));
  CHECK_OK(st_medium_forward(f, ws, 8, B.rox, B.roy, B.roz, B.rdx, B.rdy, B.rdz, med));
  CHECK_OK(st_medium_backward(f, ws, 8, B.wm));
  CHECK(f->g[2][3] == keep);
  double norm = st_field_grad_norm(f), sq = 0;
  for (int gr = 0; gr < 4; gr++)
    for (size_t k = 0; k < st_field_param_count(f, gr); k++) sq += (double)grads[gr][k] * grads[gr][k];
  CHECK_CLOSE(norm, sqrt(sq), 1e-9, 0);
  /* first Adam step: m = (1-b1) g s, v = (1-b2) (g s)^2, update = -lr sign(g) exactly */
  ac.clip_norm = (float)(norm * 0.5);
  float scale = (float)(ac.clip_norm / norm);
  CHECK_OK(st_field_adam_step(f, &ac));
  CHECK(f->step == 1);
  size_t untouched = 0, moved = 0;
  for (int gr = 0; gr < 4; gr++)
    for (size_t k = 0; k < st_field_param_count(f, gr); k++) {
      float gk = grads[gr][k], d = st_field_params(f, gr)[k] - before[gr][k];
      if (gk == 0) {
        CHECK(d == 0);
        untouched += gr == 0;
        continue;
      }
      moved++;
      CHECK_CLOSE(d, -ac.lr * (gk > 0 ? 1 : -1), 1e-4, 1e-7);
      CHECK_CLOSE(f->m[gr][k], 0.1f * gk * scale, 1e-5, 1e-20);
      CHECK_CLOSE(f->v[gr][k], 0.01f * gk * scale * gk * scale, 1e-4, 1e-30);
    }
  CHECK(untouched > n0 / 2 && moved > 100);
  CHECK(st_field_grad_norm(f) == 0);
  for (size_t k = 0; k < f->hg.row_offset[f->hg.n_levels]; k++) CHECK(f->touched[k] == 0);
  for (int gr = 0; gr < 4; gr++) {
    free(before[gr]);
    free(grads[gr]);
  }
  st_field_ws_free(ws);
  st_field_free(f);
}

/* Weight decay (the L2 term wd p added to the gradient, session 21): with no
 * loss gradient at all, an Adam step moves every weight of the object MLPs
 * by the same lr-sized step toward zero (m = 0.1 wd p, v = 0.01 (wd p)^2),
 * while their biases, the medium network and the hash table, which take no
 * decay, stay put.  Off (wd 0), a step without gradients moves nothing. */
ST_TEST(adam_weight_decay_object_weights_only) {
  st_field_config c;
  small_config(&c, 0);
  c.density_bias_init = -2.0f;
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  float *before[4];
  for (int g = 0; g < 4; g++) before[g] = params_copy(f, g);
  /* which parameters are object-MLP weights */
  uint8_t *is_w[4] = {NULL, NULL, NULL, NULL};
  for (int g = 1; g < 4; g++) is_w[g] = calloc(st_field_param_count(f, g) + 1, 1);
  size_t n_weights = 0;
  for (int l = 0; l < f->n_layers; l++) {
    const st_layer_desc *L = &f->layer[l];
    CHECK(L->group == 1 || L->group == 2);
    memset(is_w[L->group] + L->w, 1, (size_t)L->O * L->I);
    n_weights += (size_t)L->O * L->I;
  }
  st_adam_config ac;
  st_adam_config_default(&ac);
  CHECK(ac.weight_decay_mlp == 0);
  CHECK_OK(st_field_adam_step(f, &ac));
  for (int g = 0; g < 4; g++)
    CHECK(!memcmp(before[g], st_field_params(f, g), sizeof(float) * st_field_param_count(f, g)));
  ac.weight_decay_mlp = 1e-3f;
  ac.lr = 1e-4f;
  CHECK_OK(st_field_adam_step(f, &ac));
  CHECK(!memcmp(before[0], st_field_params(f, 0), sizeof(float) * st_field_param_count(f, 0)));
  size_t moved = 0, kept = 0;
  for (int g = 1; g < 4; g++)
    for (size_t k = 0; k < st_field_param_count(f, g); k++) {
      float p0 = before[g][k], p1 = st_field_params(f, g)[k];
      if (!is_w[g][k] || p0 == 0) {
        CHECK(p1 == p0);
        kept += p0 != 0;
        continue;
      }
      moved++;
      /* this is the optimiser's step 2 (the wd 0 step counted and left m =
       * v = 0 behind), so the bias corrections are step 2's */
      double b1 = 0.9, b2 = 0.99, m = (1 - b1) * 1e-3 * p0, v = (1 - b2) * 1e-6 * (double)p0 * p0;
      double want = -1e-4 * sqrt(1 - b2 * b2) / (1 - b1 * b1) * m / sqrt(v);
      CHECK_CLOSE(p1 - p0, want, 1e-3, 3e-7 * fabs(p0)); /* the float rounding of p1 */
      CHECK(fabsf(p1) < fabsf(p0) || fabs(p0) < fabs(want)); /* toward zero, or through it */
    }
  /* the medium's weights and the density head's bias are non-zero and kept */
  CHECK_MSG(moved > n_weights / 2 && kept > 100, "%zu weights moved of %zu, %zu other parameters kept", moved,
            n_weights, kept);
  CHECK(before[1][f->layer[1].b] != 0 && st_field_params(f, 1)[f->layer[1].b] == before[1][f->layer[1].b]);
  st_field_free(f);
  for (int g = 0; g < 4; g++) {
    free(before[g]);
    free(is_w[g]);
  }
}

/* Two textbook Adam steps in double from p (gradients g1 then g2, as the
 * floats the optimiser was handed): p -= lr mhat / (sqrt(vhat) + eps). */
static double adam_textbook_two_steps(double p, float g1, float g2, double b1, double b2, double lr) {
  double m = 0, v = 0;
  for (int t = 1; t <= 2; t++) {
    double gt = t == 1 ? g1 : g2;
    m = b1 * m + (1 - b1) * gt;
    v = b2 * v + (1 - b2) * gt * gt;
    p -= lr * (m / (1 - pow(b1, t))) / (sqrt(v / (1 - pow(b2, t))) + 1e-15);
  }
  return p;
}

/* Adam's two moments against the textbook update in double, over two steps
 * of known gradients on the density MLP (dense): p -= lr mhat / (sqrt(vhat) +
 * eps), mhat = m / (1 - b1^t), vhat = v / (1 - b2^t).  Two steps, because the
 * first is lr sign(g) whatever b2; b2 = 0.5 and 0.999 (train --adam_beta2,
 * session 22) as well as the default 0.99, and the two gradients of a row
 * differ in size and sign, so a b2 that did not reach the second moment would
 * show. */
ST_TEST(adam_two_steps_match_textbook_for_any_beta2) {
  const float b2s[3] = {0.99f, 0.5f, 0.999f};
  for (int bi = 0; bi < 3; bi++) {
    st_field_config c;
    small_config(&c, 0);
    st_field *f;
    CHECK_OK(st_field_create(&f, &c));
    const size_t n = st_field_param_count(f, 1);
    float *p0 = params_copy(f, 1);
    double *g = malloc(sizeof(double) * 2 * n);
    st_rng r;
    st_rng_seed(&r, 21, (uint64_t)bi);
    for (size_t k = 0; k < 2 * n; k++) g[k] = 1e-3 * st_rng_normal(&r);
    st_adam_config ac;
    st_adam_config_default(&ac);
    ac.beta2 = b2s[bi];
    ac.lr = 1e-3f;
    for (int t = 0; t < 2; t++) {
      for (size_t k = 0; k < n; k++) f->g[1][k] = (float)g[t * n + k];
      CHECK_OK(st_field_adam_step(f, &ac));
    }
    const double b1 = ac.beta1, b2 = ac.beta2;
    size_t bad = 0, off_b2 = 0;
    for (size_t k = 0; k < n; k++) {
      const float g1 = (float)g[k], g2 = (float)g[n + k];
      const double want = adam_textbook_two_steps(p0[k], g1, g2, b1, b2, 1e-3);
      /* float steps (relative 1e-5 of the 2e-3 they can add up to) and
       * float parameters */
      const double got = st_field_params(f, 1)[k], tol = 1e-5 * 2e-3 + 2.4e-7 * fabs(want);
      bad += !(fabs(got - want) <= tol);
      /* where the default's b2 would have failed the same check */
      off_b2 += fabs(adam_textbook_two_steps(p0[k], g1, g2, b1, 0.99, 1e-3) - want) > tol;
    }
    CHECK_MSG(bad == 0, "beta2 %g: %zu of %zu parameters off the textbook update", b2, bad, n);
    if (bi > 0) CHECK_MSG(off_b2 > n / 4, "beta2 %g: only %zu of %zu parameters tell it from 0.99", b2, off_b2, n);
    CHECK(st_field_grad_norm(f) == 0); /* the step clears what it used */
    free(p0);
    free(g);
    st_field_free(f);
  }
}

/* st_adam_config.medium_lr_scale (train --medium_hold, session 23): the
 * medium network's steps are lr x scale and the object MLPs' lr, checked
 * against the textbook two steps in double; scale 0 holds the medium's
 * weights and both moments bit for bit while its gradient is not 0 and its
 * momentum from the first step would otherwise carry it on. */
ST_TEST(adam_medium_lr_scale_scales_and_holds) {
  const float scales[2] = {0.25f, 0.0f};
  for (int si = 0; si < 2; si++) {
    st_field_config c;
    small_config(&c, 0);
    st_field *f;
    CHECK_OK(st_field_create(&f, &c));
    const size_t n1 = st_field_param_count(f, 1), n3 = st_field_param_count(f, 3);
    CHECK(n3 > 0);
    float *p1 = params_copy(f, 1), *p3 = params_copy(f, 3);
    double *g = malloc(sizeof(double) * 2 * (n1 + n3));
    st_rng r;
    st_rng_seed(&r, 23, (uint64_t)si);
    for (size_t k = 0; k < 2 * (n1 + n3); k++) g[k] = 1e-3 * st_rng_normal(&r);
    st_adam_config ac;
    st_adam_config_default(&ac);
    ac.lr = 1e-3f;
    float *p3_one = NULL, *m3_one = NULL, *v3_one = NULL;
    for (int t = 0; t < 2; t++) {
      for (size_t k = 0; k < n1; k++) f->g[1][k] = (float)g[t * (n1 + n3) + k];
      for (size_t k = 0; k < n3; k++) f->g[3][k] = (float)g[t * (n1 + n3) + n1 + k];
      /* the held case: the first step free, the second held */
      ac.medium_lr_scale = scales[si] == 0.0f && t == 0 ? 1.0f : scales[si];
      CHECK_OK(st_field_adam_step(f, &ac));
      if (t == 0) {
        p3_one = params_copy(f, 3);
        m3_one = malloc(sizeof(float) * n3), v3_one = malloc(sizeof(float) * n3);
        memcpy(m3_one, f->m[3], sizeof(float) * n3);
        memcpy(v3_one, f->v[3], sizeof(float) * n3);
      }
    }
    const double b1 = ac.beta1, b2 = ac.beta2;
    size_t bad1 = 0, bad3 = 0, moved3 = 0;
    for (size_t k = 0; k < n1; k++) {
      const double want = adam_textbook_two_steps(p1[k], (float)g[k], (float)g[n1 + n3 + k], b1, b2, 1e-3);
      bad1 += !(fabs(st_field_params(f, 1)[k] - want) <= 1e-5 * 2e-3 + 2.4e-7 * fabs(want));
    }
    for (size_t k = 0; k < n3; k++) {
      const float got = st_field_params(f, 3)[k];
      if (scales[si] == 0.0f) {
        bad3 += got != p3_one[k] || f->m[3][k] != m3_one[k] || f->v[3][k] != v3_one[k];
        moved3 += p3_one[k] != p3[k];
      } else {
        const double lr = 1e-3 * scales[si];
        const double want = adam_textbook_two_steps(p3[k], (float)g[n1 + k], (float)g[2 * n1 + n3 + k], b1, b2, lr);
        bad3 += !(fabs(got - want) <= 1e-5 * 2 * lr + 2.4e-7 * fabs(want));
        /* the step of the unscaled lr would be 4x as far */
        moved3 += fabs(adam_textbook_two_steps(p3[k], (float)g[n1 + k], (float)g[2 * n1 + n3 + k], b1, b2, 1e-3) - want) >
                  1e-5 * 2 * lr + 2.4e-7 * fabs(want);
      }
    }
    CHECK_MSG(bad1 == 0, "medium scale %g: %zu of %zu object MLP parameters off the textbook update", scales[si], bad1, n1);
    CHECK_MSG(bad3 == 0, "medium scale %g: %zu of %zu medium parameters off (scaled update, or not held)", scales[si],
              bad3, n3);
    CHECK_MSG(moved3 > n3 / 2, "medium scale %g: only %zu of %zu medium parameters tell the case apart", scales[si],
              moved3, n3);
    CHECK(st_field_grad_norm(f) == 0);
    free(p1), free(p3), free(p3_one), free(m3_one), free(v3_one), free(g);
    st_field_free(f);
  }
}

/* The optimiser's scan path (levels with most rows touched) moves exactly
 * the touched rows, and its AVX-512 twin gives the scalar reference's bits:
 * two identical fields, one forced to the scalar level, three steps of
 * backward + Adam on batches large enough that the fine levels scan. */
/* A small table (2^12 rows) and batches of SCAN_N samples: the fine levels
 * take the scan path.  x holds [7][SCAN_N]: positions in [lo, lo + span)^3,
 * then the four output gradients in [-0.5, 0.5); out [4][SCAN_N]. */
enum { SCAN_N = 6000 };
static void scan_config(st_field_config *c) {
  st_field_config_default(c);
  c->log2_table_size = 12;
}
static int scan_batch(st_field *f, st_field_ws *ws, st_rng *r, float lo, float span, float *x, float *out) {
  const int N = SCAN_N;
  for (int k = 0; k < N * 7; k++) x[k] = st_rng_f32(r);
  for (int k = 0; k < 3 * N; k++) x[k] = lo + span * x[k];
  for (int k = 3 * N; k < 7 * N; k++) x[k] -= 0.5f;
  int rc = st_field_forward(f, ws, N, x, x + N, x + 2 * N, NULL, NULL, NULL, out, out + N, out + 2 * N, out + 3 * N);
  return rc ? rc : st_field_backward(f, ws, N, x + 3 * N, x + 4 * N, x + 5 * N, x + 6 * N);
}

ST_TEST(adam_scan_simd_matches_scalar) {
  st_field_config c;
  scan_config(&c);
  enum { N = SCAN_N };
  float *x = malloc(sizeof(float) * N * 7), *out = malloc(sizeof(float) * N * 4);
  st_field *f[2];
  uint8_t *was = NULL;
  size_t nrows = 0, moved_rows = 0, kept_rows = 0, scanned_levels = 0;
  for (int run = 0; run < 2; run++) {
    CHECK_OK(st_field_create(&f[run], &c));
    const st_simd_level hw = f[run]->simd;
    st_field_ws *ws;
    CHECK_OK(st_field_ws_create(&ws, f[run], N, 8));
    st_adam_config ac;
    st_adam_config_default(&ac);
    st_rng r;
    st_rng_seed(&r, 9, 9);
    for (int it = 0; it < 3; it++) {
      /* a different corner of the grid each step: some rows stay untouched */
      CHECK_OK(scan_batch(f[run], ws, &r, 0.2f * (float)it, 0.6f, x, out));
      if (run == 0 && it == 2) {
        nrows = f[0]->hg.row_offset[f[0]->hg.n_levels];
        was = malloc(nrows);
        memcpy(was, f[0]->touched, nrows);
        for (int l = 0; l < f[0]->hg.n_levels; l++) scanned_levels += f[0]->list_count[l] == ST_LIST_SCAN;
      }
      float *p_before = NULL;
      if (run == 0 && it == 2) {
        p_before = malloc(sizeof(float) * st_field_param_count(f[0], 0));
        memcpy(p_before, f[0]->p[0], sizeof(float) * st_field_param_count(f[0], 0));
      }
      /* only the optimiser runs at the scalar level in the second run */
      if (run == 1) f[run]->simd = ST_SIMD_SCALAR;
      CHECK_OK(st_field_adam_step(f[run], &ac));
      f[run]->simd = hw;
      if (p_before) {
        const int F = c.n_features;
        for (size_t row = 0; row < nrows; row++) {
          int same = 1;
          for (int j = 0; j < F; j++) same &= p_before[row * F + j] == f[0]->p[0][row * F + j];
          if (was[row]) {
            moved_rows += !same;
          } else {
            kept_rows += same;
            CHECK_MSG(same, "untouched row %zu moved", row);
          }
        }
        free(p_before);
      }
    }
    st_field_ws_free(ws);
  }
  CHECK_MSG(scanned_levels >= 4, "only %zu levels took the scan path", scanned_levels);
  CHECK_MSG(moved_rows > nrows / 4 && kept_rows > 100, "%zu rows moved, %zu kept of %zu", moved_rows, kept_rows,
            nrows);
  size_t ndiff = 0;
  for (int g = 0; g < 4; g++)
    for (size_t k = 0; k < st_field_param_count(f[0], g); k++)
      ndiff += f[0]->p[g][k] != f[1]->p[g][k] || f[0]->m[g][k] != f[1]->m[g][k] || f[0]->v[g][k] != f[1]->v[g][k];
  CHECK_MSG(ndiff == 0, "%zu parameters differ between %s and scalar Adam", ndiff, st_simd_name(f[0]->simd));
  free(was);
  st_field_free(f[0]);
  st_field_free(f[1]);
  free(x);
  free(out);
}

/* The gradient norm and the NaN guard on levels that take the scan path
 * (summed over the whole level, without the per-row flags): the norm is the
 * plain sum over every gradient, and a NaN or Inf in a touched row of a
 * scanned level skips the step with every parameter unchanged. */
ST_TEST(adam_scan_norm_and_nan_guard) {
  st_field_config c;
  scan_config(&c);
  enum { N = SCAN_N };
  float *x = malloc(sizeof(float) * N * 7), *out = malloc(sizeof(float) * N * 4);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, N, 8));
  st_rng r;
  st_rng_seed(&r, 5, 5);
  const float bad[2] = {NAN, INFINITY};
  for (int trial = 0; trial < 3; trial++) {
    CHECK_OK(scan_batch(f, ws, &r, 0.0f, 1.0f, x, out));
    int scan_level = -1;
    for (int l = f->hg.n_levels - 1; l >= 0 && scan_level < 0; l--)
      if (f->list_count[l] == ST_LIST_SCAN) scan_level = l;
    CHECK_MSG(scan_level >= 0, "no level took the scan path");
    if (scan_level < 0) break;
    double sq = 0;
    size_t nonzero = 0;
    for (int g = 0; g < 4; g++)
      for (size_t k = 0; k < st_field_param_count(f, g); k++) {
        sq += (double)f->g[g][k] * f->g[g][k];
        nonzero += g == 0 && f->g[g][k] != 0;
      }
    CHECK(nonzero > 1000);
    CHECK_CLOSE(st_field_grad_norm(f), sqrt(sq), 1e-12, 0);
    if (trial == 2) break; /* the last batch steps cleanly */
    /* a touched row of the scanned level carries the bad value */
    size_t lo = f->hg.row_offset[scan_level], hi = f->hg.row_offset[scan_level + 1], row = hi;
    for (size_t q = lo + (hi - lo) / 2; q < hi && row == hi; q++)
      if (f->touched[q]) row = q;
    CHECK(row < hi);
    if (row >= hi) break;
    f->g[0][row * (size_t)c.n_features + 1] = bad[trial];
    float *before[4];
    for (int g = 0; g < 4; g++) {
      before[g] = malloc(sizeof(float) * st_field_param_count(f, g));
      memcpy(before[g], f->p[g], sizeof(float) * st_field_param_count(f, g));
    }
    st_adam_config ac;
    st_adam_config_default(&ac);
    CHECK(st_field_adam_step(f, &ac) == ST_ERR_NUMERIC);
    for (int g = 0; g < 4; g++) {
      CHECK(!memcmp(before[g], f->p[g], sizeof(float) * st_field_param_count(f, g)));
      free(before[g]);
    }
    CHECK(st_field_grad_norm(f) == 0 && f->step == 0);
  }
  st_adam_config ac;
  st_adam_config_default(&ac);
  CHECK_OK(st_field_adam_step(f, &ac));
  CHECK(f->step == 1 && st_field_grad_norm(f) == 0);
  st_field_ws_free(ws);
  st_field_free(f);
  free(x);
  free(out);
}

/* Two runs with the same seed and thread count are bitwise equal (gradients
 * after several forward/backward calls and Adam steps). */
ST_TEST(deterministic) {
  st_field_config c;
  st_field_config_default(&c);
  c.log2_table_size = 14;
  enum { N = 5000 };
  float *x = malloc(sizeof(float) * N * 7), *y = x + N, *z = y + N, *dsg = z + N, *dr = dsg + N, *dg = dr + N,
        *db = dg + N;
  float *out = malloc(sizeof(float) * N * 4);
  st_rng r;
  st_rng_seed(&r, 5, 5);
  for (int k = 0; k < N * 7; k++) x[k] = st_rng_f32(&r);
  for (int k = 3 * N; k < 7 * N; k++) x[k] -= 0.5f;
  st_field *f[2];
  for (int run = 0; run < 2; run++) {
    CHECK_OK(st_field_create(&f[run], &c));
    st_field_ws *ws;
    CHECK_OK(st_field_ws_create(&ws, f[run], N, 8));
    st_adam_config ac;
    st_adam_config_default(&ac);
    for (int it = 0; it < 3; it++) {
      CHECK_OK(st_field_forward(f[run], ws, N, x, y, z, NULL, NULL, NULL, out, out + N, out + 2 * N, out + 3 * N));
      CHECK_OK(st_field_backward(f[run], ws, N, dsg, dr, dg, db));
      if (it < 2) CHECK_OK(st_field_adam_step(f[run], &ac));
    }
    st_field_ws_free(ws);
  }
  for (int g = 0; g < 4; g++) {
    size_t b = st_field_param_count(f[0], g) * sizeof(float);
    CHECK(!memcmp(st_field_params(f[0], g), st_field_params(f[1], g), b));
    CHECK(!memcmp(st_field_grads(f[0], g), st_field_grads(f[1], g), b));
  }
  CHECK(st_field_grad_norm(f[0]) > 0);
  st_field_free(f[0]);
  st_field_free(f[1]);
  free(x);
  free(out);
}

ST_TEST(checkpoint_round_trip) {
  st_field_config c;
  small_config(&c, 1);
  c.medium_kind = 3;
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, NB, NR));
  batch B;
  make_batch(&B, 8);
  prod_loss(f, ws, &B, 1);
  st_adam_config ac;
  st_adam_config_default(&ac);
  CHECK_OK(st_field_adam_step(f, &ac));
  const char *dir = st_test_tmpdir("field_ckpt");
  char path[512];
  snprintf(path, sizeof path, "%s/field.ckpt", dir);
  const char blob[] = "trainer state 123";
  CHECK_OK(st_field_save(f, path, blob, sizeof blob));
  st_field *g;
  void *extra;
  size_t es;
  CHECK_OK(st_field_load(&g, path, &extra, &es));
  CHECK(es == sizeof blob && !memcmp(extra, blob, es));
  free(extra);
  CHECK(!memcmp(st_field_get_config(f), st_field_get_config(g), sizeof c));
  CHECK(g->step == 1);
  for (int gr = 0; gr < 4; gr++) {
    size_t b = st_field_param_count(f, gr) * sizeof(float);
    CHECK(!memcmp(f->p[gr], g->p[gr], b) && !memcmp(f->m[gr], g->m[gr], b) && !memcmp(f->v[gr], g->v[gr], b));
  }
  /* truncated and corrupted files are rejected with the path in the message */
  uint8_t *data;
  size_t size;
  CHECK_OK(st_read_file(path, &data, &size));
  char bad[512];
  {
    /* a version-1 checkpoint (13 config ints, no origin frame: sessions
     * before --medium_origin) still loads, as a medium without the origin */
    CHECK(c.medium_origin == 0);
    const size_t cfg_at = 16, v2_cfg = 14 * 4 + 8 + 16, tail_at = cfg_at + v2_cfg;
    uint8_t *v1 = malloc(size);
    CHECK(v1 != NULL);
    size_t n1 = 0;
    uint32_t ver = 1, cb = 76;
    memcpy(v1, data, 8), n1 = 8;
    memcpy(v1 + n1, &ver, 4), n1 += 4;
    memcpy(v1 + n1, &cb, 4), n1 += 4;
    memcpy(v1 + n1, data + cfg_at, 13 * 4), n1 += 13 * 4;    /* ints without medium_origin */
    memcpy(v1 + n1, data + cfg_at + 14 * 4, 8), n1 += 8;     /* sigma, c_med starts */
    memcpy(v1 + n1, data + tail_at, size - 8 - tail_at), n1 += size - 8 - tail_at; /* seed .. extra */
    uint64_t hsh = 1469598103934665603ull;
    for (size_t k = 0; k < n1; k++) hsh = (hsh ^ v1[k]) * 1099511628211ull;
    memcpy(v1 + n1, &hsh, 8), n1 += 8;
    CHECK(n1 == size - 20);
    snprintf(bad, sizeof bad, "%s/v1.ckpt", dir);
    CHECK_OK(st_write_file_atomic(bad, v1, n1));
    st_field *h1 = NULL;
    CHECK_OK(st_field_load(&h1, bad, NULL, NULL));
    CHECK(!memcmp(st_field_get_config(f), st_field_get_config(h1), sizeof c));
    for (int gr = 0; gr < 4; gr++)
      CHECK(!memcmp(f->p[gr], h1->p[gr], st_field_param_count(f, gr) * sizeof(float)));
    st_field_free(h1);
    /* a config that implies ~275 GB of table (32 levels of 2^28 rows x 8
     * features) in a file of a few kB, checksum intact: refused as the wrong
     * size before anything of that size is allocated (else ST_ERR_NOMEM) */
    uint8_t *big = malloc(size);
    CHECK(big != NULL);
    memcpy(big, data, size);
    int32_t L = 32, F = 8, T = 28, maxres = 1 << 20;
    memcpy(big + cfg_at, &L, 4), memcpy(big + cfg_at + 4, &F, 4), memcpy(big + cfg_at + 8, &T, 4);
    memcpy(big + cfg_at + 16, &maxres, 4);
    uint64_t hb = 1469598103934665603ull;
    for (size_t k = 0; k + 8 < size; k++) hb = (hb ^ big[k]) * 1099511628211ull;
    memcpy(big + size - 8, &hb, 8);
    CHECK_OK(st_write_file_atomic(bad, big, size));
    CHECK(st_field_load(&h1, bad, NULL, NULL) == ST_ERR_FORMAT && h1 == NULL);
    CHECK_MSG(strstr(st_error_message(), "the config implies") != NULL, "%s", st_error_message());
    free(big);
    v1[8] = 3; /* a version this build does not know */
    CHECK_OK(st_write_file_atomic(bad, v1, n1));
    CHECK(st_field_load(&h1, bad, NULL, NULL) == ST_ERR_FORMAT && strstr(st_error_message(), "version 3"));
    free(v1);
  }
  snprintf(bad, sizeof bad, "%s/trunc.ckpt", dir);
  CHECK_OK(st_write_file_atomic(bad, data, size - 100));
  st_field *h = NULL;
  CHECK(st_field_load(&h, bad, NULL, NULL) == ST_ERR_FORMAT && h == NULL);
  CHECK(strstr(st_error_message(), "trunc.ckpt") != NULL);
  CHECK_OK(st_write_file_atomic(bad, data, 10));
  CHECK(st_field_load(&h, bad, NULL, NULL) == ST_ERR_FORMAT);
  data[size / 2] ^= 1;
  CHECK_OK(st_write_file_atomic(bad, data, size));
  CHECK(st_field_load(&h, bad, NULL, NULL) == ST_ERR_FORMAT);
  CHECK(st_field_load(&h, "/nonexistent/x.ckpt", NULL, NULL) != ST_OK);
  free(data);
  st_field_free(g);
  st_field_ws_free(ws);
  st_field_free(f);
}

ST_TEST(contraction) {
  float x[] = {0.5f, 4.0f, -1.0f, 0.0f, INFINITY, 2.0f};
  float y[] = {0.0f, 1.0f, 0.0f, 0.0f, 3.0f, -2.0f};
  float z[] = {-0.25f, -2.0f, 1.0f, 0.0f, 0.0f, 0.0f};
  float gx[6], gy[6], gz[6];
  st_field_contract(6, x, y, z, gx, gy, gz);
  /* inside the unit box: (x + 2)/4 */
  CHECK_NEAR(gx[0], 0.625, 1e-7);
  CHECK_NEAR(gy[0], 0.5, 1e-7);
  CHECK_NEAR(gz[0], 0.4375, 1e-7);
  /* |x|_inf = 4: factor (2 - 1/4)/4 = 0.4375 */
  CHECK_NEAR(gx[1], (4 * 0.4375 + 2) / 4, 1e-7);
  CHECK_NEAR(gy[1], (1 * 0.4375 + 2) / 4, 1e-7);
  CHECK_NEAR(gz[1], (-2 * 0.4375 + 2) / 4, 1e-7);
  CHECK_NEAR(gx[2], 0.25, 1e-7);
  CHECK_NEAR(gz[2], 0.75, 1e-7);
  CHECK_NEAR(gx[3], 0.5, 1e-7);
  CHECK(gx[4] == 1.0f && gy[4] == 0.5f && gz[4] == 0.5f);
  /* |x|_inf = 2: factor 0.75 */
  CHECK_NEAR(gx[5], (1.5 + 2) / 4, 1e-7);
  CHECK_NEAR(gy[5], (-1.5 + 2) / 4, 1e-7);
  /* in place */
  st_field_contract(6, x, y, z, x, y, z);
  CHECK(x[1] == gx[1] && y[1] == gy[1] && z[1] == gz[1]);
}

#if defined(__SANITIZE_ADDRESS__)
#define ST_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define ST_ASAN 1
#endif
#endif
#ifndef ST_ASAN
#define ST_ASAN 0
#endif

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}
static double cpu_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}

/* Not asserted: samples/s of the default object field at batch 65536. */
static void bench_field(int ray_ordered) {
  st_field_config c;
  st_field_config_default(&c);
  st_field *f;
  CHECK_OK(st_field_create(&f, &c));
#if ST_ASAN
  enum { N = 4096 }; /* sanitizer builds: exercise the code, the figure means nothing */
#else
  enum { N = 65536 };
#endif
  st_field_ws *ws;
  CHECK_OK(st_field_ws_create(&ws, f, N, 4096));
  float *buf = malloc(sizeof(float) * N * 12);
  st_rng r;
  st_rng_seed(&r, 1, 9);
  for (int k = 0; k < N * 12; k++) buf[k] = st_rng_f32(&r);
  float *x = buf, *y = x + N, *z = y + N, *s = z + N, *cr = s + N, *cg = cr + N, *cb = cg + N, *ds = cb + N;
  float *dr = ds + N, *dg = dr + N, *db = dg + N;
  st_adam_config ac;
  st_adam_config_default(&ac);
  /* samples along rays as the trainer makes them: N/256 rays x 256 steps of 1/512 */
  if (ray_ordered)
    for (int ray = 0; ray < N / 256; ray++) {
      float o[3] = {st_rng_f32(&r), st_rng_f32(&r), st_rng_f32(&r)};
      double v[3] = {st_rng_normal(&r), st_rng_normal(&r), st_rng_normal(&r)};
      double nv = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      for (int k = 0; k < 256; k++) {
        float t = k / 512.0f;
        x[ray * 256 + k] = fminf(fmaxf(o[0] + t * (float)(v[0] / nv), 0.f), 1.f);
        y[ray * 256 + k] = fminf(fmaxf(o[1] + t * (float)(v[1] / nv), 0.f), 1.f);
        z[ray * 256 + k] = fminf(fmaxf(o[2] + t * (float)(v[2] / nv), 0.f), 1.f);
      }
    }
  /* warm-up: first touches of the workspace, gradient and moment pages */
  CHECK_OK(st_field_forward(f, ws, N, x, y, z, NULL, NULL, NULL, s, cr, cg, cb));
  CHECK_OK(st_field_backward(f, ws, N, ds, dr, dg, db));
  CHECK_OK(st_field_adam_step(f, &ac));
  double tf = 0, tb = 0, td = 0, ta = 0, cf = 0, cb_ = 0;
  const int reps = 2;
  for (int k = 0; k < reps; k++) {
    double t0 = now_s(), c0 = cpu_s();
    CHECK_OK(st_field_forward(f, ws, N, x, y, z, NULL, NULL, NULL, s, cr, cg, cb));
    double t1 = now_s(), c1 = cpu_s();
    CHECK_OK(st_field_backward(f, ws, N, ds, dr, dg, db));
    double t2 = now_s(), c2 = cpu_s();
    CHECK_OK(st_field_adam_step(f, &ac));
    double t3 = now_s();
    CHECK_OK(st_field_density(f, ws, N, x, y, z, s));
    double t4 = now_s();
    tf += t1 - t0;
    tb += t2 - t1;
    ta += t3 - t2;
    td += t4 - t3;
    cf += c1 - c0;
    cb_ += c2 - c1;
  }
  printf("  CPU %s, %d threads, SIMD %s, default field (%zu params)\n", st_cpu_model_name(), omp_get_max_threads(),
         st_simd_name(f->simd), st_field_num_params(f));
  printf("  %s:\n", ray_ordered ? "samples along rays (256 per ray, step 1/512)" : "uniform random points (worst case for the caches)");
  printf("  batch %d: forward %.0f samples/s, backward %.0f samples/s, forward+backward %.0f samples/s\n", N,
         N * reps / tf, N * reps / tb, N * reps / (tf + tb));
  printf("  per CPU-second (the machine is shared; wall time includes waiting): forward %.0f, backward %.0f, "
         "forward+backward %.0f samples/s/core\n", N * reps / cf, N * reps / cb_, N * reps / (cf + cb_));
  printf("  density only %.0f samples/s; Adam step %.1f ms\n", N * reps / td, 1e3 * ta / reps);
  CHECK(isfinite(s[0]));
  free(buf);
  st_field_ws_free(ws);
  st_field_free(f);
}

ST_TEST(bench_field_65536) {
  bench_field(0);
  bench_field(1);
}

/* Real SH are orthonormal on the sphere: quadrature with the midpoint rule in
 * z = cos(theta) (the products are polynomials in z once the phi integral is
 * taken) and a uniform phi grid (exact for these trigonometric degrees). */
ST_TEST(spherical_harmonics_orthonormal) {
  enum { NZ = 20000, NP = 16, K = 16 };
  static double gram[K][K];
  memset(gram, 0, sizeof gram);
  double y[K];
  for (int a = 0; a < NZ; a++) {
    double z = -1.0 + (a + 0.5) * 2.0 / NZ, s = sqrt(1 - z * z);
    for (int b = 0; b < NP; b++) {
      double ph = 2 * M_PI * (b + 0.25) / NP;
      st_sh_eval_f64(4, s * cos(ph), s * sin(ph), z, y);
      for (int i = 0; i < K; i++)
        for (int j = 0; j < K; j++) gram[i][j] += y[i] * y[j] * (2.0 / NZ) * (2 * M_PI / NP);
    }
  }
  double worst = 0;
  for (int i = 0; i < K; i++)
    for (int j = 0; j < K; j++) worst = fmax(worst, fabs(gram[i][j] - (i == j)));
  printf("  SH degree 4 Gram matrix: max |G - I| = %.3g\n", worst);
  CHECK(worst < 1e-7); /* midpoint-rule error ~ (2/NZ)^2 */
  /* lower degrees are prefixes; float batch matches double */
  float dx[3] = {0.6f, 0.0f, -0.48f}, dy[3] = {0.0f, 1.0f, 0.6f}, dz[3] = {0.8f, 0.0f, 0.64f}, out[K * 3];
  st_sh_eval(4, 3, dx, dy, dz, out, 3);
  for (int n = 0; n < 3; n++) {
    double ref[K], r2[K];
    st_sh_eval_f64(4, dx[n], dy[n], dz[n], ref);
    st_sh_eval_f64(2, dx[n], dy[n], dz[n], r2);
    for (int k = 0; k < 4; k++) CHECK(r2[k] == ref[k]);
    for (int k = 0; k < K; k++) CHECK_NEAR(out[k * 3 + n], ref[k], 1e-6);
  }
  /* instant-ngp sign convention: Y_1 = -0.4886 y, Y_2 = 0.4886 z, Y_3 = -0.4886 x */
  CHECK_NEAR(out[1 * 3 + 1], -0.48860251190291987, 1e-7);
  CHECK_NEAR(out[2 * 3 + 0], 0.48860251190291987 * 0.8, 1e-7);
  CHECK_NEAR(out[3 * 3 + 0], -0.48860251190291987 * 0.6, 1e-7);
  CHECK_NEAR(out[0], 0.28209479177387814, 1e-7);
}
