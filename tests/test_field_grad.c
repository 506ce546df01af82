/* Input gradients of the field (field/st_field_grad.h): the double reference
 * against central finite differences of the double forward, the float
 * production path against the double reference and against float finite
 * differences of st_field_forward / st_medium_forward; points in the inner
 * box and in the contracted shell, dense and hashed hash-grid levels. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_field_grad.h"
#include "field/st_hashgrid.h"
#include "field/st_sh.h"
#include "tests/st_test.h"

static void small_config(st_field_config *c, int view_dependent, int kind) {
  st_field_config_default(c);
  c->n_levels = 4;
  c->n_features = 2;
  c->log2_table_size = 10; /* levels 4, 8 dense (125, 729 rows); 16, 32 hashed */
  c->base_resolution = 4;
  c->max_resolution = 32;
  c->density_hidden = 16;
  c->geo_features = 7;
  c->color_hidden = 12;
  c->color_layers = 2;
  c->view_dependent = view_dependent;
  c->medium_kind = kind;
  c->medium_hidden = 10;
  c->seed = 42;
}

/* O(1) table entries (the 1e-4 init would hide the position gradient), MLP
 * weights perturbed off their init. */
static void condition_params(st_field *f, uint64_t seed) {
  st_rng r;
  st_rng_seed(&r, seed, 77);
  float *t = st_field_params(f, 0);
  for (size_t k = 0; k < st_field_param_count(f, 0); k++) t[k] = st_rng_f32(&r) - 0.5f;
  for (int g = 1; g < 4; g++) {
    float *p = st_field_params(f, g);
    for (size_t k = 0; k < st_field_param_count(f, g); k++) p[k] += 0.3f * (st_rng_f32(&r) - 0.5f);
  }
}

static st_field *make_field(int vd, int kind) {
  st_field_config c;
  small_config(&c, vd, kind);
  st_field *f = NULL;
  CHECK_OK(st_field_create(&f, &c));
  if (f) condition_params(f, 5);
  return f;
}

static void rand_dir(st_rng *r, double d[3]) {
  double n;
  do {
    for (int k = 0; k < 3; k++) d[k] = 2.0 * st_rng_f32(r) - 1.0;
    n = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  } while (n < 0.2 || n > 1.0);
  for (int k = 0; k < 3; k++) d[k] /= n;
}

/* A normalised-frame point: inner box (|x|_inf < 0.95) or shell (one axis
 * clearly dominant, 1.2 < |x|_inf < 6). */
static void rand_point(st_rng *r, int shell, double x[3]) {
  if (!shell) {
    for (int k = 0; k < 3; k++) x[k] = 1.9 * st_rng_f32(r) - 0.95;
    return;
  }
  int ax = (int)(st_rng_u32(r) % 3);
  double m = 1.2 + 4.8 * st_rng_f32(r);
  for (int k = 0; k < 3; k++) x[k] = (1.6 * st_rng_f32(r) - 0.8) * m;
  x[ax] = st_rng_u32(r) & 1 ? m : -m;
}

ST_TEST(sh_gradient_fd) {
  st_rng r;
  st_rng_seed(&r, 1, 1);
  double worst = 0;
  for (int trial = 0; trial < 20; trial++) {
    double d[3];
    rand_dir(&r, d);
    for (int deg = 1; deg <= ST_SH_MAX_DEGREE; deg++) {
      double g[48], yp[16], ym[16];
      st_sh_grad_f64(deg, d[0], d[1], d[2], g);
      for (int j = 0; j < 3; j++) {
        double h = 1e-6, p[3] = {d[0], d[1], d[2]}, m[3] = {d[0], d[1], d[2]};
        p[j] += h, m[j] -= h;
        st_sh_eval_f64(deg, p[0], p[1], p[2], yp);
        st_sh_eval_f64(deg, m[0], m[1], m[2], ym);
        for (int k = 0; k < deg * deg; k++) {
          double fd = (yp[k] - ym[k]) / (2 * h), e = fabs(fd - g[3 * k + j]);
          if (e > worst) worst = e;
          CHECK_NEAR(g[3 * k + j], fd, 1e-8);
        }
      }
    }
  }
  CHECK(worst < 1e-8);
}

