#include "core/st_rng.h"

#include <math.h>

double st_rng_normal(st_rng *r) {
  double u1 = st_rng_f64(r), u2 = st_rng_f64(r);
  if (u1 < 1e-300) u1 = 1e-300;
  return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}
