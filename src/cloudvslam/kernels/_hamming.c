/*
 * Exact 2-nearest-neighbour Hamming matching of 256-bit binary descriptors, per segment.
 *
 * Python interface (see cloudvslam/kernels/native.py, which validates the arrays):
 *
 *   knn2(query, train, offsets, best_index, best_distance, second_distance, threads, path,
 *        window_rows=2**23)
 *       query (Q*32 bytes), train (T*32 bytes), offsets (S+1 int64) are read through the
 *       buffer protocol; the three (S, Q) int32 outputs are written in place. The GIL is
 *       released while computing. `path` is one of the names of supported_paths() or "auto".
 *       window_rows only exists so that tests can reach the AVX-512 window merge.
 *   supported_paths() -> tuple of code-path names this CPU can run, fastest first.
 *
 * Code paths, chosen at run time (the module is compiled without -march so that one binary
 * runs everywhere; vector code is enabled per function with target attributes):
 *   "avx512": AVX-512F + VPOPCNTDQ + VBMI2 (Ice Lake, Sapphire Rapids, Zen 4 and later).
 *             16 queries per zmm register in structure-of-arrays form against one broadcast
 *             train row at a time; every lane keeps a branch-free top-2 (see below).
 *   "popcnt": x86-64 scalar loop compiled for the POPCNT instruction.
 *   "scalar": portable scalar loop with __builtin_popcountll (any CPU).
 *
 * Work is split over `threads` POSIX threads by segment ranges of about equal row counts,
 * or by query ranges when there are few segments; each thread writes disjoint outputs.
 *
 * Tie rule, identical on every path: the best is the lowest-index row among those at the
 * minimal distance (the scalar loops visit rows in increasing order and replace the best only
 * if strictly nearer; the AVX-512 keys order by distance, then by row); the second distance
 * is the second smallest value of the multiset of distances (equal to the best when two rows
 * tie).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* CLOUDVSLAM_PORTABLE_ONLY builds only the portable path, to check it compiles and runs as on
 * a non-x86 CPU. */
#if (defined(__x86_64__) || defined(__i386__)) && !defined(CLOUDVSLAM_PORTABLE_ONLY)
#define CLOUDVSLAM_X86 1
#include <immintrin.h>
#endif

#define DESCRIPTOR_BYTES 32
#define NO_DISTANCE 257
/* Scalar paths: rows scanned per query at a time, 32 KiB, which stay in L1d. */
#define CHUNK_ROWS 1024
/* Work split by queries hands out multiples of this (two AVX-512 groups of 16). */
#define QUERY_GRANULE 32
/* Up to this many queries, the scalar POPCNT loop beats 16-lane vectors that are mostly
 * empty (measured on Sapphire Rapids: 1 query 1.5x faster, 2 queries on par). */
#define SCALAR_MAX_QUERIES 2
#define MAX_THREADS 256
/* The AVX-512 keys hold a row offset of 23 bits (see there). */
#define KEY_ROW_BITS 23
#define MAX_WINDOW_ROWS ((int64_t)1 << KEY_ROW_BITS)

enum { PATH_SCALAR = 0, PATH_POPCNT = 1, PATH_AVX512 = 2, PATH_COUNT = 3 };
static const char *const PATH_NAMES[PATH_COUNT] = {"scalar", "popcnt", "avx512"};

/* Running top-2 of one query within the current segment. */
typedef struct {
    int64_t best_index;
    int32_t best_distance;
    int32_t second_distance;
} Top2;

typedef void (*ScanChunkFn)(const uint8_t *rows, Py_ssize_t row_count, int64_t first_row,
                            const uint8_t *queries, Py_ssize_t query_count, Top2 *state);

typedef struct {
    const uint8_t *query;
    const uint8_t *train;
    const int64_t *offsets;
    int32_t *best_index;
    int32_t *best_distance;
    int32_t *second_distance;
    Py_ssize_t query_count;
    int path;
    int64_t window_rows; /* AVX-512 path: rows per key window, at most MAX_WINDOW_ROWS */
} Problem;

typedef struct {
    const Problem *problem;
    Py_ssize_t segment_begin, segment_end;
    Py_ssize_t query_begin, query_end;
    int failed; /* set when working memory could not be allocated */
} WorkItem;

