/* COLMAP camera models: hand-computed values, round trips, OpenCV agreement,
 * float batch agreement and validation. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_camera.h"
#include "colmap_ext/st_undistort.h"
#include "core/st_error.h"
#include "tests/st_test.h"

static st_camera make_cam(int model, uint64_t w, uint64_t h, const double *p) {
  st_camera c;
  memset(&c, 0, sizeof c);
  c.camera_id = 7;
  c.model_id = model;
  c.width = w, c.height = h;
  memcpy(c.params, p, sizeof(double) * (size_t)st_camera_model_num_params(model));
  return c;
}

/* Realistic calibrations of every model on a 640x480 image. */
static st_camera realistic(int model) {
  static const double P[ST_CAM_NUM_MODELS][12] = {
      {500, 320, 240},
      {500, 520, 321, 239},
      {500, 320, 240, -0.1},
      {500, 320, 240, -0.12, 0.03},
      {500, 505, 322, 238, -0.15, 0.05, 0.001, -0.0015},
      {300, 302, 321, 241, 0.05, -0.01, 0.002, -0.0005},
      {500, 505, 322, 238, -0.2, 0.05, 0.001, -0.001, 0.01, 0.05, 0.01, 0.001},
      {400, 402, 320, 240, 0.9},
      {300, 320, 240, 0.05},
      {300, 320, 240, 0.05, -0.01},
      {300, 302, 321, 241, 0.05, -0.01, 0.001, -0.001, 0.001, 0.0, 0.001, -0.001},
  };
  return make_cam(model, 640, 480, P[model]);
}

ST_TEST(model_names_and_sizes) {
  static const int np[ST_CAM_NUM_MODELS] = {3, 4, 4, 5, 8, 8, 12, 5, 4, 5, 12};
  for (int m = 0; m < ST_CAM_NUM_MODELS; m++) {
    CHECK(st_camera_model_num_params(m) == np[m]);
    CHECK(st_camera_model_from_name(st_camera_model_name(m)) == m);
  }
  CHECK(strcmp(st_camera_model_name(ST_CAM_THIN_PRISM_FISHEYE), "THIN_PRISM_FISHEYE") == 0);
  CHECK(st_camera_model_num_params(11) == -1 && st_camera_model_num_params(-1) == -1);
  CHECK(st_camera_model_name(11) == NULL);
  CHECK(st_camera_model_from_name("PINHOLEX") == -1 && st_camera_model_from_name(NULL) == -1);
}

ST_TEST(pinhole_closed_form) {
  const double p[] = {100, 50, 40};
  st_camera c = make_cam(ST_CAM_SIMPLE_PINHOLE, 100, 80, p);
  double d[3], uv[2];
  CHECK_OK(st_camera_unproject(&c, (double[]){50, 40}, d));
  CHECK_NEAR(d[0], 0, 1e-15);
  CHECK_NEAR(d[1], 0, 1e-15);
  CHECK_NEAR(d[2], 1, 1e-15);
  CHECK_OK(st_camera_project(&c, (double[]){1, 2, 4}, uv));
  CHECK_NEAR(uv[0], 75, 1e-12);
  CHECK_NEAR(uv[1], 90, 1e-12);
  CHECK(st_camera_project(&c, (double[]){1, 2, -4}, uv) == ST_ERR_RANGE);
  const double q[] = {100, 200, 50, 60};
  st_camera c2 = make_cam(ST_CAM_PINHOLE, 100, 120, q);
  CHECK_OK(st_camera_unproject(&c2, (double[]){150, 260}, d)); /* normalised (1, 1) */
  CHECK_NEAR(d[0], 1 / sqrt(3.0), 1e-15);
  CHECK_NEAR(d[1], 1 / sqrt(3.0), 1e-15);
  CHECK_NEAR(d[2], 1 / sqrt(3.0), 1e-15);
  CHECK_NEAR(st_camera_mean_focal(&c2), 150, 0);
  CHECK_NEAR(st_camera_mean_focal(&c), 100, 0);
}

