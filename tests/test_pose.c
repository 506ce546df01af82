/* Photometric pose residuals (field/st_pose.h): analytic Jacobians w.r.t.
 * the ambient quaternion and the translation against numeric
 * differentiation of the residual; the Ceres refinement on a scene whose
 * field is known exactly: true poses stay put, a perturbed pose comes back. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_ceres.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_pose.h"
#include "field/st_sampler.h"
#include "tests/st_test.h"

/* 1: make_field's medium also sees the ray origin (train --medium_origin),
 * in a frame about the test camera's normalised centre, with the origin's
 * weights scaled up so that the camera centre's effect through the water
 * is a visible part of the Jacobian */
static int test_origin = 0;

static st_field *make_field(int vd, int kind, uint64_t seed) {
  st_field_config c;
  st_field_config_default(&c);
  c.n_levels = 4;
  c.n_features = 2;
  c.log2_table_size = 10;
  c.base_resolution = 4;
  c.max_resolution = 32;
  c.density_hidden = 16;
  c.geo_features = 7;
  c.color_hidden = 12;
  c.color_layers = 2;
  c.view_dependent = vd;
  c.medium_kind = kind;
  c.medium_hidden = 10;
  c.seed = seed;
  if (test_origin) {
    c.medium_origin = 1;
    c.medium_origin_center[0] = 0.1f, c.medium_origin_center[1] = 0.2f, c.medium_origin_center[2] = -0.1f;
    c.medium_origin_scale = 3.0f;
  }
  st_field *f = NULL;
  CHECK_OK(st_field_create(&f, &c));
  if (!f) return NULL;
  st_rng r;
  st_rng_seed(&r, seed, 77);
  float *t = st_field_params(f, 0);
  for (size_t k = 0; k < st_field_param_count(f, 0); k++) t[k] = st_rng_f32(&r) - 0.5f;
  for (int g = 1; g < 4; g++) {
    float *p = st_field_params(f, g);
    for (size_t k = 0; k < st_field_param_count(f, g); k++) p[k] += 0.3f * (st_rng_f32(&r) - 0.5f);
  }
  if (test_origin) {
    /* the hidden layer's origin columns (after the 16 SH ones) x 20 */
    const int I = 16 + 3, M = c.medium_hidden;
    float *p3 = st_field_params(f, 3);
    for (int h = 0; h < M; h++)
      for (int k = 16; k < I; k++) p3[(size_t)h * I + k] *= 20.0f;
  }
  /* density head bias down so rays see through a few layers of structure */
  float *p1 = st_field_params(f, 1);
  (void)p1;
  return f;
}

static void quat_from_axis_angle(const double axis[3], double ang, double q[4]) {
  double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
  q[0] = cos(ang / 2);
  for (int k = 0; k < 3; k++) q[k + 1] = sin(ang / 2) * axis[k] / n;
}

