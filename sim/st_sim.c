#include "sim/st_sim.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "colmap_ext/st_image.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"
#include "core/st_rng.h"

#define DEG (3.14159265358979323846 / 180.0)

void st_sim_config_default(st_sim_config *c) {
  memset(c, 0, sizeof *c);
  c->num_images = 24;
  c->width = 400;
  c->height = 300;
  c->focal = 0;
  c->seed = 1;
  st_sim_medium_preset(c, "underwater");
  c->noise_sigma = 0;
  c->scene = ST_SCENE_REEF;
  c->camera_height = 1.4;
  c->pitch_deg = 25;
  c->spacing = 0.25;
  c->jitter = 1;
  c->single_camera = 1;
  c->num_threads = 0;
  c->num_points = 64;
}

static void set3(double d[3], double a, double b, double c) { d[0] = a, d[1] = b, d[2] = c; }

int st_sim_medium_preset(st_sim_config *c, const char *name) {
  if (!strcmp(name, "underwater")) {
    /* Coastal water: red attenuates fastest, backscatter is blue-green. */
    set3(c->beta_D, 0.40, 0.20, 0.12);
    set3(c->beta_B, 0.30, 0.16, 0.10);
    set3(c->B_inf, 0.05, 0.18, 0.30);
    c->medium = ST_MEDIUM_UNDERWATER;
  } else if (!strcmp(name, "fog")) {
    /* Fog/haze: one coefficient for all channels, beta^D = beta^B. */
    set3(c->beta_D, 0.25, 0.25, 0.25);
    set3(c->beta_B, 0.25, 0.25, 0.25);
    set3(c->B_inf, 0.6, 0.6, 0.6);
    c->medium = ST_MEDIUM_FOG;
  } else if (!strcmp(name, "air")) {
    set3(c->beta_D, 0, 0, 0);
    set3(c->beta_B, 0, 0, 0);
    set3(c->B_inf, 0, 0, 0);
    c->medium = ST_MEDIUM_AIR;
  } else {
    return st_error_set(ST_ERR_ARG, "--medium: unknown medium '%s' (use underwater, fog or air)", name);
  }
  return ST_OK;
}

const char *st_sim_medium_name(st_medium_kind k) {
  switch (k) {
  case ST_MEDIUM_UNDERWATER: return "underwater";
  case ST_MEDIUM_FOG: return "fog";
  case ST_MEDIUM_AIR: return "air";
  case ST_MEDIUM_CUSTOM: return "custom";
  }
  return "unknown";
}

int st_sim_config_validate(const st_sim_config *c) {
  if (c->num_images < 1 || c->num_images > 100000)
    return st_error_set(ST_ERR_ARG, "--num_images must be in [1, 100000], got %d", c->num_images);
  if (c->width < 8 || c->width > 16384 || c->height < 8 || c->height > 16384)
    return st_error_set(ST_ERR_ARG, "--width/--height must be in [8, 16384], got %dx%d", c->width, c->height);
  if (!isfinite(c->focal) || c->focal < 0 || (c->focal > 0 && c->focal < 1))
    return st_error_set(ST_ERR_ARG, "--focal must be >= 1 px (or 0 for the default), got %g", c->focal);
  for (int k = 0; k < 3; k++) {
    if (!(c->beta_D[k] >= 0 && c->beta_D[k] < 100))
      return st_error_set(ST_ERR_ARG, "--beta_D must be three values in [0, 100) 1/m, got %g", c->beta_D[k]);
    if (!(c->beta_B[k] >= 0 && c->beta_B[k] < 100))
      return st_error_set(ST_ERR_ARG, "--beta_B must be three values in [0, 100) 1/m, got %g", c->beta_B[k]);
    if (!(c->B_inf[k] >= 0 && c->B_inf[k] <= 1))
      return st_error_set(ST_ERR_ARG, "--B_inf must be three values in [0, 1], got %g", c->B_inf[k]);
  }
  if (!(c->noise_sigma >= 0 && c->noise_sigma <= 1))
    return st_error_set(ST_ERR_ARG, "--noise_sigma must be in [0, 1], got %g", c->noise_sigma);
  if (c->scene != ST_SCENE_REEF && c->scene != ST_SCENE_FLAT && c->scene != ST_SCENE_MESH)
    return st_error_set(ST_ERR_ARG, "--scene: unknown scene kind %d", (int)c->scene);
  if (c->scene == ST_SCENE_MESH && (!c->mesh_path || !*c->mesh_path))
    return st_error_set(ST_ERR_ARG, "--mesh_path is required for a mesh scene");
  if (!(c->camera_height > 0.05 && c->camera_height < 1000))
    return st_error_set(ST_ERR_ARG, "--camera_height must be in (0.05, 1000) m, got %g", c->camera_height);
  if (!(c->pitch_deg >= -60 && c->pitch_deg <= 85))
    return st_error_set(ST_ERR_ARG, "--pitch_deg must be in [-60, 85] degrees down, got %g", c->pitch_deg);
  if (!(c->spacing > 0 && c->spacing < 100))
    return st_error_set(ST_ERR_ARG, "--spacing must be in (0, 100) m, got %g", c->spacing);
  if (c->num_points < 0 || c->num_points > 100000)
    return st_error_set(ST_ERR_ARG, "num_points must be in [0, 100000], got %d", c->num_points);
  if (c->num_threads < 0 || c->num_threads > 1024)
    return st_error_set(ST_ERR_ARG, "--num_threads must be in [0, 1024], got %d", c->num_threads);
  return ST_OK;
}

