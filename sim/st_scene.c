#include "sim/st_scene.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "mesh/st_meshio.h"
#include "sim/st_bvh.h"

enum { MAT_SAND = 0, MAT_ROCK = 1, MAT_CORAL = 2, MAT_VCOLOR = 3 };

/* The spot kinds of the materials (albedo below): each shows where a value
 * noise exceeds its threshold (k_spot_th). */
enum { SPOT_PEBBLE, SPOT_SHELL, SPOT_PINK, SPOT_GREEN, SPOT_PIT, SPOT_CORAL, SPOT_KINDS };

struct st_scene {
  st_scene_kind kind;
  uint32_t seed;
  st_bvh *bvh;
  float *pos;      /* 3 per vertex */
  uint32_t *tris;  /* 3 per triangle */
  uint8_t *mat;    /* per triangle */
  uint8_t *pal;    /* per triangle: palette entry (coral colour) */
  float *vcol;     /* 3 per vertex, linear, mesh scenes with colours */
  size_t nv, nt, cap_v, cap_t;
  double lo[3], hi[3], median_z;
  double spot_mean[SPOT_KINDS]; /* mean coverage of each spot kind (spot_fill) */
};

/* ---------- hashing and band-limited value noise ---------- */

static inline uint32_t hash4(int32_t x, int32_t y, int32_t z, uint32_t s) {
  uint32_t h = s * 0x9E3779B1u;
  h ^= (uint32_t)x * 0x85EBCA77u;
  h = (h << 13) | (h >> 19);
  h ^= (uint32_t)y * 0xC2B2AE3Du;
  h = (h << 13) | (h >> 19);
  h ^= (uint32_t)z * 0x27D4EB2Fu;
  h ^= h >> 15;
  h *= 0x2C1B3C6Du;
  h ^= h >> 12;
  h *= 0x297A2D39u;
  h ^= h >> 15;
  return h;
}

static inline double fade5(double t) { return t * t * t * (t * (t * 6 - 15) + 10); }

/* Value noise in [0,1], C2-smooth interpolation of lattice hashes. */
static double vnoise(double x, double y, double z, uint32_t s) {
  if (!(fabs(x) < 1e6 && fabs(y) < 1e6 && fabs(z) < 1e6)) return 0.5;
  double fx = floor(x), fy = floor(y), fz = floor(z);
  int32_t ix = (int32_t)fx, iy = (int32_t)fy, iz = (int32_t)fz;
  double tx = fade5(x - fx), ty = fade5(y - fy), tz = fade5(z - fz);
  double c[8];
  for (int k = 0; k < 8; k++)
    c[k] = (hash4(ix + (k & 1), iy + ((k >> 1) & 1), iz + ((k >> 2) & 1), s) >> 8) * (1.0 / 16777216.0);
  double x00 = c[0] + (c[1] - c[0]) * tx, x10 = c[2] + (c[3] - c[2]) * tx;
  double x01 = c[4] + (c[5] - c[4]) * tx, x11 = c[6] + (c[7] - c[6]) * tx;
  double y0 = x00 + (x10 - x00) * ty, y1 = x01 + (x11 - x01) * ty;
  return y0 + (y1 - y0) * tz;
}

/* How much of a feature of wavelength lambda survives a pixel footprint w:
 * 0 below 2 footprints (it would alias), 1 above 4, linear between. */
static inline double band(double lambda, double w) {
  double r = lambda / (2.0 * w) - 1.0;
  return r <= 0 ? 0 : (r >= 1 ? 1 : r);
}

/* Fractal sum of value noise, each octave faded by band(); about [-1,1]. */
static double fbm(const double p[3], double f0, int octaves, double gain, double w, uint32_t s) {
  double sum = 0, amp = 1, norm = 0, f = f0;
  for (int k = 0; k < octaves; k++) {
    double b = band(1.0 / f, w);
    if (b > 0) sum += amp * b * (2.0 * vnoise(p[0] * f, p[1] * f, p[2] * f, s + 7919u * (uint32_t)k) - 1.0);
    norm += amp;
    amp *= gain;
    f *= 2.0;
  }
  return sum / norm;
}

