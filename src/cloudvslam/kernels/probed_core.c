/*
 * Vocabulary-guided 2-NN matching (probed_core.h; cloudvslam/kernels/probed.py defines the
 * results in numpy and the tests compare the two).
 *
 * A segment (one landmark) is matched node by node: its rows are bucketed by vocabulary node
 * (a counting sort, rows ascending within a node) and copied contiguously, and each bucket is
 * compared with the blocks of queries that probe its node (prepared once per query, see
 * ProbedQuery). Each (segment, query) keeps its two smallest keys, distance << 32 | row: the
 * smaller key is the nearer row, then the lower row, which is the tie rule of every kernel; a
 * query's nodes are distinct and a row lies in one node, so no row is counted twice.
 *
 * Three scans of a bucket, chosen at run time (the module is built without -march; the
 * PROBED_SCAN_* levels of probed_core.h):
 * - AVX-512 (F and VPOPCNTDQ): two blocks of the node per zmm register (lanes 0-7 and 8-15),
 *   each row word broadcast to all 16 lanes, popcounts by VPOPCNTD, the lane keys of the
 *   AVX2 scan; at the end of the bucket each block's lane keys join its queries' keys in
 *   vector registers (gathered, min / max, scattered back where they changed), which on a
 *   bucket of a few rows is most of the work. (Two rows per register against one block,
 *   folded at the end, measured slower: a permute per word and half-empty single rows.)
 * - AVX2: the 8 queries of a block in the lanes of ymm registers (one register per 32-bit
 *   word), each row broadcast; popcounts by 4-bit table lookups (VPSHUFB), summed per lane;
 *   per lane a 32-bit key distance << 23 | row offset in the segment, whose min() orders by
 *   distance then row; the block's two best keys per lane then join the query's.
 * - scalar (POPCNT where the CPU has it): one query at a time; rows farther than the
 *   query's second nearest so far are passed over on their distance alone.
 */
#include "probed_core.h"

#include <pthread.h>
#include <stdlib.h>
#include <string.h>

#if (defined(__x86_64__) || defined(__i386__)) && !defined(CLOUDVSLAM_PORTABLE_ONLY)
#define PROBED_X86 1
#include <immintrin.h>
#endif

#define DESCRIPTOR_BYTES 32
#define NO_DISTANCE 257
#define NO_KEY UINT64_MAX
#define MAX_THREADS 256
/* The vector scans' lane keys hold a row offset of 23 bits: longer segments take the scalar
 * scan (PROBED_MAX_LANE_ROWS). */
#define LANE_ROW_BITS 23

static inline uint64_t load_word(const uint8_t *bytes) {
    uint64_t word;
    memcpy(&word, bytes, sizeof word);
    return word;
}

typedef struct {
    uint64_t best, second;
} KeyPair;

static inline void push_key(KeyPair *top, uint64_t key) {
    if (key < top->best) {
        top->second = top->best;
        top->best = key;
    } else if (key < top->second) {
        top->second = key;
    }
}

typedef struct {
    const ProbedQuery *query;
    const uint8_t *train;
    const int64_t *offsets;
    const int32_t *train_nodes;
    int32_t *best_index, *best_distance, *second_distance;
    int scan; /* a PROBED_SCAN_* level */
} Problem;

/* One node's bucket of one segment: its rows (contiguous copies) and their row ids. */
typedef struct {
    const uint8_t *rows;
    const int64_t *row_ids;
    int64_t count;
    int64_t segment_begin;
} Bucket;

/* Compare the blocks first .. end - 1 of the query with the bucket's rows. */
typedef void (*ScanFn)(const ProbedQuery *query, int64_t first, int64_t end, const Bucket *bucket,
                       KeyPair *keys);

static inline __attribute__((always_inline)) void scan_scalar_body(
    const ProbedQuery *query, int64_t first, int64_t end, const Bucket *bucket, KeyPair *keys) {
    for (int64_t lane = first * PROBED_LANES; lane < end * PROBED_LANES; lane++) {
        const int32_t q = query->lane_query[lane];
        if (q < 0) continue;
        const uint8_t *descriptor = query->descriptors + (int64_t)q * DESCRIPTOR_BYTES;
        const uint64_t q0 = load_word(descriptor), q1 = load_word(descriptor + 8);
        const uint64_t q2 = load_word(descriptor + 16), q3 = load_word(descriptor + 24);
        KeyPair top = keys[q];
        /* Most rows are farther than the second nearest so far: compare distances first and
         * build the (distance, row) key only for the few that may enter the top 2. */
        uint64_t second_distance = top.second >> 32;
        for (int64_t r = 0; r < bucket->count; r++) {
            const uint8_t *row = bucket->rows + r * DESCRIPTOR_BYTES;
            const uint64_t distance = (uint64_t)(__builtin_popcountll(q0 ^ load_word(row)) +
                                                 __builtin_popcountll(q1 ^ load_word(row + 8)) +
                                                 __builtin_popcountll(q2 ^ load_word(row + 16)) +
                                                 __builtin_popcountll(q3 ^ load_word(row + 24)));
            if (__builtin_expect(distance > second_distance, 1)) continue;
            push_key(&top, distance << 32 | (uint64_t)bucket->row_ids[r]);
            second_distance = top.second >> 32;
        }
        keys[q] = top;
    }
}

