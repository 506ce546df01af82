/* `seathru simulate`: synthetic underwater scenes with exact ground truth.
 *
 * A scene (procedural reef, flat plane or a user mesh) is ray cast from a
 * diver-like forward-looking transect of pinhole cameras, one ray per pixel
 * centre, and water is added by the SeaThru image formation model (Levy et
 * al. 2023, eq. 7), per channel c with z the RANGE along the ray in metres:
 *
 *   I_c = J_c exp(-beta^D_c z) + B_inf_c (1 - exp(-beta^B_c z)),
 *
 * and I_c = B_inf_c exactly for rays that hit nothing (open water).  Because
 * there is one ray per pixel, eq. 7 holds exactly between the written
 * gt/STEM.clean.exr (J), gt/STEM.depth.exr (z-depth) and linear/STEM.png (I,
 * before the optional Gaussian noise and 16-bit quantisation).
 *
 * Output workspace (COLMAP layout, like the real scenes):
 *   images/STEM.png        8-bit sRGB of I (for feature matching)
 *   linear/STEM.png        16-bit linear I, value = round(65535 clamp(I,0,1))
 *   gt/STEM.clean.exr      float RGB J (0 where no surface)
 *   gt/STEM.depth.exr      float z-depth along the optical axis, m (0 = none)
 *   gt/medium.json         {"variant","medium":{beta_D,beta_B,B_inf},"units",...}
 *   sparse_gt/0/           true cameras (TXT model: PINHOLE, metres) + sampled surface points
 *   test_images.txt        every 8th image (sorted names, index % 8 == 0)
 *   sparse/0/              with run_colmap: COLMAP's own reconstruction
 * The whole workspace is built in a temporary directory and renamed into
 * place, so a failed run leaves no output directory. */
#ifndef ST_SIM_H
#define ST_SIM_H

#include <stddef.h>
#include <stdint.h>

#include "sim/st_scene.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { ST_MEDIUM_UNDERWATER = 0, ST_MEDIUM_FOG = 1, ST_MEDIUM_AIR = 2, ST_MEDIUM_CUSTOM = 3 } st_medium_kind;

typedef struct {
  int num_images;        /* 24 */
  int width, height;     /* 400 x 300 */
  double focal;          /* px; <= 0 means 2/3 of the width (a 74 degree horizontal view) */
  uint64_t seed;         /* 1 */
  st_medium_kind medium; /* preset, or CUSTOM when the coefficients were given */
  double beta_D[3], beta_B[3], B_inf[3]; /* 1/m, 1/m, linear radiance */
  double noise_sigma;    /* Gaussian sensor noise on linear values, 0 = none */
  st_scene_kind scene;   /* REEF, FLAT, or MESH with mesh_path */
  const char *mesh_path;
  double camera_height;  /* m above the seabed (reef/flat z = 0; mesh: median vertex z); 1.4 */
  double pitch_deg;      /* downward pitch of the optical axis; 25 */
  double spacing;        /* m between consecutive cameras along the transect; 0.25 */
  int jitter;            /* 1: diver-like sway/yaw/roll wobble; 0: a perfectly straight rig */
  int run_colmap;        /* 0 */
  int single_camera;     /* passed to COLMAP's ImageReader.single_camera; 1 */
  int colmap_known_intrinsics; /* 1: give COLMAP the true focal/principal point and keep them fixed; 0 */
  const char *colmap_bin;/* NULL: $SEATHRU_COLMAP or "colmap" on PATH */
  int num_threads;       /* <= 0: OpenMP default */
  int num_points;        /* sparse_gt sample points per image (before the track filter); 64 */
  int verbose;           /* progress lines on stderr */
} st_sim_config;

void st_sim_config_default(st_sim_config *cfg);
/* Sets cfg->medium and the coefficients of a preset: "underwater", "fog",
 * "air".  ST_ERR_ARG for another name. */
int st_sim_medium_preset(st_sim_config *cfg, const char *name);
const char *st_sim_medium_name(st_medium_kind k);
/* Checks every field; message names the option (--width etc.). */
int st_sim_config_validate(const st_sim_config *cfg);

/* The true camera of image i (0-based): PINHOLE fx fy cx cy and the
 * world-to-camera pose (COLMAP convention: x_c = R x_w + t, camera looks
 * down +z, y down).  Depends on cfg and the scene only. */
typedef struct {
  double fx, fy, cx, cy;
  double R[9], t[3], C[3];
} st_sim_camera;
int st_sim_rig(const st_sim_config *cfg, const st_scene *scene, int i, st_sim_camera *cam);
/* Image name of index i: "img_001.png" ... */
void st_sim_image_name(int i, char *dst, size_t cap);

/* Renders one view.  Buffers are width*height (*3 for RGB), row-major,
 * any may be NULL.  linear gets eq. 7 without noise; range is the distance
 * along the ray (0 for open water), depth the z-depth. */
int st_sim_render(const st_sim_config *cfg, const st_scene *scene, const st_sim_camera *cam, float *clean,
                  float *linear, float *depth, float *range);

/* Builds the scene of cfg (reef/flat/mesh). */
int st_sim_scene_create(const st_sim_config *cfg, st_scene **out);

/* Simulates the whole workspace into out_dir (replaced atomically). */
int st_sim_run(const st_sim_config *cfg, const char *out_dir);

/* Runs COLMAP feature_extractor / exhaustive_matcher / mapper on
 * workspace/images into workspace/sparse (database workspace/database.db,
 * log workspace/colmap.log).  focal_factor = focal / max(width, height) is
 * passed as ImageReader.default_focal_length_factor (what EXIF would give;
 * <= 0: COLMAP's 1.2).  known_pinhole (fx, fy, cx, cy) or NULL: when given,
 * the camera starts from those values with k = 0 and bundle adjustment keeps
 * them fixed.  Errors quote the failing step and the log's last line. */
int st_sim_run_colmap(const char *workspace, const char *colmap_bin, int single_camera, double focal_factor,
                      const double *known_pinhole, int num_threads, int verbose);

#ifdef __cplusplus
}
#endif
#endif
