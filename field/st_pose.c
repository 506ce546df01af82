/* Photometric pose residuals and their analytic Jacobians (st_pose.h). */
#include "field/st_pose.h"

#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field_grad.h"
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
  float *med, *d_med, *rgb, *d_rgb, *mdx, *mdy, *mdz; /* per ray */
  st_field_ws *ws;
  size_t ws_cap;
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
  p->med = xmalloc((2 * ST_MED_NCH + 6 + 3) * n * sizeof(float));
  if (!p->ox || !p->dn || !p->med) {
    st_pose_problem_free(p);
    return st_error_set(ST_ERR_NOMEM, "pose problem: out of memory");
  }
  p->oy = p->ox + n, p->oz = p->oy + n, p->dx = p->oz + n, p->dy = p->dx + n, p->dz = p->dy + n;
  p->nearv = p->dz + n, p->farv = p->nearv + n;
  p->d_med = p->med + ST_MED_NCH * n, p->rgb = p->d_med + ST_MED_NCH * n, p->d_rgb = p->rgb + 3 * n;
  p->mdx = p->d_rgb + 3 * n, p->mdy = p->mdx + n, p->mdz = p->mdy + n;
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
  if (!p->ws || p->ws_cap < p->cap) {
    st_field_ws_free(p->ws);
    p->ws = NULL;
    int rc = st_field_ws_create(&p->ws, p->f, p->cap, p->n ? p->n : 1);
    if (rc) return rc;
    p->ws_cap = p->cap;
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
    if ((rc = st_march_rays(p->occ, &p->opt.march, n, p->ox, p->oy, p->oz, p->dx, p->dy, p->dz, p->nearv, p->farv,
                            &p->rng, &p->s)))
      return rc;
    if ((rc = ensure_samples(p, p->s.nsamples))) return rc;
    if (p->opt.t_min > 0 && p->s.nsamples) {
      if ((rc = st_field_density(p->f, p->ws, p->s.nsamples, p->s.gx, p->s.gy, p->s.gz, p->sigma))) return rc;
      st_samples_truncate(&p->s, p->sigma, p->opt.t_min);
    }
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
  if (ns && (rc = st_field_forward(p->f, p->ws, ns, p->gx, p->gy, p->gz, vd ? p->sdx : NULL, vd ? p->sdy : NULL,
                                   vd ? p->sdz : NULL, p->sigma, p->cr, p->cg, p->cb)))
    return rc;
  if (has_med && (rc = st_medium_forward(p->f, p->ws, n, p->dx, p->dy, p->dz, p->med))) return rc;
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
      if ((rc = st_medium_input_grad(p->f, n, p->dx, p->dy, p->dz, p->d_med, p->mdx, p->mdy, p->mdz))) return rc;
    }
    for (size_t i = 0; i < n; i++) {
      double Go[3] = {0, 0, 0}, Gd[3] = {0, 0, 0};
      if (has_med) Gd[0] = p->mdx[i], Gd[1] = p->mdy[i], Gd[2] = p->mdz[i];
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
