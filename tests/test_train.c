/* Training on a small simulated underwater scene (seathru simulate, true
 * PINHOLE cameras in metres): the loss falls, the held-out view reaches a
 * PSNR floor, the medium moves towards the truth, resume is bit exact, and
 * the CLI rejects bad input without leaving a model directory. */
#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "field/st_field.h"
#include "field/st_medium_json.h"
#include "field/st_trainer.h"
#include "tests/st_test.h"

#include <math.h>
#include <omp.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

static const char *scene(void) {
  static char dir[4096];
  if (dir[0]) return dir;
  snprintf(dir, sizeof dir, "%s/ws", st_test_tmpdir("scene"));
  int rc = st_test_system("%s simulate --output_path %s --num_images 8 --width 96 --height 72 --quiet 1", st_test_cli(),
                          dir);
  CHECK_MSG(rc == 0, "seathru simulate failed (%d)", rc);
  return dir;
}

static int load_scene(st_dataset **ds, int load_test) { return st_test_load_sim(ds, scene(), load_test); }

/* Small but real: 8 hash levels of 2^15 rows, coarse steps, 32^3 grid. */
static void small_config(st_train_config *tc, int64_t iters) {
  st_train_config_default(tc);
  tc->max_iterations = iters;
  tc->batch_rays = 512;
  tc->sample_budget = 512 * 48;
  tc->march.dt_min = 0.03f;
  tc->occ_resolution = 32;
  tc->occ_warmup = 16;
  tc->occ_update_every = 16; /* the floors below were set with it */
  tc->medium = ST_MEDIUM_6;
  tc->lr_init = 1e-2;
  tc->lr_final = 1e-3;
  tc->checkpoint_every = 0;
  tc->progress = 0;
  tc->seed = 5;
  tc->field.n_levels = 8;
  tc->field.log2_table_size = 15;
  tc->field.max_resolution = 256;
}

/* Model image mi rendered by the trainer's field with the default view config. */
static int render_image(st_trainer *t, const st_dataset *ds, size_t mi, st_view_image *v) {
  const st_model *m = st_dataset_model(ds);
  const st_image_rec *im = &m->images[mi];
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = st_trainer_medium_kind(t);
  float nr, fr;
  st_dataset_near_far(ds, mi, &nr, &fr);
  return st_render_view(st_trainer_field(t), st_trainer_occupancy(t), st_dataset_get_norm(ds),
                        st_model_find_camera(m, im->camera_id), im, nr, fr, &vc, v);
}

static double view_psnr(st_trainer *t, const st_dataset *ds, size_t mi) {
  st_view_image v;
  CHECK_OK(render_image(t, ds, mi, &v));
  float *tgt;
  int w, h;
  CHECK_OK(st_dataset_image_pixels(ds, mi, &tgt, &w, &h));
  if (!tgt || !v.rgb) return 0;
  double se = 0;
  size_t n = (size_t)w * h;
  for (size_t i = 0; i < 3 * n; i++) {
    double d = fmin(fmax(v.rgb[i], 0), 1) - tgt[i];
    se += d * d;
  }
  /* depth is finite, >= 0, and present where the gt has a surface */
  size_t nz = 0;
  for (size_t i = 0; i < n; i++) {
    CHECK(isfinite(v.depth[i]) && v.depth[i] >= 0);
    nz += v.depth[i] > 0;
  }
  CHECK(nz > n / 4);
  free(tgt);
  st_view_image_free(&v);
  return -10 * log10(se / (3.0 * n));
}

ST_TEST(train_loss_falls_and_test_view_psnr) {
  omp_set_num_threads(2);
  st_dataset *ds = NULL;
  CHECK_OK(load_scene(&ds, 1));
  if (!ds) return;
  CHECK(st_dataset_num_test(ds) == 1 && st_dataset_num_train(ds) == 7);
  st_train_config tc;
  small_config(&tc, 160);
  st_trainer *t;
  CHECK_OK(st_trainer_create(&t, ds, &tc));
  if (!t) return;
  double first = 0, last = 0;
  st_train_stats st;
  size_t mi = st_dataset_test_image(ds, 0);
  double psnr0 = view_psnr(t, ds, mi);
  for (int i = 0; i < 160; i++) {
    CHECK_OK(st_trainer_step(t, &st));
    if (st_test_failed_now()) break;
    if (i < 10) first += st.loss / 10;
    if (i >= 150) last += st.loss / 10;
  }
  double psnr = view_psnr(t, ds, mi);
  printf("  loss %.5f -> %.5f, test view PSNR %.2f -> %.2f dB (linear), occupancy %.3f\n", first, last, psnr0, psnr,
         st.occ_fraction);
  CHECK(last < 0.5 * first);
  CHECK(psnr > psnr0 + 3);
  CHECK(psnr > 24.0);
  /* medium, in 1/m (the true cameras are in metres): in this budget beta_D
   * and beta_B reach the right order of magnitude with red attenuating most;
   * B_inf's blue channel is still low after 160 iterations, so only its
   * range is asserted.  Before the occupancy and prior fixes (docs/training.md)
   * beta_B fell to ~0.001 and fails the bound below. */
  st_medium_summary ms;
  CHECK_OK(st_trainer_medium_summary(t, &ms));
  double s = st_dataset_get_norm(ds)->scale;
  printf("  B_inf %.3f %.3f %.3f (gt 0.05 0.18 0.3)  beta_D %.3f %.3f %.3f (gt 0.4 0.2 0.12)  beta_B %.3f %.3f %.3f "
         "(gt 0.3 0.16 0.1) 1/m\n",
         ms.B_inf[0], ms.B_inf[1], ms.B_inf[2], ms.beta_D[0] * s, ms.beta_D[1] * s, ms.beta_D[2] * s,
         ms.beta_B[0] * s, ms.beta_B[1] * s, ms.beta_B[2] * s);
  CHECK(ms.beta_D[0] * s > 0.1 && ms.beta_D[0] * s < 1.2); /* gt 0.4 */
  CHECK(ms.beta_D[0] > ms.beta_D[1] && ms.beta_D[0] > ms.beta_D[2]);
  CHECK(ms.beta_B[0] * s > 0.1 && ms.beta_B[0] * s < 0.9); /* gt 0.3 */
  CHECK(ms.B_inf[1] > 0.06 && ms.B_inf[1] < 0.54);        /* gt 0.18 */
  for (int k = 0; k < 3; k++) CHECK(isfinite(ms.B_inf[k]) && ms.B_inf[k] >= 0 && ms.B_inf[k] <= 1);
  st_trainer_free(t);
  st_dataset_free(ds);
}

/* Median |z - z_point| / z_point over the SfM observations of training
 * views 0, 3 and 6: the rendered z-depth at the keypoint's pixel against the
 * point's (0 depth, i.e. no surface, counts as error 1). */
static double sfm_depth_error(st_trainer *t, const st_dataset *ds) {
  const st_model *m = st_dataset_model(ds);
  size_t cap = 0, n = 0;
  for (size_t i = 0; i < m->num_images; i++) cap += (size_t)m->images[i].num_points2D;
  double *err = malloc((cap ? cap : 1) * sizeof *err);
  st_point_id_index *tab = NULL;
  if (!err || st_point_index_build(m, &tab)) {
    free(err);
    return NAN;
  }
  for (size_t v = 0; v < st_dataset_num_train(ds); v += 3) { /* views 0, 3, 6 */
    size_t mi = st_dataset_train_image(ds, v);
    const st_image_rec *im = &m->images[mi];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    st_view_image vi;
    if (render_image(t, ds, mi, &vi)) continue;
    double R[9];
    st_quat_to_rotmat(im->qvec, R);
    for (uint64_t k = 0; k < im->num_points2D; k++) {
      const st_point3d *p = st_point_index_find(m, tab, im->point3D_ids[k]);
      int64_t x = (int64_t)im->xy[2 * k], y = (int64_t)im->xy[2 * k + 1];
      if (!p || x < 0 || y < 0 || x >= (int64_t)cam->width || y >= (int64_t)cam->height) continue;
      double z = st_cam_depth(R, im->tvec, p->xyz), zr = vi.depth[y * (int64_t)cam->width + x];
      err[n++] = zr > 0 ? fabs(zr - z) / z : 1.0;
    }
    st_view_image_free(&vi);
  }
  free(tab);
  double med = n ? st_percentile(err, n, 50.0) : NAN;
  free(err);
  return med;
}

/* --depth_weight: the rays through SfM keypoints are pulled to end at their
 * points, so after the same iterations the rendered depth at the keypoints
 * of the training views is closer to the points' than without it. */
ST_TEST(train_sfm_depth_loss_pulls_depth_to_points) {
  omp_set_num_threads(2);
  st_dataset *ds = NULL;
  CHECK_OK(load_scene(&ds, 0));
  if (!ds) return;
  CHECK(st_dataset_num_sfm(ds) > 1000);
  double e[2];
  for (int on = 0; on < 2; on++) {
    st_train_config tc;
    small_config(&tc, 100);
    tc.depth_weight = on ? 0.03 : 0.0;
    st_trainer *t;
    CHECK_OK(st_trainer_create(&t, ds, &tc));
    if (!t) break;
    st_train_stats st;
    for (int i = 0; i < 100 && !st_test_failed_now(); i++) CHECK_OK(st_trainer_step(t, &st));
    e[on] = sfm_depth_error(t, ds);
    st_trainer_free(t);
  }
  printf("  median |z - z_point| / z_point at the SfM keypoints: %.4f without, %.4f with --depth_weight 0.03\n", e[0],
         e[1]);
  CHECK(e[1] < 0.7 * e[0]);
  st_dataset_free(ds);
}