static inline uint64_t load_word(const uint8_t *bytes) {
    uint64_t word;
    memcpy(&word, bytes, sizeof word); /* buffers need not be 8-byte aligned */
    return word;
}

static inline void top2_push(Top2 *top, int32_t distance, int64_t row) {
    if (distance < top->best_distance) {
        top->second_distance = top->best_distance;
        top->best_distance = distance;
        top->best_index = row;
    } else if (distance < top->second_distance) {
        top->second_distance = distance;
    }
}

/* ---- scalar paths ------------------------------------------------------------------- */

/* Inlined into each scalar entry point so that it is compiled for that point's target. */
static inline __attribute__((always_inline)) void scan_chunk_scalar_body(
    const uint8_t *rows, Py_ssize_t row_count, int64_t first_row, const uint8_t *queries,
    Py_ssize_t query_count, Top2 *state) {
    for (Py_ssize_t q = 0; q < query_count; q++) {
        const uint8_t *query = queries + q * DESCRIPTOR_BYTES;
        const uint64_t q0 = load_word(query), q1 = load_word(query + 8);
        const uint64_t q2 = load_word(query + 16), q3 = load_word(query + 24);
        Top2 top = state[q];
        for (Py_ssize_t r = 0; r < row_count; r++) {
            const uint8_t *row = rows + r * DESCRIPTOR_BYTES;
            const int32_t distance = (int32_t)(__builtin_popcountll(q0 ^ load_word(row)) +
                                               __builtin_popcountll(q1 ^ load_word(row + 8)) +
                                               __builtin_popcountll(q2 ^ load_word(row + 16)) +
                                               __builtin_popcountll(q3 ^ load_word(row + 24)));
            if (distance < top.second_distance) top2_push(&top, distance, first_row + r);
        }
        state[q] = top;
    }
}

static void scan_chunk_scalar(const uint8_t *rows, Py_ssize_t row_count, int64_t first_row,
                              const uint8_t *queries, Py_ssize_t query_count, Top2 *state) {
    scan_chunk_scalar_body(rows, row_count, first_row, queries, query_count, state);
}

#ifdef CLOUDVSLAM_X86
__attribute__((target("popcnt"))) static void scan_chunk_popcnt(
    const uint8_t *rows, Py_ssize_t row_count, int64_t first_row, const uint8_t *queries,
    Py_ssize_t query_count, Top2 *state) {
    scan_chunk_scalar_body(rows, row_count, first_row, queries, query_count, state);
}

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
/* Consecutive segments are scanned as a tile of at most this many rows (128 KiB): each
 * pass of 32 queries over the tile then reads it from L2 rather than from memory. */
#define TILE_ROWS 4096
#define PREFETCH_BYTES 2048

static inline uint32_t load_u32(const uint8_t *bytes) {
    uint32_t word;
    memcpy(&word, bytes, sizeof word);
    return word;
}

/* soa[(group * 8 + word) * 16 + lane] = word `word` of query `group * 16 + lane`, or 0
 * past the last query (those lanes are computed but never stored). */
static void transpose_queries(const uint8_t *queries, Py_ssize_t query_count, uint32_t *soa) {
    const Py_ssize_t group_count = (query_count + LANES - 1) / LANES;
    for (Py_ssize_t group = 0; group < group_count; group++) {
        for (int word = 0; word < 8; word++) {
            for (int lane = 0; lane < LANES; lane++) {
                const Py_ssize_t q = group * LANES + lane;
                soa[(group * 8 + word) * LANES + lane] =
                    q < query_count ? load_u32(queries + q * DESCRIPTOR_BYTES + word * 4) : 0;
            }
        }
    }
}

/* The per-query result of one segment so far: distances 511 (no row yet) clamp to 257. */
typedef struct {
    __m512i best_distance, best_index, second_distance;
} LaneTop2;

/* Scan segment `segment` for `groups` (1 or 2, a constant after inlining) groups of 16
 * queries starting at group `soa` and write the (segment, query) outputs of the
 * `query_count` valid queries. */
