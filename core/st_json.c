#include "core/st_json.h"
#include "core/st_error.h"
#include "core/st_fs.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* ================================ writer ================================ */

void st_jw_init(st_json_writer *w, int pretty) {
  memset(w, 0, offsetof(st_json_writer, kind));
  w->pretty = pretty;
  w->have_key = 0;
  w->done = 0;
}

void st_jw_free(st_json_writer *w) {
  free(w->buf);
  w->buf = NULL;
  w->len = w->cap = 0;
}

static int jw_fail(st_json_writer *w, int code, const char *msg) {
  if (!w->err) w->err = st_error_set(code, "json writer: %s", msg);
  return w->err;
}

static int jw_reserve(st_json_writer *w, size_t extra) {
  if (w->err) return w->err;
  if (w->len + extra + 1 <= w->cap) return ST_OK;
  size_t cap = w->cap ? w->cap : 256;
  while (cap < w->len + extra + 1) {
    if (cap > SIZE_MAX / 2) return jw_fail(w, ST_ERR_NOMEM, "buffer too large");
    cap *= 2;
  }
  char *nb = realloc(w->buf, cap);
  if (!nb) return jw_fail(w, ST_ERR_NOMEM, "out of memory");
  w->buf = nb;
  w->cap = cap;
  return ST_OK;
}

static void jw_put(st_json_writer *w, const char *s, size_t n) {
  if (jw_reserve(w, n)) return;
  memcpy(w->buf + w->len, s, n);
  w->len += n;
  w->buf[w->len] = 0;
}

static void jw_newline(st_json_writer *w, int depth) {
  if (!w->pretty) return;
  if (jw_reserve(w, 1 + 2 * (size_t)depth)) return;
  w->buf[w->len++] = '\n';
  for (int i = 0; i < 2 * depth; i++) w->buf[w->len++] = ' ';
  w->buf[w->len] = 0;
}

/* Separators before a value; returns nonzero when the value must not be written. */
static int jw_pre_value(st_json_writer *w) {
  if (w->err) return 1;
  if (w->depth == 0) {
    if (w->done) return jw_fail(w, ST_ERR_STATE, "second top-level value");
    return 0;
  }
  int d = w->depth - 1;
  if (w->kind[d] == 'o') {
    if (!w->have_key) return jw_fail(w, ST_ERR_STATE, "value in an object without a key");
    w->have_key = 0;
    return 0;
  }
  if (w->count[d]++) jw_put(w, ",", 1);
  jw_newline(w, w->depth);
  return w->err;
}

static void jw_post_value(st_json_writer *w) {
  if (w->depth == 0) w->done = 1;
}

static void jw_escaped(st_json_writer *w, const char *s, size_t n) {
  static const char hex[] = "0123456789abcdef";
  if (jw_reserve(w, n + 2)) return;
  w->buf[w->len++] = '"';
  size_t run = 0; /* bytes of s[run_start..i) needing no escape */
  const char *run_start = s;
  for (size_t i = 0; i < n; i++) {
    unsigned char c = (unsigned char)s[i];
    if (c >= 0x20 && c != '"' && c != '\\') {
      run++;
      continue;
    }
    jw_put(w, run_start, run);
    char e[6] = {'\\', 0, 0, 0, 0, 0};
    size_t en = 2;
    switch (c) {
    case '"': e[1] = '"'; break;
    case '\\': e[1] = '\\'; break;
    case '\n': e[1] = 'n'; break;
    case '\r': e[1] = 'r'; break;
    case '\t': e[1] = 't'; break;
    case '\b': e[1] = 'b'; break;
    case '\f': e[1] = 'f'; break;
    default:
      e[1] = 'u', e[2] = '0', e[3] = '0', e[4] = hex[c >> 4], e[5] = hex[c & 15];
      en = 6;
    }
    jw_put(w, e, en);
    run = 0;
    run_start = s + i + 1;
  }
  jw_put(w, run_start, run);
  jw_put(w, "\"", 1);
}