static int cmp_f(const void *a, const void *b) {
  float x = *(const float *)a, y = *(const float *)b;
  return (x > y) - (x < y);
}

/* Median density of the field at n normalised points. */
static float median_density(st_trainer *t, size_t n, const double *xn) {
  st_field *f = st_trainer_field(t);
  st_field_ws *ws = NULL;
  float *g = malloc(4 * n * sizeof *g), *sig = g + 3 * n, med = NAN;
  if (!g || st_field_ws_create(&ws, f, n, 1)) goto out;
  for (size_t i = 0; i < n; i++) {
    float x = (float)xn[3 * i], y = (float)xn[3 * i + 1], z = (float)xn[3 * i + 2];
    st_field_contract(1, &x, &y, &z, g + i, g + n + i, g + 2 * n + i);
  }
  if (st_field_density(f, ws, n, g, g + n, g + 2 * n, sig)) goto out;
  qsort(sig, n, sizeof *sig, cmp_f);
  med = sig[n / 2];
out:
  st_field_ws_free(ws);
  free(g);
  return med;
}

/* Points in the shell beyond the unit box on open-water rays (gt depth 0 in
 * the simulator's ground truth) of every image: where the wall forms. */
static size_t open_water_points(const st_dataset *ds, const char *ws, double *out, size_t cap) {
  const st_model *m = st_dataset_model(ds);
  const st_dataset_norm *nm = st_dataset_get_norm(ds);
  size_t n = 0;
  for (size_t i = 0; i < m->num_images && n < cap; i++) {
    const st_image_rec *im = &m->images[i];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    char path[4608], stem[256];
    st_path_stem(stem, sizeof stem, im->name);
    snprintf(path, sizeof path, "%s/gt/%s.depth.exr", ws, stem);
    st_image d = {0};
    if (st_image_load(path, ST_ENC_LINEAR, 1, &d, NULL)) continue;
    double c[3];
    st_image_center(im, c);
    for (int64_t v = 0; v < d.height && n < cap; v += 3)
      for (int64_t u = 0; u < d.width && n < cap; u += 3) {
        if (d.pixels[v * d.width + u] != 0.0f) continue;
        double uv[2] = {u + 0.5, v + 0.5}, dc[3], p[3], dw[3], xn[3];
        if (st_camera_unproject(cam, uv, dc)) continue;
        st_image_cam_to_world(im, dc, p);
        for (int k = 0; k < 3; k++) dw[k] = p[k] - c[k];
        /* walk out to the first point with |x|_inf >= 1.2 (contracted 1.17) */
        for (double tt = 0.05; tt < 1e4; tt *= 1.05) {
          for (int k = 0; k < 3; k++) p[k] = c[k] + tt * dw[k];
          st_norm_apply_point(nm, p, xn);
          if (fmax(fabs(xn[0]), fmax(fabs(xn[1]), fabs(xn[2]))) >= 1.2) {
            memcpy(out + 3 * n++, xn, sizeof xn);
            break;
          }
        }
      }
    st_image_free(&d);
  }
  return n;
}

/* --seed_iterations: after the pre-fit the density is high at the SfM points
 * and near zero where the open water's rays leave the unit box; the unseeded
 * start has the uniform ~1 per unit in both places. */
ST_TEST(train_seed_density_from_points) {
  omp_set_num_threads(2);
  st_dataset *ds = NULL;
  CHECK_OK(load_scene(&ds, 0));
  if (!ds) return;
  const st_model *m = st_dataset_model(ds);
  const st_dataset_norm *nm = st_dataset_get_norm(ds);
  double *pts = malloc(3 * m->num_points * sizeof *pts), *ow = malloc(3 * 4000 * sizeof *ow);
  for (size_t i = 0; i < m->num_points; i++) st_norm_apply_point(nm, m->points[i].xyz, pts + 3 * i);
  size_t n = m->num_points, nw = open_water_points(ds, scene(), ow, 4000);
  CHECK(n > 100 && nw > 100);
  float at_pts[2] = {0, 0}, at_water[2] = {0, 0};
  for (int seeded = 0; seeded < 2 && nw > 100; seeded++) {
    st_train_config tc;
    small_config(&tc, 10);
    tc.occ_resolution = 64;
    tc.seed_iterations = seeded ? 200 : 0;
    st_trainer *t = NULL;
    CHECK_OK(st_trainer_create(&t, ds, &tc));
    if (!t) break;
    at_pts[seeded] = median_density(t, n, pts);
    at_water[seeded] = median_density(t, nw, ow);
    st_trainer_free(t);
  }
  printf("  median density at the %zu points %.3g -> %.3g, at %zu open-water points beyond the box %.3g -> %.3g (per "
         "normalised unit)\n",
         n, at_pts[0], at_pts[1], nw, at_water[0], at_water[1]);
  CHECK(at_pts[0] > 0.3 && at_pts[0] < 3 && at_water[0] > 0.3 && at_water[0] < 3);
  CHECK(at_pts[1] > 10);
  CHECK(at_water[1] < 0.05);
  free(pts);
  free(ow);
  st_dataset_free(ds);
}

static void params_of(st_trainer *t, float **out, size_t *n) {
  st_field *f = st_trainer_field(t);
  size_t tot = 0;
  for (int g = 0; g < 4; g++) tot += st_field_param_count(f, g);
  float *p = malloc(tot * sizeof *p);
  size_t o = 0;
  for (int g = 0; g < 4; g++) {
    size_t c = st_field_param_count(f, g);
    if (c) memcpy(p + o, st_field_params(f, g), c * sizeof *p);
    o += c;
  }
  *out = p;
  *n = tot;
}

/* The parameters after `steps` steps of a fresh trainer for each of the k
 * configs (p[i] NULL where creating it failed); the caller frees p[i]. */
static void params_after_steps(const st_dataset *ds, const st_train_config *cfg, int k, int steps, float **p,
                               size_t *n) {
  for (int i = 0; i < k; i++) {
    st_trainer *t = NULL;
    p[i] = NULL, n[i] = 0;
    CHECK_OK(st_trainer_create(&t, ds, &cfg[i]));
    if (!t) continue;
    for (int s = 0; s < steps; s++) CHECK_OK(st_trainer_step(t, NULL));
    params_of(t, &p[i], &n[i]);
    st_trainer_free(t);
  }
}

static int same_params(const float *a, size_t na, const float *b, size_t nb) {
  return na == nb && !memcmp(a, b, na * sizeof(float));
}

/* A run of tc killed at 24 (after one grid update) and resumed by a fresh
 * trainer ends bit-exact where the straight run does; *iso: whether the
 * resumed run's medium is isotropic. */
static void check_resume_bit_exact(st_dataset *ds, st_train_config tc, const char *ck, int *iso) {
  st_trainer *a;
  CHECK_OK(st_trainer_create(&a, ds, &tc));
  if (!a) return;
  CHECK_OK(st_trainer_run(a, NULL, NULL, NULL));
  CHECK(st_trainer_iteration(a) == 40);
  tc.stop_at_iteration = 24;
  st_trainer *b;
  CHECK_OK(st_trainer_create(&b, ds, &tc));
  CHECK_OK(st_trainer_run(b, ck, NULL, NULL));
  CHECK(st_trainer_iteration(b) == 24);
  st_trainer_free(b);
  tc.stop_at_iteration = 0;
  st_trainer *c;
  CHECK_OK(st_trainer_create(&c, ds, &tc));
  CHECK_OK(st_trainer_resume(c, ck));
  CHECK(st_trainer_iteration(c) == 24);
  CHECK_OK(st_trainer_run(c, ck, NULL, NULL));
  CHECK(st_trainer_iteration(c) == 40);
  float *pa, *pc;
  size_t na, nc;
  params_of(a, &pa, &na);
  params_of(c, &pc, &nc);
  CHECK(na == nc && na > 0);
  size_t ndiff = 0;
  for (size_t i = 0; i < na && i < nc; i++) ndiff += memcmp(&pa[i], &pc[i], sizeof(float)) != 0;
  CHECK_MSG(ndiff == 0, "%zu of %zu parameters differ after resume", ndiff, na);
  /* occupancy grids agree too */
  st_occupancy *oa = (st_occupancy *)st_trainer_occupancy(a), *oc = (st_occupancy *)st_trainer_occupancy(c);
  CHECK(!memcmp(st_occ_density(oa), st_occ_density(oc), st_occ_num_cells(oa) * sizeof(float)));
  *iso = st_field_medium_isotropic(st_trainer_field(c));
  free(pa);
  free(pc);
  st_trainer_free(a);
  st_trainer_free(c);
}