ST_TEST(contraction_jacobian_fd) {
  st_rng r;
  st_rng_seed(&r, 2, 1);
  enum { NP = 100 };
  float xf[3][NP], gf[3][NP], cf[3][NP], of[3][NP];
  double X[NP][3], GG[NP][3], O[NP][3];
  for (int i = 0; i < NP; i++) {
    rand_point(&r, i % 2, X[i]);
    for (int k = 0; k < 3; k++) GG[i][k] = st_rng_f32(&r) - 0.5;
    st_field_contract_vjp_f64(X[i], GG[i], O[i]);
    for (int k = 0; k < 3; k++) xf[k][i] = (float)X[i][k], gf[k][i] = (float)GG[i][k];
    for (int j = 0; j < 3; j++) {
      double h = 1e-6, p[3] = {X[i][0], X[i][1], X[i][2]}, m[3] = {X[i][0], X[i][1], X[i][2]}, gp[3], gm[3];
      p[j] += h, m[j] -= h;
      st_field_contract_f64(p, gp);
      st_field_contract_f64(m, gm);
      double fd = 0;
      for (int k = 0; k < 3; k++) fd += GG[i][k] * (gp[k] - gm[k]) / (2 * h);
      CHECK_NEAR(O[i][j], fd, 1e-8);
    }
  }
  /* the double contraction equals the float production one; float VJP matches */
  st_field_contract(NP, xf[0], xf[1], xf[2], cf[0], cf[1], cf[2]);
  st_field_contract_vjp(NP, xf[0], xf[1], xf[2], gf[0], gf[1], gf[2], of[0], of[1], of[2]);
  for (int i = 0; i < NP; i++) {
    double gd[3];
    st_field_contract_f64(X[i], gd);
    for (int k = 0; k < 3; k++) {
      CHECK_NEAR(cf[k][i], gd[k], 1e-6);
      CHECK_NEAR(of[k][i], O[i][k], 1e-5 * (1 + fabs(O[i][k])));
    }
  }
}

/* L(x) = d_sigma sigma + d_rgb . rgb of field(contract(x)), direction fixed. */
static double loss64(const st_field *f, const double x[3], const double *dir, double ds, const double drgb[3]) {
  double g[3], s, c[3];
  st_field_contract_f64(x, g);
  st_field_eval_f64(f, g, dir, &s, c);
  return ds * s + drgb[0] * c[0] + drgb[1] * c[1] + drgb[2] * c[2];
}

/* >= 0: the object checks run under coarse-to-fine level weights at this
 * progress (1.5 levels at the start; 0.5 gives the 4 levels 1, 1, 0.75, 0) */
static double c2f_progress = -1;

static void check_object_double_fd(int vd) {
  st_field *f = make_field(vd, ST_MEDIUM_6);
  if (!f) return;
  if (c2f_progress >= 0) st_field_set_coarse_to_fine(f, 1.5, c2f_progress);
  st_rng r;
  st_rng_seed(&r, 3, (uint64_t)vd);
  int checked = 0;
  for (int shell = 0; shell < 2; shell++)
    for (int trial = 0; trial < 40; trial++) {
      double x[3], dir[3], drgb[3], ds = 0.05 * (st_rng_f32(&r) - 0.5);
      rand_point(&r, shell, x);
      rand_dir(&r, dir);
      for (int k = 0; k < 3; k++) drgb[k] = st_rng_f32(&r) - 0.5;
      double g[3], gp[3], gdir[3], gx[3];
      st_field_contract_f64(x, g);
      st_field_input_grad_f64(f, g, dir, ds, drgb, gp, gdir);
      st_field_contract_vjp_f64(x, gp, gx);
      double scale = 1 + fabs(gx[0]) + fabs(gx[1]) + fabs(gx[2]);
      for (int j = 0; j < 3; j++) {
        /* the encoding is piecewise trilinear: h far below the finest cell
         * (1/32 of the grid frame), so no face is crossed except by chance */
        double h = 1e-7 * (1 + fabs(x[j])), p[3] = {x[0], x[1], x[2]}, m[3] = {x[0], x[1], x[2]};
        p[j] += h, m[j] -= h;
        double fd = (loss64(f, p, dir, ds, drgb) - loss64(f, m, dir, ds, drgb)) / (2 * h);
        CHECK_MSG(fabs(fd - gx[j]) <= 1e-6 * scale, "vd %d shell %d trial %d axis %d: analytic %.10g fd %.10g", vd,
                  shell, trial, j, gx[j], fd);
        checked++;
      }
      for (int j = 0; j < 3; j++) {
        double h = 1e-6, p[3] = {dir[0], dir[1], dir[2]}, m[3] = {dir[0], dir[1], dir[2]};
        p[j] += h, m[j] -= h;
        double fd = (loss64(f, x, p, ds, drgb) - loss64(f, x, m, ds, drgb)) / (2 * h);
        CHECK_NEAR(gdir[j], fd, 1e-7 * (1 + fabs(fd)));
        if (!vd) CHECK(gdir[j] == 0.0);
      }
    }
  CHECK(checked == 240);
  st_field_free(f);
}

