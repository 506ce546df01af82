/* Undistortion of a COLMAP camera to a PINHOLE camera, and image resampling.
 *
 * Camera rule: exactly COLMAP 3.8's image_undistorter (UndistortCamera), so
 * the cameras equal what `colmap image_undistorter` writes (checked against
 * the binary in tests/test_undistort.c).  The PINHOLE camera keeps the focal
 * lengths fx, fy; SIMPLE_PINHOLE/PINHOLE inputs pass through unchanged.  For
 * the others the border pixel centres of the distorted image ((0.5, y+0.5),
 * (w-0.5, y+0.5), (x+0.5, 0.5), (x+0.5, h-0.5)) are unprojected and
 * projected with (fx, fy, cx, cy) and no distortion, giving per border the
 * innermost and outermost undistorted coordinate.  The per-axis shrink ratio
 * is, e.g. for x, max(cx / (cx - left_inner), (w - 0.5 - cx) / (right_inner
 * - cx)) for no blank pixels (blank_pixels = 0, the default: every
 * undistorted pixel has a source, some source pixels are cropped) and the
 * min over the outermost values for blank_pixels = 1 (every source pixel
 * kept, blank borders); values between interpolate.  scale = 1 / ratio is
 * clamped to [min_scale, max_scale], new size = max(1, floor(scale * size))
 * and the principal point is scaled by new size / old size.  Border pixels
 * whose rays do not reach the image plane (fisheye beyond 90 deg) count as
 * infinitely far out, so they never limit the blank-free crop (COLMAP
 * itself has no such case).
 *
 * Maps are computed in C with st_camera_project/unproject; the resampling is
 * cv::remap (bilinear, zero outside the source; OpenCV quantises the
 * sample positions to 1/32 px) in st_undistort_cv.cpp. */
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