ST_TEST(train_resume_is_bit_exact) {
  omp_set_num_threads(2);
  st_dataset *ds = NULL;
  CHECK_OK(load_scene(&ds, 0));
  if (!ds) return;
  const char *dir = st_test_tmpdir("resume");
  char ck[4200];
  snprintf(ck, sizeof ck, "%s/field.ckpt", dir);
  st_train_config tc;
  small_config(&tc, 40);
  int iso = -1;
  check_resume_bit_exact(ds, tc, ck, &iso);
  CHECK(iso == 0);
  /* medium auto switching to an isotropic medium at iteration 16, before
   * the kill: the resumed field must keep it (it is derived from the
   * checkpoint's zero direction weights) */
  st_train_config ti = tc;
  ti.medium = ST_MEDIUM_AUTO;
  ti.auto_decide_iteration = 16;
  ti.auto_isotropic_spread = 1e3;
  check_resume_bit_exact(ds, ti, ck, &iso);
  CHECK(iso == 1);
  /* the medium that sees the camera (--medium_origin 1) resumes bit-exactly
   * too, and its checkpoint holds the training cameras' frame: their mean
   * normalised centre and 1 / the largest per-axis spread */
  st_train_config to = tc;
  to.field.medium_origin = 1;
  check_resume_bit_exact(ds, to, ck, &iso);
  CHECK(iso == 0);
  {
    const st_model *m = st_dataset_model(ds);
    const st_dataset_norm *nm = st_dataset_get_norm(ds);
    size_t n = st_dataset_num_train(ds);
    double mean[3] = {0}, sq[3] = {0};
    for (size_t i = 0; i < n; i++) {
      double c[3], x[3];
      st_image_center(&m->images[st_dataset_train_image(ds, i)], c);
      for (int a = 0; a < 3; a++) {
        x[a] = nm->scale * (nm->R[3 * a] * (c[0] - nm->center[0]) + nm->R[3 * a + 1] * (c[1] - nm->center[1]) +
                            nm->R[3 * a + 2] * (c[2] - nm->center[2]));
        mean[a] += x[a] / (double)n, sq[a] += x[a] * x[a] / (double)n;
      }
    }
    double spread = 0;
    for (int a = 0; a < 3; a++) spread = fmax(spread, sqrt(sq[a] - mean[a] * mean[a]));
    st_field *g = NULL;
    CHECK_OK(st_field_load(&g, ck, NULL, NULL));
    if (g) {
      const st_field_config *gc = st_field_get_config(g);
      CHECK(gc->medium_origin == 1 && spread > 0.01);
      for (int a = 0; a < 3; a++) CHECK_CLOSE(gc->medium_origin_center[a], mean[a], 1e-5, 1e-5);
      CHECK_CLOSE(gc->medium_origin_scale, 1.0 / spread, 1e-4, 1e-5);
      st_field_free(g);
    }
  }
  /* a checkpoint of other data is refused */
  st_dataset *ds2 = NULL;
  {
    const char *w = scene();
    char sp[4200];
    snprintf(sp, sizeof sp, "%s/sparse_gt/0", w);
    st_dataset_config dc;
    st_dataset_config_default(&dc);
    dc.workspace_path = w;
    dc.input_path = sp;
    CHECK_OK(st_dataset_load(&ds2, &dc)); /* 8-bit images, no test split: another signature */
  }
  if (ds2) {
    st_trainer *d;
    CHECK_OK(st_trainer_create(&d, ds2, &tc));
    CHECK(st_trainer_resume(d, ck) == ST_ERR_STATE);
    st_trainer_free(d);
    st_dataset_free(ds2);
  }
  st_dataset_free(ds);
}

/* The simulated scene and the small config of the one-step comparisons. */
static int one_step_setup(st_dataset **ds, st_train_config *cfg) {
  omp_set_num_threads(2);
  small_config(cfg, 40);
  return load_scene(ds, 0);
}

/* The trainer hands --prior_per_ray to the backward: one step with the
 * per-ray and the batch mean of the per-sample prior gives other parameters
 * (rays have different sample counts), and the same ones without the prior. */
ST_TEST(train_prior_per_ray_reaches_the_backward) {
  st_dataset *ds = NULL;
  st_train_config cfg[2];
  CHECK_OK(one_step_setup(&ds, &cfg[0]));
  if (!ds) return;
  CHECK(cfg[0].prior_per_ray == 1 && cfg[0].prior_weight == 1e-3);
  for (int wz = 0; wz < 2; wz++) {
    cfg[0].prior_weight = wz ? 0.0 : 1e-2;
    cfg[1] = cfg[0];
    cfg[1].prior_per_ray = 0;
    st_trainer *t[2] = {NULL, NULL};
    for (int k = 0; k < 2; k++) {
      CHECK_OK(st_trainer_create(&t[k], ds, &cfg[k]));
      if (t[k]) CHECK_OK(st_trainer_step(t[k], NULL));
    }
    if (t[0] && t[1]) {
      int same = 1;
      for (int g = 0; g < 3; g++)
        same &= !memcmp(st_field_params(st_trainer_field(t[0]), g), st_field_params(st_trainer_field(t[1]), g),
                        st_field_param_count(st_trainer_field(t[0]), g) * sizeof(float));
      CHECK_MSG(same == wz, "prior weight %g: per-ray and batch means gave %s parameters", cfg[0].prior_weight,
                same ? "the same" : "other");
    }
    st_trainer_free(t[0]);
    st_trainer_free(t[1]);
  }
  st_dataset_free(ds);
}

/* --mlp_weight_decay reaches Adam: with a decay so large that it outweighs
 * every loss gradient, the first step (whose Adam update is lr sign(g + wd p))
 * moves each object-MLP weight by the same lr toward zero; what takes no decay
 * (the hash table, the medium network, the biases: test_field) steps exactly
 * as without it. */
ST_TEST(train_mlp_weight_decay_reaches_adam) {
  st_dataset *ds = NULL;
  st_train_config cfg[2];
  CHECK_OK(one_step_setup(&ds, &cfg[0]));
  if (!ds) return;
  CHECK(cfg[0].mlp_weight_decay == 0);
  cfg[1] = cfg[0];
  cfg[1].mlp_weight_decay = 1e10; /* (wd p)^2 stays finite in float */
  st_trainer *t[2] = {NULL, NULL};
  float *p0 = NULL, *q[2] = {NULL, NULL};
  size_t n = 0;
  for (int k = 0; k < 2; k++) {
    CHECK_OK(st_trainer_create(&t[k], ds, &cfg[k]));
    if (!t[k]) continue;
    if (k == 1) params_of(t[1], &p0, &n);
    CHECK_OK(st_trainer_step(t[k], NULL));
    params_of(t[k], &q[k], &n);
  }
  if (t[0] && t[1]) {
    /* params_of's order: table, density MLP, colour MLP, medium */
    st_field *f1 = st_trainer_field(t[1]);
    const size_t mlp_lo = st_field_param_count(f1, 0), mlp_hi = mlp_lo + st_field_param_count(f1, 1) +
                                                                st_field_param_count(f1, 2);
    CHECK(!memcmp(q[0], q[1], mlp_lo * sizeof(float)));
    CHECK(!memcmp(q[0] + mlp_hi, q[1] + mlp_hi, (n - mlp_hi) * sizeof(float)));
    size_t moved = 0, same = 0, bad = 0;
    const double step = st_train_lr(&cfg[1], 0);
    for (size_t i = mlp_lo; i < mlp_hi; i++) {
      float a = p0[i], b = q[1][i];
      if (b == q[0][i]) {
        same++;
        continue;
      }
      if (fabsf(a) < 1e-6f) continue; /* where a loss gradient might still outweigh wd p */
      double d = (double)b - a;
      /* exact up to the float rounding of b (2.4e-7 |a|) */
      bad += !(d * a < 0 && fabs(fabs(d) - step) <= 1e-5 * step + 2.4e-7 * fabs(a));
      moved++;
    }
    CHECK_MSG(bad == 0 && moved > 500 && same > 10, "%zu of %zu MLP parameters did not step %g toward zero (%zu as without decay)",
              bad, moved, step, same);
  }
  free(p0);
  free(q[0]);
  free(q[1]);
  st_trainer_free(t[0]);
  st_trainer_free(t[1]);
  st_dataset_free(ds);
}

/* --adam_beta2 reaches Adam: Adam's first step is lr sign(g) whatever beta2,
 * so after one step beta2 0.5 and the default 0.99 agree to float rounding;
 * the second step divides by other second moments and most parameters that
 * move part by more than a thousandth of a step.  Outside (0, 1) the trainer
 * refuses it. */
