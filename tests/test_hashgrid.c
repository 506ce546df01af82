/* Hash-grid encoding: level resolutions and dense/hashed indexing in closed
 * form, exact reproduction of linear functions, float vs double corner
 * weights, and the backward scatter against a double accumulation and float
 * central differences of the production encoder. */
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_rng.h"
#include "field/st_hashgrid.h"
#include "tests/st_test.h"

ST_TEST(resolutions_and_dense_levels) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 16, 2, 19, 16, 2048));
  size_t off = 0;
  for (int l = 0; l < 16; l++) {
    /* b = (2048/16)^(1/15) = 2^(7/15) */
    uint32_t want = (uint32_t)floor(16.0 * pow(2.0, 7.0 * l / 15.0) + 1e-6);
    CHECK_MSG(g.res[l] == want, "level %d: res %u, want %u", l, g.res[l], want);
    uint64_t v = g.res[l] + 1ull;
    CHECK(g.dense[l] == (v * v * v <= (1u << 19)));
    CHECK(g.rows[l] == (g.dense[l] ? v * v * v : (1u << 19)));
    CHECK(g.row_offset[l] == off);
    off += g.rows[l];
  }
  CHECK(g.res[0] == 16 && g.res[15] == 2048);
  CHECK(g.dense[0] && !g.dense[15]);
  CHECK(st_hashgrid_num_params(&g) == off * 2);
  /* one level: b = 1 */
  CHECK_OK(st_hashgrid_init(&g, 1, 4, 10, 8, 8));
  CHECK(g.res[0] == 8 && g.dense[0] && g.rows[0] == 729);
  CHECK(st_hashgrid_init(&g, 0, 2, 19, 16, 2048) == ST_ERR_ARG);
  CHECK(st_hashgrid_init(&g, 4, 2, 19, 64, 16) == ST_ERR_ARG);
}

ST_TEST(hashed_corner_index_closed_form) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 3, 2, 8, 4, 64)); /* T = 256: levels 4 (dense, 125), 16, 64 hashed */
  CHECK(g.dense[0] && !g.dense[1] && !g.dense[2]);
  int l = 2;
  uint32_t N = g.res[l], i = 17, j = 40, k = 63;
  uint32_t row[8];
  float w[8];
  st_hashgrid_corners(&g, l, (i + 0.25f) / N, (j + 0.5f) / N, (k + 0.75f) / N, row, w);
  for (int c = 0; c < 8; c++) {
    uint32_t x = i + (c & 1), y = j + ((c >> 1) & 1), z = k + ((c >> 2) & 1);
    uint32_t h = (x ^ (y * 2654435761u) ^ (z * 805459861u)) % 256u;
    CHECK(row[c] == g.row_offset[l] + h);
    double wx = (c & 1) ? 0.25 : 0.75, wy = 0.5, wz = ((c >> 2) & 1) ? 0.75 : 0.25;
    CHECK_NEAR(w[c], wx * wy * wz, 1e-6);
  }
  /* dense level: row = x + 5 (y + 5 z) */
  st_hashgrid_corners(&g, 0, 0.3f, 0.6f, 1.0f, row, w);
  /* 0.3*4 = 1.2 -> cell 1; 0.6*4 = 2.4 -> cell 2; z = 1 -> last cell 3 with fraction 1 */
  CHECK(row[0] == 1 + 5 * (2 + 5 * 3));
  CHECK(row[7] == 2 + 5 * (3 + 5 * 4));
  CHECK_NEAR(w[7], 0.2 * 0.4 * 1.0, 1e-6);
  CHECK_NEAR(w[0], 0.0, 1e-7); /* (1-fz) = 0 */
  /* out of range and NaN clamp to the box, weights stay a partition of unity */
  float pts[][3] = {{-3.f, 2.f, 0.5f}, {NAN, 0.5f, 0.5f}, {INFINITY, -INFINITY, 0.f}};
  for (int p = 0; p < 3; p++)
    for (int lv = 0; lv < 3; lv++) {
      st_hashgrid_corners(&g, lv, pts[p][0], pts[p][1], pts[p][2], row, w);
      double s = 0;
      for (int c = 0; c < 8; c++) {
        CHECK(w[c] >= 0 && row[c] < g.row_offset[3]);
        s += w[c];
      }
      CHECK_NEAR(s, 1.0, 1e-6);
    }
}

