/* libFuzzer target for the JSON reader: any input either fails with a
 * message or parses; a parsed tree written back with the writer must parse to
 * an identical tree (numbers bit-exact, strings byte-exact). */
#include "core/st_error.h"
#include "core/st_json.h"

#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static void emit(st_json_writer *w, const st_json *v) {
  switch (st_json_type_of(v)) {
  case ST_JSON_NULL: st_jw_null(w); break;
  case ST_JSON_BOOL: st_jw_bool(w, v->boolean); break;
  case ST_JSON_NUMBER: st_jw_number(w, v->u.num); break;
  case ST_JSON_STRING: st_jw_string_n(w, v->u.str, v->n); break;
  case ST_JSON_ARRAY:
    st_jw_begin_array(w);
    for (size_t i = 0; i < st_json_len(v); i++) emit(w, st_json_at(v, i));
    st_jw_end_array(w);
    break;
  case ST_JSON_OBJECT:
    st_jw_begin_object(w);
    for (size_t i = 0; i < st_json_len(v); i++) {
      const st_json *m = st_json_at(v, i);
      st_jw_key_n(w, m->key, m->key_len);
      emit(w, m);
    }
    st_jw_end_object(w);
    break;
  }
}

static int same(const st_json *a, const st_json *b) {
  if (a->type != b->type || a->n != b->n || a->key_len != b->key_len) return 0;
  if (a->key_len && memcmp(a->key, b->key, a->key_len)) return 0;
  switch (a->type) {
  case ST_JSON_BOOL: return a->boolean == b->boolean;
  case ST_JSON_NUMBER: return memcmp(&a->u.num, &b->u.num, sizeof(double)) == 0;
  case ST_JSON_STRING: return memcmp(a->u.str, b->u.str, a->n) == 0 && a->u.str[a->n] == 0;
  case ST_JSON_ARRAY:
  case ST_JSON_OBJECT:
    for (uint32_t i = 0; i < a->n; i++)
      if (!same(&a->u.items[i], &b->u.items[i])) return 0;
    return 1;
  default: return 1;
  }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  st_json_doc *d = NULL;
  if (st_json_parse(&d, (const char *)data, size, "fuzz")) {
    if (d || !strstr(st_error_message(), "fuzz")) abort();
    return 0;
  }
  for (int pretty = 0; pretty <= 1; pretty++) {
    st_json_writer w;
    st_jw_init(&w, pretty);
    emit(&w, st_json_root(d));
    const char *text;
    size_t len;
    if (st_jw_finish(&w, &text, &len)) abort();
    st_json_doc *d2 = NULL;
    if (st_json_parse(&d2, text, len, "fuzz2")) abort();
    if (!same(st_json_root(d), st_json_root(d2))) abort();
    st_json_doc_free(d2);
    st_jw_free(&w);
  }
  st_json_doc_free(d);
  return 0;
}