static void scan_plain(const ProbedQuery *query, int64_t first, int64_t end, const Bucket *bucket,
                       KeyPair *keys) {
    scan_scalar_body(query, first, end, bucket, keys);
}

#ifdef PROBED_X86
__attribute__((target("popcnt"))) static void scan_popcnt(const ProbedQuery *query, int64_t first,
                                                          int64_t end, const Bucket *bucket,
                                                          KeyPair *keys) {
    scan_scalar_body(query, first, end, bucket, keys);
}

/* Join a block's lane keys (distance << LANE_ROW_BITS | row offset, UINT32_MAX for none; the
 * best and second of each lane) into the keys of the lanes' queries. */
static inline void merge_lane_keys(const ProbedQuery *query, int64_t block,
                                   const uint32_t *best_keys, const uint32_t *second_keys,
                                   const Bucket *bucket, KeyPair *keys) {
    const uint32_t row_mask = (1u << LANE_ROW_BITS) - 1;
    for (int lane = 0; lane < PROBED_LANES; lane++) {
        const int32_t q = query->lane_query[block * PROBED_LANES + lane];
        if (q < 0) continue;
        const uint32_t found[2] = {best_keys[lane], second_keys[lane]};
        for (int k = 0; k < 2 && found[k] != UINT32_MAX; k++) {
            const uint64_t distance = found[k] >> LANE_ROW_BITS;
            const uint64_t row = (uint64_t)(bucket->segment_begin + (found[k] & row_mask));
            push_key(&keys[q], distance << 32 | row);
        }
    }
}

#define AVX2_TARGET __attribute__((target("avx2,popcnt")))

AVX2_TARGET static inline void merge_lanes(const ProbedQuery *query, int64_t block,
                                           __m256i best, __m256i second, const Bucket *bucket,
                                           KeyPair *keys) {
    uint32_t best_keys[PROBED_LANES], second_keys[PROBED_LANES];
    _mm256_storeu_si256((__m256i *)best_keys, best);
    _mm256_storeu_si256((__m256i *)second_keys, second);
    merge_lane_keys(query, block, best_keys, second_keys, bucket, keys);
}

AVX2_TARGET static void scan_avx2(const ProbedQuery *query, int64_t first, int64_t end,
                                  const Bucket *bucket, KeyPair *keys) {
    const __m256i nibble = _mm256_set1_epi8(0x0F);
    const __m256i table = _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1,
                                           1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4);
    const __m256i byte_ones = _mm256_set1_epi8(1);
    const __m256i word_ones = _mm256_set1_epi16(1);
    const __m256i none = _mm256_set1_epi32(-1);
    for (int64_t block = first; block < end; block++) {
        const uint32_t *words = query->words + block * PROBED_WORDS * PROBED_LANES;
        __m256i lanes[PROBED_WORDS];
        for (int w = 0; w < PROBED_WORDS; w++) {
            lanes[w] = _mm256_loadu_si256((const __m256i *)(words + w * PROBED_LANES));
        }
        __m256i best = none, second = none;
        for (int64_t r = 0; r < bucket->count; r++) {
            const uint8_t *row = bucket->rows + r * DESCRIPTOR_BYTES;
            /* Per byte of each lane, the popcount summed over the 8 words: at most 64. */
            __m256i counts = _mm256_setzero_si256();
            for (int w = 0; w < PROBED_WORDS; w++) {
                uint32_t word;
                memcpy(&word, row + 4 * w, sizeof word);
                const __m256i bits = _mm256_xor_si256(lanes[w], _mm256_set1_epi32((int)word));
                const __m256i low = _mm256_and_si256(bits, nibble);
                const __m256i high = _mm256_and_si256(_mm256_srli_epi16(bits, 4), nibble);
                counts = _mm256_add_epi8(counts, _mm256_add_epi8(_mm256_shuffle_epi8(table, low),
                                                                 _mm256_shuffle_epi8(table, high)));
            }
            const __m256i distance =
                _mm256_madd_epi16(_mm256_maddubs_epi16(counts, byte_ones), word_ones);
            const int32_t offset = (int32_t)(bucket->row_ids[r] - bucket->segment_begin);
            const __m256i key = _mm256_or_si256(_mm256_slli_epi32(distance, LANE_ROW_BITS),
                                                _mm256_set1_epi32(offset));
            second = _mm256_min_epu32(second, _mm256_max_epu32(best, key));
            best = _mm256_min_epu32(best, key);
        }
        merge_lanes(query, block, best, second, bucket, keys);
    }
}

