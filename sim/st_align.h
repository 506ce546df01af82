/* Similarity alignment of two point sets (Umeyama 1991 / Horn 1987):
 * the scale s, rotation R and translation t minimising
 *   sum_i w_i || dst_i - (s R src_i + t) ||^2 .
 * Used to compare a reconstruction (arbitrary gauge) with ground truth, e.g.
 * COLMAP camera centres against the simulator's true ones. */
#ifndef ST_ALIGN_H
#define ST_ALIGN_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  double s;      /* scale */
  double R[9];   /* rotation, row-major, det +1 */
  double t[3];
  double rms;    /* root-mean-square residual after alignment (dst units) */
} st_similarity;

/* src, dst: n points, 3 doubles each; w: n weights or NULL for all 1.
 * Needs n >= 3 non-collinear points (ST_ERR_RANGE otherwise). */
int st_align_similarity(const double *src, const double *dst, const double *w, size_t n, st_similarity *out);
/* y = s R x + t */
void st_similarity_apply(const st_similarity *T, const double x[3], double y[3]);

#ifdef __cplusplus
}
#endif
#endif
