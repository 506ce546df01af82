/* Numerical stress (issue #4), the ctest slice of scripts/bench_stress: the
 * most dangerous cases trained briefly through the C API on tiny simulated
 * scenes (dense water, scene scale 1e-3 and 1e3, near-black images, open
 * water only, a learning rate 10x too high).  Every step must either succeed
 * with a finite loss, or stop with ST_ERR_NUMERIC and a message naming the
 * iteration; afterwards the parameters, the medium and a rendered test view
 * must be finite and in range.  The renderer and the field are also driven
 * directly with extreme inputs, where the gradients are reachable.
 * SEATHRU_TEST_SCALE=small (the sanitizer run) shrinks images and
 * iterations. */
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "field/st_render.h"
#include "field/st_trainer.h"
#include "tests/st_test.h"

#include <dirent.h>
#include <math.h>
#include <omp.h>
#include <stdlib.h>
#include <string.h>

static int small_scale(void) {
  const char *s = getenv("SEATHRU_TEST_SCALE");
  return s && !strcmp(s, "small");
}

/* A simulated workspace (4 views, one of them the test view) with extra
 * simulate options; NULL on failure. */
static const char *make_scene(const char *name, const char *opts) {
  static char dir[4096];
  snprintf(dir, sizeof dir, "%s/ws", st_test_tmpdir(name));
  int w = small_scale() ? 24 : 48, h = small_scale() ? 18 : 36;
  int rc = st_test_system("%s simulate --output_path %s --num_images 4 --width %d --height %d --num_threads 1 "
                          "--quiet 1 %s",
                          st_test_cli(), dir, w, h, opts);
  CHECK_MSG(rc == 0, "seathru simulate %s failed (%d)", opts, rc);
  return rc == 0 ? dir : NULL;
}

/* Camera centres and points of W/sparse_gt/0 times s (t = -R C scales with C). */
static void scale_scene(const char *ws, double s) {
  char sp[4200];
  snprintf(sp, sizeof sp, "%s/sparse_gt/0", ws);
  st_model m;
  int rc = st_model_read(&m, sp, ST_MODEL_AUTO);
  CHECK_MSG(rc == 0, "%s: %s", sp, st_error_message());
  if (rc) return;
  double c0[3];
  st_image_center(&m.images[0], c0);
  for (size_t i = 0; i < m.num_images; i++)
    for (int k = 0; k < 3; k++) m.images[i].tvec[k] *= s;
  for (size_t i = 0; i < m.num_points; i++)
    for (int k = 0; k < 3; k++) m.points[i].xyz[k] *= s;
  CHECK_OK(st_model_write(&m, sp, ST_MODEL_TXT));
  st_model_free(&m);
  /* the rewrite took effect */
  CHECK_OK(st_model_read(&m, sp, ST_MODEL_AUTO));
  double c1[3];
  st_image_center(&m.images[0], c1);
  for (int k = 0; k < 3; k++) CHECK_CLOSE(c1[k], s * c0[k], 1e-9, 1e-12);
  st_model_free(&m);
}

/* Every linear image times k (16-bit PNG, clamped to [0,1]). */
static void expose_scene(const char *ws, double k) {
  char lin[4200], p[8400];
  snprintf(lin, sizeof lin, "%s/linear", ws);
  DIR *d = opendir(lin);
  CHECK(d != NULL);
  if (!d) return;
  struct dirent *e;
  int n = 0;
  while ((e = readdir(d))) {
    if (!strstr(e->d_name, ".png")) continue;
    snprintf(p, sizeof p, "%s/%s", lin, e->d_name);
    st_image im;
    CHECK_OK(st_image_load(p, ST_ENC_LINEAR, 3, &im, NULL));
    if (st_test_failed_now()) break;
    size_t np = (size_t)(im.width * im.height * im.channels);
    for (size_t i = 0; i < np; i++) im.pixels[i] = fminf(im.pixels[i] * (float)k, 1.0f);
    CHECK_OK(st_image_write_png16(p, &im));
    st_image_free(&im);
    n++;
  }
  closedir(d);
  CHECK(n == 4);
}

static int load(st_dataset **ds, const char *ws) { return st_test_load_sim(ds, ws, 1); }

