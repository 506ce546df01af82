#define _GNU_SOURCE
#include "core/st_fs.h"
#include "core/st_error.h"

#include <dirent.h>
#include <errno.h>
#include <ftw.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

struct st_afile {
  FILE *fp;
  char *path;
  char *tmp;
};

static atomic_uint g_tmp_counter;

int st_afile_open(st_afile **out, const char *path) {
  *out = NULL;
  st_afile *f = calloc(1, sizeof *f);
  if (!f) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  size_t n = strlen(path);
  f->path = strdup(path);
  f->tmp = malloc(n + 64);
  if (!f->path || !f->tmp) {
    free(f->path), free(f->tmp), free(f);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  snprintf(f->tmp, n + 64, "%s.tmp-%d-%u", path, (int)getpid(), atomic_fetch_add(&g_tmp_counter, 1));
  f->fp = fopen(f->tmp, "wb");
  if (!f->fp) {
    int e = errno;
    free(f->path), free(f->tmp), free(f);
    return st_error_set(ST_ERR_IO, "%s: cannot create: %s", path, strerror(e));
  }
  *out = f;
  return ST_OK;
}

FILE *st_afile_fp(st_afile *f) { return f->fp; }
const char *st_afile_tmp_path(const st_afile *f) { return f->tmp; }

static void afile_free(st_afile *f) {
  free(f->path);
  free(f->tmp);
  free(f);
}

int st_afile_commit(st_afile *f) {
  int rc = ST_OK;
  if (f->fp) {
    if (fflush(f->fp) != 0 || ferror(f->fp))
      rc = st_error_set(ST_ERR_IO, "%s: write failed: %s", f->path, strerror(errno));
    else if (fsync(fileno(f->fp)) != 0 && errno != EINVAL)
      rc = st_error_set(ST_ERR_IO, "%s: fsync failed: %s", f->path, strerror(errno));
    if (fclose(f->fp) != 0 && rc == ST_OK)
      rc = st_error_set(ST_ERR_IO, "%s: close failed: %s", f->path, strerror(errno));
    f->fp = NULL;
  }
  if (rc == ST_OK && rename(f->tmp, f->path) != 0)
    rc = st_error_set(ST_ERR_IO, "%s: rename failed: %s", f->path, strerror(errno));
  if (rc != ST_OK) unlink(f->tmp);
  afile_free(f);
  return rc;
}

void st_afile_abort(st_afile *f) {
  if (!f) return;
  if (f->fp) fclose(f->fp);
  unlink(f->tmp);
  afile_free(f);
}

int st_write_file_atomic(const char *path, const void *data, size_t size) {
  st_afile *f;
  int rc = st_afile_open(&f, path);
  if (rc) return rc;
  if (size && fwrite(data, 1, size, st_afile_fp(f)) != size) {
    int e = errno;
    st_afile_abort(f);
    return st_error_set(ST_ERR_IO, "%s: write failed: %s", path, strerror(e));
  }
  return st_afile_commit(f);
}

int st_read_file(const char *path, uint8_t **data, size_t *size) {
  *data = NULL;
  *size = 0;
  FILE *fp = fopen(path, "rb");
  if (!fp) return st_error_set(ST_ERR_IO, "%s: cannot open: %s", path, strerror(errno));
  size_t cap = 1 << 16, n = 0;
  uint8_t *buf = malloc(cap + 1);
  if (!buf) {
    fclose(fp);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  for (;;) {
    if (n == cap) {
      uint8_t *nb = realloc(buf, cap * 2 + 1);
      if (!nb) {
        free(buf);
        fclose(fp);
        return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
      }
      buf = nb;
      cap *= 2;
    }
    size_t got = fread(buf + n, 1, cap - n, fp);
    n += got;
    if (got == 0) break;
  }
  int err = ferror(fp);
  fclose(fp);
  if (err) {
    free(buf);
    return st_error_set(ST_ERR_IO, "%s: read failed", path);
  }
  buf[n] = 0;
  *data = buf;
  *size = n;
  return ST_OK;
}

int st_mkdirs(const char *path) {
  char tmp[4096];
  size_t n = strlen(path);
  if (n == 0 || n >= sizeof tmp) return st_error_set(ST_ERR_ARG, "%s: bad directory path", path);
  memcpy(tmp, path, n + 1);
  for (size_t i = 1; i <= n; i++) {
    if (tmp[i] == '/' || tmp[i] == 0) {
      char c = tmp[i];
      tmp[i] = 0;
      if (mkdir(tmp, 0777) != 0 && errno != EEXIST)
        return st_error_set(ST_ERR_IO, "%s: cannot create directory: %s", tmp, strerror(errno));
      tmp[i] = c;
    }
  }
  if (!st_is_dir(path)) return st_error_set(ST_ERR_IO, "%s: exists and is not a directory", path);
  return ST_OK;
}

int st_path_exists(const char *path) {
  struct stat st;
  return stat(path, &st) == 0;
}

int st_is_dir(const char *path) {
  struct stat st;
  return stat(path, &st) == 0 && S_ISDIR(st.st_mode);
}

static int rm_cb(const char *p, const struct stat *sb, int flag, struct FTW *ftw) {
  (void)sb, (void)flag, (void)ftw;
  return remove(p);
}

int st_remove_tree(const char *path) {
  struct stat st;
  if (lstat(path, &st) != 0) return ST_OK;
  if (S_ISDIR(st.st_mode)) {
    if (nftw(path, rm_cb, 32, FTW_DEPTH | FTW_PHYS) != 0)
      return st_error_set(ST_ERR_IO, "%s: cannot remove: %s", path, strerror(errno));
  } else if (remove(path) != 0) {
    return st_error_set(ST_ERR_IO, "%s: cannot remove: %s", path, strerror(errno));
  }
  return ST_OK;
}

int st_path_join(char *dst, size_t cap, const char *a, const char *b) {
  int n;
  if (b[0] == '/' || a[0] == 0)
    n = snprintf(dst, cap, "%s", b);
  else if (a[strlen(a) - 1] == '/')
    n = snprintf(dst, cap, "%s%s", a, b);
  else
    n = snprintf(dst, cap, "%s/%s", a, b);
  if (n < 0 || (size_t)n >= cap) return st_error_set(ST_ERR_ARG, "path too long: %s/%s", a, b);
  return ST_OK;
}

void st_path_stem(char *dst, size_t cap, const char *path) {
  const char *base = strrchr(path, '/');
  base = base ? base + 1 : path;
  const char *dot = strrchr(base, '.');
  size_t n = dot && dot != base ? (size_t)(dot - base) : strlen(base);
  if (n >= cap) n = cap - 1;
  memcpy(dst, base, n);
  dst[n] = 0;
}

int st_adir_open(const char *path, char *tmp, size_t cap) {
  int n = snprintf(tmp, cap, "%s.tmp-%d-%u", path, (int)getpid(), atomic_fetch_add(&g_tmp_counter, 1));
  if (n < 0 || (size_t)n >= cap) return st_error_set(ST_ERR_ARG, "%s: path too long", path);
  st_remove_tree(tmp);
  /* Parent must exist for the final rename. */
  char parent[4096];
  snprintf(parent, sizeof parent, "%s", path);
  char *slash = strrchr(parent, '/');
  if (slash && slash != parent) {
    *slash = 0;
    int rc = st_mkdirs(parent);
    if (rc) return rc;
  }
  return st_mkdirs(tmp);
}

int st_adir_commit(const char *tmp, const char *path) {
  char old[4200];
  old[0] = 0;
  if (st_path_exists(path)) {
    snprintf(old, sizeof old, "%s.old-%d-%u", path, (int)getpid(), atomic_fetch_add(&g_tmp_counter, 1));
    if (rename(path, old) != 0)
      return st_error_set(ST_ERR_IO, "%s: cannot replace: %s", path, strerror(errno));
  }
  if (rename(tmp, path) != 0) {
    int e = errno;
    if (old[0]) rename(old, path);
    return st_error_set(ST_ERR_IO, "%s: rename failed: %s", path, strerror(e));
  }
  if (old[0]) st_remove_tree(old);
  return ST_OK;
}

void st_adir_abort(const char *tmp) { st_remove_tree(tmp); }