int st_sim_scene_create(const st_sim_config *cfg, st_scene **out) {
  switch (cfg->scene) {
  case ST_SCENE_FLAT: return st_scene_create_flat(out, cfg->seed);
  case ST_SCENE_MESH: return st_scene_create_mesh(out, cfg->mesh_path, cfg->seed);
  case ST_SCENE_REEF:
  default: return st_scene_create_reef(out, cfg->seed, 0.0, (cfg->num_images - 1) * cfg->spacing);
  }
}

void st_sim_image_name(int i, char *dst, size_t cap) { snprintf(dst, cap, "img_%03d.png", i + 1); }

static double focal_of(const st_sim_config *c) { return c->focal > 0 ? c->focal : c->width * 2.0 / 3.0; }

int st_sim_rig(const st_sim_config *cfg, const st_scene *scene, int i, st_sim_camera *cam) {
  if (i < 0 || i >= cfg->num_images) return st_error_set(ST_ERR_RANGE, "rig: image %d of %d", i, cfg->num_images);
  double f = focal_of(cfg);
  cam->fx = cam->fy = f;
  cam->cx = cfg->width * 0.5;
  cam->cy = cfg->height * 0.5;
  double x0 = 0, y0 = 0, ground = 0;
  if (st_scene_kind_of(scene) == ST_SCENE_MESH) {
    /* Over a mesh: run the transect along +y through the middle of its
     * bounds, starting far enough back that the middle camera's optical
     * axis meets the ground near the centre. */
    double lo[3], hi[3], mz;
    st_scene_bounds(scene, lo, hi, &mz);
    ground = mz;
    x0 = 0.5 * (lo[0] + hi[0]);
    double L = (cfg->num_images - 1) * cfg->spacing;
    double tp = tan(fmax(cfg->pitch_deg, 5.0) * DEG);
    y0 = 0.5 * (lo[1] + hi[1]) - 0.5 * L - cfg->camera_height / tp;
  }
  double s = i * cfg->spacing;
  double sway = 0, heave = 0, yaw = 0, pitch = -cfg->pitch_deg * DEG, roll = 0;
  if (cfg->jitter) {
    /* A diver's path: slow sinusoidal sway and heading changes (periods of
     * a few metres, phase from the seed) plus small per-shot wobble.  The
     * lateral baseline helps triangulation of a forward-moving camera. */
    st_rng ph;
    st_rng_seed(&ph, cfg->seed, 0x7269);
    double p1 = 6.283185307179586 * st_rng_f64(&ph), p2 = 6.283185307179586 * st_rng_f64(&ph);
    st_rng r;
    st_rng_seed(&r, cfg->seed, 0x10000u + (uint64_t)i);
    sway = 0.30 * sin(s / 0.9 + p1) + 0.02 * (2 * st_rng_f64(&r) - 1);
    heave = 0.06 * sin(s / 1.3 + p2) + 0.02 * (2 * st_rng_f64(&r) - 1);
    yaw = (15.0 * sin(s / 0.6 + p2) + 2.0 * (2 * st_rng_f64(&r) - 1)) * DEG;
    pitch += (5.0 * sin(s / 0.45 + p1) + 1.5 * (2 * st_rng_f64(&r) - 1)) * DEG;
    roll = 3.0 * (2 * st_rng_f64(&r) - 1) * DEG;
  }
  double C[3] = {x0 + sway, y0 + s, ground + cfg->camera_height + heave};
  double fw[3] = {cos(pitch) * sin(yaw), cos(pitch) * cos(yaw), sin(pitch)};
  /* right = forward x up (world z up), down = forward x right: a right-handed
   * camera frame with x right, y down, z forward (COLMAP). */
  double rt[3] = {fw[1], -fw[0], 0};
  double l = sqrt(rt[0] * rt[0] + rt[1] * rt[1]);
  rt[0] /= l, rt[1] /= l;
  double dn[3] = {fw[1] * rt[2] - fw[2] * rt[1], fw[2] * rt[0] - fw[0] * rt[2], fw[0] * rt[1] - fw[1] * rt[0]};
  double cr = cos(roll), sr = sin(roll);
  for (int k = 0; k < 3; k++) {
    cam->R[k] = cr * rt[k] + sr * dn[k];
    cam->R[3 + k] = -sr * rt[k] + cr * dn[k];
    cam->R[6 + k] = fw[k];
  }
  for (int r = 0; r < 3; r++) cam->t[r] = -(cam->R[3 * r] * C[0] + cam->R[3 * r + 1] * C[1] + cam->R[3 * r + 2] * C[2]);
  memcpy(cam->C, C, sizeof C);
  return ST_OK;
}

