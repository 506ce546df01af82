/* Input gradients of the object field and the medium network
 * (st_field_grad.h).
 *
 * The float path recomputes the forward tile by tile into its own scratch
 * (the workspace layout of st_field.c is private to that file) and runs the
 * data half of the backward only: no weight gradients.  The hash-grid corner
 * rule (cell index, fraction, dense/hashed row) is re-derived here from the
 * contract in st_hashgrid.h because corner_row() is static in st_hashgrid.c;
 * test_field_grad checks that the two agree (same encoding). */
#include "field/st_field_grad.h"

#include <math.h>
#include <omp.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "field/st_field_priv.h"
#include "field/st_mlp.h"
#include "field/st_sh.h"

#define GT 256 /* samples per tile */

/* ------------------------------------------------------------------ SH gradient */

/* d/d(x,y,z) of the polynomials in st_sh.c, coefficient k at o[3k..3k+2]. */
#define SH_GRAD_BODY(T)                                                         \
  const T C1 = (T)0.48860251190291987, C2 = (T)1.0925484305920792;              \
  const T C3 = (T)0.94617469575755997, C5 = (T)0.54627421529603959;             \
  const T C6 = (T)0.59004358992664352, C7 = (T)2.8906114426405538;              \
  const T C8 = (T)0.45704579946446572, C9 = (T)0.3731763325901154;              \
  const T C10 = (T)1.4453057213202769;                                          \
  T x2 = x * x, y2 = y * y, z2 = z * z;                                         \
  (void)C1; (void)C2; (void)C3; (void)C5; (void)C6; (void)C7; (void)C8;         \
  (void)C9; (void)C10; (void)x2; (void)y2; (void)z2;                            \
  int nc = degree * degree;                                                     \
  for (int k = 0; k < 3 * nc; k++) o[k] = (T)0;                                 \
  if (degree > 1) {                                                             \
    o[3 * 1 + 1] = -C1;                                                         \
    o[3 * 2 + 2] = C1;                                                          \
    o[3 * 3 + 0] = -C1;                                                         \
  }                                                                             \
  if (degree > 2) {                                                             \
    o[3 * 4 + 0] = C2 * y, o[3 * 4 + 1] = C2 * x;                               \
    o[3 * 5 + 1] = -C2 * z, o[3 * 5 + 2] = -C2 * y;                             \
    o[3 * 6 + 2] = (T)2 * C3 * z;                                               \
    o[3 * 7 + 0] = -C2 * z, o[3 * 7 + 2] = -C2 * x;                             \
    o[3 * 8 + 0] = (T)2 * C5 * x, o[3 * 8 + 1] = -(T)2 * C5 * y;                \
  }                                                                             \
  if (degree > 3) {                                                             \
    o[3 * 9 + 0] = -(T)6 * C6 * x * y, o[3 * 9 + 1] = C6 * ((T)3 * y2 - (T)3 * x2); \
    o[3 * 10 + 0] = C7 * y * z, o[3 * 10 + 1] = C7 * x * z, o[3 * 10 + 2] = C7 * x * y; \
    o[3 * 11 + 1] = C8 * ((T)1 - (T)5 * z2), o[3 * 11 + 2] = -(T)10 * C8 * y * z;       \
    o[3 * 12 + 2] = C9 * ((T)15 * z2 - (T)3);                                   \
    o[3 * 13 + 0] = C8 * ((T)1 - (T)5 * z2), o[3 * 13 + 2] = -(T)10 * C8 * x * z;       \
    o[3 * 14 + 0] = (T)2 * C10 * x * z, o[3 * 14 + 1] = -(T)2 * C10 * y * z;    \
    o[3 * 14 + 2] = C10 * (x2 - y2);                                            \
    o[3 * 15 + 0] = C6 * ((T)3 * y2 - (T)3 * x2), o[3 * 15 + 1] = (T)6 * C6 * x * y; \
  }

void st_sh_grad_f64(int degree, double x, double y, double z, double *o) { SH_GRAD_BODY(double) }
static void sh_grad_f32(int degree, float x, float y, float z, float *o) { SH_GRAD_BODY(float) }

/* ------------------------------------------------------------------ hash-grid corners */

/* Same rule as st_hashgrid.c (see st_hashgrid.h): clamp to [0,1], cell
 * floor(N p) with the far face in the last cell; `live[k]` is 0 where the
 * clamp was active (derivative 0). */
