/* docs/cli_reference.md must be what scripts/gen_cli_docs.sh makes from the
 * binary under test: a command or option added without regenerating the
 * reference fails here. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_fs.h"
#include "tests/st_test.h"

ST_TEST(cli_reference_is_current) {
  const char *dir = st_test_tmpdir("cli_docs");
  const char *src = getenv("SEATHRU_SOURCE_DIR");
  CHECK_MSG(src && *src, "SEATHRU_SOURCE_DIR not set (run through ctest)");
  if (!src) return;
  /* Generate into a scratch copy of the script's layout. */
  int rc = st_test_system("mkdir -p '%s/docs' '%s/scripts' && cp '%s/scripts/gen_cli_docs.sh' '%s/scripts/' && "
                          "bash '%s/scripts/gen_cli_docs.sh' '%s' > /dev/null",
                          dir, dir, src, dir, dir, st_test_cli());
  CHECK_MSG(rc == 0, "gen_cli_docs.sh failed (%d)", rc);
  char a[4200], b[4200];
  snprintf(a, sizeof a, "%s/docs/cli_reference.md", dir);
  snprintf(b, sizeof b, "%s/docs/cli_reference.md", src);
  uint8_t *x, *y;
  size_t nx, ny;
  CHECK_OK(st_read_file(a, &x, &nx));
  CHECK_OK(st_read_file(b, &y, &ny));
  if (st_test_failed_now()) return;
  CHECK_MSG(nx == ny && memcmp(x, y, nx) == 0,
            "docs/cli_reference.md is out of date: run scripts/gen_cli_docs.sh build/seathru and commit it");
  free(x);
  free(y);
}
