#include "field/st_hashgrid.h"

#include <math.h>
#include <string.h>

#include "core/st_cpu.h"
#include "core/st_error.h"

#if defined(__x86_64__)
#include <immintrin.h>
#endif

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
  for (int l = 0; l < ST_HG_MAX_LEVELS; l++) g->level_weight[l] = 1.0f;
  return ST_OK;
}

void st_hashgrid_coarse_to_fine(st_hashgrid *g, double start, double progress) {
  const int L = g->n_levels;
  double p = progress > 0 ? (progress < 1 ? progress : 1) : 0; /* NaN -> 0 */
  double a = start >= L ? L : start + (L - start) * p;
  for (int l = 0; l < L; l++) {
    double w = a - l;
    g->level_weight[l] = (float)(w > 1 ? 1 : (w > 0 ? w : 0));
  }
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

static void encode_scalar(const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z,
                          size_t n0, size_t n1, float *enc, size_t ld) {
  const int F = g->n_features, L = g->n_levels;
  uint32_t rows[HG_BLOCK][8];
  float ws[HG_BLOCK][8];
  for (int l = 0; l < L; l++) {
    const float lw = g->level_weight[l];
    if (lw == 0.0f) {
      for (int f = 0; f < F; f++) memset(enc + (size_t)(l * F + f) * ld + n0, 0, (n1 - n0) * sizeof(float));
      continue;
    }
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
        if (lw != 1.0f)
          for (size_t k = 0; k < nb; k++) e0[k] *= lw, e1[k] *= lw;
      } else {
        for (size_t k = 0; k < nb; k++)
          for (int f = 0; f < F; f++) {
            float a = 0;
            for (int c = 0; c < 8; c++) a += ws[k][c] * table[(size_t)rows[k][c] * F + f];
            enc[(size_t)(l * F + f) * ld + b0 + k] = a * lw;
          }
      }
    }
  }
}

