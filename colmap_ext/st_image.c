#define _GNU_SOURCE
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_oiio.h"
#include "core/st_error.h"
#include "core/st_fs.h"

#include <ctype.h>
#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

/* ------------------------------------------------------------- basics -- */

int st_encoding_parse(const char *s, st_encoding *out) {
  if (!strcmp(s, "auto")) *out = ST_ENC_AUTO;
  else if (!strcmp(s, "srgb")) *out = ST_ENC_SRGB;
  else if (!strcmp(s, "linear")) *out = ST_ENC_LINEAR;
  else return st_error_set(ST_ERR_ARG, "image encoding '%s': expected auto, srgb or linear", s);
  return ST_OK;
}

const char *st_encoding_name(st_encoding e) {
  switch (e) {
  case ST_ENC_SRGB: return "srgb";
  case ST_ENC_LINEAR: return "linear";
  default: return "auto";
  }
}

int st_image_alloc(st_image *img, int64_t width, int64_t height, int channels) {
  memset(img, 0, sizeof *img);
  if (width <= 0 || height <= 0 || channels <= 0 || channels > 64)
    return st_error_set(ST_ERR_ARG, "image size %lldx%lld with %d channels is invalid", (long long)width,
                        (long long)height, channels);
  if ((uint64_t)width > SIZE_MAX / sizeof(float) / (uint64_t)height / (uint64_t)channels)
    return st_error_set(ST_ERR_NOMEM, "image %lldx%lldx%d too large", (long long)width, (long long)height, channels);
  size_t n = (size_t)width * (size_t)height * (size_t)channels;
  img->pixels = calloc(n, sizeof(float));
  if (!img->pixels)
    return st_error_set(ST_ERR_NOMEM, "out of memory for a %lldx%lldx%d image", (long long)width, (long long)height,
                        channels);
  img->width = width;
  img->height = height;
  img->channels = channels;
  return ST_OK;
}

void st_image_free(st_image *img) {
  if (!img) return;
  free(img->pixels);
  memset(img, 0, sizeof *img);
}

/* --------------------------------------------------------------- sRGB -- */

/* IEC 61966-2-1: decode V <= 0.04045 ? V/12.92 : ((V+0.055)/1.055)^2.4;
 * encode L <= 0.0031308 ? 12.92 L : 1.055 L^(1/2.4) - 0.055.  Double keeps
 * the float results correctly rounded in practice. */
static double srgb_decode(double v) {
  double a = fabs(v);
  double r = a <= 0.04045 ? a / 12.92 : pow((a + 0.055) / 1.055, 2.4);
  return v < 0 ? -r : r;
}

static double srgb_encode(double l) {
  double a = fabs(l);
  double r = a <= 0.0031308 ? a * 12.92 : 1.055 * pow(a, 1.0 / 2.4) - 0.055;
  return l < 0 ? -r : r;
}

float st_srgb_to_linear(float v) { return (float)srgb_decode(v); }
float st_linear_to_srgb(float v) { return (float)srgb_encode(v); }

static float g_srgb8[256];
static pthread_once_t g_srgb8_once = PTHREAD_ONCE_INIT;
static void srgb8_init(void) {
  for (int i = 0; i < 256; i++) g_srgb8[i] = (float)srgb_decode(i / 255.0);
}

const float *st_srgb8_table(void) {
  pthread_once(&g_srgb8_once, srgb8_init);
  return g_srgb8;
}

uint8_t st_linear_to_srgb8(float v) {
  if (!(v > 0)) return 0; /* also NaN */
  if (v >= 1) return 255;
  return (uint8_t)floor(255.0 * srgb_encode(v) + 0.5);
}

/* -------------------------------------------------------------- loading -- */

static int check_readable(const char *path) {
  struct stat st;
  if (stat(path, &st) != 0) return st_error_set(ST_ERR_IO, "%s: cannot open image: %s", path, strerror(errno));
  if (S_ISDIR(st.st_mode)) return st_error_set(ST_ERR_IO, "%s: is a directory, not an image", path);
  if (access(path, R_OK) != 0) return st_error_set(ST_ERR_IO, "%s: cannot read image: %s", path, strerror(errno));
  return ST_OK;
}

/* A PNG must end with the IEND chunk.  Checking this up front reports a
 * truncated PNG without entering OpenImageIO 2.4's PNG reader, whose read
 * callback longjmps past a live std::string on a short read (a leak under
 * ASan, once per bad file). */
