/* Depth products of a trained field (field/st_depth.h). */
#include "field/st_depth.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "field/st_field.h"
#include "field/st_render.h"
#include "field/st_trainer.h"

#define LN2 0.69314718055994530942

void st_depth_config_default(st_depth_config *c) {
  memset(c, 0, sizeof *c);
  c->opacity_threshold = 0.5f;
  c->min_contrast = (float)ST_MIN_WATER_CONTRAST_DEFAULT;
  c->kappa = 0.05f;
  c->t_min = 1e-4f;
  c->tile_rays = 4096;
  c->medium_kind = ST_MEDIUM_6;
}

void st_depth_view_free(st_depth_view *v) {
  free(v->rgb), free(v->depth), free(v->opacity), free(v->spread), free(v->confidence);
  memset(v, 0, sizeof *v);
}

void st_depth_ray_stats(size_t n, const float *t0, const float *t1, const float *sigma, double *opacity,
                        double *median, double *spread) {
  double S = 0, wsum = 0, wm = 0, med = 0;
  int found = 0;
  /* weighted mean first (one pass), then the centred second moment (second
   * pass): sum w m^2 - mu^2 would cancel catastrophically for a sharp surface */
  for (size_t i = 0; i < n; i++) {
    double a = t0[i], b = t1[i], sg = sigma[i];
    double tau = sg > 0 ? sg * (b - a) : 0.0;
    if (isinf(sg)) tau = b > a ? INFINITY : 0.0;
    double w = exp(-S) * -expm1(-tau);
    wsum += w;
    wm += w * 0.5 * (a + b);
    /* accumulated weight 1 - e^{-S} reaches 0.5 at S = ln 2; S is linear in t
     * inside an interval, so the crossing is exact (as in the renderer) */
    if (!found && S + tau >= LN2) {
      found = 1;
      double t = isinf(sg) ? a : a + (LN2 - S) / sg;
      med = t < a ? a : (t > b ? b : t);
    }
    S += tau;
  }
  double var = 0;
  if (wsum > 0) {
    double mu = wm / wsum, S2 = 0;
    for (size_t i = 0; i < n; i++) {
      double a = t0[i], b = t1[i], sg = sigma[i];
      double tau = sg > 0 ? sg * (b - a) : 0.0;
      if (isinf(sg)) tau = b > a ? INFINITY : 0.0;
      double w = exp(-S2) * -expm1(-tau);
      double dm = 0.5 * (a + b) - mu;
      var += w * dm * dm;
      S2 += tau;
    }
    var /= wsum;
  }
  *opacity = -expm1(-S);
  *median = found ? med : 0.0;
  *spread = sqrt(var > 0 ? var : 0.0);
}

float st_depth_confidence(float opacity, float depth, float spread, float opacity_threshold, float kappa) {
  if (!(depth > 0) || !(opacity >= opacity_threshold) || !isfinite(depth)) return 0.0f;
  double o = opacity > 1 ? 1.0 : opacity;
  double r = kappa > 0 ? (double)spread / ((double)kappa * depth) : 0.0;
  double c = o / (1.0 + r * r);
  return (float)(c < 0 ? 0 : (c > 1 ? 1 : c));
}

int st_depth_render_view(const st_field *f, const st_occupancy *occ, const st_dataset_norm *norm,
                         const st_camera *cam, const st_image_rec *im, float near, float far,
                         const st_depth_config *c, st_depth_view *out) {
  memset(out, 0, sizeof *out);
  if (cam->width <= 0 || cam->height <= 0) return st_error_set(ST_ERR_ARG, "depth %s: empty camera", im->name);
  /* the view renderer's depth, opacity and spread; only the confidence is
   * this module's */
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = c->medium_kind;
  vc.opacity_threshold = c->opacity_threshold;
  vc.min_contrast = c->min_contrast;
  vc.t_min = c->t_min;
  if (c->tile_rays) vc.tile_rays = c->tile_rays;
  vc.progress = c->progress;
  st_view_image v;
  int rc = st_render_view(f, occ, norm, cam, im, near, far, &vc, &v);
  if (rc) return rc;
  const size_t npx = (size_t)cam->width * (size_t)cam->height;
  out->width = v.width;
  out->height = v.height;
  out->confidence = malloc(npx * sizeof(float));
  if (!out->confidence) {
    st_view_image_free(&v);
    return st_error_set(ST_ERR_NOMEM, "depth %s: out of memory", im->name);
  }
  out->rgb = v.rgb, out->depth = v.depth, out->opacity = v.opacity, out->spread = v.spread;
  v.rgb = v.depth = v.opacity = v.spread = NULL;
  st_view_image_free(&v);
  for (size_t p = 0; p < npx; p++)
    out->confidence[p] =
        st_depth_confidence(out->opacity[p], out->depth[p], out->spread[p], c->opacity_threshold, c->kappa);
  return ST_OK;
}
