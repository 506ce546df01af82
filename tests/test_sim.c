/* seathru simulate: ground truth checked against eq. 7 and closed forms
 * computed here, independently of sim/. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_camera.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "core/st_rng.h"
#include "mesh/st_meshio.h"
#include "sim/st_align.h"
#include "sim/st_bvh.h"
#include "sim/st_scene.h"
#include "sim/st_sim.h"
#include "tests/st_test.h"

static void small_cfg(st_sim_config *c) {
  st_sim_config_default(c);
  c->num_images = 8;
  c->width = 96;
  c->height = 72;
  c->num_threads = 2;
}

static char *mkpath(const char *a, const char *b) {
  static _Thread_local char buf[8][8200];
  static _Thread_local int k;
  k = (k + 1) % 8;
  snprintf(buf[k], sizeof buf[k], "%.4000s/%.4000s", a, b);
  return buf[k];
}

/* medium.json read back with the JSON reader: the test must not reuse the
 * simulator's in-memory coefficients. */
static int read_medium(const char *ws, double bD[3], double bB[3], double Bi[3]) {
  st_json_doc *doc = NULL;
  int rc = st_json_read_file(&doc, mkpath(ws, "gt/medium.json"));
  if (rc) return rc;
  const st_json *m = st_json_get(st_json_root(doc), "medium");
  if (!m) {
    st_json_doc_free(doc);
    return st_error_set(ST_ERR_FORMAT, "no medium");
  }
  const char *what = "medium.json";
  rc = st_json_get_numbers(m, "beta_D", bD, 3, what);
  if (!rc) rc = st_json_get_numbers(m, "beta_B", bB, 3, what);
  if (!rc) rc = st_json_get_numbers(m, "B_inf", Bi, 3, what);
  st_json_doc_free(doc);
  return rc;
}

/* Compares linear/STEM.png with eq. 7 applied to gt clean + depth, the range
 * taken from the z-depth through the pixel ray of the sparse_gt camera. */
static void check_eq7(const char *ws, int expect_open_water) {
  double bD[3], bB[3], Bi[3];
  CHECK_OK(read_medium(ws, bD, bB, Bi));
  st_model m;
  CHECK_OK(st_model_read(&m, mkpath(ws, "sparse_gt/0"), ST_MODEL_TXT));
  if (st_test_failed_now()) return;
  CHECK(m.num_cameras == 1 && m.cameras[0].model_id == ST_CAM_PINHOLE);
  const double *P = m.cameras[0].params;
  size_t open = 0, surf = 0, bad = 0, off_by_one = 0, nvals = 0;
  double worst = 0;
  for (size_t i = 0; i < m.num_images; i++) {
    char stem[64], rel[128];
    st_path_stem(stem, sizeof stem, m.images[i].name);
    st_image lin = {0}, cl = {0}, dp = {0}, s8 = {0};
    snprintf(rel, sizeof rel, "linear/%s", m.images[i].name);
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 3, &lin, NULL));
    snprintf(rel, sizeof rel, "images/%s", m.images[i].name);
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 3, &s8, NULL));
    snprintf(rel, sizeof rel, "gt/%s.clean.exr", stem);
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 3, &cl, NULL));
    snprintf(rel, sizeof rel, "gt/%s.depth.exr", stem);
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 1, &dp, NULL));
    if (st_test_failed_now()) break;
    CHECK(lin.width == (int64_t)m.cameras[0].width && dp.height == (int64_t)m.cameras[0].height);
    for (int64_t v = 0; v < lin.height; v++)
      for (int64_t u = 0; u < lin.width; u++) {
        size_t p = (size_t)(v * lin.width + u);
        double z = dp.pixels[p];
        double dx = (u + 0.5 - P[2]) / P[0], dy = (v + 0.5 - P[3]) / P[1];
        double range = z * sqrt(dx * dx + dy * dy + 1.0);
        if (z > 0) surf++;
        else open++;
        for (int c = 0; c < 3; c++) {
          double J = cl.pixels[3 * p + c];
          double I = z > 0 ? J * exp(-bD[c] * range) + Bi[c] * (1 - exp(-bB[c] * range)) : Bi[c];
          if (z <= 0 && J != 0) bad++;
          double x = fmin(fmax(I, 0), 1) * 65535.0;
          double e = fabs(lin.pixels[3 * p + c] * 65535.0 - round(x));
          /* Exactly-representable ties (B_inf = 0.3 -> 19660.5) and values
           * within float error of one may round either way. */
          int tie = fabs(x - floor(x) - 0.5) < 0.01;
          if (e > worst) worst = e;
          if (e > 0.01 && !tie) off_by_one++;
          nvals++;
          /* 8-bit file: sRGB of the same I, to the rounding of its encoder. */
          int code = (int)lround(s8.pixels[3 * p + c] * 255.0);
          int want = st_linear_to_srgb8((float)I);
          if (abs(code - want) > 1) bad++;
        }
      }
    st_image_free(&lin), st_image_free(&cl), st_image_free(&dp), st_image_free(&s8);
  }
  /* The 16-bit file must hold round(65535 I) of eq. 7, exactly. */
  CHECK_MSG(worst <= 1.01, "max |linear - eq7| = %g codes", worst);
  CHECK_MSG(off_by_one == 0, "%zu of %zu values off by a code away from a rounding tie", off_by_one, nvals);
  CHECK_MSG(bad == 0, "%zu pixel channels inconsistent", bad);
  CHECK(surf > 0);
  if (expect_open_water) CHECK_MSG(open > 0, "no open-water pixels");
  st_model_free(&m);
}