ST_TEST(train_adam_beta2_reaches_adam) {
  st_dataset *ds = NULL;
  st_train_config cfg[2];
  CHECK_OK(one_step_setup(&ds, &cfg[0]));
  if (!ds) return;
  CHECK(cfg[0].adam_beta2 == 0.99);
  cfg[1] = cfg[0];
  const double bad_b2[3] = {0.0, 1.0, NAN};
  for (int i = 0; i < 3; i++) {
    st_trainer *x = NULL;
    cfg[1].adam_beta2 = bad_b2[i];
    CHECK(st_trainer_create(&x, ds, &cfg[1]) == ST_ERR_ARG && !x);
  }
  cfg[1].adam_beta2 = 0.5;
  st_trainer *t[2] = {NULL, NULL};
  float *q[2][2] = {{NULL, NULL}, {NULL, NULL}};
  size_t n = 0;
  for (int k = 0; k < 2; k++) {
    CHECK_OK(st_trainer_create(&t[k], ds, &cfg[k]));
    if (!t[k]) continue;
    for (int s = 0; s < 2; s++) {
      CHECK_OK(st_trainer_step(t[k], NULL));
      params_of(t[k], &q[k][s], &n);
    }
  }
  if (t[0] && t[1]) {
    const double lr1 = st_train_lr(&cfg[0], 0), lr2 = st_train_lr(&cfg[0], 1);
    size_t off1 = 0, apart2 = 0, moved2 = 0;
    for (size_t i = 0; i < n; i++) {
      off1 += !(fabsf(q[0][0][i] - q[1][0][i]) <= 1e-5 * lr1 + 2.4e-7 * fabsf(q[0][0][i]));
      if (q[0][1][i] != q[0][0][i]) {
        moved2++;
        apart2 += fabsf(q[0][1][i] - q[1][1][i]) > 1e-3 * lr2;
      }
    }
    CHECK_MSG(off1 == 0, "%zu of %zu parameters differ after one step with beta2 0.5 and 0.99", off1, n);
    CHECK_MSG(moved2 > 1000 && apart2 > moved2 / 2, "beta2 0.5 against 0.99: %zu of the %zu parameters step 2 moved differ",
              apart2, moved2);
  }
  for (int k = 0; k < 2; k++) {
    free(q[k][0]);
    free(q[k][1]);
    st_trainer_free(t[k]);
  }
  st_dataset_free(ds);
}

/* --medium_hold reaches the step: with the hold at 3/40 of a 40-iteration
 * schedule the medium network steps on iterations 1-3 exactly as without it
 * (same bits), then stays at its iteration-3 bits while the twin's medium and
 * the held run's object field go on moving.  Outside [0, 1] the trainer
 * refuses it. */
ST_TEST(train_medium_hold_holds_the_medium_only) {
  st_dataset *ds = NULL;
  st_train_config cfg[2];
  CHECK_OK(one_step_setup(&ds, &cfg[0]));
  if (!ds) return;
  CHECK(cfg[0].medium_hold == 0 && cfg[0].medium == ST_MEDIUM_6);
  cfg[1] = cfg[0];
  const double bad[3] = {-0.1, 1.5, NAN};
  for (int i = 0; i < 3; i++) {
    st_trainer *x = NULL;
    cfg[1].medium_hold = bad[i];
    CHECK(st_trainer_create(&x, ds, &cfg[1]) == ST_ERR_ARG && !x);
  }
  cfg[1].medium_hold = 2.5 / 40; /* progress 3/40 (iteration 4's step) is the first at or past it */
  enum { STEPS = 5 };
  st_trainer *t[2] = {NULL, NULL};
  float *med[2][STEPS] = {{NULL}}, *obj[2][STEPS] = {{NULL}};
  size_t n_med = 0, n_obj = 0;
  for (int k = 0; k < 2; k++) {
    CHECK_OK(st_trainer_create(&t[k], ds, &cfg[k]));
    if (!t[k]) continue;
    st_field *f = st_trainer_field(t[k]);
    n_med = st_field_param_count(f, 3), n_obj = st_field_param_count(f, 1);
    for (int s = 0; s < STEPS; s++) {
      CHECK_OK(st_trainer_step(t[k], NULL));
      med[k][s] = malloc(n_med * sizeof(float)), obj[k][s] = malloc(n_obj * sizeof(float));
      memcpy(med[k][s], st_field_params(f, 3), n_med * sizeof(float));
      memcpy(obj[k][s], st_field_params(f, 1), n_obj * sizeof(float));
    }
  }
  if (t[0] && t[1]) {
    for (int s = 0; s < STEPS; s++) {
      const int held = s >= 3; /* steps 4, 5 */
      CHECK_MSG(!memcmp(med[1][s], med[0][s], n_med * sizeof(float)) == !held,
                "step %d: the held run's medium %s the free one's", s + 1, held ? "equals" : "differs from");
      if (held) {
        CHECK_MSG(!memcmp(med[1][s], med[1][2], n_med * sizeof(float)), "step %d: the held medium moved", s + 1);
        CHECK_MSG(memcmp(med[0][s], med[0][s - 1], n_med * sizeof(float)), "step %d: the free medium did not move", s + 1);
        CHECK_MSG(memcmp(obj[1][s], obj[1][s - 1], n_obj * sizeof(float)), "step %d: the held run's density MLP did not move",
                  s + 1);
      }
    }
  }
  for (int k = 0; k < 2; k++) {
    for (int s = 0; s < STEPS; s++) free(med[k][s]), free(obj[k][s]);
    st_trainer_free(t[k]);
  }
  st_dataset_free(ds);
}

/* A prior cut-off reaches the backward: with it at 2.5/40 the first three
 * steps are those of the priors on (same bits); the fourth, from a
 * checkpoint of the third, is that of a run with the cut prior weights 0
 * (`off`) and neither that of the priors on nor that of `other` (the wrong
 * prior cut).  Outside [0, 1] the trainer refuses it. */
static void check_prior_cut(const char *name, size_t until_offset, int cut_end) {
  st_dataset *ds = NULL;
  st_train_config on;
  CHECK_OK(one_step_setup(&ds, &on));
  if (!ds) return;
  CHECK(on.prior_until == 0 && on.sample_prior_until == 0 && on.prior_weight > 0 && on.end_prior_weight > 0);
  st_train_config until = on, off = on, other = on;
  double *cut = (double *)((char *)&until + until_offset);
  const double bad[3] = {-0.1, 1.5, NAN};
  for (int i = 0; i < 3; i++) {
    st_trainer *x = NULL;
    *cut = bad[i];
    CHECK(st_trainer_create(&x, ds, &until) == ST_ERR_ARG && !x);
  }
  *cut = 2.5 / 40;
  /* both off, or the per-sample prior alone: `other` is the one not asked for */
  off.prior_weight = 0;
  if (cut_end) off.end_prior_weight = 0, other.prior_weight = 0;
  else other.prior_weight = other.end_prior_weight = 0;
  const char *dir = st_test_tmpdir(name);
  char ck[4200];
  snprintf(ck, sizeof ck, "%s/field.ckpt", dir);
  st_trainer *a = NULL, *c = NULL, *e = NULL, *o = NULL;
  CHECK_OK(st_trainer_create(&a, ds, &until));
  CHECK_OK(st_trainer_create(&c, ds, &on));
  CHECK_OK(st_trainer_create(&e, ds, &off));
  CHECK_OK(st_trainer_create(&o, ds, &other));
  if (a && c && e && o) {
    for (int s = 0; s < 3; s++) {
      CHECK_OK(st_trainer_step(a, NULL));
      CHECK_OK(st_trainer_step(c, NULL));
    }
    float *pa, *pc, *pe, *po;
    size_t na, nc, ne, no;
    params_of(a, &pa, &na);
    params_of(c, &pc, &nc);
    CHECK_MSG(na == nc && !memcmp(pa, pc, na * sizeof(float)), "%s: before the cut the priors were not on", name);
    free(pa), free(pc);
    CHECK_OK(st_trainer_save(a, ck));
    CHECK_OK(st_trainer_resume(e, ck));
    CHECK_OK(st_trainer_resume(o, ck));
    CHECK_OK(st_trainer_step(a, NULL));
    CHECK_OK(st_trainer_step(c, NULL));
    CHECK_OK(st_trainer_step(e, NULL));
    CHECK_OK(st_trainer_step(o, NULL));
    params_of(a, &pa, &na);
    params_of(c, &pc, &nc);
    params_of(e, &pe, &ne);
    params_of(o, &po, &no);
    CHECK_MSG(na == ne && !memcmp(pa, pe, na * sizeof(float)), "%s: past the cut the step is not that of its priors off", name);
    CHECK_MSG(na == nc && memcmp(pa, pc, na * sizeof(float)), "%s: past the cut the step is that of the priors on", name);
    CHECK_MSG(na == no && memcmp(pa, po, na * sizeof(float)), "%s: past the cut the wrong priors are off", name);
    free(pa), free(pc), free(pe), free(po);
  }
  st_trainer_free(a);
  st_trainer_free(c);
  st_trainer_free(e);
  st_trainer_free(o);
  st_dataset_free(ds);
}

ST_TEST(train_prior_until_turns_both_priors_off) {
  check_prior_cut("prior_until", offsetof(st_train_config, prior_until), 1);
}

/* --sample_prior_until: the per-sample prior off, the end prior kept */
ST_TEST(train_sample_prior_until_keeps_the_end_prior) {
  check_prior_cut("sample_prior_until", offsetof(st_train_config, sample_prior_until), 0);
}

/* The priors' loss scale: 0.1 under mse_srgb, 1 under RawNeRF and mse, a set
 * value as given.  Under mse_srgb two steps with the auto scale are bit for
 * bit those of the weights x0.1 at scale 1, and not those of the unscaled
 * weights; under RawNeRF the auto scale changes nothing.  Negative or NaN
 * scales are refused; a resumed run scales by its checkpoint's loss. */
