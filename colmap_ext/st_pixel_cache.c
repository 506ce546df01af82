#define _GNU_SOURCE
#include "colmap_ext/st_pixel_cache.h"

#include "colmap_ext/st_pixels.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_half.h"

#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#define T ST_PIXEL_TILE
#define TILE_HALVES ((size_t)T * T * 3)
#define TILE_BYTES (TILE_HALVES * sizeof(uint16_t))
/* Tile data starts page-aligned after the header and the image table. */
#define DATA_ALIGN 4096u

/* File layout (host byte order; the version field doubles as a check):
 *   file_header, then num_images file_image records, zero padding to
 *   data_offset, then every image's tiles (tiles row-major per image,
 *   images in order), each TILE_BYTES: pixels row-major with a row stride
 *   of T, edge tiles zero-padded so every tile sits at a computed offset. */
static const char k_magic[8] = {'S', 'T', 'P', 'I', 'X', 'T', 'L', '1'};
enum { FILE_VERSION = 1 };

typedef struct {
  char magic[8];
  uint32_t version, tile;
  uint64_t key, num_images, num_tiles, data_offset, file_bytes;
  uint64_t checksum; /* FNV-1a over this header (checksum zero) and the image table */
} file_header;

typedef struct {
  int64_t width, height;
} file_image;

typedef struct {
  int64_t w, h;
  uint64_t tile0;         /* index of the image's first tile in the file */
  uint32_t tiles_x, tiles_y;
} image_geom;

struct st_pixel_cache {
  char *path;        /* kept file, or "DIR/(anonymous)" for messages */
  int keep;
  uint64_t key;
  size_t num_images;
  image_geom *im;
  uint64_t num_tiles, data_offset, file_bytes;
  /* building */
  st_afile *af;      /* kept: the temp file beside path */
  int fd;            /* the file being written (-1 when none) */
  uint16_t *row;     /* one tile row of the widest image */
  /* reading */
  int rfd;           /* the finished file, read with pread (-1 before) */
};

static uint64_t fnv(uint64_t h, const void *p, size_t n) {
  const uint8_t *b = p;
  for (size_t i = 0; i < n; i++) h = (h ^ b[i]) * 1099511628211ULL;
  return h;
}

static uint64_t header_checksum(const file_header *fh, const file_image *tab, size_t n) {
  file_header z = *fh;
  z.checksum = 0;
  return fnv(fnv(1469598103934665603ULL, &z, sizeof z), tab, n * sizeof *tab);
}

void st_pixel_tile_of_index(int64_t w, int64_t h, uint64_t l, uint32_t *x0, uint32_t *y0, uint32_t *tw,
                            uint32_t *th) {
  /* every tile row but the last is T rows tall, and inside a tile row every
   * tile but the last is T columns wide, so two divisions locate the tile */
  uint64_t ty = l / ((uint64_t)T * (uint64_t)w);
  uint64_t rows = (uint64_t)h - ty * T < T ? (uint64_t)h - ty * T : T;
  uint64_t rem = l - ty * T * (uint64_t)w;
  uint64_t tx = rem / (T * rows);
  uint64_t cols = (uint64_t)w - tx * T < T ? (uint64_t)w - tx * T : T;
  *x0 = (uint32_t)(tx * T);
  *y0 = (uint32_t)(ty * T);
  *tw = (uint32_t)cols;
  *th = (uint32_t)rows;
}

void st_pixel_cache_free(st_pixel_cache *c) {
  if (!c) return;
  if (c->rfd >= 0) close(c->rfd);
  if (c->af) st_afile_abort(c->af); /* closes fd too */
  else if (c->fd >= 0) close(c->fd);
  free(c->row);
  free(c->im);
  free(c->path);
  free(c);
}

/* Keeps fd for reading.  Reads are pread calls, not a memory mapping: on
 * kernels with large page-cache folios a fault maps a whole folio (up to
 * 2 MB) into the process, so a mapping's RSS grew by ~100 KB per 6 KB tile
 * touched (measured, docs/benchmarks.md); pread copies just the tile, and
 * the page cache alone keeps what was read. */
static void use_for_reading(st_pixel_cache *c, int fd) {
  /* tiles are drawn at random: read-ahead would fetch neighbours never used */
  posix_fadvise(fd, 0, 0, POSIX_FADV_RANDOM);
  c->rfd = fd;
}

