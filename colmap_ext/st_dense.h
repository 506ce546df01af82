/* COLMAP dense workspaces: depth/normal maps in COLMAP's array format and the
 * workspace layout that `colmap stereo_fusion`, `poisson_mesher` and
 * `delaunay_mesher` read unchanged:
 *
 *   D/images/NAME                      undistorted images (pinhole)
 *   D/sparse/{cameras,images,points3D}.bin   pinhole cameras
 *   D/stereo/depth_maps/NAME.{geometric,photometric}.bin
 *   D/stereo/normal_maps/NAME.{geometric,photometric}.bin
 *   D/stereo/patch-match.cfg, D/stereo/fusion.cfg
 *
 * Array format (COLMAP src/mvs/mat.h): the text header "W&H&C&" followed by
 * W*H*C little-endian float32, channel-planar, row-major within a channel.
 * Depth is z along the optical axis in model units, 0 = no depth; normals are
 * unit vectors in the camera frame facing the camera. */
#ifndef ST_DENSE_H
#define ST_DENSE_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_model.h"

#ifdef __cplusplus
extern "C" {
#endif

/* data is channel-planar: data[c * w * h + y * w + x].  Written atomically. */
int st_dense_write_array(const char *path, int64_t width, int64_t height, int channels, const float *data);
/* Reads an array written by COLMAP or by st_dense_write_array; *data is
 * malloc'ed.  Rejects malformed headers and sizes that do not match the file. */
int st_dense_read_array(const char *path, float **data, int64_t *width, int64_t *height, int *channels);
/* Same, from memory (for the fuzzer). */
int st_dense_parse_array(const uint8_t *buf, size_t len, const char *what, float **data, int64_t *width,
                         int64_t *height, int *channels);

typedef struct st_dense_writer st_dense_writer;

/* Starts a workspace at out_dir (built under a temporary name, renamed on
 * commit).  `model` must hold only PINHOLE or SIMPLE_PINHOLE cameras (undistort
 * first, colmap_ext/st_undistort.h); it is written to sparse/ as BIN. */
int st_dense_begin(st_dense_writer **out, const char *out_dir, const st_model *model);
/* Path inside the temporary workspace where the caller writes the
 * undistorted image of model image `index` (D/images/NAME). */
int st_dense_image_path(const st_dense_writer *w, size_t index, char *path, size_t cap);
/* Writes depth [h*w] and normals [3][h*w] (camera frame) of model image
 * `index` as both .geometric.bin and .photometric.bin.  normals may be NULL
 * (then they are derived from the depth map by central differences). */
int st_dense_add_maps(st_dense_writer *w, size_t index, const float *depth, const float *normals);
/* Writes patch-match.cfg and fusion.cfg for the images added, and renames the
 * workspace into place.  Frees w. */
int st_dense_commit(st_dense_writer *w);
void st_dense_abort(st_dense_writer *w);

/* Normals (camera frame, facing the camera) from a z-depth map by central
 * differences of the back-projected points; 0 where depth is missing. */
int st_dense_normals_from_depth(const st_camera *cam, const float *depth, float *normals);

#ifdef __cplusplus
}
#endif
#endif