#define AVX512_TARGET __attribute__((target("avx512f,avx512vpopcntdq,avx2,popcnt")))

/* Lane keys (distance << LANE_ROW_BITS | row offset, UINT32_MAX for none) as the keys of
 * KeyPair (distance << 32 | row, NO_KEY for none). */
AVX512_TARGET static inline __attribute__((always_inline)) __m512i wide_keys(__m256i lane_keys,
                                                                             __m512i begin) {
    const __m512i keys = _mm512_cvtepu32_epi64(lane_keys);
    const __m512i row = _mm512_add_epi64(
        _mm512_and_si512(keys, _mm512_set1_epi64((1 << LANE_ROW_BITS) - 1)), begin);
    const __m512i wide =
        _mm512_or_si512(_mm512_slli_epi64(_mm512_srli_epi64(keys, LANE_ROW_BITS), 32), row);
    return _mm512_mask_mov_epi64(wide, _mm512_cmpeq_epi64_mask(keys, _mm512_set1_epi64(UINT32_MAX)),
                                 _mm512_set1_epi64(-1));
}

/* merge_lane_keys in vector registers: the 8 queries' keys gathered, their new top 2 (the
 * bucket's rows are not among those they have seen) scattered back where it changed; the
 * queries of a block are distinct, so the scatter has no conflicts. */
AVX512_TARGET static inline __attribute__((always_inline)) void merge_lanes_avx512(
    const ProbedQuery *query, int64_t block, __m256i best_lanes, __m256i second_lanes,
    const Bucket *bucket, KeyPair *keys) {
    const __m512i none = _mm512_set1_epi64(-1), one = _mm512_set1_epi64(1);
    const __m512i index = _mm512_slli_epi64(
        _mm512_cvtepi32_epi64(
            _mm256_loadu_si256((const __m256i *)(query->lane_query + block * PROBED_LANES))),
        1); /* KeyPair q's best is uint64 2q of the array, its second 2q + 1 */
    const __mmask8 used = _mm512_cmpge_epi64_mask(index, _mm512_setzero_si512());
    const __m512i begin = _mm512_set1_epi64(bucket->segment_begin);
    const __m512i best = wide_keys(best_lanes, begin);
    const __m512i old_second =
        _mm512_mask_i64gather_epi64(none, used, _mm512_add_epi64(index, one), keys, 8);
    const __mmask8 changed = _mm512_mask_cmplt_epu64_mask(used, best, old_second);
    if (!changed) return;
    const __m512i old_best = _mm512_mask_i64gather_epi64(none, changed, index, keys, 8);
    const __m512i second = _mm512_min_epu64(
        _mm512_min_epu64(old_second, wide_keys(second_lanes, begin)),
        _mm512_max_epu64(old_best, best));
    _mm512_mask_i64scatter_epi64(keys, changed, index, _mm512_min_epu64(old_best, best), 8);
    _mm512_mask_i64scatter_epi64(keys, changed, _mm512_add_epi64(index, one), second, 8);
}

/* Two blocks of the node per zmm register: lanes 0-7 block b's queries, lanes 8-15 block
 * b + 1's (a node's last block alone where it has an odd count: the high half is then
 * computed but never merged), each row word broadcast to all 16 lanes. */
