/* Dense-layer kernels: every SIMD path against the scalar reference (random
 * and extreme inputs, all tail shapes), the double reference against double
 * central differences, the activations, and a printed GFLOP/s figure. */
#include <float.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "core/st_cpu.h"
#include "core/st_rng.h"
#include "field/st_mlp.h"
#include "core/st_probe.h"
#include "tests/st_test.h"

static float frand(st_rng *r, float a) { return (2.0f * st_rng_f32(r) - 1.0f) * a; }

/* Fills with a mix: mode 0 uniform [-1,1]; 1 extreme magnitudes (1e-40 .. 1e15,
 * zeros, negative zero). */
static void fill(st_rng *r, float *x, size_t n, int mode) {
  for (size_t k = 0; k < n; k++) {
    if (mode == 0) {
      x[k] = frand(r, 1.0f);
    } else {
      uint32_t c = st_rng_below(r, 6);
      float v = frand(r, 1.0f);
      x[k] = c == 0 ? 0.0f : c == 1 ? -0.0f : c == 2 ? v * 1e-40f : c == 3 ? v * 1e15f : c == 4 ? v * 1e-20f : v;
    }
  }
}

static const int Os[] = {1, 2, 3, 4, 5, 7, 8, 9, 11, 15, 16, 17, 64};
static const int Is[] = {1, 3, 4, 5, 15, 32, 64};
static const size_t Ns[] = {1, 7, 8, 15, 16, 17, 31, 32, 33, 100, 160, 200, 512};

ST_TEST(simd_forward_matches_scalar) {
  st_rng r;
  st_rng_seed(&r, 1, 1);
  st_simd_level hw = st_cpu_simd_hw();
  printf("  CPU: %s, hardware SIMD %s\n", st_cpu_model_name(), st_simd_name(hw));
  for (int lvl = ST_SIMD_AVX2; lvl <= (int)hw; lvl++) {
    for (int mode = 0; mode < 2; mode++) {
      double maxrel = 0;
      for (size_t a = 0; a < sizeof Os / sizeof *Os; a++)
        for (size_t bb = 0; bb < sizeof Is / sizeof *Is; bb++)
          for (size_t c = 0; c < sizeof Ns / sizeof *Ns; c++) {
            int O = Os[a], I = Is[bb];
            size_t ns = Ns[c], ldi = ns + 3, ldo = ns + 5;
            float *W = malloc(sizeof(float) * O * I), *b = malloc(sizeof(float) * O);
            float *in = malloc(sizeof(float) * I * ldi), *o1 = malloc(sizeof(float) * O * ldo),
                  *o2 = malloc(sizeof(float) * O * ldo);
            fill(&r, W, (size_t)O * I, mode);
            fill(&r, b, O, mode);
            fill(&r, in, (size_t)I * ldi, mode);
            /* sentinels in the gaps between rows must survive */
            for (size_t k = 0; k < (size_t)O * ldo; k++) o1[k] = o2[k] = 12345.0f;
            st_layer_fwd(ST_SIMD_SCALAR, O, I, W, b, in, ldi, o1, ldo, ns);
            st_layer_fwd((st_simd_level)lvl, O, I, W, b, in, ldi, o2, ldo, ns);
            for (int o = 0; o < O; o++) {
              for (size_t n = 0; n < ns; n++) {
                double scale = fabs(b[o]);
                for (int i = 0; i < I; i++) scale += fabs((double)W[o * I + i] * in[i * ldi + n]);
                double d = fabs((double)o1[o * ldo + n] - o2[o * ldo + n]);
                double rel = d / (scale + 1e-30);
                if (rel > maxrel) maxrel = rel;
                if (!(rel <= 1e-5)) {
                  CHECK_MSG(0, "level %s O %d I %d ns %zu: out[%d][%zu] %g vs %g", st_simd_name(lvl), O, I, ns, o, n,
                            o1[o * ldo + n], o2[o * ldo + n]);
                  goto done;
                }
              }
              for (size_t n = ns; n < ldo; n++) CHECK(o2[o * ldo + n] == 12345.0f);
            }
          done:
            free(W);
            free(b);
            free(in);
            free(o1);
            free(o2);
          }
      printf("  forward %s vs scalar, %s inputs: max rel diff %.3g (of sum |w x|)\n", st_simd_name(lvl),
             mode ? "extreme" : "random", maxrel);
    }
  }
}

