/* Renderer (paper eq. 22): closed-form cases, an independent reference
 * implementation, finite-difference gradients in double over the numerical
 * regimes, float/double agreement, validation, determinism, and a printed
 * (not asserted) throughput. */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "core/st_cpu.h"
#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_render.h"
#include "tests/st_test.h"

/* ------------------------------------------------------------------ */
/* a small batch in double                                             */

#define MAXR 16
#define MAXS 256

typedef struct {
  size_t nrays;
  int64_t rs[MAXR + 1];
  double t0[MAXS], t1[MAXS], sigma[MAXS], c[3][MAXS];
  double med[ST_MED_NCH * MAXR];
  double far[MAXR];
  int has_med, has_far;
} batch;

static st_render_input_d as_input(const batch *b) {
  st_render_input_d in = {b->nrays, b->rs, b->t0, b->t1, b->sigma, b->c[0], b->c[1], b->c[2],
                          b->has_med ? b->med : NULL, b->has_far ? b->far : NULL};
  return in;
}
static double *medp(batch *b, int ch, size_t r) { return &b->med[(size_t)ch * b->nrays + r]; }

static batch *batch_new(size_t nrays) {
  batch *b = calloc(1, sizeof *b);
  b->nrays = nrays;
  return b;
}

/* Random rays: n samples, random gaps (some zero: touching intervals). */
typedef struct {
  int nmin, nmax;
  double t_start, dmin, dmax;  /* first t0 offset, interval lengths */
  double lsig_min, lsig_max;   /* log10 sigma */
  int variant;                 /* 1, 3, 6: medium channel pattern; 0 = no medium */
  double bs_min, bs_max;
  int far_mode;                /* 0: NULL (inf), 1: finite beyond, 2: mixed inf/finite/short */
} gen_cfg;

static void gen_batch(batch *b, st_rng *rng, const gen_cfg *g) {
  int64_t k = 0;
  b->rs[0] = 0;
  for (size_t r = 0; r < b->nrays; r++) {
    int n = g->nmin + (int)st_rng_below(rng, (uint32_t)(g->nmax - g->nmin + 1));
    double t = g->t_start * st_rng_f64(rng);
    for (int i = 0; i < n; i++) {
      if (st_rng_below(rng, 3) != 0) t += (g->dmax - g->dmin) * st_rng_f64(rng) * 2.0;
      double d = g->dmin + (g->dmax - g->dmin) * st_rng_f64(rng);
      b->t0[k] = t;
      b->t1[k] = t + d;
      t = b->t1[k];
      double ls = g->lsig_min + (g->lsig_max - g->lsig_min) * st_rng_f64(rng);
      b->sigma[k] = pow(10.0, ls);
      for (int c = 0; c < 3; c++) b->c[c][k] = st_rng_f64(rng);
      k++;
    }
    b->rs[r + 1] = k;
    double last = k > b->rs[r] ? b->t1[k - 1] : 0.0;
    switch (g->far_mode) {
    case 1: b->far[r] = last + 0.1 + 2.0 * st_rng_f64(rng); break;
    case 2: {
      uint32_t m = st_rng_below(rng, 3);
      b->far[r] = m == 0 ? INFINITY : (m == 1 ? last + 0.1 + 2.0 * st_rng_f64(rng) : 0.5 * last);
      break;
    }
    default: b->far[r] = INFINITY;
    }
  }
  b->has_far = g->far_mode != 0;
  b->has_med = g->variant != 0;
  for (size_t r = 0; r < b->nrays && b->has_med; r++) {
    double s1 = g->bs_min + (g->bs_max - g->bs_min) * st_rng_f64(rng);
    for (int c = 0; c < 3; c++) {
      *medp(b, ST_MED_CMED_R + c, r) = st_rng_f64(rng);
      double bs = g->bs_min + (g->bs_max - g->bs_min) * st_rng_f64(rng);
      double at = g->bs_min + (g->bs_max - g->bs_min) * st_rng_f64(rng);
      if (g->variant == 1) bs = at = s1;
      if (g->variant == 3) at = bs;
      *medp(b, ST_MED_BS_R + c, r) = bs;
      *medp(b, ST_MED_ATTN_R + c, r) = at;
    }
  }
}

/* ------------------------------------------------------------------ */
/* independent reference: eq. 22 literally, gap by gap, product-form T  */

static void ref_render(const batch *b, size_t r, double rgb[3], double clean[3], double bsc[3]) {
  for (int c = 0; c < 3; c++) {
    double cm = b->has_med ? b->med[(size_t)(ST_MED_CMED_R + c) * b->nrays + r] : 0.0;
    double sb = b->has_med ? b->med[(size_t)(ST_MED_BS_R + c) * b->nrays + r] : 0.0;
    double sa = b->has_med ? b->med[(size_t)(ST_MED_ATTN_R + c) * b->nrays + r] : 0.0;
    double far = b->has_far ? b->far[r] : INFINITY;
    double T = 1.0, pos = 0.0, dir = 0.0, med = 0.0, cl = 0.0;
    for (int64_t k = b->rs[r]; k < b->rs[r + 1]; k++) {
      double s = b->t0[k], delta = b->t1[k] - b->t0[k];
      med += T * (exp(-sb * pos) - exp(-sb * s)) * cm; /* gap before */
      double a = 1.0 - exp(-b->sigma[k] * delta);
      dir += T * exp(-sa * s) * a * b->c[c][k];
      cl += T * a * b->c[c][k];
      med += T * exp(-sb * s) * (1.0 - exp(-sb * delta)) * cm;
      T *= exp(-b->sigma[k] * delta);
      pos = b->t1[k];
    }
    if (far > pos && sb > 0.0) med += T * (exp(-sb * pos) - (isinf(far) ? 0.0 : exp(-sb * far))) * cm;
    rgb[c] = dir + med;
    clean[c] = cl;
    bsc[c] = med;
  }
}

/* ------------------------------------------------------------------ */
/* helpers                                                             */

typedef struct {
  double rgb[3 * MAXR], clean[3 * MAXR], direct[3 * MAXR], bsc[3 * MAXR];
  double trans[MAXR], depth[MAXR], median[MAXR], opacity[MAXR];
} outs;

static int render_d(const batch *b, outs *o) {
  st_render_input_d in = as_input(b);
  st_render_output_d out = {o->rgb, o->clean, o->direct, o->bsc, o->trans, o->depth, o->median, o->opacity, NULL};
  return st_render_forward_d(&in, &out);
}

/* weight of the end-of-ray prior in loss_d and gradcheck, and the per-ray
 * mean of the per-sample one (st_render_prior) */
static double g_end_weight = 0.0;
static int g_per_ray = 0;
/* L = sum d_rgb . rgb + w mean P(T_i) + g_end_weight mean_rays P(T_n), from
 * the production forward (and the production prior value). */

static double loss_d(const batch *b, const double *drgb, double w) {
  outs o;
  if (render_d(b, &o)) return NAN;
  double L = 0.0;
  for (size_t i = 0; i < 3 * b->nrays; i++) L += drgb[i] * o.rgb[i];
  if (w != 0.0 || g_end_weight != 0.0) {
    st_render_input_d in = as_input(b);
    st_render_grads_d g = {0};
    double pl = NAN;
    st_render_prior pr = {w, g_end_weight, g_per_ray};
    if (st_render_backward_ex_d(&in, drgb, &pr, &g, &pl)) return NAN;
    L += pl;
  }
  return L;
}

enum { P_LOG, P_FREE, P_NONNEG };

static double loss_at(batch *b, double *x, double v, const double *drgb, double w) {
  *x = v;
  return loss_d(b, drgb, w);
}

/* Central difference with one Richardson step, (4 D(h) - D(2h)) / 3, so the
 * truncation error is O(h^4) and h can stay large enough that rounding of L
 * does not dominate. */
static double central(batch *b, double *x, double x0, double h, const double *drgb, double w, int logspace) {
  double D[2];
  for (int m = 0; m < 2; m++) {
    double hh = h * (m + 1);
    double vp = logspace ? x0 * exp(hh) : x0 + hh, vm = logspace ? x0 * exp(-hh) : x0 - hh;
    D[m] = (loss_at(b, x, vp, drgb, w) - loss_at(b, x, vm, drgb, w)) / (2 * hh);
  }
  *x = x0;
  return (4 * D[0] - D[1]) / 3;
}

/* dL/dx by finite differences.  P_LOG returns x dL/dx (steps x e^{+-h}, so
 * sigma stays positive whatever its size); P_NONNEG steps relative to
 * `scale` (the inverse ray length for the medium coefficients: with s ~ 1e4
 * the loss varies on the scale 1e-4 in sigma_bs) and goes one-sided (second
 * order) where a central step would leave [0, inf). */
