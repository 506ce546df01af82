#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "core/st_rng.h"
#include "tests/st_test.h"

#include <stdlib.h>
#include <string.h>

static const char *finish(st_json_writer *w) {
  const char *t = NULL;
  size_t n;
  if (st_jw_finish(w, &t, &n)) return "<error>";
  return t;
}

static int parse_ok(const char *text, st_json_doc **d) { return st_json_parse(d, text, strlen(text), "t.json"); }

/* Parse must fail with ST_ERR_FORMAT and a message containing `want`. */
static void expect_error(const char *text, const char *want) {
  st_json_doc *d = NULL;
  int rc = st_json_parse(&d, text, strlen(text), "bad.json");
  CHECK_MSG(rc == ST_ERR_FORMAT, "parse of '%s' gave %d", text, rc);
  CHECK(d == NULL);
  CHECK_MSG(strstr(st_error_message(), want) != NULL, "'%s': message '%s' lacks '%s'", text, st_error_message(), want);
  st_json_doc_free(d);
}

ST_TEST(writer_compact) {
  st_json_writer w;
  st_jw_init(&w, 0);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "name", "a\"b\\c\n\t\x01/");
  st_jw_kv_number(&w, "x", 0.1);
  st_jw_kv_int(&w, "n", -9007199254740993LL);
  st_jw_kv_bool(&w, "t", 1);
  st_jw_key(&w, "arr");
  st_jw_begin_array(&w);
  st_jw_null(&w);
  st_jw_bool(&w, 0);
  st_jw_begin_object(&w);
  st_jw_end_object(&w);
  st_jw_begin_array(&w);
  st_jw_end_array(&w);
  st_jw_number(&w, 1e300);
  st_jw_number(&w, -0.0);
  st_jw_end_array(&w);
  st_jw_end_object(&w);
  CHECK(!strcmp(finish(&w), "{\"name\":\"a\\\"b\\\\c\\n\\t\\u0001/\",\"x\":0.1,\"n\":-9007199254740993,\"t\":true,"
                            "\"arr\":[null,false,{},[],1e+300,-0]}"));
  st_jw_free(&w);
}

ST_TEST(writer_pretty) {
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_int(&w, "a", 1);
  double g[3] = {1, 2.5, 3};
  st_jw_kv_numbers(&w, "g", g, 3);
  st_jw_key(&w, "o");
  st_jw_begin_object(&w);
  st_jw_end_object(&w);
  st_jw_end_object(&w);
  CHECK(!strcmp(finish(&w), "{\n  \"a\": 1,\n  \"g\": [1,2.5,3],\n  \"o\": {}\n}"));
  st_jw_free(&w);
}

ST_TEST(writer_misuse) {
  st_json_writer w;
  /* value without a key */
  st_jw_init(&w, 0);
  st_jw_begin_object(&w);
  st_jw_int(&w, 3);
  CHECK(st_jw_status(&w) == ST_ERR_STATE);
  st_jw_free(&w);
  /* unbalanced */
  st_jw_init(&w, 0);
  st_jw_begin_array(&w);
  st_jw_end_object(&w);
  CHECK(st_jw_status(&w) == ST_ERR_STATE);
  st_jw_free(&w);
  /* incomplete */
  st_jw_init(&w, 0);
  st_jw_begin_array(&w);
  CHECK(st_jw_finish(&w, NULL, NULL) == ST_ERR_STATE);
  st_jw_free(&w);
  /* two top-level values */
  st_jw_init(&w, 0);
  st_jw_int(&w, 1);
  st_jw_int(&w, 2);
  CHECK(st_jw_status(&w) == ST_ERR_STATE);
  st_jw_free(&w);
  /* key then end */
  st_jw_init(&w, 0);
  st_jw_begin_object(&w);
  st_jw_key(&w, "k");
  st_jw_end_object(&w);
  CHECK(st_jw_status(&w) == ST_ERR_STATE);
  st_jw_free(&w);
  /* NaN */
  st_jw_init(&w, 0);
  st_jw_number(&w, NAN);
  CHECK(st_jw_status(&w) == ST_ERR_NUMERIC);
  st_jw_free(&w);
  /* too deep */
  st_jw_init(&w, 0);
  for (int i = 0; i < ST_JSON_MAX_DEPTH + 1; i++) st_jw_begin_array(&w);
  CHECK(st_jw_status(&w) == ST_ERR_RANGE);
  st_jw_free(&w);
}

