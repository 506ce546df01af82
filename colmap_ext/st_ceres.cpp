// Ceres adapter for colmap_ext/st_ceres.h.  The only C++ of pose refinement:
// the residual maths stays in C (camera models, the field's backward).
#include "colmap_ext/st_ceres.h"

#include <ceres/ceres.h>
#include <ceres/manifold.h>
#include <ceres/dynamic_numeric_diff_cost_function.h>
#include <ceres/rotation.h>

#include <cmath>
#include <cstring>
#include <memory>
#include <set>
#include <string>
#include <thread>
#include <vector>

extern "C" {
#include "core/st_error.h"
}

struct st_ba {
  size_t num_poses;
  double *q, *t;
  ceres::Problem problem;
  std::set<size_t> constant_poses;
  std::set<double *> points;
  std::set<st_camera *> refine_cams;
  std::set<st_camera *> used_cams;
  bool points_constant = false;
  std::vector<bool> pose_used;
  st_ba(size_t n, double *qv, double *tv) : num_poses(n), q(qv), t(tv), pose_used(n, false) {}
};

namespace {

// Reprojection residual with central differences on the C projection: the
// camera models (with their distortion) live in C, and their derivatives are
// smooth and well conditioned, so numeric differentiation in double is
// accurate to ~1e-8 px here.  The photometric residuals use analytic
// Jacobians (PoseResidual below).
struct Reprojection {
  const st_camera *cam_template;
  double uv[2];
  bool with_intrinsics;
  bool operator()(const double *q, const double *t, const double *X, const double *intr, double *r) const {
    double xc[3];
    ceres::UnitQuaternionRotatePoint(q, X, xc);
    for (int k = 0; k < 3; k++) xc[k] += t[k];
    st_camera cam = *cam_template;
    if (with_intrinsics) {
      int np = st_camera_model_num_params(cam.model_id);
      for (int k = 0; k < np; k++) cam.params[k] = intr[k];
    }
    double p[2];
    if (st_camera_project(&cam, xc, p) != 0) {
      // Behind the camera: a large but finite residual keeps the solver sane.
      r[0] = r[1] = 1e6;
      return true;
    }
    r[0] = p[0] - uv[0];
    r[1] = p[1] - uv[1];
    return true;
  }
};

struct ReprojectionNoIntr {
  Reprojection base;
  bool operator()(const double *q, const double *t, const double *X, double *r) const {
    return base(q, t, X, nullptr, r);
  }
};

struct ReprojectionDyn {
  Reprojection base;
  bool operator()(double const *const *p, double *r) const { return base(p[0], p[1], p[2], p[3], r); }
};

class PoseResidual final : public ceres::CostFunction {
 public:
  PoseResidual(int n, st_ba_residual_fn fn, void *user) : fn_(fn), user_(user) {
    set_num_residuals(n);
    mutable_parameter_block_sizes()->push_back(4);
    mutable_parameter_block_sizes()->push_back(3);
  }
  bool Evaluate(double const *const *params, double *residuals, double **jacobians) const override {
    double *jq = jacobians ? jacobians[0] : nullptr;
    double *jt = jacobians ? jacobians[1] : nullptr;
    // Ceres may ask for one block only; the callback fills both or none.
    std::vector<double> tmp_q, tmp_t;
    if (jacobians && (!jq || !jt)) {
      if (!jq) tmp_q.resize((size_t)num_residuals() * 4), jq = tmp_q.data();
      if (!jt) tmp_t.resize((size_t)num_residuals() * 3), jt = tmp_t.data();
    }
    return fn_(user_, params[0], params[1], residuals, jq, jt) == 0;
  }

 private:
  st_ba_residual_fn fn_;
  void *user_;
};

}  // namespace

extern "C" {

void st_ba_options_default(st_ba_options *o) {
  o->max_iterations = 50;
  o->function_tolerance = 1e-10;
  o->gradient_tolerance = 1e-12;
  o->parameter_tolerance = 1e-12;
  o->num_threads = 0;
  o->verbose = 0;
  o->max_time_s = 0;
}

int st_ba_create(st_ba **out, size_t num_poses, double *qvec, double *tvec) {
  *out = nullptr;
  for (size_t i = 0; i < num_poses; i++) {
    double n = 0;
    for (int k = 0; k < 4; k++) {
      if (!std::isfinite(qvec[4 * i + k])) return st_error_set(ST_ERR_RANGE, "bundle adjustment: pose %zu has a non-finite quaternion", i);
      n += qvec[4 * i + k] * qvec[4 * i + k];
    }
    for (int k = 0; k < 3; k++)
      if (!std::isfinite(tvec[3 * i + k])) return st_error_set(ST_ERR_RANGE, "bundle adjustment: pose %zu has a non-finite translation", i);
    if (std::fabs(n - 1.0) > 1e-6) return st_error_set(ST_ERR_RANGE, "bundle adjustment: pose %zu quaternion is not unit (|q|^2 = %g)", i, n);
  }
  try {
    *out = new st_ba(num_poses, qvec, tvec);
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_NOMEM, "bundle adjustment: %s", e.what());
  }
  return ST_OK;
}

void st_ba_free(st_ba *ba) { delete ba; }

static void use_pose(st_ba *ba, size_t pose) {
  if (ba->pose_used[pose]) return;
  ba->pose_used[pose] = true;
  ba->problem.AddParameterBlock(ba->q + 4 * pose, 4, new ceres::QuaternionManifold());
  ba->problem.AddParameterBlock(ba->t + 3 * pose, 3);
}