/* Trilinear interpolation reproduces a linear function of the position
 * exactly when the table holds that function at the vertices. */
ST_TEST(dense_level_reproduces_linear_function) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 2, 2, 16, 8, 20));
  CHECK(g.dense[0] && g.dense[1]);
  float *table = calloc(st_hashgrid_num_params(&g), sizeof(float));
  for (int l = 0; l < 2; l++) {
    uint32_t N = g.res[l], v = N + 1;
    for (uint32_t z = 0; z <= N; z++)
      for (uint32_t y = 0; y <= N; y++)
        for (uint32_t x = 0; x <= N; x++) {
          size_t r = g.row_offset[l] + x + v * (y + v * z);
          double px = (double)x / N, py = (double)y / N, pz = (double)z / N;
          table[r * 2] = (float)(0.3 + 1.5 * px - 0.7 * py + 0.25 * pz);
          table[r * 2 + 1] = (float)(-2.0 * px + 3.0 * pz);
        }
  }
  st_rng r;
  st_rng_seed(&r, 7, 1);
  enum { N = 200 };
  float x[N], y[N], z[N], enc[4 * N];
  for (int k = 0; k < N; k++) {
    x[k] = st_rng_f32(&r);
    y[k] = st_rng_f32(&r);
    z[k] = st_rng_f32(&r);
  }
  x[0] = 1.0f; /* the far face */
  st_hashgrid_encode(&g, table, x, y, z, 0, N, enc, N);
  for (int k = 0; k < N; k++)
    for (int l = 0; l < 2; l++) {
      CHECK_NEAR(enc[(l * 2) * N + k], 0.3 + 1.5 * x[k] - 0.7 * y[k] + 0.25 * z[k], 2e-6);
      CHECK_NEAR(enc[(l * 2 + 1) * N + k], -2.0 * x[k] + 3.0 * z[k], 2e-6);
    }
  free(table);
}

ST_TEST(float_corners_match_double) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 8, 2, 12, 4, 512));
  st_rng r;
  st_rng_seed(&r, 8, 1);
  double worst = 0;
  for (int k = 0; k < 2000; k++) {
    float x = st_rng_f32(&r), y = st_rng_f32(&r), z = st_rng_f32(&r);
    for (int l = 0; l < 8; l++) {
      uint32_t r1[8], r2[8];
      float w1[8];
      double w2[8];
      st_hashgrid_corners(&g, l, x, y, z, r1, w1);
      st_hashgrid_corners_f64(&g, l, x, y, z, r2, w2);
      /* the cell can differ only when x*N rounds across an integer */
      if (memcmp(r1, r2, sizeof r1)) continue;
      for (int c = 0; c < 8; c++) worst = fmax(worst, fabs(w1[c] - w2[c]));
    }
  }
  printf("  float vs double trilinear weights: max abs diff %.3g\n", worst);
  CHECK(worst < 1e-5); /* float rounding of x * N (N <= 512 here) */
}

/* Backward: the per-level scatter equals a double-precision accumulation of
 * w * d over samples, touched rows are exactly the distinct corner rows, and
 * d(sum c . enc)/d table[r] from float central differences of the production
 * encoder matches. */
