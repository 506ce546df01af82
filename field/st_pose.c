/* Photometric pose residuals and their analytic Jacobians (st_pose.h). */
#include "field/st_pose.h"

#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field_grad.h"
#include "field/st_prepass.h"
#include "field/st_render.h"

void st_pose_options_default(st_pose_options *o) {
  memset(o, 0, sizeof *o);
  o->weight = 1.0;
  o->rawnerf = 1;
  o->rawnerf_eps = 1e-3f;
  o->freeze_samples = 0;
  o->t_min = 1e-4f;
  st_march_config_default(&o->march);
  o->march.jitter = 0;
}

#define WS_CHUNK ((size_t)16384)

typedef struct {
  st_pose_problem *p;
  size_t first, count;
} pose_block;

struct st_pose_problem {
  const st_field *f;
  const st_occupancy *occ;
  st_scene_norm norm;
  st_pose_options opt;
  size_t n;          /* pixels kept */
  double *dcam;      /* [3n] unit camera-frame directions */
  float *target;     /* [3][n] */
  double *w;         /* [3n] residual weights, pixel-major */
  float near, far;
  /* per evaluation */
  float *ox, *oy, *oz, *dx, *dy, *dz, *nearv, *farv; /* [n] */
  double *dn;        /* [3n] normalised-frame directions (double) */
  st_samples s;
  int frozen;        /* s holds a march to reuse */
  st_rng rng;
  size_t cap;        /* sample capacity of the buffers below */
  float *px, *py, *pz, *gx, *gy, *gz, *sdx, *sdy, *sdz, *sigma, *cr, *cg, *cb;
  float *d_sigma, *d_r, *d_g, *d_b, *ggx, *ggy, *ggz, *gdx, *gdy, *gdz;
  float *med, *d_med, *rgb, *d_rgb, *mdx, *mdy, *mdz, *mox, *moy, *moz; /* per ray */
  st_field_ws *ws;
  size_t ws_cap;
  st_prepass *pre;   /* staged early termination (t_min > 0) */
  /* BA cache */
  pthread_mutex_t mu;
  int have_cache, cache_has_J;
  double cq[4], ct[3];
  double *r_cache, *jq_cache, *jt_cache;
  pose_block *blocks;
  size_t nblocks;
};

static void *xmalloc(size_t n) { return malloc(n ? n : 1); }

size_t st_pose_problem_num_pixels(const st_pose_problem *p) { return p->n; }
size_t st_pose_problem_num_samples(const st_pose_problem *p) { return p->s.nsamples; }
void st_pose_problem_unfreeze(st_pose_problem *p) { p->frozen = 0; }

void st_pose_problem_free(st_pose_problem *p) {
  if (!p) return;
  free(p->dcam), free(p->target), free(p->w);
  free(p->ox), free(p->dn);
  st_samples_free(&p->s);
  free(p->px);
  free(p->med);
  st_field_ws_free(p->ws);
  st_prepass_free(p->pre);
  pthread_mutex_destroy(&p->mu);
  free(p->r_cache), free(p->jq_cache), free(p->jt_cache), free(p->blocks);
  free(p);
}

int st_pose_problem_create(st_pose_problem **out, const st_field *f, const st_occupancy *occ,
                           const st_scene_norm *norm, const st_camera *cam, size_t npix, const double *uv,
                           const float *target, float near, float far, const st_pose_options *opt) {
  *out = NULL;
  st_pose_problem *p = calloc(1, sizeof *p);
  if (!p) return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory");
  p->f = f;
  p->occ = occ;
  p->norm = *norm;
  if (opt)
    p->opt = *opt;
  else
    st_pose_options_default(&p->opt);
  p->opt.march.jitter = 0;
  p->near = near;
  p->far = far;
  pthread_mutex_init(&p->mu, NULL);
  st_samples_init(&p->s);
  st_rng_seed(&p->rng, 0, 6);
  p->dcam = xmalloc(3 * npix * sizeof(double));
  p->target = xmalloc(3 * npix * sizeof(float));
  p->w = xmalloc(3 * npix * sizeof(double));
  if (!p->dcam || !p->target || !p->w) {
    st_pose_problem_free(p);
    return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory for %zu pixels", npix);
  }
  size_t k = 0;
  double sw = sqrt(p->opt.weight > 0 ? p->opt.weight : 0.0);
  for (size_t i = 0; i < npix; i++) {
    double d[3];
    if (st_camera_unproject(cam, uv + 2 * i, d) != ST_OK || !isfinite(d[0] + d[1] + d[2])) continue;
    int ok = 1;
    for (int c = 0; c < 3; c++) ok &= isfinite(target[(size_t)c * npix + i]);
    if (!ok) continue;
    memcpy(p->dcam + 3 * k, d, sizeof d);
    for (int c = 0; c < 3; c++) {
      float y = target[(size_t)c * npix + i];
      p->target[3 * k + c] = y; /* pixel-major until the loop ends */
      double yc = y < 1.0f ? (y > 0.0f ? y : 0.0) : 1.0;
      p->w[3 * k + c] = p->opt.rawnerf ? sw / (yc + p->opt.rawnerf_eps) : sw;
    }
    k++;
  }
  st_error_clear();
  p->n = k;
  /* targets channel-major like the renderer's output */
  float *tc = xmalloc(3 * (k ? k : 1) * sizeof(float));
  if (!tc) {
    st_pose_problem_free(p);
    return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory");
  }
  for (size_t i = 0; i < k; i++)
    for (int c = 0; c < 3; c++) tc[(size_t)c * k + i] = p->target[3 * i + c];
  free(p->target);
  p->target = tc;
  size_t n = k ? k : 1;
  p->ox = xmalloc(8 * n * sizeof(float));
  p->dn = xmalloc(3 * n * sizeof(double));
  p->med = xmalloc((2 * ST_MED_NCH + 6 + 6) * n * sizeof(float));
  if (!p->ox || !p->dn || !p->med) {
    st_pose_problem_free(p);
    return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory");
  }
  p->oy = p->ox + n, p->oz = p->oy + n, p->dx = p->oz + n, p->dy = p->dx + n, p->dz = p->dy + n;
  p->nearv = p->dz + n, p->farv = p->nearv + n;
  p->d_med = p->med + ST_MED_NCH * n, p->rgb = p->d_med + ST_MED_NCH * n, p->d_rgb = p->rgb + 3 * n;
  p->mdx = p->d_rgb + 3 * n, p->mdy = p->mdx + n, p->mdz = p->mdy + n;
  p->mox = p->mdz + n, p->moy = p->mox + n, p->moz = p->moy + n;
  *out = p;
  return ST_OK;
}

