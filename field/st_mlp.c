#include "field/st_mlp.h"

#include <string.h>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define ST_X86 1
#endif

/* ---------------------------------------------------------------- scalar */

/* What a layer does to its sums before they are stored (the ReLU forward,
 * or the ReLU backward's mask by the stored activation): applied in
 * registers, so the outputs are not read and written a second time. */
enum { EPI_NONE, EPI_RELU, EPI_MASK };

static void fwd_scalar(int O, int I, const float *W, const float *b, const float *in, size_t ldi, float *out,
                       size_t ldo, size_t ns, int epi, const float *act, size_t lda) {
  for (int o = 0; o < O; o++) {
    float *y = out + (size_t)o * ldo;
    float bo = b ? b[o] : 0.0f;
    for (size_t n = 0; n < ns; n++) y[n] = bo;
    /* i outer so the inner loop streams one input row; same per-sample
     * summation order (bias, then i = 0..I-1) as the SIMD kernels. */
    for (int i = 0; i < I; i++) {
      float w = W[(size_t)o * I + i];
      const float *x = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n++) y[n] += w * x[n];
    }
    /* NaN and -0 go to +0, as max(v, +0) does in the SIMD kernels */
    if (epi == EPI_RELU)
      for (size_t n = 0; n < ns; n++) y[n] = y[n] > 0.0f ? y[n] : 0.0f;
    else if (epi == EPI_MASK)
      for (size_t n = 0; n < ns; n++) y[n] = act[(size_t)o * lda + n] > 0.0f ? y[n] : 0.0f;
  }
}

static void bwdw_scalar(int O, int I, const float *dout, size_t ldd, const float *in, size_t ldi, size_t ns,
                        float *dW, float *db) {
  for (int o = 0; o < O; o++) {
    const float *d = dout + (size_t)o * ldd;
    for (int i = 0; i < I; i++) {
      const float *x = in + (size_t)i * ldi;
      float s = 0.0f;
      for (size_t n = 0; n < ns; n++) s += d[n] * x[n];
      dW[(size_t)o * I + i] += s;
    }
    if (db) {
      float s = 0.0f;
      for (size_t n = 0; n < ns; n++) s += d[n];
      db[o] += s;
    }
  }
}

#ifdef ST_X86
/* ---------------------------------------------------------------- AVX2 */
#define T_AVX2 __attribute__((target("avx2,fma")))

T_AVX2 static inline __m256i avx2_tail_mask(size_t rem) {
  /* lanes < rem active */
  const __m256i idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32((int)rem), idx);
}

/* The epilogue on 8 sums; act points at the same lanes of the activation
 * row (m: the lanes to read, all of them in the main loop). */
T_AVX2 static inline __m256 epi_avx2(int epi, __m256 v, const float *act, __m256i m) {
  if (epi == EPI_RELU) return _mm256_max_ps(v, _mm256_setzero_ps()); /* max(NaN, 0) = 0, max(-0, +0) = +0 */
  if (epi == EPI_MASK)
    return _mm256_and_ps(v, _mm256_cmp_ps(_mm256_maskload_ps(act, m), _mm256_setzero_ps(), _CMP_GT_OQ));
  return v;
}

T_AVX2 static void fwd_avx2(int O, int I, const float *W, const float *b, const float *in, size_t ldi, float *out,
                            size_t ldo, size_t ns, int epi, const float *act, size_t lda) {
  const __m256i all = _mm256_set1_epi32(-1);
#define EPI8(v, o_, n_, m_) epi_avx2(epi, (v), act ? act + (size_t)(o_) * lda + (n_) : NULL, (m_))
  size_t n = 0;
  /* 4 outputs x 16 samples = 8 independent accumulators (FMA latency 4 x 2 ports). */
  for (; n + 16 <= ns; n += 16) {
    int o = 0;
    for (; o + 4 <= O; o += 4) {
      __m256 a[4][2];
      for (int k = 0; k < 4; k++) a[k][0] = a[k][1] = _mm256_set1_ps(b ? b[o + k] : 0.0f);
      const float *w0 = W + (size_t)o * I;
      /* the first touch of the inputs, two sample blocks ahead (fwd_avx512) */
      if (o == 0)
        for (int i = 0; i < I; i++) _mm_prefetch((const char *)(in + (size_t)i * ldi + n + 32), _MM_HINT_T0);
      for (int i = 0; i < I; i++) {
        const float *x = in + (size_t)i * ldi + n;
        __m256 x0 = _mm256_loadu_ps(x), x1 = _mm256_loadu_ps(x + 8);
        for (int k = 0; k < 4; k++) {
          __m256 w = _mm256_broadcast_ss(w0 + (size_t)k * I + i);
          a[k][0] = _mm256_fmadd_ps(w, x0, a[k][0]);
          a[k][1] = _mm256_fmadd_ps(w, x1, a[k][1]);
        }
      }
      for (int k = 0; k < 4; k++) {
        _mm256_storeu_ps(out + (size_t)(o + k) * ldo + n, EPI8(a[k][0], o + k, n, all));
        _mm256_storeu_ps(out + (size_t)(o + k) * ldo + n + 8, EPI8(a[k][1], o + k, n + 8, all));
      }
    }
    for (; o < O; o++) {
      __m256 a0 = _mm256_set1_ps(b ? b[o] : 0.0f), a1 = a0;
      for (int i = 0; i < I; i++) {
        const float *x = in + (size_t)i * ldi + n;
        __m256 w = _mm256_broadcast_ss(W + (size_t)o * I + i);
        a0 = _mm256_fmadd_ps(w, _mm256_loadu_ps(x), a0);
        a1 = _mm256_fmadd_ps(w, _mm256_loadu_ps(x + 8), a1);
      }
      _mm256_storeu_ps(out + (size_t)o * ldo + n, EPI8(a0, o, n, all));
      _mm256_storeu_ps(out + (size_t)o * ldo + n + 8, EPI8(a1, o, n + 8, all));
    }
  }
  for (; n < ns; n += 8) {
    size_t rem = ns - n;
    __m256i m = avx2_tail_mask(rem > 8 ? 8 : rem);
    for (int o = 0; o < O; o++) {
      __m256 a = _mm256_set1_ps(b ? b[o] : 0.0f);
      for (int i = 0; i < I; i++) {
        __m256 w = _mm256_broadcast_ss(W + (size_t)o * I + i);
        a = _mm256_fmadd_ps(w, _mm256_maskload_ps(in + (size_t)i * ldi + n, m), a);
      }
      _mm256_maskstore_ps(out + (size_t)o * ldo + n, m, EPI8(a, o, n, m));
    }
  }
#undef EPI8
}

