/* IEEE 754 binary16 <-> binary32, scalar and bit-exact with the x86 F16C
 * instructions (VCVTPS2PH with round-to-nearest-even, VCVTPH2PS):
 *  - float -> half rounds to nearest, ties to even, including into and out of
 *    the subnormal range; overflow gives +-inf; NaN stays NaN with the quiet
 *    bit set and the top 9 payload bits kept (what F16C does).
 *  - half -> float is exact; a signalling NaN comes back quiet, as F16C does.
 * Vectorised loops live with their users (colmap_ext/st_pixels.c) and are
 * tested against these. */
#ifndef ST_HALF_H
#define ST_HALF_H

#include <stdint.h>
#include <string.h>

static inline uint32_t st_f32_bits(float f) {
  uint32_t u;
  memcpy(&u, &f, sizeof u);
  return u;
}

static inline float st_bits_f32(uint32_t u) {
  float f;
  memcpy(&f, &u, sizeof f);
  return f;
}

static inline uint16_t st_f32_to_f16(float f) {
  uint32_t x = st_f32_bits(f);
  uint32_t sign = (x >> 16) & 0x8000u;
  uint32_t a = x & 0x7FFFFFFFu;
  if (a >= 0x7F800000u) { /* inf or NaN */
    if (a == 0x7F800000u) return (uint16_t)(sign | 0x7C00u);
    return (uint16_t)(sign | 0x7E00u | ((a >> 13) & 0x3FFu));
  }
  if (a >= 0x477FF000u) return (uint16_t)(sign | 0x7C00u); /* >= 65520 rounds to inf */
  if (a >= 0x38800000u) {                                  /* normal half (>= 2^-14) */
    /* Rebias the exponent (127 -> 15) and round the 13 dropped bits to
     * nearest-even; a mantissa carry correctly bumps the exponent. */
    uint32_t h = (a - 0x38000000u) >> 13;
    uint32_t rem = a & 0x1FFFu;
    h += (rem > 0x1000u) || (rem == 0x1000u && (h & 1u));
    return (uint16_t)(sign | h);
  }
  if (a < 0x33000000u) return (uint16_t)sign; /* < 2^-25: rounds to zero (2^-25 itself ties to even 0) */
  /* Subnormal half: value = m * 2^-24.  Shift the full 24-bit significand so
   * that the result is in units of 2^-24, rounding to nearest-even. */
  uint32_t e = a >> 23;                       /* 102..112 */
  uint32_t m = (a & 0x7FFFFFu) | 0x800000u;   /* 24-bit significand */
  uint32_t shift = 126u - e;                  /* 14..24 */
  uint32_t h = m >> shift;
  uint32_t rem = m & ((1u << shift) - 1u);
  uint32_t half = 1u << (shift - 1u);
  h += (rem > half) || (rem == half && (h & 1u));
  return (uint16_t)(sign | h);
}

static inline float st_f16_to_f32(uint16_t h) {
  uint32_t sign = (uint32_t)(h & 0x8000u) << 16;
  uint32_t e = (h >> 10) & 0x1Fu;
  uint32_t m = h & 0x3FFu;
  if (e == 0x1Fu) return st_bits_f32(sign | 0x7F800000u | (m ? (0x400000u | (m << 13)) : 0u));
  if (e) return st_bits_f32(sign | ((e + 112u) << 23) | (m << 13));
  if (!m) return st_bits_f32(sign);
  /* Subnormal: m * 2^-24 is exact in float. */
  float v = (float)m * 5.9604644775390625e-8f;
  return st_bits_f32(sign | st_f32_bits(v));
}

#endif