static void jw_begin(st_json_writer *w, char kind, const char *open) {
  if (jw_pre_value(w)) return;
  if (w->depth >= ST_JSON_MAX_DEPTH) {
    jw_fail(w, ST_ERR_RANGE, "nesting too deep");
    return;
  }
  jw_put(w, open, 1);
  w->kind[w->depth] = (uint8_t)kind;
  w->count[w->depth] = 0;
  w->depth++;
}

static void jw_end(st_json_writer *w, char kind, const char *close) {
  if (w->err) return;
  if (w->depth == 0 || w->kind[w->depth - 1] != kind) {
    jw_fail(w, ST_ERR_STATE, kind == 'o' ? "end_object without a matching begin" : "end_array without a matching begin");
    return;
  }
  if (w->have_key) {
    jw_fail(w, ST_ERR_STATE, "key without a value");
    return;
  }
  w->depth--;
  if (w->count[w->depth]) jw_newline(w, w->depth);
  jw_put(w, close, 1);
  jw_post_value(w);
}

void st_jw_begin_object(st_json_writer *w) { jw_begin(w, 'o', "{"); }
void st_jw_end_object(st_json_writer *w) { jw_end(w, 'o', "}"); }
void st_jw_begin_array(st_json_writer *w) { jw_begin(w, 'a', "["); }
void st_jw_end_array(st_json_writer *w) { jw_end(w, 'a', "]"); }

void st_jw_key(st_json_writer *w, const char *key) { st_jw_key_n(w, key, strlen(key)); }

void st_jw_key_n(st_json_writer *w, const char *key, size_t n) {
  if (w->err) return;
  if (w->depth == 0 || w->kind[w->depth - 1] != 'o' || w->have_key) {
    jw_fail(w, ST_ERR_STATE, "key outside an object or after another key");
    return;
  }
  if (w->count[w->depth - 1]++) jw_put(w, ",", 1);
  jw_newline(w, w->depth);
  jw_escaped(w, key, n);
  jw_put(w, w->pretty ? ": " : ":", w->pretty ? 2 : 1);
  w->have_key = 1;
}

void st_jw_string_n(st_json_writer *w, const char *s, size_t n) {
  if (jw_pre_value(w)) return;
  jw_escaped(w, s, n);
  jw_post_value(w);
}
void st_jw_string(st_json_writer *w, const char *s) { st_jw_string_n(w, s, strlen(s)); }

void st_jw_number(st_json_writer *w, double v) {
  if (w->err) return;
  if (!isfinite(v)) {
    jw_fail(w, ST_ERR_NUMERIC, "NaN or infinity has no JSON representation");
    return;
  }
  if (jw_pre_value(w)) return;
  char tmp[40];
  /* Shortest of 15..17 significant digits that parses back to v exactly. */
  for (int prec = 15; prec <= 17; prec++) {
    snprintf(tmp, sizeof tmp, "%.*g", prec, v);
    if (strtod(tmp, NULL) == v) break;
  }
  jw_put(w, tmp, strlen(tmp));
  jw_post_value(w);
}

void st_jw_int(st_json_writer *w, int64_t v) {
  if (jw_pre_value(w)) return;
  char tmp[32];
  int n = snprintf(tmp, sizeof tmp, "%lld", (long long)v);
  jw_put(w, tmp, (size_t)n);
  jw_post_value(w);
}

void st_jw_bool(st_json_writer *w, int b) {
  if (jw_pre_value(w)) return;
  jw_put(w, b ? "true" : "false", b ? 4 : 5);
  jw_post_value(w);
}

void st_jw_null(st_json_writer *w) {
  if (jw_pre_value(w)) return;
  jw_put(w, "null", 4);
  jw_post_value(w);
}

