/*
 * Exact 2-nearest-neighbour matching of 256-bit binary descriptors, per segment.
 *
 * For every segment s (train rows offsets[s] .. offsets[s + 1]) and every query q, find the
 * nearest row, its Hamming distance and the second-smallest distance (hamming_core.h has
 * the interface; _hamming.c is the Python binding, tests/kernels/hamming_harness.c a plain
 * C one).
 *
 * Code paths, chosen at run time (the file is compiled without -march so that one binary runs
 * everywhere; vector code is enabled per function with target attributes):
 *   "avx512": AVX-512F + VPOPCNTDQ + VBMI2 (Ice Lake, Sapphire Rapids, Zen 4 and later).
 *             16 queries per zmm register in structure-of-arrays form against one broadcast
 *             train row at a time; every lane keeps a branch-free top-2 (see there).
 *   "avx2":   AVX2 (Haswell, Zen 1 and later). 8 queries per ymm register, popcounts by a
 *             16-entry table lookup (VPSHUFB) on 4-bit halves of bytes, which both sides
 *             store already split; the same branch-free top-2 with shorter keys.
 *   "neon":   aarch64 Advanced SIMD (every aarch64 CPU). 4 queries per 128-bit register,
 *             byte popcounts by CNT, the same top-2 as "avx2".
 *   "popcnt": x86-64 scalar loop compiled for the POPCNT instruction, four queries per
 *             loaded row.
 *   "scalar": the same loop, portable (any CPU).
 *
 * Work is split over `threads` POSIX threads by segment ranges of about equal row counts,
 * or by query ranges when there are few segments; each thread writes disjoint outputs.
 *
 * Tie rule, identical on every path: the best is the lowest-index row among those at the
 * minimal distance (the scalar loops visit rows in increasing order and replace the best only
 * if strictly nearer; the vector keys order by distance, then by row); the second distance
 * is the second smallest value of the multiset of distances (equal to the best when two rows
 * tie).
 */
#include "hamming_core.h"

#include <pthread.h>
#include <stdlib.h>
#include <string.h>

/* CLOUDVSLAM_PORTABLE_ONLY builds only the portable path, to check it compiles and runs as on
 * a CPU without any of the vector paths. */
#if (defined(__x86_64__) || defined(__i386__)) && !defined(CLOUDVSLAM_PORTABLE_ONLY)
#define CLOUDVSLAM_X86 1
#include <immintrin.h>
#endif
#if defined(__aarch64__) && !defined(CLOUDVSLAM_PORTABLE_ONLY)
#define CLOUDVSLAM_NEON 1
#include <arm_neon.h>
#endif
#if defined(CLOUDVSLAM_X86) || defined(CLOUDVSLAM_NEON)
#define CLOUDVSLAM_VECTOR 1 /* some vector path is compiled in */
#endif

#define DESCRIPTOR_BYTES HAMMING_DESCRIPTOR_BYTES
#define NO_DISTANCE HAMMING_NO_DISTANCE
/* Scalar paths: rows scanned per query block at a time, 32 KiB, which stay in L1d. */
#define CHUNK_ROWS 1024
/* Scalar paths: queries compared with each row while its four words are in registers; the
 * remainder goes in blocks of 4, 2 and 1. With POPCNT 8 (6 % faster than 4 on Zen 3: the row
 * loads and the loop's own instructions serve more pairs); the portable popcount stays at 4,
 * as GCC turns a block of 8 of it partly into SSE2 code that is no faster. */
#define SCALAR_BLOCK 8
#define PORTABLE_BLOCK 4
/* Work split by queries hands out multiples of this (two AVX-512 groups of 16). */
#define QUERY_GRANULE 32

static const char *const PATH_NAMES[HAMMING_PATH_COUNT] = {"scalar", "popcnt", "neon", "avx2",
                                                           "avx512"};

typedef struct {
    const HammingProblem *problem;
    ptrdiff_t segment_begin, segment_end;
    ptrdiff_t query_begin, query_end;
    int failed; /* set when working memory could not be allocated */
} WorkItem;

static inline uint64_t load_u64(const uint8_t *bytes) {
    uint64_t word;
    memcpy(&word, bytes, sizeof word); /* buffers need not be aligned */
    return word;
}

static inline uint32_t load_u32(const uint8_t *bytes) {
    uint32_t word;
    memcpy(&word, bytes, sizeof word);
    return word;
}

static inline int64_t min_i64(int64_t a, int64_t b) { return a < b ? a : b; }

#ifdef CLOUDVSLAM_VECTOR
/* soa[(group * 8 + word) * lanes + lane] = 32-bit word `word` of query `group * lanes +
 * lane`, or 0 past the last query (those lanes are computed but never stored). */
static void transpose_queries(const uint8_t *queries, ptrdiff_t query_count, int lanes,
                              uint32_t *soa) {
    const ptrdiff_t group_count = (query_count + lanes - 1) / lanes;
    for (ptrdiff_t group = 0; group < group_count; group++) {
        for (int word = 0; word < 8; word++) {
            for (int lane = 0; lane < lanes; lane++) {
                const ptrdiff_t q = group * lanes + lane;
                soa[(group * 8 + word) * lanes + lane] =
                    q < query_count ? load_u32(queries + q * DESCRIPTOR_BYTES + word * 4) : 0;
            }
        }
    }
}
#endif

/* ---- scalar paths ------------------------------------------------------------------- */

/* Running top-2 of one query within the current segment. */
typedef struct {
    int64_t best_index;
    int32_t best_distance;
    int32_t second_distance;
} Top2;