ST_TEST(simd_weight_grad_matches_scalar) {
  st_rng r;
  st_rng_seed(&r, 2, 1);
  st_simd_level hw = st_cpu_simd_hw();
  for (int lvl = ST_SIMD_AVX2; lvl <= (int)hw; lvl++) {
    for (int mode = 0; mode < 2; mode++) {
      double maxrel = 0;
      for (size_t a = 0; a < sizeof Os / sizeof *Os; a++)
        for (size_t bb = 0; bb < sizeof Is / sizeof *Is; bb++)
          for (size_t c = 0; c < sizeof Ns / sizeof *Ns; c++) {
            int O = Os[a], I = Is[bb];
            size_t ns = Ns[c], ldd = ns + 1, ldi = ns + 2;
            float *d = malloc(sizeof(float) * O * ldd), *in = malloc(sizeof(float) * I * ldi);
            float *w1 = malloc(sizeof(float) * O * I), *w2 = malloc(sizeof(float) * O * I);
            float *b1 = malloc(sizeof(float) * O), *b2 = malloc(sizeof(float) * O);
            fill(&r, d, (size_t)O * ldd, mode);
            fill(&r, in, (size_t)I * ldi, mode);
            fill(&r, w1, (size_t)O * I, 0);
            fill(&r, b1, O, 0);
            memcpy(w2, w1, sizeof(float) * O * I);
            memcpy(b2, b1, sizeof(float) * O);
            st_layer_bwd_w(ST_SIMD_SCALAR, O, I, d, ldd, in, ldi, ns, w1, b1);
            st_layer_bwd_w((st_simd_level)lvl, O, I, d, ldd, in, ldi, ns, w2, b2);
            for (int o = 0; o < O; o++) {
              double sb = 1.0;
              for (size_t n = 0; n < ns; n++) sb += fabs(d[o * ldd + n]);
              double rb = fabs((double)b1[o] - b2[o]) / sb;
              if (rb > maxrel) maxrel = rb;
              CHECK_MSG(rb <= 1e-5, "db level %s O %d ns %zu: %g vs %g", st_simd_name(lvl), O, ns, b1[o], b2[o]);
              for (int i = 0; i < I; i++) {
                double s = 1.0; /* the initial dW is O(1) */
                for (size_t n = 0; n < ns; n++) s += fabs((double)d[o * ldd + n] * in[i * ldi + n]);
                double rel = fabs((double)w1[o * I + i] - w2[o * I + i]) / s;
                if (rel > maxrel) maxrel = rel;
                CHECK_MSG(rel <= 1e-5, "dW level %s O %d I %d ns %zu: %g vs %g", st_simd_name(lvl), O, I, ns,
                          w1[o * I + i], w2[o * I + i]);
              }
            }
            free(d);
            free(in);
            free(w1);
            free(w2);
            free(b1);
            free(b2);
          }
      printf("  weight grad %s vs scalar, %s inputs: max rel diff %.3g\n", st_simd_name(lvl),
             mode ? "extreme" : "random", maxrel);
    }
  }
}

/* Float kernels agree with the double reference kernels to float rounding. */
/* The fused hidden-ReLU-head kernel (the density MLP without its hidden
 * layer in memory) against the two layers and the ReLU it replaces, at the
 * same level: the same bits, random and extreme inputs, out in its own
 * buffer and aliasing row 0 of the input; below AVX-512 it declines (0). */
