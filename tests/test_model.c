/* COLMAP sparse model I/O: pose helpers, BIN/TXT round trips, byte-for-byte
 * agreement with the real `colmap model_converter`, and rejection of corrupt
 * input with messages that name the file and record. */
#define _GNU_SOURCE
#include "colmap_ext/st_model.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_rng.h"
#include "tests/st_test.h"

#include <inttypes.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <dirent.h>
#include <unistd.h>

/* ------------------------------------------------------------ helpers */

static uint64_t g_rng = 0x9e3779b97f4a7c15ull;
static double urand(void) { /* xorshift64*: deterministic, local to this test */
  g_rng ^= g_rng >> 12, g_rng ^= g_rng << 25, g_rng ^= g_rng >> 27;
  return (double)((g_rng * 2685821657736338717ull) >> 11) * 0x1.0p-53;
}
static double grand(void) { return sqrt(-2 * log(urand() + 1e-300)) * cos(6.283185307179586 * urand()); }

static void rand_quat(double q[4]) {
  double n;
  do {
    for (int k = 0; k < 4; k++) q[k] = grand();
    n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  } while (n < 1e-3);
  for (int k = 0; k < 4; k++) q[k] /= n;
}

static const int k_np[11] = {3, 4, 4, 5, 8, 8, 12, 5, 4, 5, 12};

/* A consistent model: one camera per COLMAP model id, images with 2D points,
 * points3D whose tracks are exactly the observations. */
static void make_model(st_model *m, size_t nimg, size_t npts2d, size_t npts) {
  memset(m, 0, sizeof *m);
  m->num_cameras = 11;
  m->cameras = calloc(11, sizeof *m->cameras);
  for (int c = 0; c < 11; c++) {
    st_camera *cam = &m->cameras[c];
    cam->camera_id = (uint32_t)(c * 3 + 2); /* not 1..N: exercises id lookups */
    cam->model_id = c;
    cam->width = 640 + (uint64_t)c;
    cam->height = 480;
    for (int k = 0; k < k_np[c]; k++) cam->params[k] = k < 2 ? 500 + 100 * urand() : (k < 4 ? 320 * urand() : 0.01 * grand());
  }
  m->num_points = npts;
  m->points = calloc(npts ? npts : 1, sizeof *m->points);
  for (size_t p = 0; p < npts; p++) {
    st_point3d *pt = &m->points[p];
    pt->point3D_id = 1000 + 7 * p;
    for (int k = 0; k < 3; k++) pt->xyz[k] = 10 * grand();
    for (int k = 0; k < 3; k++) pt->rgb[k] = (uint8_t)(urand() * 256);
    pt->error = urand();
  }
  m->num_images = nimg;
  m->images = calloc(nimg, sizeof *m->images);
  for (size_t i = 0; i < nimg; i++) {
    st_image_rec *im = &m->images[i];
    im->image_id = (uint32_t)(i * 2 + 1);
    rand_quat(im->qvec);
    for (int k = 0; k < 3; k++) im->tvec[k] = grand();
    im->camera_id = m->cameras[i % 11].camera_id;
    char nm[64];
    snprintf(nm, sizeof nm, "dir/img_%03zu.png", i);
    im->name = strdup(nm);
    im->num_points2D = npts2d;
    im->xy = malloc(2 * npts2d * sizeof *im->xy);
    im->point3D_ids = malloc(npts2d * sizeof *im->point3D_ids);
    for (size_t j = 0; j < npts2d; j++) {
      im->xy[2 * j] = 640 * urand(), im->xy[2 * j + 1] = 480 * urand();
      im->point3D_ids[j] = ST_INVALID_POINT3D_ID;
      if (npts && urand() < 0.7) {
        size_t p = (size_t)(urand() * (double)npts);
        st_point3d *pt = &m->points[p];
        im->point3D_ids[j] = pt->point3D_id;
        pt->track = realloc(pt->track, 2 * (pt->track_length + 1) * sizeof *pt->track);
        pt->track[2 * pt->track_length] = im->image_id;
        pt->track[2 * pt->track_length + 1] = (uint32_t)j;
        pt->track_length++;
      }
    }
  }
}

/* Bitwise equality of two models, record by record in order. */
static int model_equal(const st_model *a, const st_model *b, int check_qvec) {
  if (a->num_cameras != b->num_cameras || a->num_images != b->num_images || a->num_points != b->num_points) return 0;
  for (size_t i = 0; i < a->num_cameras; i++) {
    const st_camera *x = &a->cameras[i], *y = &b->cameras[i];
    if (x->camera_id != y->camera_id || x->model_id != y->model_id || x->width != y->width || x->height != y->height ||
        memcmp(x->params, y->params, sizeof(double) * (size_t)k_np[x->model_id]))
      return 0;
  }
  for (size_t i = 0; i < a->num_images; i++) {
    const st_image_rec *x = &a->images[i], *y = &b->images[i];
    if (x->image_id != y->image_id || (check_qvec && memcmp(x->qvec, y->qvec, sizeof x->qvec)) ||
        memcmp(x->tvec, y->tvec, sizeof x->tvec) || x->camera_id != y->camera_id || strcmp(x->name, y->name) ||
        x->num_points2D != y->num_points2D)
      return 0;
    if (x->num_points2D && (memcmp(x->xy, y->xy, 16 * x->num_points2D) || memcmp(x->point3D_ids, y->point3D_ids, 8 * x->num_points2D)))
      return 0;
  }
  for (size_t i = 0; i < a->num_points; i++) {
    const st_point3d *x = &a->points[i], *y = &b->points[i];
    if (x->point3D_id != y->point3D_id || memcmp(x->xyz, y->xyz, 24) || memcmp(x->rgb, y->rgb, 3) ||
        memcmp(&x->error, &y->error, 8) || x->track_length != y->track_length ||
        (x->track_length && memcmp(x->track, y->track, 8 * x->track_length)))
      return 0;
  }
  return 1;
}