static inline uint32_t corner_row(const st_hashgrid *g, int l, uint32_t x, uint32_t y, uint32_t z) {
  uint32_t idx;
  if (g->dense[l]) {
    uint32_t v = g->res[l] + 1;
    idx = x + v * (y + v * z);
  } else {
    idx = (x ^ (y * 2654435761u) ^ (z * 805459861u)) & ((1u << g->log2_table_size) - 1u);
  }
  return (uint32_t)g->row_offset[l] + idx;
}

#define CELL_BODY(T, FLOOR)                                                    \
  uint32_t N = g->res[level];                                                  \
  for (int k = 0; k < 3; k++) {                                                \
    T c = p[k] > (T)0 ? (p[k] < (T)1 ? p[k] : (T)1) : (T)0;                     \
    live[k] = p[k] >= (T)0 && p[k] <= (T)1;                                    \
    T s = c * (T)N;                                                            \
    uint32_t ii = (uint32_t)FLOOR(s);                                          \
    if (ii >= N) ii = N - 1;                                                   \
    i0[k] = ii;                                                                \
    fr[k] = s - (T)ii;                                                         \
  }

static inline void cell_f32(const st_hashgrid *g, int level, const float p[3], uint32_t i0[3], float fr[3],
                            int live[3]) {
  CELL_BODY(float, floorf)
}
static inline void cell_f64(const st_hashgrid *g, int level, const double p[3], uint32_t i0[3], double fr[3],
                            int live[3]) {
  CELL_BODY(double, floor)
}

/* d enc / d p for one level: accumulates into dp[3] the sum over features of
 * d_enc[f] * d enc_f / d p. */
#define LEVEL_VJP_BODY(T)                                                      \
  const int F = g->n_features;                                                 \
  T acc[3] = {0, 0, 0};                                                        \
  for (int c = 0; c < 8; c++) {                                                \
    uint32_t bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;                 \
    uint32_t row = corner_row(g, level, i0[0] + bx, i0[1] + by, i0[2] + bz);  \
    const float *t = table + (size_t)row * F;                                  \
    T v = 0;                                                                   \
    for (int f = 0; f < F; f++) v += (T)d_enc[f] * (T)t[f];                    \
    T wx = bx ? fr[0] : (T)1 - fr[0], wy = by ? fr[1] : (T)1 - fr[1];          \
    T wz = bz ? fr[2] : (T)1 - fr[2];                                          \
    T sx = bx ? (T)1 : (T)-1, sy = by ? (T)1 : (T)-1, sz = bz ? (T)1 : (T)-1;  \
    acc[0] += v * sx * wy * wz;                                                \
    acc[1] += v * wx * sy * wz;                                                \
    acc[2] += v * wx * wy * sz;                                                \
  }                                                                            \
  /* the level's coarse-to-fine weight scales its features (st_hashgrid.h) */ \
  T Nf = (T)g->res[level] * (T)g->level_weight[level];                         \
  for (int k = 0; k < 3; k++)                                                  \
    if (live[k]) dp[k] += Nf * acc[k];

static inline void level_vjp_f32(const st_hashgrid *g, int level, const float *table, const uint32_t i0[3],
                                 const float fr[3], const int live[3], const float *d_enc, float dp[3]) {
  LEVEL_VJP_BODY(float)
}
static inline void level_vjp_f64(const st_hashgrid *g, int level, const float *table, const uint32_t i0[3],
                                 const double fr[3], const int live[3], const double *d_enc, double dp[3]) {
  LEVEL_VJP_BODY(double)
}

/* ------------------------------------------------------------------ float object path */

static const float *LW(const st_field *f, int k) { return f->p[f->layer[k].group] + f->layer[k].w; }
static const float *LB(const st_field *f, int k) { return f->p[f->layer[k].group] + f->layer[k].b; }

static int imax(int a, int b) { return a > b ? a : b; }

