/* seathru model_converter: COLMAP's model_converter for sparse models.
 * The input format is detected (all three .bin files present -> BIN, else
 * TXT); records keep the input order; the three outputs are written to temp
 * files and renamed only once all of them are complete. */
#include <stdio.h>
#include <strings.h>

#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"

const char st_cmd_model_converter_help[] = "convert a COLMAP sparse model between BIN and TXT";

int st_cmd_model_converter(int argc, char **argv) {
  const char *in = NULL, *out = NULL, *type = NULL, *qmode = "exact";
  st_option opts[] = {
      {"input_path", ST_OPT_STRING, &in, 1, "directory with cameras/images/points3D.{bin,txt}", 0},
      {"output_path", ST_OPT_STRING, &out, 1, "output directory (created if missing)", 0},
      {"output_type", ST_OPT_STRING, &type, 1, "BIN or TXT", 0},
      {"qvec_normalization", ST_OPT_STRING, &qmode, 0,
       "exact (default: keep unit quaternions bit for bit) or colmap (renormalise as COLMAP 3.8 does)", 0},
  };
  int rc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof *opts, "model_converter",
                        "Converts a COLMAP sparse model (cameras, images, points3D) between BIN and TXT.");
  if (rc >= 0) return rc;
  st_model_format fmt;
  if (!strcasecmp(type, "bin")) fmt = ST_MODEL_BIN;
  else if (!strcasecmp(type, "txt")) fmt = ST_MODEL_TXT;
  else {
    st_error_set(ST_ERR_ARG, "--output_type must be BIN or TXT, got '%s'", type);
    fprintf(stderr, "seathru model_converter: error: %s\n", st_error_message());
    return 2;
  }
  unsigned flags;
  if (!strcasecmp(qmode, "exact")) flags = 0;
  else if (!strcasecmp(qmode, "colmap")) flags = ST_MODEL_QVEC_COLMAP;
  else {
    st_error_set(ST_ERR_ARG, "--qvec_normalization must be exact or colmap, got '%s'", qmode);
    fprintf(stderr, "seathru model_converter: error: %s\n", st_error_message());
    return 2;
  }
  st_model m;
  if (st_model_read_ex(&m, in, ST_MODEL_AUTO, flags)) return st_cli_fail("model_converter");
  rc = st_model_write_ex(&m, out, fmt, flags);
  st_model_free(&m);
  if (rc) return st_cli_fail("model_converter");
  return 0;
}
