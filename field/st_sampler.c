/* Occupancy grid and ray marcher (contract: field/st_sampler.h, notes in
 * docs/sampling.md).
 *
 * Frames.  Rays live in the normalised frame.  The grid covers the grid frame
 * [0,1]^3 = (contract(x) + 2) / 4 with the L-inf contraction of st_field.h, so
 * the unit box is the middle half of the grid (linear, 4/res normalised units
 * per cell) and the shell |x|_inf > 1 is squeezed into the outer quarter on
 * each side: a shell cell at m = |x|_inf spans about m^2 * 4/res normalised
 * units radially.  The outermost layer of cells stands for "infinity": the
 * march stops there.
 *
 * Marching.  Inside the unit box dt = clamp(t * cone_angle, dt_min, one cell);
 * in the shell the step is chosen in contracted space, between half a cell and
 * one cell (cone rule in between), converted to ray distance through the local
 * Jacobian of the contraction.  That bounds the steps from the box to
 * infinity by about 2 * res/4 * sqrt(3).  Empty cells (and empty 4^3 blocks)
 * are jumped over exactly: in the box by the ray/box slab test (the map is
 * linear), in the shell by closed-form face crossings (quadratics in t, see
 * shell_exit).  Intervals are clipped where
 * the ray leaves occupied space, so every emitted [t0, t1] lies in occupied
 * cells; inside a run of occupied cells the step lattice continues across
 * cell faces (so the jitter survives), and a new run restarts it with a
 * jittered first step. */
#include "field/st_sampler.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

#define BLOCK 4              /* cells per coarse block edge (empty-space skipping) */
#define BLOCK2 16            /* cells per edge of the second, coarser level */
#define SHELL_STEP_CELLS 0.5 /* smallest shell step, in contracted cells */
#define T_MAX 1e4            /* hard end of a ray, normalised units */

struct st_occupancy {
  int res, cres, cres2; /* cells per edge, coarse blocks per edge (both levels) */
  size_t ncells, ncoarse, ncoarse2;
  float *density;       /* EMA of sigma per cell */
  uint64_t *bits;       /* occupied */
  uint64_t *hidden;     /* 1 = never seen by a camera: permanently empty */
  uint8_t *coarse;      /* 1 = some cell of the 4^3 block is occupied */
  uint8_t *coarse2;     /* same for 16^3 blocks */
  float dt_min;
  float last_threshold;
  int no_mean_clamp; /* 1: the threshold is absolute (st_occ_set_mean_clamp) */
  size_t batch;
  int nupdates;
  /* st_occ_force_cells: cells, 4^3 and 16^3 blocks switched on that were off
   * (restored to off by st_occ_unforce) */
  size_t *forced;
  size_t nforced, cap_forced;
};

static inline int bit_get(const uint64_t *b, size_t i) { return (int)((b[i >> 6] >> (i & 63)) & 1u); }
static inline void bit_set(uint64_t *b, size_t i) { b[i >> 6] |= (uint64_t)1 << (i & 63); }

int st_occ_create(st_occupancy **out, int resolution) {
  *out = NULL;
  if (resolution < 8 || resolution > 1024)
    return st_error_set(ST_ERR_ARG, "occupancy grid: resolution %d outside [8, 1024]", resolution);
  st_occupancy *o = calloc(1, sizeof *o);
  if (!o) return st_error_set(ST_ERR_NOMEM, "occupancy grid: out of memory");
  o->res = resolution;
  o->cres = (resolution + BLOCK - 1) / BLOCK;
  o->ncells = (size_t)resolution * resolution * resolution;
  o->ncoarse = (size_t)o->cres * o->cres * o->cres;
  o->cres2 = (resolution + BLOCK2 - 1) / BLOCK2;
  o->ncoarse2 = (size_t)o->cres2 * o->cres2 * o->cres2;
  size_t nwords = (o->ncells + 63) / 64;
  o->density = calloc(o->ncells, sizeof *o->density);
  o->bits = malloc(nwords * sizeof *o->bits);
  o->hidden = calloc(nwords, sizeof *o->hidden);
  o->coarse = malloc(o->ncoarse);
  o->coarse2 = malloc(o->ncoarse2);
  if (!o->density || !o->bits || !o->hidden || !o->coarse || !o->coarse2) {
    st_occ_free(o);
    return st_error_set(ST_ERR_NOMEM, "occupancy grid: out of memory for %d^3 cells", resolution);
  }
  /* A fresh grid is fully occupied, so that training can start before the
   * first update has seen the field. */
  memset(o->bits, 0xff, nwords * sizeof *o->bits);
  if (o->ncells & 63) o->bits[nwords - 1] = ((uint64_t)1 << (o->ncells & 63)) - 1;
  memset(o->coarse, 1, o->ncoarse);
  memset(o->coarse2, 1, o->ncoarse2);
  st_march_config c;
  st_march_config_default(&c);
  o->dt_min = c.dt_min;
  o->last_threshold = 0.f;
  o->batch = 65536;
  *out = o;
  return ST_OK;
}

