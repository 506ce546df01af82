/* COLMAP 3.8 camera models.
 *
 * The distortion functions are COLMAP's (src/base/camera_models.h) written
 * out in closed form; the only deliberate departures are numerical:
 *  - unprojection solves distort(p) = target by damped Newton with an
 *    analytic Jacobian down to ~1e-14 in normalised coordinates (COLMAP's
 *    IterativeUndistortion stops at 1e-10 with a numeric Jacobian);
 *  - fisheye models work with the angle theta = atan2(rho, z) instead of
 *    atan(x/z), which is the same for z > 0 and stays defined beyond 90 deg;
 *  - FOV uses its exact closed forms everywhere; COLMAP switches to Taylor
 *    series for omega^2 < 1e-4 or r^2 < 1e-4, which agree to O(1e-8)
 *    relative, but would break the exact round trip. */
#include "colmap_ext/st_camera.h"

#include <math.h>
#include <string.h>

#include "core/st_error.h"

static const struct {
  const char *name;
  int num_params;
} k_models[ST_CAM_NUM_MODELS] = {
    {"SIMPLE_PINHOLE", 3}, {"PINHOLE", 4},         {"SIMPLE_RADIAL", 4},         {"RADIAL", 5},
    {"OPENCV", 8},         {"OPENCV_FISHEYE", 8},  {"FULL_OPENCV", 12},          {"FOV", 5},
    {"SIMPLE_RADIAL_FISHEYE", 4}, {"RADIAL_FISHEYE", 5}, {"THIN_PRISM_FISHEYE", 12},
};

int st_camera_model_num_params(int model_id) {
  if (model_id < 0 || model_id >= ST_CAM_NUM_MODELS) return -1;
  return k_models[model_id].num_params;
}

const char *st_camera_model_name(int model_id) {
  if (model_id < 0 || model_id >= ST_CAM_NUM_MODELS) return NULL;
  return k_models[model_id].name;
}

int st_camera_model_from_name(const char *name) {
  if (!name) return -1;
  for (int i = 0; i < ST_CAM_NUM_MODELS; i++)
    if (strcmp(name, k_models[i].name) == 0) return i;
  return -1;
}

static int single_focal(int m) {
  return m == ST_CAM_SIMPLE_PINHOLE || m == ST_CAM_SIMPLE_RADIAL || m == ST_CAM_RADIAL ||
         m == ST_CAM_SIMPLE_RADIAL_FISHEYE || m == ST_CAM_RADIAL_FISHEYE;
}

int st_camera_model_is_fisheye(int m) {
  return m == ST_CAM_OPENCV_FISHEYE || m == ST_CAM_SIMPLE_RADIAL_FISHEYE || m == ST_CAM_RADIAL_FISHEYE ||
         m == ST_CAM_THIN_PRISM_FISHEYE;
}

void st_camera_intrinsics(const st_camera *cam, double *fx, double *fy, double *cx, double *cy) {
  const double *p = cam->params;
  if (single_focal(cam->model_id)) {
    *fx = p[0], *fy = p[0], *cx = p[1], *cy = p[2];
  } else {
    *fx = p[0], *fy = p[1], *cx = p[2], *cy = p[3];
  }
}

/* Index of the first distortion parameter. */
static int extra_index(int m) { return single_focal(m) ? 3 : 4; }

double st_camera_mean_focal(const st_camera *cam) {
  double fx, fy, cx, cy;
  st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
  return 0.5 * (fx + fy);
}

