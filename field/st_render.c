/* Volume rendering with the medium (paper eq. 22), forward and backward.
 *
 * One per-ray core serves the float and the double API: inputs are read
 * through ld() and outputs written through st(), which convert per value, and
 * everything in between is double.  So the production float path and the
 * double path used by the finite-difference tests are literally the same
 * arithmetic, and accumulating in double costs nothing measurable next to the
 * exp() calls.  docs/rendering.md has the equations and the derivation of the
 * backward pass. */
#include "field/st_render.h"

#include <math.h>
#include <omp.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "field/st_field.h"

#define LN2 0.69314718055994530942

/* ------------------------------------------------------------------ */
/* generic element access                                              */

typedef struct {
  int dbl; /* 1: arrays are double, 0: float */
  size_t nrays;
  const int64_t *ray_start;
  const void *t0, *t1, *sigma, *c[3], *med, *far;
  double water_min; /* > 0: rays with water contrast below it render as open water from the onset */
} gin;

typedef struct {
  void *rgb, *clean, *direct, *backscatter, *trans, *depth, *median, *opacity, *contrast;
} gout;

/* The generic views of a public input / output (float or double twin). */
#define GIN(dbl_, in_, water_min_)                                                                                \
  {(dbl_), (in_)->nrays, (in_)->ray_start, (in_)->t0, (in_)->t1, (in_)->sigma, {(in_)->r, (in_)->g, (in_)->b}, \
   (in_)->med, (in_)->far, (water_min_)}
#define GOUT(out_)                                                                                                \
  {(out_)->rgb,   (out_)->clean,        (out_)->direct,  (out_)->backscatter, (out_)->trans,                     \
   (out_)->depth, (out_)->depth_median, (out_)->opacity, (out_)->contrast}

typedef struct {
  void *d_sigma, *d_c[3], *d_med;
} ggrad;

static inline double ld(const void *p, int64_t i, int dbl) {
  return dbl ? ((const double *)p)[i] : (double)((const float *)p)[i];
}
static inline void st(void *p, int64_t i, double v, int dbl) {
  if (!p) return;
  if (dbl)
    ((double *)p)[i] = v;
  else
    ((float *)p)[i] = (float)v;
}

/* ------------------------------------------------------------------ */
/* closed-form medium pieces                                           */

/* e^{-x} and 1 - e^{-x} (x >= 0) from one libm call: expm1 while the
 * complement is small (exact for tiny x), exp once it is not (1 + expm1
 * would lose e^{-x}'s relative precision as it underflows). */
static inline void exp_pair(double x, double *e, double *om) {
  if (x < 0.5) {
    double m = expm1(-x);
    *e = 1.0 + m, *om = -m;
  } else {
    double v = exp(-x);
    *e = v, *om = 1.0 - v;
  }
}

/* The medium piece from p to p + L, e^{-sb p} - e^{-sb (p+L)}, written as
 * seg = E (1 - e^{-sb L}) with E = e^{-sb p} carried along the ray as a
 * running product, so a piece costs one libm call (exp_pair) and is exact
 * for tiny L; and, if dseg, its derivative by sb,
 * E (L e^{-sb L} - p (1 - e^{-sb L})).  L <= 0: 0.  L = +inf: seg = E
 * without ever forming inf * 0, dseg = -p E (the first term vanishes).
 * sb == 0 means no medium at all: the piece is 0 even for L = inf, and with
 * L = inf its derivative 0 too (the value jumps from 0 to E there: no finite
 * derivative).  Returns e^{-sb L}, the factor that advances E past the
 * piece.  The product's rounding grows with the sample count, ~1e-13
 * relative at 1000 samples. */
static inline double med_piece(double sb, double p, double L, double E, double *seg, double *dseg) {
  if (!(L > 0.0)) {
    *seg = 0.0;
    if (dseg) *dseg = 0.0;
    return 1.0;
  }
  if (isinf(L)) {
    *seg = sb > 0.0 ? E : 0.0;
    if (dseg) *dseg = sb > 0.0 ? -p * E : 0.0;
    return sb > 0.0 ? 0.0 : 1.0;
  }
  double e, om;
  exp_pair(sb * L, &e, &om); /* sb == 0: e = 1, om = 0 */
  *seg = E * om;
  if (dseg) *dseg = E * (L * e - p * om);
  return e;
}

/* tau = sigma delta, with delta == 0 giving 0 even for sigma = inf. */
static inline double tau_of(double sigma, double delta) { return (delta > 0.0 && sigma > 0.0) ? sigma * delta : 0.0; }

/* ------------------------------------------------------------------ */
/* the transmittance prior                                             */

/* P(T) = -log(6 e^{-|1-T|/0.1} + e^{-|T|/0.1}) as a log-sum-exp of
 * x1 = log 6 - 10|1-T| and x2 = -10|T|.  Subgradient: sign(0) = +1 for both
 * kinks, i.e. at T = 0 and T = 1 the derivative is the one-sided limit from
 * inside [0,1], where every real transmittance lies. */
double st_prior_value(double T, double *dP_dT) {
  const double log6 = 1.79175946922805500081;
  double u = 1.0 - T;
  double s1 = u >= 0.0 ? 1.0 : -1.0, s2 = T >= 0.0 ? 1.0 : -1.0;
  double x1 = log6 - 10.0 * fabs(u), x2 = -10.0 * fabs(T);
  double m = x1 > x2 ? x1 : x2, lo = x1 > x2 ? x2 : x1;
  double q = exp(lo - m); /* in (0, 1] */
  double lse = m + log1p(q);
  if (dP_dT) {
    /* the softmax weights e^{x - lse} of x1 and x2 from q alone: the
     * larger's is 1 / (1 + q), the other's q / (1 + q) (two exp() calls a
     * sample fewer in the backward) */
    double ph = 1.0 / (1.0 + q), pl = q * ph;
    double p1 = x1 > x2 ? ph : pl, p2 = x1 > x2 ? pl : ph;
    /* dx1/dT = 10 sign(1-T), dx2/dT = -10 sign(T) */
    *dP_dT = -10.0 * (p1 * s1 - p2 * s2);
  }
  return -lse;
}