AVX512_TARGET static inline __attribute__((always_inline)) void scan_segment_avx512(
    const Problem *problem, Py_ssize_t segment, const uint32_t *soa, Py_ssize_t first_query,
    Py_ssize_t query_count, const int groups) {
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
    const Py_ssize_t out = segment * problem->query_count + first_query;
    for (int g = 0; g < groups; g++) {
        const Py_ssize_t lanes = query_count - g * LANES;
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
    const Problem *problem = item->problem;
    const Py_ssize_t query_count = item->query_end - item->query_begin;
    const Py_ssize_t group_count = (query_count + LANES - 1) / LANES;
    uint32_t *soa = aligned_alloc(64, (size_t)group_count * 8 * LANES * sizeof(uint32_t));
    if (soa == NULL) return -1;
    transpose_queries(problem->query + item->query_begin * DESCRIPTOR_BYTES, query_count, soa);
    const int64_t *offsets = problem->offsets;
    for (Py_ssize_t tile = item->segment_begin; tile < item->segment_end;) {
        Py_ssize_t tile_end = tile + 1;
        while (tile_end < item->segment_end &&
               offsets[tile_end + 1] - offsets[tile] <= TILE_ROWS) {
            tile_end++;
        }
        for (Py_ssize_t group = 0; group < group_count; group += GROUPS_PER_PASS) {
            const uint32_t *pass = soa + group * 8 * LANES;
            const Py_ssize_t first_query = item->query_begin + group * LANES;
            const Py_ssize_t pass_queries = query_count - group * LANES;
            for (Py_ssize_t segment = tile; segment < tile_end; segment++) {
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

static int path_supported(int path) {
    switch (path) {
        case PATH_SCALAR:
            return 1;
#ifdef CLOUDVSLAM_X86
        case PATH_POPCNT:
            return __builtin_cpu_supports("popcnt");
        case PATH_AVX512:
            /* libgcc's check includes the OS saving zmm state (XCR0). */
            return __builtin_cpu_supports("avx512f") &&
                   __builtin_cpu_supports("avx512vpopcntdq") &&
                   __builtin_cpu_supports("avx512vbmi2");
#endif
        default:
            return 0;
    }
}

static ScanChunkFn scalar_function(int path) {
#ifdef CLOUDVSLAM_X86
    if (path == PATH_POPCNT) return scan_chunk_popcnt;
#endif
    (void)path;
    return scan_chunk_scalar;
}

/* ---- work split and threads --------------------------------------------------------- */

/* Scalar paths: per segment, scan chunks of rows for every query, keeping a Top2 each. */
static int run_item_scalar(const WorkItem *item) {
    const Problem *problem = item->problem;
    /* The AVX-512 path hands its smallest items to the POPCNT loop, which every AVX-512 CPU
     * has. */
    const ScanChunkFn scan_chunk =
        scalar_function(problem->path == PATH_AVX512 ? PATH_POPCNT : problem->path);
    const Py_ssize_t query_count = item->query_end - item->query_begin;
    Top2 *state = malloc((size_t)query_count * sizeof(Top2));
    if (state == NULL) return -1;
    const uint8_t *queries = problem->query + item->query_begin * DESCRIPTOR_BYTES;
    for (Py_ssize_t s = item->segment_begin; s < item->segment_end; s++) {
        const int64_t begin = problem->offsets[s], end = problem->offsets[s + 1];
        for (Py_ssize_t q = 0; q < query_count; q++) {
            state[q].best_index = -1;
            state[q].best_distance = NO_DISTANCE;
            state[q].second_distance = NO_DISTANCE;
        }
        for (int64_t first = begin; first < end; first += CHUNK_ROWS) {
            const int64_t rows = end - first < CHUNK_ROWS ? end - first : CHUNK_ROWS;
            scan_chunk(problem->train + first * DESCRIPTOR_BYTES, (Py_ssize_t)rows, first,
                       queries, query_count, state);
        }
        const Py_ssize_t out = s * problem->query_count + item->query_begin;
        for (Py_ssize_t q = 0; q < query_count; q++) {
            problem->best_index[out + q] = (int32_t)state[q].best_index;
            problem->best_distance[out + q] = state[q].best_distance;
            problem->second_distance[out + q] = state[q].second_distance;
        }
    }
    free(state);
    return 0;
}

static void run_work_item(WorkItem *item) {
    const Py_ssize_t query_count = item->query_end - item->query_begin;
    if (query_count <= 0 || item->segment_begin >= item->segment_end) return;
#ifdef CLOUDVSLAM_X86
    if (item->problem->path == PATH_AVX512 && query_count > SCALAR_MAX_QUERIES) {
        item->failed = run_item_avx512(item) < 0;
        return;
    }
#endif
    item->failed = run_item_scalar(item) < 0;
}

static void *run_work_item_thread(void *arg) {
    run_work_item((WorkItem *)arg);
    return NULL;
}

/* Split into at most `threads` items. With enough segments, contiguous segment ranges of
 * about equal row counts (each thread writes whole output rows); otherwise query ranges
 * (each thread scans all train rows for its queries). */
static int split_work(const Problem *problem, Py_ssize_t segment_count, int threads,
                      WorkItem *items) {
    const Py_ssize_t query_count = problem->query_count;
    const int64_t total_rows = problem->offsets[segment_count];
    int count = 0;
    items[0] = (WorkItem){problem, 0, segment_count, 0, query_count, 0};
    if (threads <= 1 || segment_count * query_count == 0 || total_rows == 0) return 1;
    if (segment_count >= 4 * (Py_ssize_t)threads) {
        /* Cost of a segment: its rows plus a constant for the per-segment setup. */
        const int64_t total_cost = total_rows + 16 * (int64_t)segment_count;
        Py_ssize_t start = 0;
        int64_t cost = 0;
        for (Py_ssize_t s = 0; s < segment_count && count < threads - 1; s++) {
            cost += problem->offsets[s + 1] - problem->offsets[s] + 16;
            if (cost * threads >= total_cost * (count + 1)) {
                items[count++] = (WorkItem){problem, start, s + 1, 0, query_count, 0};
                start = s + 1;
            }
        }
        items[count++] = (WorkItem){problem, start, segment_count, 0, query_count, 0};
        return count;
    }
    /* Query ranges in whole AVX-512 passes, so that no lane group is split. */
    Py_ssize_t per_item = (query_count + threads - 1) / threads;
    per_item = (per_item + QUERY_GRANULE - 1) / QUERY_GRANULE * QUERY_GRANULE;
    for (Py_ssize_t begin = 0; begin < query_count; begin += per_item) {
        const Py_ssize_t end = begin + per_item < query_count ? begin + per_item : query_count;
        items[count++] = (WorkItem){problem, 0, segment_count, begin, end, 0};
    }
    return count;
}

/* Runs without the GIL. Returns 0, or -1 if memory ran out. */
static int run_problem(const Problem *problem, Py_ssize_t segment_count, int threads) {
    WorkItem items[MAX_THREADS];
    pthread_t handles[MAX_THREADS];
    int started[MAX_THREADS];
    const int count = split_work(problem, segment_count, threads, items);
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

/* ---- Python bindings ---------------------------------------------------------------- */

static int parse_path(const char *name) {
    if (strcmp(name, "auto") == 0) {
        for (int path = PATH_COUNT - 1; path >= 0; path--) {
            if (path_supported(path)) return path;
        }
        return PATH_SCALAR;
    }
    for (int path = 0; path < PATH_COUNT; path++) {
        if (strcmp(name, PATH_NAMES[path]) == 0) {
            if (!path_supported(path)) {
                PyErr_Format(PyExc_ValueError, "code path '%s' is not supported on this CPU",
                             name);
                return -1;
            }
            return path;
        }
    }
    PyErr_Format(PyExc_ValueError,
                 "unknown code path '%s'; expected 'auto', 'scalar', 'popcnt' or 'avx512'", name);
    return -1;
}

/* Checks that keep the C code memory-safe even if called directly, bypassing native.py. */
static int check_buffers(const Py_buffer *query, const Py_buffer *train, const Py_buffer *offsets,
                         const Py_buffer *outputs[3], Py_ssize_t *query_count,
                         Py_ssize_t *segment_count) {
    if (query->len % DESCRIPTOR_BYTES || train->len % DESCRIPTOR_BYTES) {
        PyErr_SetString(PyExc_ValueError, "query and train must hold whole 32-byte descriptors");
        return -1;
    }
    if (offsets->len % 8 || offsets->len < 8) {
        PyErr_SetString(PyExc_ValueError, "offsets must hold at least one int64");
        return -1;
    }
    *query_count = query->len / DESCRIPTOR_BYTES;
    *segment_count = offsets->len / 8 - 1;
    const Py_ssize_t train_count = train->len / DESCRIPTOR_BYTES;
    if (train_count > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "train has more rows than an int32 index can hold");
        return -1;
    }
    const int64_t *values = offsets->buf;
    if (values[0] != 0 || values[*segment_count] != train_count) {
        PyErr_SetString(PyExc_ValueError, "offsets must start at 0 and end at the train row count");
        return -1;
    }
    for (Py_ssize_t s = 0; s < *segment_count; s++) {
        if (values[s + 1] < values[s]) {
            PyErr_SetString(PyExc_ValueError, "offsets must be non-decreasing");
            return -1;
        }
    }
    const Py_ssize_t cells = *segment_count * *query_count;
    for (int i = 0; i < 3; i++) {
        if (outputs[i]->len != cells * 4) {
            PyErr_SetString(PyExc_ValueError, "each output must hold S * Q int32 values");
            return -1;
        }
    }
    return 0;
}

static PyObject *knn2(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer query, train, offsets, best_index, best_distance, second_distance;
    int threads;
    const char *path_name;
    long long window_rows = MAX_WINDOW_ROWS;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*w*is|L:knn2", &query, &train, &offsets, &best_index,
                          &best_distance, &second_distance, &threads, &path_name,
                          &window_rows)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_buffer *outputs[3] = {&best_index, &best_distance, &second_distance};
    Py_ssize_t query_count, segment_count;
    const int path = parse_path(path_name);
    if (path < 0) goto done;
    if (window_rows < 1 || window_rows > MAX_WINDOW_ROWS) {
        PyErr_Format(PyExc_ValueError, "window_rows must be in 1..%lld",
                     (long long)MAX_WINDOW_ROWS);
        goto done;
    }
    if (threads < 1 || threads > MAX_THREADS) {
        PyErr_Format(PyExc_ValueError, "threads must be in 1..%d, got %d", MAX_THREADS, threads);
        goto done;
    }
    if (check_buffers(&query, &train, &offsets, outputs, &query_count, &segment_count) < 0) {
        goto done;
    }
    /* A private copy: the checked offsets must not change (from another Python thread)
     * while the GIL is released. */
    int64_t *offsets_copy = malloc(offsets.len);
    if (offsets_copy == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    memcpy(offsets_copy, offsets.buf, offsets.len);
    const Problem problem = {query.buf,      train.buf,         offsets_copy,
                             best_index.buf, best_distance.buf, second_distance.buf,
                             query_count,    path,              window_rows};
    int status;
    Py_BEGIN_ALLOW_THREADS;
    status = run_problem(&problem, segment_count, threads);
    Py_END_ALLOW_THREADS;
    free(offsets_copy);
    if (status < 0) {
        PyErr_NoMemory();
        goto done;
    }
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&query);
    PyBuffer_Release(&train);
    PyBuffer_Release(&offsets);
    PyBuffer_Release(&best_index);
    PyBuffer_Release(&best_distance);
    PyBuffer_Release(&second_distance);
    return result;
}

static PyObject *supported_paths(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    PyObject *names = PyList_New(0);
    if (names == NULL) return NULL;
    for (int path = PATH_COUNT - 1; path >= 0; path--) {
        if (!path_supported(path)) continue;
        PyObject *name = PyUnicode_FromString(PATH_NAMES[path]);
        if (name == NULL || PyList_Append(names, name) < 0) {
            Py_XDECREF(name);
            Py_DECREF(names);
            return NULL;
        }
        Py_DECREF(name);
    }
    PyObject *tuple = PyList_AsTuple(names);
    Py_DECREF(names);
    return tuple;
}

static PyMethodDef methods[] = {
    {"knn2", knn2, METH_VARARGS,
     "knn2(query, train, offsets, best_index, best_distance, second_distance, threads, path,\n"
     "     window_rows=2**23)\n"
     "--\n\n"
     "Per-segment exact 2-NN Hamming matching into preallocated (S, Q) int32 buffers.\n"
     "window_rows (for tests) shortens the AVX-512 path's key windows."},
    {"supported_paths", supported_paths, METH_NOARGS,
     "supported_paths()\n--\n\nNames of the code paths this CPU can run, fastest first."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_hamming",
    "Native exact Hamming 2-NN matching of 256-bit descriptors (AVX-512 and scalar paths).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__hamming(void) { return PyModule_Create(&module); }
