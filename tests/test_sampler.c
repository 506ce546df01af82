/* Occupancy grid and ray marcher (field/st_sampler.h): intervals against
 * analytic ray/box intersections, open water, rays to infinity, determinism,
 * early termination and the update rule on closed-form densities. */
#include <math.h>
#include <omp.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "core/st_error.h"
#include "field/st_sampler.h"
#include "tests/st_test.h"

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Grid whose occupied cells are the index box [lo, hi) on each axis. */
static st_occupancy *box_grid(int res, const int lo[3], const int hi[3]) {
  st_occupancy *o = NULL;
  if (st_occ_create(&o, res)) return NULL;
  float *d = st_occ_density(o);
  for (int z = 0; z < res; z++)
    for (int y = 0; y < res; y++)
      for (int x = 0; x < res; x++) {
        int in = x >= lo[0] && x < hi[0] && y >= lo[1] && y < hi[1] && z >= lo[2] && z < hi[2];
        d[((size_t)z * res + y) * res + x] = in ? 1.0f : 0.0f;
      }
  st_occ_rebuild_bits(o, 1e-4f);
  return o;
}

/* Normalised-frame extent of inner-box cell indices [lo, hi). */
static void cell_box(int res, const int lo[3], const int hi[3], double bmin[3], double bmax[3]) {
  for (int k = 0; k < 3; k++) {
    bmin[k] = 4.0 * lo[k] / res - 2.0;
    bmax[k] = 4.0 * hi[k] / res - 2.0;
  }
}

static int ray_box(const double o[3], const double d[3], const double bmin[3], const double bmax[3], double *tin,
                   double *tout) {
  double a = -INFINITY, b = INFINITY;
  for (int k = 0; k < 3; k++) {
    if (d[k] == 0) {
      if (o[k] < bmin[k] || o[k] > bmax[k]) return 0;
      continue;
    }
    double t1 = (bmin[k] - o[k]) / d[k], t2 = (bmax[k] - o[k]) / d[k];
    if (t1 > t2) {
      double tt = t1;
      t1 = t2, t2 = tt;
    }
    a = fmax(a, t1), b = fmin(b, t2);
  }
  if (a < 0) a = 0;
  *tin = a, *tout = b;
  return b > a;
}

typedef struct {
  size_t n;
  float *ox, *oy, *oz, *dx, *dy, *dz, *nr, *fr;
} rays_t;

static void rays_alloc(rays_t *r, size_t n) {
  r->n = n;
  float **p[8] = {&r->ox, &r->oy, &r->oz, &r->dx, &r->dy, &r->dz, &r->nr, &r->fr};
  for (int i = 0; i < 8; i++) *p[i] = calloc(n, sizeof(float));
}
static void rays_free(rays_t *r) {
  float *p[8] = {r->ox, r->oy, r->oz, r->dx, r->dy, r->dz, r->nr, r->fr};
  for (int i = 0; i < 8; i++) free(p[i]);
}
/* Origins uniform in [-ext, ext]^3, directions uniform on the sphere. */
static void rays_random(rays_t *r, st_rng *g, float ext, float far) {
  for (size_t i = 0; i < r->n; i++) {
    r->ox[i] = (2.f * st_rng_f32(g) - 1.f) * ext;
    r->oy[i] = (2.f * st_rng_f32(g) - 1.f) * ext;
    r->oz[i] = (2.f * st_rng_f32(g) - 1.f) * ext;
    double x, y, z, n2;
    do {
      x = 2 * st_rng_f64(g) - 1, y = 2 * st_rng_f64(g) - 1, z = 2 * st_rng_f64(g) - 1;
      n2 = x * x + y * y + z * z;
    } while (n2 > 1 || n2 < 1e-4);
    double s = 1.0 / sqrt(n2);
    r->dx[i] = (float)(x * s), r->dy[i] = (float)(y * s), r->dz[i] = (float)(z * s);
    r->nr[i] = 0.f;
    r->fr[i] = far;
  }
}
static int march(const st_occupancy *o, const st_march_config *c, const rays_t *r, uint64_t seed, st_samples *s) {
  st_rng g;
  st_rng_seed(&g, seed, 7);
  return st_march_rays(o, c, r->n, r->ox, r->oy, r->oz, r->dx, r->dy, r->dz, r->nr, r->fr, &g, s);
}

/* Summed interval length of ray i; counts in *bad the points inside its
 * intervals (7 a interval) that fall in empty cells. */
static double sampled_length(const st_occupancy *o, const rays_t *r, size_t i, const st_samples *s, size_t *bad) {
  double len = 0;
  for (int64_t j = s->ray_start[i]; j < s->ray_start[i + 1]; j++) {
    double t0 = s->t0[j], t1 = s->t1[j];
    len += t1 - t0;
    for (int q = 1; q < 8; q++) {
      double tq = t0 + (t1 - t0) * q / 8.0, gg[3];
      st_occ_contract(r->ox[i] + tq * r->dx[i], r->oy[i] + tq * r->dy[i], r->oz[i] + tq * r->dz[i], gg);
      if (!st_occ_is_occupied(o, (float)gg[0], (float)gg[1], (float)gg[2])) (*bad)++;
    }
  }
  return len;
}

/* Every interval of a ray against the analytic intersection with a box of
 * occupied cells: inside it, contiguous, covering it. */
