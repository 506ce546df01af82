/* libFuzzer target: COLMAP binary model parsers from memory.  The first byte
 * picks cameras / images / points3D; the rest is the file.  Whatever parses
 * must write back and parse again to bitwise the same records. */
#define _GNU_SOURCE
#include "colmap_ext/st_model.h"


#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int parse(int part, const uint8_t *b, size_t n, st_model *m) {
  if (part == 0) return st_model_parse_cameras(b, n, ST_MODEL_BIN, "fuzz", &m->cameras, &m->num_cameras);
  if (part == 1) return st_model_parse_images(b, n, ST_MODEL_BIN, "fuzz", 0, &m->images, &m->num_images);
  return st_model_parse_points3D(b, n, ST_MODEL_BIN, "fuzz", &m->points, &m->num_points);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  if (size < 1) return 0;
  int part = data[0] % 3;
  st_model m = {0};
  if (parse(part, data + 1, size - 1, &m) != 0) return 0;
  char *out = NULL;
  size_t outn = 0;
  FILE *f = open_memstream(&out, &outn);
  if (!f) abort();
  if (st_model_write_part(f, &m, (st_model_part)part, ST_MODEL_BIN, 0) != 0) abort();
  fclose(f);
  /* Cameras and points3D are kept bit for bit; images too, except that a
   * quaternion noticeably off unit norm was normalised on the read, so only
   * the size must match there.  Either way write(parse()) is a fixed point. */
  if (outn != size - 1 || (part != 1 && memcmp(out, data + 1, outn) != 0)) abort();
  st_model r = {0};
  if (parse(part, (const uint8_t *)out, outn, &r) != 0) abort();
  char *out2 = NULL;
  size_t outn2 = 0;
  f = open_memstream(&out2, &outn2);
  if (!f || st_model_write_part(f, &r, (st_model_part)part, ST_MODEL_BIN, 0) != 0) abort();
  fclose(f);
  if (outn2 != outn || memcmp(out, out2, outn) != 0) abort();
  free(out2);
  st_model_free(&r);
  free(out);
  st_model_free(&m);
  return 0;
}
