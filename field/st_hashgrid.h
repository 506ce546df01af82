/* Multiresolution hash encoding (instant-ngp, Mueller et al. 2022).
 *
 * Level l has resolution N_l = floor(base * b^l), b = exp((ln max - ln base)/(L-1)),
 * i.e. (N_l + 1)^3 grid vertices over [0,1]^3.  A level whose vertices fit in
 * the table size T is indexed densely (x + (N+1)(y + (N+1) z)) and has exactly
 * (N_l+1)^3 rows; otherwise it has T rows addressed by the spatial hash
 * (x * 1 ^ y * 2654435761 ^ z * 805459861) mod T.  A row holds F features.
 * The encoding of a point is the trilinear interpolation of its cell's 8
 * corner rows, level by level: enc[(l * F + f) * ld + n]. */
#ifndef ST_HASHGRID_H
#define ST_HASHGRID_H

#include <stddef.h>
#include <stdint.h>

#include "core/st_cpu.h"

#ifdef __cplusplus
extern "C" {
#endif

#define ST_HG_MAX_LEVELS 32
#define ST_HG_MAX_FEATURES 8

typedef struct {
  int n_levels, n_features, log2_table_size;
  uint32_t res[ST_HG_MAX_LEVELS];      /* N_l */
  int dense[ST_HG_MAX_LEVELS];         /* 1: direct indexing */
  uint32_t rows[ST_HG_MAX_LEVELS];     /* rows in level l */
  size_t row_offset[ST_HG_MAX_LEVELS + 1]; /* first row of level l; [L] = total rows */
  /* Coarse-to-fine (st_hashgrid_coarse_to_fine): level l's features are
   * scaled by level_weight[l] in the encoding and its gradients by the same
   * weight; a level at weight 0 is not read or written at all.  1 after
   * init, and always 1 outside training. */
  float level_weight[ST_HG_MAX_LEVELS];
} st_hashgrid;

/* Validates the sizes (levels 1..32, features 1..8, log2 T 4..28, 1 <= base <= max). */
int st_hashgrid_init(st_hashgrid *g, int n_levels, int n_features, int log2_table_size, int base_res, int max_res);
static inline size_t st_hashgrid_num_params(const st_hashgrid *g) {
  return g->row_offset[g->n_levels] * (size_t)g->n_features;
}

/* Level weights of a coarse-to-fine schedule (Neuralangelo, Li et al. 2023;
 * BARF's windowed positional encoding for poses): with `a = start + (L -
 * start) * progress` levels "on", level l gets clamp(a - l, 0, 1), so the
 * next level fades in linearly.  progress is clamped to [0, 1]; at 1 (and
 * with start >= L) every weight is 1.  Writes g->level_weight. */
void st_hashgrid_coarse_to_fine(st_hashgrid *g, double start_levels, double progress);

/* Corner rows (global row index) and trilinear weights of point p at level l.
 * Coordinates are clamped to [0,1]. */
void st_hashgrid_corners(const st_hashgrid *g, int level, float x, float y, float z, uint32_t row[8], float w[8]);
void st_hashgrid_corners_f64(const st_hashgrid *g, int level, double x, double y, double z, uint32_t row[8],
                             double w[8]);

/* Encodes samples [n0, n1) (features times level_weight; a level at weight 0
 * gives zeros without touching the table): the scalar reference, software
 * prefetch in blocks of 32 samples. */
void st_hashgrid_encode(const st_hashgrid *g, const float *table, const float *x, const float *y, const float *z,
                        size_t n0, size_t n1, float *enc, size_t ld);

/* The same with an explicit SIMD level, bitwise equal to the reference:
 * with F = 2, ST_SIMD_AVX512 / ST_SIMD_AVX2 compute the corners 16 / 8
 * samples at a time and keep the scalar loads and sums (1.6x the
 * reference's rate on AMD Zen 5, test_hashgrid prints it); anything else is
 * the reference. */
void st_hashgrid_encode_level(st_simd_level level, const st_hashgrid *g, const float *table, const float *x,
                              const float *y, const float *z, size_t n0, size_t n1, float *enc, size_t ld);

/* The AVX-512 variant with 64-bit gathers of the rows (F = 2; FMA, so it
 * differs from the reference by rounding).  Not used in production: no
 * faster than the loads it replaces on the CPUs measured (test_hashgrid
 * times it).  Returns 0 and writes nothing where it cannot run. */
int st_hashgrid_encode_gather(const st_hashgrid *g, const float *table, const float *x, const float *y,
                              const float *z, size_t n0, size_t n1, float *enc, size_t ld);

/* Accumulates grad[row][f] += level_weight * w * d_enc (nothing at weight
 * 0) for every sample, for ONE level, in
 * sample order (so the result does not depend on threading).  Rows seen for
 * the first time (touched[row] == 0) are marked and appended to list, whose
 * length *count grows; list has room for the level's rows.  With list NULL
 * rows are only flagged (for levels where most rows get touched anyway and
 * the caller scans the flags). */
void st_hashgrid_backward_level(const st_hashgrid *g, int level, const float *x, const float *y, const float *z,
                                size_t n, const float *d_enc, size_t ld, float *grad, uint8_t *touched,
                                uint32_t *list, size_t *count);

/* The same with an explicit SIMD level: with F = 2, ST_SIMD_AVX512 /
 * ST_SIMD_AVX2 compute the corners 16 / 8 samples at a time (2.5x the
 * reference's rate on AMD Zen 5); results bitwise equal to the above. */
void st_hashgrid_backward_level_at(st_simd_level simd, const st_hashgrid *g, int level, const float *x, const float *y,
                                   const float *z, size_t n, const float *d_enc, size_t ld, float *grad,
                                   uint8_t *touched, uint32_t *list, size_t *count);

#ifdef __cplusplus
}
#endif
#endif
