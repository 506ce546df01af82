#include "mesh/st_las.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "core/st_error.h"
#include "core/st_fs.h"

/* LAS is little-endian; write byte by byte so the layout does not depend on
 * the host. */
static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v, p[1] = (uint8_t)(v >> 8); }
static void put_u32(uint8_t *p, uint32_t v) {
  for (int i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void put_u64(uint8_t *p, uint64_t v) {
  for (int i = 0; i < 8; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void put_f64(uint8_t *p, double d) {
  uint64_t v;
  memcpy(&v, &d, 8);
  put_u64(p, v);
}
static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get_u32(const uint8_t *p) {
  return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static uint64_t get_u64(const uint8_t *p) {
  uint64_t v = 0;
  for (int i = 7; i >= 0; i--) v = (v << 8) | p[i];
  return v;
}
static double get_f64(const uint8_t *p) {
  uint64_t v = get_u64(p);
  double d;
  memcpy(&d, &v, 8);
  return d;
}

enum { HDR = 375, REC7 = 36 };

int st_las_write(const char *path, const st_las_points *pts, const char *software) {
  size_t n = pts->num_points;
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (size_t i = 0; i < n; i++)
    for (int k = 0; k < 3; k++) {
      double v = pts->xyz[3 * i + k];
      if (!isfinite(v)) return st_error_set(ST_ERR_RANGE, "%s: point %zu has a non-finite coordinate", path, i);
      lo[k] = fmin(lo[k], v), hi[k] = fmax(hi[k], v);
    }
  if (n == 0)
    for (int k = 0; k < 3; k++) lo[k] = hi[k] = 0;
  double scale[3], offset[3];
  for (int k = 0; k < 3; k++) {
    /* Offset at the box centre; the scale is the finest power of ten for
     * which the extent fits in +-2^30 steps (int32 with margin). */
    offset[k] = floor(0.5 * (lo[k] + hi[k]));
    double half = fmax(fabs(hi[k] - offset[k]), fabs(lo[k] - offset[k]));
    double s = half > 0 ? pow(10.0, ceil(log10(half / 1073741824.0))) : 1e-9;
    if (s < 1e-9) s = 1e-9;
    scale[k] = s;
  }
  size_t size = HDR + n * REC7;
  uint8_t *buf = calloc(size, 1);
  if (!buf) return st_error_set(ST_ERR_NOMEM, "%s: out of memory for %zu points", path, n);
  memcpy(buf, "LASF", 4);
  /* Global encoding bit 4: the CRS, if any, is WKT (required for formats 6-10). */
  put_u16(buf + 6, 16);
  buf[24] = 1, buf[25] = 4;
  snprintf((char *)buf + 26, 32, "seathru");
  snprintf((char *)buf + 58, 32, "%s", software ? software : "seathru");
  time_t now = time(NULL);
  struct tm tm;
  gmtime_r(&now, &tm);
  put_u16(buf + 90, (uint16_t)(tm.tm_yday + 1));
  put_u16(buf + 92, (uint16_t)(tm.tm_year + 1900));
  put_u16(buf + 94, HDR);
  put_u32(buf + 96, HDR);
  put_u32(buf + 100, 0);
  buf[104] = 7;
  put_u16(buf + 105, REC7);
  /* Legacy point counts stay 0: formats 6-10 use the 64-bit counts only. */
  for (int k = 0; k < 3; k++) {
    put_f64(buf + 131 + 8 * k, scale[k]);
    put_f64(buf + 155 + 8 * k, offset[k]);
    put_f64(buf + 179 + 16 * k, hi[k]);
    put_f64(buf + 187 + 16 * k, lo[k]);
  }
  put_u64(buf + 247, (uint64_t)n);
  put_u64(buf + 255, (uint64_t)n); /* every point is a first (and only) return */
  for (size_t i = 0; i < n; i++) {
    uint8_t *r = buf + HDR + i * REC7;
    for (int k = 0; k < 3; k++) {
      double q = nearbyint((pts->xyz[3 * i + k] - offset[k]) / scale[k]);
      put_u32(r + 4 * k, (uint32_t)(int32_t)q);
    }
    put_u16(r + 12, pts->intensity ? pts->intensity[i] : 0);
    r[14] = 0x11; /* return 1 of 1 */
    r[15] = 0;
    r[16] = pts->classification ? pts->classification[i] : 1;
    for (int k = 0; k < 3; k++) put_u16(r + 30 + 2 * k, pts->rgb ? pts->rgb[3 * i + k] : 0);
  }
  int rc = st_write_file_atomic(path, buf, size);
  free(buf);
  return rc;
}

void st_las_points_free(st_las_points *p) {
  free(p->xyz), free(p->rgb), free(p->intensity), free(p->classification);
  memset(p, 0, sizeof *p);
}

int st_las_parse(const uint8_t *buf, size_t len, const char *what, st_las_points *out, double scale[3],
                 double offset[3]) {
  memset(out, 0, sizeof *out);
  if (len < 227 || memcmp(buf, "LASF", 4) != 0) return st_error_set(ST_ERR_FORMAT, "%s: not a LAS file", what);
  int major = buf[24], minor = buf[25];
  if (major != 1 || minor < 2 || minor > 4)
    return st_error_set(ST_ERR_FORMAT, "%s: LAS version %d.%d not supported (1.2-1.4)", what, major, minor);
  uint16_t hdr = get_u16(buf + 94);
  uint32_t off = get_u32(buf + 96);
  int fmt = buf[104] & 0x3f; /* high bits flag compression (LAZ) */
  if (buf[104] & 0xc0) return st_error_set(ST_ERR_FORMAT, "%s: compressed (LAZ) point data is not supported", what);
  uint16_t rlen = get_u16(buf + 105);
  uint64_t n = get_u32(buf + 107);
  if (minor == 4) {
    if (len < HDR || hdr < HDR) return st_error_set(ST_ERR_FORMAT, "%s: LAS 1.4 header truncated", what);
    uint64_t n64 = get_u64(buf + 247);
    if (n64) n = n64;
  }
  int rgb_at;
  switch (fmt) {
  case 2: rgb_at = 20; break;
  case 3: rgb_at = 28; break;
  case 7: rgb_at = 30; break;
  case 8: rgb_at = 30; break;
  default: return st_error_set(ST_ERR_FORMAT, "%s: point format %d has no RGB (need 2, 3, 7 or 8)", what, fmt);
  }
  if (rlen < rgb_at + 6) return st_error_set(ST_ERR_FORMAT, "%s: point record length %u too short for format %d", what, rlen, fmt);
  if (off < hdr || off > len || (len - off) / rlen < n)
    return st_error_set(ST_ERR_FORMAT, "%s: %llu points of %u bytes do not fit in the file", what, (unsigned long long)n, rlen);
  for (int k = 0; k < 3; k++) {
    scale[k] = get_f64(buf + 131 + 8 * k);
    offset[k] = get_f64(buf + 155 + 8 * k);
    if (!isfinite(scale[k]) || scale[k] == 0 || !isfinite(offset[k]))
      return st_error_set(ST_ERR_FORMAT, "%s: invalid coordinate scale/offset", what);
  }
  size_t cnt = (size_t)n;
  out->xyz = malloc((cnt ? cnt : 1) * 3 * sizeof(double));
  out->rgb = malloc((cnt ? cnt : 1) * 3 * sizeof(uint16_t));
  out->intensity = malloc((cnt ? cnt : 1) * sizeof(uint16_t));
  out->classification = malloc(cnt ? cnt : 1);
  if (!out->xyz || !out->rgb || !out->intensity || !out->classification) {
    st_las_points_free(out);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", what);
  }
  int class_at = fmt >= 6 ? 16 : 15;
  for (size_t i = 0; i < cnt; i++) {
    const uint8_t *r = buf + off + i * rlen;
    for (int k = 0; k < 3; k++) out->xyz[3 * i + k] = (double)(int32_t)get_u32(r + 4 * k) * scale[k] + offset[k];
    out->intensity[i] = get_u16(r + 12);
    out->classification[i] = fmt >= 6 ? r[class_at] : (uint8_t)(r[class_at] & 31);
    for (int k = 0; k < 3; k++) out->rgb[3 * i + k] = get_u16(r + rgb_at + 2 * k);
  }
  out->num_points = cnt;
  return ST_OK;
}

int st_las_read(const char *path, st_las_points *out, double scale[3], double offset[3]) {
  uint8_t *buf;
  size_t len;
  int rc = st_read_file(path, &buf, &len);
  if (rc) return rc;
  rc = st_las_parse(buf, len, path, out, scale, offset);
  free(buf);
  return rc;
}
