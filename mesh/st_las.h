/* LAS 1.4 point clouds (ASPRS), point data record format 7: XYZ as scaled
 * int32, intensity, RGB 16-bit.  For GIS tools; coordinates are doubles so
 * georeferenced offsets (UTM eastings of 10^5-10^6 m) keep millimetres. */
#ifndef ST_LAS_H
#define ST_LAS_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  size_t num_points;
  double *xyz;        /* 3 * num_points */
  uint16_t *rgb;      /* 3 * num_points, 0..65535; NULL writes black */
  uint16_t *intensity;/* num_points (e.g. confidence * 65535); NULL writes 0 */
  uint8_t *classification; /* num_points; NULL writes 1 ("unclassified") */
} st_las_points;

/* Writes atomically.  The coordinate scale is the finest power of ten for
 * which the extent fits in int32 (1e-3 for UTM coordinates of 10^6 m, 1e-8
 * for a 10 m scene), so every point round trips to half a scale step; the
 * header bounds are exact. */
int st_las_write(const char *path, const st_las_points *pts, const char *generating_software);
/* Reads a file written by st_las_write or any LAS 1.2-1.4 file with point
 * format 2, 3, 7 or 8 (the ones with RGB) into malloc'ed arrays. */
int st_las_read(const char *path, st_las_points *out, double scale[3], double offset[3]);
int st_las_parse(const uint8_t *buf, size_t len, const char *what, st_las_points *out, double scale[3],
                 double offset[3]);
void st_las_points_free(st_las_points *p);

#ifdef __cplusplus
}
#endif
#endif
