#include "mesh/st_surface.h"

#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

/* The 12 cube edges as pairs of corner indices; corner c has offset
 * (c & 1, (c >> 1) & 1, (c >> 2) & 1). */
static const int k_edges[12][2] = {{0, 1}, {2, 3}, {4, 5}, {6, 7}, {0, 2}, {1, 3},
                                   {4, 6}, {5, 7}, {0, 4}, {1, 5}, {2, 6}, {3, 7}};

int st_surface_nets(const float *values, int64_t nx, int64_t ny, int64_t nz, const double lo[3], double step,
                    float iso, st_mesh *out) {
  memset(out, 0, sizeof *out);
  if (nx < 2 || ny < 2 || nz < 2) return st_error_set(ST_ERR_ARG, "surface nets: grid %lldx%lldx%lld too small",
                                                      (long long)nx, (long long)ny, (long long)nz);
  const int64_t cx = nx - 1, cy = ny - 1, cz = nz - 1;
  const size_t ncells = (size_t)cx * (size_t)cy * (size_t)cz;
  uint32_t *cell_vertex = malloc(ncells * sizeof(uint32_t));
  if (!cell_vertex) return st_error_set(ST_ERR_NOMEM, "surface nets: out of memory (%zu cells)", ncells);
  size_t vcap = 1024, nv = 0;
  float *verts = malloc(vcap * 3 * sizeof(float));
  if (!verts) {
    free(cell_vertex);
    return st_error_set(ST_ERR_NOMEM, "surface nets: out of memory");
  }
#define VAL(x, y, z) values[((size_t)(z) * (size_t)ny + (size_t)(y)) * (size_t)nx + (size_t)(x)]
  /* Pass 1: a vertex per crossed cell at the mean of its edge crossings
   * (linear interpolation of the samples along each crossed edge). */
  for (int64_t z = 0; z < cz; z++)
    for (int64_t y = 0; y < cy; y++)
      for (int64_t x = 0; x < cx; x++) {
        size_t ci = ((size_t)z * (size_t)cy + (size_t)y) * (size_t)cx + (size_t)x;
        float v[8];
        int mask = 0;
        for (int c = 0; c < 8; c++) {
          v[c] = VAL(x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1));
          if (v[c] > iso) mask |= 1 << c;
        }
        if (mask == 0 || mask == 255) {
          cell_vertex[ci] = UINT32_MAX;
          continue;
        }
        double p[3] = {0, 0, 0};
        int ncross = 0;
        for (int e = 0; e < 12; e++) {
          int a = k_edges[e][0], b = k_edges[e][1];
          if (((mask >> a) & 1) == ((mask >> b) & 1)) continue;
          double t = (double)(iso - v[a]) / (double)(v[b] - v[a]);
          for (int k = 0; k < 3; k++) {
            double pa = (a >> k) & 1, pb = (b >> k) & 1;
            p[k] += pa + t * (pb - pa);
          }
          ncross++;
        }
        if (nv == vcap) {
          float *nvp = realloc(verts, vcap * 2 * 3 * sizeof(float));
          if (!nvp) {
            free(verts), free(cell_vertex);
            return st_error_set(ST_ERR_NOMEM, "surface nets: out of memory");
          }
          verts = nvp;
          vcap *= 2;
        }
        verts[3 * nv + 0] = (float)(lo[0] + ((double)x + p[0] / ncross) * step);
        verts[3 * nv + 1] = (float)(lo[1] + ((double)y + p[1] / ncross) * step);
        verts[3 * nv + 2] = (float)(lo[2] + ((double)z + p[2] / ncross) * step);
        cell_vertex[ci] = (uint32_t)nv++;
      }
  /* Pass 2: each crossed grid edge whose four neighbouring cells exist
   * gives a quad through their vertices, oriented by which end is inside. */
  size_t tcap = 2048, nt = 0;
  uint32_t *tris = malloc(tcap * 3 * sizeof(uint32_t));
  if (!tris) {
    free(verts), free(cell_vertex);
    return st_error_set(ST_ERR_NOMEM, "surface nets: out of memory");
  }
#define CELL(x, y, z) cell_vertex[((size_t)(z) * (size_t)cy + (size_t)(y)) * (size_t)cx + (size_t)(x)]
  for (int64_t z = 0; z < nz; z++)
    for (int64_t y = 0; y < ny; y++)
      for (int64_t x = 0; x < nx; x++) {
        int in0 = VAL(x, y, z) > iso;
        for (int axis = 0; axis < 3; axis++) {
          int64_t x1 = x + (axis == 0), y1 = y + (axis == 1), z1 = z + (axis == 2);
          if (x1 >= nx || y1 >= ny || z1 >= nz) continue;
          int in1 = VAL(x1, y1, z1) > iso;
          if (in0 == in1) continue;
          /* The four cells around this edge: offsets in the two other axes. */
          int u = (axis + 1) % 3, w = (axis + 2) % 3;
          int64_t base[3] = {x, y, z};
          uint32_t q[4];
          int ok = 1;
          static const int du[4] = {0, 1, 1, 0}, dw[4] = {0, 0, 1, 1};
          for (int k = 0; k < 4 && ok; k++) {
            int64_t c[3] = {base[0], base[1], base[2]};
            c[u] -= 1 - du[k];
            c[w] -= 1 - dw[k];
            if (c[0] < 0 || c[1] < 0 || c[2] < 0 || c[0] >= cx || c[1] >= cy || c[2] >= cz) ok = 0;
            else q[k] = CELL(c[0], c[1], c[2]);
          }
          if (!ok) continue;
          if (nt + 2 > tcap) {
            uint32_t *ntp = realloc(tris, tcap * 2 * 3 * sizeof(uint32_t));
            if (!ntp) {
              free(verts), free(cell_vertex), free(tris);
              return st_error_set(ST_ERR_NOMEM, "surface nets: out of memory");
            }
            tris = ntp;
            tcap *= 2;
          }
          /* (u, w, axis) is a right-handed cycle, so q0..q3 run
           * counter-clockwise seen from +axis; the outside is where the
           * value is low. */
          int flip = in0; /* inside at the low end: outside faces +axis */
          uint32_t a = q[0], b = flip ? q[1] : q[3], c = q[2], d = flip ? q[3] : q[1];
          tris[3 * nt + 0] = a, tris[3 * nt + 1] = b, tris[3 * nt + 2] = c, nt++;
          tris[3 * nt + 0] = a, tris[3 * nt + 1] = c, tris[3 * nt + 2] = d, nt++;
        }
      }