int st_field_input_grad(const st_field *f, size_t n, const float *gx, const float *gy, const float *gz,
                        const float *dx, const float *dy, const float *dz, const float *d_sigma, const float *d_r,
                        const float *d_g, const float *d_b, float *g_gx, float *g_gy, float *g_gz, float *g_dx,
                        float *g_dy, float *g_dz, float *sigma, float *r, float *g, float *b) {
  const st_field_config *c = &f->cfg;
  const int VD = c->view_dependent;
  if (VD && (!dx || !dy || !dz))
    return st_error_set(ST_ERR_ARG, "field input gradient: view-dependent colour needs directions");
  if (n == 0) return ST_OK;
  const int E = f->enc_dim, H = c->density_hidden, D = f->dens_out, G = c->geo_features, CH = c->color_hidden;
  const int CL = c->color_layers, S = f->sh_dim, CI = f->col_in, F = c->n_features, L = c->n_levels;
  const int md = imax(imax(E, H), imax(imax(D + S, CH), imax(CI, 3)));
  /* transposed weights of all object layers (the data pass d_in = W^T d_out) */
  size_t wt_n = f->count[1] + f->count[2];
  float *wt = malloc(wt_n * sizeof(float));
  int nthreads = omp_get_max_threads();
  size_t per = (size_t)GT * ((size_t)E + H + (D + S) + (size_t)CL * CH + 3 + 2 * (size_t)md);
  float *scratch = malloc((size_t)nthreads * per * sizeof(float));
  if (!wt || !scratch) {
    free(wt), free(scratch);
    return st_error_set(ST_ERR_NOMEM, "field input gradient: out of memory");
  }
  float *wtg[3] = {NULL, wt, wt + f->count[1]};
  for (int k = 0; k < f->n_layers; k++) {
    const st_layer_desc *Ld = &f->layer[k];
    st_transpose(Ld->O, Ld->I, f->p[Ld->group] + Ld->w, wtg[Ld->group] + Ld->w);
  }
  const size_t ntiles = (n + GT - 1) / GT;
  const float *dc[3] = {d_r, d_g, d_b};
  float *outc[3] = {r, g, b};
#pragma omp parallel num_threads(nthreads)
  {
    float *enc = scratch + (size_t)omp_get_thread_num() * per;
    float *h1 = enc + (size_t)E * GT, *dout = h1 + (size_t)H * GT, *hc = dout + (size_t)(D + S) * GT;
    float *rgb = hc + (size_t)CL * CH * GT, *A = rgb + 3 * GT, *B = A + (size_t)md * GT;
#pragma omp for schedule(dynamic, 1)
    for (size_t ti = 0; ti < ntiles; ti++) {
      size_t n0 = ti * GT, ns = n - n0 < GT ? n - n0 : GT;
      /* ---- forward (same kernels and order as st_field_forward) ---- */
      st_hashgrid_encode_level(f->simd, &f->hg, f->p[0], gx + n0, gy + n0, gz + n0, 0, ns, enc, GT);
      st_layer_fwd_relu(f->simd, H, E, LW(f, 0), LB(f, 0), enc, GT, h1, GT, ns);
      st_layer_fwd(f->simd, D, H, LW(f, 1), LB(f, 1), h1, GT, dout, GT, ns);
      if (VD) st_sh_eval(c->dir_sh_degree, ns, dx + n0, dy + n0, dz + n0, dout + (size_t)(1 + G) * GT, GT);
      const float *in = dout + GT;
      for (int k = 0; k < CL; k++) {
        float *o = hc + (size_t)k * CH * GT;
        st_layer_fwd_relu(f->simd, CH, f->layer[2 + k].I, LW(f, 2 + k), LB(f, 2 + k), in, GT, o, GT, ns);
        in = o;
      }
      st_layer_fwd(f->simd, 3, CH, LW(f, 2 + CL), LB(f, 2 + CL), in, GT, rgb, GT, ns);
      for (int ch = 0; ch < 3; ch++) st_sigmoid_row(f->simd, rgb + (size_t)ch * GT, rgb + (size_t)ch * GT, ns);
      if (sigma) st_trunc_exp_row(f->simd, dout, sigma + n0, ns);
      for (int ch = 0; ch < 3; ch++)
        if (outc[ch]) memcpy(outc[ch] + n0, rgb + (size_t)ch * GT, ns * sizeof(float));
      /* ---- data backward ---- */
      for (int ch = 0; ch < 3; ch++)
        for (size_t s = 0; s < ns; s++) {
          float sv = rgb[(size_t)ch * GT + s];
          A[(size_t)ch * GT + s] = dc[ch] ? dc[ch][n0 + s] * sv * (1.0f - sv) : 0.0f;
        }
      float *cur = A, *nxt = B;
      for (int k = CL; k >= 0; k--) {
        const st_layer_desc *Ld = &f->layer[2 + k];
        if (k > 0)
          st_layer_fwd_mask(f->simd, Ld->I, Ld->O, wtg[2] + Ld->w, NULL, cur, GT, hc + (size_t)(k - 1) * CH * GT, GT, nxt,
                            GT, ns);
        else
          st_layer_fwd(f->simd, Ld->I, Ld->O, wtg[2] + Ld->w, NULL, cur, GT, nxt, GT, ns);
        float *tmp = cur;
        cur = nxt;
        nxt = tmp;
      }
      /* cur = d(colour input) [CI][GT]: geo rows 0..G-1, then SH rows */
      if (g_dx || g_dy || g_dz) {
        for (size_t s = 0; s < ns; s++) {
          float gd[3] = {0, 0, 0};
          if (VD) {
            float sg[3 * 16];
            sh_grad_f32(c->dir_sh_degree, dx[n0 + s], dy[n0 + s], dz[n0 + s], sg);
            for (int k = 0; k < S; k++) {
              float v = cur[(size_t)(G + k) * GT + s];
              gd[0] += v * sg[3 * k], gd[1] += v * sg[3 * k + 1], gd[2] += v * sg[3 * k + 2];
            }
          }
          if (g_dx) g_dx[n0 + s] = gd[0];
          if (g_dy) g_dy[n0 + s] = gd[1];
          if (g_dz) g_dz[n0 + s] = gd[2];
        }
      }
      /* d(density MLP output) into nxt: row 0 through trunc_exp (0 past
       * its bound, as in st_field_backward), rows 1..G geo */
      st_trunc_exp_grad_row(f->simd, dout, d_sigma ? d_sigma + n0 : NULL, nxt, ns);
      for (int k = 0; k < G; k++) memcpy(nxt + (size_t)(1 + k) * GT, cur + (size_t)k * GT, ns * sizeof(float));
      st_layer_fwd_mask(f->simd, H, D, wtg[1] + f->layer[1].w, NULL, nxt, GT, h1, GT, cur, GT, ns);
      st_layer_fwd(f->simd, E, H, wtg[1] + f->layer[0].w, NULL, cur, GT, nxt, GT, ns); /* d_enc */
      for (size_t s = 0; s < ns; s++) {
        float p[3] = {gx[n0 + s], gy[n0 + s], gz[n0 + s]}, dp[3] = {0, 0, 0};
        for (int l = 0; l < L; l++) {
          uint32_t i0[3];
          float fr[3], de[ST_HG_MAX_FEATURES];
          int live[3];
          for (int ff = 0; ff < F; ff++) de[ff] = nxt[(size_t)(l * F + ff) * GT + s];
          cell_f32(&f->hg, l, p, i0, fr, live);
          level_vjp_f32(&f->hg, l, f->p[0], i0, fr, live, de, dp);
        }
        g_gx[n0 + s] = dp[0];
        g_gy[n0 + s] = dp[1];
        g_gz[n0 + s] = dp[2];
      }
    }
  }
  free(wt);
  free(scratch);
  return ST_OK;
}

