/* Machine-limit probes for the roofline (scripts/bench_roofline,
 * docs/benchmarks.md "Roofline"): what one thread of this CPU can do at
 * best, measured rather than taken from a data sheet, so the fraction the
 * field's kernels reach is against this machine (the CPU changes between
 * runs).
 *
 * Each probe runs on the calling thread; run one per thread inside an
 * OpenMP parallel region to measure the whole socket (shared caches and
 * memory bandwidth then show).  Every probe returns its rate and computes a
 * checksum of what it touched, so the compiler cannot drop the work and a
 * test can recompute it. */
#ifndef ST_PROBE_H
#define ST_PROBE_H

#include <stddef.h>
#include <stdint.h>

#include "core/st_cpu.h"

#ifdef __cplusplus
extern "C" {
#endif

/* FMA peak of one thread: 16 (AVX-512) or 12 (AVX2) independent FMA chains
 * on registers for about `secs` seconds; GFLOP/s (an FMA counts 2).  The
 * scalar level measures 8 independent scalar chains. */
double st_probe_fma_gflops(st_simd_level level, double secs);

/* Random 8-byte reads (two floats, the hash grid's row with 2 features) from
 * `table` (nrows rows of 2 floats, nrows a power of two, as the hash grid's
 * tables are): nloads loads at rows drawn by a
 * xorshift64* stream from `seed`, 16 independent streams in flight so that
 * the loads overlap as the encoder's do.  Returns loads per second; the sum
 * of every loaded float goes to *checksum (in a fixed order: stream k adds
 * its loads in order, streams added 0..15). */
double st_probe_gather(const float *table, size_t nrows, size_t nloads, uint64_t seed, double *checksum);

/* The same rows, read-modify-write (+= 1 on both floats of each row), the
 * hash grid's backward scatter.  Returns updates per second. */
double st_probe_scatter(float *table, size_t nrows, size_t nupdates, uint64_t seed);

/* Streaming bandwidth as Adam moves it: reads p, g, m, v and writes p, m, v
 * and g = 0 over n floats, `reps` times.  Returns bytes moved per second
 * (32 bytes a float per pass). */
double st_probe_stream(float *p, float *g, float *m, float *v, size_t n, int reps);

/* The row sequence both probes use (exposed for the test): load i belongs to
 * stream i mod 16; stream k starts from st_probe_stream_state(seed, k) and
 * draws its rows in turn with st_probe_next_row (xorshift64*, masked to
 * nrows, a power of two). */
#define ST_PROBE_STREAMS 16
uint64_t st_probe_stream_state(uint64_t seed, int k);
uint64_t st_probe_next_row(uint64_t *state, size_t nrows);

#ifdef __cplusplus
}
#endif
#endif