void st_occ_free(st_occupancy *o) {
  if (!o) return;
  free(o->density);
  free(o->bits);
  free(o->hidden);
  free(o->coarse);
  free(o->coarse2);
  free(o->forced);
  free(o);
}

int st_occ_resolution(const st_occupancy *o) { return o->res; }
size_t st_occ_num_cells(const st_occupancy *o) { return o->ncells; }
float *st_occ_density(st_occupancy *o) { return o->density; }
void st_occ_set_batch(st_occupancy *o, size_t n) { o->batch = n ? n : 1; }
size_t st_occ_batch(const st_occupancy *o) { return o->batch; }
void st_occ_set_min_step(st_occupancy *o, float dt_min) {
  if (dt_min > 0.f && isfinite(dt_min)) o->dt_min = dt_min;
}
float st_occ_last_threshold(const st_occupancy *o) { return o->last_threshold; }
int st_occ_update_count(const st_occupancy *o) { return o->nupdates; }

static inline size_t cell_index(int res, int ix, int iy, int iz) {
  return ((size_t)iz * (size_t)res + (size_t)iy) * (size_t)res + (size_t)ix;
}

/* The cell holding grid-frame point g (the face g = 1 belongs to the last
 * cell); 0 when g lies outside [0,1]^3 (or is NaN). */
static inline int point_cell(int res, float gx, float gy, float gz, int c[3]) {
  if (!(gx >= 0.f && gx <= 1.f && gy >= 0.f && gy <= 1.f && gz >= 0.f && gz <= 1.f)) return 0;
  c[0] = (int)(gx * (float)res), c[1] = (int)(gy * (float)res), c[2] = (int)(gz * (float)res);
  for (int a = 0; a < 3; a++)
    if (c[a] >= res) c[a] = res - 1;
  return 1;
}

/* Both coarse levels from the cell bits. */
static void rebuild_coarse(st_occupancy *o) {
  memset(o->coarse, 0, o->ncoarse);
  memset(o->coarse2, 0, o->ncoarse2);
  int res = o->res;
  size_t nwords = (o->ncells + 63) / 64;
  for (size_t w = 0; w < nwords; w++) {
    uint64_t b = o->bits[w];
    while (b) {
      size_t i = w * 64 + (size_t)__builtin_ctzll(b);
      b &= b - 1;
      int ix = (int)(i % (size_t)res), iy = (int)((i / (size_t)res) % (size_t)res);
      int iz = (int)(i / ((size_t)res * (size_t)res));
      o->coarse[cell_index(o->cres, ix / BLOCK, iy / BLOCK, iz / BLOCK)] = 1;
      o->coarse2[cell_index(o->cres2, ix / BLOCK2, iy / BLOCK2, iz / BLOCK2)] = 1;
    }
  }
}

/* |c|_inf of a cell centre in the contracted frame [-2,2]^3 (<= 1: the unit
 * box, where the marcher steps by dt_min). */
static double cell_cinf(int res, size_t cell) {
  int ix = (int)(cell % (size_t)res), iy = (int)((cell / (size_t)res) % (size_t)res);
  int iz = (int)(cell / ((size_t)res * (size_t)res));
  double cx = 4.0 * (ix + 0.5) / res - 2.0, cy = 4.0 * (iy + 0.5) / res - 2.0, cz = 4.0 * (iz + 0.5) / res - 2.0;
  return fmax(fabs(cx), fmax(fabs(cy), fabs(cz)));
}

float st_occ_cell_step(const st_occupancy *o, size_t cell) {
  int res = o->res;
  double mc = cell_cinf(res, cell);
  if (mc <= 1.0) return o->dt_min;
  /* shell: c = 2 - 1/m radially, so dc/dm = 1/m^2; half a contracted cell
   * (2/res in c units) covers 2/res * m^2 of ray along a radial ray. */
  double m = 1.0 / (2.0 - mc);
  double step = SHELL_STEP_CELLS * 4.0 / res * m * m;
  return (float)fmax(step, (double)o->dt_min);
}

void st_occ_rebuild_bits(st_occupancy *o, float threshold) {
  size_t n = o->ncells, nwords = (n + 63) / 64;
  /* instant-ngp's clamp: a nearly empty field (early training) would
   * otherwise lose all cells; min(threshold, mean optical thickness) keeps
   * the denser part of it.
   * The mean runs over the visible cells of the unit box only (instant-ngp
   * takes it over its finest cascade): the shell's steps are up to m^2
   * longer, so its optical thicknesses would lift the mean above the
   * threshold and prune the whole inner box at the first update, leaving
   * the field only the shell to put the scene on (a wall of "background"). */
  double sum = 0.0, sum_all = 0.0;
  size_t nvis = 0, nall = 0;
  for (size_t i = 0; i < n; i++) {
    if (bit_get(o->hidden, i)) continue;
    double tau = (double)o->density[i] * (double)st_occ_cell_step(o, i);
    sum_all += tau, nall++;
    if (cell_cinf(o->res, i) <= 1.0) sum += tau, nvis++;
  }
  double mean = nvis ? sum / (double)nvis : nall ? sum_all / (double)nall : 0.0;
  double th = o->no_mean_clamp ? (double)threshold : fmin((double)threshold, mean);
  o->last_threshold = (float)th;
  o->nforced = 0; /* everything is recomputed: nothing forced remains to undo */
  memset(o->bits, 0, nwords * sizeof *o->bits);
  for (size_t i = 0; i < n; i++) {
    if (bit_get(o->hidden, i)) continue;
    if ((double)o->density[i] * (double)st_occ_cell_step(o, i) > th) bit_set(o->bits, i);
  }
  rebuild_coarse(o);
}