T_AVX2 static inline float avx2_hsum(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}

T_AVX2 static void bwdw_avx2(int O, int I, const float *dout, size_t ldd, const float *in, size_t ldi, size_t ns,
                             float *dW, float *db) {
  size_t nv = ns & ~(size_t)7;
  __m256i m = avx2_tail_mask(ns - nv);
  int o = 0;
  /* 2 outputs x 4 inputs = 8 vector accumulators, one hsum each per call. */
  for (; o + 2 <= O; o += 2) {
    const float *d0 = dout + (size_t)o * ldd, *d1 = d0 + ldd;
    int i = 0;
    for (; i + 4 <= I; i += 4) {
      __m256 a[2][4];
      for (int p = 0; p < 2; p++)
        for (int q = 0; q < 4; q++) a[p][q] = _mm256_setzero_ps();
      const float *x0 = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n += 8) {
        __m256 e0, e1, xs[4];
        /* the first pass over an input row, 8 lines ahead (bwdw_avx512) */
        if (o == 0 && n % 16 == 0)
          for (int q = 0; q < 4; q++) _mm_prefetch((const char *)(x0 + (size_t)q * ldi + n + 128), _MM_HINT_T0);
        if (n < nv) {
          e0 = _mm256_loadu_ps(d0 + n);
          e1 = _mm256_loadu_ps(d1 + n);
          for (int q = 0; q < 4; q++) xs[q] = _mm256_loadu_ps(x0 + (size_t)q * ldi + n);
        } else {
          e0 = _mm256_maskload_ps(d0 + n, m);
          e1 = _mm256_maskload_ps(d1 + n, m);
          for (int q = 0; q < 4; q++) xs[q] = _mm256_maskload_ps(x0 + (size_t)q * ldi + n, m);
        }
        for (int q = 0; q < 4; q++) {
          a[0][q] = _mm256_fmadd_ps(e0, xs[q], a[0][q]);
          a[1][q] = _mm256_fmadd_ps(e1, xs[q], a[1][q]);
        }
      }
      for (int p = 0; p < 2; p++)
        for (int q = 0; q < 4; q++) dW[(size_t)(o + p) * I + i + q] += avx2_hsum(a[p][q]);
    }
    for (; i < I; i++) {
      __m256 a0 = _mm256_setzero_ps(), a1 = a0;
      const float *x = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n += 8) {
        __m256 xv = n < nv ? _mm256_loadu_ps(x + n) : _mm256_maskload_ps(x + n, m);
        __m256 e0 = n < nv ? _mm256_loadu_ps(d0 + n) : _mm256_maskload_ps(d0 + n, m);
        __m256 e1 = n < nv ? _mm256_loadu_ps(d1 + n) : _mm256_maskload_ps(d1 + n, m);
        a0 = _mm256_fmadd_ps(e0, xv, a0);
        a1 = _mm256_fmadd_ps(e1, xv, a1);
      }
      dW[(size_t)o * I + i] += avx2_hsum(a0);
      dW[(size_t)(o + 1) * I + i] += avx2_hsum(a1);
    }
  }
  for (; o < O; o++) {
    const float *d0 = dout + (size_t)o * ldd;
    for (int i = 0; i < I; i++) {
      __m256 a0 = _mm256_setzero_ps();
      const float *x = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n += 8) {
        __m256 xv = n < nv ? _mm256_loadu_ps(x + n) : _mm256_maskload_ps(x + n, m);
        __m256 e0 = n < nv ? _mm256_loadu_ps(d0 + n) : _mm256_maskload_ps(d0 + n, m);
        a0 = _mm256_fmadd_ps(e0, xv, a0);
      }
      dW[(size_t)o * I + i] += avx2_hsum(a0);
    }
  }
  if (db)
    for (o = 0; o < O; o++) {
      const float *d0 = dout + (size_t)o * ldd;
      __m256 a0 = _mm256_setzero_ps();
      for (size_t n = 0; n < ns; n += 8) a0 = _mm256_add_ps(a0, n < nv ? _mm256_loadu_ps(d0 + n) : _mm256_maskload_ps(d0 + n, m));
      db[o] += avx2_hsum(a0);
    }
}

