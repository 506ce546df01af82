/* White balance as the SeaThru-NeRF authors did it: per channel, the p-th
 * percentile of all pixels of all images maps to 1 (gain = 1 / level).  The
 * default p = 99.5 clips 0.5% of the pixels per channel; the official code
 * used 99.8 (pass it to reproduce).
 *
 * Images are added one at a time to a streaming histogram, so the set never
 * has to be in memory at once.  Bins are log-spaced, 1024 per octave over
 * [2^-15, 2^16) (plus one bin for [0, 2^-15)), and each bin keeps the min and
 * max value seen: the nearest-rank percentile is exact whenever its bin holds
 * a single distinct value (always for 8/16-bit sources in practice) and
 * otherwise within 2^-10 relative (interpolated inside the bin).
 * Gains are recorded in JSON so they can be undone.  Applying does not clip:
 * values above 1 stay, so st_wb_undo restores the image (to float rounding). */
#ifndef ST_WHITEBALANCE_H
#define ST_WHITEBALANCE_H

#include <stdint.h>

#include "colmap_ext/st_image.h"

#ifdef __cplusplus
extern "C" {
#endif

#define ST_WB_DEFAULT_PERCENTILE 99.5

typedef struct {
  double gain[3];     /* multiply channel c by gain[c] */
  double level[3];    /* the percentile value per channel (= 1 / gain) */
  double percentile;  /* p used */
  int64_t num_pixels; /* pixels per channel that entered the statistics */
  int64_t num_images;
} st_wb;

typedef struct st_wb_accum st_wb_accum;

/* percentile in (0, 100]. */
int st_wb_accum_create(st_wb_accum **out, double percentile);
void st_wb_accum_free(st_wb_accum *a);
/* Adds the first 3 channels of a linear image (>= 3 channels).  Negative
 * values count as 0; NaN/Inf are ST_ERR_NUMERIC (nothing is added). */
int st_wb_accum_add(st_wb_accum *a, const st_image *img);
/* ST_ERR_STATE with no pixels, ST_ERR_RANGE when a channel's level is 0. */
int st_wb_accum_finish(const st_wb_accum *a, st_wb *out);
/* Identity white balance (gains 1). */
void st_wb_identity(st_wb *wb);

/* In place on the first 3 channels (channels >= 3). */
int st_wb_apply(const st_wb *wb, st_image *img);
int st_wb_undo(const st_wb *wb, st_image *img);

/* JSON: {"type": "seathru_white_balance", "version": 1, "method":
 * "per_channel_percentile", "percentile": p, "gains": [r,g,b],
 * "levels": [r,g,b], "num_pixels": n, "num_images": k}.  Written atomically. */
int st_wb_write_json(const char *path, const st_wb *wb);
int st_wb_read_json(const char *path, st_wb *wb);

#ifdef __cplusplus
}
#endif
#endif
