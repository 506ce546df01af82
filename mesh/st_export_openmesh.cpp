// Vertex-only PLY point clouds through OpenMesh (mesh/st_export.h).  The
// mesh adapter (st_meshio_openmesh.cpp) rejects meshes without faces, which a
// point cloud is, so the exporter has this small adapter of its own.
#include "mesh/st_export.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

#include <OpenMesh/Core/IO/MeshIO.hh>
#include <OpenMesh/Core/Mesh/TriMesh_ArrayKernelT.hh>

#include <cstdlib>
#include <cstring>
#include <new>
#include <sstream>
#include <string>

extern "C" {
#include "core/st_error.h"
#include "core/st_fs.h"
}

namespace {

struct Traits : public OpenMesh::DefaultTraits {
  typedef OpenMesh::Vec3f Point;
  typedef OpenMesh::Vec3f Normal;
  typedef OpenMesh::Vec3uc Color;
};
typedef OpenMesh::TriMesh_ArrayKernelT<Traits> PMesh;

int write_impl(const char *path, size_t n, const float *xyz, const float *normals, const uint8_t *rgb8, int binary) {
  PMesh mesh;
  OpenMesh::IO::Options opt;
  if (rgb8) mesh.request_vertex_colors(), opt += OpenMesh::IO::Options::VertexColor;
  if (normals) mesh.request_vertex_normals(), opt += OpenMesh::IO::Options::VertexNormal;
  if (binary) opt += OpenMesh::IO::Options::Binary;
  for (size_t i = 0; i < n; i++) {
    auto vh = mesh.add_vertex(PMesh::Point(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]));
    if (rgb8) mesh.set_color(vh, PMesh::Color(rgb8[3 * i], rgb8[3 * i + 1], rgb8[3 * i + 2]));
    if (normals) mesh.set_normal(vh, PMesh::Normal(normals[3 * i], normals[3 * i + 1], normals[3 * i + 2]));
  }
  std::ostringstream os;
  // precision 9: float32 round trips through ASCII
  if (!OpenMesh::IO::write_mesh(mesh, os, ".ply", opt, 9))
    return st_error_set(ST_ERR_IO, "%s: OpenMesh could not write the point cloud", path);
  std::string data = os.str();
  return st_write_file_atomic(path, data.data(), data.size());
}

int read_impl(const char *path, size_t *n, float **xyz, float **normals, uint8_t **rgb8) {
  if (!st_path_exists(path)) return st_error_set(ST_ERR_IO, "%s: no such file", path);
  PMesh mesh;
  mesh.request_vertex_colors();
  mesh.request_vertex_normals();
  OpenMesh::IO::Options opt;
  opt += OpenMesh::IO::Options::VertexColor;
  opt += OpenMesh::IO::Options::VertexNormal;
  if (!OpenMesh::IO::read_mesh(mesh, std::string(path), opt))
    return st_error_set(ST_ERR_FORMAT, "%s: OpenMesh could not read the point cloud", path);
  size_t nv = mesh.n_vertices();
  bool hc = opt.check(OpenMesh::IO::Options::VertexColor), hn = opt.check(OpenMesh::IO::Options::VertexNormal);
  float *p = static_cast<float *>(std::malloc(3 * (nv ? nv : 1) * sizeof(float)));
  float *q = hn ? static_cast<float *>(std::malloc(3 * (nv ? nv : 1) * sizeof(float))) : nullptr;
  uint8_t *c = hc ? static_cast<uint8_t *>(std::malloc(3 * (nv ? nv : 1))) : nullptr;
  if (!p || (hn && !q) || (hc && !c)) {
    std::free(p), std::free(q), std::free(c);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  for (auto vh : mesh.vertices()) {
    size_t i = (size_t)vh.idx();
    auto pt = mesh.point(vh);
    for (int k = 0; k < 3; k++) p[3 * i + k] = pt[k];
    if (hn) {
      auto nn = mesh.normal(vh);
      for (int k = 0; k < 3; k++) q[3 * i + k] = nn[k];
    }
    if (hc) {
      auto cc = mesh.color(vh);
      for (int k = 0; k < 3; k++) c[3 * i + k] = cc[k];
    }
  }
  *n = nv, *xyz = p, *normals = q, *rgb8 = c;
  return ST_OK;
}

}  // namespace

extern "C" int st_points_ply_write(const char *path, size_t n, const float *xyz, const float *normals,
                                   const uint8_t *rgb8, int binary) {
  try {
    return write_impl(path, n, xyz, normals, rgb8, binary);
  } catch (const std::bad_alloc &) {
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_IO, "%s: %s", path, e.what());
  }
}

extern "C" int st_points_ply_read(const char *path, size_t *n, float **xyz, float **normals, uint8_t **rgb8) {
  *n = 0, *xyz = nullptr, *normals = nullptr, *rgb8 = nullptr;
  try {
    return read_impl(path, n, xyz, normals, rgb8);
  } catch (const std::bad_alloc &) {
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_FORMAT, "%s: %s", path, e.what());
  }
}