static void qmul(const double a[4], const double b[4], double o[4]) {
  o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
  o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
  o[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
  o[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

static void pinhole(st_camera *cam, int w, int h, double f) {
  memset(cam, 0, sizeof *cam);
  cam->camera_id = 1;
  cam->model_id = ST_CAM_PINHOLE;
  cam->width = (uint64_t)w, cam->height = (uint64_t)h;
  cam->params[0] = cam->params[1] = f;
  cam->params[2] = w / 2.0, cam->params[3] = h / 2.0;
}

static void check_jacobian(int vd, int kind, int rawnerf) {
  st_field *f = make_field(vd, kind, 11);
  st_occupancy *occ = NULL;
  CHECK_OK(st_occ_create(&occ, 16)); /* fresh: all occupied */
  if (!f || !occ) return;
  st_camera cam;
  pinhole(&cam, 64, 48, 50);
  /* a non-trivial normalisation: scale, centre and axes */
  st_scene_norm norm;
  double qn[4], ax[3] = {0.3, -1, 0.2};
  quat_from_axis_angle(ax, 0.4, qn);
  st_quat_to_rotmat(qn, norm.R);
  norm.scale = 0.4;
  norm.center[0] = 0.5, norm.center[1] = -0.3, norm.center[2] = 0.8;
  enum { NP = 40 };
  double uv[2 * NP];
  float target[3 * NP];
  st_rng r;
  st_rng_seed(&r, 3, 4);
  for (int i = 0; i < NP; i++) {
    uv[2 * i] = 64 * st_rng_f32(&r), uv[2 * i + 1] = 48 * st_rng_f32(&r);
    for (int c = 0; c < 3; c++) target[c * NP + i] = 0.2f + 0.5f * st_rng_f32(&r);
  }
  st_pose_options po;
  st_pose_options_default(&po);
  po.freeze_samples = 1;
  po.rawnerf = rawnerf;
  po.t_min = 0;
  st_pose_problem *p = NULL;
  CHECK_OK(st_pose_problem_create(&p, f, occ, &norm, &cam, NP, uv, target, 0.05f, 2.5f, &po));
  if (!p) return;
  CHECK(st_pose_problem_num_pixels(p) == NP);
  double q[4], ax2[3] = {1, 0.5, -0.3}, t[3] = {0.2, -0.1, 0.4};
  quat_from_axis_angle(ax2, 0.7, q);
  const int m = 3 * NP;
  double *res = malloc(m * sizeof(double) * 20), *Jq = res + m, *Jt = Jq + 4 * m, *rp = Jt + 3 * m, *rm = rp + m;
  CHECK_OK(st_pose_residuals(p, q, t, res, Jq, Jt));
  CHECK(st_pose_problem_num_samples(p) > 10 * NP);
  /* the residual without Jacobians is the same number */
  CHECK_OK(st_pose_residuals(p, q, t, rp, NULL, NULL));
  for (int k = 0; k < m; k++) CHECK(rp[k] == res[k]);
  /* central differences over each of the 7 ambient coordinates; the
   * float field has ReLU kinks and hash-cell faces a step may cross, so
   * the check is per residual row: most rows must agree tightly, and the
   * whole matrix to a few percent */
  const double h = getenv("ST_POSE_FD_H") ? atof(getenv("ST_POSE_FD_H")) : 3e-5;
  double *FD = malloc(7 * m * sizeof(double));
  for (int v = 0; v < 7; v++) {
    double qp[4], qm[4], tp[3], tm[3];
    memcpy(qp, q, sizeof qp), memcpy(qm, q, sizeof qm), memcpy(tp, t, sizeof tp), memcpy(tm, t, sizeof tm);
    if (v < 4)
      qp[v] += h, qm[v] -= h;
    else
      tp[v - 4] += h, tm[v - 4] -= h;
    CHECK_OK(st_pose_residuals(p, qp, tp, rp, NULL, NULL));
    CHECK_OK(st_pose_residuals(p, qm, tm, rm, NULL, NULL));
    for (int k = 0; k < m; k++) FD[7 * k + v] = (rp[k] - rm[k]) / (2 * h);
  }
  double num = 0, den = 0, jmax = 0;
  int good = 0;
  for (int k = 0; k < m; k++) {
    double e = 0, a = 0;
    for (int v = 0; v < 7; v++) {
      double an = v < 4 ? Jq[4 * k + v] : Jt[3 * k + (v - 4)];
      e += (FD[7 * k + v] - an) * (FD[7 * k + v] - an), a += an * an;
      jmax = fmax(jmax, fabs(an));
    }
    num += e, den += a;
    good += sqrt(e) <= 2e-2 * sqrt(a) + 5e-3; /* float noise of the FD: ~1e-7 / h */
  }
  free(FD);
  CHECK_MSG(good >= 0.9 * m, "vd %d kind %d: only %d of %d rows agree to 2%%", vd, kind, good, m);
  CHECK_MSG(sqrt(num) <= 0.015 * sqrt(den), "vd %d kind %d: |FD - J| / |J| = %.3g", vd, kind, sqrt(num / den));
  printf("  vd %d kind %d rawnerf %d: %d/%d rows within 2%%, ", vd, kind, rawnerf, good, m);
  printf("relative Jacobian error %.3g (|J| %.3g, max %.3g)\n", sqrt(num / den), sqrt(den), jmax);
  CHECK(den > 0);
  /* the quaternion Jacobian has no radial part (R uses q/|q|) */
  for (int k = 0; k < m; k++) {
    double d = 0;
    for (int j = 0; j < 4; j++) d += Jq[4 * k + j] * q[j];
    CHECK_NEAR(d, 0, 1e-9 * (1 + jmax));
  }
  free(res);
  st_pose_problem_free(p);
  st_occ_free(occ);
  st_field_free(f);
}

ST_TEST(jacobian_vs_numeric) {
  check_jacobian(0, ST_MEDIUM_6, 0);
  check_jacobian(1, ST_MEDIUM_6, 1);
  check_jacobian(0, ST_MEDIUM_NONE, 1);
  check_jacobian(1, ST_MEDIUM_3, 0);
  /* the medium also depends on where the ray starts: the camera centre */
  test_origin = 1;
  check_jacobian(0, ST_MEDIUM_6, 0);
  check_jacobian(1, ST_MEDIUM_1, 1);
  test_origin = 0;
}

/* ---- refinement on a scene whose true poses are known exactly ----
 * The "scene" is a frozen field (a volumetric cloud with structure at every
 * hash level) and its targets are the field's own renders at the true poses,
 * so the truth is a zero of the photometric cost: refinement from the truth
 * must stay there and refinement from a perturbed pose must come back. */

typedef struct {
  st_field *f;
  st_occupancy *occ;
  st_scene_norm norm;
  st_camera cam;
  int nimg;
  double qt[4 * 4], tt[3 * 4]; /* true world-to-camera poses */
  st_pose_problem *P[4];
} scene;

/* camera at C looking at the origin (COLMAP: x right, y down, z forward) */
static void look_at(const double C[3], double q[4], double t[3]) {
  double z[3] = {-C[0], -C[1], -C[2]}, up[3] = {0, 0, 1}, x[3], y[3];
  double n = sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]);
  for (int k = 0; k < 3; k++) z[k] /= n;
  x[0] = z[1] * up[2] - z[2] * up[1], x[1] = z[2] * up[0] - z[0] * up[2], x[2] = z[0] * up[1] - z[1] * up[0];
  n = sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2]);
  for (int k = 0; k < 3; k++) x[k] /= n;
  y[0] = z[1] * x[2] - z[2] * x[1], y[1] = z[2] * x[0] - z[0] * x[2], y[2] = z[0] * x[1] - z[1] * x[0];
  double R[9] = {x[0], x[1], x[2], y[0], y[1], y[2], z[0], z[1], z[2]};
  st_rotmat_to_quat(R, q);
  for (int k = 0; k < 3; k++) t[k] = -(R[3 * k] * C[0] + R[3 * k + 1] * C[1] + R[3 * k + 2] * C[2]);
}