/* Entries of o->forced: the level in the top two bits (0 cell, 1 4^3 block,
 * 2 16^3 block), the index below. */
#define FORCE_SHIFT 62
static int force_push(st_occupancy *o, size_t level, size_t idx) {
  if (o->nforced == o->cap_forced) {
    size_t cap = o->cap_forced ? 2 * o->cap_forced : 4096;
    size_t *p = realloc(o->forced, cap * sizeof *p);
    if (!p) return st_error_set(ST_ERR_NOMEM, "occupancy grid: out of memory forcing %zu cells", cap);
    o->forced = p, o->cap_forced = cap;
  }
  o->forced[o->nforced++] = (level << FORCE_SHIFT) | idx;
  return ST_OK;
}

int st_occ_force_cells(st_occupancy *o, size_t n, const float *gx, const float *gy, const float *gz) {
  const int res = o->res;
  for (size_t k = 0; k < n; k++) {
    int c[3];
    if (!point_cell(res, gx[k], gy[k], gz[k], c)) continue;
    size_t i = cell_index(res, c[0], c[1], c[2]);
    if (bit_get(o->bits, i) || bit_get(o->hidden, i)) continue;
    int rc;
    if ((rc = force_push(o, 0, i))) return rc;
    bit_set(o->bits, i);
    size_t b1 = cell_index(o->cres, c[0] / BLOCK, c[1] / BLOCK, c[2] / BLOCK);
    if (!o->coarse[b1]) {
      if ((rc = force_push(o, 1, b1))) return rc;
      o->coarse[b1] = 1;
    }
    size_t b2 = cell_index(o->cres2, c[0] / BLOCK2, c[1] / BLOCK2, c[2] / BLOCK2);
    if (!o->coarse2[b2]) {
      if ((rc = force_push(o, 2, b2))) return rc;
      o->coarse2[b2] = 1;
    }
  }
  return ST_OK;
}

void st_occ_unforce(st_occupancy *o) {
  const size_t mask = ((size_t)1 << FORCE_SHIFT) - 1;
  for (size_t k = 0; k < o->nforced; k++) {
    size_t e = o->forced[k], level = e >> FORCE_SHIFT, idx = e & mask;
    if (level == 0)
      o->bits[idx >> 6] &= ~((uint64_t)1 << (idx & 63));
    else if (level == 1)
      o->coarse[idx] = 0;
    else
      o->coarse2[idx] = 0;
  }
  o->nforced = 0;
}

void st_occ_set_mean_clamp(st_occupancy *o, int on) { o->no_mean_clamp = !on; }

void st_occ_mark_visible(st_occupancy *o, const uint8_t *visible) {
  size_t nwords = (o->ncells + 63) / 64;
  memset(o->hidden, 0, nwords * sizeof *o->hidden);
  if (visible) {
    for (size_t i = 0; i < o->ncells; i++)
      if (!visible[i]) {
        bit_set(o->hidden, i);
        o->density[i] = 0.f;
        o->bits[i >> 6] &= ~((uint64_t)1 << (i & 63));
      }
  }
  rebuild_coarse(o);
}

int st_occ_cell_occupied(const st_occupancy *o, int ix, int iy, int iz) {
  if (ix < 0 || iy < 0 || iz < 0 || ix >= o->res || iy >= o->res || iz >= o->res) return 0;
  return bit_get(o->bits, cell_index(o->res, ix, iy, iz));
}

int st_occ_is_occupied(const st_occupancy *o, float gx, float gy, float gz) {
  int c[3];
  if (!point_cell(o->res, gx, gy, gz, c)) return 0;
  return bit_get(o->bits, cell_index(o->res, c[0], c[1], c[2]));
}

double st_occ_fraction(const st_occupancy *o) {
  size_t cnt = 0, nwords = (o->ncells + 63) / 64;
  for (size_t w = 0; w < nwords; w++) cnt += (size_t)__builtin_popcountll(o->bits[w]);
  return (double)cnt / (double)o->ncells;
}

