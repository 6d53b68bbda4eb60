/* cpf_run_parts: a call's items [0, items) in at most `threads` contiguous parts, each
 * starting at a multiple of `align` (so that a kernel's blocks of `align` items are the same
 * whatever the split) and, but for a last part cut short by `items`, of at least `min_items`
 * items. Built with OpenMP, the parts run on the process's OpenMP threads (torch's own pool
 * where torch runs on the same libgomp.so.1: one runtime, no threads competing for the cores);
 * otherwise on POSIX threads started for the call (a thread that cannot be started leaves its
 * part to the calling thread). In a child forked after the library was loaded, libgomp's
 * threads are gone and a new region can hang: there the parts run one after the other on the
 * calling thread. The kernels' parts compute each item from its own inputs only,
 * so their outputs do not depend on the number of parts. Returns the first nonzero status of
 * the parts in their order, or 0. */
#include "parallel_parts.h"

#include <pthread.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define CPF_MAX_PARTS 64

typedef struct {
    CpfPartFunction function;
    void *context;
    int64_t begin, end;
    int status;
} CpfPart;

static void *run_part(void *argument) {
    CpfPart *part = argument;
    part->status = part->function(part->context, part->begin, part->end);
    return NULL;
}

#ifdef _OPENMP
static volatile int forked_child = 0; /* set in a child forked after the library was loaded */
static void mark_forked_child(void) { forked_child = 1; }
__attribute__((constructor)) static void register_fork_handler(void) {
    pthread_atfork(NULL, NULL, mark_forked_child);
}
#endif

int cpf_parallel_parts_backend(void) { /* 1: OpenMP, 0: POSIX threads */
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

int cpf_run_parts(int64_t threads, int64_t items, int64_t min_items, int64_t align,
                  CpfPartFunction function, void *context) {
    if (align < 1) align = 1;
    if (min_items < 1) min_items = 1;
    int64_t parts = threads < 1 ? 1 : threads;
    if (parts > CPF_MAX_PARTS) parts = CPF_MAX_PARTS;
    if (parts > items / min_items) parts = items / min_items;
    const int64_t units = (items + align - 1) / align; /* blocks of `align` items */
    if (parts > units) parts = units;
    if (parts <= 1) return function(context, 0, items);
    CpfPart part[CPF_MAX_PARTS];
    for (int64_t p = 0; p < parts; p++) {
        const int64_t begin = units * p / parts * align, end = units * (p + 1) / parts * align;
        part[p] = (CpfPart){function, context, begin, end < items ? end : items, 0};
    }
#ifdef _OPENMP
    int done[CPF_MAX_PARTS] = {0};
    if (!forked_child) {
        /* one part per thread of the team; a part that no thread took runs below */
#pragma omp parallel num_threads((int)parts)
        {
            const int p = omp_get_thread_num();
            if (p < parts) {
                run_part(&part[p]);
                done[p] = 1;
            }
        }
    }
    for (int64_t p = 0; p < parts; p++)
        if (!done[p]) run_part(&part[p]);
#else
    pthread_t thread[CPF_MAX_PARTS];
    int started[CPF_MAX_PARTS];
    for (int64_t p = 1; p < parts; p++)
        started[p] = pthread_create(&thread[p], NULL, run_part, &part[p]) == 0;
    run_part(&part[0]);
    for (int64_t p = 1; p < parts; p++) {
        if (started[p])
            pthread_join(thread[p], NULL);
        else
            run_part(&part[p]);
    }
#endif
    for (int64_t p = 0; p < parts; p++)
        if (part[p].status != 0) return part[p].status;
    return 0;
}