ST_TEST(train_prior_scale_follows_the_loss) {
  st_dataset *ds = NULL;
  st_train_config base;
  CHECK_OK(one_step_setup(&ds, &base));
  if (!ds) return;
  CHECK(base.prior_scale == 0);
  CHECK(st_train_prior_scale(&base, ST_LOSS_MSE_SRGB) == 0.1);
  CHECK(st_train_prior_scale(&base, ST_LOSS_RAWNERF) == 1.0);
  CHECK(st_train_prior_scale(&base, ST_LOSS_MSE) == 1.0);
  st_train_config set = base;
  set.prior_scale = 0.5;
  CHECK(st_train_prior_scale(&set, ST_LOSS_MSE_SRGB) == 0.5 && st_train_prior_scale(&set, ST_LOSS_RAWNERF) == 0.5);
  const double bad[2] = {-0.1, NAN};
  for (int i = 0; i < 2; i++) {
    st_trainer *x = NULL;
    set.prior_scale = bad[i];
    CHECK(st_trainer_create(&x, ds, &set) == ST_ERR_ARG && !x);
  }
  for (int rawnerf = 0; rawnerf < 2; rawnerf++) {
    st_train_config cfg[3] = {base, base, base};
    for (int k = 0; k < 3; k++) cfg[k].loss = rawnerf ? ST_LOSS_RAWNERF : ST_LOSS_MSE_SRGB;
    /* cfg[1]: the auto scale written out; cfg[2]: the weights unscaled */
    const double s = rawnerf ? 1.0 : 0.1;
    cfg[1].prior_weight *= s, cfg[1].end_prior_weight *= s, cfg[1].prior_scale = 1;
    cfg[2].prior_scale = 1;
    float *p[3];
    size_t n[3];
    params_after_steps(ds, cfg, 3, 2, p, n);
    if (p[0] && p[1] && p[2]) {
      CHECK_MSG(same_params(p[0], n[0], p[1], n[1]), "%s: the auto scale is not the weights x%g",
                rawnerf ? "rawnerf" : "mse_srgb", s);
      CHECK_MSG(same_params(p[0], n[0], p[2], n[2]) == rawnerf, "%s: the auto scale %s the unscaled weights",
                rawnerf ? "rawnerf" : "mse_srgb", rawnerf ? "differs from" : "gave the same step as");
    }
    for (int k = 0; k < 3; k++) free(p[k]);
  }
  /* A resumed run takes the checkpoint's loss, and the priors' scale with it:
   * an mse_srgb run resumed by a RawNeRF-configured trainer steps as the
   * mse_srgb run does. */
  st_train_config srgb = base, raw = base;
  srgb.loss = ST_LOSS_MSE_SRGB;
  raw.loss = ST_LOSS_RAWNERF;
  char ck[4200];
  snprintf(ck, sizeof ck, "%s/field.ckpt", st_test_tmpdir("prior_scale"));
  st_trainer *a = NULL, *b = NULL;
  CHECK_OK(st_trainer_create(&a, ds, &srgb));
  CHECK_OK(st_trainer_create(&b, ds, &raw));
  if (a && b) {
    CHECK_OK(st_trainer_step(a, NULL));
    CHECK_OK(st_trainer_save(a, ck));
    CHECK_OK(st_trainer_resume(b, ck));
    CHECK_OK(st_trainer_step(a, NULL));
    CHECK_OK(st_trainer_step(b, NULL));
    float *pa = NULL, *pb = NULL;
    size_t na = 0, nb = 0;
    params_of(a, &pa, &na);
    params_of(b, &pb, &nb);
    CHECK_MSG(na == nb && !memcmp(pa, pb, na * sizeof(float)), "resumed: the priors' scale is not the checkpoint's loss's");
    free(pa), free(pb);
  }
  st_trainer_free(a);
  st_trainer_free(b);
  st_dataset_free(ds);
}

/* The SfM depth loss's auto weight takes the priors' loss scale: 0.003 under
 * mse_srgb, 0.03 under RawNeRF and mse, a set value (0 included) as given.
 * Under mse_srgb two steps at the auto weight are bit for bit those at 0.003
 * and not those at 0.03; under RawNeRF those at 0.03.  A NaN weight is
 * refused; a resumed run weighs by its checkpoint's loss. */
ST_TEST(train_depth_weight_follows_the_loss) {
  st_dataset *ds = NULL;
  st_train_config base;
  CHECK_OK(one_step_setup(&ds, &base));
  if (!ds) return;
  CHECK(base.depth_weight < 0 && st_dataset_num_sfm(ds) > 0);
  CHECK(st_train_depth_weight(&base, ST_LOSS_MSE_SRGB) == 0.03 * 0.1);
  CHECK(st_train_depth_weight(&base, ST_LOSS_RAWNERF) == 0.03);
  CHECK(st_train_depth_weight(&base, ST_LOSS_MSE) == 0.03);
  st_train_config set = base;
  set.depth_weight = 0;
  CHECK(st_train_depth_weight(&set, ST_LOSS_MSE_SRGB) == 0 && st_train_depth_weight(&set, ST_LOSS_RAWNERF) == 0);
  set.depth_weight = 0.05;
  CHECK(st_train_depth_weight(&set, ST_LOSS_MSE_SRGB) == 0.05);
  {
    st_trainer *x = NULL;
    set.depth_weight = NAN;
    CHECK(st_trainer_create(&x, ds, &set) == ST_ERR_ARG && !x);
  }
  for (int rawnerf = 0; rawnerf < 2; rawnerf++) {
    st_train_config cfg[3] = {base, base, base};
    for (int k = 0; k < 3; k++) cfg[k].loss = rawnerf ? ST_LOSS_RAWNERF : ST_LOSS_MSE_SRGB;
    /* cfg[1]: the auto weight written out; cfg[2]: the other loss's */
    cfg[1].depth_weight = rawnerf ? 0.03 : 0.003;
    cfg[2].depth_weight = rawnerf ? 0.003 : 0.03;
    float *p[3];
    size_t n[3];
    params_after_steps(ds, cfg, 3, 2, p, n);
    if (p[0] && p[1] && p[2]) {
      CHECK_MSG(same_params(p[0], n[0], p[1], n[1]), "%s: the auto depth weight is not %g",
                rawnerf ? "rawnerf" : "mse_srgb", cfg[1].depth_weight);
      CHECK_MSG(!same_params(p[0], n[0], p[2], n[2]), "%s: depth weights %g and %g gave one step",
                rawnerf ? "rawnerf" : "mse_srgb", cfg[1].depth_weight, cfg[2].depth_weight);
    }
    for (int k = 0; k < 3; k++) free(p[k]);
  }
  /* an mse_srgb checkpoint resumed by a RawNeRF-configured trainer steps as
   * the mse_srgb run; the priors' scale is pinned so that only the depth
   * weight follows the loss */
  st_train_config srgb = base, raw = base;
  srgb.loss = ST_LOSS_MSE_SRGB;
  raw.loss = ST_LOSS_RAWNERF;
  srgb.prior_scale = raw.prior_scale = 1;
  char ck[4200];
  snprintf(ck, sizeof ck, "%s/field.ckpt", st_test_tmpdir("depth_weight"));
  st_trainer *a = NULL, *b = NULL, *c = NULL;
  st_train_config strong = srgb;
  strong.depth_weight = 0.03;
  CHECK_OK(st_trainer_create(&a, ds, &srgb));
  CHECK_OK(st_trainer_create(&b, ds, &raw));
  CHECK_OK(st_trainer_create(&c, ds, &strong));
  if (a && b && c) {
    CHECK_OK(st_trainer_step(a, NULL));
    CHECK_OK(st_trainer_save(a, ck));
    CHECK_OK(st_trainer_resume(b, ck));
    CHECK_OK(st_trainer_resume(c, ck));
    CHECK_OK(st_trainer_step(a, NULL));
    CHECK_OK(st_trainer_step(b, NULL));
    CHECK_OK(st_trainer_step(c, NULL));
    float *pa = NULL, *pb = NULL, *pc = NULL;
    size_t na = 0, nb = 0, nc = 0;
    params_of(a, &pa, &na);
    params_of(b, &pb, &nb);
    params_of(c, &pc, &nc);
    CHECK_MSG(same_params(pa, na, pb, nb), "resumed: the depth weight is not the checkpoint's loss's");
    CHECK_MSG(!same_params(pa, na, pc, nc), "resumed: 0.03 under mse_srgb stepped as the auto weight");
    free(pa), free(pb), free(pc);
  }
  st_trainer_free(a);
  st_trainer_free(b);
  st_trainer_free(c);
  st_dataset_free(ds);
}

/* The occupancy grid's auto resolution: 128 in water (and for auto, which
 * starts in water), 64 in air, an explicit value as given. */
ST_TEST(train_occupancy_resolution_auto) {
  st_train_config c;
  st_train_config_default(&c);
  CHECK(c.occ_resolution == 0 && c.medium == ST_MEDIUM_AUTO);
  CHECK(st_train_occ_resolution(&c) == 128);
  c.medium = ST_MEDIUM_6;
  CHECK(st_train_occ_resolution(&c) == 128);
  c.medium = ST_MEDIUM_NONE;
  CHECK(st_train_occ_resolution(&c) == 64);
  c.occ_resolution = 32;
  CHECK(st_train_occ_resolution(&c) == 32);
}

