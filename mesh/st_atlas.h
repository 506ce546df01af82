/* UV texture atlases for meshes: every triangle gets its own chart (two
 * triangles share one square cell of the atlas, split along the diagonal,
 * with a gutter of texels so bilinear lookups never bleed into a neighbour),
 * and a baker fills the atlas from a colour function of the surface point.
 * The mesh exporter bakes the clean (water-free) renders of the training views
 * into it. */
#ifndef ST_ATLAS_H
#define ST_ATLAS_H

#include <stddef.h>

#include "mesh/st_meshio.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Splits vertices so every triangle owns its three corners and assigns UVs
 * (u right, v up, OBJ convention) in a texture of texture_size^2 texels.
 * Per-vertex colours and normals are carried to the split vertices.  Fails
 * if the triangles cannot get at least 3x3 texels each at this size. */
int st_atlas_unwrap(st_mesh *m, int texture_size);

/* Colour at a surface point p (world), with the interpolated unit normal n;
 * returns 0 and writes rgb, or non-zero when no colour is known (the texel is
 * then filled from its chart's other texels). */
typedef int (*st_atlas_color_fn)(void *user, const float p[3], const float n[3], float rgb[3]);

/* Bakes texture_size^2 RGB texels (interleaved, row 0 at the top, i.e. v = 1)
 * for a mesh unwrapped by st_atlas_unwrap.  texels must hold 3*size^2 floats. */
int st_atlas_bake(const st_mesh *m, int texture_size, st_atlas_color_fn fn, void *user, float *texels);

#ifdef __cplusplus
}
#endif
#endif