/* ------------------------------------------------------------------ */
/* validation                                                          */

typedef struct {
  int code;        /* 0 = fine */
  int64_t sample;  /* index within the ray, -1 = per-ray value */
  const char *what;
} vfail;

static vfail validate_ray(const gin *in, size_t r) {
  vfail f = {0, -1, NULL};
  int dbl = in->dbl;
  int64_t s0 = in->ray_start[r], n = in->ray_start[r + 1] - s0;
  if (in->far) {
    double fr = ld(in->far, (int64_t)r, dbl);
    if (isnan(fr)) return (vfail){ST_ERR_NUMERIC, -1, "far is NaN"};
    if (!(fr >= 0.0)) return (vfail){ST_ERR_RANGE, -1, "far < 0"};
  }
  if (in->med) {
    for (int ch = 0; ch < ST_MED_NCH; ch++) {
      double v = ld(in->med, (int64_t)ch * (int64_t)in->nrays + (int64_t)r, dbl);
      if (isnan(v)) return (vfail){ST_ERR_NUMERIC, -1, "medium channel is NaN"};
      if (!isfinite(v)) return (vfail){ST_ERR_RANGE, -1, "medium channel is infinite"};
      if (ch >= ST_MED_BS_R && v < 0.0) return (vfail){ST_ERR_RANGE, -1, "sigma_bs/sigma_attn < 0"};
    }
  }
  double prev = 0.0;
  for (int64_t i = 0; i < n; i++) {
    int64_t k = s0 + i;
    double a = ld(in->t0, k, dbl), b = ld(in->t1, k, dbl), sg = ld(in->sigma, k, dbl);
    if (isnan(a) || isnan(b)) return (vfail){ST_ERR_NUMERIC, i, "interval bound is NaN"};
    if (!isfinite(a) || !isfinite(b)) return (vfail){ST_ERR_RANGE, i, "interval bound is infinite"};
    if (!(a >= prev)) return (vfail){ST_ERR_RANGE, i, "t0 < previous t1 (or < 0): intervals must be sorted and disjoint"};
    if (!(b >= a)) return (vfail){ST_ERR_RANGE, i, "t1 < t0"};
    if (isnan(sg)) return (vfail){ST_ERR_NUMERIC, i, "sigma is NaN"};
    if (sg < 0.0) return (vfail){ST_ERR_RANGE, i, "sigma < 0"};
    for (int c = 0; c < 3; c++) {
      double v = ld(in->c[c], k, dbl);
      if (isnan(v)) return (vfail){ST_ERR_NUMERIC, i, "colour is NaN"};
      if (!isfinite(v)) return (vfail){ST_ERR_RANGE, i, "colour is infinite"};
    }
    prev = b;
  }
  return f;
}

/* Runs validate_ray over all rays in parallel and reports the lowest failing
 * ray, so the message does not depend on the thread schedule.  The error
 * message is per thread, hence it is set here, outside the parallel region. */
static int validate_all(const gin *in, const char *fn) {
  /* a batch without samples (every ray in open water) needs no sample arrays */
  if (!in->ray_start ||
      (in->nrays && in->ray_start[in->nrays] > in->ray_start[0] &&
       (!in->t0 || !in->t1 || !in->sigma || !in->c[0] || !in->c[1] || !in->c[2])))
    return st_error_set(ST_ERR_ARG, "%s: missing input arrays", fn);
  if (in->ray_start[0] < 0) return st_error_set(ST_ERR_RANGE, "%s: ray_start[0] = %lld < 0", fn, (long long)in->ray_start[0]);
  for (size_t r = 0; r < in->nrays; r++)
    if (in->ray_start[r + 1] < in->ray_start[r])
      return st_error_set(ST_ERR_RANGE, "%s: ray_start decreases at ray %zu", fn, r);
  size_t bad = in->nrays;
#pragma omp parallel for schedule(dynamic, 256) reduction(min : bad) if (in->nrays > 1024)
  for (size_t r = 0; r < in->nrays; r++) {
    if (r >= bad) continue;
    vfail f = validate_ray(in, r);
    if (f.code && r < bad) bad = r;
  }
  if (bad < in->nrays) {
    vfail f = validate_ray(in, bad);
    if (f.sample >= 0)
      return st_error_set(f.code, "%s: ray %zu sample %lld: %s", fn, bad, (long long)f.sample, f.what);
    return st_error_set(f.code, "%s: ray %zu: %s", fn, bad, f.what);
  }
  return ST_OK;
}

/* ------------------------------------------------------------------ */
/* per-ray medium parameters                                           */

typedef struct {
  int on;
  double cm[3], bs[3], at[3];
  double far;
} rmed;

static inline void load_med(const gin *in, size_t r, rmed *m) {
  int dbl = in->dbl;
  int64_t nr = (int64_t)in->nrays;
  m->on = in->med != NULL;
  for (int c = 0; c < 3; c++) {
    m->cm[c] = m->on ? ld(in->med, (ST_MED_CMED_R + c) * nr + (int64_t)r, dbl) : 0.0;
    m->bs[c] = m->on ? ld(in->med, (ST_MED_BS_R + c) * nr + (int64_t)r, dbl) : 0.0;
    m->at[c] = m->on ? ld(in->med, (ST_MED_ATTN_R + c) * nr + (int64_t)r, dbl) : 0.0;
  }
  m->far = in->far ? ld(in->far, (int64_t)r, dbl) : INFINITY;
}