static void tiny_config(st_train_config *tc) {
  st_train_config_default(tc);
  tc->max_iterations = small_scale() ? 16 : 30;
  tc->batch_rays = small_scale() ? 128 : 256;
  tc->sample_budget = (int64_t)tc->batch_rays * 48;
  tc->march.dt_min = 0.03f;
  tc->occ_resolution = 16;
  tc->occ_warmup = 4;
  tc->occ_update_every = 8;
  tc->medium = ST_MEDIUM_6;
  tc->checkpoint_every = 0;
  tc->progress = 0;
  tc->seed = 3;
  tc->field.n_levels = small_scale() ? 4 : 6;
  tc->field.log2_table_size = small_scale() ? 12 : 14;
  tc->field.max_resolution = 128;
}

static size_t count_nonfinite(const float *v, size_t n) {
  size_t bad = 0;
  for (size_t i = 0; i < n; i++) bad += !isfinite(v[i]);
  return bad;
}

/* Parameters of every group finite; returns their number. */
static size_t check_params(st_trainer *t, const char *what) {
  st_field *f = st_trainer_field(t);
  size_t tot = 0;
  for (int g = 0; g < 4; g++) {
    size_t c = st_field_param_count(f, g), bad = c ? count_nonfinite(st_field_params(f, g), c) : 0;
    CHECK_MSG(bad == 0, "%s: %zu of %zu parameters of group %d are NaN/Inf", what, bad, c, g);
    tot += c;
  }
  CHECK(tot > 0);
  return tot;
}

/* The test view rendered by the trained field: every plane finite, colours
 * >= 0, depth >= 0, opacity in [0,1].  Returns the linear PSNR (clamped to
 * [0,1] like eval) against the test image. */
static double check_render(st_trainer *t, const st_dataset *ds, const char *what) {
  size_t mi = st_dataset_test_image(ds, 0);
  const st_model *m = st_dataset_model(ds);
  const st_image_rec *im = &m->images[mi];
  const st_camera *cam = st_model_find_camera(m, im->camera_id);
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = st_trainer_medium_kind(t);
  float nr, fr;
  st_dataset_near_far(ds, mi, &nr, &fr);
  CHECK_MSG(isfinite(nr) && nr >= 0 && fr > nr, "%s: near %g far %g", what, nr, fr);
  st_view_image v;
  memset(&v, 0, sizeof v);
  CHECK_OK(st_render_view(st_trainer_field(t), st_trainer_occupancy(t), st_dataset_get_norm(ds), cam, im, nr, fr, &vc,
                          &v));
  if (st_test_failed_now() || !v.rgb) return 0;
  size_t n = (size_t)v.width * v.height;
  const float *planes3[] = {v.rgb, v.clean, v.direct, v.backscatter};
  const char *names3[] = {"rgb", "clean", "direct", "backscatter"};
  for (int p = 0; p < 4; p++) {
    if (!planes3[p]) continue;
    size_t bad = 0, neg = 0;
    for (size_t i = 0; i < 3 * n; i++) bad += !isfinite(planes3[p][i]), neg += planes3[p][i] < -1e-6f;
    CHECK_MSG(bad == 0 && neg == 0, "%s: rendered %s has %zu NaN/Inf and %zu negative values", what, names3[p], bad,
              neg);
  }
  size_t bad = 0;
  for (size_t i = 0; i < n; i++) {
    bad += !(isfinite(v.depth[i]) && v.depth[i] >= 0);
    if (v.opacity) bad += !(v.opacity[i] >= -1e-6f && v.opacity[i] <= 1 + 1e-6f);
  }
  CHECK_MSG(bad == 0, "%s: %zu depth/opacity values are NaN/Inf or out of range", what, bad);
  float *tgt = NULL;
  int w, h;
  CHECK_OK(st_dataset_image_pixels(ds, mi, &tgt, &w, &h));
  double se = 0;
  if (tgt)
    for (size_t i = 0; i < 3 * n; i++) {
      double d = fmin(fmax(v.rgb[i], 0), 1) - tgt[i];
      se += d * d;
    }
  free(tgt);
  st_view_image_free(&v);
  return -10 * log10(fmax(se / (3.0 * n), 1e-30));
}

typedef struct {
  int iterations;  /* completed */
  int stopped_rc;  /* 0 or the error of the step that stopped training */
  double first_loss, last_loss, psnr; /* losses: means of the first and the last 4 steps */
} stress_result;

/* Trains a fresh trainer for cfg->max_iterations and checks everything the
 * issue lists.  allow_numeric_stop: a learning rate meant to diverge may stop
 * with ST_ERR_NUMERIC (and a message naming the iteration); anything else is
 * a failure. */
