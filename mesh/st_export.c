/* Surface, colour and point-cloud export (mesh/st_export.h, docs/meshes.md). */
#include "mesh/st_export.h"

#include <ctype.h>
#include <errno.h>
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_dense.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_field.h"
#include "field/st_sampler.h"
#include "field/st_trainer.h"
#include "mesh/st_atlas.h"
#include "mesh/st_las.h"
#include "mesh/st_mesh_ops.h"
#include "mesh/st_surface.h"

#define EVAL_BATCH 65536

void st_mesh_export_config_default(st_mesh_export_config *c) {
  memset(c, 0, sizeof *c);
  c->resolution = 256;
  c->surface = ST_SURFACE_DEPTH;
  c->tsdf_truncation_cells = 3.0;
  c->min_views = 2;
  c->restrict_to_views = ST_RESTRICT_FACES;
  c->min_component_fraction = 0.02;
  c->depth_rel_tol = 0.02;
  c->depth_abs_tol_cells = 1.5;
  c->min_cos = 0.05;
}

void st_points_export_config_default(st_points_export_config *c) {
  memset(c, 0, sizeof *c);
  c->min_views = 2;
  c->min_opacity = 0.5f;
  c->stride = 1;
}

/* ---- per-view projection ---- */

typedef struct {
  double R[9], t[3], C[3];
  double far;
  int w, h;
} view_geo;

static int make_geo(const st_export_source *s, view_geo **out) {
  view_geo *g = calloc(s->num_views ? s->num_views : 1, sizeof *g);
  if (!g) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  for (size_t v = 0; v < s->num_views; v++) {
    const st_export_view *ev = &s->views[v];
    st_quat_to_rotmat(ev->im->qvec, g[v].R);
    memcpy(g[v].t, ev->im->tvec, sizeof g[v].t);
    st_image_center(ev->im, g[v].C);
    g[v].far = (ev->far > 0 && isfinite(ev->far)) ? ev->far : INFINITY;
    g[v].w = (int)ev->cam->width;
    g[v].h = (int)ev->cam->height;
  }
  *out = g;
  return ST_OK;
}

/* Pixel coordinates of world point p in view v; 0 if it is behind the
 * camera, beyond the far bound or outside the image. */
static int project(const st_export_view *ev, const view_geo *g, const double p[3], double *z, double uv[2]) {
  double xc[3];
  for (int r = 0; r < 3; r++) xc[r] = g->R[3 * r] * p[0] + g->R[3 * r + 1] * p[1] + g->R[3 * r + 2] * p[2] + g->t[r];
  if (!(xc[2] > 0) || xc[2] > g->far) return 0;
  if (st_camera_project(ev->cam, xc, uv) != ST_OK) return 0;
  if (!(uv[0] >= 0 && uv[1] >= 0 && uv[0] < g->w && uv[1] < g->h)) return 0;
  *z = xc[2];
  return 1;
}

/* World point X of pixel (x, y) of a view (ray through the pixel centre,
 * distortion inverted) at z-depth d: X = R^T (x_c - t).  0 if the pixel's
 * ray cannot be formed. */
static int backproject(const st_camera *cam, const double R[9], const double t[3], int x, int y, double d,
                       double X[3]) {
  double uv[2] = {x + 0.5, y + 0.5}, dir[3];
  if (st_camera_unproject(cam, uv, dir) != ST_OK || !(dir[2] > 0)) return 0;
  double xc[3] = {dir[0] / dir[2] * d - t[0], dir[1] / dir[2] * d - t[1], d - t[2]};
  for (int k = 0; k < 3; k++) X[k] = R[k] * xc[0] + R[3 + k] * xc[1] + R[6 + k] * xc[2];
  return 1;
}

static void bilinear3(const float *planes, int w, int h, double u, double v, float out[3]) {
  /* pixel centres at +0.5 */
  double x = u - 0.5, y = v - 0.5;
  if (x < 0) x = 0;
  if (y < 0) y = 0;
  if (x > w - 1) x = w - 1;
  if (y > h - 1) y = h - 1;
  int x0 = (int)x, y0 = (int)y;
  int x1 = x0 + 1 < w ? x0 + 1 : x0, y1 = y0 + 1 < h ? y0 + 1 : y0;
  double fx = x - x0, fy = y - y0;
  size_t np = (size_t)w * (size_t)h;
  for (int c = 0; c < 3; c++) {
    const float *p = planes + (size_t)c * np;
    double a = p[(size_t)y0 * w + x0] * (1 - fx) + p[(size_t)y0 * w + x1] * fx;
    double b = p[(size_t)y1 * w + x0] * (1 - fx) + p[(size_t)y1 * w + x1] * fx;
    out[c] = (float)(a * (1 - fy) + b * fy);
  }
}

int st_export_color_points(const st_export_source *s, const st_mesh_export_config *c, double cell_colmap, size_t n,
                           const float *p, const float *nrm, float *rgb, uint16_t *seen) {
  view_geo *g = NULL;
  int rc = make_geo(s, &g);
  if (rc) return rc;
  uint8_t *miss = calloc(n ? n : 1, 1);
  if (!miss) {
    free(g);
    return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  }
  const double abs_tol = c->depth_abs_tol_cells * cell_colmap;
  size_t nmiss = 0;
#pragma omp parallel for schedule(dynamic, 256) reduction(+ : nmiss)
  for (size_t i = 0; i < n; i++) {
    double P[3] = {p[3 * i], p[3 * i + 1], p[3 * i + 2]};
    double acc[3] = {0, 0, 0}, wsum = 0;
    unsigned used = 0;
    for (size_t v = 0; v < s->num_views; v++) {
      const st_export_view *ev = &s->views[v];
      double z, uv[2];
      if (!project(ev, &g[v], P, &z, uv)) continue;
      int px = (int)uv[0], py = (int)uv[1];
      float d = ev->depth[(size_t)py * g[v].w + px];
      if (!(d > 0) || fabs(z - d) > c->depth_rel_tol * z + abs_tol) continue;
      double dv[3] = {g[v].C[0] - P[0], g[v].C[1] - P[1], g[v].C[2] - P[2]};
      double dist = sqrt(dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]);
      if (!(dist > 0)) continue;
      double cosv = 1;
      if (nrm) {
        cosv = (nrm[3 * i] * dv[0] + nrm[3 * i + 1] * dv[1] + nrm[3 * i + 2] * dv[2]) / dist;
        if (!(cosv >= c->min_cos)) continue;
      }
      float col[3];
      bilinear3(ev->color, g[v].w, g[v].h, uv[0], uv[1], col);
      double wt = cosv / dist;
      for (int k = 0; k < 3; k++) acc[k] += wt * col[k];
      wsum += wt;
      used++;
    }
    if (wsum > 0) {
      for (int k = 0; k < 3; k++) rgb[3 * i + k] = (float)(acc[k] / wsum);
    } else {
      miss[i] = 1;
      nmiss++;
      for (int k = 0; k < 3; k++) rgb[3 * i + k] = 0.5f;
    }
    if (seen) seen[i] = (uint16_t)(used > 65535 ? 65535 : used);
  }
  free(g);
  if (nmiss && s->color) {
    /* the field's own colour c_obj (view independent: the clean colour) */
    size_t cap = nmiss < EVAL_BATCH ? nmiss : EVAL_BATCH;
    float *buf = malloc(6 * cap * sizeof(float));
    size_t *idx = malloc(cap * sizeof(size_t));
    if (!buf || !idx) {
      free(buf), free(idx), free(miss);
      return st_error_set(ST_ERR_NOMEM, "export: out of memory");
    }
    size_t i = 0;
    while (i < n && !rc) {
      size_t k = 0;
      for (; i < n && k < cap; i++) {
        if (!miss[i]) continue;
        double P[3] = {p[3 * i], p[3 * i + 1], p[3 * i + 2]}, Y[3];
        st_norm_apply_point(&s->norm, P, Y);
        buf[k] = (float)Y[0], buf[cap + k] = (float)Y[1], buf[2 * cap + k] = (float)Y[2];
        idx[k++] = i;
      }
      if (!k) break;
      float *col = buf + 3 * cap;
      /* the callback sees k points; pack them contiguously */
      memmove(buf + k, buf + cap, k * sizeof(float));
      memmove(buf + 2 * k, buf + 2 * cap, k * sizeof(float));
      if ((rc = s->color(s->color_user, k, buf, buf + k, buf + 2 * k, col))) break;
      for (size_t j = 0; j < k; j++)
        for (int ch = 0; ch < 3; ch++) rgb[3 * idx[j] + ch] = col[ch * k + j];
    }
    free(buf), free(idx);
  }
  free(miss);
  return rc;
}