/* Distortion values worked out by hand from COLMAP's formulas. */
ST_TEST(distortion_hand_values) {
  double uv[2];
  st_camera c = make_cam(ST_CAM_SIMPLE_RADIAL, 100, 100, (double[]){100, 50, 50, 0.1});
  CHECK_OK(st_camera_project(&c, (double[]){0.5, 0, 1}, uv)); /* r2 .25: x = .5 (1 + .025) */
  CHECK_NEAR(uv[0], 101.25, 1e-12);
  CHECK_NEAR(uv[1], 50, 1e-12);
  c = make_cam(ST_CAM_RADIAL, 100, 100, (double[]){100, 50, 50, 0.1, 0.01});
  CHECK_OK(st_camera_project(&c, (double[]){1, 0, 2}, uv)); /* .5 (1 + .025 + .000625) */
  CHECK_NEAR(uv[0], 101.28125, 1e-12);
  c = make_cam(ST_CAM_OPENCV, 100, 100, (double[]){100, 200, 50, 60, 0.1, 0, 0.01, 0.02});
  /* u = v = .5, r2 = .5: du = .025 + 2 .01 .25 + .02 (.5 + .5) = .05,
   * dv = .025 + 2 .02 .25 + .01 (.5 + .5) = .045 */
  CHECK_OK(st_camera_project(&c, (double[]){0.5, 0.5, 1}, uv));
  CHECK_NEAR(uv[0], 105, 1e-12);
  CHECK_NEAR(uv[1], 169, 1e-12);
  c = make_cam(ST_CAM_FULL_OPENCV, 100, 100, (double[]){100, 100, 50, 50, 0.1, 0, 0, 0, 0, 0.2, 0, 0});
  CHECK_OK(st_camera_project(&c, (double[]){0.5, 0, 1}, uv)); /* .5 (1 + .025) / (1 + .05) */
  CHECK_NEAR(uv[0], 50 + 100 * 0.5 * 1.025 / 1.05, 1e-12);
  c = make_cam(ST_CAM_OPENCV_FISHEYE, 100, 100, (double[]){100, 100, 50, 50, 0.1, 0, 0, 0});
  CHECK_OK(st_camera_project(&c, (double[]){1, 0, 1}, uv)); /* theta = pi/4, theta_d = theta (1 + .1 theta^2) */
  const double th = M_PI / 4;
  CHECK_NEAR(uv[0], 50 + 100 * th * (1 + 0.1 * th * th), 1e-12);
  CHECK_NEAR(uv[1], 50, 1e-12);
  c = make_cam(ST_CAM_SIMPLE_RADIAL_FISHEYE, 100, 100, (double[]){100, 50, 50, 0.1});
  CHECK_OK(st_camera_project(&c, (double[]){0, 1, 1}, uv));
  CHECK_NEAR(uv[1], 50 + 100 * th * (1 + 0.1 * th * th), 1e-12);
  c = make_cam(ST_CAM_FOV, 100, 100, (double[]){100, 100, 50, 50, 0.5});
  CHECK_OK(st_camera_project(&c, (double[]){1, 0, 1}, uv)); /* r_d = atan(2 r tan(w/2)) / w at r = 1 */
  CHECK_NEAR(uv[0], 50 + 100 * atan(2 * tan(0.25)) / 0.5, 1e-12);
  c = make_cam(ST_CAM_THIN_PRISM_FISHEYE, 100, 100, (double[]){100, 100, 50, 50, 0, 0, 0, 0, 0, 0, 0.01, -0.02});
  CHECK_OK(st_camera_project(&c, (double[]){1, 0, 1}, uv)); /* equidistant (pi/4, 0) + prism s r2 */
  CHECK_NEAR(uv[0], 50 + 100 * (th + 0.01 * th * th), 1e-12);
  CHECK_NEAR(uv[1], 50 + 100 * (-0.02 * th * th), 1e-12);
}

/* project(unproject(uv)) == uv over the image grid (borders included) and
 * unproject(project(d)) == d. */
ST_TEST(round_trip_every_model) {
  for (int m = 0; m < ST_CAM_NUM_MODELS; m++) {
    st_camera c = realistic(m);
    CHECK_OK(st_camera_validate(&c, "test"));
    double worst = 0, worst_dir = 0;
    int fails = 0;
    for (int j = 0; j <= 48; j++) {
      for (int i = 0; i <= 64; i++) {
        const double uv[2] = {i * 10.0, j * 10.0};
        double d[3], uv2[2], d2[3];
        if (st_camera_unproject(&c, uv, d) || st_camera_project(&c, d, uv2)) {
          fails++;
          continue;
        }
        CHECK_NEAR(d[0] * d[0] + d[1] * d[1] + d[2] * d[2], 1, 1e-14);
        worst = fmax(worst, hypot(uv2[0] - uv[0], uv2[1] - uv[1]));
        if (st_camera_unproject(&c, uv2, d2) == 0)
          worst_dir = fmax(worst_dir, fabs(d2[0] - d[0]) + fabs(d2[1] - d[1]) + fabs(d2[2] - d[2]));
      }
    }
    CHECK_MSG(fails == 0, "%s: %d pixels failed", st_camera_model_name(m), fails);
    CHECK_MSG(worst < 1e-9, "%s: round trip %.3g px", st_camera_model_name(m), worst);
    CHECK_MSG(worst_dir < 1e-12, "%s: direction round trip %.3g", st_camera_model_name(m), worst_dir);
  }
}

