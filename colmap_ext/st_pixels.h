/* Compact pixel store for training: linear RGB of every image as IEEE half
 * (6 bytes a pixel, interleaved R,G,B) in ONE allocation, with per-image
 * offsets and sizes.  A 12 MP image takes 72 MB instead of 144 MB as float.
 * Half keeps 11 significant bits (relative error <= 2^-11, 0.05%), far below
 * sensor noise for linear data, and covers [6e-8, 65504].
 *
 * Reads (st_pixels_get, st_pixels_gather) are thread-safe; st_pixels_set_image
 * on different images may run concurrently.  Conversion uses F16C when the
 * CPU has it (run-time dispatch via core/st_cpu.h; SEATHRU_SIMD=scalar forces
 * the scalar path) and a bit-identical scalar fallback (core/st_half.h). */
#ifndef ST_PIXELS_H
#define ST_PIXELS_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_image.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_pixels st_pixels;

/* Sizes must be positive; the store starts all zero. */
int st_pixels_create(st_pixels **out, size_t num_images, const int64_t *widths, const int64_t *heights);
void st_pixels_free(st_pixels *p);
size_t st_pixels_num_images(const st_pixels *p);
int64_t st_pixels_width(const st_pixels *p, size_t image);
int64_t st_pixels_height(const st_pixels *p, size_t image);
int64_t st_pixels_total(const st_pixels *p); /* pixels over all images */
/* Bytes held for pixel data (6 per pixel plus 8 bytes of padding). */
size_t st_pixels_bytes(const st_pixels *p);

/* Stores a 3-channel linear image of exactly that image's size.  Values must
 * be finite and |v| <= 65504 (the largest half): ST_ERR_RANGE otherwise. */
int st_pixels_set_image(st_pixels *p, size_t image, const st_image *img);
/* Decodes one image back to float RGB (allocates *out). */
int st_pixels_get_image(const st_pixels *p, size_t image, st_image *out);
/* One pixel; ST_ERR_RANGE for an index out of range. */
int st_pixels_get(const st_pixels *p, size_t image, int64_t x, int64_t y, float rgb[3]);
/* n samples (image_idx[i], x[i], y[i]) -> r[i], g[i], b[i].  Any index out of
 * range gives ST_ERR_RANGE naming the first bad sample (outputs unspecified). */
int st_pixels_gather(const st_pixels *p, size_t n, const uint32_t *image_idx, const uint32_t *x, const uint32_t *y,
                     float *r, float *g, float *b);

/* Implementation choice for the functions below and for tests:
 * ST_HALF_AUTO dispatches, ST_HALF_SCALAR forces the reference, ST_HALF_F16C
 * uses F16C (falls back to scalar if the CPU lacks it). */
enum { ST_HALF_AUTO = -1, ST_HALF_SCALAR = 0, ST_HALF_F16C = 1 };
int st_half_have_f16c(void);
void st_half_from_float(uint16_t *dst, const float *src, size_t n, int impl);
void st_half_to_float(float *dst, const uint16_t *src, size_t n, int impl);
int st_pixels_gather_impl(const st_pixels *p, size_t n, const uint32_t *image_idx, const uint32_t *x,
                          const uint32_t *y, float *r, float *g, float *b, int impl);

#ifdef __cplusplus
}
#endif
#endif
