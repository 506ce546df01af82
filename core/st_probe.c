/* Machine-limit probes (core/st_probe.h). */
#include "core/st_probe.h"

#include <time.h>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

uint64_t st_probe_stream_state(uint64_t seed, int k) {
  /* splitmix64 of seed + k: distinct, never-zero xorshift states */
  uint64_t z = seed + 0x9e3779b97f4a7c15ull * (uint64_t)(k + 1);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  z ^= z >> 31;
  return z ? z : 1;
}

uint64_t st_probe_next_row(uint64_t *s, size_t nrows) {
  uint64_t x = *s;
  x ^= x >> 12, x ^= x << 25, x ^= x >> 27;
  *s = x;
  /* a power-of-two mask: a 64-bit division here would cost more than the load */
  return ((x * 0x2545f4914f6cdd1dull) >> 11) & (uint64_t)(nrows - 1);
}

#if defined(__x86_64__)
__attribute__((target("avx512f"))) static double fma_avx512(double secs) {
  __m512 a[16], x = _mm512_set1_ps(0.999999f), y = _mm512_set1_ps(1e-7f);
  for (int k = 0; k < 16; k++) a[k] = _mm512_set1_ps((float)k);
  long iters = 0;
  double t0 = now_s(), t;
  do {
    for (int r = 0; r < 1000; r++)
#pragma GCC unroll 16
      for (int k = 0; k < 16; k++) a[k] = _mm512_fmadd_ps(a[k], x, y);
    iters += 1000;
  } while ((t = now_s()) - t0 < secs);
  __m512 s = a[0];
  for (int k = 1; k < 16; k++) s = _mm512_add_ps(s, a[k]);
  volatile float sink = _mm512_reduce_add_ps(s);
  (void)sink;
  return (double)iters * 16.0 * 16 * 2 / (t - t0) * 1e-9;
}
__attribute__((target("avx2,fma"))) static double fma_avx2(double secs) {
  __m256 a[12], x = _mm256_set1_ps(0.999999f), y = _mm256_set1_ps(1e-7f);
  for (int k = 0; k < 12; k++) a[k] = _mm256_set1_ps((float)k);
  long iters = 0;
  double t0 = now_s(), t;
  do {
    for (int r = 0; r < 1000; r++)
#pragma GCC unroll 12
      for (int k = 0; k < 12; k++) a[k] = _mm256_fmadd_ps(a[k], x, y);
    iters += 1000;
  } while ((t = now_s()) - t0 < secs);
  float out[8];
  __m256 s = a[0];
  for (int k = 1; k < 12; k++) s = _mm256_add_ps(s, a[k]);
  _mm256_storeu_ps(out, s);
  volatile float sink = out[0];
  (void)sink;
  return (double)iters * 12.0 * 8 * 2 / (t - t0) * 1e-9;
}
#endif

static double fma_scalar(double secs) {
  float a[8], x = 0.999999f, y = 1e-7f;
  for (int k = 0; k < 8; k++) a[k] = (float)k;
  long iters = 0;
  double t0 = now_s(), t;
  do {
    for (int r = 0; r < 1000; r++)
      for (int k = 0; k < 8; k++) a[k] = a[k] * x + y;
    iters += 1000;
  } while ((t = now_s()) - t0 < secs);
  volatile float sink = a[0] + a[7];
  (void)sink;
  return (double)iters * 8.0 * 2 / (t - t0) * 1e-9;
}

double st_probe_fma_gflops(st_simd_level level, double secs) {
#if defined(__x86_64__)
  if (level >= ST_SIMD_AVX512) return fma_avx512(secs);
  if (level >= ST_SIMD_AVX2) return fma_avx2(secs);
#endif
  return fma_scalar(secs);
}

double st_probe_gather(const float *table, size_t nrows, size_t nloads, uint64_t seed, double *checksum) {
  uint64_t st[ST_PROBE_STREAMS];
  double acc[ST_PROBE_STREAMS];
  for (int k = 0; k < ST_PROBE_STREAMS; k++) st[k] = st_probe_stream_state(seed, k), acc[k] = 0;
  double t0 = now_s();
  size_t i = 0;
  /* 16 loads per round, one per stream: independent addresses in flight */
  for (; i + ST_PROBE_STREAMS <= nloads; i += ST_PROBE_STREAMS)
    for (int k = 0; k < ST_PROBE_STREAMS; k++) {
      const float *r = table + 2 * st_probe_next_row(&st[k], nrows);
      acc[k] += (double)r[0] + (double)r[1];
    }
  for (int k = 0; i < nloads; i++, k++) {
    const float *r = table + 2 * st_probe_next_row(&st[k], nrows);
    acc[k] += (double)r[0] + (double)r[1];
  }
  double t = now_s() - t0, sum = 0;
  for (int k = 0; k < ST_PROBE_STREAMS; k++) sum += acc[k];
  if (checksum) *checksum = sum;
  return t > 0 ? (double)nloads / t : 0.0;
}

double st_probe_scatter(float *table, size_t nrows, size_t nupdates, uint64_t seed) {
  uint64_t st[ST_PROBE_STREAMS];
  for (int k = 0; k < ST_PROBE_STREAMS; k++) st[k] = st_probe_stream_state(seed, k);
  double t0 = now_s();
  size_t i = 0;
  for (; i + ST_PROBE_STREAMS <= nupdates; i += ST_PROBE_STREAMS)
    for (int k = 0; k < ST_PROBE_STREAMS; k++) {
      float *r = table + 2 * st_probe_next_row(&st[k], nrows);
      r[0] += 1.0f, r[1] += 1.0f;
    }
  for (int k = 0; i < nupdates; i++, k++) {
    float *r = table + 2 * st_probe_next_row(&st[k], nrows);
    r[0] += 1.0f, r[1] += 1.0f;
  }
  double t = now_s() - t0;
  return t > 0 ? (double)nupdates / t : 0.0;
}

double st_probe_stream(float *p, float *g, float *m, float *v, size_t n, int reps) {
  double t0 = now_s();
  for (int r = 0; r < reps; r++)
    for (size_t i = 0; i < n; i++) {
      /* Adam's traffic with cheap arithmetic: the bound is the memory */
      float gi = g[i];
      float mi = 0.9f * m[i] + 0.1f * gi, vi = 0.99f * v[i] + 0.01f * gi * gi;
      m[i] = mi, v[i] = vi, p[i] -= 1e-3f * mi / (vi + 1.0f), g[i] = 0.0f;
    }
  double t = now_s() - t0;
  return t > 0 ? 32.0 * (double)n * reps / t : 0.0;
}