static stress_result stress_train(const st_dataset *ds, const st_train_config *tc, int allow_numeric_stop,
                                  const char *what) {
  stress_result r = {0, 0, NAN, NAN, NAN};
  double loss[4] = {NAN, NAN, NAN, NAN};
  st_trainer *t = NULL;
  CHECK_OK(st_trainer_create(&t, ds, tc));
  if (!t) return r;
  for (int64_t i = 0; i < tc->max_iterations; i++) {
    st_train_stats st;
    st_error_clear();
    int rc = st_trainer_step(t, &st);
    if (rc) {
      const char *msg = st_error_message();
      CHECK_MSG(allow_numeric_stop && rc == ST_ERR_NUMERIC, "%s: step %lld returned %s: %s", what, (long long)i + 1,
                st_code_name(rc), msg);
      CHECK_MSG(msg && strstr(msg, "iteration") && strlen(msg) > 20, "%s: unclear message '%s'", what, msg);
      CHECK(st_trainer_iteration(t) == i); /* the failed step did not count */
      r.stopped_rc = rc;
      break;
    }
    CHECK_MSG(isfinite(st.loss) && st.loss >= 0 && isfinite(st.psnr), "%s: step %lld loss %g psnr %g", what,
              (long long)i + 1, st.loss, st.psnr);
    CHECK(st.rays > 0 && st.samples > 0);
    loss[i % 4] = st.loss;
    if (i == 3) r.first_loss = (loss[0] + loss[1] + loss[2] + loss[3]) / 4;
    r.last_loss = (loss[0] + loss[1] + loss[2] + loss[3]) / 4;
    r.iterations++;
    if (st_test_failed_now()) break;
  }
  /* after success or a numeric stop, the state is the last good one */
  check_params(t, what);
  st_medium_summary ms;
  CHECK_OK(st_trainer_medium_summary(t, &ms));
  for (int k = 0; k < 3; k++)
    CHECK_MSG(isfinite(ms.beta_D[k]) && ms.beta_D[k] >= 0 && isfinite(ms.beta_B[k]) && ms.beta_B[k] >= 0 &&
                  ms.B_inf[k] >= 0 && ms.B_inf[k] <= 1,
              "%s: medium channel %d beta_D %g beta_B %g B_inf %g", what, k, ms.beta_D[k], ms.beta_B[k], ms.B_inf[k]);
  r.psnr = check_render(t, ds, what);
  printf("  %-12s %d its (stop %s), loss %.3g -> %.3g, test PSNR %.2f dB, beta_D %.3g %.3g %.3g /unit, B_inf %.3f "
         "%.3f %.3f\n",
         what, r.iterations, r.stopped_rc ? st_code_name(r.stopped_rc) : "none", r.first_loss, r.last_loss, r.psnr,
         ms.beta_D[0] * st_dataset_get_norm(ds)->scale, ms.beta_D[1] * st_dataset_get_norm(ds)->scale,
         ms.beta_D[2] * st_dataset_get_norm(ds)->scale, ms.B_inf[0], ms.B_inf[1], ms.B_inf[2]);
  st_trainer_free(t);
  return r;
}

/* beta 20 /m: beyond ~0.3 m nothing but water is left; exp(-20 z) underflows
 * to 0 in float for the far samples. */
ST_TEST(stress_dense_water) {
  omp_set_num_threads(1);
  const char *ws = make_scene("dense", "--beta_D 20,20,20 --beta_B 20,20,20");
  if (!ws) return;
  st_dataset *ds = NULL;
  CHECK_OK(load(&ds, ws));
  if (!ds) return;
  st_train_config tc;
  tiny_config(&tc);
  stress_result r = stress_train(ds, &tc, 0, "beta 20");
  CHECK(r.iterations == tc.max_iterations);
  CHECK(r.last_loss < r.first_loss); /* it still learns the water colour */
  st_dataset_free(ds);
}

/* COLMAP's scale is arbitrary: the same scene at 1e-3 and 1e3 units trains to
 * finite values, the medium coefficients (per COLMAP unit) follow 1/scale. */