/* 1: the kept file matches and is mapped; 0: stale, rebuild it; <0: error. */
static int try_reuse(st_pixel_cache *c) {
  int fd = open(c->path, O_RDONLY | O_CLOEXEC);
  if (fd < 0) return st_error_set(ST_ERR_IO, "%s: cannot open the pixel cache: %s", c->path, strerror(errno));
  int rc = 0;
  file_image *tab = NULL;
  struct stat st;
  file_header fh;
  if (fstat(fd, &st)) {
    rc = st_error_set(ST_ERR_IO, "%s: cannot stat the pixel cache: %s", c->path, strerror(errno));
    goto done;
  }
  memset(&fh, 0, sizeof fh);
  ssize_t got = pread(fd, &fh, sizeof fh, 0);
  if (got < (ssize_t)sizeof k_magic || memcmp(fh.magic, k_magic, sizeof k_magic)) {
    /* not ours: never overwrite a file seathru did not write */
    rc = st_error_set(ST_ERR_FORMAT, "%s: not a seathru pixel cache (bad magic); remove it or name another directory",
                      c->path);
    goto done;
  }
  if (got != (ssize_t)sizeof fh) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: truncated pixel cache (%lld bytes, no whole header); remove it to rebuild",
                      c->path, (long long)st.st_size);
    goto done;
  }
  if (fh.version != FILE_VERSION || fh.tile != T) goto done; /* another layout: rebuild */
  uint64_t table = fh.num_images * sizeof(file_image);
  if (fh.num_images > ((uint64_t)st.st_size - sizeof fh) / sizeof(file_image)) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: truncated pixel cache (%lld bytes, header names %llu images)", c->path,
                      (long long)st.st_size, (unsigned long long)fh.num_images);
    goto done;
  }
  tab = malloc(table ? table : 1);
  if (!tab) {
    rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", c->path);
    goto done;
  }
  if (pread(fd, tab, table, sizeof fh) != (ssize_t)table) {
    rc = st_error_set(ST_ERR_IO, "%s: cannot read the image table: %s", c->path, strerror(errno));
    goto done;
  }
  if (header_checksum(&fh, tab, fh.num_images) != fh.checksum) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: corrupt pixel cache header (checksum mismatch); remove it to rebuild",
                      c->path);
    goto done;
  }
  if (fh.file_bytes != (uint64_t)st.st_size || fh.data_offset < sizeof fh + table ||
      fh.num_tiles > (fh.file_bytes - fh.data_offset) / TILE_BYTES ||
      fh.data_offset + fh.num_tiles * TILE_BYTES != fh.file_bytes) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: truncated pixel cache (%lld bytes, its header says %llu); remove it to rebuild",
                      c->path, (long long)st.st_size, (unsigned long long)fh.file_bytes);
    goto done;
  }
  int same = fh.key == c->key && fh.num_images == c->num_images && fh.num_tiles == c->num_tiles &&
             fh.data_offset == c->data_offset;
  for (size_t i = 0; same && i < c->num_images; i++)
    same = tab[i].width == c->im[i].w && tab[i].height == c->im[i].h;
  if (!same) goto done; /* another dataset or changed images: rebuild */
  use_for_reading(c, fd);
  fd = -1;
  rc = 1;
done:
  free(tab);
  if (fd >= 0) close(fd);
  return rc;
}

static int write_all(const st_pixel_cache *c, const void *buf, size_t n, uint64_t off) {
  const uint8_t *p = buf;
  while (n) {
    ssize_t w = pwrite(c->fd, p, n, (off_t)off);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0)
      return st_error_set(ST_ERR_IO, "%s: writing the pixel cache failed: %s", c->path,
                          w < 0 ? strerror(errno) : "no progress");
    p += w, n -= (size_t)w, off += (uint64_t)w;
  }
  return ST_OK;
}