static int ensure_samples(st_pose_problem *p, size_t ns) {
  if (ns <= p->cap && p->ws) return ST_OK;
  size_t cap = p->cap;
  if (ns > cap) {
    cap = ns + ns / 2 + 1024;
    free(p->px);
    p->px = xmalloc(23 * cap * sizeof(float));
    if (!p->px) {
      p->cap = 0;
      return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory for %zu samples", ns);
    }
    float *b = p->px;
    float **dst[] = {&p->px, &p->py, &p->pz, &p->gx, &p->gy, &p->gz, &p->sdx, &p->sdy, &p->sdz, &p->sigma,
                     &p->cr, &p->cg, &p->cb, &p->d_sigma, &p->d_r, &p->d_g, &p->d_b, &p->ggx, &p->ggy,
                     &p->ggz, &p->gdx, &p->gdy, &p->gdz};
    for (size_t k = 0; k < sizeof dst / sizeof dst[0]; k++) *dst[k] = b + k * cap;
    p->cap = cap;
  }
  if (!p->ws) {
    /* the workspace only serves forward passes here (the input gradient
     * keeps its own scratch), so a fixed chunk of samples is enough: a
     * whole-image workspace would hold ~1 KB of activations per sample */
    int rc = st_field_ws_create(&p->ws, p->f, WS_CHUNK, p->n ? p->n : 1);
    if (rc) return rc;
    p->ws_cap = WS_CHUNK;
  }
  return ST_OK;
}

static int forward_chunked(st_pose_problem *p, size_t ns, int vd) {
  for (size_t a = 0; a < ns; a += WS_CHUNK) {
    size_t m = ns - a < WS_CHUNK ? ns - a : WS_CHUNK;
    int rc = st_field_forward(p->f, p->ws, m, p->gx + a, p->gy + a, p->gz + a, vd ? p->sdx + a : NULL,
                              vd ? p->sdy + a : NULL, vd ? p->sdz + a : NULL, p->sigma + a, p->cr + a, p->cg + a,
                              p->cb + a);
    if (rc) return rc;
  }
  return ST_OK;
}

/* R from a unit quaternion (w,x,y,z) and dR/dq_k (k = w,x,y,z), row-major. */
static void rot_and_grad(const double q[4], double R[9], double dR[4][9]) {
  double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
  if (!dR) return;
  const double Dw[9] = {0, -2 * z, 2 * y, 2 * z, 0, -2 * x, -2 * y, 2 * x, 0};
  const double Dx[9] = {0, 2 * y, 2 * z, 2 * y, -4 * x, -2 * w, 2 * z, 2 * w, -4 * x};
  const double Dy[9] = {-4 * y, 2 * x, 2 * w, 2 * x, 0, 2 * z, -2 * w, 2 * z, -4 * y};
  const double Dz[9] = {-4 * z, -2 * w, 2 * x, 2 * w, -4 * z, 2 * y, 2 * x, 2 * y, 0};
  memcpy(dR[0], Dw, sizeof Dw);
  memcpy(dR[1], Dx, sizeof Dx);
  memcpy(dR[2], Dy, sizeof Dy);
  memcpy(dR[3], Dz, sizeof Dz);
}

static void matT_vec(const double M[9], const double v[3], double o[3]) {
  for (int i = 0; i < 3; i++) o[i] = M[i] * v[0] + M[3 + i] * v[1] + M[6 + i] * v[2];
}
static void mat_vec(const double M[9], const double v[3], double o[3]) {
  for (int i = 0; i < 3; i++) o[i] = M[3 * i] * v[0] + M[3 * i + 1] * v[1] + M[3 * i + 2] * v[2];
}
/* a^T M b */
static double bilin(const double a[3], const double M[9], const double b[3]) {
  double s = 0;
  for (int i = 0; i < 3; i++) s += a[i] * (M[3 * i] * b[0] + M[3 * i + 1] * b[1] + M[3 * i + 2] * b[2]);
  return s;
}