/* Bit count of a word in 12 integer operations (the classic SWAR reduction: 2-, 4-, 8-bit
 * sums, then one multiply adds the bytes). Used where the compiler has no popcount
 * instruction for this file: on x86-64 without -mpopcnt, __builtin_popcountll is a call into
 * a byte-table routine of libgcc, which made this path 1.7x slower on Zen 3. */
static inline int32_t popcount_portable(uint64_t x) {
#if (defined(__x86_64__) || defined(__i386__)) && !defined(__POPCNT__)
    x -= (x >> 1) & 0x5555555555555555u;
    x = (x & 0x3333333333333333u) + ((x >> 2) & 0x3333333333333333u);
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0Fu;
    return (int32_t)((x * 0x0101010101010101u) >> 56);
#else
    return __builtin_popcountll(x);
#endif
}

/* Distance of a query to a row, both as four words; `hardware` (a constant after inlining)
 * selects the POPCNT instruction of the caller's target. */
static inline __attribute__((always_inline)) int32_t distance_of(const uint64_t query[4],
                                                                 const uint64_t row[4],
                                                                 const int hardware) {
    if (hardware) {
        return (int32_t)(__builtin_popcountll(query[0] ^ row[0]) +
                         __builtin_popcountll(query[1] ^ row[1]) +
                         __builtin_popcountll(query[2] ^ row[2]) +
                         __builtin_popcountll(query[3] ^ row[3]));
    }
    return popcount_portable(query[0] ^ row[0]) + popcount_portable(query[1] ^ row[1]) +
           popcount_portable(query[2] ^ row[2]) + popcount_portable(query[3] ^ row[3]);
}

/* `block` queries (a constant after inlining) against rows of a chunk: each row's words are
 * loaded once for all of them, and a query's top-2 is touched only when a row comes nearer
 * than its second (rare: about 2 ln(n) times in n rows of random data), so the branch is
 * well predicted. */
static inline __attribute__((always_inline)) void scan_block(const uint8_t *rows,
                                                             ptrdiff_t row_count,
                                                             int64_t first_row,
                                                             const uint8_t *queries,
                                                             Top2 *state, const int block,
                                                             const int hardware) {
    uint64_t query[SCALAR_BLOCK][4];
    Top2 top[SCALAR_BLOCK];
    for (int b = 0; b < block; b++) {
        for (int w = 0; w < 4; w++) query[b][w] = load_u64(queries + b * DESCRIPTOR_BYTES + w * 8);
        top[b] = state[b];
    }
    const uint8_t *const end = rows + row_count * DESCRIPTOR_BYTES;
    for (const uint8_t *bytes = rows; bytes < end; bytes += DESCRIPTOR_BYTES) {
        const uint64_t row[4] = {load_u64(bytes), load_u64(bytes + 8), load_u64(bytes + 16),
                                 load_u64(bytes + 24)};
        for (int b = 0; b < block; b++) {
            const int32_t distance = distance_of(query[b], row, hardware);
            if (__builtin_expect(distance < top[b].second_distance, 0)) {
                if (distance < top[b].best_distance) {
                    top[b].second_distance = top[b].best_distance;
                    top[b].best_distance = distance;
                    top[b].best_index = first_row + (bytes - rows) / DESCRIPTOR_BYTES;
                } else {
                    top[b].second_distance = distance;
                }
            }
        }
    }
    for (int b = 0; b < block; b++) state[b] = top[b];
}

/* Inlined into each scalar entry point so that it is compiled for that point's target. */
static inline __attribute__((always_inline)) void scan_chunk_scalar_body(
    const uint8_t *rows, ptrdiff_t row_count, int64_t first_row, const uint8_t *queries,
    ptrdiff_t query_count, Top2 *state, const int hardware) {
    const int block = hardware ? SCALAR_BLOCK : PORTABLE_BLOCK;
    ptrdiff_t q = 0;
    for (; q + block <= query_count; q += block) {
        scan_block(rows, row_count, first_row, queries + q * DESCRIPTOR_BYTES, state + q, block,
                   hardware);
    }
    if (block > 4 && query_count - q >= 4) {
        scan_block(rows, row_count, first_row, queries + q * DESCRIPTOR_BYTES, state + q, 4,
                   hardware);
        q += 4;
    }
    if (query_count - q >= 2) {
        scan_block(rows, row_count, first_row, queries + q * DESCRIPTOR_BYTES, state + q, 2,
                   hardware);
        q += 2;
    }
    if (query_count - q >= 1) {
        scan_block(rows, row_count, first_row, queries + q * DESCRIPTOR_BYTES, state + q, 1,
                   hardware);
    }
}

typedef void (*ScanChunkFn)(const uint8_t *rows, ptrdiff_t row_count, int64_t first_row,
                            const uint8_t *queries, ptrdiff_t query_count, Top2 *state);

static void scan_chunk_scalar(const uint8_t *rows, ptrdiff_t row_count, int64_t first_row,
                              const uint8_t *queries, ptrdiff_t query_count, Top2 *state) {
    scan_chunk_scalar_body(rows, row_count, first_row, queries, query_count, state, 0);
}

#ifdef CLOUDVSLAM_X86
__attribute__((target("popcnt"))) static void scan_chunk_popcnt(
    const uint8_t *rows, ptrdiff_t row_count, int64_t first_row, const uint8_t *queries,
    ptrdiff_t query_count, Top2 *state) {
    scan_chunk_scalar_body(rows, row_count, first_row, queries, query_count, state, 1);
}
#endif