/* ------------------------------------------------------------------ float medium path */

/* d u_k / d o_k of the clamped origin features (st_medium_origin_features):
 * the scale inside the clamp, 0 on it. */
static float origin_feature_slope(const st_field_config *c, float o, int k) {
  float v = (o - c->medium_origin_center[k]) * c->medium_origin_scale;
  return fabsf(v) < ST_MEDIUM_ORIGIN_CLAMP ? c->medium_origin_scale : 0.0f;
}

int st_medium_input_grad(const st_field *f, size_t nrays, const float *ox, const float *oy, const float *oz,
                         const float *dx, const float *dy, const float *dz, const float *d_med, float *g_ox,
                         float *g_oy, float *g_oz, float *g_dx, float *g_dy, float *g_dz) {
  const st_field_config *c = &f->cfg;
  const int use_o = c->medium_origin && c->medium_kind != ST_MEDIUM_NONE;
  if (use_o && nrays && (!ox || !oy || !oz))
    return st_error_set(ST_ERR_ARG, "medium input gradient: the medium depends on the ray origin, none given");
  const int want_o = g_ox && g_oy && g_oz;
  if (want_o)
    for (size_t i = 0; i < nrays; i++) g_ox[i] = g_oy[i] = g_oz[i] = 0.0f;
  if (c->medium_kind == ST_MEDIUM_NONE) {
    for (size_t i = 0; i < nrays; i++) g_dx[i] = g_dy[i] = g_dz[i] = 0.0f;
    return ST_OK;
  }
  const int S = f->sh_dim, I = f->med_in, M = c->medium_hidden, kind = c->medium_kind;
  const float *W0 = f->p[3] + f->med_hidden.w, *b0 = f->p[3] + f->med_hidden.b;
  const float *W1 = f->p[3] + f->med_head.w, *b1 = f->p[3] + f->med_head.b;
  /* one ray at a time: the medium runs once per ray, so this is cheap next
   * to the object field and keeps the code a plain transcription */
  int nomem = 0;
#pragma omp parallel
  {
    float sh[16 + 3], sg[48], raw[ST_MED_NCH], dr[ST_MED_NCH];
    float *z = malloc(2 * (size_t)M * sizeof(float)), *dz_ = z ? z + M : NULL;
    if (!z) {
#pragma omp atomic write
      nomem = 1;
    }
#pragma omp for schedule(static)
    for (size_t i = 0; i < nrays; i++) {
      if (!z) continue;
      float x = dx[i], y = dy[i], zz = dz[i];
      st_sh_eval(c->dir_sh_degree, 1, &x, &y, &zz, sh, 1);
      if (use_o) st_medium_origin_features(c, ox[i], oy[i], oz[i], sh + S);
      for (int h = 0; h < M; h++) {
        float a = b0[h];
        for (int k = 0; k < I; k++) a += W0[(size_t)h * I + k] * sh[k];
        z[h] = a;
      }
      for (int o = 0; o < ST_MED_NCH; o++) {
        float a = b1[o];
        for (int h = 0; h < M; h++) a += W1[(size_t)o * M + h] * st_softplusf(z[h]);
        raw[o] = a;
      }
#define DM(k) d_med[(size_t)(k) * nrays + i]
      for (int ch = 0; ch < 3; ch++) {
        float s = st_sigmoidf(raw[ST_MED_CMED_R + ch]);
        dr[ST_MED_CMED_R + ch] = DM(ST_MED_CMED_R + ch) * s * (1.0f - s);
      }
      for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) dr[k] = 0.0f;
      if (kind == ST_MEDIUM_1) {
        float sum = 0.0f;
        for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) sum += DM(k);
        dr[ST_MED_BS_R] = sum * st_sigmoidf(raw[ST_MED_BS_R]);
      } else if (kind == ST_MEDIUM_3) {
        for (int ch = 0; ch < 3; ch++)
          dr[ST_MED_BS_R + ch] = (DM(ST_MED_BS_R + ch) + DM(ST_MED_ATTN_R + ch)) * st_sigmoidf(raw[ST_MED_BS_R + ch]);
      } else {
        for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) dr[k] = DM(k) * st_sigmoidf(raw[k]);
      }
