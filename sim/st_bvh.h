/* Bounding-volume hierarchy over triangles and a ray caster for it.
 *
 * Used by the simulator for the procedural reef and for meshes read through
 * mesh/st_meshio.h.  The tree is built once (binned by centroid, split at the
 * spatial median of the longest axis) and is read-only afterwards, so many
 * threads may cast rays into it at the same time. */
#ifndef ST_BVH_H
#define ST_BVH_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_bvh st_bvh;

typedef struct {
  double t;        /* ray parameter of the hit (range when dir is unit) */
  uint32_t tri;    /* triangle index into the input triangle array */
  float b1, b2;    /* barycentrics of vertices 1 and 2 (vertex 0 gets 1-b1-b2) */
} st_bvh_hit;

/* Builds a tree over num_tris triangles (3 vertex indices each, into
 * positions: 3 floats per vertex).  The arrays are copied. */
int st_bvh_build(st_bvh **out, const float *positions, size_t num_vertices, const uint32_t *tris, size_t num_tris);
void st_bvh_free(st_bvh *b);
/* Nearest hit with t in (tmin, tmax); returns 1 on a hit, 0 on a miss. */
int st_bvh_intersect(const st_bvh *b, const double org[3], const double dir[3], double tmin, double tmax,
                     st_bvh_hit *hit);
size_t st_bvh_num_nodes(const st_bvh *b);
/* Axis-aligned bounds of all vertices: lo[3], hi[3]. */
void st_bvh_bounds(const st_bvh *b, double lo[3], double hi[3]);

#ifdef __cplusplus
}
#endif
#endif