/* Per segment, scan chunks of rows for every query, keeping a Top2 each. */
static int run_item_scalar(const WorkItem *item) {
    const HammingProblem *problem = item->problem;
    ScanChunkFn scan_chunk = scan_chunk_scalar;
#ifdef CLOUDVSLAM_X86
    /* The x86 vector paths hand their smallest items to the POPCNT loop, which every CPU
     * with AVX2 or AVX-512 has. */
    if (problem->path != HAMMING_PATH_SCALAR) scan_chunk = scan_chunk_popcnt;
#endif
    const ptrdiff_t query_count = item->query_end - item->query_begin;
    Top2 *state = malloc((size_t)query_count * sizeof(Top2));
    if (state == NULL) return -1;
    const uint8_t *queries = problem->query + item->query_begin * DESCRIPTOR_BYTES;
    for (ptrdiff_t s = item->segment_begin; s < item->segment_end; s++) {
        const int64_t begin = problem->offsets[s], end = problem->offsets[s + 1];
        for (ptrdiff_t q = 0; q < query_count; q++) {
            state[q].best_index = -1;
            state[q].best_distance = NO_DISTANCE;
            state[q].second_distance = NO_DISTANCE;
        }
        for (int64_t first = begin; first < end; first += CHUNK_ROWS) {
            const int64_t rows = min_i64(end - first, CHUNK_ROWS);
            scan_chunk(problem->train + first * DESCRIPTOR_BYTES, (ptrdiff_t)rows, first,
                       queries, query_count, state);
        }
        const ptrdiff_t out = s * problem->query_count + item->query_begin;
        for (ptrdiff_t q = 0; q < query_count; q++) {
            problem->best_index[out + q] = (int32_t)state[q].best_index;
            problem->best_distance[out + q] = state[q].best_distance;
            problem->second_distance[out + q] = state[q].second_distance;
        }
    }
    free(state);
    return 0;
}

/* ---- lane paths (AVX2, NEON): tiles of row pieces ----------------------------------- */

#ifdef CLOUDVSLAM_VECTOR
/* Each vector lane (one query) keeps its top-2 as 32-bit keys distance << 14 | row, the
 * row counted from the start of the piece being scanned: min() on keys orders by distance
 * and then by row, which is the tie rule, with no data-dependent branch. A piece is a whole
 * segment or, in a longer one, a window of at most LANE_TILE_ROWS rows; the pieces of a
 * segment are folded into its outputs in row order, an earlier piece winning ties. */
#define LANE_KEY_ROW_BITS 14
#define LANE_KEY_NONE 0xFFFFFFFFu
/* Consecutive pieces are scanned as a tile of at most this many rows (64 KiB of train, and
 * 128 KiB as AVX2 keeps it): each pass of queries over the tile then reads it from L2 rather
 * than from memory. Also the longest piece, below 1 << LANE_KEY_ROW_BITS. */
#define LANE_TILE_ROWS 2048
#define TILE_MAX_PIECES 256
#define PASS_MAX_LANES 16

typedef struct {
    ptrdiff_t segment;
    int64_t begin, end; /* train rows */
} Piece;

/* How one vector path prepares and scans its data; run_item_lanes drives it. */
typedef struct {
    int lanes;             /* queries per vector register */
    int groups_per_pass;   /* vector groups scanned together; lanes * groups <= 16 */
    size_t group_bytes;    /* bytes of prepared queries per group */
    size_t row_bytes;      /* bytes per prepared train row; 0: rows are used as they are */
    void (*prepare_queries)(const uint8_t *queries, ptrdiff_t query_count, void *groups);
    void (*prepare_rows)(const uint8_t *rows, int64_t row_count, uint8_t *prepared);
    /* Keys of the best and second rows of `row_count` rows, for groups * lanes queries. */
    void (*scan_piece)(const uint8_t *rows, int64_t row_count, const void *groups,
                       int group_count, uint32_t *best_keys, uint32_t *second_keys);
} LanePath;

/* The pieces of the next tile, in row order from *segment / *row (which advance); empty
 * segments yield none. Returns the count, 0 when the item's segments are done. */
static int next_tile(const int64_t *offsets, ptrdiff_t segment_end, int64_t window,
                     ptrdiff_t *segment, int64_t *row, Piece *pieces) {
    int count = 0;
    int64_t rows = 0;
    while (*segment < segment_end && count < TILE_MAX_PIECES) {
        const int64_t end = offsets[*segment + 1];
        if (*row >= end) {
            (*segment)++;
            continue;
        }
        const int64_t piece_end = min_i64(end, *row + window);
        if (count > 0 && rows + piece_end - *row > LANE_TILE_ROWS) break;
        pieces[count++] = (Piece){*segment, *row, piece_end};
        rows += piece_end - *row;
        *row = piece_end;
    }
    return count;
}

/* Decode the keys of `lanes` queries from first_query on and store them into the piece's
 * segment, or merge them with what the earlier pieces of that segment stored. */
static void fold_piece(const HammingProblem *problem, const Piece *piece, ptrdiff_t first_query,
                       ptrdiff_t lanes, const uint32_t *best_keys, const uint32_t *second_keys) {
    const ptrdiff_t out = piece->segment * problem->query_count + first_query;
    const int first_piece = piece->begin == problem->offsets[piece->segment];
    const uint32_t row_mask = (1u << LANE_KEY_ROW_BITS) - 1;
    for (ptrdiff_t lane = 0; lane < lanes; lane++) {
        const int32_t best = (int32_t)(best_keys[lane] >> LANE_KEY_ROW_BITS);
        const int32_t index = (int32_t)(piece->begin + (best_keys[lane] & row_mask));
        const uint32_t next = second_keys[lane] >> LANE_KEY_ROW_BITS; /* none: above 257 */
        const int32_t second = next < NO_DISTANCE ? (int32_t)next : NO_DISTANCE;
        int32_t *best_index = problem->best_index + out + lane;
        int32_t *best_distance = problem->best_distance + out + lane;
        int32_t *second_distance = problem->second_distance + out + lane;
        if (first_piece) {
            *best_index = index;
            *best_distance = best;
            *second_distance = second;
            continue;
        }
        const int32_t old_best = *best_distance, old_second = *second_distance;
        const int32_t larger_best = best > old_best ? best : old_best;
        const int32_t smaller_second = second < old_second ? second : old_second;
        *second_distance = larger_best < smaller_second ? larger_best : smaller_second;
        if (best < old_best) {
            *best_index = index;
            *best_distance = best;
        }
    }
}

