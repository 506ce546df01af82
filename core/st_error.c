#include "core/st_error.h"

#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#define ST_ERROR_CAP 2048

static _Thread_local char g_msg[ST_ERROR_CAP];
static _Thread_local int g_code;

int st_error_set(int code, const char *fmt, ...) {
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(g_msg, sizeof g_msg, fmt, ap);
  va_end(ap);
  g_code = code;
  return code;
}

int st_error_wrap(int code, const char *fmt, ...) {
  char prefix[ST_ERROR_CAP];
  char old[ST_ERROR_CAP];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(prefix, sizeof prefix, fmt, ap);
  va_end(ap);
  memcpy(old, g_msg, sizeof old);
  if (old[0])
    snprintf(g_msg, sizeof g_msg, "%s: %s", prefix, old);
  else
    snprintf(g_msg, sizeof g_msg, "%s", prefix);
  g_code = code;
  return code;
}

const char *st_error_message(void) { return g_msg[0] ? g_msg : "no error message"; }
int st_error_code(void) { return g_code; }
void st_error_clear(void) {
  g_msg[0] = 0;
  g_code = 0;
}

const char *st_code_name(int code) {
  switch (code) {
  case ST_OK: return "ok";
  case ST_ERR_IO: return "I/O error";
  case ST_ERR_FORMAT: return "format error";
  case ST_ERR_ARG: return "invalid argument";
  case ST_ERR_NOMEM: return "out of memory";
  case ST_ERR_RANGE: return "value out of range";
  case ST_ERR_EXTERNAL: return "external failure";
  case ST_ERR_NUMERIC: return "numerical failure";
  case ST_ERR_STATE: return "invalid state";
  default: return "unknown error";
  }
}
