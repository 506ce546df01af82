/* `seathru depth` and field/st_depth: closed-form per-ray statistics, the
 * confidence formula, ranges and the 16-bit PNG code; then end to end on a
 * small simulated underwater scene with the TRUE cameras (sparse_gt/0,
 * metres): simulate -> train briefly -> depth, checked against the
 * simulator's gt/STEM.depth.exr, the TIFF/PNG16/JSON products against each
 * other, and the real `colmap stereo_fusion` on the dense workspace.
 * Bad input must fail with a message and leave nothing behind. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_dense.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "colmap_ext/st_depth_export.h"
#include "field/st_depth.h"
#include "sim/st_sim.h"
#include "tests/st_test.h"

/* ---------------- closed forms ---------------- */

ST_TEST(ray_stats_single_interval) {
  /* one interval of density s on [a, b]: opacity 1 - e^{-s (b-a)}, the
   * weight reaches 0.5 at a + ln2 / s, one midpoint has no spread */
  float t0 = 2.0f, t1 = 3.0f, sg = 2.0f;
  double op, med, sp;
  st_depth_ray_stats(1, &t0, &t1, &sg, &op, &med, &sp);
  CHECK_NEAR(op, 1 - exp(-2.0), 1e-12);
  CHECK_NEAR(med, 2.0 + log(2.0) / 2.0, 1e-6);
  CHECK_NEAR(sp, 0, 1e-12);
  /* too thin to reach 0.5: no median */
  sg = 0.5f;
  st_depth_ray_stats(1, &t0, &t1, &sg, &op, &med, &sp);
  CHECK_NEAR(op, 1 - exp(-0.5), 1e-12);
  CHECK(med == 0);
}

ST_TEST(ray_stats_two_equal_weights) {
  /* tau_1 = ln 2 gives w_1 = 1/2; an opaque second interval takes the other
   * half: midpoints m1, m2 with equal weight -> spread |m2 - m1| / 2, and the
   * median is reached exactly at the end of the first interval */
  float t0[3] = {1.0f, 1.5f, 2.0f}, t1[3] = {1.25f, 2.0f, 2.5f};
  float sg[3] = {(float)(log(2.0) / 0.25), 0.0f, INFINITY};
  double op, med, sp;
  st_depth_ray_stats(3, t0, t1, sg, &op, &med, &sp);
  CHECK_NEAR(op, 1.0, 1e-12);
  CHECK_NEAR(med, 1.25, 1e-6);
  CHECK_NEAR(sp, 0.5 * (2.25 - 1.125), 1e-6);
  double o2, m2, s2;
  st_depth_ray_stats(0, NULL, NULL, NULL, &o2, &m2, &s2);
  CHECK(o2 == 0 && m2 == 0 && s2 == 0);
}

ST_TEST(confidence_formula) {
  CHECK_NEAR(st_depth_confidence(1.0f, 2.0f, 0.0f, 0.5f, 0.05f), 1.0, 1e-7);
  /* spread of kappa * depth halves it */
  CHECK_NEAR(st_depth_confidence(1.0f, 2.0f, 0.1f, 0.5f, 0.05f), 0.5, 1e-6);
  CHECK_NEAR(st_depth_confidence(0.8f, 2.0f, 0.2f, 0.5f, 0.05f), 0.8 / 5.0, 1e-6);
  CHECK(st_depth_confidence(0.4f, 2.0f, 0.0f, 0.5f, 0.05f) == 0); /* below the threshold */
  CHECK(st_depth_confidence(1.0f, 0.0f, 0.0f, 0.5f, 0.05f) == 0); /* no depth */
  CHECK(st_depth_confidence(1.0f, NAN, 0.0f, 0.5f, 0.05f) == 0);
}