ST_TEST(backward_scatter) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 4, 2, 8, 2, 40)); /* dense and hashed levels, many collisions */
  CHECK(g.dense[0] && !g.dense[3]);
  size_t np = st_hashgrid_num_params(&g), rows = g.row_offset[4];
  enum { N = 300 };
  st_rng r;
  st_rng_seed(&r, 9, 1);
  float x[N], y[N], z[N], d[8 * N], enc[8 * N];
  for (int k = 0; k < N; k++) {
    x[k] = st_rng_f32(&r);
    y[k] = st_rng_f32(&r);
    z[k] = st_rng_f32(&r);
  }
  for (int k = 0; k < 8 * N; k++) d[k] = 2.0f * st_rng_f32(&r) - 1.0f;
  for (int k = 0; k < N; k += 7) d[0 * N + k] = d[1 * N + k] = 0.0f; /* zero-gradient samples skip level 0 */
  float *table = malloc(np * sizeof(float)), *grad = calloc(np, sizeof(float));
  double *ref = calloc(np, sizeof(double));
  uint8_t *touched = calloc(rows, 1), *seen = calloc(rows, 1);
  uint32_t *list = calloc(rows, sizeof(uint32_t));
  size_t count[4] = {0};
  for (size_t k = 0; k < np; k++) table[k] = 2.0f * st_rng_f32(&r) - 1.0f;
  for (int l = 0; l < 4; l++)
    st_hashgrid_backward_level(&g, l, x, y, z, N, d, N, grad, touched, list + g.row_offset[l], &count[l]);
  for (int l = 0; l < 4; l++)
    for (int k = 0; k < N; k++) {
      uint32_t rw[8];
      double w[8];
      if (d[(2 * l) * N + k] == 0 && d[(2 * l + 1) * N + k] == 0) continue;
      st_hashgrid_corners_f64(&g, l, x[k], y[k], z[k], rw, w);
      for (int c = 0; c < 8; c++) {
        ref[rw[c] * 2] += w[c] * d[(2 * l) * N + k];
        ref[rw[c] * 2 + 1] += w[c] * d[(2 * l + 1) * N + k];
        seen[rw[c]] = 1;
      }
    }
  double worst = 0;
  for (size_t k = 0; k < np; k++) worst = fmax(worst, fabs(grad[k] - ref[k]));
  printf("  scatter vs double accumulation: max abs diff %.3g\n", worst);
  CHECK(worst < 1e-4);
  /* touched list = distinct rows seen, each once, within its level */
  size_t nseen = 0, nlist = 0;
  for (size_t k = 0; k < rows; k++) {
    nseen += seen[k];
    CHECK(seen[k] == touched[k]);
  }
  for (int l = 0; l < 4; l++) {
    nlist += count[l];
    for (size_t k = 0; k < count[l]; k++) {
      uint32_t rw = list[g.row_offset[l] + k];
      CHECK(rw >= g.row_offset[l] && rw < g.row_offset[l + 1]);
    }
  }
  CHECK(nseen == nlist);
  /* flag-only mode (list NULL): same gradients bit for bit, same flags */
  {
    float *grad2 = calloc(np, sizeof(float));
    uint8_t *t2 = calloc(rows, 1);
    size_t dummy = 0;
    for (int l = 0; l < 4; l++) st_hashgrid_backward_level(&g, l, x, y, z, N, d, N, grad2, t2, NULL, &dummy);
    CHECK(!memcmp(grad, grad2, np * sizeof(float)));
    CHECK(!memcmp(touched, t2, rows));
    CHECK(dummy == 0);
    free(grad2);
    free(t2);
  }
  /* float central differences of L = sum d . enc with respect to table entries */
  int checked = 0;
  for (size_t k = 0; k < np && checked < 60; k += 13) {
    if (!touched[k / 2]) continue;
    float keep = table[k];
    const float h = 1e-2f;
    double lp = 0, lm = 0;
    table[k] = keep + h;
    st_hashgrid_encode(&g, table, x, y, z, 0, N, enc, N);
    for (int j = 0; j < 8 * N; j++) lp += (double)d[j] * enc[j];
    table[k] = keep - h;
    st_hashgrid_encode(&g, table, x, y, z, 0, N, enc, N);
    for (int j = 0; j < 8 * N; j++) lm += (double)d[j] * enc[j];
    table[k] = keep;
    double fd = (lp - lm) / (2 * h);
    CHECK_CLOSE(fd, grad[k], 1e-2, 1e-3);
    checked++;
  }
  CHECK(checked >= 30);
  free(table);
  free(grad);
  free(ref);
  free(touched);
  free(seen);
  free(list);
}

#include <time.h>
#include "core/st_cpu.h"

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + 1e-9 * t.tv_nsec;
}

/* Every SIMD encoder against the scalar one (random points, faces, out of
 * range, NaN, odd tails), plus a printed timing of both (not asserted). */
