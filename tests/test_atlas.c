/* Texture atlas: charts stay inside their cells, and a texture baked from a
 * known colour function reproduces it wherever the surface is looked up
 * through the UVs with bilinear filtering. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "mesh/st_atlas.h"
#include "mesh/st_surface.h"
#include "tests/st_test.h"

static double sphere(double x, double y, double z) { return 0.8 - sqrt(x * x + y * y + z * z); }

/* A coarse sphere (20^3 grid over [-1.2, 1.2]^3): a few thousand triangles. */
static void sphere_mesh(st_mesh *m) {
  enum { N = 20 };
  float *v = malloc(sizeof(float) * N * N * N);
  double step = 2.4 / (N - 1);
  for (int z = 0; z < N; z++)
    for (int y = 0; y < N; y++)
      for (int x = 0; x < N; x++) v[(z * N + y) * N + x] = (float)sphere(-1.2 + x * step, -1.2 + y * step, -1.2 + z * step);
  double lo[3] = {-1.2, -1.2, -1.2};
  CHECK_OK(st_surface_nets(v, N, N, N, lo, step, 0.0f, m));
  free(v);
}

static int color_of(void *user, const float p[3], const float n[3], float rgb[3]) {
  (void)user, (void)n;
  rgb[0] = 0.5f + 0.5f * p[0];
  rgb[1] = 0.5f + 0.5f * p[1];
  rgb[2] = 0.5f + 0.5f * p[2];
  return 0;
}

static void bilinear(const float *tex, int size, double u, double v, float out[3]) {
  double x = u * size - 0.5, y = (1.0 - v) * size - 0.5;
  int x0 = (int)floor(x), y0 = (int)floor(y);
  double fx = x - x0, fy = y - y0;
  for (int k = 0; k < 3; k++) {
    double acc = 0;
    for (int dy = 0; dy < 2; dy++)
      for (int dx = 0; dx < 2; dx++) {
        int xi = x0 + dx, yi = y0 + dy;
        xi = xi < 0 ? 0 : xi >= size ? size - 1 : xi;
        yi = yi < 0 ? 0 : yi >= size ? size - 1 : yi;
        acc += (dx ? fx : 1 - fx) * (dy ? fy : 1 - fy) * tex[3 * ((size_t)yi * size + xi) + k];
      }
    out[k] = (float)acc;
  }
}

ST_TEST(bake_reproduces_colour_function) {
  st_mesh m;
  sphere_mesh(&m);
  size_t ntri = m.num_triangles;
  const int size = 1024;
  CHECK_OK(st_atlas_unwrap(&m, size));
  CHECK(m.num_vertices == 3 * ntri && m.uvs != NULL);
  for (size_t i = 0; i < 2 * m.num_vertices; i++) CHECK(m.uvs[i] > 0.0f && m.uvs[i] < 1.0f);
  float *tex = malloc(sizeof(float) * 3 * size * size);
  CHECK_OK(st_atlas_bake(&m, size, color_of, NULL, tex));
  /* Random points inside random triangles, and points on their edges. */
  st_rng r;
  st_rng_seed(&r, 5, 0);
  double max_err = 0;
  for (int s = 0; s < 20000; s++) {
    size_t t = st_rng_below(&r, (uint32_t)m.num_triangles);
    double a = st_rng_f64(&r), b = st_rng_f64(&r);
    if (a + b > 1) a = 1 - a, b = 1 - b;
    if (s % 4 == 0) b = 1 - a; /* on an edge */
    double w[3] = {1 - a - b, a, b};
    float p[3] = {0, 0, 0}, want[3], got[3];
    double u = 0, vv = 0;
    for (int k = 0; k < 3; k++) {
      uint32_t vi = m.triangles[3 * t + k];
      for (int j = 0; j < 3; j++) p[j] += (float)(w[k] * m.positions[3 * vi + j]);
      u += w[k] * m.uvs[2 * vi], vv += w[k] * m.uvs[2 * vi + 1];
    }
    color_of(NULL, p, p, want);
    bilinear(tex, size, u, vv, got);
    for (int k = 0; k < 3; k++) max_err = fmax(max_err, fabs(got[k] - want[k]));
  }
  /* The colour varies by 0.5 per unit and a texel spans < 0.02 units here. */
  CHECK_MSG(max_err < 0.01, "baked colour off by %g", max_err);
  free(tex);
  st_mesh_free(&m);
}

ST_TEST(too_many_faces_for_texture) {
  st_mesh m;
  sphere_mesh(&m);
  CHECK(st_atlas_unwrap(&m, 64) == ST_ERR_ARG);
  CHECK(strstr(st_error_message(), "texture_size") != NULL);
  st_mesh_free(&m);
}