ST_TEST(march_box_matches_analytic_intersection) {
  const int res = 64, lo[3] = {20, 25, 28}, hi[3] = {41, 37, 44};
  st_occupancy *o = box_grid(res, lo, hi);
  CHECK(o != NULL);
  if (!o) return;
  size_t nocc = (size_t)(hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2]);
  CHECK_NEAR(st_occ_fraction(o), (double)nocc / (double)st_occ_num_cells(o), 1e-12);
  double bmin[3], bmax[3];
  cell_box(res, lo, hi, bmin, bmax);
  st_march_config c;
  st_march_config_default(&c);
  c.max_samples_per_ray = 100000;
  rays_t r;
  rays_alloc(&r, 2000);
  st_rng g;
  st_rng_seed(&g, 42, 1);
  rays_random(&r, &g, 0.95f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 3, &s));
  CHECK(s.nrays == r.n);
  size_t hits = 0, bad_inside = 0, bad_cover = 0, bad_contig = 0, bad_mid = 0, bad_index = 0, bad_step = 0;
  double max_cover_err = 0;
  for (size_t i = 0; i < r.n; i++) {
    double ro[3] = {r.ox[i], r.oy[i], r.oz[i]}, rd[3] = {r.dx[i], r.dy[i], r.dz[i]};
    double tin = 0, tout = 0;
    int hit = ray_box(ro, rd, bmin, bmax, &tin, &tout);
    int64_t a = s.ray_start[i], b = s.ray_start[i + 1];
    if (!hit) {
      if (b != a) bad_cover++;
      continue;
    }
    hits++;
    double len = 0;
    for (int64_t j = a; j < b; j++) {
      if (s.ray_index[j] != i) bad_index++;
      if (s.t0[j] < tin - 1e-5 || s.t1[j] > tout + 1e-5 || !(s.t1[j] > s.t0[j])) bad_inside++;
      if (j > a && s.t0[j] != s.t1[j - 1]) bad_contig++;
      /* a step is at most max(dt, one cell) long */
      if (s.t1[j] - s.t0[j] > 4.0 / res + 1e-6) bad_step++;
      if (!st_occ_is_occupied(o, s.gx[j], s.gy[j], s.gz[j])) bad_mid++;
      len += (double)s.t1[j] - (double)s.t0[j];
    }
    double err = fabs(len - (tout - tin));
    if (err > max_cover_err) max_cover_err = err;
    if (err > 1e-5) bad_cover++;
  }
  printf("  box: %zu of %zu rays hit, %zu samples, max coverage error %.3g\n", hits, r.n, s.nsamples,
         max_cover_err);
  CHECK(hits > 500);
  CHECK(bad_inside == 0);
  CHECK(bad_cover == 0);
  CHECK(bad_contig == 0);
  CHECK(bad_mid == 0);
  CHECK(bad_index == 0);
  CHECK(bad_step == 0);
  /* step count: the box is crossed in steps of about dt_min (cone rule is
   * below dt_min for t < 0.87) */
  CHECK(s.nsamples > 0);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* Two boxes with a gap: disjoint runs, nothing in the gap; a finite far
 * cuts the last interval. */
ST_TEST(march_two_boxes_gap_and_far) {
  const int res = 32;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  float *d = st_occ_density(o);
  memset(d, 0, st_occ_num_cells(o) * sizeof *d);
  /* x cells 10..12 and 18..20 (normalised [-0.75,-0.375) and [0.25,0.625)), y,z cells 14..17 */
  for (int z = 14; z < 18; z++)
    for (int y = 14; y < 18; y++)
      for (int x = 0; x < res; x++)
        if ((x >= 10 && x < 13) || (x >= 18 && x < 21)) d[((size_t)z * res + y) * res + x] = 5.f;
  st_occ_rebuild_bits(o, 0.01f);
  st_march_config c;
  st_march_config_default(&c);
  c.jitter = 0;
  float ox = -1.5f, oy = 0.1f, oz = -0.2f, dx = 1.f, dy = 0.f, dz = 0.f, nr = 0.f, fr = 2.0f;
  st_rng g;
  st_rng_seed(&g, 1, 1);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(st_march_rays(o, &c, 1, &ox, &oy, &oz, &dx, &dy, &dz, &nr, &fr, &g, &s));
  /* box 1: t in [0.75, 1.125], box 2: t in [1.75, 2.125] cut at far = 2 */
  double len1 = 0, len2 = 0;
  int ngap = 0;
  for (size_t j = 0; j < s.nsamples; j++) {
    double t0 = s.t0[j], t1 = s.t1[j];
    if (t1 <= 1.125 + 1e-5 && t0 >= 0.75 - 1e-5) len1 += t1 - t0;
    else if (t0 >= 1.75 - 1e-5 && t1 <= 2.0 + 1e-6) len2 += t1 - t0;
    else ngap++;
  }
  CHECK(ngap == 0);
  CHECK_NEAR(len1, 0.375, 1e-5);
  CHECK_NEAR(len2, 0.25, 1e-5);
  CHECK(s.nsamples > 0 && s.t1[s.nsamples - 1] == 2.0f);
  /* without jitter the steps are dt_min (t * cone < dt_min for t < 0.87; the
   * cone rule takes over after): count matches the closed form */
  size_t n1 = 0;
  for (size_t j = 0; j < s.nsamples; j++)
    if (s.t0[j] < 1.2f) n1++;
  /* box 1 spans t 0.75..1.125: dt = max(t/256, dt_min) */
  double t = 0.75;
  size_t expect = 0;
  while (t < 1.125 - 1e-6) {
    double dt = fmax(t / 256.0, c.dt_min);
    t += dt;
    expect++;
  }
  CHECK(n1 == expect || n1 == expect + 1);
  /* from far away (origin deep in the shell, even in the outermost layer)
   * looking in: the first box is entered exactly */
  const float oxs[3] = {-8.f, -30.f, -500.f};
  for (int k = 0; k < 3; k++) {
    ox = oxs[k], fr = INFINITY;
    CHECK_OK(st_march_rays(o, &c, 1, &ox, &oy, &oz, &dx, &dy, &dz, &nr, &fr, &g, &s));
    double l1 = 0, l2 = 0, lo1 = -0.75 - ox, hi1 = -0.375 - ox, lo2 = 0.25 - ox, hi2 = 0.625 - ox;
    int nout = 0;
    for (size_t j = 0; j < s.nsamples; j++) {
      if (s.t0[j] >= lo1 - 1e-4 && s.t1[j] <= hi1 + 1e-4) l1 += (double)s.t1[j] - s.t0[j];
      else if (s.t0[j] >= lo2 - 1e-4 && s.t1[j] <= hi2 + 1e-4) l2 += (double)s.t1[j] - s.t0[j];
      else nout++;
    }
    CHECK(nout == 0);
    CHECK_NEAR(l1, 0.375, 1e-4 * (1 - ox));
    CHECK_NEAR(l2, 0.375, 1e-4 * (1 - ox));
  }
  st_samples_free(&s);
  st_occ_free(o);
}