static char *slurp(const char *dir, const char *leaf, size_t *len) {
  char p[8192];
  snprintf(p, sizeof p, "%s/%s", dir, leaf);
  uint8_t *b = NULL;
  size_t n = 0;
  if (st_read_file(p, &b, &n)) return NULL;
  if (len) *len = n;
  return (char *)b;
}

static int files_identical(const char *d1, const char *d2, const char *leaf) {
  size_t n1 = 0, n2 = 0;
  char *a = slurp(d1, leaf, &n1), *b = slurp(d2, leaf, &n2);
  int eq = a && b && n1 == n2 && !memcmp(a, b, n1);
  free(a), free(b);
  return eq;
}

static int cmp_str(const void *a, const void *b) { return strcmp(*(char *const *)a, *(char *const *)b); }

/* Splits a COLMAP text file into its leading '#' header and its records
 * (lines_per_record lines each), sorts the records: two files are the same
 * model iff headers and sorted records are equal (COLMAP's order is hash order). */
typedef struct {
  char *header;
  char **rec;
  size_t n;
  char *buf;
} txtrecs;

static int split_records(const char *dir, const char *leaf, int per, txtrecs *r) {
  memset(r, 0, sizeof *r);
  size_t len;
  r->buf = slurp(dir, leaf, &len);
  if (!r->buf) return -1;
  char *p = r->buf;
  while (*p == '#') p = strchr(p, '\n') + 1;
  r->header = strndup(r->buf, (size_t)(p - r->buf));
  size_t cap = 16;
  r->rec = malloc(cap * sizeof *r->rec);
  while (*p) {
    char *e = p;
    for (int k = 0; k < per; k++) {
      char *nl = strchr(e, '\n');
      if (!nl) return -1;
      e = nl + 1;
    }
    if (r->n == cap) r->rec = realloc(r->rec, (cap *= 2) * sizeof *r->rec);
    r->rec[r->n++] = strndup(p, (size_t)(e - p));
    p = e;
  }
  qsort(r->rec, r->n, sizeof *r->rec, cmp_str);
  return 0;
}

static void free_records(txtrecs *r) {
  for (size_t i = 0; i < r->n; i++) free(r->rec[i]);
  free(r->rec), free(r->header), free(r->buf);
}

/* Same header and the same multiset of records. */
static void check_same_text_model(const char *d1, const char *d2) {
  static const char *leaf[3] = {"cameras.txt", "images.txt", "points3D.txt"};
  for (int f = 0; f < 3; f++) {
    txtrecs a, b;
    CHECK_MSG(split_records(d1, leaf[f], f == 1 ? 2 : 1, &a) == 0, "%s/%s unreadable", d1, leaf[f]);
    CHECK_MSG(split_records(d2, leaf[f], f == 1 ? 2 : 1, &b) == 0, "%s/%s unreadable", d2, leaf[f]);
    CHECK_MSG(a.header && b.header && !strcmp(a.header, b.header), "%s headers differ:\n%s---\n%s", leaf[f], a.header,
              b.header);
    CHECK_MSG(a.n == b.n, "%s: %zu vs %zu records", leaf[f], a.n, b.n);
    size_t diff = 0;
    for (size_t i = 0; i < a.n && i < b.n; i++)
      if (strcmp(a.rec[i], b.rec[i]) && diff++ < 3) CHECK_MSG(0, "%s record differs:\n%s---\n%s", leaf[f], a.rec[i], b.rec[i]);
    CHECK_MSG(diff == 0, "%s: %zu records differ", leaf[f], diff);
    free_records(&a), free_records(&b);
  }
}

/* Reorders b's records to a's id order (for whole-file byte comparison with
 * a COLMAP-written file, whose order is COLMAP's hash order). */
static void reorder_like(st_model *b, const st_model *a) {
  for (size_t i = 0; i < a->num_cameras && i < b->num_cameras; i++)
    for (size_t j = i; j < b->num_cameras; j++)
      if (b->cameras[j].camera_id == a->cameras[i].camera_id) {
        st_camera t = b->cameras[i]; b->cameras[i] = b->cameras[j]; b->cameras[j] = t;
        break;
      }
  for (size_t i = 0; i < a->num_images && i < b->num_images; i++)
    for (size_t j = i; j < b->num_images; j++)
      if (b->images[j].image_id == a->images[i].image_id) {
        st_image_rec t = b->images[i]; b->images[i] = b->images[j]; b->images[j] = t;
        break;
      }
  for (size_t i = 0; i < a->num_points && i < b->num_points; i++)
    for (size_t j = i; j < b->num_points; j++)
      if (b->points[j].point3D_id == a->points[i].point3D_id) {
        st_point3d t = b->points[i]; b->points[i] = b->points[j]; b->points[j] = t;
        break;
      }
}

static int dir_is_empty_or_only(const char *dir, int allow_n) {
  DIR *d = opendir(dir);
  if (!d) return 1;
  int n = 0;
  struct dirent *e;
  while ((e = readdir(d)))
    if (strcmp(e->d_name, ".") && strcmp(e->d_name, "..")) n++;
  closedir(d);
  return n <= allow_n;
}

