/* mesh/st_meshio: OpenMesh-backed reading and writing, round trips. */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_fs.h"
#include "mesh/st_meshio.h"
#include "tests/st_test.h"

/* A unit cube: 8 vertices, 12 outward triangles, colours and normals. */
static float g_pos[24] = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0, 0, 0, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1};
static uint32_t g_tri[36] = {0, 2, 1, 0, 3, 2, 4, 5, 6, 4, 6, 7, 0, 1, 5, 0, 5, 4,
                             2, 3, 7, 2, 7, 6, 1, 2, 6, 1, 6, 5, 0, 4, 7, 0, 7, 3};

static void cube(st_mesh *m, float *col, float *nrm, float *uv) {
  memset(m, 0, sizeof *m);
  m->num_vertices = 8;
  m->num_triangles = 12;
  m->positions = g_pos;
  m->triangles = g_tri;
  for (int i = 0; i < 8; i++) {
    for (int k = 0; k < 3; k++) {
      col[3 * i + k] = (float)((i * 37 + k * 91) % 256) / 255.0f;
      nrm[3 * i + k] = (g_pos[3 * i + k] - 0.5f) / sqrtf(0.75f);
    }
    uv[2 * i] = g_pos[3 * i] * 0.5f + 0.25f;
    uv[2 * i + 1] = g_pos[3 * i + 1] * 0.25f + g_pos[3 * i + 2] * 0.5f;
  }
}

/* Finds vertex index of a position in m (formats may reorder/duplicate). */
static long find_vertex(const st_mesh *m, const float *p) {
  for (size_t i = 0; i < m->num_vertices; i++)
    if (m->positions[3 * i] == p[0] && m->positions[3 * i + 1] == p[1] && m->positions[3 * i + 2] == p[2])
      return (long)i;
  return -1;
}

/* Same triangles as the cube, as sets of positions with the same winding. */
static void check_same_geometry(const st_mesh *r, int check_colors) {
  CHECK(r->num_triangles == 12);
  if (r->num_triangles != 12) return;
  for (int t = 0; t < 12; t++) {
    long a = find_vertex(r, &g_pos[3 * g_tri[3 * t]]), b = find_vertex(r, &g_pos[3 * g_tri[3 * t + 1]]),
         c = find_vertex(r, &g_pos[3 * g_tri[3 * t + 2]]);
    CHECK(a >= 0 && b >= 0 && c >= 0);
    int found = 0;
    for (size_t s = 0; s < r->num_triangles; s++) {
      const uint32_t *f = &r->triangles[3 * s];
      for (int rot = 0; rot < 3; rot++) {
        /* compare by position: duplicated vertices (STL) have other ids */
        const float *p0 = &r->positions[3 * f[rot]], *p1 = &r->positions[3 * f[(rot + 1) % 3]],
                    *p2 = &r->positions[3 * f[(rot + 2) % 3]];
        if (!memcmp(p0, &g_pos[3 * g_tri[3 * t]], 12) && !memcmp(p1, &g_pos[3 * g_tri[3 * t + 1]], 12) &&
            !memcmp(p2, &g_pos[3 * g_tri[3 * t + 2]], 12))
          found = 1;
      }
    }
    CHECK_MSG(found, "triangle %d lost or flipped", t);
  }
  if (check_colors) {
    CHECK(r->colors != NULL);
    if (!r->colors) return;
    for (int i = 0; i < 8; i++) {
      long j = find_vertex(r, &g_pos[3 * i]);
      if (j < 0) continue;
      for (int k = 0; k < 3; k++)
        CHECK_NEAR(r->colors[3 * j + k], (float)((i * 37 + k * 91) % 256) / 255.0f, 1e-6);
    }
  }
}

ST_TEST(test_roundtrip_formats) {
  const char *dir = st_test_tmpdir("roundtrip");
  float col[24], nrm[24], uv[16];
  st_mesh m;
  cube(&m, col, nrm, uv);
  m.colors = col;
  const char *names[] = {"c.ply", "cb.ply", "c.off", "c.obj", "c.stl", "cb.stl"};
  for (size_t i = 0; i < sizeof names / sizeof *names; i++) {
    char p[4096];
    snprintf(p, sizeof p, "%s/%s", dir, names[i]);
    st_mesh_write_options o = {names[i][1] == 'b', NULL};
    int is_stl = strstr(names[i], ".stl") != NULL, is_obj = strstr(names[i], ".obj") != NULL;
    st_mesh w = m;
    if (is_stl || is_obj) w.colors = NULL; /* formats without vertex colours */
    CHECK_OK(st_mesh_write(&w, p, &o));
    st_mesh r;
    CHECK_OK(st_mesh_read(&r, p));
    if (st_test_failed_now()) return;
    if (!is_stl) CHECK_MSG(r.num_vertices == 8, "%s: %zu vertices", names[i], r.num_vertices);
    check_same_geometry(&r, !is_stl && !is_obj);
    st_mesh_free(&r);
  }
}

