/*
 * A plain C front-end of the Hamming kernel core (src/cloudvslam/kernels/hamming_core.c), so
 * that tests can run the core without Python: cross-compiled for aarch64 and run under qemu
 * (the NEON path), or built for the machine itself.
 *
 *   hamming_harness PATH THREADS WINDOW_ROWS PROBLEM RESULT
 *   hamming_harness --paths
 *
 * PROBLEM holds three int64 (query count Q, train row count T, segment count S), then Q * 32
 * query bytes, T * 32 train bytes and S + 1 int64 offsets, all little-endian as numpy writes
 * them. RESULT receives best_index, best_distance and second_distance, S * Q int32 each. PATH
 * is a path name or "auto"; --paths prints the paths this CPU runs, fastest first.
 * Exit status: 0, 1 for a file or memory problem, 2 for bad arguments or input.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hamming_core.h"

static int fail(int status, const char *message, const char *detail) {
    fprintf(stderr, "hamming_harness: %s%s%s\n", message, detail ? ": " : "", detail ? detail : "");
    return status;
}

static int read_exactly(FILE *file, void *buffer, size_t bytes) {
    return bytes == 0 || fread(buffer, 1, bytes, file) == bytes;
}

static int print_paths(void) {
    for (int path = HAMMING_PATH_COUNT - 1; path >= 0; path--) {
        if (hamming_path_supported(path)) printf("%s\n", hamming_path_name(path));
    }
    return 0;
}

/* Reads the problem into `problem` (buffers from malloc); 0, or an exit status. */
static int read_problem(const char *name, HammingProblem *problem, int64_t *train_count) {
    FILE *file = fopen(name, "rb");
    if (file == NULL) return fail(1, "cannot open", name);
    int64_t counts[3];
    int status = 0;
    if (!read_exactly(file, counts, sizeof counts) || counts[0] < 0 || counts[1] < 0 ||
        counts[2] < 0) {
        status = fail(2, "bad header in", name);
    } else {
        const size_t query_bytes = (size_t)counts[0] * HAMMING_DESCRIPTOR_BYTES;
        const size_t train_bytes = (size_t)counts[1] * HAMMING_DESCRIPTOR_BYTES;
        const size_t offset_bytes = ((size_t)counts[2] + 1) * sizeof(int64_t);
        uint8_t *query = malloc(query_bytes + 1), *train = malloc(train_bytes + 1);
        int64_t *offsets = malloc(offset_bytes);
        if (query == NULL || train == NULL || offsets == NULL) {
            status = fail(1, "out of memory", NULL);
        } else if (!read_exactly(file, query, query_bytes) ||
                   !read_exactly(file, train, train_bytes) ||
                   !read_exactly(file, offsets, offset_bytes)) {
            status = fail(2, "truncated", name);
        }
        problem->query = query;
        problem->train = train;
        problem->offsets = offsets;
        problem->query_count = counts[0];
        problem->segment_count = counts[2];
        *train_count = counts[1];
    }
    fclose(file);
    return status;
}

static int write_result(const char *name, const HammingProblem *problem) {
    FILE *file = fopen(name, "wb");
    if (file == NULL) return fail(1, "cannot create", name);
    const size_t cells = (size_t)problem->segment_count * (size_t)problem->query_count;
    const int32_t *outputs[3] = {problem->best_index, problem->best_distance,
                                 problem->second_distance};
    int written = 1;
    for (int i = 0; i < 3; i++) {
        written &= cells == 0 || fwrite(outputs[i], sizeof(int32_t), cells, file) == cells;
    }
    written &= fclose(file) == 0;
    return written ? 0 : fail(1, "cannot write", name);
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "--paths") == 0) return print_paths();
    if (argc != 6) {
        return fail(2, "usage: hamming_harness PATH THREADS WINDOW_ROWS PROBLEM RESULT", NULL);
    }
    const int path = strcmp(argv[1], "auto") == 0 ? hamming_fastest_path()
                                                   : hamming_path_from_name(argv[1]);
    if (path < 0 || !hamming_path_supported(path)) {
        return fail(2, "path unknown or not supported on this CPU", argv[1]);
    }
    const int threads = atoi(argv[2]);
    const long long window_rows = atoll(argv[3]);
    if (threads < 1 || threads > HAMMING_MAX_THREADS || window_rows < 1 ||
        window_rows > HAMMING_MAX_WINDOW_ROWS) {
        return fail(2, "THREADS or WINDOW_ROWS out of range", NULL);
    }
    HammingProblem problem = {.path = path, .window_rows = window_rows};
    int64_t train_count = 0;
    int status = read_problem(argv[4], &problem, &train_count);
    const char *wrong =
        status ? NULL
               : hamming_check_offsets(problem.offsets, problem.segment_count, train_count);
    if (wrong != NULL) status = fail(2, wrong, NULL);
    const size_t cells = (size_t)problem.segment_count * (size_t)problem.query_count;
    if (status == 0) {
        problem.best_index = malloc(cells * sizeof(int32_t) + 1);
        problem.best_distance = malloc(cells * sizeof(int32_t) + 1);
        problem.second_distance = malloc(cells * sizeof(int32_t) + 1);
        if (!problem.best_index || !problem.best_distance || !problem.second_distance ||
            hamming_run(&problem, threads) < 0) {
            status = fail(1, "out of memory", NULL);
        }
    }
    if (status == 0) status = write_result(argv[5], &problem);
    free((void *)problem.query);
    free((void *)problem.train);
    free((void *)problem.offsets);
    free(problem.best_index);
    free(problem.best_distance);
    free(problem.second_distance);
    return status;
}
