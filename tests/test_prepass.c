/* Staged early termination (field/st_prepass.h) against the reference it
 * replaces: march every ray to its far bound, evaluate every sample's
 * density, st_samples_truncate.  The staged march must keep the same
 * samples with the same densities and hand back their features, and
 * evaluate fewer samples when the field is opaque. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "field/st_prepass.h"
#include "tests/st_test.h"

typedef struct {
  size_t n;
  float *ox, *oy, *oz, *dx, *dy, *dz, *near, *far;
} rays_t;

/* Rays from a shell around the box [-1,1]^3 towards random points inside it. */
static void make_rays(rays_t *r, size_t n, uint64_t seed) {
  r->n = n;
  float **a[] = {&r->ox, &r->oy, &r->oz, &r->dx, &r->dy, &r->dz, &r->near, &r->far};
  for (int k = 0; k < 8; k++) *a[k] = malloc(n * sizeof(float));
  st_rng g;
  st_rng_seed(&g, seed, 1);
  for (size_t i = 0; i < n; i++) {
    double o[3], p[3], d[3], len = 0;
    for (int k = 0; k < 3; k++) o[k] = 3.0 * (2.0 * st_rng_f32(&g) - 1.0), p[k] = 0.8 * (2.0 * st_rng_f32(&g) - 1.0);
    for (int k = 0; k < 3; k++) d[k] = p[k] - o[k], len += d[k] * d[k];
    len = sqrt(len);
    r->ox[i] = (float)o[0], r->oy[i] = (float)o[1], r->oz[i] = (float)o[2];
    r->dx[i] = (float)(d[0] / len), r->dy[i] = (float)(d[1] / len), r->dz[i] = (float)(d[2] / len);
    r->near[i] = 0.0f;
    r->far[i] = 8.0f;
  }
}

static void free_rays(rays_t *r) {
  free(r->ox), free(r->oy), free(r->oz), free(r->dx), free(r->dy), free(r->dz), free(r->near), free(r->far);
}

/* A random field (log density bias `bias`), its workspace, a fully occupied
 * grid (a fresh one is, until updated) and a pre-pass. */
typedef struct {
  st_field *f;
  st_field_ws *ws;
  st_occupancy *o;
  st_prepass *p;
} fixture_t;

static int fixture_open(fixture_t *x, float bias) {
  memset(x, 0, sizeof *x);
  st_field_config fc;
  st_field_config_default(&fc);
  fc.log2_table_size = 14;
  fc.seed = 5;
  fc.density_bias_init = bias;
  CHECK_OK(st_field_create(&x->f, &fc));
  if (x->f) CHECK_OK(st_field_ws_create(&x->ws, x->f, 1 << 16, 1024));
  CHECK_OK(st_occ_create(&x->o, 32));
  CHECK_OK(st_prepass_create(&x->p));
  return x->f && x->ws && x->o && x->p;
}

static void fixture_close(fixture_t *x) {
  st_prepass_free(x->p);
  st_occ_free(x->o);
  st_field_ws_free(x->ws);
  st_field_free(x->f);
}

/* One density level: the staged march (jitter off) against the reference's
 * kept samples, their densities and features. */
