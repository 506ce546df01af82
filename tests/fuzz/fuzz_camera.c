/* libFuzzer target: camera validation, projection, unprojection and the
 * undistorted-camera rule on arbitrary parameters (no UB, no hangs; every
 * successful unprojection is a unit vector). */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_camera.h"
#include "colmap_ext/st_undistort.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  if (size < 4 + 2 * sizeof(uint16_t) + ST_CAMERA_MAX_PARAMS * sizeof(double)) return 0;
  st_camera c;
  memset(&c, 0, sizeof c);
  c.model_id = (int8_t)data[0];
  uint16_t w, h;
  memcpy(&w, data + 4, 2);
  memcpy(&h, data + 6, 2);
  c.width = w, c.height = h;
  memcpy(c.params, data + 8, sizeof c.params);
  size_t off = 8 + sizeof c.params;
  if (st_camera_validate(&c, "fuzz")) return 0;
  /* remaining bytes: points / pixels as doubles */
  while (off + 3 * sizeof(double) <= size) {
    double x[3], uv[2], d[3];
    memcpy(x, data + off, sizeof x);
    off += sizeof x;
    if (st_camera_project(&c, x, uv) == 0 && !(isfinite(uv[0]) && isfinite(uv[1]))) abort();
    if (st_camera_unproject(&c, x, d) == 0 && !(fabs(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] - 1) < 1e-6)) abort();
    float fu = (float)x[0], fv = (float)x[1], dx, dy, dz;
    st_camera_unproject_batch(&c, 1, &fu, &fv, &dx, &dy, &dz);
  }
  if (data[1] & 1) {
    st_camera u;
    st_undistort_camera(&c, NULL, &u);
  }
  return 0;
}
