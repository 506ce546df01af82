#include "colmap_ext/st_pixels.h"
#include "core/st_cpu.h"
#include "core/st_error.h"
#include "core/st_half.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define ST_HAVE_X86 1
#else
#define ST_HAVE_X86 0
#endif

struct st_pixels {
  size_t num_images;
  int64_t *width, *height;
  int64_t *offset; /* first pixel of each image; offset[num_images] = total */
  uint16_t *data;  /* 3 halves a pixel + padding for 8-byte loads */
  size_t map_bytes; /* data is an anonymous mapping of this size */
};

/* Padding so the SIMD gather may load 8 bytes (4 halves) at the last pixel. */
#define ST_PIXELS_PAD 4

int st_half_have_f16c(void) {
  /* Every x86 CPU with AVX2 has F16C (Haswell, Excavator and later); keying
   * on the AVX2 level lets SEATHRU_SIMD=scalar select the reference path. */
  return st_cpu_simd_level() >= ST_SIMD_AVX2;
}

static int use_f16c(int impl) {
  if (impl == ST_HALF_SCALAR) return 0;
  return ST_HAVE_X86 && st_half_have_f16c();
}

#if ST_HAVE_X86
__attribute__((target("avx,f16c"))) static void from_float_f16c(uint16_t *dst, const float *src, size_t n) {
  size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m128i h = _mm256_cvtps_ph(_mm256_loadu_ps(src + i), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    _mm_storeu_si128((__m128i *)(void *)(dst + i), h);
  }
  for (; i < n; i++) dst[i] = st_f32_to_f16(src[i]);
}

__attribute__((target("avx,f16c"))) static void to_float_f16c(float *dst, const uint16_t *src, size_t n) {
  size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    __m128i h = _mm_loadu_si128((const __m128i *)(const void *)(src + i));
    _mm256_storeu_ps(dst + i, _mm256_cvtph_ps(h));
  }
  for (; i < n; i++) dst[i] = st_f16_to_f32(src[i]);
}
#endif

void st_half_from_float(uint16_t *dst, const float *src, size_t n, int impl) {
#if ST_HAVE_X86
  if (use_f16c(impl)) {
    from_float_f16c(dst, src, n);
    return;
  }
#endif
  for (size_t i = 0; i < n; i++) dst[i] = st_f32_to_f16(src[i]);
}

void st_half_to_float(float *dst, const uint16_t *src, size_t n, int impl) {
#if ST_HAVE_X86
  if (use_f16c(impl)) {
    to_float_f16c(dst, src, n);
    return;
  }
#endif
  for (size_t i = 0; i < n; i++) dst[i] = st_f16_to_f32(src[i]);
}

void st_pixels_free(st_pixels *p) {
  if (!p) return;
  free(p->width);
  free(p->height);
  free(p->offset);
  if (p->data) munmap(p->data, p->map_bytes);
  free(p);
}

