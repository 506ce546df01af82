// OpenMesh adapter behind mesh/st_meshio.h (C ABI).  C++ stays in this file.
#include "mesh/st_meshio.h"

// OpenMesh's PropertyT<T>::push_back() value-initialises VectorT through a
// path GCC 12 flags as maybe-uninitialized inside libstdc++; not our code.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

#include <OpenMesh/Core/IO/MeshIO.hh>
#include <OpenMesh/Core/Mesh/TriMesh_ArrayKernelT.hh>
#include <OpenMesh/Core/System/omstream.hh>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <sstream>
#include <string>
#include <vector>

extern "C" {
#include "core/st_error.h"
#include "core/st_fs.h"
}

namespace {

struct Traits : public OpenMesh::DefaultTraits {
  typedef OpenMesh::Vec3f Point;
  typedef OpenMesh::Vec3f Normal;
  typedef OpenMesh::Vec2f TexCoord2D;
  typedef OpenMesh::Vec3uc Color;
};
typedef OpenMesh::TriMesh_ArrayKernelT<Traits> OMesh;

std::string lower_ext(const char *path) {
  const char *dot = std::strrchr(path, '.');
  const char *slash = std::strrchr(path, '/');
  if (!dot || (slash && dot < slash)) return std::string();
  std::string e(dot);
  for (auto &c : e) c = (char)std::tolower((unsigned char)c);
  return e;
}

template <class T> T *dup_array(const std::vector<T> &v) {
  if (v.empty()) return nullptr;
  T *p = static_cast<T *>(std::malloc(v.size() * sizeof(T)));
  if (p) std::memcpy(p, v.data(), v.size() * sizeof(T));
  return p;
}

// OpenMesh 9's PLY header parser spins forever on a header without
// end_header (truncated or hostile files), so the header is checked here
// first: magic line, known keywords only, end_header within 64 KiB.
int check_ply_header(const char *path) {
  FILE *f = std::fopen(path, "rb");
  if (!f) return st_error_set(ST_ERR_IO, "%s: cannot open", path);
  std::string head(65536, '\0');
  size_t n = std::fread(&head[0], 1, head.size(), f);
  std::fclose(f);
  head.resize(n);
  if (head.compare(0, 4, "ply\n") != 0 && head.compare(0, 5, "ply\r\n") != 0)
    return st_error_set(ST_ERR_FORMAT, "%s: not a PLY file (no 'ply' magic line)", path);
  size_t pos = 0;
  while (pos < head.size()) {
    size_t e = head.find('\n', pos);
    if (e == std::string::npos) break;
    std::string line = head.substr(pos, e - pos);
    if (!line.empty() && line.back() == '\r') line.pop_back();
    pos = e + 1;
    if (line == "end_header") return ST_OK;
    std::string kw = line.substr(0, line.find(' '));
    if (kw != "ply" && kw != "format" && kw != "comment" && kw != "element" && kw != "property" && kw != "obj_info" &&
        !kw.empty())
      return st_error_set(ST_ERR_FORMAT, "%s: bad PLY header line '%.60s'", path, line.c_str());
  }
  return st_error_set(ST_ERR_FORMAT, "%s: PLY header has no end_header (truncated file?)", path);
}

int read_impl(st_mesh *out, const char *path) {
  if (!st_path_exists(path)) return st_error_set(ST_ERR_IO, "%s: no such file", path);
  std::string ext = lower_ext(path);
  if (ext != ".obj" && ext != ".ply" && ext != ".off" && ext != ".stl")
    return st_error_set(ST_ERR_FORMAT, "%s: unsupported mesh extension '%s' (use .obj .ply .off .stl)", path,
                        ext.c_str());
  if (ext == ".ply") {
    int rc = check_ply_header(path);
    if (rc) return rc;
  }
  OMesh mesh;
  mesh.request_vertex_colors();
  mesh.request_vertex_normals();
  mesh.request_vertex_texcoords2D();
  OpenMesh::IO::Options opt;
  opt += OpenMesh::IO::Options::VertexColor;
  opt += OpenMesh::IO::Options::VertexNormal;
  opt += OpenMesh::IO::Options::VertexTexCoord;
  if (!OpenMesh::IO::read_mesh(mesh, std::string(path), opt))
    return st_error_set(ST_ERR_FORMAT, "%s: OpenMesh could not read the mesh", path);
  size_t nv = mesh.n_vertices();
  if (nv == 0) return st_error_set(ST_ERR_FORMAT, "%s: mesh has no vertices", path);
  std::vector<float> pos(3 * nv), col, nrm, uv;
  bool has_c = opt.check(OpenMesh::IO::Options::VertexColor);
  bool has_n = opt.check(OpenMesh::IO::Options::VertexNormal);
  bool has_t = opt.check(OpenMesh::IO::Options::VertexTexCoord);
  if (has_c) col.resize(3 * nv);
  if (has_n) nrm.resize(3 * nv);
  if (has_t) uv.resize(2 * nv);
  for (auto vh : mesh.vertices()) {
    size_t i = (size_t)vh.idx();
    auto p = mesh.point(vh);
    for (int k = 0; k < 3; k++) pos[3 * i + k] = p[k];
    if (has_c) {
      auto c = mesh.color(vh);
      for (int k = 0; k < 3; k++) col[3 * i + k] = c[k] / 255.0f;
    }
    if (has_n) {
      auto n = mesh.normal(vh);
      for (int k = 0; k < 3; k++) nrm[3 * i + k] = n[k];
    }
    if (has_t) {
      auto t = mesh.texcoord2D(vh);
      uv[2 * i] = t[0], uv[2 * i + 1] = t[1];
    }
  }
  // Fan-triangulate in face order: polygons from OBJ/OFF/PLY keep their
  // winding, so triangles keep the outward orientation.
  std::vector<uint32_t> tris;
  tris.reserve(3 * mesh.n_faces());
  for (auto fh : mesh.faces()) {
    std::vector<uint32_t> ids;
    for (auto fv : mesh.fv_range(fh)) ids.push_back((uint32_t)fv.idx());
    for (size_t k = 1; k + 1 < ids.size(); k++) {
      tris.push_back(ids[0]);
      tris.push_back(ids[k]);
      tris.push_back(ids[k + 1]);
    }
  }
  if (tris.empty()) return st_error_set(ST_ERR_FORMAT, "%s: mesh has no faces", path);
  st_mesh m;
  std::memset(&m, 0, sizeof m);
  m.num_vertices = nv;
  m.num_triangles = tris.size() / 3;
  m.positions = dup_array(pos);
  m.triangles = dup_array(tris);
  m.colors = dup_array(col);
  m.normals = dup_array(nrm);
  m.uvs = dup_array(uv);
  if (!m.positions || !m.triangles || (has_c && !m.colors) || (has_n && !m.normals) || (has_t && !m.uvs)) {
    st_mesh_free(&m);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  }
  int rc = st_mesh_validate(&m, path);
  if (rc) {
    st_mesh_free(&m);
    return rc;
  }
  *out = m;
  return ST_OK;
}

int write_impl(const st_mesh *m, const char *path, const st_mesh_write_options *o) {
  int rc = st_mesh_validate(m, path);
  if (rc) return rc;
  std::string ext = lower_ext(path);
  if (ext != ".obj" && ext != ".ply" && ext != ".off" && ext != ".stl")
    return st_error_set(ST_ERR_ARG, "%s: unsupported mesh extension '%s' (use .obj .ply .off .stl)", path,
                        ext.c_str());
  OMesh mesh;
  OpenMesh::IO::Options opt;
  if (m->colors) mesh.request_vertex_colors(), opt += OpenMesh::IO::Options::VertexColor;
  if (m->normals) mesh.request_vertex_normals(), opt += OpenMesh::IO::Options::VertexNormal;
  if (m->uvs) mesh.request_vertex_texcoords2D(), opt += OpenMesh::IO::Options::VertexTexCoord;
  if (o && o->binary && (ext == ".ply" || ext == ".stl")) opt += OpenMesh::IO::Options::Binary;
  std::vector<OMesh::VertexHandle> vh(m->num_vertices);
  for (size_t i = 0; i < m->num_vertices; i++) {
    const float *p = &m->positions[3 * i];
    vh[i] = mesh.add_vertex(OMesh::Point(p[0], p[1], p[2]));
    if (m->colors) {
      OMesh::Color c;
      for (int k = 0; k < 3; k++) {
        float v = m->colors[3 * i + k];
        v = v < 0 ? 0 : (v > 1 ? 1 : v);
        c[k] = (unsigned char)std::lround(v * 255.0f);
      }
      mesh.set_color(vh[i], c);
    }
    if (m->normals) {
      const float *n = &m->normals[3 * i];
      mesh.set_normal(vh[i], OMesh::Normal(n[0], n[1], n[2]));
    }
    if (m->uvs) mesh.set_texcoord2D(vh[i], OMesh::TexCoord2D(m->uvs[2 * i], m->uvs[2 * i + 1]));
  }
  // OpenMesh refuses non-manifold configurations (complex edges); those
  // triangles are written with duplicated vertices so nothing is dropped
  // silently.
  size_t dup = 0;
  for (size_t t = 0; t < m->num_triangles; t++) {
    const uint32_t *f = &m->triangles[3 * t];
    auto fh = mesh.add_face(vh[f[0]], vh[f[1]], vh[f[2]]);
    if (!fh.is_valid()) {
      OMesh::VertexHandle nv[3];
      for (int k = 0; k < 3; k++) {
        nv[k] = mesh.add_vertex(mesh.point(vh[f[k]]));
        if (m->colors) mesh.set_color(nv[k], mesh.color(vh[f[k]]));
        if (m->normals) mesh.set_normal(nv[k], mesh.normal(vh[f[k]]));
        if (m->uvs) mesh.set_texcoord2D(nv[k], mesh.texcoord2D(vh[f[k]]));
      }
      fh = mesh.add_face(nv[0], nv[1], nv[2]);
      if (!fh.is_valid()) return st_error_set(ST_ERR_FORMAT, "%s: triangle %zu is degenerate", path, t);
      dup++;
    }
  }
  std::ostringstream os;
  std::string mtl_name;
  if (ext == ".obj" && m->uvs && o && o->texture_file) {
    std::string base(path);
    size_t slash = base.rfind('/');
    std::string file = slash == std::string::npos ? base : base.substr(slash + 1);
    mtl_name = file.substr(0, file.size() - 4) + ".mtl";
    // The stream writer knows nothing of materials, so the library line and
    // the material use go first; OBJ readers apply usemtl to later faces.
    os << "mtllib " << mtl_name << "\nusemtl st_material\n";
  }
  if (!OpenMesh::IO::write_mesh(mesh, os, ext, opt, 9))
    return st_error_set(ST_ERR_IO, "%s: OpenMesh could not write the mesh", path);
  std::string data = os.str();
  if (!mtl_name.empty()) {
    std::string dir(path);
    size_t slash = dir.rfind('/');
    std::string mtl_path = slash == std::string::npos ? mtl_name : dir.substr(0, slash + 1) + mtl_name;
    std::string mtl = "newmtl st_material\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd " +
                      std::string(o->texture_file) + "\n";
    rc = st_write_file_atomic(mtl_path.c_str(), mtl.data(), mtl.size());
    if (rc) return rc;
  }
  (void)dup;
  return st_write_file_atomic(path, data.data(), data.size());
}

}  // namespace

