/* `seathru export_mesh`: a colour-restored surface mesh from a trained model
 * (docs/meshes.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_render.h"
#include "mesh/st_export.h"
#include "mesh/st_mesh_ops.h"

#include <ctype.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

const char st_cmd_export_mesh_help[] = "export a colour-restored (water-free) textured mesh from a trained model";

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static const char *ext_of(const char *path) {
  const char *dot = strrchr(path, '.'), *slash = strrchr(path, '/');
  return (!dot || (slash && dot < slash)) ? "" : dot;
}

int st_cmd_export_mesh(int argc, char **argv) {
  const char *cmd = "export_mesh";
  const char *model_path = NULL, *output = NULL, *input_path = NULL, *test_list = NULL, *transform_path = NULL;
  double view_scale = 1;
  int64_t resolution = 256, max_faces = 0, texture_size = 2048, num_threads = 0, max_views = 0;
  double density_threshold = 0, min_frac = 0.02, offset[3] = {0, 0, 0};
  int with_medium = 0, binary = 1, quiet = 0;
  const char *restrict_mode = "faces", *surface = "depth";
  double tsdf_trunc = 3;
  int64_t min_views = 2;
  double min_contrast = ST_EXPORT_MIN_WATER_CONTRAST_DEFAULT;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M (field.ckpt, sparse/)", 0},
      ST_CLI_OPT_WATER_CONTRAST(&min_contrast, ST_EXPORT_MIN_WATER_CONTRAST_DEFAULT),
      {"output_path", ST_OPT_STRING, &output, 1, "mesh file: .obj (+ .mtl + .png texture), .ply, .off, .stl", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "COLMAP model with the training cameras (default M/sparse)", 0},
      {"test_image_list_path", ST_OPT_STRING, &test_list, 0, "image names to leave out of the colour views", 0},
      {"resolution", ST_OPT_INT, &resolution, 0, "grid points along the longest axis of the region (256)", 0},
      {"surface", ST_OPT_STRING, &surface, 0,
       "depth (fuse the water-resolved depth maps of the training views into a truncated signed distance) | density "
       "(iso-surface of the object density) (depth)",
       0},
      {"tsdf_truncation_cells", ST_OPT_DOUBLE, &tsdf_trunc, 0, "--surface depth: truncation distance in grid cells (3)",
       0},
      {"min_views", ST_OPT_INT, &min_views, 0,
       "--surface depth: fuse a pixel's depth only where this many distinct views agree on its point (2; 1 = all "
       "pixels)",
       0},
      {"density_threshold", ST_OPT_DOUBLE, &density_threshold, 0,
       "--surface density: iso level, per normalised unit (default ln 2 / cell: a cell is half opaque)", 0},
      {"restrict", ST_OPT_STRING, &restrict_mode, 0,
       "--surface density: faces (drop triangles no training camera sees) | cells (empty unseen grid points) | none "
       "(faces; depth fusion keeps only what the views observed)",
       0},
      {"min_component_fraction", ST_OPT_DOUBLE, &min_frac, 0,
       "drop pieces with fewer triangles than this times the largest (0.02)", 0},
      {"max_faces", ST_OPT_INT, &max_faces, 0, "decimate to at most this many faces (0 = no decimation)", 0},
      {"texture_size", ST_OPT_INT, &texture_size, 0, "OBJ texture atlas size in texels (2048; 0 = vertex colours only)", 0},
      {"transform", ST_OPT_STRING, &transform_path, 0,
       "4x4 row-major matrix file (colmap model_aligner --transform_path): x_out = T x + offset", 0},
      {"offset", ST_OPT_VEC3, offset, 0, "added after the transform (GIS coordinates) (0,0,0)", 0},
      {"with_medium", ST_OPT_BOOL, &with_medium, 0, "colours of the in-water renders instead of the clean ones (0)", 0},
      {"binary", ST_OPT_BOOL, &binary, 0, "binary PLY/STL (1)", 0},
      {"view_scale", ST_OPT_DOUBLE, &view_scale, 0, "render the views at this fraction of their size (1)", 0},
      {"max_views", ST_OPT_INT, &max_views, 0, "render at most this many training views for colour (0 = all)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Extracts the object surface of a trained SeaThru-NeRF (the rendered depth maps of the "
                         "training views fused into a signed distance, or the iso-surface of the density over the "
                         "region the cameras saw), colours it with the clean (medium-free) renders of the training "
                         "views and writes it in COLMAP's frame (or T x + offset).");
  if (prc >= 0) return prc;
  if ((prc = st_cli_check_water_contrast(cmd, min_contrast)) >= 0) return prc;
  const char *ext = ext_of(output);
  char lext[8] = {0};
  for (size_t i = 0; i < 7 && ext[i]; i++) lext[i] = (char)tolower((unsigned char)ext[i]);
  if (strcmp(lext, ".obj") && strcmp(lext, ".ply") && strcmp(lext, ".off") && strcmp(lext, ".stl")) {
    st_error_set(ST_ERR_ARG, "--output_path %s: extension must be .obj, .ply, .off or .stl", output);
    return st_cli_fail(cmd) + 1;
  }
  if (resolution < 8 || resolution > 2048 || max_faces < 0 || texture_size < 0 || max_views < 0 || num_threads < 0 ||
      min_frac < 0 || min_frac > 1) {
    st_error_set(ST_ERR_ARG, "--resolution in [8,2048]; --max_faces, --texture_size, --max_views >= 0; "
                             "--min_component_fraction in [0,1]");
    return st_cli_fail(cmd) + 1;
  }
  int restrict_id = !strcmp(restrict_mode, "faces")   ? ST_RESTRICT_FACES
                    : !strcmp(restrict_mode, "cells") ? ST_RESTRICT_CELLS
                    : !strcmp(restrict_mode, "none")  ? ST_RESTRICT_NONE
                                                      : -1;
  int surface_id = !strcmp(surface, "depth") ? ST_SURFACE_DEPTH : !strcmp(surface, "density") ? ST_SURFACE_DENSITY : -1;
  if (surface_id < 0 || !(tsdf_trunc >= 1 && tsdf_trunc <= 100) || min_views < 1 || min_views > 1000) {
    st_error_set(ST_ERR_ARG, "--surface: '%s' is not depth|density, or --tsdf_truncation_cells %g not in [1, 100], "
                 "or --min_views %lld not in [1, 1000]", surface, tsdf_trunc, (long long)min_views);
    return st_cli_fail(cmd) + 1;
  }
  if (restrict_id < 0) {
    st_error_set(ST_ERR_ARG, "--restrict: '%s' is not faces|cells|none", restrict_mode);
    return st_cli_fail(cmd) + 1;
  }
  if (num_threads > 0) omp_set_num_threads((int)num_threads);
  double t0 = now_s();
  st_export_transform T;
  st_export_transform_identity(&T);
  if (transform_path && st_export_transform_read(transform_path, T.M)) return st_cli_fail(cmd);
  memcpy(T.offset, offset, sizeof offset);

  st_export_model *em = NULL;
  st_mesh mesh;
  memset(&mesh, 0, sizeof mesh);
  float *texels = NULL;
  char png_path[4096] = {0};
  int wrote_png = 0, rc;
  st_export_model_config mc = {.model_path = model_path, .input_path = input_path, .test_list_path = test_list,
                               .with_medium = with_medium, .max_views = (int)max_views, .view_scale = view_scale,
                               .min_contrast = (float)min_contrast, .progress = !quiet};
  if ((rc = st_export_model_load(&em, &mc))) goto fail;
  const st_export_source *src = st_export_model_source(em);
  double t_render = now_s() - t0;
  st_mesh_export_config ec;
  st_mesh_export_config_default(&ec);
  ec.resolution = (int)resolution;
  ec.density_threshold = density_threshold;
  ec.restrict_to_views = restrict_id;
  ec.surface = surface_id;
  ec.tsdf_truncation_cells = tsdf_trunc;
  ec.min_views = (int)min_views;
  ec.min_component_fraction = min_frac;
  ec.max_faces = (size_t)max_faces;
  ec.progress = !quiet;
  st_mesh_export_stats es;
  if ((rc = st_export_surface(src, &ec, &mesh, &es))) goto fail;
  int textured = !strcmp(lext, ".obj") && texture_size > 0;
  if (textured) {
    /* baked in COLMAP's frame (where the views are), transformed after */
    if ((rc = st_export_bake_texture(src, &ec, es.cell / src->norm.scale, &mesh, (int)texture_size, &texels)))
      goto fail;
    char stem[1024], dir[4096];
    st_path_stem(stem, sizeof stem, output);
    snprintf(dir, sizeof dir, "%s", output);
    char *slash = strrchr(dir, '/');
    if (slash)
      slash[1] = 0;
    else
      dir[0] = 0;
    snprintf(png_path, sizeof png_path, "%s%s.png", dir, stem);
    st_image img = {.width = texture_size, .height = texture_size, .channels = 3, .pixels = texels};
    /* sRGB PNG of the linear clean colour */
    if ((rc = st_image_write_png8(png_path, &img))) goto fail;
    wrote_png = 1;
  }
  st_export_transform_mesh(&T, &mesh);
  char tex_name[1100];
  if (textured) {
    const char *b = strrchr(png_path, '/');
    snprintf(tex_name, sizeof tex_name, "%s", b ? b + 1 : png_path);
  }
  st_mesh_write_options wo = {.binary = binary, .texture_file = textured ? tex_name : NULL};
  if ((rc = st_export_write_mesh(&mesh, output, &wo))) goto fail;
  size_t be = 0, nmv = 0;
  if ((rc = st_mesh_manifold_stats(&mesh, &be, &nmv))) goto fail;
  printf("exported %s: %zu vertices, %zu faces (grid %lldx%lldx%lld, cell %.4g normalised = %.4g COLMAP units, iso "
         "%.4g), %zu boundary edges, %zu non-manifold vertices, %zu/%zu vertices coloured from views, "
         "%zu/%zu depth pixels fused%s%s, %.1f s (%.1f s rendering)\n",
         output, mesh.num_vertices, mesh.num_triangles, (long long)es.nx, (long long)es.ny, (long long)es.nz, es.cell,
         es.cell / src->norm.scale, es.iso, be, nmv, es.vertices_seen, es.vertices_seen + es.vertices_fallback,
         es.depth_pixels - es.unconfirmed_pixels, es.depth_pixels,
         textured ? ", texture " : "", textured ? png_path : "", now_s() - t0, t_render);
  free(texels);
  st_mesh_free(&mesh);
  st_export_model_free(em);
  return 0;
fail:
  st_cli_fail(cmd);
  /* nothing half-written: a texture without its mesh goes again */
  if (wrote_png) remove(png_path);
  free(texels);
  st_mesh_free(&mesh);
  st_export_model_free(em);
  return 1;
}