AVX512_TARGET static void scan_avx512(const ProbedQuery *query, int64_t first, int64_t end,
                                      const Bucket *bucket, KeyPair *keys) {
    const __m512i none = _mm512_set1_epi32(-1);
    const uint8_t *rows = bucket->rows;
    const int64_t count = bucket->count, begin = bucket->segment_begin;
    for (int64_t block = first; block < end; block += 2) {
        const int both = block + 1 < end;
        const uint32_t *words = query->words + block * PROBED_WORDS * PROBED_LANES;
        __m512i lanes[PROBED_WORDS];
        for (int w = 0; w < PROBED_WORDS; w++) {
            const uint32_t *low = words + w * PROBED_LANES;
            lanes[w] = _mm512_zextsi256_si512(_mm256_loadu_si256((const __m256i *)low));
            if (both) {
                const __m256i *high = (const __m256i *)(low + PROBED_WORDS * PROBED_LANES);
                lanes[w] = _mm512_inserti64x4(lanes[w], _mm256_loadu_si256(high), 1);
            }
        }
        __m512i best = none, second = none;
        for (int64_t r = 0; r < count; r++) {
            const uint8_t *row = rows + r * DESCRIPTOR_BYTES;
            __m512i even = _mm512_setzero_si512(), odd = _mm512_setzero_si512();
            for (int w = 0; w < PROBED_WORDS; w += 2) { /* two sums: shorter add chains */
                uint32_t a, b;
                memcpy(&a, row + 4 * w, sizeof a);
                memcpy(&b, row + 4 * w + 4, sizeof b);
                const __m512i bits = _mm512_xor_si512(lanes[w], _mm512_set1_epi32((int)a));
                const __m512i more = _mm512_xor_si512(lanes[w + 1], _mm512_set1_epi32((int)b));
                even = _mm512_add_epi32(even, _mm512_popcnt_epi32(bits));
                odd = _mm512_add_epi32(odd, _mm512_popcnt_epi32(more));
            }
            const __m512i key =
                _mm512_or_si512(_mm512_slli_epi32(_mm512_add_epi32(even, odd), LANE_ROW_BITS),
                                _mm512_set1_epi32((int32_t)(bucket->row_ids[r] - begin)));
            second = _mm512_min_epu32(second, _mm512_max_epu32(best, key));
            best = _mm512_min_epu32(best, key);
        }
        merge_lanes_avx512(query, block, _mm512_castsi512_si256(best),
                           _mm512_castsi512_si256(second), bucket, keys);
        if (both) {
            merge_lanes_avx512(query, block + 1, _mm512_extracti64x4_epi64(best, 1),
                               _mm512_extracti64x4_epi64(second, 1), bucket, keys);
        }
    }
}

static int has_avx2(void) {
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("popcnt");
}

static int has_avx512(void) {
    return has_avx2() && __builtin_cpu_supports("avx512f") &&
           __builtin_cpu_supports("avx512vpopcntdq");
}
#endif

/* The scan level that `scan` runs on this CPU (AUTO resolved), or -1 if it is unknown or the
 * CPU lacks it. */
static int resolve_scan(int scan) {
    switch (scan) {
        case PROBED_SCAN_SCALAR:
            return PROBED_SCAN_SCALAR;
        case PROBED_SCAN_AUTO:
#ifdef PROBED_X86
            if (has_avx512()) return PROBED_SCAN_AVX512;
            if (has_avx2()) return PROBED_SCAN_AVX2;
#endif
            return PROBED_SCAN_SCALAR;
#ifdef PROBED_X86
        case PROBED_SCAN_AVX2:
            return has_avx2() ? PROBED_SCAN_AVX2 : -1;
        case PROBED_SCAN_AVX512:
            return has_avx512() ? PROBED_SCAN_AVX512 : -1;
#endif
        default:
            return -1;
    }
}

int probed_scan_available(int scan) { return resolve_scan(scan) >= 0; }

const char *probed_scan_name(int scan) {
    switch (resolve_scan(scan)) {
        case PROBED_SCAN_AVX512:
            return "avx512";
        case PROBED_SCAN_AVX2:
            return "avx2";
        case PROBED_SCAN_SCALAR:
#ifdef PROBED_X86
            if (__builtin_cpu_supports("popcnt")) return "popcnt";
#endif
            return "scalar";
        default:
            return NULL;
    }
}

/* The scan of a bucket for a work item whose longest segment has `longest_segment` rows;
 * `scan` was checked by probed_knn2. */
static ScanFn scan_function(int64_t longest_segment, int scan) {
    const int resolved =
        longest_segment < PROBED_MAX_LANE_ROWS ? resolve_scan(scan) : PROBED_SCAN_SCALAR;
#ifdef PROBED_X86
    if (resolved == PROBED_SCAN_AVX512) return scan_avx512;
    if (resolved == PROBED_SCAN_AVX2) return scan_avx2;
    if (__builtin_cpu_supports("popcnt")) return scan_popcnt;
#endif
    (void)resolved;
    return scan_plain;
}

typedef struct {
    const Problem *problem;
    int64_t segment_begin, segment_end;
    int failed;
} WorkItem;

