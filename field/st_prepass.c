#include "field/st_prepass.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

/* One round: the samples of the rays still open, their features, densities,
 * which caller ray each round ray is, and how many of its samples it keeps. */
typedef struct {
  st_samples s;
  float *enc, *sigma;
  size_t cap;       /* samples enc / sigma hold */
  uint32_t *ray;    /* caller ray of each round ray */
  int64_t *keep;    /* samples kept of each round ray */
  size_t cap_rays;
} round_t;

#define MAX_ROUNDS 64

struct st_prepass {
  round_t r[MAX_ROUNDS];
  size_t cap_rays;    /* the per-caller-ray arrays below */
  uint32_t *open;     /* caller ray of each open ray */
  float *ray;         /* 8 * cap_rays: ox oy oz dx dy dz near far of the open rays, compacted */
  double *tau;        /* optical depth so far, per caller ray */
  int64_t *fill;      /* samples written so far to the output, per caller ray */
  float *enc, *sigma; /* the kept samples' features [E][cap_out] and densities */
  size_t cap_out;
};

int st_prepass_create(st_prepass **out) {
  st_prepass *p = calloc(1, sizeof *p);
  if (!p) return st_error_set(ST_ERR_NOMEM, "pre-pass: out of memory");
  for (int k = 0; k < MAX_ROUNDS; k++) st_samples_init(&p->r[k].s);
  *out = p;
  return ST_OK;
}

void st_prepass_free(st_prepass *p) {
  if (!p) return;
  for (int k = 0; k < MAX_ROUNDS; k++) {
    round_t *R = &p->r[k];
    st_samples_free(&R->s);
    free(R->enc), free(R->sigma), free(R->ray), free(R->keep);
  }
  free(p->open), free(p->ray), free(p->tau), free(p->fill), free(p->enc), free(p->sigma);
  free(p);
}

const float *st_prepass_features(const st_prepass *p) { return p->enc; }
const float *st_prepass_sigma(const st_prepass *p) { return p->sigma; }

/* realloc that leaves *q alone on failure */
static int grow(void **q, size_t bytes) {
  void *x = realloc(*q, bytes ? bytes : 1);
  if (!x) return -1;
  *q = x;
  return 0;
}

static int reserve_rays(st_prepass *p, size_t n) {
  if (n <= p->cap_rays) return ST_OK;
  size_t cap = n + n / 4 + 64;
  if (grow((void **)&p->open, cap * sizeof *p->open) || grow((void **)&p->ray, 8 * cap * sizeof *p->ray) ||
      grow((void **)&p->tau, cap * sizeof *p->tau) || grow((void **)&p->fill, cap * sizeof *p->fill))
    return st_error_set(ST_ERR_NOMEM, "pre-pass: out of memory for %zu rays", n);
  p->cap_rays = cap;
  return ST_OK;
}

static int reserve_round(round_t *R, size_t nrays, size_t ns, size_t E) {
  if (nrays > R->cap_rays) {
    size_t cap = nrays + nrays / 4 + 64;
    if (grow((void **)&R->ray, cap * sizeof *R->ray) || grow((void **)&R->keep, cap * sizeof *R->keep))
      return st_error_set(ST_ERR_NOMEM, "pre-pass: out of memory for %zu rays", nrays);
    R->cap_rays = cap;
  }
  if (ns > R->cap) {
    size_t cap = ns + ns / 4 + 1024;
    if (grow((void **)&R->enc, E * cap * sizeof *R->enc) || grow((void **)&R->sigma, cap * sizeof *R->sigma))
      return st_error_set(ST_ERR_NOMEM, "pre-pass: out of memory for %zu samples", ns);
    R->cap = cap;
  }
  return ST_OK;
}