ST_TEST(range_and_png16_code) {
  float d[7] = {0, 3.0f, 1.0f, NAN, 2.0f, 0, 10.0f};
  st_depth_range r;
  CHECK_OK(st_depth_range_of(d, 7, &r));
  CHECK(r.valid == 4 && r.total == 7);
  CHECK_NEAR(r.min, 1, 0);
  CHECK_NEAR(r.max, 10, 0);
  CHECK_NEAR(r.median, 2.5, 1e-12);
  CHECK_NEAR(r.valid_fraction, 4.0 / 7.0, 1e-12);
  CHECK_OK(st_depth_range_of(d, 1, &r));
  CHECK(r.valid == 0 && r.min == 0 && r.max == 0 && r.median == 0);

  double step = st_depth_png16_step(10.0);
  CHECK_NEAR(step, 10.0 / 65535, 1e-15);
  float z[5] = {0, 1e-9f, 3.3333f, 10.0f, NAN}, v[5];
  st_depth_png16_encode(z, 5, step, v);
  long code[5];
  for (int i = 0; i < 5; i++) code[i] = lrintf(v[i] * 65535.0f);
  CHECK(code[0] == 0 && code[4] == 0);
  CHECK(code[1] == 1);     /* a valid depth never becomes "no depth" */
  CHECK(code[3] == 65535); /* the maximum uses the full range */
  CHECK(fabs(code[2] * step - 3.3333) <= 0.5 * step + 1e-9);
}

/* ---------------- end to end ---------------- */

enum { NIMG = 10, IW = 96, IH = 72 };
#define TRAIN_ITERS 100
#define TRAIN_BATCH 256
/* the CLI test renders through the field (twice per image): smaller */
enum { CLI_NIMG = 6, CLI_W = 64, CLI_H = 48 };

/* A brief `seathru train` run on the true cameras (TRAIN_ITERS x
 * TRAIN_BATCH rays): seconds, not a converged field. */
static int train_small(const char *root, const char *ws, const char *model_dir) {
  int rc = st_test_system("'%s' train --workspace_path '%s' --input_path '%s/sparse_gt/0' --linear_image_path "
                          "'%s/linear' --output_path '%s' --max_iterations %d --batch_rays %d --medium 6 --quiet 1 "
                          "--occupancy_resolution 64 "
                          "> '%s/train.log' 2>&1",
                          st_test_cli(), ws, ws, ws, model_dir, TRAIN_ITERS, TRAIN_BATCH, root);
  CHECK_MSG(rc == 0, "train failed (%d), see %s/train.log", rc, root);
  return rc;
}

static double frac(size_t a, size_t b) { return b ? (double)a / (double)b : 0; }

static int load1(const char *path, st_image *img) {
  memset(img, 0, sizeof *img);
  return st_image_load(path, ST_ENC_LINEAR, 1, img, NULL);
}

/* Binary PLY from stereo_fusion: x y z nx ny nz (float), r g b (uchar). */
static float *read_fused_ply(const char *path, long *n) {
  uint8_t *buf;
  size_t len;
  *n = 0;
  if (st_read_file(path, &buf, &len)) return NULL;
  char *hdr = strstr((char *)buf, "end_header\n");
  char *ev = strstr((char *)buf, "element vertex ");
  if (!hdr || !ev) {
    free(buf);
    return NULL;
  }
  long nv = strtol(ev + 15, NULL, 10);
  const uint8_t *v = (const uint8_t *)hdr + strlen("end_header\n");
  const size_t stride = 6 * sizeof(float) + 3;
  if (nv <= 0 || (size_t)(v - buf) + (size_t)nv * stride > len) {
    free(buf);
    return NULL;
  }
  float *xyz = malloc((size_t)nv * 3 * sizeof(float));
  for (long i = 0; i < nv; i++) memcpy(xyz + 3 * i, v + (size_t)i * stride, 3 * sizeof(float));
  free(buf);
  *n = nv;
  return xyz;
}