static void check_level(float bias, int expect_cuts, double *ratio) {
  fixture_t x;
  if (!fixture_open(&x, bias)) return;
  st_field *f = x.f;
  st_field_ws *ws = x.ws;
  st_occupancy *o = x.o;
  st_prepass *p = x.p;
  const size_t n = 512, E = st_field_enc_dim(f);
  const float t_min = 1e-4f;
  rays_t r;
  make_rays(&r, n, 7);
  st_march_config mc;
  st_march_config_default(&mc);
  mc.jitter = 0;
  st_rng g;
  st_rng_seed(&g, 1, 2);

  st_samples ref;
  st_samples_init(&ref);
  CHECK_OK(st_march_rays(o, &mc, n, r.ox, r.oy, r.oz, r.dx, r.dy, r.dz, r.near, r.far, &g, &ref));
  size_t full = ref.nsamples;
  float *sig = malloc((full ? full : 1) * sizeof *sig);
  CHECK_OK(st_field_density(f, ws, full, ref.gx, ref.gy, ref.gz, sig));
  int64_t *before = malloc((n + 1) * sizeof *before);
  memcpy(before, ref.ray_start, (n + 1) * sizeof *before);
  st_samples_truncate(&ref, sig, t_min);

  st_samples got;
  st_samples_init(&got);
  size_t marched = 0;
  CHECK_OK(st_prepass_march(p, f, ws, o, &mc, ST_PREPASS_STAGE, n, r.ox, r.oy, r.oz, r.dx, r.dy, r.dz, r.near, r.far,
                            t_min, &g, &got, &marched));
  CHECK(got.nrays == n);
  size_t cuts = 0, count_off = 0, bad_index = 0;
  double worst_t = 0, worst_sig = 0; /* over rays with the same sample count */
  for (size_t i = 0; i < n; i++) {
    int64_t a = ref.ray_start[i], b = ref.ray_start[i + 1], a2 = got.ray_start[i], b2 = got.ray_start[i + 1];
    cuts += b - a < before[i + 1] - before[i];
    for (int64_t k = a2; k < b2; k++) bad_index += got.ray_index[k] != i;
    if (b2 - a2 != b - a) {
      count_off++;
      continue;
    }
    for (int64_t k = 0; k < b - a; k++) {
      worst_t = fmax(worst_t, fabs((double)got.t0[a2 + k] - ref.t0[a + k]));
      worst_t = fmax(worst_t, fabs((double)got.t1[a2 + k] - ref.t1[a + k]));
      double sr = sig[a + k], sg = st_prepass_sigma(p)[a2 + k];
      worst_sig = fmax(worst_sig, fabs(sg - sr) / (1e-6 + fabs(sr)));
    }
  }
  /* the features handed back are those of the returned samples */
  float *enc = malloc((E * got.nsamples + 1) * sizeof *enc);
  CHECK_OK(st_field_encode(f, ws, got.nsamples, got.gx, got.gy, got.gz, enc, got.nsamples));
  size_t enc_off = 0;
  for (size_t k = 0; k < E * got.nsamples; k++) enc_off += enc[k] != st_prepass_features(p)[k];
  /* a round resumed from a float t1 may move a crossing by one sample on a
   * ray whose optical depth ties the limit: allow 1% of the rays */
  CHECK_MSG(count_off <= n / 100, "bias %g: %zu of %zu rays keep another sample count than the reference", bias,
            count_off, n);
  CHECK(bad_index == 0);
  CHECK_MSG(worst_t < 1e-4, "bias %g: kept samples moved by %g", bias, worst_t);
  /* resumed positions differ by float rounding only */
  CHECK_MSG(worst_sig < 1e-3, "bias %g: kept densities differ by %g (relative)", bias, worst_sig);
  CHECK_MSG(enc_off == 0, "bias %g: %zu features differ from the samples' encoding", bias, enc_off);
  if (expect_cuts) CHECK_MSG(cuts > n / 2, "bias %g: only %zu of %zu rays are cut: the case tests nothing", bias, cuts, n);
  else CHECK_MSG(cuts == 0, "bias %g: %zu rays cut in a transparent field", bias, cuts);
  *ratio = (double)marched / (double)(full ? full : 1);
  printf("  bias %g: %zu of %zu rays cut, density on %zu samples (full pre-pass %zu, kept %zu / %zu), shift %.2g\n",
         bias, cuts, n, marched, full, got.nsamples, ref.nsamples, worst_t);

  free(enc), free(sig), free(before);
  st_samples_free(&ref);
  st_samples_free(&got);
  free_rays(&r);
  fixture_close(&x);
}

ST_TEST(prepass_matches_full_truncation_opaque) {
  double ratio = 1;
  check_level(4.0f, 1, &ratio);
  /* an opaque field stops most rays within the first rounds */
  CHECK_MSG(ratio < 0.5, "staged pre-pass evaluated %.2f of the full pre-pass's samples", ratio);
}

ST_TEST(prepass_matches_full_truncation_thin) {
  double ratio = 1;
  check_level(1.5f, 1, &ratio); /* long rays: several doubling rounds */
}

ST_TEST(prepass_transparent_reaches_far) {
  double ratio = 1;
  check_level(-6.0f, 0, &ratio);
  /* nothing cut: each sample evaluated once (a resumed round may add one) */
  CHECK_MSG(ratio <= 1.01, "transparent field: %.3f of the full pre-pass's samples", ratio);
}

