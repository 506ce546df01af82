/* Iso-surface extraction from a scalar field sampled on a regular grid
 * (naive surface nets: one vertex per cell that the surface crosses, at the
 * mean of the edge crossings; one quad, split into two triangles, per grid
 * edge that the surface crosses).  The result is watertight wherever the
 * surface does not touch the grid boundary, and every interior edge is shared
 * by exactly two triangles.  Used on the object density of the trained field
 * (mesh export) and on analytic fields (tests). */
#ifndef ST_SURFACE_H
#define ST_SURFACE_H

#include <stddef.h>
#include <stdint.h>

#include "mesh/st_meshio.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Samples: values[(z * ny + y) * nx + x] at the point lo + (x, y, z) * step.
 * The surface is values == iso; "inside" is values > iso (density). */
int st_surface_nets(const float *values, int64_t nx, int64_t ny, int64_t nz, const double lo[3], double step,
                    float iso, st_mesh *out);
/* Output: positions and triangles (counter-clockwise seen from outside, the
 * low-value side); colours, normals and UVs NULL.  Free with st_mesh_free. */

/* Removes connected components with fewer than min_triangles triangles, or,
 * when keep_largest > 0, all but the keep_largest largest components.
 * Per-vertex attributes (colours, normals, UVs) follow their vertices. */
int st_mesh_remove_small_components(st_mesh *m, size_t min_triangles, size_t keep_largest);

#ifdef __cplusplus
}
#endif
#endif