static void write_empty_segments(const WorkItem *item) {
    const HammingProblem *problem = item->problem;
    for (ptrdiff_t s = item->segment_begin; s < item->segment_end; s++) {
        if (problem->offsets[s + 1] > problem->offsets[s]) continue;
        const ptrdiff_t out = s * problem->query_count;
        for (ptrdiff_t q = item->query_begin; q < item->query_end; q++) {
            problem->best_index[out + q] = -1;
            problem->best_distance[out + q] = NO_DISTANCE;
            problem->second_distance[out + q] = NO_DISTANCE;
        }
    }
}

/* Per tile: prepare its rows once, then every pass of queries scans each piece of it. */
static int run_item_lanes(const WorkItem *item, const LanePath *path) {
    const HammingProblem *problem = item->problem;
    const ptrdiff_t query_count = item->query_end - item->query_begin;
    const ptrdiff_t group_count = (query_count + path->lanes - 1) / path->lanes;
    const size_t group_bytes = ((size_t)group_count * path->group_bytes + 63) / 64 * 64;
    uint8_t *groups = aligned_alloc(64, group_bytes);
    uint8_t *prepared = path->row_bytes ? aligned_alloc(64, LANE_TILE_ROWS * path->row_bytes)
                                        : NULL;
    if (groups == NULL || (path->row_bytes && prepared == NULL)) {
        free(groups);
        free(prepared);
        return -1;
    }
    path->prepare_queries(problem->query + item->query_begin * DESCRIPTOR_BYTES, query_count,
                          groups);
    write_empty_segments(item);
    const int64_t window = min_i64(problem->window_rows, LANE_TILE_ROWS);
    const size_t row_bytes = path->row_bytes ? path->row_bytes : DESCRIPTOR_BYTES;
    ptrdiff_t segment = item->segment_begin;
    int64_t row = problem->offsets[segment];
    Piece pieces[TILE_MAX_PIECES];
    int piece_count;
    while ((piece_count = next_tile(problem->offsets, item->segment_end, window, &segment, &row,
                                    pieces)) > 0) {
        const int64_t tile_begin = pieces[0].begin;
        const uint8_t *rows = problem->train + tile_begin * DESCRIPTOR_BYTES;
        if (prepared != NULL) {
            path->prepare_rows(rows, pieces[piece_count - 1].end - tile_begin, prepared);
            rows = prepared;
        }
        for (ptrdiff_t group = 0; group < group_count; group += path->groups_per_pass) {
            const int pass_groups = (int)min_i64(path->groups_per_pass, group_count - group);
            const ptrdiff_t first_query = group * path->lanes;
            const ptrdiff_t lanes = min_i64(pass_groups * path->lanes, query_count - first_query);
            for (int i = 0; i < piece_count; i++) {
                uint32_t best_keys[PASS_MAX_LANES], second_keys[PASS_MAX_LANES];
                path->scan_piece(rows + (pieces[i].begin - tile_begin) * row_bytes,
                                 pieces[i].end - pieces[i].begin,
                                 groups + group * path->group_bytes, pass_groups, best_keys,
                                 second_keys);
                fold_piece(problem, &pieces[i], item->query_begin + first_query, lanes,
                           best_keys, second_keys);
            }
        }
    }
    free(groups);
    free(prepared);
    return 0;
}
#endif /* CLOUDVSLAM_VECTOR */

/* ---- AVX2 path ---------------------------------------------------------------------- */

#ifdef CLOUDVSLAM_X86
#define AVX2_TARGET __attribute__((target("avx2")))
/* An empty asm that takes and returns a vector register: the value must exist there, computed,
 * at this point. Without it, GCC's temporary expression replacement (tree-ter) moves the
 * single-use byte adds to the end of the row, which keeps all 32 table lookups alive at once
 * and spills a third of them (164 instead of 127 instructions per row of the 2-group loop). */
#define KEEP_IN_REGISTER(value) __asm__("" : "+x"(value))
#define AVX2_LANES 8
#define AVX2_GROUPS_PER_PASS 2

/* The popcount of a byte is the sum of the popcounts of its two 4-bit halves, each a lookup
 * in a 16-entry table (VPSHUFB). The halves are split ahead of the scan, on both sides (the
 * XOR of halves is the half of the XOR), so the inner loop spends on each 32-bit word of 8
 * queries: 2 XOR, 2 VPSHUFB, 2 byte adds. Per train row and group of 8 queries: 16 XOR,
 * 16 VPSHUFB, 15 VPADDB, then VPMADDUBSW + VPMADDWD add the 4 byte counts of each lane and
 * multiply by 1 << 14 at once (making the key's distance field), VPOR adds the row, and
 * VPMAXUD + 2 VPMINUD keep the top-2: 53 vector operations for 8 pairs. Byte counts stay
 * below 256: at most 8 per byte per word, 64 over 8 words. */
typedef struct {
    __m256i low[8], high[8]; /* word w of the group's 8 queries: low / high 4-bit halves */
} Avx2Group;

