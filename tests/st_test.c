#define _GNU_SOURCE
#include "tests/st_test.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "colmap_ext/st_dataset.h"

#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <time.h>

#define MAX_TESTS 512
static struct { const char *name; st_test_fn fn; } g_tests[MAX_TESTS];
static int g_ntests;
static int g_cur_failed;
static const char *g_prog = "test";

void st_test_register(const char *name, st_test_fn fn) {
  if (g_ntests < MAX_TESTS) g_tests[g_ntests].name = name, g_tests[g_ntests].fn = fn, g_ntests++;
}

void st_test_fail(const char *file, int line, const char *fmt, ...) {
  va_list ap;
  fprintf(stderr, "  FAIL %s:%d: ", file, line);
  va_start(ap, fmt);
  vfprintf(stderr, fmt, ap);
  va_end(ap);
  fputc('\n', stderr);
  g_cur_failed++;
}

int st_test_failed_now(void) { return g_cur_failed; }

const char *st_test_tmpdir(const char *name) {
  static _Thread_local char path[4096];
  const char *root = getenv("SEATHRU_TEST_TMP");
  if (!root || !*root) root = "/tmp/seathru_test";
  snprintf(path, sizeof path, "%s/%s/%s", root, g_prog, name);
  st_remove_tree(path);
  if (st_mkdirs(path)) {
    fprintf(stderr, "cannot create %s: %s\n", path, st_error_message());
    exit(2);
  }
  return path;
}

const char *st_test_cli(void) {
  const char *p = getenv("SEATHRU_BIN");
  return p && *p ? p : "build/seathru";
}

int st_test_system(const char *fmt, ...) {
  char cmd[16384];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(cmd, sizeof cmd, fmt, ap);
  va_end(ap);
  int rc = system(cmd);
  if (rc == -1) return -1;
  return WIFEXITED(rc) ? WEXITSTATUS(rc) : 128 + WTERMSIG(rc);
}

int main(int argc, char **argv) {
  const char *slash = strrchr(argv[0], '/');
  g_prog = slash ? slash + 1 : argv[0];
  const char *only = argc > 1 ? argv[1] : getenv("ST_TEST_FILTER");
  int passed = 0, failed = 0;
  for (int i = 0; i < g_ntests; i++) {
    if (only && *only && !strstr(g_tests[i].name, only)) continue;
    g_cur_failed = 0;
    st_error_clear();
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    g_tests[i].fn();
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double dt = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    if (g_cur_failed) {
      failed++;
      printf("[FAIL] %s (%.2fs)\n", g_tests[i].name, dt);
    } else {
      passed++;
      printf("[ ok ] %s (%.2fs)\n", g_tests[i].name, dt);
    }
    fflush(stdout);
  }
  printf("%s: %d passed, %d failed\n", g_prog, passed, failed);
  return failed ? 1 : (passed ? 0 : 1);
}

int st_test_load_sim(st_dataset **ds, const char *ws, int load_test) {
  char sp[4200], lin[4200], tl[4200];
  snprintf(sp, sizeof sp, "%s/sparse_gt/0", ws);
  snprintf(lin, sizeof lin, "%s/linear", ws);
  snprintf(tl, sizeof tl, "%s/test_images.txt", ws);
  st_dataset_config c;
  st_dataset_config_default(&c);
  c.workspace_path = ws;
  c.input_path = sp;
  c.linear_image_path = lin;
  c.test_image_list_path = tl;
  c.load_test = load_test;
  return st_dataset_load(ds, &c);
}