ST_TEST(test_eq7_reef) {
  st_sim_config c;
  small_cfg(&c);
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("eq7_reef"));
  CHECK_OK(st_sim_run(&c, ws));
  check_eq7(ws, 1);
  /* Open water is B_inf exactly (to 16-bit rounding) in the top-left pixel:
   * the default rig looks 25 deg down with a 58 deg vertical view. */
  st_image lin = {0}, dp = {0};
  CHECK_OK(st_image_load(mkpath(ws, "linear/img_001.png"), ST_ENC_LINEAR, 3, &lin, NULL));
  CHECK_OK(st_image_load(mkpath(ws, "gt/img_001.depth.exr"), ST_ENC_LINEAR, 1, &dp, NULL));
  if (!st_test_failed_now()) {
    CHECK(dp.pixels[0] == 0.0f);
    CHECK_NEAR(lin.pixels[0], 0.05, 0.5 / 65535 + 1e-7);
    CHECK_NEAR(lin.pixels[1], 0.18, 0.5 / 65535 + 1e-7);
    CHECK_NEAR(lin.pixels[2], 0.30, 0.5 / 65535 + 1e-7);
    /* Bottom centre sees the seabed at a plausible range. */
    float zb = dp.pixels[(dp.height - 1) * dp.width + dp.width / 2];
    CHECK_MSG(zb > 1.0 && zb < 6.0, "bottom depth %g", zb);
  }
  st_image_free(&lin), st_image_free(&dp);
}

ST_TEST(test_eq7_custom_medium_and_fog) {
  st_sim_config c;
  small_cfg(&c);
  c.scene = ST_SCENE_FLAT;
  c.beta_D[0] = 1.3, c.beta_D[1] = 1.2, c.beta_D[2] = 0.9;
  c.beta_B[0] = 0.95, c.beta_B[1] = 0.85, c.beta_B[2] = 0.7;
  c.B_inf[0] = 0.07, c.B_inf[1] = 0.2, c.B_inf[2] = 0.39;
  c.medium = ST_MEDIUM_CUSTOM;
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("eq7_custom"));
  CHECK_OK(st_sim_run(&c, ws));
  check_eq7(ws, 1);
  CHECK_OK(st_sim_medium_preset(&c, "fog"));
  CHECK(c.medium == ST_MEDIUM_FOG && c.beta_D[0] == c.beta_B[2] && c.B_inf[0] == c.B_inf[2]);
  CHECK_OK(st_sim_run(&c, ws));
  check_eq7(ws, 1);
}

ST_TEST(test_air_linear_equals_clean) {
  st_sim_config c;
  small_cfg(&c);
  CHECK_OK(st_sim_medium_preset(&c, "air"));
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("air"));
  CHECK_OK(st_sim_run(&c, ws));
  st_image lin = {0}, cl = {0};
  CHECK_OK(st_image_load(mkpath(ws, "linear/img_004.png"), ST_ENC_LINEAR, 3, &lin, NULL));
  CHECK_OK(st_image_load(mkpath(ws, "gt/img_004.clean.exr"), ST_ENC_LINEAR, 3, &cl, NULL));
  if (st_test_failed_now()) return;
  double worst = 0;
  for (size_t i = 0; i < (size_t)(lin.width * lin.height * 3); i++) worst = fmax(worst, fabs(lin.pixels[i] - cl.pixels[i]));
  CHECK(worst <= 0.5 / 65535 + 1e-7);
  st_image_free(&lin), st_image_free(&cl);
  CHECK(st_sim_medium_preset(&c, "lava") == ST_ERR_ARG);
}

