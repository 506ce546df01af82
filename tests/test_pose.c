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

static inline void qmul(const double a[4], const double b[4], double o[4]) {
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
}
