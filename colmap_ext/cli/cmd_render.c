/* `seathru render`: renders a trained model's views (docs/cli.md). */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_depth_export.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "field/st_medium_json.h"
#include "field/st_render.h"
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

/* --depth_formats: the z-depth also as float32 TIFF (STEM.depth.tiff) and/or
 * 16-bit PNG (STEM.depth.png, depth = value * png16_step from the side-car
 * STEM.depth.png.json), the Sea-thru encodings of `seathru depth`
 * (colmap_ext/st_depth_export.h, docs/depth.md). */
static int write_depth_extra(const char *dir, const char *stem, const float *depth, int w, int h, int tiff, int png16) {
  size_t n = (size_t)w * h;
  char name[1100], path[4096];
  st_image img;
  int rc = st_image_alloc(&img, w, h, 1);
  if (rc) return rc;
  if (tiff) {
    memcpy(img.pixels, depth, n * sizeof(float));
    snprintf(name, sizeof name, "%s.depth.tiff", stem);
    if (!(rc = st_path_join(path, sizeof path, dir, name))) rc = st_image_write_tiff_float(path, &img);
  }
  if (!rc && png16) {
    st_depth_range r;
    if (!(rc = st_depth_range_of(depth, n, &r))) {
      double step = st_depth_png16_step(r.max);
      st_depth_png16_encode(depth, n, step, img.pixels);
      snprintf(name, sizeof name, "%s.depth.png", stem);
      if (!(rc = st_path_join(path, sizeof path, dir, name))) rc = st_image_write_png16(path, &img);
      if (!rc) {
        st_json_writer jw;
        st_jw_init(&jw, 1);
        st_jw_begin_object(&jw);
        st_jw_kv_string(&jw, "decode", "depth = png_value * png16_step; png_value 0 = no depth");
        st_jw_kv_number(&jw, "png16_step", step);
        st_jw_kv_string(&jw, "units", "COLMAP model units (z-depth along the optical axis)");
        st_jw_end_object(&jw);
        snprintf(name, sizeof name, "%s.depth.png.json", stem);
        if (!(rc = st_path_join(path, sizeof path, dir, name))) rc = st_jw_write_file(&jw, path);
        st_jw_free(&jw);
      }
    }
  }
  st_image_free(&img);
  return rc;
}

int st_cmd_render(int argc, char **argv) {
  const char *cmd = "render";
  const char *model_path = NULL, *output = NULL, *input_path = NULL, *list_path = NULL, *medium_path = NULL;
  int64_t num_threads = 0;
  int quiet = 0;
  const char *depth_formats = "exr";
  double min_contrast = ST_MIN_WATER_CONTRAST_DEFAULT;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model directory M (seathru train)", 0},
      {"output_path", ST_OPT_STRING, &output, 1, "directory for the renders", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "COLMAP model with the cameras to render (default M/sparse)", 0},
      {"image_list_path", ST_OPT_STRING, &list_path, 0, "render only these image names (one a line)", 0},
      ST_CLI_OPT_WATER_CONTRAST(&min_contrast, ST_MIN_WATER_CONTRAST_DEFAULT),
      {"medium_path", ST_OPT_STRING, &medium_path, 0, "medium.json: constant water that replaces the fitted one", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
      {"depth_formats", ST_OPT_STRING, &depth_formats, 0, "depth files besides STEM.depth.exr: tiff,png16 (exr)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Writes STEM.{medium,clean,backscatter,direct}.exr (linear), STEM.depth.exr (z-depth, COLMAP "
                         "units, 0 = no surface) and STEM.{medium,clean}.png previews.");
  if (prc >= 0) return prc;
  if ((prc = st_cli_check_water_contrast(cmd, min_contrast)) >= 0) return prc;
  if (num_threads > 0) omp_set_num_threads((int)num_threads);
  int want_tiff = 0, want_png16 = 0;
  {
    char fmts[256];
    snprintf(fmts, sizeof fmts, "%s", depth_formats);
    for (char *sv = NULL, *tok = strtok_r(fmts, ",", &sv); tok; tok = strtok_r(NULL, ",", &sv)) {
      if (!strcmp(tok, "tiff"))
        want_tiff = 1;
      else if (!strcmp(tok, "png16"))
        want_png16 = 1;
      else if (strcmp(tok, "exr")) {
        st_error_set(ST_ERR_ARG, "--depth_formats: '%s' is not exr|tiff|png16", tok);
        return st_cli_fail(cmd) + 1;
      }
    }
  }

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
  vc.min_contrast = (float)min_contrast;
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
    /* the water contrast map (st_render.h): how far each pixel's surface
     * stands out from open water; INFINITY (in air) is written as 1e30 */
    if (!rc) {
      size_t np = (size_t)v.width * (size_t)v.height;
      for (size_t q = 0; q < np; q++)
        if (!(v.contrast[q] <= 1e30f)) v.contrast[q] = 1e30f;
      rc = write_planes(output, stem, "contrast", v.contrast, v.width, v.height, 1, 0);
    }
    if (!rc && (want_tiff || want_png16))
      rc = write_depth_extra(output, stem, v.depth, v.width, v.height, want_tiff, want_png16);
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