static int simulate(const char *root, const char *ws, int n, int w, int h) {
  int rc = st_test_system("'%s' simulate --output_path '%s' --num_images %d --width %d --height %d --quiet 1 "
                          "> '%s/sim.log' 2>&1",
                          st_test_cli(), ws, n, w, h, root);
  CHECK_MSG(rc == 0, "simulate failed (%d), see %s/sim.log", rc, root);
  return rc;
}

/* Accuracy and consistency of the D/depth/ products against the simulator's
 * ground truth.  Returns the numbers for the caller to bound. */
typedef struct {
  double absrel, coverage, water_invalid, max_png_err;
  double geo_mismatch; /* fraction of pixels where stereo/ and depth/ disagree on validity */
  size_t gt_surf, gt_water;
  int consistent; /* TIFF == geometric.bin, PNG zero codes == invalid, JSON == maps, confidence in [0,1] */
} depth_eval;

static void evaluate(const char *ws, const char *dense, int nimg, int IW, int IH, int geo_is_depth,
                     depth_eval *ev) {
  memset(ev, 0, sizeof *ev);
  ev->consistent = 1;
  char p[4600];
  snprintf(p, sizeof p, "%s/depth/ranges.json", dense);
  st_json_doc *doc = NULL;
  CHECK_OK(st_json_read_file(&doc, p));
  if (!doc) return;
  const st_json *imgs = st_json_get(st_json_root(doc), "images");
  CHECK(st_json_len(imgs) == (size_t)nimg);
  size_t covered = 0, water_invalid = 0, nrel = 0;
  double sum_rel = 0;
  for (int i = 0; i < nimg && !st_test_failed_now(); i++) {
    const st_json *ji = st_json_at(imgs, (size_t)i);
    const char *stem = st_json_string(st_json_get(ji, "stem"));
    CHECK(stem != NULL);
    if (!stem) break;
    st_image gt, tif, png, conf, nrm;
    snprintf(p, sizeof p, "%s/gt/%s.depth.exr", ws, stem);
    CHECK_OK(load1(p, &gt));
    snprintf(p, sizeof p, "%s/depth/%s.tiff", dense, stem);
    CHECK_OK(load1(p, &tif));
    snprintf(p, sizeof p, "%s/depth/%s.png", dense, stem);
    CHECK_OK(load1(p, &png));
    snprintf(p, sizeof p, "%s/depth/%s.confidence.tiff", dense, stem);
    CHECK_OK(load1(p, &conf));
    memset(&nrm, 0, sizeof nrm);
    snprintf(p, sizeof p, "%s/depth/%s.normals.exr", dense, stem);
    CHECK_OK(st_image_load(p, ST_ENC_LINEAR, -1, &nrm, NULL));
    float *geo = NULL;
    int64_t gw = 0, gh = 0;
    int gc = 0;
    snprintf(p, sizeof p, "%s/stereo/depth_maps/%s.png.geometric.bin", dense, stem);
    CHECK_OK(st_dense_read_array(p, &geo, &gw, &gh, &gc));
    double step = -1;
    snprintf(p, sizeof p, "%s/depth/%s.png.json", dense, stem);
    st_json_doc *side = NULL;
    if (st_json_read_file(&side, p) == ST_OK) {
      step = st_json_number(st_json_get(st_json_root(side), "png16_step"), -1);
      st_json_doc_free(side);
    }
    CHECK(step > 0);
    int sizes_ok = gt.width == IW && gt.height == IH && tif.width == IW && tif.height == IH && png.width == IW &&
                   png.height == IH && conf.width == IW && nrm.channels == 3 && gw == IW && gh == IH && gc == 1;
    CHECK(sizes_ok);
    if (st_test_failed_now()) {
      free(geo);
      st_image_free(&gt), st_image_free(&tif), st_image_free(&png), st_image_free(&conf), st_image_free(&nrm);
      break;
    }
    double jmin = st_json_number(st_json_get(ji, "min"), -1), jmax = st_json_number(st_json_get(ji, "max"), -1);
    double jstep = st_json_number(st_json_get(ji, "png16_step"), -1);
    double tmin = INFINITY, tmax = 0;
    size_t nvalid = 0;
    for (int k = 0; k < IW * IH; k++) {
      float g = gt.pixels[k], d = tif.pixels[k], c = conf.pixels[k];
      if (d > 0) tmin = fmin(tmin, d), tmax = fmax(tmax, d), nvalid++;
      if (geo_is_depth && geo[k] != d) ev->consistent = 0;
      /* half a pixel apart (st_depth_export.h), so validity differs only at silhouettes */
      if ((geo[k] > 0) != (d > 0)) ev->geo_mismatch += 1.0;
      long code = lrintf(png.pixels[k] * 65535.0f);
      if ((code == 0) != !(d > 0)) ev->consistent = 0;
      if (d > 0) ev->max_png_err = fmax(ev->max_png_err, fabs((double)code * step - d) / step);
      if (!(c >= 0 && c <= 1) || (d == 0 && c != 0)) ev->consistent = 0;
      if (g > 0) {
        ev->gt_surf++;
        if (d > 0) {
          covered++;
          sum_rel += fabs(d - g) / g;
          nrel++;
        }
      } else {
        ev->gt_water++;
        if (d == 0) water_invalid++;
      }
    }
    if (nvalid && !(fabs(jmin - tmin) <= 1e-6 * tmax && fabs(jmax - tmax) <= 1e-6 * tmax)) ev->consistent = 0;
    if (!(fabs(jstep - step) <= 1e-12 * step)) ev->consistent = 0;
    CHECK_NEAR(st_json_number(st_json_get(ji, "valid_fraction"), -1), frac(nvalid, IW * IH), 1e-9);
    free(geo);
    st_image_free(&gt), st_image_free(&tif), st_image_free(&png), st_image_free(&conf), st_image_free(&nrm);
  }
  st_json_doc_free(doc);
  ev->geo_mismatch /= (double)(nimg * IW * IH);
  ev->absrel = nrel ? sum_rel / (double)nrel : INFINITY;
  ev->coverage = frac(covered, ev->gt_surf);
  ev->water_invalid = frac(water_invalid, ev->gt_water);
}