/* ---------------------------------------------------------------- AVX-512 */
#define T_AVX512 __attribute__((target("avx512f,avx512bw,avx512vl")))

T_AVX512 static inline __mmask16 avx512_mask(size_t rem) {
  return rem >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << rem) - 1u);
}

/* Outputs o..o+7 of a layer for samples n..n+31 into 16 accumulators: each
 * lane the bias, then an FMA per input in order i = 0..I-1 (the scalar
 * reference's order).  Shared by the plain layer and the fused density MLP,
 * which must give the same bits. */
T_AVX512 static inline __attribute__((always_inline)) void fwd_8x32_avx512(int I, const float *W, const float *b,
                                                                          const float *in, size_t ldi, int o,
                                                                          size_t n, __m512 a[8][2]) {
  for (int k = 0; k < 8; k++) a[k][0] = a[k][1] = _mm512_set1_ps(b ? b[o + k] : 0.0f);
  const float *w0 = W + (size_t)o * I;
  /* the first block of outputs touches the inputs first: the first layer's
   * features come from the batch-wide encoding, long out of cache, one
   * 128-byte piece of each of I rows far apart, which the hardware's stream
   * prefetch does not follow; fetch the piece two blocks of samples ahead */
  if (o == 0)
    for (int i = 0; i < I; i++) {
      _mm_prefetch((const char *)(in + (size_t)i * ldi + n + 64), _MM_HINT_T0);
      _mm_prefetch((const char *)(in + (size_t)i * ldi + n + 80), _MM_HINT_T0);
    }
  for (int i = 0; i < I; i++) {
    const float *x = in + (size_t)i * ldi + n;
    __m512 x0 = _mm512_loadu_ps(x), x1 = _mm512_loadu_ps(x + 16);
    for (int k = 0; k < 8; k++) {
      __m512 w = _mm512_set1_ps(w0[(size_t)k * I + i]);
      a[k][0] = _mm512_fmadd_ps(w, x0, a[k][0]);
      a[k][1] = _mm512_fmadd_ps(w, x1, a[k][1]);
    }
  }
}

/* The epilogue on 16 sums (m: the lanes of act to read). */
T_AVX512 static inline __m512 epi_avx512(int epi, __m512 v, const float *act, __mmask16 m) {
  if (epi == EPI_RELU) return _mm512_max_ps(v, _mm512_setzero_ps()); /* max(NaN, 0) = 0, max(-0, +0) = +0 */
  if (epi == EPI_MASK)
    return _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(_mm512_maskz_loadu_ps(m, act), _mm512_setzero_ps(), _CMP_GT_OQ), v);
  return v;
}