int st_pixels_create(st_pixels **out, size_t num_images, const int64_t *widths, const int64_t *heights) {
  *out = NULL;
  if (num_images == 0) return st_error_set(ST_ERR_ARG, "pixel store: no images");
  if (num_images > UINT32_MAX) return st_error_set(ST_ERR_ARG, "pixel store: %zu images, at most 2^32-1", num_images);
  st_pixels *p = calloc(1, sizeof *p);
  if (!p) return st_error_set(ST_ERR_NOMEM, "pixel store: out of memory");
  p->num_images = num_images;
  p->width = malloc(num_images * sizeof *p->width);
  p->height = malloc(num_images * sizeof *p->height);
  p->offset = malloc((num_images + 1) * sizeof *p->offset);
  if (!p->width || !p->height || !p->offset) {
    st_pixels_free(p);
    return st_error_set(ST_ERR_NOMEM, "pixel store: out of memory");
  }
  int64_t total = 0;
  for (size_t i = 0; i < num_images; i++) {
    int64_t w = widths[i], h = heights[i];
    /* x and y travel as uint32 in the gather. */
    if (w <= 0 || h <= 0 || w > UINT32_MAX || h > UINT32_MAX || w > INT64_MAX / 6 / h || total > INT64_MAX / 6 - w * h) {
      st_pixels_free(p);
      return st_error_set(ST_ERR_ARG, "pixel store: image %zu has invalid size %lldx%lld", i, (long long)w, (long long)h);
    }
    p->width[i] = w;
    p->height[i] = h;
    p->offset[i] = total;
    total += w * h;
  }
  p->offset[num_images] = total;
  size_t halves = (size_t)total * 3 + ST_PIXELS_PAD;
  if ((size_t)total > (SIZE_MAX - ST_PIXELS_PAD) / 6) {
    st_pixels_free(p);
    return st_error_set(ST_ERR_NOMEM, "pixel store: %lld pixels do not fit in memory", (long long)total);
  }
  /* An anonymous mapping is zero-filled lazily, and transparent huge pages
   * cut the TLB misses of random gathers over gigabytes of pixels. */
  p->map_bytes = halves * sizeof(uint16_t);
  void *m = mmap(NULL, p->map_bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (m != MAP_FAILED) {
#ifdef MADV_HUGEPAGE
    madvise(m, p->map_bytes, MADV_HUGEPAGE);
#endif
    p->data = m;
  }
  if (!p->data) {
    st_pixels_free(p);
    return st_error_set(ST_ERR_NOMEM, "pixel store: cannot allocate %zu bytes for %lld pixels", halves * 2,
                        (long long)total);
  }
  *out = p;
  return ST_OK;
}

size_t st_pixels_num_images(const st_pixels *p) { return p->num_images; }
int64_t st_pixels_width(const st_pixels *p, size_t i) { return i < p->num_images ? p->width[i] : 0; }
int64_t st_pixels_height(const st_pixels *p, size_t i) { return i < p->num_images ? p->height[i] : 0; }
int64_t st_pixels_total(const st_pixels *p) { return p->offset[p->num_images]; }
size_t st_pixels_bytes(const st_pixels *p) { return ((size_t)p->offset[p->num_images] * 3 + ST_PIXELS_PAD) * 2; }

int st_pixels_set_image(st_pixels *p, size_t i, const st_image *img) {
  if (i >= p->num_images) return st_error_set(ST_ERR_RANGE, "pixel store: image %zu out of range (%zu images)", i, p->num_images);
  if (img->channels != 3 || img->width != p->width[i] || img->height != p->height[i])
    return st_error_set(ST_ERR_ARG, "pixel store: image %zu is %lldx%lld with %d channels, expected %lldx%lld RGB", i,
                        (long long)img->width, (long long)img->height, img->channels, (long long)p->width[i],
                        (long long)p->height[i]);
  size_t n = (size_t)(img->width * img->height) * 3;
  const float *src = img->pixels;
  /* One pass to reject what half cannot hold: NaN/Inf and |v| > 65504 would
   * become Inf/NaN in training losses. */
  size_t bad = SIZE_MAX;
  for (size_t k = 0; k < n; k++) {
    if (!(fabsf(src[k]) <= 65504.0f)) {
      bad = k;
      break;
    }
  }
  if (bad != SIZE_MAX) {
    size_t px = bad / 3;
    return st_error_set(ST_ERR_RANGE, "pixel store: image %zu pixel (%lld, %lld) channel %zu = %g is not finite or exceeds 65504",
                        i, (long long)(px % (size_t)img->width), (long long)(px / (size_t)img->width), bad % 3,
                        (double)src[bad]);
  }
  st_half_from_float(p->data + (size_t)p->offset[i] * 3, src, n, ST_HALF_AUTO);
  return ST_OK;
}

int st_pixels_get_image(const st_pixels *p, size_t i, st_image *out) {
  if (i >= p->num_images) return st_error_set(ST_ERR_RANGE, "pixel store: image %zu out of range (%zu images)", i, p->num_images);
  int rc = st_image_alloc(out, p->width[i], p->height[i], 3);
  if (rc) return rc;
  st_half_to_float(out->pixels, p->data + (size_t)p->offset[i] * 3, (size_t)(p->width[i] * p->height[i]) * 3,
                   ST_HALF_AUTO);
  return ST_OK;
}

int st_pixels_get(const st_pixels *p, size_t i, int64_t x, int64_t y, float rgb[3]) {
  if (i >= p->num_images || x < 0 || y < 0 || x >= p->width[i] || y >= p->height[i])
    return st_error_set(ST_ERR_RANGE, "pixel store: pixel (%lld, %lld) of image %zu out of range", (long long)x,
                        (long long)y, i);
  const uint16_t *h = p->data + (size_t)(p->offset[i] + y * p->width[i] + x) * 3;
  rgb[0] = st_f16_to_f32(h[0]);
  rgb[1] = st_f16_to_f32(h[1]);
  rgb[2] = st_f16_to_f32(h[2]);
  return ST_OK;
}

static int gather_bad(const st_pixels *p, size_t k, const uint32_t *ii, const uint32_t *x, const uint32_t *y) {
  return st_error_set(ST_ERR_RANGE, "pixel store: gather sample %zu: pixel (%u, %u) of image %u out of range (%zu images)", k,
                      x[k], y[k], ii[k], p->num_images);
}

/* Index of sample k's first half, or -1 when out of range. */
static inline int64_t gather_index(const st_pixels *p, uint32_t im, uint32_t x, uint32_t y) {
  if (im >= p->num_images || x >= p->width[im] || y >= p->height[im]) return -1;
  return (p->offset[im] + (int64_t)y * p->width[im] + x) * 3;
}

/* Random gathers are bound by DRAM latency; prefetching this many samples
 * ahead keeps several misses in flight. */
#define GATHER_PREFETCH 16
static inline void gather_prefetch(const st_pixels *p, size_t k, size_t n, const uint32_t *ii, const uint32_t *x,
                                   const uint32_t *y) {
  if (k >= n) return;
  int64_t o = gather_index(p, ii[k], x[k], y[k]);
  if (o >= 0) __builtin_prefetch(p->data + o);
}

#if ST_HAVE_X86
__attribute__((target("avx,f16c"))) static size_t gather_f16c(const st_pixels *p, size_t n, const uint32_t *ii,
                                                               const uint32_t *x, const uint32_t *y, float *r, float *g,
                                                               float *b, size_t *bad) {
  const uint16_t *d = p->data;
  size_t k = 0;
  for (; k + 4 <= n; k += 4) {
    int64_t o[4];
    for (int j = 0; j < 4; j++) gather_prefetch(p, k + GATHER_PREFETCH + (size_t)j, n, ii, x, y);
    for (int j = 0; j < 4; j++) {
      o[j] = gather_index(p, ii[k + j], x[k + j], y[k + j]);
      if (o[j] < 0) {
        *bad = k + (size_t)j;
        return k;
      }
    }
    /* 8-byte loads get R,G,B plus the next pixel's R (ignored; the store is
     * padded so the last pixel's load stays inside the allocation). */
    uint64_t q[4];
    for (int j = 0; j < 4; j++) memcpy(&q[j], d + o[j], 8);
    __m128 p0 = _mm_cvtph_ps(_mm_cvtsi64_si128((long long)q[0]));
    __m128 p1 = _mm_cvtph_ps(_mm_cvtsi64_si128((long long)q[1]));
    __m128 p2 = _mm_cvtph_ps(_mm_cvtsi64_si128((long long)q[2]));
    __m128 p3 = _mm_cvtph_ps(_mm_cvtsi64_si128((long long)q[3]));
    _MM_TRANSPOSE4_PS(p0, p1, p2, p3);
    _mm_storeu_ps(r + k, p0);
    _mm_storeu_ps(g + k, p1);
    _mm_storeu_ps(b + k, p2);
  }
  return k;
}
#endif

int st_pixels_gather_impl(const st_pixels *p, size_t n, const uint32_t *ii, const uint32_t *x, const uint32_t *y,
                          float *r, float *g, float *b, int impl) {
  size_t k = 0;
#if ST_HAVE_X86
  if (use_f16c(impl)) {
    size_t bad = SIZE_MAX;
    k = gather_f16c(p, n, ii, x, y, r, g, b, &bad);
    if (bad != SIZE_MAX) return gather_bad(p, bad, ii, x, y);
  }
#endif
  for (; k < n; k++) {
    gather_prefetch(p, k + GATHER_PREFETCH, n, ii, x, y);
    int64_t o = gather_index(p, ii[k], x[k], y[k]);
    if (o < 0) return gather_bad(p, k, ii, x, y);
    const uint16_t *h = p->data + o;
    r[k] = st_f16_to_f32(h[0]);
    g[k] = st_f16_to_f32(h[1]);
    b[k] = st_f16_to_f32(h[2]);
  }
  return ST_OK;
}

int st_pixels_gather(const st_pixels *p, size_t n, const uint32_t *image_idx, const uint32_t *x, const uint32_t *y,
                     float *r, float *g, float *b) {
  return st_pixels_gather_impl(p, n, image_idx, x, y, r, g, b, ST_HALF_AUTO);
}