/* The ray up to its surface onset, the first interval where the accumulated
 * object weight 1 - e^{-S_{i+1}} reaches ST_CONTRAST_ONSET: the sums of the
 * forward over the intervals before it (bsum without the c_med factor),
 * their derivatives by sigma_attn and sigma_bs, the transmittance at the
 * onset and where the interval before it ends.  One definition for the water
 * contrast and the water term, so both cut each ray at the same place.
 * found = 0: the weight never reaches the onset. */
typedef struct {
  int found;
  double T, p;
  double E[3]; /* e^{-sigma_bs p} per channel, the forward's running product */
  double direct[3], clean[3], bsum[3];
  double d_direct_attn[3], d_bsum_bs[3];
} ray_onset;

static void onset_of(const gin *in, size_t r, const rmed *m, ray_onset *o) {
  int dbl = in->dbl;
  int64_t s0 = in->ray_start[r], n = in->ray_start[r + 1] - s0;
  memset(o, 0, sizeof *o);
  /* the forward's running products (forward_ray), so that its sums and
   * these agree to the last bit up to the onset */
  double S = 0.0, T = 1.0, prev = 0.0, Eb[3] = {1.0, 1.0, 1.0};
  for (int64_t i = 0; i < n; i++) {
    int64_t k = s0 + i;
    double a = ld(in->t0, k, dbl), b = ld(in->t1, k, dbl), sg = ld(in->sigma, k, dbl);
    double tau = tau_of(sg, b - a);
    if (-expm1(-(S + tau)) >= ST_CONTRAST_ONSET) {
      o->found = 1;
      o->T = T, o->p = prev;
      for (int c = 0; c < 3; c++) o->E[c] = Eb[c];
      return;
    }
    double en, al;
    exp_pair(tau, &en, &al);
    double w = T * al;
    for (int c = 0; c < 3; c++) {
      double col = ld(in->c[c], k, dbl), e = exp(-m->at[c] * a), seg, dseg;
      o->clean[c] += w * col;
      o->direct[c] += w * e * col;
      o->d_direct_attn[c] += -a * w * e * col;
      Eb[c] *= med_piece(m->bs[c], prev, b - prev, Eb[c], &seg, &dseg);
      o->bsum[c] += T * seg;
      o->d_bsum_bs[c] += T * dseg;
    }
    S += tau;
    T *= en;
    prev = b;
  }
}

/* ------------------------------------------------------------------ */
/* forward                                                             */

static void forward_ray(const gin *in, const gout *out, size_t r) {
  int dbl = in->dbl;
  int64_t s0 = in->ray_start[r], n = in->ray_start[r + 1] - s0;
  rmed m;
  load_med(in, r, &m);

  /* S = sum_{j<i} tau_j (the median and the opacity); T_i = e^{-S} and
   * the medium's e^{-sigma_bs t} as running products (exp_pair, med_piece):
   * one libm call a sample for T and one a channel for the medium. */
  double S = 0.0, T = 1.0, Eb[3] = {1.0, 1.0, 1.0};
  double prev = 0.0; /* end of the previous interval; the medium starts at the camera */
  double clean[3] = {0, 0, 0}, direct[3] = {0, 0, 0}, bsum[3] = {0, 0, 0};
  double wsum = 0.0, wt = 0.0, median = 0.0;
  int median_found = 0;
  for (int64_t i = 0; i < n; i++) {
    int64_t k = s0 + i;
    double a = ld(in->t0, k, dbl), b = ld(in->t1, k, dbl), sg = ld(in->sigma, k, dbl);
    double tau = tau_of(sg, b - a);
    double en, al;
    exp_pair(tau, &en, &al);
    double w = T * al;
    for (int c = 0; c < 3; c++) {
      double col = ld(in->c[c], k, dbl);
      clean[c] += w * col;
      if (m.on) {
        double seg;
        direct[c] += w * exp(-m.at[c] * a) * col;
        /* the gap before this interval and the interval itself share T_i */
        Eb[c] *= med_piece(m.bs[c], prev, b - prev, Eb[c], &seg, NULL);
        bsum[c] += T * seg;
      }
    }
    wsum += w;
    wt += w * 0.5 * (a + b);
    /* Median: accumulated weight 1 - e^{-S} reaches 0.5 where S = ln 2; inside
     * the interval S grows linearly, so the crossing is exact. */
    if (!median_found && S + tau >= LN2) {
      median_found = 1;
      double t = a + (LN2 - S) / sg; /* tau > 0 here, so sg > 0 */
      median = t < a ? a : (t > b ? b : t);
    }
    S += tau;
    T *= en;
    prev = b;
  }
  double Tn = T;
  if (m.on)
    for (int c = 0; c < 3; c++) {
      double seg;
      med_piece(m.bs[c], prev, m.far - prev, Eb[c], &seg, NULL);
      bsum[c] += Tn * seg;
    }

  int64_t nr = (int64_t)in->nrays, ri = (int64_t)r;
  if (out->contrast || in->water_min > 0) {
    /* Replace everything from the onset on by open water (the medium to
     * `far` in closed form) and compare: an object the image cannot tell
     * from water (the tie of an opaque surface of colour
     * B_inf e^{(beta_D - beta_B) s}) has contrast ~0, a real surface its
     * visible signal.  max over channels of |change| / (rgb + 0.01). */
    ray_onset on;
    onset_of(in, r, &m, &on);
    double con = 0.0, water[3] = {0, 0, 0};
    if (on.found && m.on)
      for (int c = 0; c < 3; c++) {
        double rgb = direct[c] + m.cm[c] * bsum[c];
        double full = (direct[c] - on.direct[c]) + m.cm[c] * (bsum[c] - on.bsum[c]);
        double seg;
        med_piece(m.bs[c], on.p, m.far - on.p, on.E[c], &seg, NULL);
        water[c] = on.T * seg;
        double d = fabs(full - m.cm[c] * water[c]) / (fabs(rgb) + 0.01);
        if (d > con) con = d;
      }
    else if (on.found)
      con = INFINITY; /* in air nothing replaces the object: always visible */
    st(out->contrast, ri, con, dbl);
    if (on.found && con < in->water_min) {
      /* resolved as water: the object from the onset on is the medium's
       * doing, so the clean image and the direct term lose it, the
       * backscatter takes it, and no surface (depth) is reported */
      for (int c = 0; c < 3; c++) {
        direct[c] = on.direct[c], clean[c] = on.clean[c];
        bsum[c] = on.bsum[c] + water[c];
      }
      S = -log(on.T);
      Tn = on.T;
      wsum = 0.0, median = 0.0;
    }
  }
  for (int c = 0; c < 3; c++) {
    double d = m.on ? direct[c] : clean[c];
    double bs = m.cm[c] * bsum[c];
    st(out->rgb, c * nr + ri, d + bs, dbl);
    st(out->clean, c * nr + ri, clean[c], dbl);
    st(out->direct, c * nr + ri, d, dbl);
    st(out->backscatter, c * nr + ri, bs, dbl);
  }
  st(out->trans, ri, Tn, dbl);
  st(out->opacity, ri, -expm1(-S), dbl);
  st(out->depth, ri, wsum > 0.0 ? wt / wsum : 0.0, dbl);
  st(out->median, ri, median, dbl);
}

