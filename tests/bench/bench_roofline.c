/* Roofline of the field's kernels on this machine (issue #3: "the fraction
 * of a roofline limit you measure for this machine (FMA peak, gather
 * throughput)"; docs/benchmarks.md "Roofline").  Not a test: it measures and
 * prints, and scripts/bench_roofline runs it.
 *
 *   bench_roofline [--threads N] [--samples 65536] [--hash_table_log2 19]
 *                  [--secs 0.3] [--train_log M/train_log.csv]
 *
 * 1. Machine limits on N threads at once (core/st_probe.h): FMA peak, random
 *    8-byte loads and read-modify-writes over a table as large as the hash
 *    grid, Adam-like streaming bandwidth.
 * 2. The field's kernels on N threads (default st_field_config, positions
 *    uniform in the grid, so every level's table is hit at random: the
 *    worst case for the caches), best of 5: encode, density pre-pass,
 *    forward, backward, Adam.
 * 3. Each kernel's work from the config (MLP FLOPs, hash-grid loads and
 *    scatters, Adam bytes), its roofline time = max over its resources of
 *    work / limit, and the fraction roofline / measured.
 * 4. With --train_log: per iteration of that run (mean samples, pre-pass
 *    samples, seconds per iteration between its first and last rows) the
 *    roofline time of the iteration's field work against the measured
 *    iteration, and the share of the iteration the field kernels explain
 *    (the rest: batching, marching, rendering, the medium, the loss). */
#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "core/st_cpu.h"
#include "core/st_probe.h"
#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_hashgrid.h"

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

typedef struct {
  double fma_gflops;   /* all threads */
  double gather_per_s; /* 8-byte random loads, all threads */
  double scatter_per_s;
  double stream_bps;
} machine;

static machine probe_machine(int threads, size_t table_rows, double secs) {
  machine m = {0};
  st_simd_level lvl = st_cpu_simd_level();
  float *table = malloc(2 * table_rows * sizeof *table);
  if (!table) return m;
  for (size_t i = 0; i < 2 * table_rows; i++) table[i] = (float)(i & 1023) * 1e-3f;
  /* loads per thread for about `secs`: calibrated on one short run */
  double t1 = 1.0 / fmax(st_probe_gather(table, table_rows, 1 << 20, 1, NULL), 1.0);
  size_t nloads = (size_t)fmax(secs / t1, 1 << 20);
  double fma = 0, ga = 0, sc = 0, bw = 0;
#pragma omp parallel num_threads(threads) reduction(+ : fma, ga, sc, bw)
  {
    int tid = omp_get_thread_num();
    fma += st_probe_fma_gflops(lvl, secs);
#pragma omp barrier
    double cs;
    ga += st_probe_gather(table, table_rows, nloads, 11 + (uint64_t)tid, &cs);
#pragma omp barrier
    /* private tables: concurrent += on shared rows would be a data race */
    size_t rows = table_rows / (size_t)threads;
    size_t pr = 1;
    while (pr * 2 <= rows) pr *= 2;
    float *own = malloc(2 * pr * sizeof *own);
    if (own) {
      memset(own, 0, 2 * pr * sizeof *own);
#pragma omp barrier
      sc += st_probe_scatter(own, pr, nloads / 2, 21 + (uint64_t)tid);
#pragma omp barrier
      /* Adam over this thread's share of the parameters (4 arrays) */
      size_t n = pr / 2;
      bw += st_probe_stream(own, own + n, own + 2 * n, own + 3 * n, n, 4);
      free(own);
    } else {
#pragma omp barrier
#pragma omp barrier
    }
  }
  free(table);
  m.fma_gflops = fma, m.gather_per_s = ga, m.scatter_per_s = sc, m.stream_bps = bw;
  return m;
}

typedef struct {
  const char *name;
  double seconds;      /* measured, best of 5, for n samples (Adam: one step) */
  double flops, loads, scatters, bytes;
} kernel;

static double roof(const kernel *k, const machine *m) {
  double t = 0;
  if (k->flops > 0) t = fmax(t, k->flops / (m->fma_gflops * 1e9));
  if (k->loads > 0) t = fmax(t, k->loads / m->gather_per_s);
  if (k->scatters > 0) t = fmax(t, k->scatters / m->scatter_per_s);
  if (k->bytes > 0) t = fmax(t, k->bytes / m->stream_bps);
  return t;
}

