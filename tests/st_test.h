/* Minimal test harness.  Each tests/test_NAME.c defines ST_TEST cases; the
 * runner prints one line per case and closes with "N passed, N failed". */
#ifndef ST_TEST_H
#define ST_TEST_H

#include <math.h>
#include <stdio.h>

typedef void (*st_test_fn)(void);
void st_test_register(const char *name, st_test_fn fn);
void st_test_fail(const char *file, int line, const char *fmt, ...) __attribute__((format(printf, 3, 4)));
int st_test_failed_now(void);
/* A fresh empty directory under $SEATHRU_TEST_TMP (or /tmp) for this test. */
const char *st_test_tmpdir(const char *name);
/* Path of the seathru CLI under test ($SEATHRU_BIN). */
const char *st_test_cli(void);
/* Loads a `seathru simulate` workspace as training data: its true cameras
 * (ws/sparse_gt/0), linear images and test list; load_test also loads the
 * test views' pixels.  Returns st_dataset_load's code. */
struct st_dataset;
int st_test_load_sim(struct st_dataset **ds, const char *ws, int load_test);
/* Runs a shell command, returns its exit status (-1 if it could not run). */
int st_test_system(const char *fmt, ...) __attribute__((format(printf, 1, 2)));

#define ST_TEST(name)                                                                   \
  static void name(void);                                                               \
  __attribute__((constructor)) static void name##_reg(void) { st_test_register(#name, name); } \
  static void name(void)

#define CHECK(cond)                                                     \
  do {                                                                  \
    if (!(cond)) st_test_fail(__FILE__, __LINE__, "CHECK(%s)", #cond);  \
  } while (0)
#define CHECK_MSG(cond, ...)                                 \
  do {                                                       \
    if (!(cond)) st_test_fail(__FILE__, __LINE__, __VA_ARGS__); \
  } while (0)
#define CHECK_OK(expr)                                                                                 \
  do {                                                                                                 \
    int st_rc_ = (expr);                                                                               \
    if (st_rc_ != 0) st_test_fail(__FILE__, __LINE__, "%s returned %d: %s", #expr, st_rc_, st_error_message()); \
  } while (0)
/* |a-b| <= tol (absolute), NaN fails. */
#define CHECK_NEAR(a, b, tol)                                                                             \
  do {                                                                                                    \
    double st_a_ = (double)(a), st_b_ = (double)(b), st_t_ = (double)(tol);                               \
    if (!(fabs(st_a_ - st_b_) <= st_t_))                                                                  \
      st_test_fail(__FILE__, __LINE__, "%s = %.12g, %s = %.12g, |diff| %.3g > %.3g", #a, st_a_, #b, st_b_, \
                   fabs(st_a_ - st_b_), st_t_);                                                           \
  } while (0)
/* |a-b| <= rtol*max(|a|,|b|) + atol */
#define CHECK_CLOSE(a, b, rtol, atol)                                                                       \
  do {                                                                                                      \
    double st_a_ = (double)(a), st_b_ = (double)(b);                                                        \
    double st_s_ = fmax(fabs(st_a_), fabs(st_b_));                                                          \
    if (!(fabs(st_a_ - st_b_) <= (rtol) * st_s_ + (atol)))                                                  \
      st_test_fail(__FILE__, __LINE__, "%s = %.12g, %s = %.12g (rtol %g, atol %g)", #a, st_a_, #b, st_b_, \
                   (double)(rtol), (double)(atol));                                                         \
  } while (0)

#endif