static int start_build(st_pixel_cache *c, const char *dir) {
  int rc;
  if (c->keep) {
    if ((rc = st_afile_open(&c->af, c->path))) return st_error_wrap(rc, "pixel cache");
    c->fd = fileno(st_afile_fp(c->af));
  } else {
    size_t n = strlen(dir) + 32;
    char *tmpl = malloc(n);
    if (!tmpl) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", dir);
    snprintf(tmpl, n, "%s/.seathru_pixels-XXXXXX", dir);
    c->fd = mkostemp(tmpl, O_CLOEXEC);
    int e = errno;
    /* unlinked at once: the mapping keeps the data alive, and a killed run
     * leaves nothing behind */
    if (c->fd >= 0) unlink(tmpl);
    free(tmpl);
    if (c->fd < 0) return st_error_set(ST_ERR_IO, "%s: cannot create the pixel cache: %s", dir, strerror(e));
  }
  /* reserve the space now, so a full disk fails before minutes of decoding */
  int e = posix_fallocate(c->fd, 0, (off_t)c->file_bytes);
  if (e == EOPNOTSUPP || e == EINVAL) e = ftruncate(c->fd, (off_t)c->file_bytes) ? errno : 0;
  if (e)
    return st_error_set(ST_ERR_IO, "%s: pixel cache needs %.2f GB: %s", c->path, (double)c->file_bytes / 1e9,
                        strerror(e));
  return ST_OK;
}

int st_pixel_cache_open(st_pixel_cache **out, const st_pixel_cache_config *cfg, size_t num_images,
                        const int64_t *widths, const int64_t *heights, int *reused) {
  *out = NULL;
  *reused = 0;
  if (!cfg->dir || !cfg->dir[0]) return st_error_set(ST_ERR_ARG, "pixel cache: no directory given");
  if (num_images == 0 || num_images > UINT32_MAX)
    return st_error_set(ST_ERR_ARG, "pixel cache: %zu images (1 to 2^32-1)", num_images);
  st_pixel_cache *c = calloc(1, sizeof *c);
  if (!c) return st_error_set(ST_ERR_NOMEM, "pixel cache: out of memory");
  c->fd = c->rfd = -1;
  c->keep = cfg->keep;
  c->key = cfg->key;
  c->num_images = num_images;
  size_t plen = strlen(cfg->dir) + sizeof ST_PIXEL_CACHE_NAME + 16;
  c->path = malloc(plen);
  c->im = malloc(num_images * sizeof *c->im);
  int rc = ST_OK;
  if (!c->path || !c->im) {
    rc = st_error_set(ST_ERR_NOMEM, "pixel cache: out of memory");
    goto fail;
  }
  snprintf(c->path, plen, "%s/%s", cfg->dir, c->keep ? ST_PIXEL_CACHE_NAME : "(anonymous)");
  uint64_t tiles = 0, max_tx = 0;
  for (size_t i = 0; i < num_images; i++) {
    int64_t w = widths[i], h = heights[i];
    if (w <= 0 || h <= 0 || w > UINT32_MAX || h > UINT32_MAX) {
      rc = st_error_set(ST_ERR_ARG, "pixel cache: image %zu has invalid size %lldx%lld", i, (long long)w, (long long)h);
      goto fail;
    }
    image_geom *g = &c->im[i];
    g->w = w, g->h = h;
    g->tiles_x = (uint32_t)((w + T - 1) / T);
    g->tiles_y = (uint32_t)((h + T - 1) / T);
    g->tile0 = tiles;
    tiles += (uint64_t)g->tiles_x * g->tiles_y;
    if (g->tiles_x > max_tx) max_tx = g->tiles_x;
  }
  c->num_tiles = tiles;
  uint64_t head = sizeof(file_header) + num_images * sizeof(file_image);
  c->data_offset = (head + DATA_ALIGN - 1) / DATA_ALIGN * DATA_ALIGN;
  if (tiles > (uint64_t)(INT64_MAX / 2 - (int64_t)c->data_offset) / TILE_BYTES) {
    rc = st_error_set(ST_ERR_NOMEM, "pixel cache: %llu tiles do not fit in a file", (unsigned long long)tiles);
    goto fail;
  }
  c->file_bytes = c->data_offset + tiles * TILE_BYTES;

  if ((rc = st_mkdirs(cfg->dir))) {
    rc = st_error_wrap(ST_ERR_IO, "pixel cache directory %s", cfg->dir);
    goto fail;
  }
  if (c->keep && st_path_exists(c->path)) {
    rc = try_reuse(c);
    if (rc < 0) goto fail;
    if (rc == 1) {
      *reused = 1;
      *out = c;
      return ST_OK;
    }
  }
  c->row = malloc((size_t)max_tx * TILE_BYTES);
  if (!c->row) {
    rc = st_error_set(ST_ERR_NOMEM, "pixel cache: out of memory");
    goto fail;
  }
  if ((rc = start_build(c, cfg->dir))) goto fail;
  *out = c;
  return ST_OK;
fail:
  st_pixel_cache_free(c);
  return rc;
}