ST_TEST(stress_scene_scale) {
  omp_set_num_threads(1);
  double bd[2] = {0, 0}, last[2] = {0, 0};
  const double scales[2] = {1e-3, 1e3};
  for (int i = 0; i < 2; i++) {
    char name[32];
    snprintf(name, sizeof name, "scale%d", i);
    const char *ws = make_scene(name, "");
    if (!ws) return;
    scale_scene(ws, scales[i]);
    st_dataset *ds = NULL;
    CHECK_OK(load(&ds, ws));
    if (!ds) return;
    CHECK_MSG(fabs(st_dataset_get_norm(ds)->scale * scales[i] - 0.2) < 0.15, "norm scale %g at scene scale %g",
              st_dataset_get_norm(ds)->scale, scales[i]);
    st_train_config tc;
    tiny_config(&tc);
    st_trainer *t = NULL;
    stress_result r = stress_train(ds, &tc, 0, scales[i] < 1 ? "scale 1e-3" : "scale 1e3");
    CHECK(r.iterations == tc.max_iterations);
    CHECK(r.last_loss < r.first_loss);
    last[i] = r.last_loss;
    /* the medium start is set from the viewing distance, so it is the same
     * scene in normalised units: beta_D per COLMAP unit scales as 1/s */
    CHECK_OK(st_trainer_create(&t, ds, &tc));
    if (t) {
      st_medium_summary ms;
      CHECK_OK(st_trainer_medium_summary(t, &ms));
      bd[i] = ms.beta_D[0] * st_dataset_get_norm(ds)->scale;
      st_trainer_free(t);
    }
    st_dataset_free(ds);
  }
  CHECK_MSG(bd[0] > 0 && bd[1] > 0 && fabs(log10(bd[0] / bd[1]) - 6) < 0.01, "initial beta_D %g and %g per unit", bd[0],
            bd[1]);
  /* the normalisation makes the two runs the same problem */
  CHECK_CLOSE(last[0], last[1], 1e-2, 0);
}

/* Linear images x 1e-3 (a few 16-bit levels): the rawnerf loss divides by
 * the prediction plus 1e-3, the loss must stay finite. */
ST_TEST(stress_near_black) {
  omp_set_num_threads(1);
  const char *ws = make_scene("black", "");
  if (!ws) return;
  expose_scene(ws, 1e-3);
  st_dataset *ds = NULL;
  CHECK_OK(load(&ds, ws));
  if (!ds) return;
  float *px = NULL;
  int w, h;
  CHECK_OK(st_dataset_image_pixels(ds, st_dataset_test_image(ds, 0), &px, &w, &h));
  float mx = 0;
  if (px)
    for (size_t i = 0; i < (size_t)3 * w * h; i++) mx = fmaxf(mx, px[i]);
  free(px);
  CHECK_MSG(mx > 0 && mx < 2e-3f, "the test image peaks at %g", mx);
  st_train_config tc;
  tiny_config(&tc);
  stress_result r = stress_train(ds, &tc, 0, "near black");
  CHECK(r.iterations == tc.max_iterations);
  CHECK(r.last_loss < r.first_loss);
  st_dataset_free(ds);
}

/* Cameras pitched 60 degrees up: no view sees the seabed, the images are
 * water only (gt depth 0 everywhere). */
ST_TEST(stress_no_surface) {
  omp_set_num_threads(1);
  const char *ws = make_scene("nosurf", "--pitch_deg -60");
  if (!ws) return;
  st_dataset *ds = NULL;
  int rc = load(&ds, ws);
  /* the scene has no points: loading may refuse it, but only with a message */
  if (rc) {
    CHECK_MSG(rc == ST_ERR_RANGE || rc == ST_ERR_FORMAT || rc == ST_ERR_ARG, "load: %s: %s", st_code_name(rc),
              st_error_message());
    CHECK(strlen(st_error_message()) > 20);
    printf("  no surface: the dataset is refused: %s\n", st_error_message());
    return;
  }
  st_train_config tc;
  tiny_config(&tc);
  stress_result r = stress_train(ds, &tc, 0, "no surface");
  CHECK(r.iterations == tc.max_iterations);
  CHECK(r.psnr > 15); /* a constant water colour is easy */
  st_dataset_free(ds);
}

/* --lr_init 0.1: may wander, must not produce NaN; a numeric stop is allowed
 * only as ST_ERR_NUMERIC with a message, with the last good parameters. */
