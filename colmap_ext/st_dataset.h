/* Training rays from a COLMAP workspace: the model's images (every camera
 * model, several cameras, mixed image sizes), their linear pixels in a
 * compact store, and rays in the normalised frame (colmap_ext/st_bounds.h).
 *
 * Frames: a ray is o + t d with o, d in the normalised frame
 * x_norm = scale * R (x_colmap - center) (st_bounds.h), so distances t are
 * scale * COLMAP distances.
 * Pixels are sampled at their centres, COLMAP's convention (u + 0.5, v + 0.5),
 * and distortion is applied through st_camera_unproject_batch, so a ray is
 * exactly the back-projection of its pixel.
 *
 * Test views (names listed in the test list) are loaded only when asked for
 * (eval) and are never returned by the training sampler. */
#ifndef ST_DATASET_H
#define ST_DATASET_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_rng.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  const char *workspace_path;       /* W (required unless image_path and input_path are given) */
  const char *image_path;           /* NULL: W/images */
  const char *linear_image_path;    /* NULL: none; else linear images with the same stems */
  const char *input_path;           /* NULL: W/sparse/0 */
  const char *test_image_list_path; /* NULL: no test views */
  int image_encoding;               /* st_encoding; AUTO: 8-bit files sRGB, 16-bit/float linear */
  int load_train;                   /* load the training images' pixels (train) */
  int load_test;                    /* load the test images' pixels too (eval) */
  /* Training pixels whose half RGB would exceed max_pixel_bytes (0: 4 GiB)
   * go to a disk-backed tile cache (colmap_ext/st_pixel_cache.h) in
   * pixel_cache_dir, removed when the dataset is freed; with
   * keep_pixel_cache the file DIR/seathru_pixels.tiles is kept and reused
   * by a later load of the same dataset.  No directory: such a dataset is
   * an error (ST_ERR_ARG).  Test views always stay in memory. */
  uint64_t max_pixel_bytes;
  const char *pixel_cache_dir;
  int keep_pixel_cache;
  /* Rays drawn inside each tile a disk-backed batch picks (0: 16). */
  int rays_per_tile;
} st_dataset_config;

/* Default max_pixel_bytes: 4 GiB of half RGB, about 715 Mpx. */
#define ST_DATASET_MAX_PIXEL_BYTES ((uint64_t)4 << 30)

void st_dataset_config_default(st_dataset_config *c);

/* The normalisation is st_scene_norm (colmap_ext/st_bounds.h):
 * x_norm = scale * R * (x - center); directions d_norm = R d. */
typedef st_scene_norm st_dataset_norm;

typedef struct st_dataset st_dataset;

/* Reads the model, the test list and the images; checks that every image's
 * size matches its camera's and that poses are finite.  Errors name the file. */
int st_dataset_load(st_dataset **out, const st_dataset_config *cfg);
void st_dataset_free(st_dataset *d);

const st_model *st_dataset_model(const st_dataset *d);
const st_dataset_norm *st_dataset_get_norm(const st_dataset *d);
/* Replaces the normalisation (a resumed or rendered model uses its own). */
void st_dataset_set_norm(st_dataset *d, const st_dataset_norm *n);
/* Takes the poses (and the 3D points' positions) of `m`, a model with the
 * same images in the same order (a refined copy of st_dataset_model):
 * pose refinement between training rounds.  Rays are built per batch from
 * the model, so nothing else is regenerated; the normalisation, near/far
 * and the signature (which names the INPUT model a checkpoint belongs to)
 * stay.  ST_ERR_ARG, naming the image, on a mismatch or a non-finite pose
 * (the dataset is then unchanged). */
int st_dataset_set_poses(st_dataset *d, const st_model *m);
/* Encoding the pixels were decoded from (SRGB or LINEAR, never AUTO). */
int st_dataset_encoding(const st_dataset *d);
size_t st_dataset_num_train(const st_dataset *d);
size_t st_dataset_num_test(const st_dataset *d);
/* Index into the model's images of training view i / test view i. */
size_t st_dataset_train_image(const st_dataset *d, size_t i);
size_t st_dataset_test_image(const st_dataset *d, size_t i);
/* 1 if model image index is a test view. */
int st_dataset_is_test(const st_dataset *d, size_t image_index);
/* Total number of training pixels. */
uint64_t st_dataset_num_train_pixels(const st_dataset *d);
/* Per model image near/far (normalised units); far may be INFINITY. */
void st_dataset_near_far(const st_dataset *d, size_t image_index, float *near, float *far);
/* Typical viewing distance (normalised units): median over the images of the
 * geometric mean of their SfM near/far depths; 1 without points. */
