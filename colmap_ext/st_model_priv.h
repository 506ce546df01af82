/* Internals shared by st_model.c, st_model_bin.c and st_model_txt.c. */
#ifndef ST_MODEL_PRIV_H
#define ST_MODEL_PRIV_H

#include "colmap_ext/st_model.h"

/* Open-addressing id -> index map (ids are arbitrary 64-bit values). */
typedef struct {
  uint64_t *keys;
  size_t *vals; /* SIZE_MAX marks an empty slot */
  size_t mask;
} st_model__idmap;

int st_model__idmap_init(st_model__idmap *m, size_t n);
/* Inserts key -> val; returns the index already stored for key, or SIZE_MAX
 * if it was new. */
size_t st_model__idmap_put(st_model__idmap *m, uint64_t key, size_t val);
size_t st_model__idmap_get(const st_model__idmap *m, uint64_t key);
void st_model__idmap_free(st_model__idmap *m);

/* Per-record checks shared by the parsers and st_model_validate. */
int st_model__check_camera(const st_camera *c, const char *what, size_t rec);
int st_model__check_image(const st_image_rec *im, const char *what, size_t rec, double qtol);
int st_model__check_point(const st_point3d *p, const char *what, size_t rec);
/* Reader's quaternion policy (see ST_MODEL_QVEC_COLMAP): range check, then
 * normalisation in place. */
int st_model__qvec_in(double q[4], unsigned flags, const char *what, size_t rec, uint32_t image_id);
void st_model__qvec_out(const double q[4], unsigned flags, double out[4]);
/* Duplicate-id checks of one file's records. */
int st_model__dup_cameras(const st_camera *c, size_t n, const char *what);
int st_model__dup_images(const st_image_rec *im, size_t n, const char *what);
int st_model__dup_points(const st_point3d *p, size_t n, const char *what);

/* Mean observations per image / mean track length, as COLMAP's headers. */
double st_model__mean_obs(const st_model *m);
double st_model__mean_track(const st_model *m);

int st_model__parse_cameras_bin(const uint8_t *buf, size_t len, const char *what, st_camera **out, size_t *n);
int st_model__parse_images_bin(const uint8_t *buf, size_t len, const char *what, unsigned flags,
                               st_image_rec **out, size_t *n);
int st_model__parse_points_bin(const uint8_t *buf, size_t len, const char *what, st_point3d **out, size_t *n);
int st_model__parse_cameras_txt(const uint8_t *buf, size_t len, const char *what, st_camera **out, size_t *n);
int st_model__parse_images_txt(const uint8_t *buf, size_t len, const char *what, unsigned flags,
                               st_image_rec **out, size_t *n);
int st_model__parse_points_txt(const uint8_t *buf, size_t len, const char *what, st_point3d **out, size_t *n);
int st_model__write_bin(FILE *fp, const st_model *m, st_model_part part, unsigned flags);
int st_model__write_txt(FILE *fp, const st_model *m, st_model_part part, unsigned flags);

#endif