static void camera_center(const double q[4], const double t[3], double C[3]) {
  double R[9];
  st_quat_to_rotmat(q, R);
  for (int k = 0; k < 3; k++) C[k] = -(R[k] * t[0] + R[3 + k] * t[1] + R[6 + k] * t[2]);
}

/* Turns a world-to-camera pose by `deg` about a random axis and moves its
 * centre by `shift` along a random direction (draws: axis, then direction). */
static void perturb_pose(st_rng *r, double q[4], double t[3], double deg, double shift) {
  double ax[3], dq[4], qn[4], C[3], R[9], dc[3];
  for (int k = 0; k < 3; k++) ax[k] = st_rng_f32(r) - 0.5;
  quat_from_axis_angle(ax, deg * M_PI / 180.0, dq);
  qmul(dq, q, qn);
  camera_center(q, t, C);
  for (int k = 0; k < 3; k++) dc[k] = st_rng_f32(r) - 0.5;
  double n = sqrt(dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2]);
  for (int k = 0; k < 3; k++) C[k] += shift * dc[k] / n;
  memcpy(q, qn, sizeof qn);
  st_quat_to_rotmat(qn, R);
  for (int k = 0; k < 3; k++) t[k] = -(R[3 * k] * C[0] + R[3 * k + 1] * C[1] + R[3 * k + 2] * C[2]);
}

