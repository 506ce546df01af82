/* Depth products of a trained field (field/st_depth.h). */
#include "field/st_depth.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_sampler.h"
#include "field/st_render.h"

#define LN2 0.69314718055994530942

void st_depth_config_default(st_depth_config *c) {
  memset(c, 0, sizeof *c);
  c->opacity_threshold = 0.5f;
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
  const size_t npx = (size_t)cam->width * (size_t)cam->height;
  out->width = (int)cam->width;
  out->height = (int)cam->height;
  out->rgb = malloc(3 * npx * sizeof(float));
  out->depth = malloc(npx * sizeof(float));
  out->opacity = malloc(npx * sizeof(float));
  out->spread = malloc(npx * sizeof(float));
  out->confidence = malloc(npx * sizeof(float));
  const size_t tile = c->tile_rays ? c->tile_rays : 4096;
  const size_t cap_samples = tile * 256;
  st_march_config mc;
  st_march_config_default(&mc);
  mc.jitter = 0;
  st_field_ws *ws = NULL;
  st_ray_batch rb;
  st_ray_batch_init(&rb);
  st_samples s;
  st_samples_init(&s);
  float *buf = NULL, *sd = NULL;
  int rc = ST_OK;
  if (!out->rgb || !out->depth || !out->opacity || !out->spread || !out->confidence) {
    rc = st_error_set(ST_ERR_NOMEM, "depth %s: out of memory", im->name);
    goto done;
  }
  if ((rc = st_field_ws_create(&ws, f, cap_samples, tile))) goto done;
  const size_t nbuf = 4 * cap_samples + (size_t)ST_MED_NCH * tile + 3 * tile;
  buf = malloc(nbuf * sizeof(float));
  if (!buf) {
    rc = st_error_set(ST_ERR_NOMEM, "depth %s: out of memory", im->name);
    goto done;
  }
  float *sig = buf, *cr = sig + cap_samples, *cg = cr + cap_samples, *cb = cg + cap_samples;
  float *med = cb + cap_samples, *o_rgb = med + (size_t)ST_MED_NCH * tile;
  st_rng rng;
  st_rng_seed(&rng, 0, 99); /* jitter is off; the march takes an rng anyway */
  const int has_med = c->medium_kind != ST_MEDIUM_NONE;
  const int view_dep = st_field_get_config(f)->view_dependent;
  const int tty = c->progress && isatty(fileno(stderr));
  size_t pix = 0, n = tile;
  int last_pct = -1;
  while (pix < npx) {
    if (n > npx - pix) n = npx - pix;
    if ((rc = st_rays_for_view(cam, im, norm, pix, n, near, far, &rb))) goto done;
    if ((rc = st_march_rays(occ, &mc, n, rb.ox, rb.oy, rb.oz, rb.dx, rb.dy, rb.dz, rb.near, rb.far, &rng, &s)))
      goto done;
    if (s.nsamples > cap_samples) {
      if (n == 1) {
        rc = st_error_set(ST_ERR_STATE, "depth %s: one ray has %zu samples (> %zu)", im->name, s.nsamples,
                          cap_samples);
        goto done;
      }
      n /= 2;
      continue;
    }
    size_t ns = s.nsamples;
    if (ns) {
      if ((rc = st_field_density(f, ws, ns, s.gx, s.gy, s.gz, sig))) goto done;
      st_samples_truncate(&s, sig, c->t_min);
      ns = s.nsamples;
    }
    if (ns && view_dep) {
      float *nsd = realloc(sd, 3 * ns * sizeof(float));
      if (!nsd) {
        rc = st_error_set(ST_ERR_NOMEM, "depth %s: out of memory", im->name);
        goto done;
      }
      sd = nsd;
      for (size_t i = 0; i < ns; i++) {
        uint32_t ri = s.ray_index[i];
        sd[i] = rb.dx[ri], sd[ns + i] = rb.dy[ri], sd[2 * ns + i] = rb.dz[ri];
      }
    }
    if (ns && (rc = st_field_forward(f, ws, ns, s.gx, s.gy, s.gz, view_dep ? sd : NULL, view_dep ? sd + ns : NULL,
                                     view_dep ? sd + 2 * ns : NULL, sig, cr, cg, cb)))
      goto done;
    if (has_med && (rc = st_medium_forward(f, ws, n, rb.dx, rb.dy, rb.dz, med))) goto done;
    st_render_input in = {.nrays = n, .ray_start = s.ray_start, .t0 = s.t0, .t1 = s.t1, .sigma = sig,
                          .r = cr, .g = cg, .b = cb, .med = has_med ? med : NULL, .far = rb.far};
    st_render_output ro = {.rgb = o_rgb};
    if ((rc = st_render_forward(&in, &ro))) goto done;
#pragma omp parallel for schedule(dynamic, 64) if (n > 256)
    for (size_t i = 0; i < n; i++) {
      size_t p = pix + i;
      for (int k = 0; k < 3; k++) out->rgb[(size_t)k * npx + p] = o_rgb[(size_t)k * n + i];
      int64_t a = s.ray_start[i], b = s.ray_start[i + 1];
      double op = 0, tmed = 0, sp = 0;
      if (b > a) st_depth_ray_stats((size_t)(b - a), s.t0 + a, s.t1 + a, sig + a, &op, &tmed, &sp);
      /* distance along the unit ray (normalised units) -> z-depth in COLMAP units */
      double zf = (double)rb.cam_z[i] / norm->scale;
      float z = op >= c->opacity_threshold && tmed > 0 ? (float)(tmed * zf) : 0.0f;
      out->opacity[p] = (float)op;
      out->depth[p] = z;
      out->spread[p] = (float)(sp * zf);
      out->confidence[p] = st_depth_confidence((float)op, z, out->spread[p], c->opacity_threshold, c->kappa);
    }
    pix += n;
    n = tile;
    if (tty) {
      int pct = (int)(100.0 * (double)pix / (double)npx);
      if (pct != last_pct) fprintf(stderr, "\r\033[K  %s: %d%%", im->name, pct);
      last_pct = pct;
    }
  }
  if (tty) fprintf(stderr, "\r\033[K");
done:
  free(sd);
  free(buf);
  st_samples_free(&s);
  st_ray_batch_free(&rb);
  st_field_ws_free(ws);
  if (rc) st_depth_view_free(out);
  return rc;
}
