/* Mesh and point-cloud export (mesh/st_export.h) on a simulated reef with
 * exact ground truth: the density is the true scene's (inside/outside by ray
 * parity), the views carry the true clean colour and z-depth, so the numbers
 * measure the pipeline itself (extraction, clipping, colour blending,
 * merging, transforms, file formats).  The CLI commands run on a field
 * trained for a few iterations (formats and transforms only). */
#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "mesh/st_export.h"
#include "mesh/st_las.h"
#include "mesh/st_mesh_ops.h"
#include "sim/st_sim.h"
#include "st_test.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define NV 8
#define W 120
#define H 90

typedef struct {
  int ready;
  char ws[4096];
  st_sim_config cfg;
  st_model model;
  st_scene_norm norm;
  float *clean[NV], *depth[NV];
  st_export_view views[NV];
  st_export_source src;
  /* ground-truth surface points (back-projected gt depth) and their colour */
  size_t ngt;
  double *gt;
  double extent;
} fixture;

static fixture F;

/* The test terrain: a smooth heightfield with two mounds, written as a mesh
 * for the simulator, so the density below has the exact same surface. */
static double terrain(double x, double y) {
  return 0.25 * sin(1.3 * x) * cos(0.9 * y) + 0.35 * exp(-((x - 0.3) * (x - 0.3) + (y + 0.2) * (y + 0.2)) / 0.3) +
         0.2 * exp(-((x + 0.8) * (x + 0.8) + (y - 1.0) * (y - 1.0)) / 0.1);
}

static int write_terrain(const char *path) {
  const int nx = 101, ny = 126;
  const double h = 0.04, x0 = -2, y0 = -2.5;
  st_mesh m;
  memset(&m, 0, sizeof m);
  m.num_vertices = (size_t)nx * ny;
  m.num_triangles = 2 * (size_t)(nx - 1) * (ny - 1);
  m.positions = malloc(3 * m.num_vertices * sizeof(float));
  m.colors = malloc(3 * m.num_vertices * sizeof(float));
  m.triangles = malloc(3 * m.num_triangles * sizeof(uint32_t));
  for (int j = 0; j < ny; j++)
    for (int i = 0; i < nx; i++) {
      size_t v = (size_t)j * nx + i;
      double x = x0 + i * h, y = y0 + j * h;
      m.positions[3 * v] = (float)x, m.positions[3 * v + 1] = (float)y, m.positions[3 * v + 2] = (float)terrain(x, y);
      /* smooth albedo, so colour errors measure the pipeline, not aliasing */
      m.colors[3 * v] = (float)(0.5 + 0.3 * sin(2 * x));
      m.colors[3 * v + 1] = (float)(0.5 + 0.3 * cos(2.5 * y));
      m.colors[3 * v + 2] = (float)(0.4 + 0.2 * sin(1.7 * (x + y)));
    }
  size_t t = 0;
  for (int j = 0; j + 1 < ny; j++)
    for (int i = 0; i + 1 < nx; i++) {
      uint32_t a = (uint32_t)(j * nx + i), b = a + 1, c = a + (uint32_t)nx, d = c + 1;
      uint32_t q[6] = {a, b, d, a, d, c}; /* counter-clockwise seen from above */
      memcpy(m.triangles + 3 * t, q, sizeof q);
      t += 2;
    }
  int rc = st_mesh_write(&m, path, NULL);
  st_mesh_free(&m);
  return rc;
}

/* sigma = 50 + 1000 s, s the vertical depth below the terrain in normalised
 * units: linear through the iso level 50 over +-4 cells */
static int true_density(void *user, size_t n, const float *x, const float *y, const float *z, float *sigma) {
  fixture *f = user;
  for (size_t i = 0; i < n; i++) {
    double Y[3] = {x[i], y[i], z[i]}, P[3];
    st_norm_invert_point(&f->norm, Y, P);
    double s = (terrain(P[0], P[1]) - P[2]) * f->norm.scale;
    if (s > 0.05) s = 0.05;
    double v = 50 + 1000 * s;
    sigma[i] = (float)(v > 0 ? v : 0);
  }
  return ST_OK;
}

static int grey(void *user, size_t n, const float *x, const float *y, const float *z, float *rgb) {
  (void)user, (void)x, (void)y, (void)z;
  for (size_t i = 0; i < 3 * n; i++) rgb[i] = 0.25f;
  return ST_OK;
}

static void backproject(const st_camera *cam, const st_image_rec *im, double u, double v, double d, double xw[3]) {
  double uv[2] = {u, v}, dir[3], R[9];
  st_camera_unproject(cam, uv, dir);
  double xc[3] = {dir[0] / dir[2] * d, dir[1] / dir[2] * d, d};
  st_quat_to_rotmat(im->qvec, R);
  for (int k = 0; k < 3; k++)
    xw[k] = R[k] * (xc[0] - im->tvec[0]) + R[3 + k] * (xc[1] - im->tvec[1]) + R[6 + k] * (xc[2] - im->tvec[2]);
}