static int scene_init(scene *S, int npix, float noise) {
  memset(S, 0, sizeof *S);
  S->f = make_field(0, ST_MEDIUM_6, 21);
  CHECK_OK(st_occ_create(&S->occ, 16));
  if (!S->f || !S->occ) return 0;
  /* contrast: a textured cloud (colour MLP x2.5, density MLP x1.6) so
   * every pose direction changes the render */
  {
    float *p2 = st_field_params(S->f, 2), *p1 = st_field_params(S->f, 1);
    size_t n2 = st_field_param_count(S->f, 2), n1 = st_field_param_count(S->f, 1);
    for (size_t k = 0; k < n2; k++) p2[k] *= 2.5f;
    for (size_t k = 0; k < n1; k++) p1[k] *= 1.6f;
  }
  S->norm.scale = 1.0;
  S->norm.R[0] = S->norm.R[4] = S->norm.R[8] = 1.0;
  pinhole(&S->cam, 64, 48, 48);
  S->nimg = 3;
  for (int i = 0; i < S->nimg; i++) {
    double a = 0.5 * i, C[3] = {1.6 * cos(a), 1.6 * sin(a), 0.3};
    look_at(C, S->qt + 4 * i, S->tt + 3 * i);
  }
  st_pose_options po;
  st_pose_options_default(&po);
  po.rawnerf = 0;
  /* no early termination: the sample where T drops below t_min moves in
   * discrete steps with the pose, a small jump in the cost that is of the
   * order of the cost differences near the noise-limited optimum */
  po.t_min = 0;
  double *uv = malloc(2 * npix * sizeof(double)), *r = malloc(3 * npix * sizeof(double));
  float *tg = malloc(3 * npix * sizeof(float));
  st_rng rng;
  st_rng_seed(&rng, 9, 9);
  for (int i = 0; i < S->nimg; i++) {
    for (int k = 0; k < npix; k++) {
      uv[2 * k] = 64 * st_rng_f32(&rng), uv[2 * k + 1] = 48 * st_rng_f32(&rng);
      for (int c = 0; c < 3; c++) tg[c * npix + k] = 0.0f;
    }
    /* targets: the render at the true pose (residual against 0 = rgb) */
    st_pose_problem *p0 = NULL;
    CHECK_OK(st_pose_problem_create(&p0, S->f, S->occ, &S->norm, &S->cam, npix, uv, tg, 0.05f, 4.0f, &po));
    CHECK_OK(st_pose_residuals(p0, S->qt + 4 * i, S->tt + 3 * i, r, NULL, NULL));
    for (int k = 0; k < npix; k++)
      for (int c = 0; c < 3; c++) tg[c * npix + k] = (float)r[3 * k + c] + noise * (2 * st_rng_f32(&rng) - 1);
    st_pose_problem_free(p0);
    CHECK_OK(st_pose_problem_create(&S->P[i], S->f, S->occ, &S->norm, &S->cam, npix, uv, tg, 0.05f, 4.0f, &po));
  }
  free(uv), free(r), free(tg);
  return 1;
}

static void scene_free(scene *S) {
  for (int i = 0; i < S->nimg; i++) st_pose_problem_free(S->P[i]);
  st_occ_free(S->occ);
  st_field_free(S->f);
}

/* Solves with pose 0 held; returns the largest rotation (deg) and centre
 * error over the free poses after the solve in *rot / *cen. */
static void scene_solve(scene *S, double *q, double *t, double *rot, double *cen) {
  st_ba *ba = NULL;
  CHECK_OK(st_ba_create(&ba, (size_t)S->nimg, q, t));
  if (!ba) return;
  for (int i = 0; i < S->nimg; i++) CHECK_OK(st_pose_add_to_ba(S->P[i], ba, (size_t)i, 1, 0.05));
  st_ba_set_pose_constant(ba, 0);
  st_ba_options o;
  st_ba_options_default(&o);
  o.max_iterations = 20;
  o.num_threads = 1;
  o.verbose = getenv("ST_POSE_VERBOSE") != NULL;
  st_ba_summary s;
  CHECK_OK(st_ba_solve(ba, &o, &s));
  CHECK(s.usable);
  st_ba_free(ba);
  *rot = *cen = 0;
  for (int i = 1; i < S->nimg; i++) {
    double Ca[3], Cb[3];
    camera_center(q + 4 * i, t + 3 * i, Ca);
    camera_center(S->qt + 4 * i, S->tt + 3 * i, Cb);
    double d = sqrt((Ca[0] - Cb[0]) * (Ca[0] - Cb[0]) + (Ca[1] - Cb[1]) * (Ca[1] - Cb[1]) +
                    (Ca[2] - Cb[2]) * (Ca[2] - Cb[2]));
    *rot = fmax(*rot, st_pose_rotation_deg(q + 4 * i, S->qt + 4 * i));
    *cen = fmax(*cen, d);
  }
}