/* The grid's auto update interval: every 4 iterations at 64^3 and coarser,
 * every 16 finer; the trainer really updates on it (first at occ_warmup). */
ST_TEST(train_occupancy_update_interval_auto) {
  st_train_config c;
  st_train_config_default(&c);
  CHECK(c.occ_update_every == 0);
  CHECK(st_train_occ_update_every(&c) == 16);
  c.medium = ST_MEDIUM_NONE;
  CHECK(st_train_occ_update_every(&c) == 4);
  c.occ_resolution = 128;
  CHECK(st_train_occ_update_every(&c) == 16);
  c.occ_update_every = 7;
  CHECK(st_train_occ_update_every(&c) == 7);
  omp_set_num_threads(2);
  st_dataset *ds = NULL;
  CHECK_OK(load_scene(&ds, 0));
  if (!ds) return;
  const int res[2] = {32, 96}, want[2] = {2, 1};
  for (int k = 0; k < 2; k++) {
    st_train_config tc;
    small_config(&tc, 100);
    tc.stop_at_iteration = 9;
    tc.occ_resolution = res[k];
    tc.occ_warmup = 4;
    tc.occ_update_every = 0;
    st_trainer *t = NULL;
    CHECK_OK(st_trainer_create(&t, ds, &tc));
    if (!t) break;
    st_train_stats st;
    CHECK_OK(st_trainer_run(t, NULL, NULL, &st));
    CHECK(st_trainer_iteration(t) == 9);
    /* updates at 4 and 8 (every 4), at 4 alone (every 16) */
    CHECK(st_occ_update_count(st_trainer_occupancy(t)) == want[k]);
    st_trainer_free(t);
  }
  st_dataset_free(ds);
}

/* Dark, murky water (the default scene's: B_inf 0.05 0.18 0.30, beta up to
 * 0.4 / m), so that its pixels' median is mostly the water's colour. */
static const char *dark_scene(void) {
  static char dir[4096];
  if (dir[0]) return dir;
  snprintf(dir, sizeof dir, "%s/ws", st_test_tmpdir("dark_scene"));
  int rc = st_test_system("%s simulate --output_path %s --num_images 6 --width 64 --height 48 --B_inf 0.01,0.03,0.04 "
                          "--beta_D 1,1,1 --beta_B 1,1,1 --quiet 1",
                          st_test_cli(), dir);
  CHECK_MSG(rc == 0, "seathru simulate failed (%d)", rc);
  return dir;
}

/* B_inf starts at twice the per-channel median of the training pixels,
 * capped at 0.2 (the trainer draws 65,536 of them; the exact median over
 * every pixel here is within sampling error of it): the default scene hits
 * the cap, the dark one does not.  An explicit medium_cmed_init wins. */
ST_TEST(train_medium_colour_starts_at_pixel_median) {
  for (int sc = 0; sc < 2; sc++) {
    st_dataset *ds = NULL;
    CHECK_OK(st_test_load_sim(&ds, sc ? dark_scene() : scene(), 0));
    if (!ds) return;
    size_t total = 0, nt = st_dataset_num_train(ds);
    float *all[3] = {NULL, NULL, NULL};
    for (size_t i = 0; i < nt; i++) {
      float *px = NULL;
      int w = 0, h = 0;
      CHECK_OK(st_dataset_image_pixels(ds, st_dataset_train_image(ds, i), &px, &w, &h));
      if (!px) break;
      size_t n = (size_t)w * h;
      for (int c = 0; c < 3; c++) {
        all[c] = realloc(all[c], sizeof(float) * (total + n));
        memcpy(all[c] + total, px + (size_t)c * n, sizeof(float) * n);
      }
      total += n;
      free(px);
    }
    double want[3], below_cap = 0;
    for (int c = 0; c < 3; c++) {
      qsort(all[c], total, sizeof(float), cmp_f);
      want[c] = fmin(all[c][(total - 1) / 2] + all[c][total / 2], 0.2); /* 2 x median */
      below_cap = fmax(below_cap, 0.2 - want[c]);
      free(all[c]);
    }
    printf("  %s scene: twice the pixels' median, capped at 0.2: %.4f %.4f %.4f\n", sc ? "dark" : "default", want[0],
           want[1], want[2]);
    if (sc == 0)
      CHECK(below_cap == 0);
    else
      CHECK(below_cap > 0.05); /* else the test could not tell the start from the old 0.2 */
    enum { NR = 8 };
    float dx[NR], dy[NR], dz[NR], med[ST_MED_NCH * NR];
    for (int k = 0; k < NR; k++) {
      double a = 0.7 * k;
      dx[k] = (float)(0.6 * cos(a)), dy[k] = (float)(0.6 * sin(a)), dz[k] = 0.8f;
    }
    for (int pass = 0; pass < 2; pass++) {
      st_train_config tc;
      small_config(&tc, 10);
      if (pass == 1) tc.field.medium_cmed_init = 0.3f;
      st_trainer *t = NULL;
      CHECK_OK(st_trainer_create(&t, ds, &tc));
      if (!t) break;
      st_field_ws *ws = NULL;
      CHECK_OK(st_field_ws_create(&ws, st_trainer_field(t), 16, NR));
      CHECK_OK(st_medium_forward(st_trainer_field(t), ws, NR, NULL, NULL, NULL, dx, dy, dz, med));
      for (int k = 0; k < NR; k++)
        for (int c = 0; c < 3; c++)
          CHECK_CLOSE(med[(ST_MED_CMED_R + c) * NR + k], pass ? 0.3 : want[c], 0.05, 0.003);
      st_field_ws_free(ws);
      st_trainer_free(t);
    }
    st_dataset_free(ds);
  }
}

ST_TEST(train_lr_schedule_and_medium_rule) {
  st_train_config c;
  st_train_config_default(&c);
  /* the default decays to 1e-3 (docs/training.md, session 15); the
   * schedule's shape is checked on 1e-2 -> 1e-4 */
  CHECK(c.lr_init == 1e-2 && c.lr_final == 1e-3);
  c.lr_final = 1e-4;
  c.max_iterations = 10000;
  c.lr_warmup = 512;
  CHECK_CLOSE(st_train_lr(&c, 0), 1e-4, 1e-9, 0);
  CHECK_CLOSE(st_train_lr(&c, 512), exp(log(1e-2) * (1 - 0.0512) + log(1e-4) * 0.0512), 1e-9, 0);
  CHECK_CLOSE(st_train_lr(&c, 5000), 1e-3, 1e-9, 0);
  CHECK_CLOSE(st_train_lr(&c, 10000), 1e-4, 1e-9, 0);
  /* the warm-up rises (until the flat top of the sine meets the decay) */
  for (int64_t s = 1; s < 256; s++) CHECK(st_train_lr(&c, s) > st_train_lr(&c, s - 1));
  c.max_iterations = 800; /* short run: warm-up capped at 100 steps */
  CHECK_CLOSE(st_train_lr(&c, 100), exp(log(1e-2) * (1 - 0.125) + log(1e-4) * 0.125), 1e-9, 0);
  c.max_iterations = 10000;
  for (int64_t s = 513; s <= 10000; s += 97) CHECK(st_train_lr(&c, s) < st_train_lr(&c, s - 1));
  /* progress from the wall clock: half-way in time is half-way in the decay */
  CHECK_CLOSE(st_train_lr_progress(&c, 2000, 0.5), 1e-3, 1e-9, 0);
  CHECK_CLOSE(st_train_lr_progress(&c, 2000, 1.5), 1e-4, 1e-9, 0);
  /* a time budget ends the warm-up at 1/8 of it, whatever the step count */
  c.max_iterations = 20000;
  c.lr_warmup = 100;
  double base = exp(log(1e-2) * (1 - 0.0625) + log(1e-4) * 0.0625);
  CHECK_CLOSE(st_train_lr_progress(&c, 10, 0.0625), base * (0.01 + 0.99 * sin(0.25 * M_PI)), 1e-9, 0);
  CHECK_CLOSE(st_train_lr_progress(&c, 17, 0.125), exp(log(1e-2) * 0.875 + log(1e-4) * 0.125), 1e-9, 0);
  CHECK_CLOSE(st_train_lr_progress(&c, 17, 1.0), 1e-4, 1e-9, 0);
  c.max_iterations = 10000;
  c.lr_warmup = 512;
  st_medium_summary m;
  memset(&m, 0, sizeof m);
  CHECK(st_medium_choose(&m) == ST_MEDIUM_NONE);
  double bd[3] = {1.3, 1.2, 0.9}, bb[3] = {0.95, 0.85, 0.7}, bi[3] = {0.05, 0.18, 0.3};
  memcpy(m.beta_D, bd, sizeof bd), memcpy(m.beta_B, bb, sizeof bb);
  /* attenuation without backscatter light: air (what the fit does there) */
  for (int k = 0; k < 3; k++) m.B_inf[k] = 2e-5;
  CHECK(st_medium_choose(&m) == ST_MEDIUM_NONE);
  m.B_inf[2] = 0.006;
  CHECK(st_medium_choose(&m) == ST_MEDIUM_6);
  memcpy(m.B_inf, bi, sizeof bi);
  CHECK(st_medium_choose(&m) == ST_MEDIUM_6);
  memcpy(m.beta_B, bd, sizeof bd);
  CHECK(st_medium_choose(&m) == ST_MEDIUM_3);
  for (int k = 0; k < 3; k++) m.beta_D[k] = m.beta_B[k] = 1.2;
  CHECK(st_medium_choose(&m) == ST_MEDIUM_1);
  /* the isotropic half: B_inf's rms over the directions below max_spread of its mean, every channel */
  m.kind = ST_MEDIUM_6;
  for (int k = 0; k < 3; k++) m.B_inf_std[k] = 0.1 * m.B_inf[k];
  CHECK(st_medium_choose_isotropic(&m, 0.15) && !st_medium_choose_isotropic(&m, 0.1) &&
        !st_medium_choose_isotropic(&m, 0));
  m.B_inf_std[2] = 0.35 * m.B_inf[2];
  CHECK(!st_medium_choose_isotropic(&m, 0.15));
  m.kind = ST_MEDIUM_NONE;
  for (int k = 0; k < 3; k++) m.B_inf_std[k] = 0;
  CHECK(!st_medium_choose_isotropic(&m, 0.15));
  CHECK(st_medium_kind_from_name("auto") == ST_MEDIUM_AUTO && st_medium_kind_from_name("3") == 3 &&
        st_medium_kind_from_name("x") == -2);
}