ST_TEST(fused_relu_dot_matches_two_layers) {
  st_rng r;
  st_rng_seed(&r, 3, 7);
  const int Hs[] = {8, 16, 64}, Ins[] = {1, 5, 32};
  const size_t ns_list[] = {31, 32, 64, 100, 512};
  st_simd_level hw = st_cpu_simd_hw();
  for (int lvl = ST_SIMD_SCALAR; lvl <= (int)hw; lvl++)
    for (int mode = 0; mode < 2; mode++)
      for (size_t a = 0; a < 3; a++)
        for (size_t bb = 0; bb < 3; bb++)
          for (size_t c = 0; c < 5; c++) {
            int H = Hs[a], I = Ins[bb];
            size_t ns = ns_list[c], ld = ns + 3;
            float *W0 = malloc(sizeof(float) * H * I), *b0 = malloc(sizeof(float) * H), *w1 = malloc(sizeof(float) * H);
            float *in = malloc(sizeof(float) * I * ld), *in2 = malloc(sizeof(float) * I * ld);
            float *hid = malloc(sizeof(float) * H * ld), *ref = malloc(sizeof(float) * ld), *got = malloc(sizeof(float) * ld);
            fill(&r, W0, (size_t)H * I, mode);
            fill(&r, b0, H, mode);
            fill(&r, w1, H, mode);
            fill(&r, in, (size_t)I * ld, mode);
            float b1 = frand(&r, 1.0f);
            st_layer_fwd((st_simd_level)lvl, H, I, W0, b0, in, ld, hid, ld, ns);
            for (size_t k = 0; k < (size_t)H * ld; k++) hid[k] = hid[k] > 0.0f ? hid[k] : 0.0f;
            st_layer_fwd((st_simd_level)lvl, 1, H, w1, &b1, hid, ld, ref, ld, ns);
            size_t d = st_layer_fwd_relu_dot((st_simd_level)lvl, H, I, W0, b0, w1, b1, in, ld, got, ns);
            int fused = st_mlp_effective_level((st_simd_level)lvl) == ST_SIMD_AVX512;
            CHECK(d == (fused ? (ns & ~(size_t)31) : 0));
            CHECK_MSG(!memcmp(ref, got, d * sizeof(float)), "level %d H %d I %d ns %zu: fused differs", lvl, H, I, ns);
            /* out on row 0 of the input */
            memcpy(in2, in, sizeof(float) * I * ld);
            size_t d2 = st_layer_fwd_relu_dot((st_simd_level)lvl, H, I, W0, b0, w1, b1, in2, ld, in2, ns);
            CHECK(d2 == d && !memcmp(ref, in2, d * sizeof(float)));
            free(W0), free(b0), free(w1), free(in), free(in2), free(hid), free(ref), free(got);
          }
}

/* The ReLU and mask epilogues are the separate passes they replace, bit
 * for bit, at every level and tail shape; NaN, -0 and 0 in the sums and in
 * the mask's activations included. */
ST_TEST(layer_epilogues_match_separate_passes) {
  st_rng r;
  st_rng_seed(&r, 5, 11);
  st_simd_level hw = st_cpu_simd_hw();
  size_t nzero[2] = {0, 0}; /* zeros made by each epilogue */
  static const char *name[2] = {"relu", "mask"};
  for (int lvl = ST_SIMD_SCALAR; lvl <= (int)hw; lvl++)
    for (int mode = 0; mode < 2; mode++)
      for (size_t a = 0; a < sizeof Os / sizeof *Os; a++)
        for (size_t bb = 0; bb < sizeof Is / sizeof *Is; bb++)
          for (size_t c = 0; c < sizeof Ns / sizeof *Ns; c++) {
            int O = Os[a], I = Is[bb];
            size_t ns = Ns[c], ldi = ns + 3, ldo = ns + 5, lda = ns + 1;
            float *W = malloc(sizeof(float) * O * I), *b = malloc(sizeof(float) * O);
            float *in = malloc(sizeof(float) * I * ldi), *act = malloc(sizeof(float) * O * lda);
            float *ref = malloc(sizeof(float) * O * ldo), *got = malloc(sizeof(float) * O * ldo);
            fill(&r, W, (size_t)O * I, mode);
            fill(&r, b, O, mode);
            fill(&r, in, (size_t)I * ldi, mode);
            fill(&r, act, (size_t)O * lda, 1);
            for (size_t k = 0; k < (size_t)O * lda; k += 7) act[k] = NAN;
            if (mode == 1) in[0] = NAN; /* a NaN sum in row-major lane 0 of every output */
            for (int epi = 0; epi < 2; epi++) {
              for (size_t k = 0; k < (size_t)O * ldo; k++) ref[k] = got[k] = 12345.0f;
              st_layer_fwd((st_simd_level)lvl, O, I, W, b, in, ldi, ref, ldo, ns);
              for (int o = 0; o < O; o++)
                for (size_t n = 0; n < ns; n++) {
                  float *v = &ref[(size_t)o * ldo + n];
                  float keep = epi == 0 ? *v : act[(size_t)o * lda + n];
                  *v = keep > 0.0f ? *v : 0.0f;
                  nzero[epi] += *v == 0.0f;
                }
              if (epi == 0)
                st_layer_fwd_relu((st_simd_level)lvl, O, I, W, b, in, ldi, got, ldo, ns);
              else
                st_layer_fwd_mask((st_simd_level)lvl, O, I, W, b, in, ldi, act, lda, got, ldo, ns);
              CHECK_MSG(!memcmp(ref, got, sizeof(float) * O * ldo), "level %d O %d I %d ns %zu mode %d: %s differs",
                        lvl, O, I, ns, mode, name[epi]);
            }
            free(W), free(b), free(in), free(act), free(ref), free(got);
          }
  /* both epilogues had zeros to make (not a vacuous comparison) */
  CHECK(nzero[0] > 1000 && nzero[1] > 1000);
}