ST_TEST(true_poses_stay_put) {
  scene S;
  /* noise (+-5e-4 uniform) on the targets: the truth is no longer an exact
   * zero of the cost, so the solver has a gradient to follow.  This random
   * cloud is a weakly conditioned scene (a rotation + sideways shift barely
   * changes the cost): the drift is linear in the noise, ~0.2 degree at
   * +-0.005, and its exact value depends on float rounding in the path */
  if (!scene_init(&S, 200, 0.0005f)) return;
  double q[16], t[12], rot, cen;
  memcpy(q, S.qt, sizeof q), memcpy(t, S.tt, sizeof t);
  scene_solve(&S, q, t, &rot, &cen);
  printf("  from the truth (noise +-5e-4): largest change %.3g deg, %.3g units (scene extent ~3.2)\n", rot, cen);
  /* bound: 0.1 degree and 5e-3 normalised units (0.16% of the extent);
   * observed 0.02 deg / 6.8e-4 (the noise-limited optimum) */
  CHECK(rot < 0.1);
  CHECK(cen < 5e-3);
  CHECK(rot > 0); /* it did move: the noise is felt */
  scene_free(&S);
}

ST_TEST(perturbed_pose_comes_back) {
  scene S;
  if (!scene_init(&S, 200, 0.0005f)) return;
  double q[16], t[12], rot0 = 0, cen0 = 0, rot, cen;
  memcpy(q, S.qt, sizeof q), memcpy(t, S.tt, sizeof t);
  /* 1 degree about a random axis and 2% of the extent (3.2) off the centre */
  st_rng r;
  st_rng_seed(&r, 5, 5);
  for (int i = 1; i < S.nimg; i++) {
    double C[3];
    perturb_pose(&r, q + 4 * i, t + 3 * i, 1.0, 0.02 * 3.2);
    rot0 = fmax(rot0, st_pose_rotation_deg(q + 4 * i, S.qt + 4 * i));
    double Ct[3];
    camera_center(S.qt + 4 * i, S.tt + 3 * i, Ct);
    camera_center(q + 4 * i, t + 3 * i, C);
    cen0 = fmax(cen0, sqrt((C[0] - Ct[0]) * (C[0] - Ct[0]) + (C[1] - Ct[1]) * (C[1] - Ct[1]) +
                           (C[2] - Ct[2]) * (C[2] - Ct[2])));
  }
  CHECK_NEAR(rot0, 1.0, 1e-6);
  CHECK_NEAR(cen0, 0.064, 1e-6);
  scene_solve(&S, q, t, &rot, &cen);
  printf("  perturbed %.3g deg / %.3g units -> %.3g deg / %.3g units\n", rot0, cen0, rot, cen);
  /* stated factor: at least 10x closer in both (observed 1 -> 0.037 deg,
   * 0.064 -> 0.0014 units: the noise-limited optimum) */
  CHECK(rot < rot0 / 10);
  CHECK(cen < cen0 / 10);
  scene_free(&S);
}

/* ---- the CLI on a tiny simulated scene: outputs, COLMAP reads them, skip ---- */

static const char *colmap_bin(void) {
  const char *c = getenv("SEATHRU_COLMAP");
  return c && *c ? c : "colmap";
}

static char *slurp(const char *path) {
  FILE *fp = fopen(path, "rb");
  if (!fp) return NULL;
  fseek(fp, 0, SEEK_END);
  long n = ftell(fp);
  fseek(fp, 0, SEEK_SET);
  char *b = malloc((size_t)n + 1);
  if (b && fread(b, 1, (size_t)n, fp) != (size_t)n) n = 0;
  if (b) b[n] = 0;
  fclose(fp);
  return b;
}