/* An occupied block of cells in the contracted shell (curved in the
 * normalised frame): intervals lie in occupied cells and cover the part of
 * the ray the dense indicator finds. */
ST_TEST(march_shell_block_matches_dense_indicator) {
  const int res = 64;
  const int lo[3] = {6, 26, 26}, hi[3] = {12, 38, 38}; /* x in the -x shell: c_x in [-1.625, -1.25) */
  st_occupancy *o = box_grid(res, lo, hi);
  CHECK(o != NULL);
  if (!o) return;
  st_march_config c;
  st_march_config_default(&c);
  c.max_samples_per_ray = 100000;
  rays_t r;
  rays_alloc(&r, 200);
  st_rng g;
  st_rng_seed(&g, 9, 2);
  /* rays from near the origin aimed roughly at -x */
  for (size_t i = 0; i < r.n; i++) {
    r.ox[i] = 0.3f * (st_rng_f32(&g) - 0.5f);
    r.oy[i] = 0.3f * (st_rng_f32(&g) - 0.5f);
    r.oz[i] = 0.3f * (st_rng_f32(&g) - 0.5f);
    double x = -1, y = 0.5 * (st_rng_f64(&g) - 0.5), z = 0.5 * (st_rng_f64(&g) - 0.5), n = sqrt(x * x + y * y + z * z);
    r.dx[i] = (float)(x / n), r.dy[i] = (float)(y / n), r.dz[i] = (float)(z / n);
    r.nr[i] = 0.f, r.fr[i] = INFINITY;
  }
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 5, &s));
  size_t bad_pts = 0, nhit = 0;
  double worst_rel = 0;
  for (size_t i = 0; i < r.n; i++) {
    double len = sampled_length(o, &r, i, &s, &bad_pts);
    /* dense indicator: the block spans normalised distance ~1.1..2.7 */
    double dense = 0, h = 2e-4;
    for (double t = 0.5; t < 6.0; t += h) {
      double tq = t + 0.5 * h, gg[3];
      st_occ_contract(r.ox[i] + tq * r.dx[i], r.oy[i] + tq * r.dy[i], r.oz[i] + tq * r.dz[i], gg);
      if (st_occ_is_occupied(o, (float)gg[0], (float)gg[1], (float)gg[2])) dense += h;
    }
    if (dense > 0) nhit++;
    double rel = fabs(len - dense) / fmax(dense, 0.05);
    if (rel > worst_rel) worst_rel = rel;
  }
  printf("  shell block: %zu of %zu rays hit, %zu samples, %zu interval points outside, worst coverage rel err %.3g\n",
         nhit, r.n, s.nsamples, bad_pts, worst_rel);
  CHECK(nhit > 150);
  CHECK(bad_pts == 0);
  CHECK(worst_rel < 0.02);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* A grid of scattered cells (40% occupied at random, box and shell) makes
 * rays cross hundreds of cell faces and, in the shell, leave cells and come
 * back to them.  The intervals must lie in occupied cells and cover exactly
 * the occupied length that a dense walk along each ray measures, the check
 * on the marcher's kept cell exits (st_sampler.c, march_one). */
ST_TEST(march_scattered_cells_match_dense_indicator) {
  const int res = 32;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  st_rng g;
  st_rng_seed(&g, 31, 3);
  float *d = st_occ_density(o);
  for (size_t k = 0; k < (size_t)res * res * res; k++) d[k] = st_rng_f32(&g) < 0.4f ? 1.0f : 0.0f;
  st_occ_rebuild_bits(o, 1e-4f);
  st_march_config c;
  st_march_config_default(&c);
  c.max_samples_per_ray = 1000000;
  const double far = 6.0;
  rays_t r;
  rays_alloc(&r, 120);
  rays_random(&r, &g, 0.8f, (float)far);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 3, &s));
  size_t bad_pts = 0, nhit = 0, worse = 0;
  double worst = 0, total = 0;
  for (size_t i = 0; i < r.n; i++) {
    double len = sampled_length(o, &r, i, &s, &bad_pts);
    /* the outermost layer of cells is never sampled (it stands for infinity) */
    double dense = 0, h = 1e-4;
    int prev = 0, flips = 0;
    for (double t = 0; t < far; t += h) {
      double tq = t + 0.5 * h, gg[3];
      st_occ_contract(r.ox[i] + tq * r.dx[i], r.oy[i] + tq * r.dy[i], r.oz[i] + tq * r.dz[i], gg);
      int cx = (int)(gg[0] * res), cy = (int)(gg[1] * res), cz = (int)(gg[2] * res);
      int outer = cx <= 0 || cy <= 0 || cz <= 0 || cx >= res - 1 || cy >= res - 1 || cz >= res - 1;
      int in = !outer && st_occ_is_occupied(o, (float)gg[0], (float)gg[1], (float)gg[2]);
      if (in) dense += h;
      flips += in != prev;
      prev = in;
    }
    nhit += dense > 0;
    total += len;
    double err = fabs(len - dense), tol = h * (2.0 + flips);
    if (err > worst) worst = err;
    if (err > tol) worse++;
  }
  printf("  scattered cells: %zu of %zu rays hit, %zu samples, length %.4g, %zu interval points outside, worst "
         "coverage error %.3g, %zu rays over tolerance\n",
         nhit, r.n, s.nsamples, total, bad_pts, worst, worse);
  CHECK(nhit > 100);
  CHECK(bad_pts == 0);
  CHECK(worse == 0);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* Open water: an empty grid, and rays that miss the occupied box, emit
 * nothing. */
