/* Per-image depth bounds and scene normalisation (see st_bounds.h). */
#include "colmap_ext/st_bounds.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

void st_bounds_opts_default(st_bounds_opts *o) {
  o->near_pct = 0.1, o->far_pct = 99.9;
  o->near_factor = 0.9, o->far_factor = 1.1;
  o->min_points = 16;
  o->box_lo_pct = 1, o->box_hi_pct = 99;
  o->box_margin = 1.0;
}

static int cmp_double(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

double st_percentile(double *v, size_t n, double pct) {
  if (n == 0) return NAN;
  qsort(v, n, sizeof *v, cmp_double);
  if (pct <= 0) return v[0];
  if (pct >= 100) return v[n - 1];
  const double pos = pct / 100.0 * (double)(n - 1);
  const size_t i = (size_t)floor(pos);
  if (i + 1 >= n) return v[n - 1];
  const double f = pos - (double)i;
  return v[i] + f * (v[i + 1] - v[i]);
}

static int check_opts(const st_bounds_opts *o) {
  if (!(o->near_pct >= 0 && o->near_pct < o->far_pct && o->far_pct <= 100) || !(o->near_factor > 0) ||
      !(o->far_factor > 0) || !(o->box_lo_pct >= 0 && o->box_lo_pct < o->box_hi_pct && o->box_hi_pct <= 100) ||
      !(o->box_margin >= 1 && isfinite(o->box_margin)))
    return st_error_set(ST_ERR_ARG,
                        "bounds: options invalid (percentiles %g/%g, factors %g/%g, box %g..%g, margin %g)",
                        o->near_pct, o->far_pct, o->near_factor, o->far_factor, o->box_lo_pct, o->box_hi_pct,
                        o->box_margin);
  return ST_OK;
}

static int cmp_id(const void *a, const void *b) {
  const uint64_t x = ((const st_point_id_index *)a)->id, y = ((const st_point_id_index *)b)->id;
  return (x > y) - (x < y);
}

int st_point_index_build(const st_model *m, st_point_id_index **out) {
  st_point_id_index *tab = malloc(sizeof *tab * (m->num_points ? m->num_points : 1));
  if (!tab) return st_error_set(ST_ERR_NOMEM, "point index: %zu points", m->num_points);
  for (size_t k = 0; k < m->num_points; k++) tab[k].id = m->points[k].point3D_id, tab[k].idx = k;
  qsort(tab, m->num_points, sizeof *tab, cmp_id);
  *out = tab;
  return ST_OK;
}

const st_point3d *st_point_index_find(const st_model *m, const st_point_id_index *tab, uint64_t id) {
  size_t lo = 0, hi = m->num_points;
  while (lo < hi) {
    const size_t mid = lo + (hi - lo) / 2;
    if (tab[mid].id < id) lo = mid + 1;
    else hi = mid;
  }
  return lo < m->num_points && tab[lo].id == id ? &m->points[tab[lo].idx] : NULL;
}

double st_cam_depth(const double R[9], const double t[3], const double x[3]) {
  return R[6] * x[0] + R[7] * x[1] + R[8] * x[2] + t[2];
}

int st_bounds_images(const st_model *m, const st_bounds_opts *opts, st_image_bounds *out) {
  st_bounds_opts def;
  if (!opts) st_bounds_opts_default(&def), opts = &def;
  int rc = check_opts(opts);
  if (rc) return rc;
  size_t maxobs = m->num_points;
  for (size_t i = 0; i < m->num_images; i++)
    if (m->images[i].num_points2D > maxobs) maxobs = (size_t)m->images[i].num_points2D;
  st_point_id_index *tab = NULL;
  if ((rc = st_point_index_build(m, &tab))) return rc;
  double *z = malloc(sizeof *z * (maxobs ? maxobs : 1));
  if (!z) {
    free(tab);
    return st_error_set(ST_ERR_NOMEM, "bounds: %zu observations", maxobs);
  }

  double gnear = INFINITY, gfar = -INFINITY;
  for (size_t i = 0; i < m->num_images; i++) {
    const st_image_rec *im = &m->images[i];
    double R[9];
    st_quat_to_rotmat(im->qvec, R);
    st_image_bounds *b = &out[i];
    memset(b, 0, sizeof *b);
    b->image_id = im->image_id;
    size_t n = 0;
    for (uint64_t k = 0; k < im->num_points2D; k++) {
      if (im->point3D_ids[k] == ST_INVALID_POINT3D_ID) continue;
      const st_point3d *p = st_point_index_find(m, tab, im->point3D_ids[k]);
      if (!p) continue;
      const double d = st_cam_depth(R, im->tvec, p->xyz);
      if (d > 0 && isfinite(d)) z[n++] = d;
    }
    b->source = ST_BOUNDS_OWN;
    if (n < opts->min_points) {
      n = 0;
      for (size_t k = 0; k < m->num_points; k++) {
        const double d = st_cam_depth(R, im->tvec, m->points[k].xyz);
        if (d > 0 && isfinite(d)) z[n++] = d;
      }
      b->source = ST_BOUNDS_ALL_POINTS;
    }
    if (n < opts->min_points) {
      b->source = ST_BOUNDS_GLOBAL;
      b->near = b->far = NAN;
      continue;
    }
    b->num_depths = n;
    b->near = opts->near_factor * st_percentile(z, n, opts->near_pct);
    b->far = opts->far_factor * st_percentile(z, n, opts->far_pct);
    if (b->source == ST_BOUNDS_OWN) gnear = fmin(gnear, b->near), gfar = fmax(gfar, b->far);
  }
  free(tab), free(z);
  /* Images without their own depths borrow the extremes of those with;
   * if none has its own, the all-points ones serve. */
  if (!(gnear < INFINITY))
    for (size_t i = 0; i < m->num_images; i++)
      if (out[i].source == ST_BOUNDS_ALL_POINTS) gnear = fmin(gnear, out[i].near), gfar = fmax(gfar, out[i].far);
  for (size_t i = 0; i < m->num_images; i++) {
    if (out[i].source != ST_BOUNDS_GLOBAL) continue;
    if (!(gnear < INFINITY))
      return st_error_set(ST_ERR_RANGE, "bounds: image %u: no SfM points in front of any camera to bound its depth",
                          out[i].image_id);
    out[i].near = gnear, out[i].far = gfar;
  }
  for (size_t i = 0; i < m->num_images; i++) out[i].near_norm = out[i].near, out[i].far_norm = out[i].far;
  return ST_OK;
}

int st_norm_from_model(const st_model *m, const st_bounds_opts *opts, st_scene_norm *norm, double box_lo[3],
                       double box_hi[3]) {
  st_bounds_opts def;
  if (!opts) st_bounds_opts_default(&def), opts = &def;
  int rc = check_opts(opts);
  if (rc) return rc;
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  if (m->num_points) {
    double *v = malloc(sizeof *v * m->num_points);
    if (!v) return st_error_set(ST_ERR_NOMEM, "bounds: %zu points", m->num_points);
    for (int a = 0; a < 3; a++) {
      size_t n = 0;
      for (size_t k = 0; k < m->num_points; k++)
        if (isfinite(m->points[k].xyz[a])) v[n++] = m->points[k].xyz[a];
      if (n) {
        lo[a] = st_percentile(v, n, opts->box_lo_pct);
        hi[a] = st_percentile(v, n, opts->box_hi_pct); /* v is sorted now; sorting again is cheap */
      }
    }
    free(v);
  }
  for (size_t i = 0; i < m->num_images; i++) {
    double c[3];
    st_image_center(&m->images[i], c);
    for (int a = 0; a < 3; a++)
      if (isfinite(c[a])) lo[a] = fmin(lo[a], c[a]), hi[a] = fmax(hi[a], c[a]);
  }
  double half = 0;
  for (int a = 0; a < 3; a++) half = fmax(half, 0.5 * (hi[a] - lo[a]));
  if (!(half > 0) || !isfinite(half))
    return st_error_set(ST_ERR_RANGE, "bounds: scene has no extent (%zu points, %zu images)", m->num_points,
                        m->num_images);
  st_norm_identity(norm);
  for (int a = 0; a < 3; a++) norm->center[a] = 0.5 * (lo[a] + hi[a]);
  norm->scale = 1.0 / (opts->box_margin * half);
  if (box_lo) memcpy(box_lo, lo, sizeof lo);
  if (box_hi) memcpy(box_hi, hi, sizeof hi);
  return ST_OK;
}

void st_bounds_normalize(const st_scene_norm *n, st_image_bounds *b, size_t count) {
  for (size_t i = 0; i < count; i++) b[i].near_norm = n->scale * b[i].near, b[i].far_norm = n->scale * b[i].far;
}

float st_bounds_march_near(const st_image_bounds *b) {
  double nr = b && isfinite(b->near_norm) && b->near_norm > 0 ? b->near_norm : 0.01;
  return (float)fmin(nr, 0.5);
}

void st_norm_identity(st_scene_norm *n) {
  memset(n, 0, sizeof *n);
  n->scale = 1;
  n->R[0] = n->R[4] = n->R[8] = 1;
}

void st_norm_apply_dir(const st_scene_norm *n, const double d[3], double y[3]) {
  const double *R = n->R;
  const double a = d[0], b = d[1], c = d[2];
  y[0] = R[0] * a + R[1] * b + R[2] * c;
  y[1] = R[3] * a + R[4] * b + R[5] * c;
  y[2] = R[6] * a + R[7] * b + R[8] * c;
}

void st_norm_invert_dir(const st_scene_norm *n, const double y[3], double d[3]) {
  const double *R = n->R;
  const double a = y[0], b = y[1], c = y[2];
  d[0] = R[0] * a + R[3] * b + R[6] * c;
  d[1] = R[1] * a + R[4] * b + R[7] * c;
  d[2] = R[2] * a + R[5] * b + R[8] * c;
}

void st_norm_apply_point(const st_scene_norm *n, const double x[3], double y[3]) {
  const double t[3] = {x[0] - n->center[0], x[1] - n->center[1], x[2] - n->center[2]};
  st_norm_apply_dir(n, t, y);
  for (int a = 0; a < 3; a++) y[a] *= n->scale;
}

void st_norm_invert_point(const st_scene_norm *n, const double y[3], double x[3]) {
  double t[3];
  st_norm_invert_dir(n, y, t);
  for (int a = 0; a < 3; a++) x[a] = t[a] / n->scale + n->center[a];
}

int st_norm_validate(const st_scene_norm *n, const char *what) {
  if (!what) what = "normalisation";
  if (!(n->scale > 0) || !isfinite(n->scale)) return st_error_set(ST_ERR_RANGE, "%s: scale %g not positive", what, n->scale);
  for (int a = 0; a < 3; a++)
    if (!isfinite(n->center[a])) return st_error_set(ST_ERR_RANGE, "%s: center not finite", what);
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) {
      double s = 0;
      for (int k = 0; k < 3; k++) s += n->R[3 * i + k] * n->R[3 * j + k];
      if (!(fabs(s - (i == j)) <= 1e-9)) return st_error_set(ST_ERR_RANGE, "%s: R is not a rotation", what);
    }
  const double *R = n->R;
  const double det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
                     R[2] * (R[3] * R[7] - R[4] * R[6]);
  if (!(det > 0)) return st_error_set(ST_ERR_RANGE, "%s: R is a reflection", what);
  return ST_OK;
}
