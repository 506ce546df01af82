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
  char joined[ST_ERROR_CAP];
  va_list ap;
  va_start(ap, fmt);
  int n = vsnprintf(joined, sizeof joined, fmt, ap);
  va_end(ap);
  size_t len = n < 0 ? 0 : ((size_t)n < sizeof joined ? (size_t)n : sizeof joined - 1);
  /* Append ": old message" by hand: the old text may fill the buffer, and the
   * joined message is simply cut at the cap. */
  if (g_msg[0] && len + 2 < sizeof joined) {
    joined[len++] = ':';
    joined[len++] = ' ';
    size_t old = strlen(g_msg), room = sizeof joined - 1 - len;
    if (old > room) old = room;
    memcpy(joined + len, g_msg, old);
    len += old;
  }
  joined[len] = 0;
  memcpy(g_msg, joined, len + 1);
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
