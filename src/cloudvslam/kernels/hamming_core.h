/*
 * Exact 2-nearest-neighbour Hamming matching of 256-bit descriptors, per segment: the C core,
 * free of Python, so that it can also be built into a plain test program (for example
 * cross-compiled for aarch64 and run under qemu). hamming_core.c documents the code paths
 * and the tie rule; _hamming.c is the Python binding.
 */
#ifndef CLOUDVSLAM_HAMMING_CORE_H
#define CLOUDVSLAM_HAMMING_CORE_H

#include <stddef.h>
#include <stdint.h>

#define HAMMING_DESCRIPTOR_BYTES 32
/* Reported where a segment has no row (or no second row): above any real distance. */
#define HAMMING_NO_DISTANCE 257
#define HAMMING_MAX_THREADS 256
/* The largest key window; the AVX-512 keys hold a row offset of 23 bits. */
#define HAMMING_MAX_WINDOW_ROWS ((int64_t)1 << 23)

/* Code paths, slower ones first: of those a CPU runs, the highest is its fastest. */
enum {
    HAMMING_PATH_SCALAR = 0,
    HAMMING_PATH_POPCNT = 1,
    HAMMING_PATH_NEON = 2,
    HAMMING_PATH_AVX2 = 3,
    HAMMING_PATH_AVX512 = 4,
    HAMMING_PATH_COUNT = 5
};

typedef struct {
    const uint8_t *query;   /* query_count x 32 bytes */
    const uint8_t *train;   /* offsets[segment_count] x 32 bytes */
    const int64_t *offsets; /* segment_count + 1 values, non-decreasing from 0 */
    /* Outputs, segment_count x query_count each, row-major by segment. */
    int32_t *best_index;
    int32_t *best_distance;
    int32_t *second_distance;
    ptrdiff_t query_count;
    ptrdiff_t segment_count;
    int path; /* a path that hamming_path_supported() accepts */
    /* Rows per key window of the vector paths, 1..HAMMING_MAX_WINDOW_ROWS; only tests set it
     * below the maximum, to reach the merge of windows with small inputs. */
    int64_t window_rows;
} HammingProblem;

/* "scalar", "popcnt", "neon", "avx2" or "avx512"; NULL for a number out of range. */
const char *hamming_path_name(int path);

/* The path of that name, whether or not this CPU runs it; -1 for an unknown name. */
int hamming_path_from_name(const char *name);

/* Whether this binary has the path and this CPU (and its OS) runs it. */
int hamming_path_supported(int path);

/* The fastest supported path. */
int hamming_fastest_path(void);

/* NULL if offsets[0..segment_count] run from 0 to train_count without decreasing, else what
 * is wrong. */
const char *hamming_check_offsets(const int64_t *offsets, ptrdiff_t segment_count,
                                  int64_t train_count);

/* Fill the outputs using up to `threads` threads (1..HAMMING_MAX_THREADS), the calling one
 * included. Returns 0, or -1 if working memory could not be allocated. */
int hamming_run(const HammingProblem *problem, int threads);

#endif /* CLOUDVSLAM_HAMMING_CORE_H */
