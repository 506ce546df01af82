/* The roofline probes touch exactly the rows they say (checksums against a
 * scalar recomputation of the same row sequence) and report finite rates. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_probe.h"
#include "tests/st_test.h"

enum { NROWS = 1024, NLOADS = 1000 }; /* 1000 = 62 rounds of 16 + a tail of 8 */

ST_TEST(gather_checksum_matches_the_row_sequence) {
  float *t = malloc(2 * NROWS * sizeof *t);
  for (int r = 0; r < NROWS; r++) t[2 * r] = (float)r, t[2 * r + 1] = 0.5f;
  double sum = -1;
  double rate = st_probe_gather(t, NROWS, NLOADS, 42, &sum);
  double acc[ST_PROBE_STREAMS] = {0}, ref = 0;
  uint64_t st[ST_PROBE_STREAMS];
  for (int k = 0; k < ST_PROBE_STREAMS; k++) st[k] = st_probe_stream_state(42, k);
  for (int i = 0; i < NLOADS; i++) {
    uint64_t row = st_probe_next_row(&st[i % ST_PROBE_STREAMS], NROWS);
    CHECK(row < NROWS);
    acc[i % ST_PROBE_STREAMS] += (double)row + 0.5;
  }
  for (int k = 0; k < ST_PROBE_STREAMS; k++) ref += acc[k];
  CHECK_MSG(sum == ref, "checksum %.17g, recomputed %.17g", sum, ref);
  CHECK(isfinite(rate) && rate > 0);
  /* another seed reads other rows */
  double sum2 = 0;
  st_probe_gather(t, NROWS, NLOADS, 43, &sum2);
  CHECK(sum2 != sum);
  free(t);
}

ST_TEST(scatter_updates_each_drawn_row) {
  float *t = calloc(2 * NROWS, sizeof *t);
  int *cnt = calloc(NROWS, sizeof *cnt);
  double rate = st_probe_scatter(t, NROWS, NLOADS, 7);
  uint64_t st[ST_PROBE_STREAMS];
  for (int k = 0; k < ST_PROBE_STREAMS; k++) st[k] = st_probe_stream_state(7, k);
  for (int i = 0; i < NLOADS; i++) cnt[st_probe_next_row(&st[i % ST_PROBE_STREAMS], NROWS)]++;
  int bad = 0, distinct = 0;
  for (int r = 0; r < NROWS; r++) {
    bad += t[2 * r] != (float)cnt[r] || t[2 * r + 1] != (float)cnt[r];
    distinct += cnt[r] > 0;
  }
  CHECK_MSG(bad == 0, "%d rows differ from their update count", bad);
  CHECK_MSG(distinct > 500, "only %d distinct rows of %d draws", distinct, NLOADS); /* ~ 1024 (1 - e^{-1000/1024}) = 640 */
  CHECK(isfinite(rate) && rate > 0);
  free(t);
  free(cnt);
}

ST_TEST(stream_does_adams_traffic) {
  enum { N = 4096 };
  float *p = malloc(4 * N * sizeof *p), *g = p + N, *m = g + N, *v = m + N;
  for (int i = 0; i < N; i++) p[i] = 1, g[i] = 2, m[i] = 0, v[i] = 0;
  double bw = st_probe_stream(p, g, m, v, N, 2);
  /* pass 1: m = 0.2, v = 0.04, g = 0; pass 2: m = 0.18, v = 0.0396 */
  CHECK_NEAR(m[17], 0.18, 1e-6);
  CHECK_NEAR(v[17], 0.0396, 1e-7);
  CHECK(g[N - 1] == 0.0f);
  CHECK_NEAR(p[0], 1.0 - 1e-3 * 0.2 / 1.04 - 1e-3 * 0.18 / 1.0396, 1e-6);
  CHECK(isfinite(bw) && bw > 0);
  free(p);
}

ST_TEST(fma_peak_is_finite_on_every_level) {
  for (int l = 0; l <= (int)st_cpu_simd_hw(); l++) {
    double gf = st_probe_fma_gflops((st_simd_level)l, 0.01);
    CHECK_MSG(isfinite(gf) && gf > 0.1, "%s: %g GFLOP/s", st_simd_name((st_simd_level)l), gf);
  }
}