static int setup(void) {
  if (F.ready) return F.ready > 0;
  F.ready = -1;
  snprintf(F.ws, sizeof F.ws, "%s/ws", st_test_tmpdir("export_fixture"));
  st_sim_config_default(&F.cfg);
  F.cfg.num_images = NV;
  F.cfg.width = W;
  F.cfg.height = H;
  F.cfg.num_points = 64;
  /* looking down steeply keeps the seen seabed compact (a few metres) */
  F.cfg.pitch_deg = 60;
  char path[4500];
  snprintf(path, sizeof path, "%s/terrain.ply", st_test_tmpdir("export_terrain"));
  if (write_terrain(path)) return 0;
  F.cfg.scene = ST_SCENE_MESH;
  F.cfg.mesh_path = path;
  if (st_sim_run(&F.cfg, F.ws)) return 0;
  snprintf(path, sizeof path, "%s/sparse_gt/0", F.ws);
  if (st_model_read(&F.model, path, ST_MODEL_AUTO) || st_norm_from_model(&F.model, NULL, &F.norm, NULL, NULL)) return 0;
  if (F.model.num_images != NV) return 0;
  size_t cap = (size_t)NV * W * H;
  F.gt = malloc(3 * cap * sizeof(double));
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (int v = 0; v < NV; v++) {
    const st_image_rec *im = &F.model.images[v];
    char stem[256];
    st_path_stem(stem, sizeof stem, im->name);
    st_image a, b;
    snprintf(path, sizeof path, "%s/gt/%s.clean.exr", F.ws, stem);
    if (st_image_load(path, ST_ENC_LINEAR, 3, &a, NULL)) return 0;
    snprintf(path, sizeof path, "%s/gt/%s.depth.exr", F.ws, stem);
    if (st_image_load(path, ST_ENC_LINEAR, 1, &b, NULL)) return 0;
    if (a.width != W || b.width != W || a.height != H || b.height != H) return 0;
    F.clean[v] = malloc(3 * W * H * sizeof(float));
    F.depth[v] = malloc(W * H * sizeof(float));
    float dmax = 0;
    for (int i = 0; i < W * H; i++) {
      for (int c = 0; c < 3; c++) F.clean[v][c * W * H + i] = a.pixels[3 * i + c];
      F.depth[v][i] = b.pixels[i];
      if (b.pixels[i] > dmax) dmax = b.pixels[i];
    }
    st_image_free(&a), st_image_free(&b);
    const st_camera *cam = st_model_find_camera(&F.model, im->camera_id);
    F.views[v] = (st_export_view){.cam = cam, .im = im, .color = F.clean[v], .depth = F.depth[v],
                                  .opacity = NULL, .far = 1.1 * dmax};
    for (int y = 0; y < H; y++)
      for (int x = 0; x < W; x++) {
        float d = F.depth[v][y * W + x];
        if (!(d > 0)) continue;
        double *p = F.gt + 3 * F.ngt++;
        backproject(cam, im, x + 0.5, y + 0.5, d, p);
        for (int k = 0; k < 3; k++) lo[k] = fmin(lo[k], p[k]), hi[k] = fmax(hi[k], p[k]);
      }
  }
  F.extent = fmax(hi[0] - lo[0], fmax(hi[1] - lo[1], hi[2] - lo[2]));
  memset(&F.src, 0, sizeof F.src);
  F.src.norm = F.norm;
  F.src.density = true_density;
  F.src.density_user = &F;
  F.src.color = grey;
  F.src.views = F.views;
  F.src.num_views = NV;
  /* region of interest: the seen points plus a margin, normalised */
  double a[3], b[3], mlo[3], mhi[3];
  for (int k = 0; k < 3; k++) mlo[k] = lo[k] - 0.05 * F.extent, mhi[k] = hi[k] + 0.05 * F.extent;
  st_norm_apply_point(&F.norm, mlo, a);
  st_norm_apply_point(&F.norm, mhi, b);
  F.src.has_roi = 1;
  for (int k = 0; k < 3; k++) F.src.roi_lo[k] = fmin(a[k], b[k]), F.src.roi_hi[k] = fmax(a[k], b[k]);
  F.ready = 1;
  return 1;
}

/* ---- nearest neighbours on a hash-free uniform grid ---- */
typedef struct {
  double lo[3], h;
  int n[3];
  size_t *start, *idx;
  const double *pts;
} nn_grid;

static void cell_of(const nn_grid *g, const double p[3], int c[3]) {
  for (int k = 0; k < 3; k++) {
    int v = (int)floor((p[k] - g->lo[k]) / g->h);
    c[k] = v < 0 ? 0 : v >= g->n[k] ? g->n[k] - 1 : v;
  }
}

static void nn_build(nn_grid *g, const double *pts, size_t n, double h) {
  g->pts = pts, g->h = h;
  double hi[3];
  for (int k = 0; k < 3; k++) g->lo[k] = 1e300, hi[k] = -1e300;
  for (size_t i = 0; i < n; i++)
    for (int k = 0; k < 3; k++) g->lo[k] = fmin(g->lo[k], pts[3 * i + k]), hi[k] = fmax(hi[k], pts[3 * i + k]);
  for (int k = 0; k < 3; k++) g->n[k] = (int)((hi[k] - g->lo[k]) / h) + 1;
  size_t nc = (size_t)g->n[0] * g->n[1] * g->n[2];
  g->start = calloc(nc + 1, sizeof(size_t));
  g->idx = malloc((n ? n : 1) * sizeof(size_t));
  int c[3];
  for (size_t i = 0; i < n; i++) {
    cell_of(g, pts + 3 * i, c);
    g->start[((size_t)c[2] * g->n[1] + c[1]) * g->n[0] + c[0] + 1]++;
  }
  for (size_t i = 0; i < nc; i++) g->start[i + 1] += g->start[i];
  size_t *fill = malloc((nc + 1) * sizeof(size_t));
  memcpy(fill, g->start, (nc + 1) * sizeof(size_t));
  for (size_t i = 0; i < n; i++) {
    cell_of(g, pts + 3 * i, c);
    g->idx[fill[((size_t)c[2] * g->n[1] + c[1]) * g->n[0] + c[0]]++] = i;
  }
  free(fill);
}

/* Distance to the nearest point, searched within 3 cells (capped at 3 h). */
static double nn_dist(const nn_grid *g, const double p[3]) {
  int c[3];
  cell_of(g, p, c);
  double best = 9 * g->h * g->h;
  for (int dz = -3; dz <= 3; dz++)
    for (int dy = -3; dy <= 3; dy++)
      for (int dx = -3; dx <= 3; dx++) {
        int x = c[0] + dx, y = c[1] + dy, z = c[2] + dz;
        if (x < 0 || y < 0 || z < 0 || x >= g->n[0] || y >= g->n[1] || z >= g->n[2]) continue;
        size_t cell = ((size_t)z * g->n[1] + y) * g->n[0] + x;
        for (size_t k = g->start[cell]; k < g->start[cell + 1]; k++) {
          const double *q = g->pts + 3 * g->idx[k];
          double d = (q[0] - p[0]) * (q[0] - p[0]) + (q[1] - p[1]) * (q[1] - p[1]) + (q[2] - p[2]) * (q[2] - p[2]);
          if (d < best) best = d;
        }
      }
  return sqrt(best);
}

static void nn_free(nn_grid *g) { free(g->start), free(g->idx); }

/* Chamfer distance (mean of both directions' mean distances) and the
 * fraction of gt points within tau of the reconstruction. */