static double fd(batch *b, double *x, int kind, double scale, const double *drgb, double w) {
  double x0 = *x;
  if (kind == P_LOG) return central(b, x, x0, 1e-4, drgb, w, 1);
  if (kind == P_FREE) return central(b, x, x0, 1e-4 * fmax(1.0, fabs(x0)), drgb, w, 0);
  double h = 1e-4 * fmax(x0, scale);
  if (x0 - 2 * h >= 0.0) return central(b, x, x0, h, drgb, w, 0);
  h *= 0.1;
  double l0 = loss_at(b, x, x0, drgb, w), l1 = loss_at(b, x, x0 + h, drgb, w), l2 = loss_at(b, x, x0 + 2 * h, drgb, w);
  *x = x0;
  return (-3 * l0 + 4 * l1 - l2) / (2 * h);
}

/* Checks every gradient of st_render_backward_d against central differences
 * of st_render_forward_d.  Returns the worst relative error seen. */
static double gradcheck(batch *b, st_rng *rng, double w, const char *label) {
  size_t nr = b->nrays;
  int64_t ns = b->rs[nr];
  double drgb[3 * MAXR];
  for (size_t i = 0; i < 3 * nr; i++) drgb[i] = 2.0 * st_rng_f64(rng) - 1.0;
  double gs[MAXS], gc[3][MAXS], gm[ST_MED_NCH * MAXR];
  st_render_input_d in = as_input(b);
  st_render_grads_d g = {gs, gc[0], gc[1], gc[2], b->has_med ? gm : NULL};
  double pl;
  st_render_prior pr = {w, g_end_weight, g_per_ray};
  CHECK_OK(st_render_backward_ex_d(&in, drgb, &pr, &g, &pl));
  /* scale for the absolute tolerance: the size of the loss terms */
  double scale = 1e-9;
  double worst = 0.0;
  for (int64_t k = 0; k < ns; k++) {
    CHECK_MSG(isfinite(gs[k]), "%s: d_sigma[%lld] = %g", label, (long long)k, gs[k]);
    double a, f;
    if (isinf(b->sigma[k])) continue;
    if (b->sigma[k] > 0.0) {
      a = b->sigma[k] * gs[k];
      f = fd(b, &b->sigma[k], P_LOG, 0, drgb, w);
    } else {
      a = gs[k];
      f = fd(b, &b->sigma[k], P_NONNEG, 1e-2, drgb, w);
    }
    if (fmax(fabs(a), fabs(f)) > 1e-4) worst = fmax(worst, fabs(a - f) / fmax(fabs(a), fabs(f)));
    CHECK_MSG(fabs(a - f) <= 1e-6 * fmax(fabs(a), fabs(f)) + scale, "%s: sigma[%lld]=%g: analytic %.12g fd %.12g", label,
              (long long)k, b->sigma[k], a, f);
    for (int c = 0; c < 3; c++) {
      a = gc[c][k];
      f = fd(b, &b->c[c][k], P_FREE, 0, drgb, w);
      CHECK_MSG(isfinite(a) && fabs(a - f) <= 1e-6 * fmax(fabs(a), fabs(f)) + scale,
                "%s: c%d[%lld]: analytic %.12g fd %.12g", label, c, (long long)k, a, f);
    }
  }
  if (b->has_med) {
    for (size_t r = 0; r < nr; r++) {
      double len = 1.0;
      if (b->rs[r + 1] > b->rs[r]) len = fmax(len, b->t1[b->rs[r + 1] - 1]);
      if (b->has_far && isfinite(b->far[r])) len = fmax(len, b->far[r]);
      for (int ch = 0; ch < ST_MED_NCH; ch++) {
        double *x = medp(b, ch, r);
        double a = gm[(size_t)ch * nr + r];
        CHECK_MSG(isfinite(a), "%s: d_med[%d][%zu] = %g", label, ch, r, a);
        int inf_far = !b->has_far || isinf(b->far[r]);
        if (ch >= ST_MED_BS_R && ch <= ST_MED_BS_B && *x == 0.0 && inf_far) {
          /* rgb jumps at sigma_bs = 0 when far = inf; the contract says 0 */
          continue;
        }
        double f = fd(b, x, ch >= ST_MED_BS_R ? P_NONNEG : P_FREE, 1.0 / len, drgb, w);
        if (fmax(fabs(a), fabs(f)) > 1e-4) worst = fmax(worst, fabs(a - f) / fmax(fabs(a), fabs(f)));
        CHECK_MSG(fabs(a - f) <= 1e-6 * fmax(fabs(a), fabs(f)) + scale, "%s: med ch %d ray %zu (x=%g): analytic %.12g fd %.12g",
                  label, ch, r, *x, a, f);
      }
    }
  }
  return worst;
}

/* ------------------------------------------------------------------ */
/* closed-form cases                                                   */

ST_TEST(opaque_plane_reproduces_eq7) {
  const double z[] = {0.3, 1.0, 2.5, 7.0};
  const double J[3] = {0.8, 0.5, 0.2}, Binf[3] = {0.07, 0.2, 0.39};
  const double bD[3] = {1.3, 1.2, 0.9}, bB[3] = {0.95, 0.85, 0.7};
  for (size_t zi = 0; zi < sizeof z / sizeof z[0]; zi++) {
    batch *b = batch_new(1);
    b->rs[0] = 0;
    b->rs[1] = 1;
    b->t0[0] = z[zi];
    b->t1[0] = z[zi] + 1e-6; /* thin, so the medium inside the plane is < 1e-6 */
    b->sigma[0] = 1e12;      /* tau = 1e6: opaque */
    for (int c = 0; c < 3; c++) {
      b->c[c][0] = J[c];
      *medp(b, ST_MED_CMED_R + c, 0) = Binf[c];
      *medp(b, ST_MED_BS_R + c, 0) = bB[c];
      *medp(b, ST_MED_ATTN_R + c, 0) = bD[c];
    }
    b->has_med = 1;
    outs o;
    CHECK_OK(render_d(b, &o));
    for (int c = 0; c < 3; c++) {
      double I = J[c] * exp(-bD[c] * z[zi]) + Binf[c] * (1.0 - exp(-bB[c] * z[zi]));
      CHECK_NEAR(o.rgb[c], I, 1e-5);
      CHECK_NEAR(o.direct[c], J[c] * exp(-bD[c] * z[zi]), 1e-9);
      CHECK_NEAR(o.bsc[c], Binf[c] * (1.0 - exp(-bB[c] * z[zi])), 1e-5);
      CHECK_NEAR(o.clean[c], J[c], 1e-12);
    }
    CHECK_NEAR(o.trans[0], 0.0, 1e-300);
    CHECK_NEAR(o.opacity[0], 1.0, 1e-15);
    /* expected depth uses the interval midpoint; the median is exact */
    CHECK_NEAR(o.depth[0], z[zi] + 0.5e-6, 1e-12);
    CHECK_NEAR(o.median[0], z[zi] + log(2.0) / 1e12, 1e-12);
    /* the float path on the same plane */
    float t0 = (float)z[zi], t1 = (float)z[zi] + 1e-5f, sg = 1e11f, cr = 0.8f, cg = 0.5f, cb = 0.2f, med[9];
    for (int c = 0; c < 3; c++) med[c] = (float)Binf[c], med[3 + c] = (float)bB[c], med[6 + c] = (float)bD[c];
    int64_t rs[2] = {0, 1};
    st_render_input in = {1, rs, &t0, &t1, &sg, &cr, &cg, &cb, med, NULL};
    float rgb[3], dep, medn;
    st_render_output out = {rgb, NULL, NULL, NULL, NULL, &dep, &medn, NULL, NULL};
    CHECK_OK(st_render_forward(&in, &out));
    for (int c = 0; c < 3; c++) {
      double I = J[c] * exp(-bD[c] * t0) + Binf[c] * (1.0 - exp(-bB[c] * t0));
      CHECK_NEAR(rgb[c], I, 2e-5);
    }
    CHECK_NEAR(dep, t0 + 0.5e-5, 1e-5);
    CHECK_NEAR(medn, t0, 1e-5);
    free(b);
  }
}

/* The water contrast (st_render.h): a thin opaque plane at s whose colour is
 * B_inf e^{(beta_D - beta_B) s} renders as open water (contrast 0); any
 * other colour gives |T e^{-beta_D s} (J - B_inf e^{(beta_D - beta_B) s})| /
 * (rgb + 0.01) in closed form, with a faint slab in front (below the onset)
 * kept on both sides of the comparison. */