static int run_colmap(const char *in, const char *out, const char *type) {
  return st_test_system("QT_QPA_PLATFORM=offscreen colmap model_converter --input_path '%s' --output_path '%s' "
                        "--output_type %s >'%s.log' 2>&1",
                        in, out, type, out);
}

static int run_seathru(const char *in, const char *out, const char *type, const char *extra, const char *log) {
  return st_test_system("'%s' model_converter --input_path '%s' --output_path '%s' --output_type %s %s >'%s' 2>&1",
                        st_test_cli(), in, out, type, extra, log);
}

/* -------------------------------------------------------- pose helpers */

ST_TEST(quat_known_rotations) {
  /* 90 degrees about z: x -> y. */
  double q[4] = {sqrt(0.5), 0, 0, sqrt(0.5)}, R[9];
  st_quat_to_rotmat(q, R);
  const double Rz[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};
  for (int k = 0; k < 9; k++) CHECK_NEAR(R[k], Rz[k], 1e-15);
  /* 180 degrees about x: (1,0,0,0) pure vector part. */
  double qx[4] = {0, 1, 0, 0};
  st_quat_to_rotmat(qx, R);
  const double Rx[9] = {1, 0, 0, 0, -1, 0, 0, 0, -1};
  for (int k = 0; k < 9; k++) CHECK_NEAR(R[k], Rx[k], 1e-15);
  double back[4];
  st_rotmat_to_quat(Rx, back);
  CHECK_NEAR(fabs(back[1]), 1, 1e-15);
  CHECK_NEAR(back[0], 0, 1e-15);
  /* A non-unit quaternion gives the same rotation as its normalised self. */
  double q2[4] = {2 * q[0], 0, 0, 2 * q[3]}, R2[9];
  st_quat_to_rotmat(q2, R2);
  for (int k = 0; k < 9; k++) CHECK_NEAR(R2[k], Rz[k], 1e-15);
  /* Centre: camera at C looking along +z, identity rotation: t = -C. */
  st_image_rec im = {0};
  im.qvec[0] = 1;
  im.tvec[0] = -1, im.tvec[1] = -2, im.tvec[2] = -3;
  double c[3], xc[3];
  st_image_center(&im, c);
  CHECK_NEAR(c[0], 1, 0); CHECK_NEAR(c[1], 2, 0); CHECK_NEAR(c[2], 3, 0);
  /* With the 90-degree z rotation and t = (1,0,0): world x-axis point (1,0,0)
   * goes to R*(1,0,0) + t = (0,1,0) + (1,0,0). */
  memcpy(im.qvec, q, sizeof q);
  im.tvec[0] = 1, im.tvec[1] = 0, im.tvec[2] = 0;
  const double xw[3] = {1, 0, 0};
  st_image_world_to_cam(&im, xw, xc);
  CHECK_NEAR(xc[0], 1, 1e-15); CHECK_NEAR(xc[1], 1, 1e-15); CHECK_NEAR(xc[2], 0, 1e-15);
  st_image_center(&im, c); /* C = -R^T t = -(0,-1,0)... R^T (1,0,0) = (0,-1,0) */
  CHECK_NEAR(c[0], 0, 1e-15); CHECK_NEAR(c[1], 1, 1e-15); CHECK_NEAR(c[2], 0, 1e-15);
}

ST_TEST(quat_round_trips) {
  double worst = 0, worst_orth = 0;
  for (int it = 0; it < 20000; it++) {
    double q[4], R[9], q2[4];
    rand_quat(q);
    if (it % 4 == 0) q[0] = 1e-9 * grand(); /* near 180 degrees: Shepperd's hard case */
    if (it % 4 == 1) q[0] = 0, q[1] = 0;
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int k = 0; k < 4; k++) q[k] /= n;
    st_quat_to_rotmat(q, R);
    for (int a = 0; a < 3; a++)
      for (int b = 0; b < 3; b++) {
        double d = R[3 * a] * R[3 * b] + R[3 * a + 1] * R[3 * b + 1] + R[3 * a + 2] * R[3 * b + 2] - (a == b);
        worst_orth = fmax(worst_orth, fabs(d));
      }
    st_rotmat_to_quat(R, q2);
    CHECK(q2[0] >= 0);
    double s = q[0] * q2[0] + q[1] * q2[1] + q[2] * q2[2] + q[3] * q2[3] < 0 ? -1 : 1;
    for (int k = 0; k < 4; k++) worst = fmax(worst, fabs(s * q[k] - q2[k]));
    /* world_to_cam(centre) is the origin */
    st_image_rec im = {0};
    memcpy(im.qvec, q, sizeof q);
    for (int k = 0; k < 3; k++) im.tvec[k] = 5 * grand();
    double c[3], o[3];
    st_image_center(&im, c);
    st_image_world_to_cam(&im, c, o);
    CHECK_NEAR(o[0], 0, 1e-13); CHECK_NEAR(o[1], 0, 1e-13); CHECK_NEAR(o[2], 0, 1e-13);
    /* cam_to_world inverts world_to_cam; the origin of the camera frame is C */
    double xw[3] = {grand(), grand(), grand()}, xcam[3], back[3], zero[3] = {0, 0, 0};
    st_image_world_to_cam(&im, xw, xcam);
    st_image_cam_to_world(&im, xcam, back);
    for (int k = 0; k < 3; k++) CHECK_NEAR(back[k], xw[k], 1e-13);
    st_image_cam_to_world(&im, zero, back);
    for (int k = 0; k < 3; k++) CHECK_NEAR(back[k], c[k], 1e-13);
  }
  CHECK_NEAR(worst, 0, 1e-15 * 4);
  CHECK_NEAR(worst_orth, 0, 4e-15);
}

