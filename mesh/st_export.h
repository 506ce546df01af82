/* Geometry for reef science from a trained field (docs/meshes.md):
 * colour-restored (medium-free) surface meshes and clean point clouds.
 *
 * The pipeline does not know about the NeRF: a source gives
 *   - the object density as a callback on points of the normalised frame
 *     (x_norm = scale R (x_colmap - center), colmap_ext/st_bounds.h),
 *   - optionally the object colour c_obj as a callback (the fallback where no
 *     view sees a surface point),
 *   - the views: cameras, poses and per-view clean colour J, z-depth and
 *     opacity maps (rendered by the trained field, or ground truth in tests).
 * st_export_source_from_model builds one from a trained model directory
 * (M/field.ckpt + M/sparse) by rendering every training view.
 *
 * Surface: the density is sampled on a regular grid over the region of
 * interest, what no view sees (outside every frustum or beyond its far bound)
 * is removed (st_restrict_mode), the iso-surface sigma = ln 2 / cell (a cell
 * of that size is half opaque) is extracted by surface nets, components
 * smaller than a fraction of the largest one are dropped, and the mesh is
 * brought back to COLMAP's frame.
 *
 * Colour of a surface point p with normal n: over the views where p projects
 * inside the image, in front of the camera, is visible (|z_p - depth(p)| <=
 * rel_tol z_p + abs_tol) and facing (n . v >= min_cos, v the unit direction to
 * the camera centre), the bilinear view colour weighted by (n . v) / |p - C|;
 * the source's colour callback where no view qualifies. */
#ifndef ST_EXPORT_H
#define ST_EXPORT_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_camera.h"
#include "colmap_ext/st_model.h"
#include "mesh/st_meshio.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Density (per normalised unit) at n points of the normalised frame. */
typedef int (*st_export_density_fn)(void *user, size_t n, const float *x, const float *y, const float *z,
                                    float *sigma);
/* Linear colour at n points of the normalised frame, rgb as [3][n] planes. */
typedef int (*st_export_color_fn)(void *user, size_t n, const float *x, const float *y, const float *z, float *rgb);

typedef struct {
  const st_camera *cam;
  const st_image_rec *im;
  const float *color;   /* [3][w*h] linear planes (clean J, or the in-water rgb) */
  const float *depth;   /* [w*h] z-depth, COLMAP units, 0 = no surface */
  const float *opacity; /* [w*h] in [0,1], or NULL (1 where depth > 0) */
  double far;           /* far z-depth bound, COLMAP units; <= 0 or inf: none */
} st_export_view;

typedef struct {
  st_scene_norm norm;
  st_export_density_fn density;
  void *density_user;
  st_export_color_fn color; /* may be NULL: grey 0.5 where no view sees a point */
  void *color_user;
  const st_export_view *views;
  size_t num_views;
  int has_roi;              /* 1: grid over roi_lo..roi_hi (normalised), clipped to [-1,1]^3 */
  double roi_lo[3], roi_hi[3];
} st_export_source;

/* What the cameras did not see:
 *   FACES (default): triangles with a vertex outside every frustum (or beyond
 *     its far bound) are dropped; the surface is open at the edge of what was
 *     seen, and nothing is invented behind it;
 *   CELLS: grid points above the iso level that no view sees are set empty
 *     before extraction; the surface is closed, but the solid under the
 *     seabed gets walls along the frustum boundaries and the far bounds. */
typedef enum { ST_RESTRICT_NONE = 0, ST_RESTRICT_FACES = 1, ST_RESTRICT_CELLS = 2 } st_restrict_mode;

/* Where the surface comes from:
 *   DENSITY: the iso-surface of the field's object density on the grid;
 *   DEPTH: a truncated signed distance fused from the views' z-depth maps
 *     (KinectFusion-style): at each grid point every view where it projects
 *     with a surface (depth > 0) contributes min(1, (depth - z) / mu) unless
 *     it lies more than mu behind that surface (occluded: unknown); mu =
 *     tsdf_truncation_cells cells; pixels without a surface (open water,
 *     depth 0) say nothing (a far object may hide beyond the visibility); the
 *     zero crossing of the weighted mean is extracted, only in cells whose
 *     eight corners were all observed.  The depth maps are the water-resolved
 *     ones of the products (docs/depth.md), so the open-water wall the
 *     density may keep is not in the mesh.  Before fusion a pixel's depth is
 *     kept only where at least min_views - 1 other views confirm it (its
 *     point, projected into view j, lands on a surface pixel of j within the
 *     colouring tolerance depth_rel_tol z + depth_abs_tol_cells cells):
 *     COLMAP's fusion rule, so a depth only one view believes (a far seabed
 *     smeared along a ray that no other view shares) leaves no surface. */