int st_occ_update_fn(st_occupancy *o, st_occ_density_fn fn, void *ctx, st_rng *rng, float decay, float threshold,
                     double fraction) {
  if (!fn || !rng) return st_error_set(ST_ERR_ARG, "occupancy update: no density function or rng");
  if (!(decay >= 0.f && decay <= 1.f)) return st_error_set(ST_ERR_ARG, "occupancy update: decay %g outside [0,1]", decay);
  size_t B = o->batch;
  float *buf = malloc(B * 4 * sizeof *buf);
  size_t *idx = malloc(B * sizeof *idx);
  if (!buf || !idx) {
    free(buf);
    free(idx);
    return st_error_set(ST_ERR_NOMEM, "occupancy update: out of memory for a batch of %zu", B);
  }
  float *gx = buf, *gy = buf + B, *gz = buf + 2 * B, *sig = buf + 3 * B;
  int res = o->res;
  float inv = 1.0f / (float)res;
  int rc = ST_OK;
  size_t nb = 0;
  /* Cells are visited in index order and every random draw comes from `rng`
   * serially, so the result depends only on the seed. */
  for (size_t i = 0; i <= o->ncells; i++) {
    if (i < o->ncells) {
      if (bit_get(o->hidden, i)) continue;
      int take = fraction >= 1.0 || bit_get(o->bits, i) || (double)st_rng_f32(rng) < fraction;
      if (!take) {
        o->density[i] *= decay;
        continue;
      }
      int ix = (int)(i % (size_t)res), iy = (int)((i / (size_t)res) % (size_t)res);
      int iz = (int)(i / ((size_t)res * (size_t)res));
      float ux = st_rng_f32(rng), uy = st_rng_f32(rng), uz = st_rng_f32(rng);
      gx[nb] = ((float)ix + ux) * inv;
      gy[nb] = ((float)iy + uy) * inv;
      gz[nb] = ((float)iz + uz) * inv;
      idx[nb++] = i;
      if (nb < B) continue;
    }
    if (nb == 0) continue;
    rc = fn(ctx, nb, gx, gy, gz, sig);
    if (rc) {
      st_error_wrap(rc, "occupancy update");
      break;
    }
    for (size_t k = 0; k < nb; k++) {
      float s = sig[k];
      if (isnan(s)) {
        rc = st_error_set(ST_ERR_NUMERIC, "occupancy update: density NaN at grid point (%g, %g, %g)", gx[k], gy[k],
                          gz[k]);
        break;
      }
      if (s < 0.f) s = 0.f;
      if (s > 3.0e38f) s = 3.0e38f;
      float d = o->density[idx[k]] * decay;
      o->density[idx[k]] = s > d ? s : d;
    }
    if (rc) break;
    nb = 0;
  }
  free(buf);
  free(idx);
  if (rc) return rc;
  o->nupdates++;
  st_occ_rebuild_bits(o, threshold);
  return ST_OK;
}

/* ------------------------------------------------------------------------ */
/* Marcher                                                                  */

void st_march_config_default(st_march_config *c) {
  /* instant-ngp: sqrt(3)/1024 for a unit cube; our box [-1,1]^3 is twice as wide */
  c->dt_min = 1.7320508f / 1024.f * 2.f;
  c->cone_angle = 1.f / 256.f;
  c->max_samples_per_ray = 1024;
  c->jitter = 1;
}

void st_samples_init(st_samples *s) { memset(s, 0, sizeof *s); }

void st_samples_free(st_samples *s) {
  free(s->ray_start);
  free(s->t0);
  free(s->t1);
  free(s->gx);
  free(s->gy);
  free(s->gz);
  free(s->ray_index);
  memset(s, 0, sizeof *s);
}

void st_occ_contract(double x, double y, double z, double g[3]) {
  double m = fmax(fabs(x), fmax(fabs(y), fabs(z)));
  double s = m <= 1.0 ? 1.0 : (2.0 - 1.0 / m) / m;
  g[0] = (x * s + 2.0) * 0.25;
  g[1] = (y * s + 2.0) * 0.25;
  g[2] = (z * s + 2.0) * 0.25;
}

typedef struct {
  double o[3], d[3];
} ray_t;

/* Where the ray is at t: grid point, dg/dt (Jacobian of the contraction
 * times d, divided by 4), cell, and whether we are in the linear box. */
typedef struct {
  double g[3], v[3];
  int c[3];
  int inner;
  double m, dm; /* |x|_inf and its derivative along the ray */
  double t, x[3];
  int ka;       /* dominant axis of |x|_inf */
  double sa;    /* sign of x[ka] */
} loc_t;

static void locate(const ray_t *r, int res, double t, loc_t *L) {
  double x[3];
  for (int k = 0; k < 3; k++) x[k] = r->o[k] + t * r->d[k];
  int ka = 0;
  double m = fabs(x[0]);
  if (fabs(x[1]) > m) m = fabs(x[1]), ka = 1;
  if (fabs(x[2]) > m) m = fabs(x[2]), ka = 2;
  L->m = m;
  L->t = t;
  L->x[0] = x[0], L->x[1] = x[1], L->x[2] = x[2];
  L->ka = ka;
  L->sa = x[ka] >= 0 ? 1.0 : -1.0;
  L->dm = L->sa * r->d[ka];
  if (m <= 1.0) {
    L->inner = 1;
    for (int k = 0; k < 3; k++) {
      L->g[k] = (x[k] + 2.0) * 0.25;
      L->v[k] = r->d[k] * 0.25;
    }
  } else {
    L->inner = 0;
    /* c = s(m) x with s = (2m - 1)/m^2;  dc/dt = s d + x s'(m) dm/dt,
     * s'(m) = 2(1 - m)/m^3, dm/dt = sign(x_a) d_a on the dominant axis a. */
    double s = (2.0 * m - 1.0) / (m * m);
    double sp = 2.0 * (1.0 - m) / (m * m * m);
    double dm = L->dm;
    for (int k = 0; k < 3; k++) {
      L->g[k] = (x[k] * s + 2.0) * 0.25;
      L->v[k] = (s * r->d[k] + x[k] * sp * dm) * 0.25;
    }
  }
  for (int k = 0; k < 3; k++) {
    double f = floor(L->g[k] * res);
    int ci = f < 0 ? 0 : (f >= res ? res - 1 : (int)f);
    L->c[k] = ci;
  }
}