ST_TEST(water_contrast_closed_form) {
  const double Binf[3] = {0.07, 0.2, 0.39}, bD[3] = {0.4, 0.2, 0.12}, bB[3] = {0.3, 0.16, 0.1}, s = 3.0;
  for (int mode = 0; mode < 3; mode++) {
    /* mode 0: the tie colour; 1: J = (0.8, 0.5, 0.2); 2: as 1 behind a faint slab */
    int64_t rs[2] = {0, mode == 2 ? 2 : 1};
    double t0[2], t1[2], sg[2], cr[2], cg[2], cb[2], med[9], far = INFINITY;
    const double J[3] = {0.8, 0.5, 0.2};
    int k = 0;
    if (mode == 2) t0[0] = 1.0, t1[0] = 1.5, sg[0] = 0.02, cr[0] = 0.3, cg[0] = 0.6, cb[0] = 0.9, k = 1;
    t0[k] = s, t1[k] = s + 1e-7, sg[k] = 1e12;
    double *cc[3] = {cr, cg, cb};
    for (int c = 0; c < 3; c++) {
      cc[c][k] = mode == 0 ? Binf[c] * exp((bD[c] - bB[c]) * s) : J[c];
      med[ST_MED_CMED_R + c] = Binf[c], med[ST_MED_BS_R + c] = bB[c], med[ST_MED_ATTN_R + c] = bD[c];
    }
    st_render_input_d in = {1, rs, t0, t1, sg, cr, cg, cb, med, &far};
    double rgb[3], con = -1;
    st_render_output_d out = {.rgb = rgb, .contrast = &con};
    CHECK_OK(st_render_forward_d(&in, &out));
    double T = mode == 2 ? exp(-0.02 * 0.5) : 1.0, want = 0;
    for (int c = 0; c < 3; c++) {
      double d = T * exp(-bD[c] * s) * (cc[c][k] - Binf[c] * exp((bD[c] - bB[c]) * s));
      want = fmax(want, fabs(d) / (rgb[c] + 0.01));
    }
    if (mode == 0) CHECK_MSG(con < 1e-6, "tie colour: contrast %g", con);
    else CHECK_CLOSE(con, want, 1e-6, 1e-9);
    if (mode > 0) CHECK(con > 0.1);
    /* resolved as water at 0.05: the tie plane becomes open water (same
     * colour, all of it backscatter B_inf, no clean signal, no surface);
     * a visible plane renders exactly as before */
    double rgb2[3], cl[3], dir[3], bs[3], op = -1, med2 = -1, con2 = -1;
    st_render_output_d o2 = {.rgb = rgb2, .clean = cl, .direct = dir, .backscatter = bs, .opacity = &op,
                             .depth_median = &med2, .contrast = &con2};
    CHECK_OK(st_render_forward_ex_d(&in, &o2, 0.05));
    CHECK(con2 == con);
    for (int c = 0; c < 3; c++) {
      CHECK_NEAR(rgb2[c], rgb[c], 1e-8); /* the plane is 1e-7 thick: water inside it */
      if (mode == 0) {
        CHECK_NEAR(bs[c], Binf[c], 1e-12);
        CHECK(cl[c] == 0 && dir[c] == 0);
      } else {
        CHECK(cl[c] == cc[c][k] || fabs(cl[c] - (T * cc[c][k] + (1 - T) * cc[c][0])) < 1e-9);
      }
    }
    if (mode == 0) CHECK(op == 0 && med2 == 0);
    else CHECK(op > 0.999 && med2 >= s);
  }
  /* no weight reaches the onset: 0; no medium: infinite */
  int64_t rs[2] = {0, 1};
  double t0 = 1, t1 = 1.5, sg = 0.05, c = 0.5, med[9] = {0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.3, 0.3, 0.3}, con = -1;
  st_render_input_d in = {1, rs, &t0, &t1, &sg, &c, &c, &c, med, NULL};
  st_render_output_d out = {.contrast = &con};
  CHECK_OK(st_render_forward_d(&in, &out));
  CHECK(con == 0);
  sg = 10;
  in.med = NULL;
  CHECK_OK(st_render_forward_d(&in, &out));
  CHECK(isinf(con));
}

/* The transmittance and the medium run as products of one exp or expm1 a
 * step (st_render.c, exp_pair): optical depths far below a rounding unit of
 * 1 must keep their relative precision, as -expm1 gives it.  Ray 0: ten
 * touching intervals of tau = 1e-12 and colour 1, so clean = opacity =
 * 1 - e^{-1e-11}; ray 1: no object and sigma_bs 1e-10 .. 1e-8, so the
 * telescoped backscatter is B (1 - e^{-sigma_bs far}). */
ST_TEST(tiny_optical_depths_keep_relative_precision) {
  batch *b = batch_new(2);
  const double B[3] = {0.2, 0.3, 0.4}, bs[3] = {1e-10, 1e-9, 1e-8}, far = 3.0;
  int64_t k = 0;
  for (size_t r = 0; r < 2; r++) {
    b->rs[r] = k;
    for (int i = 0; i < 10; i++, k++) {
      b->t0[k] = 0.5 + 0.1 * i, b->t1[k] = 0.5 + 0.1 * (i + 1);
      b->sigma[k] = r == 0 ? 1e-11 : 0.0;
      for (int c = 0; c < 3; c++) b->c[c][k] = 1.0;
    }
    b->far[r] = far;
    for (int c = 0; c < 3; c++) {
      *medp(b, ST_MED_CMED_R + c, r) = r == 0 ? 0.0 : B[c];
      *medp(b, ST_MED_BS_R + c, r) = r == 0 ? 0.0 : bs[c];
      *medp(b, ST_MED_ATTN_R + c, r) = 0.0;
    }
  }
  b->rs[2] = k;
  b->has_med = b->has_far = 1;
  outs o;
  CHECK_OK(render_d(b, &o));
  const double op = -expm1(-1e-11);
  CHECK(fabs(o.opacity[0] - op) <= 1e-13 * op);
  for (int c = 0; c < 3; c++) {
    CHECK(fabs(o.clean[c * 2] - op) <= 1e-13 * op);
    double e = B[c] * -expm1(-bs[c] * far);
    CHECK(fabs(o.bsc[c * 2 + 1] - e) <= 1e-13 * e);
    CHECK(fabs(o.rgb[c * 2 + 1] - e) <= 1e-13 * e);
  }
  CHECK(o.trans[1] == 1.0);
  free(b);
}

ST_TEST(open_water_gives_backscatter_at_range) {
  const double B[3] = {0.07, 0.2, 0.39}, bs[3] = {0.95, 0.0, 0.7};
  const double fars[] = {0.5, 3.0, 40.0, INFINITY};
  for (size_t f = 0; f < 4; f++) {
    batch *b = batch_new(1);
    b->rs[0] = b->rs[1] = 0; /* no samples at all */
    b->has_med = 1;
    b->has_far = 1;
    b->far[0] = fars[f];
    for (int c = 0; c < 3; c++) {
      *medp(b, ST_MED_CMED_R + c, 0) = B[c];
      *medp(b, ST_MED_BS_R + c, 0) = bs[c];
      *medp(b, ST_MED_ATTN_R + c, 0) = 0.5;
    }
    outs o;
    CHECK_OK(render_d(b, &o));
    for (int c = 0; c < 3; c++) {
      double e = bs[c] == 0.0 ? 0.0 : (isinf(fars[f]) ? B[c] : B[c] * (1.0 - exp(-bs[c] * fars[f])));
      CHECK_NEAR(o.rgb[c], e, 1e-15);
      if (isinf(fars[f]) && bs[c] > 0.0) CHECK(o.rgb[c] == B[c]);
      CHECK(o.clean[c] == 0.0 && o.direct[c] == 0.0);
    }
    CHECK(o.trans[0] == 1.0 && o.opacity[0] == 0.0 && o.depth[0] == 0.0 && o.median[0] == 0.0);
    free(b);
  }
  /* far == NULL is INFINITY, float path: exactly B_inf, and sigma_bs = 0 is
   * 0 (not NaN) with its gradient finite */
  float med[9] = {0.07f, 0.2f, 0.39f, 0.95f, 0.0f, 1e-30f, 0.3f, 0.3f, 0.3f};
  int64_t rs[2] = {0, 0};
  /* no samples at all (a view of a field with no occupied cell): the sample
   * arrays may be NULL */
  st_render_input in = {1, rs, NULL, NULL, NULL, NULL, NULL, NULL, med, NULL};
  float rgb[3];
  st_render_output out = {rgb, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL};
  CHECK_OK(st_render_forward(&in, &out));
  CHECK(rgb[0] == 0.07f);
  CHECK(rgb[1] == 0.0f);
  CHECK(rgb[2] == 0.39f);
  float d_rgb[3] = {1, 1, 1}, d_med[9];
  st_render_grads g = {NULL, NULL, NULL, NULL, d_med};
  CHECK_OK(st_render_backward(&in, d_rgb, 0.0f, &g, NULL));
  for (int i = 0; i < 9; i++) CHECK(isfinite(d_med[i]));
  CHECK_NEAR(d_med[ST_MED_CMED_R], 1.0, 1e-7); /* d rgb / d B_inf = 1 */
  CHECK(d_med[ST_MED_BS_G] == 0.0f);           /* the documented choice at the jump */
  CHECK(d_med[ST_MED_BS_R] == 0.0f);           /* -p e^{-sb p} with p = 0 */
}