static double ulp_of(float v) {
  float a = fabsf(v);
  return a < FLT_MIN ? (double)FLT_TRUE_MIN : (double)nextafterf(a, INFINITY) - (double)a;
}

/* The SIMD sigmoid, trunc_exp and trunc_exp gradient against the scalar
 * level's libm-based ones: within 2 ulp of libm (subnormal outputs within 2
 * ulp too: the scaling rounds once), NaN where libm gives NaN, and AVX2 and
 * AVX-512 the same bits. */
ST_TEST(simd_activations_match_libm) {
  enum { N = 40000 };
  static float x[N], d[N], y0[N], y1[N], y2[N];
  st_rng r;
  st_rng_seed(&r, 9, 2);
  size_t n = 0;
  const float special[] = {0.0f, -0.0f, INFINITY, -INFINITY, NAN, 15.0f, -15.0f, nextafterf(15.0f, 16.0f),
                           nextafterf(-15.0f, -16.0f), 88.7f, 88.72f, 89.0f, -87.0f, -87.34f, -100.0f, -103.9f,
                           -104.0f, -105.0f, 1e-30f, -1e-30f, FLT_TRUE_MIN, 1e30f, -1e30f};
  for (size_t k = 0; k < sizeof special / sizeof *special; k++) x[n++] = special[k];
  /* a dense sweep over exp's whole float range, and random draws in it */
  for (; n < N / 2; n++) x[n] = -106.0f + 196.0f * (float)n / (float)(N / 2);
  for (; n < N; n++) x[n] = -110.0f + 200.0f * st_rng_f32(&r);
  for (size_t k = 0; k < N; k++) d[k] = k % 5 == 0 ? -0.5f : 1.0f + st_rng_f32(&r);
  st_simd_level hw = st_cpu_simd_hw();
  if (hw < ST_SIMD_AVX2) {
    printf("  no AVX2: the scalar path only\n");
    return;
  }
  for (int act = 0; act < 3; act++) {
    double worst = 0;
    for (int lvl = ST_SIMD_SCALAR; lvl <= (int)hw; lvl++) {
      float *y = lvl == ST_SIMD_SCALAR ? y0 : lvl == ST_SIMD_AVX2 ? y1 : y2;
      /* an odd length: the masked tail runs */
      size_t m = N - 3;
      y[m] = 777.0f;
      if (act == 0) st_sigmoid_row((st_simd_level)lvl, x, y, m);
      else if (act == 1) st_trunc_exp_row((st_simd_level)lvl, x, y, m);
      else st_trunc_exp_grad_row((st_simd_level)lvl, x, d, y, m);
      CHECK(y[m] == 777.0f);
      if (lvl == ST_SIMD_SCALAR) continue;
      for (size_t k = 0; k < m; k++) {
        if (isnan(y0[k]) || isnan(y[k])) {
          CHECK_MSG(isnan(y0[k]) && isnan(y[k]), "act %d level %d x %.9g: %.9g vs libm %.9g", act, lvl, x[k], y[k], y0[k]);
          continue;
        }
        if (isinf(y0[k]) || isinf(y[k])) {
          CHECK_MSG(y0[k] == y[k], "act %d level %d x %.9g: %.9g vs libm %.9g", act, lvl, x[k], y[k], y0[k]);
          continue;
        }
        double e = fabs((double)y[k] - (double)y0[k]) / ulp_of(y0[k]);
        worst = fmax(worst, e);
        CHECK_MSG(e <= 2.0, "act %d level %d x %.9g: %.9g vs libm %.9g (%.2f ulp)", act, lvl, x[k], y[k], y0[k], e);
      }
    }
    if (hw >= ST_SIMD_AVX512) CHECK_MSG(!memcmp(y1, y2, sizeof(float) * (N - 3)), "act %d: AVX2 and AVX-512 differ", act);
    printf("  activation %d: SIMD vs libm max %.2f ulp\n", act, worst);
  }
  /* spot values: subnormal sigmoid, the trunc bound, NaN in the gradient */
  float v[4] = {-100.0f, 20.0f, NAN, 16.0f}, w[4], one[4] = {1, 1, 1, 1};
  st_sigmoid_row(hw, v, w, 1);
  CHECK(w[0] > 0.0f && w[0] < FLT_MIN);
  st_trunc_exp_row(hw, v + 1, w, 2);
  /* past the bound and NaN (-> the lower bound, as fmaxf): exactly libm's
   * exp(+-15), so a saturated density is one number at every level */
  CHECK(w[0] == expf(ST_TRUNC_EXP_MAX) && w[1] == expf(-ST_TRUNC_EXP_MAX));
  float bounds[2] = {ST_TRUNC_EXP_MAX, -ST_TRUNC_EXP_MAX};
  st_trunc_exp_row(hw, bounds, w, 2);
  CHECK(w[0] == expf(ST_TRUNC_EXP_MAX) && w[1] == expf(-ST_TRUNC_EXP_MAX));
  st_trunc_exp_grad_row(hw, v + 1, one, w, 3);
  CHECK(w[0] == 0.0f && isnan(w[1]) && w[2] == 0.0f);
  st_trunc_exp_grad_row(hw, v + 1, NULL, w, 3);
  CHECK(w[0] == 0.0f && w[1] == 0.0f && w[2] == 0.0f);
}