ST_TEST(stress_lr_x10) {
  omp_set_num_threads(1);
  const char *ws = make_scene("lr", "");
  if (!ws) return;
  st_dataset *ds = NULL;
  CHECK_OK(load(&ds, ws));
  if (!ds) return;
  st_train_config tc;
  tiny_config(&tc);
  tc.lr_init = 0.1;
  tc.lr_warmup = 1;
  stress_result r = stress_train(ds, &tc, 1, "lr 0.1");
  CHECK(r.iterations > 0);
  st_dataset_free(ds);
}

/* The renderer on the extremes of its contract: empty and opaque samples,
 * +inf density, zero and huge medium coefficients, infinite far, very long
 * rays.  Outputs are finite and bounded, gradients finite (float and double
 * paths). */
ST_TEST(stress_render_extremes) {
  enum { R = 8, S = 3 };
  const float sig[R][S] = {{0, 0, 0},          {1e30f, 1e30f, 1e30f}, {INFINITY, 1, 0}, {1e-30f, 1e-30f, 1e-30f},
                           {50, 1e4f, 1e8f},   {0, 0, INFINITY},      {1, 1, 1},        {1e3f, 0, 1e3f}};
  const float bs[R] = {0, 0, 20, 1e-30f, 1e4f, 0, 1e6f, 1e-3f};
  const float at[R] = {0, 1e4f, 20, 0, 1e4f, 0, 1e6f, 1e-3f};
  const float farv[R] = {INFINITY, INFINITY, 5, INFINITY, 1e6f, 3, INFINITY, 1e8f};
  const float scale_t[R] = {1, 1, 1, 1, 1e5f, 1e-6f, 1, 1e6f};
  int64_t rs[R + 1];
  float t0[R * S], t1[R * S], sg[R * S], cr[R * S], cg[R * S], cb[R * S], med[ST_MED_NCH * R];
  for (int r = 0; r <= R; r++) rs[r] = (int64_t)r * S;
  for (int r = 0; r < R; r++) {
    for (int s = 0; s < S; s++) {
      int i = r * S + s;
      t0[i] = scale_t[r] * (0.5f + s), t1[i] = scale_t[r] * (0.9f + s);
      sg[i] = sig[r][s];
      cr[i] = 1, cg[i] = 0.5f, cb[i] = 0;
    }
    if (farv[r] < t1[r * S + S - 1]) CHECK(0); /* the cases are meant to end behind the samples */
    for (int k = 0; k < 3; k++) {
      med[(ST_MED_CMED_R + k) * R + r] = k == 0 ? 1.0f : 0.3f;
      med[(ST_MED_BS_R + k) * R + r] = bs[r];
      med[(ST_MED_ATTN_R + k) * R + r] = at[r];
    }
  }
  st_render_input in = {.nrays = R, .ray_start = rs, .t0 = t0, .t1 = t1, .sigma = sg, .r = cr, .g = cg, .b = cb,
                        .med = med, .far = farv};
  float rgb[3 * R], clean[3 * R], direct[3 * R], back[3 * R], trans[R], depth[R], opac[R];
  st_render_output out = {.rgb = rgb, .clean = clean, .direct = direct, .backscatter = back, .trans = trans,
                          .depth = depth, .opacity = opac};
  CHECK_OK(st_render_forward(&in, &out));
  for (int i = 0; i < 3 * R; i++) {
    /* weights of each sum are <= 1 and every colour is in [0,1] */
    CHECK_MSG(isfinite(rgb[i]) && rgb[i] >= 0 && rgb[i] <= 2 + 1e-5f, "ray %d ch %d rgb %g", i % R, i / R, rgb[i]);
    CHECK_MSG(isfinite(clean[i]) && clean[i] >= 0 && clean[i] <= 1 + 1e-5f, "ray %d clean %g", i % R, clean[i]);
    CHECK(isfinite(direct[i]) && isfinite(back[i]));
  }
  for (int r = 0; r < R; r++)
    CHECK_MSG(trans[r] >= 0 && trans[r] <= 1 && isfinite(depth[r]) && depth[r] >= 0 && opac[r] >= 0 && opac[r] <= 1,
              "ray %d trans %g depth %g opacity %g", r, trans[r], depth[r], opac[r]);
  /* known limits: an empty ray without scattering (sigma_bs 0, far inf) is
   * black, with any scattering (1e-30) it is B_inf; behind +inf density
   * nothing is seen */
  for (int k = 0; k < 3; k++) {
    CHECK_NEAR(rgb[k * R + 0], 0.0f, 0);
    CHECK_NEAR(rgb[k * R + 3], k == 0 ? 1.0f : 0.3f, 1e-6);
  }
  CHECK_NEAR(trans[2], 0.0f, 0);
  CHECK_NEAR(trans[0], 1.0f, 0);
  float d_rgb[3 * R], ds[R * S], dr[R * S], dg[R * S], db[R * S], dm[ST_MED_NCH * R];
  for (int i = 0; i < 3 * R; i++) d_rgb[i] = (i % 3) ? 1.0f : -1.0f;
  st_render_grads gr = {.d_sigma = ds, .d_r = dr, .d_g = dg, .d_b = db, .d_med = dm};
  st_render_prior pr = {.sample_weight = 1e-3, .end_weight = 1e-1};
  double prior = NAN;
  CHECK_OK(st_render_backward_ex(&in, d_rgb, &pr, &gr, &prior));
  CHECK(isfinite(prior));
  size_t bad = count_nonfinite(ds, R * S) + count_nonfinite(dr, R * S) + count_nonfinite(dg, R * S) +
               count_nonfinite(db, R * S);
  CHECK_MSG(bad == 0, "%zu sample gradients are NaN/Inf", bad);
  for (int c = 0; c < ST_MED_NCH; c++)
    for (int r = 0; r < R; r++)
      CHECK_MSG(isfinite(dm[c * R + r]), "d_med channel %d ray %d = %g", c, r, dm[c * R + r]);
  /* a NaN density is refused with a message naming the ray */
  sg[4] = NAN;
  st_error_clear();
  int rc = st_render_forward(&in, &out);
  CHECK(rc == ST_ERR_NUMERIC && strstr(st_error_message(), "ray") != NULL);
}

