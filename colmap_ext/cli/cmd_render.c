/* `seathru render`: renders a trained model's views (docs/cli.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_medium_json.h"
#include "field/st_trainer.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

const char st_cmd_render_help[] = "render a trained model: medium, clean, backscatter, direct, depth";

static int write_planes(const char *dir, const char *stem, const char *suffix, const float *planes, int w, int h,
                        int channels, int png) {
  st_image img;
  int rc = st_image_alloc(&img, w, h, channels);
  if (rc) return rc;
  size_t n = (size_t)w * h;
  for (size_t i = 0; i < n; i++)
    for (int c = 0; c < channels; c++) img.pixels[i * channels + c] = planes[c * n + i];
  char name[1100], path[4096];
  snprintf(name, sizeof name, "%s.%s.exr", stem, suffix);
  if (!(rc = st_path_join(path, sizeof path, dir, name))) rc = st_image_write_exr(path, &img, 0);
  if (!rc && png) {
    snprintf(name, sizeof name, "%s.%s.png", stem, suffix);
    if (!(rc = st_path_join(path, sizeof path, dir, name))) rc = st_image_write_png8(path, &img);
  }
  st_image_free(&img);
  return rc;
}

int st_cmd_render(int argc, char **argv) {
  const char *cmd = "render";
  const char *model_path = NULL, *output = NULL, *input_path = NULL, *list_path = NULL, *medium_path = NULL;
  int64_t num_threads = 0;
  int quiet = 0;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M (seathru train)", 0},
      {"output_path", ST_OPT_STRING, &output, 1, "directory for the renders", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "COLMAP model with the cameras to render (default M/sparse)", 0},
      {"image_list_path", ST_OPT_STRING, &list_path, 0, "render only these image names (one a line)", 0},
      {"medium_path", ST_OPT_STRING, &medium_path, 0, "medium.json: constant water that replaces the fitted one", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Writes STEM.{medium,clean,backscatter,direct}.exr (linear), STEM.depth.exr (z-depth, COLMAP "
                         "units, 0 = no surface) and STEM.{medium,clean}.png previews.");
  if (prc >= 0) return prc;
  if (num_threads > 0) omp_set_num_threads((int)num_threads);

  char ckpt[4096], sparse[4096];
  if (st_path_join(ckpt, sizeof ckpt, model_path, "field.ckpt") || st_path_join(sparse, sizeof sparse, model_path, "sparse")) {
    st_error_set(ST_ERR_ARG, "path too long");
    return st_cli_fail(cmd);
  }
  st_field *f = NULL;
  st_occupancy *occ = NULL;
  st_model_state ms;
  st_dataset *ds = NULL;
  char **names = NULL;
  size_t nnames = 0;
  double med_colmap[ST_MED_NCH];
  float med_norm[ST_MED_NCH];
  int rc;
  if ((rc = st_trained_load(ckpt, &f, &occ, &ms))) return st_cli_fail(cmd);
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = ms.medium_kind;
  vc.progress = !quiet;
  if (medium_path) {
    if ((rc = st_medium_json_read(medium_path, med_colmap, NULL))) goto fail;
    /* COLMAP units -> normalised: sigma_norm = sigma_colmap / scale */
    for (int c = 0; c < ST_MED_NCH; c++)
      med_norm[c] = (float)(c >= ST_MED_BS_R ? med_colmap[c] / ms.norm.scale : med_colmap[c]);
    vc.medium_const = med_norm;
    vc.medium_kind = ST_MEDIUM_6;
  }
  st_dataset_config dc;
  st_dataset_config_default(&dc);
  dc.input_path = input_path ? input_path : sparse;
  dc.image_path = ".";
  dc.load_train = 0;
  if ((rc = st_dataset_load(&ds, &dc))) goto fail;
  st_dataset_set_norm(ds, &ms.norm);
  const st_model *m = st_dataset_model(ds);
  if (list_path && (rc = st_read_name_list(list_path, &names, &nnames))) goto fail;
  size_t todo = list_path ? nnames : m->num_images;
  int64_t *sel = malloc((todo ? todo : 1) * sizeof *sel);
  if (!sel) {
    rc = st_error_set(ST_ERR_NOMEM, "out of memory");
    goto fail;
  }
  for (size_t k = 0; k < todo; k++) {
    sel[k] = list_path ? st_model_find_image_by_name(m, names[k]) : (int64_t)k;
    if (sel[k] < 0) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: line %zu: '%s' is not an image of the model %s", list_path, k + 1,
                        names[k], dc.input_path);
      free(sel);
      goto fail;
    }
  }
  if ((rc = st_mkdirs(output))) {
    free(sel);
    goto fail;
  }
  for (size_t k = 0; k < todo && !rc; k++) {
    const st_image_rec *im = &m->images[sel[k]];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    float near, far;
    st_dataset_near_far(ds, (size_t)sel[k], &near, &far);
    st_view_image v;
    if ((rc = st_render_view(f, occ, &ms.norm, cam, im, near, far, &vc, &v))) break;
    char stem[1024];
    st_path_stem(stem, sizeof stem, im->name);
    if (!(rc = write_planes(output, stem, "medium", v.rgb, v.width, v.height, 3, 1)) &&
        !(rc = write_planes(output, stem, "clean", v.clean, v.width, v.height, 3, 1)) &&
        !(rc = write_planes(output, stem, "backscatter", v.backscatter, v.width, v.height, 3, 0)) &&
        !(rc = write_planes(output, stem, "direct", v.direct, v.width, v.height, 3, 0)))
      rc = write_planes(output, stem, "depth", v.depth, v.width, v.height, 1, 0);
    st_view_image_free(&v);
    if (!quiet) {
      if (isatty(fileno(stderr)))
        fprintf(stderr, "\r\033[Kseathru render: %zu/%zu %s", k + 1, todo, im->name);
      else
        fprintf(stderr, "seathru render: %zu/%zu %s\n", k + 1, todo, im->name);
    }
  }
  if (!quiet && isatty(fileno(stderr))) fputc('\n', stderr);
  free(sel);
  if (rc) goto fail;
  printf("rendered %zu views into %s\n", todo, output);
  st_free_name_list(names, nnames);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 0;
fail:
  st_cli_fail(cmd);
  st_free_name_list(names, nnames);
  st_dataset_free(ds);
  st_occ_free(occ);
  st_field_free(f);
  return 1;
}