ST_TEST(colmap_normalisation_bits) {
  /* Values measured with COLMAP 3.8's model_converter (TXT -> BIN): the text
   * quaternion "0.9 0.1 0.2 0.3" is stored as these exact doubles. */
  double q[4] = {0.9, 0.1, 0.2, 0.3}, n1[4], n2[4];
  st_quat_normalize_colmap(q, n1);
  st_quat_normalize_colmap(n1, n2);
  CHECK(n2[0] == 0.92338051687663869 && n2[1] == 0.10259783520851541);
  CHECK(n2[2] == 0.20519567041703082 && n2[3] == 0.30779350562554619);
  double z[4] = {0, 0, 0, 0};
  st_quat_normalize_colmap(z, n1);
  CHECK(n1[0] == 1 && n1[1] == 0 && n1[2] == 0 && n1[3] == 0);
}

/* ------------------------------------------------------ round trips */

ST_TEST(bin_txt_round_trip_and_copy) {
  st_model m, r, c;
  make_model(&m, 13, 40, 150);
  CHECK_OK(st_model_validate(&m, "generated"));
  const char *dir = st_test_tmpdir("rt");
  char bdir[4200], tdir[4200];
  snprintf(bdir, sizeof bdir, "%s/bin", dir);
  snprintf(tdir, sizeof tdir, "%s/txt", dir);
  CHECK_OK(st_model_write(&m, bdir, ST_MODEL_BIN));
  CHECK_OK(st_model_read(&r, bdir, ST_MODEL_AUTO));
  CHECK(model_equal(&m, &r, 1));
  st_model_free(&r);
  CHECK_OK(st_model_write(&m, tdir, ST_MODEL_TXT));
  CHECK_OK(st_model_read(&r, tdir, ST_MODEL_AUTO));
  CHECK_MSG(model_equal(&m, &r, 1), "TXT did not parse back to the same doubles");
  st_model_free(&r);
  CHECK_OK(st_model_copy(&c, &m));
  CHECK(model_equal(&m, &c, 1));
  CHECK(c.images[0].xy != m.images[0].xy && c.images[0].name != m.images[0].name);
  /* lookups */
  CHECK(st_model_find_camera(&c, 2) == &c.cameras[0]);
  CHECK(st_model_find_camera(&c, 32) == &c.cameras[10]);
  CHECK(st_model_find_camera(&c, 1) == NULL);
  CHECK(st_model_find_image(&c, 1) == &c.images[0]);
  CHECK(st_model_find_image(&c, 25) == &c.images[12]);
  CHECK(st_model_find_image(&c, 2) == NULL);
  CHECK(st_model_find_image_by_name(&c, "dir/img_005.png") == 5);
  CHECK(st_model_find_image_by_name(&c, "nope") == -1);
  /* validate catches a bad pose and a dangling camera */
  c.images[3].qvec[0] += 1e-3;
  CHECK(st_model_validate(&c, "edited") == ST_ERR_RANGE);
  c.images[3].qvec[0] -= 1e-3;
  c.images[3].camera_id = 999;
  CHECK(st_model_validate(&c, "edited") == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "camera_id 999") != NULL);
  st_model_free(&c);
  st_model_free(&m);
  CHECK(m.images == NULL && m.num_images == 0);
}

/* A TXT model written the way a user or another tool would (short decimals,
 * %.17g values, a slightly non-unit quaternion, an image without points),
 * with every camera model. */
static void write_input_txt(const char *dir, st_model *m) {
  st_mkdirs(dir);
  char p[8192];
  snprintf(p, sizeof p, "%s/cameras.txt", dir);
  FILE *f = fopen(p, "w");
  fprintf(f, "# hand-written\n");
  for (size_t i = 0; i < m->num_cameras; i++) {
    st_camera *c = &m->cameras[i];
    fprintf(f, "%u %s %" PRIu64 " %" PRIu64, c->camera_id, st_camera_model_name(c->model_id), c->width, c->height);
    for (int k = 0; k < k_np[c->model_id]; k++) fprintf(f, k == 0 ? " %.6f" : " %.17g", c->params[k]);
    fprintf(f, "\n");
  }
  fclose(f);
  snprintf(p, sizeof p, "%s/images.txt", dir);
  f = fopen(p, "w");
  for (size_t i = 0; i < m->num_images; i++) {
    st_image_rec *im = &m->images[i];
    double s = i == 2 ? 1.05 : 1; /* COLMAP normalises it */
    fprintf(f, "%u %.17g %.17g %.17g %.17g %.16g %.17g %.17g %u %s\n", im->image_id, s * im->qvec[0], s * im->qvec[1],
            s * im->qvec[2], s * im->qvec[3], im->tvec[0], im->tvec[1], im->tvec[2], im->camera_id, im->name);
    for (uint64_t j = 0; j < im->num_points2D; j++)
      fprintf(f, j ? " %.17g %.5f %lld" : "%.17g %.5f %lld", im->xy[2 * j], im->xy[2 * j + 1],
              im->point3D_ids[j] == ST_INVALID_POINT3D_ID ? -1LL : (long long)im->point3D_ids[j]);
    fprintf(f, "\n");
  }
  fclose(f);
  snprintf(p, sizeof p, "%s/points3D.txt", dir);
  f = fopen(p, "w");
  for (size_t i = 0; i < m->num_points; i++) {
    st_point3d *pt = &m->points[i];
    fprintf(f, "%" PRIu64 " %.17g %.17g %.8g %d %d %d %.17g", pt->point3D_id, pt->xyz[0], pt->xyz[1], pt->xyz[2],
            pt->rgb[0], pt->rgb[1], pt->rgb[2], pt->error);
    for (uint64_t t = 0; t < pt->track_length; t++) fprintf(f, " %u %u", pt->track[2 * t], pt->track[2 * t + 1]);
    fprintf(f, "\n");
  }
  fclose(f);
}