ST_TEST(medium_json_round_trip_units) {
  const char *dir = st_test_tmpdir("medium_json");
  char p[8400];
  snprintf(p, sizeof p, "%s/medium.json", dir);
  st_medium_summary s;
  memset(&s, 0, sizeof s);
  s.kind = 6;
  for (int k = 0; k < 3; k++) s.beta_D[k] = 1 + k, s.beta_B[k] = 0.5 + k, s.B_inf[k] = 0.1 * (k + 1);
  CHECK_OK(st_medium_json_write(p, &s, 0.25));
  double med[ST_MED_NCH];
  int kind;
  CHECK_OK(st_medium_json_read(p, med, &kind));
  CHECK(kind == 6);
  for (int k = 0; k < 3; k++) {
    CHECK_NEAR(med[ST_MED_ATTN_R + k], 0.25 * (1 + k), 1e-15);
    CHECK_NEAR(med[ST_MED_BS_R + k], 0.25 * (0.5 + k), 1e-15);
    CHECK_NEAR(med[ST_MED_CMED_R + k], 0.1 * (k + 1), 1e-15);
  }
  /* the simulator's gt/medium.json layout reads too */
  CHECK_OK(st_medium_json_read(strcat(strcpy(p, scene()), "/gt/medium.json"), med, NULL));
  CHECK_NEAR(med[ST_MED_ATTN_R], 0.4, 1e-12);
}

/* A field small and coarse enough to train in seconds (the CLI tests). */
#define TINY_TRAIN "--batch_rays 256 --dt_min 0.05 --occupancy_resolution 16 --hash_table_log2 14 --num_threads 2 --quiet 1"

/* 12 tiny iterations of `seathru train` on the test scene (true cameras,
 * linear images, its test split) into DIR/m with the extra options; the
 * command's exit status. */
static int train_tiny_cli(const char *dir, const char *extra) {
  const char *w = scene();
  return st_test_system("%s train --workspace_path %s --input_path %s/sparse_gt/0 --linear_image_path %s/linear "
                        "--test_image_list_path %s/test_images.txt --output_path %s/m %s --max_iterations 12 "
                        TINY_TRAIN " >/dev/null",
                        st_test_cli(), w, w, w, w, dir, extra);
}

/* DIR/list.txt naming the one view img_002.png; its path in p[n]. */
static void one_view_list(const char *dir, char *p, size_t n) {
  snprintf(p, n, "%s/list.txt", dir);
  FILE *f = fopen(p, "w");
  CHECK(f != NULL);
  if (f) fprintf(f, "img_002.png\n"), fclose(f);
}

/* The CLI end to end (tiny run) and its refusals. */
ST_TEST(train_cli_outputs_and_bad_input) {
  const char *w = scene();
  const char *dir = st_test_tmpdir("cli");
  const char *cli = st_test_cli();
  const char *small = "--max_iterations 12 " TINY_TRAIN;
  int rc = train_tiny_cli(dir, "--medium 3");
  CHECK(rc == 0);
  const char *outs[] = {"field.ckpt", "medium.json", "normalization.json", "train_log.csv", "sparse/cameras.bin",
                        "sparse/images.bin"};
  char p[8400];
  for (size_t i = 0; i < sizeof outs / sizeof outs[0]; i++) {
    snprintf(p, sizeof p, "%s/m/%s", dir, outs[i]);
    CHECK_MSG(st_path_exists(p), "missing %s", p);
  }
  snprintf(p, sizeof p, "%s/m/medium.json", dir);
  double med[ST_MED_NCH];
  int kind = -1;
  CHECK_OK(st_medium_json_read(p, med, &kind));
  CHECK(kind == 3);
  for (int k = 0; k < 3; k++) CHECK_NEAR(med[ST_MED_ATTN_R + k], med[ST_MED_BS_R + k], 1e-6 * med[ST_MED_BS_R + k]);
  /* render one view, under other water too */
  one_view_list(dir, p, sizeof p);
  rc = st_test_system("%s render --model_path %s/m --output_path %s/r --image_list_path %s --medium_path %s/gt/medium.json "
                      "--num_threads 2 --quiet 1 >/dev/null",
                      cli, dir, dir, p, w);
  CHECK(rc == 0);
  const char *sfx[] = {"medium.exr", "clean.exr", "backscatter.exr", "direct.exr", "depth.exr", "medium.png", "clean.png"};
  for (size_t i = 0; i < 7; i++) {
    snprintf(p, sizeof p, "%s/r/img_002.%s", dir, sfx[i]);
    CHECK_MSG(st_path_exists(p), "missing %s", p);
  }
  snprintf(p, sizeof p, "%s/r/img_002.depth.exr", dir);
  st_image_info info;
  CHECK_OK(st_image_probe(p, &info));
  CHECK(info.channels == 1 && info.width == 96 && info.height == 72);
  rc = st_test_system("%s eval --model_path %s/m --workspace_path %s --test_image_list_path %s/test_images.txt --quiet 1 "
                      "--num_threads 2 >/dev/null",
                      cli, dir, w, w);
  CHECK(rc == 0);
  snprintf(p, sizeof p, "%s/m/eval.json", dir);
  st_json_doc *doc = NULL;
  CHECK_OK(st_json_read_file(&doc, p));
  if (doc) {
    double v = st_json_number(st_json_get(st_json_root(doc), "psnr"), NAN);
    CHECK(v > 10 && v < 60);
    CHECK(st_json_get(st_json_root(doc), "clean_psnr") && st_json_get(st_json_root(doc), "depth_absrel"));
    st_json_doc_free(doc);
  }

  /* bad input: non-zero exit, a message, and no model directory */
  char bad[4200];
  snprintf(bad, sizeof bad, "%s/bad", dir);
  CHECK(st_test_system("mkdir -p %s && cp -r %s %s/ws && rm %s/ws/images/img_003.png", bad, w, bad, bad) == 0);
  rc = st_test_system("%s train --workspace_path %s/ws --input_path %s/ws/sparse_gt/0 --output_path %s/m1 %s 2>%s/e1",
                      cli, bad, bad, bad, small, bad);
  snprintf(p, sizeof p, "%s/m1", bad);
  CHECK(rc != 0 && !st_path_exists(p));
  CHECK(st_test_system("grep -q img_003.png %s/e1", bad) == 0);
  /* wrong size */
  st_image img;
  CHECK_OK(st_image_alloc(&img, 50, 40, 3));
  snprintf(p, sizeof p, "%s/ws/images/img_003.png", bad);
  CHECK_OK(st_image_write_png8(p, &img));
  st_image_free(&img);
  rc = st_test_system("%s train --workspace_path %s/ws --input_path %s/ws/sparse_gt/0 --output_path %s/m2 %s 2>%s/e2",
                      cli, bad, bad, bad, small, bad);
  snprintf(p, sizeof p, "%s/m2", bad);
  CHECK(rc != 0 && !st_path_exists(p));
  CHECK(st_test_system("grep -q 'img_003.png.*50x40' %s/e2", bad) == 0);
  /* NaN pose */
  CHECK(st_test_system("cp %s/images/img_003.png %s/ws/images/ && sed -i '0,/^1 /s/^1 [^ ]*/1 nan/' "
                       "%s/ws/sparse_gt/0/images.txt",
                       w, bad, bad) == 0);
  rc = st_test_system("%s train --workspace_path %s/ws --input_path %s/ws/sparse_gt/0 --output_path %s/m3 %s 2>%s/e3",
                      cli, bad, bad, bad, small, bad);
  snprintf(p, sizeof p, "%s/m3", bad);
  CHECK(rc != 0 && !st_path_exists(p));
  CHECK(st_test_system("grep -q images.txt %s/e3", bad) == 0);
  /* divergence (absurd learning rate): stops with a message, writes nothing */
  rc = st_test_system("%s train --workspace_path %s --input_path %s/sparse_gt/0 --output_path %s/m5 %s --lr_init 1e30 "
                      "--lr_final 1e30 2>%s/e5",
                      cli, w, w, bad, small, bad);
  snprintf(p, sizeof p, "%s/m5", bad);
  CHECK(rc == 1 && !st_path_exists(p));
  CHECK(st_test_system("grep -q 'training stopped at iteration' %s/e5", bad) == 0);
  /* bad option */
  rc = st_test_system("%s train --workspace_path %s --output_path %s/m4 --medium 2 2>/dev/null", cli, w, bad);
  CHECK(rc == 2);
}