static inline double smooth(double a, double b, double x) {
  double t = (x - a) / (b - a);
  t = t < 0 ? 0 : (t > 1 ? 1 : t);
  return t * t * (3 - 2 * t);
}

/* thresholds per spot kind; a spot's edge is SPOT_EDGE of noise wide */
static const double k_spot_th[SPOT_KINDS] = {0.66, 0.72, 0.60, 0.64, 0.68, 0.58};
#define SPOT_EDGE 0.06

static inline double spot_value(double th, double v) { return smooth(th, th + SPOT_EDGE, v); }

/* Mean coverage of each spot kind: the average of spot_value over the value
 * noise's distribution.  A pixel integrates the albedo over its footprint,
 * so a spot pattern finer than the footprint must fade to this mean for a
 * surface point to keep its average colour at every range: with a fixed
 * 0.08 (sessions 1-11) the spots' true 12-31% coverage faded to 8% between
 * 2 and 5 m and the average albedo changed with range, which a medium fit
 * can read as attenuation (docs/simulator.md; it was not what biases the
 * fitted coefficients, docs/training.md).  Estimated on 2^18
 * points of a low-discrepancy sequence over 2^18 lattice cells: the
 * spread of spot_value is below 0.5, so the error is about 1e-3. */
static void spot_fill(st_scene *s) {
  const int n = 1 << 18;
  double sum[SPOT_KINDS] = {0};
  /* R3 sequence (Roberts): quasi-random fractional positions */
  const double a1 = 0.8191725133961645, a2 = 0.6710436067037893, a3 = 0.5497004779019703;
  for (int i = 0; i < n; i++) {
    double x = 64.0 * fmod(0.5 + a1 * i, 1.0), y = 64.0 * fmod(0.5 + a2 * i, 1.0), z = 64.0 * fmod(0.5 + a3 * i, 1.0);
    double v = vnoise(x, y, z, 0x5907u);
    for (int k = 0; k < SPOT_KINDS; k++) sum[k] += spot_value(k_spot_th[k], v);
  }
  for (int k = 0; k < SPOT_KINDS; k++) s->spot_mean[k] = sum[k] / n;
}

/* Blobs where the noise exceeds a threshold; under the footprint limit they
 * fade to their mean coverage so far surfaces average instead of aliasing. */
static double spots(const st_scene *sc, const double p[3], double f, int kind, double w, uint32_t s) {
  double b = band(1.0 / f, w);
  double mean = sc->spot_mean[kind];
  if (b <= 0) return mean;
  double v = spot_value(k_spot_th[kind], vnoise(p[0] * f, p[1] * f, p[2] * f, s));
  return b * v + (1 - b) * mean;
}

static inline void mix3(double c[3], const double t[3], double a) {
  for (int k = 0; k < 3; k++) c[k] += (t[k] - c[k]) * a;
}

static const double k_palette[6][3] = {{0.85, 0.42, 0.18}, {0.55, 0.28, 0.62}, {0.82, 0.74, 0.28},
                                       {0.88, 0.40, 0.52}, {0.20, 0.62, 0.55}, {0.90, 0.86, 0.78}};

