#include "mesh/st_atlas.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"

/* Cell layout: cells of c x c texels; a cell holds two triangles, the lower
 * left one with corners (g, g), (c-g-3, g), (g, c-g-3) and the upper right
 * one mirrored, g = 2 texels from the cell edge.  The baker fills texels
 * whose centres lie within CLAIM = 1.5 texels of a chart (bilinear lookups
 * inside the chart read texels up to sqrt(2) away), and the charts are at
 * least 4 texels apart (2 + 2 across a cell edge, 6/sqrt(2) across the
 * diagonal), so no texel is claimed by two charts. */
#define CLAIM 1.5
typedef struct {
  int size, cell, per_row;
} layout;

static int make_layout(size_t ntri, int size, layout *L) {
  size_t cells = (ntri + 1) / 2;
  int per_row = (int)ceil(sqrt((double)cells));
  if (per_row < 1) per_row = 1;
  L->size = size;
  L->per_row = per_row;
  L->cell = size / per_row;
  return L->cell >= 12 ? 0 : -1; /* gutters (4) + diagonal gap (6) + a little interior */
}

/* Texel-space corners (x right, y down) of triangle t's chart. */
static void chart_corners(const layout *L, size_t t, double c[3][2]) {
  size_t cell = t / 2;
  double x0 = (double)(cell % (size_t)L->per_row) * L->cell, y0 = (double)(cell / (size_t)L->per_row) * L->cell;
  double g = 2.0, n = L->cell;
  if (t % 2 == 0) {
    c[0][0] = x0 + g, c[0][1] = y0 + g;
    c[1][0] = x0 + n - g - 3, c[1][1] = y0 + g;
    c[2][0] = x0 + g, c[2][1] = y0 + n - g - 3;
  } else {
    c[0][0] = x0 + n - g, c[0][1] = y0 + n - g;
    c[1][0] = x0 + g + 3, c[1][1] = y0 + n - g;
    c[2][0] = x0 + n - g, c[2][1] = y0 + g + 3;
  }
}

/* Closest point of triangle c to p in 2D: returns the distance and its
 * barycentric coordinates b (b >= 0, sum 1). */
static double closest_on_triangle(const double c[3][2], double px, double py, double b[3]) {
  double det = (c[1][0] - c[0][0]) * (c[2][1] - c[0][1]) - (c[2][0] - c[0][0]) * (c[1][1] - c[0][1]);
  double l1 = ((px - c[0][0]) * (c[2][1] - c[0][1]) - (c[2][0] - c[0][0]) * (py - c[0][1])) / det;
  double l2 = ((c[1][0] - c[0][0]) * (py - c[0][1]) - (px - c[0][0]) * (c[1][1] - c[0][1])) / det;
  double l0 = 1 - l1 - l2;
  if (l0 >= 0 && l1 >= 0 && l2 >= 0) {
    b[0] = l0, b[1] = l1, b[2] = l2;
    return 0;
  }
  double best = INFINITY;
  for (int e = 0; e < 3; e++) {
    int i = e, j = (e + 1) % 3;
    double ex = c[j][0] - c[i][0], ey = c[j][1] - c[i][1];
    double t = ((px - c[i][0]) * ex + (py - c[i][1]) * ey) / (ex * ex + ey * ey);
    t = t < 0 ? 0 : t > 1 ? 1 : t;
    double qx = c[i][0] + t * ex - px, qy = c[i][1] + t * ey - py, d = sqrt(qx * qx + qy * qy);
    if (d < best) {
      best = d;
      b[0] = b[1] = b[2] = 0;
      b[i] = 1 - t, b[j] = t;
    }
  }
  return best;
}

