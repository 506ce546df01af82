/* Disk-backed tiled pixel store (docs/images.md "Disk-backed tiles"): the
 * training pixels of a survey too large for memory, as IEEE half RGB in
 * ST_PIXEL_TILE x ST_PIXEL_TILE tiles, each tile contiguous in one cache file
 * read with pread.  A random ray batch then reads a few hundred tiles of 6 KB
 * each instead of pixels scattered over gigabytes, and the kernel's page
 * cache, not the process, holds what was read: the process keeps no pixel
 * memory at all (a read-only mapping was tried first; see st_pixel_cache.c
 * for why it is not used).
 *
 * The file is built one image at a time (st_pixel_cache_put_image, any
 * order), then st_pixel_cache_finish writes the header last and maps it.
 *   - kept (a path the user named): DIR/seathru_pixels.tiles, written
 *     through core/st_fs.h (temp file, fsync, rename) and reused by a later
 *     run whose key and image sizes match its header;
 *   - not kept: an anonymous file in DIR, unlinked as soon as it is created
 *     (its descriptor keeps it), so nothing is left behind even when the
 *     run is killed.
 *
 * Reads (gather, get_image) are thread-safe; building is single-threaded. */
#ifndef ST_PIXEL_CACHE_H
#define ST_PIXEL_CACHE_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_image.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Tile side in pixels: 32 x 32 x 3 halves = 6 KB a tile. */
#define ST_PIXEL_TILE 32
/* File name of a kept cache inside its directory. */
#define ST_PIXEL_CACHE_NAME "seathru_pixels.tiles"

typedef struct st_pixel_cache st_pixel_cache;

typedef struct {
  const char *dir;       /* directory of the file (created if missing) */
  int keep;              /* 1: DIR/seathru_pixels.tiles, kept and reused; 0: anonymous, gone when freed */
  uint64_t key;          /* what the pixels depend on; a kept file is reused only when it matches */
} st_pixel_cache_config;

/* Opens a matching kept file (*reused = 1: ready to read) or starts a new
 * file for these image sizes (*reused = 0: put every image, then finish).
 * A kept file that is not a pixel cache, is truncated or has a corrupt
 * header is ST_ERR_FORMAT naming it (it is never overwritten); one with
 * another key or other sizes is rebuilt.  An unusable directory or a full
 * disk is ST_ERR_IO naming the directory and the reason. */
int st_pixel_cache_open(st_pixel_cache **out, const st_pixel_cache_config *cfg, size_t num_images,
                        const int64_t *widths, const int64_t *heights, int *reused);
/* Converts one 3-channel float image of exactly its size into half tiles and
 * writes them.  Values must be finite with |v| <= 65504: ST_ERR_RANGE. */
int st_pixel_cache_put_image(st_pixel_cache *c, size_t image, const st_image *img);
/* Writes the header, commits a kept file, opens it for reading. */
int st_pixel_cache_finish(st_pixel_cache *c);
/* Closes; an unfinished kept file's temp file is removed. */
void st_pixel_cache_free(st_pixel_cache *c);

size_t st_pixel_cache_num_images(const st_pixel_cache *c);
int64_t st_pixel_cache_width(const st_pixel_cache *c, size_t image);
int64_t st_pixel_cache_height(const st_pixel_cache *c, size_t image);
/* Size of the file in bytes (header and padded edge tiles included). */
uint64_t st_pixel_cache_file_bytes(const st_pixel_cache *c);
/* The kept file's path, or a description of the anonymous one. */
const char *st_pixel_cache_path(const st_pixel_cache *c);

/* The tile holding pixel `l` of a w x h image when its pixels are numbered
 * tile by tile (tiles row-major, pixels row-major inside each tile, edge
 * tiles holding only their valid pixels): origin (x0, y0), size tw x th.
 * Drawing l uniformly in [0, w h) picks a tile with probability
 * proportional to its valid pixels. */
void st_pixel_tile_of_index(int64_t w, int64_t h, uint64_t l, uint32_t *x0, uint32_t *y0, uint32_t *tw,
                            uint32_t *th);

/* n samples (image[i], x[i], y[i]) -> r[i], g[i], b[i]; ST_ERR_RANGE naming
 * the first sample out of range; ST_ERR_STATE before finish. */
int st_pixel_cache_gather(const st_pixel_cache *c, size_t n, const uint32_t *image, const uint32_t *x,
                          const uint32_t *y, float *r, float *g, float *b);
/* Decodes one whole image to float RGB (allocates out). */
int st_pixel_cache_get_image(const st_pixel_cache *c, size_t image, st_image *out);

#ifdef __cplusplus
}
#endif
#endif