static void chamfer(const double *rec, size_t nrec, double tau, double *cd, double *completeness, double *accuracy) {
  nn_grid gr, gg;
  nn_build(&gr, rec, nrec, tau);
  nn_build(&gg, F.gt, F.ngt, tau);
  double s1 = 0, s2 = 0;
  size_t within = 0;
  for (size_t i = 0; i < F.ngt; i++) {
    double d = nn_dist(&gr, F.gt + 3 * i);
    s1 += d;
    within += d <= tau;
  }
  for (size_t i = 0; i < nrec; i++) s2 += nn_dist(&gg, rec + 3 * i);
  *accuracy = s2 / (double)nrec;
  *cd = 0.5 * (s1 / (double)F.ngt + *accuracy);
  *completeness = (double)within / (double)F.ngt;
  nn_free(&gr), nn_free(&gg);
}

/* RMS colour error of points against the gt clean image of the first view in
 * which they project onto a gt surface at the same depth (2%). */
static double color_rmse(const double *p, const float *rgb, size_t n, size_t *used) {
  double se = 0;
  *used = 0;
  for (size_t i = 0; i < n; i++) {
    for (int v = 0; v < NV; v++) {
      const st_image_rec *im = F.views[v].im;
      double xc[3], uv[2];
      st_image_world_to_cam(im, p + 3 * i, xc);
      if (!(xc[2] > 0) || st_camera_project(F.views[v].cam, xc, uv)) continue;
      int x = (int)uv[0], y = (int)uv[1];
      if (x < 0 || y < 0 || x >= W || y >= H) continue;
      float d = F.depth[v][y * W + x];
      if (!(d > 0) || fabs(d - xc[2]) > 0.01 * xc[2]) continue;
      for (int c = 0; c < 3; c++) {
        double e = rgb[3 * i + c] - F.clean[v][c * W * H + y * W + x];
        se += e * e;
      }
      (*used)++;
      break;
    }
  }
  return *used ? sqrt(se / (3.0 * (double)*used)) : INFINITY;
}

/* Chamfer distance, completeness and accuracy of a mesh's vertices against
 * the true surface, and the RMSE of its vertex colours (NULL: skipped). */
static void mesh_metrics(const st_mesh *m, double *cd, double *comp, double *acc, double *rmse, size_t *used) {
  double *p = malloc(3 * (m->num_vertices ? m->num_vertices : 1) * sizeof(double));
  for (size_t i = 0; i < 3 * m->num_vertices; i++) p[i] = m->positions[i];
  chamfer(p, m->num_vertices, 0.01 * F.extent, cd, comp, acc);
  if (rmse) *rmse = color_rmse(p, m->colors, m->num_vertices, used);
  free(p);
}

static st_mesh G_mesh; /* the surface of mesh_from_true_density, reused */

/* The fixture and the export settings both surface tests start from. */
static int surface_setup(st_mesh_export_config *c) {
  if (!setup()) {
    CHECK_MSG(0, "fixture: %s", st_error_message());
    return 0;
  }
  st_mesh_export_config_default(c);
  c->resolution = 128;
  return 1;
}

ST_TEST(mesh_from_true_density) {
  st_mesh_export_config c;
  if (!surface_setup(&c)) return;
  c.surface = ST_SURFACE_DENSITY;
  c.density_threshold = 50;
  st_mesh_export_stats es;
  CHECK_OK(st_export_surface(&F.src, &c, &G_mesh, &es));
  if (st_test_failed_now()) return;
  double cell = es.cell / F.norm.scale;
  printf("  grid %lldx%lldx%lld, cell %.4f m, %zu vertices, %zu triangles, clipped %zu, dropped %zu, seen %zu, "
         "fallback %zu\n",
         (long long)es.nx, (long long)es.ny, (long long)es.nz, cell, G_mesh.num_vertices, G_mesh.num_triangles,
         es.clipped_triangles, es.components_removed_triangles, es.vertices_seen, es.vertices_fallback);
  CHECK_OK(st_mesh_validate(&G_mesh, "surface"));
  CHECK(G_mesh.colors && G_mesh.normals);
  CHECK(G_mesh.num_triangles > 1000);
  double cd, comp, acc, rmse;
  size_t used = 0;
  mesh_metrics(&G_mesh, &cd, &comp, &acc, &rmse, &used);
  printf("  extent %.3f m: Chamfer %.5f m (%.3f%% of extent), accuracy %.5f m, completeness@1%% %.4f, colour RMSE "
         "%.4f over %zu vertices (PSNR %.2f dB)\n",
         F.extent, cd, 100 * cd / F.extent, acc, comp, rmse, used, -20 * log10(rmse));
  /* the goal: Chamfer under 1% of the extent (the cell is ~1/100 of it) */
  CHECK(cd < 0.01 * F.extent);
  CHECK(cd < 0.5 * cell);
  CHECK(comp > 0.95);
  CHECK(used > G_mesh.num_vertices / 2);
  CHECK(rmse < 0.01);
  /* a heightfield seen from above: (almost) every vertex is seen */
  CHECK(es.vertices_seen > 0.98 * (double)G_mesh.num_vertices);
  /* normals point out of the solid, towards the cameras above */
  size_t up = 0;
  for (size_t v = 0; v < G_mesh.num_vertices; v++) up += G_mesh.normals[3 * v + 2] > 0;
  CHECK(up > 0.8 * (double)G_mesh.num_vertices);
  size_t be = 0, nmv = 0;
  CHECK_OK(st_mesh_manifold_stats(&G_mesh, &be, &nmv));
  printf("  boundary edges %zu, non-manifold vertices %zu\n", be, nmv);
  /* an open sheet: its boundary is the rim of what was seen (~ perimeter
   * in cells, times a few) */
  CHECK(be < G_mesh.num_triangles / 10);
  CHECK(nmv == 0);
  if (getenv("EXPORT_DEBUG")) {
    st_mesh_export_config d = c;
    uint16_t *sn = malloc(G_mesh.num_vertices * 2);
    float *cc = malloc(12 * G_mesh.num_vertices);
    for (int k = 0; k < 3; k++) {
      d = c;
      if (k == 0) d.min_cos = -2;
      if (k == 1) d.depth_rel_tol = 0.2;
      if (k == 2) d.min_cos = -2, d.depth_rel_tol = 0.2, d.depth_abs_tol_cells = 10;
      st_export_color_points(&F.src, &d, cell, G_mesh.num_vertices, G_mesh.positions, G_mesh.normals, cc, sn);
      size_t q = 0;
      for (size_t v = 0; v < G_mesh.num_vertices; v++) q += sn[v] > 0;
      printf("  debug %d: seen %zu\n", k, q);
    }
    free(sn), free(cc);
    size_t hist[8] = {0};
    for (size_t v = 0; v < G_mesh.num_vertices; v++) {
      double P[3] = {G_mesh.positions[3 * v], G_mesh.positions[3 * v + 1], G_mesh.positions[3 * v + 2]}, best = 1e9;
      for (int k = 0; k < NV; k++) {
        double xc[3], uv[2];
        st_image_world_to_cam(F.views[k].im, P, xc);
        if (!(xc[2] > 0) || st_camera_project(F.views[k].cam, xc, uv)) continue;
        int x = (int)uv[0], y = (int)uv[1];
        if (x < 0 || y < 0 || x >= W || y >= H) continue;
        float d = F.depth[k][y * W + x];
        if (d > 0 && fabs(d - xc[2]) < best) best = fabs(d - xc[2]);
      }
      int b = best < 0.005 ? 0 : best < 0.01 ? 1 : best < 0.02 ? 2 : best < 0.05 ? 3 : best < 0.1 ? 4 : best < 0.3 ? 5 : best < 1e8 ? 6 : 7;
      hist[b]++;
    }
    printf("  residual m: <5mm %zu <1cm %zu <2cm %zu <5cm %zu <10cm %zu <30cm %zu more %zu none %zu\n", hist[0], hist[1], hist[2], hist[3], hist[4], hist[5], hist[6], hist[7]);
  }

  /* CELLS mode: the solid under the terrain gets walls where the frusta end
   * (more triangles), and unseen grid points were emptied */
  st_mesh cm;
  c.restrict_to_views = ST_RESTRICT_CELLS;
  CHECK_OK(st_export_surface(&F.src, &c, &cm, &es));
  size_t be2 = 0, nmv2 = 0;
  CHECK_OK(st_mesh_manifold_stats(&cm, &be2, &nmv2));
  printf("  cells mode: %zu triangles, %zu boundary edges, culled %zu grid points\n", cm.num_triangles, be2,
         es.culled_points);
  CHECK(es.culled_points > 0);
  CHECK(cm.num_triangles > G_mesh.num_triangles);
  st_mesh_free(&cm);
}