int st_pixel_cache_put_image(st_pixel_cache *c, size_t i, const st_image *img) {
  if (c->fd < 0 || c->rfd >= 0) return st_error_set(ST_ERR_STATE, "%s: pixel cache is not being built", c->path);
  if (i >= c->num_images)
    return st_error_set(ST_ERR_RANGE, "%s: image %zu out of range (%zu images)", c->path, i, c->num_images);
  const image_geom *g = &c->im[i];
  if (img->channels != 3 || img->width != g->w || img->height != g->h)
    return st_error_set(ST_ERR_ARG, "%s: image %zu is %lldx%lld with %d channels, expected %lldx%lld RGB", c->path, i,
                        (long long)img->width, (long long)img->height, img->channels, (long long)g->w,
                        (long long)g->h);
  size_t n = (size_t)(g->w * g->h) * 3;
  for (size_t k = 0; k < n; k++) {
    /* what half cannot hold would become Inf/NaN in the training losses */
    if (!(fabsf(img->pixels[k]) <= 65504.0f)) {
      size_t px = k / 3;
      return st_error_set(ST_ERR_RANGE, "image %zu pixel (%lld, %lld) channel %zu = %g is not finite or exceeds 65504",
                          i, (long long)(px % (size_t)g->w), (long long)(px / (size_t)g->w), k % 3,
                          (double)img->pixels[k]);
    }
  }
  size_t row_bytes = (size_t)g->tiles_x * TILE_BYTES;
  for (uint32_t ty = 0; ty < g->tiles_y; ty++) {
    memset(c->row, 0, row_bytes); /* edge tiles' padding */
    int64_t y0 = (int64_t)ty * T, y1 = y0 + T < g->h ? y0 + T : g->h;
    for (int64_t y = y0; y < y1; y++)
      for (uint32_t tx = 0; tx < g->tiles_x; tx++) {
        int64_t x0 = (int64_t)tx * T, tw = g->w - x0 < T ? g->w - x0 : T;
        uint16_t *dst = c->row + (size_t)tx * TILE_HALVES + (size_t)(y - y0) * T * 3;
        st_half_from_float(dst, img->pixels + ((size_t)y * (size_t)g->w + (size_t)x0) * 3, (size_t)tw * 3,
                           ST_HALF_AUTO);
      }
    int rc = write_all(c, c->row, row_bytes, c->data_offset + (g->tile0 + (uint64_t)ty * g->tiles_x) * TILE_BYTES);
    if (rc) return rc;
  }
  return ST_OK;
}

int st_pixel_cache_finish(st_pixel_cache *c) {
  if (c->fd < 0 || c->rfd >= 0) return st_error_set(ST_ERR_STATE, "%s: pixel cache is not being built", c->path);
  size_t hb = sizeof(file_header) + c->num_images * sizeof(file_image);
  uint8_t *head = calloc(1, hb);
  if (!head) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", c->path);
  file_header fh;
  memset(&fh, 0, sizeof fh);
  memcpy(fh.magic, k_magic, sizeof k_magic);
  fh.version = FILE_VERSION;
  fh.tile = T;
  fh.key = c->key;
  fh.num_images = c->num_images;
  fh.num_tiles = c->num_tiles;
  fh.data_offset = c->data_offset;
  fh.file_bytes = c->file_bytes;
  file_image *tab = (file_image *)(void *)(head + sizeof fh);
  for (size_t i = 0; i < c->num_images; i++) tab[i].width = c->im[i].w, tab[i].height = c->im[i].h;
  fh.checksum = header_checksum(&fh, tab, c->num_images);
  memcpy(head, &fh, sizeof fh);
  /* the header goes last: a file cut short while building never looks valid */
  int rc = write_all(c, head, hb, 0);
  free(head);
  if (rc) return rc;
  free(c->row);
  c->row = NULL;
  if (c->keep) {
    st_afile *af = c->af;
    c->af = NULL;
    c->fd = -1;
    if ((rc = st_afile_commit(af))) return st_error_wrap(rc, "pixel cache");
    int fd = open(c->path, O_RDONLY | O_CLOEXEC);
    if (fd < 0) return st_error_set(ST_ERR_IO, "%s: cannot open the pixel cache: %s", c->path, strerror(errno));
    use_for_reading(c, fd);
    return ST_OK;
  }
  /* the anonymous file's only name is gone: its descriptor is the file */
  use_for_reading(c, c->fd);
  c->fd = -1;
  return ST_OK;
}