/* Flat seabed: depth is the ray-plane intersection, in closed form. */
ST_TEST(test_flat_depth_closed_form) {
  st_sim_config c;
  small_cfg(&c);
  c.scene = ST_SCENE_FLAT;
  c.camera_height = 1.7;
  c.pitch_deg = 30;
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("flat"));
  CHECK_OK(st_sim_run(&c, ws));
  st_model m;
  CHECK_OK(st_model_read(&m, mkpath(ws, "sparse_gt/0"), ST_MODEL_TXT));
  if (st_test_failed_now()) return;
  const double *P = m.cameras[0].params;
  size_t hits = 0, misses = 0;
  double worst = 0;
  for (size_t i = 0; i < m.num_images; i++) {
    double R[9], C[3];
    st_quat_to_rotmat(m.images[i].qvec, R);
    st_image_center(&m.images[i], C);
    CHECK_NEAR(C[2], 1.7, 0.1); /* heave wobble is a few cm */
    char stem[64], rel[128];
    st_path_stem(stem, sizeof stem, m.images[i].name);
    snprintf(rel, sizeof rel, "gt/%s.depth.exr", stem);
    st_image dp = {0};
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 1, &dp, NULL));
    if (st_test_failed_now()) break;
    for (int64_t v = 0; v < dp.height; v++)
      for (int64_t u = 0; u < dp.width; u++) {
        double d[3] = {(u + 0.5 - P[2]) / P[0], (v + 0.5 - P[3]) / P[1], 1.0};
        double wz = R[2] * d[0] + R[5] * d[1] + R[8] * d[2]; /* z of R^T d */
        double z = wz < 0 ? -C[2] / wz : 0;                  /* unnormalised ray: parameter = z-depth */
        double got = dp.pixels[v * dp.width + u];
        if (z > 0) {
          hits++;
          worst = fmax(worst, fabs(got - z) / z);
        } else {
          misses++;
          CHECK(got == 0);
        }
      }
    st_image_free(&dp);
  }
  CHECK_MSG(worst < 2e-6, "worst relative depth error %g", worst);
  CHECK(hits > 0 && misses > 0);
  st_model_free(&m);
}

/* A pixel integrates the albedo over its footprint, so a surface point keeps
 * its average colour at every range: the reef's textures seen with a
 * footprint of 1 m (every spot and noise octave faded to its mean) average
 * the same colour as with a footprint of 10 um (full detail), over the same
 * surface points.  Spots fading to a fixed 0.08 instead of their 12-31%
 * coverage (sessions 1-11) made the far sand ~5% brighter, a change with
 * range that a medium fit can read as attenuation (docs/simulator.md). */
ST_TEST(test_texture_mean_independent_of_footprint) {
  st_scene *sc = NULL;
  CHECK_OK(st_scene_create_reef(&sc, 3, 0.0, 6.0));
  if (st_test_failed_now()) return;
  st_rng r;
  st_rng_seed(&r, 7, 1);
  double sum_fine[3] = {0}, sum_coarse[3] = {0};
  int n = 0;
  for (int i = 0; i < 60000; i++) {
    double org[3] = {-3.5 + 7.0 * st_rng_f64(&r), -1.0 + 14.0 * st_rng_f64(&r), 5.0}, dir[3] = {0, 0, -1};
    double t1 = 0, t2 = 0;
    float c1[3], c2[3];
    /* footprint w = range * footprint_per_m (straight down: obliquity ~1) */
    int h1 = st_scene_trace(sc, org, dir, 1e-5 / 5.0, &t1, c1);
    int h2 = st_scene_trace(sc, org, dir, 1.0 / 5.0, &t2, c2);
    CHECK(h1 == h2 && t1 == t2);
    if (!h1) continue;
    n++;
    for (int k = 0; k < 3; k++) sum_fine[k] += c1[k], sum_coarse[k] += c2[k];
  }
  CHECK(n > 50000);
  for (int k = 0; k < 3; k++) {
    double rel = (sum_coarse[k] - sum_fine[k]) / sum_fine[k];
    CHECK_MSG(fabs(rel) < 0.01, "channel %d: mean albedo with a 1 m footprint differs by %.2f%% from the fine one", k,
              100 * rel);
  }
  st_scene_free(sc);
}

/* sparse_gt parses; its points project (through the camera module) to the
 * stored observations, and the depth maps agree with the projected depth. */