#undef DM
      for (int h = 0; h < M; h++) {
        float a = 0.0f;
        for (int o = 0; o < ST_MED_NCH; o++) a += W1[(size_t)o * M + h] * dr[o];
        dz_[h] = a * st_sigmoidf(z[h]);
      }
      sh_grad_f32(c->dir_sh_degree, x, y, zz, sg);
      float gd[3] = {0, 0, 0};
      for (int k = 0; k < S; k++) {
        float a = 0.0f;
        for (int h = 0; h < M; h++) a += W0[(size_t)h * I + k] * dz_[h];
        gd[0] += a * sg[3 * k], gd[1] += a * sg[3 * k + 1], gd[2] += a * sg[3 * k + 2];
      }
      g_dx[i] = gd[0], g_dy[i] = gd[1], g_dz[i] = gd[2];
      if (use_o && want_o) {
        float go[3], o[3] = {ox[i], oy[i], oz[i]};
        for (int k = 0; k < 3; k++) {
          float a = 0.0f;
          for (int h = 0; h < M; h++) a += W0[(size_t)h * I + S + k] * dz_[h];
          go[k] = a * origin_feature_slope(c, o[k], k);
        }
        g_ox[i] = go[0], g_oy[i] = go[1], g_oz[i] = go[2];
      }
    }
    free(z);
  }
  if (nomem) return st_error_set(ST_ERR_NOMEM, "medium input gradient: out of memory");
  return ST_OK;
}

/* ------------------------------------------------------------------ contraction */