/* Smallest root of A t^2 + B t + C = 0 above tmin (INFINITY if none). */
static double first_root(double A, double B, double C, double tmin) {
  double best = INFINITY;
  double scale = fabs(A) + fabs(B) + fabs(C);
  if (scale == 0) return best;
  if (fabs(A) <= 1e-14 * scale) {
    if (B != 0) {
      double t = -C / B;
      if (t > tmin) best = t;
    }
    return best;
  }
  double disc = B * B - 4 * A * C;
  if (disc < 0) return best;
  /* cancellation-free pair of roots */
  double q = -0.5 * (B + copysign(sqrt(disc), B));
  double r1 = q / A, r2 = q != 0 ? C / q : r1;
  if (r1 > tmin && r1 < best) best = r1;
  if (r2 > tmin && r2 < best) best = r2;
  return best;
}

/* Exit from a block of the shell, exactly.  While the dominant axis a (and
 * its sign) of |x|_inf stays the same, m = sa (o_a + t d_a) is linear in t, so
 * c_a = sa (2 - 1/m) crosses a face value at a closed-form t, and c_j =
 * (2m - 1) x_j / m^2 = C is the quadratic (2m - 1) x_j - C m^2 = 0.  The
 * segment ends where another axis takes over (|x_j| = m, linear) or the ray
 * enters the unit box (m = 1); the march then simply locates again. */
static double shell_exit(const ray_t *r, const loc_t *L, int res, int S) {
  int a = L->ka;
  double sa = L->sa, t0 = L->t;
  double p = sa * r->o[a], q = sa * r->d[a]; /* m(t) = p + q t */
  double best = INFINITY;
  /* segment end: m = 1 */
  if (q < 0) {
    double t = (1.0 - p) / q;
    if (t > t0) best = fmin(best, t);
  }
  for (int j = 0; j < 3; j++) {
    int b0 = (L->c[j] / S) * S;
    double faces[2] = {4.0 * b0 / res - 2.0, 4.0 * (b0 + S) / res - 2.0};
    if (j == a) {
      for (int f = 0; f < 2; f++) {
        double cm = sa * faces[f]; /* 2 - 1/m at the face */
        if (!(cm > 1.0 && cm < 2.0) || q == 0) continue;
        double m = 1.0 / (2.0 - cm), t = (m - p) / q;
        if (t > t0) best = fmin(best, t);
      }
      continue;
    }
    double o = r->o[j], d = r->d[j];
    for (int f = 0; f < 2; f++) {
      double C = faces[f];
      double A = 2 * q * d - C * q * q;
      double B = (2 * p - 1) * d + 2 * q * o - 2 * C * p * q;
      double D = (2 * p - 1) * o - C * p * p;
      best = fmin(best, first_root(A, B, D, t0));
    }
    /* axis switch: x_j = m or x_j = -m */
    if (d - q != 0) {
      double t = (p - o) / (d - q);
      if (t > t0) best = fmin(best, t);
    }
    if (d + q != 0) {
      double t = -(p + o) / (d + q);
      if (t > t0) best = fmin(best, t);
    }
  }
  return best - t0;
}

/* Ray distance from L to the exit of its block of `S` cells (S = 1: the
 * cell).  In the unit box the map is linear (slab test, also bounded by the
 * box exit where the map changes); in the shell see shell_exit. */
static double exit_dist(const ray_t *r, const loc_t *L, int res, int S) {
  if (!L->inner) {
    double e = shell_exit(r, L, res, S);
    return e > 0 ? e : 0;
  }
  double best = INFINITY;
  for (int k = 0; k < 3; k++) {
    int b0 = (L->c[k] / S) * S;
    double lo = (double)b0 / res, hi = (double)(b0 + S) / res;
    double v = L->v[k];
    if (v > 0) best = fmin(best, (hi - L->g[k]) / v);
    else if (v < 0) best = fmin(best, (lo - L->g[k]) / v);
  }
  /* the linear map ends at the unit box */
  for (int k = 0; k < 3; k++) {
    double d = r->d[k];
    if (d > 0) best = fmin(best, (0.75 - L->g[k]) / (d * 0.25));
    else if (d < 0) best = fmin(best, (0.25 - L->g[k]) / (d * 0.25));
  }
  return best > 0 ? best : 0;
}

