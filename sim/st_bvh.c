#include "sim/st_bvh.h"

#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

#define LEAF_MAX 4
#define STACK_MAX 128

typedef struct {
  float lo[3], hi[3];
  uint32_t first; /* leaf: first triangle in order[]; inner: right child index */
  uint32_t count; /* leaf: number of triangles; inner: 0 */
  uint32_t axis;  /* split axis in bits 0-1, left child index above */
} node;

struct st_bvh {
  node *nodes;
  size_t num_nodes, cap_nodes;
  /* Triangles stored in tree order, vertices expanded: 9 floats each, so a
   * leaf test touches one contiguous block. */
  float *tv;
  uint32_t *order; /* tree position -> input triangle index */
  size_t num_tris;
  double lo[3], hi[3];
};

typedef struct {
  float c[3];
  float lo[3], hi[3];
} tri_box;

static size_t new_node(st_bvh *b) {
  if (b->num_nodes == b->cap_nodes) {
    size_t nc = b->cap_nodes ? b->cap_nodes * 2 : 1024;
    node *nn = realloc(b->nodes, nc * sizeof *nn);
    if (!nn) return SIZE_MAX;
    b->nodes = nn;
    b->cap_nodes = nc;
  }
  return b->num_nodes++;
}

/* Iterative build with an explicit work list; recursion depth of a median
 * split is logarithmic but degenerate inputs (all centroids equal) are
 * handled by splitting by count. */
static int build(st_bvh *b, tri_box *boxes, uint32_t *idx, size_t n) {
  typedef struct { size_t node, begin, end; } job;
  size_t jcap = 256, nj = 0;
  job *jobs = malloc(jcap * sizeof *jobs);
  if (!jobs) return st_error_set(ST_ERR_NOMEM, "bvh: out of memory");
  size_t root = new_node(b);
  if (root == SIZE_MAX) {
    free(jobs);
    return st_error_set(ST_ERR_NOMEM, "bvh: out of memory");
  }
  jobs[nj++] = (job){root, 0, n};
  while (nj) {
    job j = jobs[--nj];
    float lo[3] = {FLT_MAX, FLT_MAX, FLT_MAX}, hi[3] = {-FLT_MAX, -FLT_MAX, -FLT_MAX};
    float clo[3] = {FLT_MAX, FLT_MAX, FLT_MAX}, chi[3] = {-FLT_MAX, -FLT_MAX, -FLT_MAX};
    for (size_t i = j.begin; i < j.end; i++) {
      const tri_box *t = &boxes[idx[i]];
      for (int k = 0; k < 3; k++) {
        lo[k] = t->lo[k] < lo[k] ? t->lo[k] : lo[k];
        hi[k] = t->hi[k] > hi[k] ? t->hi[k] : hi[k];
        clo[k] = t->c[k] < clo[k] ? t->c[k] : clo[k];
        chi[k] = t->c[k] > chi[k] ? t->c[k] : chi[k];
      }
    }
    node *nd = &b->nodes[j.node];
    memcpy(nd->lo, lo, sizeof lo);
    memcpy(nd->hi, hi, sizeof hi);
    size_t cnt = j.end - j.begin;
    if (cnt <= LEAF_MAX) {
      nd->first = (uint32_t)j.begin;
      nd->count = (uint32_t)cnt;
      nd->axis = 0;
      continue;
    }
    int axis = 0;
    for (int k = 1; k < 3; k++)
      if (chi[k] - clo[k] > chi[axis] - clo[axis]) axis = k;
    float mid = 0.5f * (clo[axis] + chi[axis]);
    size_t a = j.begin, e = j.end;
    while (a < e) {
      if (boxes[idx[a]].c[axis] < mid) a++;
      else {
        uint32_t tmp = idx[a];
        idx[a] = idx[--e];
        idx[e] = tmp;
      }
    }
    if (a == j.begin || a == j.end) a = j.begin + cnt / 2; /* coincident centroids */
    size_t left = new_node(b);
    size_t right = new_node(b);
    if (left == SIZE_MAX || right == SIZE_MAX) {
      free(jobs);
      return st_error_set(ST_ERR_NOMEM, "bvh: out of memory");
    }
    /* Inner node: right child in `first`, left child in the bits of `axis`
     * above the two axis bits. */
    nd = &b->nodes[j.node];
    nd->first = (uint32_t)right;
    nd->count = 0;
    nd->axis = (uint32_t)axis | ((uint32_t)left << 2);
    if (nj + 2 > jcap) {
      jcap *= 2;
      job *nj2 = realloc(jobs, jcap * sizeof *jobs);
      if (!nj2) {
        free(jobs);
        return st_error_set(ST_ERR_NOMEM, "bvh: out of memory");
      }
      jobs = nj2;
    }
    jobs[nj++] = (job){right, a, j.end};
    jobs[nj++] = (job){left, j.begin, a};
  }
  free(jobs);
  return ST_OK;
}

