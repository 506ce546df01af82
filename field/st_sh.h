/* Real spherical harmonics of a unit direction, the basis instant-ngp and
 * nerfstudio use for view directions: "degree" d means bands l = 0..d-1, so
 * d^2 coefficients (degree 4 -> 16).  Orthonormal on the unit sphere. */
#ifndef ST_SH_H
#define ST_SH_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#define ST_SH_MAX_DEGREE 4
static inline int st_sh_num_coeffs(int degree) { return degree * degree; }

/* out[k * ld + n] for k < degree^2, n < count.  Directions need not be
 * normalised exactly; they are used as given. */
void st_sh_eval(int degree, size_t count, const float *x, const float *y, const float *z, float *out, size_t ld);
/* One direction in double precision (reference for tests). */
void st_sh_eval_f64(int degree, double x, double y, double z, double *out);

#ifdef __cplusplus
}
#endif
#endif
