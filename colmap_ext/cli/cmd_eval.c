/* `seathru eval`: PSNR / SSIM of a trained model on the test views, plus
 * clean-image PSNR and depth errors against ground truth when the workspace
 * has it (docs/cli.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "field/st_render.h"
#include "field/st_trainer.h"
#include "sim/st_align.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

const char st_cmd_eval_help[] = "evaluate a trained model on test views (PSNR, SSIM, clean PSNR, depth)";

/* Value in the evaluation encoding: clipped to [0,1], then sRGB-encoded for
 * sRGB inputs (what NeRF papers compare for 8-bit images). */
static float enc_val(float v, int srgb) {
  v = fminf(fmaxf(v, 0.0f), 1.0f);
  return srgb ? st_linear_to_srgb(v) : v;
}

static double psnr_planes(const float *a, const float *b, size_t n, int srgb, const uint8_t *mask) {
  double se = 0;
  size_t cnt = 0;
  for (int c = 0; c < 3; c++)
    for (size_t i = 0; i < n; i++) {
      if (mask && !mask[i]) continue;
      double d = enc_val(a[c * n + i], srgb) - enc_val(b[c * n + i], srgb);
      se += d * d;
      cnt++;
    }
  if (!cnt) return NAN;
  double mse = se / (double)cnt;
  return mse > 0 ? -10.0 * log10(mse) : 100.0;
}

/* SSIM (Wang et al. 2004): 11x11 Gaussian window, sigma 1.5, K1 0.01, K2
 * 0.03, L 1, over the valid region (window fully inside), per channel,
 * averaged. */
static double ssim_channel(const float *x, const float *y, int w, int h) {
  const int R = 5;
  double g[11], gs = 0;
  for (int i = -R; i <= R; i++) gs += g[i + R] = exp(-(double)(i * i) / (2 * 1.5 * 1.5));
  for (int i = 0; i < 11; i++) g[i] /= gs;
  if (w < 11 || h < 11) return NAN;
  int ow = w - 10, oh = h - 10;
  /* horizontal pass of x, y, x^2, y^2, xy */
  size_t nh = (size_t)ow * h;
  double *hp = malloc(5 * nh * sizeof *hp);
  if (!hp) return NAN;
  for (int r = 0; r < h; r++)
    for (int c = 0; c < ow; c++) {
      double s[5] = {0, 0, 0, 0, 0};
      for (int k = 0; k < 11; k++) {
        double a = x[(size_t)r * w + c + k], b = y[(size_t)r * w + c + k];
        s[0] += g[k] * a, s[1] += g[k] * b, s[2] += g[k] * a * a, s[3] += g[k] * b * b, s[4] += g[k] * a * b;
      }
      for (int q = 0; q < 5; q++) hp[q * nh + (size_t)r * ow + c] = s[q];
    }
  const double C1 = 0.01 * 0.01, C2 = 0.03 * 0.03;
  double sum = 0;
  for (int r = 0; r < oh; r++)
    for (int c = 0; c < ow; c++) {
      double s[5] = {0, 0, 0, 0, 0};
      for (int k = 0; k < 11; k++)
        for (int q = 0; q < 5; q++) s[q] += g[k] * hp[q * nh + (size_t)(r + k) * ow + c];
      double mx = s[0], my = s[1], vx = s[2] - mx * mx, vy = s[3] - my * my, cxy = s[4] - mx * my;
      sum += ((2 * mx * my + C1) * (2 * cxy + C2)) / ((mx * mx + my * my + C1) * (vx + vy + C2));
    }
  free(hp);
  return sum / ((double)ow * oh);
}

static double ssim_planes(const float *a, const float *b, int w, int h, int srgb) {
  size_t n = (size_t)w * h;
  float *ea = malloc(n * sizeof *ea), *eb = malloc(n * sizeof *eb);
  double tot = 0;
  if (!ea || !eb) {
    free(ea), free(eb);
    return NAN;
  }
  for (int c = 0; c < 3; c++) {
    for (size_t i = 0; i < n; i++) ea[i] = enc_val(a[c * n + i], srgb), eb[i] = enc_val(b[c * n + i], srgb);
    tot += ssim_channel(ea, eb, w, h);
  }
  free(ea), free(eb);
  return tot / 3.0;
}

/* Scale from the model's COLMAP frame to the ground-truth metres: a
 * similarity between the camera centres of the images both models have. */
