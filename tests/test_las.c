/* LAS 1.4 writer: header fields at the offsets of the ASPRS specification,
 * point records round trip, georeferenced coordinates keep sub-millimetre. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_rng.h"
#include "mesh/st_las.h"
#include "tests/st_test.h"

static double f64_at(const uint8_t *p) {
  double d;
  memcpy(&d, p, 8); /* the test machine is little-endian like the format */
  return d;
}

ST_TEST(header_layout_and_round_trip) {
  const char *dir = st_test_tmpdir("las");
  char path[4200];
  snprintf(path, sizeof path, "%s/p.las", dir);
  enum { N = 1000 };
  st_las_points p = {0};
  p.num_points = N;
  p.xyz = malloc(3 * N * sizeof(double));
  p.rgb = malloc(3 * N * sizeof(uint16_t));
  p.intensity = malloc(N * sizeof(uint16_t));
  st_rng r;
  st_rng_seed(&r, 3, 0);
  /* UTM-like easting/northing with a 20 m reef patch. */
  for (int i = 0; i < N; i++) {
    p.xyz[3 * i] = 512345.25 + 20 * st_rng_f64(&r);
    p.xyz[3 * i + 1] = 7654321.5 + 20 * st_rng_f64(&r);
    p.xyz[3 * i + 2] = -12.0 + 3 * st_rng_f64(&r);
    for (int k = 0; k < 3; k++) p.rgb[3 * i + k] = (uint16_t)st_rng_below(&r, 65536);
    p.intensity[i] = (uint16_t)i;
  }
  CHECK_OK(st_las_write(path, &p, "seathru test"));
  uint8_t *buf;
  size_t len;
  CHECK_OK(st_read_file(path, &buf, &len));
  CHECK(len == 375 + 36 * (size_t)N);
  CHECK(memcmp(buf, "LASF", 4) == 0);
  CHECK(buf[24] == 1 && buf[25] == 4);
  CHECK((buf[94] | buf[95] << 8) == 375);           /* header size */
  CHECK((buf[96] | buf[97] << 8) == 375);           /* offset to point data */
  CHECK(buf[104] == 7);                             /* point data record format */
  CHECK((buf[105] | buf[106] << 8) == 36);          /* record length */
  CHECK(buf[107] == 0 && buf[108] == 0);            /* legacy count 0 for PDRF 7 */
  uint64_t n64;
  memcpy(&n64, buf + 247, 8);
  CHECK(n64 == N);
  double maxx = f64_at(buf + 179), minx = f64_at(buf + 187), maxz = f64_at(buf + 211), minz = f64_at(buf + 219);
  double lo = 1e300, hi = -1e300, zlo = 1e300, zhi = -1e300;
  for (int i = 0; i < N; i++) {
    lo = fmin(lo, p.xyz[3 * i]), hi = fmax(hi, p.xyz[3 * i]);
    zlo = fmin(zlo, p.xyz[3 * i + 2]), zhi = fmax(zhi, p.xyz[3 * i + 2]);
  }
  CHECK(maxx == hi && minx == lo && maxz == zhi && minz == zlo);
  CHECK(buf[375 + 14] == 0x11); /* return 1 of 1 */
  free(buf);
  st_las_points q;
  double scale[3], off[3];
  CHECK_OK(st_las_read(path, &q, scale, off));
  CHECK(q.num_points == N);
  double max_err = 0;
  for (int i = 0; i < N && q.num_points == N; i++) {
    for (int k = 0; k < 3; k++) {
      max_err = fmax(max_err, fabs(q.xyz[3 * i + k] - p.xyz[3 * i + k]));
      CHECK(q.rgb[3 * i + k] == p.rgb[3 * i + k]);
    }
    CHECK(q.intensity[i] == i);
    CHECK(q.classification[i] == 1);
  }
  /* Half a quantisation step, plus the double rounding of coordinates near
   * 7.6e6 (ulp 9.3e-10) in the reconstruction q * scale + offset. */
  double ulp = nextafter(7.7e6, 1e300) - 7.7e6;
  CHECK_MSG(max_err <= 0.5 * scale[0] + 2 * ulp && max_err < 1e-3, "max error %g (scale %g)", max_err, scale[0]);
  st_las_points_free(&q);
  st_las_points_free(&p);
}

ST_TEST(rejects_bad_files) {
  st_las_points q;
  double s[3], o[3];
  uint8_t junk[400] = "LASF";
  CHECK(st_las_parse(junk, 10, "x.las", &q, s, o) == ST_ERR_FORMAT);
  junk[24] = 1, junk[25] = 4, junk[94] = 375 & 255, junk[95] = 1, junk[96] = 375 & 255, junk[97] = 1;
  junk[104] = 7, junk[105] = 36;
  junk[247] = 100; /* 100 points claimed, none present */
  CHECK(st_las_parse(junk, sizeof junk, "x.las", &q, s, o) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "x.las") != NULL);
  double nanpt[3] = {NAN, 0, 0};
  st_las_points p = {.num_points = 1, .xyz = nanpt};
  CHECK(st_las_write("/tmp/never.las", &p, NULL) == ST_ERR_RANGE);
  CHECK(!st_path_exists("/tmp/never.las"));
}