/* Ray step at t with local state L (see the file comment). */
static double step_len(const st_march_config *c, const loc_t *L, int res, double t) {
  double cone = t * (double)c->cone_angle;
  if (L->inner) {
    double dmax = 4.0 / res;
    double dt = cone > c->dt_min ? cone : c->dt_min;
    return dt < dmax ? dt : dmax;
  }
  double sp = sqrt(L->v[0] * L->v[0] + L->v[1] * L->v[1] + L->v[2] * L->v[2]); /* grid units per t */
  double lo = sp > 0 ? SHELL_STEP_CELLS / res / sp : T_MAX;
  double hi = 2.0 * lo;
  double dt = cone < lo ? lo : (cone > hi ? hi : cone);
  return dt > c->dt_min ? dt : c->dt_min;
}

static inline double nudge(double t) { return 1e-7 * (1.0 + fabs(t)); }

/* The outermost cell layer stands for infinity and is never sampled. */
static inline int outer_layer(const loc_t *L, int res) {
  for (int k = 0; k < 3; k++)
    if (L->c[k] == 0 || L->c[k] == res - 1) return 1;
  return 0;
}

static inline int occupied_at(const st_occupancy *o, const loc_t *L) {
  return bit_get(o->bits, cell_index(o->res, L->c[0], L->c[1], L->c[2]));
}
static inline int block_occupied(const st_occupancy *o, const loc_t *L) {
  return o->coarse[cell_index(o->cres, L->c[0] / BLOCK, L->c[1] / BLOCK, L->c[2] / BLOCK)];
}
static inline int block2_occupied(const st_occupancy *o, const loc_t *L) {
  return o->coarse2[cell_index(o->cres2, L->c[0] / BLOCK2, L->c[1] / BLOCK2, L->c[2] / BLOCK2)];
}

typedef struct {
  float *t0, *t1, *gx, *gy, *gz;
  uint32_t *ri;
} sink_t;

/* What a cell's exit depends on: the cell, and in the shell the dominant
 * axis and its sign, whose switch also ends a segment (shell_exit). */
typedef struct {
  int c[3], ka;
  double sa;
  int inner;
} cell_key;

static inline int same_key(const cell_key *k, const loc_t *L) {
  return k->c[0] == L->c[0] && k->c[1] == L->c[1] && k->c[2] == L->c[2] && k->inner == L->inner &&
         (L->inner || (k->ka == L->ka && k->sa == L->sa));
}
static inline void set_key(cell_key *k, const loc_t *L) {
  k->c[0] = L->c[0], k->c[1] = L->c[1], k->c[2] = L->c[2];
  k->ka = L->ka, k->sa = L->sa, k->inner = L->inner;
}

/* Marches one ray; writes up to cap samples into sink at offset `off` when
 * sink is non-NULL; returns the count.  Pass 1 (count) and pass 2 (fill) run
 * the identical computation, including the per-ray random stream. */
static int64_t march_one(const st_occupancy *o, const st_march_config *c, const ray_t *r, double near, double far,
                         uint64_t seed, size_t ray, const sink_t *sink, int64_t off, int64_t cap, double *t_first) {
  int res = o->res;
  /* Pass 2 resumes where pass 1 emitted its first sample: no random draw
   * happens before it, so the state there is (t, not in a run, fresh rng). */
  double t = sink ? *t_first : (near > 0 ? near : 0.0);
  double tend = far < T_MAX ? far : T_MAX;
  if (!(t < tend) || cap == 0) return 0;
  st_rng rng;
  st_rng_seed(&rng, seed, (uint64_t)ray);
  int64_t n = 0;
  int in_run = 0;
  /* guard against float pathologies: far more iterations than any real ray */
  long guard = 64L * res + 8L * (long)cap + 1024;
  if (!sink) *t_first = INFINITY;
  loc_t L, L2;
  cell_key ck = {{-1, -1, -1}, -1, 0, 0};
  double te_kept = 0.0;
  while (t < tend && n < cap && guard-- > 0) {
    locate(r, res, t + nudge(t), &L);
    int outer = outer_layer(&L, res);
    /* |o + t d|_inf is convex in t: once it grows in the outer layer the ray
     * never comes back, contracted space has saturated. */
    if (outer && L.dm >= 0) break;
    if (outer || !occupied_at(o, &L)) {
      in_run = 0;
      int S = outer ? BLOCK : !block2_occupied(o, &L) ? BLOCK2 : !block_occupied(o, &L) ? BLOCK : 1;
      double dt = exit_dist(r, &L, res, S);
      /* an exit that is only a segment end (axis switch, box entry) lands
       * in the same cell again: fine, the nudge guarantees progress */
      t = t + nudge(t) + dt;
      continue;
    }
    double dt = step_len(c, &L, res, t);
    if (!in_run) {
      in_run = 1;
      if (c->jitter) dt *= 1.0 - (double)st_rng_f32(&rng) * 0.999;
    }
    double t1 = t + dt;
    if (t1 > tend) t1 = tend;
    /* clip at the first empty cell within [t, t1].  A cell holds several
     * samples (~9 at dt_min in the box), so its exit is computed once and
     * kept with the cell's key while it lies ahead (in the shell a ray can
     * leave a cell and come back to it); not before the ray's first sample,
     * so that pass 2, which starts there with nothing kept, computes what
     * pass 1 did. */
    double te;
    if (n > 0 && te_kept > t + nudge(t) && same_key(&ck, &L)) {
      te = te_kept;
    } else {
      te = t + nudge(t) + exit_dist(r, &L, res, 1);
      set_key(&ck, &L), te_kept = te;
    }
    for (int it = 0; te < t1 && it < 64; it++) {
      locate(r, res, te + nudge(te), &L2);
      if (outer_layer(&L2, res) || !occupied_at(o, &L2)) {
        t1 = te;
        break;
      }
      te = te + nudge(te) + exit_dist(r, &L2, res, 1);
      set_key(&ck, &L2), te_kept = te;
    }
    if (t1 > t) {
      if (n == 0 && !sink) *t_first = t;
      if (sink) {
        int64_t j = off + n;
        double tm = 0.5 * (t + t1), g[3];
        st_occ_contract(r->o[0] + tm * r->d[0], r->o[1] + tm * r->d[1], r->o[2] + tm * r->d[2], g);
        sink->t0[j] = (float)t;
        sink->t1[j] = (float)t1;
        sink->gx[j] = (float)g[0];
        sink->gy[j] = (float)g[1];
        sink->gz[j] = (float)g[2];
        sink->ri[j] = (uint32_t)ray;
      }
      n++;
    }
    t = t1 > t ? t1 : t + nudge(t);
  }
  return n;
}