ST_TEST(cli_refine_poses) {
  const char *d = st_test_tmpdir("refine_poses_cli"), *B = st_test_cli();
  CHECK(st_test_system("%s simulate --output_path %s/ws --num_images 5 --width 40 --height 30 --quiet 1", B, d) == 0);
  CHECK(st_test_system("%s train --workspace_path %s/ws --linear_image_path %s/ws/linear --input_path "
                       "%s/ws/sparse_gt/0 --output_path %s/M --max_iterations 20 --batch_rays 128 "
                       "--hash_table_log2 12 --occupancy_resolution 16 --quiet 1 > /dev/null",
                       B, d, d, d, d) == 0);
  const char *common = "--pixels_per_image 48 --max_iterations 3 --quiet 1";
  CHECK(st_test_system("%s refine_poses --model_path %s/M --workspace_path %s/ws --linear_image_path %s/ws/linear "
                       "--output_path %s/out %s --min_gain 0 > %s/out.log",
                       B, d, d, d, d, common, d) == 0);
  /* COLMAP itself reads the BIN model, and ours reads both */
  CHECK(st_test_system("%s model_analyzer --path %s/out > %s/analyzer.log 2>&1", colmap_bin(), d, d) == 0);
  char p[4096];
  snprintf(p, sizeof p, "%s/analyzer.log", d);
  char *log = slurp(p);
  CHECK(log && strstr(log, "Registered images: 5"));
  free(log);
  st_model a, b, in;
  snprintf(p, sizeof p, "%s/out", d);
  CHECK_OK(st_model_read(&a, p, ST_MODEL_BIN));
  snprintf(p, sizeof p, "%s/out/txt", d);
  CHECK_OK(st_model_read(&b, p, ST_MODEL_TXT));
  snprintf(p, sizeof p, "%s/M/sparse", d);
  CHECK_OK(st_model_read(&in, p, ST_MODEL_AUTO));
  CHECK(a.num_images == 5 && b.num_images == 5 && in.num_images == 5);
  for (size_t i = 0; i < a.num_images && i < b.num_images && i < in.num_images; i++)
    for (int k = 0; k < 4; k++) CHECK_NEAR(a.images[i].qvec[k], b.images[i].qvec[k], 1e-9);
  /* gauge: the first image is exactly where it was */
  for (int k = 0; k < 4; k++) CHECK(a.images[0].qvec[k] == in.images[0].qvec[k] || fabs(a.images[0].qvec[k] - in.images[0].qvec[k]) < 1e-15);
  for (int k = 0; k < 3; k++) CHECK(a.images[0].tvec[k] == in.images[0].tvec[k]);
  snprintf(p, sizeof p, "%s/out/refine_report.json", d);
  char *js = slurp(p);
  CHECK(js && strstr(js, "\"skipped\": false") && strstr(js, "\"reprojection_rmse_after\"") &&
        strstr(js, "\"rotation_change_deg\""));
  free(js);
  snprintf(p, sizeof p, "%s/out/refine_report.csv", d);
  char *cs = slurp(p);
  int lines = 0;
  for (char *c = cs; c && *c; c++) lines += *c == '\n';
  CHECK(lines == 6); /* header + 5 images */
  free(cs);
  st_model_free(&a);
  st_model_free(&b);
  /* an unreachable gain threshold: skipped, said so, input poses written */
  CHECK(st_test_system("%s refine_poses --model_path %s/M --workspace_path %s/ws --linear_image_path %s/ws/linear "
                       "--output_path %s/skip %s --min_gain 1 > %s/skip.log",
                       B, d, d, d, d, common, d) == 0);
  snprintf(p, sizeof p, "%s/skip.log", d);
  log = slurp(p);
  CHECK(log && strstr(log, "skipped"));
  free(log);
  snprintf(p, sizeof p, "%s/skip/refine_report.json", d);
  js = slurp(p);
  CHECK(js && strstr(js, "\"skipped\": true"));
  free(js);
  snprintf(p, sizeof p, "%s/skip", d);
  CHECK_OK(st_model_read(&a, p, ST_MODEL_BIN));
  for (size_t i = 0; i < a.num_images && i < in.num_images; i++) {
    for (int k = 0; k < 4; k++) CHECK_NEAR(a.images[i].qvec[k], in.images[i].qvec[k], 1e-15);
    for (int k = 0; k < 3; k++) CHECK(a.images[i].tvec[k] == in.images[i].tvec[k]);
  }
  st_model_free(&a);
  st_model_free(&in);
  /* --refine_intrinsics: a focal length 2 % off comes back through the
   * reprojection residuals (points held: photometric weight 0) */
  {
    st_model fm;
    snprintf(p, sizeof p, "%s/ws/sparse_gt/0", d);
    CHECK_OK(st_model_read(&fm, p, ST_MODEL_AUTO));
    const double f_true = fm.cameras[0].params[0];
    for (size_t c = 0; c < fm.num_cameras; c++) fm.cameras[c].params[0] *= 1.02;
    snprintf(p, sizeof p, "%s/focal", d);
    CHECK_OK(st_test_system("mkdir -p %s", p));
    CHECK_OK(st_model_write(&fm, p, ST_MODEL_BIN));
    st_model_free(&fm);
    CHECK(st_test_system("%s refine_poses --model_path %s/M --workspace_path %s/ws --input_path %s/focal "
                         "--output_path %s/focal_out --refine_intrinsics 1 --photometric_weight 0 "
                         "--max_iterations 20 --min_gain 0 --quiet 1 > /dev/null",
                         B, d, d, d, d) == 0);
    snprintf(p, sizeof p, "%s/focal_out", d);
    CHECK_OK(st_model_read(&fm, p, ST_MODEL_BIN));
    double f1 = fm.num_cameras ? fm.cameras[0].params[0] : 0;
    printf("  refine_intrinsics: focal %.4f -> %.4f (true %.4f)\n", 1.02 * f_true, f1, f_true);
    CHECK(fabs(f1 - f_true) < 0.1 * fabs(0.02 * f_true));
    st_model_free(&fm);
  }
  /* bad options */
  CHECK(st_test_system("%s refine_poses --model_path %s/M --workspace_path %s/ws --output_path %s/bad "
                       "--photometric_weight 0 --reprojection_weight 0 2> /dev/null", B, d, d, d) != 0);
}