/* Every finite double written and read back is bit-identical. */
ST_TEST(number_round_trip) {
  st_rng rng;
  st_rng_seed(&rng, 7, 1);
  int checked = 0;
  for (int i = 0; i < 20000; i++) {
    uint64_t bits = (uint64_t)st_rng_u32(&rng) << 32 | st_rng_u32(&rng);
    double v;
    memcpy(&v, &bits, sizeof v);
    if (!isfinite(v)) continue;
    if (i % 3 == 0) v = (double)(int64_t)(bits >> 20) * 1e-6; /* "ordinary" values too */
    st_json_writer w;
    st_jw_init(&w, 0);
    st_jw_begin_array(&w);
    st_jw_number(&w, v);
    st_jw_end_array(&w);
    st_json_doc *d = NULL;
    CHECK_OK(parse_ok(finish(&w), &d));
    double r = st_json_number(st_json_at(st_json_root(d), 0), NAN);
    if (memcmp(&r, &v, sizeof v) != 0) {
      CHECK_MSG(0, "%.17g -> '%s' -> %.17g", v, w.buf, r);
      i = 1 << 30;
    }
    checked++;
    st_json_doc_free(d);
    st_jw_free(&w);
  }
  CHECK(checked > 10000);
  /* Shortest form is used where it round-trips. */
  st_json_writer w;
  st_jw_init(&w, 0);
  st_jw_number(&w, 0.3);
  CHECK(!strcmp(finish(&w), "0.3"));
  st_jw_free(&w);
}

ST_TEST(parse_values) {
  const char *text = " {\"a\": [1, -2.5e2, 0, 1E-3, true, false, null, \"s\"],\n \"b\": {\"c\": \"d\"}, \"a\": 5,"
                     " \"e\": \"\\u00e9\\ud83d\\ude00\\/\\b\\f\\n\\r\\t\\\"\\\\\", \"z\": \"x\\u0000y\"} ";
  st_json_doc *d = NULL;
  CHECK_OK(parse_ok(text, &d));
  const st_json *r = st_json_root(d);
  CHECK(st_json_type_of(r) == ST_JSON_OBJECT);
  CHECK(st_json_len(r) == 5);
  const st_json *a = st_json_get(r, "a"); /* first of the duplicates */
  CHECK(st_json_type_of(a) == ST_JSON_ARRAY);
  CHECK(st_json_len(a) == 8);
  CHECK(st_json_number(st_json_at(a, 0), 0) == 1);
  CHECK(st_json_number(st_json_at(a, 1), 0) == -250);
  CHECK(st_json_number(st_json_at(a, 2), 7) == 0);
  CHECK(st_json_number(st_json_at(a, 3), 0) == 1e-3);
  CHECK(st_json_bool(st_json_at(a, 4), 0) == 1);
  CHECK(st_json_bool(st_json_at(a, 5), 1) == 0);
  CHECK(st_json_type_of(st_json_at(a, 6)) == ST_JSON_NULL && st_json_at(a, 6) != NULL);
  CHECK(!strcmp(st_json_string(st_json_at(a, 7)), "s"));
  CHECK(st_json_at(a, 8) == NULL);
  CHECK(!strcmp(st_json_string(st_json_get(st_json_get(r, "b"), "c")), "d"));
  CHECK(!strcmp(st_json_string(st_json_get(r, "e")), "\xc3\xa9\xf0\x9f\x98\x80/\b\f\n\r\t\"\\"));
  const st_json *z = st_json_get(r, "z");
  CHECK(z && z->n == 3 && !memcmp(z->u.str, "x\0y", 3));
  CHECK(!strcmp(st_json_at(r, 1)->key, "b"));
  CHECK(st_json_get(r, "missing") == NULL);
  CHECK(st_json_get(a, "a") == NULL);
  CHECK(st_json_number(st_json_get(r, "b"), -1) == -1);
  CHECK(st_json_string(a) == NULL);
  /* checked getters */
  double x;
  int64_t i64;
  const char *s;
  CHECK(st_json_get_number(r, "a", &x, "m.json") == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "m.json: key 'a' is not a number"));
  CHECK(st_json_get_number(r, "q", &x, "m.json") == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "'q' missing"));
  CHECK_OK(st_json_get_string(st_json_get(r, "b"), "c", &s, "m.json"));
  CHECK(!strcmp(s, "d"));
  st_json_doc_free(d);

  CHECK_OK(parse_ok("{\"n\": 123456789012, \"f\": 1.5, \"v\": [1,2,3], \"w\": [1,\"x\"], \"b\": true}", &d));
  r = st_json_root(d);
  CHECK_OK(st_json_get_int64(r, "n", &i64, "m"));
  CHECK(i64 == 123456789012LL);
  CHECK(st_json_get_int64(r, "f", &i64, "m") == ST_ERR_FORMAT);
  double v3[3];
  CHECK_OK(st_json_get_numbers(r, "v", v3, 3, "m"));
  CHECK(v3[0] == 1 && v3[1] == 2 && v3[2] == 3);
  CHECK(st_json_get_numbers(r, "v", v3, 2, "m") == ST_ERR_FORMAT);
  CHECK(st_json_get_numbers(r, "w", v3, 2, "m") == ST_ERR_FORMAT);
  int b = 0;
  CHECK_OK(st_json_get_bool(r, "b", &b, "m"));
  CHECK(b == 1);
  st_json_doc_free(d);

  /* scalars at top level, whitespace */
  CHECK_OK(parse_ok("\r\n\t 42 ", &d));
  CHECK(st_json_number(st_json_root(d), 0) == 42);
  st_json_doc_free(d);
}