static int grow(void **p, size_t elem, size_t n) {
  void *q = realloc(*p, elem * (n ? n : 1));
  if (!q) return -1;
  *p = q;
  return 0;
}

/* Sample arrays for at least ns samples; the arrays that did grow stay owned
 * by s on failure (-1). */
static int reserve_samples(st_samples *s, size_t ns) {
  if (s->cap_samples >= ns) return 0;
  size_t cap = ns + ns / 4 + 1024;
  if (grow((void **)&s->t0, sizeof(float), cap) || grow((void **)&s->t1, sizeof(float), cap) ||
      grow((void **)&s->gx, sizeof(float), cap) || grow((void **)&s->gy, sizeof(float), cap) ||
      grow((void **)&s->gz, sizeof(float), cap) || grow((void **)&s->ray_index, sizeof(uint32_t), cap))
    return -1;
  s->cap_samples = cap;
  return 0;
}

int st_march_rays(const st_occupancy *o, const st_march_config *c, size_t nrays, const float *ox, const float *oy,
                  const float *oz, const float *dx, const float *dy, const float *dz, const float *near,
                  const float *far, st_rng *rng, st_samples *out) {
  if (!o || !c || !out || !rng) return st_error_set(ST_ERR_ARG, "march: NULL argument");
  if (nrays > UINT32_MAX) return st_error_set(ST_ERR_ARG, "march: %zu rays exceed the 32-bit ray index", nrays);
  if (nrays && (!ox || !oy || !oz || !dx || !dy || !dz || !near || !far))
    return st_error_set(ST_ERR_ARG, "march: NULL ray array");
  if (!(c->dt_min > 0.f) || !(c->cone_angle >= 0.f) || c->max_samples_per_ray < 0)
    return st_error_set(ST_ERR_ARG, "march: invalid config (dt_min %g, cone %g, max samples %d)", c->dt_min,
                        c->cone_angle, c->max_samples_per_ray);
  for (size_t i = 0; i < nrays; i++) {
    if (!isfinite(ox[i]) || !isfinite(oy[i]) || !isfinite(oz[i]) || !isfinite(dx[i]) || !isfinite(dy[i]) ||
        !isfinite(dz[i]) || isnan(near[i]) || isnan(far[i]))
      return st_error_set(ST_ERR_RANGE, "march: ray %zu has a non-finite origin, direction or near/far", i);
  }
  /* on any error below `out` holds no samples (its buffers stay owned) */
  out->nrays = 0;
  out->nsamples = 0;
  /* one draw from the caller's rng; every ray gets its own stream from it, so
   * the samples do not depend on the OpenMP schedule */
  uint64_t seed = ((uint64_t)st_rng_u32(rng) << 32) | st_rng_u32(rng);

  if (out->cap_rays < nrays + 1) {
    if (grow((void **)&out->ray_start, sizeof *out->ray_start, nrays + 1))
      return st_error_set(ST_ERR_NOMEM, "march: out of memory for %zu rays", nrays);
    out->cap_rays = nrays + 1;
  }
  int64_t *rs = out->ray_start;
  rs[0] = 0;
  long long nr = (long long)nrays;
  double *tf = malloc((nrays ? nrays : 1) * sizeof *tf);
  if (!tf) return st_error_set(ST_ERR_NOMEM, "march: out of memory for %zu rays", nrays);
  int64_t cap = c->max_samples_per_ray;
  /* Small chunks: the trainer's pre-pass marches 256 rays at a time and its
   * later rounds only the few still open, which chunks of 64 left to one
   * thread while the other waited (a ray costs microseconds, a chunk grab
   * far less).  The schedule does not change any sample. */
#pragma omp parallel for schedule(dynamic, 8)
  for (long long i = 0; i < nr; i++) {
    ray_t r = {{ox[i], oy[i], oz[i]}, {dx[i], dy[i], dz[i]}};
    rs[i + 1] = march_one(o, c, &r, near[i], far[i], seed, (size_t)i, NULL, 0, cap, &tf[i]);
  }
  for (size_t i = 0; i < nrays; i++) rs[i + 1] += rs[i];
  size_t ns = (size_t)rs[nrays];
  if (reserve_samples(out, ns)) {
    free(tf);
    return st_error_set(ST_ERR_NOMEM, "march: out of memory for %zu samples", ns);
  }
  sink_t sink = {out->t0, out->t1, out->gx, out->gy, out->gz, out->ray_index};
#pragma omp parallel for schedule(dynamic, 8)
  for (long long i = 0; i < nr; i++) {
    int64_t cnt = rs[i + 1] - rs[i];
    if (cnt == 0) continue; /* open water costs one pass only */
    ray_t r = {{ox[i], oy[i], oz[i]}, {dx[i], dy[i], dz[i]}};
    /* capped at the pass-1 count, so the buffers cannot overflow */
    int64_t got = march_one(o, c, &r, near[i], far[i], seed, (size_t)i, &sink, rs[i], cnt, &tf[i]);
    for (int64_t j = got; j < cnt; j++) { /* cannot happen; keep the arrays defined */
      int64_t k = rs[i] + j;
      sink.t0[k] = sink.t1[k] = j ? sink.t1[k - 1] : (float)tf[i];
      sink.gx[k] = sink.gy[k] = sink.gz[k] = 0.5f;
      sink.ri[k] = (uint32_t)i;
    }
  }
  free(tf);
  out->nrays = nrays;
  out->nsamples = ns;
  return ST_OK;
}

