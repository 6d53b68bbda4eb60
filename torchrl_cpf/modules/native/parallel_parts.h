/* One call's items split into contiguous parts run on threads (parallel_parts.c). */
#ifndef CPF_PARALLEL_PARTS_H
#define CPF_PARALLEL_PARTS_H
#include <stdint.h>

/* One part [begin, end) of a call's items: writes only that part's outputs, allocates its own
 * scratch, and returns 0 or a nonzero status. */
typedef int (*CpfPartFunction)(void *context, int64_t begin, int64_t end);

int cpf_run_parts(int64_t threads, int64_t items, int64_t min_items, int64_t align,
                  CpfPartFunction function, void *context);

/* 1 where the parts run on OpenMP threads, 0 on POSIX threads of their own. */
int cpf_parallel_parts_backend(void);

#endif