/* ---- components ---- */

static uint32_t uf_find(uint32_t *par, uint32_t a) {
  while (par[a] != a) {
    par[a] = par[par[a]];
    a = par[a];
  }
  return a;
}

/* Triangle count of the largest edge/vertex-connected component. */
static int largest_component(const st_mesh *m, size_t *largest) {
  *largest = 0;
  if (!m->num_vertices) return ST_OK;
  uint32_t *par = malloc(m->num_vertices * sizeof *par);
  size_t *cnt = calloc(m->num_vertices, sizeof *cnt);
  if (!par || !cnt) {
    free(par), free(cnt);
    return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  }
  for (size_t v = 0; v < m->num_vertices; v++) par[v] = (uint32_t)v;
  for (size_t t = 0; t < m->num_triangles; t++) {
    uint32_t a = uf_find(par, m->triangles[3 * t]);
    for (int k = 1; k < 3; k++) {
      uint32_t b = uf_find(par, m->triangles[3 * t + k]);
      if (a != b) par[b] = a;
    }
  }
  for (size_t t = 0; t < m->num_triangles; t++) cnt[uf_find(par, m->triangles[3 * t])]++;
  for (size_t v = 0; v < m->num_vertices; v++)
    if (cnt[v] > *largest) *largest = cnt[v];
  free(par), free(cnt);
  return ST_OK;
}

/* ---- surface ---- */

/* Keeps the triangles whose keep[] is 1 and the vertices they use;
 * positions only (called before colours and normals exist). */
static int keep_triangles(st_mesh *m, const uint8_t *keep, size_t *removed) {
  uint32_t *remap = malloc((m->num_vertices ? m->num_vertices : 1) * sizeof(uint32_t));
  if (!remap) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  size_t nt = 0;
  for (size_t t = 0; t < m->num_triangles; t++) {
    if (!keep[t]) continue;
    memmove(m->triangles + 3 * nt, m->triangles + 3 * t, 3 * sizeof(uint32_t));
    nt++;
  }
  *removed = m->num_triangles - nt;
  m->num_triangles = nt;
  for (size_t v = 0; v < m->num_vertices; v++) remap[v] = UINT32_MAX;
  size_t nv = 0;
  for (size_t i = 0; i < 3 * nt; i++) {
    uint32_t v = m->triangles[i];
    if (remap[v] == UINT32_MAX) {
      remap[v] = (uint32_t)nv;
      nv++;
    }
    m->triangles[i] = remap[v];
  }
  /* new indices follow first use; move every kept vertex to its new slot */
  float *np = malloc(3 * (nv ? nv : 1) * sizeof(float));
  if (!np) {
    free(remap);
    return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  }
  for (size_t v = 0; v < m->num_vertices; v++)
    if (remap[v] != UINT32_MAX) memcpy(np + 3 * (size_t)remap[v], m->positions + 3 * v, 3 * sizeof(float));
  free(m->positions);
  m->positions = np;
  m->num_vertices = nv;
  free(remap);
  return ST_OK;
}

/* Drops the triangles with a vertex whose ok[] is 0. */
static int drop_vertices(st_mesh *m, const uint8_t *ok, size_t *removed) {
  uint8_t *keep = malloc(m->num_triangles ? m->num_triangles : 1);
  if (!keep) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  for (size_t t = 0; t < m->num_triangles; t++) {
    const uint32_t *f = m->triangles + 3 * t;
    keep[t] = ok[f[0]] && ok[f[1]] && ok[f[2]];
  }
  int rc = keep_triangles(m, keep, removed);
  free(keep);
  return rc;
}

static int cmp_u64_pair(const void *a, const void *b) {
  const uint64_t *x = a, *y = b;
  return x[0] < y[0] ? -1 : x[0] > y[0];
}

/* Marks (keep = 0) the triangles of every edge that is not a manifold one:
 * used by more than two triangles, or twice in the same direction (two
 * sheets through one cell, which surface nets joins where observed and
 * unobserved points alternate).  Returns the number of such edges. */
static size_t mark_complex_edges(const st_mesh *m, uint8_t *keep, int *err) {
  const size_t nt = m->num_triangles;
  *err = 0;
  /* key: min << 32 | max; value: triangle << 1 | (direction min -> max) */
  uint64_t *e = malloc((nt ? 6 * nt : 2) * sizeof *e);
  if (!e) {
    *err = st_error_set(ST_ERR_NOMEM, "export: out of memory");
    return 0;
  }
  for (size_t t = 0; t < nt; t++)
    for (int k = 0; k < 3; k++) {
      uint32_t a = m->triangles[3 * t + k], b = m->triangles[3 * t + (k + 1) % 3];
      uint32_t lo = a < b ? a : b, hi = a < b ? b : a;
      e[2 * (3 * t + k)] = (uint64_t)lo << 32 | hi;
      e[2 * (3 * t + k) + 1] = (uint64_t)t << 1 | (a < b);
    }
  qsort(e, 3 * nt, 2 * sizeof *e, cmp_u64_pair);
  size_t bad = 0;
  for (size_t i = 0; i < 3 * nt;) {
    size_t j = i + 1;
    while (j < 3 * nt && e[2 * j] == e[2 * i]) j++;
    int complex = j - i > 2 || (j - i == 2 && (e[2 * i + 1] & 1) == (e[2 * i + 3] & 1));
    if (complex) {
      bad++;
      for (size_t q = i; q < j; q++) keep[e[2 * q + 1] >> 1] = 0;
    }
    i = j;
  }
  free(e);
  return bad;
}

/* Cutting a manifold mesh along cells can leave vertices where two fans of
 * triangles meet at one point only (a bowtie), and surface nets joins two
 * sheets through one cell into complex edges where observed and unobserved
 * points alternate: readers such as OpenMesh reject both.  The triangles of
 * complex edges are dropped, and at each bowtie those of all fans but the
 * largest, until none is left (a few passes). */
static int remove_bowties(st_mesh *m, size_t *removed) {
  *removed = 0;
  for (int pass = 0; pass < 8; pass++) {
    const size_t nv = m->num_vertices, nt = m->num_triangles;
    size_t *start = calloc(nv + 1, sizeof *start);
    uint32_t *inc = malloc((nt ? 3 * nt : 1) * sizeof *inc);
    uint8_t *keep = malloc(nt ? nt : 1);
    if (!start || !inc || !keep) {
      free(start), free(inc), free(keep);
      return st_error_set(ST_ERR_NOMEM, "export: out of memory");
    }
    for (size_t i = 0; i < 3 * nt; i++) start[m->triangles[i] + 1]++;
    for (size_t v = 0; v < nv; v++) start[v + 1] += start[v];
    size_t *fill = calloc(nv ? nv : 1, sizeof *fill);
    if (!fill) {
      free(start), free(inc), free(keep);
      return st_error_set(ST_ERR_NOMEM, "export: out of memory");
    }
    for (size_t t = 0; t < nt; t++)
      for (int k = 0; k < 3; k++) {
        uint32_t v = m->triangles[3 * t + k];
        inc[start[v] + fill[v]++] = (uint32_t)t;
      }
    free(fill);
    memset(keep, 1, nt ? nt : 1);
    int err = 0;
    size_t bad = mark_complex_edges(m, keep, &err);
    if (err) {
      free(start), free(inc), free(keep);
      return err;
    }
    for (size_t v = 0; v < nv; v++) {
      size_t k = start[v + 1] - start[v];
      if (k < 2 || k > 64) continue; /* a surface-nets vertex has at most 24 */
      int dropped = 0;
      for (size_t a = 0; a < k; a++) dropped |= !keep[inc[start[v] + a]];
      if (dropped) continue; /* next pass, on the mesh without them */
      const uint32_t *T = inc + start[v];
      /* two triangles at v are in one fan when they share an edge through v */
      uint32_t par[64];
      for (size_t a = 0; a < k; a++) par[a] = (uint32_t)a;
      for (size_t a = 0; a < k; a++)
        for (size_t b = a + 1; b < k; b++) {
          const uint32_t *fa = m->triangles + 3 * T[a], *fb = m->triangles + 3 * T[b];
          int share = 0;
          for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) share |= fa[i] != v && fa[i] == fb[j];
          uint32_t ra = uf_find(par, (uint32_t)a), rb = uf_find(par, (uint32_t)b);
          /* the smaller index roots its fan: of equal fans, the one with the
           * lowest-numbered triangle is kept */
          if (share && ra != rb) par[ra < rb ? rb : ra] = ra < rb ? ra : rb;
        }
      size_t cnt[64] = {0}, groups = 0, best_n = 0;
      uint32_t best = 0;
      for (size_t a = 0; a < k; a++) groups += cnt[uf_find(par, (uint32_t)a)]++ == 0;
      for (size_t a = 0; a < k; a++)
        if (cnt[a] > best_n) best_n = cnt[a], best = (uint32_t)a;
      if (groups < 2) continue;
      bad++;
      for (size_t a = 0; a < k; a++)
        if (uf_find(par, (uint32_t)a) != best) keep[T[a]] = 0;
    }
    free(start), free(inc);
    size_t r = 0;
    int rc = bad ? keep_triangles(m, keep, &r) : ST_OK;
    free(keep);
    if (rc) return rc;
    *removed += r;
    if (!bad) break;
  }
  return ST_OK;
}