ST_TEST(test_sparse_gt_projection) {
  st_sim_config c;
  small_cfg(&c);
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("sparse"));
  CHECK_OK(st_sim_run(&c, ws));
  st_model m;
  CHECK_OK(st_model_read(&m, mkpath(ws, "sparse_gt/0"), ST_MODEL_AUTO));
  if (st_test_failed_now()) return;
  CHECK_OK(st_model_validate(&m, "sparse_gt"));
  CHECK(m.num_images == 8);
  CHECK_MSG(m.num_points > 50, "only %zu points", m.num_points);
  st_image *depth = calloc(m.num_images, sizeof *depth);
  for (size_t i = 0; i < m.num_images; i++) {
    char stem[64], rel[128];
    st_path_stem(stem, sizeof stem, m.images[i].name);
    snprintf(rel, sizeof rel, "gt/%s.depth.exr", stem);
    CHECK_OK(st_image_load(mkpath(ws, rel), ST_ENC_LINEAR, 1, &depth[i], NULL));
  }
  size_t nobs = 0, agree = 0;
  for (size_t p = 0; p < m.num_points && !st_test_failed_now(); p++) {
    const st_point3d *pt = &m.points[p];
    CHECK(pt->track_length >= 2);
    for (uint64_t o = 0; o < pt->track_length; o++) {
      const st_image_rec *im = st_model_find_image(&m, pt->track[2 * o]);
      CHECK(im != NULL);
      if (!im) continue;
      double xc[3], uv[2];
      st_image_world_to_cam(im, pt->xyz, xc);
      CHECK_OK(st_camera_project(st_model_find_camera(&m, im->camera_id), xc, uv));
      uint32_t k = pt->track[2 * o + 1];
      CHECK(k < im->num_points2D && im->point3D_ids[k] == pt->point3D_id);
      CHECK_NEAR(uv[0], im->xy[2 * k], 1e-6);
      CHECK_NEAR(uv[1], im->xy[2 * k + 1], 1e-6);
      const st_image *d = &depth[im->image_id - 1];
      float z = d->pixels[(int64_t)uv[1] * d->width + (int64_t)uv[0]];
      nobs++;
      if (fabs(z - xc[2]) < 0.02 * xc[2]) agree++;
    }
  }
  CHECK(nobs > 0 && agree == nobs);
  /* Independent of the simulator's point sampling: back-project pixels of
   * image 1 with its depth, reproject into image 2, and require that the
   * depth there is either the same surface or a nearer occluder. */
  size_t tried = 0, same = 0, through = 0;
  const st_image_rec *a = &m.images[0], *b = &m.images[1];
  const double *P = m.cameras[0].params;
  double Ra[9], Ca[3];
  st_quat_to_rotmat(a->qvec, Ra);
  st_image_center(a, Ca);
  for (int64_t v = 2; v < depth[0].height; v += 3)
    for (int64_t u = 2; u < depth[0].width; u += 3) {
      double z = depth[0].pixels[v * depth[0].width + u];
      if (!(z > 0)) continue;
      double xc[3] = {(u + 0.5 - P[2]) / P[0] * z, (v + 0.5 - P[3]) / P[1] * z, z}, X[3], yb[3], uv[2];
      for (int k = 0; k < 3; k++) X[k] = Ra[k] * xc[0] + Ra[3 + k] * xc[1] + Ra[6 + k] * xc[2] + Ca[k];
      st_image_world_to_cam(b, X, yb);
      if (st_camera_project(&m.cameras[0], yb, uv)) continue;
      if (!(uv[0] >= 0 && uv[0] < depth[1].width && uv[1] >= 0 && uv[1] < depth[1].height)) continue;
      double zb = depth[1].pixels[(int64_t)uv[1] * depth[1].width + (int64_t)uv[0]];
      tried++;
      if (fabs(zb - yb[2]) < 0.03 * yb[2]) same++;
      else if (zb == 0 || zb > 1.03 * yb[2]) through++;
    }
  CHECK_MSG(tried > 100 && same > 0.8 * tried && through < 0.05 * tried, "tried %zu same %zu through %zu", tried,
            same, through);
  for (size_t i = 0; i < m.num_images; i++) st_image_free(&depth[i]);
  free(depth);
  st_model_free(&m);
}

/* EXR headers carry a write time, so EXRs are compared by pixels. */
static int exr_equal(const char *a, const char *b) {
  st_image x = {0}, y = {0};
  int eq = !st_image_load(a, ST_ENC_LINEAR, -1, &x, NULL) && !st_image_load(b, ST_ENC_LINEAR, -1, &y, NULL) &&
           x.width == y.width && x.height == y.height && x.channels == y.channels &&
           !memcmp(x.pixels, y.pixels, (size_t)(x.width * x.height * x.channels) * sizeof(float));
  st_image_free(&x), st_image_free(&y);
  return eq;
}

static int files_equal(const char *a, const char *b) {
  if (strstr(a, ".exr")) return exr_equal(a, b);
  uint8_t *x = NULL, *y = NULL;
  size_t nx = 0, ny = 0;
  int eq = !st_read_file(a, &x, &nx) && !st_read_file(b, &y, &ny) && nx == ny && !memcmp(x, y, nx);
  free(x), free(y);
  return eq;
}

