/* Mesh operations that run through OpenMesh (C++), behind a C API. */
#ifndef ST_MESH_OPS_H
#define ST_MESH_OPS_H

#include <stddef.h>

#include "mesh/st_meshio.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Quadric-error decimation (Garland-Heckbert, OpenMesh's ModQuadric) down to
 * at most max_faces triangles, in place.  Vertex colours and UVs follow the
 * surviving vertices; normals, if present, are recomputed. */
int st_mesh_decimate(st_mesh *m, size_t max_faces);

/* Per-vertex unit normals as the area-weighted mean of the incident face
 * normals (allocates m->normals if NULL). */
int st_mesh_compute_normals(st_mesh *m);

/* Counts of edges with other than two incident faces (boundary or
 * non-manifold) and of non-manifold vertices, as OpenMesh sees them. */
int st_mesh_manifold_stats(const st_mesh *m, size_t *boundary_edges, size_t *nonmanifold_vertices);

#ifdef __cplusplus
}
#endif
#endif