/* Drops triangles with a vertex that no view sees (outside every frustum or
 * beyond its far bound).  Positions in the normalised frame. */
static int clip_unseen(const st_export_source *s, st_mesh *m, size_t *removed) {
  view_geo *g = NULL;
  int rc = make_geo(s, &g);
  if (rc) return rc;
  uint8_t *ok = malloc(m->num_vertices ? m->num_vertices : 1);
  if (!ok) {
    free(g);
    return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  }
#pragma omp parallel
  {
    size_t last = 0;
#pragma omp for schedule(dynamic, 1024)
    for (size_t v = 0; v < m->num_vertices; v++) {
      double Y[3] = {m->positions[3 * v], m->positions[3 * v + 1], m->positions[3 * v + 2]}, P[3], z, uv[2];
      st_norm_invert_point(&s->norm, Y, P);
      ok[v] = 0;
      for (size_t q = 0; q < s->num_views && !ok[v]; q++) {
        size_t i = (last + q) % s->num_views;
        if (project(&s->views[i], &g[i], P, &z, uv)) ok[v] = 1, last = i;
      }
    }
  }
  rc = drop_vertices(m, ok, removed);
  free(g), free(ok);
  return rc;
}

/* Position (normalised frame) of grid point i of an nn[0] x nn[1] x nn[2]
 * grid with origin lo and spacing cell, x fastest. */
static void grid_point(const double lo[3], const int64_t nn[3], double cell, size_t i, double Y[3]) {
  size_t x = i % (size_t)nn[0], y = (i / (size_t)nn[0]) % (size_t)nn[1], z = i / (size_t)(nn[0] * nn[1]);
  Y[0] = lo[0] + x * cell, Y[1] = lo[1] + y * cell, Y[2] = lo[2] + z * cell;
}

/* DEPTH: copies of the views' depth maps with every pixel that fewer than
 * min_views - 1 other views confirm set to 0 (header: st_surface_source).
 * dep[v] is NULL for a view without depth.  abs_tol in COLMAP units. */
static int confirm_depths(const st_export_source *s, const view_geo *g, int min_views, double rel_tol,
                          double abs_tol, float **dep, size_t *pixels, size_t *dropped) {
  size_t tot = 0, drop = 0;
  for (size_t v = 0; v < s->num_views; v++) {
    const st_export_view *ev = &s->views[v];
    dep[v] = NULL;
    if (!ev->depth) continue;
    const int w = g[v].w, h = g[v].h;
    const size_t npx = (size_t)w * h;
    if (!(dep[v] = malloc(npx * sizeof(float)))) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
    size_t t = 0, d = 0;
#pragma omp parallel for schedule(dynamic, 4) reduction(+ : t, d)
    for (int y = 0; y < h; y++) {
      size_t last = v; /* neighbouring pixels are confirmed by the same view */
      for (int x = 0; x < w; x++) {
        size_t q = (size_t)y * w + x;
        float dz = ev->depth[q];
        dep[v][q] = dz;
        if (!(dz > 0) || !isfinite(dz)) continue;
        t++;
        double X[3];
        if (!backproject(ev->cam, g[v].R, g[v].t, x, y, dz, X)) {
          dep[v][q] = 0, d++;
          continue;
        }
        int agree = 1;
        for (size_t i = 0; i < s->num_views && agree < min_views; i++) {
          size_t j = (last + i) % s->num_views;
          const st_export_view *ej = &s->views[j];
          double zj, uvj[2];
          if (j == v || !ej->depth || !project(ej, &g[j], X, &zj, uvj)) continue;
          float dj = ej->depth[(size_t)(int)uvj[1] * g[j].w + (int)uvj[0]];
          if (dj > 0 && fabs(zj - dj) <= rel_tol * zj + abs_tol) agree++, last = j;
        }
        if (agree < min_views) dep[v][q] = 0, d++;
      }
    }
    tot += t, drop += d;
  }
  *pixels = tot, *dropped = drop;
  return ST_OK;
}

/* DEPTH surface (st_surface_source): the weighted mean truncated signed
 * distance of every grid point over the views, in units of mu (positive in
 * front of the surface, the free side); vals[i] = -tsdf so that "inside" is
 * vals > 0 as for a density; seen[i] = 1 where some view contributed.
 * mu_colmap: the truncation in COLMAP units (depths are z-depths in them). */
static int fuse_depth(const st_export_source *s, const st_mesh_export_config *c, const double lo[3],
                      const int64_t nn[3], double cell, double mu_colmap, float *vals, uint8_t *seen,
                      st_mesh_export_stats *st) {
  view_geo *g = NULL;
  int rc = make_geo(s, &g);
  if (rc) return rc;
  float **dep = calloc(s->num_views ? s->num_views : 1, sizeof *dep);
  if (!dep) {
    free(g);
    return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  }
  if (c->min_views > 1) {
    const double abs_tol = c->depth_abs_tol_cells * mu_colmap / c->tsdf_truncation_cells; /* as the colouring's */
    rc = confirm_depths(s, g, c->min_views, c->depth_rel_tol, abs_tol, dep, &st->depth_pixels,
                        &st->unconfirmed_pixels);
    if (!rc && c->progress)
      fprintf(stderr, "seathru export: %zu of %zu depth pixels confirmed by %d views\n",
              st->depth_pixels - st->unconfirmed_pixels, st->depth_pixels, c->min_views);
  } else {
    for (size_t v = 0; v < s->num_views; v++)
      for (size_t q = 0; s->views[v].depth && q < (size_t)g[v].w * g[v].h; q++)
        st->depth_pixels += s->views[v].depth[q] > 0 && isfinite(s->views[v].depth[q]);
  }
  if (rc) goto done;
  const size_t np = (size_t)(nn[0] * nn[1] * nn[2]);
  size_t obs = 0;
#pragma omp parallel for schedule(dynamic, 4096) reduction(+ : obs)
  for (size_t i = 0; i < np; i++) {
    double Y[3], P[3], zz, uv[2];
    grid_point(lo, nn, cell, i, Y);
    st_norm_invert_point(&s->norm, Y, P);
    double D = 0, Wt = 0;
    for (size_t v = 0; v < s->num_views; v++) {
      const st_export_view *ev = &s->views[v];
      const float *depth = dep[v] ? dep[v] : ev->depth;
      if (!depth || !project(ev, &g[v], P, &zz, uv)) continue;
      int px = (int)uv[0], py = (int)uv[1];
      float d = depth[(size_t)py * g[v].w + px];
      if (!(d > 0) || !isfinite(d)) continue; /* no surface on this pixel (or unconfirmed): no evidence */
      double sd = ((double)d - zz) / mu_colmap;
      if (sd < -1) continue; /* more than mu behind what the view saw: occluded */
      double w = ev->opacity ? ev->opacity[(size_t)py * g[v].w + px] : 1.0;
      if (!(w > 0)) continue;
      D += w * (sd < 1 ? sd : 1), Wt += w;
    }
    seen[i] = Wt > 0;
    obs += seen[i];
    /* unobserved points count as free space: their cells are dropped below */
    vals[i] = Wt > 0 ? (float)(-D / Wt) : -1.0f;
  }
  st->observed_points = obs;
done:
  for (size_t v = 0; v < s->num_views; v++) free(dep[v]);
  free(dep);
  free(g);
  return rc;
}

