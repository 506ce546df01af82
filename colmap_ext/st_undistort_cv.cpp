// OpenCV adapter: cv::remap for st_undistort_image and OpenCV's projections
// for cross-checking our camera models.  C interface in st_undistort.h.
#include <cmath>
#include <exception>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

extern "C" {
#include "colmap_ext/st_undistort.h"
#include "core/st_error.h"
}

extern "C" int st_undistort_image(const st_camera *src, const st_camera *dst, const float *img, int channels,
                                  float *out) {
  if (channels < 1 || channels > 512 || !img || !out)
    return st_error_set(ST_ERR_ARG, "undistort image: %d channels or null buffer", channels);
  const int sw = (int)src->width, sh = (int)src->height, dw = (int)dst->width, dh = (int)dst->height;
  std::vector<float> mu, mv;
  try {
    mu.resize((size_t)dw * dh), mv.resize((size_t)dw * dh);
  } catch (const std::exception &) {
    return st_error_set(ST_ERR_NOMEM, "undistort image: %dx%d maps", dw, dh);
  }
  int rc = st_undistort_maps(src, dst, mu.data(), mv.data());
  if (rc) return rc;
  // COLMAP puts the top-left pixel centre at (0.5, 0.5), cv::remap at (0, 0);
  // rays that do not project get a position far outside so BORDER_CONSTANT
  // yields 0 (remap does not promise anything for NaN coordinates).
  for (size_t i = 0; i < mu.size(); i++) {
    if (std::isfinite(mu[i]) && std::isfinite(mv[i])) {
      mu[i] -= 0.5f, mv[i] -= 0.5f;
    } else {
      mu[i] = -1e6f, mv[i] = -1e6f;
    }
  }
  try {
    cv::Mat mx(dh, dw, CV_32FC1, mu.data()), my(dh, dw, CV_32FC1, mv.data());
    // cv::remap takes up to 4 channels; wider images go through in groups.
    for (int c0 = 0; c0 < channels; c0 += 4) {
      const int nc = std::min(4, channels - c0);
      cv::Mat s(sh, sw, CV_32FC(nc)), d;
      if (nc == channels) {
        s = cv::Mat(sh, sw, CV_32FC(nc), const_cast<float *>(img));
      } else {
        for (int j = 0; j < sh; j++) {
          float *row = s.ptr<float>(j);
          for (int i = 0; i < sw; i++)
            for (int c = 0; c < nc; c++) row[i * nc + c] = img[((size_t)j * sw + i) * channels + c0 + c];
        }
      }
      cv::remap(s, d, mx, my, cv::INTER_LINEAR, cv::BORDER_CONSTANT, cv::Scalar::all(0));
      for (int j = 0; j < dh; j++) {
        const float *row = d.ptr<float>(j);
        for (int i = 0; i < dw; i++)
          for (int c = 0; c < nc; c++) out[((size_t)j * dw + i) * channels + c0 + c] = row[i * nc + c];
      }
    }
  } catch (const cv::Exception &e) {
    return st_error_set(ST_ERR_EXTERNAL, "undistort image: OpenCV: %s", e.what());
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_NOMEM, "undistort image: %s", e.what());
  }
  return ST_OK;
}

extern "C" int st_cv_project_points(const st_camera *cam, size_t n, const double *xyz, double *uv) {
  const int m = cam->model_id;
  if (m != ST_CAM_OPENCV && m != ST_CAM_FULL_OPENCV && m != ST_CAM_OPENCV_FISHEYE)
    return st_error_set(ST_ERR_ARG, "cv projection: model %s has no OpenCV counterpart",
                        st_camera_model_name(m) ? st_camera_model_name(m) : "?");
  const double *p = cam->params;
  try {
    cv::Mat K = (cv::Mat_<double>(3, 3) << p[0], 0, p[2], 0, p[1], p[3], 0, 0, 1);
    std::vector<cv::Point3d> obj(n);
    for (size_t i = 0; i < n; i++) obj[i] = cv::Point3d(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]);
    std::vector<cv::Point2d> img;
    cv::Mat rvec = cv::Mat::zeros(3, 1, CV_64F), tvec = cv::Mat::zeros(3, 1, CV_64F);
    if (m == ST_CAM_OPENCV_FISHEYE) {
      cv::Mat D = (cv::Mat_<double>(4, 1) << p[4], p[5], p[6], p[7]);
      cv::fisheye::projectPoints(obj, img, rvec, tvec, K, D);
    } else {
      // OpenCV's order k1 k2 p1 p2 k3 k4 k5 k6 is COLMAP's FULL_OPENCV order.
      cv::Mat D = cv::Mat::zeros(8, 1, CV_64F);
      const int nd = m == ST_CAM_OPENCV ? 4 : 8;
      for (int i = 0; i < nd; i++) D.at<double>(i) = p[4 + i];
      cv::projectPoints(obj, rvec, tvec, K, D, img);
    }
    for (size_t i = 0; i < n; i++) uv[2 * i] = img[i].x, uv[2 * i + 1] = img[i].y;
  } catch (const cv::Exception &e) {
    return st_error_set(ST_ERR_EXTERNAL, "cv projection: OpenCV: %s", e.what());
  }
  return ST_OK;
}
