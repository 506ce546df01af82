/* Large zeroed buffers on transparent huge pages.
 *
 * The field's per-batch activations keep one channel a row, rows ~256 KB
 * apart at 65,536 samples, so a layer reading 64 input rows touches 64 4 KB
 * pages at once; on 2 MB pages the forward MLPs took 22-23 ms instead of
 * 30 and the backward 102-105 instead of 114-116 (bench_roofline, Zen 3,
 * docs/benchmarks.md session 10; the hash-grid encode, random reads over
 * 48 MB, did not move measurably).  Where the kernel's THP mode is
 * "madvise" (Debian's default) nothing is backed by 2 MB pages unless
 * asked; st_mem_calloc asks for buffers of 2 MB and more.  The result is an
 * ordinary heap pointer: free() releases it. */
#ifndef ST_MEM_H
#define ST_MEM_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* calloc(n, size) (n == 0 allocates one byte); buffers of 2 MB or more are
 * 2 MB aligned and advised MADV_HUGEPAGE.  NULL on overflow or no memory. */
void *st_mem_calloc(size_t n, size_t size);

#ifdef __cplusplus
}
#endif
#endif
