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

/* --min_water_contrast, the same option on render, depth, eval, export_mesh
 * and export_points (field/st_render.h: rays below it render as water); def
 * is the command's default (a numeric macro: its text goes into the help). */
#define ST_CLI_STR(x) #x
#define ST_CLI_XSTR(x) ST_CLI_STR(x)
#define ST_CLI_OPT_WATER_CONTRAST(ptr, def)                                                                     \
  {"min_water_contrast", ST_OPT_DOUBLE, (ptr), 0,                                                               \
   "surfaces that change the render less than this (relative) against open water are water: no depth, no clean " \
   "colour (" ST_CLI_XSTR(def) "; 0 = off)",                                                                    \
   0}
/* -1 when v is a valid --min_water_contrast (>= 0), else prints the error
 * and returns the exit code for bad options (2). */
int st_cli_check_water_contrast(const char *cmd, double v);

#endif