/* `train --medium_path`: the water is held at the given coefficients (COLMAP
 * units, the frame of the model: here sparse_gt's metres; the start line on
 * stderr says so), so M/medium.json
 * and every later render carry exactly them, while the object field trains;
 * a kind other than 6 or a missing file is refused before anything is
 * written. */
ST_TEST(train_cli_fixed_medium) {
  const char *w = scene();
  const char *dir = st_test_tmpdir("fixed_medium");
  const char *cli = st_test_cli();
  const char *small = "--max_iterations 20 " TINY_TRAIN;
  char p[8400], gt[8400];
  snprintf(gt, sizeof gt, "%s/gt/medium.json", w);
  int rc = st_test_system("%s train --workspace_path %s --input_path %s/sparse_gt/0 --linear_image_path %s/linear "
                          "--output_path %s/m --medium_path %s --log_every 4 %s --quiet 0 >/dev/null 2>%s/e0",
                          cli, w, w, w, dir, gt, small, dir);
  CHECK(rc == 0);
  /* the start line names the held water, in the model's units */
  CHECK(st_test_system("grep -q 'medium held at beta_D 0.4 0.2 0.12, beta_B 0.3 0.16 0.1, B_inf 0.05 0.18 0.3' "
                       "%s/e0", dir) == 0);
  /* and the SfM depth loss its keypoints (sparse_gt has tracks) */
  CHECK(st_test_system("grep -q 'SfM depth loss on [1-9][0-9]* keypoints of the training views' %s/e0", dir) == 0);
  double want[ST_MED_NCH], got[ST_MED_NCH];
  int kind = -1;
  CHECK_OK(st_medium_json_read(gt, want, NULL));
  snprintf(p, sizeof p, "%s/m/medium.json", dir);
  CHECK_OK(st_medium_json_read(p, got, &kind));
  CHECK(kind == 6);
  for (int c = 0; c < ST_MED_NCH; c++) CHECK_NEAR(got[c], want[c], 1e-6 * want[c]);
  /* the object field did train: the log's loss fell */
  snprintf(p, sizeof p, "%s/m/train_log.csv", dir);
  FILE *f = fopen(p, "r");
  CHECK(f != NULL);
  double first = NAN, last = NAN;
  char line[512];
  while (f && fgets(line, sizeof line, f)) {
    long it;
    double ts, loss;
    if (sscanf(line, "%ld,%lf,%lf", &it, &ts, &loss) == 3) {
      if (isnan(first)) first = loss;
      last = loss;
    }
  }
  if (f) fclose(f);
  CHECK(isfinite(first) && isfinite(last) && last < first);
  rc = st_test_system("%s train --workspace_path %s --output_path %s/m2 --medium_path %s --medium 3 %s 2>/dev/null",
                      cli, w, dir, gt, small);
  snprintf(p, sizeof p, "%s/m2", dir);
  CHECK(rc == 2 && !st_path_exists(p));
  rc = st_test_system("%s train --workspace_path %s --output_path %s/m3 --medium_path %s/none.json %s 2>%s/e3", cli, w,
                      dir, dir, small, dir);
  snprintf(p, sizeof p, "%s/m3", dir);
  CHECK(rc != 0 && !st_path_exists(p));
  CHECK(st_test_system("grep -q 'none.json' %s/e3", dir) == 0);
}

/* train --medium_origin 1 end to end: the checkpoint's medium sees the
 * origin, and render and eval run on it (their rays carry origins); a
 * value other than 0/1 is refused before anything is written. */
ST_TEST(train_cli_medium_origin) {
  const char *w = scene();
  const char *dir = st_test_tmpdir("medium_origin");
  const char *cli = st_test_cli();
  const char *small = "--max_iterations 12 " TINY_TRAIN;
  int rc = train_tiny_cli(dir, "--medium 6 --medium_origin 1");
  CHECK(rc == 0);
  char p[8400];
  snprintf(p, sizeof p, "%s/m/field.ckpt", dir);
  st_field *f = NULL;
  CHECK_OK(st_field_load(&f, p, NULL, NULL));
  if (f) {
    const st_field_config *fc = st_field_get_config(f);
    CHECK(fc->medium_origin == 1 && fc->medium_origin_scale > 0);
    st_field_free(f);
  }
  one_view_list(dir, p, sizeof p);
  rc = st_test_system("%s render --model_path %s/m --output_path %s/r --image_list_path %s --num_threads 2 --quiet 1 "
                      ">/dev/null",
                      cli, dir, dir, p);
  CHECK(rc == 0);
  snprintf(p, sizeof p, "%s/r/img_002.medium.exr", dir);
  CHECK_MSG(st_path_exists(p), "missing %s", p);
  rc = st_test_system("%s eval --model_path %s/m --workspace_path %s --test_image_list_path %s/test_images.txt "
                      "--quiet 1 --num_threads 2 >/dev/null",
                      cli, dir, w, w);
  CHECK(rc == 0);
  rc = st_test_system("%s train --workspace_path %s --output_path %s/m2 --medium_origin 2 %s 2>/dev/null", cli, w, dir,
                      small);
  snprintf(p, sizeof p, "%s/m2", dir);
  CHECK(rc == 2 && !st_path_exists(p));
}

/* train_log.csv carries the pre-pass sample count (the roofline's other
 * half); a run resumed on a log written before that column rewrites the old
 * rows under the new header instead of appending rows one field too long. */
ST_TEST(cli_log_prepass_and_resumed_old_log) {
  const char *dir = st_test_tmpdir("cli_log");
  char ws[4200], m[4200], log[4300], cmd[24000];
  snprintf(ws, sizeof ws, "%s/ws", dir);
  snprintf(m, sizeof m, "%s/model", dir);
  snprintf(log, sizeof log, "%s/train_log.csv", m);
  CHECK_OK(st_test_system("%s simulate --output_path %s --num_images 4 --width 64 --height 48 --quiet 1", st_test_cli(),
                          ws));
  snprintf(cmd, sizeof cmd,
           "%s train --workspace_path %s --input_path %s/sparse_gt/0 --linear_image_path %s/linear --output_path %s "
           "--batch_rays 256 --hash_table_log2 12 --occupancy_resolution 16 --num_threads 1 --quiet 1 --log_every 4 "
           "--max_iterations 16",
           st_test_cli(), ws, ws, ws, m);
  CHECK_OK(st_test_system("%s --stop_at_iteration 8 > %s/o1.txt 2>&1", cmd, dir));
  uint8_t *b = NULL;
  size_t n = 0;
  CHECK_OK(st_read_file(log, &b, &n));
  if (!b) return;
  /* iteration,...,medium,prepass_samples: the pre-pass sees every marched
   * sample, the full field only the kept ones */
  static const char hdr[] = "iteration,time_s,loss,psnr,lr,rays,samples,occupancy,medium,prepass_samples\n";
  CHECK(strncmp((char *)b, hdr, strlen(hdr)) == 0);
  long it, rays, samples, pre;
  char medium[16];
  const char *row = strchr((char *)b, '\n') + 1;
  CHECK(sscanf(row, "%ld,%*f,%*f,%*f,%*f,%ld,%ld,%*f,%15[^,],%ld", &it, &rays, &samples, medium, &pre) == 5);
  CHECK_MSG(it == 4 && samples > 0 && pre >= samples, "it %ld samples %ld prepass %ld", it, samples, pre);
  /* the same log as an older seathru wrote it: no last column */
  FILE *fp = fopen(log, "w");
  fprintf(fp, "iteration,time_s,loss,psnr,lr,rays,samples,occupancy,medium\n");
  for (const char *p = row; *p;) {
    const char *e = strchr(p, '\n'), *c = e;
    while (c > p && *c != ',') c--;
    fprintf(fp, "%.*s\n", (int)(c - p), p);
    p = e + 1;
  }
  fclose(fp);
  free(b);
  CHECK_OK(st_test_system("%s --resume 1 > %s/o2.txt 2>&1", cmd, dir));
  CHECK_OK(st_read_file(log, &b, &n));
  if (!b) return;
  CHECK(strncmp((char *)b, hdr, strlen(hdr)) == 0);
  int rows = 0, old_rows = 0;
  for (const char *p = strchr((char *)b, '\n') + 1; *p; rows++) {
    const char *e = strchr(p, '\n');
    int commas = 0;
    for (const char *q = p; q < e; q++) commas += *q == ',';
    CHECK_MSG(commas == 9, "row %d has %d fields", rows, commas + 1);
    old_rows += e[-1] == ',';
    p = e + 1;
  }
  CHECK_MSG(rows == 4 && old_rows == 2, "%d rows, %d from the old log", rows, old_rows);
  free(b);
}
