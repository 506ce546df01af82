/* A COLMAP sparse reconstruction (cameras, images, points3D) in memory, and
 * its .bin/.txt readers and writers.
 *
 * Records keep the order in which they were read (COLMAP's own output order
 * comes from a hash map and carries no meaning), so BIN -> BIN reproduces a
 * COLMAP-written model byte for byte.  The struct is plain data: tools index
 * the arrays directly; st_model_find_* look ids up. */
#ifndef ST_MODEL_H
#define ST_MODEL_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "colmap_ext/st_camera.h"

#ifdef __cplusplus
extern "C" {
#endif

#define ST_INVALID_POINT3D_ID UINT64_MAX

typedef struct {
  uint32_t image_id;
  double qvec[4];        /* world-to-camera rotation, w x y z (Hamilton) */
  double tvec[3];        /* world-to-camera translation */
  uint32_t camera_id;
  char *name;            /* owned, NUL-terminated */
  uint64_t num_points2D;
  double *xy;            /* 2 * num_points2D, owned */
  uint64_t *point3D_ids; /* num_points2D, ST_INVALID_POINT3D_ID if none, owned */
} st_image_rec;

typedef struct {
  uint64_t point3D_id;
  double xyz[3];
  uint8_t rgb[3];
  double error;
  uint64_t track_length;
  uint32_t *track;       /* 2 * track_length: (image_id, point2D_idx) pairs, owned */
} st_point3d;

typedef struct {
  size_t num_cameras, num_images, num_points;
  st_camera *cameras;
  st_image_rec *images;
  st_point3d *points;
} st_model;

typedef enum { ST_MODEL_AUTO = 0, ST_MODEL_BIN = 1, ST_MODEL_TXT = 2 } st_model_format;

/* Reads DIR/{cameras,images,points3D}.{bin,txt}.  AUTO prefers .bin when all
 * three exist, else .txt.  On error *out is untouched and the message names
 * the file, the record and what is wrong. */
int st_model_read(st_model *out, const char *dir, st_model_format fmt);
/* Writes the three files atomically into DIR (created if missing). */
int st_model_write(const st_model *m, const char *dir, st_model_format fmt);
void st_model_free(st_model *m);
int st_model_copy(st_model *dst, const st_model *src);
/* Consistency: quaternions finite and unit (to 1e-6 after COLMAP's own
 * normalisation), camera ids resolve, track references in range. */
int st_model_validate(const st_model *m, const char *what);

const st_camera *st_model_find_camera(const st_model *m, uint32_t camera_id);
const st_image_rec *st_model_find_image(const st_model *m, uint32_t image_id);
/* Index into m->images of the image named `name`, -1 if absent. */
int64_t st_model_find_image_by_name(const st_model *m, const char *name);

/* Pose helpers: R (row-major 3x3) from a unit quaternion, the camera centre
 * C = -R^T t, and world->camera / camera->world transforms. */
void st_quat_to_rotmat(const double q[4], double R[9]);
void st_rotmat_to_quat(const double R[9], double q[4]);
void st_image_center(const st_image_rec *im, double c[3]);
void st_image_world_to_cam(const st_image_rec *im, const double xw[3], double xc[3]);

/* Marks (sets to 1) the pixels of a w x h mask within `radius` pixels
 * (Chebyshev) of a keypoint of `im` that has a 3D point, i.e. where COLMAP's
 * sparse points give this view a depth; COLMAP puts pixel centres at +0.5,
 * so keypoint (x, y) lies in pixel (floor x, floor y).  Keypoints that are
 * not finite are skipped.  Returns the number of keypoints used. */
size_t st_image_observed_mask(const st_image_rec *im, int w, int h, int radius, uint8_t *mask);


/* ---- Additions (engineer A): flags, per-file parsers and writers. ---- */

/* Quaternion handling.  Default (flags 0): a quaternion whose norm is within
 * 1e-12 of 1 is kept bit for bit, others are normalised exactly as COLMAP
 * does, so BIN -> BIN is lossless and rewriting is idempotent.
 * ST_MODEL_QVEC_COLMAP: normalise every quaternion on read AND on write, as
 * COLMAP 3.8 does (q / |q| with Eigen's summation order); with it every record
 * equals the one `colmap model_converter` writes, bit for bit.  COLMAP's
 * double normalisation is not idempotent: it changes ~2% of the quaternions of
 * a COLMAP-written model by one ulp on each rewrite. */
#define ST_MODEL_QVEC_COLMAP 1u

/* A quaternion whose norm is outside [1 - 0.1, 1 + 0.1] is rejected as
 * corrupt on read; st_model_validate requires |norm - 1| <= 1e-6. */
#define ST_MODEL_QNORM_READ_TOL 0.1
#define ST_MODEL_QNORM_VALID_TOL 1e-6

typedef enum { ST_MODEL_CAMERAS = 0, ST_MODEL_IMAGES = 1, ST_MODEL_POINTS3D = 2 } st_model_part;

int st_model_read_ex(st_model *out, const char *dir, st_model_format fmt, unsigned flags);
int st_model_write_ex(const st_model *m, const char *dir, st_model_format fmt, unsigned flags);

/* In-memory parsers of one file (fmt BIN or TXT; `what` names it in
 * messages).  Each checks its own records (sizes, finiteness, quaternion norm,
 * duplicate ids, unknown camera models) but not references to the other two
 * files; st_model_check_refs does that.  On error *out is NULL and *n 0. */
int st_model_parse_cameras(const uint8_t *buf, size_t len, st_model_format fmt, const char *what, st_camera **out,
                           size_t *n);
int st_model_parse_images(const uint8_t *buf, size_t len, st_model_format fmt, const char *what, unsigned flags,
                          st_image_rec **out, size_t *n);
int st_model_parse_points3D(const uint8_t *buf, size_t len, st_model_format fmt, const char *what,
                            st_point3d **out, size_t *n);
/* Cross-file consistency: unique ids, image -> camera, image observation ->
 * point3D, and every track element (image_id, point2D_idx) names an existing
 * image and point2D whose point3D_id is that point (observations and tracks
 * are the same set). */
int st_model_check_refs(const st_model *m, const char *cameras_what, const char *images_what,
                        const char *points_what);
/* Writes one file to fp in COLMAP 3.8's layout (TXT: its exact formatting,
 * header comments included). */
int st_model_write_part(FILE *fp, const st_model *m, st_model_part part, st_model_format fmt, unsigned flags);
void st_model_free_images(st_image_rec *images, size_t n);
void st_model_free_points(st_point3d *points, size_t n);
/* COLMAP's NormalizeQuaternion: q / |q| with |q|^2 summed as Eigen's SSE2
 * reduction does, (w^2 + y^2) + (x^2 + z^2); (1,0,0,0) for a zero q. */
void st_quat_normalize_colmap(const double q[4], double out[4]);
/* Inverse of st_image_world_to_cam: xw = R^T (xc - t). */
void st_image_cam_to_world(const st_image_rec *im, const double xc[3], double xw[3]);
/* st_model_read/_write without flags are the _ex versions with flags 0;
 * st_model_write with ST_MODEL_AUTO writes BIN. */

#ifdef __cplusplus
}
#endif
#endif
