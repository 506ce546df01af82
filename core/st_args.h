/* COLMAP-style command-line options: `seathru CMD --name value ...`.
 *
 * A command declares its options in a table, st_args_parse fills them in and
 * rejects unknown names, missing values and malformed numbers with a message
 * that names the option.  `-h`/`--help` prints the table. */
#ifndef ST_ARGS_H
#define ST_ARGS_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum { ST_OPT_STRING, ST_OPT_INT, ST_OPT_DOUBLE, ST_OPT_BOOL, ST_OPT_VEC3 } st_opt_type;

typedef struct {
  const char *name;   /* without the leading "--" */
  st_opt_type type;
  void *dst;          /* const char**, int64_t*, double*, int*, double[3] */
  int required;
  const char *help;
  int seen;           /* set by the parser */
} st_option;

/* Returns ST_OK, ST_ERR_ARG (message set), or 1 when help was printed. */
int st_args_parse(int argc, char **argv, st_option *opts, size_t nopts, const char *cmd, const char *summary);
void st_args_print_help(const st_option *opts, size_t nopts, const char *cmd, const char *summary);
/* Parses "a,b,c" into three doubles. */
int st_parse_vec3(const char *s, double out[3]);

#ifdef __cplusplus
}
#endif
#endif