ST_TEST(no_medium_is_standard_nerf) {
  st_rng rng;
  st_rng_seed(&rng, 11, 1);
  batch *b = batch_new(MAXR);
  gen_cfg g = {0, 12, 1.0, 0.01, 0.4, -2, 1.5, 0, 0, 0, 0};
  gen_batch(b, &rng, &g);
  outs o;
  CHECK_OK(render_d(b, &o));
  for (size_t r = 0; r < b->nrays; r++) {
    /* textbook NeRF compositing: C = sum T_i (1 - e^{-sigma_i delta_i}) c_i, T by products */
    double T = 1.0, C[3] = {0, 0, 0}, wsum = 0, wt = 0;
    for (int64_t k = b->rs[r]; k < b->rs[r + 1]; k++) {
      double e = exp(-b->sigma[k] * (b->t1[k] - b->t0[k]));
      for (int c = 0; c < 3; c++) C[c] += T * (1.0 - e) * b->c[c][k];
      wsum += T * (1.0 - e);
      wt += T * (1.0 - e) * 0.5 * (b->t0[k] + b->t1[k]);
      T *= e;
    }
    for (int c = 0; c < 3; c++) {
      size_t i = (size_t)c * b->nrays + r;
      CHECK_CLOSE(o.rgb[i], C[c], 1e-12, 1e-15);
      CHECK(o.rgb[i] == o.clean[i] && o.rgb[i] == o.direct[i]);
      CHECK(o.bsc[i] == 0.0);
    }
    CHECK_CLOSE(o.trans[r], T, 1e-12, 1e-300);
    CHECK_CLOSE(o.opacity[r], 1.0 - T, 1e-12, 1e-15);
    CHECK_CLOSE(o.depth[r], wsum > 0 ? wt / wsum : 0.0, 1e-12, 1e-15);
  }
  free(b);
}

ST_TEST(medium_matches_reference_and_clean_is_medium_free) {
  st_rng rng;
  st_rng_seed(&rng, 12, 1);
  for (int variant = 1; variant <= 6; variant++) {
    if (variant != 1 && variant != 3 && variant != 6) continue;
    batch *b = batch_new(MAXR);
    gen_cfg g = {0, 10, 2.0, 0.01, 0.5, -2, 1.5, variant, 0.0, 1.5, 2};
    gen_batch(b, &rng, &g);
    outs o, o0;
    CHECK_OK(render_d(b, &o));
    b->has_med = 0;
    CHECK_OK(render_d(b, &o0));
    b->has_med = 1;
    for (size_t r = 0; r < b->nrays; r++) {
      double rgb[3], clean[3], bsc[3];
      ref_render(b, r, rgb, clean, bsc);
      for (int c = 0; c < 3; c++) {
        size_t i = (size_t)c * b->nrays + r;
        CHECK_CLOSE(o.rgb[i], rgb[c], 1e-11, 1e-14);
        CHECK_CLOSE(o.bsc[i], bsc[c], 1e-11, 1e-14);
        CHECK_CLOSE(o.direct[i] + o.bsc[i], o.rgb[i], 1e-14, 1e-15);
        CHECK(o.clean[i] == o0.rgb[i]);
        CHECK_CLOSE(o.clean[i], clean[c], 1e-12, 1e-15);
      }
    }
    free(b);
  }
}

ST_TEST(median_and_expected_depth_by_hand) {
  batch *b = batch_new(2);
  /* ray 0: [1,2] with T after = 0.8, then [3,4] sigma 1: S crosses ln 2 at
   * t = 3 + (ln 2 - ln 1.25) */
  b->rs[0] = 0;
  b->rs[1] = 2;
  b->t0[0] = 1, b->t1[0] = 2, b->sigma[0] = log(1.25);
  b->t0[1] = 3, b->t1[1] = 4, b->sigma[1] = 1.0;
  /* ray 1: never reaches 0.5 */
  b->rs[2] = 3;
  b->t0[2] = 1, b->t1[2] = 1.5, b->sigma[2] = 0.2;
  for (int k = 0; k < 3; k++) b->c[0][k] = b->c[1][k] = b->c[2][k] = 0.5;
  outs o;
  CHECK_OK(render_d(b, &o));
  CHECK_NEAR(o.median[0], 3.0 + log(2.0) - log(1.25), 1e-13);
  double w0 = 0.2, w1 = 0.8 * (1 - exp(-1.0));
  CHECK_NEAR(o.depth[0], (w0 * 1.5 + w1 * 3.5) / (w0 + w1), 1e-13);
  CHECK_NEAR(o.opacity[0], w0 + w1, 1e-14);
  CHECK(o.median[1] == 0.0);
  CHECK_NEAR(o.depth[1], 1.25, 1e-14);
  free(b);
}

/* ------------------------------------------------------------------ */
/* the prior                                                           */

ST_TEST(prior_value_derivative_and_kinks) {
  const double Ts[] = {0.0, 1e-9, 0.03, 0.2, 0.5, 0.77, 0.999, 1 - 1e-9, 1.0};
  for (size_t i = 0; i < sizeof Ts / sizeof Ts[0]; i++) {
    double T = Ts[i], dP;
    double P = st_prior_value(T, &dP);
    double direct = -log(6.0 * exp(-fabs(1 - T) / 0.1) + exp(-fabs(T) / 0.1));
    CHECK_CLOSE(P, direct, 1e-14, 1e-15);
    /* one-sided inside [0,1] at the kinks, central elsewhere */
    double h = 1e-7, f;
    if (T == 0.0)
      f = (st_prior_value(T + h, NULL) - P) / h;
    else if (T == 1.0)
      f = (P - st_prior_value(T - h, NULL)) / h;
    else if (T < h || T > 1 - h)
      continue;
    else
      f = (st_prior_value(T + h, NULL) - st_prior_value(T - h, NULL)) / (2 * h);
    CHECK_CLOSE(dP, f, 1e-5, 1e-6);
  }
  /* stable far outside [0,1] too (log-sum-exp) */
  double dP;
  CHECK(isfinite(st_prior_value(-1e6, &dP)) && isfinite(dP));
  CHECK(isfinite(st_prior_value(1e6, &dP)) && isfinite(dP));
  CHECK_CLOSE(st_prior_value(1e6, NULL), 10.0 * (1e6 - 1) - log(6.0), 1e-12, 0);
}

ST_TEST(prior_loss_is_a_weighted_mean_over_samples_or_rays) {
  st_rng rng;
  st_rng_seed(&rng, 13, 1);
  batch *b = batch_new(6);
  gen_cfg g = {0, 9, 1.0, 0.05, 0.5, -1, 1, 6, 0.1, 1.0, 1};
  gen_batch(b, &rng, &g);
  double sum = 0.0;
  for (size_t r = 0; r < b->nrays; r++) {
    double S = 0.0;
    for (int64_t k = b->rs[r]; k < b->rs[r + 1]; k++) {
      sum += st_prior_value(exp(-S), NULL);
      S += b->sigma[k] * (b->t1[k] - b->t0[k]);
    }
  }
  st_render_input_d in = as_input(b);
  st_render_grads_d gr = {0};
  double pl = 0, pl0 = 1;
  CHECK_OK(st_render_backward_d(&in, NULL, 0.25, &gr, &pl));
  CHECK_CLOSE(pl, 0.25 * sum / (double)b->rs[b->nrays], 1e-13, 0);
  CHECK_OK(st_render_backward_d(&in, NULL, 0.0, &gr, &pl0));
  CHECK(pl0 == 0.0);
  /* the end prior: end_weight times the mean over rays of P(T_n) */
  double esum = 0.0;
  for (size_t r = 0; r < b->nrays; r++) {
    double S = 0.0;
    for (int64_t k = b->rs[r]; k < b->rs[r + 1]; k++) S += b->sigma[k] * (b->t1[k] - b->t0[k]);
    esum += st_prior_value(exp(-S), NULL);
  }
  st_render_prior pr = {0.25, 0.5, 0};
  CHECK_OK(st_render_backward_ex_d(&in, NULL, &pr, &gr, &pl));
  CHECK_CLOSE(pl, 0.25 * sum / (double)b->rs[b->nrays] + 0.5 * esum / (double)b->nrays, 1e-13, 0);
  /* per ray: the mean of each ray's samples, then over the rays (rays of
   * 1..9 samples here, so it differs from the batch mean); a ray without
   * samples adds nothing */
  double rsum = 0.0;
  int differ = 0;
  for (size_t r = 0; r < b->nrays; r++) {
    double S = 0.0, s = 0.0;
    int64_t n = b->rs[r + 1] - b->rs[r];
    for (int64_t k = b->rs[r]; k < b->rs[r + 1]; k++) {
      s += st_prior_value(exp(-S), NULL);
      S += b->sigma[k] * (b->t1[k] - b->t0[k]);
    }
    if (n > 0) rsum += s / (double)n;
    differ |= n != b->rs[1] - b->rs[0];
  }
  CHECK(differ);
  st_render_prior pq = {0.25, 0.5, 1};
  CHECK_OK(st_render_backward_ex_d(&in, NULL, &pq, &gr, &pl));
  CHECK_CLOSE(pl, 0.25 * rsum / (double)b->nrays + 0.5 * esum / (double)b->nrays, 1e-13, 0);
  CHECK(fabs(rsum / (double)b->nrays - sum / (double)b->rs[b->nrays]) > 1e-6);
  free(b);
}