T_AVX512 static void fwd_avx512(int O, int I, const float *W, const float *b, const float *in, size_t ldi, float *out,
                                size_t ldo, size_t ns, int epi, const float *act, size_t lda) {
#define EPI16(v, o_, n_, m_) epi_avx512(epi, (v), act ? act + (size_t)(o_) * lda + (n_) : NULL, (m_))
  size_t n = 0;
  /* 8 outputs x 32 samples = 16 accumulators; the weight broadcasts fold
   * into the FMA's memory operand, so per 16 FMAs only 2 vector loads. */
  for (; n + 32 <= ns; n += 32) {
    int o = 0;
    for (; o + 8 <= O; o += 8) {
      __m512 a[8][2];
      fwd_8x32_avx512(I, W, b, in, ldi, o, n, a);
      for (int k = 0; k < 8; k++) {
        _mm512_storeu_ps(out + (size_t)(o + k) * ldo + n, EPI16(a[k][0], o + k, n, 0xffff));
        _mm512_storeu_ps(out + (size_t)(o + k) * ldo + n + 16, EPI16(a[k][1], o + k, n + 16, 0xffff));
      }
    }
    for (; o + 2 <= O; o += 2) {
      __m512 a00 = _mm512_set1_ps(b ? b[o] : 0.0f), a01 = a00;
      __m512 a10 = _mm512_set1_ps(b ? b[o + 1] : 0.0f), a11 = a10;
      for (int i = 0; i < I; i++) {
        const float *x = in + (size_t)i * ldi + n;
        __m512 x0 = _mm512_loadu_ps(x), x1 = _mm512_loadu_ps(x + 16);
        __m512 w0 = _mm512_set1_ps(W[(size_t)o * I + i]), w1 = _mm512_set1_ps(W[(size_t)(o + 1) * I + i]);
        a00 = _mm512_fmadd_ps(w0, x0, a00);
        a01 = _mm512_fmadd_ps(w0, x1, a01);
        a10 = _mm512_fmadd_ps(w1, x0, a10);
        a11 = _mm512_fmadd_ps(w1, x1, a11);
      }
      _mm512_storeu_ps(out + (size_t)o * ldo + n, EPI16(a00, o, n, 0xffff));
      _mm512_storeu_ps(out + (size_t)o * ldo + n + 16, EPI16(a01, o, n + 16, 0xffff));
      _mm512_storeu_ps(out + (size_t)(o + 1) * ldo + n, EPI16(a10, o + 1, n, 0xffff));
      _mm512_storeu_ps(out + (size_t)(o + 1) * ldo + n + 16, EPI16(a11, o + 1, n + 16, 0xffff));
    }
    for (; o < O; o++) {
      __m512 a0 = _mm512_set1_ps(b ? b[o] : 0.0f), a1 = a0;
      for (int i = 0; i < I; i++) {
        const float *x = in + (size_t)i * ldi + n;
        __m512 w = _mm512_set1_ps(W[(size_t)o * I + i]);
        a0 = _mm512_fmadd_ps(w, _mm512_loadu_ps(x), a0);
        a1 = _mm512_fmadd_ps(w, _mm512_loadu_ps(x + 16), a1);
      }
      _mm512_storeu_ps(out + (size_t)o * ldo + n, EPI16(a0, o, n, 0xffff));
      _mm512_storeu_ps(out + (size_t)o * ldo + n + 16, EPI16(a1, o, n + 16, 0xffff));
    }
  }
  for (; n < ns; n += 16) {
    __mmask16 m = avx512_mask(ns - n);
    int o = 0;
    for (; o + 4 <= O; o += 4) {
      __m512 a[4];
      for (int k = 0; k < 4; k++) a[k] = _mm512_set1_ps(b ? b[o + k] : 0.0f);
      for (int i = 0; i < I; i++) {
        __m512 x = _mm512_maskz_loadu_ps(m, in + (size_t)i * ldi + n);
        for (int k = 0; k < 4; k++) a[k] = _mm512_fmadd_ps(_mm512_set1_ps(W[(size_t)(o + k) * I + i]), x, a[k]);
      }
      for (int k = 0; k < 4; k++) _mm512_mask_storeu_ps(out + (size_t)(o + k) * ldo + n, m, EPI16(a[k], o + k, n, m));
    }
    for (; o < O; o++) {
      __m512 a = _mm512_set1_ps(b ? b[o] : 0.0f);
      for (int i = 0; i < I; i++)
        a = _mm512_fmadd_ps(_mm512_set1_ps(W[(size_t)o * I + i]), _mm512_maskz_loadu_ps(m, in + (size_t)i * ldi + n), a);
      _mm512_mask_storeu_ps(out + (size_t)o * ldo + n, m, EPI16(a, o, n, m));
    }
  }
#undef EPI16
}

/* A hidden ReLU layer and a one-output head without storing the hidden
 * layer: per 32 samples, 8 hidden rows at a time in 16 accumulators (the
 * 8 x 2 block of fwd_avx512, the same operations), ReLU'd and folded into the
 * head's two accumulators in row order, the head's own operation order in
 * fwd_avx512.  So the result is st_layer_fwd(H, I) -> ReLU -> st_layer_fwd(1,
 * H) at this level, bit for bit, without the hidden layer's 64 rows going
 * to memory and back twice (the pre-pass MLP ran at 34% of the FMA peak). */
T_AVX512 static size_t fwd_relu_dot_avx512(int H, int I, const float *W0, const float *b0, const float *w1, float b1,
                                           const float *in, size_t ldi, float *out, size_t ns) {
  const size_t n32 = ns & ~(size_t)31;
  for (size_t n = 0; n < n32; n += 32) {
    __m512 h0 = _mm512_set1_ps(b1), h1 = h0;
    const __m512 zero = _mm512_setzero_ps();
    for (int o = 0; o < H; o += 8) {
      __m512 a[8][2];
      fwd_8x32_avx512(I, W0, b0, in, ldi, o, n, a);
      for (int k = 0; k < 8; k++) {
        __m512 w = _mm512_set1_ps(w1[o + k]);
        h0 = _mm512_fmadd_ps(w, _mm512_max_ps(a[k][0], zero), h0);
        h1 = _mm512_fmadd_ps(w, _mm512_max_ps(a[k][1], zero), h1);
      }
    }
    _mm512_storeu_ps(out + n, h0);
    _mm512_storeu_ps(out + n + 16, h1);
  }
  return n32;
}

