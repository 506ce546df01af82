/* COLMAP dense workspace: array format round trips, and the real `colmap
 * stereo_fusion` fuses our depth maps of an analytic plane onto that plane. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_dense.h"
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "tests/st_test.h"

ST_TEST(array_round_trip) {
  const char *dir = st_test_tmpdir("array");
  char path[4200];
  snprintf(path, sizeof path, "%s/a.bin", dir);
  const int64_t W = 7, H = 5;
  float data[7 * 5 * 3];
  for (int i = 0; i < 7 * 5 * 3; i++) data[i] = (float)i * 0.25f - 3.0f;
  CHECK_OK(st_dense_write_array(path, W, H, 3, data));
  uint8_t *buf;
  size_t len;
  CHECK_OK(st_read_file(path, &buf, &len));
  CHECK(len == strlen("7&5&3&") + sizeof data);
  CHECK(memcmp(buf, "7&5&3&", 6) == 0);
  free(buf);
  float *back;
  int64_t w, h;
  int c;
  CHECK_OK(st_dense_read_array(path, &back, &w, &h, &c));
  CHECK(w == W && h == H && c == 3);
  CHECK(memcmp(back, data, sizeof data) == 0);
  free(back);
}

ST_TEST(array_rejects_bad_input) {
  float *d;
  int64_t w, h;
  int c;
  const char *bad[] = {"", "7&5&", "x&5&1&", "2&2&1&abc", "0&2&1&", "99999999999999&2&1&"};
  for (size_t i = 0; i < sizeof bad / sizeof *bad; i++) {
    int rc = st_dense_parse_array((const uint8_t *)bad[i], strlen(bad[i]), "bad.bin", &d, &w, &h, &c);
    CHECK_MSG(rc == ST_ERR_FORMAT, "case %zu accepted", i);
    CHECK(strstr(st_error_message(), "bad.bin") != NULL);
  }
  CHECK(st_dense_read_array("/nonexistent/x.bin", &d, &w, &h, &c) == ST_ERR_IO);
}

/* Cameras at z = 0 looking down +z at the plane z = Z with a small sideways
 * spread; depth of every pixel is Z - 0 and the normal faces the camera. */
enum { NCAM = 6, IW = 64, IH = 48 };
static const double Z = 5.0;

static void make_model(st_model *m) {
  memset(m, 0, sizeof *m);
  m->num_cameras = 1;
  m->cameras = calloc(1, sizeof(st_camera));
  m->cameras[0] = (st_camera){.camera_id = 1, .model_id = ST_CAM_PINHOLE, .width = IW, .height = IH,
                              .params = {60, 60, IW / 2.0, IH / 2.0}};
  m->num_images = NCAM;
  m->images = calloc(NCAM, sizeof(st_image_rec));
  for (int i = 0; i < NCAM; i++) {
    st_image_rec *im = &m->images[i];
    im->image_id = (uint32_t)i + 1;
    im->camera_id = 1;
    im->qvec[0] = 1;
    double cx = 0.3 * cos(i * 1.0472), cy = 0.3 * sin(i * 1.0472);
    im->tvec[0] = -cx;
    im->tvec[1] = -cy;
    im->tvec[2] = 0;
    im->name = malloc(32);
    snprintf(im->name, 32, "img_%d.ppm", i);
  }
  /* COLMAP's fusion picks the images to check against from shared sparse
   * points, so every image observes a grid of points on the plane. */
  enum { NP = 16 };
  m->num_points = NP;
  m->points = calloc(NP, sizeof(st_point3d));
  for (int i = 0; i < NCAM; i++) {
    m->images[i].num_points2D = NP;
    m->images[i].xy = calloc(2 * NP, sizeof(double));
    m->images[i].point3D_ids = calloc(NP, sizeof(uint64_t));
  }
  for (int k = 0; k < NP; k++) {
    st_point3d *pt = &m->points[k];
    pt->point3D_id = (uint64_t)k + 1;
    pt->xyz[0] = -0.8 + 0.5 * (k % 4);
    pt->xyz[1] = -0.6 + 0.4 * (k / 4);
    pt->xyz[2] = Z;
    pt->track_length = NCAM;
    pt->track = calloc(2 * NCAM, sizeof(uint32_t));
    for (int i = 0; i < NCAM; i++) {
      st_image_rec *im = &m->images[i];
      double xc = pt->xyz[0] + im->tvec[0], yc = pt->xyz[1] + im->tvec[1];
      im->xy[2 * k] = 60 * xc / Z + IW / 2.0;
      im->xy[2 * k + 1] = 60 * yc / Z + IH / 2.0;
      im->point3D_ids[k] = pt->point3D_id;
      pt->track[2 * i] = im->image_id;
      pt->track[2 * i + 1] = (uint32_t)k;
    }
  }
}

