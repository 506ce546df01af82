/* Bundle adjustment of camera poses through Ceres (C++), behind a C API.
 *
 * Poses are COLMAP's world-to-camera (qvec w,x,y,z; tvec), optimised in place
 * on SE(3): the quaternion through ceres::QuaternionManifold, the translation
 * in R^3.  Two kinds of residuals:
 *  - reprojection of a 3D point into a pose with any COLMAP camera model
 *    (st_camera_project), under a Cauchy loss;
 *  - caller-defined residuals of one pose with analytic Jacobians supplied by
 *    a C callback (the photometric residuals of the SeaThru render, whose
 *    Jacobians come from the field's own backward pass), under a Huber loss.
 * The gauge is fixed by holding chosen poses (and, optionally, the points)
 * constant. */
#ifndef ST_CERES_H
#define ST_CERES_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_camera.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_ba st_ba;

typedef struct {
  int max_iterations;        /* 50 */
  double function_tolerance; /* 1e-10 */
  double gradient_tolerance; /* 1e-12 */
  double parameter_tolerance;/* 1e-12 */
  int num_threads;           /* 0: all cores */
  int verbose;               /* Ceres' per-iteration log on stdout */
  double max_time_s;         /* 0: none; else Ceres stops after the iteration that passes it */
} st_ba_options;

typedef struct {
  double initial_cost, final_cost;
  int iterations;
  int usable;                /* Ceres' IsSolutionUsable() */
  char message[512];
} st_ba_summary;

void st_ba_options_default(st_ba_options *o);

/* qvec [4*num_poses] and tvec [3*num_poses] stay owned by the caller and are
 * updated in place by st_ba_solve. */
int st_ba_create(st_ba **out, size_t num_poses, double *qvec, double *tvec);
void st_ba_free(st_ba *ba);

/* r = project(cam, R X + t) - uv (pixels), Cauchy loss of scale loss_px
 * (<= 0: plain squares).  xyz [3] is optimised unless points are constant;
 * intrinsics are optimised when refine_intrinsics was set for that camera
 * pointer (st_ba_refine_intrinsics).  cam must outlive the solve. */
int st_ba_add_reprojection(st_ba *ba, size_t pose, st_camera *cam, double *xyz, const double uv[2], double loss_px);

/* Residuals of one pose: fills r[n] and, when J_q/J_t are not NULL, the
 * row-major Jacobians dr/dq [n x 4] (ambient quaternion) and dr/dt [n x 3].
 * Returns 0 on success (non-zero makes Ceres reject the step). */
typedef int (*st_ba_residual_fn)(void *user, const double q[4], const double t[3], double *r, double *J_q,
                                 double *J_t);
int st_ba_add_pose_residuals(st_ba *ba, size_t pose, int num_residuals, st_ba_residual_fn fn, void *user,
                             double huber_scale);

void st_ba_set_pose_constant(st_ba *ba, size_t pose);
/* Points of reprojection residuals held constant (default: optimised). */
void st_ba_set_points_constant(st_ba *ba, int constant);
/* Optimise the parameters of this camera (all of them) in the reprojection
 * residuals that use it. */
int st_ba_refine_intrinsics(st_ba *ba, st_camera *cam);

int st_ba_solve(st_ba *ba, const st_ba_options *opts, st_ba_summary *summary);

#ifdef __cplusplus
}
#endif
#endif