static void prepare_queries_avx2(const uint8_t *queries, ptrdiff_t query_count, void *groups) {
    Avx2Group *group = groups;
    for (ptrdiff_t first = 0; first < query_count; first += AVX2_LANES, group++) {
        uint32_t *low = (uint32_t *)group->low, *high = (uint32_t *)group->high;
        for (int word = 0; word < 8; word++) {
            for (int lane = 0; lane < AVX2_LANES; lane++) {
                const ptrdiff_t q = first + lane;
                const uint32_t value =
                    q < query_count ? load_u32(queries + q * DESCRIPTOR_BYTES + word * 4) : 0;
                low[word * AVX2_LANES + lane] = value & 0x0F0F0F0Fu;
                high[word * AVX2_LANES + lane] = (value >> 4) & 0x0F0F0F0Fu;
            }
        }
    }
}

/* Row r of a tile as the scan reads it: 32 bytes of low halves, then 32 of high halves. */
AVX2_TARGET static void prepare_rows_avx2(const uint8_t *rows, int64_t row_count,
                                          uint8_t *prepared) {
    const __m256i nibbles = _mm256_set1_epi8(0x0F);
    for (int64_t r = 0; r < row_count; r++) {
        const __m256i row = _mm256_loadu_si256((const __m256i *)(rows + r * DESCRIPTOR_BYTES));
        __m256i *out = (__m256i *)(prepared + r * 2 * DESCRIPTOR_BYTES);
        _mm256_store_si256(out, _mm256_and_si256(row, nibbles));
        _mm256_store_si256(out + 1, _mm256_and_si256(_mm256_srli_epi16(row, 4), nibbles));
    }
}

/* `groups` (1 or 2, a constant after inlining) groups of 8 queries against prepared rows. */
AVX2_TARGET static inline __attribute__((always_inline)) void scan_piece_avx2_body(
    const uint8_t *rows, int64_t row_count, const Avx2Group *group, const int groups,
    uint32_t *best_keys, uint32_t *second_keys) {
    const __m256i table = _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1,
                                           1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4);
    const __m256i ones = _mm256_set1_epi8(1);
    const __m256i distance_shift = _mm256_set1_epi16(1 << LANE_KEY_ROW_BITS);
    const __m256i one = _mm256_set1_epi32(1);
    __m256i best[AVX2_GROUPS_PER_PASS], second[AVX2_GROUPS_PER_PASS];
    for (int g = 0; g < groups; g++) best[g] = second[g] = _mm256_set1_epi32((int)LANE_KEY_NONE);
    __m256i row_key = _mm256_setzero_si256();
    for (int64_t r = 0; r < row_count; r++, rows += 2 * DESCRIPTOR_BYTES) {
        __m256i count[AVX2_GROUPS_PER_PASS];
        for (int w = 0; w < 8; w++) {
            const __m256i low = _mm256_set1_epi32((int)load_u32(rows + w * 4));
            const __m256i high = _mm256_set1_epi32((int)load_u32(rows + DESCRIPTOR_BYTES + w * 4));
            for (int g = 0; g < groups; g++) {
                const __m256i bits = _mm256_add_epi8(
                    _mm256_shuffle_epi8(table, _mm256_xor_si256(low, group[g].low[w])),
                    _mm256_shuffle_epi8(table, _mm256_xor_si256(high, group[g].high[w])));
                count[g] = w == 0 ? bits : _mm256_add_epi8(count[g], bits);
                KEEP_IN_REGISTER(count[g]);
            }
        }
        for (int g = 0; g < groups; g++) {
            const __m256i pairs = _mm256_maddubs_epi16(count[g], ones);
            const __m256i key =
                _mm256_or_si256(_mm256_madd_epi16(pairs, distance_shift), row_key);
            second[g] = _mm256_min_epu32(second[g], _mm256_max_epu32(best[g], key));
            best[g] = _mm256_min_epu32(best[g], key);
        }
        row_key = _mm256_add_epi32(row_key, one);
    }
    for (int g = 0; g < groups; g++) {
        _mm256_storeu_si256((__m256i *)(best_keys + g * AVX2_LANES), best[g]);
        _mm256_storeu_si256((__m256i *)(second_keys + g * AVX2_LANES), second[g]);
    }
}

AVX2_TARGET static void scan_piece_avx2(const uint8_t *rows, int64_t row_count,
                                        const void *groups, int group_count,
                                        uint32_t *best_keys, uint32_t *second_keys) {
    if (group_count == 2) {
        scan_piece_avx2_body(rows, row_count, groups, 2, best_keys, second_keys);
    } else {
        scan_piece_avx2_body(rows, row_count, groups, 1, best_keys, second_keys);
    }
}

static const LanePath AVX2_PATH = {
    .lanes = AVX2_LANES,
    .groups_per_pass = AVX2_GROUPS_PER_PASS,
    .group_bytes = sizeof(Avx2Group),
    .row_bytes = 2 * DESCRIPTOR_BYTES,
    .prepare_queries = prepare_queries_avx2,
    .prepare_rows = prepare_rows_avx2,
    .scan_piece = scan_piece_avx2,
};

/* ---- AVX-512 VPOPCNTDQ path --------------------------------------------------------- */

#define AVX512_TARGET __attribute__((target("avx512f,avx512vpopcntdq,avx512vbmi2")))

/* Queries are laid out as structure of arrays: group g of 16 queries is 8 zmm registers,
 * register w holding 32-bit word w of the 16 queries. A train row is then compared with 16
 * queries at once by broadcasting its 8 words: 8 XOR, 8 VPOPCNTD and 7 adds give 16
 * distances, one per query lane. Each lane keeps its own top-2 as 32-bit keys
 * (distance << 23 | row - window start): min() on keys orders by distance and then by row,
 * which is the tie rule, with no data-dependent branch. */