/* Fisheye models take rays beyond 90 degrees. */
ST_TEST(fisheye_beyond_90_degrees) {
  const int models[] = {ST_CAM_OPENCV_FISHEYE, ST_CAM_RADIAL_FISHEYE, ST_CAM_THIN_PRISM_FISHEYE};
  for (int k = 0; k < 3; k++) {
    st_camera c = realistic(models[k]);
    CHECK(st_camera_model_is_fisheye(models[k]));
    const double a = 100 * M_PI / 180;
    const double d[3] = {sin(a) * 0.6, sin(a) * 0.8, cos(a)};
    double uv[2], d2[3];
    CHECK_OK(st_camera_project(&c, d, uv));
    CHECK_OK(st_camera_unproject(&c, uv, d2));
    for (int i = 0; i < 3; i++) CHECK_NEAR(d2[i], d[i], 1e-12);
    CHECK(d2[2] < 0);
  }
  CHECK(!st_camera_model_is_fisheye(ST_CAM_FOV) && !st_camera_model_is_fisheye(ST_CAM_OPENCV));
}

ST_TEST(matches_opencv_projection) {
  const int models[] = {ST_CAM_OPENCV, ST_CAM_FULL_OPENCV, ST_CAM_OPENCV_FISHEYE};
  enum { N = 400 };
  static double xyz[3 * N], uv_cv[2 * N];
  unsigned s = 12345;
  for (int i = 0; i < N; i++) {
    s = s * 1103515245u + 12345u;
    const double a = ((s >> 8) & 0xffff) / 65535.0 - 0.5;
    s = s * 1103515245u + 12345u;
    const double b = ((s >> 8) & 0xffff) / 65535.0 - 0.5;
    s = s * 1103515245u + 12345u;
    const double z = 1 + 4 * (((s >> 8) & 0xffff) / 65535.0);
    xyz[3 * i] = 1.2 * a * z, xyz[3 * i + 1] = 0.9 * b * z, xyz[3 * i + 2] = z;
  }
  for (int k = 0; k < 3; k++) {
    st_camera c = realistic(models[k]);
    CHECK_OK(st_cv_project_points(&c, N, xyz, uv_cv));
    double worst = 0;
    for (int i = 0; i < N; i++) {
      double uv[2];
      CHECK_OK(st_camera_project(&c, xyz + 3 * i, uv));
      worst = fmax(worst, hypot(uv[0] - uv_cv[2 * i], uv[1] - uv_cv[2 * i + 1]));
    }
    CHECK_MSG(worst < 1e-9, "%s vs OpenCV: %.3g px", st_camera_model_name(models[k]), worst);
    /* and a perturbed parameter is visible, so the comparison can fail */
    st_camera c2 = c;
    c2.params[5] += 0.01;
    CHECK_OK(st_cv_project_points(&c2, N, xyz, uv_cv));
    double d = 0;
    for (int i = 0; i < N; i++) {
      double uv[2];
      CHECK_OK(st_camera_project(&c, xyz + 3 * i, uv));
      d = fmax(d, hypot(uv[0] - uv_cv[2 * i], uv[1] - uv_cv[2 * i + 1]));
    }
    CHECK(d > 1e-3);
  }
  st_camera c = realistic(ST_CAM_RADIAL);
  CHECK(st_cv_project_points(&c, 1, xyz, uv_cv) == ST_ERR_ARG);
}

ST_TEST(batch_float_matches_double) {
  enum { W = 33, H = 25, N = W * H };
  static float u[N], v[N], dx[N], dy[N], dz[N];
  for (int j = 0; j < H; j++)
    for (int i = 0; i < W; i++) u[j * W + i] = i * 20.0f + 0.5f, v[j * W + i] = j * 20.0f + 0.5f;
  for (int m = 0; m < ST_CAM_NUM_MODELS; m++) {
    st_camera c = realistic(m);
    st_camera_unproject_batch(&c, N, u, v, dx, dy, dz);
    double worst = 0;
    for (int i = 0; i < N; i++) {
      double d[3];
      CHECK_OK(st_camera_unproject(&c, (double[]){u[i], v[i]}, d));
      worst = fmax(worst, fabs(dx[i] - d[0]) + fabs(dy[i] - d[1]) + fabs(dz[i] - d[2]));
    }
    CHECK_MSG(worst < 1e-6, "%s: batch vs double %.3g", st_camera_model_name(m), worst);
  }
  /* A pixel beyond the FOV model's field gives NaN. */
  st_camera c = realistic(ST_CAM_FOV);
  const float fu = 320 + 400 * 2.0f, fv = 240;
  st_camera_unproject_batch(&c, 1, &fu, &fv, dx, dy, dz);
  CHECK(isnan(dx[0]) && isnan(dz[0]));
}