static int gt_scale(const st_model *m, const char *gt_dir, double *scale, size_t *nmatch) {
  st_model g;
  int rc = st_model_read(&g, gt_dir, ST_MODEL_AUTO);
  if (rc) return rc;
  double *src = malloc(m->num_images * 3 * sizeof *src), *dst = malloc(m->num_images * 3 * sizeof *dst);
  size_t n = 0;
  if (!src || !dst) rc = st_error_set(ST_ERR_NOMEM, "out of memory");
  for (size_t i = 0; !rc && i < m->num_images; i++) {
    int64_t j = st_model_find_image_by_name(&g, m->images[i].name);
    if (j < 0) continue;
    st_image_center(&m->images[i], src + 3 * n);
    st_image_center(&g.images[j], dst + 3 * n);
    n++;
  }
  st_similarity T;
  if (!rc) rc = st_align_similarity(src, dst, NULL, n, &T);
  if (!rc) *scale = T.s;
  *nmatch = n;
  free(src), free(dst);
  st_model_free(&g);
  return rc;
}

static int load_gt(const char *path, int channels, int w, int h, st_image *img) {
  int rc = st_image_load(path, ST_ENC_LINEAR, channels, img, NULL);
  if (rc) return rc;
  if (img->width != w || img->height != h) {
    st_image_free(img);
    return st_error_set(ST_ERR_FORMAT, "%s: is %lldx%lld, the view is %dx%d", path, (long long)img->width,
                        (long long)img->height, w, h);
  }
  return ST_OK;
}