ST_TEST(object_reference_double_fd) {
  check_object_double_fd(0);
  check_object_double_fd(1);
}

/* Float production vs the double reference, and vs float finite differences
 * of st_field_forward on points whose FD stencil stays inside one cell of
 * every level. */
static void check_object_float(int vd) {
  st_field *f = make_field(vd, ST_MEDIUM_6);
  if (!f) return;
  if (c2f_progress >= 0) st_field_set_coarse_to_fine(f, 1.5, c2f_progress);
  const size_t n = 700; /* more than two tiles */
  st_rng r;
  st_rng_seed(&r, 4, (uint64_t)vd);
  float *buf = calloc(20 * n, sizeof(float));
  float *gx = buf, *gy = gx + n, *gz = gy + n, *dx = gz + n, *dy = dx + n, *dz = dy + n;
  float *ds = dz + n, *dr = ds + n, *dg = dr + n, *db = dg + n, *ox = db + n, *oy = ox + n, *oz = oy + n;
  float *odx = oz + n, *ody = odx + n, *odz = ody + n, *sig = odz + n, *cr = sig + n, *cg = cr + n, *cb = cg + n;
  for (size_t i = 0; i < n; i++) {
    double x[3], d[3], g[3];
    rand_point(&r, i % 2, x);
    rand_dir(&r, d);
    st_field_contract_f64(x, g);
    gx[i] = (float)g[0], gy[i] = (float)g[1], gz[i] = (float)g[2];
    dx[i] = (float)d[0], dy[i] = (float)d[1], dz[i] = (float)d[2];
    ds[i] = 0.05f * (st_rng_f32(&r) - 0.5f);
    dr[i] = st_rng_f32(&r) - 0.5f, dg[i] = st_rng_f32(&r) - 0.5f, db[i] = st_rng_f32(&r) - 0.5f;
  }
  CHECK_OK(st_field_input_grad(f, n, gx, gy, gz, dx, dy, dz, ds, dr, dg, db, ox, oy, oz, odx, ody, odz, sig, cr, cg,
                               cb));
  /* forward values equal the production forward */
  st_field_ws *ws = NULL;
  CHECK_OK(st_field_ws_create(&ws, f, n, 1));
  float *s2 = malloc(4 * n * sizeof(float)), *r2 = s2 + n, *g2 = r2 + n, *b2 = g2 + n;
  CHECK_OK(st_field_forward(f, ws, n, gx, gy, gz, dx, dy, dz, s2, r2, g2, b2));
  for (size_t i = 0; i < n; i++) {
    CHECK_NEAR(sig[i], s2[i], 1e-5 * (1 + s2[i]));
    CHECK_NEAR(cr[i], r2[i], 1e-6);
    CHECK_NEAR(cb[i], b2[i], 1e-6);
  }
  double worst = 0;
  for (size_t i = 0; i < n; i++) {
    double p[3] = {gx[i], gy[i], gz[i]}, d[3] = {dx[i], dy[i], dz[i]}, dp[3], dd[3];
    double drgb[3] = {dr[i], dg[i], db[i]};
    st_field_input_grad_f64(f, p, d, ds[i], drgb, dp, dd);
    double sc = 1 + fabs(dp[0]) + fabs(dp[1]) + fabs(dp[2]);
    double e = fmax(fabs(ox[i] - dp[0]), fmax(fabs(oy[i] - dp[1]), fabs(oz[i] - dp[2]))) / sc;
    double sd = 1 + fabs(dd[0]) + fabs(dd[1]) + fabs(dd[2]);
    e = fmax(e, fmax(fabs(odx[i] - dd[0]), fmax(fabs(ody[i] - dd[1]), fabs(odz[i] - dd[2]))) / sd);
    if (e > worst) worst = e;
  }
  CHECK_MSG(worst < 1e-4, "float vs double input gradient: worst relative error %.3g", worst);
  /* float FD of the production forward along x of the grid frame */
  const float h = 2e-4f;
  size_t used = 0;
  double fdworst = 0;
  for (size_t i = 0; i < n && used < 100; i++) {
    for (int ax = 0; ax < 3; ax++) {
      float p[3] = {gx[i], gy[i], gz[i]}, pp[3], pm[3];
      memcpy(pp, p, sizeof p), memcpy(pm, p, sizeof p);
      pp[ax] += h, pm[ax] -= h;
      int same = 1;
      for (int l = 0; l < 4; l++) {
        double N = 4 << l;
        same &= floor(pp[ax] * N) == floor(pm[ax] * N);
      }
      if (!same || pm[ax] <= 0 || pp[ax] >= 1) continue;
      /* skip stencils across a ReLU kink: there the double reference's own
       * FD over the same h disagrees with its analytic gradient */
      {
        double P[3] = {pp[0], pp[1], pp[2]}, M[3] = {pm[0], pm[1], pm[2]}, C[3] = {gx[i], gy[i], gz[i]};
        double d[3] = {dx[i], dy[i], dz[i]}, drgb[3] = {dr[i], dg[i], db[i]}, sp, sm, cp[3], cm[3], dp[3];
        st_field_eval_f64(f, P, d, &sp, cp);
        st_field_eval_f64(f, M, d, &sm, cm);
        st_field_input_grad_f64(f, C, d, ds[i], drgb, dp, NULL);
        double fd64 = (ds[i] * (sp - sm) + drgb[0] * (cp[0] - cm[0]) + drgb[1] * (cp[1] - cm[1]) +
                       drgb[2] * (cp[2] - cm[2])) / (P[ax] - M[ax]);
        if (fabs(fd64 - dp[ax]) > 1e-3 * (1 + fabs(dp[ax]))) continue;
      }
      float sv[2], rv[2], gv[2], bv[2];
      float xs[2] = {pp[0], pm[0]}, ys[2] = {pp[1], pm[1]}, zs[2] = {pp[2], pm[2]};
      float ddx[2] = {dx[i], dx[i]}, ddy[2] = {dy[i], dy[i]}, ddz[2] = {dz[i], dz[i]};
      CHECK_OK(st_field_forward(f, ws, 2, xs, ys, zs, ddx, ddy, ddz, sv, rv, gv, bv));
      double Lp = ds[i] * sv[0] + dr[i] * rv[0] + dg[i] * gv[0] + db[i] * bv[0];
      double Lm = ds[i] * sv[1] + dr[i] * rv[1] + dg[i] * gv[1] + db[i] * bv[1];
      double fd = (Lp - Lm) / ((double)pp[ax] - pm[ax]), an = ax == 0 ? ox[i] : ax == 1 ? oy[i] : oz[i];
      double e = fabs(fd - an) / (1 + fabs(an));
      if (e > fdworst) fdworst = e;
      used++;
    }
  }
  CHECK(used >= 50);
  /* loose: float rounding of the forward over h = 2e-4 and the ReLU kinks */
  CHECK_MSG(fdworst < 5e-3, "float FD: worst relative error %.3g over %zu checks", fdworst, used);
  printf("  vd %d: float vs double worst %.2g, float FD worst %.2g (%zu checks)\n", vd, worst, fdworst, used);
  free(s2);
  st_field_ws_free(ws);
  free(buf);
  st_field_free(f);
}

