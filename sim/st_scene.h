/* Scenes the simulator renders: the procedural reef, the flat textured plane
 * and user meshes, behind one ray-casting call.
 *
 * World frame: metres, z up, the seabed near z = 0 (meshes: as given).  The
 * clean radiance J of a hit is albedo times a fixed Lambertian sky light, so
 * it does not depend on the viewpoint (what a NeRF's object colour assumes).
 * Textures are procedural in world space and band-limited by the pixel
 * footprint the caller passes, so one ray per pixel does not alias. */
#ifndef ST_SCENE_H
#define ST_SCENE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_scene st_scene;

typedef enum { ST_SCENE_REEF = 0, ST_SCENE_FLAT = 1, ST_SCENE_MESH = 2 } st_scene_kind;

/* Reef: a rolling sand seabed with rocks and coral heads scattered along a
 * transect on the y axis from y0 to y1 (the seabed extends beyond it, then
 * stops: rays past its edge see open water). */
int st_scene_create_reef(st_scene **out, uint64_t seed, double y0, double y1);
/* Flat: the infinite plane z = 0 with a sand-and-pebble texture. */
int st_scene_create_flat(st_scene **out, uint64_t seed);
/* Mesh from OBJ/PLY/OFF/STL (mesh/st_meshio.h); vertex colours are used as
 * albedo when present, else a procedural rock texture. */
int st_scene_create_mesh(st_scene **out, const char *path, uint64_t seed);
void st_scene_free(st_scene *s);

st_scene_kind st_scene_kind_of(const st_scene *s);
/* Bounds of the geometry (flat: a nominal 0-height box) and the median
 * vertex height, which places the camera rig over a mesh. */
void st_scene_bounds(const st_scene *s, double lo[3], double hi[3], double *median_z);
size_t st_scene_num_triangles(const st_scene *s);

/* Casts the ray org + t dir (dir unit) for t > 0.  On a hit returns 1 and
 * sets *range = t and rgb = clean linear radiance; returns 0 for open water.
 * footprint_per_m: pixel footprint in metres per metre of range (1/focal). */
int st_scene_trace(const st_scene *s, const double org[3], const double dir[3], double footprint_per_m,
                   double *range, float rgb[3]);

#ifdef __cplusplus
}
#endif
#endif