void st_hashgrid_backward_level(const st_hashgrid *g, int l, const float *x, const float *y, const float *z, size_t n,
                                const float *d_enc, size_t ld, float *grad, uint8_t *touched, uint32_t *list,
                                size_t *count) {
  const int F = g->n_features;
  const float lw = g->level_weight[l];
  if (lw == 0.0f) return; /* a level that is off takes no gradient and touches no row */
  uint32_t rows[HG_BLOCK][8];
  float ws[HG_BLOCK][8], d[HG_BLOCK][ST_HG_MAX_FEATURES];
  size_t cnt = *count;
  for (size_t b0 = 0; b0 < n; b0 += HG_BLOCK) {
    size_t nb = n - b0 < HG_BLOCK ? n - b0 : HG_BLOCK, m = 0;
    for (size_t k = 0; k < nb; k++) {
      size_t s = b0 + k;
      int any = 0;
      for (int f = 0; f < F; f++) {
        d[m][f] = d_enc[(size_t)(l * F + f) * ld + s] * lw;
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

#if defined(__x86_64__)
/* AVX-512 encoding for F = 2: corner rows and weights of 16 samples at once
 * (same arithmetic as corners_fast, so the same cells and weights), and the
 * 8-byte rows fetched with 64-bit gathers. */
__attribute__((target("avx512f,avx512bw,avx512vl"))) static void encode_avx512_f2(
    const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z, size_t n0, size_t n1,
    float *enc, size_t ld) {
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  /* lanes 0..15 of (even, odd) floats of two 8-row gathers */
  const __m512i ev = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
  const __m512i od = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  for (int l = 0; l < g->n_levels; l++) {
    if (g->level_weight[l] == 0.0f) {
      memset(enc + (size_t)(2 * l) * ld + n0, 0, (n1 - n0) * sizeof(float));
      memset(enc + (size_t)(2 * l + 1) * ld + n0, 0, (n1 - n0) * sizeof(float));
      continue;
    }
    const uint32_t N = g->res[l];
    const __m512 Nf = _mm512_set1_ps((float)N);
    const __m512i Nm1 = _mm512_set1_epi32((int)(N - 1)), base = _mm512_set1_epi32((int)g->row_offset[l]);
    const __m512i onei = _mm512_set1_epi32(1);
    const int dense = g->dense[l];
    const __m512i mask = _mm512_set1_epi32((int)((1u << g->log2_table_size) - 1u));
    const __m512i v1 = _mm512_set1_epi32((int)(N + 1)), v2 = _mm512_set1_epi32((int)((N + 1) * (N + 1)));
    const __m512i P1 = _mm512_set1_epi32((int)2654435761u), P2 = _mm512_set1_epi32((int)805459861u);
    float *e0 = enc + (size_t)(2 * l) * ld, *e1 = e0 + ld;
    for (size_t b = n0; b < n1; b += 16) {
      size_t rem = n1 - b;
      __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
      const float *pp[3] = {x + b, y + b, z + b};
      __m512i i0[3];
      __m512 fr[3];
      for (int k = 0; k < 3; k++) {
        __m512 p = _mm512_maskz_loadu_ps(m, pp[k]);
        __m512 c = _mm512_min_ps(_mm512_max_ps(p, zero), one); /* max(NaN, 0) = 0 */
        __m512 sc = _mm512_mul_ps(c, Nf);
        __m512i ii = _mm512_min_epu32(_mm512_cvttps_epu32(sc), Nm1);
        i0[k] = ii;
        fr[k] = _mm512_sub_ps(sc, _mm512_cvtepu32_ps(ii));
      }
      __m512i ax[2], ay[2], az[2];
      ax[0] = i0[0];
      ax[1] = _mm512_add_epi32(i0[0], onei);
      if (dense) {
        ay[0] = _mm512_mullo_epi32(i0[1], v1);
        ay[1] = _mm512_add_epi32(ay[0], v1);
        az[0] = _mm512_mullo_epi32(i0[2], v2);
        az[1] = _mm512_add_epi32(az[0], v2);
      } else {
        ay[0] = _mm512_mullo_epi32(i0[1], P1);
        ay[1] = _mm512_mullo_epi32(_mm512_add_epi32(i0[1], onei), P1);
        az[0] = _mm512_mullo_epi32(i0[2], P2);
        az[1] = _mm512_mullo_epi32(_mm512_add_epi32(i0[2], onei), P2);
      }
      __m512 wx[2] = {_mm512_sub_ps(one, fr[0]), fr[0]}, wy[2] = {_mm512_sub_ps(one, fr[1]), fr[1]};
      __m512 wz[2] = {_mm512_sub_ps(one, fr[2]), fr[2]};
      __m512 a0 = zero, a1 = zero;
      for (int c = 0; c < 8; c++) {
        __m512i row;
        if (dense)
          row = _mm512_add_epi32(base, _mm512_add_epi32(ax[c & 1], _mm512_add_epi32(ay[(c >> 1) & 1], az[c >> 2])));
        else
          row = _mm512_add_epi32(
              base, _mm512_and_si512(_mm512_xor_si512(ax[c & 1], _mm512_xor_si512(ay[(c >> 1) & 1], az[c >> 2])), mask));
        /* masked-off lanes gather row 0 of the level: always valid memory */
        row = _mm512_maskz_mov_epi32(m, row);
        row = _mm512_mask_mov_epi32(base, m, row);
        __m512 w = _mm512_mul_ps(_mm512_mul_ps(wx[c & 1], wy[(c >> 1) & 1]), wz[c >> 2]);
        __m512d lo = _mm512_i32gather_pd(_mm512_castsi512_si256(row), (const double *)table, 8);
        __m512d hi = _mm512_i32gather_pd(_mm512_extracti64x4_epi64(row, 1), (const double *)table, 8);
        __m512 lf = _mm512_castpd_ps(lo), hf = _mm512_castpd_ps(hi);
        __m512 f0 = _mm512_permutex2var_ps(lf, ev, hf), f1 = _mm512_permutex2var_ps(lf, od, hf);
        a0 = _mm512_add_ps(a0, _mm512_mul_ps(w, f0));
        a1 = _mm512_add_ps(a1, _mm512_mul_ps(w, f1));
      }
      const __m512 lw = _mm512_set1_ps(g->level_weight[l]);
      _mm512_mask_storeu_ps(e0 + b, m, _mm512_mul_ps(a0, lw));
      _mm512_mask_storeu_ps(e1 + b, m, _mm512_mul_ps(a1, lw));
    }
  }
}
#if defined(__clang__)
#define ST_NO_FP_CONTRACT_ATTR
#define ST_NO_FP_CONTRACT_BODY _Pragma("clang fp contract(off)")
#else
#define ST_NO_FP_CONTRACT_ATTR , optimize("fp-contract=off")
#define ST_NO_FP_CONTRACT_BODY
#endif
#define ST_AVX512_EXACT __attribute__((target("avx512f,avx512bw,avx512vl") ST_NO_FP_CONTRACT_ATTR))

/* The scalar halves shared by the AVX-512 and AVX2 kernels, inlined into
 * each (contraction off there, so the reference's rounding).  Out of line, at
 * the baseline ISA, they lost the speed-up (Zen 5: scatter 5.0 -> 1.25 M
 * points/s, encode 6.0 -> 3.4 M): the compiler's code for these loops inside
 * the AVX-512/AVX2 functions is part of it.
 * sum_block_f2: encode one block of nb samples from its stored corners (rows
 * and weights [8][HG_BLOCK]), prefetching the rows first. */
__attribute__((always_inline ST_NO_FP_CONTRACT_ATTR)) static inline void sum_block_f2(
    size_t nb, const uint32_t (*rows)[HG_BLOCK], const float (*ws)[HG_BLOCK], const float *table, float lw, float *e0,
    float *e1) {
  ST_NO_FP_CONTRACT_BODY
  for (size_t k = 0; k < nb; k++)
    for (int c = 0; c < 8; c++) __builtin_prefetch(table + (size_t)rows[c][k] * 2, 0, 0);
  for (size_t k = 0; k < nb; k++) {
    float a0 = 0, a1 = 0;
    for (int c = 0; c < 8; c++) {
      const float *t = table + (size_t)rows[c][k] * 2;
      a0 += ws[c][k] * t[0];
      a1 += ws[c][k] * t[1];
    }
    e0[k] = a0;
    e1[k] = a1;
  }
  if (lw != 1.0f)
    for (size_t k = 0; k < nb; k++) e0[k] *= lw, e1[k] *= lw;
}

/* scatter_block_f2: the read-modify-writes of the samples set in act, in
 * sample order, with flags and the first-touch row list as
 * st_hashgrid_backward_level does them; returns the new list length. */
__attribute__((always_inline ST_NO_FP_CONTRACT_ATTR)) static inline size_t scatter_block_f2(
    uint32_t act, const uint32_t (*rows)[HG_BLOCK], const float (*ws)[HG_BLOCK], const float (*dd)[HG_BLOCK],
    float *grad, uint8_t *touched, uint32_t *list, size_t cnt) {
  ST_NO_FP_CONTRACT_BODY
  for (uint32_t q = act; q; q &= q - 1) {
    int k = __builtin_ctz(q);
    for (int c = 0; c < 8; c++) {
      __builtin_prefetch(grad + (size_t)rows[c][k] * 2, 1, 0);
      __builtin_prefetch(touched + rows[c][k], 1, 0);
    }
  }
  for (uint32_t q = act; q; q &= q - 1) {
    int k = __builtin_ctz(q);
    const float e0 = dd[0][k], e1 = dd[1][k];
    for (int c = 0; c < 8; c++) {
      uint32_t r = rows[c][k];
      float *gr = grad + (size_t)r * 2, w = ws[c][k];
      gr[0] += w * e0;
      gr[1] += w * e1;
      if (!list) {
        touched[r] = 1;
      } else if (!touched[r]) {
        touched[r] = 1;
        list[cnt++] = r;
      }
    }
  }
  return cnt;
}

/* One level's constants for corners16. */
typedef struct {
  __m512 Nf;
  __m512i Nm1, base, mask, v1, v2;
  int dense;
} lvl16;

ST_AVX512_EXACT static inline lvl16 lvl16_init(const st_hashgrid *g, int l) {
  lvl16 c;
  const uint32_t N = g->res[l];
  c.Nf = _mm512_set1_ps((float)N);
  c.Nm1 = _mm512_set1_epi32((int)(N - 1));
  c.base = _mm512_set1_epi32((int)g->row_offset[l]);
  c.mask = _mm512_set1_epi32((int)((1u << g->log2_table_size) - 1u));
  c.v1 = _mm512_set1_epi32((int)(N + 1));
  c.v2 = _mm512_set1_epi32((int)((N + 1) * (N + 1)));
  c.dense = g->dense[l];
  return c;
}

/* Corner rows and weights of 16 samples (lanes of m; others read as the
 * point 0), stored at rows[c * HG_BLOCK + 0..15], ws[c * HG_BLOCK + 0..15]:
 * corners_fast lane by lane, the same operations in the same order, so
 * bitwise the same. */
ST_AVX512_EXACT static inline void corners16(const lvl16 *L, const float *x, const float *y, const float *z,
                                             __mmask16 m, uint32_t *rows, float *ws) {
  ST_NO_FP_CONTRACT_BODY
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  const __m512i onei = _mm512_set1_epi32(1);
  const __m512i P1 = _mm512_set1_epi32((int)2654435761u), P2 = _mm512_set1_epi32((int)805459861u);
  const float *pp[3] = {x, y, z};
  __m512i i0[3];
  __m512 fr[3];
  for (int k = 0; k < 3; k++) {
    __m512 p = _mm512_maskz_loadu_ps(m, pp[k]);
    __m512 c = _mm512_min_ps(_mm512_max_ps(p, zero), one); /* max(NaN, 0) = 0 */
    __m512 sc = _mm512_mul_ps(c, L->Nf);
    __m512i ii = _mm512_min_epu32(_mm512_cvttps_epu32(sc), L->Nm1);
    i0[k] = ii;
    fr[k] = _mm512_sub_ps(sc, _mm512_cvtepu32_ps(ii));
  }
  __m512i ax[2], ay[2], az[2];
  ax[0] = i0[0];
  ax[1] = _mm512_add_epi32(i0[0], onei);
  if (L->dense) {
    ay[0] = _mm512_mullo_epi32(i0[1], L->v1);
    ay[1] = _mm512_add_epi32(ay[0], L->v1);
    az[0] = _mm512_mullo_epi32(i0[2], L->v2);
    az[1] = _mm512_add_epi32(az[0], L->v2);
  } else {
    ay[0] = _mm512_mullo_epi32(i0[1], P1);
    ay[1] = _mm512_mullo_epi32(_mm512_add_epi32(i0[1], onei), P1);
    az[0] = _mm512_mullo_epi32(i0[2], P2);
    az[1] = _mm512_mullo_epi32(_mm512_add_epi32(i0[2], onei), P2);
  }
  __m512 wx[2] = {_mm512_sub_ps(one, fr[0]), fr[0]}, wy[2] = {_mm512_sub_ps(one, fr[1]), fr[1]};
  __m512 wz[2] = {_mm512_sub_ps(one, fr[2]), fr[2]};
  for (int c = 0; c < 8; c++) {
    __m512i row;
    if (L->dense)
      row = _mm512_add_epi32(L->base, _mm512_add_epi32(ax[c & 1], _mm512_add_epi32(ay[(c >> 1) & 1], az[c >> 2])));
    else
      row = _mm512_add_epi32(
          L->base,
          _mm512_and_si512(_mm512_xor_si512(ax[c & 1], _mm512_xor_si512(ay[(c >> 1) & 1], az[c >> 2])), L->mask));
    _mm512_storeu_si512((void *)(rows + c * HG_BLOCK), row);
    _mm512_storeu_ps(ws + c * HG_BLOCK, _mm512_mul_ps(_mm512_mul_ps(wx[c & 1], wy[(c >> 1) & 1]), wz[c >> 2]));
  }
}

/* AVX-512 encoding for F = 2 without gathers: corners16 for 32 samples, the
 * block's corner rows prefetched, then the scalar weighted sums in encode_scalar's order
 * (bitwise equal to it, tested).  The corner arithmetic was the scalar
 * loop's cost where the tables are cached. */
ST_AVX512_EXACT static void encode_avx512_rows_f2(const st_hashgrid *g, const float *table, const float *x,
                                                  const float *y, const float *z, size_t n0, size_t n1, float *enc,
                                                  size_t ld) {
  ST_NO_FP_CONTRACT_BODY
  uint32_t rows[8][HG_BLOCK];
  float ws[8][HG_BLOCK];
  for (int l = 0; l < g->n_levels; l++) {
    const float lw = g->level_weight[l];
    float *e0 = enc + (size_t)(2 * l) * ld, *e1 = e0 + ld;
    if (lw == 0.0f) {
      memset(e0 + n0, 0, (n1 - n0) * sizeof(float));
      memset(e1 + n0, 0, (n1 - n0) * sizeof(float));
      continue;
    }
    const lvl16 L = lvl16_init(g, l);
    for (size_t b0 = n0; b0 < n1; b0 += HG_BLOCK) {
      size_t nb = n1 - b0 < HG_BLOCK ? n1 - b0 : HG_BLOCK;
      for (size_t h = 0; h < nb; h += 16) {
        size_t rem = nb - h;
        __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
        corners16(&L, x + b0 + h, y + b0 + h, z + b0 + h, m, &rows[0][h], &ws[0][h]);
      }
      sum_block_f2(nb, (const uint32_t(*)[HG_BLOCK])rows, (const float(*)[HG_BLOCK])ws, table, lw, e0 + b0, e1 + b0);
    }
  }
}

/* AVX-512 scatter for F = 2: corners16 for 32 samples, then the scalar
 * read-modify-writes in sample order, so gradients, flags and the row list
 * are bitwise those of st_hashgrid_backward_level (tested).  Contraction is
 * off in these kernels: the scalar reference is compiled without FMA, and
 * w * d + g fused would round differently. */
ST_AVX512_EXACT static void backward_avx512_f2(const st_hashgrid *g, int l, const float *x, const float *y,
                                               const float *z, size_t n, const float *d_enc, size_t ld, float *grad,
                                               uint8_t *touched, uint32_t *list, size_t *count) {
  ST_NO_FP_CONTRACT_BODY
  const float lwf = g->level_weight[l];
  if (lwf == 0.0f) return;
  const __m512 zero = _mm512_setzero_ps(), lw = _mm512_set1_ps(lwf);
  const lvl16 L = lvl16_init(g, l);
  const float *dp0 = d_enc + (size_t)(2 * l) * ld, *dp1 = dp0 + ld;
  uint32_t rows[8][HG_BLOCK];
  float ws[8][HG_BLOCK], dd[2][HG_BLOCK];
  size_t cnt = *count;
  for (size_t b0 = 0; b0 < n; b0 += HG_BLOCK) {
    uint32_t act = 0;
    for (int h = 0; h < HG_BLOCK / 16; h++) {
      size_t b = b0 + 16 * (size_t)h;
      if (b >= n) break;
      size_t rem = n - b;
      __mmask16 m = rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
      __m512 d0 = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, dp0 + b), lw);
      __m512 d1 = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, dp1 + b), lw);
      /* NEQ unordered: a NaN gradient is "nonzero" as in the scalar test */
      __mmask16 a =
          _mm512_mask_cmp_ps_mask(m, d0, zero, _CMP_NEQ_UQ) | _mm512_mask_cmp_ps_mask(m, d1, zero, _CMP_NEQ_UQ);
      act |= (uint32_t)a << (16 * h);
      if (!a) continue;
      _mm512_storeu_ps(dd[0] + 16 * h, d0);
      _mm512_storeu_ps(dd[1] + 16 * h, d1);
      corners16(&L, x + b, y + b, z + b, m, &rows[0][16 * h], &ws[0][16 * h]);
    }
    cnt = scatter_block_f2(act, (const uint32_t(*)[HG_BLOCK])rows, (const float(*)[HG_BLOCK])ws,
                           (const float(*)[HG_BLOCK])dd, grad, touched, list, cnt);
  }
  *count = cnt;
}
#endif

