/* Surface nets on analytic fields: a sphere comes out closed, manifold,
 * consistently oriented outwards, with the right radius and volume. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "mesh/st_surface.h"
#include "tests/st_test.h"

static float *sample(int64_t n, double lo, double step, double (*f)(double, double, double)) {
  float *v = malloc(sizeof(float) * (size_t)(n * n * n));
  for (int64_t z = 0; z < n; z++)
    for (int64_t y = 0; y < n; y++)
      for (int64_t x = 0; x < n; x++)
        v[(z * n + y) * n + x] = (float)f(lo + x * step, lo + y * step, lo + z * step);
  return v;
}

static double sphere(double x, double y, double z) { return 0.8 - sqrt(x * x + y * y + z * z); }
static double two_spheres(double x, double y, double z) {
  double a = 0.5 - sqrt((x - 0.5) * (x - 0.5) + y * y + z * z);
  double b = 0.2 - sqrt((x + 0.7) * (x + 0.7) + y * y + z * z);
  return fmax(a, b);
}

/* The iso-surface of f on an n^3 grid over [-1.2, 1.2]^3; returns the step. */
static double mesh_of(int64_t n, double (*f)(double, double, double), st_mesh *m) {
  const double lo = -1.2, step = 2.4 / (double)(n - 1);
  float *v = sample(n, lo, step, f);
  double lo3[3] = {lo, lo, lo};
  CHECK_OK(st_surface_nets(v, n, n, n, lo3, step, 0.0f, m));
  free(v);
  return step;
}

typedef struct { uint32_t a, b; } edge;
static int cmp_edge(const void *p, const void *q) {
  const edge *x = p, *y = q;
  if (x->a != y->a) return x->a < y->a ? -1 : 1;
  return x->b < y->b ? -1 : x->b > y->b;
}

ST_TEST(sphere_closed_oriented_accurate) {
  st_mesh m;
  const double step = mesh_of(48, sphere, &m);
  CHECK(m.num_triangles > 1000);
  double max_dev = 0, vol = 0;
  for (size_t i = 0; i < m.num_vertices; i++) {
    const float *p = m.positions + 3 * i;
    max_dev = fmax(max_dev, fabs(sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) - 0.8));
  }
  CHECK_MSG(max_dev < 0.5 * step, "vertex off the sphere by %g (step %g)", max_dev, step);
  for (size_t t = 0; t < m.num_triangles; t++) {
    const float *a = m.positions + 3 * m.triangles[3 * t], *b = m.positions + 3 * m.triangles[3 * t + 1],
                *c = m.positions + 3 * m.triangles[3 * t + 2];
    vol += (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) + a[2] * (b[0] * c[1] - b[1] * c[0])) / 6.0;
  }
  double truth = 4.0 / 3.0 * M_PI * 0.8 * 0.8 * 0.8;
  CHECK_MSG(fabs(vol - truth) < 0.02 * truth, "volume %g, sphere %g (positive = outward orientation)", vol, truth);
  /* Every directed edge appears once and its reverse once: closed, manifold
   * and consistently oriented. */
  size_t ne = 3 * m.num_triangles;
  edge *e = malloc(ne * sizeof(edge));
  for (size_t t = 0; t < m.num_triangles; t++)
    for (int k = 0; k < 3; k++) e[3 * t + k] = (edge){m.triangles[3 * t + k], m.triangles[3 * t + (k + 1) % 3]};
  qsort(e, ne, sizeof(edge), cmp_edge);
  size_t bad = 0;
  for (size_t i = 0; i < ne; i++) {
    if (i + 1 < ne && !cmp_edge(&e[i], &e[i + 1])) bad++; /* directed edge twice */
    edge r = {e[i].b, e[i].a};
    if (!bsearch(&r, e, ne, sizeof(edge), cmp_edge)) bad++;
  }
  free(e);
  CHECK_MSG(bad == 0, "%zu edges not shared by exactly two opposite half-edges", bad);
  /* Euler characteristic of a sphere: V - E + F = 2. */
  long euler = (long)m.num_vertices - (long)(ne / 2) + (long)m.num_triangles;
  CHECK_MSG(euler == 2, "Euler characteristic %ld", euler);
  st_mesh_free(&m);
}

ST_TEST(small_components_removed) {
  st_mesh m;
  mesh_of(48, two_spheres, &m);
  size_t before = m.num_triangles;
  CHECK_OK(st_mesh_remove_small_components(&m, 0, 1));
  CHECK(m.num_triangles < before && m.num_triangles > before / 2);
  for (size_t i = 0; i < m.num_vertices; i++) CHECK(m.positions[3 * i] > -0.05f); /* the small sphere is gone */
  for (size_t i = 0; i < 3 * m.num_triangles; i++) CHECK(m.triangles[i] < m.num_vertices);
  st_mesh_free(&m);
}

ST_TEST(rejects_tiny_grid) {
  float v[4] = {0};
  st_mesh m;
  double lo[3] = {0, 0, 0};
  CHECK(st_surface_nets(v, 1, 2, 2, lo, 1.0, 0.0f, &m) == ST_ERR_ARG);
}

#include "mesh/st_mesh_ops.h"

ST_TEST(decimation_keeps_shape_and_manifold) {
  st_mesh m;
  mesh_of(64, sphere, &m);
  size_t be, nmv;
  CHECK_OK(st_mesh_manifold_stats(&m, &be, &nmv));
  CHECK_MSG(be == 0 && nmv == 0, "surface nets sphere: %zu boundary edges, %zu non-manifold vertices", be, nmv);
  m.colors = malloc(m.num_vertices * 3 * sizeof(float));
  for (size_t i = 0; i < m.num_vertices; i++)
    for (int k = 0; k < 3; k++) m.colors[3 * i + k] = m.positions[3 * i + 2] > 0 ? 1.0f : 0.0f;
  size_t before = m.num_triangles;
  CHECK_OK(st_mesh_decimate(&m, 2000));
  CHECK(m.num_triangles <= 2000 && m.num_triangles > 1500 && before > 8000);
  double max_dev = 0;
  for (size_t i = 0; i < m.num_vertices; i++) {
    const float *p = m.positions + 3 * i;
    max_dev = fmax(max_dev, fabs(sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) - 0.8));
    /* colours follow their vertices: the top half stays white */
    if (p[2] > 0.1f) CHECK(m.colors[3 * i] == 1.0f);
    if (p[2] < -0.1f) CHECK(m.colors[3 * i] == 0.0f);
  }
  CHECK_MSG(max_dev < 0.02, "decimated sphere deviates by %g", max_dev);
  CHECK_OK(st_mesh_manifold_stats(&m, &be, &nmv));
  CHECK_MSG(be == 0 && nmv == 0, "decimated: %zu boundary edges, %zu non-manifold vertices", be, nmv);
  CHECK_OK(st_mesh_compute_normals(&m));
  for (size_t i = 0; i < m.num_vertices; i++) {
    const float *p = m.positions + 3 * i, *nn = m.normals + 3 * i;
    double r = sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
    CHECK((p[0] * nn[0] + p[1] * nn[1] + p[2] * nn[2]) / r > 0.95); /* outward */
  }
  st_mesh_free(&m);
}