size_t st_pixel_cache_num_images(const st_pixel_cache *c) { return c->num_images; }
int64_t st_pixel_cache_width(const st_pixel_cache *c, size_t i) { return i < c->num_images ? c->im[i].w : 0; }
int64_t st_pixel_cache_height(const st_pixel_cache *c, size_t i) { return i < c->num_images ? c->im[i].h : 0; }
uint64_t st_pixel_cache_file_bytes(const st_pixel_cache *c) { return c->file_bytes; }
const char *st_pixel_cache_path(const st_pixel_cache *c) { return c->path; }

/* Byte offset of a tile in the file. */
static inline uint64_t tile_offset(const st_pixel_cache *c, const image_geom *g, uint32_t tx, uint32_t ty) {
  return c->data_offset + (g->tile0 + (uint64_t)ty * g->tiles_x + tx) * TILE_BYTES;
}

static int read_all(const st_pixel_cache *c, void *buf, size_t n, uint64_t off) {
  uint8_t *p = buf;
  while (n) {
    ssize_t r = pread(c->rfd, p, n, (off_t)off);
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0)
      return st_error_set(ST_ERR_IO, "%s: reading the pixel cache failed: %s", c->path,
                          r < 0 ? strerror(errno) : "unexpected end of file");
    p += r, n -= (size_t)r, off += (uint64_t)r;
  }
  return ST_OK;
}

int st_pixel_cache_gather(const st_pixel_cache *c, size_t n, const uint32_t *image, const uint32_t *x,
                          const uint32_t *y, float *r, float *g, float *b) {
  if (c->rfd < 0) return st_error_set(ST_ERR_STATE, "%s: pixel cache not finished", c->path);
  /* samples of one tile come together (the sampler's order): one read each */
  uint16_t tile[TILE_HALVES];
  uint64_t have = UINT64_MAX;
  for (size_t k = 0; k < n; k++) {
    if (image[k] >= c->num_images || x[k] >= c->im[image[k]].w || y[k] >= c->im[image[k]].h)
      return st_error_set(ST_ERR_RANGE, "%s: gather sample %zu: pixel (%u, %u) of image %u out of range (%zu images)",
                          c->path, k, x[k], y[k], image[k], c->num_images);
    uint64_t off = tile_offset(c, &c->im[image[k]], x[k] / T, y[k] / T);
    if (off != have) {
      int rc = read_all(c, tile, TILE_BYTES, off);
      if (rc) return rc;
      have = off;
    }
    const uint16_t *h = tile + ((size_t)(y[k] % T) * T + x[k] % T) * 3;
    r[k] = st_f16_to_f32(h[0]);
    g[k] = st_f16_to_f32(h[1]);
    b[k] = st_f16_to_f32(h[2]);
  }
  return ST_OK;
}

int st_pixel_cache_get_image(const st_pixel_cache *c, size_t i, st_image *out) {
  if (c->rfd < 0) return st_error_set(ST_ERR_STATE, "%s: pixel cache not finished", c->path);
  if (i >= c->num_images)
    return st_error_set(ST_ERR_RANGE, "%s: image %zu out of range (%zu images)", c->path, i, c->num_images);
  const image_geom *g = &c->im[i];
  uint16_t *row = malloc((size_t)g->tiles_x * TILE_BYTES); /* one tile row: contiguous in the file */
  if (!row) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", c->path);
  int rc = st_image_alloc(out, g->w, g->h, 3);
  for (uint32_t ty = 0; !rc && ty < g->tiles_y; ty++) {
    if ((rc = read_all(c, row, (size_t)g->tiles_x * TILE_BYTES, tile_offset(c, g, 0, ty)))) break;
    int64_t y0 = (int64_t)ty * T, y1 = y0 + T < g->h ? y0 + T : g->h;
    for (int64_t y = y0; y < y1; y++)
      for (uint32_t tx = 0; tx < g->tiles_x; tx++) {
        int64_t x0 = (int64_t)tx * T, tw = g->w - x0 < T ? g->w - x0 : T;
        const uint16_t *src = row + (size_t)tx * TILE_HALVES + (size_t)(y - y0) * T * 3;
        st_half_to_float(out->pixels + ((size_t)y * (size_t)g->w + (size_t)x0) * 3, src, (size_t)tw * 3,
                         ST_HALF_AUTO);
      }
  }
  free(row);
  if (rc) st_image_free(out);
  return rc;
}
