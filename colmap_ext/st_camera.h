/* COLMAP 3.8 camera models: parameters, projection and unprojection.
 *
 * Model ids and parameter orders are COLMAP's (src/base/camera_models.h):
 *   0 SIMPLE_PINHOLE f,cx,cy          1 PINHOLE fx,fy,cx,cy
 *   2 SIMPLE_RADIAL f,cx,cy,k         3 RADIAL f,cx,cy,k1,k2
 *   4 OPENCV fx,fy,cx,cy,k1,k2,p1,p2  5 OPENCV_FISHEYE fx,fy,cx,cy,k1,k2,k3,k4
 *   6 FULL_OPENCV fx,fy,cx,cy,k1,k2,p1,p2,k3,k4,k5,k6
 *   7 FOV fx,fy,cx,cy,omega           8 SIMPLE_RADIAL_FISHEYE f,cx,cy,k
 *   9 RADIAL_FISHEYE f,cx,cy,k1,k2    10 THIN_PRISM_FISHEYE fx,fy,cx,cy,k1,k2,p1,p2,k3,k4,sx1,sy1
 * Pixel convention is COLMAP's: the centre of the top-left pixel is (0.5, 0.5).
 * The camera looks down +z, x right, y down. */
#ifndef ST_CAMERA_H
#define ST_CAMERA_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define ST_CAMERA_MAX_PARAMS 12

typedef enum {
  ST_CAM_SIMPLE_PINHOLE = 0,
  ST_CAM_PINHOLE = 1,
  ST_CAM_SIMPLE_RADIAL = 2,
  ST_CAM_RADIAL = 3,
  ST_CAM_OPENCV = 4,
  ST_CAM_OPENCV_FISHEYE = 5,
  ST_CAM_FULL_OPENCV = 6,
  ST_CAM_FOV = 7,
  ST_CAM_SIMPLE_RADIAL_FISHEYE = 8,
  ST_CAM_RADIAL_FISHEYE = 9,
  ST_CAM_THIN_PRISM_FISHEYE = 10,
  ST_CAM_NUM_MODELS = 11
} st_camera_model;

typedef struct {
  uint32_t camera_id;
  int32_t model_id;   /* st_camera_model */
  uint64_t width, height;
  double params[ST_CAMERA_MAX_PARAMS];
} st_camera;

/* Number of parameters of a model, -1 for an unknown id. */
int st_camera_model_num_params(int model_id);
/* "SIMPLE_RADIAL" etc.; NULL for an unknown id. */
const char *st_camera_model_name(int model_id);
/* Id for a name, -1 if unknown. */
int st_camera_model_from_name(const char *name);
/* Checks id, size and finiteness; message names `what` (e.g. the file). */
int st_camera_validate(const st_camera *cam, const char *what);

/* Camera-frame point -> pixel.  Returns ST_ERR_RANGE for points that do not
 * project (behind a perspective camera). */
int st_camera_project(const st_camera *cam, const double xc[3], double uv[2]);
/* Pixel -> unit ray direction in the camera frame (z > 0 for perspective
 * models; fisheye models may return z <= 0 beyond 90 degrees).  Distortion is
 * inverted iteratively to ~1e-12 in normalised coordinates. */
int st_camera_unproject(const st_camera *cam, const double uv[2], double dir[3]);
/* Batch float variant for ray generation: n pixels (u[i], v[i]) -> unit
 * directions (dx[i], dy[i], dz[i]) in the camera frame. */
void st_camera_unproject_batch(const st_camera *cam, size_t n, const float *u, const float *v, float *dx, float *dy,
                               float *dz);
/* Focal length in pixels averaged over x and y (for pixel-footprint radii). */
double st_camera_mean_focal(const st_camera *cam);

/* Additions (engineer B). */
/* fx, fy, cx, cy of any model (single-focal models give fx == fy). */
void st_camera_intrinsics(const st_camera *cam, double *fx, double *fy, double *cx, double *cy);
/* 1 for the models whose radial mapping is in the angle theta off the axis
 * (OPENCV_FISHEYE, SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE, THIN_PRISM_FISHEYE):
 * these project and unproject rays beyond 90 degrees; 0 otherwise. */
int st_camera_model_is_fisheye(int model_id);
/* Normalised (distorted) image coordinates -> pixel and back, the two halves
 * of project/unproject (x = (u - cx) / fx as in COLMAP's ImageToWorld). */
void st_camera_pixel_to_normalized(const st_camera *cam, const double uv[2], double xy[2]);
void st_camera_normalized_to_pixel(const st_camera *cam, const double xy[2], double uv[2]);
/* The batch unprojection writes NaN directions for pixels whose distortion
 * cannot be inverted (outside the model's valid region). */

#ifdef __cplusplus
}
#endif
#endif