ST_TEST(object_float_path) {
  check_object_float(0);
  check_object_float(1);
}

/* Position gradients (pose refinement) under coarse-to-fine weights. */
ST_TEST(coarse_to_fine_input_gradients) {
  c2f_progress = 0.5;
  check_object_double_fd(0);
  check_object_float(1);
  c2f_progress = -1;
}

/* The density gradient alone points uphill of sigma (sanity of sign and
 * scale): a step along dL/dp raises sigma by about |dL/dp|^2 * step. */
ST_TEST(density_gradient_ascent) {
  st_field *f = make_field(0, ST_MEDIUM_6);
  if (!f) return;
  double p[3] = {0.41, 0.53, 0.37}, drgb[3] = {0, 0, 0}, dp[3], s0, s1, c[3];
  st_field_input_grad_f64(f, p, NULL, 1.0, drgb, dp, NULL);
  st_field_eval_f64(f, p, NULL, &s0, c);
  double n2 = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2], eps = 1e-6 / sqrt(n2);
  double q[3] = {p[0] + eps * dp[0], p[1] + eps * dp[1], p[2] + eps * dp[2]};
  st_field_eval_f64(f, q, NULL, &s1, c);
  CHECK(n2 > 0);
  CHECK_CLOSE(s1 - s0, eps * n2, 1e-3, 1e-12);
  /* outside [0,1] the clamp makes the encoding constant: zero gradient */
  double out[3] = {1.2, 0.5, 0.5};
  st_field_input_grad_f64(f, out, NULL, 1.0, drgb, dp, NULL);
  CHECK(dp[0] == 0.0);
  st_field_free(f);
}