ST_TEST(float_kernels_match_double_reference) {
  st_rng r;
  st_rng_seed(&r, 3, 1);
  int O = 9, I = 13;
  size_t ns = 37;
  float W[9 * 13], b[9], in[13 * 37], out[9 * 37], dout[9 * 37], dW[9 * 13] = {0}, db[9] = {0}, din[13 * 37];
  double Wd[9 * 13], bd[9], ind[13 * 37], outd[9 * 37], doutd[9 * 37], dWd[9 * 13] = {0}, dbd[9] = {0}, dind[13 * 37];
  fill(&r, W, sizeof W / 4, 0);
  fill(&r, b, 9, 0);
  fill(&r, in, sizeof in / 4, 0);
  fill(&r, dout, sizeof dout / 4, 0);
  for (size_t k = 0; k < sizeof W / 4; k++) Wd[k] = W[k];
  for (int k = 0; k < 9; k++) bd[k] = b[k];
  for (size_t k = 0; k < sizeof in / 4; k++) ind[k] = in[k];
  for (size_t k = 0; k < sizeof dout / 4; k++) doutd[k] = dout[k];
  st_simd_level lv = st_cpu_simd_level();
  st_layer_fwd(lv, O, I, W, b, in, ns, out, ns, ns);
  st_layer_bwd_w(lv, O, I, dout, ns, in, ns, ns, dW, db);
  float Wt[13 * 9];
  st_transpose(O, I, W, Wt);
  st_layer_fwd(lv, I, O, Wt, NULL, dout, ns, din, ns, ns);
  st_layer_fwd_f64(O, I, Wd, bd, ind, ns, outd, ns, ns);
  st_layer_bwd_f64(O, I, Wd, doutd, ns, ind, ns, ns, dWd, dbd, dind);
  double m = 0;
  for (size_t k = 0; k < sizeof out / 4; k++) m = fmax(m, fabs(out[k] - outd[k]));
  for (size_t k = 0; k < sizeof dW / 4; k++) m = fmax(m, fabs(dW[k] - dWd[k]) / 10);
  for (int k = 0; k < 9; k++) m = fmax(m, fabs(db[k] - dbd[k]) / 10);
  for (size_t k = 0; k < sizeof din / 4; k++) m = fmax(m, fabs(din[k] - dind[k]));
  printf("  float (%s) vs double reference: max abs diff %.3g\n", st_simd_name(lv), m);
  CHECK(m < 1e-5);
}

/* Double reference backward against double central differences of
 * L = sum c[o][n] tanh(out[o][n]). */
static double layer_loss(int O, int I, const double *W, const double *b, const double *in, size_t ns, const double *c) {
  double out[8 * 16], L = 0;
  st_layer_fwd_f64(O, I, W, b, in, ns, out, ns, ns);
  for (size_t k = 0; k < (size_t)O * ns; k++) L += c[k] * tanh(out[k]);
  return L;
}