static void albedo(const st_scene *sc, int mat, int pal, const double p[3], double w, uint32_t s, double c[3]) {
  switch (mat) {
  case MAT_SAND: {
    static const double base[3] = {0.62, 0.55, 0.40}, pebble[3] = {0.16, 0.14, 0.12}, shell[3] = {0.92, 0.90, 0.84},
                        algae[3] = {0.22, 0.40, 0.18};
    double n = fbm(p, 1.0, 7, 0.62, w, s + 11);
    for (int k = 0; k < 3; k++) c[k] = base[k] * (1.0 + 0.45 * n);
    mix3(c, algae, 0.6 * smooth(0.58, 0.72, vnoise(p[0] * 0.4, p[1] * 0.4, p[2] * 0.4, s + 13)));
    mix3(c, pebble, 0.85 * spots(sc, p, 7.0, SPOT_PEBBLE, w, s + 17));
    mix3(c, shell, 0.75 * spots(sc, p, 13.0, SPOT_SHELL, w, s + 19));
    break;
  }
  case MAT_ROCK: {
    static const double base[3] = {0.36, 0.33, 0.29}, pink[3] = {0.78, 0.36, 0.48}, green[3] = {0.26, 0.50, 0.20},
                        pit[3] = {0.06, 0.06, 0.06};
    double n = fbm(p, 2.0, 6, 0.6, w, s + 23);
    for (int k = 0; k < 3; k++) c[k] = base[k] * (1.0 + 0.6 * n);
    mix3(c, pink, 0.85 * spots(sc, p, 5.0, SPOT_PINK, w, s + 29));
    mix3(c, green, 0.75 * spots(sc, p, 9.0, SPOT_GREEN, w, s + 31));
    mix3(c, pit, 0.7 * spots(sc, p, 20.0, SPOT_PIT, w, s + 37));
    break;
  }
  case MAT_CORAL:
  default: {
    const double *base = k_palette[pal % 6];
    double n = fbm(p, 4.0, 5, 0.6, w, s + 41);
    for (int k = 0; k < 3; k++) c[k] = base[k] * (1.0 + 0.4 * n);
    double dark[3] = {base[0] * 0.25, base[1] * 0.25, base[2] * 0.25};
    mix3(c, dark, 0.85 * spots(sc, p, 26.0, SPOT_CORAL, w, s + 43));
    break;
  }
  }
  for (int k = 0; k < 3; k++) c[k] = c[k] < 0.02 ? 0.02 : (c[k] > 0.95 ? 0.95 : c[k]);
}

/* Lambertian light from above with an ambient term: view independent. */
static double shade(const double n[3]) {
  static const double L[3] = {0.2873478855663454, -0.2394565713052878, 0.9273618495495703}; /* (.3,-.25,1)/|.| */
  double d = n[0] * L[0] + n[1] * L[1] + n[2] * L[2];
  return 0.35 + 0.65 * (d > 0 ? d : 0);
}

/* ---------- geometry building ---------- */

static int grow(st_scene *s, size_t add_v, size_t add_t) {
  if (s->nv + add_v > s->cap_v) {
    size_t nc = s->cap_v ? s->cap_v : 4096;
    while (nc < s->nv + add_v) nc *= 2;
    float *p = realloc(s->pos, nc * 3 * sizeof *p);
    if (!p) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    s->pos = p;
    s->cap_v = nc;
  }
  if (s->nt + add_t > s->cap_t) {
    size_t nc = s->cap_t ? s->cap_t : 4096;
    while (nc < s->nt + add_t) nc *= 2;
    uint32_t *t = realloc(s->tris, nc * 3 * sizeof *t);
    if (!t) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    s->tris = t;
    uint8_t *m = realloc(s->mat, nc);
    if (!m) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    s->mat = m;
    uint8_t *q = realloc(s->pal, nc);
    if (!q) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    s->pal = q;
    s->cap_t = nc;
  }
  return ST_OK;
}

static double seabed_height(double x, double y, uint32_t s) {
  double h = 0.22 * (vnoise(x * 0.22, y * 0.22, 0.5, s + 101) - 0.5);
  h += 0.08 * (vnoise(x * 0.9, y * 0.9, 1.5, s + 103) - 0.5);
  h += 0.025 * (vnoise(x * 3.1, y * 3.1, 2.5, s + 107) - 0.5);
  return h;
}