/* The field at the far ends of contracted space (|x| = 1e30 and inf): the
 * contraction stays in [0,1]^3, density and colours are finite, and so are
 * the parameter gradients of a backward pass from them. */
ST_TEST(stress_field_extremes) {
  st_field_config fc;
  st_field_config_default(&fc);
  fc.n_levels = 4;
  fc.log2_table_size = 10;
  fc.max_resolution = 64;
  st_field *f = NULL;
  CHECK_OK(st_field_create(&f, &fc));
  if (!f) return;
  enum { N = 8 };
  const float x[N] = {0, 1e30f, -1e30f, INFINITY, -INFINITY, 1, 1e-30f, 3};
  const float y[N] = {0, 0, 1e30f, 0, INFINITY, -1, 0, -1e20f};
  const float z[N] = {0, 0, 0, 1, 0, 1, 0, 1e38f};
  float gx[N], gy[N], gz[N];
  st_field_contract(N, x, y, z, gx, gy, gz);
  for (int i = 0; i < N; i++)
    CHECK_MSG(gx[i] >= 0 && gx[i] <= 1 && gy[i] >= 0 && gy[i] <= 1 && gz[i] >= 0 && gz[i] <= 1,
              "point %d (%g %g %g) contracts to %g %g %g", i, x[i], y[i], z[i], gx[i], gy[i], gz[i]);
  st_field_ws *ws = NULL;
  CHECK_OK(st_field_ws_create(&ws, f, N, N));
  if (!ws) {
    st_field_free(f);
    return;
  }
  float sg[N], r[N], g[N], b[N], one[N];
  CHECK_OK(st_field_forward(f, ws, N, gx, gy, gz, NULL, NULL, NULL, sg, r, g, b));
  for (int i = 0; i < N; i++) {
    CHECK_MSG(isfinite(sg[i]) && sg[i] >= 0 && isfinite(r[i]) && isfinite(g[i]) && isfinite(b[i]),
              "point %d: sigma %g rgb %g %g %g", i, sg[i], r[i], g[i], b[i]);
    one[i] = 1.0f;
  }
  st_field_zero_grad(f);
  CHECK_OK(st_field_backward(f, ws, N, one, one, one, one));
  double gn = st_field_grad_norm(f);
  CHECK_MSG(isfinite(gn) && gn > 0, "gradient norm %g", gn);
  for (int grp = 0; grp < 4; grp++) {
    size_t c = st_field_param_count(f, grp);
    if (c) CHECK_MSG(count_nonfinite(st_field_grads(f, grp), c) == 0, "group %d has NaN/Inf gradients", grp);
  }
  st_field_ws_free(ws);
  st_field_free(f);
}