T_AVX512 static void bwdw_avx512(int O, int I, const float *dout, size_t ldd, const float *in, size_t ldi, size_t ns,
                                 float *dW, float *db) {
  int o = 0;
  /* 4 outputs x 4 inputs = 16 accumulators over the samples. */
  for (; o + 4 <= O; o += 4) {
    const float *d0 = dout + (size_t)o * ldd;
    int i = 0;
    for (; i + 4 <= I; i += 4) {
      __m512 a[4][4];
      for (int p = 0; p < 4; p++)
        for (int q = 0; q < 4; q++) a[p][q] = _mm512_setzero_ps();
      const float *x0 = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n += 16) {
        __mmask16 m = avx512_mask(ns - n);
        /* the first pass over an input row reads the activations the
         * forward stored for the whole batch (out of cache by now): 8 lines ahead */
        if (o == 0)
          for (int q = 0; q < 4; q++) _mm_prefetch((const char *)(x0 + (size_t)q * ldi + n + 128), _MM_HINT_T0);
        __m512 e[4], xs[4];
        for (int p = 0; p < 4; p++) e[p] = _mm512_maskz_loadu_ps(m, d0 + (size_t)p * ldd + n);
        for (int q = 0; q < 4; q++) xs[q] = _mm512_maskz_loadu_ps(m, x0 + (size_t)q * ldi + n);
        for (int p = 0; p < 4; p++)
          for (int q = 0; q < 4; q++) a[p][q] = _mm512_fmadd_ps(e[p], xs[q], a[p][q]);
      }
      for (int p = 0; p < 4; p++)
        for (int q = 0; q < 4; q++) dW[(size_t)(o + p) * I + i + q] += _mm512_reduce_add_ps(a[p][q]);
    }
    for (; i < I; i++) {
      __m512 a[4];
      for (int p = 0; p < 4; p++) a[p] = _mm512_setzero_ps();
      const float *x = in + (size_t)i * ldi;
      for (size_t n = 0; n < ns; n += 16) {
        __mmask16 m = avx512_mask(ns - n);
        __m512 xv = _mm512_maskz_loadu_ps(m, x + n);
        for (int p = 0; p < 4; p++) a[p] = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, d0 + (size_t)p * ldd + n), xv, a[p]);
      }
      for (int p = 0; p < 4; p++) dW[(size_t)(o + p) * I + i] += _mm512_reduce_add_ps(a[p]);
    }
  }
  for (; o < O; o++) {
    const float *d0 = dout + (size_t)o * ldd;
    int i = 0;
    for (; i + 4 <= I; i += 4) {
      __m512 a[4];
      for (int q = 0; q < 4; q++) a[q] = _mm512_setzero_ps();
      for (size_t n = 0; n < ns; n += 16) {
        __mmask16 m = avx512_mask(ns - n);
        /* o == 0 here only when the layer has fewer than 4 outputs (the colour
         * head): its first pass over each row, as in the 4 x 4 blocks */
        if (o == 0)
          for (int q = 0; q < 4; q++) _mm_prefetch((const char *)(in + (size_t)(i + q) * ldi + n + 128), _MM_HINT_T0);
        __m512 e = _mm512_maskz_loadu_ps(m, d0 + n);
        for (int q = 0; q < 4; q++) a[q] = _mm512_fmadd_ps(e, _mm512_maskz_loadu_ps(m, in + (size_t)(i + q) * ldi + n), a[q]);
      }
      for (int q = 0; q < 4; q++) dW[(size_t)o * I + i + q] += _mm512_reduce_add_ps(a[q]);
    }
    for (; i < I; i++) {
      __m512 a = _mm512_setzero_ps();
      for (size_t n = 0; n < ns; n += 16) {
        __mmask16 m = avx512_mask(ns - n);
        a = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(m, d0 + n), _mm512_maskz_loadu_ps(m, in + (size_t)i * ldi + n), a);
      }
      dW[(size_t)o * I + i] += _mm512_reduce_add_ps(a);
    }
  }
  if (db)
    for (o = 0; o < O; o++) {
      __m512 a = _mm512_setzero_ps();
      for (size_t n = 0; n < ns; n += 16) a = _mm512_add_ps(a, _mm512_maskz_loadu_ps(avx512_mask(ns - n), dout + (size_t)o * ldd + n));
      db[o] += _mm512_reduce_add_ps(a);
    }
}

/* ---------------------------------------------------------------- activations on rows
 * exp in SIMD: the libm call per sample was a sixth of the forward MLPs'
 * time (the colour sigmoid's three rows, the density's trunc_exp). Range
 * reduction x = k ln2 + r, |r| <= ln2/2, with ln2 split so that k * LN2_HI
 * is exact (LN2_HI has 9 significant bits, |k| <= 150); exp(r) by its
 * Taylor series to r^7 (truncation 0.347^8/8! = 5e-9, under half an ulp);
 * 2^k applied exactly (AVX-512: scalef; AVX2: two normal powers of two, so
 * a subnormal result is rounded once, as scalef rounds it). Both levels run
 * the same operations, so they give the same bits. Within 2 ulp of libm's
 * expf (test_mlp: simd_activations_match_libm); NaN stays NaN, +inf -> inf,
 * -inf -> 0. */