/* Fused points projected into true view img_005: fraction whose camera z is
 * within rel of the gt depth at their pixel (points hidden behind the visible
 * surface are skipped). */
static double fused_on_surface(const char *ws, const char *ply, double rel, long *npts_out, size_t *seen_out) {
  long npts = 0;
  float *xyz = read_fused_ply(ply, &npts);
  *npts_out = npts;
  *seen_out = 0;
  if (!xyz) return 0;
  st_model gtm;
  char p[4600];
  snprintf(p, sizeof p, "%s/sparse_gt/0", ws);
  if (st_model_read(&gtm, p, ST_MODEL_AUTO)) {
    free(xyz);
    return 0;
  }
  int64_t j = st_model_find_image_by_name(&gtm, "img_005.png");
  st_image gt0;
  snprintf(p, sizeof p, "%s/gt/img_005.depth.exr", ws);
  size_t seen = 0, close = 0;
  if (j >= 0 && load1(p, &gt0) == ST_OK) {
    const st_image_rec *im = &gtm.images[j];
    const st_camera *cam = st_model_find_camera(&gtm, im->camera_id);
    for (long i = 0; i < npts; i++) {
      double xw[3] = {xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]}, xc[3], uv[2];
      st_image_world_to_cam(im, xw, xc);
      if (xc[2] <= 0 || st_camera_project(cam, xc, uv) != ST_OK) continue;
      long u = (long)floor(uv[0]), v = (long)floor(uv[1]);
      if (u < 1 || v < 1 || u >= IW - 1 || v >= IH - 1) continue;
      float g = gt0.pixels[v * IW + u];
      if (!(g > 0) || xc[2] > (1 + rel) * g) continue;
      seen++;
      if (fabs(xc[2] - g) <= rel * g) close++;
    }
    st_image_free(&gt0);
  }
  st_model_free(&gtm);
  free(xyz);
  *seen_out = seen;
  return frac(close, seen);
}

