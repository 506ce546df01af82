/* Deterministic random numbers (PCG32).  Every stochastic step takes an
 * explicit st_rng so results depend only on the seed and the thread count;
 * no hidden global generator. */
#ifndef ST_RNG_H
#define ST_RNG_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct { uint64_t state, inc; } st_rng;

static inline uint32_t st_rng_u32(st_rng *r) {
  uint64_t old = r->state;
  r->state = old * 6364136223846793005ULL + r->inc;
  uint32_t xs = (uint32_t)(((old >> 18u) ^ old) >> 27u);
  uint32_t rot = (uint32_t)(old >> 59u);
  return (xs >> rot) | (xs << ((-rot) & 31));
}
static inline void st_rng_seed(st_rng *r, uint64_t seed, uint64_t stream) {
  r->state = 0;
  r->inc = (stream << 1u) | 1u;
  st_rng_u32(r);
  r->state += seed;
  st_rng_u32(r);
}
/* Uniform in [0,1). */
static inline float st_rng_f32(st_rng *r) { return (float)(st_rng_u32(r) >> 8) * (1.0f / 16777216.0f); }
static inline double st_rng_f64(st_rng *r) {
  uint64_t hi = st_rng_u32(r), lo = st_rng_u32(r);
  return (double)(((hi << 32) | lo) >> 11) * (1.0 / 9007199254740992.0);
}
/* Uniform integer in [0, n). */
static inline uint32_t st_rng_below(st_rng *r, uint32_t n) { return (uint32_t)(((uint64_t)st_rng_u32(r) * n) >> 32); }
/* Standard normal (Box-Muller). */
double st_rng_normal(st_rng *r);

#ifdef __cplusplus
}
#endif
#endif