#if defined(__x86_64__)
/* The AVX2 versions of corners16 / encode / scatter (8 lanes; the same
 * operations, so again bitwise the reference).  Truncation goes through the
 * signed conversion: clamped coordinates give 0 <= sc <= N <= 2^20. */
#define ST_AVX2_EXACT __attribute__((target("avx2,fma") ST_NO_FP_CONTRACT_ATTR))

ST_AVX2_EXACT static inline __m256i tail_mask8(size_t rem) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(rem >= 8 ? 8 : (int)rem), lane);
}

ST_AVX2_EXACT static inline void corners8(const st_hashgrid *g, int l, const float *x, const float *y, const float *z,
                                          __m256i m, uint32_t *rows, float *ws) {
  ST_NO_FP_CONTRACT_BODY
  const uint32_t N = g->res[l];
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), Nf = _mm256_set1_ps((float)N);
  const __m256i onei = _mm256_set1_epi32(1), Nm1 = _mm256_set1_epi32((int)(N - 1));
  const __m256i base = _mm256_set1_epi32((int)g->row_offset[l]);
  const float *pp[3] = {x, y, z};
  __m256i i0[3];
  __m256 fr[3];
  for (int k = 0; k < 3; k++) {
    __m256 p = _mm256_maskload_ps(pp[k], m);
    __m256 c = _mm256_min_ps(_mm256_max_ps(p, zero), one); /* max(NaN, 0) = 0 */
    __m256 sc = _mm256_mul_ps(c, Nf);
    __m256i ii = _mm256_min_epu32(_mm256_cvttps_epi32(sc), Nm1);
    i0[k] = ii;
    fr[k] = _mm256_sub_ps(sc, _mm256_cvtepi32_ps(ii));
  }
  __m256i ax[2] = {i0[0], _mm256_add_epi32(i0[0], onei)}, ay[2], az[2];
  if (g->dense[l]) {
    const __m256i v1 = _mm256_set1_epi32((int)(N + 1)), v2 = _mm256_set1_epi32((int)((N + 1) * (N + 1)));
    ay[0] = _mm256_mullo_epi32(i0[1], v1);
    ay[1] = _mm256_add_epi32(ay[0], v1);
    az[0] = _mm256_mullo_epi32(i0[2], v2);
    az[1] = _mm256_add_epi32(az[0], v2);
  } else {
    const __m256i P1 = _mm256_set1_epi32((int)2654435761u), P2 = _mm256_set1_epi32((int)805459861u);
    ay[0] = _mm256_mullo_epi32(i0[1], P1);
    ay[1] = _mm256_mullo_epi32(_mm256_add_epi32(i0[1], onei), P1);
    az[0] = _mm256_mullo_epi32(i0[2], P2);
    az[1] = _mm256_mullo_epi32(_mm256_add_epi32(i0[2], onei), P2);
  }
  const __m256i mask = _mm256_set1_epi32((int)((1u << g->log2_table_size) - 1u));
  __m256 wx[2] = {_mm256_sub_ps(one, fr[0]), fr[0]}, wy[2] = {_mm256_sub_ps(one, fr[1]), fr[1]};
  __m256 wz[2] = {_mm256_sub_ps(one, fr[2]), fr[2]};
  for (int c = 0; c < 8; c++) {
    __m256i row;
    if (g->dense[l])
      row = _mm256_add_epi32(base, _mm256_add_epi32(ax[c & 1], _mm256_add_epi32(ay[(c >> 1) & 1], az[c >> 2])));
    else
      row = _mm256_add_epi32(
          base, _mm256_and_si256(_mm256_xor_si256(ax[c & 1], _mm256_xor_si256(ay[(c >> 1) & 1], az[c >> 2])), mask));
    _mm256_storeu_si256((__m256i *)(void *)(rows + c * HG_BLOCK), row);
    _mm256_storeu_ps(ws + c * HG_BLOCK, _mm256_mul_ps(_mm256_mul_ps(wx[c & 1], wy[(c >> 1) & 1]), wz[c >> 2]));
  }
}