int st_sim_render(const st_sim_config *cfg, const st_scene *scene, const st_sim_camera *cam, float *clean,
                  float *linear, float *depth, float *range) {
  const int W = cfg->width, H = cfg->height;
  const double fpm = 1.0 / cam->fx;
  double bD[3], bB[3], Binf[3];
  memcpy(bD, cfg->beta_D, sizeof bD);
  memcpy(bB, cfg->beta_B, sizeof bB);
  memcpy(Binf, cfg->B_inf, sizeof Binf);
  int nthr = cfg->num_threads > 0 ? cfg->num_threads : omp_get_max_threads();
#pragma omp parallel for schedule(dynamic, 2) num_threads(nthr)
  for (int v = 0; v < H; v++) {
    for (int u = 0; u < W; u++) {
      /* One ray through the pixel centre (COLMAP: top-left centre is 0.5). */
      double dc[3] = {(u + 0.5 - cam->cx) / cam->fx, (v + 0.5 - cam->cy) / cam->fy, 1.0};
      double n = sqrt(dc[0] * dc[0] + dc[1] * dc[1] + 1.0);
      double dw[3];
      for (int k = 0; k < 3; k++) dw[k] = (cam->R[k] * dc[0] + cam->R[3 + k] * dc[1] + cam->R[6 + k]) / n;
      double z = 0;
      float J[3] = {0, 0, 0};
      int hit = st_scene_trace(scene, cam->C, dw, fpm, &z, J);
      size_t pi = (size_t)v * W + u;
      if (depth) depth[pi] = hit ? (float)(z / n) : 0.0f;
      if (range) range[pi] = hit ? (float)z : 0.0f;
      for (int k = 0; k < 3; k++) {
        if (clean) clean[3 * pi + k] = J[k];
        if (linear) {
          /* eq. 7; open water is the z -> infinity limit, exactly B_inf. */
          double I = hit ? J[k] * exp(-bD[k] * z) + Binf[k] * (1.0 - exp(-bB[k] * z)) : Binf[k];
          linear[3 * pi + k] = (float)I;
        }
      }
    }
  }
  return ST_OK;
}

/* ---------- workspace ---------- */

static int write_medium_json(const st_sim_config *cfg, const char *path) {
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "variant", "eq7");
  st_jw_kv_string(&w, "preset", st_sim_medium_name(cfg->medium));
  st_jw_key(&w, "medium");
  st_jw_begin_object(&w);
  st_jw_kv_numbers(&w, "beta_D", cfg->beta_D, 3);
  st_jw_kv_numbers(&w, "beta_B", cfg->beta_B, 3);
  st_jw_kv_numbers(&w, "B_inf", cfg->B_inf, 3);
  st_jw_end_object(&w);
  st_jw_kv_string(&w, "units", "1/m");
  st_jw_kv_number(&w, "noise_sigma", cfg->noise_sigma);
  st_jw_kv_int(&w, "seed", (int64_t)cfg->seed);
  st_jw_kv_string(&w, "scene", cfg->scene == ST_SCENE_FLAT ? "flat" : cfg->scene == ST_SCENE_MESH ? "mesh" : "reef");
  st_jw_kv_string(&w, "note",
                  "seathru simulate: I = J exp(-beta_D z) + B_inf (1 - exp(-beta_B z)) per channel, z = range along "
                  "the ray in metres, one ray per pixel centre; coefficients in 1/m; gt depth is z-depth in metres, "
                  "0 where no surface (open water, I = B_inf)");
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