int st_ba_add_reprojection(st_ba *ba, size_t pose, st_camera *cam, double *xyz, const double uv[2], double loss_px) {
  if (pose >= ba->num_poses) return st_error_set(ST_ERR_ARG, "bundle adjustment: pose %zu out of range", pose);
  int np = st_camera_model_num_params(cam->model_id);
  if (np < 0) return st_error_set(ST_ERR_ARG, "bundle adjustment: unknown camera model %d", cam->model_id);
  use_pose(ba, pose);
  ceres::LossFunction *loss = loss_px > 0 ? new ceres::CauchyLoss(loss_px) : nullptr;
  Reprojection r{cam, {uv[0], uv[1]}, false};
  ba->points.insert(xyz);
  ba->used_cams.insert(cam);
  if (ba->refine_cams.count(cam)) {
    r.with_intrinsics = true;
    // The parameter count depends on the camera model: a dynamic cost function.
    auto *dyn = new ceres::DynamicNumericDiffCostFunction<ReprojectionDyn, ceres::CENTRAL>(new ReprojectionDyn{r});
    dyn->AddParameterBlock(4);
    dyn->AddParameterBlock(3);
    dyn->AddParameterBlock(3);
    dyn->AddParameterBlock(np);
    dyn->SetNumResiduals(2);
    ba->problem.AddResidualBlock(dyn, loss, std::vector<double *>{ba->q + 4 * pose, ba->t + 3 * pose, xyz, cam->params});
  } else {
    auto *cf = new ceres::NumericDiffCostFunction<ReprojectionNoIntr, ceres::CENTRAL, 2, 4, 3, 3>(
        new ReprojectionNoIntr{r});
    ba->problem.AddResidualBlock(cf, loss, ba->q + 4 * pose, ba->t + 3 * pose, xyz);
  }
  return ST_OK;
}

int st_ba_add_pose_residuals(st_ba *ba, size_t pose, int num_residuals, st_ba_residual_fn fn, void *user,
                             double huber_scale) {
  if (pose >= ba->num_poses) return st_error_set(ST_ERR_ARG, "bundle adjustment: pose %zu out of range", pose);
  if (num_residuals <= 0) return st_error_set(ST_ERR_ARG, "bundle adjustment: no residuals");
  use_pose(ba, pose);
  ceres::LossFunction *loss = huber_scale > 0 ? new ceres::HuberLoss(huber_scale) : nullptr;
  ba->problem.AddResidualBlock(new PoseResidual(num_residuals, fn, user), loss, ba->q + 4 * pose, ba->t + 3 * pose);
  return ST_OK;
}

void st_ba_set_pose_constant(st_ba *ba, size_t pose) {
  if (pose < ba->num_poses) ba->constant_poses.insert(pose);
}

void st_ba_set_points_constant(st_ba *ba, int constant) { ba->points_constant = constant != 0; }

int st_ba_refine_intrinsics(st_ba *ba, st_camera *cam) {
  if (ba->used_cams.count(cam))
    return st_error_set(ST_ERR_STATE, "bundle adjustment: call st_ba_refine_intrinsics before adding residuals of that camera");
  ba->refine_cams.insert(cam);
  return ST_OK;
}

int st_ba_solve(st_ba *ba, const st_ba_options *opts, st_ba_summary *summary) {
  std::memset(summary, 0, sizeof *summary);
  try {
    for (size_t p : ba->constant_poses)
      if (ba->pose_used[p]) {
        ba->problem.SetParameterBlockConstant(ba->q + 4 * p);
        ba->problem.SetParameterBlockConstant(ba->t + 3 * p);
      }
    if (ba->points_constant)
      for (double *x : ba->points) ba->problem.SetParameterBlockConstant(x);
    ceres::Solver::Options o;
    o.max_num_iterations = opts->max_iterations;
    if (opts->max_time_s > 0) o.max_solver_time_in_seconds = opts->max_time_s;
    o.function_tolerance = opts->function_tolerance;
    o.gradient_tolerance = opts->gradient_tolerance;
    o.parameter_tolerance = opts->parameter_tolerance;
    o.num_threads = opts->num_threads > 0 ? opts->num_threads : (int)std::max(1u, std::thread::hardware_concurrency());
    o.minimizer_progress_to_stdout = opts->verbose != 0;
    o.logging_type = opts->verbose ? ceres::PER_MINIMIZER_ITERATION : ceres::SILENT;
    // Pose-only and small problems: dense Schur is exact and fast; large
    // point sets go through the sparse Schur complement.
    o.linear_solver_type = ba->points.empty() || ba->points_constant ? ceres::DENSE_QR : ceres::SPARSE_SCHUR;
    ceres::Solver::Summary s;
    ceres::Solve(o, &ba->problem, &s);
    summary->initial_cost = s.initial_cost;
    summary->final_cost = s.final_cost;
    summary->iterations = (int)s.iterations.size();
    summary->usable = s.IsSolutionUsable();
    std::snprintf(summary->message, sizeof summary->message, "%s", s.BriefReport().c_str());
    if (!s.IsSolutionUsable())
      return st_error_set(ST_ERR_NUMERIC, "bundle adjustment failed: %s", s.message.c_str());
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_EXTERNAL, "bundle adjustment: %s", e.what());
  }
  return ST_OK;
}

}  // extern "C"
