/* Run-time CPU feature detection for SIMD dispatch.  Kernels are compiled
 * for several targets (scalar reference, AVX2+FMA, AVX-512) with
 * __attribute__((target)) and one is chosen here at run time, so one binary
 * runs on any x86-64.  SEATHRU_SIMD=scalar|avx2|avx512 forces a level
 * (tests use it to compare paths). */
#ifndef ST_CPU_H
#define ST_CPU_H

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { ST_SIMD_SCALAR = 0, ST_SIMD_AVX2 = 1, ST_SIMD_AVX512 = 2 } st_simd_level;

/* The best level this CPU supports, capped by SEATHRU_SIMD if set. */
st_simd_level st_cpu_simd_level(void);
/* Highest level the hardware supports, ignoring the environment. */
st_simd_level st_cpu_simd_hw(void);
const char *st_simd_name(st_simd_level l);
/* "AMD EPYC 9R14 96-Core Processor" etc. from /proc/cpuinfo (static buffer). */
const char *st_cpu_model_name(void);

#ifdef __cplusplus
}
#endif
#endif