static int forward_gen(const gin *in, const gout *out, const char *fn) {
  int rc = validate_all(in, fn);
  if (rc) return rc;
#pragma omp parallel for schedule(dynamic, 64) if (in->nrays > 256)
  for (size_t r = 0; r < in->nrays; r++) forward_ray(in, out, r);
  return ST_OK;
}

int st_render_forward_ex(const st_render_input *in, st_render_output *out, double water_min_contrast) {
  if (!in || !out) return st_error_set(ST_ERR_ARG, "st_render_forward: NULL argument");
  if (!(water_min_contrast >= 0)) return st_error_set(ST_ERR_ARG, "st_render_forward: water contrast %g < 0", water_min_contrast);
  gin g = GIN(0, in, water_min_contrast);
  gout o = GOUT(out);
  return forward_gen(&g, &o, "st_render_forward");
}

int st_render_forward(const st_render_input *in, st_render_output *out) { return st_render_forward_ex(in, out, 0.0); }

int st_render_forward_ex_d(const st_render_input_d *in, st_render_output_d *out, double water_min_contrast) {
  if (!in || !out) return st_error_set(ST_ERR_ARG, "st_render_forward_d: NULL argument");
  if (!(water_min_contrast >= 0)) return st_error_set(ST_ERR_ARG, "st_render_forward_d: water contrast %g < 0", water_min_contrast);
  gin g = GIN(1, in, water_min_contrast);
  gout o = GOUT(out);
  return forward_gen(&g, &o, "st_render_forward_d");
}

int st_render_forward_d(const st_render_input_d *in, st_render_output_d *out) {
  return st_render_forward_ex_d(in, out, 0.0);
}

/* ------------------------------------------------------------------ */
/* backward                                                            */

/* Per ray, with D_i = sum_c d_c e^{-attn_c s_i} c_ic, M_i = sum_c d_c cmed_c G_ic
 * (G_i: medium piece from the previous interval's end to t1_i, G_N: the
 * piece after the last interval) and L_ray = sum_i T_i (alpha_i D_i + M_i)
 * + T_N M_N + lambda/Ntot sum_i P(T_i):
 *   dL/dsigma_j = delta_j [ T_{j+1} D_j - R_j - lambda/Ntot Q_j ]
 *   R_j = sum_{i>j} T_i (alpha_i D_i + M_i) + T_N M_N,  Q_j = sum_{i>j} P'(T_i) T_i
 * since dT_i/dsigma_j = -delta_j T_i (i > j) and d alpha_j/dsigma_j = delta_j e^{-tau_j}.
 * A forward sweep stores X_i = T_i (alpha_i D_i + M_i), Y_i = T_{i+1} D_i and
 * Z_i = P'(T_i) T_i; a backward sweep forms the suffix sums. */
