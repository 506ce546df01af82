/* Reconstruction losses on linear colours, forward and gradient together. */
#ifndef ST_LOSS_H
#define ST_LOSS_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* RawNeRF loss (Mildenhall et al. 2022), paper eq. 24:
 *   mean over the n*3 values of ((min(p,clip) - y) / (sg(min(p,clip)) + eps))^2
 * with the denominator's gradient stopped, eps = 1e-3; clip = 1 as the
 * official code (clip <= 0: off; a clipped value gets zero gradient).
 * pred/target are [3][n]; writes d_pred [3][n] (may be NULL), returns the loss. */
double st_loss_rawnerf(size_t n, const float *pred, const float *target, float eps, float clip, float *d_pred);
/* Mean squared error over [3][n]; d_pred may be NULL. */
double st_loss_mse(size_t n, const float *pred, const float *target, float *d_pred);
/* MSE after the sRGB transfer function on both (for 8-bit sRGB inputs, in
 * air, where test PSNR is measured in sRGB). */
double st_loss_mse_srgb(size_t n, const float *pred, const float *target, float *d_pred);

#ifdef __cplusplus
}
#endif
#endif