void st_jw_kv_string(st_json_writer *w, const char *key, const char *s) { st_jw_key(w, key), st_jw_string(w, s); }
void st_jw_kv_number(st_json_writer *w, const char *key, double v) { st_jw_key(w, key), st_jw_number(w, v); }
void st_jw_kv_int(st_json_writer *w, const char *key, int64_t v) { st_jw_key(w, key), st_jw_int(w, v); }
void st_jw_kv_bool(st_json_writer *w, const char *key, int b) { st_jw_key(w, key), st_jw_bool(w, b); }
void st_jw_kv_numbers(st_json_writer *w, const char *key, const double *v, size_t n) {
  int pretty = w->pretty;
  st_jw_key(w, key);
  w->pretty = 0; /* short numeric arrays stay on one line */
  st_jw_begin_array(w);
  for (size_t i = 0; i < n; i++) st_jw_number(w, v[i]);
  st_jw_end_array(w);
  w->pretty = pretty;
}

int st_jw_status(const st_json_writer *w) { return w->err; }

int st_jw_finish(st_json_writer *w, const char **text, size_t *len) {
  if (w->err) return w->err;
  if (w->depth != 0 || !w->done) return jw_fail(w, ST_ERR_STATE, "document incomplete (unclosed container or no value)");
  if (jw_reserve(w, 0)) return w->err;
  w->buf[w->len] = 0;
  if (text) *text = w->buf;
  if (len) *len = w->len;
  return ST_OK;
}

int st_jw_write_file(st_json_writer *w, const char *path) {
  const char *text;
  size_t len;
  int rc = st_jw_finish(w, &text, &len);
  if (rc) return st_error_wrap(rc, "%s", path);
  jw_put(w, "\n", 1);
  if (w->err) return st_error_wrap(w->err, "%s", path);
  rc = st_write_file_atomic(path, w->buf, w->len);
  w->len--; /* keep the buffer equal to the finished document */
  w->buf[w->len] = 0;
  return rc;
}

/* ================================ reader ================================ */

typedef struct arena_block {
  struct arena_block *next;
  size_t used, cap;
  _Alignas(16) unsigned char data[];
} arena_block;

struct st_json_doc {
  arena_block *blocks;
  st_json root;
};

typedef struct {
  const char *s, *end, *begin;
  const char *what;
  st_json_doc *doc;
  st_json *stack; /* children of all open containers, innermost last */
  size_t sp, scap;
  int depth;
} parser;

static void *arena_alloc(st_json_doc *d, size_t n) {
  n = (n + 15) & ~(size_t)15;
  arena_block *b = d->blocks;
  if (!b || b->cap - b->used < n) {
    size_t cap = n > 65536 ? n : 65536;
    b = malloc(sizeof *b + cap);
    if (!b) return NULL;
    b->cap = cap;
    b->used = 0;
    b->next = d->blocks;
    d->blocks = b;
  }
  void *p = b->data + b->used;
  b->used += n;
  return p;
}

void st_json_doc_free(st_json_doc *d) {
  if (!d) return;
  arena_block *b = d->blocks;
  while (b) {
    arena_block *n = b->next;
    free(b);
    b = n;
  }
  free(d);
}

static int perr(parser *p, const char *at, const char *msg) {
  int line = 1, col = 1;
  for (const char *q = p->begin; q < at && q < p->end; q++) {
    if (*q == '\n')
      line++, col = 1;
    else
      col++;
  }
  return st_error_set(ST_ERR_FORMAT, "%s:%d:%d: %s", p->what, line, col, msg);
}

static void skip_ws(parser *p) {
  while (p->s < p->end && (*p->s == ' ' || *p->s == '\t' || *p->s == '\n' || *p->s == '\r')) p->s++;
}

static int push(parser *p, const st_json *v) {
  if (p->sp == p->scap) {
    size_t cap = p->scap ? p->scap * 2 : 64;
    st_json *ns = realloc(p->stack, cap * sizeof *ns);
    if (!ns) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", p->what);
    p->stack = ns;
    p->scap = cap;
  }
  p->stack[p->sp++] = *v;
  return ST_OK;
}