static int check_png_complete(const char *path) {
  static const unsigned char sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  static const unsigned char iend[8] = {'I', 'E', 'N', 'D', 0xAE, 0x42, 0x60, 0x82};
  FILE *f = fopen(path, "rb");
  if (!f) return ST_OK; /* the reader reports it */
  unsigned char head[8];
  int rc = ST_OK;
  if (fread(head, 1, 8, f) == 8 && !memcmp(head, sig, 8)) {
    /* Tolerate trailing bytes after IEND (some tools append data). */
    unsigned char tail[4096];
    long size = fseek(f, 0, SEEK_END) == 0 ? ftell(f) : -1;
    long from = size > (long)sizeof tail ? size - (long)sizeof tail : 0;
    size_t got = size > 0 && fseek(f, from, SEEK_SET) == 0 ? fread(tail, 1, sizeof tail, f) : 0;
    if (!memmem(tail, got, iend, sizeof iend))
      rc = st_error_set(ST_ERR_FORMAT, "%s: corrupt or truncated PNG (no IEND chunk at the end)", path);
  }
  fclose(f);
  return rc;
}

static void info_from_spec(st_image_info *info, const st_oiio_spec *s) {
  memset(info, 0, sizeof *info);
  info->width = s->width;
  info->height = s->height;
  info->channels = s->channels;
  info->type = (st_pixel_type)s->type;
  info->bits = s->bits;
  info->is_raw = s->is_raw;
  snprintf(info->format, sizeof info->format, "%s", s->format);
}

int st_image_probe(const char *path, st_image_info *info) {
  int rc = check_readable(path);
  if (rc) return rc;
  st_oiio_spec s;
  if ((rc = st_oiio_probe(path, &s))) return rc;
  info_from_spec(info, &s);
  info->decoded_as = s.type == ST_PIX_UINT8 && !s.is_raw ? ST_ENC_SRGB : ST_ENC_LINEAR;
  return ST_OK;
}

int st_image_load(const char *path, st_encoding enc, int want_channels, st_image *out, st_image_info *info_out) {
  memset(out, 0, sizeof *out);
  int rc = check_readable(path);
  if (rc) return rc;
  st_oiio_spec s;
  void *data = NULL;
  if ((rc = check_png_complete(path))) return rc;
  if ((rc = st_oiio_read(path, &s, &data))) return rc;
  const int sc = s.channels;
  /* Output channel k reads source channel map[k]; -1 means constant 1 (alpha). */
  int n, map[64];
  if (want_channels == -1) {
    n = sc > 64 ? 64 : sc;
    for (int k = 0; k < n; k++) map[k] = k;
  } else if (want_channels == 0 || want_channels == 3) {
    n = 3;
    for (int k = 0; k < 3; k++) map[k] = sc >= 3 ? k : 0;
  } else if (want_channels == 1) {
    n = 1, map[0] = 0;
  } else if (want_channels == 4) {
    n = 4;
    for (int k = 0; k < 3; k++) map[k] = sc >= 3 ? k : 0;
    map[3] = sc >= 4 ? 3 : sc == 2 ? 1 : -1;
  } else if (want_channels > 0 && want_channels <= sc && want_channels <= 64) {
    n = want_channels;
    for (int k = 0; k < n; k++) map[k] = k;
  } else {
    free(data);
    return st_error_set(ST_ERR_ARG, "%s: cannot give %d channels from an image with %d", path, want_channels, sc);
  }
  int srgb = enc == ST_ENC_SRGB || (enc == ST_ENC_AUTO && s.type == ST_PIX_UINT8 && !s.is_raw);
  rc = st_image_alloc(out, s.width, s.height, n);
  if (rc) {
    free(data);
    return st_error_wrap(rc, "%s", path);
  }
  /* Which source channels carry colour (decoded) rather than alpha/extra. */
  int colour[64];
  for (int k = 0; k < n; k++) colour[k] = map[k] >= 0 && (sc <= 2 ? map[k] == 0 : map[k] < 3);
  const size_t np = (size_t)s.width * (size_t)s.height;
  const float *tab = st_srgb8_table();
  float *px = out->pixels;
  for (int k = 0; k < n; k++) {
    const int c = map[k];
    const int dec = srgb && colour[k];
    if (c < 0) {
      for (size_t i = 0; i < np; i++) px[i * (size_t)n + (size_t)k] = 1.0f;
      continue;
    }
    if (s.type == ST_PIX_UINT8) {
      const uint8_t *d = data;
      for (size_t i = 0; i < np; i++) {
        uint8_t v = d[i * (size_t)sc + (size_t)c];
        px[i * (size_t)n + (size_t)k] = dec ? tab[v] : (float)v / 255.0f;
      }
    } else if (s.type == ST_PIX_UINT16) {
      const uint16_t *d = data;
      for (size_t i = 0; i < np; i++) {
        float v = (float)d[i * (size_t)sc + (size_t)c] / 65535.0f;
        px[i * (size_t)n + (size_t)k] = dec ? st_srgb_to_linear(v) : v;
      }
    } else {
      const float *d = data;
      for (size_t i = 0; i < np; i++) {
        float v = d[i * (size_t)sc + (size_t)c];
        px[i * (size_t)n + (size_t)k] = dec ? st_srgb_to_linear(v) : v;
      }
    }
  }
  free(data);
  if (info_out) {
    info_from_spec(info_out, &s);
    info_out->decoded_as = srgb ? ST_ENC_SRGB : ST_ENC_LINEAR;
  }
  return ST_OK;
}