/* The default surface: the views' depth maps fused into a truncated signed
 * distance (st_surface_source DEPTH).  Same bounds as from the density; a
 * depth map with a fake wall in front of the surface in one view (what an
 * unresolved open-water wall would give) is outvoted by the free space the
 * other views see there and, where no other view looks through it, dropped
 * by the multi-view confirmation (min_views); open-water pixels (depth 0)
 * add nothing. */
ST_TEST(mesh_from_fused_depth) {
  st_mesh_export_config c;
  if (!surface_setup(&c)) return;
  CHECK(c.surface == ST_SURFACE_DEPTH);
  st_mesh m;
  st_mesh_export_stats es;
  CHECK_OK(st_export_surface(&F.src, &c, &m, &es));
  if (st_test_failed_now()) return;
  double cell = es.cell / F.norm.scale;
  CHECK_OK(st_mesh_validate(&m, "fused surface"));
  double cd, comp, acc, rmse;
  size_t used = 0;
  mesh_metrics(&m, &cd, &comp, &acc, &rmse, &used);
  size_t be = 0, nmv = 0;
  CHECK_OK(st_mesh_manifold_stats(&m, &be, &nmv));
  printf("  fused: %zu vertices, %zu triangles, %zu of %lld grid points observed, %zu dropped unobserved; Chamfer "
         "%.5f m (%.3f%% of extent), accuracy %.5f, completeness %.4f, colour PSNR %.2f dB, boundary %zu, "
         "non-manifold %zu\n",
         m.num_vertices, m.num_triangles, es.observed_points, (long long)(es.nx * es.ny * es.nz),
         es.unobserved_triangles, cd, 100 * cd / F.extent, acc, comp, -20 * log10(rmse), be, nmv);
  CHECK(m.num_triangles > 1000);
  CHECK(cd < 0.01 * F.extent);
  CHECK(cd < 0.5 * cell);
  CHECK(comp > 0.93); /* 0.963 without the multi-view confirmation, below */
  CHECK(rmse < 0.01);
  CHECK(es.unobserved_triangles > 0); /* the rim next to unobserved space is cut, not closed */
  CHECK(nmv == 0);
  size_t up = 0;
  for (size_t v = 0; v < m.num_vertices; v++) up += m.normals[3 * v + 2] > 0;
  CHECK(up > 0.8 * (double)m.num_vertices);
  st_mesh_free(&m);
  /* true depths: another view confirms almost every pixel; those it does not
   * are where only one view looks (the rim of the covered ground), so
   * without the test the rim comes back */
  size_t unconf_true = es.unconfirmed_pixels, px_true = es.depth_pixels;
  c.min_views = 1;
  CHECK_OK(st_export_surface(&F.src, &c, &m, &es));
  c.min_views = 2;
  double cd1, comp1, acc1;
  mesh_metrics(&m, &cd1, &comp1, &acc1, NULL, NULL);
  st_mesh_free(&m);
  printf("  multi-view confirmation: %zu of %zu depth pixels unconfirmed; without it Chamfer %.5f m, accuracy %.5f, "
         "completeness %.4f\n", unconf_true, px_true, cd1, acc1, comp1);
  CHECK(px_true > (size_t)(NV * W * H) / 2 && es.depth_pixels == px_true && es.unconfirmed_pixels == 0);
  CHECK(unconf_true > 0 && unconf_true < px_true / 10);
  CHECK(comp1 > 0.95 && comp1 > comp);

  /* one view's depth replaced by a flat wall 40% nearer than its true
   * surface, and another's by open water (0) everywhere */
  float *saved0 = F.depth[0], *saved1 = F.depth[1];
  float *wall = malloc((size_t)W * H * sizeof(float)), *water = calloc((size_t)W * H, sizeof(float));
  float zmed = 0;
  for (size_t i = 0; i < (size_t)W * H; i++) zmed += saved0[i] / (float)(W * H);
  for (size_t i = 0; i < (size_t)W * H; i++) wall[i] = 0.6f * zmed;
  F.views[0].depth = wall, F.views[1].depth = water;
  CHECK_OK(st_export_surface(&F.src, &c, &m, &es));
  size_t unconfirmed = es.unconfirmed_pixels;
  double cd2, comp2, acc2;
  mesh_metrics(&m, &cd2, &comp2, &acc2, NULL, NULL);
  st_mesh_free(&m);
  /* the same without the confirmation: only the vote of the free space,
   * which cannot remove the part of the wall no other view looks through */
  c.min_views = 1;
  CHECK_OK(st_export_surface(&F.src, &c, &m, &es));
  mesh_metrics(&m, &cd1, &comp1, &acc1, NULL, NULL);
  c.min_views = 2;
  F.views[0].depth = saved0, F.views[1].depth = saved1;
  printf("  one view with a wall, one all water: Chamfer %.5f m (%.3f%%), accuracy %.5f, completeness %.4f; "
         "%zu pixels unconfirmed (the wall has %d); without the confirmation Chamfer %.5f m, accuracy %.5f\n",
         cd2, 100 * cd2 / F.extent, acc2, comp2, unconfirmed, W * H, cd1, acc1);
  CHECK(cd2 < 0.01 * F.extent);
  CHECK(comp2 > 0.8);
  CHECK(comp1 > 0.9);
  /* no other view sees a surface where the wall is: all of it goes */
  CHECK(unconfirmed > (size_t)(W * H) * 9 / 10);
  CHECK(acc2 < 0.5 * acc1);
  free(wall), free(water);
  st_mesh_free(&m);
  /* a bad count is refused */
  c.min_views = 0;
  CHECK(st_export_surface(&F.src, &c, &m, &es) == ST_ERR_ARG);
  c.min_views = 2;
  /* no depth anywhere: a clear error */
  for (int k = 0; k < NV; k++) F.views[k].depth = NULL;
  CHECK(st_export_surface(&F.src, &c, &m, &es) != ST_OK);
  CHECK(strstr(st_error_message(), "no surface in the fused depth maps") != NULL);
  for (int k = 0; k < NV; k++) F.views[k].depth = F.depth[k];
}