static int hexval(int c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

static int read_hex4(parser *p, const char *at, unsigned *out) {
  if (p->end - at < 4) return -1;
  unsigned v = 0;
  for (int i = 0; i < 4; i++) {
    int h = hexval((unsigned char)at[i]);
    if (h < 0) return -1;
    v = v << 4 | (unsigned)h;
  }
  *out = v;
  return 0;
}

/* Length of a valid UTF-8 sequence at s (RFC 3629: no overlongs, no
 * surrogates, <= U+10FFFF), 0 if invalid. */
static int utf8_len(const unsigned char *s, const unsigned char *end) {
  unsigned c = s[0];
  if (c < 0x80) return 1;
  int n;
  unsigned min;
  if ((c & 0xE0) == 0xC0) n = 2, min = 0x80, c &= 0x1F;
  else if ((c & 0xF0) == 0xE0) n = 3, min = 0x800, c &= 0x0F;
  else if ((c & 0xF8) == 0xF0) n = 4, min = 0x10000, c &= 0x07;
  else return 0;
  if (end - s < n) return 0;
  for (int i = 1; i < n; i++) {
    if ((s[i] & 0xC0) != 0x80) return 0;
    c = c << 6 | (s[i] & 0x3F);
  }
  if (c < min || c > 0x10FFFF || (c >= 0xD800 && c <= 0xDFFF)) return 0;
  return n;
}

static size_t put_utf8(char *o, unsigned cp) {
  if (cp < 0x80) return o[0] = (char)cp, 1;
  if (cp < 0x800) return o[0] = (char)(0xC0 | cp >> 6), o[1] = (char)(0x80 | (cp & 0x3F)), 2;
  if (cp < 0x10000) {
    o[0] = (char)(0xE0 | cp >> 12), o[1] = (char)(0x80 | ((cp >> 6) & 0x3F)), o[2] = (char)(0x80 | (cp & 0x3F));
    return 3;
  }
  o[0] = (char)(0xF0 | cp >> 18), o[1] = (char)(0x80 | ((cp >> 12) & 0x3F));
  o[2] = (char)(0x80 | ((cp >> 6) & 0x3F)), o[3] = (char)(0x80 | (cp & 0x3F));
  return 4;
}

/* Parses a string at p->s (on the opening quote) into the arena. */
static int parse_string(parser *p, const char **out, uint32_t *out_len) {
  const char *start = ++p->s;
  /* First pass: find the end and validate; decoded size <= raw size. */
  const char *q = start;
  int has_escape = 0;
  while (q < p->end && *q != '"') {
    unsigned char c = (unsigned char)*q;
    if (c < 0x20) return perr(p, q, "control character in string");
    if (c == '\\') {
      has_escape = 1;
      q++;
      if (q >= p->end) break;
      q++;
      continue;
    }
    if (c >= 0x80) {
      int n = utf8_len((const unsigned char *)q, (const unsigned char *)p->end);
      if (!n) return perr(p, q, "invalid UTF-8 in string");
      q += n;
      continue;
    }
    q++;
  }
  if (q >= p->end) return perr(p, start - 1, "unterminated string");
  size_t raw = (size_t)(q - start);
  if (raw > UINT32_MAX) return perr(p, start, "string too long");
  char *o = arena_alloc(p->doc, raw + 1);
  if (!o) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", p->what);
  size_t n = 0;
  if (!has_escape) {
    memcpy(o, start, raw);
    n = raw;
  } else {
    for (const char *r = start; r < q;) {
      if (*r != '\\') {
        o[n++] = *r++;
        continue;
      }
      const char *esc = r;
      r++;
      switch (*r) {
      case '"': o[n++] = '"'; break;
      case '\\': o[n++] = '\\'; break;
      case '/': o[n++] = '/'; break;
      case 'b': o[n++] = '\b'; break;
      case 'f': o[n++] = '\f'; break;
      case 'n': o[n++] = '\n'; break;
      case 'r': o[n++] = '\r'; break;
      case 't': o[n++] = '\t'; break;
      case 'u': {
        unsigned cp;
        if (read_hex4(p, r + 1, &cp)) return perr(p, esc, "bad \\u escape");
        r += 4;
        if (cp >= 0xD800 && cp <= 0xDBFF) {
          unsigned lo;
          if (r + 2 < q && r[1] == '\\' && r[2] == 'u' && !read_hex4(p, r + 3, &lo) && lo >= 0xDC00 && lo <= 0xDFFF) {
            cp = 0x10000 + ((cp - 0xD800) << 10) + (lo - 0xDC00);
            r += 6;
          } else {
            return perr(p, esc, "unpaired UTF-16 surrogate in \\u escape");
          }
        } else if (cp >= 0xDC00 && cp <= 0xDFFF) {
          return perr(p, esc, "unpaired UTF-16 surrogate in \\u escape");
        }
        /* \uXXXX (6 raw bytes) decodes to <= 3 bytes, a pair (12) to 4. */
        n += put_utf8(o + n, cp);
        break;
      }
      default: return perr(p, esc, "invalid escape in string");
      }
      r++;
    }
  }
  o[n] = 0;
  *out = o;
  *out_len = (uint32_t)n;
  p->s = q + 1;
  return ST_OK;
}

static int is_digit(char c) { return c >= '0' && c <= '9'; }

static int parse_number(parser *p, double *out) {
  const char *s = p->s, *e = p->end, *q = s;
  if (q < e && *q == '-') q++;
  if (q >= e || !is_digit(*q)) return perr(p, s, "invalid number");
  if (*q == '0') {
    q++;
  } else {
    while (q < e && is_digit(*q)) q++;
  }
  if (q < e && *q == '.') {
    q++;
    if (q >= e || !is_digit(*q)) return perr(p, s, "invalid number: digit expected after '.'");
    while (q < e && is_digit(*q)) q++;
  }
  if (q < e && (*q == 'e' || *q == 'E')) {
    q++;
    if (q < e && (*q == '+' || *q == '-')) q++;
    if (q >= e || !is_digit(*q)) return perr(p, s, "invalid number: digit expected in exponent");
    while (q < e && is_digit(*q)) q++;
  }
  size_t n = (size_t)(q - s);
  /* Copy: the input need not be NUL-terminated, and strtod must not read on. */
  char small[64], *buf = small;
  if (n >= sizeof small) {
    buf = malloc(n + 1);
    if (!buf) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", p->what);
  }
  memcpy(buf, s, n);
  buf[n] = 0;
  double v = strtod(buf, NULL);
  if (buf != small) free(buf);
  if (!isfinite(v)) return perr(p, s, "number out of range");
  *out = v;
  p->s = q;
  return ST_OK;
}

static int parse_value(parser *p, st_json *v);

static int finish_container(parser *p, st_json *v, size_t base, uint8_t type) {
  size_t n = p->sp - base;
  if (n > UINT32_MAX) return perr(p, p->s, "too many elements");
  v->type = type;
  v->n = (uint32_t)n;
  v->u.items = NULL;
  if (n) {
    st_json *items = arena_alloc(p->doc, n * sizeof *items);
    if (!items) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", p->what);
    memcpy(items, p->stack + base, n * sizeof *items);
    v->u.items = items;
  }
  p->sp = base;
  return ST_OK;
}

static int parse_container(parser *p, st_json *v, int is_obj) {
  if (++p->depth > ST_JSON_MAX_DEPTH) return perr(p, p->s, "nesting deeper than 256 levels");
  const char close = is_obj ? '}' : ']';
  size_t base = p->sp;
  p->s++;
  skip_ws(p);
  if (p->s < p->end && *p->s == close) {
    p->s++;
    p->depth--;
    return finish_container(p, v, base, is_obj ? ST_JSON_OBJECT : ST_JSON_ARRAY);
  }
  for (;;) {
    st_json child;
    memset(&child, 0, sizeof child);
    if (is_obj) {
      skip_ws(p);
      if (p->s >= p->end || *p->s != '"') return perr(p, p->s, "expected a string key");
      int rc = parse_string(p, &child.key, &child.key_len);
      if (rc) return rc;
      skip_ws(p);
      if (p->s >= p->end || *p->s != ':') return perr(p, p->s, "expected ':' after key");
      p->s++;
    }
    const char *key = child.key;
    uint32_t key_len = child.key_len;
    int rc = parse_value(p, &child);
    if (rc) return rc;
    child.key = key, child.key_len = key_len;
    if ((rc = push(p, &child))) return rc;
    skip_ws(p);
    if (p->s >= p->end) return perr(p, p->s, is_obj ? "unterminated object" : "unterminated array");
    if (*p->s == ',') {
      p->s++;
      continue;
    }
    if (*p->s == close) {
      p->s++;
      break;
    }
    return perr(p, p->s, is_obj ? "expected ',' or '}'" : "expected ',' or ']'");
  }
  p->depth--;
  return finish_container(p, v, base, is_obj ? ST_JSON_OBJECT : ST_JSON_ARRAY);
}

static int match_word(parser *p, const char *w, size_t n) {
  if ((size_t)(p->end - p->s) < n || memcmp(p->s, w, n) != 0) return 0;
  p->s += n;
  return 1;
}

static int parse_value(parser *p, st_json *v) {
  skip_ws(p);
  memset(v, 0, sizeof *v);
  if (p->s >= p->end) return perr(p, p->s, "unexpected end of input, value expected");
  switch (*p->s) {
  case '{': return parse_container(p, v, 1);
  case '[': return parse_container(p, v, 0);
  case '"': v->type = ST_JSON_STRING; return parse_string(p, &v->u.str, &v->n);
  case 't':
    if (!match_word(p, "true", 4)) break;
    v->type = ST_JSON_BOOL, v->boolean = 1;
    return ST_OK;
  case 'f':
    if (!match_word(p, "false", 5)) break;
    v->type = ST_JSON_BOOL, v->boolean = 0;
    return ST_OK;
  case 'n':
    if (!match_word(p, "null", 4)) break;
    v->type = ST_JSON_NULL;
    return ST_OK;
  default:
    if (*p->s == '-' || is_digit(*p->s)) {
      v->type = ST_JSON_NUMBER;
      return parse_number(p, &v->u.num);
    }
  }
  return perr(p, p->s, "unexpected character, value expected");
}

int st_json_parse(st_json_doc **out, const char *text, size_t len, const char *what) {
  *out = NULL;
  if (!what) what = "<json>";
  st_json_doc *d = calloc(1, sizeof *d);
  if (!d) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", what);
  parser p = {text, text + len, text, what, d, NULL, 0, 0, 0};
  int rc = parse_value(&p, &d->root);
  if (!rc) {
    skip_ws(&p);
    if (p.s != p.end) rc = perr(&p, p.s, "trailing characters after the JSON value");
  }
  free(p.stack);
  if (rc) {
    st_json_doc_free(d);
    return rc;
  }
  *out = d;
  return ST_OK;
}

int st_json_read_file(st_json_doc **out, const char *path) {
  uint8_t *data;
  size_t size;
  *out = NULL;
  int rc = st_read_file(path, &data, &size);
  if (rc) return rc;
  rc = st_json_parse(out, (const char *)data, size, path);
  free(data);
  return rc;
}

const st_json *st_json_root(const st_json_doc *d) { return d ? &d->root : NULL; }

st_json_type st_json_type_of(const st_json *v) { return v ? (st_json_type)v->type : ST_JSON_NULL; }

const st_json *st_json_get(const st_json *obj, const char *key) {
  if (!obj || obj->type != ST_JSON_OBJECT) return NULL;
  size_t kl = strlen(key);
  for (uint32_t i = 0; i < obj->n; i++) {
    const st_json *m = &obj->u.items[i];
    if (m->key_len == kl && memcmp(m->key, key, kl) == 0) return m;
  }
  return NULL;
}

size_t st_json_len(const st_json *v) {
  return v && (v->type == ST_JSON_ARRAY || v->type == ST_JSON_OBJECT) ? v->n : 0;
}

const st_json *st_json_at(const st_json *v, size_t i) {
  if (!v || (v->type != ST_JSON_ARRAY && v->type != ST_JSON_OBJECT) || i >= v->n) return NULL;
  return &v->u.items[i];
}

double st_json_number(const st_json *v, double dflt) { return v && v->type == ST_JSON_NUMBER ? v->u.num : dflt; }
int st_json_bool(const st_json *v, int dflt) { return v && v->type == ST_JSON_BOOL ? v->boolean : dflt; }
const char *st_json_string(const st_json *v) { return v && v->type == ST_JSON_STRING ? v->u.str : NULL; }

static int get_typed(const st_json *obj, const char *key, int type, const char *tname, const char *what,
                     const st_json **m) {
  if (!what) what = "<json>";
  if (!obj || obj->type != ST_JSON_OBJECT) return st_error_set(ST_ERR_FORMAT, "%s: expected an object holding '%s'", what, key);
  *m = st_json_get(obj, key);
  if (!*m) return st_error_set(ST_ERR_FORMAT, "%s: key '%s' missing", what, key);
  if ((*m)->type != type) return st_error_set(ST_ERR_FORMAT, "%s: key '%s' is not %s", what, key, tname);
  return ST_OK;
}

int st_json_get_number(const st_json *obj, const char *key, double *out, const char *what) {
  const st_json *m = NULL;
  int rc = get_typed(obj, key, ST_JSON_NUMBER, "a number", what, &m);
  if (!rc) *out = m->u.num;
  return rc;
}

int st_json_get_int64(const st_json *obj, const char *key, int64_t *out, const char *what) {
  const st_json *m = NULL;
  int rc = get_typed(obj, key, ST_JSON_NUMBER, "a number", what, &m);
  if (rc) return rc;
  double v = m->u.num;
  /* 2^63 is exactly representable; anything in [-2^63, 2^63) converts safely. */
  if (v != floor(v) || v < -9223372036854775808.0 || v >= 9223372036854775808.0)
    return st_error_set(ST_ERR_FORMAT, "%s: key '%s' is not an integer", what ? what : "<json>", key);
  *out = (int64_t)v;
  return ST_OK;
}

int st_json_get_bool(const st_json *obj, const char *key, int *out, const char *what) {
  const st_json *m = NULL;
  int rc = get_typed(obj, key, ST_JSON_BOOL, "a boolean", what, &m);
  if (!rc) *out = m->boolean;
  return rc;
}

int st_json_get_string(const st_json *obj, const char *key, const char **out, const char *what) {
  const st_json *m = NULL;
  int rc = get_typed(obj, key, ST_JSON_STRING, "a string", what, &m);
  if (!rc) *out = m->u.str;
  return rc;
}

int st_json_get_numbers(const st_json *obj, const char *key, double *out, size_t n, const char *what) {
  const st_json *m = NULL;
  int rc = get_typed(obj, key, ST_JSON_ARRAY, "an array", what, &m);
  if (rc) return rc;
  if (!what) what = "<json>";
  if (m->n != n) return st_error_set(ST_ERR_FORMAT, "%s: key '%s' has %u elements, expected %zu", what, key, m->n, n);
  for (size_t i = 0; i < n; i++) {
    if (m->u.items[i].type != ST_JSON_NUMBER)
      return st_error_set(ST_ERR_FORMAT, "%s: key '%s' element %zu is not a number", what, key, i);
    out[i] = m->u.items[i].u.num;
  }
  return ST_OK;
}