ST_AVX2_EXACT static void encode_avx2_rows_f2(const st_hashgrid *g, const float *table, const float *x, const float *y,
                                              const float *z, size_t n0, size_t n1, float *enc, size_t ld) {
  ST_NO_FP_CONTRACT_BODY
  uint32_t rows[8][HG_BLOCK];
  float ws[8][HG_BLOCK];
  for (int l = 0; l < g->n_levels; l++) {
    const float lw = g->level_weight[l];
    float *e0 = enc + (size_t)(2 * l) * ld, *e1 = e0 + ld;
    if (lw == 0.0f) {
      memset(e0 + n0, 0, (n1 - n0) * sizeof(float));
      memset(e1 + n0, 0, (n1 - n0) * sizeof(float));
      continue;
    }
    for (size_t b0 = n0; b0 < n1; b0 += HG_BLOCK) {
      size_t nb = n1 - b0 < HG_BLOCK ? n1 - b0 : HG_BLOCK;
      for (size_t h = 0; h < nb; h += 8)
        corners8(g, l, x + b0 + h, y + b0 + h, z + b0 + h, tail_mask8(nb - h), &rows[0][h], &ws[0][h]);
      sum_block_f2(nb, (const uint32_t(*)[HG_BLOCK])rows, (const float(*)[HG_BLOCK])ws, table, lw, e0 + b0, e1 + b0);
    }
  }
}