static void backward_ray(const gin *in, const double *d_rgb_d, const float *d_rgb_f, double pscale, int prior_on,
                         double escale, const ggrad *gr, double *scratch, size_t r, double *prior_sum) {
  int dbl = in->dbl;
  int64_t s0 = in->ray_start[r], n = in->ray_start[r + 1] - s0;
  int64_t nr = (int64_t)in->nrays, ri = (int64_t)r;
  rmed m;
  load_med(in, r, &m);
  double d[3];
  for (int c = 0; c < 3; c++)
    d[c] = d_rgb_d ? d_rgb_d[c * nr + ri] : (d_rgb_f ? (double)d_rgb_f[c * nr + ri] : 0.0);

  double *X = scratch, *Y = scratch + n, *Z = scratch + 2 * n;
  /* the forward's running products (forward_ray) */
  double T = 1.0, Eb[3] = {1.0, 1.0, 1.0}, prev = 0.0, psum = 0.0;
  double g_cm[3] = {0, 0, 0}, g_bs[3] = {0, 0, 0}, g_at[3] = {0, 0, 0};
  for (int64_t i = 0; i < n; i++) {
    int64_t k = s0 + i;
    double a = ld(in->t0, k, dbl), b = ld(in->t1, k, dbl), sg = ld(in->sigma, k, dbl);
    double tau = tau_of(sg, b - a);
    double en, al;
    exp_pair(tau, &en, &al);
    double Tnext = T * en, w = T * al;
    double D = 0.0, M = 0.0;
    for (int c = 0; c < 3; c++) {
      double col = ld(in->c[c], k, dbl);
      double A = 1.0;
      if (m.on) {
        double G, Gs;
        A = exp(-m.at[c] * a);
        Eb[c] *= med_piece(m.bs[c], prev, b - prev, Eb[c], &G, &Gs);
        M += d[c] * m.cm[c] * G;
        g_cm[c] += T * G;
        g_bs[c] += T * Gs;
        g_at[c] -= w * col * a * A;
      }
      D += d[c] * A * col;
      if (gr->d_c[c]) st(gr->d_c[c], k, d[c] * w * A, dbl);
    }
    X[i] = w * D + T * M;
    Y[i] = Tnext * D;
    if (prior_on) {
      double dP;
      psum += pscale * st_prior_value(T, &dP);
      Z[i] = dP * T;
    }
    T = Tnext;
    prev = b;
  }
  double Tn = T;
  double R = 0.0;
  if (m.on) {
    for (int c = 0; c < 3; c++) {
      double G, Gs;
      med_piece(m.bs[c], prev, m.far - prev, Eb[c], &G, &Gs);
      R += d[c] * m.cm[c] * G;
      g_cm[c] += Tn * G;
      g_bs[c] += Tn * Gs;
    }
    R *= Tn;
  }
  /* end prior: escale * P(T_n), T_n = exp(-sum tau), so every tau_j gets
   * escale * P'(T_n) * (-T_n) */
  double E = 0.0;
  if (escale != 0.0) {
    double dPe;
    psum += escale * st_prior_value(Tn, &dPe);
    E = escale * dPe * Tn;
  }
  double Q = 0.0;
  for (int64_t i = n - 1; i >= 0; i--) {
    int64_t k = s0 + i;
    double delta = ld(in->t1, k, dbl) - ld(in->t0, k, dbl);
    double g = Y[i] - R - (prior_on ? pscale * Q : 0.0) - E;
    /* delta == 0: sigma does not enter the ray at all */
    if (gr->d_sigma) st(gr->d_sigma, k, delta > 0.0 ? delta * g : 0.0, dbl);
    R += X[i];
    if (prior_on) Q += Z[i];
  }
  if (gr->d_med && m.on) {
    for (int c = 0; c < 3; c++) {
      st(gr->d_med, (ST_MED_CMED_R + c) * nr + ri, d[c] * g_cm[c], dbl);
      st(gr->d_med, (ST_MED_BS_R + c) * nr + ri, d[c] * m.cm[c] * g_bs[c], dbl);
      st(gr->d_med, (ST_MED_ATTN_R + c) * nr + ri, d[c] * g_at[c], dbl);
    }
  }
  *prior_sum = psum;
}

/* Runs f over every ray in parallel, each thread with scratch for 3 n_max + 1
 * doubles (n_max the most samples of a ray); per-ray values go to out[nrays]
 * (may be NULL), which the callers reduce in ray order, so the sums do not
 * depend on the thread count. */
typedef double (*ray_fn)(const gin *in, size_t r, double *scratch, const void *ctx);
static int for_rays_scratch(const gin *in, ray_fn f, const void *ctx, double *out, const char *fn) {
  size_t nr = in->nrays;
  int64_t nmax = 0;
  for (size_t r = 0; r < nr; r++) {
    int64_t n = in->ray_start[r + 1] - in->ray_start[r];
    if (n > nmax) nmax = n;
  }
  int nomem = 0;
#pragma omp parallel if (nr > 256)
  {
    double *scratch = malloc((size_t)(3 * nmax + 1) * sizeof *scratch);
    if (!scratch) {
#pragma omp atomic write
      nomem = 1;
    }
#pragma omp for schedule(dynamic, 64)
    for (size_t r = 0; r < nr; r++) {
      double v = scratch ? f(in, r, scratch, ctx) : 0.0;
      if (out) out[r] = v;
    }
    free(scratch);
  }
  if (nomem) return st_error_set(ST_ERR_NOMEM, "%s: scratch for %lld samples per ray", fn, (long long)nmax);
  return ST_OK;
}

/* for_rays_scratch's per-ray values summed in ray order into *sum. */
static int sum_rays_scratch(const gin *in, ray_fn f, const void *ctx, double *sum, const char *fn) {
  size_t nr = in->nrays;
  double *v = malloc((nr ? nr : 1) * sizeof *v);
  if (!v) return st_error_set(ST_ERR_NOMEM, "%s: %zu rays", fn, nr);
  int rc = for_rays_scratch(in, f, ctx, v, fn);
  double s = 0.0;
  for (size_t r = 0; r < nr && !rc; r++) s += v[r];
  free(v);
  *sum = s;
  return rc;
}

typedef struct {
  const double *d_rgb_d;
  const float *d_rgb_f;
  double pscale, escale;
  int prior_on;
  const ggrad *gr;
  int per_ray;      /* per-ray prior: each ray's samples weigh ray_scale / their count */
  double ray_scale;
} backward_ctx;