#define LANES 16
#define GROUPS_PER_PASS 2
#define KEY_NONE 0xFFFFFFFFu
#define KEY_ROW_BITS 23
/* Consecutive segments are scanned as a tile of at most this many rows (128 KiB): each
 * pass of 32 queries over the tile then reads it from L2 rather than from memory. */
#define TILE_ROWS 4096
#define PREFETCH_BYTES 2048

/* The per-query result of one segment so far: distances 511 (no row yet) clamp to 257. */
typedef struct {
    __m512i best_distance, best_index, second_distance;
} LaneTop2;

/* Scan segment `segment` for `groups` (1 or 2, a constant after inlining) groups of 16
 * queries starting at group `soa` and write the (segment, query) outputs of the
 * `query_count` valid queries. */
AVX512_TARGET static inline __attribute__((always_inline)) void scan_segment_avx512(
    const HammingProblem *problem, ptrdiff_t segment, const uint32_t *soa,
    ptrdiff_t first_query, ptrdiff_t query_count, const int groups) {
    const int64_t begin = problem->offsets[segment], end = problem->offsets[segment + 1];
    const __m512i none_distance = _mm512_set1_epi32(511);
    LaneTop2 top[GROUPS_PER_PASS];
    __m512i query[GROUPS_PER_PASS][8];
    for (int g = 0; g < groups; g++) {
        top[g].best_distance = none_distance;
        top[g].second_distance = none_distance;
        top[g].best_index = _mm512_set1_epi32(-1);
        for (int w = 0; w < 8; w++) query[g][w] = _mm512_load_si512(soa + (g * 8 + w) * LANES);
    }
    const int64_t window_rows = problem->window_rows;
    for (int64_t window = begin; window < end; window += window_rows) {
        const int64_t row_count = end - window < window_rows ? end - window : window_rows;
        __m512i best[GROUPS_PER_PASS], second[GROUPS_PER_PASS];
        for (int g = 0; g < groups; g++) best[g] = second[g] = _mm512_set1_epi32((int)KEY_NONE);
        __m512i row_key = _mm512_setzero_si512();
        const __m512i one = _mm512_set1_epi32(1 << (32 - KEY_ROW_BITS));
        const uint8_t *row = problem->train + window * DESCRIPTOR_BYTES;
        for (int64_t r = 0; r < row_count; r++, row += DESCRIPTOR_BYTES) {
            /* With few queries per pass, rows stream from memory faster than the out-of-order
             * window alone can request them. */
            __builtin_prefetch(row + PREFETCH_BYTES);
            __m512i train[8];
            for (int w = 0; w < 8; w++) train[w] = _mm512_set1_epi32((int)load_u32(row + w * 4));
            for (int g = 0; g < groups; g++) {
                __m512i count[8];
                for (int w = 0; w < 8; w++) {
                    count[w] = _mm512_popcnt_epi32(_mm512_xor_si512(query[g][w], train[w]));
                }
                const __m512i distance = _mm512_add_epi32(
                    _mm512_add_epi32(_mm512_add_epi32(count[0], count[1]),
                                     _mm512_add_epi32(count[2], count[3])),
                    _mm512_add_epi32(_mm512_add_epi32(count[4], count[5]),
                                     _mm512_add_epi32(count[6], count[7])));
                const __m512i key = _mm512_shldi_epi32(distance, row_key, KEY_ROW_BITS);
                second[g] = _mm512_min_epu32(second[g], _mm512_max_epu32(best[g], key));
                best[g] = _mm512_min_epu32(best[g], key);
            }
            row_key = _mm512_add_epi32(row_key, one);
        }
        /* Fold the window into the segment's result; an earlier window wins ties. */
        const __m512i row_mask = _mm512_set1_epi32((1 << KEY_ROW_BITS) - 1);
        const __m512i window_start = _mm512_set1_epi32((int)window);
        for (int g = 0; g < groups; g++) {
            const __m512i distance = _mm512_srli_epi32(best[g], KEY_ROW_BITS);
            const __m512i index =
                _mm512_add_epi32(_mm512_and_si512(best[g], row_mask), window_start);
            const __m512i next = _mm512_srli_epi32(second[g], KEY_ROW_BITS);
            const __mmask16 nearer = _mm512_cmplt_epu32_mask(distance, top[g].best_distance);
            top[g].second_distance = _mm512_min_epu32(
                _mm512_min_epu32(top[g].second_distance, next),
                _mm512_max_epu32(top[g].best_distance, distance));
            top[g].best_index = _mm512_mask_mov_epi32(top[g].best_index, nearer, index);
            top[g].best_distance = _mm512_min_epu32(top[g].best_distance, distance);
        }
    }
    const __m512i no_distance = _mm512_set1_epi32(NO_DISTANCE);
    const ptrdiff_t out = segment * problem->query_count + first_query;
    for (int g = 0; g < groups; g++) {
        const ptrdiff_t lanes = query_count - g * LANES;
        if (lanes <= 0) break;
        const __mmask16 valid =
            lanes >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << lanes) - 1);
        _mm512_mask_storeu_epi32(problem->best_index + out + g * LANES, valid, top[g].best_index);
        _mm512_mask_storeu_epi32(problem->best_distance + out + g * LANES, valid,
                                 _mm512_min_epu32(top[g].best_distance, no_distance));
        _mm512_mask_storeu_epi32(problem->second_distance + out + g * LANES, valid,
                                 _mm512_min_epu32(top[g].second_distance, no_distance));
    }
}