ST_TEST(double_layer_gradient_fd) {
  st_rng r;
  st_rng_seed(&r, 4, 1);
  enum { O = 5, I = 7, NS = 11 };
  double W[O * I], b[O], in[I * NS], c[O * NS], out[O * NS], d[O * NS], dW[O * I] = {0}, db[O] = {0}, din[I * NS];
  for (int k = 0; k < O * I; k++) W[k] = st_rng_f64(&r) - 0.5;
  for (int k = 0; k < O; k++) b[k] = st_rng_f64(&r) - 0.5;
  for (int k = 0; k < I * NS; k++) in[k] = st_rng_f64(&r) - 0.5;
  for (int k = 0; k < O * NS; k++) c[k] = st_rng_f64(&r) - 0.5;
  st_layer_fwd_f64(O, I, W, b, in, NS, out, NS, NS);
  for (int k = 0; k < O * NS; k++) d[k] = c[k] * (1 - tanh(out[k]) * tanh(out[k]));
  st_layer_bwd_f64(O, I, W, d, NS, in, NS, NS, dW, db, din);
  const double h = 1e-5;
  double worst = 0;
  double *groups[3] = {W, b, in}, *grads[3] = {dW, db, din};
  int sizes[3] = {O * I, O, I * NS};
  for (int g = 0; g < 3; g++)
    for (int k = 0; k < sizes[g]; k++) {
      double keep = groups[g][k];
      groups[g][k] = keep + h;
      double lp = layer_loss(O, I, W, b, in, NS, c);
      groups[g][k] = keep - h;
      double lm = layer_loss(O, I, W, b, in, NS, c);
      groups[g][k] = keep;
      double fd = (lp - lm) / (2 * h), e = fabs(fd - grads[g][k]) / fmax(1e-3, fabs(fd));
      worst = fmax(worst, e);
      CHECK_MSG(e < 1e-6, "group %d [%d]: fd %.12g analytic %.12g", g, k, fd, grads[g][k]);
    }
  printf("  double layer backward vs central differences: max rel err %.3g\n", worst);
}

ST_TEST(activations) {
  /* large |x|: no overflow, exact limits */
  CHECK(st_softplusf(1e4f) == 1e4f);
  CHECK(st_softplusf(-1e4f) == 0.0f);
  CHECK(st_softplusf(100.0f) == 100.0f);
  CHECK(isfinite(st_softplusf(3e38f)));
  CHECK_NEAR(st_softplusf(0.0f), log(2.0), 1e-7);
  CHECK_CLOSE(st_softplusf(-30.0f), exp(-30.0), 1e-5, 0);
  CHECK(st_sigmoidf(1e4f) == 1.0f && st_sigmoidf(-1e4f) == 0.0f);
  CHECK(st_sigmoidf(-100.0f) > 0.0f); /* e^-100 = 3.7e-44, a float denormal, not 0 */
  CHECK(st_trunc_expf(1e4f) == expf(ST_TRUNC_EXP_MAX));
  CHECK(st_trunc_expf(-1e4f) == expf(-ST_TRUNC_EXP_MAX));
  CHECK_CLOSE(st_trunc_expf(2.0f), exp(2.0), 1e-6, 0);
  double worst = 0;
  for (double x = -40; x <= 40; x += 0.37) {
    const double h = 1e-5;
    /* d softplus = sigmoid; d sigmoid = s (1 - s); d trunc_exp = trunc_exp inside the bound, 0 outside */
    double fd1 = (st_softplus(x + h) - st_softplus(x - h)) / (2 * h);
    /* sigmoid' is even: difference on the negative side, where sigmoid is
     * small and the central difference does not cancel */
    double xn = -fabs(x), sn = st_sigmoid(xn);
    double fd2 = (st_sigmoid(xn + h) - st_sigmoid(xn - h)) / (2 * h);
    double s = st_sigmoid(x);
    CHECK_CLOSE(fd1, s, 1e-6, 1e-12);
    CHECK_CLOSE(fd2, sn * (1 - sn), 1e-6, 1e-20);
    CHECK_CLOSE(s * (1 - s), sn * (1 - sn), 1e-6, 1e-15);
    worst = fmax(worst, fabs(fd1 - s) / fmax(s, 1e-12));
    double fd3 = (st_trunc_exp(x + h) - st_trunc_exp(x - h)) / (2 * h);
    if (fabs(x) < ST_TRUNC_EXP_MAX - 0.01) {
      CHECK_CLOSE(fd3, st_trunc_exp(x), 1e-6, 0);
      CHECK_CLOSE(fd3, st_trunc_exp_grad(x), 1e-6, 0);
    } else if (fabs(x) > ST_TRUNC_EXP_MAX + 0.01) {
      /* constant past the bound: the derivative the backward uses is 0 */
      CHECK(fd3 == 0.0 && st_trunc_exp_grad(x) == 0.0 && st_trunc_exp_gradf((float)x) == 0.0f);
    }
    CHECK_CLOSE(st_trunc_exp_gradf((float)x), st_trunc_exp_grad((float)x), 1e-6, 0);
    /* float versions agree with double */
    CHECK_CLOSE(st_softplusf((float)x), st_softplus((float)x), 1e-6, 1e-30);
    CHECK_CLOSE(st_sigmoidf((float)x), st_sigmoid((float)x), 1e-6, 1e-30);
    CHECK_CLOSE(st_trunc_expf((float)x), st_trunc_exp((float)x), 1e-6, 0);
  }
  printf("  activation derivatives vs central differences: max rel err %.3g\n", worst);
}