int st_bvh_build(st_bvh **out, const float *pos, size_t nv, const uint32_t *tris, size_t nt) {
  *out = NULL;
  if (nt == 0) return st_error_set(ST_ERR_ARG, "bvh: no triangles");
  if (nt > (SIZE_MAX / 36) || nt >= (1u << 28)) return st_error_set(ST_ERR_NOMEM, "bvh: too many triangles (%zu)", nt);
  st_bvh *b = calloc(1, sizeof *b);
  tri_box *boxes = malloc(nt * sizeof *boxes);
  uint32_t *idx = malloc(nt * sizeof *idx);
  if (!b || !boxes || !idx) {
    free(b), free(boxes), free(idx);
    return st_error_set(ST_ERR_NOMEM, "bvh: out of memory for %zu triangles", nt);
  }
  for (int k = 0; k < 3; k++) b->lo[k] = DBL_MAX, b->hi[k] = -DBL_MAX;
  for (size_t i = 0; i < nt; i++) {
    tri_box *t = &boxes[i];
    for (int k = 0; k < 3; k++) t->lo[k] = FLT_MAX, t->hi[k] = -FLT_MAX;
    for (int v = 0; v < 3; v++) {
      uint32_t vi = tris[3 * i + v];
      if (vi >= nv) {
        free(b), free(boxes), free(idx);
        return st_error_set(ST_ERR_FORMAT, "bvh: triangle %zu references vertex %u of %zu", i, vi, nv);
      }
      for (int k = 0; k < 3; k++) {
        float p = pos[3 * (size_t)vi + k];
        if (!isfinite(p)) {
          free(b), free(boxes), free(idx);
          return st_error_set(ST_ERR_NUMERIC, "bvh: vertex %u is not finite", vi);
        }
        t->lo[k] = fminf(t->lo[k], p);
        t->hi[k] = fmaxf(t->hi[k], p);
        if (p < b->lo[k]) b->lo[k] = p;
        if (p > b->hi[k]) b->hi[k] = p;
      }
    }
    for (int k = 0; k < 3; k++) t->c[k] = 0.5f * (t->lo[k] + t->hi[k]);
    idx[i] = (uint32_t)i;
  }
  int rc = build(b, boxes, idx, nt);
  free(boxes);
  if (rc) {
    free(idx);
    st_bvh_free(b);
    return rc;
  }
  b->tv = malloc(nt * 9 * sizeof *b->tv);
  if (!b->tv) {
    free(idx);
    st_bvh_free(b);
    return st_error_set(ST_ERR_NOMEM, "bvh: out of memory");
  }
  for (size_t i = 0; i < nt; i++)
    for (int v = 0; v < 3; v++)
      memcpy(&b->tv[9 * i + 3 * v], &pos[3 * (size_t)tris[3 * (size_t)idx[i] + v]], 3 * sizeof(float));
  b->order = idx;
  b->num_tris = nt;
  *out = b;
  return ST_OK;
}

void st_bvh_free(st_bvh *b) {
  if (!b) return;
  free(b->nodes);
  free(b->tv);
  free(b->order);
  free(b);
}

size_t st_bvh_num_nodes(const st_bvh *b) { return b->num_nodes; }

void st_bvh_bounds(const st_bvh *b, double lo[3], double hi[3]) {
  memcpy(lo, b->lo, sizeof b->lo);
  memcpy(hi, b->hi, sizeof b->hi);
}