// OpenMesh chats on stdout ("[OBJWriter] : write file"); errors still go to
// omerr, and ours come back through st_error.
static void quiet_openmesh() {
  omout().disable();
  omlog().disable();
}

extern "C" int st_mesh_read(st_mesh *out, const char *path) {
  std::memset(out, 0, sizeof *out);
  quiet_openmesh();
  try {
    return read_impl(out, path);
  } catch (const std::bad_alloc &) {
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_FORMAT, "%s: %s", path, e.what());
  }
}

extern "C" int st_mesh_write(const st_mesh *m, const char *path, const st_mesh_write_options *opts) {
  quiet_openmesh();
  try {
    return write_impl(m, path, opts);
  } catch (const std::bad_alloc &) {
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_IO, "%s: %s", path, e.what());
  }
}

extern "C" void st_mesh_free(st_mesh *m) {
  if (!m) return;
  std::free(m->positions);
  std::free(m->triangles);
  std::free(m->colors);
  std::free(m->normals);
  std::free(m->uvs);
  std::memset(m, 0, sizeof *m);
}

extern "C" int st_mesh_validate(const st_mesh *m, const char *what) {
  if (!m->positions || m->num_vertices == 0) return st_error_set(ST_ERR_FORMAT, "%s: mesh has no vertices", what);
  if (!m->triangles || m->num_triangles == 0) return st_error_set(ST_ERR_FORMAT, "%s: mesh has no triangles", what);
  if (m->num_vertices > UINT32_MAX) return st_error_set(ST_ERR_RANGE, "%s: too many vertices", what);
  for (size_t i = 0; i < 3 * m->num_vertices; i++)
    if (!std::isfinite(m->positions[i]))
      return st_error_set(ST_ERR_NUMERIC, "%s: vertex %zu has a non-finite coordinate", what, i / 3);
  for (size_t t = 0; t < m->num_triangles; t++)
    for (int k = 0; k < 3; k++)
      if (m->triangles[3 * t + k] >= m->num_vertices)
        return st_error_set(ST_ERR_FORMAT, "%s: triangle %zu references vertex %u of %zu", what, t,
                            m->triangles[3 * t + k], m->num_vertices);
  return ST_OK;
}