int st_camera_validate(const st_camera *cam, const char *what) {
  if (!what) what = "camera";
  if (!cam) return st_error_set(ST_ERR_ARG, "%s: null camera", what);
  int np = st_camera_model_num_params(cam->model_id);
  if (np < 0) return st_error_set(ST_ERR_FORMAT, "%s: camera %u: unknown model id %d", what, cam->camera_id, cam->model_id);
  const char *mn = st_camera_model_name(cam->model_id);
  if (cam->width == 0 || cam->height == 0 || cam->width > 1000000 || cam->height > 1000000)
    return st_error_set(ST_ERR_RANGE, "%s: camera %u (%s): image size %llux%llu out of range (1..1000000)", what,
                        cam->camera_id, mn, (unsigned long long)cam->width, (unsigned long long)cam->height);
  for (int i = 0; i < np; i++)
    if (!isfinite(cam->params[i]))
      return st_error_set(ST_ERR_RANGE, "%s: camera %u (%s): parameter %d is not finite", what, cam->camera_id, mn, i);
  double fx, fy, cx, cy;
  st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
  if (!(fx > 0) || !(fy > 0))
    return st_error_set(ST_ERR_RANGE, "%s: camera %u (%s): focal length (%g, %g) must be positive", what,
                        cam->camera_id, mn, fx, fy);
  return ST_OK;
}

void st_camera_pixel_to_normalized(const st_camera *cam, const double uv[2], double xy[2]) {
  double fx, fy, cx, cy;
  st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
  xy[0] = (uv[0] - cx) / fx;
  xy[1] = (uv[1] - cy) / fy;
}

void st_camera_normalized_to_pixel(const st_camera *cam, const double xy[2], double uv[2]) {
  double fx, fy, cx, cy;
  st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
  uv[0] = fx * xy[0] + cx;
  uv[1] = fy * xy[1] + cy;
}

/* ---- planar distortion (undistorted normalised -> distorted) ----------- */

/* SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV and THIN_PRISM_FISHEYE (after
 * its equidistant step) share the form
 *   d = p (1 + R(r2)) + tangential(p1, p2) + prism(sx1, sy1) * r2
 * with R polynomial (or rational for FULL_OPENCV), so one function gives the
 * value and the analytic Jacobian, using dR/dr2 and dr2/du = 2u. */
typedef struct {
  int rational;
  double k[6]; /* polynomial: R = k0 r2 + k1 r4 + k2 r6 + k3 r8; rational: (1+k0 r2+k1 r4+k2 r6)/(1+k3 r2+k4 r4+k5 r6) - 1 */
  double p1, p2, sx, sy;
} planar_coef;

static int planar_coef_of(const st_camera *cam, planar_coef *c) {
  const double *e = cam->params + extra_index(cam->model_id);
  memset(c, 0, sizeof *c);
  switch (cam->model_id) {
    case ST_CAM_SIMPLE_RADIAL: c->k[0] = e[0]; return 1;
    case ST_CAM_RADIAL: c->k[0] = e[0], c->k[1] = e[1]; return 1;
    case ST_CAM_OPENCV: c->k[0] = e[0], c->k[1] = e[1], c->p1 = e[2], c->p2 = e[3]; return 1;
    case ST_CAM_FULL_OPENCV:
      c->rational = 1;
      c->k[0] = e[0], c->k[1] = e[1], c->p1 = e[2], c->p2 = e[3];
      c->k[2] = e[4], c->k[3] = e[5], c->k[4] = e[6], c->k[5] = e[7];
      return 1;
    case ST_CAM_THIN_PRISM_FISHEYE:
      c->k[0] = e[0], c->k[1] = e[1], c->p1 = e[2], c->p2 = e[3];
      c->k[2] = e[4], c->k[3] = e[5], c->sx = e[6], c->sy = e[7];
      return 1;
    default: return 0;
  }
}