/* Slab test; inv has the reciprocal direction (IEEE infinities for zero
 * components give the right answer except for 0*inf, avoided by the caller
 * nudging exact zeros). */
static inline int box_hit(const node *n, const double o[3], const double inv[3], double tmin, double tmax,
                          double *tnear) {
  for (int k = 0; k < 3; k++) {
    double t0 = (n->lo[k] - o[k]) * inv[k];
    double t1 = (n->hi[k] - o[k]) * inv[k];
    if (t0 > t1) {
      double s = t0;
      t0 = t1;
      t1 = s;
    }
    if (t0 > tmin) tmin = t0;
    if (t1 < tmax) tmax = t1;
    if (tmin > tmax) return 0;
  }
  *tnear = tmin;
  return 1;
}

/* Moller-Trumbore in double: the ranges feed eq. 7 and the depth ground
 * truth, so avoid float cancellation at grazing angles. */
static inline int tri_hit(const float *v, const double o[3], const double d[3], double tmin, double tmax, double *t,
                          double *bu, double *bv) {
  double e1[3], e2[3], p[3], s[3], q[3];
  for (int k = 0; k < 3; k++) e1[k] = (double)v[3 + k] - v[k], e2[k] = (double)v[6 + k] - v[k];
  p[0] = d[1] * e2[2] - d[2] * e2[1];
  p[1] = d[2] * e2[0] - d[0] * e2[2];
  p[2] = d[0] * e2[1] - d[1] * e2[0];
  double det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
  if (fabs(det) < 1e-18) return 0;
  double inv = 1.0 / det;
  for (int k = 0; k < 3; k++) s[k] = o[k] - v[k];
  double u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) * inv;
  if (u < 0.0 || u > 1.0) return 0;
  q[0] = s[1] * e1[2] - s[2] * e1[1];
  q[1] = s[2] * e1[0] - s[0] * e1[2];
  q[2] = s[0] * e1[1] - s[1] * e1[0];
  double w = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) * inv;
  if (w < 0.0 || u + w > 1.0) return 0;
  double tt = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) * inv;
  if (!(tt > tmin && tt < tmax)) return 0;
  *t = tt, *bu = u, *bv = w;
  return 1;
}

int st_bvh_intersect(const st_bvh *b, const double org[3], const double dir[3], double tmin, double tmax,
                     st_bvh_hit *hit) {
  double inv[3];
  for (int k = 0; k < 3; k++) {
    double d = dir[k];
    if (fabs(d) < 1e-300) d = d < 0 ? -1e-300 : 1e-300;
    inv[k] = 1.0 / d;
  }
  uint32_t stack[STACK_MAX];
  int sp = 0;
  uint32_t cur = 0;
  int found = 0;
  double best = tmax, bu = 0, bv = 0;
  uint32_t btri = 0;
  double tn;
  if (!box_hit(&b->nodes[0], org, inv, tmin, best, &tn)) return 0;
  for (;;) {
    const node *n = &b->nodes[cur];
    if (n->count) {
      for (uint32_t i = 0; i < n->count; i++) {
        double t, u, v;
        uint32_t ti = n->first + i;
        if (tri_hit(&b->tv[9 * (size_t)ti], org, dir, tmin, best, &t, &u, &v)) {
          best = t, bu = u, bv = v, btri = ti;
          found = 1;
        }
      }
    } else {
      uint32_t l = n->axis >> 2, r = n->first;
      double tl, tr;
      int hl = box_hit(&b->nodes[l], org, inv, tmin, best, &tl);
      int hr = box_hit(&b->nodes[r], org, inv, tmin, best, &tr);
      if (hl && hr) {
        uint32_t nearc = tl <= tr ? l : r, farc = tl <= tr ? r : l;
        if (sp < STACK_MAX) stack[sp++] = farc;
        cur = nearc;
        continue;
      }
      if (hl) {
        cur = l;
        continue;
      }
      if (hr) {
        cur = r;
        continue;
      }
    }
    if (sp == 0) break;
    cur = stack[--sp];
  }
  if (!found) return 0;
  hit->t = best;
  hit->tri = b->order[btri];
  hit->b1 = (float)bu;
  hit->b2 = (float)bv;
  return 1;
}