static double backward_ray_fn(const gin *in, size_t r, double *scratch, const void *ctx) {
  const backward_ctx *c = ctx;
  double ps = 0.0, pscale = c->pscale;
  if (c->per_ray) {
    int64_t n = in->ray_start[r + 1] - in->ray_start[r];
    pscale = n > 0 ? c->ray_scale / (double)n : 0.0;
  }
  backward_ray(in, c->d_rgb_d, c->d_rgb_f, pscale, c->prior_on, c->escale, c->gr, scratch, r, &ps);
  return ps;
}

static int backward_gen(const gin *in, const double *d_rgb_d, const float *d_rgb_f, const st_render_prior *prior,
                        const ggrad *gr, double *prior_loss, const char *fn) {
  if (prior_loss) *prior_loss = 0.0;
  double prior_weight = prior ? prior->sample_weight : 0.0, end_weight = prior ? prior->end_weight : 0.0;
  if (isnan(prior_weight) || isnan(end_weight)) return st_error_set(ST_ERR_ARG, "%s: a prior weight is NaN", fn);
  int rc = validate_all(in, fn);
  if (rc) return rc;
  size_t nr = in->nrays;
  if (nr == 0) return ST_OK;
  int64_t ntot = in->ray_start[nr] - in->ray_start[0];
  backward_ctx c = {d_rgb_d, d_rgb_f, 0.0, end_weight / (double)nr, prior_weight != 0.0 && ntot > 0, gr, 0, 0.0};
  c.pscale = c.prior_on ? prior_weight / (double)ntot : 0.0;
  c.per_ray = c.prior_on && prior && prior->per_ray;
  if (c.per_ray) c.ray_scale = prior_weight / (double)nr;
  /* per-ray prior sums */
  double *psum = NULL;
  if (c.prior_on || c.escale != 0.0) {
    psum = malloc(nr * sizeof *psum);
    if (!psum) return st_error_set(ST_ERR_NOMEM, "%s: %zu rays", fn, nr);
  }
  rc = for_rays_scratch(in, backward_ray_fn, &c, psum, fn);
  if (!rc && psum) {
    double total = 0.0;
    for (size_t r = 0; r < nr; r++) total += psum[r];
    if (prior_loss) *prior_loss = total;
  }
  free(psum);
  return rc;
}

int st_render_backward_ex(const st_render_input *in, const float *d_rgb, const st_render_prior *prior,
                          st_render_grads *grads, double *prior_loss) {
  if (!in || !grads) return st_error_set(ST_ERR_ARG, "st_render_backward: NULL argument");
  gin g = GIN(0, in, 0.0);
  ggrad gr = {grads->d_sigma, {grads->d_r, grads->d_g, grads->d_b}, grads->d_med};
  return backward_gen(&g, NULL, d_rgb, prior, &gr, prior_loss, "st_render_backward");
}

int st_render_backward(const st_render_input *in, const float *d_rgb, float prior_weight, st_render_grads *grads,
                       double *prior_loss) {
  st_render_prior p = {(double)prior_weight, 0.0, 0};
  return st_render_backward_ex(in, d_rgb, &p, grads, prior_loss);
}

int st_render_backward_ex_d(const st_render_input_d *in, const double *d_rgb, const st_render_prior *prior,
                            st_render_grads_d *grads, double *prior_loss) {
  if (!in || !grads) return st_error_set(ST_ERR_ARG, "st_render_backward_d: NULL argument");
  gin g = GIN(1, in, 0.0);
  ggrad gr = {grads->d_sigma, {grads->d_r, grads->d_g, grads->d_b}, grads->d_med};
  return backward_gen(&g, d_rgb, NULL, prior, &gr, prior_loss, "st_render_backward_d");
}

int st_render_backward_d(const st_render_input_d *in, const double *d_rgb, double prior_weight, st_render_grads_d *grads,
                         double *prior_loss) {
  st_render_prior p = {prior_weight, 0.0, 0};
  return st_render_backward_ex_d(in, d_rgb, &p, grads, prior_loss);
}

/* ------------------------------------------------------------------ */
/* the water term (st_render.h)                                        */

/* One ray: the water-resolved render C_w and its medium gradient. */
static double water_ray(const gin *in, size_t r, const void *target, double kappa, void *d_med, double scale) {
  int dbl = in->dbl;
  int64_t nr = (int64_t)in->nrays, ri = (int64_t)r;
  rmed m;
  load_med(in, r, &m);
  ray_onset on;
  onset_of(in, r, &m, &on);
  if (!on.found || !m.on) return 0.0;
  double loss = 0.0;
  for (int c = 0; c < 3; c++) {
    double seg, dseg;
    med_piece(m.bs[c], on.p, m.far - on.p, on.E[c], &seg, &dseg);
    double Cw = on.direct[c] + m.cm[c] * (on.bsum[c] + on.T * seg);
    double y = ld(target, c * nr + ri, dbl);
    /* relative error (RawNeRF's scale, differentiated through: C_w >= 0),
     * then Geman-McClure: rho(e) = e^2 / (e^2 + kappa^2) saturates on rays
     * the water cannot explain (real surfaces), pulls on those it nearly does */
    double den = Cw + 1e-3, e = (Cw - y) / den, q = e * e + kappa * kappa;
    loss += e * e / q;
    double g = scale * 2.0 * e * kappa * kappa / (q * q) * (y + 1e-3) / (den * den); /* dL/dCw */
    if (d_med) {
      int64_t icm = (ST_MED_CMED_R + c) * nr + ri, ibs = (ST_MED_BS_R + c) * nr + ri, iat = (ST_MED_ATTN_R + c) * nr + ri;
      st(d_med, icm, ld(d_med, icm, dbl) + g * (on.bsum[c] + on.T * seg), dbl);
      st(d_med, ibs, ld(d_med, ibs, dbl) + g * m.cm[c] * (on.d_bsum_bs[c] + on.T * dseg), dbl);
      st(d_med, iat, ld(d_med, iat, dbl) + g * on.d_direct_attn[c], dbl);
    }
  }
  return loss;
}

