/* `seathru train`: SeaThru-NeRF on a COLMAP workspace (docs/cli.md, docs/training.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_dataset.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "field/st_medium_json.h"
#include "field/st_pose.h"
#include "field/st_sh.h"
#include "field/st_trainer.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

const char st_cmd_train_help[] = "train a SeaThru-NeRF field on a COLMAP workspace";

static int write_normalization(const char *path, const st_scene_norm *n) {
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "convention", "x_norm = scale * R * (x_colmap - center); x_colmap = R^T * x_norm / scale + center");
  st_jw_kv_number(&w, "scale", n->scale);
  st_jw_kv_numbers(&w, "center", n->center, 3);
  st_jw_kv_numbers(&w, "R", n->R, 9);
  st_jw_kv_string(&w, "units", "distances in the field are scale * COLMAP units; coefficients per COLMAP unit = scale * per normalised unit");
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

/* --refine_poses 1 (docs/poses.md, "Training with pose refinement"): one
 * round of refinement with the field as trained so far, then training goes
 * on with the refined poses.  Each round writes M/sparse_refined (BIN, txt/,
 * refine_report.{json,csv}); *skipped says the round gained less than
 * min_gain (the poses were kept). */
static int refine_round(st_trainer *tr, st_dataset *ds, const char *output, const st_pose_refine_options *o,
                        int round, int *skipped) {
  st_model m;
  int rc = st_model_copy(&m, st_dataset_model(ds));
  if (rc) return rc;
  st_pose_report rep;
  char dir[4096], path[4096];
  *skipped = 0;
  if (!(rc = st_pose_refine_model(st_trainer_field(tr), st_trainer_occupancy(tr), ds, &m, o, &rep))) {
    *skipped = rep.skipped;
    if (!(rc = st_path_join(dir, sizeof dir, output, "sparse_refined")) && !(rc = st_model_write(&m, dir, ST_MODEL_BIN)) &&
        !(rc = st_path_join(path, sizeof path, dir, "txt")) && !(rc = st_model_write(&m, path, ST_MODEL_TXT)) &&
        !(rc = st_path_join(path, sizeof path, dir, "refine_report.json")) &&
        !(rc = st_pose_report_write_json(&rep, path)) &&
        !(rc = st_path_join(path, sizeof path, dir, "refine_report.csv")))
      rc = st_pose_report_write_csv(&rep, path);
    if (!rc && !rep.skipped && !(rc = st_dataset_set_poses(ds, &m))) rc = st_trainer_poses_changed(tr);
    if (!rc) {
      double rot = 0, cen = 0;
      for (size_t i = 0; i < rep.num_images; i++)
        rot = fmax(rot, rep.images[i].rot_change_deg), cen = fmax(cen, rep.images[i].center_change);
      printf("pose refinement round %d at iteration %lld: %s; largest change %.4g deg, %.4g units%s\n", round,
             (long long)st_trainer_iteration(tr), rep.message, rot, cen,
             round == 0    ? " (SfM tracks only)"
             : !rep.skipped ? ""
             : round == 1   ? "; no further rounds, training goes on with the input poses"
                            : "; converged: no further rounds, training goes on with the poses of the last round");
      fflush(stdout);
    }
    st_pose_report_free(&rep);
  }
  st_model_free(&m);
  return rc;
}

/* A resumed run with --refine_poses 1 continues on the poses of its last
 * round (M/sparse_refined) and after the rounds it has done
 * (M/sparse_refined/rounds.json); *stop says the first one was skipped. */
static int resume_refined_poses(st_trainer *tr, st_dataset *ds, const char *output, int *rounds_done, int *stop) {
  char dir[4096], path[4096];
  *stop = 0, *rounds_done = 0;
  int rc = st_path_join(dir, sizeof dir, output, "sparse_refined");
  if (rc || !st_path_exists(dir)) return rc;
  if ((rc = st_path_join(path, sizeof path, dir, "rounds.json"))) return rc;
  if (!st_path_exists(path)) return ST_OK; /* a model of `seathru refine_poses` or an older --refine_poses: not ours */
  st_json_doc *doc = NULL;
  if ((rc = st_json_read_file(&doc, path))) return rc;
  int64_t done = 0;
  int skipped = 0;
  const st_json *r = st_json_root(doc);
  if (!(rc = st_json_get_int64(r, "rounds_done", &done, path)) && !(rc = st_json_get_bool(r, "skipped", &skipped, path)))
    *rounds_done = (int)done, *stop = skipped;
  st_json_doc_free(doc);
  if (rc || skipped) return rc;
  st_model m;
  if ((rc = st_model_read(&m, dir, ST_MODEL_BIN))) return rc;
  if (!(rc = st_dataset_set_poses(ds, &m))) rc = st_trainer_poses_changed(tr);
  st_model_free(&m);
  return rc ? st_error_wrap(rc, "%s: cannot resume on these refined poses", dir) : ST_OK;
}