static void planar_distort(const planar_coef *c, double u, double v, double d[2], double J[4]) {
  const double u2 = u * u, v2 = v * v, uv = u * v, r2 = u2 + v2;
  double R, dR;
  if (c->rational) {
    const double n = 1 + r2 * (c->k[0] + r2 * (c->k[1] + r2 * c->k[2]));
    const double dn = c->k[0] + r2 * (2 * c->k[1] + r2 * 3 * c->k[2]);
    const double q = 1 + r2 * (c->k[3] + r2 * (c->k[4] + r2 * c->k[5]));
    const double dq = c->k[3] + r2 * (2 * c->k[4] + r2 * 3 * c->k[5]);
    R = n / q - 1;
    dR = (dn * q - n * dq) / (q * q);
  } else {
    R = r2 * (c->k[0] + r2 * (c->k[1] + r2 * (c->k[2] + r2 * c->k[3])));
    dR = c->k[0] + r2 * (2 * c->k[1] + r2 * (3 * c->k[2] + r2 * 4 * c->k[3]));
  }
  d[0] = u + u * R + 2 * c->p1 * uv + c->p2 * (r2 + 2 * u2) + c->sx * r2;
  d[1] = v + v * R + 2 * c->p2 * uv + c->p1 * (r2 + 2 * v2) + c->sy * r2;
  if (J) {
    J[0] = 1 + R + 2 * u2 * dR + 2 * c->p1 * v + 6 * c->p2 * u + 2 * c->sx * u;
    J[1] = 2 * uv * dR + 2 * c->p1 * u + 2 * c->p2 * v + 2 * c->sx * v;
    J[2] = 2 * uv * dR + 2 * c->p2 * v + 2 * c->p1 * u + 2 * c->sy * u;
    J[3] = 1 + R + 2 * v2 * dR + 2 * c->p2 * u + 6 * c->p1 * v + 2 * c->sy * v;
  }
}

/* Solves planar_distort(p) = t.  Newton from p = t with step halving when
 * the residual grows, so mild folds near the border do not send it off. */
static int planar_undistort(const planar_coef *c, const double t[2], double p[2], double tol) {
  double x = t[0], y = t[1], d[2], J[4];
  planar_distort(c, x, y, d, J);
  double rx = d[0] - t[0], ry = d[1] - t[1], res = rx * rx + ry * ry;
  const double scale = 1 + fabs(t[0]) + fabs(t[1]);
  for (int it = 0; it < 100; it++) {
    if (res <= tol * tol * scale * scale) break;
    const double det = J[0] * J[3] - J[1] * J[2];
    if (!(fabs(det) > 1e-300)) return ST_ERR_RANGE;
    double sx = (J[3] * rx - J[1] * ry) / det, sy = (-J[2] * rx + J[0] * ry) / det;
    double lam = 1;
    int improved = 0;
    for (int h = 0; h < 30 && !improved; h++, lam *= 0.5) {
      const double nx = x - lam * sx, ny = y - lam * sy;
      double nd[2], nJ[4];
      planar_distort(c, nx, ny, nd, nJ);
      const double nrx = nd[0] - t[0], nry = nd[1] - t[1], nres = nrx * nrx + nry * nry;
      if (nres < res) {
        x = nx, y = ny, rx = nrx, ry = nry, res = nres, memcpy(J, nJ, sizeof J[0] * 4);
        improved = 1;
      }
    }
    if (!improved) break; /* at rounding level, or stuck: the final check decides */
  }
  if (!(res <= 1e4 * tol * tol * scale * scale) || !isfinite(x) || !isfinite(y)) return ST_ERR_RANGE;
  p[0] = x, p[1] = y;
  return ST_OK;
}

/* ---- radial fisheye: theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8) */

static int fisheye_coef_of(const st_camera *cam, double k[4]) {
  const double *e = cam->params + extra_index(cam->model_id);
  k[0] = k[1] = k[2] = k[3] = 0;
  switch (cam->model_id) {
    case ST_CAM_SIMPLE_RADIAL_FISHEYE: k[0] = e[0]; return 1;
    case ST_CAM_RADIAL_FISHEYE: k[0] = e[0], k[1] = e[1]; return 1;
    case ST_CAM_OPENCV_FISHEYE: k[0] = e[0], k[1] = e[1], k[2] = e[2], k[3] = e[3]; return 1;
    default: return 0;
  }
}

static double fisheye_thetad(const double k[4], double th, double *dth) {
  const double t2 = th * th;
  if (dth) *dth = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])));
  return th * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))));
}

static int fisheye_theta(const double k[4], double rd, double *theta, double tol) {
  double th = rd;
  for (int it = 0; it < 100; it++) {
    double dth;
    const double f = fisheye_thetad(k, th, &dth) - rd;
    if (fabs(f) <= tol * (1 + rd)) break;
    if (!(dth > 1e-12)) return ST_ERR_RANGE; /* past the fold of theta_d(theta) */
    double nth = th - f / dth;
    if (nth < 0) nth = 0.5 * th;
    if (nth > M_PI) nth = 0.5 * (th + M_PI);
    th = nth;
  }
  double dth;
  if (!(fabs(fisheye_thetad(k, th, &dth) - rd) <= 1e2 * tol * (1 + rd)) || !(dth > 0)) return ST_ERR_RANGE;
  *theta = th;
  return ST_OK;
}