/* Unit icosphere with `levels` midpoint subdivisions.  Shared edges are not
 * merged: both copies of a midpoint are computed from the same endpoints in
 * the same floating-point operations, and the deformation is a function of
 * position, so the instances stay watertight. */
static int icosphere(int levels, double **vout, size_t *nvo) {
  static const double t = 1.618033988749895;
  double base[12][3] = {{-1, t, 0}, {1, t, 0}, {-1, -t, 0}, {1, -t, 0}, {0, -1, t}, {0, 1, t},
                        {0, -1, -t}, {0, 1, -t}, {t, 0, -1}, {t, 0, 1}, {-t, 0, -1}, {-t, 0, 1}};
  static const int f[20][3] = {{0, 11, 5}, {0, 5, 1}, {0, 1, 7}, {0, 7, 10}, {0, 10, 11}, {1, 5, 9}, {5, 11, 4},
                               {11, 10, 2}, {10, 7, 6}, {7, 1, 8}, {3, 9, 4}, {3, 4, 2}, {3, 2, 6}, {3, 6, 8},
                               {3, 8, 9}, {4, 9, 5}, {2, 4, 11}, {6, 2, 10}, {8, 6, 7}, {9, 8, 1}};
  size_t nt = 20;
  double *v = malloc(nt * 9 * sizeof *v);
  if (!v) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
  for (size_t i = 0; i < 20; i++)
    for (int j = 0; j < 3; j++) {
      double *b = base[f[i][j]];
      double l = sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2]);
      for (int k = 0; k < 3; k++) v[9 * i + 3 * j + k] = b[k] / l;
    }
  for (int lev = 0; lev < levels; lev++) {
    double *nvv = malloc(nt * 4 * 9 * sizeof *nvv);
    if (!nvv) {
      free(v);
      return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    }
    for (size_t i = 0; i < nt; i++) {
      const double *a = &v[9 * i], *b = a + 3, *c = a + 6;
      double m[3][3];
      const double *pairs[3][2] = {{a, b}, {b, c}, {c, a}};
      for (int e = 0; e < 3; e++) {
        const double *p = pairs[e][0], *q = pairs[e][1];
        /* Order the endpoints so both faces sharing the edge compute the
         * same bits. */
        if (memcmp(p, q, 3 * sizeof(double)) > 0) {
          const double *tmp = p;
          p = q;
          q = tmp;
        }
        double s[3] = {p[0] + q[0], p[1] + q[1], p[2] + q[2]};
        double l = sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
        for (int k = 0; k < 3; k++) m[e][k] = s[k] / l;
      }
      const double *out[4][3] = {{a, m[0], m[2]}, {m[0], b, m[1]}, {m[2], m[1], c}, {m[0], m[1], m[2]}};
      for (int o = 0; o < 4; o++)
        for (int j = 0; j < 3; j++) memcpy(&nvv[9 * (4 * i + o) + 3 * j], out[o][j], 3 * sizeof(double));
    }
    free(v);
    v = nvv;
    nt *= 4;
  }
  *vout = v;
  *nvo = nt;
  return ST_OK;
}

typedef struct {
  double c[3], ax[3], yaw, R;
  int coral;
  uint32_t s;
} blob;

static void blob_point(const blob *b, const double u[3], float out[3]) {
  double r;
  if (b->coral) {
    r = b->R * (0.82 + 0.32 * fabs(2 * vnoise(u[0] * 3 + 10, u[1] * 3, u[2] * 3, b->s) - 1));
  } else {
    r = b->R * (1 + 0.3 * (2 * vnoise(u[0] * 1.3, u[1] * 1.3 + 5, u[2] * 1.3, b->s) - 1) +
                0.08 * (2 * vnoise(u[0] * 4, u[1] * 4, u[2] * 4 + 3, b->s + 1) - 1));
  }
  double x = u[0] * r * b->ax[0], y = u[1] * r * b->ax[1], z = u[2] * r * b->ax[2];
  double cy = cos(b->yaw), sy = sin(b->yaw);
  out[0] = (float)(b->c[0] + cy * x - sy * y);
  out[1] = (float)(b->c[1] + sy * x + cy * y);
  out[2] = (float)(b->c[2] + z);
}