ST_TEST(against_colmap_binary) {
  if (st_test_system("command -v colmap >/dev/null 2>&1") != 0) {
    CHECK_MSG(0, "the `colmap` binary is not installed: cannot compare with COLMAP 3.8 (this test must not be skipped)");
    return;
  }
  const char *root = st_test_tmpdir("colmap");
  char in[4200], cb[4200], ct[4200], o[4200], log[4300];
  snprintf(in, sizeof in, "%s/in_txt", root);
  snprintf(cb, sizeof cb, "%s/colmap_bin", root);
  snprintf(ct, sizeof ct, "%s/colmap_txt", root);
  st_model gen;
  make_model(&gen, 300, 12, 500);
  gen.images[4].num_points2D = 0; /* an image with an empty POINTS2D line */
  for (size_t p = 0; p < gen.num_points; p++) { /* drop its observations from the tracks */
    st_point3d *pt = &gen.points[p];
    uint64_t w = 0;
    for (uint64_t t = 0; t < pt->track_length; t++)
      if (pt->track[2 * t] != gen.images[4].image_id) pt->track[2 * w] = pt->track[2 * t], pt->track[2 * w + 1] = pt->track[2 * t + 1], w++;
    pt->track_length = w;
  }
  write_input_txt(in, &gen);
  st_model_free(&gen);
  st_mkdirs(cb), st_mkdirs(ct);
  CHECK_MSG(run_colmap(in, cb, "BIN") == 0, "colmap TXT->BIN failed (see %s.log)", cb);
  CHECK_MSG(run_colmap(cb, ct, "TXT") == 0, "colmap BIN->TXT failed (see %s.log)", ct);

  /* 1. BIN -> BIN reproduces COLMAP's files byte for byte. */
  snprintf(o, sizeof o, "%s/ours_binbin", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(cb, o, "BIN", "", log) == 0);
  CHECK(files_identical(cb, o, "cameras.bin"));
  CHECK(files_identical(cb, o, "images.bin"));
  CHECK(files_identical(cb, o, "points3D.bin"));

  /* 2. BIN -> TXT with COLMAP's renormalisation: every record and the header
   *    lines equal colmap's BIN -> TXT. */
  snprintf(o, sizeof o, "%s/ours_bintxt_colmap", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(cb, o, "TXT", "--qvec_normalization colmap", log) == 0);
  check_same_text_model(ct, o);

  /* 3. TXT -> BIN from the hand-written text with COLMAP's normalisation: the
   *    same records as colmap's TXT -> BIN (whole files equal once reordered
   *    to COLMAP's hash order). */
  snprintf(o, sizeof o, "%s/ours_txtbin_colmap", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(in, o, "BIN", "--qvec_normalization colmap", log) == 0);
  st_model a, b;
  CHECK_OK(st_model_read(&a, cb, ST_MODEL_BIN));
  CHECK_OK(st_model_read(&b, o, ST_MODEL_BIN));
  reorder_like(&b, &a);
  char o2[4300];
  snprintf(o2, sizeof o2, "%s/reordered", root);
  CHECK_OK(st_model_write(&b, o2, ST_MODEL_BIN));
  CHECK(files_identical(cb, o2, "cameras.bin"));
  CHECK(files_identical(cb, o2, "images.bin"));
  CHECK(files_identical(cb, o2, "points3D.bin"));
  st_model_free(&b);

  /* 4. Default (exact) BIN -> TXT: parses back to exactly COLMAP's doubles,
   *    id by id, and colmap reads our text into the same binary. */
  snprintf(o, sizeof o, "%s/ours_bintxt_exact", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(cb, o, "TXT", "", log) == 0);
  CHECK_OK(st_model_read(&b, o, ST_MODEL_TXT));
  CHECK(model_equal(&a, &b, 1));
  st_model_free(&b);
  snprintf(o2, sizeof o2, "%s/colmap_from_ours", root);
  st_mkdirs(o2);
  CHECK(run_colmap(o, o2, "TXT") == 0);
  CHECK_OK(st_model_read(&b, o2, ST_MODEL_TXT));
  reorder_like(&b, &a);
  CHECK(model_equal(&a, &b, 0)); /* COLMAP renormalises q on its read and write */
  for (size_t i = 0; i < a.num_images; i++)
    for (int k = 0; k < 4; k++) CHECK_NEAR(a.images[i].qvec[k], b.images[i].qvec[k], 4e-16);
  st_model_free(&b);
  /* The cameras/points3D files carry no quaternions: identical to colmap's. */
  {
    txtrecs x, y;
    split_records(ct, "points3D.txt", 1, &x);
    split_records(o, "points3D.txt", 1, &y);
    CHECK(x.n == y.n && !strcmp(x.header, y.header));
    for (size_t i = 0; i < x.n && i < y.n; i++) CHECK(!strcmp(x.rec[i], y.rec[i]));
    free_records(&x), free_records(&y);
  }
  st_model_free(&a);

  /* 5. COLMAP's own BIN -> BIN renormalises every quaternion again, so it is
   *    not idempotent; colmap mode reproduces even that bit for bit, and
   *    exact mode leaves whatever COLMAP wrote untouched. */
  char cbb[4200];
  snprintf(cbb, sizeof cbb, "%s/colmap_binbin", root);
  st_mkdirs(cbb);
  CHECK(run_colmap(cb, cbb, "BIN") == 0);
  snprintf(o, sizeof o, "%s/ours_binbin_colmap", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(cb, o, "BIN", "--qvec_normalization colmap", log) == 0);
  st_model x, y;
  CHECK_OK(st_model_read(&x, cbb, ST_MODEL_BIN));
  CHECK_OK(st_model_read(&y, o, ST_MODEL_BIN));
  CHECK_OK(st_model_read(&a, cb, ST_MODEL_BIN));
  reorder_like(&y, &x);
  snprintf(o2, sizeof o2, "%s/reordered2", root);
  CHECK_OK(st_model_write(&y, o2, ST_MODEL_BIN));
  CHECK(files_identical(cbb, o2, "images.bin"));
  reorder_like(&a, &x);
  size_t changed = 0;
  for (size_t i = 0; i < a.num_images && i < x.num_images; i++) changed += memcmp(a.images[i].qvec, x.images[i].qvec, 32) != 0;
  printf("  colmap BIN->BIN changed %zu of %zu quaternions (exact mode: 0)\n", changed, a.num_images);
  snprintf(o, sizeof o, "%s/ours_binbin_of_colmap_binbin", root);
  snprintf(log, sizeof log, "%s.log", o);
  CHECK(run_seathru(cbb, o, "BIN", "", log) == 0);
  CHECK(files_identical(cbb, o, "images.bin"));
  st_model_free(&x), st_model_free(&y), st_model_free(&a);
}