/* ---- FOV (Devernay-Faugeras): r_d = atan(2 r tan(w/2)) / w ------------- */

static double fov_distort_factor(double w, double r) {
  if (w == 0) return 1;
  const double t = 2 * tan(0.5 * w);
  if (r == 0) return t / w;
  return atan(r * t) / (r * w);
}

/* ---- project / unproject ----------------------------------------------- */

int st_camera_project(const st_camera *cam, const double xc[3], double uv[2]) {
  const int m = cam->model_id;
  if (m < 0 || m >= ST_CAM_NUM_MODELS) return st_error_set(ST_ERR_ARG, "camera %u: unknown model id %d", cam->camera_id, m);
  const double *e = cam->params + extra_index(m);
  double xy[2];
  if (st_camera_model_is_fisheye(m)) {
    const double rho = hypot(xc[0], xc[1]);
    if (rho == 0) {
      if (!(xc[2] > 0)) return st_error_set(ST_ERR_RANGE, "point (%g, %g, %g) does not project", xc[0], xc[1], xc[2]);
      xy[0] = xy[1] = 0;
    } else {
      const double th = atan2(rho, xc[2]);
      if (!isfinite(th)) return st_error_set(ST_ERR_RANGE, "point is not finite");
      double k[4];
      if (fisheye_coef_of(cam, k)) {
        const double s = fisheye_thetad(k, th, NULL) / rho;
        xy[0] = xc[0] * s, xy[1] = xc[1] * s;
      } else { /* THIN_PRISM_FISHEYE: equidistant point, then planar distortion */
        planar_coef c;
        planar_coef_of(cam, &c);
        planar_distort(&c, xc[0] / rho * th, xc[1] / rho * th, xy, NULL);
      }
    }
  } else {
    if (!(xc[2] > 0)) return st_error_set(ST_ERR_RANGE, "point (%g, %g, %g) is behind the camera", xc[0], xc[1], xc[2]);
    const double u = xc[0] / xc[2], v = xc[1] / xc[2];
    planar_coef c;
    if (m == ST_CAM_FOV) {
      const double f = fov_distort_factor(e[0], hypot(u, v));
      xy[0] = u * f, xy[1] = v * f;
    } else if (planar_coef_of(cam, &c)) {
      planar_distort(&c, u, v, xy, NULL);
    } else {
      xy[0] = u, xy[1] = v;
    }
  }
  st_camera_normalized_to_pixel(cam, xy, uv);
  if (!isfinite(uv[0]) || !isfinite(uv[1]))
    return st_error_set(ST_ERR_RANGE, "point (%g, %g, %g) does not project", xc[0], xc[1], xc[2]);
  return ST_OK;
}

/* Unit vector along (x, y, z); scaled by the largest component first so that
 * far-off-axis pixels (|x| > 1e154) do not overflow the squares. */
static int normalize3(double x, double y, double z, double d[3]) {
  const double m = fmax(fabs(x), fmax(fabs(y), fabs(z)));
  if (!(m > 0) || !isfinite(m)) return ST_ERR_RANGE;
  x /= m, y /= m, z /= m;
  const double n = sqrt(x * x + y * y + z * z);
  d[0] = x / n, d[1] = y / n, d[2] = z / n;
  return ST_OK;
}