typedef struct {
  double iters, sec_per_iter, samples, prepass;
} log_summary;

static int read_log(const char *path, log_summary *out) {
  FILE *f = fopen(path, "r");
  if (!f) return -1;
  char line[1024];
  int col_pre = -1;
  if (!fgets(line, sizeof line, f)) {
    fclose(f);
    return -1;
  }
  /* the column index of prepass_samples (absent in logs before it) */
  int c = 0;
  for (char *tok = strtok(line, ",\r\n"); tok; tok = strtok(NULL, ",\r\n"), c++)
    if (!strcmp(tok, "prepass_samples")) col_pre = c;
  double it0 = -1, t0 = 0, it1 = 0, t1 = 0, ss = 0, sp = 0;
  long n = 0, npre = 0;
  while (fgets(line, sizeof line, f)) {
    double v[16] = {0};
    int k = 0;
    char *p = line;
    for (; k < 16 && *p; k++) {
      v[k] = strtod(p, NULL);
      char *e = strchr(p, ',');
      if (!e) {
        k++;
        break;
      }
      p = e + 1;
    }
    if (k < 7) continue;
    if (it0 < 0) it0 = v[0], t0 = v[1];
    it1 = v[0], t1 = v[1];
    ss += v[6], n++;
    if (col_pre >= 0 && col_pre < k && v[col_pre] > 0) sp += v[col_pre], npre++;
  }
  fclose(f);
  if (n < 2 || it1 <= it0) return -1;
  out->iters = it1;
  out->sec_per_iter = (t1 - t0) / (it1 - it0);
  out->samples = ss / (double)n;
  out->prepass = npre ? sp / (double)npre : 0;
  return 0;
}