/* Scratch of one thread: node buckets, the bucketed row ids and their descriptors, keys. */
typedef struct {
    int64_t *bucket_start; /* node_count + 1 */
    int64_t *row_ids;
    uint8_t *rows;
    KeyPair *keys;
} Scratch;

static int allocate_scratch(const Problem *problem, int64_t max_rows, Scratch *scratch) {
    const ProbedQuery *query = problem->query;
    const size_t rows = (size_t)(max_rows > 0 ? max_rows : 1);
    scratch->bucket_start = calloc((size_t)query->node_count + 1, sizeof(int64_t));
    scratch->row_ids = malloc(rows * sizeof(int64_t));
    scratch->rows = malloc(rows * DESCRIPTOR_BYTES);
    scratch->keys =
        malloc((size_t)(query->query_count > 0 ? query->query_count : 1) * sizeof(KeyPair));
    return scratch->bucket_start && scratch->row_ids && scratch->rows && scratch->keys ? 0 : -1;
}

static void free_scratch(Scratch *scratch) {
    free(scratch->bucket_start);
    free(scratch->row_ids);
    free(scratch->rows);
    free(scratch->keys);
}

/* Counting sort of the segment's rows by node into scratch (rows ascending within a node);
 * rows whose node is out of range are left out. Bucket n is then bucket_start[n] ..
 * bucket_start[n + 1]. */
static void bucket_rows(const Problem *problem, int64_t begin, int64_t end, Scratch *scratch) {
    const int32_t nodes = problem->query->node_count;
    int64_t *start = scratch->bucket_start;
    memset(start, 0, ((size_t)nodes + 1) * sizeof(int64_t));
    for (int64_t row = begin; row < end; row++) {
        const int32_t node = problem->train_nodes[row];
        if (node >= 0 && node < nodes) start[node + 1]++;
    }
    for (int32_t node = 0; node < nodes; node++) start[node + 1] += start[node];
    for (int64_t row = begin; row < end; row++) {
        const int32_t node = problem->train_nodes[row];
        if (node < 0 || node >= nodes) continue;
        const int64_t slot = start[node]++;
        scratch->row_ids[slot] = row;
        memcpy(scratch->rows + slot * DESCRIPTOR_BYTES, problem->train + row * DESCRIPTOR_BYTES,
               DESCRIPTOR_BYTES);
    }
    /* Each start[n] now points past bucket n: shift back by one node. */
    for (int32_t node = nodes; node > 0; node--) start[node] = start[node - 1];
    start[0] = 0;
}

static void run_segment(const Problem *problem, int64_t segment, Scratch *scratch, ScanFn scan) {
    const ProbedQuery *query = problem->query;
    const int64_t begin = problem->offsets[segment], end = problem->offsets[segment + 1];
    const int64_t query_count = query->query_count;
    for (int64_t q = 0; q < query_count; q++) scratch->keys[q] = (KeyPair){NO_KEY, NO_KEY};
    if (end > begin) {
        bucket_rows(problem, begin, end, scratch);
        for (int32_t node = 0; node < query->node_count; node++) {
            const int64_t first_row = scratch->bucket_start[node];
            const Bucket bucket = {scratch->rows + first_row * DESCRIPTOR_BYTES,
                                   scratch->row_ids + first_row,
                                   scratch->bucket_start[node + 1] - first_row, begin};
            const int64_t first = query->node_blocks[node], last = query->node_blocks[node + 1];
            if (bucket.count > 0 && last > first) scan(query, first, last, &bucket, scratch->keys);
        }
    }
    const int64_t out = segment * query_count;
    for (int64_t q = 0; q < query_count; q++) {
        const KeyPair top = scratch->keys[q];
        problem->best_index[out + q] = top.best == NO_KEY ? -1 : (int32_t)(top.best & 0xFFFFFFFFu);
        problem->best_distance[out + q] =
            top.best == NO_KEY ? NO_DISTANCE : (int32_t)(top.best >> 32);
        problem->second_distance[out + q] =
            top.second == NO_KEY ? NO_DISTANCE : (int32_t)(top.second >> 32);
    }
}

static void run_item(WorkItem *item) {
    const Problem *problem = item->problem;
    int64_t max_rows = 0;
    for (int64_t s = item->segment_begin; s < item->segment_end; s++) {
        const int64_t rows = problem->offsets[s + 1] - problem->offsets[s];
        if (rows > max_rows) max_rows = rows;
    }
    Scratch scratch;
    if (allocate_scratch(problem, max_rows, &scratch) < 0) {
        free_scratch(&scratch);
        item->failed = 1;
        return;
    }
    const ScanFn scan = scan_function(max_rows, problem->scan);
    for (int64_t s = item->segment_begin; s < item->segment_end; s++) {
        run_segment(problem, s, &scratch, scan);
    }
    free_scratch(&scratch);
}

