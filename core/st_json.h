/* Small JSON library: a streaming writer on a growable buffer and a DOM
 * reader.  Used for medium.json, white balance, reports.
 *
 * Writer: calls append tokens; commas, colons and (optionally) indentation
 * are inserted automatically.  Misuse (a value where a key is expected, an
 * unbalanced end) is remembered and reported by st_jw_status / st_jw_finish,
 * so call sites can chain writes and check once.  Numbers are printed with
 * the shortest of %.15g/%.16g/%.17g that reads back to the same double, so
 * every finite double round-trips exactly; NaN/Inf have no JSON spelling and
 * are a ST_ERR_NUMERIC error.
 *
 * Reader: RFC 8259 strict (no comments, no trailing commas, no NaN), UTF-8
 * validated, \u escapes (incl. surrogate pairs) decoded to UTF-8.  The whole
 * tree lives in one arena owned by st_json_doc.  Nesting deeper than
 * ST_JSON_MAX_DEPTH is rejected so hostile input cannot overflow the stack.
 * Errors read "WHAT:LINE:COL: problem". */
#ifndef ST_JSON_H
#define ST_JSON_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define ST_JSON_MAX_DEPTH 256

/* ---- writer ---- */
typedef struct {
  char *buf;
  size_t len, cap;
  int depth;
  int pretty;                                /* indent 2 spaces per level */
  int err;                                   /* first st_code hit, 0 if none */
  uint8_t kind[ST_JSON_MAX_DEPTH];           /* 'o' object, 'a' array per level */
  uint32_t count[ST_JSON_MAX_DEPTH];         /* values (or keys) so far per level */
  int have_key;                              /* inside an object: key written, value pending */
  int done;                                  /* a complete top-level value was written */
} st_json_writer;

void st_jw_init(st_json_writer *w, int pretty);
void st_jw_free(st_json_writer *w);
void st_jw_begin_object(st_json_writer *w);
void st_jw_end_object(st_json_writer *w);
void st_jw_begin_array(st_json_writer *w);
void st_jw_end_array(st_json_writer *w);
void st_jw_key(st_json_writer *w, const char *key);
void st_jw_key_n(st_json_writer *w, const char *key, size_t n); /* may contain NUL */
void st_jw_string(st_json_writer *w, const char *s);
void st_jw_string_n(st_json_writer *w, const char *s, size_t n); /* may contain NUL */
void st_jw_number(st_json_writer *w, double v);
void st_jw_int(st_json_writer *w, int64_t v);
void st_jw_bool(st_json_writer *w, int b);
void st_jw_null(st_json_writer *w);
/* key + value shorthands */
void st_jw_kv_string(st_json_writer *w, const char *key, const char *s);
void st_jw_kv_number(st_json_writer *w, const char *key, double v);
void st_jw_kv_int(st_json_writer *w, const char *key, int64_t v);
void st_jw_kv_bool(st_json_writer *w, const char *key, int b);
void st_jw_kv_numbers(st_json_writer *w, const char *key, const double *v, size_t n); /* array */
/* ST_OK or the first error (with message set when it happened). */
int st_jw_status(const st_json_writer *w);
/* Checks the document is complete; returns its text (NUL-terminated, owned by w). */
int st_jw_finish(st_json_writer *w, const char **text, size_t *len);
/* st_jw_finish + st_write_file_atomic (a trailing newline is added). */
int st_jw_write_file(st_json_writer *w, const char *path);

/* ---- reader ---- */
typedef enum {
  ST_JSON_NULL = 0,
  ST_JSON_BOOL,
  ST_JSON_NUMBER,
  ST_JSON_STRING,
  ST_JSON_ARRAY,
  ST_JSON_OBJECT
} st_json_type;

typedef struct st_json st_json;
struct st_json {
  uint8_t type;     /* st_json_type */
  uint8_t boolean;
  uint32_t n;       /* array/object: children; string: byte length */
  uint32_t key_len;
  const char *key;  /* member name when the parent is an object, else NULL */
  union {
    double num;
    const char *str;      /* NUL-terminated (may also contain NULs; use n) */
    const st_json *items; /* n contiguous children */
  } u;
};

typedef struct st_json_doc st_json_doc;

/* `what` names the source in error messages (a path, "<medium>"). */
int st_json_parse(st_json_doc **out, const char *text, size_t len, const char *what);
int st_json_read_file(st_json_doc **out, const char *path);
const st_json *st_json_root(const st_json_doc *d);
void st_json_doc_free(st_json_doc *d);

/* Tolerant accessors: NULL / default for a wrong type or missing member. */
st_json_type st_json_type_of(const st_json *v); /* ST_JSON_NULL for NULL */
const st_json *st_json_get(const st_json *obj, const char *key); /* first match */
size_t st_json_len(const st_json *v);                             /* array/object size */
const st_json *st_json_at(const st_json *v, size_t i);            /* array item or object member */
double st_json_number(const st_json *v, double dflt);
int st_json_bool(const st_json *v, int dflt);
const char *st_json_string(const st_json *v); /* NULL unless a string */

/* Checked getters for file readers: message "WHAT: key 'k': missing / not a number". */
int st_json_get_number(const st_json *obj, const char *key, double *out, const char *what);
int st_json_get_int64(const st_json *obj, const char *key, int64_t *out, const char *what); /* exact integers */
int st_json_get_bool(const st_json *obj, const char *key, int *out, const char *what);
int st_json_get_string(const st_json *obj, const char *key, const char **out, const char *what);
/* Array of exactly n numbers. */
int st_json_get_numbers(const st_json *obj, const char *key, double *out, size_t n, const char *what);

#ifdef __cplusplus
}
#endif
#endif
