/* Images: in-memory float images, loading/writing through OpenImageIO
 * (colmap_ext/st_oiio.h), exact sRGB transfer functions, and the rules that
 * pair COLMAP image names with linear images (--linear_image_path).
 *
 * Pixels are linear float, interleaved, row-major, top row first.  On load,
 * 8-bit files are sRGB-decoded (IEC 61966-2-1) by default; 16-bit, float,
 * half and camera RAW are taken as linear; st_encoding overrides. */
#ifndef ST_IMAGE_H
#define ST_IMAGE_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_camera.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  int64_t width, height;
  int channels;
  float *pixels; /* width*height*channels floats */
} st_image;

typedef enum { ST_ENC_AUTO = 0, ST_ENC_SRGB = 1, ST_ENC_LINEAR = 2 } st_encoding;

/* Sample type of the source file. */
typedef enum {
  ST_PIX_UINT8 = 0,
  ST_PIX_UINT16 = 1,
  ST_PIX_HALF = 2,
  ST_PIX_FLOAT = 3,
  ST_PIX_OTHER = 4 /* e.g. uint32, double: read through float */
} st_pixel_type;

typedef struct {
  int64_t width, height;
  int channels;       /* channels stored in the file */
  st_pixel_type type; /* sample type stored in the file */
  int bits;           /* bits per sample (8, 16, 32, ...) */
  int is_raw;         /* decoded by the camera-RAW reader (DNG, CR2, NEF, ...) */
  st_encoding decoded_as; /* ST_ENC_SRGB if the sRGB curve was undone, else ST_ENC_LINEAR */
  char format[32];    /* OpenImageIO format name: "png", "tiff", "jpeg", "openexr", "raw" */
} st_image_info;

/* "auto" / "srgb" / "linear" -> enum; ST_ERR_ARG otherwise. */
int st_encoding_parse(const char *s, st_encoding *out);
const char *st_encoding_name(st_encoding e);

/* Allocates zeroed pixels; ST_ERR_NOMEM / ST_ERR_ARG for bad sizes. */
int st_image_alloc(st_image *img, int64_t width, int64_t height, int channels);
void st_image_free(st_image *img); /* safe on a zeroed or freed image */

/* want_channels: 0 or 3 -> RGB (grey expanded, alpha dropped); 1 -> first
 * channel; 4 -> RGBA (alpha 1 added when absent); -1 -> as stored.  Alpha is
 * never sRGB-decoded.  Missing/unreadable file -> ST_ERR_IO, corrupt or
 * truncated -> ST_ERR_FORMAT; messages name the file.  info may be NULL. */
int st_image_load(const char *path, st_encoding enc, int want_channels, st_image *out, st_image_info *info);
/* Size, channels and type without decoding pixels. */
int st_image_probe(const char *path, st_image_info *info);

/* All writers are atomic (temp file ".NAME.tmp-PID-N.EXT" beside the target,
 * then rename); the format comes from the function, the extension of path
 * should match it. */
int st_image_write_exr(const char *path, const st_image *img, int half); /* any channel count */
int st_image_write_png8(const char *path, const st_image *img);  /* sRGB-encoded, clamped to [0,1] */
int st_image_write_png16(const char *path, const st_image *img); /* linear, clamped to [0,1] */
int st_image_write_tiff_float(const char *path, const st_image *img); /* float32, any channel count */

/* IEC 61966-2-1 sRGB transfer functions (piecewise: linear segment below
 * 0.04045 / 0.0031308, power 2.4 above), evaluated in double.  Inputs outside
 * [0,1] are extended symmetrically (odd function) and beyond 1 by the power
 * law, so HDR values survive. */
float st_srgb_to_linear(float v);
float st_linear_to_srgb(float v);
/* 256-entry decode table: st_srgb8_table()[i] = st_srgb_to_linear(i / 255). */
const float *st_srgb8_table(void);
/* Inverse of the table: round(255 * st_linear_to_srgb(clamp(v, 0, 1))); NaN -> 0.
 * st_linear_to_srgb8(st_srgb8_table()[i]) == i for every i. */
uint8_t st_linear_to_srgb8(float v);

/* Finds the linear image for a COLMAP image name: for image_name
 * "sub/img_01.JPG", a file DIR/sub/img_01.EXT, else DIR/img_01.EXT, where EXT
 * is one of png, tif, tiff, exr, dng, jpg, jpeg, raw/camera-raw extensions
 * (case-insensitive; the stem is matched exactly).  Several matches in the
 * same directory are an error (ambiguous); none is an error naming both
 * places searched.  The path is written to out. */
int st_image_resolve_linear(const char *dir, const char *image_name, char *out, size_t cap);
/* 1 if the extension of path is one the loader accepts (case-insensitive). */
int st_image_supported_ext(const char *path);

/* ST_ERR_FORMAT "PATH: image is WxH but camera ID is CWxCH" when they differ. */
int st_image_check_size(const char *path, int64_t width, int64_t height, const st_camera *cam);

#ifdef __cplusplus
}
#endif
#endif