ST_AVX2_EXACT static void backward_avx2_f2(const st_hashgrid *g, int l, const float *x, const float *y, const float *z,
                                           size_t n, const float *d_enc, size_t ld, float *grad, uint8_t *touched,
                                           uint32_t *list, size_t *count) {
  ST_NO_FP_CONTRACT_BODY
  const float lwf = g->level_weight[l];
  if (lwf == 0.0f) return;
  const __m256 zero = _mm256_setzero_ps(), lw = _mm256_set1_ps(lwf);
  const float *dp0 = d_enc + (size_t)(2 * l) * ld, *dp1 = dp0 + ld;
  uint32_t rows[8][HG_BLOCK];
  float ws[8][HG_BLOCK], dd[2][HG_BLOCK];
  size_t cnt = *count;
  for (size_t b0 = 0; b0 < n; b0 += HG_BLOCK) {
    uint32_t act = 0;
    for (int h = 0; h < HG_BLOCK / 8; h++) {
      size_t b = b0 + 8 * (size_t)h;
      if (b >= n) break;
      __m256i m = tail_mask8(n - b);
      __m256 d0 = _mm256_mul_ps(_mm256_maskload_ps(dp0 + b, m), lw);
      __m256 d1 = _mm256_mul_ps(_mm256_maskload_ps(dp1 + b, m), lw);
      __m256 nz = _mm256_or_ps(_mm256_cmp_ps(d0, zero, _CMP_NEQ_UQ), _mm256_cmp_ps(d1, zero, _CMP_NEQ_UQ));
      uint32_t a = (uint32_t)_mm256_movemask_ps(_mm256_and_ps(nz, _mm256_castsi256_ps(m)));
      act |= a << (8 * h);
      if (!a) continue;
      _mm256_storeu_ps(dd[0] + 8 * h, d0);
      _mm256_storeu_ps(dd[1] + 8 * h, d1);
      corners8(g, l, x + b, y + b, z + b, m, &rows[0][8 * h], &ws[0][8 * h]);
    }
    cnt = scatter_block_f2(act, (const uint32_t(*)[HG_BLOCK])rows, (const float(*)[HG_BLOCK])ws,
                           (const float(*)[HG_BLOCK])dd, grad, touched, list, cnt);
  }
  *count = cnt;
}
#endif

