/* Ceres adapter: reprojection BA recovers perturbed poses exactly, intrinsics
 * refinement recovers a focal length, and caller-defined residuals with
 * analytic Jacobians drive a rotation to its target. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "colmap_ext/st_ceres.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_rng.h"
#include "tests/st_test.h"

enum { NPOSE = 4, NPT = 60 };

static void axis_angle_quat(const double axis[3], double ang, double q[4]) {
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

static void setup(st_rng *rng, double *q, double *t, double *X, st_camera *cam) {
  *cam = (st_camera){.camera_id = 1, .model_id = ST_CAM_SIMPLE_RADIAL, .width = 640, .height = 480,
                     .params = {500, 320, 240, -0.05}};
  for (int i = 0; i < NPOSE; i++) {
    double axis[3] = {0.1 * i, 1, 0.2};
    axis_angle_quat(axis, 0.1 * (i - 1.5), q + 4 * i);
    t[3 * i] = 0.3 * i - 0.5, t[3 * i + 1] = 0.1 * i, t[3 * i + 2] = 0.2;
  }
  for (int j = 0; j < NPT; j++) {
    X[3 * j] = 2 * st_rng_f64(rng) - 1;
    X[3 * j + 1] = 1.5 * st_rng_f64(rng) - 0.75;
    X[3 * j + 2] = 4 + 2 * st_rng_f64(rng);
  }
}

static void observe(const st_camera *cam, const double *q, const double *t, const double *X, int i, int j, double uv[2]) {
  double R[9], xc[3];
  st_quat_to_rotmat(q + 4 * i, R);
  for (int r = 0; r < 3; r++)
    xc[r] = R[3 * r] * X[3 * j] + R[3 * r + 1] * X[3 * j + 1] + R[3 * r + 2] * X[3 * j + 2] + t[3 * i + r];
  st_camera_project(cam, xc, uv);
}

ST_TEST(reprojection_recovers_poses) {
  st_rng rng;
  st_rng_seed(&rng, 7, 1);
  double q[4 * NPOSE], t[3 * NPOSE], X[3 * NPT], qt[4 * NPOSE], tt[3 * NPOSE];
  st_camera cam;
  setup(&rng, qt, tt, X, &cam);
  memcpy(q, qt, sizeof q);
  memcpy(t, tt, sizeof t);
  /* Perturb every pose but the first by ~1 degree and a few percent. */
  for (int i = 1; i < NPOSE; i++) {
    double d[4], axis[3] = {st_rng_normal(&rng), st_rng_normal(&rng), st_rng_normal(&rng)}, o[4];
    axis_angle_quat(axis, 0.02, d);
    qmul(d, q + 4 * i, o);
    memcpy(q + 4 * i, o, sizeof o);
    for (int k = 0; k < 3; k++) t[3 * i + k] += 0.05 * st_rng_normal(&rng);
  }
  st_ba *ba;
  CHECK_OK(st_ba_create(&ba, NPOSE, q, t));
  for (int i = 0; i < NPOSE; i++)
    for (int j = 0; j < NPT; j++) {
      double uv[2];
      observe(&cam, qt, tt, X, i, j, uv);
      CHECK_OK(st_ba_add_reprojection(ba, (size_t)i, &cam, X + 3 * j, uv, 1.0));
    }
  st_ba_set_pose_constant(ba, 0);
  st_ba_set_points_constant(ba, 1);
  st_ba_options o;
  st_ba_options_default(&o);
  o.num_threads = 1;
  st_ba_summary s;
  CHECK_OK(st_ba_solve(ba, &o, &s));
  st_ba_free(ba);
  CHECK(s.final_cost < 1e-12 && s.initial_cost > 1.0);
  for (int i = 0; i < 4 * NPOSE; i++) CHECK_NEAR(fabs(q[i]), fabs(qt[i]), 1e-8);
  for (int i = 0; i < 3 * NPOSE; i++) CHECK_NEAR(t[i], tt[i], 1e-8);
}