int main(int argc, char **argv) {
  int threads = omp_get_max_threads(), log2t = 19;
  size_t n = 65536;
  double secs = 0.3;
  const char *train_log = NULL;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!strcmp(argv[i], "--threads")) threads = atoi(argv[i + 1]);
    else if (!strcmp(argv[i], "--samples")) n = (size_t)atol(argv[i + 1]);
    else if (!strcmp(argv[i], "--hash_table_log2")) log2t = atoi(argv[i + 1]);
    else if (!strcmp(argv[i], "--secs")) secs = atof(argv[i + 1]);
    else if (!strcmp(argv[i], "--train_log")) train_log = argv[i + 1];
    else {
      fprintf(stderr, "bench_roofline: unknown option %s\n", argv[i]);
      return 2;
    }
  }
  if (threads < 1 || n < 1024 || log2t < 10 || log2t > 24 || !(secs > 0)) {
    fprintf(stderr, "bench_roofline: bad option value\n");
    return 2;
  }
  omp_set_num_threads(threads);
  st_field_config cfg;
  st_field_config_default(&cfg);
  cfg.log2_table_size = log2t;
  st_field *f = NULL;
  if (st_field_create(&f, &cfg)) {
    fprintf(stderr, "bench_roofline: cannot create the field\n");
    return 1;
  }
  const size_t hash_params = st_field_param_count(f, 0), all_params = st_field_num_params(f);
  size_t rows = 1;
  while (rows < hash_params / 2) rows *= 2;
  printf("CPU %s, %d threads, SIMD %s; hash grid %d levels x 2^%d rows (%.1f MB), %zu parameters\n",
         st_cpu_model_name(), threads, st_simd_name(st_cpu_simd_level()), cfg.n_levels, log2t,
         (double)hash_params * 4 / 1e6, all_params);
  machine m = probe_machine(threads, rows, secs);
  printf("machine (%d threads at once): FMA peak %.1f GFLOP/s, random 8-byte loads %.1f M/s and read-modify-writes "
         "%.1f M/s over %.0f MB, Adam-like stream %.1f GB/s\n",
         threads, m.fma_gflops, m.gather_per_s / 1e6, m.scatter_per_s / 1e6, (double)rows * 8 / 1e6,
         m.stream_bps / 1e9);

  st_field_ws *ws = NULL;
  const size_t E = st_field_enc_dim(f);
  float *buf = malloc((3 + E + 8) * n * sizeof *buf);
  if (!buf || st_field_ws_create(&ws, f, n, 1)) {
    fprintf(stderr, "bench_roofline: out of memory\n");
    return 1;
  }
  float *gx = buf, *gy = gx + n, *gz = gy + n, *enc = gz + n, *sig = enc + E * n, *r = sig + n, *g = r + n, *b = g + n;
  float *dsig = b + n, *dr = dsig + n, *dg = dr + n, *db = dg + n;
  st_rng rng;
  st_rng_seed(&rng, 3, 1);
  for (size_t i = 0; i < n; i++) {
    gx[i] = st_rng_f32(&rng), gy[i] = st_rng_f32(&rng), gz[i] = st_rng_f32(&rng);
    dsig[i] = 1e-3f * (st_rng_f32(&rng) - 0.5f), dr[i] = 1e-3f * (st_rng_f32(&rng) - 0.5f);
    dg[i] = 1e-3f * (st_rng_f32(&rng) - 0.5f), db[i] = 1e-3f * (st_rng_f32(&rng) - 0.5f);
  }
  /* Hash-grid memory traffic per sample: the distinct 64-byte lines of the
   * 8 corners at each level whose table does not stay in the core's L2
   * (sysconf, else 1 MiB; the coarse dense levels do), counted exactly on
   * the sample positions (x-neighbours often share a line, in the dense
   * layout always). */
  st_hashgrid hg;
  if (st_hashgrid_init(&hg, cfg.n_levels, cfg.n_features, cfg.log2_table_size, cfg.base_resolution,
                       cfg.max_resolution)) {
    fprintf(stderr, "bench_roofline: bad hash grid\n");
    return 1;
  }
  long l2 = sysconf(_SC_LEVEL2_CACHE_SIZE);
  double l2b = l2 > 0 ? (double)l2 : 1048576.0, lines = 0;
  int first_mem = -1;
  const size_t probe_n = n < 8192 ? n : 8192;
  for (int l = 0; l < hg.n_levels; l++) {
    if ((double)hg.rows[l] * cfg.n_features * 4 <= 0.5 * l2b) continue;
    if (first_mem < 0) first_mem = l;
    size_t cnt = 0;
    for (size_t i = 0; i < probe_n; i++) {
      uint32_t row[8];
      float w[8];
      st_hashgrid_corners(&hg, l, gx[i], gy[i], gz[i], row, w);
      size_t ln[8];
      int d = 0;
      for (int c = 0; c < 8; c++) {
        size_t li = (size_t)row[c] * (size_t)cfg.n_features * 4 / 64, dup = 0;
        for (int e = 0; e < d; e++) dup |= ln[e] == li;
        if (!dup) ln[d++] = li;
      }
      cnt += (size_t)d;
    }
    lines += (double)cnt / (double)probe_n;
  }
  printf("hash grid from memory: levels %d..%d (tables over half the %.1f MB L2), %.1f distinct 64-byte lines a "
         "sample (of %d corner reads)\n",
         first_mem, hg.n_levels - 1, l2b / 1048576.0, lines, 8 * hg.n_levels);
  /* per-sample work from the config (MACs x 2 = FLOPs) */
  const double L = cfg.n_levels, F = cfg.n_features, H = cfg.density_hidden, D = 1 + cfg.geo_features;
  const double Hc = cfg.color_hidden, CL = cfg.color_layers;
  const double cin = cfg.geo_features + (cfg.view_dependent ? (cfg.dir_sh_degree * cfg.dir_sh_degree) : 0);
  const double mac_pre = H * E + H, mac_fwd = H * E + D * H + Hc * cin + (CL - 1) * Hc * Hc + 3 * Hc;
  const double enc_flops = L * (8 * F * 2 + 8 * 6 + 30); /* weights, blends, the hash: an estimate, small */
  kernel k[5] = {
      {"encode (hash grid)", 0, n * enc_flops, n * lines, 0, 0},
      {"density pre-pass MLP", 0, n * 2 * mac_pre, 0, 0, 0},
      {"forward MLPs (encoded)", 0, n * 2 * mac_fwd, 0, 0, 0},
      {"backward (MLPs + scatter)", 0, n * 4 * mac_fwd, 0, n * lines, 0},
      {"Adam step (all rows)", 0, 0, 0, 0, 32.0 * (double)all_params},
  };
  int rc = 0;
  for (int rep = 0; rep < 5 && !rc; rep++) {
    double t0 = now_s();
    rc |= st_field_encode(f, ws, n, gx, gy, gz, enc, n);
    double t1 = now_s();
    rc |= st_field_density_encoded(f, ws, n, enc, n, sig);
    double t2 = now_s();
    if (st_field_ws_set_encoding(f, ws, n, enc, n)) {
      rc = 1;
      break;
    }
    double t3 = now_s();
    rc |= st_field_forward_encoded(f, ws, n, gx, gy, gz, NULL, NULL, NULL, sig, r, g, b);
    double t4 = now_s();
    rc |= st_field_backward(f, ws, n, dsig, dr, dg, db);
    double t5 = now_s();
    st_adam_config ac;
    st_adam_config_default(&ac);
    ac.lr = 1e-6f;
    rc |= st_field_adam_step(f, &ac);
    double t6 = now_s();
    double tt[5] = {t1 - t0, t2 - t1, t4 - t3, t5 - t4, t6 - t5};
    for (int j = 0; j < 5; j++)
      if (rep == 0 || tt[j] < k[j].seconds) k[j].seconds = tt[j];
  }
  if (rc) {
    fprintf(stderr, "bench_roofline: a field kernel failed\n");
    return 1;
  }
  printf("\n%-28s %10s %12s %10s %10s %9s  %s\n", "kernel (n samples)", "ms", "M samples/s", "GFLOP/s", "roof ms",
         "of roof", "bound by");
  for (int j = 0; j < 5; j++) {
    double rt = roof(&k[j], &m);
    const char *by = "FMA";
    if (k[j].loads > 0 && k[j].loads / m.gather_per_s >= rt * 0.999) by = "random loads";
    if (k[j].scatters > 0 && k[j].scatters / m.scatter_per_s >= rt * 0.999) by = "random read-modify-writes";
    if (k[j].bytes > 0) by = "stream bandwidth";
    printf("%-28s %10.2f %12.2f %10.1f %10.2f %8.0f%%  %s\n", k[j].name, k[j].seconds * 1e3,
           j < 4 ? (double)n / k[j].seconds / 1e6 : 0.0, k[j].flops / k[j].seconds / 1e9, rt * 1e3,
           100 * rt / k[j].seconds, by);
  }
  printf("(n = %zu samples; FLOPs: 2 per multiply-add of the MLP layers, backward = weight + input gradients = 2x "
         "forward; random loads / read-modify-writes: the lines above, one each)\n",
         n);
  if (train_log) {
    log_summary ls;
    if (read_log(train_log, &ls)) {
      fprintf(stderr, "bench_roofline: %s: cannot read two or more log rows\n", train_log);
      return 1;
    }
    double P = ls.prepass > 0 ? ls.prepass : ls.samples, S = ls.samples;
    /* per sample: measured and roofline seconds of each kernel */
    double meas = P * (k[0].seconds + k[1].seconds) / (double)n + S * (k[2].seconds + k[3].seconds) / (double)n +
                  k[4].seconds;
    double rf = P * (roof(&k[0], &m) + roof(&k[1], &m)) / (double)n +
                S * (roof(&k[2], &m) + roof(&k[3], &m)) / (double)n + roof(&k[4], &m);
    printf("\n%s: %.0f iterations, %.3f s per iteration, %.0f samples through the field and %.0f through the "
           "pre-pass%s per iteration\n",
           train_log, ls.iters, ls.sec_per_iter, S, P, ls.prepass > 0 ? "" : " (not logged: taken = samples)");
    printf("  roofline of the field work %.3f s = %.0f%% of the measured iteration; the field kernels as measured "
           "here %.3f s = %.0f%% of it (the rest: batching, marching, rendering, medium, loss)\n",
           rf, 100 * rf / ls.sec_per_iter, meas, 100 * meas / ls.sec_per_iter);
  }
  st_field_ws_free(ws);
  st_field_free(f);
  free(buf);
  return 0;
}