int st_samples_reserve(st_samples *s, size_t nrays, size_t nsamples) {
  if (s->cap_rays < nrays + 1) {
    if (grow((void **)&s->ray_start, sizeof *s->ray_start, nrays + 1))
      return st_error_set(ST_ERR_NOMEM, "samples: out of memory for %zu rays", nrays);
    s->cap_rays = nrays + 1;
  }
  if (reserve_samples(s, nsamples)) return st_error_set(ST_ERR_NOMEM, "samples: out of memory for %zu samples", nsamples);
  return ST_OK;
}

int st_samples_append(st_samples *dst, const st_samples *src, size_t nrays, uint32_t ray_offset) {
  if (nrays > src->nrays) return st_error_set(ST_ERR_ARG, "samples append: %zu rays of %zu", nrays, src->nrays);
  size_t add = (size_t)(src->ray_start[nrays] - src->ray_start[0]);
  size_t nr = dst->nrays + nrays, ns = dst->nsamples + add;
  if (dst->cap_rays < nr + 1) {
    size_t cap = nr + 1 + nr / 2;
    if (grow((void **)&dst->ray_start, sizeof *dst->ray_start, cap))
      return st_error_set(ST_ERR_NOMEM, "samples append: out of memory for %zu rays", nr);
    dst->cap_rays = cap;
  }
  if (reserve_samples(dst, ns)) return st_error_set(ST_ERR_NOMEM, "samples append: out of memory for %zu samples", ns);
  if (dst->nrays == 0) dst->ray_start[0] = 0;
  size_t o = dst->nsamples, s0 = (size_t)src->ray_start[0];
  memcpy(dst->t0 + o, src->t0 + s0, add * sizeof(float));
  memcpy(dst->t1 + o, src->t1 + s0, add * sizeof(float));
  memcpy(dst->gx + o, src->gx + s0, add * sizeof(float));
  memcpy(dst->gy + o, src->gy + s0, add * sizeof(float));
  memcpy(dst->gz + o, src->gz + s0, add * sizeof(float));
  for (size_t k = 0; k < add; k++) dst->ray_index[o + k] = src->ray_index[s0 + k] + ray_offset;
  for (size_t r = 0; r < nrays; r++)
    dst->ray_start[dst->nrays + r + 1] = (int64_t)o + (src->ray_start[r + 1] - (int64_t)s0);
  dst->nrays = nr;
  dst->nsamples = ns;
  return ST_OK;
}

void st_samples_truncate(st_samples *s, float *sigma, float t_min) {
  int64_t w = 0, start = s->nrays ? s->ray_start[0] : 0;
  for (size_t r = 0; r < s->nrays; r++) {
    int64_t end = s->ray_start[r + 1];
    s->ray_start[r] = w;
    double tau = 0.0; /* optical depth before the sample */
    double lim = t_min > 0.f ? -log((double)t_min) : INFINITY;
    for (int64_t i = start; i < end; i++) {
      if (tau > lim) break; /* exp(-tau) < t_min */
      if (w != i) {
        s->t0[w] = s->t0[i];
        s->t1[w] = s->t1[i];
        s->gx[w] = s->gx[i];
        s->gy[w] = s->gy[i];
        s->gz[w] = s->gz[i];
        s->ray_index[w] = s->ray_index[i];
        sigma[w] = sigma[i];
      }
      double st = (double)sigma[i] * ((double)s->t1[i] - (double)s->t0[i]);
      if (st > 0) tau += st;
      w++;
    }
    start = end;
  }
  if (s->nrays) s->ray_start[s->nrays] = w;
  s->nsamples = (size_t)w;
}