/* The medium's input gradients (direction, and with origin = 1 the ray
 * origin through the clamped origin features) against double central
 * differences of the double reference, the float path against the double
 * one, and float central differences of st_medium_forward. */
static void check_medium(int kind, int origin) {
  st_field_config c;
  small_config(&c, 0, kind);
  if (origin) {
    c.medium_origin = 1;
    c.medium_origin_center[0] = 0.2f, c.medium_origin_center[1] = -0.1f, c.medium_origin_center[2] = 0.05f;
    c.medium_origin_scale = 4.0f;
  }
  st_field *f = NULL;
  CHECK_OK(st_field_create(&f, &c));
  if (!f) return;
  condition_params(f, 5);
  st_rng r;
  st_rng_seed(&r, 6, (uint64_t)kind);
  const size_t n = 300;
  float *buf = calloc((12 + ST_MED_NCH * 3) * n, sizeof(float));
  float *dx = buf, *dy = dx + n, *dz = dy + n, *gx = dz + n, *gy = gx + n, *gz = gy + n, *dmed = gz + n;
  float *m1 = dmed + ST_MED_NCH * n, *ox = m1 + ST_MED_NCH * n, *oy = ox + n, *oz = oy + n, *gox = oz + n,
        *goy = gox + n, *goz = goy + n;
  for (size_t i = 0; i < n; i++) {
    double d[3];
    rand_dir(&r, d);
    dx[i] = (float)d[0], dy[i] = (float)d[1], dz[i] = (float)d[2];
    for (int k = 0; k < ST_MED_NCH; k++) dmed[k * n + i] = st_rng_f32(&r) - 0.5f;
    /* origins up to 4 spreads out: about a quarter of the features clamped */
    float *o[3] = {ox, oy, oz};
    for (int k = 0; k < 3; k++) o[k][i] = c.medium_origin_center[k] + (2.0f * st_rng_f32(&r) - 1.0f);
  }
  CHECK_OK(st_medium_input_grad(f, n, ox, oy, oz, dx, dy, dz, dmed, gox, goy, goz, gx, gy, gz));
  st_field_ws *ws = NULL;
  CHECK_OK(st_field_ws_create(&ws, f, 1, n));
  double worst_fd = 0, worst_f = 0, worst_ffd = 0;
  int clamped = 0, live = 0;
  for (size_t i = 0; i < n; i++) {
    double d[3] = {dx[i], dy[i], dz[i]}, o[3] = {ox[i], oy[i], oz[i]}, dm[ST_MED_NCH], g[6];
    for (int k = 0; k < ST_MED_NCH; k++) dm[k] = dmed[k * n + i];
    st_medium_input_grad_f64(f, o, d, dm, g, g + 3);
    for (int j = 0; j < (origin ? 6 : 3); j++) {
      double h = 1e-6, p[6] = {d[0], d[1], d[2], o[0], o[1], o[2]}, m[6], mp[ST_MED_NCH], mm[ST_MED_NCH];
      if (j >= 3) {
        /* not across the clamp's kink */
        double u = fabs((o[j - 3] - c.medium_origin_center[j - 3]) * c.medium_origin_scale);
        if (fabs(u - ST_MEDIUM_ORIGIN_CLAMP) < 1e-3) continue;
        if (u > ST_MEDIUM_ORIGIN_CLAMP) {
          clamped++;
          CHECK_MSG(g[j] == 0.0, "origin gradient %g on a clamped axis", g[j]);
        } else {
          live++;
        }
      }
      memcpy(m, p, sizeof p);
      p[j] += h, m[j] -= h;
      st_medium_eval_f64(f, p + 3, p, mp);
      st_medium_eval_f64(f, m + 3, m, mm);
      double fd = 0;
      for (int k = 0; k < ST_MED_NCH; k++) fd += dm[k] * (mp[k] - mm[k]) / (2 * h);
      worst_fd = fmax(worst_fd, fabs(fd - g[j]) / (1 + fabs(fd)));
    }
    double gf[6] = {gx[i], gy[i], gz[i], gox[i], goy[i], goz[i]};
    for (int j = 0; j < 6; j++) worst_f = fmax(worst_f, fabs(gf[j] - (origin || j < 3 ? g[j] : 0.0)) / (1 + fabs(g[j])));
  }
  if (origin) CHECK(clamped > 50 && live > 300);
  /* the double reference's forward equals the production one */
  CHECK_OK(st_medium_forward(f, ws, n, ox, oy, oz, dx, dy, dz, m1));
  double worst_val = 0;
  for (size_t i = 0; i < n; i++) {
    double d[3] = {dx[i], dy[i], dz[i]}, o[3] = {ox[i], oy[i], oz[i]}, md[ST_MED_NCH];
    st_medium_eval_f64(f, o, d, md);
    for (int k = 0; k < ST_MED_NCH; k++) worst_val = fmax(worst_val, fabs(md[k] - m1[k * n + i]));
  }
  /* float FD of st_medium_forward: directions, then origins */
  const float h = 1e-3f;
  for (size_t i = 0; i < 50; i++)
    for (int j = 0; j < (origin ? 6 : 3); j++) {
      float p[6][2] = {{dx[i], dx[i]}, {dy[i], dy[i]}, {dz[i], dz[i]}, {ox[i], ox[i]}, {oy[i], oy[i]}, {oz[i], oz[i]}};
      if (j >= 3) {
        float u = fabsf((p[j][0] - c.medium_origin_center[j - 3]) * c.medium_origin_scale);
        if (fabsf(u - ST_MEDIUM_ORIGIN_CLAMP) < 2 * h * c.medium_origin_scale) continue;
      }
      p[j][0] += h, p[j][1] -= h;
      float mo[2 * ST_MED_NCH];
      CHECK_OK(st_medium_forward(f, ws, 2, p[3], p[4], p[5], p[0], p[1], p[2], mo));
      double fd = 0;
      for (int k = 0; k < ST_MED_NCH; k++) fd += dmed[k * n + i] * ((double)mo[k * 2] - mo[k * 2 + 1]) / (2.0 * h);
      const float *gs[6] = {gx, gy, gz, gox, goy, goz};
      double an = gs[j][i];
      worst_ffd = fmax(worst_ffd, fabs(fd - an) / (1 + fabs(an)));
    }
  printf("  medium kind %d, origin %d: double FD %.3g, float vs double %.3g, float FD %.3g\n", kind, origin, worst_fd,
         worst_f, worst_ffd);
  CHECK_MSG(worst_val < 1e-5, "kind %d: medium forward double vs float %.3g", kind, worst_val);
  CHECK_MSG(worst_fd < 1e-7, "kind %d: medium double FD %.3g", kind, worst_fd);
  CHECK_MSG(worst_f < 1e-4, "kind %d: medium float vs double %.3g", kind, worst_f);
  CHECK_MSG(worst_ffd < 1e-2, "kind %d: medium float FD %.3g", kind, worst_ffd);
  st_field_ws_free(ws);
  free(buf);
  st_field_free(f);
}

