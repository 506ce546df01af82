/* Per-image near/far and scene normalisation on synthetic models with known
 * answers. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "tests/st_test.h"

/* A model built by hand: npts points, images appended with add_image. */
static st_model *new_model(size_t npts, size_t max_images) {
  st_model *m = calloc(1, sizeof *m);
  m->num_cameras = 1;
  m->cameras = calloc(1, sizeof *m->cameras);
  m->cameras[0].camera_id = 1;
  m->cameras[0].model_id = ST_CAM_SIMPLE_PINHOLE;
  m->cameras[0].width = 100, m->cameras[0].height = 100;
  m->cameras[0].params[0] = 100, m->cameras[0].params[1] = 50, m->cameras[0].params[2] = 50;
  m->num_points = npts;
  m->points = calloc(npts ? npts : 1, sizeof *m->points);
  for (size_t k = 0; k < npts; k++) m->points[k].point3D_id = 1000 + 3 * k; /* sparse ids */
  m->images = calloc(max_images, sizeof *m->images);
  return m;
}

/* Image with pose (q, t) observing points first..first+count-1 (plus one
 * 2D point without a 3D point). */
static void add_image(st_model *m, const double q[4], const double t[3], size_t first, size_t count) {
  st_image_rec *im = &m->images[m->num_images];
  im->image_id = (uint32_t)(m->num_images + 1);
  memcpy(im->qvec, q, sizeof im->qvec);
  memcpy(im->tvec, t, sizeof im->tvec);
  im->camera_id = 1;
  im->num_points2D = count + 1;
  im->xy = calloc(2 * (count + 1), sizeof(double));
  im->point3D_ids = malloc((count + 1) * sizeof(uint64_t));
  for (size_t k = 0; k < count; k++) im->point3D_ids[k] = m->points[first + k].point3D_id;
  im->point3D_ids[count] = ST_INVALID_POINT3D_ID;
  m->num_images++;
}

static void free_model(st_model *m) {
  for (size_t i = 0; i < m->num_images; i++) free(m->images[i].xy), free(m->images[i].point3D_ids);
  free(m->images), free(m->points), free(m->cameras), free(m);
}

ST_TEST(percentile_known_values) {
  double v[101];
  for (int i = 0; i < 101; i++) v[i] = 101 - i; /* unsorted: 101..1 */
  CHECK_NEAR(st_percentile(v, 101, 0.1), 1.1, 1e-12);
  CHECK_NEAR(st_percentile(v, 101, 99.9), 100.9, 1e-12);
  CHECK_NEAR(st_percentile(v, 101, 50), 51, 0);
  CHECK_NEAR(st_percentile(v, 101, 0), 1, 0);
  CHECK_NEAR(st_percentile(v, 101, 100), 101, 0);
  double w[3] = {3, 1, 2};
  CHECK_NEAR(st_percentile(w, 3, 25), 1.5, 1e-15);
  CHECK_NEAR(st_percentile(w, 1, 73), 1, 0);
  CHECK(isnan(st_percentile(w, 0, 50)));
}

