/*
 * Vocabulary-guided matching of 256-bit binary descriptors (see cloudvslam/kernels/probed.py,
 * which defines the results in numpy): no Python in here, so that a plain C program can use it.
 */
#ifndef CLOUDVSLAM_PROBED_CORE_H
#define CLOUDVSLAM_PROBED_CORE_H

#include <stdint.h>

#define PROBED_NO_NODE (-1)
#define PROBED_LANES 8 /* queries per block */
#define PROBED_WORDS 8 /* 32-bit words per descriptor */

/* A query prepared for matching (probed.ProbedQuery builds it): for each node n, the blocks
 * node_blocks[n] .. node_blocks[n + 1] hold the queries that probe n, PROBED_LANES per block
 * (lane_query[b * PROBED_LANES + l], -1 for a padding lane), their descriptors transposed:
 * words[(b * PROBED_WORDS + w) * PROBED_LANES + l] is 32-bit word w of lane l's query. */
typedef struct {
    const uint8_t *descriptors; /* (query_count, 32) */
    int64_t query_count;
    int32_t node_count;
    const int64_t *node_blocks; /* (node_count + 1) */
    const int32_t *lane_query;  /* (blocks * PROBED_LANES) */
    const uint32_t *words;      /* (blocks * PROBED_WORDS * PROBED_LANES) */
} ProbedQuery;

/* A ProbedQuery's node_blocks (node_count + 1) from the probed nodes of each query
 * (nodes[q * probes + k]; entries outside 0 .. node_count - 1 are skipped); returns the block
 * count. */
int64_t probed_count_blocks(const int32_t *nodes, int64_t query_count, int probes,
                            int32_t node_count, int64_t *node_blocks);

/* Fill a ProbedQuery's lanes and words for those node_blocks, lane_query preset to -1 and
 * words to 0: query q takes the next free lane of each node it probes, queries ascending
 * within a node. Returns 0, or -1 if memory ran out. */
int probed_fill_blocks(const uint8_t *descriptors, int64_t query_count, const int32_t *nodes,
                       int probes, int32_t node_count, const int64_t *node_blocks,
                       int32_t *lane_query, uint32_t *words);

/* For each of the `query_count` descriptors, the `count` nearest of the `centroid_count`
 * centroids, nearest first (the lower index on a tie), written to out[q * count + k];
 * PROBED_NO_NODE where there are fewer centroids. */
void probed_nearest_centroids(const uint8_t *query, int64_t query_count, const uint8_t *centroids,
                              int64_t centroid_count, int count, int32_t *out);

/* The scans of a bucket that probed_knn2 chooses from (its `scan` argument). The module is
 * built without -march: each is checked against the CPU at run time.
 * - PROBED_SCAN_SCALAR: one query at a time, POPCNT where the CPU has it (the native kernel's
 *   path forced to popcnt or scalar keeps all of the matching scalar);
 * - PROBED_SCAN_AUTO: the best this CPU runs, AVX-512, then AVX2, then scalar (1, as the
 *   former `vector` flag's "true");
 * - PROBED_SCAN_AVX2 / PROBED_SCAN_AVX512: that scan only, so that one machine measures both.
 * Segments of PROBED_MAX_LANE_ROWS rows or more take the scalar scan whatever is asked: the
 * vector scans' lane keys hold a row offset of 23 bits. */
#define PROBED_SCAN_SCALAR 0
#define PROBED_SCAN_AUTO 1
#define PROBED_SCAN_AVX2 2
#define PROBED_SCAN_AVX512 3
#define PROBED_MAX_LANE_ROWS ((int64_t)1 << 23)
#define PROBED_ERROR_MEMORY (-1)
#define PROBED_ERROR_SCAN (-2)

/* 1 if `scan` is a scan level above that this CPU runs, else 0 (so also for an unknown one). */
int probed_scan_available(int scan);

/* The name ("avx512", "avx2", "popcnt", "scalar") of the scan that `scan` runs here for
 * segments shorter than PROBED_MAX_LANE_ROWS; NULL if it is unknown or not available. */
const char *probed_scan_name(int scan);

/* Per segment s (train rows offsets[s] .. offsets[s + 1]) and query q: the nearest row (the
 * lowest on a tie) and the two smallest distances among the segment's rows whose node
 * (train_nodes; rows of nodes outside 0 .. node_count - 1 are never compared) is one the query
 * probes (each query's nodes distinct). Outputs are (S, Q) int32: -1 / 257 / 257 where fewer
 * than one / two rows qualify. Work is split by segments over `threads` threads; `scan` is a
 * PROBED_SCAN_* level. Returns 0; PROBED_ERROR_SCAN (nothing written) if `scan` is unknown
 * or not available on this CPU (probed_scan_available); PROBED_ERROR_MEMORY if memory ran
 * out. */
int probed_knn2(const ProbedQuery *query, const uint8_t *train, const int64_t *offsets,
                int64_t segment_count, const int32_t *train_nodes, int32_t *best_index,
                int32_t *best_distance, int32_t *second_distance, int threads, int scan);

/* Descend a vocabulary tree: from the root (node 0), `levels` times to the nearest child (the
 * first of the node's children on a tie; children[node * branching + k], -1 after the last),
 * stopping at a leaf; the node each descriptor reaches goes to out (int32). */
void probed_descend(const uint8_t *descriptors, int64_t count, const uint8_t *centroids,
                    const int32_t *children, int32_t node_count, int branching, int levels,
                    int32_t *out);

#endif