/* DEPTH: keeps the triangles whose vertices lie in cells with all eight
 * corners observed (a crossing next to an unobserved point is an artefact
 * of its placeholder value, not a surface).  Positions normalised. */
static int drop_unobserved(st_mesh *m, const uint8_t *seen, const double lo[3], const int64_t nn[3], double cell,
                           size_t *removed) {
  uint8_t *ok = malloc(m->num_vertices ? m->num_vertices : 1);
  if (!ok) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  for (size_t v = 0; v < m->num_vertices; v++) {
    int64_t c[3];
    int in = 1;
    for (int k = 0; k < 3; k++) {
      c[k] = (int64_t)floor(((double)m->positions[3 * v + k] - lo[k]) / cell);
      if (c[k] < 0) c[k] = 0;
      if (c[k] > nn[k] - 2) c[k] = nn[k] - 2;
    }
    for (int q = 0; q < 8 && in; q++) {
      int64_t x = c[0] + (q & 1), y = c[1] + ((q >> 1) & 1), z = c[2] + ((q >> 2) & 1);
      in = seen[(size_t)((z * nn[1] + y) * nn[0] + x)];
    }
    ok[v] = (uint8_t)in;
  }
  int rc = drop_vertices(m, ok, removed);
  free(ok);
  return rc;
}

int st_export_surface(const st_export_source *s, const st_mesh_export_config *c, st_mesh *out,
                      st_mesh_export_stats *stats) {
  memset(out, 0, sizeof *out);
  st_mesh_export_stats st;
  memset(&st, 0, sizeof st);
  const int from_depth = c->surface == ST_SURFACE_DEPTH;
  if (!from_depth && !s->density) return st_error_set(ST_ERR_ARG, "export: no density");
  if (from_depth && !s->num_views) return st_error_set(ST_ERR_ARG, "export: depth fusion needs views");
  if (from_depth && !(c->tsdf_truncation_cells >= 1 && c->tsdf_truncation_cells <= 100))
    return st_error_set(ST_ERR_ARG, "--tsdf_truncation_cells %g: must be in [1, 100]", c->tsdf_truncation_cells);
  if (from_depth && (c->min_views < 1 || c->min_views > 1000))
    return st_error_set(ST_ERR_ARG, "--min_views %d: must be in [1, 1000]", c->min_views);
  if (c->resolution < 8 || c->resolution > 2048)
    return st_error_set(ST_ERR_ARG, "--resolution %d: must be in [8, 2048]", c->resolution);
  double lo[3] = {-1, -1, -1}, hi[3] = {1, 1, 1};
  if (s->has_roi)
    for (int k = 0; k < 3; k++) {
      lo[k] = fmax(lo[k], s->roi_lo[k]);
      hi[k] = fmin(hi[k], s->roi_hi[k]);
      if (!(hi[k] > lo[k])) return st_error_set(ST_ERR_RANGE, "export: empty region of interest on axis %d", k);
    }
  double ext = fmax(hi[0] - lo[0], fmax(hi[1] - lo[1], hi[2] - lo[2]));
  double cell = ext / (c->resolution - 1);
  int64_t nn[3];
  for (int k = 0; k < 3; k++) {
    nn[k] = (int64_t)ceil((hi[k] - lo[k]) / cell - 1e-9) + 1;
    if (nn[k] < 2) nn[k] = 2;
    /* centre the grid on the region */
    lo[k] = 0.5 * (lo[k] + hi[k]) - 0.5 * (double)(nn[k] - 1) * cell;
  }
  double iso = from_depth ? 0.0 : c->density_threshold > 0 ? c->density_threshold : log(2.0) / cell;
  size_t np = (size_t)(nn[0] * nn[1] * nn[2]);
  float *vals = malloc(np * sizeof(float));
  float *xyz = from_depth ? NULL : malloc(3 * (size_t)EVAL_BATCH * sizeof(float)); /* density batches */
  uint8_t *observed = from_depth ? malloc(np) : NULL;
  view_geo *g = NULL;
  int rc = ST_OK;
  float vmax = 0;
  if (!vals || (from_depth ? !observed : !xyz)) {
    rc = st_error_set(ST_ERR_NOMEM, "export: %zu grid points: out of memory", np);
    goto done;
  }
  if (from_depth) {
    if (c->progress)
      fprintf(stderr, "seathru export: fusing %zu depth maps on a %lldx%lldx%lld grid, cell %.4g (normalised), "
                      "truncation %.3g cells\n",
              s->num_views, (long long)nn[0], (long long)nn[1], (long long)nn[2], cell, c->tsdf_truncation_cells);
    if ((rc = fuse_depth(s, c, lo, nn, cell, c->tsdf_truncation_cells * cell / s->norm.scale, vals, observed, &st)))
      goto done;
    if ((rc = st_surface_nets(vals, nn[0], nn[1], nn[2], lo, cell, 0.0f, out))) goto done;
    free(vals);
    vals = NULL;
    if (out->num_triangles && (rc = drop_unobserved(out, observed, lo, nn, cell, &st.unobserved_triangles))) goto done;
    size_t bowtie = 0;
    if ((rc = remove_bowties(out, &bowtie))) goto done;
    st.unobserved_triangles += bowtie;
    if (!out->num_triangles) {
      rc = st_error_set(ST_ERR_RANGE, "export: no surface in the fused depth maps (%zu of %zu grid points observed): "
                        "no view has depth there, or try --surface density", st.observed_points, np);
      goto done;
    }
    goto extracted;
  }
  if (c->progress)
    fprintf(stderr, "seathru export: density on a %lldx%lldx%lld grid, cell %.4g (normalised), iso %.4g\n",
            (long long)nn[0], (long long)nn[1], (long long)nn[2], cell, iso);
  for (size_t i0 = 0; i0 < np; i0 += EVAL_BATCH) {
    size_t k = np - i0 < EVAL_BATCH ? np - i0 : EVAL_BATCH;
    for (size_t j = 0; j < k; j++) {
      double Y[3];
      grid_point(lo, nn, cell, i0 + j, Y);
      xyz[j] = (float)Y[0], xyz[k + j] = (float)Y[1], xyz[2 * k + j] = (float)Y[2];
    }
    if ((rc = s->density(s->density_user, k, xyz, xyz + k, xyz + 2 * k, vals + i0))) goto done;
  }
  for (size_t i = 0; i < np; i++) {
    if (!isfinite(vals[i])) vals[i] = 0;
    if (vals[i] > vmax) vmax = vals[i];
  }
  if (c->restrict_to_views == ST_RESTRICT_CELLS) {
    if ((rc = make_geo(s, &g))) goto done;
    size_t culled = 0;
#pragma omp parallel reduction(+ : culled)
    {
      size_t last = 0; /* neighbouring points are usually seen by the same view */
#pragma omp for schedule(dynamic, 4096)
      for (size_t i = 0; i < np; i++) {
        if (!(vals[i] > iso)) continue;
        double Y[3], P[3], zz, uv[2];
        grid_point(lo, nn, cell, i, Y);
        st_norm_invert_point(&s->norm, Y, P);
        int ok = 0;
        for (size_t q = 0; q < s->num_views && !ok; q++) {
          size_t v = (last + q) % s->num_views;
          if (project(&s->views[v], &g[v], P, &zz, uv)) ok = 1, last = v;
        }
        if (!ok) vals[i] = 0, culled++;
      }
    }
    st.culled_points = culled;
  }
  if ((rc = st_surface_nets(vals, nn[0], nn[1], nn[2], lo, cell, (float)iso, out))) goto done;
  free(vals);
  vals = NULL;
  if (c->restrict_to_views == ST_RESTRICT_FACES && out->num_triangles) {
    size_t removed = 0;
    if ((rc = clip_unseen(s, out, &removed))) goto done;
    st.clipped_triangles = removed;
  }
  if (!out->num_triangles) {
    rc = st_error_set(ST_ERR_RANGE, "export: no surface at density %.4g (grid %lldx%lldx%lld, largest density "
                      "%.4g): lower --density_threshold or check the model", iso, (long long)nn[0], (long long)nn[1],
                      (long long)nn[2], (double)vmax);
    goto done;
  }
extracted:;
  size_t largest = 0, before = out->num_triangles;
  if ((rc = largest_component(out, &largest))) goto done;
  size_t min_tris = (size_t)ceil(c->min_component_fraction * (double)largest);
  if (min_tris > 1 && (rc = st_mesh_remove_small_components(out, min_tris, 0))) goto done;
  st.components_removed_triangles = before - out->num_triangles;
  /* back to COLMAP's frame: x = R^T y / s + c */
  for (size_t v = 0; v < out->num_vertices; v++) {
    double Y[3] = {out->positions[3 * v], out->positions[3 * v + 1], out->positions[3 * v + 2]}, P[3];
    st_norm_invert_point(&s->norm, Y, P);
    for (int k = 0; k < 3; k++) out->positions[3 * v + k] = (float)P[k];
  }
  if (c->max_faces > 0 && out->num_triangles > c->max_faces) {
    if (c->progress)
      fprintf(stderr, "seathru export: decimating %zu -> %zu faces\n", out->num_triangles, c->max_faces);
    if ((rc = st_mesh_decimate(out, c->max_faces))) goto done;
  }
  if ((rc = st_mesh_compute_normals(out))) goto done;
  out->colors = malloc(3 * out->num_vertices * sizeof(float));
  uint16_t *seen = malloc(out->num_vertices * sizeof(uint16_t));
  if (!out->colors || !seen) {
    free(seen);
    rc = st_error_set(ST_ERR_NOMEM, "export: out of memory");
    goto done;
  }
  if (c->progress)
    fprintf(stderr, "seathru export: colouring %zu vertices from %zu views\n", out->num_vertices, s->num_views);
  rc = st_export_color_points(s, c, cell / s->norm.scale, out->num_vertices, out->positions, out->normals,
                              out->colors, seen);
  for (size_t v = 0; v < out->num_vertices && !rc; v++) {
    if (seen[v])
      st.vertices_seen++;
    else
      st.vertices_fallback++;
  }
  free(seen);
done:
  st.nx = nn[0], st.ny = nn[1], st.nz = nn[2];
  st.cell = cell, st.iso = iso;
  memcpy(st.lo, lo, sizeof lo);
  if (stats) *stats = st;
  free(vals), free(xyz), free(g), free(observed);
  if (rc) st_mesh_free(out);
  return rc;
}