static void write_ppm(const char *path, int w, int h, int seed) {
  FILE *f = fopen(path, "wb");
  fprintf(f, "P6\n%d %d\n255\n", w, h);
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++) {
      unsigned char px[3] = {(unsigned char)(x * 4), (unsigned char)(y * 5), (unsigned char)(seed * 40)};
      fwrite(px, 1, 3, f);
    }
  fclose(f);
}

ST_TEST(colmap_stereo_fusion_reads_our_workspace) {
  const char *root = st_test_tmpdir("fusion");
  char dense[4200], ply[4300];
  snprintf(dense, sizeof dense, "%s/dense", root);
  snprintf(ply, sizeof ply, "%s/fused.ply", root);
  st_model m;
  make_model(&m);
  st_dense_writer *w;
  CHECK_OK(st_dense_begin(&w, dense, &m));
  if (st_test_failed_now()) return;
  float *depth = malloc(sizeof(float) * IW * IH);
  for (int i = 0; i < IW * IH; i++) depth[i] = (float)Z;
  for (int i = 0; i < NCAM; i++) {
    char ip[4400];
    CHECK_OK(st_dense_image_path(w, (size_t)i, ip, sizeof ip));
    write_ppm(ip, IW, IH, i);
    CHECK_OK(st_dense_add_maps(w, (size_t)i, depth, NULL));
  }
  CHECK(!st_path_exists(dense)); /* nothing under the final name before commit */
  CHECK_OK(st_dense_commit(w));
  free(depth);
  char p[4400];
  snprintf(p, sizeof p, "%s/stereo/depth_maps/img_0.ppm.geometric.bin", dense);
  CHECK(st_path_exists(p));
  /* Normals derived from the flat depth map face the camera: (0,0,-1). */
  snprintf(p, sizeof p, "%s/stereo/normal_maps/img_0.ppm.geometric.bin", dense);
  float *nrm;
  int64_t nw, nh;
  int nc;
  CHECK_OK(st_dense_read_array(p, &nrm, &nw, &nh, &nc));
  if (!st_test_failed_now()) {
    CHECK(nc == 3 && nw == IW && nh == IH);
    size_t mid = (size_t)(IH / 2 * IW + IW / 2);
    CHECK_NEAR(nrm[mid], 0, 1e-5);
    CHECK_NEAR(nrm[(size_t)IW * IH + mid], 0, 1e-5);
    CHECK_NEAR(nrm[2 * (size_t)IW * IH + mid], -1, 1e-5);
    free(nrm);
  }
  int rc = st_test_system("colmap stereo_fusion --workspace_path '%s' --input_type geometric --output_path '%s' "
                          "--StereoFusion.min_num_pixels 3 > '%s/fusion.log' 2>&1",
                          dense, ply, root);
  CHECK_MSG(rc == 0, "colmap stereo_fusion failed (rc %d), see %s/fusion.log", rc, root);
  /* Binary PLY: header, then x y z nx ny nz (float) r g b (uchar). */
  uint8_t *buf;
  size_t len;
  CHECK_OK(st_read_file(ply, &buf, &len));
  if (st_test_failed_now()) return;
  char *hdr_end = strstr((char *)buf, "end_header\n");
  CHECK(hdr_end != NULL);
  long nvert = 0;
  char *ev = strstr((char *)buf, "element vertex ");
  if (ev) nvert = strtol(ev + 15, NULL, 10);
  /* Fusion merges the pixels of all views that agree into one point. */
  CHECK_MSG(nvert > IW * IH / 4, "fusion produced only %ld points", nvert);
  const uint8_t *v = (const uint8_t *)hdr_end + strlen("end_header\n");
  size_t stride = 6 * sizeof(float) + 3;
  CHECK((size_t)(v - buf) + (size_t)nvert * stride <= len);
  double max_dz = 0;
  for (long i = 0; i < nvert && !st_test_failed_now(); i++) {
    float xyz[3];
    memcpy(xyz, v + (size_t)i * stride, sizeof xyz);
    max_dz = fmax(max_dz, fabs(xyz[2] - Z));
  }
  CHECK_MSG(max_dz < 1e-3, "fused points leave the plane by %g", max_dz);
  free(buf);
  st_model_free(&m);
}