static int water_gen(const gin *in, const void *target, double weight, double kappa, void *d_med, double *loss,
                     const char *fn) {
  int rc = validate_all(in, fn);
  if (rc) return rc;
  if (!(weight >= 0) || !(kappa > 0)) return st_error_set(ST_ERR_ARG, "%s: weight %g, kappa %g", fn, weight, kappa);
  double scale = in->nrays ? weight / (double)in->nrays : 0.0, sum = 0.0;
  if (in->med && weight > 0) {
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : sum) if (in->nrays > 256)
    for (size_t r = 0; r < in->nrays; r++) sum += water_ray(in, r, target, kappa, d_med, scale);
  }
  if (loss) *loss = scale * sum;
  return ST_OK;
}

int st_render_water_loss(const st_render_input *in, const float *target, double weight, double kappa, float *d_med,
                         double *loss) {
  if (!in || !target) return st_error_set(ST_ERR_ARG, "st_render_water_loss: NULL argument");
  gin g = GIN(0, in, 0.0);
  return water_gen(&g, target, weight, kappa, d_med, loss, "st_render_water_loss");
}

int st_render_water_loss_d(const st_render_input_d *in, const double *target, double weight, double kappa,
                           double *d_med, double *loss) {
  if (!in || !target) return st_error_set(ST_ERR_ARG, "st_render_water_loss_d: NULL argument");
  gin g = GIN(1, in, 0.0);
  return water_gen(&g, target, weight, kappa, d_med, loss, "st_render_water_loss_d");
}

/* ------------------------------------------------------------------ */
/* the distortion loss (st_render.h)                                   */

/* Ray distance t (normalised units) -> the loss's coordinate: linear inside
 * the unit box's radius, 2 - 1/t beyond (mip-NeRF 360's spacing for an
 * unbounded scene), so the far samples of the contracted shell, whose
 * intervals grow without bound in t, stay within [0, 2). */
static inline double dist_u(double t) { return t <= 1.0 ? t : 2.0 - 1.0 / t; }

/* The object weights of samples [a, a + n): w_i = T_i (1 - e^{-tau_i}) and
 * te_i = T_i e^{-tau_i} (= dw_i/dtau_i). */
static void ray_weights(const gin *in, int64_t a, int64_t n, double *w, double *te) {
  int dbl = in->dbl;
  double T = 1.0; /* the running product of forward_ray */
  for (int64_t k = 0; k < n; k++) {
    double tau = tau_of(ld(in->sigma, a + k, dbl), ld(in->t1, a + k, dbl) - ld(in->t0, a + k, dbl));
    double en, al;
    exp_pair(tau, &en, &al);
    te[k] = T * en;
    w[k] = T * al;
    T = te[k];
  }
}

/* g_i = dL/dw_i of a loss on the weights -> d_sigma += scale dL/dsigma, by
 * dw_i/dsigma_k = -delta_k w_i (i > k), delta_k te_k (i = k), 0 (i < k):
 *   dL/dsigma_k = delta_k (g_k te_k - sum_{i>k} g_i w_i),
 * one suffix sum; also right at sigma = 0 (one-sided: sigma >= 0) and at
 * sigma = inf (te = 0 and no weight after k). */
static void weight_grad_to_sigma(const gin *in, int64_t a, int64_t n, const double *w, const double *te,
                                 const double *g, void *d_sigma, double scale) {
  int dbl = in->dbl;
  double suffix = 0.0;
  for (int64_t k = n - 1; k >= 0; k--) {
    double delta = ld(in->t1, a + k, dbl) - ld(in->t0, a + k, dbl);
    double dk = delta > 0.0 ? delta * (g[k] * te[k] - suffix) : 0.0;
    st(d_sigma, a + k, ld(d_sigma, a + k, dbl) + scale * dk, dbl);
    suffix += g[k] * w[k];
  }
}

/* One ray: L = sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 du_i with prefix
 * sums (samples are ordered, so the double sum is
 * 2 sum_i w_i (m_i W_<i - S_<i)), and dL/dw_k the same way.  scratch holds
 * 3 n doubles. */
static double distortion_ray(const gin *in, size_t r, void *d_sigma, double scale, double *scratch) {
  int dbl = in->dbl;
  int64_t a = in->ray_start[r], b = in->ray_start[r + 1], n = b - a;
  if (n <= 0) return 0.0;
  double *w = scratch, *te = scratch + n, *g = scratch + 2 * n;
  ray_weights(in, a, n, w, te);
  double W = 0.0, S = 0.0, L = 0.0;
  for (int64_t k = 0; k < n; k++) {
    double u0 = dist_u(ld(in->t0, a + k, dbl)), u1 = dist_u(ld(in->t1, a + k, dbl)), m = 0.5 * (u0 + u1);
    L += 2.0 * w[k] * (m * W - S) + w[k] * w[k] * (u1 - u0) / 3.0;
    g[k] = m * W - S; /* the part from the samples before k */
    W += w[k], S += w[k] * m;
  }
  if (!d_sigma) return L;
  /* after k: sum_{j>k} w_j (m_j - m_k) = (S - S_<=k) - m_k (W - W_<=k) */
  double Wle = 0.0, Sle = 0.0;
  for (int64_t k = 0; k < n; k++) {
    double u0 = dist_u(ld(in->t0, a + k, dbl)), u1 = dist_u(ld(in->t1, a + k, dbl)), m = 0.5 * (u0 + u1);
    Wle += w[k], Sle += w[k] * m;
    g[k] = 2.0 * (g[k] + (S - Sle) - m * (W - Wle)) + 2.0 / 3.0 * w[k] * (u1 - u0);
  }
  weight_grad_to_sigma(in, a, n, w, te, g, d_sigma, scale);
  return L;
}