void st_field_contract_vjp(size_t n, const float *x, const float *y, const float *z, const float *ggx,
                           const float *ggy, const float *ggz, float *ox, float *oy, float *oz) {
#pragma omp parallel for schedule(static)
  for (size_t i = 0; i < n; i++) {
    double p[3] = {x[i], y[i], z[i]}, gg[3] = {ggx[i], ggy[i], ggz[i]}, o[3];
    st_field_contract_vjp_f64(p, gg, o);
    ox[i] = (float)o[0], oy[i] = (float)o[1], oz[i] = (float)o[2];
  }
}

void st_field_contract_f64(const double x[3], double g[3]) {
  double m = fmax(fabs(x[0]), fmax(fabs(x[1]), fabs(x[2])));
  double s = m > 1.0 ? (2.0 - 1.0 / m) / m : 1.0;
  for (int k = 0; k < 3; k++) g[k] = (s * x[k] + 2.0) * 0.25;
}

void st_field_contract_vjp_f64(const double x[3], const double gg[3], double out[3]) {
  double ax = fabs(x[0]), ay = fabs(x[1]), az = fabs(x[2]);
  int k = ax >= ay ? (ax >= az ? 0 : 2) : (ay >= az ? 1 : 2);
  double m = fabs(x[k]);
  if (!(m > 1.0) || !isfinite(m)) {
    for (int j = 0; j < 3; j++) out[j] = isfinite(m) ? 0.25 * gg[j] : 0.0;
    return;
  }
  double s = (2.0 - 1.0 / m) / m, ds = (2.0 - 2.0 * m) / (m * m * m); /* d/dm (2/m - 1/m^2) */
  double xg = x[0] * gg[0] + x[1] * gg[1] + x[2] * gg[2];
  for (int j = 0; j < 3; j++) out[j] = 0.25 * s * gg[j];
  out[k] += 0.25 * copysign(1.0, x[k]) * ds * xg;
}

/* ------------------------------------------------------------------ double references */

typedef struct {
  double enc[ST_HG_MAX_LEVELS * ST_HG_MAX_FEATURES];
  double h1[1024], dout[1024], hc[ST_MAX_LAYERS][1024], raw[3], rgb[3], sigma;
} fwd64;

static void dense64(const st_field *f, const st_layer_desc *Ld, const double *in, double *out, int relu) {
  const float *W = f->p[Ld->group] + Ld->w, *bb = f->p[Ld->group] + Ld->b;
  for (int o = 0; o < Ld->O; o++) {
    double a = bb[o];
    for (int i = 0; i < Ld->I; i++) a += (double)W[(size_t)o * Ld->I + i] * in[i];
    out[o] = relu ? fmax(a, 0.0) : a;
  }
}
static void dense64_t(const st_field *f, const st_layer_desc *Ld, const double *dout, double *din) {
  const float *W = f->p[Ld->group] + Ld->w;
  for (int i = 0; i < Ld->I; i++) din[i] = 0.0;
  for (int o = 0; o < Ld->O; o++)
    for (int i = 0; i < Ld->I; i++) din[i] += (double)W[(size_t)o * Ld->I + i] * dout[o];
}

static void forward64(const st_field *f, const double p[3], const double *dir, fwd64 *a) {
  const st_field_config *c = &f->cfg;
  const int F = c->n_features, G = c->geo_features;
  for (int l = 0; l < c->n_levels; l++) {
    uint32_t row[8];
    double w[8];
    st_hashgrid_corners_f64(&f->hg, l, p[0], p[1], p[2], row, w);
    for (int ff = 0; ff < F; ff++) {
      double s = 0;
      for (int k = 0; k < 8; k++) s += w[k] * (double)f->p[0][(size_t)row[k] * F + ff];
      a->enc[l * F + ff] = s * (double)f->hg.level_weight[l];
    }
  }
  dense64(f, &f->layer[0], a->enc, a->h1, 1);
  dense64(f, &f->layer[1], a->h1, a->dout, 0);
  a->sigma = st_trunc_exp(a->dout[0]);
  if (c->view_dependent) st_sh_eval_f64(c->dir_sh_degree, dir[0], dir[1], dir[2], a->dout + 1 + G);
  const double *in = a->dout + 1;
  for (int k = 0; k < c->color_layers; k++) {
    dense64(f, &f->layer[2 + k], in, a->hc[k], 1);
    in = a->hc[k];
  }
  dense64(f, &f->layer[2 + c->color_layers], in, a->raw, 0);
  for (int ch = 0; ch < 3; ch++) a->rgb[ch] = st_sigmoid(a->raw[ch]);
}