static int add_blob(st_scene *s, const blob *b, const double *sphere, size_t snt, int pal) {
  int rc = grow(s, 3 * snt, snt);
  if (rc) return rc;
  for (size_t i = 0; i < snt; i++) {
    for (int j = 0; j < 3; j++) {
      blob_point(b, &sphere[9 * i + 3 * j], &s->pos[3 * (s->nv + j)]);
      s->tris[3 * s->nt + j] = (uint32_t)(s->nv + j);
    }
    s->mat[s->nt] = b->coral ? MAT_CORAL : MAT_ROCK;
    s->pal[s->nt] = (uint8_t)pal;
    s->nv += 3;
    s->nt++;
  }
  return ST_OK;
}

static int cmp_float(const void *a, const void *b) {
  float x = *(const float *)a, y = *(const float *)b;
  return (x > y) - (x < y);
}

static int finish(st_scene *s) {
  int rc = st_bvh_build(&s->bvh, s->pos, s->nv, s->tris, s->nt);
  if (rc) return rc;
  st_bvh_bounds(s->bvh, s->lo, s->hi);
  float *z = malloc(s->nv * sizeof *z);
  if (!z) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
  for (size_t i = 0; i < s->nv; i++) z[i] = s->pos[3 * i + 2];
  qsort(z, s->nv, sizeof *z, cmp_float);
  s->median_z = z[s->nv / 2];
  free(z);
  return ST_OK;
}

int st_scene_create_reef(st_scene **out, uint64_t seed, double y0, double y1) {
  *out = NULL;
  if (!(isfinite(y0) && isfinite(y1) && y1 >= y0 && y1 - y0 < 1000))
    return st_error_set(ST_ERR_ARG, "reef: bad transect extent [%g, %g]", y0, y1);
  st_scene *s = calloc(1, sizeof *s);
  if (!s) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
  spot_fill(s);
  s->kind = ST_SCENE_REEF;
  s->seed = (uint32_t)(seed ^ (seed >> 32));
  int rc = ST_OK;
  /* Seabed heightfield; 8 cm cells keep the triangle count moderate while
   * the texture carries the fine detail. */
  const double cell = 0.08, xa = -6.0, xb = 6.0, ya = y0 - 3.0, yb = y1 + 13.0;
  size_t nx = (size_t)ceil((xb - xa) / cell) + 1, ny = (size_t)ceil((yb - ya) / cell) + 1;
  rc = grow(s, nx * ny, 2 * (nx - 1) * (ny - 1));
  if (rc) goto fail;
  for (size_t j = 0; j < ny; j++)
    for (size_t i = 0; i < nx; i++) {
      double x = xa + (double)i * cell, y = ya + (double)j * cell;
      float *p = &s->pos[3 * (j * nx + i)];
      p[0] = (float)x, p[1] = (float)y, p[2] = (float)seabed_height(x, y, s->seed);
    }
  s->nv = nx * ny;
  for (size_t j = 0; j + 1 < ny; j++)
    for (size_t i = 0; i + 1 < nx; i++) {
      uint32_t a = (uint32_t)(j * nx + i), b = a + 1, c = a + (uint32_t)nx, d = c + 1;
      uint32_t q[6] = {a, b, d, a, d, c};
      for (int t = 0; t < 2; t++) {
        memcpy(&s->tris[3 * s->nt], &q[3 * t], 3 * sizeof(uint32_t));
        s->mat[s->nt] = MAT_SAND;
        s->pal[s->nt] = 0;
        s->nt++;
      }
    }
  double *big = NULL, *small = NULL;
  size_t nbig = 0, nsmall = 0;
  if ((rc = icosphere(3, &big, &nbig)) || (rc = icosphere(2, &small, &nsmall))) {
    free(big);
    goto fail;
  }
  st_rng rng;
  st_rng_seed(&rng, seed, 0x5eab);
  const double rx = 3.6, ra = y0 - 1.0, rb = y1 + 9.0;
  double area = 2 * rx * (rb - ra);
  size_t nrocks = (size_t)(area * 0.45), ncoral = (size_t)(area * 0.9);
  for (size_t i = 0; i < nrocks + ncoral && !rc; i++) {
    blob b;
    b.coral = i >= nrocks;
    b.c[0] = (2 * st_rng_f64(&rng) - 1) * rx;
    b.c[1] = ra + st_rng_f64(&rng) * (rb - ra);
    double u = st_rng_f64(&rng);
    b.R = b.coral ? 0.07 + 0.18 * u * u : 0.15 + 0.4 * u * u;
    b.ax[0] = 0.8 + 0.4 * st_rng_f64(&rng);
    b.ax[1] = 0.8 + 0.4 * st_rng_f64(&rng);
    b.ax[2] = b.coral ? 0.6 + 0.3 * st_rng_f64(&rng) : 0.45 + 0.35 * st_rng_f64(&rng);
    b.yaw = 6.283185307179586 * st_rng_f64(&rng);
    b.s = st_rng_u32(&rng);
    double g = seabed_height(b.c[0], b.c[1], s->seed);
    b.c[2] = g + (b.coral ? 0.1 : -0.25) * b.R * b.ax[2];
    int pal = (int)st_rng_below(&rng, 6);
    rc = b.coral || b.R < 0.25 ? add_blob(s, &b, small, nsmall, pal) : add_blob(s, &b, big, nbig, pal);
  }
  free(big);
  free(small);
  if (rc) goto fail;
  if ((rc = finish(s))) goto fail;
  *out = s;
  return ST_OK;
fail:
  st_scene_free(s);
  return rc;
}