ST_TEST(march_open_water_emits_nothing) {
  const int res = 64;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  memset(st_occ_density(o), 0, st_occ_num_cells(o) * sizeof(float));
  st_occ_rebuild_bits(o, 0.01f);
  CHECK(st_occ_fraction(o) == 0.0);
  st_march_config c;
  st_march_config_default(&c);
  rays_t r;
  rays_alloc(&r, 20000);
  st_rng g;
  st_rng_seed(&g, 5, 5);
  rays_random(&r, &g, 1.0f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  double t0 = now_s();
  CHECK_OK(march(o, &c, &r, 11, &s));
  double dt = now_s() - t0;
  CHECK(s.nsamples == 0);
  CHECK(s.ray_start[r.n] == 0);
  printf("  open water: %.3g rays/s (%d threads)\n", r.n / dt, omp_get_max_threads());
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* far = INFINITY on a fully occupied (fresh) grid: the march ends where the
 * contracted space saturates, in a bounded number of steps. */
ST_TEST(march_to_infinity_is_bounded) {
  const int res = 128;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  CHECK(st_occ_fraction(o) == 1.0);
  st_march_config c;
  st_march_config_default(&c);
  c.max_samples_per_ray = 1 << 20;
  rays_t r;
  rays_alloc(&r, 500);
  st_rng g;
  st_rng_seed(&g, 8, 8);
  rays_random(&r, &g, 0.5f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 2, &s));
  int64_t max_shell = 0, max_total = 0;
  size_t bad_end = 0, bad_contig = 0;
  for (size_t i = 0; i < r.n; i++) {
    int64_t a = s.ray_start[i], b = s.ray_start[i + 1], nshell = 0;
    CHECK(b > a);
    if (b <= a) continue;
    for (int64_t j = a; j < b; j++) {
      double tm = 0.5 * (s.t0[j] + s.t1[j]);
      double x = r.ox[i] + tm * r.dx[i], y = r.oy[i] + tm * r.dy[i], z = r.oz[i] + tm * r.dz[i];
      if (fmax(fabs(x), fmax(fabs(y), fabs(z))) > 1.0) nshell++;
      if (j > a && s.t0[j] != s.t1[j - 1]) bad_contig++;
    }
    if (nshell > max_shell) max_shell = nshell;
    if (b - a > max_total) max_total = b - a;
    /* the last interval ends at the outermost cell layer: |g - 1/2|_inf >= 1/2 - 1/res */
    double gg[3], tl = s.t1[b - 1];
    st_occ_contract(r.ox[i] + tl * r.dx[i], r.oy[i] + tl * r.dy[i], r.oz[i] + tl * r.dz[i], gg);
    double e = fmax(fabs(gg[0] - 0.5), fmax(fabs(gg[1] - 0.5), fabs(gg[2] - 0.5)));
    if (e < 0.5 - 1.0 / res - 1e-4) bad_end++;
  }
  printf("  to infinity: max %lld samples per ray, max %lld in the shell (res %d)\n", (long long)max_total,
         (long long)max_shell, res);
  CHECK(bad_end == 0);
  CHECK(bad_contig == 0);
  /* half a contracted cell minimum: radial crossing of the shell is res/4
   * cells = 64 cells -> <= 128 steps, diagonal at most sqrt(3) times more */
  CHECK(max_shell <= 230);
  CHECK(max_shell >= 40);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

static int samples_equal(const st_samples *a, const st_samples *b) {
  if (a->nrays != b->nrays || a->nsamples != b->nsamples) return 0;
  size_t n = a->nsamples;
  return !memcmp(a->ray_start, b->ray_start, (a->nrays + 1) * sizeof(int64_t)) &&
         !memcmp(a->t0, b->t0, n * 4) && !memcmp(a->t1, b->t1, n * 4) && !memcmp(a->gx, b->gx, n * 4) &&
         !memcmp(a->gy, b->gy, n * 4) && !memcmp(a->gz, b->gz, n * 4) && !memcmp(a->ray_index, b->ray_index, n * 4);
}

ST_TEST(march_deterministic_and_jittered) {
  const int res = 32, lo[3] = {9, 9, 9}, hi[3] = {23, 23, 23};
  st_occupancy *o = box_grid(res, lo, hi);
  CHECK(o != NULL);
  if (!o) return;
  st_march_config c;
  st_march_config_default(&c);
  rays_t r;
  rays_alloc(&r, 3000);
  st_rng g;
  st_rng_seed(&g, 77, 3);
  rays_random(&r, &g, 1.5f, INFINITY);
  st_samples a, b, d;
  st_samples_init(&a), st_samples_init(&b), st_samples_init(&d);
  int nt = omp_get_max_threads();
  omp_set_num_threads(1);
  CHECK_OK(march(o, &c, &r, 1234, &a));
  omp_set_num_threads(nt > 1 ? nt : 2);
  CHECK_OK(march(o, &c, &r, 1234, &b));
  omp_set_num_threads(nt);
  CHECK(a.nsamples > 0);
  CHECK(samples_equal(&a, &b));
  CHECK_OK(march(o, &c, &r, 999, &d));
  CHECK(!samples_equal(&a, &d));
  /* jitter: first interval of a ray entering the box from outside has length
   * u * dt with u uniform in (0,1]: mean ratio 1/2 */
  double bmin[3], bmax[3], sum = 0;
  cell_box(res, lo, hi, bmin, bmax);
  size_t cnt = 0;
  for (size_t i = 0; i < r.n; i++) {
    if (a.ray_start[i + 1] - a.ray_start[i] < 2) continue;
    double ro[3] = {r.ox[i], r.oy[i], r.oz[i]}, rd[3] = {r.dx[i], r.dy[i], r.dz[i]}, tin, tout;
    if (!ray_box(ro, rd, bmin, bmax, &tin, &tout) || tin <= 0) continue;
    int64_t j = a.ray_start[i];
    double t0 = a.t0[j];
    CHECK_NEAR(t0, tin, 1e-5);
    double dt = fmin(fmax(t0 / 256.0, c.dt_min), 4.0 / res);
    double u = (a.t1[j] - a.t0[j]) / dt;
    if (tout - tin > 2 * dt) {
      CHECK(u > 0 && u <= 1.0 + 1e-4);
      sum += u, cnt++;
    }
  }
  CHECK(cnt > 300);
  if (cnt) CHECK_NEAR(sum / cnt, 0.5, 0.05);
  st_samples_free(&a), st_samples_free(&b), st_samples_free(&d);
  rays_free(&r);
  st_occ_free(o);
}

ST_TEST(march_caps_samples_and_validates) {
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, 32));
  if (!o) return;
  st_march_config c;
  st_march_config_default(&c);
  c.max_samples_per_ray = 17;
  rays_t r;
  rays_alloc(&r, 100);
  st_rng g;
  st_rng_seed(&g, 1, 2);
  rays_random(&r, &g, 0.5f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 3, &s));
  CHECK(s.nsamples == 17 * r.n);
  /* near >= far: nothing; NaN origin: an error naming the ray */
  r.nr[4] = 2.f, r.fr[4] = 1.f;
  CHECK_OK(march(o, &c, &r, 3, &s));
  CHECK(s.ray_start[5] - s.ray_start[4] == 0);
  r.ox[3] = NAN;
  CHECK(march(o, &c, &r, 3, &s) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "ray 3") != NULL);
  st_occupancy *o2 = (st_occupancy *)&c;
  CHECK(st_occ_create(&o2, 4) == ST_ERR_ARG && o2 == NULL);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

