/* Files and directories: atomic output, paths, whole-file reads.
 *
 * Every output seathru writes goes through st_afile (temp file in the same
 * directory + fsync + rename), so a killed run never leaves a half-written
 * file under the final name.  Directories of outputs use st_adir: build in
 * "DIR.tmp-XXXX", then rename over DIR. */
#ifndef ST_FS_H
#define ST_FS_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_afile st_afile;

/* Opens a temp file beside `path`; write through st_afile_fp(). */
int st_afile_open(st_afile **out, const char *path);
FILE *st_afile_fp(st_afile *f);
const char *st_afile_tmp_path(const st_afile *f); /* for libraries that want a name */
/* Flushes, fsyncs and renames onto the final path; frees f in all cases. */
int st_afile_commit(st_afile *f);
/* Removes the temp file and frees f.  Safe with NULL. */
void st_afile_abort(st_afile *f);

/* Writes a whole buffer atomically. */
int st_write_file_atomic(const char *path, const void *data, size_t size);
/* Reads a whole file; *data is malloc'ed and NUL-terminated (not counted). */
int st_read_file(const char *path, uint8_t **data, size_t *size);

/* mkdir -p; succeeds if the directory exists. */
int st_mkdirs(const char *path);
int st_path_exists(const char *path);
int st_is_dir(const char *path);
/* Removes a file or a directory tree; missing is not an error. */
int st_remove_tree(const char *path);
/* dst = a + "/" + b (b absolute wins); returns ST_ERR_ARG on overflow. */
int st_path_join(char *dst, size_t cap, const char *a, const char *b);
/* File stem ("dir/img_01.png" -> "img_01") into dst. */
void st_path_stem(char *dst, size_t cap, const char *path);

/* Atomic directory output. st_adir_open makes "PATH.tmp-PID-N" and returns its
 * path in tmp; st_adir_commit replaces PATH by it (an existing PATH is moved
 * aside and removed only after the rename succeeded). */
int st_adir_open(const char *path, char *tmp, size_t cap);
int st_adir_commit(const char *tmp, const char *path);
void st_adir_abort(const char *tmp);

#ifdef __cplusplus
}
#endif
#endif