/* ------------------------------------------------------------------ */
/* gradients                                                           */

/* The water term against central differences in double on each medium
 * input (c_med, sigma_bs, sigma_attn of every ray), with finite, infinite
 * and short far bounds; rays that never reach the onset contribute nothing;
 * d_med is added to, not overwritten. */
ST_TEST(water_loss_gradcheck) {
  st_rng rng;
  st_rng_seed(&rng, 31, 1);
  for (int trial = 0; trial < 4; trial++) {
    batch *b = batch_new(10);
    gen_cfg g = {1, 9, 1.0, 0.05, 0.5, -1.5, 1.0, 6, 0.05, 1.2, 2};
    gen_batch(b, &rng, &g);
    double y[3 * MAXR], d[ST_MED_NCH * MAXR], base[ST_MED_NCH * MAXR];
    for (size_t i = 0; i < 3 * b->nrays; i++) y[i] = 0.05 + 0.5 * st_rng_f64(&rng);
    for (size_t i = 0; i < ST_MED_NCH * b->nrays; i++) base[i] = d[i] = 0.25 * (double)i; /* added to */
    st_render_input_d in = as_input(b);
    const double w = 0.7, kappa = 0.2;
    double L = 0;
    CHECK_OK(st_render_water_loss_d(&in, y, w, kappa, d, &L));
    CHECK(L > 0 && isfinite(L));
    double worst = 0;
    for (size_t i = 0; i < ST_MED_NCH * b->nrays; i++) {
      double x0 = b->med[i], h = 1e-6 * fmax(1.0, fabs(x0)), Lp, Lm;
      b->med[i] = x0 + h;
      in = as_input(b);
      CHECK_OK(st_render_water_loss_d(&in, y, w, kappa, NULL, &Lp));
      b->med[i] = x0 - h;
      in = as_input(b);
      CHECK_OK(st_render_water_loss_d(&in, y, w, kappa, NULL, &Lm));
      b->med[i] = x0;
      double fd = (Lp - Lm) / (2 * h), an = d[i] - base[i];
      double err = fabs(fd - an) / fmax(1e-4, fabs(fd) + fabs(an)); /* FD roundoff ~1e-10 */
      worst = fmax(worst, err);
      CHECK_MSG(err < 1e-5, "trial %d input %zu: analytic %.10g, central difference %.10g", trial, i, an, fd);
    }
    if (trial == 0) printf("  water term vs central differences: max rel err %.3g\n", worst);
    free(b);
  }
  /* a ray whose weight never reaches 5%: no loss, no gradient */
  int64_t rs[2] = {0, 1};
  double t0 = 1, t1 = 1.2, sg = 0.05, c = 0.5, med[9] = {0.1, 0.1, 0.1, 0.2, 0.2, 0.2, 0.3, 0.3, 0.3};
  double y[3] = {0.3, 0.3, 0.3}, dm[9] = {0}, L = -1;
  st_render_input_d in = {1, rs, &t0, &t1, &sg, &c, &c, &c, med, NULL};
  CHECK_OK(st_render_water_loss_d(&in, y, 1.0, 0.1, dm, &L));
  CHECK(L == 0);
  for (int i = 0; i < 9; i++) CHECK(dm[i] == 0);
}

/* The distortion loss literally: product-form T, the O(n^2) double sum. */
static double ref_distortion(const batch *b, double weight) {
  double sum = 0.0;
  for (size_t r = 0; r < b->nrays; r++) {
    double w[MAXS], m[MAXS], du[MAXS], T = 1.0;
    int64_t a = b->rs[r], n = b->rs[r + 1] - a;
    for (int64_t i = 0; i < n; i++) {
      double alpha = 1.0 - exp(-b->sigma[a + i] * (b->t1[a + i] - b->t0[a + i]));
      double u0 = b->t0[a + i] <= 1 ? b->t0[a + i] : 2 - 1 / b->t0[a + i];
      double u1 = b->t1[a + i] <= 1 ? b->t1[a + i] : 2 - 1 / b->t1[a + i];
      w[i] = T * alpha, m[i] = 0.5 * (u0 + u1), du[i] = u1 - u0;
      T *= 1.0 - alpha;
    }
    for (int64_t i = 0; i < n; i++) {
      for (int64_t j = 0; j < n; j++) sum += w[i] * w[j] * fabs(m[i] - m[j]);
      sum += w[i] * w[i] * du[i] / 3.0;
    }
  }
  return weight * sum / (double)b->nrays;
}

/* mip-NeRF 360's distortion loss: the O(n) prefix sums against the literal
 * double sum, its sigma gradient against central differences in double over
 * thin, thick and near-opaque samples (on both sides of t = 1, where the
 * spacing bends), added to d_sigma; closed forms for one and two samples;
 * the float path; weight 0 does nothing. */
ST_TEST(distortion_loss_value_and_gradcheck) {
  st_rng rng;
  st_rng_seed(&rng, 37, 1);
  const double lsig[3][2] = {{-1.5, 0.5}, {-0.5, 1.5}, {0.5, 2.5}};
  for (int trial = 0; trial < 6; trial++) {
    batch *b = batch_new(8);
    gen_cfg g = {1, 12, trial % 2 ? 1.6 : 0.3, 0.01, 0.3, lsig[trial % 3][0], lsig[trial % 3][1], 0, 0, 0, 0};
    gen_batch(b, &rng, &g);
    st_render_input_d in = as_input(b);
    int64_t ns = b->rs[b->nrays];
    double d[MAXS], base[MAXS], L = -1;
    for (int64_t i = 0; i < ns; i++) base[i] = d[i] = 0.125 * (double)i; /* added to */
    const double w = 0.3;
    CHECK_OK(st_render_distortion_loss_d(&in, w, d, &L));
    double ref = ref_distortion(b, w);
    CHECK_MSG(fabs(L - ref) <= 1e-12 * fmax(1e-3, ref), "trial %d: loss %.15g, literal double sum %.15g", trial, L,
              ref);
    double worst = 0;
    for (int64_t i = 0; i < ns; i++) {
      double x0 = b->sigma[i], h = 1e-6 * x0, Lp, Lm;
      b->sigma[i] = x0 + h;
      in = as_input(b);
      CHECK_OK(st_render_distortion_loss_d(&in, w, NULL, &Lp));
      b->sigma[i] = x0 - h;
      in = as_input(b);
      CHECK_OK(st_render_distortion_loss_d(&in, w, NULL, &Lm));
      b->sigma[i] = x0;
      double fd = (Lp - Lm) / (2 * h), an = d[i] - base[i];
      double err = fabs(fd - an) / fmax(1e-6 * fmax(1.0, L / fmax(x0, 1e-3)), fabs(fd) + fabs(an));
      worst = fmax(worst, err);
      CHECK_MSG(err < 1e-5, "trial %d sample %lld (sigma %g): analytic %.10g, central difference %.10g", trial,
                (long long)i, x0, an, fd);
    }
    if (trial == 0) printf("  distortion loss vs central differences: max rel err %.3g\n", worst);
    /* the float path: same arithmetic, inputs and outputs rounded */
    float t0f[MAXS], t1f[MAXS], sf[MAXS], cf[MAXS] = {0}, df[MAXS] = {0};
    for (int64_t i = 0; i < ns; i++) t0f[i] = (float)b->t0[i], t1f[i] = (float)b->t1[i], sf[i] = (float)b->sigma[i];
    st_render_input inf = {b->nrays, b->rs, t0f, t1f, sf, cf, cf, cf, NULL, NULL};
    double Lf = -1;
    CHECK_OK(st_render_distortion_loss(&inf, w, df, &Lf));
    CHECK_MSG(fabs(Lf - L) <= 1e-4 * fmax(1e-3, L), "trial %d: float loss %g, double %g", trial, Lf, L);
    for (int64_t i = 0; i < ns; i++)
      CHECK_MSG(fabs(df[i] - (d[i] - base[i])) <= 1e-3 * fabs(d[i] - base[i]) + 1e-6, "sample %lld: %g vs %g",
                (long long)i, df[i], d[i] - base[i]);
    free(b);
  }
  /* one opaque sample: w = 1, L = du / 3; two samples by hand */
  int64_t rs1[2] = {0, 1}, rs2[2] = {0, 2};
  double t0[2] = {0.2, 1.5}, t1[2] = {0.6, 3.0}, sg[2] = {1e6, 0}, c[2] = {0.5, 0.5}, L = -1;
  st_render_input_d in1 = {1, rs1, t0, t1, sg, c, c, c, NULL, NULL};
  CHECK_OK(st_render_distortion_loss_d(&in1, 1.0, NULL, &L));
  CHECK_NEAR(L, 0.4 / 3.0, 1e-14);
  sg[0] = 2.0, sg[1] = 0.7;
  double w1 = 1 - exp(-0.8), w2 = exp(-0.8) * (1 - exp(-0.7 * 1.5));
  double u0 = 2 - 1 / 1.5, u1 = 2 - 1 / 3.0, m1 = 0.4, m2 = 0.5 * (u0 + u1);
  double want = 2 * w1 * w2 * (m2 - m1) + (w1 * w1 * 0.4 + w2 * w2 * (u1 - u0)) / 3.0;
  st_render_input_d in2 = {1, rs2, t0, t1, sg, c, c, c, NULL, NULL};
  CHECK_OK(st_render_distortion_loss_d(&in2, 2.0, NULL, &L));
  CHECK_NEAR(L, 2.0 * want, 1e-14);
  /* weight 0: loss 0, gradient untouched */
  double dz[2] = {7, 8};
  CHECK_OK(st_render_distortion_loss_d(&in2, 0.0, dz, &L));
  CHECK(L == 0 && dz[0] == 7 && dz[1] == 8);
  CHECK(st_render_distortion_loss_d(&in2, -1.0, dz, &L) == ST_ERR_ARG);
}

