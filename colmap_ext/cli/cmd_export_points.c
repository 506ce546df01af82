/* `seathru export_points`: a clean (medium-free) point cloud from a trained
 * model (docs/meshes.md). */
#include "colmap_ext/cli/cli_util.h"
#include "core/st_error.h"
#include "field/st_render.h"
#include "mesh/st_export.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

const char st_cmd_export_points_help[] = "export a clean (water-free) point cloud (PLY or LAS) from a trained model";

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int st_cmd_export_points(int argc, char **argv) {
  const char *cmd = "export_points";
  const char *model_path = NULL, *output = NULL, *input_path = NULL, *test_list = NULL, *transform_path = NULL;
  const char *source = "views";
  double view_scale = 1;
  int64_t resolution = 256, num_threads = 0, max_views = 0, min_views = 2, stride = 1;
  double voxel = 0, min_opacity = 0.5, offset[3] = {0, 0, 0}, max_range = 0;
  int with_medium = 0, binary = 1, quiet = 0;
  double min_contrast = ST_EXPORT_MIN_WATER_CONTRAST_DEFAULT;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M (field.ckpt, sparse/)", 0},
      ST_CLI_OPT_WATER_CONTRAST(&min_contrast, ST_EXPORT_MIN_WATER_CONTRAST_DEFAULT),
      {"output_path", ST_OPT_STRING, &output, 1, "point cloud: .ply (OpenMesh) or .las (LAS 1.4, RGB)", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "COLMAP model with the training cameras (default M/sparse)", 0},
      {"test_image_list_path", ST_OPT_STRING, &test_list, 0, "image names to leave out", 0},
      {"source", ST_OPT_STRING, &source, 0, "views (rendered depth of every training view) | surface (mesh vertices)", 0},
      {"voxel_size", ST_OPT_DOUBLE, &voxel, 0, "merge grid, COLMAP units (default 1/512 of the normalised box)", 0},
      {"min_views", ST_OPT_INT, &min_views, 0, "drop voxels seen by fewer distinct views (2)", 0},
      {"min_opacity", ST_OPT_DOUBLE, &min_opacity, 0, "pixels less opaque give no point (0.5)", 0},
      {"max_range", ST_OPT_DOUBLE, &max_range, 0,
       "surfaces farther than this from the view's camera (COLMAP units) give no point (0 = off)", 0},
      {"stride", ST_OPT_INT, &stride, 0, "use every k-th pixel row and column (1)", 0},
      {"resolution", ST_OPT_INT, &resolution, 0, "--source surface: grid points along the longest axis (256)", 0},
      {"transform", ST_OPT_STRING, &transform_path, 0,
       "4x4 row-major matrix file (colmap model_aligner --transform_path): x_out = T x + offset", 0},
      {"offset", ST_OPT_VEC3, offset, 0, "added after the transform (GIS coordinates) (0,0,0)", 0},
      {"with_medium", ST_OPT_BOOL, &with_medium, 0, "colours of the in-water renders instead of the clean ones (0)", 0},
      {"binary", ST_OPT_BOOL, &binary, 0, "binary PLY (1)", 0},
      {"view_scale", ST_OPT_DOUBLE, &view_scale, 0, "render the views at this fraction of their size (1)", 0},
      {"max_views", ST_OPT_INT, &max_views, 0, "render at most this many training views (0 = all)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Back-projects the rendered depth of every training view with the clean colour, the normal "
                         "of the depth map and the opacity as confidence, merges duplicates on a voxel grid and drops "
                         "floaters seen by fewer than --min_views views.");
  if (prc >= 0) return prc;
  if ((prc = st_cli_check_water_contrast(cmd, min_contrast)) >= 0) return prc;
  int from_surface = !strcmp(source, "surface");
  if (!from_surface && strcmp(source, "views")) {
    st_error_set(ST_ERR_ARG, "--source: '%s' is not views|surface", source);
    return st_cli_fail(cmd) + 1;
  }
  size_t ol = strlen(output);
  if (ol < 4 || (strcasecmp(output + ol - 4, ".ply") && strcasecmp(output + ol - 4, ".las"))) {
    st_error_set(ST_ERR_ARG, "--output_path %s: extension must be .ply or .las", output);
    return st_cli_fail(cmd) + 1;
  }
  if (min_views < 1 || stride < 1 || voxel < 0 || max_views < 0 || num_threads < 0 || resolution < 8 ||
      resolution > 2048 || !(max_range >= 0) || !isfinite(max_range)) {
    st_error_set(ST_ERR_ARG, "--min_views, --stride >= 1; --voxel_size, --max_views, --max_range >= 0 (finite); "
                             "--resolution in [8,2048]");
    return st_cli_fail(cmd) + 1;
  }
  if (num_threads > 0) omp_set_num_threads((int)num_threads);
  double t0 = now_s();
  st_export_transform T;
  st_export_transform_identity(&T);
  if (transform_path && st_export_transform_read(transform_path, T.M)) return st_cli_fail(cmd);
  memcpy(T.offset, offset, sizeof offset);
  st_export_model *em = NULL;
  st_point_cloud pc;
  memset(&pc, 0, sizeof pc);
  st_mesh mesh;
  memset(&mesh, 0, sizeof mesh);
  int rc;
  st_export_model_config mc = {.model_path = model_path, .input_path = input_path, .test_list_path = test_list,
                               .with_medium = with_medium, .max_views = (int)max_views, .view_scale = view_scale,
                               .min_contrast = (float)min_contrast, .progress = !quiet};
  if ((rc = st_export_model_load(&em, &mc))) goto fail;
  const st_export_source *src = st_export_model_source(em);
  if (from_surface) {
    st_mesh_export_config ec;
    st_mesh_export_config_default(&ec);
    ec.resolution = (int)resolution;
    ec.progress = !quiet;
    if ((rc = st_export_surface(src, &ec, &mesh, NULL)) || (rc = st_point_cloud_from_mesh(&mesh, &pc))) goto fail;
  } else {
    st_points_export_config pcfg;
    st_points_export_config_default(&pcfg);
    pcfg.voxel_size = voxel;
    pcfg.min_views = (int)min_views;
    pcfg.min_opacity = (float)min_opacity;
    pcfg.max_range = max_range;
    pcfg.stride = (int)stride;
    pcfg.progress = !quiet;
    if ((rc = st_export_points_from_views(src, &pcfg, &pc))) goto fail;
  }
  st_point_cloud_transform(&T, &pc);
  if ((rc = st_point_cloud_write(&pc, output, binary))) goto fail;
  printf("exported %s: %zu points (%s), %.1f s\n", output, pc.n, from_surface ? "surface vertices" : "views",
         now_s() - t0);
  st_point_cloud_free(&pc);
  st_mesh_free(&mesh);
  st_export_model_free(em);
  return 0;
fail:
  st_cli_fail(cmd);
  st_point_cloud_free(&pc);
  st_mesh_free(&mesh);
  st_export_model_free(em);
  return 1;
}
