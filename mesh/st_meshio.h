/* Triangle meshes as plain C arrays, read and written through OpenMesh.
 *
 * Reading accepts whatever OpenMesh reads (OBJ, PLY ascii/binary, OFF, STL);
 * polygons are fan-triangulated.  Writing picks the format from the file
 * extension (.obj .ply .off .stl) and is atomic (the whole file is produced in
 * memory, then renamed into place).  An OBJ written with UVs and a texture
 * name also gets a NAME.mtl beside it whose map_Kd references the texture;
 * the texture image itself is the caller's to write. */
#ifndef ST_MESHIO_H
#define ST_MESHIO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  size_t num_vertices, num_triangles;
  float *positions;    /* 3 * num_vertices */
  uint32_t *triangles; /* 3 * num_triangles, counter-clockwise seen from outside */
  float *colors;       /* 3 * num_vertices, linear-agnostic values in [0,1]; NULL if none */
  float *normals;      /* 3 * num_vertices, unit; NULL if none */
  float *uvs;          /* 2 * num_vertices, texture coordinates (u right, v up); NULL if none */
} st_mesh;

typedef struct {
  int binary;               /* PLY/STL: binary instead of ASCII */
  const char *texture_file; /* OBJ with uvs: image name written as map_Kd (relative to the OBJ); NULL for none */
} st_mesh_write_options;

/* Reads a mesh; *out is zeroed first and untouched parts stay NULL.  Fails
 * with ST_ERR_FORMAT for an empty mesh or one without triangles. */
int st_mesh_read(st_mesh *out, const char *path);
/* Writes m to path; opts may be NULL (ASCII, no texture). */
int st_mesh_write(const st_mesh *m, const char *path, const st_mesh_write_options *opts);
void st_mesh_free(st_mesh *m);
/* Checks index ranges and finiteness; message names `what`. */
int st_mesh_validate(const st_mesh *m, const char *what);

#ifdef __cplusplus
}
#endif
#endif