/* The SfM depth loss: the value against its definition by hand (product-
 * form T), the sigma gradient against central differences in double, added
 * to d_sigma; rays without a target (0, NaN) give nothing; the mean is over
 * the rays with a target; closed forms. */
ST_TEST(depth_loss_value_and_gradcheck) {
  st_rng rng;
  st_rng_seed(&rng, 41, 1);
  const double lsig[3][2] = {{-1.0, 0.5}, {-0.3, 1.5}, {0.5, 2.5}};
  for (int trial = 0; trial < 6; trial++) {
    batch *b = batch_new(9);
    gen_cfg g = {1, 12, trial % 2 ? 1.6 : 0.3, 0.01, 0.3, lsig[trial % 3][0], lsig[trial % 3][1], 0, 0, 0, 0};
    gen_batch(b, &rng, &g);
    double ts[MAXR];
    size_t nt = 0;
    for (size_t r = 0; r < b->nrays; r++) {
      int64_t a = b->rs[r], e = b->rs[r + 1];
      /* a target inside the ray's samples, or none */
      ts[r] = r % 4 == 3 ? (r % 8 == 3 ? NAN : 0.0) : b->t0[a] + (b->t1[e - 1] - b->t0[a]) * st_rng_f64(&rng);
      nt += ts[r] > 0;
    }
    const double w = 0.4, kappa = 0.05;
    double ref = 0;
    for (size_t r = 0; r < b->nrays; r++) {
      if (!(ts[r] > 0)) continue;
      double T = 1, lr = 1;
      for (int64_t i = b->rs[r]; i < b->rs[r + 1]; i++) {
        double alpha = 1 - exp(-b->sigma[i] * (b->t1[i] - b->t0[i]));
        double e = (0.5 * (b->t0[i] + b->t1[i]) - ts[r]) / (kappa * ts[r]);
        lr -= T * alpha / (1 + e * e);
        T *= 1 - alpha;
      }
      ref += lr;
    }
    ref *= w / (double)nt;
    st_render_input_d in = as_input(b);
    int64_t ns = b->rs[b->nrays];
    double d[MAXS], base[MAXS], L = -1;
    for (int64_t i = 0; i < ns; i++) base[i] = d[i] = -0.25 * (double)i;
    CHECK_OK(st_render_depth_loss_d(&in, ts, w, kappa, d, &L));
    CHECK_MSG(fabs(L - ref) <= 1e-12, "trial %d: loss %.15g, by hand %.15g", trial, L, ref);
    double worst = 0;
    for (int64_t i = 0; i < ns; i++) {
      double x0 = b->sigma[i], h = 1e-5 * x0, Lp, Lm;
      b->sigma[i] = x0 + h;
      in = as_input(b);
      CHECK_OK(st_render_depth_loss_d(&in, ts, w, kappa, NULL, &Lp));
      b->sigma[i] = x0 - h;
      in = as_input(b);
      CHECK_OK(st_render_depth_loss_d(&in, ts, w, kappa, NULL, &Lm));
      b->sigma[i] = x0;
      double fd = (Lp - Lm) / (2 * h), an = d[i] - base[i];
      /* FD roundoff ~1e-16 L / h: relative below gradients of L / sigma's 1e-5 */
      double err = fabs(fd - an) / fmax(1e-5 * L / x0, fabs(fd) + fabs(an));
      worst = fmax(worst, err);
      CHECK_MSG(err < 1e-5, "trial %d sample %lld (sigma %g): analytic %.10g, central difference %.10g", trial,
                (long long)i, x0, an, fd);
    }
    if (trial == 0) printf("  depth loss vs central differences: max rel err %.3g\n", worst);
    free(b);
  }
  /* an opaque sample centred on the target: 0; a transparent ray: 1; one
   * sample off by kappa t*: 1 - w / 2 */
  int64_t rs[2] = {0, 1};
  double t0 = 0.9, t1 = 1.1, sg = 1e9, c = 0.5, L = -1, tgt = 1.0;
  st_render_input_d in = {1, rs, &t0, &t1, &sg, &c, &c, &c, NULL, NULL};
  CHECK_OK(st_render_depth_loss_d(&in, &tgt, 1.0, 0.05, NULL, &L));
  CHECK_NEAR(L, 0.0, 1e-15);
  sg = 0;
  CHECK_OK(st_render_depth_loss_d(&in, &tgt, 1.0, 0.05, NULL, &L));
  CHECK_NEAR(L, 1.0, 1e-15);
  sg = 2.0, tgt = 1.0 / 1.05; /* midpoint 1 = t* (1 + kappa) */
  CHECK_OK(st_render_depth_loss_d(&in, &tgt, 3.0, 0.05, NULL, &L));
  CHECK_NEAR(L, 3.0 * (1 - (1 - exp(-0.4)) / 2), 1e-14);
  double dz = 5;
  tgt = NAN;
  CHECK_OK(st_render_depth_loss_d(&in, &tgt, 1.0, 0.05, &dz, &L));
  CHECK(L == 0 && dz == 5);
  CHECK(st_render_depth_loss_d(&in, &tgt, 1.0, 0.0, &dz, &L) == ST_ERR_ARG);
}

ST_TEST(gradcheck_regimes) {
  st_rng rng;
  st_rng_seed(&rng, 14, 1);
  struct {
    const char *name;
    gen_cfg g;
  } cases[] = {
      {"generic v6 far mixed", {1, 8, 1.0, 0.01, 0.5, -1.5, 1.0, 6, 0.05, 1.5, 2}},
      {"generic v3 far inf", {0, 8, 1.0, 0.01, 0.5, -1.5, 1.0, 3, 0.05, 1.5, 0}},
      {"generic v1 far finite", {0, 8, 1.0, 0.01, 0.5, -1.5, 1.0, 1, 0.05, 1.5, 1}},
      {"no medium", {0, 8, 1.0, 0.01, 0.5, -1.5, 1.0, 0, 0, 0, 0}},
      {"sigma huge", {1, 6, 1.0, 0.01, 0.5, 20, 30, 6, 0.05, 1.5, 2}},
      {"sigma tiny", {1, 6, 1.0, 0.01, 0.5, -9, -6, 6, 0.05, 1.5, 2}},
      {"delta tiny, sigma 1e9", {1, 8, 1.0, 1e-9, 2e-9, 8.5, 9.5, 6, 0.05, 1.5, 2}},
      {"s large", {1, 6, 1e4, 0.1, 5.0, -1, 0.5, 6, 1e-5, 3e-4, 2}},
      {"s large, strong medium", {1, 4, 1e4, 0.1, 5.0, -1, 0.5, 6, 0.5, 1.5, 2}},
      {"sigma_bs tiny", {1, 8, 1.0, 0.01, 0.5, -1, 1, 6, 0.0, 1e-8, 1}},
  };
  /* (per-sample prior, end-of-ray prior, per-ray mean) */
  const double weights[][3] = {{0.0, 0.0, 0}, {0.3, 0.0, 0}, {0.3, 0.7, 0}, {0.3, 0.7, 1}};
  for (size_t ci = 0; ci < sizeof cases / sizeof cases[0]; ci++) {
    for (int wi = 0; wi < 4; wi++) {
      batch *b = batch_new(5);
      gen_batch(b, &rng, &cases[ci].g);
      char label[128];
      snprintf(label, sizeof label, "%s, prior %g end %g%s", cases[ci].name, weights[wi][0], weights[wi][1],
               weights[wi][2] ? " per ray" : "");
      g_end_weight = weights[wi][1];
      g_per_ray = (int)weights[wi][2];
      double worst = gradcheck(b, &rng, weights[wi][0], label);
      g_end_weight = 0.0;
      g_per_ray = 0;
      printf("  gradcheck %-36s worst rel err %.2e\n", label, worst);
      free(b);
    }
  }
}