static int push_obs(st_image_rec *im, size_t *cap, double u, double v, uint64_t pid) {
  if (im->num_points2D == *cap) {
    size_t nc = *cap ? *cap * 2 : 64;
    double *xy = realloc(im->xy, nc * 2 * sizeof *xy);
    if (!xy) return st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
    im->xy = xy;
    uint64_t *ids = realloc(im->point3D_ids, nc * sizeof *ids);
    if (!ids) return st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
    im->point3D_ids = ids;
    *cap = nc;
  }
  im->xy[2 * im->num_points2D] = u;
  im->xy[2 * im->num_points2D + 1] = v;
  im->point3D_ids[im->num_points2D] = pid;
  im->num_points2D++;
  return ST_OK;
}

/* The true model: one PINHOLE camera, every image's pose, and surface
 * points sampled on a grid of each image with tracks in every image where
 * they are visible (depth test against that image's z-buffer). */
static int write_sparse_gt(const st_sim_config *cfg, const st_sim_camera *cams, const float *depths,
                           const float *cleans, const char *dir) {
  const int N = cfg->num_images, W = cfg->width, H = cfg->height;
  st_model m;
  memset(&m, 0, sizeof m);
  int rc = ST_OK;
  size_t *caps = calloc((size_t)N, sizeof *caps);
  m.cameras = calloc(1, sizeof *m.cameras);
  m.images = calloc((size_t)N, sizeof *m.images);
  if (!caps || !m.cameras || !m.images) {
    rc = st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
    goto done;
  }
  m.num_cameras = 1;
  m.cameras[0].camera_id = 1;
  m.cameras[0].model_id = ST_CAM_PINHOLE;
  m.cameras[0].width = (uint64_t)W;
  m.cameras[0].height = (uint64_t)H;
  m.cameras[0].params[0] = cams[0].fx;
  m.cameras[0].params[1] = cams[0].fy;
  m.cameras[0].params[2] = cams[0].cx;
  m.cameras[0].params[3] = cams[0].cy;
  m.num_images = (size_t)N;
  for (int i = 0; i < N; i++) {
    st_image_rec *im = &m.images[i];
    im->image_id = (uint32_t)(i + 1);
    im->camera_id = 1;
    st_rotmat_to_quat(cams[i].R, im->qvec);
    if (im->qvec[0] < 0)
      for (int k = 0; k < 4; k++) im->qvec[k] = -im->qvec[k];
    memcpy(im->tvec, cams[i].t, sizeof im->tvec);
    char name[32];
    st_sim_image_name(i, name, sizeof name);
    im->name = strdup(name);
    if (!im->name) {
      rc = st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
      goto done;
    }
  }
  size_t pcap = 0;
  int g = (int)ceil(sqrt((double)cfg->num_points * W / H));
  int gy = g > 0 ? (cfg->num_points + g - 1) / g : 0;
  for (int i = 0; i < N && cfg->num_points > 0; i++) {
    for (int a = 0; a < gy; a++)
      for (int b = 0; b < g; b++) {
        int u = (int)((b + 0.5) * W / g), v = (int)((a + 0.5) * H / gy);
        float zd = depths[(size_t)i * W * H + (size_t)v * W + u];
        if (!(zd > 0)) continue;
        const st_sim_camera *c = &cams[i];
        double xc[3] = {(u + 0.5 - c->cx) / c->fx * zd, (v + 0.5 - c->cy) / c->fy * zd, zd}, X[3];
        for (int k = 0; k < 3; k++) X[k] = c->R[k] * xc[0] + c->R[3 + k] * xc[1] + c->R[6 + k] * xc[2] + c->C[k];
        /* Visibility in every image: project, compare with its z-buffer. */
        double obs_uv[2 * 64];
        int obs_img[64], nobs = 0;
        for (int j = 0; j < N && nobs < 64; j++) {
          const st_sim_camera *cj = &cams[j];
          double y[3];
          for (int r = 0; r < 3; r++) y[r] = cj->R[3 * r] * X[0] + cj->R[3 * r + 1] * X[1] + cj->R[3 * r + 2] * X[2] + cj->t[r];
          if (y[2] <= 1e-6) continue;
          double pu = cj->fx * y[0] / y[2] + cj->cx, pv = cj->fy * y[1] / y[2] + cj->cy;
          if (!(pu >= 1 && pu < W - 1 && pv >= 1 && pv < H - 1)) continue;
          float dj = depths[(size_t)j * W * H + (size_t)(int)pv * W + (int)pu];
          if (!(dj > 0) || fabs(dj - y[2]) > 0.01 * y[2] + 0.005) continue;
          obs_uv[2 * nobs] = pu, obs_uv[2 * nobs + 1] = pv;
          obs_img[nobs++] = j;
        }
        if (nobs < 2) continue;
        if (m.num_points == pcap) {
          size_t nc = pcap ? pcap * 2 : 256;
          st_point3d *np = realloc(m.points, nc * sizeof *np);
          if (!np) {
            rc = st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
            goto done;
          }
          m.points = np;
          pcap = nc;
        }
        st_point3d *p = &m.points[m.num_points];
        memset(p, 0, sizeof *p);
        p->point3D_id = m.num_points + 1;
        memcpy(p->xyz, X, sizeof X);
        const float *J = &cleans[((size_t)i * W * H + (size_t)v * W + u) * 3];
        for (int k = 0; k < 3; k++) p->rgb[k] = st_linear_to_srgb8(J[k]);
        p->error = 0;
        p->track = malloc((size_t)nobs * 2 * sizeof *p->track);
        m.num_points++;
        if (!p->track) {
          rc = st_error_set(ST_ERR_NOMEM, "sparse_gt: out of memory");
          goto done;
        }
        p->track_length = (uint64_t)nobs;
        for (int o = 0; o < nobs; o++) {
          st_image_rec *im = &m.images[obs_img[o]];
          p->track[2 * o] = im->image_id;
          p->track[2 * o + 1] = (uint32_t)im->num_points2D;
          if ((rc = push_obs(im, &caps[obs_img[o]], obs_uv[2 * o], obs_uv[2 * o + 1], p->point3D_id))) goto done;
        }
      }
  }
  rc = st_model_write(&m, dir, ST_MODEL_TXT);
done:
  st_model_free(&m);
  free(caps);
  return rc;
}

