/* `seathru refine_poses`: bundle adjustment of the camera poses with
 * photometric residuals of the frozen SeaThru field and COLMAP's own
 * reprojection residuals (docs/poses.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_pose.h"
#include "field/st_trainer.h"

#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

const char st_cmd_refine_poses_help[] =
    "refine camera poses against a trained field (photometric) and the SfM tracks (reprojection) with Ceres";

int st_cmd_refine_poses(int argc, char **argv) {
  const char *cmd = "refine_poses";
  const char *model_path = NULL, *workspace = NULL, *output = NULL, *input_path = NULL, *linear_path = NULL;
  const char *image_path = NULL, *test_list = NULL, *encoding = "auto";
  int64_t ppi = 2048, max_iter = 50, num_threads = 0, seed = 0, rounds = 1;
  int refine_intr = 0, quiet = 0, rawnerf = 1;
  double wp = 1.0, wr = 1.0, min_gain = 0.01, huber = 0.05, cauchy = 1.0;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M (seathru train)", 0},
      {"workspace_path", ST_OPT_STRING, &workspace, 0, "COLMAP workspace W (images/)", 0},
      {"output_path", ST_OPT_STRING, &output, 1, "refined sparse model (BIN here, TXT in OUTPUT/txt, reports)", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "sparse model to refine (default M/sparse)", 0},
      {"image_path", ST_OPT_STRING, &image_path, 0, "images (default W/images)", 0},
      {"linear_image_path", ST_OPT_STRING, &linear_path, 0, "linear images with the same stems (as in train)", 0},
      {"test_image_list_path", ST_OPT_STRING, &test_list, 0, "image names without photometric residuals", 0},
      {"image_encoding", ST_OPT_STRING, &encoding, 0, "auto|srgb|linear (auto)", 0},
      {"pixels_per_image", ST_OPT_INT, &ppi, 0, "pixels sampled once per image (2048)", 0},
      {"max_iterations", ST_OPT_INT, &max_iter, 0, "Ceres iterations per round (50)", 0},
      {"rounds", ST_OPT_INT, &rounds, 0, "solves, each restarted from the last poses (1)", 0},
      {"refine_intrinsics", ST_OPT_BOOL, &refine_intr, 0, "also refine the camera parameters (0)", 0},
      {"photometric_weight", ST_OPT_DOUBLE, &wp, 0, "weight of the photometric cost (1; 0 = off)", 0},
      {"reprojection_weight", ST_OPT_DOUBLE, &wr, 0, "weight of the reprojection cost (1; 0 = off)", 0},
      {"huber", ST_OPT_DOUBLE, &huber, 0, "Huber scale of the photometric residual (0.05)", 0},
      {"cauchy_px", ST_OPT_DOUBLE, &cauchy, 0, "Cauchy scale of the reprojection residual, px (1)", 0},
      {"rawnerf", ST_OPT_BOOL, &rawnerf, 0, "weight residuals by 1/(target + 1e-3) as the RawNeRF loss (1)", 0},
      {"min_gain", ST_OPT_DOUBLE, &min_gain, 0, "skip when round 1 lowers the cost (photometric + reprojection, against the input poses with re-fitted points) by less (0.01)", 0},
      {"seed", ST_OPT_INT, &seed, 0, "pixel draw (0)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Writes the refined model to OUTPUT (BIN) and OUTPUT/txt (TXT), and per-image reports "
                         "OUTPUT/refine_report.{json,csv}.");
  if (prc >= 0) return prc;
  if (ppi < 1 || max_iter < 1 || rounds < 1 || wp < 0 || wr < 0 || (wp == 0 && wr == 0) || num_threads < 0) {
    st_error_set(ST_ERR_ARG, "--pixels_per_image, --max_iterations, --rounds must be positive; weights >= 0, "
                             "not both 0");
    return st_cli_fail(cmd) + 1;
  }
  st_encoding enc;
  if (st_encoding_parse(encoding, &enc)) {
    st_error_set(ST_ERR_ARG, "--image_encoding: '%s' is not auto|srgb|linear", encoding);
    return st_cli_fail(cmd) + 1;
  }
  if (!workspace && !image_path && !linear_path) {
    st_error_set(ST_ERR_ARG, "need --workspace_path (or --image_path/--linear_image_path)");
    return st_cli_fail(cmd) + 1;
  }
  if (num_threads > 0) omp_set_num_threads((int)num_threads);
  char ckpt[4096], sparse[4096], path[4096];
  if (st_path_join(ckpt, sizeof ckpt, model_path, "field.ckpt") ||
      st_path_join(sparse, sizeof sparse, model_path, "sparse")) {
    st_error_set(ST_ERR_ARG, "path too long");
    return st_cli_fail(cmd);
  }
  st_field *f = NULL;
  st_occupancy *occ = NULL;
  st_model_state ms;
  st_dataset *ds = NULL;
  st_model model;
  memset(&model, 0, sizeof model);
  st_pose_report rep;
  memset(&rep, 0, sizeof rep);
  int rc;
  if ((rc = st_trained_load(ckpt, &f, &occ, &ms))) return st_cli_fail(cmd);
  st_dataset_config dc;
  st_dataset_config_default(&dc);
  dc.workspace_path = workspace;
  dc.image_path = image_path;
  dc.linear_image_path = linear_path;
  dc.input_path = input_path ? input_path : sparse;
  dc.test_image_list_path = test_list;
  dc.image_encoding = enc;
  dc.load_train = wp > 0;
  if ((rc = st_dataset_load(&ds, &dc))) goto fail;
  st_dataset_set_norm(ds, &ms.norm);
  if ((rc = st_model_copy(&model, st_dataset_model(ds)))) goto fail;
  st_pose_refine_options o;
  st_pose_refine_options_default(&o);
  o.pixels_per_image = (int)ppi;
  o.max_iterations = (int)max_iter;
  o.rounds = (int)rounds;
  o.refine_intrinsics = refine_intr;
  o.photometric_weight = wp;
  o.reprojection_weight = wr;
  o.huber = huber;
  o.cauchy_px = cauchy;
  o.min_gain = min_gain;
  o.rawnerf = rawnerf;
  o.num_threads = (int)num_threads;
  o.seed = (uint64_t)seed;
  o.verbose = !quiet;
  if ((rc = st_pose_refine_model(f, occ, ds, &model, &o, &rep))) goto fail;
  if ((rc = st_model_write(&model, output, ST_MODEL_BIN))) goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "txt")) || (rc = st_model_write(&model, path, ST_MODEL_TXT)))
    goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "refine_report.json")) ||
      (rc = st_pose_report_write_json(&rep, path)))
    goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "refine_report.csv")) ||
      (rc = st_pose_report_write_csv(&rep, path)))
    goto fail;
  double mrot = 0, mc = 0, rb = 0, ra = 0, pb = 0, pa = 0;
  size_t np = 0;
  for (size_t i = 0; i < rep.num_images; i++) {
    const st_pose_image_report *e = &rep.images[i];
    if (e->rot_change_deg > mrot) mrot = e->rot_change_deg;
    if (e->center_change > mc) mc = e->center_change;
    rb += e->reproj_rmse_before, ra += e->reproj_rmse_after;
    if (e->photometric) pb += e->photo_before, pa += e->photo_after, np++;
  }
  size_t n = rep.num_images ? rep.num_images : 1;
  printf("%s\n", rep.message);
  printf("refine_poses: %zu images (%zu photometric), mean photometric RMS %.6g -> %.6g, mean reprojection RMSE "
         "%.4g -> %.4g px, largest change %.4g deg / %.4g units, %d iterations, %.1f s; wrote %s\n",
         rep.num_images, np, np ? pb / np : 0, np ? pa / np : 0, rb / n, ra / n, mrot, mc, rep.iterations,
         rep.seconds, output);
  st_pose_report_free(&rep);
  st_model_free(&model);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 0;
fail:
  st_cli_fail(cmd);
  st_pose_report_free(&rep);
  st_model_free(&model);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 1;
}
