/* libFuzzer target: COLMAP text model parsers from memory.  The first byte
 * picks cameras / images / points3D; the rest is the file.  Whatever parses
 * must write back in COLMAP's text format and parse again to bitwise the
 * same records, and that text must be a fixed point of write(parse()). */
#define _GNU_SOURCE
#include "colmap_ext/st_model.h"


#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int parse(int part, const uint8_t *b, size_t n, st_model *m) {
  if (part == 0) return st_model_parse_cameras(b, n, ST_MODEL_TXT, "fuzz", &m->cameras, &m->num_cameras);
  if (part == 1) return st_model_parse_images(b, n, ST_MODEL_TXT, "fuzz", 0, &m->images, &m->num_images);
  return st_model_parse_points3D(b, n, ST_MODEL_TXT, "fuzz", &m->points, &m->num_points);
}

static char *emit(const st_model *m, int part, size_t *n) {
  char *out = NULL;
  FILE *f = open_memstream(&out, n);
  if (!f) abort();
  int rc = st_model_write_part(f, m, (st_model_part)part, ST_MODEL_TXT, 0);
  fclose(f);
  if (rc != 0) {
    free(out);
    return NULL;
  }
  return out;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  if (size < 1) return 0;
  int part = data[0] % 3;
  st_model m = {0};
  if (parse(part, data + 1, size - 1, &m) != 0) return 0;
  size_t n1 = 0, n2 = 0;
  char *t1 = emit(&m, part, &n1);
  if (t1) { /* a name that text cannot carry is refused by the writer, not mangled */
    st_model r = {0};
    if (parse(part, (const uint8_t *)t1, n1, &r) != 0) abort();
    char *t2 = emit(&r, part, &n2);
    if (!t2 || n1 != n2 || memcmp(t1, t2, n1) != 0) abort();
    /* and the binary form of both parses is identical */
    char *b1 = NULL, *b2 = NULL;
    size_t l1 = 0, l2 = 0;
    FILE *f1 = open_memstream(&b1, &l1), *f2 = open_memstream(&b2, &l2);
    if (!f1 || !f2) abort();
    if (st_model_write_part(f1, &m, (st_model_part)part, ST_MODEL_BIN, 0) ||
        st_model_write_part(f2, &r, (st_model_part)part, ST_MODEL_BIN, 0))
      abort();
    fclose(f1), fclose(f2);
    if (l1 != l2 || memcmp(b1, b2, l1) != 0) abort();
    free(b1), free(b2), free(t2);
    st_model_free(&r);
  }
  free(t1);
  st_model_free(&m);
  return 0;
}