/* The export path with the simulator's true depth maps standing in for
 * rendered ones: exact maps, exact invalid open water, and the real COLMAP
 * fuses and meshes the workspace on the true surface. */
ST_TEST(export_true_depth_colmap_fusion) {
  const char *root = st_test_tmpdir("export_gt");
  char ws[4200], dense[4200], p[4600];
  snprintf(ws, sizeof ws, "%s/ws", root);
  snprintf(dense, sizeof dense, "%s/dense", root);
  if (simulate(root, ws, NIMG, IW, IH)) return;
  st_model m;
  snprintf(p, sizeof p, "%s/sparse_gt/0", ws);
  CHECK_OK(st_model_read(&m, p, ST_MODEL_AUTO));
  if (st_test_failed_now()) return;
  st_depth_export_opts xo;
  memset(&xo, 0, sizeof xo);
  xo.opacity_threshold = 0.5;
  xo.kappa = 0.05;
  st_depth_export *x = NULL;
  CHECK_OK(st_depth_export_begin(&x, dense, &m, &xo));
  if (!x) return;
  float *rgb = malloc(3 * sizeof(float) * IW * IH), *mvs = malloc(sizeof(float) * IW * IH);
  /* the same scene and rig as `seathru simulate` above, for depth along
   * COLMAP MVS's rays (principal point + 0.5 px) */
  st_sim_config sc;
  st_sim_config_default(&sc);
  sc.num_images = NIMG, sc.width = IW, sc.height = IH;
  st_scene *scene = NULL;
  CHECK_OK(st_sim_scene_create(&sc, &scene));
  for (size_t i = 0; i < m.num_images && !st_test_failed_now(); i++) {
    char stem[256];
    st_path_stem(stem, sizeof stem, m.images[i].name);
    st_image gt, lin;
    memset(&lin, 0, sizeof lin);
    snprintf(p, sizeof p, "%s/gt/%s.depth.exr", ws, stem);
    CHECK_OK(load1(p, &gt));
    snprintf(p, sizeof p, "%s/linear/%s.png", ws, stem);
    CHECK_OK(st_image_load(p, ST_ENC_LINEAR, 3, &lin, NULL));
    if (st_test_failed_now()) break;
    for (int k = 0; k < IW * IH; k++)
      for (int c = 0; c < 3; c++) rgb[c * IW * IH + k] = lin.pixels[3 * k + c];
    int idx = -1;
    sscanf(stem, "img_%d", &idx);
    st_sim_camera c;
    CHECK_OK(st_sim_rig(&sc, scene, idx - 1, &c));
    c.cx += 0.5, c.cy += 0.5;
    CHECK_OK(st_sim_render(&sc, scene, &c, NULL, NULL, mvs, NULL));
    CHECK_OK(st_depth_export_add(x, i, rgb, gt.pixels, NULL, mvs));
    st_image_free(&gt), st_image_free(&lin);
  }
  free(rgb);
  free(mvs);
  st_scene_free(scene);
  if (st_test_failed_now()) {
    st_depth_export_abort(x);
    CHECK(!st_path_exists(dense));
    st_model_free(&m);
    return;
  }
  CHECK(!st_path_exists(dense)); /* nothing under the final name before commit */
  CHECK_OK(st_depth_export_commit(x));
  depth_eval ev;
  evaluate(ws, dense, NIMG, IW, IH, 0, &ev);
  CHECK(ev.consistent);
  CHECK_MSG(ev.geo_mismatch < 0.03, "stereo/ and depth/ validity differ on %.4f of the pixels", ev.geo_mismatch);
  CHECK_MSG(ev.max_png_err <= 0.5 + 1e-3, "PNG16 decodes %.4f steps away from the TIFF depth", ev.max_png_err);
  CHECK_NEAR(ev.absrel, 0, 1e-6); /* float TIFF holds the gt exactly */
  CHECK_NEAR(ev.coverage, 1, 0);
  CHECK(ev.gt_water > 0);
  CHECK_NEAR(ev.water_invalid, 1, 0);

  char ply[4300], mesh[4300];
  snprintf(ply, sizeof ply, "%s/fused.ply", root);
  snprintf(mesh, sizeof mesh, "%s/meshed.ply", root);
  int rc = st_test_system("colmap stereo_fusion --workspace_path '%s' --input_type geometric --output_path '%s' "
                          "> '%s/fusion.log' 2>&1",
                          dense, ply, root);
  CHECK_MSG(rc == 0, "colmap stereo_fusion failed (%d), see %s/fusion.log", rc, root);
  if (rc) {
    st_model_free(&m);
    return;
  }
  long npts;
  size_t seen;
  double on1 = fused_on_surface(ws, ply, 0.01, &npts, &seen);
  double on = fused_on_surface(ws, ply, 0.03, &npts, &seen);
  fprintf(stderr, "  fused (true depth): %ld points, %zu in front of view 5, %.4f within 1%%, %.4f within 3%% of "
                  "the true depth\n",
          npts, seen, on1, on);
  CHECK_MSG(npts > IW * IH / 4, "fusion produced %ld points", npts);
  CHECK(seen > 500);
  CHECK_MSG(on > 0.97, "only %.4f of the fused points lie on the true surface", on);
  /* (delaunay_mesher needs a COLMAP built with CGAL; Debian's is not) */
  rc = st_test_system("colmap poisson_mesher --input_path '%s' --output_path '%s' --PoissonMeshing.depth 6 "
                      "> '%s/mesher.log' 2>&1", ply, mesh,
                      root);
  CHECK_MSG(rc == 0, "colmap poisson_mesher failed (%d), see %s/mesher.log", rc, root);
  CHECK(st_test_system("grep -q 'element face' '%s'", mesh) == 0);
  st_model_free(&m);
}