int st_cmd_eval(int argc, char **argv) {
  const char *cmd = "eval";
  const char *model_path = NULL, *workspace = NULL, *test_list = NULL, *output = NULL, *input_path = NULL;
  const char *image_path = NULL, *linear_path = NULL, *encoding = "auto";
  int64_t num_threads = 0;
  int quiet = 0;
  double min_contrast = ST_MIN_WATER_CONTRAST_DEFAULT;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M", 0},
      {"workspace_path", ST_OPT_STRING, &workspace, 1, "workspace W with the test images (and gt/ if simulated)", 0},
      {"test_image_list_path", ST_OPT_STRING, &test_list, 1, "test image names, one a line", 0},
      {"output_path", ST_OPT_STRING, &output, 0, "JSON report (default M/eval.json)", 0},
      ST_CLI_OPT_WATER_CONTRAST(&min_contrast, ST_MIN_WATER_CONTRAST_DEFAULT),
      {"input_path", ST_OPT_STRING, &input_path, 0, "cameras of the test views (default M/sparse)", 0},
      {"image_path", ST_OPT_STRING, &image_path, 0, "images (default W/images)", 0},
      {"linear_image_path", ST_OPT_STRING, &linear_path, 0,
       "linear images (default W/linear when the model was trained on linear images and it exists)", 0},
      {"image_encoding", ST_OPT_STRING, &encoding, 0, "auto | srgb | linear (auto)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "PSNR and SSIM (11x11 Gaussian, sigma 1.5) on the test views in the input encoding; with "
                         "W/gt/STEM.{clean,depth}.exr also clean PSNR and depth AbsRel/RMSE (metres via W/sparse_gt/0).");
  if (prc >= 0) return prc;
  if ((prc = st_cli_check_water_contrast(cmd, min_contrast)) >= 0) return prc;
  if (num_threads > 0) omp_set_num_threads((int)num_threads);
  st_encoding enc;
  if (st_encoding_parse(encoding, &enc)) {
    st_error_set(ST_ERR_ARG, "--image_encoding: '%s' is not auto|srgb|linear", encoding);
    return st_cli_fail(cmd) + 1;
  }
  char ckpt[4096], sparse[4096], lin[4096], outp[4096], gtdir[4096], gtsparse[4096];
  if (st_path_join(ckpt, sizeof ckpt, model_path, "field.ckpt") || st_path_join(sparse, sizeof sparse, model_path, "sparse") ||
      st_path_join(lin, sizeof lin, workspace, "linear") || st_path_join(gtdir, sizeof gtdir, workspace, "gt") ||
      st_path_join(gtsparse, sizeof gtsparse, workspace, "sparse_gt/0") ||
      st_path_join(outp, sizeof outp, model_path, "eval.json")) {
    st_error_set(ST_ERR_ARG, "path too long");
    return st_cli_fail(cmd);
  }
  st_field *f = NULL;
  st_occupancy *occ = NULL;
  st_model_state ms;
  st_dataset *ds = NULL;
  st_json_writer w;
  st_jw_init(&w, 1);
  int rc;
  if ((rc = st_trained_load(ckpt, &f, &occ, &ms))) goto fail;
  st_dataset_config dc;
  st_dataset_config_default(&dc);
  dc.workspace_path = workspace;
  dc.input_path = input_path ? input_path : sparse;
  dc.image_path = image_path;
  dc.linear_image_path = linear_path;
  if (!linear_path && !image_path && ms.encoding == ST_ENC_LINEAR && st_is_dir(lin)) dc.linear_image_path = lin;
  dc.image_encoding = enc;
  dc.test_image_list_path = test_list;
  dc.load_train = 0;
  dc.load_test = 1;
  if ((rc = st_dataset_load(&ds, &dc))) goto fail;
  st_dataset_set_norm(ds, &ms.norm);
  const st_model *m = st_dataset_model(ds);
  int srgb = st_dataset_encoding(ds) == ST_ENC_SRGB;
  double dscale = 1.0;
  size_t nmatch = 0;
  int have_gt_sparse = st_is_dir(gtsparse);
  if (have_gt_sparse && (rc = gt_scale(m, gtsparse, &dscale, &nmatch))) {
    if (!quiet) fprintf(stderr, "seathru eval: warning: no similarity to %s (%s); depth in model units\n", gtsparse,
                        st_error_message());
    st_error_clear();
    rc = 0;
    have_gt_sparse = 0;
    dscale = 1.0;
  }
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = ms.medium_kind;
  vc.min_contrast = (float)min_contrast;
  size_t nt = st_dataset_num_test(ds);
  if (nt == 0) {
    rc = st_error_set(ST_ERR_ARG, "%s: no test views", test_list);
    goto fail;
  }
  double sp = 0, ss = 0, scp = 0, scs = 0, sar = 0, srm = 0, scov = 0, ssfm = 0, sfalse = 0;
  size_t ncp = 0, ncs = 0, nd = 0, ncov = 0, nsfmv = 0, nfalse = 0;
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "encoding", srgb ? "srgb" : "linear");
  st_jw_key(&w, "views");
  st_jw_begin_array(&w);
  for (size_t k = 0; k < nt; k++) {
    size_t mi = st_dataset_test_image(ds, k);
    const st_image_rec *im = &m->images[mi];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    float near, far;
    st_dataset_near_far(ds, mi, &near, &far);
    st_view_image v;
    if ((rc = st_render_view(f, occ, &ms.norm, cam, im, near, far, &vc, &v))) goto fail;
    float *tgt;
    int tw, th;
    if ((rc = st_dataset_image_pixels(ds, mi, &tgt, &tw, &th))) {
      st_view_image_free(&v);
      goto fail;
    }
    size_t n = (size_t)tw * th;
    double p = psnr_planes(v.rgb, tgt, n, srgb, NULL), s = ssim_planes(v.rgb, tgt, tw, th, srgb);
    free(tgt);
    sp += p, ss += s;
    st_jw_begin_object(&w);
    st_jw_kv_string(&w, "name", im->name);
    st_jw_kv_number(&w, "psnr", p);
    if (isfinite(s)) st_jw_kv_number(&w, "ssim", s);
    char stem[1024], gp[4096], name[1100];
    st_path_stem(stem, sizeof stem, im->name);
    st_image gi;
    /* Ground-truth depth first: its surface mask splits the clean PSNR into
     * the surface (what restoration can recover) and open water (where the
     * truth is black and any colour is a spurious backdrop). */
    uint8_t *surf = NULL;
    size_t nsurf = 0;
    snprintf(name, sizeof name, "%s.depth.exr", stem);
    if (!st_path_join(gp, sizeof gp, gtdir, name) && st_path_exists(gp)) {
      if ((rc = load_gt(gp, 1, tw, th, &gi))) {
        st_view_image_free(&v);
        goto fail;
      }
      double ar = 0, se = 0;
      size_t cnt = 0, holes = 0, ghosts = 0, nwater = 0, nsfm = 0;
      surf = malloc(n);
      /* SfM's depth coverage for comparison (issue #4's baseline): the
       * surface pixels within one pixel (Chebyshev) of a keypoint of this
       * view that has a 3D point, i.e. COLMAP's points projected into it. */
      uint8_t *sfm = calloc(n, 1);
      if (sfm && st_image_observed_mask(im, tw, th, 1, sfm) == 0) free(sfm), sfm = NULL;
      for (size_t i = 0; i < n; i++) {
        double gt = gi.pixels[i], pr = v.depth[i] * dscale;
        if (surf) surf[i] = gt > 0;
        nsurf += gt > 0;
        if (sfm && gt > 0) nsfm += sfm[i];
        if (!(gt > 0)) {
          nwater++;
          ghosts += pr > 0;
          continue;
        }
        if (!(pr > 0)) {
          holes++;
          continue;
        }
        ar += fabs(pr - gt) / gt;
        se += (pr - gt) * (pr - gt);
        cnt++;
      }
      if (cnt) {
        st_jw_kv_number(&w, "depth_absrel", ar / (double)cnt);
        st_jw_kv_number(&w, "depth_rmse", sqrt(se / (double)cnt));
        st_jw_kv_number(&w, "depth_coverage", (double)cnt / (double)n);
        sar += ar / (double)cnt, srm += sqrt(se / (double)cnt), nd++;
      }
      /* Fraction of true-surface pixels left without depth, and of
       * open-water pixels given a surface that is not there. */
      if (nsurf) {
        st_jw_kv_number(&w, "depth_holes", (double)holes / (double)nsurf);
        st_jw_kv_number(&w, "depth_surface_coverage", (double)cnt / (double)nsurf);
        scov += (double)cnt / (double)nsurf, ncov++;
        if (sfm) {
          st_jw_kv_number(&w, "sfm_coverage", (double)nsfm / (double)nsurf);
          ssfm += (double)nsfm / (double)nsurf, nsfmv++;
        }
      }
      if (nwater) {
        st_jw_kv_number(&w, "depth_false_surface", (double)ghosts / (double)nwater);
        sfalse += (double)ghosts / (double)nwater, nfalse++;
      }
      free(sfm);
      st_image_free(&gi);
    }
    snprintf(name, sizeof name, "%s.clean.exr", stem);
    if (!st_path_join(gp, sizeof gp, gtdir, name) && st_path_exists(gp)) {
      if ((rc = load_gt(gp, 3, tw, th, &gi))) {
        free(surf);
        st_view_image_free(&v);
        goto fail;
      }
      float *pl = malloc(3 * n * sizeof *pl);
      if (pl) {
        for (size_t i = 0; i < n; i++)
          for (int c = 0; c < 3; c++) pl[c * n + i] = gi.pixels[3 * i + c];
        double cp = psnr_planes(v.clean, pl, n, srgb, NULL);
        st_jw_kv_number(&w, "clean_psnr", cp);
        scp += cp, ncp++;
        if (surf && nsurf && nsurf < n) {
          double cs = psnr_planes(v.clean, pl, n, srgb, surf);
          st_jw_kv_number(&w, "clean_psnr_surface", cs);
          scs += cs, ncs++;
        }
        free(pl);
      }
      st_image_free(&gi);
    }
    free(surf);
    st_jw_end_object(&w);
    st_view_image_free(&v);
    if (!quiet) fprintf(stderr, "seathru eval: %s  PSNR %.2f dB  SSIM %.4f\n", im->name, p, s);
  }
  st_jw_end_array(&w);
  st_jw_kv_int(&w, "num_views", (int64_t)nt);
  st_jw_kv_number(&w, "psnr", sp / (double)nt);
  if (isfinite(ss)) st_jw_kv_number(&w, "ssim", ss / (double)nt);
  if (ncp) st_jw_kv_number(&w, "clean_psnr", scp / (double)ncp);
  if (ncs) st_jw_kv_number(&w, "clean_psnr_surface", scs / (double)ncs);
  if (nd) {
    st_jw_kv_number(&w, "depth_absrel", sar / (double)nd);
    st_jw_kv_number(&w, "depth_rmse", srm / (double)nd);
    st_jw_kv_string(&w, "depth_units", have_gt_sparse ? "gt units (model aligned to sparse_gt/0 by a similarity)"
                                                      : "model (COLMAP) units");
    st_jw_kv_number(&w, "depth_scale", dscale);
  }
  if (ncov) st_jw_kv_number(&w, "depth_surface_coverage", scov / (double)ncov);
  if (nsfmv) st_jw_kv_number(&w, "sfm_coverage", ssfm / (double)nsfmv);
  if (nfalse) st_jw_kv_number(&w, "depth_false_surface", sfalse / (double)nfalse);
  st_jw_kv_int(&w, "iteration", ms.iteration);
  st_jw_end_object(&w);
  if ((rc = st_jw_write_file(&w, output ? output : outp))) goto fail;
  printf("PSNR %.3f dB  SSIM %.4f  (%zu test views, %s)", sp / (double)nt, ss / (double)nt, nt,
         srgb ? "sRGB" : "linear");
  if (ncp) printf("  clean PSNR %.3f dB", scp / (double)ncp);
  if (nd) printf("  depth AbsRel %.4f RMSE %.4f", sar / (double)nd, srm / (double)nd);
  printf("\n");
  st_jw_free(&w);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 0;
fail:
  st_cli_fail(cmd);
  st_jw_free(&w);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 1;
}
