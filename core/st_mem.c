#define _GNU_SOURCE
#include "core/st_mem.h"

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

#define ST_HUGE (2u << 20)

void *st_mem_calloc(size_t n, size_t size) {
  if (n == 0) n = 1;
  if (size == 0) size = 1;
  if (n > SIZE_MAX / size) return NULL;
  size_t bytes = n * size;
  if (bytes < ST_HUGE) return calloc(n, size);
  void *p = NULL;
  if (posix_memalign(&p, ST_HUGE, bytes) != 0) return NULL;
#ifdef MADV_HUGEPAGE
  /* advice only: where THP is off this is a no-op and the buffer still works */
  (void)madvise(p, bytes & ~(size_t)(ST_HUGE - 1), MADV_HUGEPAGE);
#endif
  /* zeroing after the advice faults the pages in as huge pages */
  memset(p, 0, bytes);
  return p;
}