/* ---- texture ---- */

static int bake_position(void *user, const float p[3], const float n[3], float rgb[3]) {
  (void)user, (void)n;
  memcpy(rgb, p, 3 * sizeof(float));
  return 0;
}

static int bake_normal(void *user, const float p[3], const float n[3], float rgb[3]) {
  (void)user, (void)p;
  memcpy(rgb, n, 3 * sizeof(float));
  return 0;
}

int st_export_bake_texture(const st_export_source *s, const st_mesh_export_config *c, double cell_colmap, st_mesh *m,
                           int size, float **texels) {
  *texels = NULL;
  int rc = st_atlas_unwrap(m, size);
  if (rc) return rc;
  if (!m->normals && (rc = st_mesh_compute_normals(m))) return rc;
  size_t nt = (size_t)size * (size_t)size;
  /* Bake positions and normals first (cheap, the atlas's own interpolation and
   * gutter fill), then colour all texels in one batched call, so the fallback
   * colour callback (the field, not thread safe) is called serially. */
  float *pos = malloc(3 * nt * sizeof(float)), *nrm = malloc(3 * nt * sizeof(float));
  float *rgb = malloc(3 * nt * sizeof(float));
  if (!pos || !nrm || !rgb) {
    free(pos), free(nrm), free(rgb);
    return st_error_set(ST_ERR_NOMEM, "export: texture %d^2: out of memory", size);
  }
  if (!(rc = st_atlas_bake(m, size, bake_position, NULL, pos)) && !(rc = st_atlas_bake(m, size, bake_normal, NULL, nrm))) {
    for (size_t i = 0; i < nt; i++) {
      float *q = nrm + 3 * i;
      float l = sqrtf(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
      if (l > 0)
        q[0] /= l, q[1] /= l, q[2] /= l;
    }
    if (c->progress) fprintf(stderr, "seathru export: baking a %dx%d texture\n", size, size);
    rc = st_export_color_points(s, c, cell_colmap, nt, pos, nrm, rgb, NULL);
  }
  free(pos), free(nrm);
  if (rc) {
    free(rgb);
    return rc;
  }
  *texels = rgb;
  return ST_OK;
}

int st_export_write_mesh(const st_mesh *m, const char *path, const st_mesh_write_options *opts) {
  st_mesh v = *m;
  size_t n = strlen(path);
  const char *e = n >= 4 ? path + n - 4 : "";
  char ext[5] = {0};
  for (int i = 0; i < 4 && e[i]; i++) ext[i] = (char)tolower((unsigned char)e[i]);
  if (!strcmp(ext, ".obj")) {
    v.colors = NULL; /* OpenMesh's OBJ writer has no vertex colours: the texture carries them */
  } else if (!strcmp(ext, ".stl")) {
    v.colors = NULL, v.normals = NULL, v.uvs = NULL;
  } else {
    v.uvs = NULL;
  }
  /* 8-bit vertex colours are sRGB, as the texture PNG and the point clouds
   * (and every viewer) have them; the mesh holds linear J */
  float *enc = NULL;
  if (v.colors) {
    enc = malloc(3 * (v.num_vertices ? v.num_vertices : 1) * sizeof *enc);
    if (!enc) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
    for (size_t i = 0; i < 3 * v.num_vertices; i++) {
      float c = v.colors[i];
      enc[i] = st_linear_to_srgb(c > 0 ? (c < 1 ? c : 1) : 0);
    }
    v.colors = enc;
  }
  int rc = st_mesh_write(&v, path, opts);
  free(enc);
  return rc;
}

/* ---- transforms ---- */

void st_export_transform_identity(st_export_transform *t) {
  memset(t, 0, sizeof *t);
  t->M[0] = t->M[5] = t->M[10] = t->M[15] = 1;
}

int st_export_transform_read(const char *path, double M[16]) {
  uint8_t *data = NULL;
  size_t size = 0;
  int rc = st_read_file(path, &data, &size);
  if (rc) return rc;
  char *txt = malloc(size + 1);
  if (!txt) {
    free(data);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  memcpy(txt, data, size);
  txt[size] = 0;
  free(data);
  double v[17];
  int n = 0, line = 1;
  char *p = txt;
  while (*p) {
    if (*p == '#') {
      while (*p && *p != '\n') p++;
      continue;
    }
    if (*p == '\n') line++;
    if (isspace((unsigned char)*p) || *p == ',' || *p == '[' || *p == ']' || *p == ';') {
      p++;
      continue;
    }
    char *end;
    errno = 0;
    double x = strtod(p, &end);
    if (end == p || errno == ERANGE || !isfinite(x)) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: line %d: not a number near '%.12s'", path, line, p);
      break;
    }
    if (n == 16) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: more than 16 numbers (want a 4x4 row-major matrix)", path);
      break;
    }
    v[n++] = x;
    p = end;
  }
  free(txt);
  if (rc) return rc;
  if (n != 16 && n != 12)
    return st_error_set(ST_ERR_FORMAT, "%s: %d numbers; want 16 (4x4 row-major) or 12 (3x4)", path, n);
  memcpy(M, v, 12 * sizeof(double));
  if (n == 12) {
    M[12] = M[13] = M[14] = 0, M[15] = 1;
  } else {
    memcpy(M + 12, v + 12, 4 * sizeof(double));
    if (fabs(M[12]) > 1e-12 || fabs(M[13]) > 1e-12 || fabs(M[14]) > 1e-12 || fabs(M[15] - 1) > 1e-12)
      return st_error_set(ST_ERR_FORMAT, "%s: last row %g %g %g %g is not 0 0 0 1 (not an affine transform)", path,
                          M[12], M[13], M[14], M[15]);
  }
  double det = M[0] * (M[5] * M[10] - M[6] * M[9]) - M[1] * (M[4] * M[10] - M[6] * M[8]) +
               M[2] * (M[4] * M[9] - M[5] * M[8]);
  if (!(fabs(det) > 1e-300)) return st_error_set(ST_ERR_FORMAT, "%s: singular transform", path);
  return ST_OK;
}