static void *run_item_thread(void *argument) {
    run_item((WorkItem *)argument);
    return NULL;
}

/* Contiguous segment ranges of about equal row counts, at most `threads` of them. */
static int split_segments(const Problem *problem, int64_t segment_count, int threads,
                          WorkItem *items) {
    if (threads < 1) threads = 1;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > segment_count) threads = segment_count > 0 ? (int)segment_count : 1;
    const int64_t total = problem->offsets[segment_count] + segment_count;
    int count = 0;
    int64_t start = 0, cost = 0;
    for (int64_t s = 0; s < segment_count && count < threads - 1; s++) {
        cost += problem->offsets[s + 1] - problem->offsets[s] + 1;
        if (cost * threads >= total * (count + 1)) {
            items[count++] = (WorkItem){problem, start, s + 1, 0};
            start = s + 1;
        }
    }
    items[count++] = (WorkItem){problem, start, segment_count, 0};
    return count;
}

int probed_knn2(const ProbedQuery *query, const uint8_t *train, const int64_t *offsets,
                int64_t segment_count, const int32_t *train_nodes, int32_t *best_index,
                int32_t *best_distance, int32_t *second_distance, int threads, int scan) {
    if (!probed_scan_available(scan)) return PROBED_ERROR_SCAN;
    const Problem problem = {query,      train,         offsets,         train_nodes,
                             best_index, best_distance, second_distance, scan};
    WorkItem items[MAX_THREADS];
    pthread_t handles[MAX_THREADS];
    int started[MAX_THREADS];
    const int count = split_segments(&problem, segment_count, threads, items);
    for (int i = 1; i < count; i++) {
        started[i] = pthread_create(&handles[i], NULL, run_item_thread, &items[i]) == 0;
    }
    run_item(&items[0]);
    int failed = items[0].failed;
    for (int i = 1; i < count; i++) {
        if (started[i]) {
            pthread_join(handles[i], NULL);
        } else {
            run_item(&items[i]);
        }
        failed |= items[i].failed;
    }
    return failed ? PROBED_ERROR_MEMORY : 0;
}

/* ---- nearest centroids ------------------------------------------------------------------ */

/* The `count` smallest keys (distance << 32 | centroid) so far, ascending, and the key a new
 * one must be below to enter (the largest kept once `count` are). */
typedef struct {
    uint64_t kept[64];
    int filled, count;
    uint64_t threshold;
} Smallest;

static inline void keep_smallest(Smallest *smallest, uint64_t key) {
    if (key >= smallest->threshold) return;
    int position = smallest->filled < smallest->count ? smallest->filled++ : smallest->count - 1;
    while (position > 0 && smallest->kept[position - 1] > key) {
        smallest->kept[position] = smallest->kept[position - 1];
        position--;
    }
    smallest->kept[position] = key;
    if (smallest->filled == smallest->count) {
        smallest->threshold = smallest->kept[smallest->count - 1];
    }
}

static void write_nearest(const Smallest *smallest, int32_t *out) {
    for (int k = 0; k < smallest->count; k++) {
        out[k] = k < smallest->filled ? (int32_t)(smallest->kept[k] & 0xFFFFFFFFu) : PROBED_NO_NODE;
    }
}

static inline __attribute__((always_inline)) void nearest_body(
    const uint8_t *query, int64_t query_count, const uint8_t *centroids, int64_t centroid_count,
    int count, int32_t *out) {
    for (int64_t q = 0; q < query_count; q++) {
        const uint8_t *descriptor = query + q * DESCRIPTOR_BYTES;
        const uint64_t q0 = load_word(descriptor), q1 = load_word(descriptor + 8);
        const uint64_t q2 = load_word(descriptor + 16), q3 = load_word(descriptor + 24);
        Smallest smallest = {.filled = 0, .count = count, .threshold = UINT64_MAX};
        for (int64_t c = 0; c < centroid_count; c++) {
            const uint8_t *centroid = centroids + c * DESCRIPTOR_BYTES;
            const uint64_t distance =
                (uint64_t)(__builtin_popcountll(q0 ^ load_word(centroid)) +
                           __builtin_popcountll(q1 ^ load_word(centroid + 8)) +
                           __builtin_popcountll(q2 ^ load_word(centroid + 16)) +
                           __builtin_popcountll(q3 ^ load_word(centroid + 24)));
            keep_smallest(&smallest, distance << 32 | (uint64_t)c);
        }
        write_nearest(&smallest, out + q * count);
    }
}