typedef struct {
  void *d_sigma;
  double scale;
} distortion_ctx;

static double distortion_ray_fn(const gin *in, size_t r, double *scratch, const void *ctx) {
  const distortion_ctx *c = ctx;
  return distortion_ray(in, r, c->d_sigma, c->scale, scratch);
}

static int distortion_gen(const gin *in, double weight, void *d_sigma, double *loss, const char *fn) {
  if (loss) *loss = 0.0;
  int rc = validate_all(in, fn);
  if (rc) return rc;
  if (!(weight >= 0) || !isfinite(weight)) return st_error_set(ST_ERR_ARG, "%s: weight %g", fn, weight);
  size_t nr = in->nrays;
  if (!(weight > 0) || !nr) return ST_OK;
  distortion_ctx c = {d_sigma, weight / (double)nr};
  double sum = 0.0;
  rc = sum_rays_scratch(in, distortion_ray_fn, &c, &sum, fn);
  if (!rc && loss) *loss = c.scale * sum;
  return rc;
}

int st_render_distortion_loss(const st_render_input *in, double weight, float *d_sigma, double *loss) {
  if (!in) return st_error_set(ST_ERR_ARG, "st_render_distortion_loss: NULL argument");
  gin g = GIN(0, in, 0.0);
  return distortion_gen(&g, weight, d_sigma, loss, "st_render_distortion_loss");
}

int st_render_distortion_loss_d(const st_render_input_d *in, double weight, double *d_sigma, double *loss) {
  if (!in) return st_error_set(ST_ERR_ARG, "st_render_distortion_loss_d: NULL argument");
  gin g = GIN(1, in, 0.0);
  return distortion_gen(&g, weight, d_sigma, loss, "st_render_distortion_loss_d");
}

/* ------------------------------------------------------------------ */
/* the SfM depth loss (st_render.h)                                    */

/* One ray with target distance ts: L = 1 - sum_i w_i k(e_i),
 * k(e) = 1 / (1 + e^2), e_i = (m_i - ts) / (kappa ts), m_i the interval
 * midpoint; dL/dw_i = -k(e_i). */
static double depth_ray(const gin *in, size_t r, double ts, double kappa, void *d_sigma, double scale,
                        double *scratch) {
  int dbl = in->dbl;
  int64_t a = in->ray_start[r], n = in->ray_start[r + 1] - a;
  double L = 1.0;
  if (n <= 0) return L;
  double *w = scratch, *te = scratch + n, *g = scratch + 2 * n, h = kappa * ts;
  ray_weights(in, a, n, w, te);
  for (int64_t k = 0; k < n; k++) {
    double e = (0.5 * (ld(in->t0, a + k, dbl) + ld(in->t1, a + k, dbl)) - ts) / h;
    g[k] = -1.0 / (1.0 + e * e);
    L += w[k] * g[k];
  }
  if (d_sigma) weight_grad_to_sigma(in, a, n, w, te, g, d_sigma, scale);
  return L;
}

typedef struct {
  const void *target;
  double kappa, scale;
  void *d_sigma;
} depth_ctx;

static double depth_ray_fn(const gin *in, size_t r, double *scratch, const void *ctx) {
  const depth_ctx *c = ctx;
  double ts = ld(c->target, (int64_t)r, in->dbl);
  if (!(ts > 0) || !isfinite(ts)) return 0.0;
  return depth_ray(in, r, ts, c->kappa, c->d_sigma, c->scale, scratch);
}

static int depth_gen(const gin *in, const void *target, double weight, double kappa, void *d_sigma, double *loss,
                     const char *fn) {
  if (loss) *loss = 0.0;
  int rc = validate_all(in, fn);
  if (rc) return rc;
  if (!(weight >= 0) || !isfinite(weight) || !(kappa > 0) || !isfinite(kappa))
    return st_error_set(ST_ERR_ARG, "%s: weight %g, kappa %g", fn, weight, kappa);
  size_t nr = in->nrays, nt = 0;
  if (!(weight > 0) || !nr) return ST_OK;
  for (size_t r = 0; r < nr; r++) {
    double ts = ld(target, (int64_t)r, in->dbl);
    nt += ts > 0 && isfinite(ts);
  }
  if (!nt) return ST_OK;
  depth_ctx c = {target, kappa, weight / (double)nt, d_sigma};
  double sum = 0.0;
  rc = sum_rays_scratch(in, depth_ray_fn, &c, &sum, fn);
  if (!rc && loss) *loss = c.scale * sum;
  return rc;
}

int st_render_depth_loss(const st_render_input *in, const float *target_t, double weight, double kappa,
                         float *d_sigma, double *loss) {
  if (!in || !target_t) return st_error_set(ST_ERR_ARG, "st_render_depth_loss: NULL argument");
  gin g = GIN(0, in, 0.0);
  return depth_gen(&g, target_t, weight, kappa, d_sigma, loss, "st_render_depth_loss");
}

int st_render_depth_loss_d(const st_render_input_d *in, const double *target_t, double weight, double kappa,
                           double *d_sigma, double *loss) {
  if (!in || !target_t) return st_error_set(ST_ERR_ARG, "st_render_depth_loss_d: NULL argument");
  gin g = GIN(1, in, 0.0);
  return depth_gen(&g, target_t, weight, kappa, d_sigma, loss, "st_render_depth_loss_d");
}