int st_prepass_march(st_prepass *p, const st_field *f, st_field_ws *ws, const st_occupancy *occ,
                     const st_march_config *mc, int stage, size_t n, const float *ox, const float *oy,
                     const float *oz, const float *dx, const float *dy, const float *dz, const float *near,
                     const float *far, float t_min, st_rng *rng, st_samples *out, size_t *marched) {
  if (!p || !f || !ws || !occ || !mc || !out || !rng || stage <= 0 || mc->max_samples_per_ray < 0)
    return st_error_set(ST_ERR_ARG, "pre-pass: invalid argument (stage %d)", stage);
  if (marched) *marched = 0;
  out->nrays = out->nsamples = 0;
  if (n > UINT32_MAX) return st_error_set(ST_ERR_ARG, "pre-pass: %zu rays exceed the 32-bit ray index", n);
  int rc = reserve_rays(p, n);
  if (rc) return rc;
  const size_t E = st_field_enc_dim(f);
  const double lim = t_min > 0.f ? -log((double)t_min) : INFINITY;
  const int64_t total = mc->max_samples_per_ray;
  st_march_config sc = *mc;
  const size_t C = p->cap_rays;
  float *rox = p->ray, *roy = rox + C, *roz = roy + C, *rdx = roz + C, *rdy = rdx + C, *rdz = rdy + C;
  float *rnear = rdz + C, *rfar = rnear + C;
  size_t nopen = n;
  for (size_t i = 0; i < n; i++) {
    p->tau[i] = 0.0;
    p->fill[i] = 0;
    p->open[i] = (uint32_t)i;
    rox[i] = ox[i], roy[i] = oy[i], roz[i] = oz[i], rdx[i] = dx[i], rdy[i] = dy[i], rdz[i] = dz[i];
    rnear[i] = near[i], rfar[i] = far[i];
  }
  /* every open ray filled every round's cap so far, so they share `count` */
  int64_t count = 0;
  int nround = 0;
  size_t kept = 0;
  while (nopen > 0 && count < total) {
    if (nround == MAX_ROUNDS) return st_error_set(ST_ERR_STATE, "pre-pass: more than %d rounds", MAX_ROUNDS);
    round_t *R = &p->r[nround++];
    int64_t cap = total - count < stage ? total - count : stage;
    sc.max_samples_per_ray = (int)cap;
    if ((rc = st_march_rays(occ, &sc, nopen, rox, roy, roz, rdx, rdy, rdz, rnear, rfar, rng, &R->s))) return rc;
    const st_samples *s = &R->s;
    size_t ns = s->nsamples;
    /* features at the field workspace's padded stride (st_field_ws_ld: no
     * power-of-two rows for the density MLP to thrash one cache set with) */
    const size_t ld = st_field_ws_ld(ns);
    if ((rc = reserve_round(R, nopen, ld, E))) return rc;
    if (ns && ((rc = st_field_encode(f, ws, ns, s->gx, s->gy, s->gz, R->enc, ld)) ||
               (rc = st_field_density_encoded(f, ws, ns, R->enc, ld, R->sigma))))
      return rc;
    if (marched) *marched += ns;
    /* compaction of the open rays is in place (k <= j) */
    size_t k = 0;
    for (size_t j = 0; j < nopen; j++) {
      size_t i = p->open[j];
      int64_t a = s->ray_start[j], b = s->ray_start[j + 1], q = a;
      double tau = p->tau[i];
      int done = 0;
      for (; q < b; q++) {
        double st = (double)R->sigma[q] * ((double)s->t1[q] - (double)s->t0[q]);
        if (st > 0) tau += st;
        if (tau > lim) { /* samples after q would be dropped: exp(-tau) < t_min */
          done = 1;
          q++;
          break;
        }
      }
      R->ray[j] = (uint32_t)i;
      R->keep[j] = q - a;
      kept += (size_t)(q - a);
      p->tau[i] = tau;
      if (done || b - a < cap) continue; /* cut, or the march reached far */
      p->open[k] = (uint32_t)i;
      rox[k] = rox[j], roy[k] = roy[j], roz[k] = roz[j], rdx[k] = rdx[j], rdy[k] = rdy[j], rdz[k] = rdz[j];
      /* resume at the last interval's end (a new run for the marcher) */
      rnear[k] = s->t1[b - 1], rfar[k] = rfar[j];
      k++;
    }
    nopen = k;
    count += cap;
    /* the rays left open are the long transparent ones: fewer, longer
     * rounds, growing by half (the overshoot past a cut is at most a round:
     * doubling wasted 12% more density evaluations for the same kept
     * samples, session 9: 8% slower iterations); past 8 rounds (a cap far
     * above the default 1024) the growth goes on, so MAX_ROUNDS bounds any
     * int cap (256 * 1.5^39 > 2^31) */
    if ((stage < 256 || nround >= 8) && stage < (1 << 29)) stage += (stage + 1) / 2;
  }

  /* assembly: each caller ray's kept segments, round after round */
  if ((rc = st_samples_reserve(out, n, kept))) return rc;
  if (kept > p->cap_out) {
    size_t cap = kept + kept / 4 + 1024;
    if (grow((void **)&p->enc, E * cap * sizeof *p->enc) || grow((void **)&p->sigma, cap * sizeof *p->sigma))
      return st_error_set(ST_ERR_NOMEM, "pre-pass: out of memory for %zu samples", kept);
    p->cap_out = cap;
  }
  int64_t *rs = out->ray_start;
  for (size_t i = 0; i <= n; i++) rs[i] = 0;
  for (int r = 0; r < nround; r++)
    for (size_t j = 0; j < p->r[r].s.nrays; j++) rs[p->r[r].ray[j] + 1] += p->r[r].keep[j];
  for (size_t i = 0; i < n; i++) rs[i + 1] += rs[i];
  for (int r = 0; r < nround; r++) {
    const round_t *R = &p->r[r];
    const st_samples *s = &R->s;
    size_t ld = st_field_ws_ld(s->nsamples);
    /* a round holds each ray once, so the rays' segments (and fill[i]) are
     * disjoint: copied in parallel (serial, the copies of samples and
     * features here, in the trainer and into the field's workspace took ~5%
     * of the main thread in a 2-thread fern profile while the other spun) */
    const long long nrr = (long long)s->nrays;
#pragma omp parallel for schedule(dynamic, 16)
    for (long long jj = 0; jj < nrr; jj++) {
      size_t j = (size_t)jj;
      size_t i = R->ray[j], len = (size_t)R->keep[j], src = (size_t)s->ray_start[j];
      if (!len) continue;
      size_t dst = (size_t)(rs[i] + p->fill[i]);
      p->fill[i] += (int64_t)len;
      memcpy(out->t0 + dst, s->t0 + src, len * sizeof(float));
      memcpy(out->t1 + dst, s->t1 + src, len * sizeof(float));
      memcpy(out->gx + dst, s->gx + src, len * sizeof(float));
      memcpy(out->gy + dst, s->gy + src, len * sizeof(float));
      memcpy(out->gz + dst, s->gz + src, len * sizeof(float));
      memcpy(p->sigma + dst, R->sigma + src, len * sizeof(float));
      for (size_t q = 0; q < len; q++) out->ray_index[dst + q] = (uint32_t)i;
      for (size_t e = 0; e < E; e++) memcpy(p->enc + e * kept + dst, R->enc + e * ld + src, len * sizeof(float));
    }
  }
  out->nrays = n;
  out->nsamples = kept;
  return ST_OK;
}
