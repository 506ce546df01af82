/* libFuzzer target: the COLMAP dense array parser. */
#include <stdint.h>
#include <stdlib.h>

#include "colmap_ext/st_dense.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  float *d = NULL;
  int64_t w, h;
  int c;
  if (st_dense_parse_array(data, size, "fuzz", &d, &w, &h, &c) == 0) {
    /* Touch every value the parser claims to have read (ASan checks bounds). */
    float s = 0;
    for (int64_t i = 0; i < w * h * c; i++) s += d[i];
    free(d);
    if (s != s && w < 0) __builtin_trap(); /* unreachable; keeps the sum live */
  }
  return 0;
}
