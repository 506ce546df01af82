#include "field/st_sh.h"

/* The constants are the normalisations sqrt((2l+1)/(4 pi) (l-|m|)!/(l+|m|)!)
 * (times sqrt 2 for m != 0) of the real harmonics written as polynomials in
 * x, y, z; the sign convention is instant-ngp's. */
#define SH_BODY(T)                                                              \
  T xy = x * y, xz = x * z, yz = y * z, x2 = x * x, y2 = y * y, z2 = z * z;     \
  (void)xy; (void)xz; (void)yz; (void)x2; (void)y2; (void)z2;                   \
  o[0] = (T)0.28209479177387814;                                                \
  if (degree > 1) {                                                             \
    o[1] = (T)-0.48860251190291987 * y;                                         \
    o[2] = (T)0.48860251190291987 * z;                                          \
    o[3] = (T)-0.48860251190291987 * x;                                         \
  }                                                                             \
  if (degree > 2) {                                                             \
    o[4] = (T)1.0925484305920792 * xy;                                          \
    o[5] = (T)-1.0925484305920792 * yz;                                         \
    o[6] = (T)0.94617469575755997 * z2 - (T)0.31539156525251999;                \
    o[7] = (T)-1.0925484305920792 * xz;                                         \
    o[8] = (T)0.54627421529603959 * x2 - (T)0.54627421529603959 * y2;           \
  }                                                                             \
  if (degree > 3) {                                                             \
    o[9] = (T)0.59004358992664352 * y * (-(T)3 * x2 + y2);                      \
    o[10] = (T)2.8906114426405538 * xy * z;                                     \
    o[11] = (T)0.45704579946446572 * y * ((T)1 - (T)5 * z2);                    \
    o[12] = (T)0.3731763325901154 * z * ((T)5 * z2 - (T)3);                     \
    o[13] = (T)0.45704579946446572 * x * ((T)1 - (T)5 * z2);                    \
    o[14] = (T)1.4453057213202769 * z * (x2 - y2);                              \
    o[15] = (T)0.59004358992664352 * x * (-x2 + (T)3 * y2);                     \
  }

void st_sh_eval(int degree, size_t count, const float *xs, const float *ys, const float *zs, float *out, size_t ld) {
  int nc = degree * degree;
  for (size_t n = 0; n < count; n++) {
    float x = xs[n], y = ys[n], z = zs[n], o[16];
    SH_BODY(float)
    for (int k = 0; k < nc; k++) out[(size_t)k * ld + n] = o[k];
  }
}

void st_sh_eval_f64(int degree, double x, double y, double z, double *o) { SH_BODY(double) }