ST_TEST(truncate_matches_reference) {
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, 32));
  if (!o) return;
  st_march_config c;
  st_march_config_default(&c);
  rays_t r;
  rays_alloc(&r, 300);
  st_rng g;
  st_rng_seed(&g, 3, 4);
  rays_random(&r, &g, 0.8f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 6, &s));
  size_t n = s.nsamples;
  float *sigma = malloc(n * sizeof *sigma), *sig0 = malloc(n * sizeof *sig0);
  float *t00 = malloc(n * 4), *t10 = malloc(n * 4), *gx0 = malloc(n * 4);
  int64_t *rs0 = malloc((s.nrays + 1) * sizeof *rs0);
  for (size_t j = 0; j < n; j++) {
    /* per ray a different density, so some rays terminate early and some never */
    uint32_t ri = s.ray_index[j];
    sigma[j] = (ri % 3 == 0) ? 0.f : (float)(ri % 7) * 2.0f * st_rng_f32(&g);
  }
  memcpy(sig0, sigma, n * 4), memcpy(t00, s.t0, n * 4), memcpy(t10, s.t1, n * 4), memcpy(gx0, s.gx, n * 4);
  memcpy(rs0, s.ray_start, (s.nrays + 1) * sizeof *rs0);
  const float tmin = 1e-2f;
  st_samples_truncate(&s, sigma, tmin);
  size_t w = 0, nshort = 0;
  for (size_t i = 0; i < s.nrays; i++) {
    CHECK(s.ray_start[i] == (int64_t)w);
    double T = 1.0;
    int64_t keep = 0;
    for (int64_t j = rs0[i]; j < rs0[i + 1]; j++) {
      if (T < tmin) break;
      keep++;
      T *= exp(-(double)sig0[j] * ((double)t10[j] - (double)t00[j]));
    }
    if (keep < rs0[i + 1] - rs0[i]) nshort++;
    CHECK(s.ray_start[i + 1] - s.ray_start[i] == keep);
    for (int64_t k = 0; k < keep && s.ray_start[i] + k < (int64_t)s.nsamples; k++) {
      int64_t j0 = rs0[i] + k, j1 = s.ray_start[i] + k;
      if (s.t0[j1] != t00[j0] || s.t1[j1] != t10[j0] || s.gx[j1] != gx0[j0] || sigma[j1] != sig0[j0] ||
          s.ray_index[j1] != i) {
        CHECK_MSG(0, "ray %zu sample %lld differs after truncation", i, (long long)k);
        break;
      }
    }
    w += (size_t)keep;
  }
  CHECK(s.nsamples == w);
  CHECK(nshort > 50 && nshort < s.nrays);
  free(sigma), free(sig0), free(t00), free(t10), free(gx0), free(rs0);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* ---- update rule on closed-form densities ---- */

typedef struct {
  double value;         /* constant density, or inside the ball */
  double radius;        /* > 0: density only inside |x|_2 < radius (normalised) */
  size_t calls, points; /* bookkeeping */
  size_t max_batch;
  int hit_hidden;       /* a point landed in a cell the test marked invisible (x half g < 0.5) */
  int check_hidden;
  int ramp;             /* density value * (0.5 + gx) */
} dens_ctx;

static int dens_fn(void *ctx, size_t n, const float *gx, const float *gy, const float *gz, float *sigma) {
  dens_ctx *d = ctx;
  d->calls++;
  d->points += n;
  if (n > d->max_batch) d->max_batch = n;
  for (size_t i = 0; i < n; i++) {
    if (d->check_hidden && gx[i] < 0.5f) d->hit_hidden = 1;
    if (d->radius > 0) {
      /* inverse contraction inside the unit box: x = 4 g - 2 */
      double x = 4.0 * gx[i] - 2, y = 4.0 * gy[i] - 2, z = 4.0 * gz[i] - 2;
      sigma[i] = (float)(sqrt(x * x + y * y + z * z) < d->radius ? d->value : 0.0);
    } else if (d->ramp) {
      sigma[i] = (float)(d->value * (0.5 + gx[i]));
    } else {
      sigma[i] = (float)d->value;
    }
  }
  return 0;
}

