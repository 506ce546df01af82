/* seathru simulate: synthetic underwater scene generator (sim/st_sim.h). */
#include <stdio.h>
#include <string.h>

#include "colmap_ext/cli/cli_util.h"
#include "core/st_error.h"
#include "sim/st_sim.h"

const char st_cmd_simulate_help[] = "render a synthetic underwater scene into a COLMAP workspace (eq. 7 water)";

int st_cmd_simulate(int argc, char **argv) {
  st_sim_config cfg;
  st_sim_config_default(&cfg);
  const char *out = NULL, *medium = "underwater", *scene = "reef", *mesh = NULL, *colmap_bin = NULL;
  int64_t num_images = cfg.num_images, width = cfg.width, height = cfg.height, seed = (int64_t)cfg.seed;
  int64_t num_threads = 0, num_points = cfg.num_points;
  double bD[3], bB[3], Bi[3];
  int run_colmap = 0, single_camera = 1, jitter = 1, quiet = 0, known = 0;
  st_option opts[] = {
      {"output_path", ST_OPT_STRING, &out, 1, "workspace to create (replaced atomically)", 0},
      {"num_images", ST_OPT_INT, &num_images, 0, "number of views along the transect (24)", 0},
      {"width", ST_OPT_INT, &width, 0, "image width in px (400)", 0},
      {"height", ST_OPT_INT, &height, 0, "image height in px (300)", 0},
      {"focal", ST_OPT_DOUBLE, &cfg.focal, 0, "focal length in px (default 2/3 of the width)", 0},
      {"seed", ST_OPT_INT, &seed, 0, "random seed of scene, rig wobble and noise (1)", 0},
      {"medium", ST_OPT_STRING, &medium, 0, "preset: underwater | fog | air (underwater)", 0},
      {"beta_D", ST_OPT_VEC3, bD, 0, "direct attenuation r,g,b in 1/m (overrides the preset)", 0},
      {"beta_B", ST_OPT_VEC3, bB, 0, "backscatter coefficient r,g,b in 1/m (overrides the preset)", 0},
      {"B_inf", ST_OPT_VEC3, Bi, 0, "veiling light r,g,b, linear in [0,1] (overrides the preset)", 0},
      {"noise_sigma", ST_OPT_DOUBLE, &cfg.noise_sigma, 0, "Gaussian noise sigma on linear values (0)", 0},
      {"scene", ST_OPT_STRING, &scene, 0, "reef | flat (reef; ignored with --mesh_path)", 0},
      {"mesh_path", ST_OPT_STRING, &mesh, 0, "render this OBJ/PLY/OFF/STL mesh (z up, metres) instead", 0},
      {"camera_height", ST_OPT_DOUBLE, &cfg.camera_height, 0, "camera height above the seabed in m (1.4)", 0},
      {"pitch_deg", ST_OPT_DOUBLE, &cfg.pitch_deg, 0, "downward pitch of the cameras in degrees (25)", 0},
      {"spacing", ST_OPT_DOUBLE, &cfg.spacing, 0, "distance between cameras in m (0.25)", 0},
      {"jitter", ST_OPT_BOOL, &jitter, 0, "diver-like sway and wobble of the rig (1)", 0},
      {"num_points", ST_OPT_INT, &num_points, 0, "sparse_gt surface samples per image (64)", 0},
      {"run_colmap", ST_OPT_BOOL, &run_colmap, 0, "also reconstruct sparse/0 with COLMAP (0)", 0},
      {"single_camera", ST_OPT_BOOL, &single_camera, 0, "COLMAP ImageReader.single_camera (1)", 0},
      {"colmap_known_intrinsics", ST_OPT_BOOL, &known, 0, "COLMAP: fix the true focal/principal point (0)", 0},
      {"colmap_path", ST_OPT_STRING, &colmap_bin, 0, "COLMAP executable ($SEATHRU_COLMAP or colmap)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress on stderr (0)", 0},
  };
  size_t nopts = sizeof opts / sizeof *opts;
  int rc = st_cli_parse(argc, argv, opts, nopts, "simulate",
                        "Renders a procedural reef (or a mesh) seen from a diver's transect through water by the "
                        "SeaThru model I = J e^{-beta_D z} + B_inf (1 - e^{-beta_B z}) and writes a COLMAP workspace "
                        "with ground truth.");
  if (rc >= 0) return rc;
  if (st_sim_medium_preset(&cfg, medium)) {
    fprintf(stderr, "seathru simulate: error: %s\n", st_error_message());
    return 2;
  }
  int custom = 0;
  for (size_t i = 0; i < nopts; i++) {
    if (!opts[i].seen) continue;
    if (opts[i].dst == bD) memcpy(cfg.beta_D, bD, sizeof bD), custom = 1;
    if (opts[i].dst == bB) memcpy(cfg.beta_B, bB, sizeof bB), custom = 1;
    if (opts[i].dst == Bi) memcpy(cfg.B_inf, Bi, sizeof Bi), custom = 1;
  }
  if (custom) cfg.medium = ST_MEDIUM_CUSTOM;
  if (mesh) {
    cfg.scene = ST_SCENE_MESH;
    cfg.mesh_path = mesh;
  } else if (!strcmp(scene, "reef")) {
    cfg.scene = ST_SCENE_REEF;
  } else if (!strcmp(scene, "flat")) {
    cfg.scene = ST_SCENE_FLAT;
  } else {
    fprintf(stderr, "seathru simulate: error: --scene: unknown scene '%s' (use reef or flat)\n", scene);
    return 2;
  }
  if (num_images < 1 || num_images > 100000 || width < 8 || width > 16384 || height < 8 || height > 16384 ||
      num_threads < 0 || num_threads > 1024 || num_points < 0 || num_points > 100000 || seed < 0) {
    fprintf(stderr,
            "seathru simulate: error: out of range: --num_images %lld (1..100000), --width %lld / --height %lld "
            "(8..16384), --num_threads %lld (0..1024), --num_points %lld (0..100000), --seed %lld (>= 0)\n",
            (long long)num_images, (long long)width, (long long)height, (long long)num_threads,
            (long long)num_points, (long long)seed);
    return 2;
  }
  cfg.num_images = (int)num_images;
  cfg.width = (int)width;
  cfg.height = (int)height;
  cfg.seed = (uint64_t)seed;
  cfg.num_threads = (int)num_threads;
  cfg.num_points = (int)num_points;
  cfg.run_colmap = run_colmap;
  cfg.single_camera = single_camera;
  cfg.colmap_known_intrinsics = known;
  cfg.colmap_bin = colmap_bin;
  cfg.jitter = jitter;
  cfg.verbose = !quiet;
  if (st_sim_config_validate(&cfg)) {
    fprintf(stderr, "seathru simulate: error: %s\n", st_error_message());
    return 2;
  }
  if (st_sim_run(&cfg, out)) return st_cli_fail("simulate");
  return 0;
}