ST_TEST(intrinsics_refinement_recovers_focal) {
  st_rng rng;
  st_rng_seed(&rng, 9, 1);
  double q[4 * NPOSE], t[3 * NPOSE], X[3 * NPT];
  st_camera cam;
  setup(&rng, q, t, X, &cam);
  double uvs[NPOSE * NPT * 2];
  for (int i = 0; i < NPOSE; i++)
    for (int j = 0; j < NPT; j++) observe(&cam, q, t, X, i, j, uvs + 2 * (i * NPT + j));
  st_camera est = cam;
  est.params[0] = 520;
  est.params[3] = 0.0;
  st_ba *ba;
  CHECK_OK(st_ba_create(&ba, NPOSE, q, t));
  CHECK_OK(st_ba_refine_intrinsics(ba, &est));
  for (int i = 0; i < NPOSE; i++)
    for (int j = 0; j < NPT; j++) CHECK_OK(st_ba_add_reprojection(ba, (size_t)i, &est, X + 3 * j, uvs + 2 * (i * NPT + j), 0));
  for (int i = 0; i < NPOSE; i++) st_ba_set_pose_constant(ba, (size_t)i);
  st_ba_set_points_constant(ba, 1);
  st_ba_options o;
  st_ba_options_default(&o);
  st_ba_summary s;
  CHECK_OK(st_ba_solve(ba, &o, &s));
  st_ba_free(ba);
  CHECK_NEAR(est.params[0], 500, 1e-6);
  CHECK_NEAR(est.params[3], -0.05, 1e-9);
}

/* r = R(q) v - target, 3 residuals, dr/dq from the quaternion-rotation
 * derivative written out by hand. */
typedef struct { double v[3], target[3]; int calls; } rot_user;

static int rot_residual(void *user, const double q[4], const double t[3], double *r, double *J_q, double *J_t) {
  rot_user *u = user;
  (void)t;
  u->calls++;
  double R[9];
  double n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
  double qn[4] = {q[0] / sqrt(n2), q[1] / sqrt(n2), q[2] / sqrt(n2), q[3] / sqrt(n2)};
  st_quat_to_rotmat(qn, R);
  for (int k = 0; k < 3; k++) r[k] = R[3 * k] * u->v[0] + R[3 * k + 1] * u->v[1] + R[3 * k + 2] * u->v[2] - u->target[k];
  if (J_q) {
    /* For unit q = (w, x, y, z) and p = (0, v): R v = q p q*; its derivative
     * wrt the components, from R's entries as quadratic forms in q. */
    const double w = q[0], x = q[1], y = q[2], z = q[3], a = u->v[0], b = u->v[1], c = u->v[2];
    double d[3][4] = {
        {2 * (w * a - z * b + y * c), 2 * (x * a + y * b + z * c), 2 * (-y * a + x * b + w * c), 2 * (-z * a - w * b + x * c)},
        {2 * (z * a + w * b - x * c), 2 * (y * a - x * b - w * c), 2 * (x * a + y * b + z * c), 2 * (w * a - z * b + y * c)},
        {2 * (-y * a + x * b + w * c), 2 * (z * a + w * b - x * c), 2 * (-w * a + z * b - y * c), 2 * (x * a + y * b + z * c)}};
    for (int k = 0; k < 3; k++)
      for (int j = 0; j < 4; j++) J_q[4 * k + j] = d[k][j];
  }
  if (J_t) memset(J_t, 0, 9 * sizeof(double));
  return 0;
}