/* The CLI on a briefly trained field: everything written, consistent and
 * atomic; bad input fails cleanly.  A few hundred iterations on 96x72 images
 * do not give converged geometry, so accuracy is printed, not bounded, here
 * (docs/depth.md; scripts/bench_depth measures it on longer runs). */
ST_TEST(depth_cli_on_trained_field) {
  const char *root = st_test_tmpdir("cli");
  const char *cli = st_test_cli();
  char ws[4200], model[4200], dense[4200], p[4600];
  snprintf(ws, sizeof ws, "%s/ws", root);
  snprintf(model, sizeof model, "%s/model", root);
  snprintf(dense, sizeof dense, "%s/dense", root);
  if (simulate(root, ws, CLI_NIMG, CLI_W, CLI_H)) return;
  if (train_small(root, ws, model)) return;

  /* bad input: nothing is created, and an existing output is kept */
  char list[4300], keep[4300], old[4400];
  snprintf(list, sizeof list, "%s/bad_list.txt", root);
  const char *bad = "img_001.png\nno_such_image.png\n";
  CHECK_OK(st_write_file_atomic(list, bad, strlen(bad)));
  int rc = st_test_system("'%s' depth --model_path '%s' --output_path '%s' --image_list_path '%s' --quiet 1 "
                          "> '%s/bad1.log' 2>&1",
                          cli, model, dense, list, root);
  CHECK(rc > 0);
  CHECK(!st_path_exists(dense));
  CHECK_MSG(st_test_system("grep -q 'no_such_image.png' '%s/bad1.log'", root) == 0,
            "the error does not name the unknown image (%s/bad1.log)", root);
  rc = st_test_system("'%s' depth --model_path '%s/nothing' --output_path '%s' --quiet 1 > '%s/bad2.log' 2>&1", cli,
                      root, dense, root);
  CHECK(rc > 0);
  CHECK(!st_path_exists(dense));
  CHECK(st_test_system("grep -q 'field.ckpt' '%s/bad2.log'", root) == 0);
  snprintf(keep, sizeof keep, "%s/keep", root);
  snprintf(old, sizeof old, "%s/old.txt", keep);
  CHECK_OK(st_mkdirs(keep));
  CHECK_OK(st_write_file_atomic(old, "x", 1));
  rc = st_test_system("'%s' depth --model_path '%s' --output_path '%s' --metric 1 --quiet 1 > '%s/bad3.log' 2>&1",
                      cli, model, keep, root); /* --metric without the true cameras */
  CHECK(rc > 0);
  CHECK(st_path_exists(old));
  CHECK_MSG(st_test_system("ls -d '%s'/keep.tmp* > /dev/null 2>&1", root) != 0, "a temporary directory was left");

  /* a subset by list */
  const char *two = "img_003.png\n# comment\nimg_006.png\n";
  CHECK_OK(st_write_file_atomic(list, two, strlen(two)));
  rc = st_test_system("'%s' depth --model_path '%s' --workspace_path '%s' --output_path '%s' --image_list_path '%s' "
                      "--metric 1 > '%s/depth.log' 2>&1",
                      cli, model, ws, dense, list, root);
  CHECK_MSG(rc == 0, "depth failed (%d), see %s/depth.log", rc, root);
  if (rc) return;
  CHECK(st_test_system("test $(grep -c 'seathru depth: \\[' '%s/depth.log') -eq 2", root) == 0);
  CHECK(st_test_system("test $(wc -l < '%s/stereo/fusion.cfg') -eq 2", dense) == 0);
  snprintf(p, sizeof p, "%s/images/img_003.png", dense);
  CHECK(st_path_exists(p));
  snprintf(p, sizeof p, "%s/images/img_001.png", dense);
  CHECK(!st_path_exists(p));
  snprintf(p, sizeof p, "%s/depth/ranges.json", dense);
  st_json_doc *doc = NULL;
  CHECK_OK(st_json_read_file(&doc, p));
  if (doc) {
    const st_json *jr = st_json_root(doc);
    CHECK(st_json_len(st_json_get(jr, "images")) == 2);
    CHECK(strcmp(st_json_string(st_json_get(jr, "units")) ? st_json_string(st_json_get(jr, "units")) : "", "metres") == 0);
    /* the model IS the true frame (sparse_gt), so the metric scale is 1 */
    const st_json *met = st_json_get(jr, "metric");
    CHECK_NEAR(st_json_number(st_json_get(met, "metres_per_unit"), -1), 1.0, 1e-6);
    CHECK(st_json_bool(st_json_get(met, "applied"), 0) == 1);
    st_json_doc_free(doc);
  }

  const char *need[] = {"images/img_003.png", "sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin",
                        "stereo/depth_maps/img_006.png.photometric.bin", "stereo/normal_maps/img_006.png.geometric.bin",
                        "stereo/patch-match.cfg", "stereo/fusion.cfg", "depth/img_006.png.json",
                        "depth/img_006.normals.exr", "depth/img_003.confidence.tiff"};
  for (size_t i = 0; i < sizeof need / sizeof *need; i++) {
    snprintf(p, sizeof p, "%s/%s", dense, need[i]);
    CHECK_MSG(st_path_exists(p), "missing %s", p);
  }
  depth_eval ev;
  evaluate(ws, dense, 2, CLI_W, CLI_H, 0, &ev);
  CHECK(ev.consistent);
  CHECK_MSG(ev.geo_mismatch < 0.03, "stereo/ and depth/ validity differ on %.4f of the pixels", ev.geo_mismatch);
  CHECK_MSG(ev.max_png_err <= 0.5 + 1e-3, "PNG16 decodes %.4f steps away from the TIFF depth", ev.max_png_err);
  fprintf(stderr, "  trained field (%d it) vs gt: AbsRel %.4f, coverage %.4f of %zu surface px, open water invalid "
                  "%.4f of %zu px\n",
          TRAIN_ITERS, ev.absrel, ev.coverage, ev.gt_surf, ev.water_invalid, ev.gt_water);
  /* `seathru render --depth_formats` writes the same encodings for any poses */
  rc = st_test_system("'%s' render --model_path '%s' --output_path '%s/render' --image_list_path '%s' "
                      "--depth_formats tiff,png16 --quiet 1 > '%s/render.log' 2>&1",
                      cli, model, root, list, root);
  CHECK_MSG(rc == 0, "render failed (%d), see %s/render.log", rc, root);
  if (rc == 0) {
    st_image ex, tf, pn;
    double step = -1;
    snprintf(p, sizeof p, "%s/render/img_003.depth.exr", root);
    CHECK_OK(load1(p, &ex));
    snprintf(p, sizeof p, "%s/render/img_003.depth.tiff", root);
    CHECK_OK(load1(p, &tf));
    snprintf(p, sizeof p, "%s/render/img_003.depth.png", root);
    CHECK_OK(load1(p, &pn));
    snprintf(p, sizeof p, "%s/render/img_003.depth.png.json", root);
    st_json_doc *side = NULL;
    if (st_json_read_file(&side, p) == ST_OK) {
      step = st_json_number(st_json_get(st_json_root(side), "png16_step"), -1);
      st_json_doc_free(side);
    }
    CHECK(step > 0);
    if (!st_test_failed_now() && ex.width == tf.width && ex.width == pn.width && ex.height == pn.height) {
      double worst = 0;
      int same = 1;
      for (int64_t k = 0; k < ex.width * ex.height; k++) {
        same &= ex.pixels[k] == tf.pixels[k];
        long code = lrintf(pn.pixels[k] * 65535.0f);
        if ((code == 0) != !(ex.pixels[k] > 0)) same = 0;
        if (ex.pixels[k] > 0) worst = fmax(worst, fabs(code * step - ex.pixels[k]) / step);
      }
      CHECK(same);
      CHECK(worst <= 0.5 + 1e-3);
      /* seathru depth renders the same median depth as st_render_view (the
       * model is the true frame: metric scale 1 up to rounding) */
      st_image dd;
      snprintf(p, sizeof p, "%s/depth/img_003.tiff", dense);
      CHECK_OK(load1(p, &dd));
      double maxrel = 0;
      for (int64_t k = 0; dd.pixels && dd.width == ex.width && k < ex.width * ex.height; k++)
        maxrel = fmax(maxrel, fabs(dd.pixels[k] - ex.pixels[k]) / fmax(ex.pixels[k], 1e-6f));
      CHECK(dd.width == ex.width && dd.height == ex.height);
      CHECK_MSG(maxrel < 1e-5, "seathru depth and seathru render differ by %.3g (relative)", maxrel);
      st_image_free(&dd);
    } else {
      CHECK(!"render depth files differ in size");
    }
    st_image_free(&ex), st_image_free(&tf), st_image_free(&pn);
  }
  rc = st_test_system("'%s' render --model_path '%s' --output_path '%s/render2' --depth_formats jpg --quiet 1 "
                      "> '%s/render2.log' 2>&1",
                      cli, model, root, root);
  CHECK(rc > 0);
  CHECK(st_test_system("grep -q 'depth_formats' '%s/render2.log'", root) == 0);

  /* the rendered colour went into images/ at the camera's size */
  st_image col;
  snprintf(p, sizeof p, "%s/images/img_006.png", dense);
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 3, &col, NULL));
  CHECK(col.width == CLI_W && col.height == CLI_H);
  st_image_free(&col);
}
