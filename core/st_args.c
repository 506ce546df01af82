#include "core/st_args.h"
#include "core/st_error.h"

#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

int st_parse_vec3(const char *s, double out[3]) {
  const char *p = s;
  for (int i = 0; i < 3; i++) {
    char *end;
    errno = 0;
    out[i] = strtod(p, &end);
    if (end == p || errno || !isfinite(out[i])) return ST_ERR_ARG;
    p = end;
    if (i < 2) {
      if (*p != ',') return ST_ERR_ARG;
      p++;
    }
  }
  return *p == 0 ? ST_OK : ST_ERR_ARG;
}

static const char *type_name(st_opt_type t) {
  switch (t) {
  case ST_OPT_STRING: return "TEXT";
  case ST_OPT_INT: return "INT";
  case ST_OPT_DOUBLE: return "FLOAT";
  case ST_OPT_BOOL: return "0|1";
  case ST_OPT_VEC3: return "X,Y,Z";
  }
  return "";
}

void st_args_print_help(const st_option *opts, size_t nopts, const char *cmd, const char *summary) {
  printf("Usage: seathru %s [options]\n%s\n\nOptions:\n", cmd, summary ? summary : "");
  for (size_t i = 0; i < nopts; i++)
    printf("  --%-28s %-6s %s%s\n", opts[i].name, type_name(opts[i].type), opts[i].help ? opts[i].help : "",
           opts[i].required ? " (required)" : "");
}

int st_args_parse(int argc, char **argv, st_option *opts, size_t nopts, const char *cmd, const char *summary) {
  for (size_t i = 0; i < nopts; i++) opts[i].seen = 0;
  for (int a = 1; a < argc; a++) {
    const char *arg = argv[a];
    if (!strcmp(arg, "-h") || !strcmp(arg, "--help")) {
      st_args_print_help(opts, nopts, cmd, summary);
      return 1;
    }
    if (strncmp(arg, "--", 2) != 0)
      return st_error_set(ST_ERR_ARG, "%s: unexpected argument '%s' (options are --name value)", cmd, arg);
    const char *name = arg + 2;
    const char *eq = strchr(name, '=');
    size_t nlen = eq ? (size_t)(eq - name) : strlen(name);
    st_option *o = NULL;
    for (size_t i = 0; i < nopts; i++)
      if (strlen(opts[i].name) == nlen && !strncmp(opts[i].name, name, nlen)) o = &opts[i];
    if (!o) return st_error_set(ST_ERR_ARG, "%s: unknown option '--%.*s' (see seathru %s --help)", cmd, (int)nlen, name, cmd);
    const char *val;
    if (eq)
      val = eq + 1;
    else {
      if (a + 1 >= argc) return st_error_set(ST_ERR_ARG, "%s: option --%s needs a value", cmd, o->name);
      val = argv[++a];
    }
    char *end;
    errno = 0;
    switch (o->type) {
    case ST_OPT_STRING: *(const char **)o->dst = val; break;
    case ST_OPT_INT: {
      long long v = strtoll(val, &end, 10);
      if (end == val || *end || errno)
        return st_error_set(ST_ERR_ARG, "%s: --%s expects an integer, got '%s'", cmd, o->name, val);
      *(int64_t *)o->dst = v;
      break;
    }
    case ST_OPT_DOUBLE: {
      double v = strtod(val, &end);
      if (end == val || *end || errno || !isfinite(v))
        return st_error_set(ST_ERR_ARG, "%s: --%s expects a number, got '%s'", cmd, o->name, val);
      *(double *)o->dst = v;
      break;
    }
    case ST_OPT_BOOL:
      if (!strcmp(val, "1") || !strcmp(val, "true")) *(int *)o->dst = 1;
      else if (!strcmp(val, "0") || !strcmp(val, "false")) *(int *)o->dst = 0;
      else return st_error_set(ST_ERR_ARG, "%s: --%s expects 0 or 1, got '%s'", cmd, o->name, val);
      break;
    case ST_OPT_VEC3:
      if (st_parse_vec3(val, (double *)o->dst))
        return st_error_set(ST_ERR_ARG, "%s: --%s expects three comma-separated numbers, got '%s'", cmd, o->name, val);
      break;
    }
    o->seen = 1;
  }
  for (size_t i = 0; i < nopts; i++)
    if (opts[i].required && !opts[i].seen)
      return st_error_set(ST_ERR_ARG, "%s: missing required option --%s", cmd, opts[i].name);
  return ST_OK;
}