/* -------------------------------------------------------------- writing -- */

static atomic_uint g_img_tmp_counter;

/* "dir/name.png" -> "dir/.name.png.tmp-PID-N.EXT": hidden, unique, and ending
 * in the extension OpenImageIO needs to pick the writer. */
static int tmp_image_path(char *tmp, size_t cap, const char *path, const char *ext) {
  const char *slash = strrchr(path, '/');
  int dirlen = slash ? (int)(slash - path + 1) : 0;
  const char *base = slash ? slash + 1 : path;
  if (!*base) return st_error_set(ST_ERR_ARG, "%s: image path names a directory", path);
  int n = snprintf(tmp, cap, "%.*s.%s.tmp-%d-%u%s", dirlen, path, base, (int)getpid(),
                   atomic_fetch_add(&g_img_tmp_counter, 1), ext);
  if (n < 0 || (size_t)n >= cap) return st_error_set(ST_ERR_ARG, "%s: path too long", path);
  return ST_OK;
}

static int write_atomic(const char *path, const char *ext, const st_image *img, int in_type, int file_type,
                        const void *data) {
  if (!img || !img->pixels || img->width <= 0 || img->height <= 0 || img->channels <= 0)
    return st_error_set(ST_ERR_ARG, "%s: empty image", path);
  if (img->width > INT32_MAX || img->height > INT32_MAX)
    return st_error_set(ST_ERR_ARG, "%s: image too large for the writer", path);
  char tmp[4096];
  int rc = tmp_image_path(tmp, sizeof tmp, path, ext);
  if (rc) return rc;
  rc = st_oiio_write(tmp, img->width, img->height, img->channels, in_type, file_type, data);
  if (!rc) {
    int fd = open(tmp, O_RDONLY);
    if (fd < 0) {
      rc = st_error_set(ST_ERR_IO, "%s: cannot reopen temp file %s: %s", path, tmp, strerror(errno));
    } else {
      if (fsync(fd) != 0 && errno != EINVAL)
        rc = st_error_set(ST_ERR_IO, "%s: fsync failed: %s", path, strerror(errno));
      close(fd);
    }
  }
  if (!rc && rename(tmp, path) != 0) rc = st_error_set(ST_ERR_IO, "%s: rename failed: %s", path, strerror(errno));
  if (rc) unlink(tmp);
  return rc;
}

int st_image_write_exr(const char *path, const st_image *img, int half) {
  return write_atomic(path, ".exr", img, ST_PIX_FLOAT, half ? ST_PIX_HALF : ST_PIX_FLOAT, img ? img->pixels : NULL);
}

int st_image_write_tiff_float(const char *path, const st_image *img) {
  return write_atomic(path, ".tif", img, ST_PIX_FLOAT, ST_PIX_FLOAT, img ? img->pixels : NULL);
}

static int write_png_int(const char *path, const st_image *img, int bits16) {
  if (!img || !img->pixels) return st_error_set(ST_ERR_ARG, "%s: empty image", path);
  if (img->channels > 4) return st_error_set(ST_ERR_ARG, "%s: PNG holds at most 4 channels, image has %d", path, img->channels);
  size_t n = (size_t)img->width * (size_t)img->height * (size_t)img->channels;
  void *buf = malloc(n * (bits16 ? 2 : 1));
  if (!buf) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  const int nc = img->channels;
  /* Colour channels are encoded; a trailing alpha (2 or 4 channels) is linear. */
  const int alpha = nc == 2 || nc == 4 ? nc - 1 : -1;
  for (size_t i = 0; i < n; i++) {
    float v = img->pixels[i];
    int is_alpha = (int)(i % (size_t)nc) == alpha;
    if (bits16) {
      float c = v > 0 ? (v < 1 ? v : 1) : 0; /* NaN -> 0 */
      ((uint16_t *)buf)[i] = (uint16_t)lrintf(c * 65535.0f);
    } else if (is_alpha) {
      float c = v > 0 ? (v < 1 ? v : 1) : 0;
      ((uint8_t *)buf)[i] = (uint8_t)lrintf(c * 255.0f);
    } else {
      ((uint8_t *)buf)[i] = st_linear_to_srgb8(v);
    }
  }
  int t = bits16 ? ST_PIX_UINT16 : ST_PIX_UINT8;
  int rc = write_atomic(path, ".png", img, t, t, buf);
  free(buf);
  return rc;
}

