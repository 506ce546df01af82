/* M/medium.json: the fitted water (or fog) of a trained model.
 *
 *   {"kind": "6", "units": "1/COLMAP unit (the model's frame)",
 *    "beta_D": [r,g,b], "beta_B": [r,g,b], "B_inf": [r,g,b],      mean over the training directions
 *    "spread": {"beta_D": [...], "beta_B": [...], "B_inf": [...]}, standard deviation over them
 *    "medium": {"beta_D", "beta_B", "B_inf"},                       the means again, in gt/medium.json's layout
 *    "normalization_scale": s, "num_directions": n}
 *
 * beta_D is the direct-signal attenuation sigma_attn, beta_B the backscatter
 * coefficient sigma_bs, B_inf the veiling light c_med.  The network works in
 * the normalised frame x_norm = s R (x - c), so a coefficient per normalised
 * unit is s times one per COLMAP unit away: sigma_colmap = sigma_norm * s. */
#ifndef ST_MEDIUM_JSON_H
#define ST_MEDIUM_JSON_H

#include "field/st_trainer.h"

#ifdef __cplusplus
extern "C" {
#endif

/* s is in normalised units; writes COLMAP units (atomically). */
int st_medium_json_write(const char *path, const st_medium_summary *s, double scale);

/* Reads constant coefficients in COLMAP units (top-level beta_D/beta_B/B_inf,
 * or nested under "medium" as gt/medium.json has them) into
 * med[ST_MED_NCH] in the ST_MED_* channel order; kind (may be NULL) from
 * "kind" if present, else 6. */
int st_medium_json_read(const char *path, double med[ST_MED_NCH], int *kind);

#ifdef __cplusplus
}
#endif
#endif