typedef enum { ST_SURFACE_DENSITY = 0, ST_SURFACE_DEPTH = 1 } st_surface_source;

typedef struct {
  int resolution;                /* grid points along the longest axis of the region (256) */
  int surface;                   /* st_surface_source (DEPTH) */
  double tsdf_truncation_cells;  /* DEPTH: mu in grid cells (3) */
  int min_views;                 /* DEPTH: distinct views that must agree on a pixel's point (2; 1 = no test) */
  double density_threshold;      /* iso level, per normalised unit; <= 0: ln 2 / cell */
  int restrict_to_views;         /* st_restrict_mode (FACES) */
  double min_component_fraction; /* 0.02: drop components with fewer triangles than this times the largest */
  size_t max_faces;              /* 0: no decimation */
  double depth_rel_tol;          /* 0.02 */
  double depth_abs_tol_cells;    /* 1.5: absolute depth tolerance in grid cells */
  double min_cos;                /* 0.05 */
  int progress;                  /* lines on stderr */
} st_mesh_export_config;

void st_mesh_export_config_default(st_mesh_export_config *c);

typedef struct {
  int64_t nx, ny, nz;
  double cell;           /* normalised units */
  double iso;            /* density threshold used */
  double lo[3];          /* grid origin (normalised) */
  size_t culled_points;  /* CELLS: grid points above iso emptied because no view saw them */
  size_t observed_points;   /* DEPTH: grid points with a fused distance */
  size_t unobserved_triangles; /* DEPTH: triangles dropped in cells with an unobserved corner */
  size_t depth_pixels, unconfirmed_pixels; /* DEPTH: surface pixels of the views, and those min_views dropped */
  size_t clipped_triangles; /* FACES: triangles dropped because no view saw a vertex */
  size_t components_removed_triangles;
  size_t vertices_seen;  /* vertices coloured from at least one view */
  size_t vertices_fallback;
} st_mesh_export_stats;

/* Extracts the surface: COLMAP frame positions, CCW outward (towards the
 * empty side), unit normals and vertex colours. */
int st_export_surface(const st_export_source *s, const st_mesh_export_config *c, st_mesh *out,
                      st_mesh_export_stats *stats);

/* Colours n points p (COLMAP frame, [n][3]) with unit normals nrm ([n][3], may
 * be NULL: no facing test, weight 1/distance) as in the header comment;
 * seen[i] (may be NULL) = number of views used.  cell_colmap sets the absolute
 * depth tolerance (depth_abs_tol_cells * cell_colmap). */
int st_export_color_points(const st_export_source *s, const st_mesh_export_config *c, double cell_colmap, size_t n,
                           const float *p, const float *nrm, float *rgb, uint16_t *seen);

/* Unwraps m (st_atlas_unwrap: vertices split) and bakes a size^2 texture of
 * the view colours; *texels (3 size^2 floats, row 0 = v 1) is malloc'ed. */
int st_export_bake_texture(const st_export_source *s, const st_mesh_export_config *c, double cell_colmap, st_mesh *m,
                           int size, float **texels);

/* st_mesh_write with the attributes each format holds through OpenMesh:
 * OBJ positions, normals, UVs (+ MTL naming texture_file); PLY and OFF
 * positions, normals, colours; STL positions only. */
int st_export_write_mesh(const st_mesh *m, const char *path, const st_mesh_write_options *opts);

/* ---- output frame: x_out = M x + offset (M a 4x4 row-major affine, e.g. a
 * similarity from `colmap model_aligner --transform_path`) ---- */
typedef struct {
  double M[16];
  double offset[3];
} st_export_transform;