ST_TEST(decimate_texture_and_files) {
  if (!setup() || !G_mesh.num_triangles) {
    CHECK_MSG(0, "needs mesh_from_true_density");
    return;
  }
  st_mesh m;
  st_mesh_export_config c;
  st_mesh_export_config_default(&c);
  c.resolution = 128;
  c.density_threshold = 50;
  c.max_faces = 3000;
  st_mesh_export_stats es;
  CHECK_OK(st_export_surface(&F.src, &c, &m, &es));
  if (st_test_failed_now()) return;
  CHECK(m.num_triangles <= 3000);
  CHECK(m.num_triangles > 2500);
  double *p = malloc(3 * m.num_vertices * sizeof(double));
  for (size_t i = 0; i < 3 * m.num_vertices; i++) p[i] = m.positions[i];
  double cd, comp, acc;
  chamfer(p, m.num_vertices, 0.01 * F.extent, &cd, &comp, &acc);
  printf("  decimated to %zu faces: accuracy %.5f m (vertices only)\n", m.num_triangles, acc);
  CHECK(acc < 0.01 * F.extent);
  free(p);

  float *tex = NULL;
  const int S = 1024;
  CHECK_OK(st_export_bake_texture(&F.src, &c, es.cell / F.norm.scale, &m, S, &tex));
  if (st_test_failed_now()) return;
  CHECK(m.uvs != NULL);
  int uv_ok = 1;
  for (size_t i = 0; i < 2 * m.num_vertices; i++) uv_ok &= m.uvs[i] >= 0 && m.uvs[i] <= 1;
  CHECK(uv_ok);
  /* texel colour at a triangle's centroid: compare with the vertex colour
   * path (both blend the same views at nearly the same point) */
  double se = 0;
  size_t cnt = 0;
  for (size_t t = 0; t < m.num_triangles; t += 7) {
    const uint32_t *f = m.triangles + 3 * t;
    double u = 0, v = 0;
    float cen[3] = {0, 0, 0}, n[3] = {0, 0, 0}, ref[3];
    for (int k = 0; k < 3; k++) {
      u += m.uvs[2 * f[k]] / 3, v += m.uvs[2 * f[k] + 1] / 3;
      for (int a = 0; a < 3; a++) cen[a] += m.positions[3 * f[k] + a] / 3, n[a] += m.normals[3 * f[k] + a] / 3;
    }
    uint16_t seen = 0;
    CHECK_OK(st_export_color_points(&F.src, &c, es.cell / F.norm.scale, 1, cen, n, ref, &seen));
    if (!seen) continue;
    int x = (int)(u * S), y = (int)((1 - v) * S);
    if (x >= S) x = S - 1;
    if (y >= S) y = S - 1;
    for (int a = 0; a < 3; a++) {
      double e = tex[3 * ((size_t)y * S + x) + a] - ref[a];
      se += e * e;
    }
    cnt++;
  }
  double trmse = sqrt(se / (3.0 * (double)(cnt ? cnt : 1)));
  printf("  texture %d^2: centroid texel vs direct colour RMSE %.4f over %zu triangles\n", S, trmse, cnt);
  CHECK(cnt > 100);
  CHECK(trmse < 0.05);

  /* files through OpenMesh: OBJ + MTL + PNG, PLY, OFF, STL */
  const char *dir = st_test_tmpdir("export_files");
  char obj[4200], png[4200], mtl[4200], ply[4200], off[4200], stl[4200];
  snprintf(obj, sizeof obj, "%s/reef.obj", dir);
  snprintf(png, sizeof png, "%s/reef.png", dir);
  snprintf(mtl, sizeof mtl, "%s/reef.mtl", dir);
  snprintf(ply, sizeof ply, "%s/reef.ply", dir);
  snprintf(off, sizeof off, "%s/reef.off", dir);
  snprintf(stl, sizeof stl, "%s/reef.stl", dir);
  st_image img = {.width = S, .height = S, .channels = 3, .pixels = tex};
  CHECK_OK(st_image_write_png8(png, &img));
  st_mesh_write_options wo = {.binary = 1, .texture_file = "reef.png"};
  CHECK_OK(st_export_write_mesh(&m, obj, &wo));
  CHECK_OK(st_export_write_mesh(&m, ply, &wo));
  CHECK_OK(st_export_write_mesh(&m, off, NULL));
  CHECK_OK(st_export_write_mesh(&m, stl, &wo));
  CHECK(st_path_exists(mtl) && st_path_exists(png));
  const char *files[4] = {obj, ply, off, stl};
  for (int k = 0; k < 4; k++) {
    st_mesh r;
    CHECK_OK(st_mesh_read(&r, files[k]));
    if (st_test_failed_now()) break;
    CHECK_MSG(r.num_triangles == m.num_triangles, "%s: %zu triangles, wrote %zu", files[k], r.num_triangles,
              m.num_triangles);
    if (k == 0) {
      CHECK(r.uvs != NULL);
      int ok = 1;
      for (size_t i = 0; r.uvs && i < 2 * r.num_vertices; i++) ok &= r.uvs[i] >= 0 && r.uvs[i] <= 1;
      CHECK(ok);
    }
    if (k == 1) {
      CHECK(r.colors != NULL && r.num_vertices == m.num_vertices);
      double maxe = 0;
      for (size_t i = 0; r.colors && i < 3 * r.num_vertices; i++) {
        /* written sRGB-encoded, as the texture and the point clouds */
        float v = st_linear_to_srgb(m.colors[i] < 0 ? 0 : m.colors[i] > 1 ? 1 : m.colors[i]);
        maxe = fmax(maxe, fabs(r.colors[i] - v));
      }
      CHECK(maxe <= 0.5 / 255 + 1e-6);
    }
    st_mesh_free(&r);
  }
  st_image pi;
  CHECK_OK(st_image_load(png, ST_ENC_AUTO, 3, &pi, NULL));
  CHECK(pi.width == S && pi.height == S);
  st_image_free(&pi);
  free(tex);
  st_mesh_free(&m);
}