AVX512_TARGET static int run_item_avx512(const WorkItem *item) {
    const HammingProblem *problem = item->problem;
    const ptrdiff_t query_count = item->query_end - item->query_begin;
    const ptrdiff_t group_count = (query_count + LANES - 1) / LANES;
    uint32_t *soa = aligned_alloc(64, (size_t)group_count * 8 * LANES * sizeof(uint32_t));
    if (soa == NULL) return -1;
    transpose_queries(problem->query + item->query_begin * DESCRIPTOR_BYTES, query_count, LANES,
                      soa);
    const int64_t *offsets = problem->offsets;
    for (ptrdiff_t tile = item->segment_begin; tile < item->segment_end;) {
        ptrdiff_t tile_end = tile + 1;
        while (tile_end < item->segment_end &&
               offsets[tile_end + 1] - offsets[tile] <= TILE_ROWS) {
            tile_end++;
        }
        for (ptrdiff_t group = 0; group < group_count; group += GROUPS_PER_PASS) {
            const uint32_t *pass = soa + group * 8 * LANES;
            const ptrdiff_t first_query = item->query_begin + group * LANES;
            const ptrdiff_t pass_queries = query_count - group * LANES;
            for (ptrdiff_t segment = tile; segment < tile_end; segment++) {
                if (group_count - group >= 2) {
                    scan_segment_avx512(problem, segment, pass, first_query, pass_queries, 2);
                } else {
                    scan_segment_avx512(problem, segment, pass, first_query, pass_queries, 1);
                }
            }
        }
        tile = tile_end;
    }
    free(soa);
    return 0;
}
#endif /* CLOUDVSLAM_X86 */

/* ---- NEON path ---------------------------------------------------------------------- */

#ifdef CLOUDVSLAM_NEON
#define NEON_LANES 4
#define NEON_GROUPS_PER_PASS 2

/* The AVX2 design with 4 queries per register and CNT, which counts the bits of each byte
 * directly: per train row and group of 4 queries, 8 EOR, 8 CNT and 7 byte adds, 2 UADDLP
 * (bytes -> halves -> words of each lane), SLI (distance << 14 into the row key), UMAX +
 * 2 UMIN. The queries of a pass stay in 16 of the 32 vector registers. */
static void prepare_queries_neon(const uint8_t *queries, ptrdiff_t query_count, void *groups) {
    transpose_queries(queries, query_count, NEON_LANES, groups);
}

static inline __attribute__((always_inline)) void scan_piece_neon_body(
    const uint8_t *rows, int64_t row_count, const uint32_t *soa, const int groups,
    uint32_t *best_keys, uint32_t *second_keys) {
    uint8x16_t query[NEON_GROUPS_PER_PASS][8];
    uint32x4_t best[NEON_GROUPS_PER_PASS], second[NEON_GROUPS_PER_PASS];
    for (int g = 0; g < groups; g++) {
        for (int w = 0; w < 8; w++) {
            query[g][w] = vreinterpretq_u8_u32(vld1q_u32(soa + (g * 8 + w) * NEON_LANES));
        }
        best[g] = second[g] = vdupq_n_u32(LANE_KEY_NONE);
    }
    uint32x4_t row_key = vdupq_n_u32(0);
    const uint32x4_t one = vdupq_n_u32(1);
    for (int64_t r = 0; r < row_count; r++, rows += DESCRIPTOR_BYTES) {
        uint8x16_t count[NEON_GROUPS_PER_PASS];
        for (int w = 0; w < 8; w++) {
            const uint8x16_t train = vreinterpretq_u8_u32(vdupq_n_u32(load_u32(rows + w * 4)));
            for (int g = 0; g < groups; g++) {
                const uint8x16_t bits = vcntq_u8(veorq_u8(query[g][w], train));
                count[g] = w == 0 ? bits : vaddq_u8(count[g], bits);
            }
        }
        for (int g = 0; g < groups; g++) {
            const uint32x4_t distance = vpaddlq_u16(vpaddlq_u8(count[g]));
            const uint32x4_t key = vsliq_n_u32(row_key, distance, LANE_KEY_ROW_BITS);
            second[g] = vminq_u32(second[g], vmaxq_u32(best[g], key));
            best[g] = vminq_u32(best[g], key);
        }
        row_key = vaddq_u32(row_key, one);
    }
    for (int g = 0; g < groups; g++) {
        vst1q_u32(best_keys + g * NEON_LANES, best[g]);
        vst1q_u32(second_keys + g * NEON_LANES, second[g]);
    }
}

static void scan_piece_neon(const uint8_t *rows, int64_t row_count, const void *groups,
                            int group_count, uint32_t *best_keys, uint32_t *second_keys) {
    if (group_count == 2) {
        scan_piece_neon_body(rows, row_count, groups, 2, best_keys, second_keys);
    } else {
        scan_piece_neon_body(rows, row_count, groups, 1, best_keys, second_keys);
    }
}

static const LanePath NEON_PATH = {
    .lanes = NEON_LANES,
    .groups_per_pass = NEON_GROUPS_PER_PASS,
    .group_bytes = 8 * NEON_LANES * sizeof(uint32_t),
    .row_bytes = 0, /* CNT needs no preparation: the scan reads the train rows */
    .prepare_queries = prepare_queries_neon,
    .prepare_rows = NULL,
    .scan_piece = scan_piece_neon,
};
#endif /* CLOUDVSLAM_NEON */

/* ---- paths, work split and threads -------------------------------------------------- */

const char *hamming_path_name(int path) {
    return path >= 0 && path < HAMMING_PATH_COUNT ? PATH_NAMES[path] : NULL;
}

int hamming_path_from_name(const char *name) {
    for (int path = 0; path < HAMMING_PATH_COUNT; path++) {
        if (strcmp(name, PATH_NAMES[path]) == 0) return path;
    }
    return -1;
}