static int write_rounds(const char *output, int rounds_done, int skipped, int64_t iteration) {
  char path[4096];
  int rc = st_path_join(path, sizeof path, output, "sparse_refined/rounds.json");
  if (rc) return rc;
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_int(&w, "rounds_done", rounds_done);
  st_jw_kv_bool(&w, "skipped", skipped);
  st_jw_kv_int(&w, "iteration", iteration);
  st_jw_end_object(&w);
  rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

#define LOG_HEADER_V1 "iteration,time_s,loss,psnr,lr,rays,samples,occupancy,medium"
#define LOG_HEADER LOG_HEADER_V1 ",prepass_samples"

/* A log written before the prepass_samples column (resumed run): rewritten
 * atomically under the current header, older rows given an empty last field,
 * so the rows this run appends match the header. */
static int upgrade_log_header(const char *path) {
  uint8_t *data = NULL;
  size_t n = 0;
  if (!st_path_exists(path)) return ST_OK;
  int rc = st_read_file(path, &data, &n);
  if (rc) return rc;
  const size_t hl = strlen(LOG_HEADER_V1);
  if (n < hl + 1 || memcmp(data, LOG_HEADER_V1, hl) || (data[hl] != '\n' && data[hl] != '\r')) {
    free(data);
    return ST_OK; /* current header (or not ours: left alone) */
  }
  st_afile *af = NULL;
  if ((rc = st_afile_open(&af, path))) {
    free(data);
    return rc;
  }
  FILE *fp = st_afile_fp(af);
  fprintf(fp, "%s\n", LOG_HEADER);
  const char *p = (const char *)data + hl + 1;
  while (*p) {
    const char *e = strchr(p, '\n');
    size_t len = e ? (size_t)(e - p) : strlen(p);
    if (len && p[len - 1] == '\r') len--;
    if (len) fprintf(fp, "%.*s,\n", (int)len, p);
    p += e ? (size_t)(e - p) + 1 : strlen(p);
  }
  free(data);
  if (ferror(fp)) {
    st_afile_abort(af);
    return st_error_set(ST_ERR_IO, "%s: cannot rewrite the log header", path);
  }
  return st_afile_commit(af);
}

int st_cmd_train(int argc, char **argv) {
  const char *cmd = "train";
  const char *workspace = NULL, *output = NULL, *image_path = NULL, *linear_path = NULL, *input_path = NULL;
  const char *medium_path = NULL;
  const char *test_list = NULL, *medium = "auto", *encoding = "auto", *loss = "auto";
  double dt_min = -1, max_time = 0, lr_init = -1, lr_final = -1, prior_weight = -1, end_prior_weight = -1;
  double water_weight = 0, mlp_wd = -1, adam_beta2 = -1, medium_hold = -1, prior_until = -1, sample_prior_until = -1, prior_scale = -1, distortion_weight = -1, depth_weight = -1, depth_kappa = -1, depth_rays = -1, depth_force = -1;
  int64_t seed_iterations = -1; /* ST_OPT_INT writes an int64_t */
  double density_bias = NAN, medium_sigma = -1, medium_cmed = -1, object_radius = 0, t_min = -1, max_pixel_mb = 0;
  const char *pixel_cache = NULL;
  int64_t max_iter = -1, num_threads = 0, seed = 0, batch = -1, ckpt_every = -1, log_every = -1, stop_at = 0;
  int64_t occ_res = -1, occ_every = -1, hash_log2 = -1, sh_degree = -1, hash_maxres = -1, auto_decide = 0, prepass_stage = -1;
  double coarse_to_fine = -1, coarse_levels = -1, auto_iso = -1;
  int resume = 0, quiet = 0, view_dep = 0, refine_poses = 0, medium_origin = 0, prior_per_ray = -1;
  int64_t refine_rounds = 2, refine_pixels = 512, refine_iters = 10;
  int refine_tracks_first = 1;
  double refine_min_gain = 0.01;
  st_option opts[] = {
      {"workspace_path", ST_OPT_STRING, &workspace, 0, "COLMAP workspace W (images/, sparse/0)", 0},
      {"output_path", ST_OPT_STRING, &output, 1, "model directory M to write", 0},
      {"image_path", ST_OPT_STRING, &image_path, 0, "images (default W/images)", 0},
      {"linear_image_path", ST_OPT_STRING, &linear_path, 0, "linear images with the same stems (train on these)", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "sparse model (default W/sparse/0)", 0},
      {"test_image_list_path", ST_OPT_STRING, &test_list, 0, "image names (one a line) never trained on", 0},
      {"max_time_s", ST_OPT_DOUBLE, &max_time, 0, "stop after this many seconds (0 = no limit)", 0},
      {"max_iterations", ST_OPT_INT, &max_iter, 0, "iterations (4000); the lr schedule spans them; longer runs may collapse on some water (docs/training.md)", 0},
      {"medium", ST_OPT_STRING, &medium, 0, "auto | none | 1 | 3 | 6 (auto)", 0},
      {"medium_path", ST_OPT_STRING, &medium_path, 0,
       "medium.json (beta_D, beta_B, B_inf in COLMAP units, e.g. a gt/medium.json or an earlier M/medium.json): hold "
       "the water at these values and train the object field only (medium 6)",
       0},
      {"auto_isotropic_spread", ST_OPT_DOUBLE, &auto_iso, 0,
       "--medium auto: at the decision, water whose B_inf varies by less than this (relative rms) over the training "
       "directions becomes the same in every direction (0.15; 0 = never; docs/training.md)",
       0},
      {"auto_decide_iteration", ST_OPT_INT, &auto_decide, 0,
       "medium auto: decide at this iteration (0: a quarter of the run, docs/training.md)", 0},
      {"loss", ST_OPT_STRING, &loss, 0, "auto | rawnerf | mse | mse_srgb (auto)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"max_pixel_memory_mb", ST_OPT_DOUBLE, &max_pixel_mb, 0,
       "training pixels beyond this many MiB as half RGB go to disk-backed tiles (0 = 4096)", 0},
      {"pixel_cache_path", ST_OPT_STRING, &pixel_cache, 0,
       "directory for the tile cache, kept and reused (default: M, removed after the run)", 0},
      {"seed", ST_OPT_INT, &seed, 0, "random seed (0)", 0},
      {"resume", ST_OPT_BOOL, &resume, 0, "continue from M/field.ckpt (0)", 0},
      {"image_encoding", ST_OPT_STRING, &encoding, 0, "auto | srgb | linear: how to decode the images (auto)", 0},
      {"batch_rays", ST_OPT_INT, &batch, 0, "rays per iteration (4096)", 0},
      {"lr_init", ST_OPT_DOUBLE, &lr_init, 0, "initial learning rate (1e-2)", 0},
      {"lr_final", ST_OPT_DOUBLE, &lr_final, 0, "final learning rate (1e-3)", 0},
      {"mlp_weight_decay", ST_OPT_DOUBLE, &mlp_wd, 0,
       "L2 weight decay on the object MLPs' weights, in Adam's gradient, against long runs' drift (0 = off; experimental)", 0},
      {"adam_beta2", ST_OPT_DOUBLE, &adam_beta2, 0,
       "Adam's second-moment decay (0.99; 0.999 held 8000-iteration runs that collapse with 0.99, not 20000)", 0},
      {"prior_until", ST_OPT_DOUBLE, &prior_until, 0,
       "from this fraction of the schedule on, both transmittance priors are off (0 = never)", 0},
      {"sample_prior_until", ST_OPT_DOUBLE, &sample_prior_until, 0,
       "from this fraction of the schedule on, the per-sample transmittance prior is off, the end prior kept (0 = never)", 0},
      {"medium_hold", ST_OPT_DOUBLE, &medium_hold, 0,
       "from this fraction of the schedule on, the medium network takes no step (0 = never)", 0},
      {"prior_weight", ST_OPT_DOUBLE, &prior_weight, 0, "transmittance prior weight, mean over samples (1e-3; the official code 1e-4)", 0},
      {"water_weight", ST_OPT_DOUBLE, &water_weight, 0,
       "weight of the water term: the medium alone explains the rays it nearly explains (0 = off; experimental)", 0},
      {"distortion_weight", ST_OPT_DOUBLE, &distortion_weight, 0,
       "weight of mip-NeRF 360's distortion loss on the object weights: one compact surface a ray (0 = off)", 0},
      {"depth_weight", ST_OPT_DOUBLE, &depth_weight, 0,
       "weight of the SfM depth loss: rays through the training views' SfM keypoints end at their points (auto: 0.03, "
       "0.003 under the sRGB MSE loss; 0 = off; nothing without SfM points)", 0},
      {"depth_kappa", ST_OPT_DOUBLE, &depth_kappa, 0, "the SfM depth loss's width, relative to the point's distance (0.05)", 0},
      {"depth_rays", ST_OPT_DOUBLE, &depth_rays, 0, "share of each batch's rays through SfM keypoints, with --depth_weight (1/16)", 0},
      {"end_prior_weight", ST_OPT_DOUBLE, &end_prior_weight, 0,
       "weight of the same prior on each ray's final object transmittance (1e-1)", 0},
      {"prior_scale", ST_OPT_DOUBLE, &prior_scale, 0,
       "factor on both prior weights (0 = auto: 1 with the RawNeRF loss, 0.1 with mse_srgb, whose errors are 6-60x "
       "smaller for the same colour error)",
       0},
      {"prior_per_ray", ST_OPT_BOOL, &prior_per_ray, 0,
       "1: the prior's mean over samples is taken per ray, then over the rays, as the official code's fixed samples per "
       "ray make it; 0: over all samples of the batch, so rays with more samples weigh more (1)",
       0},
      {"depth_force", ST_OPT_DOUBLE, &depth_force, 0,
       "in water, the SfM depth rays march through the cells within this fraction of their point's distance, occupied "
       "or not, so the depth loss always has samples there (0.1; 0: off)",
       0},
      {"seed_iterations", ST_OPT_INT, &seed_iterations, 0,
       "steps fitting the initial density to the SfM points, water only (0: off)", 0},
      {"occupancy_resolution", ST_OPT_INT, &occ_res, 0,
       "occupancy grid cells per axis (0: auto, 128 in water and with --medium auto, 64 with --medium none)", 0},
      {"occupancy_update_every", ST_OPT_INT, &occ_every, 0,
       "iterations between occupancy grid updates (0: auto, 4 with a grid of 64^3 cells or fewer, as --medium none "
       "has, else 16)",
       0},
      {"object_radius", ST_OPT_DOUBLE, &object_radius, 0,
       "contracted radius (L-inf, 1 = the normalised box, 2 = infinity) beyond which the object field is empty (0: auto, "
       "2 in air, 1.5 in water)",
       0},
      {"t_min", ST_OPT_DOUBLE, &t_min, 0, "early ray termination transmittance in training (1e-4; 0: off)", 0},
      {"prepass_stage", ST_OPT_INT, &prepass_stage, 0,
       "early termination: samples a ray per density round before the full field (16; 0: march every ray to its far "
       "bound first)",
       0},
      {"coarse_to_fine", ST_OPT_DOUBLE, &coarse_to_fine, 0,
       "fraction of the run over which the hash grid's finer levels fade in, coarse first (0: off, all levels from the "
       "start)",
       0},
      {"coarse_to_fine_levels", ST_OPT_DOUBLE, &coarse_levels, 0,
       "hash grid levels on from the start of --coarse_to_fine (4)", 0},
      {"dt_min", ST_OPT_DOUBLE, &dt_min, 0, "smallest march step, normalised units (0.0034)", 0},
      {"hash_table_log2", ST_OPT_INT, &hash_log2, 0, "log2 of the hash table rows per level (19)", 0},
      {"hash_max_resolution", ST_OPT_INT, &hash_maxres, 0,
       "cells per axis of the finest hash-grid level over the contracted cube [-2, 2]^3 (2048)", 0},
      {"density_bias_init", ST_OPT_DOUBLE, &density_bias, 0,
       "initial log object density per normalised unit (0; negative starts the field transparent)", 0},
      {"medium_sigma_init", ST_OPT_DOUBLE, &medium_sigma, 0,
       "initial beta_D, beta_B per normalised unit (0: auto, 1 / the typical SfM viewing distance)", 0},
      {"medium_cmed_init", ST_OPT_DOUBLE, &medium_cmed, 0,
       "initial B_inf (c_med) in every channel, in (0, 1) (0: auto, twice the per-channel median of the training "
       "pixels, at most 0.2)",
       0},
      {"view_dependent", ST_OPT_BOOL, &view_dep, 0, "object colour depends on the view direction (0)", 0},
      {"direction_sh_degree", ST_OPT_INT, &sh_degree, 0,
       "spherical-harmonic degree of the view direction fed to the medium network (and to the colour with "
       "--view_dependent 1): degree^2 coefficients; 1 = the same water in every direction (4)",
       0},
      {"medium_origin", ST_OPT_BOOL, &medium_origin, 0,
       "the medium network also sees the camera's position: water that changes between cameras, as the light "
       "fading with depth makes it (still constant along each ray; 0)",
       0},
      {"checkpoint_every", ST_OPT_INT, &ckpt_every, 0, "checkpoint period in iterations (1000)", 0},
      {"log_every", ST_OPT_INT, &log_every, 0, "log/CSV period in iterations (100)", 0},
      {"stop_at_iteration", ST_OPT_INT, &stop_at, 0, "stop (checkpointed) at this iteration as if killed (testing)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
      {"refine_poses", ST_OPT_BOOL, &refine_poses, 0,
       "alternate training and pose refinement against the field; training ends on the refined poses "
       "(M/sparse, M/sparse_refined, docs/poses.md) (0)",
       0},
      {"refine_poses_rounds", ST_OPT_INT, &refine_rounds, 0,
       "pose refinement rounds, round k at k/(2 (R+1)) of the budget (2: at 1/6 and 1/3; the time they take counts "
       "against --max_time_s, and each photometric round stops after max_time_s / (4 (R+1)))",
       0},
      {"refine_tracks_first", ST_OPT_BOOL, &refine_tracks_first, 0,
       "with --refine_poses: before training, a round 0 on the SfM tracks alone (points held; no field needed) (1)",
       0},
      {"refine_pixels_per_image", ST_OPT_INT, &refine_pixels, 0, "photometric pixels per image and round (512)", 0},
      {"refine_max_iterations", ST_OPT_INT, &refine_iters, 0, "Ceres iterations per round (10)", 0},
      {"refine_min_gain", ST_OPT_DOUBLE, &refine_min_gain, 0,
       "no further rounds (input poses kept) when the first lowers the cost by less than this fraction "
       "(0.01)",
       0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Trains SeaThru-NeRF (object field + medium) on a COLMAP model; writes M/field.ckpt, "
                         "M/medium.json, M/normalization.json, M/sparse/, M/train_log.csv.");
  if (prc >= 0) return prc;

  st_train_config tc;
  st_train_config_default(&tc);
  tc.medium = st_medium_kind_from_name(medium);
  if (tc.medium == -2) {
    st_error_set(ST_ERR_ARG, "--medium: '%s' is not auto|none|1|3|6", medium);
    return st_cli_fail(cmd) + 1;
  }
  if (medium_path) {
    if (tc.medium != ST_MEDIUM_AUTO && tc.medium != ST_MEDIUM_6) {
      st_error_set(ST_ERR_ARG, "--medium_path holds the 6-parameter medium: --medium '%s' contradicts it", medium);
      return st_cli_fail(cmd) + 1;
    }
    if (st_medium_json_read(medium_path, tc.medium_const, NULL)) return st_cli_fail(cmd) + 1;
    tc.medium_fixed = 1;
    tc.medium = ST_MEDIUM_6;
  }
  tc.loss = st_loss_kind_from_name(loss);
  if (tc.loss < 0) {
    st_error_set(ST_ERR_ARG, "--loss: '%s' is not auto|rawnerf|mse|mse_srgb", loss);
    return st_cli_fail(cmd) + 1;
  }
  st_encoding enc;
  if (st_encoding_parse(encoding, &enc)) {
    st_error_set(ST_ERR_ARG, "--image_encoding: '%s' is not auto|srgb|linear", encoding);
    return st_cli_fail(cmd) + 1;
  }
  if (max_iter == 0 || max_iter < -1 || batch == 0 || batch < -1 || max_time < 0 || num_threads < 0 || auto_decide < 0 || prepass_stage < -1 ||
      !(max_pixel_mb >= 0 && max_pixel_mb < 1e12) || !(water_weight >= 0) || !((mlp_wd >= 0 && mlp_wd < 1) || mlp_wd == -1) ||
      !((adam_beta2 > 0 && adam_beta2 < 1) || adam_beta2 == -1) || !((medium_hold >= 0 && medium_hold <= 1) || medium_hold == -1) ||
      !((prior_until >= 0 && prior_until <= 1) || prior_until == -1) || !((prior_scale >= 0 && prior_scale < 1e6) || prior_scale == -1) ||
      !((sample_prior_until >= 0 && sample_prior_until <= 1) || sample_prior_until == -1) || !(distortion_weight >= 0 || distortion_weight == -1) ||
      !(depth_weight >= 0 || depth_weight == -1) || !(depth_kappa > 0 || depth_kappa == -1) ||
      !((depth_rays > 0 && depth_rays <= 1) || depth_rays == -1) || refine_rounds < 1 || refine_rounds > 100 ||
      refine_pixels < 1 || refine_pixels > (1 << 24) || refine_iters < 1 || !(refine_min_gain >= 0)) {
    st_error_set(ST_ERR_ARG, "--max_iterations, --batch_rays must be positive; --max_time_s, --num_threads, "
                             "--auto_decide_iteration, --prepass_stage, --max_pixel_memory_mb, --water_weight, "
                             "--distortion_weight, --depth_weight >= 0; --mlp_weight_decay in [0, 1); --adam_beta2 in (0, 1); --medium_hold, --prior_until, --sample_prior_until in [0, 1]; "
                             "--prior_scale in [0, 1e6); "
                             "--depth_kappa > 0; "
                             "--depth_rays in (0, 1]; "
                             "--refine_min_gain >= 0; --refine_poses_rounds 1-100, --refine_pixels_per_image, "
                             "--refine_max_iterations positive");
    return st_cli_fail(cmd) + 1;
  }
  if (!(auto_iso == -1 || (auto_iso >= 0 && auto_iso < 1e6))) {
    st_error_set(ST_ERR_ARG, "--auto_isotropic_spread must be >= 0 (0 = never), got %g", auto_iso);
    return st_cli_fail(cmd) + 1;
  }
  if (!(sh_degree == -1 || (sh_degree >= 1 && sh_degree <= ST_SH_MAX_DEGREE))) {
    st_error_set(ST_ERR_ARG, "--direction_sh_degree must be in [1, %d], got %lld", ST_SH_MAX_DEGREE,
                 (long long)sh_degree);
    return st_cli_fail(cmd) + 1;
  }
  if (!(depth_force == -1 || (depth_force >= 0 && depth_force < 1))) {
    st_error_set(ST_ERR_ARG, "--depth_force must be in [0, 1) (a fraction of the SfM point's distance), got %g",
                 depth_force);
    return st_cli_fail(cmd) + 1;
  }
  if (!(coarse_to_fine == -1 || (coarse_to_fine >= 0 && coarse_to_fine <= 1)) ||
      !(coarse_levels == -1 || (coarse_levels >= 1 && coarse_levels <= 32))) {
    st_error_set(ST_ERR_ARG, "--coarse_to_fine must be in [0, 1] (a fraction of the run), --coarse_to_fine_levels in "
                             "[1, 32]");
    return st_cli_fail(cmd) + 1;
  }
  if (!workspace && (!image_path && !linear_path)) {
    st_error_set(ST_ERR_ARG, "need --workspace_path (or --image_path/--linear_image_path and --input_path)");
    return st_cli_fail(cmd) + 1;
  }
  if (max_iter > 0) tc.max_iterations = max_iter;
  if (batch > 0) tc.batch_rays = (int)batch;
  if (lr_init > 0) tc.lr_init = lr_init;
  if (lr_final > 0) tc.lr_final = lr_final;
  if (mlp_wd >= 0) tc.mlp_weight_decay = mlp_wd;
  if (adam_beta2 > 0) tc.adam_beta2 = adam_beta2;
  if (medium_hold >= 0) tc.medium_hold = medium_hold;
  if (prior_scale >= 0) tc.prior_scale = prior_scale;
  if (prior_until >= 0) tc.prior_until = prior_until;
  if (sample_prior_until >= 0) tc.sample_prior_until = sample_prior_until;
  if (prior_weight >= 0) tc.prior_weight = prior_weight;
  if (end_prior_weight >= 0) tc.end_prior_weight = end_prior_weight;
  if (prior_per_ray >= 0) tc.prior_per_ray = prior_per_ray;
  if (water_weight > 0) tc.water_weight = water_weight;
  if (distortion_weight >= 0) tc.distortion_weight = distortion_weight;
  if (depth_weight >= 0) tc.depth_weight = depth_weight;
  if (depth_kappa > 0) tc.depth_kappa = depth_kappa;
  if (depth_rays > 0) tc.depth_rays = depth_rays;
  if (seed_iterations >= 0) tc.seed_iterations = seed_iterations;
  if (depth_force >= 0) tc.depth_force = depth_force;
  if (auto_decide > 0) tc.auto_decide_iteration = auto_decide;
  if (auto_iso >= 0) tc.auto_isotropic_spread = auto_iso;
  if (prepass_stage >= 0) tc.prepass_stage = (int)prepass_stage;
  if (coarse_to_fine >= 0) tc.coarse_to_fine = coarse_to_fine;
  if (coarse_levels > 0) tc.coarse_levels = coarse_levels;
  if (ckpt_every >= 0) tc.checkpoint_every = ckpt_every;
  if (log_every > 0) tc.log_every = log_every;
  if (occ_res > 0) tc.occ_resolution = (int)occ_res;
  if (occ_every > 0) tc.occ_update_every = occ_every;
  tc.field.view_dependent = view_dep;
  tc.field.medium_origin = medium_origin;
  if (dt_min > 0) tc.march.dt_min = (float)dt_min;
  if (object_radius > 0) tc.object_radius = object_radius;
  if (t_min >= 0) tc.t_min = t_min;
  if (hash_log2 > 0) tc.field.log2_table_size = (int)hash_log2;
  if (sh_degree > 0) tc.field.dir_sh_degree = (int)sh_degree;
  if (hash_maxres > 0) tc.field.max_resolution = (int)hash_maxres;
  if (!isnan(density_bias)) tc.field.density_bias_init = (float)density_bias;
  if (medium_sigma > 0) tc.field.medium_sigma_init = (float)medium_sigma;
  if (medium_cmed > 0) tc.field.medium_cmed_init = (float)medium_cmed;
  tc.max_time_s = max_time;
  tc.stop_at_iteration = stop_at;
  tc.seed = (uint64_t)seed;
  tc.progress = !quiet;
  if (num_threads > 0) omp_set_num_threads((int)num_threads);

  st_dataset_config dc;
  st_dataset_config_default(&dc);
  dc.workspace_path = workspace;
  dc.image_path = image_path;
  dc.linear_image_path = linear_path;
  dc.input_path = input_path;
  dc.test_image_list_path = test_list;
  dc.image_encoding = enc;
  if (max_pixel_mb > 0) {
    double b = max_pixel_mb * 1048576.0;
    dc.max_pixel_bytes = b < 1 ? 1 : (uint64_t)b;
  }
  /* an anonymous cache in M is unlinked as soon as it is made; a named one
   * is kept for the next run */
  dc.pixel_cache_dir = pixel_cache ? pixel_cache : output;
  dc.keep_pixel_cache = pixel_cache != NULL;
  st_dataset *ds = NULL;
  st_trainer *tr = NULL;
  FILE *csv = NULL;
  int rc, reused = 0;
  /* decided before the load, which may create M for its pixel cache */
  int created = !st_path_exists(output);
  char ckpt[4096], path[4096];
  if ((rc = st_dataset_load(&ds, &dc))) goto fail;
  if (!quiet) {
    const char *cache = st_dataset_pixel_cache(ds, &reused);
    fprintf(stderr, "seathru train: %zu training views, %zu test views, %llu pixels (%s, %zu bytes/pixel, %s%s), scale %.6g\n",
            st_dataset_num_train(ds), st_dataset_num_test(ds), (unsigned long long)st_dataset_num_train_pixels(ds),
            st_encoding_name((st_encoding)st_dataset_encoding(ds)), st_dataset_bytes_per_pixel(ds),
            cache ? (reused ? "tiles reused from " : "tiles on disk in ") : "in memory", cache ? cache : "",
            st_dataset_get_norm(ds)->scale);
  }
  if ((rc = st_path_join(ckpt, sizeof ckpt, output, "field.ckpt"))) goto fail;
  /* a resumed run takes its field from the checkpoint: seeding it first would be thrown away */
  if (resume && st_path_exists(ckpt)) tc.seed_iterations = 0;
  if ((rc = st_trainer_create(&tr, ds, &tc))) goto fail;
  int resumed = 0;
  if (resume && st_path_exists(ckpt)) {
    if ((rc = st_trainer_resume(tr, ckpt))) goto fail;
    resumed = 1;
    if (!quiet)
      fprintf(stderr, "seathru train: resuming %s at iteration %lld\n", ckpt, (long long)st_trainer_iteration(tr));
  } else if (resume && !quiet) {
    fprintf(stderr, "seathru train: --resume 1 but no %s: starting fresh\n", ckpt);
  }
  if ((rc = st_mkdirs(output))) goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "train_log.csv"))) goto fail;
  if (resumed && (rc = upgrade_log_header(path))) goto fail;
  csv = fopen(path, resumed ? "a" : "w");
  if (!csv) {
    rc = st_error_set(ST_ERR_IO, "%s: cannot open for writing", path);
    goto fail;
  }
  if (!resumed) fprintf(csv, "%s\n", LOG_HEADER);
  st_train_stats st;
  memset(&st, 0, sizeof st);
  /* --refine_poses: pauses at k / (2 (rounds + 1)) of the budget
   * (iterations, and time when there is a time budget), one refinement round
   * in each: early, so that most of the training sees the refined poses
   * (the SfM tracks do most of the correction; the field's photometric
   * residuals need a field only as good as a sixth of the budget makes) */
  int rounds = refine_poses ? (int)refine_rounds : 0, done = 0, stop = 0;
  if (rounds && resumed && (rc = resume_refined_poses(tr, ds, output, &done, &stop))) goto fail;
  if (stop) done = rounds;
  int64_t end_it = tc.stop_at_iteration > 0 && tc.stop_at_iteration < tc.max_iterations ? tc.stop_at_iteration
                                                                                       : tc.max_iterations;
  st_pose_refine_options po;
  st_pose_refine_options_default(&po);
  po.pixels_per_image = (int)refine_pixels;
  po.max_iterations = (int)refine_iters;
  po.min_gain = refine_min_gain;
  po.num_threads = (int)num_threads;
  po.verbose = !quiet;
  /* under a time budget a photometric round may take a quarter of a
   * training segment (all rounds together < 1/4 of the budget): on a slow
   * CPU one Ceres iteration over every training view can take tens of
   * seconds, and unbounded rounds once ate a 300 s budget whole */
  if (max_time > 0 && rounds) po.max_time_s = max_time / (4.0 * (rounds + 1));
  /* round 0: the poses against the SfM points alone, before the field is
   * trained on them (every iteration on wrong poses is partly wasted, and
   * a field fitted to them keeps some of it); poses that already minimise
   * the reprojection error (COLMAP's own) do not move */
  if (rounds && !resumed && refine_tracks_first && st_dataset_model(ds)->num_points > 0) {
    st_pose_refine_options p0 = po;
    p0.photometric_weight = 0;
    p0.max_iterations = 50;
    int skipped = 0;
    if ((rc = refine_round(tr, ds, output, &p0, 0, &skipped)) || (rc = write_rounds(output, 0, 0, 0))) goto fail;
  }
  for (int k = done + 1; k <= rounds; k++) {
    int64_t pause_it = tc.max_iterations * k / (2 * (rounds + 1));
    st_trainer_set_pause(tr, pause_it > 0 ? pause_it : 1, max_time > 0 ? max_time * k / (2 * (rounds + 1)) : 0);
    if ((rc = st_trainer_run(tr, ckpt, csv, &st))) goto fail;
    if (st_trainer_iteration(tr) >= end_it || (max_time > 0 && st_trainer_elapsed(tr) >= max_time)) break;
    int skipped = 0;
    po.seed = tc.seed + (uint64_t)k; /* other pixels each round */
    if ((rc = refine_round(tr, ds, output, &po, k, &skipped)) ||
        (rc = write_rounds(output, k, skipped, st_trainer_iteration(tr))))
      goto fail;
    if (skipped) break;
  }
  st_trainer_set_pause(tr, 0, 0);
  st_train_stats fin;
  if ((rc = st_trainer_run(tr, ckpt, csv, &fin))) goto fail;
  if (fin.iteration > 0 || !rounds) st = fin; /* else the budget ended in a round's pause */
  fclose(csv);
  csv = NULL;

  st_medium_summary ms;
  if ((rc = st_trainer_medium_summary(tr, &ms))) goto fail;
  const st_scene_norm *nm = st_dataset_get_norm(ds);
  if ((rc = st_path_join(path, sizeof path, output, "medium.json")) || (rc = st_medium_json_write(path, &ms, nm->scale)))
    goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "normalization.json")) || (rc = write_normalization(path, nm)))
    goto fail;
  if ((rc = st_path_join(path, sizeof path, output, "sparse")) ||
      (rc = st_model_write(st_dataset_model(ds), path, ST_MODEL_BIN)))
    goto fail;
  printf("trained %lld iterations in %.1f s: loss %.6g, train PSNR %.2f dB, medium %s\n",
         (long long)st_trainer_iteration(tr), st.elapsed_s, st.loss, st.psnr,
         st_medium_kind_name(st_trainer_medium_kind(tr)));
  printf("medium (1/COLMAP unit): beta_D %.4g %.4g %.4g  beta_B %.4g %.4g %.4g  B_inf %.4g %.4g %.4g\n",
         ms.beta_D[0] * nm->scale, ms.beta_D[1] * nm->scale, ms.beta_D[2] * nm->scale, ms.beta_B[0] * nm->scale,
         ms.beta_B[1] * nm->scale, ms.beta_B[2] * nm->scale, ms.B_inf[0], ms.B_inf[1], ms.B_inf[2]);
  st_trainer_free(tr);
  st_dataset_free(ds);
  return 0;
fail:
  st_cli_fail(cmd);
  if (csv) fclose(csv);
  st_trainer_free(tr);
  st_dataset_free(ds);
  /* no partial model: a directory this run created goes away again (a
   * resumed run's directory keeps its last good checkpoint) */
  if (created) st_remove_tree(output);
  return 1;
}