ST_TEST(gradcheck_medium_edges) {
  /* sigma_bs = 0 and sigma_attn = 0 channels, c_med at exactly 0 and 1, in
   * every variant pattern, with finite and infinite far */
  st_rng rng;
  st_rng_seed(&rng, 15, 1);
  const int variants[] = {1, 3, 6};
  for (int vi = 0; vi < 3; vi++) {
    for (int fm = 0; fm < 3; fm++) {
      batch *b = batch_new(4);
      gen_cfg g = {1, 6, 1.0, 0.02, 0.5, -1, 1, variants[vi], 0.1, 1.2, fm};
      gen_batch(b, &rng, &g);
      for (size_t r = 0; r < b->nrays; r++) {
        *medp(b, ST_MED_CMED_R, r) = 0.0;
        *medp(b, ST_MED_CMED_G, r) = 1.0;
        if (variants[vi] == 1) {
          if (r % 2 == 0)
            for (int c = 0; c < 3; c++) *medp(b, ST_MED_BS_R + c, r) = *medp(b, ST_MED_ATTN_R + c, r) = 0.0;
        } else {
          *medp(b, ST_MED_BS_R + (int)(r % 3), r) = 0.0;
          *medp(b, ST_MED_ATTN_R + (int)(r % 3), r) = 0.0;
          if (variants[vi] == 6) *medp(b, ST_MED_ATTN_R + (int)((r + 1) % 3), r) = 0.0;
        }
      }
      /* one sample with sigma exactly 0 */
      if (b->rs[1] > 0) b->sigma[0] = 0.0;
      char label[96];
      snprintf(label, sizeof label, "edges v%d far mode %d", variants[vi], fm);
      double worst = gradcheck(b, &rng, 0.3, label);
      printf("  gradcheck %-36s worst rel err %.2e\n", label, worst);
      free(b);
    }
  }
}

/* ------------------------------------------------------------------ */
/* float path                                                          */

ST_TEST(float_path_matches_double_and_stays_finite) {
  st_rng rng;
  st_rng_seed(&rng, 16, 1);
  batch *b = batch_new(MAXR);
  gen_cfg g = {0, 12, 2.0, 0.01, 0.5, -2, 2, 6, 0.0, 1.5, 2};
  gen_batch(b, &rng, &g);
  size_t nr = b->nrays;
  int64_t ns = b->rs[nr];
  /* round the inputs to float first so both paths see the same numbers */
  float t0[MAXS], t1[MAXS], sg[MAXS], cf[3][MAXS], med[ST_MED_NCH * MAXR], far[MAXR], drgbf[3 * MAXR];
  double drgb[3 * MAXR];
  for (int64_t k = 0; k < ns; k++) {
    t0[k] = (float)b->t0[k], t1[k] = (float)b->t1[k], sg[k] = (float)b->sigma[k];
    b->t0[k] = t0[k], b->t1[k] = t1[k], b->sigma[k] = sg[k];
    for (int c = 0; c < 3; c++) cf[c][k] = (float)b->c[c][k], b->c[c][k] = cf[c][k];
  }
  for (size_t i = 0; i < ST_MED_NCH * nr; i++) med[i] = (float)b->med[i], b->med[i] = med[i];
  for (size_t r = 0; r < nr; r++) far[r] = (float)b->far[r], b->far[r] = far[r];
  for (size_t i = 0; i < 3 * nr; i++) drgbf[i] = (float)(2 * st_rng_f64(&rng) - 1), drgb[i] = drgbf[i];
  st_render_input in = {nr, b->rs, t0, t1, sg, cf[0], cf[1], cf[2], med, far};
  float rgb[3 * MAXR], cl[3 * MAXR], dir[3 * MAXR], bsc[3 * MAXR], tr[MAXR], dep[MAXR], dm[MAXR], op[MAXR];
  st_render_output out = {rgb, cl, dir, bsc, tr, dep, dm, op, NULL};
  CHECK_OK(st_render_forward(&in, &out));
  outs o;
  CHECK_OK(render_d(b, &o));
  for (size_t i = 0; i < 3 * nr; i++) {
    CHECK(rgb[i] == (float)o.rgb[i]);
    CHECK(cl[i] == (float)o.clean[i]);
    CHECK(bsc[i] == (float)o.bsc[i]);
  }
  for (size_t r = 0; r < nr; r++) CHECK(dep[r] == (float)o.depth[r] && dm[r] == (float)o.median[r]);
  float gs[MAXS], gc[3][MAXS], gm[ST_MED_NCH * MAXR];
  double gsd[MAXS], gcd[3][MAXS], gmd[ST_MED_NCH * MAXR];
  st_render_grads gf = {gs, gc[0], gc[1], gc[2], gm};
  st_render_grads_d gd = {gsd, gcd[0], gcd[1], gcd[2], gmd};
  double plf, pld;
  CHECK_OK(st_render_backward(&in, drgbf, 0.3f, &gf, &plf));
  st_render_input_d ind = as_input(b);
  CHECK_OK(st_render_backward_d(&ind, drgb, (double)0.3f, &gd, &pld));
  CHECK(plf == pld);
  for (int64_t k = 0; k < ns; k++) {
    CHECK(gs[k] == (float)gsd[k]);
    for (int c = 0; c < 3; c++) CHECK(gc[c][k] == (float)gcd[c][k]);
  }
  for (size_t i = 0; i < ST_MED_NCH * nr; i++) CHECK(gm[i] == (float)gmd[i]);
  free(b);

  /* extremes: sigma 1e30 and +inf, delta 1e-9-ish (float spacing), s 1e4,
   * sigma_bs = 0, c_med 0/1: everything finite */
  float xt0[] = {0.0f, 1.0f, 2.0f, 1e4f, 1e4f + 1.0f, 0.5f, 0.50000006f, 3.0f};
  float xt1[] = {0.0f, 1.0f, 2.5f, 1e4f + 0.5f, 1e4f + 2.0f, 0.50000006f, 0.6f, 3.5f};
  float xs[] = {1e30f, INFINITY, 1e30f, 1e30f, 0.0f, INFINITY, 1e-30f, 3.0f};
  int64_t xrs[] = {0, 2, 3, 5, 7, 8};
  float xc[8] = {0, 1, 0.5f, 0.5f, 1, 1, 0, 0.3f};
  float xm[ST_MED_NCH * 5], xf[5] = {INFINITY, 2.0f, 1e4f, INFINITY, 3.2f};
  for (int r = 0; r < 5; r++)
    for (int c = 0; c < 3; c++) {
      xm[(ST_MED_CMED_R + c) * 5 + r] = (float)(c == 0 ? 0 : (c == 1 ? 1 : 0.4));
      xm[(ST_MED_BS_R + c) * 5 + r] = c == r % 3 ? 0.0f : (r == 2 ? 1e-3f : 5.0f);
      xm[(ST_MED_ATTN_R + c) * 5 + r] = c == (r + 1) % 3 ? 0.0f : 2.0f;
    }
  st_render_input xin = {5, xrs, xt0, xt1, xs, xc, xc, xc, xm, xf};
  float xr[15], xcl[15], xd[15], xb[15], xtr[5], xdep[5], xdm[5], xop[5];
  st_render_output xout = {xr, xcl, xd, xb, xtr, xdep, xdm, xop, NULL};
  CHECK_OK(st_render_forward(&xin, &xout));
  for (int i = 0; i < 15; i++) CHECK_MSG(isfinite(xr[i]) && isfinite(xcl[i]) && isfinite(xb[i]), "extreme output %d", i);
  for (int i = 0; i < 5; i++) CHECK(isfinite(xtr[i]) && isfinite(xdep[i]) && isfinite(xdm[i]) && isfinite(xop[i]));
  float xg[8], xgc[3][8], xgm[ST_MED_NCH * 5], xdr[15];
  for (int i = 0; i < 15; i++) xdr[i] = 1.0f;
  st_render_grads xgr = {xg, xgc[0], xgc[1], xgc[2], xgm};
  double xpl;
  CHECK_OK(st_render_backward(&xin, xdr, 1.0f, &xgr, &xpl));
  for (int k = 0; k < 8; k++) CHECK_MSG(isfinite(xg[k]) && isfinite(xgc[0][k]), "extreme grad %d: %g", k, xg[k]);
  for (int i = 0; i < ST_MED_NCH * 5; i++) CHECK_MSG(isfinite(xgm[i]), "extreme d_med %d: %g", i, xgm[i]);
  CHECK(isfinite(xpl));
}