int st_scene_create_flat(st_scene **out, uint64_t seed) {
  *out = NULL;
  st_scene *s = calloc(1, sizeof *s);
  if (!s) return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
  spot_fill(s);
  s->kind = ST_SCENE_FLAT;
  s->seed = (uint32_t)(seed ^ (seed >> 32));
  s->lo[0] = s->lo[1] = -1e30, s->hi[0] = s->hi[1] = 1e30;
  s->lo[2] = s->hi[2] = s->median_z = 0;
  *out = s;
  return ST_OK;
}

static inline double srgb_to_linear(double c) {
  return c <= 0.04045 ? c / 12.92 : pow((c + 0.055) / 1.055, 2.4);
}

int st_scene_create_mesh(st_scene **out, const char *path, uint64_t seed) {
  *out = NULL;
  st_mesh m;
  int rc = st_mesh_read(&m, path);
  if (rc) return rc;
  st_scene *s = calloc(1, sizeof *s);
  if (!s) {
    st_mesh_free(&m);
    return st_error_set(ST_ERR_NOMEM, "scene: out of memory");
  }
  spot_fill(s);
  s->kind = ST_SCENE_MESH;
  s->seed = (uint32_t)(seed ^ (seed >> 32));
  s->pos = m.positions, m.positions = NULL;
  s->tris = m.triangles, m.triangles = NULL;
  s->nv = s->cap_v = m.num_vertices;
  s->nt = s->cap_t = m.num_triangles;
  s->mat = malloc(s->nt);
  s->pal = calloc(s->nt, 1);
  if (!s->mat || !s->pal) {
    rc = st_error_set(ST_ERR_NOMEM, "scene: out of memory");
    goto fail;
  }
  memset(s->mat, m.colors ? MAT_VCOLOR : MAT_ROCK, s->nt);
  if (m.colors) {
    /* Stored mesh colours are display (sRGB) values; J is linear. */
    for (size_t i = 0; i < 3 * s->nv; i++) m.colors[i] = (float)srgb_to_linear(m.colors[i]);
    s->vcol = m.colors, m.colors = NULL;
  }
  st_mesh_free(&m);
  if ((rc = finish(s))) goto fail;
  *out = s;
  return ST_OK;
fail:
  st_mesh_free(&m);
  st_scene_free(s);
  return rc;
}

