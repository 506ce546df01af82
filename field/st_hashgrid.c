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
#endif

void st_hashgrid_encode_level(st_simd_level level, const st_hashgrid *g, const float *table, const float *x,
                              const float *y, const float *z, size_t n0, size_t n1, float *enc, size_t ld) {
#if defined(__x86_64__)
  if (level >= ST_SIMD_AVX512 && st_cpu_simd_hw() >= ST_SIMD_AVX512 && g->n_features == 2) {
    encode_avx512_f2(g, table, x, y, z, n0, n1, enc, ld);
    return;
  }
#else
  (void)level;
#endif
  encode_scalar(g, table, x, y, z, n0, n1, enc, ld);
}

/* Production path: scalar with prefetch.  The AVX-512 gather variant is
 * measured slower on this hardware (test_hashgrid prints both): the time
 * goes into cache misses, and the gathers add latency instead of hiding it. */
void st_hashgrid_encode(const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z,
                        size_t n0, size_t n1, float *enc, size_t ld) {
  encode_scalar(g, table, x, y, z, n0, n1, enc, ld);
}