void st_export_transform_point(const st_export_transform *t, const double x[3], double y[3]) {
  for (int r = 0; r < 3; r++)
    y[r] = t->M[4 * r] * x[0] + t->M[4 * r + 1] * x[1] + t->M[4 * r + 2] * x[2] + t->M[4 * r + 3] + t->offset[r];
}

/* Normals transform by the inverse transpose, i.e. the cofactor matrix up to
 * the factor det (sign included, so orientation flips are seen). */
static void cofactor3(const double *M, double C[9]) {
  const double a = M[0], b = M[1], c = M[2], d = M[4], e = M[5], f = M[6], g = M[8], h = M[9], i = M[10];
  C[0] = e * i - f * h, C[1] = -(d * i - f * g), C[2] = d * h - e * g;
  C[3] = -(b * i - c * h), C[4] = a * i - c * g, C[5] = -(a * h - b * g);
  C[6] = b * f - c * e, C[7] = -(a * f - c * d), C[8] = a * e - b * d;
}

static void transform_normal(const double C[9], double det, float *n) {
  double y[3];
  for (int r = 0; r < 3; r++) y[r] = C[3 * r] * n[0] + C[3 * r + 1] * n[1] + C[3 * r + 2] * n[2];
  double l = sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]);
  /* cofactor = det * inv^T: a mirror (det < 0) would flip the normal */
  if (det < 0) l = -l;
  if (l != 0)
    for (int k = 0; k < 3; k++) n[k] = (float)(y[k] / l);
}

static double det3(const double *M) {
  return M[0] * (M[5] * M[10] - M[6] * M[9]) - M[1] * (M[4] * M[10] - M[6] * M[8]) + M[2] * (M[4] * M[9] - M[5] * M[8]);
}

int st_export_transform_mesh(const st_export_transform *t, st_mesh *m) {
  double C[9], det = det3(t->M);
  cofactor3(t->M, C);
  for (size_t v = 0; v < m->num_vertices; v++) {
    double x[3] = {m->positions[3 * v], m->positions[3 * v + 1], m->positions[3 * v + 2]}, y[3];
    st_export_transform_point(t, x, y);
    for (int k = 0; k < 3; k++) m->positions[3 * v + k] = (float)y[k];
    if (m->normals) transform_normal(C, det, m->normals + 3 * v);
  }
  if (det < 0)
    for (size_t f = 0; f < m->num_triangles; f++) {
      uint32_t tmp = m->triangles[3 * f + 1];
      m->triangles[3 * f + 1] = m->triangles[3 * f + 2];
      m->triangles[3 * f + 2] = tmp;
    }
  return ST_OK;
}

void st_point_cloud_transform(const st_export_transform *t, st_point_cloud *pc) {
  double C[9], det = det3(t->M);
  cofactor3(t->M, C);
  for (size_t i = 0; i < pc->n; i++) {
    double y[3];
    st_export_transform_point(t, pc->xyz + 3 * i, y);
    memcpy(pc->xyz + 3 * i, y, sizeof y);
    if (pc->normals) transform_normal(C, det, pc->normals + 3 * i);
  }
}

/* ---- point clouds ---- */

void st_point_cloud_free(st_point_cloud *pc) {
  free(pc->xyz), free(pc->rgb), free(pc->normals), free(pc->confidence), free(pc->views);
  memset(pc, 0, sizeof *pc);
}

static int pc_alloc(st_point_cloud *pc, size_t n) {
  memset(pc, 0, sizeof *pc);
  size_t m = n ? n : 1;
  pc->xyz = malloc(3 * m * sizeof(double));
  pc->rgb = malloc(3 * m * sizeof(float));
  pc->normals = malloc(3 * m * sizeof(float));
  pc->confidence = malloc(m * sizeof(float));
  pc->views = malloc(m * sizeof(uint16_t));
  if (!pc->xyz || !pc->rgb || !pc->normals || !pc->confidence || !pc->views) {
    st_point_cloud_free(pc);
    return st_error_set(ST_ERR_NOMEM, "export: %zu points: out of memory", n);
  }
  pc->n = n;
  return ST_OK;
}

int st_point_cloud_from_mesh(const st_mesh *m, st_point_cloud *out) {
  int rc = pc_alloc(out, m->num_vertices);
  if (rc) return rc;
  for (size_t v = 0; v < m->num_vertices; v++) {
    for (int k = 0; k < 3; k++) {
      out->xyz[3 * v + k] = m->positions[3 * v + k];
      out->rgb[3 * v + k] = m->colors ? m->colors[3 * v + k] : 0.5f;
      out->normals[3 * v + k] = m->normals ? m->normals[3 * v + k] : 0.0f;
    }
    out->confidence[v] = 1;
    out->views[v] = 0;
  }
  return ST_OK;
}

typedef struct {
  uint64_t key;
  uint32_t view;
  uint32_t idx;
} vox_rec;

static int cmp_vox(const void *a, const void *b) {
  const vox_rec *x = a, *y = b;
  if (x->key != y->key) return x->key < y->key ? -1 : 1;
  if (x->view != y->view) return x->view < y->view ? -1 : 1;
  return x->idx < y->idx ? -1 : x->idx > y->idx;
}