#undef CELL
#undef VAL
  free(cell_vertex);
  out->positions = verts;
  out->num_vertices = nv;
  out->triangles = tris;
  out->num_triangles = nt;
  return ST_OK;
}

static uint32_t uf_find(uint32_t *p, uint32_t a) {
  while (p[a] != a) a = p[a] = p[p[a]];
  return a;
}

static int cmp_size_desc(const void *a, const void *b) {
  size_t x = ((const size_t *)a)[0], y = ((const size_t *)b)[0];
  return x < y ? 1 : x > y ? -1 : 0;
}

int st_mesh_remove_small_components(st_mesh *m, size_t min_triangles, size_t keep_largest) {
  if (m->num_triangles == 0) return ST_OK;
  uint32_t *parent = malloc(m->num_vertices * sizeof(uint32_t));
  size_t *count = calloc(m->num_vertices, sizeof(size_t));
  uint32_t *vmap = malloc(m->num_vertices * sizeof(uint32_t));
  if (!parent || !count || !vmap) {
    free(parent), free(count), free(vmap);
    return st_error_set(ST_ERR_NOMEM, "mesh: out of memory");
  }
  for (size_t i = 0; i < m->num_vertices; i++) parent[i] = (uint32_t)i;
  for (size_t t = 0; t < m->num_triangles; t++) {
    uint32_t a = uf_find(parent, m->triangles[3 * t]);
    for (int k = 1; k < 3; k++) {
      uint32_t b = uf_find(parent, m->triangles[3 * t + k]);
      if (a != b) parent[b] = a;
    }
  }
  for (size_t t = 0; t < m->num_triangles; t++) count[uf_find(parent, m->triangles[3 * t])]++;
  size_t threshold = min_triangles;
  if (keep_largest > 0) {
    /* The k-th largest component size becomes the threshold (ties kept). */
    size_t ncomp = 0;
    for (size_t i = 0; i < m->num_vertices; i++)
      if (count[i]) ncomp++;
    size_t *sizes = malloc((ncomp ? ncomp : 1) * sizeof(size_t));
    if (!sizes) {
      free(parent), free(count), free(vmap);
      return st_error_set(ST_ERR_NOMEM, "mesh: out of memory");
    }
    size_t j = 0;
    for (size_t i = 0; i < m->num_vertices; i++)
      if (count[i]) sizes[j++] = count[i];
    qsort(sizes, ncomp, sizeof(size_t), cmp_size_desc);
    if (keep_largest <= ncomp && sizes[keep_largest - 1] > threshold) threshold = sizes[keep_largest - 1];
    free(sizes);
  }
  size_t nt = 0, nv = 0;
  for (size_t i = 0; i < m->num_vertices; i++) vmap[i] = UINT32_MAX;
  for (size_t t = 0; t < m->num_triangles; t++) {
    if (count[uf_find(parent, m->triangles[3 * t])] < threshold) continue;
    for (int k = 0; k < 3; k++) {
      uint32_t v = m->triangles[3 * t + k];
      if (vmap[v] == UINT32_MAX) {
        vmap[v] = (uint32_t)nv;
        nv++;
      }
      m->triangles[3 * nt + k] = vmap[v];
    }
    nt++;
  }
  /* Compact every per-vertex array in the order of the new indices. */
  float **attr[4] = {&m->positions, &m->colors, &m->normals, &m->uvs};
  const int width[4] = {3, 3, 3, 2};
  for (int a = 0; a < 4; a++) {
    if (!*attr[a]) continue;
    float *dst = malloc((nv ? nv : 1) * (size_t)width[a] * sizeof(float));
    if (!dst) {
      free(parent), free(count), free(vmap);
      return st_error_set(ST_ERR_NOMEM, "mesh: out of memory");
    }
    for (size_t i = 0; i < m->num_vertices; i++)
      if (vmap[i] != UINT32_MAX)
        memcpy(dst + (size_t)width[a] * vmap[i], *attr[a] + (size_t)width[a] * i, (size_t)width[a] * sizeof(float));
    free(*attr[a]);
    *attr[a] = dst;
  }
  m->num_vertices = nv;
  m->num_triangles = nt;
  free(parent), free(count), free(vmap);
  return ST_OK;
}