ST_TEST(callback_residuals_with_analytic_jacobians) {
  double axis[3] = {0.3, -1, 0.5}, qt[4];
  axis_angle_quat(axis, 0.4, qt);
  rot_user u[3] = {{{1, 0, 0}, {0}, 0}, {{0, 1, 0}, {0}, 0}, {{0, 0, 1}, {0}, 0}};
  double R[9];
  st_quat_to_rotmat(qt, R);
  for (int i = 0; i < 3; i++)
    for (int k = 0; k < 3; k++) u[i].target[k] = R[3 * k] * u[i].v[0] + R[3 * k + 1] * u[i].v[1] + R[3 * k + 2] * u[i].v[2];
  /* Check the hand-written Jacobian against central differences first. */
  double q0[4] = {0.9, 0.1, -0.3, 0.2}, n = 0;
  for (int k = 0; k < 4; k++) n += q0[k] * q0[k];
  for (int k = 0; k < 4; k++) q0[k] /= sqrt(n);
  double r[3], J[12], Jt[9], t0[3] = {0, 0, 0};
  rot_residual(&u[0], q0, t0, r, J, Jt);
  for (int j = 0; j < 4; j++) {
    double qp[4], qm[4], rp[3], rm[3];
    memcpy(qp, q0, sizeof qp), memcpy(qm, q0, sizeof qm);
    qp[j] += 1e-6, qm[j] -= 1e-6;
    /* the residual normalises q, so compare on the tangent of the unit sphere */
    rot_residual(&u[0], qp, t0, rp, NULL, NULL);
    rot_residual(&u[0], qm, t0, rm, NULL, NULL);
    double proj = 0;
    for (int k = 0; k < 4; k++) proj += q0[k] * (k == j);
    for (int k = 0; k < 3; k++) {
      double analytic_tangent = J[4 * k + j];
      for (int l = 0; l < 4; l++) analytic_tangent -= J[4 * k + l] * q0[l] * proj;
      CHECK_NEAR((rp[k] - rm[k]) / 2e-6, analytic_tangent, 1e-6);
    }
  }
  double q[4] = {1, 0, 0, 0}, t[3] = {0, 0, 0};
  st_ba *ba;
  CHECK_OK(st_ba_create(&ba, 1, q, t));
  for (int i = 0; i < 3; i++) CHECK_OK(st_ba_add_pose_residuals(ba, 0, 3, rot_residual, &u[i], 0));
  st_ba_options o;
  st_ba_options_default(&o);
  o.num_threads = 1;
  st_ba_summary s;
  CHECK_OK(st_ba_solve(ba, &o, &s));
  st_ba_free(ba);
  double sgn = q[0] * qt[0] < 0 ? -1 : 1;
  for (int k = 0; k < 4; k++) CHECK_NEAR(q[k] * sgn, qt[k], 1e-8);
  CHECK(u[0].calls > 1);
}

/* rot_residual that takes 20 ms a call: a solver that ignores its time
 * limit runs every iteration. */
static int slow_rot_residual(void *user, const double q[4], const double t[3], double *r, double *J_q, double *J_t) {
  struct timespec ts = {0, 20 * 1000 * 1000};
  nanosleep(&ts, NULL);
  return rot_residual(user, q, t, r, J_q, J_t);
}

static int solve_rotation(double max_time_s, int *iterations, double *final_cost) {
  double axis[3] = {0.3, -1, 0.5}, qt[4], R[9];
  axis_angle_quat(axis, 2.5, qt); /* far from the start: several iterations */
  st_quat_to_rotmat(qt, R);
  rot_user u[3] = {{{1, 0, 0}, {0}, 0}, {{0, 1, 0}, {0}, 0}, {{0, 0, 1}, {0}, 0}};
  for (int i = 0; i < 3; i++)
    for (int k = 0; k < 3; k++) u[i].target[k] = R[3 * k] * u[i].v[0] + R[3 * k + 1] * u[i].v[1] + R[3 * k + 2] * u[i].v[2];
  double q[4] = {1, 0, 0, 0}, t[3] = {0, 0, 0};
  st_ba *ba;
  int rc = st_ba_create(&ba, 1, q, t);
  for (int i = 0; i < 3 && !rc; i++) rc = st_ba_add_pose_residuals(ba, 0, 3, slow_rot_residual, &u[i], 0);
  st_ba_options o;
  st_ba_options_default(&o);
  o.num_threads = 1;
  o.max_time_s = max_time_s;
  st_ba_summary s;
  if (!rc) rc = st_ba_solve(ba, &o, &s);
  st_ba_free(ba);
  *iterations = s.iterations;
  *final_cost = s.final_cost;
  return rc;
}

ST_TEST(time_limit_stops_the_solve) {
  int it_free = 0, it_lim = 0;
  double c_free = 0, c_lim = 0;
  CHECK_OK(solve_rotation(0, &it_free, &c_free));
  CHECK_OK(solve_rotation(0.05, &it_lim, &c_lim));
  /* each iteration evaluates the 3 residual blocks at >= 60 ms: a 50 ms
   * limit is passed by the first one */
  CHECK(it_free >= 4);
  CHECK(it_lim <= 2);
  CHECK(c_free < 1e-12);
  CHECK(c_lim > c_free);
}

ST_TEST(rejects_bad_poses) {
  double q[4] = {NAN, 0, 0, 0}, t[3] = {0, 0, 0};
  st_ba *ba;
  CHECK(st_ba_create(&ba, 1, q, t) == ST_ERR_RANGE);
  double q2[4] = {2, 0, 0, 0};
  CHECK(st_ba_create(&ba, 1, q2, t) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "pose 0") != NULL);
}
