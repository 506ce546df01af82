#include "field/st_hashgrid.h"

#include <math.h>

#include "core/st_error.h"

int st_hashgrid_init(st_hashgrid *g, int L, int F, int log2T, int base, int maxres) {
  if (L < 1 || L > ST_HG_MAX_LEVELS) return st_error_set(ST_ERR_ARG, "hash grid: %d levels (1..%d)", L, ST_HG_MAX_LEVELS);
  if (F < 1 || F > ST_HG_MAX_FEATURES)
    return st_error_set(ST_ERR_ARG, "hash grid: %d features per level (1..%d)", F, ST_HG_MAX_FEATURES);
  if (log2T < 4 || log2T > 28) return st_error_set(ST_ERR_ARG, "hash grid: log2 table size %d (4..28)", log2T);
  if (base < 1 || maxres < base || maxres > (1 << 20))
    return st_error_set(ST_ERR_ARG, "hash grid: resolution %d..%d", base, maxres);
  g->n_levels = L;
  g->n_features = F;
  g->log2_table_size = log2T;
  uint64_t T = 1ull << log2T;
  double lb = L > 1 ? (log((double)maxres) - log((double)base)) / (L - 1) : 0.0;
  size_t off = 0;
  for (int l = 0; l < L; l++) {
    /* +1e-9 so that b^(L-1) * base = max exactly despite rounding in exp/log */
    double r = floor(exp(log((double)base) + l * lb) * (1.0 + 1e-9));
    if (r < 1) r = 1;
    g->res[l] = (uint32_t)r;
    uint64_t v = (uint64_t)(g->res[l] + 1);
    uint64_t nv = v * v * v;
    g->dense[l] = nv <= T;
    g->rows[l] = (uint32_t)(g->dense[l] ? nv : T);
    g->row_offset[l] = off;
    off += g->rows[l];
  }
  g->row_offset[L] = off;
  return ST_OK;
}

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

#define CORNERS_BODY(T, FLOOR)                                                 \
  T p[3] = {x, y, z}, fr[3];                                                   \
  uint32_t i0[3];                                                              \
  uint32_t N = g->res[level];                                                  \
  for (int k = 0; k < 3; k++) {                                                \
    T c = p[k] > (T)0 ? (p[k] < (T)1 ? p[k] : (T)1) : (T)0; /* NaN -> 0 */      \
    T s = c * (T)N;                                                            \
    T fl = FLOOR(s);                                                           \
    uint32_t ii = (uint32_t)fl;                                                \
    /* the far face (s == N) belongs to the last cell, with fraction 1 */     \
    if (ii >= N) ii = N - 1;                                                   \
    i0[k] = ii;                                                                \
    fr[k] = s - (T)ii;                                                         \
  }                                                                            \
  for (int c = 0; c < 8; c++) {                                                \
    uint32_t bx = c & 1, by = (c >> 1) & 1, bz = (c >> 2) & 1;                 \
    row[c] = corner_row(g, level, i0[0] + bx, i0[1] + by, i0[2] + bz);         \
    w[c] = (bx ? fr[0] : (T)1 - fr[0]) * (by ? fr[1] : (T)1 - fr[1]) *         \
           (bz ? fr[2] : (T)1 - fr[2]);                                        \
  }

void st_hashgrid_corners(const st_hashgrid *g, int level, float x, float y, float z, uint32_t row[8], float w[8]) {
  CORNERS_BODY(float, floorf)
}

void st_hashgrid_corners_f64(const st_hashgrid *g, int level, double x, double y, double z, uint32_t row[8],
                             double w[8]) {
  CORNERS_BODY(double, floor)
}

/* Samples go through a level in blocks: first the corner rows and weights of
 * the whole block are computed and their table rows prefetched, then the
 * features are gathered, so the (mostly cache-missing) loads of many samples
 * are in flight at once.  Levels are the outer loop so one level's table
 * (<= T rows) stays in cache while all samples visit it. */
#define HG_BLOCK 32

/* The hot-path version of st_hashgrid_corners: same cell and weight rule,
 * with the index arithmetic hoisted per axis (dense: strides; hashed: the
 * per-axis hash terms, XOR-combined). */