/* Unprojection with normalised-coordinate tolerance tol; no message. */
static int unproject_tol(const st_camera *cam, const double uv[2], double dir[3], double tol) {
  const int m = cam->model_id;
  if (m < 0 || m >= ST_CAM_NUM_MODELS) return ST_ERR_ARG;
  const double *e = cam->params + extra_index(m);
  double t[2], p[2];
  st_camera_pixel_to_normalized(cam, uv, t);
  if (!isfinite(t[0]) || !isfinite(t[1])) return ST_ERR_RANGE;
  double k[4];
  planar_coef c;
  if (st_camera_model_is_fisheye(m)) {
    double th, sx, sy; /* theta and the unit direction in the image plane */
    if (fisheye_coef_of(cam, k)) {
      const double rd = hypot(t[0], t[1]);
      if (rd == 0) {
        dir[0] = dir[1] = 0, dir[2] = 1;
        return ST_OK;
      }
      if (fisheye_theta(k, rd, &th, tol)) return ST_ERR_RANGE;
      sx = t[0] / rd, sy = t[1] / rd;
    } else {
      planar_coef_of(cam, &c);
      if (planar_undistort(&c, t, p, tol)) return ST_ERR_RANGE;
      th = hypot(p[0], p[1]);
      if (th == 0) {
        dir[0] = dir[1] = 0, dir[2] = 1;
        return ST_OK;
      }
      if (th > M_PI) return ST_ERR_RANGE;
      sx = p[0] / th, sy = p[1] / th;
    }
    const double s = sin(th);
    dir[0] = s * sx, dir[1] = s * sy, dir[2] = cos(th);
    return ST_OK;
  }
  if (m == ST_CAM_FOV) {
    const double w = e[0], rd = hypot(t[0], t[1]);
    if (w == 0 || rd == 0) {
      p[0] = t[0], p[1] = t[1];
    } else {
      const double a = rd * w;
      if (!(fabs(a) < 0.5 * M_PI)) return ST_ERR_RANGE; /* beyond the model's field of view */
      const double f = tan(a) / (rd * 2 * tan(0.5 * w));
      p[0] = t[0] * f, p[1] = t[1] * f;
    }
  } else if (planar_coef_of(cam, &c)) {
    if (planar_undistort(&c, t, p, tol)) return ST_ERR_RANGE;
  } else {
    p[0] = t[0], p[1] = t[1];
  }
  return normalize3(p[0], p[1], 1, dir);
}

int st_camera_unproject(const st_camera *cam, const double uv[2], double dir[3]) {
  if (cam->model_id < 0 || cam->model_id >= ST_CAM_NUM_MODELS)
    return st_error_set(ST_ERR_ARG, "camera %u: unknown model id %d", cam->camera_id, cam->model_id);
  if (unproject_tol(cam, uv, dir, 1e-14))
    return st_error_set(ST_ERR_RANGE, "camera %u (%s): pixel (%g, %g) cannot be unprojected (distortion not invertible there)",
                        cam->camera_id, st_camera_model_name(cam->model_id), uv[0], uv[1]);
  return ST_OK;
}

void st_camera_unproject_batch(const st_camera *cam, size_t n, const float *u, const float *v, float *dx, float *dy,
                               float *dz) {
  const int m = cam->model_id;
  if (m == ST_CAM_SIMPLE_PINHOLE || m == ST_CAM_PINHOLE) {
    /* Closed form; float is ample (1e-7 relative ~ 1e-4 px at f = 1000). */
    double fx, fy, cx, cy;
    st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
    const float ifx = (float)(1 / fx), ify = (float)(1 / fy), fcx = (float)cx, fcy = (float)cy;
#pragma omp parallel for if (n > 65536) schedule(static)
    for (size_t i = 0; i < n; i++) {
      const float x = (u[i] - fcx) * ifx, y = (v[i] - fcy) * ify;
      const float in = 1.0f / sqrtf(x * x + y * y + 1.0f);
      dx[i] = x * in, dy[i] = y * in, dz[i] = in;
    }
    return;
  }
  /* Distortion: the double Newton stopped at 1e-9 (quadratic convergence
   * means this is one or two iterations short of the full-precision path). */
#pragma omp parallel for if (n > 4096) schedule(static)
  for (size_t i = 0; i < n; i++) {
    const double uv[2] = {u[i], v[i]};
    double d[3];
    if (unproject_tol(cam, uv, d, 1e-9)) {
      dx[i] = dy[i] = dz[i] = NAN;
    } else {
      dx[i] = (float)d[0], dy[i] = (float)d[1], dz[i] = (float)d[2];
    }
  }
}