/* ------------------------------------------------------- bad input */

static void write_bin_bufs(const st_model *m, uint8_t **buf, size_t *len) {
  for (int p = 0; p < 3; p++) {
    char *b = NULL;
    size_t n = 0;
    FILE *f = open_memstream(&b, &n);
    CHECK_OK(st_model_write_part(f, m, (st_model_part)p, ST_MODEL_BIN, 0));
    fclose(f);
    buf[p] = (uint8_t *)b, len[p] = n;
  }
}

static int parse_part(int p, const uint8_t *b, size_t n, st_model_format fmt, st_model *m) {
  if (p == 0) return st_model_parse_cameras(b, n, fmt, "X", &m->cameras, &m->num_cameras);
  if (p == 1) return st_model_parse_images(b, n, fmt, "X", 0, &m->images, &m->num_images);
  return st_model_parse_points3D(b, n, fmt, "X", &m->points, &m->num_points);
}

ST_TEST(bin_truncation_and_counts) {
  st_model m;
  make_model(&m, 5, 8, 10);
  uint8_t *buf[3];
  size_t len[3];
  write_bin_bufs(&m, buf, len);
  for (int p = 0; p < 3; p++) {
    st_model r = {0};
    CHECK_OK(parse_part(p, buf[p], len[p], ST_MODEL_BIN, &r));
    st_model_free(&r);
    for (size_t cut = 0; cut < len[p]; cut++) {
      st_model t = {0};
      int rc = parse_part(p, buf[p], cut, ST_MODEL_BIN, &t);
      CHECK_MSG(rc == ST_ERR_FORMAT, "part %d cut at %zu of %zu: rc %d", p, cut, len[p], rc);
      CHECK(t.cameras == NULL && t.images == NULL && t.points == NULL);
    }
    /* trailing garbage */
    uint8_t *big = malloc(len[p] + 1);
    memcpy(big, buf[p], len[p]);
    big[len[p]] = 7;
    st_model t = {0};
    CHECK(parse_part(p, big, len[p] + 1, ST_MODEL_BIN, &t) == ST_ERR_FORMAT);
    CHECK(strstr(st_error_message(), "garbage") != NULL);
    /* an absurd count is rejected before allocating */
    for (int k = 0; k < 8; k++) big[k] = 0xff;
    CHECK(parse_part(p, big, len[p], ST_MODEL_BIN, &t) == ST_ERR_FORMAT);
    CHECK_MSG(strstr(st_error_message(), "header says") != NULL, "%s", st_error_message());
    free(big);
  }
  /* a huge num_points2D in the first image: image 0 starts at 8, its name
   * "dir/img_000.png" (15 + NUL) ends at 8+68+16 */
  {
    uint8_t *b = malloc(len[1]);
    memcpy(b, buf[1], len[1]);
    size_t off = 8 + 4 + 56 + 4 + 16;
    for (int k = 0; k < 8; k++) b[off + k] = 0xee;
    st_model t = {0};
    CHECK(parse_part(1, b, len[1], ST_MODEL_BIN, &t) == ST_ERR_FORMAT);
    CHECK_MSG(strstr(st_error_message(), "num_points2D") && strstr(st_error_message(), "record 0"), "%s",
              st_error_message());
    /* NaN quaternion */
    memcpy(b, buf[1], len[1]);
    for (int k = 0; k < 8; k++) b[12 + k] = 0xff;
    CHECK(parse_part(1, b, len[1], ST_MODEL_BIN, &t) == ST_ERR_RANGE);
    CHECK(strstr(st_error_message(), "not finite") != NULL);
    /* quaternion of norm 2 */
    memcpy(b, buf[1], len[1]);
    double q[4];
    for (int k = 0; k < 4; k++) {
      q[k] = 2 * m.images[0].qvec[k];
      memcpy(b + 12 + 8 * k, &q[k], 8);
    }
    CHECK(parse_part(1, b, len[1], ST_MODEL_BIN, &t) == ST_ERR_RANGE);
    CHECK(strstr(st_error_message(), "norm") != NULL);
    /* norm 1.01: accepted and normalised like COLMAP */
    for (int k = 0; k < 4; k++) {
      q[k] = 1.01 * m.images[0].qvec[k];
      memcpy(b + 12 + 8 * k, &q[k], 8);
    }
    CHECK_OK(parse_part(1, b, len[1], ST_MODEL_BIN, &t));
    double n1[4] = {0};
    st_quat_normalize_colmap(q, n1);
    CHECK(t.images && !memcmp(t.images[0].qvec, n1, sizeof n1));
    st_model_free(&t);
    free(b);
  }
  /* unknown camera model id 11 in camera 0 */
  {
    uint8_t *b = malloc(len[0]);
    memcpy(b, buf[0], len[0]);
    b[12] = 11;
    st_model t = {0};
    CHECK(parse_part(0, b, len[0], ST_MODEL_BIN, &t) == ST_ERR_FORMAT);
    CHECK_MSG(strstr(st_error_message(), "unknown camera model id 11") != NULL, "%s", st_error_message());
    free(b);
  }
  for (int p = 0; p < 3; p++) free(buf[p]);
  st_model_free(&m);
}