/* ---- seathru train --refine_poses 1: alternation, resume, skip ---- */

/* Mean rotation (degrees) and centre distance of a model's images against
 * the truth's (same names), over images 1.. (image 0 is the gauge), after
 * the one freedom the gauge leaves: a scale about image 0's centre (least
 * squares), which the field fixes only as far as it is trained. */
static void pose_error(const st_model *m, const st_model *gt, double *rot, double *cen) {
  *rot = *cen = 0;
  double g0[3], m0[3], num = 0, den = 0;
  st_image_center(&gt->images[0], g0);
  int64_t j0 = st_model_find_image_by_name(m, gt->images[0].name);
  if (j0 < 0) return;
  st_image_center(&m->images[j0], m0);
  for (int pass = 0; pass < 2; pass++) {
    double sc = pass && den > 0 ? num / den : 1.0;
    size_t n = 0;
    for (size_t i = 1; i < gt->num_images; i++) {
      int64_t j = st_model_find_image_by_name(m, gt->images[i].name);
      if (j < 0) continue;
      double a[3], b[3], e = 0;
      st_image_center(&m->images[j], a);
      st_image_center(&gt->images[i], b);
      for (int k = 0; k < 3; k++) {
        double u = a[k] - m0[k], v = b[k] - g0[k];
        if (!pass) num += u * v, den += u * u;
        e += (sc * u - v) * (sc * u - v);
      }
      if (pass) *rot += st_pose_rotation_deg(m->images[j].qvec, gt->images[i].qvec), *cen += sqrt(e);
      n++;
    }
    if (pass && n) *rot /= (double)n, *cen /= (double)n;
  }
}