ST_TEST(prepass_rejects_bad_arguments) {
  st_prepass *p = NULL;
  CHECK_OK(st_prepass_create(&p));
  st_samples out;
  st_samples_init(&out);
  st_rng g;
  st_rng_seed(&g, 1, 1);
  st_march_config mc;
  st_march_config_default(&mc);
  CHECK(st_prepass_march(p, NULL, NULL, NULL, &mc, 16, 0, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, 1e-4f, &g,
                         &out, NULL) == ST_ERR_ARG);
  st_samples_free(&out);
  st_prepass_free(p);
}

/* With jitter (training) the rounds restart runs at random offsets: each
 * ray's kept samples must still tile the ray without gaps (the grid is fully
 * occupied), stop right after the sample that crosses -log(t_min), and
 * differ between two draws. */
ST_TEST(prepass_jittered_rounds_partition_the_ray) {
  fixture_t x;
  if (!fixture_open(&x, 1.5f)) return;
  st_field *f = x.f;
  st_field_ws *ws = x.ws;
  st_occupancy *o = x.o;
  st_prepass *p = x.p;
  const size_t n = 256;
  const double lim = -log(1e-4);
  rays_t r;
  make_rays(&r, n, 9);
  st_march_config mc;
  st_march_config_default(&mc);
  mc.jitter = 1;
  st_rng g;
  st_rng_seed(&g, 3, 4);
  st_samples a, b;
  st_samples_init(&a);
  st_samples_init(&b);
  CHECK_OK(st_prepass_march(p, f, ws, o, &mc, ST_PREPASS_STAGE, n, r.ox, r.oy, r.oz, r.dx, r.dy, r.dz, r.near, r.far,
                            1e-4f, &g, &a, NULL));
  float *sa = malloc((a.nsamples + 1) * sizeof *sa);
  memcpy(sa, st_prepass_sigma(p), a.nsamples * sizeof *sa);
  size_t gaps = 0, early = 0, late = 0, cut = 0;
  for (size_t i = 0; i < n; i++) {
    int64_t s0 = a.ray_start[i], s1 = a.ray_start[i + 1];
    double tau = 0;
    for (int64_t k = s0; k < s1; k++) {
      if (k > s0 && fabsf(a.t0[k] - a.t1[k - 1]) > 1e-6f * (1.0f + a.t1[k - 1])) gaps++;
      if (tau > lim) early++; /* a sample kept after the crossing */
      tau += (double)sa[k] * ((double)a.t1[k] - a.t0[k]);
    }
    if (tau > lim) cut++;
    else if (s1 > s0 && a.t1[s1 - 1] < r.far[i] - 1e-3f && s1 - s0 < mc.max_samples_per_ray) {
      /* not crossed: the ray must have left the box (the marcher ends where contracted space does) */
      float x = r.ox[i] + a.t1[s1 - 1] * r.dx[i], y = r.oy[i] + a.t1[s1 - 1] * r.dy[i];
      float z = r.oz[i] + a.t1[s1 - 1] * r.dz[i];
      if (fmaxf(fabsf(x), fmaxf(fabsf(y), fabsf(z))) < 1.0f) late++;
    }
  }
  CHECK_MSG(gaps == 0, "%zu gaps between kept samples", gaps);
  CHECK_MSG(early == 0, "%zu samples kept after the crossing", early);
  CHECK_MSG(late == 0, "%zu rays stopped inside the box before crossing", late);
  CHECK_MSG(cut > n / 2, "only %zu of %zu rays cut: the case tests nothing", cut, n);
  CHECK_OK(st_prepass_march(p, f, ws, o, &mc, ST_PREPASS_STAGE, n, r.ox, r.oy, r.oz, r.dx, r.dy, r.dz, r.near, r.far,
                            1e-4f, &g, &b, NULL));
  int same = a.nsamples == b.nsamples && !memcmp(a.t0, b.t0, a.nsamples * sizeof(float));
  CHECK_MSG(!same, "two jittered draws gave identical samples");
  free(sa);
  st_samples_free(&a);
  st_samples_free(&b);
  free_rays(&r);
  fixture_close(&x);
}