int hamming_path_supported(int path) {
    switch (path) {
        case HAMMING_PATH_SCALAR:
            return 1;
#ifdef CLOUDVSLAM_X86
        case HAMMING_PATH_POPCNT:
            return __builtin_cpu_supports("popcnt");
        case HAMMING_PATH_AVX2:
            /* libgcc's checks include the OS saving ymm / zmm state (XCR0); the small items go
             * to the POPCNT loop. */
            return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("popcnt");
        case HAMMING_PATH_AVX512:
            return __builtin_cpu_supports("avx512f") &&
                   __builtin_cpu_supports("avx512vpopcntdq") &&
                   __builtin_cpu_supports("avx512vbmi2");
#endif
#ifdef CLOUDVSLAM_NEON
        case HAMMING_PATH_NEON:
            return 1; /* Advanced SIMD is part of every aarch64 CPU */
#endif
        default:
            return 0;
    }
}

int hamming_fastest_path(void) {
    for (int path = HAMMING_PATH_COUNT - 1; path > 0; path--) {
        if (hamming_path_supported(path)) return path;
    }
    return HAMMING_PATH_SCALAR;
}

const char *hamming_check_offsets(const int64_t *offsets, ptrdiff_t segment_count,
                                  int64_t train_count) {
    if (offsets[0] != 0 || offsets[segment_count] != train_count) {
        return "offsets must start at 0 and end at the train row count";
    }
    for (ptrdiff_t s = 0; s < segment_count; s++) {
        if (offsets[s + 1] < offsets[s]) return "offsets must be non-decreasing";
    }
    return NULL;
}

/* Up to this many queries, the scalar loop beats vectors that are mostly empty. AVX-512 on
 * Sapphire Rapids: 1 query 1.5x faster, 2 on par; AVX2 on Zen 3: 4 queries 1.5x faster, 6 on
 * par. NEON is not measured (no aarch64 machine at hand) and takes the AVX-512 value. */
static ptrdiff_t scalar_max_queries(int path) {
    return path == HAMMING_PATH_AVX2 ? 5 : 2;
}

static void run_work_item(WorkItem *item) {
    const ptrdiff_t query_count = item->query_end - item->query_begin;
    if (query_count <= 0 || item->segment_begin >= item->segment_end) return;
    const int path = item->problem->path;
    if (query_count > scalar_max_queries(path)) {
#ifdef CLOUDVSLAM_X86
        if (path == HAMMING_PATH_AVX512) {
            item->failed = run_item_avx512(item) < 0;
            return;
        }
        if (path == HAMMING_PATH_AVX2) {
            item->failed = run_item_lanes(item, &AVX2_PATH) < 0;
            return;
        }
#endif
#ifdef CLOUDVSLAM_NEON
        if (path == HAMMING_PATH_NEON) {
            item->failed = run_item_lanes(item, &NEON_PATH) < 0;
            return;
        }
#endif
    }
    item->failed = run_item_scalar(item) < 0;
}

static void *run_work_item_thread(void *arg) {
    run_work_item((WorkItem *)arg);
    return NULL;
}

/* Split into at most `threads` items. With enough segments, contiguous segment ranges of
 * about equal row counts (each thread writes whole output rows); otherwise query ranges
 * (each thread scans all train rows for its queries). */
static int split_work(const HammingProblem *problem, int threads, WorkItem *items) {
    const ptrdiff_t query_count = problem->query_count;
    const ptrdiff_t segment_count = problem->segment_count;
    const int64_t total_rows = problem->offsets[segment_count];
    int count = 0;
    items[0] = (WorkItem){problem, 0, segment_count, 0, query_count, 0};
    if (threads <= 1 || segment_count * query_count == 0 || total_rows == 0) return 1;
    if (segment_count >= 4 * (ptrdiff_t)threads) {
        /* Cost of a segment: its rows plus a constant for the per-segment setup. */
        const int64_t total_cost = total_rows + 16 * (int64_t)segment_count;
        ptrdiff_t start = 0;
        int64_t cost = 0;
        for (ptrdiff_t s = 0; s < segment_count && count < threads - 1; s++) {
            cost += problem->offsets[s + 1] - problem->offsets[s] + 16;
            if (cost * threads >= total_cost * (count + 1)) {
                items[count++] = (WorkItem){problem, start, s + 1, 0, query_count, 0};
                start = s + 1;
            }
        }
        items[count++] = (WorkItem){problem, start, segment_count, 0, query_count, 0};
        return count;
    }
    /* Query ranges in whole vector passes, so that no lane group is split. */
    ptrdiff_t per_item = (query_count + threads - 1) / threads;
    per_item = (per_item + QUERY_GRANULE - 1) / QUERY_GRANULE * QUERY_GRANULE;
    for (ptrdiff_t begin = 0; begin < query_count; begin += per_item) {
        const ptrdiff_t end = begin + per_item < query_count ? begin + per_item : query_count;
        items[count++] = (WorkItem){problem, 0, segment_count, begin, end, 0};
    }
    return count;
}

int hamming_run(const HammingProblem *problem, int threads) {
    WorkItem items[HAMMING_MAX_THREADS];
    pthread_t handles[HAMMING_MAX_THREADS];
    int started[HAMMING_MAX_THREADS];
    const int count = split_work(problem, threads, items);
    /* Item 0 runs on the calling thread; an item whose thread cannot start runs there too. */
    for (int i = 1; i < count; i++) {
        started[i] = pthread_create(&handles[i], NULL, run_work_item_thread, &items[i]) == 0;
    }
    run_work_item(&items[0]);
    int failed = items[0].failed;
    for (int i = 1; i < count; i++) {
        if (started[i]) {
            pthread_join(handles[i], NULL);
        } else {
            run_work_item(&items[i]);
        }
        failed |= items[i].failed;
    }
    return failed ? -1 : 0;
}