ST_TEST(cli_train_refine_poses) {
  const char *d = st_test_tmpdir("train_refine_poses"), *B = st_test_cli();
  char p[4096], q[4096];
  CHECK(st_test_system("%s simulate --output_path %s/ws --num_images 6 --width 48 --height 36 --quiet 1", B, d) == 0);
  st_model gt, pert;
  snprintf(p, sizeof p, "%s/ws/sparse_gt/0", d);
  CHECK_OK(st_model_read(&gt, p, ST_MODEL_AUTO));
  CHECK_OK(st_model_copy(&pert, &gt));
  /* every image but the first: 1 degree about a random axis, the centre
   * moved by 2 % of the camera box diagonal */
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t i = 0; i < gt.num_images; i++) {
    double c[3];
    st_image_center(&gt.images[i], c);
    for (int k = 0; k < 3; k++) lo[k] = fmin(lo[k], c[k]), hi[k] = fmax(hi[k], c[k]);
  }
  double ext = sqrt((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) +
                    (hi[2] - lo[2]) * (hi[2] - lo[2]));
  st_rng rng;
  st_rng_seed(&rng, 5, 1);
  for (size_t i = 1; i < pert.num_images; i++)
    perturb_pose(&rng, pert.images[i].qvec, pert.images[i].tvec, 1.0, 0.02 * ext);
  snprintf(p, sizeof p, "%s/pert", d);
  CHECK_OK(st_test_system("mkdir -p %s", p));
  CHECK_OK(st_model_write(&pert, p, ST_MODEL_TXT));
  double rot0, cen0;
  pose_error(&pert, &gt, &rot0, &cen0);
  const char *common = "--max_iterations 60 --batch_rays 256 --hash_table_log2 12 --occupancy_resolution 16 "
                       "--refine_poses 1 --refine_poses_rounds 2 --refine_pixels_per_image 64 "
                       "--refine_max_iterations 10 --quiet 1";
  /* killed between the rounds (pauses at 1/6 and 1/3: 10 and 20), then resumed */
  CHECK(st_test_system("%s train --workspace_path %s/ws --linear_image_path %s/ws/linear --input_path %s/pert "
                       "--output_path %s/M %s --refine_min_gain 0 --stop_at_iteration 15 > %s/a.log",
                       B, d, d, d, d, common, d) == 0);
  snprintf(q, sizeof q, "%s/M/sparse_refined/rounds.json", d);
  char *js = slurp(q);
  CHECK(js && strstr(js, "\"rounds_done\": 1") && strstr(js, "\"skipped\": false"));
  free(js);
  snprintf(q, sizeof q, "%s/a.log", d);
  char *log = slurp(q);
  CHECK(log && strstr(log, "pose refinement round 0 at iteration 0") && strstr(log, "(SfM tracks only)") &&
        strstr(log, "pose refinement round 1 at iteration 10"));
  free(log);
  CHECK(st_test_system("%s train --workspace_path %s/ws --linear_image_path %s/ws/linear --input_path %s/pert "
                       "--output_path %s/M %s --refine_min_gain 0 --resume 1 > %s/b.log",
                       B, d, d, d, d, common, d) == 0);
  snprintf(q, sizeof q, "%s/b.log", d);
  log = slurp(q);
  CHECK(log && !strstr(log, "round 0 at") && !strstr(log, "round 1 at") &&
        strstr(log, "pose refinement round 2 at iteration 20"));
  free(log);
  snprintf(q, sizeof q, "%s/M/sparse_refined/rounds.json", d);
  js = slurp(q);
  CHECK(js && strstr(js, "\"rounds_done\": 2"));
  free(js);
  /* training ended on the refined poses: M/sparse holds them, closer to the
   * truth than the input (the exact SfM tracks of sparse_gt pull them back;
   * stated factor 3) */
  st_model out, ref;
  snprintf(q, sizeof q, "%s/M/sparse", d);
  CHECK_OK(st_model_read(&out, q, ST_MODEL_AUTO));
  snprintf(q, sizeof q, "%s/M/sparse_refined", d);
  CHECK_OK(st_model_read(&ref, q, ST_MODEL_BIN));
  double rot1, cen1;
  pose_error(&out, &gt, &rot1, &cen1);
  printf("  train --refine_poses: rotation %.4f -> %.4f deg, centre %.4g -> %.4g (extent %.3g)\n", rot0, rot1, cen0,
         cen1, ext);
  CHECK(rot1 < rot0 / 3 && cen1 < cen0 / 3);
  for (size_t i = 0; i < out.num_images && i < ref.num_images; i++)
    for (int k = 0; k < 3; k++) CHECK_NEAR(out.images[i].tvec[k], ref.images[i].tvec[k], 1e-12);
  st_model_free(&out);
  st_model_free(&ref);
  /* an unreachable gain (and no round 0 on the tracks): the first round is
   * skipped, said so, no second round, and training ends on the input poses */
  CHECK(st_test_system("%s train --workspace_path %s/ws --linear_image_path %s/ws/linear --input_path %s/pert "
                       "--output_path %s/S %s --refine_min_gain 1 --refine_tracks_first 0 > %s/s.log",
                       B, d, d, d, d, common, d) == 0);
  snprintf(q, sizeof q, "%s/s.log", d);
  log = slurp(q);
  CHECK(log && strstr(log, "skipped") && !strstr(log, "round 2"));
  free(log);
  snprintf(q, sizeof q, "%s/S/sparse_refined/rounds.json", d);
  js = slurp(q);
  CHECK(js && strstr(js, "\"skipped\": true"));
  free(js);
  snprintf(q, sizeof q, "%s/S/sparse", d);
  CHECK_OK(st_model_read(&out, q, ST_MODEL_AUTO));
  for (size_t i = 0; i < out.num_images && i < pert.num_images; i++)
    for (int k = 0; k < 3; k++) CHECK(out.images[i].tvec[k] == pert.images[i].tvec[k]);
  st_model_free(&out);
  /* bad option values are refused */
  CHECK(st_test_system("%s train --workspace_path %s/ws --output_path %s/bad --refine_poses 1 --refine_poses_rounds 0 "
                       "2> /dev/null",
                       B, d, d) != 0);
  st_model_free(&gt);
  st_model_free(&pert);
}