ST_TEST(test_determinism_and_noise) {
  st_sim_config c;
  small_cfg(&c);
  c.noise_sigma = 0.01;
  c.seed = 7;
  char w1[4096], w2[4096], w3[4096], w0[4096];
  snprintf(w1, sizeof w1, "%s/a", st_test_tmpdir("determinism"));
  snprintf(w2, sizeof w2, "%s/b", st_test_tmpdir("determinism2"));
  snprintf(w3, sizeof w3, "%s/c", st_test_tmpdir("determinism3"));
  snprintf(w0, sizeof w0, "%s/d", st_test_tmpdir("determinism4"));
  CHECK_OK(st_sim_run(&c, w1));
  c.num_threads = 1; /* noise streams per row: thread count must not matter */
  CHECK_OK(st_sim_run(&c, w2));
  const char *files[] = {"images/img_001.png", "images/img_008.png", "linear/img_005.png", "gt/img_003.clean.exr",
                         "gt/img_003.depth.exr", "gt/medium.json", "sparse_gt/0/images.txt",
                         "sparse_gt/0/points3D.txt", "sparse_gt/0/cameras.txt", "test_images.txt"};
  for (size_t i = 0; i < sizeof files / sizeof *files; i++)
    CHECK_MSG(files_equal(mkpath(w1, files[i]), mkpath(w2, files[i])), "%s differs between identical runs", files[i]);
  c.seed = 8;
  CHECK_OK(st_sim_run(&c, w3));
  CHECK(!files_equal(mkpath(w1, "linear/img_005.png"), mkpath(w3, "linear/img_005.png")));
  /* Noise statistics: same seed without noise, difference ~ N(0, 0.01). */
  c.seed = 7;
  c.noise_sigma = 0;
  CHECK_OK(st_sim_run(&c, w0));
  st_image a = {0}, b = {0};
  CHECK_OK(st_image_load(mkpath(w1, "linear/img_002.png"), ST_ENC_LINEAR, 3, &a, NULL));
  CHECK_OK(st_image_load(mkpath(w0, "linear/img_002.png"), ST_ENC_LINEAR, 3, &b, NULL));
  if (st_test_failed_now()) return;
  double s = 0, s2 = 0;
  size_t n = 0;
  for (size_t i = 0; i < (size_t)(a.width * a.height * 3); i++) {
    if (b.pixels[i] < 0.05 || b.pixels[i] > 0.95) continue; /* clamping would bias */
    double d = (double)a.pixels[i] - b.pixels[i];
    s += d, s2 += d * d, n++;
  }
  double mean = s / n, sd = sqrt(s2 / n - mean * mean);
  CHECK(n > 10000);
  CHECK_NEAR(mean, 0, 0.0005);
  CHECK_NEAR(sd, 0.01, 0.0005);
  st_image_free(&a), st_image_free(&b);
  /* test_images.txt: every 8th sorted name, from index min(4, (N-1)/2) (8 views: 3). */
  uint8_t *txt = NULL;
  size_t len = 0;
  CHECK_OK(st_read_file(mkpath(w1, "test_images.txt"), &txt, &len));
  CHECK(txt && !strcmp((char *)txt, "img_004.png\n"));
  free(txt);
}

ST_TEST(test_test_images_every_8th) {
  st_sim_config c;
  small_cfg(&c);
  c.num_images = 17;
  c.width = 32, c.height = 24;
  c.scene = ST_SCENE_FLAT;
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("holdout"));
  CHECK_OK(st_sim_run(&c, ws));
  uint8_t *txt = NULL;
  size_t len = 0;
  CHECK_OK(st_read_file(mkpath(ws, "test_images.txt"), &txt, &len));
  CHECK(txt && !strcmp((char *)txt, "img_005.png\nimg_013.png\n"));
  free(txt);
}

/* Bad options: clear message, exit status 2 (1 for run-time failures), and
 * no output directory left behind. */
ST_TEST(test_cli_bad_options) {
  const char *dir = st_test_tmpdir("cli_bad");
  char ws[4096], log[4096];
  snprintf(ws, sizeof ws, "%s/ws", dir);
  snprintf(log, sizeof log, "%s/err.txt", dir);
  struct {
    const char *args;
    int status;
    const char *msg;
  } cases[] = {
      {"--width 3", 2, "--width"},
      {"--medium lava", 2, "lava"},
      {"--beta_D 0.1,0.2", 2, "beta_D"},
      {"--B_inf 0.1,2,0.3", 2, "B_inf"},
      {"--scene moon", 2, "moon"},
      {"--num_images 0", 2, "num_images"},
      {"--pitch_deg 95", 2, "pitch_deg"},
      {"--bogus 1", 2, "bogus"},
      {"--mesh_path /nonexistent/m.ply", 1, "/nonexistent/m.ply"},
  };
  for (size_t i = 0; i < sizeof cases / sizeof *cases; i++) {
    int rc = st_test_system("'%s' simulate --output_path '%s' --quiet 1 %s 2>'%s'", st_test_cli(), ws, cases[i].args,
                            log);
    CHECK_MSG(rc == cases[i].status, "%s: exit %d, expected %d", cases[i].args, rc, cases[i].status);
    CHECK_MSG(!st_path_exists(ws), "%s: output directory was created", cases[i].args);
    CHECK_MSG(st_test_system("grep -q -- '%s' '%s'", cases[i].msg, log) == 0, "%s: message does not name '%s'",
              cases[i].args, cases[i].msg);
  }
  int rc = st_test_system("'%s' simulate --quiet 1 2>'%s'", st_test_cli(), log);
  CHECK(rc == 2);
  CHECK(st_test_system("grep -q output_path '%s'", log) == 0);
  /* A good run through the CLI; then a failing one must leave it intact. */
  rc = st_test_system("'%s' simulate --output_path '%s' --num_images 3 --width 32 --height 24 --scene flat 2>'%s'",
                      st_test_cli(), ws, log);
  CHECK(rc == 0);
  CHECK(st_path_exists(mkpath(ws, "linear/img_003.png")));
  CHECK(st_test_system("grep -q 'rendered 3/3' '%s'", log) == 0);
  rc = st_test_system("'%s' simulate --output_path '%s' --mesh_path /nonexistent.obj --quiet 1 2>/dev/null",
                      st_test_cli(), ws);
  CHECK(rc == 1);
  CHECK(st_path_exists(mkpath(ws, "linear/img_003.png")));
  st_sim_config c;
  small_cfg(&c);
  c.spacing = -1;
  CHECK(st_sim_run(&c, ws) == ST_ERR_ARG);
  CHECK(strstr(st_error_message(), "--spacing") != NULL);
}

