/* OpenImageIO adapter (C++ behind a C header).  Only colmap_ext/st_image.c
 * should need it; everything else uses st_image.h. */
#ifndef ST_OIIO_H
#define ST_OIIO_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Types use st_pixel_type values (colmap_ext/st_image.h). */
typedef struct {
  int64_t width, height;
  int channels;
  int type;   /* st_pixel_type of the file's samples */
  int bits;   /* bits per sample */
  int is_raw; /* read by the camera-RAW (libraw) plugin */
  char format[32];
} st_oiio_spec;

/* Opens the first subimage and fills spec.  Errors: ST_ERR_FORMAT with
 * OpenImageIO's reason (the caller checks existence for ST_ERR_IO). */
int st_oiio_probe(const char *path, st_oiio_spec *spec);
/* Reads the first subimage.  *data is malloc'ed: uint8 or uint16 samples when
 * spec->type is ST_PIX_UINT8/UINT16, float otherwise.  Camera RAW is
 * demosaiced to linear sRGB primaries (raw:ColorSpace = sRGB-linear). */
int st_oiio_read(const char *path, st_oiio_spec *spec, void **data);
/* Writes exactly `path` (the format comes from its extension).  data holds
 * w*h*channels samples of in_type (ST_PIX_UINT8, ST_PIX_UINT16 or
 * ST_PIX_FLOAT); file_type is the stored sample type (e.g. float in, half
 * stored, converted with round-to-nearest-even). */
int st_oiio_write(const char *path, int64_t w, int64_t h, int channels, int in_type, int file_type, const void *data);

#ifdef __cplusplus
}
#endif
#endif