__attribute__((always_inline)) static inline void corners_fast(const st_hashgrid *g, int level, float x, float y,
                                                               float z, uint32_t row[8], float w[8]) {
  const uint32_t N = g->res[level];
  const float Nf = (float)N;
  float p[3] = {x, y, z}, fr[3];
  uint32_t i0[3];
  for (int k = 0; k < 3; k++) {
    float c = p[k] > 0.0f ? (p[k] < 1.0f ? p[k] : 1.0f) : 0.0f; /* NaN -> 0 */
    float sc = c * Nf;
    uint32_t ii = (uint32_t)sc; /* sc >= 0: truncation is floor */
    if (ii >= N) ii = N - 1;
    i0[k] = ii;
    fr[k] = sc - (float)ii;
  }
  uint32_t ax[2], ay[2], az[2];
  if (g->dense[level]) {
    uint32_t v = N + 1;
    ax[0] = i0[0];
    ax[1] = i0[0] + 1;
    ay[0] = i0[1] * v;
    ay[1] = ay[0] + v;
    az[0] = i0[2] * v * v;
    az[1] = az[0] + v * v;
    uint32_t base = (uint32_t)g->row_offset[level];
    for (int c = 0; c < 8; c++) row[c] = base + ax[c & 1] + ay[(c >> 1) & 1] + az[c >> 2];
  } else {
    ax[0] = i0[0];
    ax[1] = i0[0] + 1;
    ay[0] = i0[1] * 2654435761u;
    ay[1] = (i0[1] + 1) * 2654435761u;
    az[0] = i0[2] * 805459861u;
    az[1] = (i0[2] + 1) * 805459861u;
    uint32_t base = (uint32_t)g->row_offset[level], mask = (1u << g->log2_table_size) - 1u;
    for (int c = 0; c < 8; c++) row[c] = base + ((ax[c & 1] ^ ay[(c >> 1) & 1] ^ az[c >> 2]) & mask);
  }
  float wx[2] = {1.0f - fr[0], fr[0]}, wy[2] = {1.0f - fr[1], fr[1]}, wz[2] = {1.0f - fr[2], fr[2]};
  /* same product order as st_hashgrid_corners: (wx * wy) * wz */
  for (int c = 0; c < 8; c++) w[c] = wx[c & 1] * wy[(c >> 1) & 1] * wz[c >> 2];
}

void st_hashgrid_encode(const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z,
                        size_t n0, size_t n1, float *enc, size_t ld) {
  const int F = g->n_features, L = g->n_levels;
  uint32_t rows[HG_BLOCK][8];
  float ws[HG_BLOCK][8];
  for (int l = 0; l < L; l++) {
    for (size_t b0 = n0; b0 < n1; b0 += HG_BLOCK) {
      size_t nb = n1 - b0 < HG_BLOCK ? n1 - b0 : HG_BLOCK;
      for (size_t k = 0; k < nb; k++) {
        corners_fast(g, l, x[b0 + k], y[b0 + k], z[b0 + k], rows[k], ws[k]);
        for (int c = 0; c < 8; c++) __builtin_prefetch(table + (size_t)rows[k][c] * F, 0, 0);
      }
      if (F == 2) {
        float *e0 = enc + (size_t)(l * 2) * ld + b0, *e1 = e0 + ld;
        for (size_t k = 0; k < nb; k++) {
          float a0 = 0, a1 = 0;
          for (int c = 0; c < 8; c++) {
            const float *t = table + (size_t)rows[k][c] * 2;
            a0 += ws[k][c] * t[0];
            a1 += ws[k][c] * t[1];
          }
          e0[k] = a0;
          e1[k] = a1;
        }
      } else {
        for (size_t k = 0; k < nb; k++)
          for (int f = 0; f < F; f++) {
            float a = 0;
            for (int c = 0; c < 8; c++) a += ws[k][c] * table[(size_t)rows[k][c] * F + f];
            enc[(size_t)(l * F + f) * ld + b0 + k] = a;
          }
      }
    }
  }
}

void st_hashgrid_backward_level(const st_hashgrid *g, int l, const float *x, const float *y, const float *z, size_t n,
                                const float *d_enc, size_t ld, float *grad, uint8_t *touched, uint32_t *list,
                                size_t *count) {
  const int F = g->n_features;
  uint32_t rows[HG_BLOCK][8];
  float ws[HG_BLOCK][8], d[HG_BLOCK][ST_HG_MAX_FEATURES];
  size_t cnt = *count;
  for (size_t b0 = 0; b0 < n; b0 += HG_BLOCK) {
    size_t nb = n - b0 < HG_BLOCK ? n - b0 : HG_BLOCK, m = 0;
    for (size_t k = 0; k < nb; k++) {
      size_t s = b0 + k;
      int any = 0;
      for (int f = 0; f < F; f++) {
        d[m][f] = d_enc[(size_t)(l * F + f) * ld + s];
        any |= d[m][f] != 0.0f;
      }
      if (!any) continue; /* samples with no gradient (e.g. masked) touch nothing */
      corners_fast(g, l, x[s], y[s], z[s], rows[m], ws[m]);
      for (int c = 0; c < 8; c++) {
        __builtin_prefetch(grad + (size_t)rows[m][c] * F, 1, 0);
        __builtin_prefetch(touched + rows[m][c], 1, 0);
      }
      m++;
    }
    /* scatter in sample order, as the unblocked loop would */
    for (size_t k = 0; k < m; k++)
      for (int c = 0; c < 8; c++) {
        uint32_t r = rows[k][c];
        float *gr = grad + (size_t)r * F;
        for (int f = 0; f < F; f++) gr[f] += ws[k][c] * d[k][f];
        if (!list) {
          touched[r] = 1; /* flag-only mode: a branch-free store */
        } else if (!touched[r]) {
          touched[r] = 1;
          list[cnt++] = r;
        }
      }
  }
  *count = cnt;
}