ST_TEST(occ_update_ema_rule) {
  const int res = 16;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  st_occ_set_batch(o, 1000);
  st_rng g;
  st_rng_seed(&g, 1, 1);
  dens_ctx d = {.value = 10.0};
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.9f, 0.01f, 1.0));
  size_t n = st_occ_num_cells(o);
  CHECK(d.points == n);
  CHECK(d.max_batch == 1000);
  CHECK(d.calls == (n + 999) / 1000);
  const float *den = st_occ_density(o);
  CHECK(den[0] == 10.f && den[n - 1] == 10.f && den[n / 2] == 10.f);
  CHECK(st_occ_fraction(o) == 1.0);
  /* new = max(old * decay, sigma) */
  d.value = 5.0;
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.9f, 0.01f, 1.0));
  CHECK_NEAR(den[123], 9.0, 1e-5);
  d.value = 8.5;
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.9f, 0.01f, 1.0));
  CHECK_NEAR(den[123], 8.5, 1e-6);
  CHECK(st_occ_update_count(o) == 3);
  /* cell steps: inner cells use dt_min, shell cells half a contracted cell
   * times m^2 (cell (0,8,8): centre c_x = 4*0.5/16 - 2 = -1.875, m = 8) */
  st_march_config c;
  st_march_config_default(&c);
  size_t inner = ((size_t)8 * res + 8) * res + 8, shell = ((size_t)8 * res + 8) * res + 0;
  CHECK_NEAR(st_occ_cell_step(o, inner), c.dt_min, 1e-9);
  CHECK_CLOSE(st_occ_cell_step(o, shell), 0.5 * 4.0 / res * 64.0, 1e-6, 0);
  /* mean clamp: a faint field, sigma * step below the threshold everywhere,
   * rising along x.  The threshold drops to the mean optical thickness of
   * the unit box's cells (instant-ngp takes it over its finest cascade), so
   * the denser part of the box stays occupied; the shell's up to m^2 longer
   * steps must not enter the mean (with them the whole box was pruned at the
   * first update and the field could only paint the scene on the shell). */
  d.value = 1e-4;
  d.ramp = 1;
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.0f, 0.5f, 1.0));
  d.ramp = 0;
  double mean = 0;
  size_t ninner = 0, nabove = 0, nocc_inner = 0, nshell = 0, nocc_shell = 0;
  for (size_t i = 0; i < n; i++) {
    int ix = (int)(i % (size_t)res), iy = (int)((i / (size_t)res) % (size_t)res), iz = (int)(i / ((size_t)res * res));
    double m = fmax(fabs(4.0 * (ix + 0.5) / res - 2.0), fmax(fabs(4.0 * (iy + 0.5) / res - 2.0), fabs(4.0 * (iz + 0.5) / res - 2.0)));
    if (m <= 1.0) mean += (double)den[i] * c.dt_min, ninner++;
  }
  mean /= (double)ninner;
  for (size_t i = 0; i < n; i++) {
    int ix = (int)(i % (size_t)res), iy = (int)((i / (size_t)res) % (size_t)res), iz = (int)(i / ((size_t)res * res));
    double m = fmax(fabs(4.0 * (ix + 0.5) / res - 2.0), fmax(fabs(4.0 * (iy + 0.5) / res - 2.0), fabs(4.0 * (iz + 0.5) / res - 2.0)));
    int occ = st_occ_cell_occupied(o, ix, iy, iz);
    if (m <= 1.0) {
      nabove += (double)den[i] * c.dt_min > mean;
      nocc_inner += occ;
    } else {
      nshell++;
      nocc_shell += occ;
    }
  }
  CHECK_CLOSE(st_occ_last_threshold(o), mean, 1e-5, 0);
  CHECK_NEAR((double)nocc_inner, (double)nabove, 1.5);
  CHECK((double)nocc_inner > 0.3 * (double)ninner && (double)nocc_inner < 0.7 * (double)ninner);
  CHECK(nocc_shell == nshell);
  CHECK(st_occ_cell_occupied(o, 0, 8, 8));
  /* NaN from the field is an error */
  d.value = NAN;
  CHECK(st_occ_update_fn(o, dens_fn, &d, &g, 0.9f, 0.01f, 1.0) == ST_ERR_NUMERIC);
  st_occ_free(o);
}

