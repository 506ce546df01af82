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

#ifdef __cplusplus
}
#endif
#endif