int st_pose_residuals(st_pose_problem *p, const double qin[4], const double t[3], double *res, double *J_q,
                      double *J_t) {
  const size_t n = p->n;
  if (n == 0) return ST_OK;
  double nq = sqrt(qin[0] * qin[0] + qin[1] * qin[1] + qin[2] * qin[2] + qin[3] * qin[3]);
  if (!(nq > 0) || !isfinite(nq) || !isfinite(t[0] + t[1] + t[2]))
    return st_error_set(ST_ERR_RANGE, "pose residuals: non-finite or zero pose");
  double q[4] = {qin[0] / nq, qin[1] / nq, qin[2] / nq, qin[3] / nq};
  double R[9], dR[4][9];
  rot_and_grad(q, R, J_q ? dR : NULL);
  double C[3], on[3], tmp[3];
  matT_vec(R, t, C);
  for (int k = 0; k < 3; k++) C[k] = -C[k];
  const double *Rn = p->norm.R, s = p->norm.scale;
  for (int k = 0; k < 3; k++) tmp[k] = C[k] - p->norm.center[k];
  mat_vec(Rn, tmp, on);
  for (int k = 0; k < 3; k++) on[k] *= s;
  for (size_t i = 0; i < n; i++) {
    double dc[3], dn[3];
    matT_vec(R, p->dcam + 3 * i, dc);
    mat_vec(Rn, dc, dn);
    memcpy(p->dn + 3 * i, dn, sizeof dn);
    p->ox[i] = (float)on[0], p->oy[i] = (float)on[1], p->oz[i] = (float)on[2];
    p->dx[i] = (float)dn[0], p->dy[i] = (float)dn[1], p->dz[i] = (float)dn[2];
    p->nearv[i] = p->near, p->farv[i] = p->far;
  }
  int rc;
  const st_field_config *fc = st_field_get_config(p->f);
  const int vd = fc->view_dependent, has_med = fc->medium_kind != ST_MEDIUM_NONE;
  if (!p->frozen) {
    /* early termination by staged marching (st_prepass.h): the density runs
     * only up to each ray's cut, not on every sample to the far bound; its
     * features are not reused, since the forward below re-encodes from the
     * double positions the Jacobian differentiates */
    if (p->opt.t_min > 0) {
      if ((rc = ensure_samples(p, 0))) return rc;
      if (!p->pre && (rc = st_prepass_create(&p->pre))) return rc;
      rc = st_prepass_march(p->pre, p->f, p->ws, p->occ, &p->opt.march, ST_PREPASS_STAGE, n, p->ox, p->oy, p->oz,
                            p->dx, p->dy, p->dz, p->nearv, p->farv, p->opt.t_min, &p->rng, &p->s, NULL);
    } else {
      rc = st_march_rays(p->occ, &p->opt.march, n, p->ox, p->oy, p->oz, p->dx, p->dy, p->dz, p->nearv, p->farv,
                         &p->rng, &p->s);
    }
    if (rc) return rc;
    p->frozen = p->opt.freeze_samples;
  }
  const size_t ns = p->s.nsamples;
  if ((rc = ensure_samples(p, ns))) return rc;
  /* positions from o + t_mid d in double: exactly the function the Jacobian
   * differentiates (the marcher's own midpoints agree to float rounding) */
  for (size_t k = 0; k < ns; k++) {
    uint32_t ri = p->s.ray_index[k];
    double tm = 0.5 * ((double)p->s.t0[k] + p->s.t1[k]);
    const double *d = p->dn + 3 * ri;
    p->px[k] = (float)(on[0] + tm * d[0]);
    p->py[k] = (float)(on[1] + tm * d[1]);
    p->pz[k] = (float)(on[2] + tm * d[2]);
    p->sdx[k] = p->dx[ri], p->sdy[k] = p->dy[ri], p->sdz[k] = p->dz[ri];
  }
  st_field_contract(ns, p->px, p->py, p->pz, p->gx, p->gy, p->gz);
  if (ns && (rc = forward_chunked(p, ns, vd))) return rc;
  if (has_med && (rc = st_medium_forward(p->f, p->ws, n, p->ox, p->oy, p->oz, p->dx, p->dy, p->dz, p->med)))
    return rc;
  st_render_input in = {.nrays = n, .ray_start = p->s.ray_start, .t0 = p->s.t0, .t1 = p->s.t1, .sigma = p->sigma,
                        .r = p->cr, .g = p->cg, .b = p->cb, .med = has_med ? p->med : NULL, .far = p->farv};
  st_render_output ro = {.rgb = p->rgb};
  if ((rc = st_render_forward(&in, &ro))) return rc;
  for (size_t i = 0; i < n; i++)
    for (int c = 0; c < 3; c++)
      res[3 * i + c] = p->w[3 * i + c] * ((double)p->rgb[(size_t)c * n + i] - p->target[(size_t)c * n + i]);
  if (!J_q && !J_t) return ST_OK;
  for (int c = 0; c < 3; c++) {
    memset(p->d_rgb, 0, 3 * n * sizeof(float));
    for (size_t i = 0; i < n; i++) p->d_rgb[(size_t)c * n + i] = (float)p->w[3 * i + c];
    st_render_grads gr = {.d_sigma = p->d_sigma, .d_r = p->d_r, .d_g = p->d_g, .d_b = p->d_b,
                          .d_med = has_med ? p->d_med : NULL};
    if ((rc = st_render_backward(&in, p->d_rgb, 0.0f, &gr, NULL))) return rc;
    if (ns && (rc = st_field_input_grad(p->f, ns, p->gx, p->gy, p->gz, vd ? p->sdx : NULL, vd ? p->sdy : NULL,
                                        vd ? p->sdz : NULL, p->d_sigma, p->d_r, p->d_g, p->d_b, p->ggx, p->ggy,
                                        p->ggz, vd ? p->gdx : NULL, vd ? p->gdy : NULL, vd ? p->gdz : NULL, NULL,
                                        NULL, NULL, NULL)))
      return rc;
    st_field_contract_vjp(ns, p->px, p->py, p->pz, p->ggx, p->ggy, p->ggz, p->ggx, p->ggy, p->ggz);
    if (has_med) {
      if ((rc = st_medium_input_grad(p->f, n, p->ox, p->oy, p->oz, p->dx, p->dy, p->dz, p->d_med, p->mox, p->moy,
                                      p->moz, p->mdx, p->mdy, p->mdz))) return rc;
    }
    for (size_t i = 0; i < n; i++) {
      double Go[3] = {0, 0, 0}, Gd[3] = {0, 0, 0};
      if (has_med) {
        Gd[0] = p->mdx[i], Gd[1] = p->mdy[i], Gd[2] = p->mdz[i];
        /* the ray starts at the camera centre: the medium's origin gradient
         * (0 unless cfg.medium_origin) moves it like the samples' */
        Go[0] = p->mox[i], Go[1] = p->moy[i], Go[2] = p->moz[i];
      }
      for (int64_t k = p->s.ray_start[i]; k < p->s.ray_start[i + 1]; k++) {
        double tm = 0.5 * ((double)p->s.t0[k] + p->s.t1[k]);
        double g[3] = {p->ggx[k], p->ggy[k], p->ggz[k]};
        for (int a = 0; a < 3; a++) Go[a] += g[a], Gd[a] += tm * g[a];
        if (vd) Gd[0] += p->gdx[k], Gd[1] += p->gdy[k], Gd[2] += p->gdz[k];
      }
      double gC[3], gD[3];
      matT_vec(Rn, Go, gC);
      for (int a = 0; a < 3; a++) gC[a] *= s;
      matT_vec(Rn, Gd, gD);
      size_t row = 3 * i + (size_t)c;
      if (J_t) {
        double gt[3];
        mat_vec(R, gC, gt);
        for (int a = 0; a < 3; a++) J_t[3 * row + a] = -gt[a];
      }
      if (J_q) {
        double gq[4], dot = 0;
        const double *dcam = p->dcam + 3 * i;
        for (int k = 0; k < 4; k++) {
          gq[k] = -bilin(t, dR[k], gC) + bilin(dcam, dR[k], gD);
          dot += gq[k] * q[k];
        }
        for (int k = 0; k < 4; k++) J_q[4 * row + k] = (gq[k] - dot * q[k]) / nq;
      }
    }
  }
  return ST_OK;
}