int st_export_points_from_views(const st_export_source *s, const st_points_export_config *c, st_point_cloud *out) {
  memset(out, 0, sizeof *out);
  double vox = c->voxel_size > 0 ? c->voxel_size : 2.0 / (512.0 * s->norm.scale);
  int stride = c->stride > 0 ? c->stride : 1;
  size_t cap = 0;
  for (size_t v = 0; v < s->num_views; v++) {
    size_t w = s->views[v].cam->width, h = s->views[v].cam->height;
    cap += ((w + stride - 1) / stride) * ((h + stride - 1) / stride);
  }
  if (cap >= UINT32_MAX) return st_error_set(ST_ERR_RANGE, "export: %zu candidate points: raise --stride", cap);
  float *P = malloc(3 * (cap ? cap : 1) * sizeof(float)), *N = malloc(3 * (cap ? cap : 1) * sizeof(float));
  float *RGB = malloc(3 * (cap ? cap : 1) * sizeof(float)), *O = malloc((cap ? cap : 1) * sizeof(float));
  vox_rec *rec = malloc((cap ? cap : 1) * sizeof *rec);
  float *nrm = NULL;
  int rc = ST_OK;
  if (!P || !N || !RGB || !O || !rec) {
    rc = st_error_set(ST_ERR_NOMEM, "export: %zu points: out of memory", cap);
    goto done;
  }
  size_t np = 0;
  for (size_t v = 0; v < s->num_views && !rc; v++) {
    const st_export_view *ev = &s->views[v];
    const int w = (int)ev->cam->width, h = (int)ev->cam->height;
    double R[9], t[3];
    st_quat_to_rotmat(ev->im->qvec, R);
    memcpy(t, ev->im->tvec, sizeof t);
    float *nn = realloc(nrm, 3 * (size_t)w * h * sizeof(float));
    if (!nn) {
      rc = st_error_set(ST_ERR_NOMEM, "export: out of memory");
      break;
    }
    nrm = nn;
    if ((rc = st_dense_normals_from_depth(ev->cam, ev->depth, nrm))) break;
    size_t npx = (size_t)w * h;
    double C[3]; /* for the range cut */
    st_image_center(ev->im, C);
    const double r2max = c->max_range > 0 ? c->max_range * c->max_range : INFINITY;
    for (int y = 0; y < h; y += stride)
      for (int x = 0; x < w; x += stride) {
        size_t q = (size_t)y * w + x;
        float d = ev->depth[q];
        float op = ev->opacity ? ev->opacity[q] : 1.0f;
        if (!(d > 0) || !(op >= c->min_opacity)) continue;
        double xw[3], nw[3];
        if (!backproject(ev->cam, R, t, x, y, d, xw)) continue;
        const double ex = xw[0] - C[0], ey = xw[1] - C[1], ez = xw[2] - C[2];
        if (ex * ex + ey * ey + ez * ez > r2max) continue;
        double nc[3] = {nrm[q], nrm[npx + q], nrm[2 * npx + q]};
        /* n_w = R^T n_c */
        for (int k = 0; k < 3; k++) {
          nw[k] = R[k] * nc[0] + R[3 + k] * nc[1] + R[6 + k] * nc[2];
        }
        for (int k = 0; k < 3; k++) {
          P[3 * np + k] = (float)xw[k];
          N[3 * np + k] = (float)nw[k];
          RGB[3 * np + k] = ev->color[(size_t)k * npx + q];
        }
        O[np] = op;
        int64_t ix = (int64_t)floor(xw[0] / vox), iy = (int64_t)floor(xw[1] / vox), iz = (int64_t)floor(xw[2] / vox);
        /* 21 bits per axis (2^20 voxels either side of the origin) */
        const int64_t B = (int64_t)1 << 20;
        if (ix < -B || ix >= B || iy < -B || iy >= B || iz < -B || iz >= B) continue;
        rec[np].key = ((uint64_t)(ix + B) << 42) | ((uint64_t)(iy + B) << 21) | (uint64_t)(iz + B);
        rec[np].view = (uint32_t)v;
        rec[np].idx = (uint32_t)np;
        np++;
      }
    if (c->progress) fprintf(stderr, "seathru export: view %zu/%zu: %zu points so far\n", v + 1, s->num_views, np);
  }
  if (rc) goto done;
  qsort(rec, np, sizeof *rec, cmp_vox);
  size_t nvox = 0, kept = 0;
  for (size_t i = 0; i < np;) {
    size_t j = i + 1, nv = 1;
    for (; j < np && rec[j].key == rec[i].key; j++) nv += rec[j].view != rec[j - 1].view;
    nvox++;
    if (nv >= (size_t)(c->min_views > 0 ? c->min_views : 1)) kept++;
    i = j;
  }
  if ((rc = pc_alloc(out, kept))) goto done;
  size_t o = 0;
  for (size_t i = 0; i < np;) {
    size_t j = i + 1, nv = 1;
    for (; j < np && rec[j].key == rec[i].key; j++) nv += rec[j].view != rec[j - 1].view;
    if (nv >= (size_t)(c->min_views > 0 ? c->min_views : 1)) {
      double sp[3] = {0, 0, 0}, sc[3] = {0, 0, 0}, sn[3] = {0, 0, 0}, so = 0;
      for (size_t k = i; k < j; k++) {
        uint32_t q = rec[k].idx;
        for (int a = 0; a < 3; a++) sp[a] += P[3 * q + a], sc[a] += RGB[3 * q + a], sn[a] += N[3 * q + a];
        so += O[q];
      }
      double cnt = (double)(j - i), ln = sqrt(sn[0] * sn[0] + sn[1] * sn[1] + sn[2] * sn[2]);
      for (int a = 0; a < 3; a++) {
        out->xyz[3 * o + a] = sp[a] / cnt;
        out->rgb[3 * o + a] = (float)(sc[a] / cnt);
        out->normals[3 * o + a] = ln > 0 ? (float)(sn[a] / ln) : 0.0f;
      }
      out->confidence[o] = (float)(so / cnt);
      out->views[o] = (uint16_t)(nv > 65535 ? 65535 : nv);
      o++;
    }
    i = j;
  }
  if (c->progress)
    fprintf(stderr, "seathru export: %zu points -> %zu voxels of %.4g -> %zu seen by >= %d views\n", np, nvox, vox,
            kept, c->min_views);
done:
  free(P), free(N), free(RGB), free(O), free(rec), free(nrm);
  return rc;
}

static int has_ext(const char *path, const char *ext) {
  size_t n = strlen(path), e = strlen(ext);
  if (n < e) return 0;
  for (size_t i = 0; i < e; i++)
    if (tolower((unsigned char)path[n - e + i]) != ext[i]) return 0;
  return 1;
}

