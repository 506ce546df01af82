/* Camera pose refinement against a frozen SeaThru field (issue 6).
 *
 * Photometric residuals of one image: for a fixed set of pixels (sampled
 * once), rays from the pose -- COLMAP world-to-camera q (w,x,y,z), t:
 *   C = -R^T t,  d = R^T d_cam  (d_cam the unit unprojection of the pixel),
 * then into the field's normalised frame o = s Rn (C - c), d_n = Rn d --
 * are marched through the occupancy grid, the field and the medium network
 * are evaluated and eq. 22 is rendered; the residual of pixel i, channel c is
 *   r = w_ic (rgb_c - target_c),  w_ic = sqrt(weight) [/ (target_c + eps)]
 * (the optional RawNeRF weighting uses the TARGET under the stop-gradient,
 * a constant per pixel, so the Jacobian is exact and r^2 is the training
 * loss at convergence, where rgb ~ target).
 *
 * Jacobian: sample i of a ray sits at x_i = o + t_i d with t_i held fixed
 * (the marcher's interval midpoints), so
 *   dr/do = sum_i dr/dx_i,   dr/dd = sum_i t_i dr/dx_i + dr/d(dir inputs)
 * where the direction inputs are the medium network's and, when the colour
 * is view dependent, the colour MLP's.  dr_c/dx_i comes from the renderer's
 * backward with d_rgb = w e_c for all rays at once (rays are independent),
 * then the field's input gradient (st_field_grad.h): three backward passes
 * give the whole Jacobian.  Chain to the pose:
 *   dr/dC = s Rn^T dr/do,  dr/d(R^T d_cam) = Rn^T dr/dd,
 *   dr/dt = -R dr/dC,
 *   dr/dq^_k = -t^T (dR/dq^_k) dr/dC + d_cam^T (dR/dq^_k) dr/dd_colmap,
 * with q^ = q/|q| (R is built from the normalised quaternion, as COLMAP
 * does) and dq^/dq = (I - q^ q^^T)/|q|, so the ambient 4-vector Jacobian is
 * right in every direction, not only tangent ones.
 *
 * The intervals are re-marched at every evaluation by default (a pose step
 * can move a ray into other occupied cells); with freeze_samples the march of
 * the first evaluation is kept, which makes the residual a smooth function of
 * the pose (used by the numeric-differentiation test). */
#ifndef ST_POSE_H
#define ST_POSE_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_ceres.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_model.h"
#include "field/st_field.h"
#include "field/st_sampler.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  double weight;        /* residuals scaled by sqrt(weight); 1 */
  int rawnerf;          /* 1: divide by (target + eps) as the RawNeRF loss; 0: plain */
  float rawnerf_eps;    /* 1e-3 */
  int freeze_samples;   /* 0: re-march each evaluation; 1: keep the first march */
  float t_min;          /* early ray termination at object transmittance t_min (1e-4), 0: off */
  st_march_config march;/* jitter forced off */
} st_pose_options;
void st_pose_options_default(st_pose_options *o);

typedef struct st_pose_problem st_pose_problem;

/* npix pixels at uv[2*npix] (COLMAP pixel coordinates, centre of the
 * top-left pixel (0.5, 0.5)) with linear targets target[3][npix]
 * (channel-major).  Pixels whose direction cannot be unprojected are
 * dropped (st_pose_problem_num_pixels says how many remain; their residuals
 * are not produced).  The field, grid, norm and camera must outlive the
 * problem; near/far in normalised units (far may be INFINITY). */
int st_pose_problem_create(st_pose_problem **out, const st_field *f, const st_occupancy *occ,
                           const st_scene_norm *norm, const st_camera *cam, size_t npix, const double *uv,
                           const float *target, float near, float far, const st_pose_options *opt);
void st_pose_problem_free(st_pose_problem *p);
size_t st_pose_problem_num_pixels(const st_pose_problem *p);
/* Residuals r[3 * num_pixels] (pixel-major: r[3i + c]) and, when not NULL,
 * row-major J_q [3 num_pixels x 4] and J_t [3 num_pixels x 3]. */