/* ------------------------------------------------------------------ */
/* validation, determinism, speed                                      */

ST_TEST(invalid_inputs_are_rejected_with_ray_and_sample) {
  float t0[] = {1, 2, 3, 2.5f}, t1[] = {1.5f, 2.5f, 3.5f, 2.8f}, sg[] = {1, 1, 1, 1}, c[] = {0.5f, 0.5f, 0.5f, 0.5f};
  int64_t rs[] = {0, 2, 4};
  st_render_input in = {2, rs, t0, t1, sg, c, c, c, NULL, NULL};
  float rgb[6];
  st_render_output out = {rgb, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL};
  CHECK(st_render_forward(&in, &out) == ST_ERR_RANGE); /* ray 1: [3,3.5] then [2.5,2.8] */
  CHECK(strstr(st_error_message(), "ray 1 sample 1") != NULL);
  t0[3] = 4, t1[3] = 4.5f;
  CHECK_OK(st_render_forward(&in, &out));
  sg[2] = NAN;
  CHECK(st_render_forward(&in, &out) == ST_ERR_NUMERIC);
  CHECK(strstr(st_error_message(), "ray 1 sample 0") != NULL);
  sg[2] = -1;
  CHECK(st_render_forward(&in, &out) == ST_ERR_RANGE);
  sg[2] = 1;
  float med[18] = {0};
  med[ST_MED_BS_R * 2 + 1] = -0.1f;
  in.med = med;
  CHECK(st_render_forward(&in, &out) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "ray 1") != NULL);
  float dr[6] = {1, 1, 1, 1, 1, 1}, ds[4];
  st_render_grads g = {ds, NULL, NULL, NULL, NULL};
  CHECK(st_render_backward(&in, dr, 0.0f, &g, NULL) == ST_ERR_RANGE);
  in.med = NULL;
  float far[2] = {NAN, 1};
  in.far = far;
  CHECK(st_render_forward(&in, &out) == ST_ERR_NUMERIC);
  int64_t badrs[] = {0, 3, 2};
  in.far = NULL;
  in.ray_start = badrs;
  CHECK(st_render_forward(&in, &out) == ST_ERR_RANGE);
}

typedef struct {
  size_t nrays;
  int64_t *rs;
  float *t0, *t1, *sg, *r, *g, *b, *med, *far, *drgb;
} bigbatch;

static void big_make(bigbatch *bb, size_t nrays, int spr, uint64_t seed) {
  st_rng rng;
  st_rng_seed(&rng, seed, 3);
  size_t ns = nrays * (size_t)spr;
  bb->nrays = nrays;
  bb->rs = malloc((nrays + 1) * sizeof *bb->rs);
  bb->t0 = malloc(ns * sizeof(float)), bb->t1 = malloc(ns * sizeof(float)), bb->sg = malloc(ns * sizeof(float));
  bb->r = malloc(ns * sizeof(float)), bb->g = malloc(ns * sizeof(float)), bb->b = malloc(ns * sizeof(float));
  bb->med = malloc(ST_MED_NCH * nrays * sizeof(float)), bb->far = malloc(nrays * sizeof(float));
  bb->drgb = malloc(3 * nrays * sizeof(float));
  size_t k = 0;
  for (size_t r = 0; r < nrays; r++) {
    bb->rs[r] = (int64_t)k;
    float t = 0.1f + st_rng_f32(&rng);
    for (int i = 0; i < spr; i++, k++) {
      t += st_rng_below(&rng, 4) == 0 ? 0.05f * st_rng_f32(&rng) : 0.0f;
      bb->t0[k] = t;
      t += 0.005f + 0.02f * st_rng_f32(&rng);
      bb->t1[k] = t;
      bb->sg[k] = 50.0f * st_rng_f32(&rng) * st_rng_f32(&rng);
      bb->r[k] = st_rng_f32(&rng), bb->g[k] = st_rng_f32(&rng), bb->b[k] = st_rng_f32(&rng);
    }
    bb->far[r] = st_rng_below(&rng, 2) ? INFINITY : t + 1.0f;
    for (int ch = 0; ch < ST_MED_NCH; ch++) bb->med[(size_t)ch * nrays + r] = 0.05f + st_rng_f32(&rng);
    for (int c = 0; c < 3; c++) bb->drgb[(size_t)c * nrays + r] = st_rng_f32(&rng) - 0.5f;
  }
  bb->rs[nrays] = (int64_t)k;
}
static void big_free(bigbatch *bb) {
  free(bb->rs), free(bb->t0), free(bb->t1), free(bb->sg), free(bb->r), free(bb->g), free(bb->b);
  free(bb->med), free(bb->far), free(bb->drgb);
}

ST_TEST(backward_is_deterministic_across_thread_counts) {
  bigbatch bb;
  big_make(&bb, 3000, 17, 21);
  size_t ns = (size_t)bb.rs[bb.nrays];
  st_render_input in = {bb.nrays, bb.rs, bb.t0, bb.t1, bb.sg, bb.r, bb.g, bb.b, bb.med, bb.far};
  float *g1 = malloc(ns * 4 * sizeof(float)), *g2 = malloc(ns * 4 * sizeof(float));
  float *m1 = malloc(ST_MED_NCH * bb.nrays * sizeof(float)), *m2 = malloc(ST_MED_NCH * bb.nrays * sizeof(float));
  double p1, p2;
  int nt = omp_get_max_threads();
  omp_set_num_threads(1);
  st_render_grads a = {g1, g1 + ns, g1 + 2 * ns, g1 + 3 * ns, m1};
  CHECK_OK(st_render_backward(&in, bb.drgb, 1e-2f, &a, &p1));
  omp_set_num_threads(nt > 1 ? nt : 2);
  st_render_grads b = {g2, g2 + ns, g2 + 2 * ns, g2 + 3 * ns, m2};
  CHECK_OK(st_render_backward(&in, bb.drgb, 1e-2f, &b, &p2));
  omp_set_num_threads(nt);
  CHECK(memcmp(g1, g2, ns * 4 * sizeof(float)) == 0);
  CHECK(memcmp(m1, m2, ST_MED_NCH * bb.nrays * sizeof(float)) == 0);
  CHECK(p1 == p2);
  CHECK(p1 > 0.0);
  free(g1), free(g2), free(m1), free(m2);
  big_free(&bb);
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

ST_TEST(throughput_printed) {
  bigbatch bb;
  const size_t nrays = 8192;
  big_make(&bb, nrays, 64, 22);
  size_t ns = (size_t)bb.rs[nrays];
  st_render_input in = {nrays, bb.rs, bb.t0, bb.t1, bb.sg, bb.r, bb.g, bb.b, bb.med, bb.far};
  float *o = malloc(nrays * 12 * sizeof(float)), *g = malloc(ns * 4 * sizeof(float));
  float *gm = malloc(ST_MED_NCH * nrays * sizeof(float));
  st_render_output out = {o, o + 3 * nrays, o + 6 * nrays, o + 9 * nrays, NULL, NULL, NULL, NULL, NULL};
  st_render_grads gr = {g, g + ns, g + 2 * ns, g + 3 * ns, gm};
  double pl;
  int reps = 3;
  double t = now_s();
  for (int i = 0; i < reps; i++) {
    CHECK_OK(st_render_forward(&in, &out));
    CHECK_OK(st_render_backward(&in, bb.drgb, 1e-4f, &gr, &pl));
  }
  t = now_s() - t;
  printf("  render forward+backward, 64 samples/ray, medium on, prior on: %.3g rays/s "
         "(%d threads, %s)\n",
         (double)(reps * nrays) / t, omp_get_max_threads(), st_cpu_model_name());
  CHECK(isfinite(o[0]) && isfinite(g[0]));
  free(o), free(g), free(gm);
  big_free(&bb);
}