static int txt_fails(int part, const char *text, const char *expect) {
  st_model t = {0};
  int rc = parse_part(part, (const uint8_t *)text, strlen(text), ST_MODEL_TXT, &t);
  st_model_free(&t);
  if (rc == ST_OK) return 0;
  if (expect && !strstr(st_error_message(), expect)) {
    fprintf(stderr, "  message '%s' lacks '%s'\n", st_error_message(), expect);
    return 0;
  }
  return 1;
}

ST_TEST(txt_bad_input) {
  CHECK(txt_fails(0, "1 PINHOLE 10 10 1 2 3\n", "takes 4 parameters, got 3"));
  CHECK(txt_fails(0, "1 PINHOL 10 10 1 2 3 4\n", "unknown camera model 'PINHOL'"));
  CHECK(txt_fails(0, "1 PINHOLE 10 10 1 2 x 4\n", "bad parameter 'x'"));
  CHECK(txt_fails(0, "1 PINHOLE 10 10 1 2 nan 4\n", "bad parameter 'nan'"));
  CHECK(txt_fails(0, "1 PINHOLE 10 10 1 2 3 4\n# c\n1 PINHOLE 10 10 1 2 3 4\n", "duplicate camera_id 1"));
  CHECK(txt_fails(0, "4294967296 PINHOLE 10 10 1 2 3 4\n", "bad CAMERA_ID"));
  CHECK(txt_fails(0, "1 PINHOLE -10 10 1 2 3 4\n", "bad WIDTH"));
  CHECK(txt_fails(0, "1 PINHOLE 10 10 1 2 3 1e999\n", "bad parameter"));
  CHECK(txt_fails(1, "1 1 0 0 0 0 0 0 1 a.png\n1 2\n", "not a multiple of 3"));
  CHECK(txt_fails(1, "1 1 0 0 0 0 0 0 1\n\n", "missing NAME"));
  CHECK(txt_fails(1, "1 nan 0 0 0 0 0 0 1 a\n\n", "bad QW"));
  CHECK(txt_fails(1, "1 0.5 0 0 0 0 0 0 1 a\n\n", "norm"));
  CHECK(txt_fails(1, "1 1 0 0 0 0 0 0 1 a\n1 2 -2\n", "bad POINT3D_ID"));
  CHECK(txt_fails(1, "1 1 0 0 0 0 0 0 1 a\n\n1 1 0 0 0 0 0 0 1 b\n\n", "duplicate image_id 1"));
  CHECK(txt_fails(2, "1 0 0 0 256 0 0 1\n", "bad R"));
  CHECK(txt_fails(2, "1 0 0 0 1 2 3 1 5\n", "not pairs"));
  CHECK(txt_fails(2, "1 0 0 0 1 2 3\n", "missing ERROR"));
  CHECK(txt_fails(2, "5 0 0 0 1 2 3 0.5\n5 0 0 0 1 2 3 0.5\n", "duplicate point3D_id 5"));
  /* a name with spaces, CRLF line ends and a missing last POINTS2D line are fine */
  st_model t = {0};
  const char *ok = "# x\r\n7 1 0 0 0 1 2 3 4 my image.png\r\n1.5 2.5 -1 3 4 9\r\n\r\n8 1 0 0 0 1 2 3 4 b.png";
  CHECK_OK(parse_part(1, (const uint8_t *)ok, strlen(ok), ST_MODEL_TXT, &t));
  CHECK(t.num_images == 2 && !strcmp(t.images[0].name, "my image.png") && t.images[0].num_points2D == 2);
  CHECK(t.num_images == 2 && t.images[0].point3D_ids[0] == ST_INVALID_POINT3D_ID && t.images[0].point3D_ids[1] == 9);
  CHECK(t.num_images == 2 && t.images[1].num_points2D == 0);
  st_model_free(&t);
}