void st_field_eval_f64(const st_field *f, const double p[3], const double *dir, double *sigma, double rgb[3]) {
  fwd64 *a = malloc(sizeof *a);
  if (!a) return;
  forward64(f, p, dir, a);
  *sigma = a->sigma;
  for (int ch = 0; ch < 3; ch++) rgb[ch] = a->rgb[ch];
  free(a);
}

void st_field_input_grad_f64(const st_field *f, const double p[3], const double *dir, double d_sigma,
                             const double d_rgb[3], double dp[3], double *ddir) {
  const st_field_config *c = &f->cfg;
  const int F = c->n_features, G = c->geo_features, CL = c->color_layers, S = f->sh_dim;
  fwd64 *a = malloc(sizeof *a);
  double *b1 = malloc(2 * 1024 * sizeof(double));
  if (!a || !b1) {
    free(a), free(b1);
    return;
  }
  double *cur = b1, *nxt = b1 + 1024;
  forward64(f, p, dir, a);
  for (int ch = 0; ch < 3; ch++) cur[ch] = d_rgb[ch] * a->rgb[ch] * (1.0 - a->rgb[ch]);
  for (int k = CL; k >= 0; k--) {
    const st_layer_desc *Ld = &f->layer[2 + k];
    dense64_t(f, Ld, cur, nxt);
    if (k > 0)
      for (int h = 0; h < Ld->I; h++)
        if (!(a->hc[k - 1][h] > 0.0)) nxt[h] = 0.0;
    double *t = cur;
    cur = nxt;
    nxt = t;
  }
  if (ddir) {
    ddir[0] = ddir[1] = ddir[2] = 0.0;
    if (c->view_dependent) {
      double sg[48];
      st_sh_grad_f64(c->dir_sh_degree, dir[0], dir[1], dir[2], sg);
      for (int k = 0; k < S; k++)
        for (int j = 0; j < 3; j++) ddir[j] += cur[G + k] * sg[3 * k + j];
    }
  }
  nxt[0] = d_sigma * st_trunc_exp_grad(a->dout[0]);
  for (int k = 0; k < G; k++) nxt[1 + k] = cur[k];
  dense64_t(f, &f->layer[1], nxt, cur);
  for (int h = 0; h < c->density_hidden; h++)
    if (!(a->h1[h] > 0.0)) cur[h] = 0.0;
  dense64_t(f, &f->layer[0], cur, nxt);
  dp[0] = dp[1] = dp[2] = 0.0;
  for (int l = 0; l < c->n_levels; l++) {
    uint32_t i0[3];
    double fr[3];
    int live[3];
    cell_f64(&f->hg, l, p, i0, fr, live);
    level_vjp_f64(&f->hg, l, f->p[0], i0, fr, live, nxt + l * F, dp);
  }
  free(a);
  free(b1);
}

/* The origin features in double: clamp((o - center) scale) and, in
 * slope[3], their derivative (0 on the clamp). */
static void origin_features64(const st_field_config *c, const double o[3], double u[3], double slope[3]) {
  for (int k = 0; k < 3; k++) {
    double v = (o[k] - (double)c->medium_origin_center[k]) * (double)c->medium_origin_scale;
    double L = ST_MEDIUM_ORIGIN_CLAMP;
    u[k] = v > L ? L : v < -L ? -L : v;
    slope[k] = fabs(v) < L ? (double)c->medium_origin_scale : 0.0;
  }
}

/* sh[med_in]: the SH of the direction, then the origin features */
static void medium_raw64(const st_field *f, const double *orig, const double dir[3], double *sh, double *z,
                         double *raw) {
  const st_field_config *c = &f->cfg;
  const int S = f->sh_dim, I = f->med_in, M = c->medium_hidden;
  const float *W0 = f->p[3] + f->med_hidden.w, *b0 = f->p[3] + f->med_hidden.b;
  const float *W1 = f->p[3] + f->med_head.w, *b1 = f->p[3] + f->med_head.b;
  st_sh_eval_f64(c->dir_sh_degree, dir[0], dir[1], dir[2], sh);
  if (I > S) {
    double slope[3];
    origin_features64(c, orig, sh + S, slope);
  }
  for (int h = 0; h < M; h++) {
    double a = b0[h];
    for (int k = 0; k < I; k++) a += (double)W0[(size_t)h * I + k] * sh[k];
    z[h] = a;
  }
  for (int o = 0; o < ST_MED_NCH; o++) {
    double a = b1[o];
    for (int h = 0; h < M; h++) a += (double)W1[(size_t)o * M + h] * st_softplus(z[h]);
    raw[o] = a;
  }
}