#define EXP_LOG2E 1.44269504088896341f
#define EXP_LN2_HI 0.693359375f
#define EXP_LN2_LO -2.12194440e-4f
#define EXP_LO -104.0f /* exp(-104) = 6.8e-46: rounds to 0 */
#define EXP_HI 88.8f   /* exp(88.8) overflows to inf */
/* exp(r) = 1 + r + r^2/2 + ... + r^7/7!, highest power first for Horner's rule */
static const float exp_taylor[8] = {1.0f / 5040.0f, 1.0f / 720.0f, 1.0f / 120.0f, 1.0f / 24.0f,
                                    1.0f / 6.0f,    0.5f,           1.0f,           1.0f};

T_AVX512 static inline __m512 exp_avx512(__m512 x) {
  __m512 xc = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(EXP_LO)), _mm512_set1_ps(EXP_HI));
  __m512 k = _mm512_roundscale_ps(_mm512_mul_ps(xc, _mm512_set1_ps(EXP_LOG2E)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(k, _mm512_set1_ps(EXP_LN2_HI), xc);
  r = _mm512_fnmadd_ps(k, _mm512_set1_ps(EXP_LN2_LO), r);
  __m512 p = _mm512_set1_ps(exp_taylor[0]);
  for (int j = 1; j < 8; j++) p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(exp_taylor[j]));
  __m512 y = _mm512_scalef_ps(p, k);
  return _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask(x, x, _CMP_UNORD_Q), x);
}

T_AVX2 static inline __m256 exp_avx2(__m256 x) {
  __m256 xc = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(EXP_LO)), _mm256_set1_ps(EXP_HI));
  __m256 k = _mm256_round_ps(_mm256_mul_ps(xc, _mm256_set1_ps(EXP_LOG2E)), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(k, _mm256_set1_ps(EXP_LN2_HI), xc);
  r = _mm256_fnmadd_ps(k, _mm256_set1_ps(EXP_LN2_LO), r);
  __m256 p = _mm256_set1_ps(exp_taylor[0]);
  for (int j = 1; j < 8; j++) p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(exp_taylor[j]));
  /* k in [-150, 128]: k1 = floor(k/2), k2 = k - k1 in [-75, 64], each 2^ki normal */
  __m256i ki = _mm256_cvtps_epi32(k), k1 = _mm256_srai_epi32(ki, 1), k2 = _mm256_sub_epi32(ki, k1);
  const __m256i bias = _mm256_set1_epi32(127);
  __m256 f1 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k1, bias), 23));
  __m256 f2 = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(k2, bias), 23));
  __m256 y = _mm256_mul_ps(_mm256_mul_ps(p, f1), f2);
  return _mm256_blendv_ps(y, x, _mm256_cmp_ps(x, x, _CMP_UNORD_Q));
}

/* sigmoid as st_sigmoidf: exp of -|x| only; the division is IEEE's */
T_AVX512 static inline __m512 sigmoid_avx512(__m512 x) {
  __m512 ax = _mm512_abs_ps(x), e = exp_avx512(_mm512_sub_ps(_mm512_setzero_ps(), ax));
  __m512 num = _mm512_mask_mov_ps(e, _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_GE_OQ), _mm512_set1_ps(1.0f));
  return _mm512_div_ps(num, _mm512_add_ps(_mm512_set1_ps(1.0f), e));
}

T_AVX2 static inline __m256 sigmoid_avx2(__m256 x) {
  __m256 ax = _mm256_andnot_ps(_mm256_set1_ps(-0.0f), x), e = exp_avx2(_mm256_sub_ps(_mm256_setzero_ps(), ax));
  __m256 num = _mm256_blendv_ps(e, _mm256_set1_ps(1.0f), _mm256_cmp_ps(x, _mm256_setzero_ps(), _CMP_GE_OQ));
  return _mm256_div_ps(num, _mm256_add_ps(_mm256_set1_ps(1.0f), e));
}

/* exp(clamp(x, +-ST_TRUNC_EXP_MAX)); max(NaN, -15) = -15 as fmaxf gives.
 * At the bounds the correctly rounded exp(+-15) (libm's values too), so a
 * saturated density is the same number at every level. */
#define TRUNC_EXP_AT_MAX 0x1.8f0ccap+21f /* exp(15) = 3269017.37 */
#define TRUNC_EXP_AT_MIN 0x1.4875cap-22f /* exp(-15) = 3.0590232e-7 */
T_AVX512 static inline __m512 trunc_exp_avx512(__m512 x) {
  const __m512 hi = _mm512_set1_ps(ST_TRUNC_EXP_MAX), lo = _mm512_set1_ps(-ST_TRUNC_EXP_MAX);
  __m512 xc = _mm512_min_ps(_mm512_max_ps(x, lo), hi), y = exp_avx512(xc);
  y = _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask(xc, hi, _CMP_EQ_OQ), _mm512_set1_ps(TRUNC_EXP_AT_MAX));
  return _mm512_mask_mov_ps(y, _mm512_cmp_ps_mask(xc, lo, _CMP_EQ_OQ), _mm512_set1_ps(TRUNC_EXP_AT_MIN));
}