ST_TEST(simd_encode_matches_scalar) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 16, 2, 19, 16, 2048));
  size_t np = st_hashgrid_num_params(&g);
  float *table = malloc(np * sizeof(float));
  st_rng r;
  st_rng_seed(&r, 10, 1);
  for (size_t k = 0; k < np; k++) table[k] = st_rng_f32(&r) - 0.5f;
  enum { N = 65536 };
  float *x = malloc(sizeof(float) * N * 3), *y = x + N, *z = y + N;
  float *e1 = malloc(sizeof(float) * N * 32), *e2 = malloc(sizeof(float) * N * 32);
  for (int k = 0; k < 3 * N; k++) x[k] = st_rng_f32(&r);
  float special[] = {0.0f, 1.0f, -0.5f, 1.5f, NAN, INFINITY, -INFINITY, 0.99999994f, 1e-30f};
  for (int k = 0; k < 9; k++) {
    x[k] = special[k];
    y[N - 1 - k] = special[k];
    z[100 + k] = special[k];
  }
  /* lvl 1..hw: the SIMD levels, which must give the reference's bits;
   * hw + 1: the gather variant, within rounding */
  for (int lvl = 1; lvl <= (int)st_cpu_simd_hw() + 1; lvl++) {
    int gather = lvl > (int)st_cpu_simd_hw();
    size_t ranges[][2] = {{0, N}, {3, 20}, {5, 6}, {N - 13, N}};
    double worst = 0;
    for (int q = 0; q < 4; q++) {
      size_t a = ranges[q][0], b = ranges[q][1];
      st_hashgrid_encode_level(ST_SIMD_SCALAR, &g, table, x, y, z, a, b, e1, N);
      for (size_t k = 0; k < (size_t)N * 32; k++) e2[k] = 777.0f;
      if (gather) {
        if (!st_hashgrid_encode_gather(&g, table, x, y, z, a, b, e2, N)) goto no_gather;
      } else {
        st_hashgrid_encode_level((st_simd_level)lvl, &g, table, x, y, z, a, b, e2, N);
      }
      for (int c = 0; c < 32; c++) {
        for (size_t n = a; n < b; n++) worst = fmax(worst, fabs(e1[c * N + n] - e2[c * N + n]));
        if (a > 0) CHECK(e2[c * N + a - 1] == 777.0f);
        if (b < N) CHECK(e2[c * N + b] == 777.0f);
      }
    }
    printf("  encode %s vs scalar: max abs diff %.3g (features in [-0.5, 0.5])\n",
           gather ? "avx512 gather" : st_simd_name(lvl), worst);
    if (gather)
      CHECK(worst < 1e-6);
    else
      CHECK_MSG(worst == 0, "%s encoding is not the reference's bits", st_simd_name(lvl));
  }
no_gather:
  for (int kind = 0; kind < 2; kind++) {
    if (kind == 1) /* points along rays: 256 per ray, step 1/512 */
      for (int ray = 0; ray < N / 256; ray++) {
        float o[3] = {st_rng_f32(&r), st_rng_f32(&r), st_rng_f32(&r)}, d[3];
        for (int k = 0; k < 3; k++) d[k] = st_rng_f32(&r) - 0.5f;
        for (int k = 0; k < 256; k++) {
          x[ray * 256 + k] = o[0] + k / 512.0f * d[0];
          y[ray * 256 + k] = o[1] + k / 512.0f * d[1];
          z[ray * 256 + k] = o[2] + k / 512.0f * d[2];
        }
      }
    for (int lvl = 0; lvl <= (int)st_cpu_simd_hw() + 1; lvl++) {
      int gather = lvl > (int)st_cpu_simd_hw();
      double best = 1e30;
      for (int rep = 0; rep < 5; rep++) {
        double t0 = now_s();
        if (gather) {
          if (!st_hashgrid_encode_gather(&g, table, x, y, z, 0, N, e1, N)) break;
        } else {
          st_hashgrid_encode_level((st_simd_level)lvl, &g, table, x, y, z, 0, N, e1, N);
        }
        best = fmin(best, now_s() - t0);
      }
      if (best < 1e30)
        printf("  encode 16 levels, %d %s points, 1 thread, %s: %.0f points/s\n", N,
               kind ? "ray-ordered" : "uniform random", gather ? "avx512 gather" : st_simd_name(lvl), N / best);
    }
  }
  free(table);
  free(x);
  free(e1);
  free(e2);
}

/* Coarse-to-fine: the schedule's weights in closed form, the encoding scaled
 * level by level (a level at 0 is zero and its table untouched), the
 * backward scaled by the same weight. */
