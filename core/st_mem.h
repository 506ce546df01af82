/* Large zeroed buffers on transparent huge pages.
 *
 * The hash tables (tens of MB, read and written at random), their Adam
 * moments and the field's per-batch activations (rows ~256 KB apart) touch far
 * more 4 KB pages than the TLBs hold: on a Zen 3 core a random hash-table read
 * misses the 2048-entry L2 TLB nearly always and pays a page walk.  Where the
 * kernel's THP mode is "madvise" (Debian's default) nothing is backed by 2 MB
 * pages unless asked; st_mem_calloc asks for buffers of 2 MB and more.  The
 * result is an ordinary heap pointer: free() releases it. */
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