int st_pose_residuals(st_pose_problem *p, const double q[4], const double t[3], double *r, double *J_q, double *J_t);
/* Forgets a frozen march (the next evaluation marches again). */
void st_pose_problem_unfreeze(st_pose_problem *p);
/* Samples of the last evaluation (cost statistics). */
size_t st_pose_problem_num_samples(const st_pose_problem *p);

/* Registers the problem's residuals with a bundle adjustment, in blocks of
 * pixels_per_block pixels (1: the Huber loss acts per pixel), all for pose
 * `pose`.  One render serves all blocks of an evaluation (cached by the
 * exact pose; thread-safe).  The problem must outlive the solve. */
int st_pose_add_to_ba(st_pose_problem *p, st_ba *ba, size_t pose, int pixels_per_block, double huber_scale);

/* ---- refinement of a whole model ---- */
typedef struct {
  int pixels_per_image;       /* 2048 */
  int max_iterations;         /* 50 Ceres iterations per round */
  int rounds;                 /* 2: pixel re-draw is NOT done; rounds restart Ceres from the refined poses */
  int refine_intrinsics;      /* 0 */
  double photometric_weight;  /* 1 */
  double reprojection_weight; /* 1; 0 drops the reprojection residuals */
  double huber;               /* 0.05, in units of the photometric residual */
  double cauchy_px;           /* 1 px */
  double min_gain;            /* 0.01: skip (keep the input poses) when the first round lowers the whole
                                 robust cost by less than this fraction of its value at the input poses
                                 with the points re-fitted (docs/poses.md, "Skip rule") */
  int rawnerf;                /* 1 */
  int num_threads;            /* 0: all */
  double max_time_s;          /* 0: none; else the Ceres solves of one call stop once the call has taken it
                                 (checked between iterations, so one iteration may overrun) */
  uint64_t seed;              /* pixel draw */
  int verbose;
  st_march_config march;
} st_pose_refine_options;
void st_pose_refine_options_default(st_pose_refine_options *o);

typedef struct {
  uint32_t image_id;
  char name[256];
  int photometric;                        /* 1 if the image had pixels (training view) */
  int fixed;                              /* gauge: held constant */
  size_t pixels;
  double photo_before, photo_after;       /* RMS of the unweighted linear residual over the pixels */
  double reproj_rmse_before, reproj_rmse_after; /* px over the image's observations */
  size_t observations;
  double rot_change_deg, center_change;   /* COLMAP units */
} st_pose_image_report;

typedef struct {
  size_t num_images;
  st_pose_image_report *images;
  int skipped;                 /* 1: no gain above min_gain, input poses kept */
  char message[512];
  double photo_cost_before, photo_cost_after; /* sum of squared photometric residuals (as weighted) */
  double gain;                 /* relative reduction of the whole cost in round 1 (min_gain's measure) */
  int rounds_run;
  int iterations;
  double seconds;
} st_pose_report;
void st_pose_report_free(st_pose_report *r);
int st_pose_report_write_json(const st_pose_report *r, const char *path);
int st_pose_report_write_csv(const st_pose_report *r, const char *path);

/* Refines the poses of `model` (same images, in the same order, as the
 * dataset's model; the dataset supplies the training pixels, near/far and
 * the field's normalisation) in place.  Photometric residuals for every
 * training view, reprojection residuals of all points3D (points optimised
 * with them).  Gauge: the first image's pose is held; the frozen field fixes
 * the rest (scale included); with photometric_weight 0 the points are held
 * too, which fixes the scale.  Intrinsics are refined in the reprojection
 * residuals only when asked (the photometric rays use the model's
 * intrinsics at the start).  On skip the model is left unchanged. */
int st_pose_refine_model(const st_field *f, const st_occupancy *occ, const st_dataset *ds, st_model *model,
                         const st_pose_refine_options *o, st_pose_report *rep);

/* Rotation angle (degrees) between two world-to-camera quaternions. */
double st_pose_rotation_deg(const double qa[4], const double qb[4]);

#ifdef __cplusplus
}
#endif
#endif
