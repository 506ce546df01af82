/* Undistortion of a COLMAP camera to a PINHOLE camera, and image resampling.
 *
 * Camera rule (COLMAP's image_undistorter, UndistortCamera): the PINHOLE
 * camera keeps the focal lengths fx, fy of the distorted camera; the image
 * size is scaled per axis and the principal point scaled with it.  The four
 * borders of the distorted image are sampled at every pixel, unprojected with
 * the distorted model and projected with (fx, fy, cx, cy) and no distortion.
 * With blank_pixels = 0 the new image border is put at the innermost of these
 * curves on each axis, so every undistorted pixel has a source pixel (no
 * blank borders, some pixels of the source cropped); blank_pixels = 1 puts it
 * at the outermost, keeping every source pixel at the price of blank
 * borders; values between interpolate the scale as COLMAP does.  Scales are
 * clamped to [min_scale, max_scale].  Border pixels whose rays do not reach
 * the image plane (fisheye beyond 90 deg) count as infinitely far out, so
 * they never limit the blank-free crop.  A PINHOLE input gives itself.
 *
 * Maps are computed in C with st_camera_project/unproject; the resampling is
 * cv::remap (bilinear, zero outside the source) in st_undistort_cv.cpp. */
#ifndef ST_UNDISTORT_H
#define ST_UNDISTORT_H

#include <stddef.h>

#include "colmap_ext/st_camera.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  double blank_pixels; /* 0: no blank borders (COLMAP's default), 1: keep all source pixels */
  double min_scale;    /* 0.2 in COLMAP */
  double max_scale;    /* 2.0 in COLMAP */
} st_undistort_opts;

void st_undistort_opts_default(st_undistort_opts *o);

/* The PINHOLE camera for `cam` (same camera_id).  opts NULL: defaults. */
int st_undistort_camera(const st_camera *cam, const st_undistort_opts *opts, st_camera *out);

/* For every pixel (i, j) of `dst` (row-major, dst->width * dst->height), the
 * position in `src` pixel coordinates of COLMAP's convention (centre of the
 * top-left pixel at 0.5, 0.5) of the same ray; NaN where the ray does not
 * project into src's model.  The two cameras share the camera frame. */
int st_undistort_maps(const st_camera *src, const st_camera *dst, float *map_u, float *map_v);

/* Resamples an interleaved float image (src->width * src->height * channels)
 * seen by `src` into `dst` (dst->width * dst->height * channels): bilinear,
 * 0 where the source has no pixel.  Any channel count >= 1. */
int st_undistort_image(const st_camera *src, const st_camera *dst, const float *img, int channels, float *out);

/* Verification helpers (used by the tests): OpenCV's own projection of n
 * camera-frame points (xyz, 3n) with the OPENCV / FULL_OPENCV model
 * (cv::projectPoints) or OPENCV_FISHEYE (cv::fisheye::projectPoints) for the
 * parameters of `cam`; uv is 2n, COLMAP pixel convention (OpenCV's u =
 * fx x + cx is the same formula).  ST_ERR_ARG for other models. */
int st_cv_project_points(const st_camera *cam, size_t n, const double *xyz, double *uv);

#ifdef __cplusplus
}
#endif
#endif