ST_TEST(cross_file_refs_and_cli_failures) {
  st_model m;
  make_model(&m, 4, 10, 12);
  const char *root = st_test_tmpdir("refs");
  char good[4200], bad[4200], out[4200], log[4300], path[4400];
  snprintf(good, sizeof good, "%s/good", root);
  snprintf(bad, sizeof bad, "%s/bad", root);
  snprintf(out, sizeof out, "%s/out", root);
  snprintf(log, sizeof log, "%s/log.txt", root);
  CHECK_OK(st_model_write(&m, good, ST_MODEL_BIN));
  CHECK_OK(st_model_write(&m, out, ST_MODEL_TXT)); /* pre-existing output */
  size_t old_len = 0;
  char *old = slurp(out, "images.txt", &old_len);

  struct {
    const char *expect;
    int what;
  } cases[] = {{"camera_id 999 not in", 0}, {"names image_id 777", 1}, {"which has 10 points2D", 2},
               {"does not list it", 3},     {"duplicate image_id", 4}, {"observes point3D_id", 5}};
  for (size_t c = 0; c < sizeof cases / sizeof *cases; c++) {
    st_model e;
    CHECK_OK(st_model_copy(&e, &m));
    st_point3d *pt = NULL;
    for (size_t p = 0; p < e.num_points && !pt; p++)
      if (e.points[p].track_length) pt = &e.points[p];
    switch (cases[c].what) {
    case 0: e.images[1].camera_id = 999; break;
    case 1: pt->track[0] = 777; break;
    case 2: pt->track[1] = 10; break;
    case 3: pt->track_length--; break; /* observation no longer in the track */
    case 4: e.images[2].image_id = e.images[1].image_id; break;
    case 5: /* an observation of a point that does not exist */
      for (size_t j = 0; j < e.images[0].num_points2D; j++)
        if (e.images[0].point3D_ids[j] == ST_INVALID_POINT3D_ID) { e.images[0].point3D_ids[j] = 424242; break; }
      break;
    }
    st_remove_tree(bad);
    CHECK_OK(st_model_write(&e, bad, ST_MODEL_BIN));
    st_model r = {0};
    CHECK(st_model_read(&r, bad, ST_MODEL_AUTO) == ST_ERR_FORMAT);
    CHECK_MSG(strstr(st_error_message(), cases[c].expect) != NULL, "case %zu: %s", c, st_error_message());
    CHECK(r.images == NULL);
    if (c < 2) { /* the CLI path is the same reader; two runs show the exit code and message */
      int rc = run_seathru(bad, out, "TXT", "", log);
      CHECK(rc == 1);
      char *msg = slurp(root, "log.txt", NULL);
      CHECK_MSG(msg && strstr(msg, cases[c].expect) && strstr(msg, bad), "CLI said: %s", msg ? msg : "(nothing)");
      free(msg);
    }
    st_model_free(&e);
  }
  /* truncated images.bin (COLMAP 3.8 dies with std::bad_alloc here) */
  st_remove_tree(bad);
  CHECK_OK(st_model_write(&m, bad, ST_MODEL_BIN));
  snprintf(path, sizeof path, "%s/images.bin", bad);
  size_t full = 0;
  free(slurp(bad, "images.bin", &full));
  CHECK(truncate(path, (off_t)full - 5) == 0);
  CHECK(run_seathru(bad, out, "TXT", "", log) == 1);
  char *msg = slurp(root, "log.txt", NULL);
  CHECK_MSG(msg && strstr(msg, "images.bin: image record 3 (image_id 7): num_points2D 10 needs more bytes"), "CLI said: %s", msg ? msg : "");
  free(msg);
  /* the old output is untouched and no temp files were left */
  size_t now_len;
  char *now = slurp(out, "images.txt", &now_len);
  CHECK(now && now_len == old_len && !memcmp(now, old, old_len));
  free(now), free(old);
  CHECK(dir_is_empty_or_only(out, 3));
  /* missing input, bad option values */
  CHECK(run_seathru(root, out, "TXT", "", log) == 1);
  CHECK(run_seathru(good, out, "XML", "", log) == 2);
  CHECK(run_seathru(good, out, "TXT", "--qvec_normalization sloppy", log) == 2);

  /* A write that fails in its second file leaves nothing behind. */
  char wdir[4300];
  snprintf(wdir, sizeof wdir, "%s/partial", root);
  free(m.images[1].name);
  m.images[1].name = strdup("bad\nname");
  CHECK(st_model_write(&m, wdir, ST_MODEL_TXT) == ST_ERR_ARG);
  CHECK(strstr(st_error_message(), "images.txt") != NULL);
  CHECK(dir_is_empty_or_only(wdir, 0));
  st_model_free(&m);
}

ST_TEST(observed_mask_marks_track_keypoints) {
  /* three keypoints with 3D points (interior, on the corner pixel, outside),
   * one without: radius 1 marks 9 + 4 pixels; the pixel of (2.0, 3.99) is
   * (2, 3), so (1..3, 2..4) is marked and (4, 3) is not */
  double xy[8] = {2.0, 3.99, 0.2, 0.7, -5.0, 1.0, 6.5, 1.5};
  uint64_t ids[4] = {7, 8, 9, ST_INVALID_POINT3D_ID};
  st_image_rec im = {.num_points2D = 4, .xy = xy, .point3D_ids = ids};
  const int w = 8, h = 6;
  uint8_t mask[48] = {0};
  CHECK(st_image_observed_mask(&im, w, h, 1, mask) == 2);
  int n = 0;
  for (int i = 0; i < w * h; i++) n += mask[i];
  CHECK_MSG(n == 13, "marked %d pixels", n);
  CHECK(mask[3 * w + 2] && mask[2 * w + 1] && mask[4 * w + 3] && !mask[3 * w + 4] && !mask[5 * w + 2]);
  CHECK(mask[0] && mask[1 * w + 1] && !mask[2 * w + 0]);
  CHECK(!mask[1 * w + 6] && !mask[1 * w + 5]); /* the keypoint without a 3D point */
  xy[0] = NAN;
  memset(mask, 0, sizeof mask);
  CHECK(st_image_observed_mask(&im, w, h, 1, mask) == 1);
}