/* A mesh scene: a big quad at z = 0 read through OpenMesh must give the
 * closed-form plane depth; vertex colours become the clean radiance. */
ST_TEST(test_mesh_scene_plane) {
  const char *dir = st_test_tmpdir("mesh_scene");
  float pos[12] = {-40, -40, 0, 40, -40, 0, 40, 40, 0, -40, 40, 0};
  uint32_t tri[6] = {0, 1, 2, 0, 2, 3};
  float col[12] = {0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f, 0.5f};
  st_mesh m = {4, 2, pos, tri, col, NULL, NULL};
  char mp[4096], ws[4096];
  snprintf(mp, sizeof mp, "%s/plane.ply", dir);
  snprintf(ws, sizeof ws, "%s/ws", dir);
  CHECK_OK(st_mesh_write(&m, mp, NULL));
  st_sim_config c;
  small_cfg(&c);
  c.scene = ST_SCENE_MESH;
  c.mesh_path = mp;
  CHECK_OK(st_sim_run(&c, ws));
  check_eq7(ws, 1);
  st_model mo;
  CHECK_OK(st_model_read(&mo, mkpath(ws, "sparse_gt/0"), ST_MODEL_TXT));
  if (st_test_failed_now()) return;
  const double *P = mo.cameras[0].params;
  st_image dp = {0}, cl = {0};
  CHECK_OK(st_image_load(mkpath(ws, "gt/img_002.depth.exr"), ST_ENC_LINEAR, 1, &dp, NULL));
  CHECK_OK(st_image_load(mkpath(ws, "gt/img_002.clean.exr"), ST_ENC_LINEAR, 3, &cl, NULL));
  double R[9], C[3];
  st_quat_to_rotmat(mo.images[1].qvec, R);
  st_image_center(&mo.images[1], C);
  double worst = 0, cmin = 1, cmax = 0;
  size_t hits = 0;
  for (int64_t v = 0; v < dp.height && !st_test_failed_now(); v++)
    for (int64_t u = 0; u < dp.width; u++) {
      double d[3] = {(u + 0.5 - P[2]) / P[0], (v + 0.5 - P[3]) / P[1], 1.0};
      double wz = R[2] * d[0] + R[5] * d[1] + R[8] * d[2];
      double wx = R[0] * d[0] + R[3] * d[1] + R[6] * d[2], wy = R[1] * d[0] + R[4] * d[1] + R[7] * d[2];
      double z = wz < 0 ? -C[2] / wz : 0;
      if (z > 0 && (fabs(C[0] + z * wx) > 39 || fabs(C[1] + z * wy) > 39)) continue; /* near the quad's edge */
      double got = dp.pixels[v * dp.width + u];
      if (z > 0) {
        hits++;
        worst = fmax(worst, fabs(got - z) / z);
        size_t p = (size_t)(v * dp.width + u);
        cmin = fmin(cmin, cl.pixels[3 * p] / st_srgb_to_linear(0.5f));
        cmax = fmax(cmax, cl.pixels[3 * p] / st_srgb_to_linear(0.5f));
      } else {
        CHECK(got == 0);
      }
    }
  CHECK(hits > 1000);
  CHECK_MSG(worst < 1e-5, "mesh plane depth error %g", worst);
  /* Uniform colour on a plane under a fixed light: one shading value. */
  CHECK_NEAR(cmin, cmax, 1e-5);
  st_image_free(&dp), st_image_free(&cl);
  st_model_free(&mo);
}