static void nearest_plain(const uint8_t *query, int64_t query_count, const uint8_t *centroids,
                          int64_t centroid_count, int count, int32_t *out) {
    nearest_body(query, query_count, centroids, centroid_count, count, out);
}

#ifdef PROBED_X86
__attribute__((target("popcnt"))) static void nearest_popcnt(
    const uint8_t *query, int64_t query_count, const uint8_t *centroids, int64_t centroid_count,
    int count, int32_t *out) {
    nearest_body(query, query_count, centroids, centroid_count, count, out);
}

/* The centroids transposed, 8 to a block as the queries of a ProbedQuery; each query's
 * distances to all of them by the AVX2 popcount of scan_avx2, then the smallest kept. */
AVX2_TARGET static int nearest_avx2(const uint8_t *query, int64_t query_count,
                                    const uint8_t *centroids, int64_t centroid_count, int count,
                                    int32_t *out) {
    const int64_t blocks = (centroid_count + PROBED_LANES - 1) / PROBED_LANES;
    uint32_t *words = calloc((size_t)blocks * PROBED_WORDS * PROBED_LANES, sizeof(uint32_t));
    uint32_t *distances = malloc((size_t)blocks * PROBED_LANES * sizeof(uint32_t));
    if (words == NULL || distances == NULL) {
        free(words);
        free(distances);
        return -1;
    }
    for (int64_t c = 0; c < centroid_count; c++) {
        for (int w = 0; w < PROBED_WORDS; w++) {
            uint32_t word;
            memcpy(&word, centroids + c * DESCRIPTOR_BYTES + 4 * w, sizeof word);
            words[((c / PROBED_LANES) * PROBED_WORDS + w) * PROBED_LANES + c % PROBED_LANES] = word;
        }
    }
    const __m256i nibble = _mm256_set1_epi8(0x0F);
    const __m256i table = _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1,
                                           1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4);
    const __m256i byte_ones = _mm256_set1_epi8(1), word_ones = _mm256_set1_epi16(1);
    for (int64_t q = 0; q < query_count; q++) {
        __m256i broadcast[PROBED_WORDS];
        for (int w = 0; w < PROBED_WORDS; w++) {
            uint32_t word;
            memcpy(&word, query + q * DESCRIPTOR_BYTES + 4 * w, sizeof word);
            broadcast[w] = _mm256_set1_epi32((int)word);
        }
        for (int64_t block = 0; block < blocks; block++) {
            __m256i counts = _mm256_setzero_si256();
            for (int w = 0; w < PROBED_WORDS; w++) {
                const __m256i lanes = _mm256_loadu_si256(
                    (const __m256i *)(words + (block * PROBED_WORDS + w) * PROBED_LANES));
                const __m256i bits = _mm256_xor_si256(lanes, broadcast[w]);
                const __m256i low = _mm256_and_si256(bits, nibble);
                const __m256i high = _mm256_and_si256(_mm256_srli_epi16(bits, 4), nibble);
                counts = _mm256_add_epi8(counts, _mm256_add_epi8(_mm256_shuffle_epi8(table, low),
                                                                 _mm256_shuffle_epi8(table, high)));
            }
            _mm256_storeu_si256(
                (__m256i *)(distances + block * PROBED_LANES),
                _mm256_madd_epi16(_mm256_maddubs_epi16(counts, byte_ones), word_ones));
        }
        Smallest smallest = {.filled = 0, .count = count, .threshold = UINT64_MAX};
        for (int64_t c = 0; c < centroid_count; c++) {
            keep_smallest(&smallest, (uint64_t)distances[c] << 32 | (uint64_t)c);
        }
        write_nearest(&smallest, out + q * count);
    }
    free(words);
    free(distances);
    return 0;
}
#endif

void probed_nearest_centroids(const uint8_t *query, int64_t query_count, const uint8_t *centroids,
                              int64_t centroid_count, int count, int32_t *out) {
    if (count < 1) return;
    if (count > 64) count = 64; /* the caller checks; kept as a bound for memory safety */
#ifdef PROBED_X86
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("popcnt") &&
        nearest_avx2(query, query_count, centroids, centroid_count, count, out) == 0) {
        return;
    }
    if (__builtin_cpu_supports("popcnt")) {
        nearest_popcnt(query, query_count, centroids, centroid_count, count, out);
        return;
    }
#endif
    nearest_plain(query, query_count, centroids, centroid_count, count, out);
}

/* ---- preparing a query ------------------------------------------------------------------- */