ST_TEST(coarse_to_fine_levels) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 16, 2, 12, 4, 512));
  for (int l = 0; l < 16; l++) CHECK(g.level_weight[l] == 1.0f);
  st_hashgrid_coarse_to_fine(&g, 4, 0.0);
  for (int l = 0; l < 16; l++) CHECK(g.level_weight[l] == (l < 4 ? 1.0f : 0.0f));
  st_hashgrid_coarse_to_fine(&g, 4, 0.55); /* a = 4 + 12 * 0.55 = 10.6 */
  for (int l = 0; l < 16; l++) {
    float want = l < 10 ? 1.0f : l == 10 ? 0.6f : 0.0f;
    CHECK_MSG(fabsf(g.level_weight[l] - want) < 1e-6f, "level %d: %g, want %g", l, g.level_weight[l], want);
  }
  st_hashgrid_coarse_to_fine(&g, 4, 2.0);
  for (int l = 0; l < 16; l++) CHECK(g.level_weight[l] == 1.0f);
  st_hashgrid_coarse_to_fine(&g, 4, NAN); /* NaN progress is the start */
  CHECK(g.level_weight[3] == 1.0f && g.level_weight[4] == 0.0f);

  enum { N = 200 };
  const size_t np = st_hashgrid_num_params(&g), rows = g.row_offset[16];
  float *table = malloc(np * sizeof(float)), *grad = calloc(np, sizeof(float)), *grad1 = calloc(np, sizeof(float));
  float x[N], y[N], z[N], e1[32 * N], ew[32 * N], d[32 * N];
  uint8_t *touched = calloc(rows, 1);
  st_rng r;
  st_rng_seed(&r, 5, 2);
  for (size_t k = 0; k < np; k++) table[k] = 2.0f * st_rng_f32(&r) - 1.0f;
  for (int k = 0; k < N; k++) x[k] = st_rng_f32(&r), y[k] = st_rng_f32(&r), z[k] = st_rng_f32(&r);
  for (int k = 0; k < 32 * N; k++) d[k] = 2.0f * st_rng_f32(&r) - 1.0f;
  st_hashgrid_coarse_to_fine(&g, 4, 2.0);
  st_hashgrid_encode(&g, table, x, y, z, 0, N, e1, N);
  for (int l = 0; l < 16; l++) {
    size_t cnt = 0;
    st_hashgrid_backward_level(&g, l, x, y, z, N, d, N, grad1, touched, NULL, &cnt);
  }
  memset(touched, 0, rows);
  st_hashgrid_coarse_to_fine(&g, 4, 0.55);
  for (int lvl = 0; lvl <= (int)st_cpu_simd_hw(); lvl++) {
    for (int k = 0; k < 32 * N; k++) ew[k] = NAN;
    st_hashgrid_encode_level((st_simd_level)lvl, &g, table, x, y, z, 0, N, ew, N);
    double worst = 0;
    for (int l = 0; l < 16; l++)
      for (int k = 0; k < 2 * N; k++) {
        double want = (double)g.level_weight[l] * e1[(size_t)l * 2 * N + k];
        worst = fmax(worst, fabs(ew[(size_t)l * 2 * N + k] - want));
      }
    CHECK_MSG(worst < 1e-6, "%s: weighted encoding off by %g", st_simd_name((st_simd_level)lvl), worst);
  }
  for (int l = 0; l < 16; l++) {
    size_t cnt = 0;
    st_hashgrid_backward_level(&g, l, x, y, z, N, d, N, grad, touched, NULL, &cnt);
  }
  double worst = 0;
  size_t touched_off = 0;
  for (int l = 0; l < 16; l++)
    for (size_t row = g.row_offset[l]; row < g.row_offset[l + 1]; row++) {
      if (l > 10) touched_off += touched[row];
      for (int f = 0; f < 2; f++)
        worst = fmax(worst, fabs(grad[row * 2 + f] - (double)g.level_weight[l] * grad1[row * 2 + f]));
    }
  printf("  coarse-to-fine at a = 10.6: weighted encoding exact, gradient max error %.3g, %zu rows of off levels "
         "touched\n",
         worst, touched_off);
  CHECK(worst < 1e-5);
  CHECK(touched_off == 0);
  free(table), free(grad), free(grad1), free(touched);
}

/* The SIMD scatters against the scalar one, bitwise: gradients, flags, the
 * row list and its length, in list and flag-only mode, on dense and hashed
 * levels, at every SIMD level of the CPU, with a level weight below 1, zero gradients (skipped samples), NaN
 * and out-of-range points, and block tails (n not a multiple of 32). */