int st_image_write_png8(const char *path, const st_image *img) { return write_png_int(path, img, 0); }
int st_image_write_png16(const char *path, const st_image *img) { return write_png_int(path, img, 1); }

/* ---------------------------------------------------- linear image paths -- */

static const char *const k_exts[] = {"png", "tif", "tiff", "exr", "dng", "jpg", "jpeg", "cr2", "cr3", "nef",
                                     "nrw", "arw", "orf", "rw2", "raf", "pef", "srw", "raw", "3fr", "iiq"};
#define K_NEXT (sizeof k_exts / sizeof k_exts[0])

static int ext_supported(const char *ext) {
  for (size_t i = 0; i < K_NEXT; i++)
    if (!strcasecmp(ext, k_exts[i])) return 1;
  return 0;
}

int st_image_supported_ext(const char *path) {
  const char *slash = strrchr(path, '/');
  const char *base = slash ? slash + 1 : path;
  const char *dot = strrchr(base, '.');
  return dot && dot != base && ext_supported(dot + 1);
}

/* Files in dir named STEM.EXT (EXT supported); appends matches to `found`. */
static int scan_dir(const char *dir, const char *stem, char found[][4096], int *nfound, int max_found) {
  DIR *d = opendir(dir);
  if (!d) return 0;
  size_t sl = strlen(stem);
  struct dirent *e;
  while ((e = readdir(d))) {
    const char *name = e->d_name;
    if (strncmp(name, stem, sl) != 0 || name[sl] != '.' || strchr(name + sl + 1, '.')) continue;
    if (!ext_supported(name + sl + 1)) continue;
    char full[4096];
    if (st_path_join(full, sizeof full, dir, name)) continue;
    struct stat st;
    if (stat(full, &st) != 0 || !S_ISREG(st.st_mode)) continue;
    if (*nfound < max_found) snprintf(found[*nfound], 4096, "%s", full);
    (*nfound)++;
  }
  closedir(d);
  return 0;
}

int st_image_resolve_linear(const char *dir, const char *image_name, char *out, size_t cap) {
  if (!dir || !*dir) return st_error_set(ST_ERR_ARG, "linear image path is empty");
  if (!st_is_dir(dir)) return st_error_set(ST_ERR_IO, "linear image path %s: not a directory", dir);
  char stem[1024];
  st_path_stem(stem, sizeof stem, image_name);
  if (!stem[0]) return st_error_set(ST_ERR_ARG, "image name '%s' has no file name", image_name);
  const char *slash = strrchr(image_name, '/');
  char sub[4096] = "";
  if (slash && slash != image_name) {
    snprintf(sub, sizeof sub, "%s%s%.*s", dir, dir[strlen(dir) - 1] == '/' ? "" : "/", (int)(slash - image_name),
             image_name);
  }
  const char *places[2] = {sub[0] ? sub : NULL, dir};
  char found[4][4096];
  for (int pi = 0; pi < 2; pi++) {
    if (!places[pi]) continue;
    int nfound = 0;
    scan_dir(places[pi], stem, found, &nfound, 4);
    if (nfound == 1) {
      if ((size_t)snprintf(out, cap, "%s", found[0]) >= cap) return st_error_set(ST_ERR_ARG, "%s: path too long", found[0]);
      return ST_OK;
    }
    if (nfound > 1)
      return st_error_set(ST_ERR_FORMAT, "linear image for '%s' is ambiguous: %d files in %s named %s.* (%s, %s%s)",
                          image_name, nfound, places[pi], stem, found[0], found[1], nfound > 2 ? ", ..." : "");
  }
  char exts[256] = "";
  for (size_t i = 0; i < K_NEXT; i++) {
    strcat(exts, k_exts[i]);
    if (i + 1 < K_NEXT) strcat(exts, ",");
  }
  if (sub[0])
    return st_error_set(ST_ERR_IO, "no linear image for '%s': searched %s/%s.{%s} and %s/%s.{...} (any case)",
                        image_name, sub, stem, exts, dir, stem);
  return st_error_set(ST_ERR_IO, "no linear image for '%s': searched %s/%s.{%s} (any case)", image_name, dir, stem,
                      exts);
}

int st_image_check_size(const char *path, int64_t width, int64_t height, const st_camera *cam) {
  if (!cam) return st_error_set(ST_ERR_ARG, "%s: no camera to check the image size against", path);
  if (width < 0 || height < 0 || (uint64_t)width != cam->width || (uint64_t)height != cam->height)
    return st_error_set(ST_ERR_FORMAT, "%s: image is %lldx%lld but camera %u is %llux%llu", path, (long long)width,
                        (long long)height, cam->camera_id, (unsigned long long)cam->width,
                        (unsigned long long)cam->height);
  return ST_OK;
}
