#include "field/st_medium_json.h"

#include "core/st_error.h"
#include "core/st_json.h"

#include <math.h>
#include <string.h>

int st_medium_json_write(const char *path, const st_medium_summary *s, double scale) {
  double bd[3], bb[3], bi[3], sd[3], sb[3], si[3];
  for (int k = 0; k < 3; k++) {
    bd[k] = s->beta_D[k] * scale, bb[k] = s->beta_B[k] * scale, bi[k] = s->B_inf[k];
    sd[k] = s->beta_D_std[k] * scale, sb[k] = s->beta_B_std[k] * scale, si[k] = s->B_inf_std[k];
  }
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "kind", st_medium_kind_name(s->kind));
  st_jw_kv_string(&w, "units", "1/COLMAP unit (the model's frame)");
  st_jw_kv_numbers(&w, "beta_D", bd, 3);
  st_jw_kv_numbers(&w, "beta_B", bb, 3);
  st_jw_kv_numbers(&w, "B_inf", bi, 3);
  st_jw_key(&w, "spread");
  st_jw_begin_object(&w);
  st_jw_kv_numbers(&w, "beta_D", sd, 3);
  st_jw_kv_numbers(&w, "beta_B", sb, 3);
  st_jw_kv_numbers(&w, "B_inf", si, 3);
  st_jw_end_object(&w);
  st_jw_key(&w, "medium");
  st_jw_begin_object(&w);
  st_jw_kv_numbers(&w, "beta_D", bd, 3);
  st_jw_kv_numbers(&w, "beta_B", bb, 3);
  st_jw_kv_numbers(&w, "B_inf", bi, 3);
  st_jw_end_object(&w);
  st_jw_kv_number(&w, "normalization_scale", scale);
  st_jw_kv_int(&w, "num_directions", (int64_t)s->num_directions);
  st_jw_kv_string(&w, "note",
                  "beta_D = sigma_attn (direct attenuation), beta_B = sigma_bs (backscatter), B_inf = c_med; "
                  "mean and spread over training rays (their view directions and, when the medium sees the ray "
                  "origin, their cameras)");
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

int st_medium_json_read(const char *path, double med[ST_MED_NCH], int *kind) {
  st_json_doc *doc;
  int rc = st_json_read_file(&doc, path);
  if (rc) return rc;
  const st_json *root = st_json_root(doc);
  const st_json *src = st_json_get(root, "beta_D") ? root : st_json_get(root, "medium");
  double bd[3], bb[3], bi[3];
  if (!src) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: no beta_D/beta_B/B_inf (top level or under \"medium\")", path);
    goto done;
  }
  if ((rc = st_json_get_numbers(src, "beta_D", bd, 3, path)) || (rc = st_json_get_numbers(src, "beta_B", bb, 3, path)) ||
      (rc = st_json_get_numbers(src, "B_inf", bi, 3, path)))
    goto done;
  for (int k = 0; k < 3; k++) {
    if (!(bd[k] >= 0) || !(bb[k] >= 0) || !isfinite(bd[k]) || !isfinite(bb[k]) || !(bi[k] >= 0) || !isfinite(bi[k])) {
      rc = st_error_set(ST_ERR_RANGE, "%s: coefficients must be finite and >= 0", path);
      goto done;
    }
    med[ST_MED_CMED_R + k] = bi[k];
    med[ST_MED_BS_R + k] = bb[k];
    med[ST_MED_ATTN_R + k] = bd[k];
  }
  if (kind) {
    const char *ks = st_json_string(st_json_get(root, "kind"));
    int k = ks ? st_medium_kind_from_name(ks) : ST_MEDIUM_6;
    *kind = k < 0 ? ST_MEDIUM_6 : k;
  }
done:
  st_json_doc_free(doc);
  return rc;
}