static int write_test_list(const st_sim_config *cfg, const char *path) {
  /* Every 8th view as in the official SeaThru-NeRF / LLFF hold-out, but
   * starting mid-block (index % 8 == min(4, (N-1)/2)), not at index 0: the
   * views form a forward transect, and its first view sees a foreground no
   * training view covers, so holding it out measures extrapolation. */
  size_t cap = (size_t)cfg->num_images * 16 + 1, len = 0;
  char *buf = malloc(cap);
  if (!buf) return st_error_set(ST_ERR_NOMEM, "out of memory");
  int first = (cfg->num_images - 1) / 2 < 4 ? (cfg->num_images - 1) / 2 : 4;
  for (int i = first; i < cfg->num_images; i += 8) {
    char name[32];
    st_sim_image_name(i, name, sizeof name);
    len += (size_t)snprintf(buf + len, cap - len, "%s\n", name);
  }
  int rc = st_write_file_atomic(path, buf, len);
  free(buf);
  return rc;
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int st_sim_run(const st_sim_config *cfg, const char *out_dir) {
  int rc = st_sim_config_validate(cfg);
  if (rc) return rc;
  if (!out_dir || !*out_dir) return st_error_set(ST_ERR_ARG, "--output_path is required");
  const int N = cfg->num_images, W = cfg->width, H = cfg->height;
  const size_t npx = (size_t)W * H;
  if ((size_t)N * npx > ((size_t)1 << 34))
    return st_error_set(ST_ERR_RANGE, "%d images of %dx%d is too large for one run", N, W, H);
  double t0 = now_s();
  st_scene *scene = NULL;
  if ((rc = st_sim_scene_create(cfg, &scene))) return rc;
  if (cfg->verbose)
    fprintf(stderr, "simulate: scene %s, %zu triangles (%.2f s)\n",
            cfg->scene == ST_SCENE_FLAT ? "flat" : cfg->scene == ST_SCENE_MESH ? cfg->mesh_path : "reef",
            st_scene_num_triangles(scene), now_s() - t0);
  char tmp[3072], path[4096], sub[4096];
  if (strlen(out_dir) > 2900) return st_error_set(ST_ERR_ARG, "--output_path is too long");
  st_sim_camera *cams = calloc((size_t)N, sizeof *cams);
  float *depths = malloc((size_t)N * npx * sizeof *depths);
  float *cleans = malloc((size_t)N * npx * 3 * sizeof *cleans);
  st_image lin = {0}, clean = {0}, dimg = {0};
  if (!cams || !depths || !cleans) {
    rc = st_error_set(ST_ERR_NOMEM, "simulate: out of memory for %d images of %dx%d", N, W, H);
    goto out_noadir;
  }
  if ((rc = st_adir_open(out_dir, tmp, sizeof tmp))) goto out_noadir;
  const char *subs[] = {"images", "linear", "gt", "sparse_gt/0"};
  for (size_t k = 0; k < sizeof subs / sizeof *subs && !rc; k++) {
    snprintf(sub, sizeof sub, "%s/%s", tmp, subs[k]);
    rc = st_mkdirs(sub);
  }
  if (rc) goto out;
  if ((rc = st_image_alloc(&lin, W, H, 3)) || (rc = st_image_alloc(&clean, W, H, 3)) ||
      (rc = st_image_alloc(&dimg, W, H, 1)))
    goto out;
  for (int i = 0; i < N; i++) {
    if ((rc = st_sim_rig(cfg, scene, i, &cams[i]))) goto out;
    float *dep = depths + (size_t)i * npx, *cl = cleans + (size_t)i * npx * 3;
    if ((rc = st_sim_render(cfg, scene, &cams[i], cl, lin.pixels, dep, NULL))) goto out;
    if (cfg->noise_sigma > 0) {
      /* One stream per (image, row): identical noise whatever the thread
       * count. */
      for (int v = 0; v < H; v++) {
        st_rng r;
        st_rng_seed(&r, cfg->seed ^ 0x6e6f697365ULL, ((uint64_t)i << 24) | (uint64_t)v);
        for (size_t k = 0; k < (size_t)W * 3; k++)
          lin.pixels[(size_t)v * W * 3 + k] += (float)(cfg->noise_sigma * st_rng_normal(&r));
      }
    }
    memcpy(clean.pixels, cl, npx * 3 * sizeof(float));
    memcpy(dimg.pixels, dep, npx * sizeof(float));
    char name[32], stem[32];
    st_sim_image_name(i, name, sizeof name);
    st_path_stem(stem, sizeof stem, name);
    snprintf(path, sizeof path, "%s/images/%s", tmp, name);
    if ((rc = st_image_write_png8(path, &lin))) goto out;
    snprintf(path, sizeof path, "%s/linear/%s", tmp, name);
    if ((rc = st_image_write_png16(path, &lin))) goto out;
    snprintf(path, sizeof path, "%s/gt/%s.clean.exr", tmp, stem);
    if ((rc = st_image_write_exr(path, &clean, 0))) goto out;
    snprintf(path, sizeof path, "%s/gt/%s.depth.exr", tmp, stem);
    if ((rc = st_image_write_exr(path, &dimg, 0))) goto out;
    if (cfg->verbose && (i + 1 == N || (i + 1) % 4 == 0))
      fprintf(stderr, "simulate: rendered %d/%d images (%.2f s)\n", i + 1, N, now_s() - t0);
  }
  snprintf(path, sizeof path, "%s/gt/medium.json", tmp);
  if ((rc = write_medium_json(cfg, path))) goto out;
  snprintf(path, sizeof path, "%s/sparse_gt/0", tmp);
  if ((rc = write_sparse_gt(cfg, cams, depths, cleans, path))) goto out;
  snprintf(path, sizeof path, "%s/test_images.txt", tmp);
  if ((rc = write_test_list(cfg, path))) goto out;
  if (cfg->run_colmap) {
    if (cfg->verbose) fprintf(stderr, "simulate: running COLMAP (%.2f s)\n", now_s() - t0);
    double ff = cams[0].fx / (W > H ? W : H);
    double kp[4] = {cams[0].fx, cams[0].fy, cams[0].cx, cams[0].cy};
    if ((rc = st_sim_run_colmap(tmp, cfg->colmap_bin, cfg->single_camera, ff, cfg->colmap_known_intrinsics ? kp : NULL,
                                cfg->num_threads, cfg->verbose)))
      goto out;
  }
  rc = st_adir_commit(tmp, out_dir);
  if (rc == ST_OK && cfg->verbose) fprintf(stderr, "simulate: wrote %s (%.2f s)\n", out_dir, now_s() - t0);
out:
  if (rc) st_adir_abort(tmp);
out_noadir:
  st_image_free(&lin);
  st_image_free(&clean);
  st_image_free(&dimg);
  free(cams);
  free(depths);
  free(cleans);
  st_scene_free(scene);
  return rc;
}