void st_hashgrid_backward_level_at(st_simd_level level, const st_hashgrid *g, int l, const float *x, const float *y,
                                   const float *z, size_t n, const float *d_enc, size_t ld, float *grad,
                                   uint8_t *touched, uint32_t *list, size_t *count) {
#if defined(__x86_64__)
  if (level >= ST_SIMD_AVX512 && st_cpu_simd_hw() >= ST_SIMD_AVX512 && g->n_features == 2) {
    backward_avx512_f2(g, l, x, y, z, n, d_enc, ld, grad, touched, list, count);
    return;
  }
  if (level >= ST_SIMD_AVX2 && st_cpu_simd_hw() >= ST_SIMD_AVX2 && g->n_features == 2) {
    backward_avx2_f2(g, l, x, y, z, n, d_enc, ld, grad, touched, list, count);
    return;
  }
#else
  (void)level;
#endif
  st_hashgrid_backward_level(g, l, x, y, z, n, d_enc, ld, grad, touched, list, count);
}


void st_hashgrid_encode_level(st_simd_level level, const st_hashgrid *g, const float *table, const float *x,
                              const float *y, const float *z, size_t n0, size_t n1, float *enc, size_t ld) {
#if defined(__x86_64__)
  if (level >= ST_SIMD_AVX512 && st_cpu_simd_hw() >= ST_SIMD_AVX512 && g->n_features == 2) {
    encode_avx512_rows_f2(g, table, x, y, z, n0, n1, enc, ld);
    return;
  }
  if (level >= ST_SIMD_AVX2 && st_cpu_simd_hw() >= ST_SIMD_AVX2 && g->n_features == 2) {
    encode_avx2_rows_f2(g, table, x, y, z, n0, n1, enc, ld);
    return;
  }
#else
  (void)level;
#endif
  encode_scalar(g, table, x, y, z, n0, n1, enc, ld);
}

int st_hashgrid_encode_gather(const st_hashgrid *g, const float *table, const float *x, const float *y,
                              const float *z, size_t n0, size_t n1, float *enc, size_t ld) {
#if defined(__x86_64__)
  if (st_cpu_simd_hw() >= ST_SIMD_AVX512 && g->n_features == 2) {
    encode_avx512_f2(g, table, x, y, z, n0, n1, enc, ld);
    return 1;
  }
#endif
  (void)g, (void)table, (void)x, (void)y, (void)z, (void)n0, (void)n1, (void)enc, (void)ld;
  return 0;
}

/* The scalar reference (st_hashgrid_encode_level gives the same bits). */
void st_hashgrid_encode(const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z,
                        size_t n0, size_t n1, float *enc, size_t ld) {
  encode_scalar(g, table, x, y, z, n0, n1, enc, ld);
}