T_AVX2 static inline __m256 trunc_exp_avx2(__m256 x) {
  const __m256 hi = _mm256_set1_ps(ST_TRUNC_EXP_MAX), lo = _mm256_set1_ps(-ST_TRUNC_EXP_MAX);
  __m256 xc = _mm256_min_ps(_mm256_max_ps(x, lo), hi), y = exp_avx2(xc);
  y = _mm256_blendv_ps(y, _mm256_set1_ps(TRUNC_EXP_AT_MAX), _mm256_cmp_ps(xc, hi, _CMP_EQ_OQ));
  return _mm256_blendv_ps(y, _mm256_set1_ps(TRUNC_EXP_AT_MIN), _mm256_cmp_ps(xc, lo, _CMP_EQ_OQ));
}

/* d * (|x| > max ? 0 : exp(x)); NaN stays NaN */
T_AVX512 static inline __m512 trunc_exp_grad_avx512(__m512 x, __m512 d) {
  __mmask16 out = _mm512_cmp_ps_mask(_mm512_abs_ps(x), _mm512_set1_ps(ST_TRUNC_EXP_MAX), _CMP_GT_OQ);
  return _mm512_mul_ps(d, _mm512_maskz_mov_ps((__mmask16)~out, exp_avx512(x)));
}

T_AVX2 static inline __m256 trunc_exp_grad_avx2(__m256 x, __m256 d) {
  __m256 out = _mm256_cmp_ps(_mm256_andnot_ps(_mm256_set1_ps(-0.0f), x), _mm256_set1_ps(ST_TRUNC_EXP_MAX), _CMP_GT_OQ);
  return _mm256_mul_ps(d, _mm256_andnot_ps(out, exp_avx2(x)));
}

enum { ACT_SIGMOID, ACT_TRUNC_EXP, ACT_TRUNC_EXP_GRAD };

T_AVX512 static void act_avx512(int act, const float *x, const float *d, float *y, size_t n) {
  for (size_t k = 0; k < n; k += 16) {
    __mmask16 m = avx512_mask(n - k);
    __m512 v = _mm512_maskz_loadu_ps(m, x + k), r;
    if (act == ACT_SIGMOID) r = sigmoid_avx512(v);
    else if (act == ACT_TRUNC_EXP) r = trunc_exp_avx512(v);
    else r = d ? trunc_exp_grad_avx512(v, _mm512_maskz_loadu_ps(m, d + k)) : _mm512_setzero_ps();
    _mm512_mask_storeu_ps(y + k, m, r);
  }
}

T_AVX2 static void act_avx2(int act, const float *x, const float *d, float *y, size_t n) {
  for (size_t k = 0; k < n; k += 8) {
    __m256i m = avx2_tail_mask(n - k > 8 ? 8 : n - k);
    __m256 v = _mm256_maskload_ps(x + k, m), r;
    if (act == ACT_SIGMOID) r = sigmoid_avx2(v);
    else if (act == ACT_TRUNC_EXP) r = trunc_exp_avx2(v);
    else r = d ? trunc_exp_grad_avx2(v, _mm256_maskload_ps(d + k, m)) : _mm256_setzero_ps();
    _mm256_maskstore_ps(y + k, m, r);
  }
}
#endif /* ST_X86 */

/* ---------------------------------------------------------------- dispatch */

st_simd_level st_mlp_effective_level(st_simd_level want) {
  st_simd_level hw = st_cpu_simd_hw();
  return want < hw ? want : hw;
}

static void fwd_dispatch(st_simd_level level, int O, int I, const float *W, const float *b, const float *in,
                         size_t ldi, float *out, size_t ldo, size_t ns, int epi, const float *act, size_t lda) {
  if (ns == 0) return;
#ifdef ST_X86
  level = st_mlp_effective_level(level);
  if (level == ST_SIMD_AVX512) return fwd_avx512(O, I, W, b, in, ldi, out, ldo, ns, epi, act, lda);
  if (level == ST_SIMD_AVX2) return fwd_avx2(O, I, W, b, in, ldi, out, ldo, ns, epi, act, lda);
#else
  (void)level;
#endif
  fwd_scalar(O, I, W, b, in, ldi, out, ldo, ns, epi, act, lda);
}

void st_layer_fwd(st_simd_level level, int O, int I, const float *W, const float *b, const float *in, size_t ldi,
                  float *out, size_t ldo, size_t ns) {
  fwd_dispatch(level, O, I, W, b, in, ldi, out, ldo, ns, EPI_NONE, NULL, 0);
}