ST_TEST(medium_direction_gradient) {
  check_medium(ST_MEDIUM_1, 0);
  check_medium(ST_MEDIUM_3, 0);
  check_medium(ST_MEDIUM_6, 0);
  check_medium(ST_MEDIUM_6, 1);
  check_medium(ST_MEDIUM_1, 1);
  /* no medium: exactly zero */
  st_field *f = make_field(0, ST_MEDIUM_NONE);
  float d[3] = {0, 0, 1}, dm[ST_MED_NCH] = {1, 1, 1, 1, 1, 1, 1, 1, 1}, g[3] = {9, 9, 9};
  CHECK_OK(st_medium_input_grad(f, 1, NULL, NULL, NULL, d, d + 1, d + 2, dm, NULL, NULL, NULL, g, g + 1, g + 2));
  CHECK(g[0] == 0 && g[1] == 0 && g[2] == 0);
  st_field_free(f);
}

/* Default-sized field (16 levels, 2^19 table: dense coarse levels, hashed
 * fine ones) on the production path vs the double reference. */
ST_TEST(default_config_float_vs_double) {
  st_field_config c;
  st_field_config_default(&c);
  c.view_dependent = 1;
  st_field *f = NULL;
  CHECK_OK(st_field_create(&f, &c));
  if (!f) return;
  condition_params(f, 9);
  const size_t n = 64;
  st_rng r;
  st_rng_seed(&r, 8, 0);
  float v[13 * 64];
  float *gx = v, *gy = gx + n, *gz = gy + n, *dx = gz + n, *dy = dx + n, *dz = dy + n, *ds = dz + n, *dr = ds + n;
  float *ox = dr + n, *oy = ox + n, *oz = oy + n, *odx = oz + n, *ody = odx + n;
  float odz[64];
  for (size_t i = 0; i < n; i++) {
    double x[3], d[3], g[3];
    rand_point(&r, i % 2, x);
    rand_dir(&r, d);
    st_field_contract_f64(x, g);
    gx[i] = (float)g[0], gy[i] = (float)g[1], gz[i] = (float)g[2];
    dx[i] = (float)d[0], dy[i] = (float)d[1], dz[i] = (float)d[2];
    ds[i] = 1e-3f, dr[i] = 0.5f;
  }
  CHECK_OK(st_field_input_grad(f, n, gx, gy, gz, dx, dy, dz, ds, dr, dr, dr, ox, oy, oz, odx, ody, odz, NULL, NULL,
                               NULL, NULL));
  double worst = 0;
  for (size_t i = 0; i < n; i++) {
    double p[3] = {gx[i], gy[i], gz[i]}, d[3] = {dx[i], dy[i], dz[i]}, dp[3], dd[3], drgb[3] = {0.5, 0.5, 0.5};
    st_field_input_grad_f64(f, p, d, 1e-3, drgb, dp, dd);
    double sc = 1 + fabs(dp[0]) + fabs(dp[1]) + fabs(dp[2]);
    worst = fmax(worst, fmax(fabs(ox[i] - dp[0]), fmax(fabs(oy[i] - dp[1]), fabs(oz[i] - dp[2]))) / sc);
    worst = fmax(worst, fabs(odz[i] - dd[2]) / (1 + fabs(dd[2])));
  }
  CHECK_MSG(worst < 1e-3, "default config: float vs double %.3g", worst);
  st_field_free(f);
}
