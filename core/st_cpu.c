#include "core/st_cpu.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

st_simd_level st_cpu_simd_hw(void) {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl"))
    return ST_SIMD_AVX512;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return ST_SIMD_AVX2;
#endif
  return ST_SIMD_SCALAR;
}

st_simd_level st_cpu_simd_level(void) {
  st_simd_level hw = st_cpu_simd_hw();
  const char *env = getenv("SEATHRU_SIMD");
  if (env) {
    st_simd_level want = hw;
    if (!strcmp(env, "scalar")) want = ST_SIMD_SCALAR;
    else if (!strcmp(env, "avx2")) want = ST_SIMD_AVX2;
    else if (!strcmp(env, "avx512")) want = ST_SIMD_AVX512;
    return want < hw ? want : hw;
  }
  return hw;
}

const char *st_simd_name(st_simd_level l) {
  switch (l) {
  case ST_SIMD_AVX512: return "avx512";
  case ST_SIMD_AVX2: return "avx2";
  default: return "scalar";
  }
}

const char *st_cpu_model_name(void) {
  static char name[256];
  if (name[0]) return name;
  snprintf(name, sizeof name, "unknown CPU");
  FILE *f = fopen("/proc/cpuinfo", "r");
  if (!f) return name;
  char line[512];
  while (fgets(line, sizeof line, f)) {
    if (!strncmp(line, "model name", 10)) {
      char *c = strchr(line, ':');
      if (c) {
        c++;
        while (*c == ' ' || *c == '\t') c++;
        c[strcspn(c, "\n")] = 0;
        snprintf(name, sizeof name, "%s", c);
      }
      break;
    }
  }
  fclose(f);
  return name;
}