/* ------------------------------------------------------------------ Ceres blocks */

static int block_cb(void *user, const double q[4], const double t[3], double *r, double *J_q, double *J_t) {
  pose_block *b = user;
  st_pose_problem *p = b->p;
  int want_J = J_q || J_t, rc = 0;
  pthread_mutex_lock(&p->mu);
  int hit = p->have_cache && memcmp(p->cq, q, sizeof p->cq) == 0 && memcmp(p->ct, t, sizeof p->ct) == 0 &&
            (!want_J || p->cache_has_J);
  if (!hit) {
    rc = st_pose_residuals(p, q, t, p->r_cache, want_J ? p->jq_cache : NULL, want_J ? p->jt_cache : NULL);
    if (rc == ST_OK) {
      memcpy(p->cq, q, sizeof p->cq);
      memcpy(p->ct, t, sizeof p->ct);
      p->have_cache = 1;
      p->cache_has_J = want_J;
    } else {
      p->have_cache = 0;
    }
  }
  if (rc == ST_OK) {
    size_t m = 3 * b->count, r0 = 3 * b->first;
    memcpy(r, p->r_cache + r0, m * sizeof(double));
    if (J_q) memcpy(J_q, p->jq_cache + 4 * r0, 4 * m * sizeof(double));
    if (J_t) memcpy(J_t, p->jt_cache + 3 * r0, 3 * m * sizeof(double));
  }
  pthread_mutex_unlock(&p->mu);
  return rc;
}

int st_pose_add_to_ba(st_pose_problem *p, st_ba *ba, size_t pose, int ppb, double huber) {
  if (p->n == 0) return ST_OK;
  if (ppb < 1) ppb = 1;
  if (!p->r_cache) {
    p->r_cache = xmalloc(3 * p->n * sizeof(double));
    p->jq_cache = xmalloc(12 * p->n * sizeof(double));
    p->jt_cache = xmalloc(9 * p->n * sizeof(double));
    p->nblocks = (p->n + (size_t)ppb - 1) / (size_t)ppb;
    p->blocks = xmalloc(p->nblocks * sizeof(pose_block));
    if (!p->r_cache || !p->jq_cache || !p->jt_cache || !p->blocks)
      return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory");
    for (size_t k = 0; k < p->nblocks; k++) {
      p->blocks[k].p = p;
      p->blocks[k].first = k * (size_t)ppb;
      p->blocks[k].count = p->n - k * (size_t)ppb < (size_t)ppb ? p->n - k * (size_t)ppb : (size_t)ppb;
    }
  }
  p->have_cache = 0;
  for (size_t k = 0; k < p->nblocks; k++) {
    int rc = st_ba_add_pose_residuals(ba, pose, (int)(3 * p->blocks[k].count), block_cb, &p->blocks[k], huber);
    if (rc) return rc;
  }
  return ST_OK;
}

double st_pose_rotation_deg(const double qa[4], const double qb[4]) {
  double na = sqrt(qa[0] * qa[0] + qa[1] * qa[1] + qa[2] * qa[2] + qa[3] * qa[3]);
  double nb = sqrt(qb[0] * qb[0] + qb[1] * qb[1] + qb[2] * qb[2] + qb[3] * qb[3]);
  double d = fabs(qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]) / (na * nb);
  if (d > 1) d = 1;
  /* 2 acos(|<qa,qb>|) loses precision near 0; use atan2 of the sine part */
  double s2 = 1 - d * d;
  return 2.0 * atan2(sqrt(s2 > 0 ? s2 : 0), d) * 180.0 / M_PI;
}

/* ------------------------------------------------------------------ whole model */

#include <time.h>

#include "core/st_fs.h"