int64_t probed_count_blocks(const int32_t *nodes, int64_t query_count, int probes,
                            int32_t node_count, int64_t *node_blocks) {
    memset(node_blocks, 0, ((size_t)node_count + 1) * sizeof(int64_t));
    for (int64_t i = 0; i < query_count * probes; i++) {
        if (nodes[i] >= 0 && nodes[i] < node_count) node_blocks[nodes[i] + 1]++;
    }
    for (int32_t node = 0; node < node_count; node++) {
        node_blocks[node + 1] = node_blocks[node] + (node_blocks[node + 1] + PROBED_LANES - 1) /
                                                        PROBED_LANES;
    }
    return node_blocks[node_count];
}

int probed_fill_blocks(const uint8_t *descriptors, int64_t query_count, const int32_t *nodes,
                       int probes, int32_t node_count, const int64_t *node_blocks,
                       int32_t *lane_query, uint32_t *words) {
    int64_t *next = malloc(((size_t)node_count + 1) * sizeof(int64_t));
    if (next == NULL) return -1;
    for (int32_t node = 0; node < node_count; node++) next[node] = node_blocks[node] * PROBED_LANES;
    for (int64_t q = 0; q < query_count; q++) {
        for (int k = 0; k < probes; k++) {
            const int32_t node = nodes[q * probes + k];
            if (node < 0 || node >= node_count) continue;
            const int64_t lane = next[node]++;
            lane_query[lane] = (int32_t)q;
            const int64_t block = lane / PROBED_LANES, slot = lane % PROBED_LANES;
            for (int w = 0; w < PROBED_WORDS; w++) {
                memcpy(&words[(block * PROBED_WORDS + w) * PROBED_LANES + slot],
                       descriptors + q * DESCRIPTOR_BYTES + 4 * w, sizeof(uint32_t));
            }
        }
    }
    free(next);
    return 0;
}

/* ---- vocabulary descent ------------------------------------------------------------------ */

static inline __attribute__((always_inline)) void descend_body(
    const uint8_t *descriptors, int64_t count, const uint8_t *centroids, const int32_t *children,
    int32_t node_count, int branching, int levels, int32_t *out) {
    for (int64_t i = 0; i < count; i++) {
        const uint8_t *descriptor = descriptors + i * DESCRIPTOR_BYTES;
        const uint64_t d0 = load_word(descriptor), d1 = load_word(descriptor + 8);
        const uint64_t d2 = load_word(descriptor + 16), d3 = load_word(descriptor + 24);
        int32_t node = 0;
        for (int level = 0; level < levels; level++) {
            const int32_t *kids = children + (int64_t)node * branching;
            int32_t best = -1;
            int best_distance = 1 << 20;
            for (int k = 0; k < branching; k++) {
                const int32_t child = kids[k];
                if (child < 0 || child >= node_count) continue;
                const uint8_t *centroid = centroids + (int64_t)child * DESCRIPTOR_BYTES;
                const int distance = __builtin_popcountll(d0 ^ load_word(centroid)) +
                                     __builtin_popcountll(d1 ^ load_word(centroid + 8)) +
                                     __builtin_popcountll(d2 ^ load_word(centroid + 16)) +
                                     __builtin_popcountll(d3 ^ load_word(centroid + 24));
                if (distance < best_distance) {
                    best_distance = distance;
                    best = child;
                }
            }
            if (best < 0) break; /* a leaf */
            node = best;
        }
        out[i] = node;
    }
}

static void descend_plain(const uint8_t *descriptors, int64_t count, const uint8_t *centroids,
                          const int32_t *children, int32_t node_count, int branching, int levels,
                          int32_t *out) {
    descend_body(descriptors, count, centroids, children, node_count, branching, levels, out);
}

#ifdef PROBED_X86
__attribute__((target("popcnt"))) static void descend_popcnt(
    const uint8_t *descriptors, int64_t count, const uint8_t *centroids, const int32_t *children,
    int32_t node_count, int branching, int levels, int32_t *out) {
    descend_body(descriptors, count, centroids, children, node_count, branching, levels, out);
}
#endif

void probed_descend(const uint8_t *descriptors, int64_t count, const uint8_t *centroids,
                    const int32_t *children, int32_t node_count, int branching, int levels,
                    int32_t *out) {
#ifdef PROBED_X86
    if (__builtin_cpu_supports("popcnt")) {
        descend_popcnt(descriptors, count, centroids, children, node_count, branching, levels,
                       out);
        return;
    }
#endif
    descend_plain(descriptors, count, centroids, children, node_count, branching, levels, out);
}