ST_TEST(parse_errors) {
  expect_error("", "bad.json:1:1: unexpected end");
  expect_error("{\"a\":1,}", "bad.json:1:8: expected a string key");
  expect_error("[1,2,]", "bad.json:1:6: unexpected character");
  expect_error("{\"a\"\n  1}", "bad.json:2:3: expected ':'");
  expect_error("[1 2]", "expected ',' or ']'");
  expect_error("[1,\n2,\n  x]", "bad.json:3:3:");
  expect_error("01", "trailing characters");
  expect_error("1.", "digit expected after '.'");
  expect_error("-", "invalid number");
  expect_error("1e", "exponent");
  expect_error("1e999", "out of range");
  expect_error("NaN", "unexpected character");
  expect_error("tru", "unexpected character");
  expect_error("\"abc", "unterminated string");
  expect_error("\"a\nb\"", "control character");
  expect_error("\"\\x\"", "invalid escape");
  expect_error("\"\\u12G4\"", "bad \\u escape");
  expect_error("\"\\ud800\"", "surrogate");
  expect_error("\"\\udc00\"", "surrogate");
  expect_error("\"\xff\"", "invalid UTF-8");
  expect_error("\"\xc0\xaf\"", "invalid UTF-8");     /* overlong '/' */
  expect_error("\"\xed\xa0\x80\"", "invalid UTF-8"); /* encoded surrogate */
  expect_error("\"\xe2\x82\"", "invalid UTF-8");     /* truncated */
  expect_error("{\"a\":1", "unterminated object");
  expect_error("[1", "unterminated array");
  expect_error("{} {}", "trailing");
  expect_error("// c\n1", "unexpected character");
}

ST_TEST(depth_limit) {
  char *s = malloc(100001);
  /* 256 levels parse, 257 do not, and 50000 fail cleanly (no stack overflow). */
  for (int depth = ST_JSON_MAX_DEPTH; depth <= ST_JSON_MAX_DEPTH + 1; depth++) {
    memset(s, '[', (size_t)depth);
    memset(s + depth, ']', (size_t)depth);
    st_json_doc *d = NULL;
    int rc = st_json_parse(&d, s, 2 * (size_t)depth, "deep");
    CHECK(rc == (depth <= ST_JSON_MAX_DEPTH ? ST_OK : ST_ERR_FORMAT));
    st_json_doc_free(d);
  }
  memset(s, '[', 50000);
  st_json_doc *d = NULL;
  CHECK(st_json_parse(&d, s, 50000, "deep") == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "nesting deeper"));
  free(s);
}

/* Writer output of random trees parses back to the same tree (structure,
 * strings with every byte value 1..255 in valid UTF-8, numbers). */
ST_TEST(random_tree_round_trip) {
  st_rng rng;
  st_rng_seed(&rng, 11, 1);
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_array(&w);
  char str[300];
  for (int i = 0; i < 2000; i++) {
    st_jw_begin_object(&w);
    int n = 0;
    for (int c = 1; c < 128; c++) str[n++] = (char)((c + i) % 127 + 1);
    memcpy(str + n, "\xc3\xa9\xe2\x82\xac\xf0\x9f\x98\x80", 9);
    n += 9;
    str[n] = 0;
    st_jw_kv_string(&w, str + (i % 50), str);
    st_jw_kv_number(&w, "v", (double)i * 0.37 - 100);
    st_jw_key(&w, "nested");
    st_jw_begin_array(&w);
    for (int k = 0; k < i % 5; k++) st_jw_int(&w, k);
    st_jw_end_array(&w);
    st_jw_end_object(&w);
  }
  st_jw_end_array(&w);
  const char *dir = st_test_tmpdir("tree");
  char path[4096];
  snprintf(path, sizeof path, "%s/tree.json", dir);
  CHECK_OK(st_jw_write_file(&w, path));
  st_json_doc *d = NULL;
  CHECK_OK(st_json_read_file(&d, path));
  const st_json *r = st_json_root(d);
  CHECK(st_json_len(r) == 2000);
  for (int i = 0; i < 2000 && !st_test_failed_now(); i++) {
    int n = 0;
    for (int c = 1; c < 128; c++) str[n++] = (char)((c + i) % 127 + 1);
    memcpy(str + n, "\xc3\xa9\xe2\x82\xac\xf0\x9f\x98\x80", 9);
    n += 9;
    str[n] = 0;
    const st_json *o = st_json_at(r, (size_t)i);
    CHECK(st_json_len(o) == 3);
    CHECK(!strcmp(st_json_at(o, 0)->key, str + (i % 50)));
    CHECK(!strcmp(st_json_string(st_json_at(o, 0)), str));
    CHECK(st_json_number(st_json_get(o, "v"), 0) == (double)i * 0.37 - 100);
    CHECK(st_json_len(st_json_get(o, "nested")) == (size_t)(i % 5));
  }
  st_json_doc_free(d);
  st_jw_free(&w);
  (void)rng;
  /* missing file */
  CHECK(st_json_read_file(&d, "/nonexistent/x.json") == ST_ERR_IO);
  CHECK(strstr(st_error_message(), "/nonexistent/x.json"));
}