ST_TEST(test_normals_and_obj_texture) {
  const char *dir = st_test_tmpdir("texture");
  float col[24], nrm[24], uv[16];
  st_mesh m;
  cube(&m, col, nrm, uv);
  m.normals = nrm;
  m.uvs = uv;
  char p[4096], mtl[4096];
  snprintf(p, sizeof p, "%s/tex.obj", dir);
  snprintf(mtl, sizeof mtl, "%s/tex.mtl", dir);
  st_mesh_write_options o = {0, "tex_albedo.png"};
  CHECK_OK(st_mesh_write(&m, p, &o));
  CHECK(st_path_exists(mtl));
  uint8_t *txt = NULL;
  size_t n = 0;
  CHECK_OK(st_read_file(mtl, &txt, &n));
  CHECK(txt && strstr((char *)txt, "map_Kd tex_albedo.png") != NULL);
  free(txt);
  CHECK_OK(st_read_file(p, &txt, &n));
  CHECK(txt && strstr((char *)txt, "mtllib tex.mtl") != NULL && strstr((char *)txt, "vt ") != NULL);
  free(txt);
  /* PLY keeps normals; OBJ keeps UVs (OpenMesh reads vt per vertex). */
  snprintf(p, sizeof p, "%s/n.ply", dir);
  CHECK_OK(st_mesh_write(&m, p, NULL));
  st_mesh r;
  CHECK_OK(st_mesh_read(&r, p));
  if (st_test_failed_now()) return;
  CHECK(r.normals != NULL);
  for (int i = 0; r.normals && i < 8; i++) {
    long j = find_vertex(&r, &g_pos[3 * i]);
    CHECK(j >= 0);
    for (int k = 0; j >= 0 && k < 3; k++) CHECK_NEAR(r.normals[3 * j + k], nrm[3 * i + k], 1e-6);
  }
  st_mesh_free(&r);
  snprintf(p, sizeof p, "%s/tex.obj", dir);
  CHECK_OK(st_mesh_read(&r, p));
  if (st_test_failed_now()) return;
  CHECK(r.uvs != NULL);
  for (int i = 0; r.uvs && i < 8; i++) {
    long j = find_vertex(&r, &g_pos[3 * i]);
    CHECK(j >= 0);
    if (j >= 0) {
      CHECK_NEAR(r.uvs[2 * j], uv[2 * i], 1e-6);
      CHECK_NEAR(r.uvs[2 * j + 1], uv[2 * i + 1], 1e-6);
    }
  }
  st_mesh_free(&r);
}

ST_TEST(test_read_polygons_fan_triangulated) {
  const char *dir = st_test_tmpdir("polys");
  char p[4096];
  snprintf(p, sizeof p, "%s/quad.obj", dir);
  const char *obj = "v 0 0 0\nv 2 0 0\nv 2 1 0\nv 0 1 0\nv 3 0.5 0\nf 1 2 3 4\nf 2 5 3\n";
  CHECK_OK(st_write_file_atomic(p, obj, strlen(obj)));
  st_mesh r;
  CHECK_OK(st_mesh_read(&r, p));
  if (st_test_failed_now()) return;
  CHECK(r.num_vertices == 5 && r.num_triangles == 3);
  double area = 0;
  for (size_t t = 0; t < r.num_triangles; t++) {
    const float *a = &r.positions[3 * r.triangles[3 * t]], *b = &r.positions[3 * r.triangles[3 * t + 1]],
                *c = &r.positions[3 * r.triangles[3 * t + 2]];
    area += 0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]));
  }
  CHECK_NEAR(area, 2.0 + 0.5, 1e-6); /* signed: all counter-clockwise */
  CHECK(r.colors == NULL && r.normals == NULL);
  st_mesh_free(&r);
}

ST_TEST(test_errors) {
  const char *dir = st_test_tmpdir("errors");
  char p[4096];
  st_mesh r;
  CHECK(st_mesh_read(&r, "/nonexistent/x.ply") == ST_ERR_IO);
  CHECK(strstr(st_error_message(), "/nonexistent/x.ply") != NULL);
  snprintf(p, sizeof p, "%s/x.xyz", dir);
  CHECK_OK(st_write_file_atomic(p, "1 2 3\n", 6));
  CHECK(st_mesh_read(&r, p) == ST_ERR_FORMAT);
  snprintf(p, sizeof p, "%s/empty.obj", dir);
  CHECK_OK(st_write_file_atomic(p, "# nothing\n", 10));
  CHECK(st_mesh_read(&r, p) == ST_ERR_FORMAT);
  snprintf(p, sizeof p, "%s/pts.obj", dir);
  CHECK_OK(st_write_file_atomic(p, "v 0 0 0\nv 1 0 0\n", 16));
  CHECK(st_mesh_read(&r, p) == ST_ERR_FORMAT);
  CHECK(r.positions == NULL);
  snprintf(p, sizeof p, "%s/garbage.ply", dir);
  CHECK_OK(st_write_file_atomic(p, "ply\nformat binary_little_endian 1.0\nelement vertex 100\n", 55));
  CHECK(st_mesh_read(&r, p) != ST_OK);
  snprintf(p, sizeof p, "%s/trunc.ply", dir);
  const char *tr = "ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\n"
                   "property float z\nelement face 10\nproperty list uchar int vertex_indices\nend_header\n\1\2\3";
  CHECK_OK(st_write_file_atomic(p, tr, strlen(tr)));
  CHECK(st_mesh_read(&r, p) != ST_OK);
  float pos[9] = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  uint32_t tri[3] = {0, 1, 7};
  st_mesh m = {3, 1, pos, tri, NULL, NULL, NULL};
  snprintf(p, sizeof p, "%s/bad.ply", dir);
  CHECK(st_mesh_write(&m, p, NULL) == ST_ERR_FORMAT);
  CHECK(!st_path_exists(p));
  tri[2] = 2;
  pos[4] = NAN;
  CHECK(st_mesh_write(&m, p, NULL) == ST_ERR_NUMERIC);
  pos[4] = 0;
  snprintf(p, sizeof p, "%s/bad.vrml", dir);
  CHECK(st_mesh_write(&m, p, NULL) == ST_ERR_ARG);
  st_mesh_free(NULL);
}