ST_TEST(transform_read_and_apply) {
  const char *dir = st_test_tmpdir("export_transform");
  char path[4200];
  snprintf(path, sizeof path, "%s/T.txt", dir);
  /* a similarity: scale 2, rotation 90 degrees about z, translation */
  const char *txt = "# model_aligner\n0 -2 0 10\n2 0 0 -5\n0 0 2 1.5\n0 0 0 1\n";
  CHECK_OK(st_write_file_atomic(path, txt, strlen(txt)));
  st_export_transform T;
  st_export_transform_identity(&T);
  CHECK_OK(st_export_transform_read(path, T.M));
  T.offset[0] = 500000, T.offset[1] = 4000000, T.offset[2] = -20;
  double x[3] = {1, 2, 3}, y[3];
  st_export_transform_point(&T, x, y);
  CHECK(y[0] == -4 + 10 + 500000 && y[1] == 2 - 5 + 4000000 && y[2] == 6 + 1.5 - 20);
  /* 3x4 accepted, bad last row and wrong counts rejected */
  const char *t34 = "[1, 0, 0, 1; 0, 1, 0, 2; 0, 0, 1, 3]";
  CHECK_OK(st_write_file_atomic(path, t34, strlen(t34)));
  double M[16];
  CHECK_OK(st_export_transform_read(path, M));
  CHECK(M[3] == 1 && M[7] == 2 && M[11] == 3 && M[15] == 1 && M[12] == 0);
  const char *bad = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1";
  CHECK_OK(st_write_file_atomic(path, bad, strlen(bad)));
  CHECK(st_export_transform_read(path, M) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "T.txt") != NULL);
  const char *few = "1 2 3";
  CHECK_OK(st_write_file_atomic(path, few, strlen(few)));
  CHECK(st_export_transform_read(path, M) == ST_ERR_FORMAT);
  /* a mirror flips the winding and the normals stay outward */
  st_mesh m;
  memset(&m, 0, sizeof m);
  float pos[9] = {0, 0, 0, 1, 0, 0, 0, 1, 0}, nrm[9] = {0, 0, 1, 0, 0, 1, 0, 0, 1};
  uint32_t tri[3] = {0, 1, 2};
  m.num_vertices = 3, m.num_triangles = 1;
  m.positions = pos, m.normals = nrm, m.triangles = tri;
  st_export_transform Mi;
  st_export_transform_identity(&Mi);
  Mi.M[0] = -1;
  st_export_transform_mesh(&Mi, &m);
  CHECK(tri[1] == 2 && tri[2] == 1);
  /* geometric normal of the transformed triangle vs the transformed normal */
  double e1[3], e2[3];
  for (int k = 0; k < 3; k++) e1[k] = pos[3 * tri[1] + k] - pos[k], e2[k] = pos[3 * tri[2] + k] - pos[k];
  double nz = e1[0] * e2[1] - e1[1] * e2[0];
  CHECK(nz * nrm[2] > 0);
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* distance from p to the nearest training camera centre */
static double nearest_camera(const double p[3]) {
  double best = INFINITY;
  for (size_t v = 0; v < F.src.num_views; v++) {
    double C[3];
    st_image_center(F.src.views[v].im, C);
    best = fmin(best, sqrt((p[0] - C[0]) * (p[0] - C[0]) + (p[1] - C[1]) * (p[1] - C[1]) + (p[2] - C[2]) * (p[2] - C[2])));
  }
  return best;
}