/* ---- BVH against brute force ---- */
ST_TEST(test_bvh_brute_force) {
  st_rng r;
  st_rng_seed(&r, 3, 1);
  enum { NT = 500 };
  float pos[NT * 9];
  uint32_t tri[NT * 3];
  for (int i = 0; i < NT; i++) {
    double c[3] = {st_rng_f64(&r) * 10 - 5, st_rng_f64(&r) * 10 - 5, st_rng_f64(&r) * 10 - 5};
    for (int v = 0; v < 3; v++) {
      for (int k = 0; k < 3; k++) pos[9 * i + 3 * v + k] = (float)(c[k] + st_rng_f64(&r) - 0.5);
      tri[3 * i + v] = (uint32_t)(3 * i + v);
    }
  }
  st_bvh *b = NULL;
  CHECK_OK(st_bvh_build(&b, pos, NT * 3, tri, NT));
  if (!b) return;
  size_t nhit = 0;
  for (int q = 0; q < 2000; q++) {
    double o[3] = {st_rng_f64(&r) * 14 - 7, st_rng_f64(&r) * 14 - 7, st_rng_f64(&r) * 14 - 7}, d[3];
    double l = 0;
    for (int k = 0; k < 3; k++) d[k] = st_rng_normal(&r), l += d[k] * d[k];
    for (int k = 0; k < 3; k++) d[k] /= sqrt(l);
    /* brute force in double */
    double best = INFINITY;
    int bi = -1;
    for (int i = 0; i < NT; i++) {
      const float *v0 = &pos[9 * i], *v1 = v0 + 3, *v2 = v0 + 6;
      double e1[3], e2[3], s[3], p[3], qq[3];
      for (int k = 0; k < 3; k++)
        e1[k] = (double)v1[k] - v0[k], e2[k] = (double)v2[k] - v0[k], s[k] = o[k] - v0[k];
      p[0] = d[1] * e2[2] - d[2] * e2[1], p[1] = d[2] * e2[0] - d[0] * e2[2], p[2] = d[0] * e2[1] - d[1] * e2[0];
      double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
      if (fabs(det) < 1e-15) continue;
      double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / det;
      qq[0] = s[1] * e1[2] - s[2] * e1[1], qq[1] = s[2] * e1[0] - s[0] * e1[2], qq[2] = s[0] * e1[1] - s[1] * e1[0];
      double w = (d[0] * qq[0] + d[1] * qq[1] + d[2] * qq[2]) / det;
      double t = (e2[0] * qq[0] + e2[1] * qq[1] + e2[2] * qq[2]) / det;
      if (u >= 0 && w >= 0 && u + w <= 1 && t > 1e-9 && t < best) best = t, bi = i;
    }
    st_bvh_hit h;
    int got = st_bvh_intersect(b, o, d, 1e-9, 1e30, &h);
    CHECK(got == (bi >= 0));
    if (got && bi >= 0) {
      nhit++;
      CHECK_NEAR(h.t, best, 1e-9);
      CHECK((int)h.tri == bi);
    }
  }
  CHECK(nhit > 100);
  double lo[3], hi[3];
  st_bvh_bounds(b, lo, hi);
  CHECK(lo[0] < -5 && hi[0] > 5);
  st_bvh_free(b);
  st_bvh *bad = NULL;
  uint32_t badtri[3] = {0, 1, 99};
  CHECK(st_bvh_build(&bad, pos, 3, badtri, 1) == ST_ERR_FORMAT);
  CHECK(bad == NULL);
}

/* ---- similarity alignment ---- */
ST_TEST(test_align_similarity) {
  st_rng r;
  st_rng_seed(&r, 5, 2);
  enum { N = 40 };
  double src[3 * N], dst[3 * N];
  double ang = 0.7, ax[3] = {0.3, -0.5, 0.81};
  double l = sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]);
  double q[4] = {cos(ang / 2), sin(ang / 2) * ax[0] / l, sin(ang / 2) * ax[1] / l, sin(ang / 2) * ax[2] / l};
  double R[9], t[3] = {1.5, -2.0, 0.25}, s = 2.7;
  st_quat_to_rotmat(q, R);
  for (int i = 0; i < N; i++) {
    for (int k = 0; k < 3; k++) src[3 * i + k] = st_rng_f64(&r) * 4 - 2;
    for (int k = 0; k < 3; k++)
      dst[3 * i + k] = s * (R[3 * k] * src[3 * i] + R[3 * k + 1] * src[3 * i + 1] + R[3 * k + 2] * src[3 * i + 2]) + t[k];
  }
  st_similarity T;
  CHECK_OK(st_align_similarity(src, dst, NULL, N, &T));
  CHECK_NEAR(T.s, s, 1e-12);
  for (int k = 0; k < 9; k++) CHECK_NEAR(T.R[k], R[k], 1e-12);
  for (int k = 0; k < 3; k++) CHECK_NEAR(T.t[k], t[k], 1e-11);
  CHECK(T.rms < 1e-11);
  /* With noise: unbiased to within the noise; rms ~ noise level. */
  for (int i = 0; i < 3 * N; i++) dst[i] += 0.01 * st_rng_normal(&r);
  CHECK_OK(st_align_similarity(src, dst, NULL, N, &T));
  CHECK_NEAR(T.s, s, 0.01);
  CHECK(T.rms > 0.005 && T.rms < 0.03);
  /* Planar data (cameras on a flat transect) is fine; collinear is not. */
  for (int i = 0; i < N; i++) src[3 * i + 2] = 0;
  CHECK_OK(st_align_similarity(src, dst, NULL, N, &T));
  for (int i = 0; i < N; i++) src[3 * i] = i, src[3 * i + 1] = 2 * i, src[3 * i + 2] = 0;
  CHECK(st_align_similarity(src, dst, NULL, N, &T) == ST_ERR_RANGE);
  CHECK(st_align_similarity(src, dst, NULL, 2, &T) == ST_ERR_RANGE);
}

/* The real COLMAP on a small simulated scene: most images register and the
 * reconstructed centres match the true ones up to a similarity. */