void st_medium_eval_f64(const st_field *f, const double *orig, const double dir[3], double med[ST_MED_NCH]) {
  const int kind = f->cfg.medium_kind;
  if (kind == ST_MEDIUM_NONE) {
    for (int k = 0; k < ST_MED_NCH; k++) med[k] = 0.0;
    return;
  }
  double sh[16 + 3], raw[ST_MED_NCH];
  double *z = malloc((size_t)f->cfg.medium_hidden * sizeof(double));
  if (!z) return;
  medium_raw64(f, orig, dir, sh, z, raw);
  for (int ch = 0; ch < 3; ch++) {
    med[ST_MED_CMED_R + ch] = st_sigmoid(raw[ST_MED_CMED_R + ch]);
    double bs, at;
    if (kind == ST_MEDIUM_1) {
      bs = at = st_softplus(raw[ST_MED_BS_R]);
    } else if (kind == ST_MEDIUM_3) {
      bs = at = st_softplus(raw[ST_MED_BS_R + ch]);
    } else {
      bs = st_softplus(raw[ST_MED_BS_R + ch]);
      at = st_softplus(raw[ST_MED_ATTN_R + ch]);
    }
    med[ST_MED_BS_R + ch] = bs;
    med[ST_MED_ATTN_R + ch] = at;
  }
  free(z);
}

void st_medium_input_grad_f64(const st_field *f, const double *orig, const double dir[3],
                              const double d_med[ST_MED_NCH], double ddir[3], double *dorig) {
  const int kind = f->cfg.medium_kind, S = f->sh_dim, I = f->med_in, M = f->cfg.medium_hidden;
  ddir[0] = ddir[1] = ddir[2] = 0.0;
  if (dorig) dorig[0] = dorig[1] = dorig[2] = 0.0;
  if (kind == ST_MEDIUM_NONE) return;
  double sh[16 + 3], raw[ST_MED_NCH], dr[ST_MED_NCH] = {0}, sg[48];
  double *z = malloc(2 * (size_t)M * sizeof(double));
  if (!z) return;
  double *dz = z + M;
  medium_raw64(f, orig, dir, sh, z, raw);
  for (int ch = 0; ch < 3; ch++) {
    double s = st_sigmoid(raw[ST_MED_CMED_R + ch]);
    dr[ST_MED_CMED_R + ch] = d_med[ST_MED_CMED_R + ch] * s * (1.0 - s);
  }
  if (kind == ST_MEDIUM_1) {
    double sum = 0.0;
    for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) sum += d_med[k];
    dr[ST_MED_BS_R] = sum * st_sigmoid(raw[ST_MED_BS_R]);
  } else if (kind == ST_MEDIUM_3) {
    for (int ch = 0; ch < 3; ch++)
      dr[ST_MED_BS_R + ch] = (d_med[ST_MED_BS_R + ch] + d_med[ST_MED_ATTN_R + ch]) * st_sigmoid(raw[ST_MED_BS_R + ch]);
  } else {
    for (int k = ST_MED_BS_R; k < ST_MED_NCH; k++) dr[k] = d_med[k] * st_sigmoid(raw[k]);
  }
  const float *W0 = f->p[3] + f->med_hidden.w, *W1 = f->p[3] + f->med_head.w;
  for (int h = 0; h < M; h++) {
    double a = 0.0;
    for (int o = 0; o < ST_MED_NCH; o++) a += (double)W1[(size_t)o * M + h] * dr[o];
    dz[h] = a * st_sigmoid(z[h]);
  }
  st_sh_grad_f64(f->cfg.dir_sh_degree, dir[0], dir[1], dir[2], sg);
  for (int k = 0; k < S; k++) {
    double a = 0.0;
    for (int h = 0; h < M; h++) a += (double)W0[(size_t)h * I + k] * dz[h];
    for (int j = 0; j < 3; j++) ddir[j] += a * sg[3 * k + j];
  }
  if (I > S && dorig) {
    double u[3], slope[3];
    origin_features64(&f->cfg, orig, u, slope);
    for (int k = 0; k < 3; k++) {
      double a = 0.0;
      for (int h = 0; h < M; h++) a += (double)W0[(size_t)h * I + S + k] * dz[h];
      dorig[k] = a * slope[k];
    }
  }
  free(z);
}
