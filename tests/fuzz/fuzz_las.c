/* libFuzzer target: the LAS reader. */
#include <stdint.h>

#include "mesh/st_las.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  st_las_points p;
  double s[3], o[3];
  if (st_las_parse(data, size, "fuzz", &p, s, o) == 0) st_las_points_free(&p);
  return 0;
}