ST_TEST(points_from_views) {
  if (!setup()) {
    CHECK_MSG(0, "fixture: %s", st_error_message());
    return;
  }
  st_points_export_config c;
  st_points_export_config_default(&c);
  st_point_cloud pc;
  CHECK_OK(st_export_points_from_views(&F.src, &c, &pc));
  if (st_test_failed_now()) return;
  double vox = 2.0 / (512.0 * F.norm.scale);
  double cd, comp, acc;
  chamfer(pc.xyz, pc.n, 0.01 * F.extent, &cd, &comp, &acc);
  size_t used;
  double rmse = color_rmse(pc.xyz, pc.rgb, pc.n, &used);
  printf("  %zu points (voxel %.4f m): Chamfer %.5f m, accuracy %.5f m, completeness@1%% %.4f, colour RMSE %.4f\n",
         pc.n, vox, cd, acc, comp, rmse);
  CHECK(pc.n > 1000);
  CHECK(acc < vox);
  CHECK(comp > 0.85);
  CHECK(rmse < 0.05);
  /* merged: no two points in one voxel, every point seen by >= 2 views */
  int ok = 1;
  for (size_t i = 0; i < pc.n; i++) ok &= pc.views[i] >= 2 && fabs(pc.confidence[i] - 1) < 1e-6;
  CHECK(ok);
  /* normals face the cameras (up) */
  size_t up = 0;
  for (size_t i = 0; i < pc.n; i++) up += pc.normals[3 * i + 2] > 0;
  CHECK(up > 0.8 * (double)pc.n);
  /* min_views 1 keeps more (single-view voxels) */
  st_point_cloud pc1;
  c.min_views = 1;
  CHECK_OK(st_export_points_from_views(&F.src, &c, &pc1));
  CHECK(pc1.n > pc.n);
  /* --max_range: a point survives only through a view whose camera is within
   * the range of it (the voxel's mean within a voxel diagonal of the cut) */
  double *near = malloc(sizeof(double) * (pc1.n ? pc1.n : 1));
  for (size_t i = 0; near && i < pc1.n; i++) near[i] = nearest_camera(pc1.xyz + 3 * i);
  if (near) {
    qsort(near, pc1.n, sizeof(double), cmp_double);
    st_point_cloud pcr;
    c.max_range = near[pc1.n / 2];
    CHECK_OK(st_export_points_from_views(&F.src, &c, &pcr));
    size_t beyond = 0;
    for (size_t i = 0; i < pcr.n; i++) beyond += nearest_camera(pcr.xyz + 3 * i) > c.max_range + sqrt(3.0) * vox;
    printf("  --max_range %.3f (median nearest-camera range): %zu of %zu points kept, %zu beyond\n", c.max_range, pcr.n,
           pc1.n, beyond);
    CHECK(beyond == 0);
    CHECK(pcr.n > pc1.n / 4 && pcr.n < pc1.n);
    st_point_cloud_free(&pcr);
    c.max_range = 0;
  }
  free(near);
  st_point_cloud_free(&pc1);

  /* transform + offset, PLY (binary, ASCII) and LAS agree */
  st_export_transform T;
  st_export_transform_identity(&T);
  T.M[3] = 1.25, T.offset[0] = 400000.5, T.offset[1] = 6000000.25, T.offset[2] = -12;
  double *orig = malloc(3 * pc.n * sizeof(double));
  memcpy(orig, pc.xyz, 3 * pc.n * sizeof(double));
  st_point_cloud_transform(&T, &pc);
  int exact = 1;
  for (size_t i = 0; i < pc.n; i++) {
    double y[3];
    st_export_transform_point(&T, orig + 3 * i, y);
    exact &= y[0] == pc.xyz[3 * i] && y[1] == pc.xyz[3 * i + 1] && y[2] == pc.xyz[3 * i + 2];
  }
  CHECK(exact);
  const char *dir = st_test_tmpdir("export_points");
  char las[4200], plyb[4200], plya[4200];
  snprintf(las, sizeof las, "%s/c.las", dir);
  snprintf(plyb, sizeof plyb, "%s/c.ply", dir);
  snprintf(plya, sizeof plya, "%s/c_ascii.ply", dir);
  CHECK_OK(st_point_cloud_write(&pc, las, 1));
  st_las_points lp;
  double sc[3], of[3];
  CHECK_OK(st_las_read(las, &lp, sc, of));
  CHECK(lp.num_points == pc.n);
  double maxd = 0;
  for (size_t i = 0; i < 3 * pc.n && lp.num_points == pc.n; i++) maxd = fmax(maxd, fabs(lp.xyz[i] - pc.xyz[i]));
  printf("  LAS: scale %g, max |xyz - las| %.3g m\n", sc[0], maxd);
  CHECK(maxd <= 0.5 * sc[0] + 1e-9);
  /* shift back the georeferenced offset, then compare with the PLYs */
  st_export_transform back;
  st_export_transform_identity(&back);
  for (int k = 0; k < 3; k++) back.offset[k] = -T.offset[k];
  st_point_cloud_transform(&back, &pc);
  CHECK_OK(st_point_cloud_write(&pc, plyb, 1));
  CHECK_OK(st_point_cloud_write(&pc, plya, 0));
  const char *plys[2] = {plyb, plya};
  for (int k = 0; k < 2; k++) {
    size_t n = 0;
    float *xyz = NULL, *nrm = NULL;
    uint8_t *rgb = NULL;
    CHECK_OK(st_points_ply_read(plys[k], &n, &xyz, &nrm, &rgb));
    CHECK(n == pc.n && nrm && rgb);
    double md = 0, mc = 0;
    for (size_t i = 0; n == pc.n && i < n; i++) {
      for (int a = 0; a < 3; a++) {
        md = fmax(md, fabs(xyz[3 * i + a] - (lp.xyz[3 * i + a] - T.offset[a])));
        /* LAS 16-bit sRGB vs PLY 8-bit sRGB of the same linear colour */
        mc = fmax(mc, fabs(rgb[3 * i + a] / 255.0 - lp.rgb[3 * i + a] / 65535.0));
      }
    }
    printf("  %s: max |ply - las| position %.3g m, colour %.4f\n", plys[k], md, mc);
    CHECK(md < 1e-5 * F.extent + 1e-6);
    CHECK(mc <= 0.5 / 255 + 1e-4);
    free(xyz), free(nrm), free(rgb);
  }
  st_las_points_free(&lp);
  /* unknown extension: an error naming the file, nothing written */
  char bad[4200];
  snprintf(bad, sizeof bad, "%s/c.xyz", dir);
  CHECK(st_point_cloud_write(&pc, bad, 1) == ST_ERR_ARG);
  CHECK(strstr(st_error_message(), "c.xyz") != NULL);
  CHECK(!st_path_exists(bad));
  free(orig);
  st_point_cloud_free(&pc);
}

/* The CLI commands on a field trained for a few iterations: formats,
 * transforms and atomicity (the geometry itself is not yet meaningful). */