void st_layer_fwd_relu(st_simd_level level, int O, int I, const float *W, const float *b, const float *in,
                       size_t ldi, float *out, size_t ldo, size_t ns) {
  fwd_dispatch(level, O, I, W, b, in, ldi, out, ldo, ns, EPI_RELU, NULL, 0);
}

void st_layer_fwd_mask(st_simd_level level, int O, int I, const float *W, const float *b, const float *in,
                       size_t ldi, const float *act, size_t lda, float *out, size_t ldo, size_t ns) {
  fwd_dispatch(level, O, I, W, b, in, ldi, out, ldo, ns, EPI_MASK, act, lda);
}

size_t st_layer_fwd_relu_dot(st_simd_level level, int H, int I, const float *W0, const float *b0, const float *w1,
                             float b1, const float *in, size_t ldi, float *out, size_t ns) {
#ifdef ST_X86
  if (st_mlp_effective_level(level) == ST_SIMD_AVX512 && H % 8 == 0)
    return fwd_relu_dot_avx512(H, I, W0, b0, w1, b1, in, ldi, out, ns);
#else
  (void)level, (void)H, (void)I, (void)W0, (void)b0, (void)w1, (void)b1, (void)in, (void)ldi, (void)out, (void)ns;
#endif
  return 0;
}

static void act_dispatch(st_simd_level level, int act, const float *x, const float *d, float *y, size_t n) {
  if (n == 0) return;
#ifdef ST_X86
  level = st_mlp_effective_level(level);
  if (level == ST_SIMD_AVX512) return act_avx512(act, x, d, y, n);
  if (level == ST_SIMD_AVX2) return act_avx2(act, x, d, y, n);
#else
  (void)level;
#endif
  if (act == ACT_SIGMOID)
    for (size_t k = 0; k < n; k++) y[k] = st_sigmoidf(x[k]);
  else if (act == ACT_TRUNC_EXP)
    for (size_t k = 0; k < n; k++) y[k] = st_trunc_expf(x[k]);
  else
    for (size_t k = 0; k < n; k++) y[k] = d ? d[k] * st_trunc_exp_gradf(x[k]) : 0.0f;
}

void st_sigmoid_row(st_simd_level level, const float *x, float *y, size_t n) {
  act_dispatch(level, ACT_SIGMOID, x, NULL, y, n);
}

void st_trunc_exp_row(st_simd_level level, const float *x, float *y, size_t n) {
  act_dispatch(level, ACT_TRUNC_EXP, x, NULL, y, n);
}

void st_trunc_exp_grad_row(st_simd_level level, const float *x, const float *d, float *y, size_t n) {
  act_dispatch(level, ACT_TRUNC_EXP_GRAD, x, d, y, n);
}

void st_layer_bwd_w(st_simd_level level, int O, int I, const float *dout, size_t ldd, const float *in, size_t ldi,
                    size_t ns, float *dW, float *db) {
  if (ns == 0) return;
#ifdef ST_X86
  level = st_mlp_effective_level(level);
  if (level == ST_SIMD_AVX512) return bwdw_avx512(O, I, dout, ldd, in, ldi, ns, dW, db);
  if (level == ST_SIMD_AVX2) return bwdw_avx2(O, I, dout, ldd, in, ldi, ns, dW, db);
#else
  (void)level;
#endif
  bwdw_scalar(O, I, dout, ldd, in, ldi, ns, dW, db);
}

void st_transpose(int O, int I, const float *W, float *Wt) {
  for (int o = 0; o < O; o++)
    for (int i = 0; i < I; i++) Wt[(size_t)i * O + o] = W[(size_t)o * I + i];
}

/* ---------------------------------------------------------------- double reference */

void st_layer_fwd_f64(int O, int I, const double *W, const double *b, const double *in, size_t ldi, double *out,
                      size_t ldo, size_t ns) {
  for (int o = 0; o < O; o++)
    for (size_t n = 0; n < ns; n++) {
      double s = b ? b[o] : 0.0;
      for (int i = 0; i < I; i++) s += W[(size_t)o * I + i] * in[(size_t)i * ldi + n];
      out[(size_t)o * ldo + n] = s;
    }
}

void st_layer_bwd_f64(int O, int I, const double *W, const double *dout, size_t ldd, const double *in, size_t ldi,
                      size_t ns, double *dW, double *db, double *din) {
  for (int o = 0; o < O; o++)
    for (size_t n = 0; n < ns; n++) {
      double d = dout[(size_t)o * ldd + n];
      for (int i = 0; i < I; i++) dW[(size_t)o * I + i] += d * in[(size_t)i * ldi + n];
      if (db) db[o] += d;
    }
  if (din)
    for (int i = 0; i < I; i++)
      for (size_t n = 0; n < ns; n++) {
        double s = 0.0;
        for (int o = 0; o < O; o++) s += W[(size_t)o * I + i] * dout[(size_t)o * ldd + n];
        din[(size_t)i * ldi + n] = s;
      }
}