ST_TEST(simd_backward_matches_scalar) {
  st_hashgrid g;
  CHECK_OK(st_hashgrid_init(&g, 16, 2, 14, 4, 2048));
  g.level_weight[15] = 0.375f;
  enum { N = 20000 };
  const size_t np = st_hashgrid_num_params(&g), rows = g.row_offset[16];
  float *x = malloc(sizeof(float) * N * 3), *y = x + N, *z = y + N, *d = malloc(sizeof(float) * N * 32);
  float *g1 = calloc(np, sizeof(float)), *g2 = calloc(np, sizeof(float));
  uint8_t *t1 = calloc(rows, 1), *t2 = calloc(rows, 1);
  uint32_t *l1 = malloc(sizeof(uint32_t) * rows), *l2 = malloc(sizeof(uint32_t) * rows);
  st_rng r;
  st_rng_seed(&r, 11, 3);
  for (int k = 0; k < 3 * N; k++) x[k] = 1.2f * st_rng_f32(&r) - 0.1f;
  for (int k = 0; k < 32 * N; k++) d[k] = st_rng_f32(&r) < 0.2f ? 0.0f : 2.0f * st_rng_f32(&r) - 1.0f;
  float special[] = {0.0f, 1.0f, -0.5f, 1.5f, NAN, INFINITY, -INFINITY, 0.99999994f, 1e-30f};
  for (int k = 0; k < 9; k++) x[k] = special[k], y[N - 1 - k] = special[k], z[100 + k] = special[k];
  size_t ns[] = {N, 31, 33, 5};
  int levels_run = 0;
  for (int lvl = ST_SIMD_AVX2; lvl <= (int)st_cpu_simd_hw(); lvl++)
    for (int q = 0; q < 4; q++)
      for (int mode = 0; mode < 2; mode++) {
        memset(g1, 0, np * sizeof(float)), memset(g2, 0, np * sizeof(float));
        memset(t1, 0, rows), memset(t2, 0, rows);
        size_t diff = 0, tdiff = 0, ldiff = 0;
        for (int l = 0; l < 16; l++) {
          size_t c1 = 0, c2 = 0;
          uint32_t *a1 = mode ? l1 + g.row_offset[l] : NULL, *a2 = mode ? l2 + g.row_offset[l] : NULL;
          st_hashgrid_backward_level(&g, l, x, y, z, ns[q], d, N, g1, t1, a1, &c1);
          st_hashgrid_backward_level_at((st_simd_level)lvl, &g, l, x, y, z, ns[q], d, N, g2, t2, a2, &c2);
          ldiff += c1 != c2;
          if (mode && c1 == c2) ldiff += memcmp(a1, a2, c1 * sizeof(uint32_t)) != 0;
        }
        diff = memcmp(g1, g2, np * sizeof(float)) != 0;
        tdiff = memcmp(t1, t2, rows) != 0;
        CHECK_MSG(!diff && !tdiff && !ldiff, "%s, n %zu, %s mode: gradients %s, flags %s, lists %s",
                  st_simd_name((st_simd_level)lvl), ns[q], mode ? "list" : "flag", diff ? "differ" : "equal",
                  tdiff ? "differ" : "equal", ldiff ? "differ" : "equal");
        levels_run++;
      }
  if (levels_run == 0) printf("  no AVX2 on this CPU: only the scalar scatter ran\n");
  /* timing (printed, not asserted): points along rays as in training */
  for (int ray = 0; ray < N / 250; ray++) {
    float o[3] = {st_rng_f32(&r), st_rng_f32(&r), st_rng_f32(&r)}, dir[3];
    for (int k = 0; k < 3; k++) dir[k] = st_rng_f32(&r) - 0.5f;
    for (int k = 0; k < 250; k++) {
      x[ray * 250 + k] = o[0] + k / 512.0f * dir[0];
      y[ray * 250 + k] = o[1] + k / 512.0f * dir[1];
      z[ray * 250 + k] = o[2] + k / 512.0f * dir[2];
    }
  }
  for (int lvl = 0; lvl <= (int)st_cpu_simd_hw(); lvl++) {
    double best = 1e30;
    for (int rep = 0; rep < 5; rep++) {
      double t0 = now_s();
      for (int l = 0; l < 16; l++) {
        size_t c = 0;
        st_hashgrid_backward_level_at((st_simd_level)lvl, &g, l, x, y, z, N, d, N, g2, t2, NULL, &c);
      }
      best = fmin(best, now_s() - t0);
    }
    printf("  scatter 16 levels, %d ray-ordered points, 1 thread, %s: %.0f points/s\n", N,
           st_simd_name((st_simd_level)lvl), N / best);
  }
  free(x), free(d), free(g1), free(g2), free(t1), free(t2), free(l1), free(l2);
}