int st_point_cloud_write(const st_point_cloud *pc, const char *path, int binary) {
  int rc = ST_OK;
  if (has_ext(path, ".las")) {
    st_las_points lp;
    memset(&lp, 0, sizeof lp);
    lp.num_points = pc->n;
    lp.xyz = pc->xyz;
    lp.rgb = malloc(3 * (pc->n ? pc->n : 1) * sizeof(uint16_t));
    lp.intensity = malloc((pc->n ? pc->n : 1) * sizeof(uint16_t));
    if (!lp.rgb || !lp.intensity) {
      free(lp.rgb), free(lp.intensity);
      return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
    }
    for (size_t i = 0; i < pc->n; i++) {
      for (int k = 0; k < 3; k++) {
        float v = st_linear_to_srgb(pc->rgb[3 * i + k]);
        v = v < 0 ? 0 : v > 1 ? 1 : v;
        lp.rgb[3 * i + k] = (uint16_t)lrintf(v * 65535.0f);
      }
      float cf = pc->confidence ? pc->confidence[i] : 1.0f;
      cf = cf < 0 ? 0 : cf > 1 ? 1 : cf;
      lp.intensity[i] = (uint16_t)lrintf(cf * 65535.0f);
    }
    rc = st_las_write(path, &lp, "seathru export_points");
    free(lp.rgb), free(lp.intensity);
    return rc;
  }
  if (!has_ext(path, ".ply"))
    return st_error_set(ST_ERR_ARG, "%s: unknown point cloud format (want .ply or .las)", path);
  size_t m = pc->n ? pc->n : 1;
  float *xyz = malloc(3 * m * sizeof(float));
  uint8_t *rgb8 = malloc(3 * m);
  if (!xyz || !rgb8) {
    free(xyz), free(rgb8);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  for (size_t i = 0; i < 3 * pc->n; i++) {
    xyz[i] = (float)pc->xyz[i];
    rgb8[i] = st_linear_to_srgb8(pc->rgb[i]);
  }
  rc = st_points_ply_write(path, pc->n, xyz, pc->normals, rgb8, binary);
  free(xyz), free(rgb8);
  return rc;
}

/* ---- a trained model as a source ---- */


struct st_export_model {
  st_export_source src;
  st_field *field;
  st_occupancy *occ;
  st_field_ws *ws;
  st_model_state state;
  st_dataset *ds;
  st_export_view *views;
  st_view_image *imgs;
  st_camera *cams; /* rescaled copies, one per view */
  size_t nviews;
  float *g; /* 3 * EVAL_BATCH contracted coordinates */
  float *tmp; /* 4 * EVAL_BATCH */
};

static int model_density(void *user, size_t n, const float *x, const float *y, const float *z, float *sigma) {
  st_export_model *m = user;
  for (size_t i0 = 0; i0 < n; i0 += EVAL_BATCH) {
    size_t k = n - i0 < EVAL_BATCH ? n - i0 : EVAL_BATCH;
    float *gx = m->g, *gy = gx + EVAL_BATCH, *gz = gy + EVAL_BATCH;
    st_field_contract(k, x + i0, y + i0, z + i0, gx, gy, gz);
    int rc = st_field_density(m->field, m->ws, k, gx, gy, gz, sigma + i0);
    if (rc) return rc;
  }
  return ST_OK;
}

static int model_color(void *user, size_t n, const float *x, const float *y, const float *z, float *rgb) {
  st_export_model *m = user;
  const int vd = st_field_get_config(m->field)->view_dependent;
  for (size_t i0 = 0; i0 < n; i0 += EVAL_BATCH) {
    size_t k = n - i0 < EVAL_BATCH ? n - i0 : EVAL_BATCH;
    float *gx = m->g, *gy = gx + EVAL_BATCH, *gz = gy + EVAL_BATCH;
    float *sig = m->tmp, *r = sig + EVAL_BATCH, *gg = r + EVAL_BATCH, *b = gg + EVAL_BATCH;
    st_field_contract(k, x + i0, y + i0, z + i0, gx, gy, gz);
    float *dx = NULL, *dy = NULL, *dz = NULL;
    float *dirs = NULL;
    if (vd) {
      /* a view-dependent colour has no single clean value: look straight
       * down the normalised -z axis (documented in docs/meshes.md) */
      dirs = malloc(3 * k * sizeof(float));
      if (!dirs) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
      for (size_t i = 0; i < k; i++) dirs[i] = 0, dirs[k + i] = 0, dirs[2 * k + i] = -1;
      dx = dirs, dy = dirs + k, dz = dirs + 2 * k;
    }
    int rc = st_field_forward(m->field, m->ws, k, gx, gy, gz, dx, dy, dz, sig, r, gg, b);
    free(dirs);
    if (rc) return rc;
    for (size_t i = 0; i < k; i++) {
      rgb[i0 + i] = r[i];
      rgb[n + i0 + i] = gg[i];
      rgb[2 * n + i0 + i] = b[i];
    }
  }
  return ST_OK;
}

void st_export_model_free(st_export_model *m) {
  if (!m) return;
  for (size_t i = 0; i < m->nviews; i++) st_view_image_free(&m->imgs[i]);
  free(m->imgs), free(m->views), free(m->cams), free(m->g), free(m->tmp);
  st_field_ws_free(m->ws);
  st_field_free(m->field);
  st_occ_free(m->occ);
  st_dataset_free(m->ds);
  free(m);
}

/* COLMAP's Camera::Rescale: focal lengths and the principal point scale with
 * the image, distortion coefficients (normalised coordinates) do not. */
static int rescale_camera(const st_camera *in, double scale, st_camera *out) {
  *out = *in;
  if (!(scale > 0) || scale == 1) return ST_OK;
  if (scale > 1) return st_error_set(ST_ERR_ARG, "--view_scale %g: must be in (0, 1]", scale);
  uint64_t w = (uint64_t)llround((double)in->width * scale), h = (uint64_t)llround((double)in->height * scale);
  if (w < 1) w = 1;
  if (h < 1) h = 1;
  double sx = (double)w / (double)in->width, sy = (double)h / (double)in->height;
  out->width = w, out->height = h;
  switch (in->model_id) {
  case ST_CAM_SIMPLE_PINHOLE:
  case ST_CAM_SIMPLE_RADIAL:
  case ST_CAM_RADIAL:
  case ST_CAM_SIMPLE_RADIAL_FISHEYE:
  case ST_CAM_RADIAL_FISHEYE:
    out->params[0] *= 0.5 * (sx + sy), out->params[1] *= sx, out->params[2] *= sy;
    break;
  default: /* fx fy cx cy first */
    out->params[0] *= sx, out->params[1] *= sy, out->params[2] *= sx, out->params[3] *= sy;
    break;
  }
  return ST_OK;
}

const st_export_source *st_export_model_source(const st_export_model *m) { return &m->src; }

int st_export_model_load(st_export_model **out, const st_export_model_config *c) {
  *out = NULL;
  st_export_model *m = calloc(1, sizeof *m);
  if (!m) return st_error_set(ST_ERR_NOMEM, "export: out of memory");
  char ckpt[4096], sparse[4096];
  int rc;
  if ((rc = st_path_join(ckpt, sizeof ckpt, c->model_path, "field.ckpt")) ||
      (rc = st_path_join(sparse, sizeof sparse, c->model_path, "sparse")))
    goto fail;
  if ((rc = st_trained_load(ckpt, &m->field, &m->occ, &m->state))) goto fail;
  if ((rc = st_field_ws_create(&m->ws, m->field, EVAL_BATCH, 1))) goto fail;
  m->g = malloc(3 * (size_t)EVAL_BATCH * sizeof(float));
  m->tmp = malloc(4 * (size_t)EVAL_BATCH * sizeof(float));
  if (!m->g || !m->tmp) {
    rc = st_error_set(ST_ERR_NOMEM, "export: out of memory");
    goto fail;
  }
  st_dataset_config dc;
  st_dataset_config_default(&dc);
  dc.input_path = c->input_path ? c->input_path : sparse;
  dc.image_path = ".";
  dc.test_image_list_path = c->test_list_path;
  dc.load_train = 0;
  if ((rc = st_dataset_load(&m->ds, &dc))) goto fail;
  st_dataset_set_norm(m->ds, &m->state.norm);
  const st_model *model = st_dataset_model(m->ds);
  size_t ntr = st_dataset_num_train(m->ds);
  size_t nv = ntr;
  if (c->max_views > 0 && (size_t)c->max_views < nv) nv = (size_t)c->max_views;
  m->views = calloc(nv ? nv : 1, sizeof *m->views);
  m->imgs = calloc(nv ? nv : 1, sizeof *m->imgs);
  m->cams = calloc(nv ? nv : 1, sizeof *m->cams);
  if (!m->views || !m->imgs || !m->cams) {
    rc = st_error_set(ST_ERR_NOMEM, "export: out of memory");
    goto fail;
  }
  st_view_config vc;
  st_view_config_default(&vc);
  vc.medium_kind = m->state.medium_kind;
  vc.min_contrast = c->min_contrast;
  for (size_t k = 0; k < nv; k++) {
    size_t ti = nv == ntr ? k : (size_t)((double)k * (double)(ntr - 1) / (double)(nv > 1 ? nv - 1 : 1) + 0.5);
    size_t ii = st_dataset_train_image(m->ds, ti);
    const st_image_rec *im = &model->images[ii];
    const st_camera *cam0 = st_model_find_camera(model, im->camera_id);
    st_camera *cam = &m->cams[k];
    if ((rc = rescale_camera(cam0, c->view_scale, cam))) goto fail;
    float near, far;
    st_dataset_near_far(m->ds, ii, &near, &far);
    if ((rc = st_render_view(m->field, m->occ, &m->state.norm, cam, im, near, far, &vc, &m->imgs[k]))) goto fail;
    m->nviews = k + 1;
    /* keep only the planes the export reads (a view holds 14 floats a pixel) */
    st_view_image *vi = &m->imgs[k];
    free(vi->direct), free(vi->backscatter);
    vi->direct = vi->backscatter = NULL;
    if (c->with_medium) {
      free(vi->clean);
      vi->clean = NULL;
    } else {
      free(vi->rgb);
      vi->rgb = NULL;
    }
    m->views[k].cam = cam;
    m->views[k].im = im;
    m->views[k].color = c->with_medium ? m->imgs[k].rgb : m->imgs[k].clean;
    m->views[k].depth = m->imgs[k].depth;
    m->views[k].opacity = m->imgs[k].opacity;
    m->views[k].far = isfinite(far) ? far / m->state.norm.scale : 0;
    if (c->progress) fprintf(stderr, "seathru export: rendered view %zu/%zu %s\n", k + 1, nv, im->name);
  }
  st_export_source *s = &m->src;
  s->norm = m->state.norm;
  s->density = model_density;
  s->density_user = m;
  s->color = model_color;
  s->color_user = m;
  s->views = m->views;
  s->num_views = m->nviews;
  /* region of interest: the occupied occupancy cells inside the unit cube
   * (contraction is g = (x + 2) / 4 there) */
  int R = st_occ_resolution(m->occ);
  double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int iz = 0; iz < R; iz++)
    for (int iy = 0; iy < R; iy++)
      for (int ix = 0; ix < R; ix++) {
        if (!st_occ_cell_occupied(m->occ, ix, iy, iz)) continue;
        int id[3] = {ix, iy, iz};
        for (int a = 0; a < 3; a++) {
          double c0 = 4.0 * id[a] / R - 2, c1 = 4.0 * (id[a] + 1) / R - 2;
          if (c1 <= -1 || c0 >= 1) goto next;
        }
        for (int a = 0; a < 3; a++) {
          double c0 = 4.0 * id[a] / R - 2, c1 = 4.0 * (id[a] + 1) / R - 2;
          lo[a] = fmin(lo[a], fmax(c0, -1));
          hi[a] = fmax(hi[a], fmin(c1, 1));
        }
      next:;
      }
  if (lo[0] < hi[0] && lo[1] < hi[1] && lo[2] < hi[2]) {
    s->has_roi = 1;
    memcpy(s->roi_lo, lo, sizeof lo);
    memcpy(s->roi_hi, hi, sizeof hi);
  }
  *out = m;
  return ST_OK;
fail:
  st_export_model_free(m);
  return rc;
}