void st_export_transform_identity(st_export_transform *t);
/* Reads 16 numbers (a 4x4 row-major matrix; 12 numbers: 3x4 with the row
 * 0 0 0 1 implied), separated by spaces, commas, newlines or brackets; '#'
 * starts a comment.  The last row must be 0 0 0 1. */
int st_export_transform_read(const char *path, double M[16]);
void st_export_transform_point(const st_export_transform *t, const double x[3], double y[3]);
/* Positions by M + offset, normals by the cofactor of M's 3x3 (renormalised),
 * winding flipped when det < 0. */
int st_export_transform_mesh(const st_export_transform *t, st_mesh *m);

/* ---- point clouds ---- */
typedef struct {
  size_t n;
  double *xyz;       /* 3n */
  float *rgb;        /* 3n linear colour */
  float *normals;    /* 3n unit */
  float *confidence; /* n, opacity in [0,1] */
  uint16_t *views;   /* n, number of distinct views that saw the voxel */
} st_point_cloud;

void st_point_cloud_free(st_point_cloud *pc);

typedef struct {
  double voxel_size;   /* COLMAP units; <= 0: 2 / (512 scale), 1/512 of the [-1,1] box */
  int min_views;       /* 2: voxels seen by fewer distinct views are floaters */
  float min_opacity;   /* 0.5: pixels less opaque carry no point */
  int stride;          /* 1: every pixel; k: every k-th row and column */
  double max_range;    /* COLMAP units; > 0: surfaces farther from the view's camera give no point (0: off) */
  int progress;
} st_points_export_config;

void st_points_export_config_default(st_points_export_config *c);

/* Back-projects every view's depth (pixel centres, distortion inverted) to
 * COLMAP points with the view's colour, the depth map's normal
 * (st_dense_normals_from_depth, rotated to world) and the opacity; merges
 * them on a voxel grid (mean position, colour, renormalised mean normal, mean
 * confidence) and drops voxels seen by fewer than min_views views. */
int st_export_points_from_views(const st_export_source *s, const st_points_export_config *c, st_point_cloud *out);
/* The mesh's vertices (colours, normals; confidence 1, views 0). */
int st_point_cloud_from_mesh(const st_mesh *m, st_point_cloud *out);
void st_point_cloud_transform(const st_export_transform *t, st_point_cloud *pc);
/* .ply (OpenMesh, float32 xyz, normals, 8-bit sRGB colours of the linear
 * values, ASCII or binary) or .las (LAS 1.4 format 7, 16-bit sRGB colours,
 * intensity = confidence * 65535); atomic. */
int st_point_cloud_write(const st_point_cloud *pc, const char *path, int binary);

/* OpenMesh adapter (mesh/st_export_openmesh.cpp): vertex-only PLY.  rgb8 and
 * normals may be NULL. */
int st_points_ply_write(const char *path, size_t n, const float *xyz, const float *normals, const uint8_t *rgb8,
                        int binary);
/* Reads the vertices of any PLY OpenMesh reads (faces ignored); *normals and
 * *rgb8 are NULL when the file has none. */
int st_points_ply_read(const char *path, size_t *n, float **xyz, float **normals, uint8_t **rgb8);

/* ---- a trained model (M/field.ckpt, M/sparse) as a source ---- */
typedef struct st_export_model st_export_model;

typedef struct {
  const char *model_path;      /* M */
  const char *input_path;      /* NULL: M/sparse */
  const char *test_list_path;  /* NULL: every image of the model is a view; else these are skipped */
  int with_medium;             /* 1: views carry the in-water rgb instead of the clean J */
  int max_views;               /* 0: all; else an evenly spaced subset */
  double view_scale;           /* (0,1]: render the views at this fraction of their size (COLMAP's
                                  Camera::Rescale: focal lengths and principal point scale); 0: 1 */
  float min_contrast;          /* views' depth 0 below this water contrast (st_view_config.min_contrast) */
  int progress;
} st_export_model_config;

int st_export_model_load(st_export_model **out, const st_export_model_config *c);
/* Borrowed: valid until st_export_model_free. */
const st_export_source *st_export_model_source(const st_export_model *m);
void st_export_model_free(st_export_model *m);

#ifdef __cplusplus
}
#endif
#endif