ST_TEST(occ_update_ball_visibility_and_subset) {
  const int res = 32;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  st_rng g;
  st_rng_seed(&g, 2, 2);
  /* sigma = 100 inside a ball of radius 0.5: sigma * dt_min = 0.34 > 0.01 */
  dens_ctx d = {.value = 100.0, .radius = 0.5};
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.95f, 0.01f, 1.0));
  size_t wrong = 0, nin = 0;
  double h = 4.0 / res; /* cell size, normalised */
  for (int z = 0; z < res; z++)
    for (int y = 0; y < res; y++)
      for (int x = 0; x < res; x++) {
        /* distance range of the cell's points from the origin */
        double lo[3] = {4.0 * x / res - 2, 4.0 * y / res - 2, 4.0 * z / res - 2}, near2 = 0, far2 = 0;
        for (int k = 0; k < 3; k++) {
          double a = lo[k], b = lo[k] + h;
          double nk = (a <= 0 && b >= 0) ? 0 : fmin(fabs(a), fabs(b)), fk = fmax(fabs(a), fabs(b));
          near2 += nk * nk, far2 += fk * fk;
        }
        int occ = st_occ_cell_occupied(o, x, y, z);
        if (sqrt(far2) < 0.5) {
          nin++;
          if (!occ) wrong++;
        }
        if (sqrt(near2) >= 0.5 && occ) wrong++;
      }
  CHECK(nin > 100);
  CHECK(wrong == 0);
  /* visibility: hide the half x < 0 of the grid; no point is ever sampled
   * there again and nothing there is occupied */
  size_t n = st_occ_num_cells(o);
  uint8_t *vis = malloc(n);
  for (size_t i = 0; i < n; i++) vis[i] = (i % res) >= (size_t)res / 2;
  st_occ_mark_visible(o, vis);
  d.check_hidden = 1;
  d.points = 0;
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.95f, 0.01f, 1.0));
  CHECK(!d.hit_hidden);
  CHECK(d.points == n / 2);
  for (int z = 0; z < res; z++)
    for (int y = 0; y < res; y++)
      for (int x = 0; x < res / 2; x++) CHECK(!st_occ_cell_occupied(o, x, y, z));
  CHECK(st_occ_cell_occupied(o, res / 2, res / 2, res / 2));
  /* subset update: a random half of the visible cells plus the occupied ones */
  d.points = 0;
  size_t nocc = (size_t)(st_occ_fraction(o) * (double)n + 0.5);
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.95f, 0.01f, 0.5));
  double expect = (double)nocc + 0.5 * (double)(n / 2 - nocc);
  CHECK_NEAR((double)d.points, expect, 5 * sqrt(0.25 * (double)(n / 2)));
  CHECK(!d.hit_hidden);
  /* checkpoint round trip: densities + visibility rebuild the same bits */
  st_occupancy *o2 = NULL;
  CHECK_OK(st_occ_create(&o2, res));
  if (o2) {
    st_occ_mark_visible(o2, vis);
    memcpy(st_occ_density(o2), st_occ_density(o), n * sizeof(float));
    st_occ_rebuild_bits(o2, 0.01f);
    size_t diff = 0;
    for (int z = 0; z < res; z++)
      for (int y = 0; y < res; y++)
        for (int x = 0; x < res; x++) diff += st_occ_cell_occupied(o, x, y, z) != st_occ_cell_occupied(o2, x, y, z);
    CHECK(diff == 0);
    CHECK(st_occ_fraction(o2) == st_occ_fraction(o));
    CHECK(st_occ_last_threshold(o2) == st_occ_last_threshold(o));
    st_occ_free(o2);
  }
  free(vis);
  st_occ_free(o);
}

/* Forced cells: on for one march, off again after st_occ_unforce, exactly
 * as before (an occupied cell stays occupied, a hidden one is never forced);
 * the march sees them with their coarse blocks. */
ST_TEST(occ_force_cells_then_unforce) {
  const int res = 32;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  if (!o) return;
  st_rng g;
  st_rng_seed(&g, 4, 4);
  size_t n = st_occ_num_cells(o);
  uint8_t *vis = malloc(n);
  for (size_t i = 0; i < n; i++) vis[i] = (i % res) != 20; /* the plane of cells x = 20 hidden */
  st_occ_mark_visible(o, vis);
  /* sigma = 100 inside a ball of radius 0.2: occupied cells near the centre */
  dens_ctx d = {.value = 100.0, .radius = 0.2};
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.95f, 0.01f, 1.0));
  uint64_t *before = calloc((n + 63) / 64, sizeof *before);
  size_t nbefore = 0;
  for (int z = 0; z < res; z++)
    for (int y = 0; y < res; y++)
      for (int x = 0; x < res; x++)
        if (st_occ_cell_occupied(o, x, y, z)) {
          size_t i = ((size_t)z * res + y) * res + x;
          before[i >> 6] |= (uint64_t)1 << (i & 63), nbefore++;
        }
  CHECK(nbefore > 0 && st_occ_cell_occupied(o, 16, 16, 16));
  /* grid points in cells (24,16,16) (empty), (16,16,16) (occupied), (20,16,16) (hidden), one outside */
  float gx[4] = {24.5f / res, 16.5f / res, 20.5f / res, -0.5f}, gy[4] = {16.5f / res, 16.5f / res, 16.5f / res, 0.5f},
        gz[4] = {16.5f / res, 16.5f / res, 16.5f / res, 0.5f};
  CHECK_OK(st_occ_force_cells(o, 4, gx, gy, gz));
  CHECK(st_occ_cell_occupied(o, 24, 16, 16));
  CHECK(!st_occ_cell_occupied(o, 20, 16, 16));
  CHECK_CLOSE(st_occ_fraction(o), (double)(nbefore + 1) / (double)n, 1e-12, 0);
  /* a ray along +x at y = z = the cells' centre, from the ball's far side
   * (normalised x 0.5) on: samples exactly in cell 24, x in [4*24/32 - 2,
   * 4*25/32 - 2] = [1, 1.125] (the first shell cell) */
  st_march_config mc;
  st_march_config_default(&mc);
  mc.jitter = 0;
  float ox = 0.5f, oy = 4.f * 16.5f / res - 2.f, oz = oy, dx = 1.f, dy = 0.f, dz = 0.f, nr = 0.f, fr = 3.f;
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(st_march_rays(o, &mc, 1, &ox, &oy, &oz, &dx, &dy, &dz, &nr, &fr, &g, &s));
  CHECK(s.nsamples > 0);
  double lo = 1e9, hi = -1e9;
  for (size_t i = 0; i < s.nsamples; i++) lo = fmin(lo, s.t0[i] + 0.5), hi = fmax(hi, s.t1[i] + 0.5);
  CHECK_NEAR(lo, 1.0, 1e-4);
  /* the shell's contraction: cell 24's far face c = 1.125 is x = 1 / (2 - 1.125) */
  CHECK_NEAR(hi, 1.0 / (2.0 - 1.125), 1e-4);
  st_occ_unforce(o);
  size_t diff = 0;
  for (int z = 0; z < res; z++)
    for (int y = 0; y < res; y++)
      for (int x = 0; x < res; x++) {
        size_t i = ((size_t)z * res + y) * res + x;
        diff += st_occ_cell_occupied(o, x, y, z) != (int)((before[i >> 6] >> (i & 63)) & 1);
      }
  CHECK(diff == 0);
  CHECK_OK(st_march_rays(o, &mc, 1, &ox, &oy, &oz, &dx, &dy, &dz, &nr, &fr, &g, &s));
  CHECK(s.nsamples == 0);
  /* forced, then an update in between: the update's cells stand, unforce
   * changes nothing */
  CHECK_OK(st_occ_force_cells(o, 1, gx, gy, gz));
  CHECK_OK(st_occ_update_fn(o, dens_fn, &d, &g, 0.95f, 0.01f, 1.0));
  double f = st_occ_fraction(o);
  st_occ_unforce(o);
  CHECK(st_occ_fraction(o) == f && !st_occ_cell_occupied(o, 24, 16, 16));
  st_samples_free(&s);
  free(before);
  free(vis);
  st_occ_free(o);
}