int st_atlas_unwrap(st_mesh *m, int texture_size) {
  layout L;
  if (texture_size < 16 || make_layout(m->num_triangles, texture_size, &L))
    return st_error_set(ST_ERR_ARG, "texture atlas: %zu triangles do not fit a %dx%d texture (use a larger --texture_size or fewer faces)",
                        m->num_triangles, texture_size, texture_size);
  size_t nv = 3 * m->num_triangles;
  float *pos = malloc(nv * 3 * sizeof(float)), *uv = malloc(nv * 2 * sizeof(float));
  float *col = m->colors ? malloc(nv * 3 * sizeof(float)) : NULL;
  float *nrm = m->normals ? malloc(nv * 3 * sizeof(float)) : NULL;
  uint32_t *tri = malloc(nv * sizeof(uint32_t));
  if (!pos || !uv || !tri || (m->colors && !col) || (m->normals && !nrm)) {
    free(pos), free(uv), free(col), free(nrm), free(tri);
    return st_error_set(ST_ERR_NOMEM, "texture atlas: out of memory");
  }
  for (size_t t = 0; t < m->num_triangles; t++) {
    double c[3][2];
    chart_corners(&L, t, c);
    for (int k = 0; k < 3; k++) {
      size_t v = m->triangles[3 * t + k], o = 3 * t + (size_t)k;
      memcpy(pos + 3 * o, m->positions + 3 * v, 3 * sizeof(float));
      if (col) memcpy(col + 3 * o, m->colors + 3 * v, 3 * sizeof(float));
      if (nrm) memcpy(nrm + 3 * o, m->normals + 3 * v, 3 * sizeof(float));
      uv[2 * o] = (float)(c[k][0] / L.size);
      uv[2 * o + 1] = (float)(1.0 - c[k][1] / L.size);
      tri[o] = (uint32_t)o;
    }
  }
  free(m->positions), free(m->colors), free(m->normals), free(m->uvs), free(m->triangles);
  m->positions = pos, m->colors = col, m->normals = nrm, m->uvs = uv, m->triangles = tri;
  m->num_vertices = nv;
  return ST_OK;
}

int st_atlas_bake(const st_mesh *m, int size, st_atlas_color_fn fn, void *user, float *texels) {
  if (!m->uvs) return st_error_set(ST_ERR_ARG, "texture atlas: mesh has no UVs (unwrap first)");
  memset(texels, 0, (size_t)size * (size_t)size * 3 * sizeof(float));
#pragma omp parallel for schedule(dynamic, 64)
  for (size_t t = 0; t < m->num_triangles; t++) {
    const uint32_t *f = m->triangles + 3 * t;
    double c[3][2];
    for (int k = 0; k < 3; k++) c[k][0] = m->uvs[2 * f[k]] * size, c[k][1] = (1.0 - m->uvs[2 * f[k] + 1]) * size;
    double det = (c[1][0] - c[0][0]) * (c[2][1] - c[0][1]) - (c[2][0] - c[0][0]) * (c[1][1] - c[0][1]);
    if (fabs(det) < 1e-12) continue;
    int x0 = (int)floor(fmin(c[0][0], fmin(c[1][0], c[2][0])) - CLAIM), x1 = (int)ceil(fmax(c[0][0], fmax(c[1][0], c[2][0])) + CLAIM);
    int y0 = (int)floor(fmin(c[0][1], fmin(c[1][1], c[2][1])) - CLAIM), y1 = (int)ceil(fmax(c[0][1], fmax(c[1][1], c[2][1])) + CLAIM);
    if (x0 < 0) x0 = 0;
    if (y0 < 0) y0 = 0;
    if (x1 >= size) x1 = size - 1;
    if (y1 >= size) y1 = size - 1;
    float sum[3] = {0, 0, 0};
    int nsum = 0;
    /* Texels within CLAIM of the chart get the colour of the closest
     * surface point, so the gutter repeats the chart's edge. */
    for (int y = y0; y <= y1; y++)
      for (int x = x0; x <= x1; x++) {
        double b[3];
        if (closest_on_triangle(c, x + 0.5, y + 0.5, b) > CLAIM) continue;
        float p[3], n[3] = {0, 0, 0};
        for (int k = 0; k < 3; k++) {
          p[k] = (float)(b[0] * m->positions[3 * f[0] + k] + b[1] * m->positions[3 * f[1] + k] + b[2] * m->positions[3 * f[2] + k]);
          if (m->normals)
            n[k] = (float)(b[0] * m->normals[3 * f[0] + k] + b[1] * m->normals[3 * f[1] + k] + b[2] * m->normals[3 * f[2] + k]);
        }
        float rgb[3];
        float *dst = texels + 3 * ((size_t)y * (size_t)size + (size_t)x);
        if (fn(user, p, n, rgb) == 0) {
          memcpy(dst, rgb, sizeof rgb);
          for (int k = 0; k < 3; k++) sum[k] += rgb[k];
          nsum++;
        } else {
          dst[0] = -1; /* unknown: filled with the chart mean below */
        }
      }
    /* Unknown texels take the mean of the known ones of the same chart. */
    for (int y = y0; y <= y1; y++)
      for (int x = x0; x <= x1; x++) {
        float *dst = texels + 3 * ((size_t)y * (size_t)size + (size_t)x);
        double bb[3];
        if (dst[0] == -1 && closest_on_triangle(c, x + 0.5, y + 0.5, bb) <= CLAIM)
          for (int k = 0; k < 3; k++) dst[k] = nsum ? sum[k] / (float)nsum : 0.0f;
      }
  }
  return ST_OK;
}