double st_dataset_scene_depth(const st_dataset *d);
/* 64-bit signature of what training depends on (image names and sizes,
 * cameras, poses, which are test views, encoding): a resumed run must match. */
uint64_t st_dataset_signature(const st_dataset *d);
/* Bytes per stored pixel (<= 8). */
size_t st_dataset_bytes_per_pixel(const st_dataset *d);
/* Path of the disk-backed tile cache holding the training pixels, or NULL
 * when they are in memory; *reused (may be NULL) says whether a kept file
 * was reused rather than built. */
const char *st_dataset_pixel_cache(const st_dataset *d, int *reused);

/* Linear RGB of one loaded image, [3][w*h] planes in *out (malloc'ed);
 * ST_ERR_STATE if its pixels were not loaded. */
int st_dataset_image_pixels(const st_dataset *d, size_t image_index, float **out, int *w, int *h);

/* A batch of rays, SoA, owned buffers grown as needed. */
typedef struct {
  size_t n, cap;
  float *ox, *oy, *oz, *dx, *dy, *dz, *near, *far;
  float *rgb;        /* [3][cap] target linear colour (channel c of ray i at rgb[c*cap + i]) */
  float *cam_z;      /* z of the unit camera-frame direction (z-depth = t * cam_z) */
  uint32_t *image;   /* model image index */
  uint32_t *pixel;   /* y * width + x */
} st_ray_batch;

void st_ray_batch_init(st_ray_batch *b);
void st_ray_batch_free(st_ray_batch *b);
int st_ray_batch_reserve(st_ray_batch *b, size_t n);
/* Rays [from, b->n) permuted uniformly at random (deterministic in rng). */
int st_ray_batch_shuffle(st_ray_batch *b, st_rng *rng, size_t from);

/* n rays uniform over all training pixels (each pixel equally likely),
 * deterministic in rng. Fills targets.  Pixels in memory: n independent
 * draws.  Pixels on disk: ceil(n / rays_per_tile) tiles, each chosen with
 * probability proportional to its valid pixels, and rays uniform inside
 * them, so each ray is still uniform over all pixels while a batch reads
 * a few hundred tiles (rays of one tile are correlated, not biased).
 * Either way the rays come back in random order, so any prefix of the
 * batch is a uniform subset of it. */
int st_dataset_sample_batch(const st_dataset *d, st_rng *rng, size_t n, st_ray_batch *out);

/* SfM depth rays, put before the batch's rays: those move to [n, n + out->n)
 * (the cap must hold both; out->n grows by n) and rays [0, n) become the
 * pixels holding n keypoints drawn uniformly
 * over the training views' observations of SfM points, with their colours,
 * and target_t[i] the point's distance along ray i (normalised units, from
 * its z-depth under the current pose; NaN if behind the camera). */
size_t st_dataset_num_sfm(const st_dataset *d);
int st_dataset_sample_sfm(const st_dataset *d, st_rng *rng, size_t n, st_ray_batch *out, float *target_t);

/* Rays of pixels [pix0, pix0 + n) (row-major) of a camera/pose under a
 * normalisation; no targets.  Rays whose distortion cannot be inverted get
 * a zero direction (render them as empty). */
int st_rays_for_view(const st_camera *cam, const st_image_rec *im, const st_dataset_norm *norm, uint64_t pix0,
                     size_t n, float near, float far, st_ray_batch *out);

/* Names one per line (blank lines and '#' comments ignored) -> malloc'ed
 * array of malloc'ed strings. */
int st_read_name_list(const char *path, char ***names, size_t *n);
void st_free_name_list(char **names, size_t n);

#ifdef __cplusplus
}
#endif
#endif