ST_TEST(cli_on_briefly_trained_model) {
  if (!setup()) {
    CHECK_MSG(0, "fixture: %s", st_error_message());
    return;
  }
  const char *dir = st_test_tmpdir("export_cli");
  const char *cli = st_test_cli();
  int rc = st_test_system("%s train --workspace_path %s --input_path %s/sparse_gt/0 --linear_image_path %s/linear "
                          "--output_path %s/M --max_iterations 10 --batch_rays 512 --occupancy_resolution 32 "
                          "--quiet 1 > %s/train.log 2>&1",
                          cli, F.ws, F.ws, F.ws, dir, dir);
  CHECK_MSG(rc == 0, "train failed (%s/train.log)", dir);
  if (rc) return;
  /* the iso level: the 90th percentile of the field's density over the region
   * (a briefly trained field has no meaningful ln 2 / cell surface yet) */
  char M[4200];
  snprintf(M, sizeof M, "%s/M", dir);
  st_export_model_config mc = {.model_path = M, .max_views = 1, .view_scale = 0.125};
  st_export_model *em = NULL;
  CHECK_OK(st_export_model_load(&em, &mc));
  if (!em) return;
  const st_export_source *src = st_export_model_source(em);
  st_mesh_export_config ec;
  st_mesh_export_config_default(&ec);
  ec.resolution = 48;
  ec.surface = ST_SURFACE_DENSITY;
  ec.restrict_to_views = ST_RESTRICT_NONE;
  ec.max_faces = 20000; /* a barely trained field is noisy; the atlas must fit 2048^2 */
  {
    enum { NQ = 4096 };
    float *q = malloc(4 * NQ * sizeof(float));
    uint64_t st = 12345;
    for (int i = 0; i < 3 * NQ; i++) {
      st = st * 6364136223846793005ULL + 1442695040888963407ULL;
      double u = (double)(st >> 11) / 9007199254740992.0;
      int ax = i / NQ;
      double lo = src->has_roi ? src->roi_lo[ax] : -1, hi = src->has_roi ? src->roi_hi[ax] : 1;
      q[i] = (float)(fmax(lo, -1) + u * (fmin(hi, 1) - fmax(lo, -1)));
    }
    CHECK_OK(src->density(src->density_user, NQ, q, q + NQ, q + 2 * NQ, q + 3 * NQ));
    float *d = q + 3 * NQ;
    for (int i = 1; i < NQ; i++)
      for (int j = i; j > 0 && d[j - 1] > d[j]; j--) {
        float t = d[j];
        d[j] = d[j - 1], d[j - 1] = t;
      }
    ec.density_threshold = d[(int)(0.9 * NQ)];
    free(q);
  }
  printf("  iso level %.6g\n", ec.density_threshold);
  st_mesh ref;
  CHECK_OK(st_export_surface(src, &ec, &ref, NULL));
  st_export_model_free(em);
  if (st_test_failed_now()) return;
  char T[4200];
  snprintf(T, sizeof T, "%s/T.txt", dir);
  const char *txt = "2 0 0 1\n0 2 0 2\n0 0 2 3\n0 0 0 1\n";
  CHECK_OK(st_write_file_atomic(T, txt, strlen(txt)));
  /* a transformed textured export through the CLI: its geometry is the
   * in-process one under x -> 2x + (1,2,3) + offset */
  rc = st_test_system("%s export_mesh --model_path %s --output_path %s/b.obj --resolution 48 --surface density --density_threshold %.9g "
                      "--restrict none --max_faces 20000 --view_scale 0.125 --max_views 2 --texture_size 2048 --transform %s "
                      "--offset 100,200,-5 --quiet 1 > %s/b.log 2>&1",
                      cli, M, dir, ec.density_threshold, T, dir);
  CHECK_MSG(rc == 0, "export_mesh failed (%s/b.log)", dir);
  char b[4200], p[4200];
  snprintf(b, sizeof b, "%s/b.obj", dir);
  st_mesh mb;
  memset(&mb, 0, sizeof mb);
  if (rc == 0) {
    CHECK_OK(st_mesh_read(&mb, b));
    snprintf(p, sizeof p, "%s/b.png", dir);
    CHECK(st_path_exists(p));
    snprintf(p, sizeof p, "%s/b.mtl", dir);
    CHECK(st_path_exists(p));
    CHECK(mb.uvs != NULL);
    int uv_ok = 1;
    for (size_t i = 0; mb.uvs && i < 2 * mb.num_vertices; i++) uv_ok &= mb.uvs[i] >= 0 && mb.uvs[i] <= 1;
    CHECK(uv_ok);
    /* bounding boxes (the OBJ's vertices are split by the atlas) */
    double la[3] = {1e300, 1e300, 1e300}, ha[3] = {-1e300, -1e300, -1e300}, lb[3], hb[3];
    for (int k = 0; k < 3; k++) lb[k] = la[k], hb[k] = ha[k];
    for (size_t i = 0; i < ref.num_vertices; i++)
      for (int k = 0; k < 3; k++)
        la[k] = fmin(la[k], ref.positions[3 * i + k]), ha[k] = fmax(ha[k], ref.positions[3 * i + k]);
    for (size_t i = 0; i < mb.num_vertices; i++)
      for (int k = 0; k < 3; k++) lb[k] = fmin(lb[k], mb.positions[3 * i + k]), hb[k] = fmax(hb[k], mb.positions[3 * i + k]);
    const double off[3] = {101, 202, -2};
    for (int k = 0; k < 3; k++) {
      CHECK_NEAR(lb[k], 2 * la[k] + off[k], 1e-4 * (fabs(lb[k]) + 1));
      CHECK_NEAR(hb[k], 2 * ha[k] + off[k], 1e-4 * (fabs(hb[k]) + 1));
    }
    CHECK_MSG(mb.num_triangles == ref.num_triangles, "%zu vs %zu triangles", mb.num_triangles, ref.num_triangles);
  }
  st_mesh_free(&mb);
  st_mesh_free(&ref);
  rc = st_test_system("%s export_points --model_path %s/M --output_path %s/c.las --min_views 1 --min_opacity 0 --view_scale 0.125 --max_views 2 "
                      "--quiet 1 > %s/c.log 2>&1",
                      cli, dir, dir, dir);
  CHECK_MSG(rc == 0, "export_points failed (%s/c.log)", dir);
  /* errors name the file and leave nothing behind */
  rc = st_test_system("%s export_mesh --model_path %s/nothing --output_path %s/d.ply --quiet 1 > %s/d.log 2>&1", cli,
                      dir, dir, dir);
  CHECK(rc != 0);
  snprintf(p, sizeof p, "%s/d.ply", dir);
  CHECK(!st_path_exists(p));
  rc = st_test_system("grep -q 'nothing' %s/d.log", dir);
  CHECK(rc == 0);
}
