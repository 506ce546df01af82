#include "colmap_ext/cli/cli_util.h"
#include "core/st_error.h"

#include <stdio.h>

int st_cli_parse(int argc, char **argv, st_option *opts, size_t nopts, const char *cmd, const char *summary) {
  int rc = st_args_parse(argc, argv, opts, nopts, cmd, summary);
  if (rc == 1) return 0;
  if (rc != 0) {
    fprintf(stderr, "seathru %s: error: %s\n", cmd, st_error_message());
    return 2;
  }
  return -1;
}

int st_cli_fail(const char *cmd) {
  fprintf(stderr, "seathru %s: error: %s\n", cmd, st_error_message());
  return 1;
}

int st_cli_check_water_contrast(const char *cmd, double v) {
  if (v >= 0) return -1;
  st_error_set(ST_ERR_ARG, "--min_water_contrast must be >= 0 (0 = off)");
  return st_cli_fail(cmd) + 1;
}