ST_TEST(invalid_cameras_rejected) {
  st_camera c = realistic(ST_CAM_OPENCV);
  CHECK_OK(st_camera_validate(&c, "cams.bin"));
  st_camera b = c;
  b.model_id = 11;
  CHECK(st_camera_validate(&b, "cams.bin") == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "cams.bin") && strstr(st_error_message(), "unknown model"));
  b = c, b.params[6] = NAN;
  CHECK(st_camera_validate(&b, "cams.bin") == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "parameter 6"));
  b = c, b.params[2] = INFINITY;
  CHECK(st_camera_validate(&b, "x") == ST_ERR_RANGE);
  b = c, b.width = 0;
  CHECK(st_camera_validate(&b, "x") == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "image size"));
  b = c, b.height = 1000001;
  CHECK(st_camera_validate(&b, "x") == ST_ERR_RANGE);
  b = c, b.params[1] = 0;
  CHECK(st_camera_validate(&b, "x") == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "focal"));
  b = realistic(ST_CAM_SIMPLE_RADIAL), b.params[0] = -5;
  CHECK(st_camera_validate(&b, "x") == ST_ERR_RANGE);
  /* NaN in an unused slot is fine: only the model's parameters count. */
  b = realistic(ST_CAM_SIMPLE_PINHOLE), b.params[5] = NAN;
  CHECK_OK(st_camera_validate(&b, "x"));
}

/* Pixels past the fold of a strong radial distortion are reported, not
 * silently mapped to a wrong ray. */
ST_TEST(non_invertible_pixel_reported) {
  st_camera c = make_cam(ST_CAM_SIMPLE_RADIAL, 640, 480, (double[]){100, 320, 240, -0.5});
  /* x (1 - .5 x^2) peaks at x = sqrt(2/3) with value .544; ask for 0.8 */
  double d[3];
  CHECK(st_camera_unproject(&c, (double[]){320 + 80, 240}, d) == ST_ERR_RANGE);
  CHECK_OK(st_camera_unproject(&c, (double[]){320 + 50, 240}, d));
}


/* ---- against the real colmap binary ------------------------------------ */

/* `colmap image_undistorter` rewrites every 2D point as
 * undistorted.WorldToImage(distorted.ImageToWorld(xy)), so the points it
 * writes check our unprojection of every model against COLMAP's own. */
