/* Error reporting for every seathru module.
 *
 * Functions return an int status: ST_OK (0) or a negative st_code.  The human
 * message (which file, what is wrong) is kept per thread, so independent jobs
 * (tiles, several scenes) in one process do not trample each other. */
#ifndef ST_ERROR_H
#define ST_ERROR_H

#ifdef __cplusplus
extern "C" {
#endif

typedef enum {
  ST_OK = 0,
  ST_ERR_IO = -1,       /* cannot open/read/write a file */
  ST_ERR_FORMAT = -2,   /* file content is corrupt, truncated or unsupported */
  ST_ERR_ARG = -3,      /* invalid argument or option */
  ST_ERR_NOMEM = -4,    /* allocation failed or a size would overflow */
  ST_ERR_RANGE = -5,    /* value out of its valid range (NaN pose, bad size) */
  ST_ERR_EXTERNAL = -6, /* an external program or library failed */
  ST_ERR_NUMERIC = -7,  /* NaN/Inf appeared in a computation */
  ST_ERR_STATE = -8     /* call made in the wrong state */
} st_code;

/* Records the message for the calling thread and returns code, so callers
 * write `return st_error_set(ST_ERR_FORMAT, "%s: truncated", path);`. */
int st_error_set(int code, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
/* Prefixes the current message ("context: old message"), returns code. */
int st_error_wrap(int code, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
const char *st_error_message(void);
int st_error_code(void);
void st_error_clear(void);
const char *st_code_name(int code);

#ifdef __cplusplus
}
#endif
#endif