/* Wall time: on a shared machine every figure (the peak included) is
 * diluted alike, so the ratios stay meaningful. */
static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}

static double cpu_mhz(void) {
  FILE *f = fopen("/proc/cpuinfo", "r");
  double mhz = 0;
  char line[256];
  while (f && fgets(line, sizeof line, f))
    if (!strncmp(line, "cpu MHz", 7)) {
      char *c = strchr(line, ':');
      if (c) mhz = atof(c + 1);
      break;
    }
  if (f) fclose(f);
  return mhz;
}


/* Not asserted: one-thread GFLOP/s of the 64x64 layer on 512-sample tiles. */
enum { BO = 64, BI = 64, BNS = 512 };
static float bW[BO * BI], bb[BO], bin[BI * BNS], bout[BO * BNS], bdW[BO * BI], bdb[BO];

/* GFLOP/s of one figure: the best of 8 windows of 15 ms, so that time slices
 * lost to other jobs on the shared machine do not count. */
static double best_rate(int what, int lvl) {
  double best = 0;
  for (int w = 0; w < 8; w++) {
    if (what == 2) {
      best = fmax(best, st_probe_fma_gflops((st_simd_level)lvl, 0.015));
      continue;
    }
    long reps = 0;
    double t0 = now_s(), t;
    do {
      if (what == 0)
        st_layer_fwd((st_simd_level)lvl, BO, BI, bW, bb, bin, BNS, bout, BNS, BNS);
      else
        st_layer_bwd_w((st_simd_level)lvl, BO, BI, bout, BNS, bin, BNS, BNS, bdW, bdb);
      reps++;
    } while ((t = now_s()) - t0 < 0.015);
    best = fmax(best, 2.0 * BO * BI * BNS * reps / (t - t0) * 1e-9);
  }
  return best;
}

ST_TEST(bench_layer_gflops) {
  st_rng r;
  st_rng_seed(&r, 5, 1);
  fill(&r, bW, BO * BI, 0);
  fill(&r, bb, BO, 0);
  fill(&r, bin, BI * BNS, 0);
  double mhz = cpu_mhz(), peak[3] = {0, 0, 0};
  if (st_cpu_simd_hw() >= ST_SIMD_AVX2) peak[1] = best_rate(2, 1);
  if (st_cpu_simd_hw() >= ST_SIMD_AVX512) peak[2] = best_rate(2, 2);
  printf("  CPU %s (nominal %.0f MHz); measured FMA peak, 1 thread: avx2 %.1f GFLOP/s, avx512 %.1f GFLOP/s\n",
         st_cpu_model_name(), mhz, peak[1], peak[2]);
  for (int lvl = 0; lvl <= (int)st_cpu_simd_hw(); lvl++) {
    double gf = best_rate(0, lvl), gb = best_rate(1, lvl);
    printf("  %-6s 64x64 layer, 512-sample tile, 1 thread: forward %.1f GFLOP/s, weight grad %.1f GFLOP/s",
           st_simd_name(lvl), gf, gb);
    if (peak[lvl] > 0) printf(" (%.0f%% / %.0f%% of the measured peak)", 100 * gf / peak[lvl], 100 * gb / peak[lvl]);
    printf("\n");
  }
  CHECK(isfinite(bout[0]) && isfinite(bdW[0]));
}