ST_TEST(unprojection_agrees_with_colmap) {
  const char *dir = st_test_tmpdir("colmap_points");
  const char *cb = getenv("COLMAP_BIN");
  if (!cb || !*cb) cb = "colmap";
  enum { W = 96, H = 72, GX = 9, GY = 7 };
  CHECK(st_test_system("mkdir -p '%s/images' '%s/sparse'", dir, dir) == 0);
  char path[4200];
  snprintf(path, sizeof path, "%s/sparse/cameras.txt", dir);
  FILE *fc = fopen(path, "w");
  snprintf(path, sizeof path, "%s/sparse/images.txt", dir);
  FILE *fi = fopen(path, "w");
  CHECK(fc && fi);
  if (!fc || !fi) return;
  st_camera cams[ST_CAM_NUM_MODELS];
  for (int m = 0; m < ST_CAM_NUM_MODELS; m++) {
    /* the realistic calibrations scaled to a small image */
    st_camera c = realistic(m);
    const int nf = (m == 0 || m == 2 || m == 3 || m == 8 || m == 9) ? 1 : 2;
    for (int q = 0; q < nf + 2; q++) c.params[q] *= 0.15;
    c.width = W, c.height = H, c.camera_id = (uint32_t)(m + 1);
    cams[m] = c;
    fprintf(fc, "%d %s %d %d", m + 1, st_camera_model_name(m), W, H);
    for (int q = 0; q < st_camera_model_num_params(m); q++) fprintf(fc, " %.17g", c.params[q]);
    fprintf(fc, "\n%s", "");
    fprintf(fi, "%d 1 0 0 0 0 0 0 %d im%d.pgm\n", m + 1, m + 1, m);
    for (int j = 0; j < GY; j++)
      for (int i = 0; i < GX; i++) fprintf(fi, "%.17g %.17g -1 ", 1 + i * (W - 2.0) / (GX - 1), 1 + j * (H - 2.0) / (GY - 1));
    fprintf(fi, "\n");
    snprintf(path, sizeof path, "%s/images/im%d.pgm", dir, m);
    FILE *f = fopen(path, "wb");
    CHECK(f != NULL);
    if (!f) continue;
    fprintf(f, "P5\n%d %d\n255\n", W, H);
    for (int k = 0; k < W * H; k++) fputc(k % 251, f);
    fclose(f);
  }
  fclose(fc), fclose(fi);
  snprintf(path, sizeof path, "%s/sparse/points3D.txt", dir);
  fclose(fopen(path, "w"));
  int rc = st_test_system("cd '%s' && '%s' image_undistorter --image_path images --input_path sparse --output_path out "
                          "--output_type COLMAP > log.txt 2>&1",
                          dir, cb);
  CHECK_MSG(rc == 0, "colmap image_undistorter failed (%d), see %s/log.txt", rc, dir);
  /* images.bin: u64 n; per image u32 id, 7 doubles, u32 camera, name\0,
   * u64 npts, npts * (double x, double y, i64 id).  cameras.bin: u64 n; per
   * camera i32 id, i32 model, u64 w, u64 h, params (PINHOLE: 4). */
  st_camera und[ST_CAM_NUM_MODELS];
  snprintf(path, sizeof path, "%s/out/sparse/cameras.bin", dir);
  FILE *f = fopen(path, "rb");
  uint64_t n = 0;
  CHECK(f && fread(&n, 8, 1, f) == 1 && n == ST_CAM_NUM_MODELS);
  for (uint64_t r = 0; f && r < n && r < ST_CAM_NUM_MODELS; r++) {
    int32_t id = 0, model = -1;
    uint64_t w = 0, h = 0;
    double p[ST_CAMERA_MAX_PARAMS];
    CHECK(fread(&id, 4, 1, f) == 1 && fread(&model, 4, 1, f) == 1 && fread(&w, 8, 1, f) == 1 &&
          fread(&h, 8, 1, f) == 1);
    /* PINHOLE, except that a SIMPLE_PINHOLE input stays as it is */
    CHECK(model == ST_CAM_PINHOLE || model == ST_CAM_SIMPLE_PINHOLE);
    if (!(model == ST_CAM_PINHOLE || model == ST_CAM_SIMPLE_PINHOLE) || id < 1 || id > ST_CAM_NUM_MODELS) break;
    const int np = st_camera_model_num_params(model);
    CHECK(fread(p, 8, (size_t)np, f) == (size_t)np);
    und[id - 1] = make_cam(model, w, h, p);
  }
  if (f) fclose(f);
  snprintf(path, sizeof path, "%s/out/sparse/images.bin", dir);
  f = fopen(path, "rb");
  CHECK(f && fread(&n, 8, 1, f) == 1 && n == ST_CAM_NUM_MODELS);
  int seen = 0;
  for (uint64_t r = 0; f && r < n; r++) {
    uint32_t id, cid;
    double qt[7];
    uint64_t np;
    if (fread(&id, 4, 1, f) != 1 || fread(qt, 8, 7, f) != 7 || fread(&cid, 4, 1, f) != 1) break;
    int ch;
    while ((ch = fgetc(f)) > 0) {
    }
    if (fread(&np, 8, 1, f) != 1 || cid < 1 || cid > ST_CAM_NUM_MODELS || np != GX * GY) break;
    const st_camera *c = &cams[cid - 1];
    double worst = 0;
    for (uint64_t k = 0; k < np; k++) {
      double xy[2];
      int64_t pid;
      if (fread(xy, 8, 2, f) != 2 || fread(&pid, 8, 1, f) != 1) break;
      const int i = (int)(k % GX), j = (int)(k / GX);
      const double uv[2] = {1 + i * (W - 2.0) / (GX - 1), 1 + j * (H - 2.0) / (GY - 1)};
      double d[3], ours[2];
      CHECK_OK(st_camera_unproject(c, uv, d));
      CHECK_OK(st_camera_project(&und[cid - 1], d, ours));
      worst = fmax(worst, hypot(ours[0] - xy[0], ours[1] - xy[1]));
    }
    /* COLMAP's iterative undistortion stops at ~1e-10 in normalised units */
    CHECK_MSG(worst < 1e-6, "%s: unprojection differs from COLMAP by %.3g px", st_camera_model_name(c->model_id), worst);
    seen++;
  }
  CHECK(seen == ST_CAM_NUM_MODELS);
  if (f) fclose(f);
}