void st_scene_free(st_scene *s) {
  if (!s) return;
  st_bvh_free(s->bvh);
  free(s->pos);
  free(s->tris);
  free(s->mat);
  free(s->pal);
  free(s->vcol);
  free(s);
}

st_scene_kind st_scene_kind_of(const st_scene *s) { return s->kind; }
size_t st_scene_num_triangles(const st_scene *s) { return s->nt; }

void st_scene_bounds(const st_scene *s, double lo[3], double hi[3], double *median_z) {
  memcpy(lo, s->lo, sizeof s->lo);
  memcpy(hi, s->hi, sizeof s->hi);
  if (median_z) *median_z = s->median_z;
}

int st_scene_trace(const st_scene *s, const double org[3], const double dir[3], double footprint_per_m,
                   double *range, float rgb[3]) {
  double t, n[3], c[3];
  int mat = MAT_SAND, pal = 0;
  if (s->kind == ST_SCENE_FLAT) {
    if (!(org[2] > 0 && dir[2] < 0)) return 0;
    t = -org[2] / dir[2];
    if (!isfinite(t)) return 0;
    n[0] = 0, n[1] = 0, n[2] = 1;
  } else {
    st_bvh_hit h;
    if (!st_bvh_intersect(s->bvh, org, dir, 1e-6, 1e30, &h)) return 0;
    t = h.t;
    const uint32_t *tr = &s->tris[3 * (size_t)h.tri];
    const float *a = &s->pos[3 * (size_t)tr[0]], *b = &s->pos[3 * (size_t)tr[1]], *cc = &s->pos[3 * (size_t)tr[2]];
    double e1[3], e2[3];
    for (int k = 0; k < 3; k++) e1[k] = (double)b[k] - a[k], e2[k] = (double)cc[k] - a[k];
    n[0] = e1[1] * e2[2] - e1[2] * e2[1];
    n[1] = e1[2] * e2[0] - e1[0] * e2[2];
    n[2] = e1[0] * e2[1] - e1[1] * e2[0];
    double l = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    if (l > 0) n[0] /= l, n[1] /= l, n[2] /= l;
    if (n[0] * dir[0] + n[1] * dir[1] + n[2] * dir[2] > 0) n[0] = -n[0], n[1] = -n[1], n[2] = -n[2];
    mat = s->mat[h.tri];
    pal = s->pal[h.tri];
    if (mat == MAT_VCOLOR) {
      double w0 = 1.0 - h.b1 - h.b2;
      for (int k = 0; k < 3; k++)
        c[k] = w0 * s->vcol[3 * (size_t)tr[0] + k] + h.b1 * s->vcol[3 * (size_t)tr[1] + k] +
               h.b2 * s->vcol[3 * (size_t)tr[2] + k];
    }
  }
  if (mat != MAT_VCOLOR) {
    double p[3] = {org[0] + t * dir[0], org[1] + t * dir[1], org[2] + t * dir[2]};
    /* Footprint grows with range and with obliquity; cap the obliquity
     * factor so grazing hits still keep the coarse octaves. */
    double cosi = fabs(n[0] * dir[0] + n[1] * dir[1] + n[2] * dir[2]);
    if (cosi < 0.1) cosi = 0.1;
    double w = t * footprint_per_m / cosi;
    albedo(s, mat, pal, p, w, s->seed, c);
  }
  double sh = shade(n);
  for (int k = 0; k < 3; k++) rgb[k] = (float)(c[k] * sh);
  *range = t;
  return 1;
}