ST_TEST(near_far_from_observations) {
  /* points on the optical axis at z = 1..1000 */
  st_model *m = new_model(1000, 5);
  for (size_t k = 0; k < 1000; k++) m->points[k].xyz[2] = (double)(k + 1), m->points[k].xyz[0] = 0.01 * k;
  const double qid[4] = {1, 0, 0, 0}, qflip[4] = {0, 0, 1, 0}; /* 180 deg about y: z -> -z */
  add_image(m, qid, (double[]){0, 0, 0}, 0, 1000);     /* depths 1..1000 */
  add_image(m, qid, (double[]){0, 0, 5}, 0, 500);      /* depths 6..505 */
  add_image(m, qflip, (double[]){0, 0, 2000}, 0, 1000); /* depths 1999..1000 */
  add_image(m, qid, (double[]){0, 0, 0}, 0, 3);        /* too few: all points in front */
  add_image(m, qflip, (double[]){0, 0, -10}, 0, 3);    /* nothing in front: global */
  st_image_bounds b[5];
  CHECK_OK(st_bounds_images(m, NULL, b));
  /* P0.1 of 1..1000 = 1 + 0.001 * 999, P99.9 = 1 + 0.999 * 999 */
  const double p01 = 1 + 0.999, p999 = 1 + 0.999 * 999;
  CHECK(b[0].source == ST_BOUNDS_OWN && b[0].num_depths == 1000 && b[0].image_id == 1);
  CHECK_NEAR(b[0].near, 0.9 * p01, 1e-9);
  CHECK_NEAR(b[0].far, 1.1 * p999, 1e-9);
  CHECK_NEAR(b[1].near, 0.9 * (6 + 0.001 * 499), 1e-9);
  CHECK_NEAR(b[1].far, 1.1 * (6 + 0.999 * 499), 1e-9);
  CHECK_NEAR(b[2].near, 0.9 * (1000 + 0.999), 1e-9);
  CHECK_NEAR(b[2].far, 1.1 * (1000 + 0.999 * 999), 1e-9);
  CHECK(b[3].source == ST_BOUNDS_ALL_POINTS && b[3].num_depths == 1000);
  CHECK_NEAR(b[3].near, b[0].near, 1e-12);
  CHECK(b[4].source == ST_BOUNDS_GLOBAL);
  CHECK_NEAR(b[4].near, b[0].near, 1e-12);         /* smallest own near */
  CHECK_NEAR(b[4].far, b[2].far, 1e-12);           /* largest own far */
  /* plain percentiles when the factors are 1 */
  st_bounds_opts o;
  st_bounds_opts_default(&o);
  o.near_factor = o.far_factor = 1, o.near_pct = 10, o.far_pct = 90;
  CHECK_OK(st_bounds_images(m, &o, b));
  CHECK_NEAR(b[0].near, 1 + 0.1 * 999, 1e-9);
  CHECK_NEAR(b[0].far, 1 + 0.9 * 999, 1e-9);
  o.near_pct = 95;
  CHECK(st_bounds_images(m, &o, b) == ST_ERR_ARG);
  free_model(m);
}

ST_TEST(no_depth_anywhere_is_an_error) {
  st_model *m = new_model(10, 1);
  for (size_t k = 0; k < 10; k++) m->points[k].xyz[2] = -1.0 - k;
  add_image(m, (double[]){1, 0, 0, 0}, (double[]){0, 0, 0}, 0, 10);
  st_image_bounds b[1];
  CHECK(st_bounds_images(m, NULL, b) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "image 1"));
  free_model(m);
}

/* Points (i, 2i, -i), i = 0..99, plus an outlier; one camera centre outside
 * the point box on x. */
static st_model *box_model(void) {
  st_model *m = new_model(101, 2);
  for (size_t i = 0; i < 100; i++) {
    m->points[i].xyz[0] = (double)i, m->points[i].xyz[1] = 2.0 * i, m->points[i].xyz[2] = -(double)i;
  }
  m->points[100].xyz[0] = 1e6, m->points[100].xyz[1] = 1e6, m->points[100].xyz[2] = -1e6;
  /* identity rotation: C = -t */
  add_image(m, (double[]){1, 0, 0, 0}, (double[]){50, -100, 50}, 0, 100);
  add_image(m, (double[]){1, 0, 0, 0}, (double[]){-20, -100, 50}, 0, 100);
  return m;
}

ST_TEST(normalisation_box) {
  st_model *m = box_model();
  st_scene_norm n;
  double lo[3], hi[3];
  CHECK_OK(st_norm_from_model(m, NULL, &n, lo, hi));
  CHECK_OK(st_norm_validate(&n, "norm"));
  /* P1/P99 of 101 values = 2nd and 100th order statistic */
  CHECK_NEAR(lo[0], -50, 0);
  CHECK_NEAR(hi[0], 99, 0);
  CHECK_NEAR(lo[1], 2, 0);
  CHECK_NEAR(hi[1], 198, 0);
  CHECK_NEAR(lo[2], -99, 0);
  CHECK_NEAR(hi[2], -1, 0);
  CHECK_NEAR(n.scale, 1.0 / 98, 1e-15);
  CHECK_NEAR(n.center[0], 24.5, 1e-12);
  CHECK_NEAR(n.center[1], 100, 1e-12);
  CHECK_NEAR(n.center[2], -50, 1e-12);
  /* corners of the box land in [-1, 1]^3, touching on y */
  for (int c = 0; c < 8; c++) {
    const double x[3] = {c & 1 ? hi[0] : lo[0], c & 2 ? hi[1] : lo[1], c & 4 ? hi[2] : lo[2]};
    double y[3];
    st_norm_apply_point(&n, x, y);
    for (int a = 0; a < 3; a++) CHECK(fabs(y[a]) <= 1 + 1e-15);
    CHECK_NEAR(fabs(y[1]), 1, 1e-15);
  }
  /* camera centres inside; the outlier is outside */
  for (size_t i = 0; i < m->num_images; i++) {
    double c[3], y[3];
    st_image_center(&m->images[i], c);
    st_norm_apply_point(&n, c, y);
    for (int a = 0; a < 3; a++) CHECK(fabs(y[a]) <= 1);
  }
  double y[3];
  st_norm_apply_point(&n, m->points[100].xyz, y);
  CHECK(fabs(y[0]) > 1);
  /* near/far in normalised units */
  st_image_bounds b[2];
  CHECK_OK(st_bounds_images(m, NULL, b));
  st_bounds_normalize(&n, b, 2);
  CHECK_NEAR(b[0].near_norm, b[0].near / 98, 1e-15);
  CHECK_NEAR(b[1].far_norm, b[1].far / 98, 1e-15);
  /* a margin shrinks the box into [-1/margin, 1/margin] */
  st_bounds_opts o;
  st_bounds_opts_default(&o);
  o.box_margin = 1.25;
  CHECK_OK(st_norm_from_model(m, &o, &n, lo, hi));
  st_norm_apply_point(&n, hi, y);
  CHECK_NEAR(y[1], 0.8, 1e-15);
  free_model(m);
}

