// OpenMesh adapter for mesh/st_mesh_ops.h.
#include "mesh/st_mesh_ops.h"

// GCC 12 reports -Wmaybe-uninitialized inside OpenMesh's PropertyT::push_back
// (a default-constructed VectorT copied into a std::vector): a false positive
// in the library's templates, silenced for these headers' instantiations only.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#include <OpenMesh/Core/Mesh/TriMesh_ArrayKernelT.hh>
#include <OpenMesh/Tools/Decimater/DecimaterT.hh>
#include <OpenMesh/Tools/Decimater/ModQuadricT.hh>

#include <cmath>
#include <cstdlib>
#include <cstring>
#include <vector>

extern "C" {
#include "core/st_error.h"
}

namespace {

struct Traits : public OpenMesh::DefaultTraits {
  typedef OpenMesh::Vec3f Point;
  typedef OpenMesh::Vec3f Normal;
  typedef OpenMesh::Vec3f Color;
  typedef OpenMesh::Vec2f TexCoord2D;
};
typedef OpenMesh::TriMesh_ArrayKernelT<Traits> Mesh;

// Builds an OpenMesh mesh; faces OpenMesh refuses (complex edges) are
// skipped and counted.
size_t to_openmesh(const st_mesh *m, Mesh &om) {
  if (m->colors) om.request_vertex_colors();
  if (m->uvs) om.request_vertex_texcoords2D();
  std::vector<Mesh::VertexHandle> vh(m->num_vertices);
  for (size_t i = 0; i < m->num_vertices; i++) {
    vh[i] = om.add_vertex(Mesh::Point(m->positions[3 * i], m->positions[3 * i + 1], m->positions[3 * i + 2]));
    if (m->colors) om.set_color(vh[i], Mesh::Color(m->colors[3 * i], m->colors[3 * i + 1], m->colors[3 * i + 2]));
    if (m->uvs) om.set_texcoord2D(vh[i], Mesh::TexCoord2D(m->uvs[2 * i], m->uvs[2 * i + 1]));
  }
  size_t skipped = 0;
  for (size_t t = 0; t < m->num_triangles; t++) {
    Mesh::FaceHandle fh = om.add_face(vh[m->triangles[3 * t]], vh[m->triangles[3 * t + 1]], vh[m->triangles[3 * t + 2]]);
    if (!fh.is_valid()) skipped++;
  }
  return skipped;
}

int from_openmesh(Mesh &om, st_mesh *m, bool had_normals) {
  size_t nv = om.n_vertices(), nf = om.n_faces();
  float *pos = (float *)std::malloc((nv ? nv : 1) * 3 * sizeof(float));
  uint32_t *tri = (uint32_t *)std::malloc((nf ? nf : 1) * 3 * sizeof(uint32_t));
  float *col = m->colors ? (float *)std::malloc((nv ? nv : 1) * 3 * sizeof(float)) : nullptr;
  float *uv = m->uvs ? (float *)std::malloc((nv ? nv : 1) * 2 * sizeof(float)) : nullptr;
  if (!pos || !tri || (m->colors && !col) || (m->uvs && !uv)) {
    std::free(pos), std::free(tri), std::free(col), std::free(uv);
    return st_error_set(ST_ERR_NOMEM, "mesh: out of memory");
  }
  for (auto v : om.vertices()) {
    size_t i = (size_t)v.idx();
    const Mesh::Point &p = om.point(v);
    for (int k = 0; k < 3; k++) pos[3 * i + k] = p[k];
    if (col) {
      const Mesh::Color &c = om.color(v);
      for (int k = 0; k < 3; k++) col[3 * i + k] = c[k];
    }
    if (uv) {
      const Mesh::TexCoord2D &c = om.texcoord2D(v);
      uv[2 * i] = c[0], uv[2 * i + 1] = c[1];
    }
  }
  size_t t = 0;
  for (auto f : om.faces()) {
    int k = 0;
    for (auto v : om.fv_range(f)) tri[3 * t + k++] = (uint32_t)v.idx();
    t++;
  }
  std::free(m->positions), std::free(m->triangles), std::free(m->colors), std::free(m->uvs), std::free(m->normals);
  m->positions = pos, m->triangles = tri, m->colors = col, m->uvs = uv, m->normals = nullptr;
  m->num_vertices = nv, m->num_triangles = t;
  if (had_normals) return st_mesh_compute_normals(m);
  return ST_OK;
}

}  // namespace

extern "C" {

int st_mesh_decimate(st_mesh *m, size_t max_faces) {
  if (m->num_triangles <= max_faces) return ST_OK;
  try {
    Mesh om;
    to_openmesh(m, om);
    om.request_vertex_status();
    om.request_edge_status();
    om.request_face_status();
    OpenMesh::Decimater::DecimaterT<Mesh> dec(om);
    OpenMesh::Decimater::ModQuadricT<Mesh>::Handle quadric;
    dec.add(quadric);
    dec.module(quadric).unset_max_err();
    if (!dec.initialize()) return st_error_set(ST_ERR_EXTERNAL, "mesh decimation: OpenMesh decimater did not initialise");
    dec.decimate_to_faces(0, max_faces);
    om.garbage_collection();
    return from_openmesh(om, m, m->normals != nullptr);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_EXTERNAL, "mesh decimation: %s", e.what());
  }
}

int st_mesh_compute_normals(st_mesh *m) {
  if (!m->normals) {
    m->normals = (float *)std::calloc((m->num_vertices ? m->num_vertices : 1) * 3, sizeof(float));
    if (!m->normals) return st_error_set(ST_ERR_NOMEM, "mesh: out of memory");
  } else {
    std::memset(m->normals, 0, m->num_vertices * 3 * sizeof(float));
  }
  std::vector<double> acc(m->num_vertices * 3, 0.0);
  for (size_t t = 0; t < m->num_triangles; t++) {
    const uint32_t *f = m->triangles + 3 * t;
    const float *a = m->positions + 3 * f[0], *b = m->positions + 3 * f[1], *c = m->positions + 3 * f[2];
    double u[3] = {(double)b[0] - a[0], (double)b[1] - a[1], (double)b[2] - a[2]};
    double v[3] = {(double)c[0] - a[0], (double)c[1] - a[1], (double)c[2] - a[2]};
    // The cross product's length is twice the area: area weighting for free.
    double n[3] = {u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]};
    for (int k = 0; k < 3; k++)
      for (int j = 0; j < 3; j++) acc[3 * f[k] + j] += n[j];
  }
  for (size_t i = 0; i < m->num_vertices; i++) {
    double l = std::sqrt(acc[3 * i] * acc[3 * i] + acc[3 * i + 1] * acc[3 * i + 1] + acc[3 * i + 2] * acc[3 * i + 2]);
    for (int k = 0; k < 3; k++) m->normals[3 * i + k] = l > 0 ? (float)(acc[3 * i + k] / l) : 0.0f;
  }
  return ST_OK;
}

int st_mesh_manifold_stats(const st_mesh *m, size_t *boundary_edges, size_t *nonmanifold_vertices) {
  try {
    Mesh om;
    size_t skipped = to_openmesh(m, om);
    size_t be = 0, nmv = 0;
    for (auto e : om.edges())
      if (om.is_boundary(e)) be++;
    for (auto v : om.vertices())
      if (!om.is_manifold(v)) nmv++;
    *boundary_edges = be;
    // Faces OpenMesh had to refuse are complex edges: count them as such.
    *nonmanifold_vertices = nmv + skipped;
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_EXTERNAL, "mesh: %s", e.what());
  }
  return ST_OK;
}

}  // extern "C"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic pop
#endif
