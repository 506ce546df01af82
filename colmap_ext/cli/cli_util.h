/* Shared helpers of the command implementations. */
#ifndef ST_CLI_UTIL_H
#define ST_CLI_UTIL_H

#include "core/st_args.h"

/* Parses options; on error prints "seathru CMD: message" and returns the exit
 * code to use (2 for bad options, 0 after --help); -1 means go on. */
int st_cli_parse(int argc, char **argv, st_option *opts, size_t nopts, const char *cmd, const char *summary);
/* Prints "seathru CMD: error: <message>" for the current thread's error and
 * returns 1 (the exit code). */
int st_cli_fail(const char *cmd);

#endif