ST_TEST(normalisation_round_trip) {
  st_scene_norm n;
  st_norm_identity(&n);
  CHECK_OK(st_norm_validate(&n, "id"));
  /* a general similarity: rotation from a quaternion, odd scale/centre */
  const double q[4] = {0.5, 0.5, -0.5, 0.5};
  const double qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const double qu[4] = {q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn};
  st_quat_to_rotmat(qu, n.R);
  n.scale = 0.0371, n.center[0] = 12.5, n.center[1] = -7.25, n.center[2] = 300;
  CHECK_OK(st_norm_validate(&n, "rot"));
  unsigned s = 99;
  double worst = 0, worst_d = 0;
  for (int i = 0; i < 1000; i++) {
    double x[3], y[3], x2[3], d[3], e[3], d2[3];
    for (int a = 0; a < 3; a++) {
      s = s * 1103515245u + 12345u;
      x[a] = ((double)((s >> 8) & 0xffff) / 65535.0 - 0.5) * 200 + n.center[a];
      d[a] = x[a] - n.center[a];
    }
    st_norm_apply_point(&n, x, y);
    st_norm_invert_point(&n, y, x2);
    for (int a = 0; a < 3; a++) worst = fmax(worst, fabs(x2[a] - x[a]) / (1 + fabs(x[a])));
    st_norm_apply_dir(&n, d, e);
    /* y = s * R d for d = x - c */
    for (int a = 0; a < 3; a++) CHECK_NEAR(y[a], n.scale * e[a], 1e-12);
    CHECK_NEAR(sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-10);
    st_norm_invert_dir(&n, e, d2);
    for (int a = 0; a < 3; a++) worst_d = fmax(worst_d, fabs(d2[a] - d[a]));
  }
  CHECK_MSG(worst < 1e-12, "point round trip %.3g", worst);
  CHECK_MSG(worst_d < 1e-12, "direction round trip %.3g", worst_d);
  n.R[0] = -n.R[0], n.R[1] = -n.R[1], n.R[2] = -n.R[2];
  CHECK(st_norm_validate(&n, "refl") == ST_ERR_RANGE);
  n.scale = 0;
  CHECK(st_norm_validate(&n, "zero") == ST_ERR_RANGE);
}

ST_TEST(degenerate_scene_rejected) {
  st_model *m = new_model(0, 1);
  add_image(m, (double[]){1, 0, 0, 0}, (double[]){1, 2, 3}, 0, 0);
  st_scene_norm n;
  CHECK(st_norm_from_model(m, NULL, &n, NULL, NULL) == ST_ERR_RANGE);
  free_model(m);
}

/* The march start: the view's normalised near, capped at 0.5, 0.01 without one. */
ST_TEST(march_near_caps_and_falls_back) {
  st_image_bounds b;
  memset(&b, 0, sizeof b);
  b.near_norm = 0.3;
  CHECK(st_bounds_march_near(&b) == 0.3f);
  b.near_norm = 0.7;
  CHECK(st_bounds_march_near(&b) == 0.5f);
  b.near_norm = 0.0;
  CHECK(st_bounds_march_near(&b) == 0.01f);
  b.near_norm = NAN;
  CHECK(st_bounds_march_near(&b) == 0.01f);
  b.near_norm = INFINITY;
  CHECK(st_bounds_march_near(&b) == 0.01f);
  CHECK(st_bounds_march_near(NULL) == 0.01f);
}