ST_TEST(test_colmap_registers) {
  if (st_test_system("command -v colmap >/dev/null 2>&1") != 0 && !getenv("SEATHRU_COLMAP")) {
    CHECK_MSG(0, "colmap not found");
    return;
  }
  st_sim_config c;
  st_sim_config_default(&c);
  c.num_images = 12;
  c.width = 320;
  c.height = 240;
  c.run_colmap = 1;
  c.num_threads = 2;
  /* Self-calibration from a forward-moving transect is weak (COLMAP often
   * settles 5-20 % off in focal length and bends the path), so this test of
   * the simulator's geometry gives COLMAP the true intrinsics. */
  c.colmap_known_intrinsics = 1;
  char ws[4096];
  snprintf(ws, sizeof ws, "%s/ws", st_test_tmpdir("colmap"));
  CHECK_OK(st_sim_run(&c, ws));
  st_model gt, rec;
  CHECK_OK(st_model_read(&gt, mkpath(ws, "sparse_gt/0"), ST_MODEL_TXT));
  CHECK_OK(st_model_read(&rec, mkpath(ws, "sparse/0"), ST_MODEL_AUTO));
  if (st_test_failed_now()) return;
  CHECK_MSG(rec.num_images >= 10, "COLMAP registered %zu of 12 images", rec.num_images);
  CHECK(rec.num_points > 200);
  double src[3 * 12], dst[3 * 12];
  size_t n = 0;
  for (size_t i = 0; i < rec.num_images && n < 12; i++) {
    int64_t j = st_model_find_image_by_name(&gt, rec.images[i].name);
    CHECK(j >= 0);
    if (j < 0) continue;
    st_image_center(&rec.images[i], &src[3 * n]);
    st_image_center(&gt.images[j], &dst[3 * n]);
    n++;
  }
  st_similarity T;
  CHECK_OK(st_align_similarity(src, dst, NULL, n, &T));
  /* Incremental SfM of a forward-moving transect drifts in scale (measured:
   * 5-7 % rms of the 2.75 m path, even with the true intrinsics), so the
   * mapper's trajectory is only checked for gross errors here ... */
  CHECK_MSG(T.rms < 0.1 * 2.75, "camera centre rms after alignment %g m", T.rms);
  fprintf(stderr, "  colmap: %zu/12 images registered, %zu points, centre rms %.4f m after similarity (scale %.3f)\n",
          rec.num_images, rec.num_points, T.rms, T.s);
  /* ... and the images' geometry is checked exactly: COLMAP triangulates its
   * own matches from the TRUE poses and intrinsics with sub-pixel error. */
  st_model tri_in;
  CHECK_OK(st_model_copy(&tri_in, &gt));
  if (st_test_failed_now()) return;
  for (size_t i = 0; i < tri_in.num_images; i++) {
    /* The database numbers images in extraction order; the mapper's model
     * carries those ids. */
    int64_t j = st_model_find_image_by_name(&rec, tri_in.images[i].name);
    CHECK_MSG(j >= 0, "%s not registered", tri_in.images[i].name);
    if (j >= 0) tri_in.images[i].image_id = rec.images[j].image_id;
    free(tri_in.images[i].xy), free(tri_in.images[i].point3D_ids);
    tri_in.images[i].xy = NULL, tri_in.images[i].point3D_ids = NULL, tri_in.images[i].num_points2D = 0;
  }
  for (size_t p = 0; p < tri_in.num_points; p++) free(tri_in.points[p].track);
  free(tri_in.points);
  tri_in.points = NULL, tri_in.num_points = 0;
  char tin[4200], tout[4200];
  snprintf(tin, sizeof tin, "%s/tri_in", ws);
  snprintf(tout, sizeof tout, "%s/tri_out", ws);
  CHECK_OK(st_model_write(&tri_in, tin, ST_MODEL_TXT));
  CHECK_OK(st_mkdirs(tout));
  int rc = st_test_system("QT_QPA_PLATFORM=offscreen colmap point_triangulator --database_path '%s/database.db' "
                          "--image_path '%s/images' --input_path '%s' --output_path '%s' >'%s/tri.log' 2>&1",
                          ws, ws, tin, tout, ws);
  CHECK_MSG(rc == 0, "point_triangulator failed (%d)", rc);
  st_model tri;
  CHECK_OK(st_model_read(&tri, tout, ST_MODEL_AUTO));
  if (!st_test_failed_now()) {
    double e = 0;
    for (size_t p = 0; p < tri.num_points; p++) e += tri.points[p].error;
    e /= tri.num_points ? (double)tri.num_points : 1;
    fprintf(stderr, "  colmap: %zu points triangulated from the true poses, mean reprojection error %.3f px\n",
            tri.num_points, e);
    CHECK(tri.num_points > 300);
    CHECK_MSG(e < 0.7, "reprojection error with the true poses %g px", e);
    st_model_free(&tri);
  }
  st_model_free(&tri_in);
  st_model_free(&gt);
  st_model_free(&rec);
}