/* Marching throughput on a scene-like grid: a thin occupied slab (sea floor)
 * and open water above it.  Printed, not asserted. */
ST_TEST(march_throughput) {
  const int res = 128, lo[3] = {32, 32, 40}, hi[3] = {96, 96, 44};
  st_occupancy *o = box_grid(res, lo, hi);
  CHECK(o != NULL);
  if (!o) return;
  st_march_config c;
  st_march_config_default(&c);
  rays_t r;
  rays_alloc(&r, 1 << 14);
  st_rng g;
  st_rng_seed(&g, 4, 4);
  rays_random(&r, &g, 0.8f, INFINITY);
  st_samples s;
  st_samples_init(&s);
  CHECK_OK(march(o, &c, &r, 1, &s));
  double t0 = now_s();
  int reps = 3;
  for (int k = 0; k < reps; k++) CHECK_OK(march(o, &c, &r, (uint64_t)k, &s));
  double dt = (now_s() - t0) / reps;
  printf("  throughput (res %d, slab, %d threads): %.3g rays/s, %.1f samples/ray\n", res, omp_get_max_threads(),
         r.n / dt, (double)s.nsamples / r.n);
  st_samples_free(&s);
  rays_free(&r);
  st_occ_free(o);
}

/* ---- with the real field (field/st_field.c) ---- */

/* The marcher's contraction is the field's. */
ST_TEST(contract_matches_field) {
  st_rng g;
  st_rng_seed(&g, 6, 6);
  enum { N = 4096 };
  static float x[N], y[N], z[N], gx[N], gy[N], gz[N];
  for (int i = 0; i < N; i++) {
    /* log-uniform radii from 0.01 to 1e4 */
    double rad = pow(10.0, -2 + 6 * st_rng_f64(&g));
    x[i] = (float)(rad * (2 * st_rng_f64(&g) - 1));
    y[i] = (float)(rad * (2 * st_rng_f64(&g) - 1));
    z[i] = (float)(rad * (2 * st_rng_f64(&g) - 1));
  }
  st_field_contract(N, x, y, z, gx, gy, gz);
  double worst = 0;
  for (int i = 0; i < N; i++) {
    double q[3];
    st_occ_contract(x[i], y[i], z[i], q);
    worst = fmax(worst, fmax(fabs(q[0] - gx[i]), fmax(fabs(q[1] - gy[i]), fabs(q[2] - gz[i]))));
  }
  CHECK(worst < 1e-6);
}

/* st_occ_update on a real st_field: the first update samples every cell at
 * the jittered point drawn in cell order, so the grid must hold exactly the
 * field's density there. */
ST_TEST(occ_update_real_field) {
  st_field_config fc;
  st_field_config_default(&fc);
  fc.log2_table_size = 14;
  fc.seed = 3;
  st_field *f = NULL;
  st_field_ws *ws = NULL;
  CHECK_OK(st_field_create(&f, &fc));
  if (!f) return;
  /* smaller than the update batch: the update must cope */
  CHECK_OK(st_field_ws_create(&ws, f, 20000, 16));
  const int res = 32;
  st_occupancy *o = NULL;
  CHECK_OK(st_occ_create(&o, res));
  st_rng g, g2;
  st_rng_seed(&g, 11, 3);
  g2 = g;
  CHECK_OK(st_occ_update(o, f, ws, &g, 0.95f, 0.01f));
  size_t n = st_occ_num_cells(o);
  float *px = malloc(n * 4), *py = malloc(n * 4), *pz = malloc(n * 4), *sig = malloc(n * 4);
  for (size_t i = 0; i < n; i++) {
    int ix = (int)(i % res), iy = (int)((i / res) % res), iz = (int)(i / ((size_t)res * res));
    float ux = st_rng_f32(&g2), uy = st_rng_f32(&g2), uz = st_rng_f32(&g2);
    px[i] = ((float)ix + ux) * (1.0f / res);
    py[i] = ((float)iy + uy) * (1.0f / res);
    pz[i] = ((float)iz + uz) * (1.0f / res);
  }
  for (size_t a = 0; a < n; a += 20000) {
    size_t m = n - a < 20000 ? n - a : 20000;
    CHECK_OK(st_field_density(f, ws, m, px + a, py + a, pz + a, sig + a));
  }
  const float *den = st_occ_density(o);
  size_t bad = 0, nocc = 0;
  for (size_t i = 0; i < n; i++) {
    if (fabsf(den[i] - fmaxf(sig[i], 0.f)) > 1e-6f * fmaxf(1.f, sig[i])) bad++;
    nocc += (double)den[i] * st_occ_cell_step(o, i) > st_occ_last_threshold(o);
  }
  CHECK(bad == 0);
  CHECK_NEAR(st_occ_fraction(o), (double)nocc / (double)n, 0.5 / (double)n);
  CHECK(st_occ_update_count(o) == 1);
  free(px), free(py), free(pz), free(sig);
  st_occ_free(o);
  st_field_ws_free(ws);
  st_field_free(f);
}
