/* Internal layout of st_field / st_field_ws, shared by st_field.c and
 * st_field_io.c only.  Not a public header. */
#ifndef ST_FIELD_PRIV_H
#define ST_FIELD_PRIV_H

#include "core/st_cpu.h"
#include "field/st_field.h"
#include "field/st_hashgrid.h"

#define ST_NGROUPS 4
#define ST_MAX_LAYERS 16
/* Samples per inner tile: the activations of one tile (<= 128 channels x 512
 * floats) stay in L2 while a tile runs through the whole network. */
#define ST_TILE 512
/* Row stride of the per-thread tile scratch: 33 cache lines, not 32, because
 * a power-of-two stride maps every channel row of a tile to the same few L1
 * sets (rows 2 KiB apart share a set every other row) and the layer kernels,
 * which read one vector from each of 32-64 rows at a time, evict their own
 * inputs. */
#define ST_TILE_LD (ST_TILE + 16)
#define ST_LIST_SCAN ((size_t)-1)

typedef struct {
  int O, I, group;
  size_t w, b; /* offsets in the group's parameter array */
} st_layer_desc;

struct st_field {
  st_field_config cfg;
  st_hashgrid hg;
  st_simd_level simd;
  size_t count[ST_NGROUPS];
  float *p[ST_NGROUPS], *g[ST_NGROUPS], *m[ST_NGROUPS], *v[ST_NGROUPS];
  uint64_t step; /* Adam steps taken */
  /* table rows with a gradient since the last step: flag per row + per-level list */
  uint8_t *touched;
  uint32_t *list;
  size_t list_count[ST_HG_MAX_LEVELS]; /* ST_LIST_SCAN: only the flags are valid, scan them */
  /* network shape */
  int enc_dim, dens_out, sh_dim, col_in;
  int med_in; /* medium network inputs: SH(direction), then 3 origin features with cfg.medium_origin */
  int n_layers; /* object layers: 0,1 density, 2.. colour */
  st_layer_desc layer[ST_MAX_LAYERS];
  st_layer_desc med_hidden, med_head;
  /* 1: the medium's weights on the direction's SH features beyond the
   * constant are held at 0 (st_field_set_medium_isotropic); derived from
   * those weights when a checkpoint loads */
  int med_iso;
};

/* Parameters per group that a field of this config holds (validates the
 * config; allocates nothing of that size): a checkpoint loader checks a
 * file against them before it allocates the field. */
int st_field_config_param_counts(const st_field_config *cfg, size_t count[ST_NGROUPS]);

#endif
