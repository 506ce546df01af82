/* Runs the real COLMAP binary on a simulated workspace (fork/exec, no shell,
 * so paths with spaces or quotes are safe). */
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <unistd.h>

#include "core/st_error.h"
#include "core/st_fs.h"
#include "sim/st_sim.h"

/* Last non-empty line of the log, for the error message. */
static void log_tail(const char *log, char *dst, size_t cap) {
  dst[0] = 0;
  uint8_t *data = NULL;
  size_t n = 0;
  if (st_read_file(log, &data, &n)) return;
  while (n && (data[n - 1] == '\n' || data[n - 1] == '\r')) n--;
  size_t b = n;
  while (b && data[b - 1] != '\n') b--;
  size_t len = n - b < cap - 1 ? n - b : cap - 1;
  memcpy(dst, data + b, len);
  dst[len] = 0;
  free(data);
}

static int run_step(const char *bin, char *const argv[], const char *log, const char *step) {
  pid_t pid = fork();
  if (pid < 0) return st_error_set(ST_ERR_EXTERNAL, "colmap %s: fork failed: %s", step, strerror(errno));
  if (pid == 0) {
    int fd = open(log, O_WRONLY | O_CREAT | O_APPEND, 0644);
    if (fd >= 0) {
      dup2(fd, 1);
      dup2(fd, 2);
      close(fd);
    }
    setenv("QT_QPA_PLATFORM", "offscreen", 1);
    execvp(bin, argv);
    fprintf(stderr, "cannot execute %s: %s\n", bin, strerror(errno));
    _exit(127);
  }
  int status = 0;
  while (waitpid(pid, &status, 0) < 0)
    if (errno != EINTR) return st_error_set(ST_ERR_EXTERNAL, "colmap %s: waitpid failed: %s", step, strerror(errno));
  if (WIFEXITED(status) && WEXITSTATUS(status) == 0) return ST_OK;
  char tail[512];
  log_tail(log, tail, sizeof tail);
  if (WIFEXITED(status))
    return st_error_set(ST_ERR_EXTERNAL, "colmap %s failed with exit status %d (%s): %s", step, WEXITSTATUS(status),
                        log, tail);
  return st_error_set(ST_ERR_EXTERNAL, "colmap %s was killed by signal %d (%s): %s", step,
                      WIFSIGNALED(status) ? WTERMSIG(status) : -1, log, tail);
}

int st_sim_run_colmap(const char *ws, const char *colmap_bin, int single_camera, double focal_factor,
                      const double *known_pinhole, int num_threads, int verbose) {
  const char *bin = colmap_bin && *colmap_bin ? colmap_bin : getenv("SEATHRU_COLMAP");
  if (!bin || !*bin) bin = "colmap";
  char db[4096], images[4096], sparse[4096], log[4096], model0[4200], thr[32], sc[8], ff[64];
  if (snprintf(db, sizeof db, "%s/database.db", ws) >= (int)sizeof db ||
      snprintf(images, sizeof images, "%s/images", ws) >= (int)sizeof images ||
      snprintf(sparse, sizeof sparse, "%s/sparse", ws) >= (int)sizeof sparse ||
      snprintf(log, sizeof log, "%s/colmap.log", ws) >= (int)sizeof log)
    return st_error_set(ST_ERR_ARG, "%s: workspace path too long", ws);
  snprintf(thr, sizeof thr, "%d", num_threads > 0 ? num_threads : -1);
  snprintf(sc, sizeof sc, "%d", single_camera ? 1 : 0);
  /* Without EXIF COLMAP starts from f = 1.2 max(w, h); for a forward-moving
   * rig that start can converge to a wrong focal length and a bent
   * trajectory, so pass the focal a camera's EXIF would give (still refined
   * by bundle adjustment). */
  snprintf(ff, sizeof ff, "%.9g", focal_factor > 0 ? focal_factor : 1.2);
  int rc = st_mkdirs(sparse);
  if (rc) return rc;
  st_remove_tree(db);
  char params[256];
  if (known_pinhole)
    snprintf(params, sizeof params, "%.17g,%.17g,%.17g,0", 0.5 * (known_pinhole[0] + known_pinhole[1]),
             known_pinhole[2], known_pinhole[3]);
  char *fe[] = {(char *)bin, "feature_extractor", "--database_path", db, "--image_path", images,
                "--ImageReader.single_camera", sc, "--ImageReader.default_focal_length_factor", ff,
                "--SiftExtraction.use_gpu", "0", "--SiftExtraction.num_threads", thr,
                known_pinhole ? "--ImageReader.camera_params" : NULL, params, NULL};
  char *em[] = {(char *)bin, "exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0",
                "--SiftMatching.num_threads", thr, NULL};
  /* Known intrinsics: SIMPLE_RADIAL (COLMAP's default model) with k = 0,
   * held fixed in bundle adjustment. */
  char *mp[] = {(char *)bin, "mapper", "--database_path", db, "--image_path", images, "--output_path", sparse,
                "--Mapper.num_threads", thr, known_pinhole ? "--Mapper.ba_refine_focal_length" : NULL, "0",
                "--Mapper.ba_refine_extra_params", "0", "--Mapper.ba_refine_principal_point", "0", NULL};
  struct {
    char **argv;
    const char *name;
  } steps[] = {{fe, "feature_extractor"}, {em, "exhaustive_matcher"}, {mp, "mapper"}};
  for (size_t s = 0; s < 3; s++) {
    if (verbose) fprintf(stderr, "simulate: colmap %s\n", steps[s].name);
    if ((rc = run_step(bin, steps[s].argv, log, steps[s].name))) return rc;
  }
  snprintf(model0, sizeof model0, "%s/0", sparse);
  if (!st_is_dir(model0))
    return st_error_set(ST_ERR_EXTERNAL, "colmap mapper produced no model in %s (see %s): too few matches?", sparse,
                        log);
  return ST_OK;
}