static double st_now_seconds_(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

void st_pose_refine_options_default(st_pose_refine_options *o) {
  memset(o, 0, sizeof *o);
  o->pixels_per_image = 2048;
  o->max_iterations = 50;
  o->rounds = 1;
  o->refine_intrinsics = 0;
  o->photometric_weight = 1.0;
  o->reprojection_weight = 1.0;
  o->huber = 0.05;
  o->cauchy_px = 1.0;
  o->min_gain = 0.01;
  o->rawnerf = 1;
  o->num_threads = 0;
  o->seed = 0;
  o->verbose = 0;
  st_march_config_default(&o->march);
}

void st_pose_report_free(st_pose_report *r) {
  if (!r) return;
  free(r->images);
  r->images = NULL;
  r->num_images = 0;
}

/* RMS of the unweighted linear residual of the last evaluation. */
static double last_rms(const st_pose_problem *p) {
  if (!p || !p->n) return 0.0;
  double s = 0;
  for (size_t c = 0; c < 3; c++)
    for (size_t i = 0; i < p->n; i++) {
      double d = (double)p->rgb[c * p->n + i] - p->target[c * p->n + i];
      s += d * d;
    }
  return sqrt(s / (3.0 * (double)p->n));
}

static int photo_eval(st_pose_problem *p, const double q[4], const double t[3], double *cost, double *rms) {
  *cost = 0, *rms = 0;
  if (!p || !p->n) return ST_OK;
  double *r = malloc(3 * p->n * sizeof(double));
  if (!r) return st_error_set(ST_ERR_NOMEM, "pose refinement: out of memory");
  int rc = st_pose_residuals(p, q, t, r, NULL, NULL);
  if (!rc) {
    for (size_t k = 0; k < 3 * p->n; k++) *cost += r[k] * r[k];
    *rms = last_rms(p);
  }
  free(r);
  return rc;
}

/* Reprojection RMSE (px) of image i's observations; *count observations. */
static double reproj_rmse(const st_model *m, size_t i, const double *q, const double *t, const double *xyz,
                          const int64_t *point_index, const st_camera *cams, size_t *count) {
  const st_image_rec *im = &m->images[i];
  const st_camera *cam = NULL;
  for (size_t c = 0; c < m->num_cameras; c++)
    if (cams[c].camera_id == im->camera_id) cam = &cams[c];
  double R[9], s = 0;
  size_t n = 0;
  st_quat_to_rotmat(q, R);
  for (uint64_t k = 0; k < im->num_points2D && cam; k++) {
    if (im->point3D_ids[k] == ST_INVALID_POINT3D_ID) continue;
    int64_t pi = point_index[k];
    if (pi < 0) continue;
    const double *X = xyz + 3 * pi;
    double xc[3], uv[2];
    mat_vec(R, X, xc);
    for (int a = 0; a < 3; a++) xc[a] += t[a];
    if (st_camera_project(cam, xc, uv) != ST_OK) continue;
    double du = uv[0] - im->xy[2 * k], dv = uv[1] - im->xy[2 * k + 1];
    s += du * du + dv * dv;
    n++;
  }
  st_error_clear();
  *count = n;
  return n ? sqrt(s / (double)n) : 0.0;
}

static int cmp_u64(const void *a, const void *b) {
  uint64_t x = *(const uint64_t *)a, y = *(const uint64_t *)b;
  return x < y ? -1 : x > y;
}

/* Camera centre C = -R^T t of a world-to-camera pose. */
static void pose_center(const double q[4], const double t[3], double C[3]) {
  double R[9];
  st_quat_to_rotmat(q, R);
  matT_vec(R, t, C);
  for (int a = 0; a < 3; a++) C[a] = -C[a];
}

/* Free points and reprojection residuals leave a similarity that only the
 * field can fix, and a young field fixes its scale weakly: a transect then
 * slides along itself (cameras and points scaled about the held camera,
 * reprojection unchanged).  The scale is the input's -- the frame the field
 * was trained in -- so the refined centres (q, t) and points are scaled
 * back about the held camera 0 to the input's (q0, t0) RMS distance from
 * it; reprojection is invariant under this, and a well-trained field has
 * kept the scale anyway (s ~ 1).  Returns the factor applied. */
static double restore_scale(size_t N, size_t NP, const double *q0, const double *t0, const double *q, double *t,
                            double *xyz) {
  double Cg[3], num = 0, den = 0;
  pose_center(q0, t0, Cg);
  for (size_t i = 1; i < N; i++) {
    double Ca[3], Cb[3];
    pose_center(q0 + 4 * i, t0 + 3 * i, Ca);
    pose_center(q + 4 * i, t + 3 * i, Cb);
    for (int a = 0; a < 3; a++) {
      double u = Ca[a] - Cg[a], v = Cb[a] - Cg[a];
      num += u * u, den += v * v;
    }
  }
  double sc = den > 0 && num > 0 ? sqrt(num / den) : 1.0;
  for (size_t i = 1; i < N; i++) {
    double C[3], R[9];
    pose_center(q + 4 * i, t + 3 * i, C);
    for (int a = 0; a < 3; a++) C[a] = Cg[a] + sc * (C[a] - Cg[a]);
    st_quat_to_rotmat(q + 4 * i, R);
    mat_vec(R, C, t + 3 * i);
    for (int a = 0; a < 3; a++) t[3 * i + a] = -t[3 * i + a];
  }
  for (size_t k = 0; k < NP; k++)
    for (int a = 0; a < 3; a++) xyz[3 * k + a] = Cg[a] + sc * (xyz[3 * k + a] - Cg[a]);
  return sc;
}

/* One Ceres solve over the poses q/t (in place) and the points xyz: the
 * photometric problems P[i] (NULL: none), the reprojection residuals of the
 * model's observations (pidx: observation -> point), image 0 held (the
 * gauge).  hold_poses: every pose (and the intrinsics) held, only the points
 * move (the skip rule's reference). */
static int build_and_solve(st_pose_problem **P, const st_model *model, st_camera *cams, int64_t **pidx, double *q,
                           double *t, double *xyz, const st_pose_refine_options *o, double wp, int hold_poses,
                           double t_start, st_ba_summary *sum) {
  const size_t N = model->num_images;
  st_ba *ba = NULL;
  int rc = st_ba_create(&ba, N, q, t);
  if (rc) return rc;
  for (size_t i = 0; i < N && !rc; i++)
    if (P[i]) rc = st_pose_add_to_ba(P[i], ba, i, 1, o->huber * sqrt(wp));
  if (!rc && o->reprojection_weight > 0) {
    /* intrinsics are marked before their first residual (st_ceres.h) */
    if (o->refine_intrinsics && !hold_poses)
      for (size_t c = 0; c < model->num_cameras && !rc; c++) rc = st_ba_refine_intrinsics(ba, &cams[c]);
    for (size_t i = 0; i < N && !rc; i++) {
      const st_image_rec *im = &model->images[i];
      st_camera *cam = NULL;
      for (size_t c = 0; c < model->num_cameras; c++)
        if (cams[c].camera_id == im->camera_id) cam = &cams[c];
      if (!cam) continue;
      for (uint64_t k = 0; k < im->num_points2D && !rc; k++)
        if (pidx[i][k] >= 0) rc = st_ba_add_reprojection(ba, i, cam, xyz + 3 * pidx[i][k], im->xy + 2 * k, o->cauchy_px);
    }
    /* without photometric terms nothing else fixes the scale: hold the points */
    if (o->photometric_weight <= 0) st_ba_set_points_constant(ba, 1);
  }
  for (size_t i = 0; i < (hold_poses ? N : 1); i++) st_ba_set_pose_constant(ba, i);
  if (!rc) {
    st_ba_options bo;
    st_ba_options_default(&bo);
    bo.max_iterations = o->max_iterations;
    bo.num_threads = o->num_threads;
    bo.verbose = o->verbose;
    if (o->max_time_s > 0) {
      /* what is left of the call's budget; at least a moment, so that a
       * solve still reports its initial cost */
      double left = o->max_time_s - (st_now_seconds_() - t_start);
      bo.max_time_s = left > 1e-3 ? left : 1e-3;
    }
    rc = st_ba_solve(ba, &bo, sum);
  }
  st_ba_free(ba);
  return rc;
}

int st_pose_refine_model(const st_field *f, const st_occupancy *occ, const st_dataset *ds, st_model *model,
                         const st_pose_refine_options *o, st_pose_report *rep) {
  memset(rep, 0, sizeof *rep);
  const st_model *dm = st_dataset_model(ds);
  const size_t N = model->num_images, NP = model->num_points;
  if (dm->num_images != N)
    return st_error_set(ST_ERR_ARG, "pose refinement: model has %zu images, dataset %zu", N, dm->num_images);
  if (N == 0) return st_error_set(ST_ERR_ARG, "pose refinement: no images");
  const st_scene_norm *norm = st_dataset_get_norm(ds);
  double t0 = st_now_seconds_();
  int rc = ST_OK;
  st_pose_problem **P = calloc(N, sizeof *P);
  double *q = malloc(4 * N * sizeof(double)), *t = malloc(3 * N * sizeof(double));
  double *q0 = malloc(4 * N * sizeof(double)), *t0v = malloc(3 * N * sizeof(double));
  double *xyz = malloc(3 * (NP ? NP : 1) * sizeof(double));
  st_camera *cams = malloc((model->num_cameras ? model->num_cameras : 1) * sizeof(st_camera));
  int64_t **pidx = calloc(N, sizeof *pidx);
  uint64_t *ids = malloc(2 * (NP ? NP : 1) * sizeof(uint64_t));
  rep->images = calloc(N, sizeof *rep->images);
  rep->num_images = N;
  float *buf = NULL;
  double *uv = NULL;
  if (!P || !q || !t || !q0 || !t0v || !xyz || !cams || !pidx || !ids || !rep->images) {
    rc = st_error_set(ST_ERR_NOMEM, "pose refinement: out of memory");
    goto done;
  }
  memcpy(cams, model->cameras, model->num_cameras * sizeof(st_camera));
  for (size_t i = 0; i < N; i++) {
    memcpy(q + 4 * i, model->images[i].qvec, 4 * sizeof(double));
    memcpy(t + 3 * i, model->images[i].tvec, 3 * sizeof(double));
  }
  memcpy(q0, q, 4 * N * sizeof(double));
  memcpy(t0v, t, 3 * N * sizeof(double));
  for (size_t k = 0; k < NP; k++) {
    memcpy(xyz + 3 * k, model->points[k].xyz, 3 * sizeof(double));
    ids[2 * k] = model->points[k].point3D_id, ids[2 * k + 1] = k;
  }
  qsort(ids, NP, 2 * sizeof(uint64_t), cmp_u64);
  /* observation -> point index */
  for (size_t i = 0; i < N; i++) {
    const st_image_rec *im = &model->images[i];
    pidx[i] = malloc((im->num_points2D ? im->num_points2D : 1) * sizeof(int64_t));
    if (!pidx[i]) {
      rc = st_error_set(ST_ERR_NOMEM, "pose refinement: out of memory");
      goto done;
    }
    for (uint64_t k = 0; k < im->num_points2D; k++) {
      pidx[i][k] = -1;
      uint64_t id = im->point3D_ids[k];
      if (id == ST_INVALID_POINT3D_ID) continue;
      size_t lo = 0, hi = NP;
      while (lo < hi) {
        size_t mid = (lo + hi) / 2;
        if (ids[2 * mid] < id) lo = mid + 1; else hi = mid;
      }
      if (lo < NP && ids[2 * lo] == id) pidx[i][k] = (int64_t)ids[2 * lo + 1];
    }
  }
  /* photometric problems: pixels drawn once per training view */
  const double wr = o->reprojection_weight > 0 ? o->reprojection_weight : 1.0;
  const double wp = o->photometric_weight / wr; /* Ceres' minimiser is invariant to a global cost scale */
  const size_t npix = o->pixels_per_image > 0 ? (size_t)o->pixels_per_image : 1;
  buf = malloc(3 * npix * sizeof(float));
  uv = malloc(2 * npix * sizeof(double));
  if (!buf || !uv) {
    rc = st_error_set(ST_ERR_NOMEM, "pose refinement: out of memory");
    goto done;
  }
  st_pose_options po;
  st_pose_options_default(&po);
  po.weight = wp;
  po.rawnerf = o->rawnerf;
  po.march = o->march;
  po.march.jitter = 0;
  for (size_t i = 0; i < N; i++) {
    st_pose_image_report *ir = &rep->images[i];
    const st_image_rec *im = &model->images[i];
    ir->image_id = im->image_id;
    snprintf(ir->name, sizeof ir->name, "%s", im->name);
    if (o->photometric_weight <= 0 || st_dataset_is_test(ds, i)) continue;
    float *pix = NULL;
    int w = 0, h = 0;
    if (st_dataset_image_pixels(ds, i, &pix, &w, &h) != ST_OK) {
      st_error_clear();
      continue;
    }
    const st_camera *cam = st_model_find_camera(dm, im->camera_id);
    st_rng rng;
    st_rng_seed(&rng, o->seed, 1000 + i);
    size_t wh = (size_t)w * (size_t)h;
    for (size_t k = 0; k < npix; k++) {
      uint32_t id = (uint32_t)(((uint64_t)st_rng_u32(&rng) * wh) >> 32);
      uint32_t x = id % (uint32_t)w, y = id / (uint32_t)w;
      uv[2 * k] = x + 0.5, uv[2 * k + 1] = y + 0.5;
      for (int c = 0; c < 3; c++) buf[(size_t)c * npix + k] = pix[(size_t)c * wh + id];
    }
    free(pix);
    float nearv, farv;
    st_dataset_near_far(ds, i, &nearv, &farv);
    if ((rc = st_pose_problem_create(&P[i], f, occ, norm, cam, npix, uv, buf, nearv, farv, &po))) goto done;
    ir->photometric = 1;
    ir->pixels = P[i]->n;
  }
  /* before */
  for (size_t i = 0; i < N; i++) {
    double c, r;
    if (P[i]) {
      if ((rc = photo_eval(P[i], q + 4 * i, t + 3 * i, &c, &r))) goto done;
      rep->photo_cost_before += c;
      rep->images[i].photo_before = r;
    }
    rep->images[i].reproj_rmse_before =
        reproj_rmse(model, i, q + 4 * i, t + 3 * i, xyz, pidx[i], cams, &rep->images[i].observations);
  }
  /* The skip rule's reference: the input poses with the points re-fitted
   * to them (poses held, points free).  Points triangulated by SfM's own
   * BA are already near that; the linear ones of a re-triangulation are
   * not, and a gain measured from the raw start would credit the poses with
   * the points' polish.  Without reprojection residuals (or with the points
   * held) it is the plain initial cost. */
  double ref_cost = -1;
  if (o->reprojection_weight > 0 && o->photometric_weight > 0 && NP > 0) {
    double *xr = malloc(3 * NP * sizeof(double));
    if (!xr) {
      rc = st_error_set(ST_ERR_NOMEM, "pose refinement: out of memory");
      goto done;
    }
    memcpy(xr, xyz, 3 * NP * sizeof(double));
    st_ba_summary sum;
    rc = build_and_solve(P, model, cams, pidx, q, t, xr, o, wp, 1, t0, &sum);
    free(xr);
    if (rc) goto done;
    ref_cost = sum.final_cost;
    if (o->verbose) fprintf(stderr, "pose refinement: cost at the input poses %.6g (points re-fitted: %.6g)\n",
                            sum.initial_cost, sum.final_cost);
  }
  for (int round = 0; round < (o->rounds > 0 ? o->rounds : 1); round++) {
    rep->images[0].fixed = 1;
    st_ba_summary sum;
    if ((rc = build_and_solve(P, model, cams, pidx, q, t, xyz, o, wp, 0, t0, &sum))) goto done;
    if (round == 0 && ref_cost < 0) ref_cost = sum.initial_cost;
    /* free points leave the scale to the field (restore_scale) */
    if (o->reprojection_weight > 0 && o->photometric_weight > 0 && NP > 0 && N > 1) {
      double sc = restore_scale(N, NP, q0, t0v, q, t, xyz);
      if (o->verbose) fprintf(stderr, "pose refinement round %d: frame scale restored (x%.6g)\n", round + 1, sc);
    }
    rep->rounds_run = round + 1;
    rep->iterations += sum.iterations;
    double after = 0;
    for (size_t i = 0; i < N; i++) {
      double c, r;
      if (P[i]) {
        if ((rc = photo_eval(P[i], q + 4 * i, t + 3 * i, &c, &r))) goto done;
        after += c;
      }
    }
    if (o->verbose) fprintf(stderr, "pose refinement round %d: photometric cost %.6g -> %.6g (%s)\n", round + 1,
                            rep->photo_cost_before, after, sum.message);
    if (round == 0) {
      /* the gain is that of the whole (robust) cost the BA minimises: with
       * SfM tracks, poses pulled back onto them first RAISE the photometric
       * cost of a field that was fitted to the wrong poses */
      rep->gain = ref_cost > 0 ? (ref_cost - sum.final_cost) / ref_cost : 0.0;
      if (rep->gain < o->min_gain) {
        rep->skipped = 1;
        snprintf(rep->message, sizeof rep->message,
                 "skipped: refinement lowered the cost by %.3g%% (< %.3g%%); input poses kept",
                 100 * rep->gain, 100 * o->min_gain);
        memcpy(q, q0, 4 * N * sizeof(double));
        memcpy(t, t0v, 3 * N * sizeof(double));
        for (size_t k = 0; k < NP; k++) memcpy(xyz + 3 * k, model->points[k].xyz, 3 * sizeof(double));
        memcpy(cams, model->cameras, model->num_cameras * sizeof(st_camera));
        break;
      }
    }
  }
  /* after */
  for (size_t i = 0; i < N; i++) {
    st_pose_image_report *ir = &rep->images[i];
    double c = 0, r = 0;
    if (P[i]) {
      if ((rc = photo_eval(P[i], q + 4 * i, t + 3 * i, &c, &r))) goto done;
      rep->photo_cost_after += c;
      ir->photo_after = r;
    }
    size_t cnt;
    ir->reproj_rmse_after = reproj_rmse(model, i, q + 4 * i, t + 3 * i, xyz, pidx[i], cams, &cnt);
    ir->rot_change_deg = st_pose_rotation_deg(q0 + 4 * i, q + 4 * i);
    double Ca[3], Cb[3];
    pose_center(q0 + 4 * i, t0v + 3 * i, Ca);
    pose_center(q + 4 * i, t + 3 * i, Cb);
    ir->center_change = sqrt((Ca[0] - Cb[0]) * (Ca[0] - Cb[0]) + (Ca[1] - Cb[1]) * (Ca[1] - Cb[1]) +
                             (Ca[2] - Cb[2]) * (Ca[2] - Cb[2]));
  }
  if (!rep->skipped) {
    for (size_t i = 0; i < N; i++) {
      double *qq = q + 4 * i, n = sqrt(qq[0] * qq[0] + qq[1] * qq[1] + qq[2] * qq[2] + qq[3] * qq[3]);
      for (int k = 0; k < 4; k++) model->images[i].qvec[k] = qq[k] / n;
      memcpy(model->images[i].tvec, t + 3 * i, 3 * sizeof(double));
    }
    for (size_t k = 0; k < NP; k++) memcpy(model->points[k].xyz, xyz + 3 * k, 3 * sizeof(double));
    memcpy(model->cameras, cams, model->num_cameras * sizeof(st_camera));
    int any_photo = 0;
    for (size_t i = 0; i < N; i++) any_photo |= P[i] != NULL;
    if (any_photo)
      snprintf(rep->message, sizeof rep->message, "refined: cost lowered by %.3g%%, photometric cost %.6g -> %.6g",
               100 * rep->gain, rep->photo_cost_before, rep->photo_cost_after);
    else
      snprintf(rep->message, sizeof rep->message, "refined: reprojection cost lowered by %.3g%%", 100 * rep->gain);
  }
  rep->seconds = st_now_seconds_() - t0;
done:
  if (P)
    for (size_t i = 0; i < N; i++) st_pose_problem_free(P[i]);
  if (pidx)
    for (size_t i = 0; i < N; i++) free(pidx[i]);
  free(P), free(q), free(t), free(q0), free(t0v), free(xyz), free(cams), free(pidx), free(ids), free(buf), free(uv);
  if (rc) st_pose_report_free(rep);
  return rc;
}

static void json_str(FILE *fp, const char *s) {
  fputc('"', fp);
  for (; *s; s++) {
    unsigned char c = (unsigned char)*s;
    if (c == '"' || c == '\\')
      fprintf(fp, "\\%c", c);
    else if (c < 0x20)
      fprintf(fp, "\\u%04x", c);
    else
      fputc(c, fp);
  }
  fputc('"', fp);
}

int st_pose_report_write_json(const st_pose_report *r, const char *path) {
  st_afile *af = NULL;
  int rc = st_afile_open(&af, path);
  if (rc) return rc;
  FILE *fp = st_afile_fp(af);
  fprintf(fp, "{\n  \"skipped\": %s,\n  \"message\": ", r->skipped ? "true" : "false");
  json_str(fp, r->message);
  fprintf(fp, ",\n");
  fprintf(fp, "  \"photometric_cost_before\": %.9g,\n  \"photometric_cost_after\": %.9g,\n  \"gain\": %.9g,\n",
          r->photo_cost_before, r->photo_cost_after, r->gain);
  fprintf(fp, "  \"rounds\": %d,\n  \"iterations\": %d,\n  \"seconds\": %.3f,\n  \"images\": [\n", r->rounds_run,
          r->iterations, r->seconds);
  for (size_t i = 0; i < r->num_images; i++) {
    const st_pose_image_report *e = &r->images[i];
    fprintf(fp, "    {\"image_id\": %u, \"name\": ", e->image_id);
    json_str(fp, e->name);
    fprintf(fp, ", ");
    fprintf(fp,
            "\"photometric\": %s, \"fixed\": %s, \"pixels\": %zu, "
            "\"photometric_rms_before\": %.9g, \"photometric_rms_after\": %.9g, \"reprojection_rmse_before\": %.9g, "
            "\"reprojection_rmse_after\": %.9g, \"observations\": %zu, \"rotation_change_deg\": %.9g, "
            "\"center_change\": %.9g}%s\n",
            e->photometric ? "true" : "false", e->fixed ? "true" : "false", e->pixels,
            e->photo_before, e->photo_after, e->reproj_rmse_before, e->reproj_rmse_after, e->observations,
            e->rot_change_deg, e->center_change, i + 1 < r->num_images ? "," : "");
  }
  fprintf(fp, "  ]\n}\n");
  return st_afile_commit(af);
}

int st_pose_report_write_csv(const st_pose_report *r, const char *path) {
  st_afile *af = NULL;
  int rc = st_afile_open(&af, path);
  if (rc) return rc;
  FILE *fp = st_afile_fp(af);
  fprintf(fp, "image_id,name,photometric,fixed,pixels,photometric_rms_before,photometric_rms_after,"
              "reprojection_rmse_before,reprojection_rmse_after,observations,rotation_change_deg,center_change\n");
  for (size_t i = 0; i < r->num_images; i++) {
    const st_pose_image_report *e = &r->images[i];
    fprintf(fp, "%u,%s,%d,%d,%zu,%.9g,%.9g,%.9g,%.9g,%zu,%.9g,%.9g\n", e->image_id, e->name, e->photometric,
            e->fixed, e->pixels, e->photo_before, e->photo_after, e->reproj_rmse_before, e->reproj_rmse_after,
            e->observations, e->rot_change_deg, e->center_change);
  }
  return st_afile_commit(af);
}
