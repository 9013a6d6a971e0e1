/*
 * The inner loops of the RGB-D pose and of the depth registration, in C (module
 * cloudvslam._pose_kernels). Each function does one job and computes what the numpy code
 * beside it computes (matching.GuidedMatcher, rgbd_pose.refine_rgbd,
 * registration.DepthRegistration); tests/test_pose_kernels.py checks every path against the
 * pre-optimization code (tests/reference_pose.py): the same matches and registered depth
 * bit for bit, poses to rounding.
 *
 *   register_depth(depth, direction_x, direction_y, direction_z, translation_xyz,
 *                  intrinsics_fxfycxcy, width, height, out)
 *       The z-buffer of DepthRegistration.register, float32 operation for operation like the
 *       numpy code (hence -ffp-contract=off: a fused multiply-add would round differently;
 *       -fno-trapping-math only lets the branch-free loop vectorise).
 *   transform_points(points, transform, out), project_points(points, cam_from_world, fx, fy,
 *                    cx, cy, projected, in_front)
 *       Rigid transform and pinhole projection of (N, 3) points (matching.project_points).
 *   guided_search(projected, in_front, query_uv, query_words, point_words, width, height,
 *                 margin, bound, k, rows, candidates, hamming, nearest, tied, path) -> R
 *       GuidedMatcher's search: for each point projecting near the image, its k nearest
 *       query keypoints closer than `bound` (a grid of the keypoints, not a k-d tree) and
 *       their Hamming distances. `tied` flags the rows where keypoints at equal distances
 *       make the k-d tree's (traversal) order matter; the Python side asks the k-d tree for
 *       those. Paths: "portable" (walks along rows of cells) and "avx2" (3 x 3 cells,
 *       four keypoints at a time), chosen at run time; both give the same rows.
 *   guided_rank(candidates, rows, query_words, point_words, hamming)
 *       Hamming distances of given candidates (the k-d tree's, for the flagged rows).
 *   guided_select(projected, candidates, hamming, rows, query_uv, radius, max_distance,
 *                 width, height, out_rows, out_query) -> M
 *       GuidedMatcher.match's choice among the candidates, one point per keypoint.
 *   rgbd_normal_equations(points, cam_from_world, keypoints_uv, measured, depth_scale,
 *                         weights, usable, fx, fy, cx, cy, pixel_sigma, huber, normal,
 *                         gradient) -> front count
 *       One Gauss-Newton system of refine_rgbd (Huber-weighted (6, 6) normal matrix and
 *       (6,) gradient of the reprojection and depth residuals).
 *   rgbd_refine(points, keypoints_uv, measured, depth_scale, weights, usable, fx, fy, cx,
 *               cy, pixel_sigma, huber, iterations, tolerance, cam_from_world) -> steps
 *       refine_rgbd's iterations without a prior (system, damped solve, left update).
 *
 * The sums of the refinement run in another order than numpy's (and LAPACK's solve is an LU
 * here too), so poses agree to rounding (1e-15), not bit for bit.
 *
 * Arrays come through the buffer protocol, C-contiguous, of the dtypes the Python side
 * makes; outputs are preallocated by the caller. The checks here keep the C code memory-safe
 * when it is called directly; the Python wrappers choose the shapes. Compiled without
 * -march: the AVX2 and popcnt code is enabled per function and chosen at run time.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#endif

/* Hamming distance of two 256-bit descriptors (4 words), by the portable bit-slicing
 * popcount: no popcnt instruction without -march, and this is not the hot loop. */
static inline int32_t popcount64(uint64_t x) {
    x = x - ((x >> 1) & 0x5555555555555555ULL);
    x = (x & 0x3333333333333333ULL) + ((x >> 2) & 0x3333333333333333ULL);
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0FULL;
    return (int32_t)((x * 0x0101010101010101ULL) >> 56);
}

static inline int32_t hamming256(const uint64_t *a, const uint64_t *b) {
    return popcount64(a[0] ^ b[0]) + popcount64(a[1] ^ b[1]) + popcount64(a[2] ^ b[2]) +
           popcount64(a[3] ^ b[3]);
}

static int check_length(const Py_buffer *buffer, Py_ssize_t items, Py_ssize_t item_size,
                        const char *name) {
    if (buffer->len != items * item_size) {
        PyErr_Format(PyExc_ValueError, "%s must hold %zd bytes, got %zd", name,
                     items * item_size, buffer->len);
        return -1;
    }
    return 0;
}

/* ---- depth registration ----------------------------------------------------------- */

/* rintf (round half to even, what np.rint does) of a float, written so that loops of it
 * vectorise without SSE4.1's roundps: adding 2^23 to a magnitude below 2^23 rounds it to
 * an integer (to even on a tie) in the default rounding mode. */
static inline float round_half_even(float value) {
    const float magic = 8388608.0f; /* 2^23 */
    const float magnitude = fabsf(value);
    const float rounded = copysignf((magnitude + magic) - magic, value);
    return magnitude < magic ? rounded : value; /* larger ones (and NaN) are as they are */
}

/* Pixels are projected in blocks (vectorisable: no branches) before the z-buffer takes
 * them one by one. */
#define REGISTER_BLOCK 2048

static void register_rows(const float *depth, const float *direction_x,
                          const float *direction_y, const float *direction_z, Py_ssize_t count,
                          const float translation[3], const float intrinsics[4], int width,
                          int height, float *out) {
    const Py_ssize_t pixels = (Py_ssize_t)width * height;
    for (Py_ssize_t i = 0; i < pixels; i++) out[i] = INFINITY;
    const float width_f = (float)width, height_f = (float)height;
    const float tx = translation[0], ty = translation[1], tz = translation[2];
    const float fx = intrinsics[0], fy = intrinsics[1], cx = intrinsics[2], cy = intrinsics[3];
    int32_t target[REGISTER_BLOCK];
    float camera_depth[REGISTER_BLOCK];
    for (Py_ssize_t block = 0; block < count; block += REGISTER_BLOCK) {
        const int size = (int)(count - block < REGISTER_BLOCK ? count - block : REGISTER_BLOCK);
        const float *z_of = depth + block, *dx = direction_x + block;
        const float *dy = direction_y + block, *dz = direction_z + block;
        for (int i = 0; i < size; i++) {
            const float z = z_of[i];
            /* The numpy code's operations in its order, each rounded to float32; invalid
             * depth (NaN, infinite, <= 0) fails `valid` and every comparison after it. */
            const int valid = (z > 0.0f) & (z < INFINITY);
            const float camera_z = dz[i] * z + tz;
            const float inverse = 1.0f / camera_z;
            const float column = round_half_even((dx[i] * z + tx) * inverse * fx + cx);
            const float row = round_half_even((dy[i] * z + ty) * inverse * fy + cy);
            const int inside = valid & (camera_z > 1e-6f) & (column >= 0.0f) &
                               (column < width_f) & (row >= 0.0f) & (row < height_f);
            /* Converted only where inside (elsewhere they may be NaN or out of range). */
            const int column_index = (int)(inside ? column : 0.0f);
            const int row_index = (int)(inside ? row : 0.0f);
            target[i] = inside ? row_index * width + column_index : -1;
            camera_depth[i] = camera_z;
        }
        /* The z-buffer: the nearest surface that lands on a pixel wins. */
        for (int i = 0; i < size; i++) {
            const int32_t pixel = target[i];
            if (pixel >= 0 && camera_depth[i] < out[pixel]) out[pixel] = camera_depth[i];
        }
    }
    for (Py_ssize_t i = 0; i < pixels; i++) out[i] = isinf(out[i]) ? NAN : out[i];
}

static PyObject *register_depth(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer depth, direction_x, direction_y, direction_z, out;
    float translation[3], intrinsics[4];
    int width, height;
    if (!PyArg_ParseTuple(args, "y*y*y*y*(fff)(ffff)iiw*:register_depth", &depth, &direction_x,
                          &direction_y, &direction_z, &translation[0], &translation[1],
                          &translation[2], &intrinsics[0], &intrinsics[1], &intrinsics[2],
                          &intrinsics[3], &width, &height, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t count = depth.len / (Py_ssize_t)sizeof(float);
    if (width < 0 || height < 0 || (long long)width * height > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "width and height must be in 0..2^31 pixels");
        goto done;
    }
    if (check_length(&depth, count, sizeof(float), "depth") < 0 ||
        check_length(&direction_x, count, sizeof(float), "direction_x") < 0 ||
        check_length(&direction_y, count, sizeof(float), "direction_y") < 0 ||
        check_length(&direction_z, count, sizeof(float), "direction_z") < 0 ||
        check_length(&out, (Py_ssize_t)width * height, sizeof(float), "out") < 0) {
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS;
    register_rows(depth.buf, direction_x.buf, direction_y.buf, direction_z.buf, count,
                  translation, intrinsics, width, height, out.buf);
    Py_END_ALLOW_THREADS;
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&depth);
    PyBuffer_Release(&direction_x);
    PyBuffer_Release(&direction_y);
    PyBuffer_Release(&direction_z);
    PyBuffer_Release(&out);
    return result;
}

/* ---- guided matching: projection -------------------------------------------------- */

static void transform_rows(const double *points, Py_ssize_t count, const double *m,
                           double *out) {
    for (Py_ssize_t i = 0; i < count; i++) {
        const double *w = points + 3 * i;
        out[3 * i] = w[0] * m[0] + w[1] * m[1] + w[2] * m[2] + m[3];
        out[3 * i + 1] = w[0] * m[4] + w[1] * m[5] + w[2] * m[6] + m[7];
        out[3 * i + 2] = w[0] * m[8] + w[1] * m[9] + w[2] * m[10] + m[11];
    }
}

static PyObject *transform_points(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer points, pose, out;
    if (!PyArg_ParseTuple(args, "y*y*w*:transform_points", &points, &pose, &out)) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t count = points.len / (Py_ssize_t)(3 * sizeof(double));
    if (check_length(&points, 3 * count, sizeof(double), "points") < 0 ||
        check_length(&pose, 16, sizeof(double), "transform") < 0 ||
        check_length(&out, 3 * count, sizeof(double), "out") < 0) {
        goto done;
    }
    transform_rows(points.buf, count, pose.buf, out.buf);
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&points);
    PyBuffer_Release(&pose);
    PyBuffer_Release(&out);
    return result;
}

static void project_rows(const double *points, Py_ssize_t count, const double *m, double fx,
                         double fy, double cx, double cy, double *projected, uint8_t *in_front) {
    for (Py_ssize_t i = 0; i < count; i++) {
        const double *w = points + 3 * i;
        const double x = w[0] * m[0] + w[1] * m[1] + w[2] * m[2] + m[3];
        const double y = w[0] * m[4] + w[1] * m[5] + w[2] * m[6] + m[7];
        const double z = w[0] * m[8] + w[1] * m[9] + w[2] * m[10] + m[11];
        const int front = z > 1e-6;
        const double safe = front ? z : 1.0;
        projected[2 * i] = fx * x / safe + cx;
        projected[2 * i + 1] = fy * y / safe + cy;
        in_front[i] = (uint8_t)front;
    }
}

static PyObject *project_points(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer points, pose, projected, in_front;
    double fx, fy, cx, cy;
    if (!PyArg_ParseTuple(args, "y*y*ddddw*w*:project_points", &points, &pose, &fx, &fy, &cx,
                          &cy, &projected, &in_front)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t count = in_front.len;
    if (check_length(&points, 3 * count, sizeof(double), "points") < 0 ||
        check_length(&pose, 16, sizeof(double), "cam_from_world") < 0 ||
        check_length(&projected, 2 * count, sizeof(double), "projected") < 0) {
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS;
    project_rows(points.buf, count, pose.buf, fx, fy, cx, cy, projected.buf, in_front.buf);
    Py_END_ALLOW_THREADS;
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&points);
    PyBuffer_Release(&pose);
    PyBuffer_Release(&projected);
    PyBuffer_Release(&in_front);
    return result;
}

/* ---- guided matching: the candidate search ------------------------------------------ */

/* Query keypoints in a grid of square cells, stored row of cells by row of cells and, within
 * a row, sorted by x: the keypoints of row r are a strip sorted by x, and cell (c, r) starts
 * that strip's keypoints with x from its left edge on. A keypoint's row (column) is
 * floor((y - origin) / cell), clamped to the grid: monotone, and a clamped keypoint lies
 * beyond its cell, never nearer than the cell's bounds say. */
typedef struct {
    double origin_x, origin_y, cell;
    Py_ssize_t columns, rows;
    int32_t *start; /* rows * columns + 1 */
    double *x, *y;
    Py_ssize_t *index;
} Grid;

#define GRID_PADDING 8

static Py_ssize_t cell_of(double value, double origin, double cell, Py_ssize_t count) {
    const double index = floor((value - origin) / cell);
    if (!(index >= 0.0)) return 0; /* below, or NaN */
    if (index >= (double)(count - 1)) return count - 1;
    return (Py_ssize_t)index;
}

static void grid_free(Grid *grid) {
    free(grid->start);
    free(grid->x);
    free(grid->y);
    free(grid->index);
}

static int grid_build(Grid *grid, const double *uv, Py_ssize_t count, double low_x,
                      double low_y, double high_x, double high_y, double cell) {
    grid->origin_x = low_x;
    grid->origin_y = low_y;
    grid->cell = cell;
    grid->columns = (Py_ssize_t)ceil((high_x - low_x) / cell) + 1;
    grid->rows = (Py_ssize_t)ceil((high_y - low_y) / cell) + 1;
    const Py_ssize_t cells = grid->columns * grid->rows;
    grid->start = calloc((size_t)cells + 1, sizeof(int32_t));
    /* Padded: the vector path loads four keypoints at a time past a run's end. */
    grid->x = calloc((size_t)count + GRID_PADDING, sizeof(double));
    grid->y = calloc((size_t)count + GRID_PADDING, sizeof(double));
    grid->index = calloc((size_t)count + GRID_PADDING, sizeof(Py_ssize_t));
    Py_ssize_t *cell_of_keypoint = malloc(((size_t)count + 1) * sizeof(Py_ssize_t));
    int32_t *fill = malloc(((size_t)cells + 1) * sizeof(int32_t));
    if (count > INT32_MAX || grid->start == NULL || grid->x == NULL || grid->y == NULL ||
        grid->index == NULL || cell_of_keypoint == NULL || fill == NULL) {
        free(cell_of_keypoint);
        free(fill);
        return -1;
    }
    for (Py_ssize_t i = 0; i < count; i++) {
        const Py_ssize_t column = cell_of(uv[2 * i], low_x, cell, grid->columns);
        const Py_ssize_t row = cell_of(uv[2 * i + 1], low_y, cell, grid->rows);
        cell_of_keypoint[i] = row * grid->columns + column;
        grid->start[cell_of_keypoint[i] + 1]++;
    }
    for (Py_ssize_t c = 0; c < cells; c++) grid->start[c + 1] += grid->start[c];
    memcpy(fill, grid->start, (size_t)cells * sizeof(int32_t));
    for (Py_ssize_t i = 0; i < count; i++) {
        /* Insertion by x into the cell (a cell holds a keypoint or two). */
        const Py_ssize_t cell_index = cell_of_keypoint[i];
        Py_ssize_t j = fill[cell_index]++;
        const double x = uv[2 * i];
        while (j > grid->start[cell_index] && grid->x[j - 1] > x) {
            grid->x[j] = grid->x[j - 1];
            grid->y[j] = grid->y[j - 1];
            grid->index[j] = grid->index[j - 1];
            j--;
        }
        grid->x[j] = x;
        grid->y[j] = uv[2 * i + 1];
        grid->index[j] = i;
    }
    free(fill);
    free(cell_of_keypoint);
    return 0;
}

typedef struct {
    double squared;
    Py_ssize_t index;
} Neighbour;

static inline int nearer(double squared, Py_ssize_t index, const Neighbour *other) {
    return squared < other->squared || (squared == other->squared && index < other->index);
}

/* The nearest found so far: a list sorted by (squared distance, index), with room for
 * `capacity`, of keypoints closer than the bound. */
typedef struct {
    Neighbour *list;
    int size, capacity;
    double bound_squared;
} Nearest;

/* A keypoint further than this (squared) can neither join the list nor tie with its last. */
static inline double nearest_limit(const Nearest *nearest) {
    return nearest->size == nearest->capacity ? nearest->list[nearest->capacity - 1].squared
                                              : nearest->bound_squared;
}

static inline void nearest_offer(Nearest *nearest, double squared, Py_ssize_t index) {
    if (!(squared < nearest->bound_squared)) return;
    Neighbour *list = nearest->list;
    int position = nearest->size;
    if (position == nearest->capacity) {
        if (!nearer(squared, index, &list[position - 1])) return;
        position--;
    } else {
        nearest->size++;
    }
    while (position > 0 && nearer(squared, index, &list[position - 1])) {
        list[position] = list[position - 1];
        position--;
    }
    list[position].squared = squared;
    list[position].index = index;
}

/* Offers the keypoints of one row of cells, outwards from the cell of u, while they can
 * still be near enough: along each walk |x - u| only grows (once x passes u), and
 * fl(dx^2) <= fl(dx^2 + dy^2). */
static void scan_row(const Grid *grid, Py_ssize_t row, Py_ssize_t column, double u, double v,
                     Nearest *nearest) {
    const int32_t *start = grid->start + row * grid->columns;
    const Py_ssize_t first = start[0], last = start[grid->columns], middle = start[column];
    for (Py_ssize_t j = middle; j < last; j++) {
        const double dx = grid->x[j] - u;
        if (dx > 0.0 && dx * dx > nearest_limit(nearest)) break;
        const double dy = grid->y[j] - v;
        nearest_offer(nearest, dx * dx + dy * dy, grid->index[j]);
    }
    for (Py_ssize_t j = middle - 1; j >= first; j--) {
        const double dx = grid->x[j] - u;
        if (dx * dx > nearest_limit(nearest)) break;
        const double dy = grid->y[j] - v;
        nearest_offer(nearest, dx * dx + dy * dy, grid->index[j]);
    }
}

/* A margin far above the rounding of the cell bounds (1e-13 pixels), far below any
 * distance that matters: a row is skipped only when it is clearly too far. */
#define ROW_SLACK_PX 1e-6

/* Whether every keypoint of a row of cells `gap` pixels away (or more) is too far. */
static inline int row_too_far(double gap, const Nearest *nearest) {
    const double clear = gap - ROW_SLACK_PX;
    return clear > 0.0 && clear * clear > nearest_limit(nearest);
}

/* The `capacity` nearest keypoints closer than `bound` to (u, v), nearest first (then the
 * lowest index): its own row of cells, then the rows above and below, nearer first, until
 * no further row can hold a keypoint nearer than the last one kept, or as near. */
static int nearest_keypoints(const Grid *grid, double u, double v, double bound,
                             Neighbour *list, int capacity) {
    Nearest nearest = {list, 0, capacity, bound * bound};
    const Py_ssize_t column = cell_of(u, grid->origin_x, grid->cell, grid->columns);
    const Py_ssize_t centre = cell_of(v, grid->origin_y, grid->cell, grid->rows);
    scan_row(grid, centre, column, u, v, &nearest);
    int up = 1, down = 1;
    for (Py_ssize_t step = 1; up || down; step++) {
        if (up) {
            const Py_ssize_t row = centre - step;
            const double gap = v - (grid->origin_y + (double)(row + 1) * grid->cell);
            if (row < 0 || row_too_far(gap, &nearest)) {
                up = 0;
            } else {
                scan_row(grid, row, column, u, v, &nearest);
            }
        }
        if (down) {
            const Py_ssize_t row = centre + step;
            const double gap = grid->origin_y + (double)row * grid->cell - v;
            if (row >= grid->rows || row_too_far(gap, &nearest)) {
                down = 0;
            } else {
                scan_row(grid, row, column, u, v, &nearest);
            }
        }
    }
    return nearest.size;
}

/* Hamming distances of one point's descriptor to k candidate keypoints (10000: none). */
static void hamming_row_portable(const int64_t *candidates, int k, const uint64_t *query_words,
                                 const uint64_t *point, int32_t *hamming) {
    for (int j = 0; j < k; j++) {
        const int64_t q = candidates[j];
        hamming[j] = q < 0 ? 10000 : hamming256(query_words + 4 * q, point);
    }
}

#if (defined(__GNUC__) || defined(__clang__)) && (defined(__x86_64__) || defined(__i386__))
#define HAVE_POPCNT_PATH 1
__attribute__((target("popcnt"))) static void hamming_row_popcnt(const int64_t *candidates, int k,
                                                                 const uint64_t *query_words,
                                                                 const uint64_t *point,
                                                                 int32_t *hamming) {
    for (int j = 0; j < k; j++) {
        const int64_t q = candidates[j];
        if (q < 0) {
            hamming[j] = 10000;
            continue;
        }
        const uint64_t *query = query_words + 4 * q;
        hamming[j] = (int32_t)(__builtin_popcountll(query[0] ^ point[0]) +
                               __builtin_popcountll(query[1] ^ point[1]) +
                               __builtin_popcountll(query[2] ^ point[2]) +
                               __builtin_popcountll(query[3] ^ point[3]));
    }
}
#endif

typedef void (*HammingRow)(const int64_t *, int, const uint64_t *, const uint64_t *, int32_t *);

/* The popcnt instruction where the CPU has it (chosen at run time: no -march), else the
 * portable popcount; both give the same distances. */
static HammingRow hamming_row(void) {
#ifdef HAVE_POPCNT_PATH
    __builtin_cpu_init();
    if (__builtin_cpu_supports("popcnt")) return hamming_row_popcnt;
#endif
    return hamming_row_portable;
}

typedef struct {
    const double *projected;
    const uint8_t *in_front;
    const double *query_uv;
    const uint64_t *query_words;
    const uint64_t *point_words;
    Py_ssize_t point_count, query_count;
    double width, height, margin, bound;
    int k;
    int64_t *rows;
    int64_t *candidates;
    int32_t *hamming;
    int64_t *nearest;
    uint8_t *tied;
    int path;
} Search;

/* Side of a grid cell (pixels): a few keypoints wide, so that the walks stop soon; the
 * vector path's (it scans every cell within the bound) a little smaller. */
#define SEARCH_CELL_PX 8.0
#define VECTOR_CELL_PX 7.0

/* The k nearest keypoints of a point, nearest first, and whether the k-th and the (k+1)-th
 * nearest are equally far (which of them the k-d tree keeps is its own affair). */
typedef struct {
    int size, cutoff_tie;
} Found;

/* The portable path: walks along rows of cells (nearest_keypoints). */
static Found nearest_walk(const Grid *grid, double u, double v, double bound, int k,
                          Neighbour *list) {
    const int size = nearest_keypoints(grid, u, v, bound, list, k + 1);
    const Found found = {size < k ? size : k, size > k && list[k - 1].squared == list[k].squared};
    return found;
}

#if (defined(__GNUC__) || defined(__clang__)) && defined(__x86_64__)
#include <immintrin.h>
#define HAVE_AVX2_PATH 1

/* compress_lanes[mask]: the permutation (of eight 32-bit halves) that moves the 64-bit lanes
 * set in a 4-bit mask to the front, in order; lanes_set[mask]: how many are set. */
static int32_t compress_lanes[16][8];
static const int lanes_set[16] = {0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4};

static void fill_compress_lanes(void) {
    for (int mask = 0; mask < 16; mask++) {
        int out = 0;
        for (int lane = 0; lane < 4; lane++) {
            if (!(mask & (1 << lane))) continue;
            compress_lanes[mask][2 * out] = 2 * lane;
            compress_lanes[mask][2 * out + 1] = 2 * lane + 1;
            out++;
        }
        for (; out < 4; out++) {
            compress_lanes[mask][2 * out] = 0;
            compress_lanes[mask][2 * out + 1] = 1;
        }
    }
}

/* Appends the (squared distance, keypoint) of values[0..count) below `limit` (AVX2, four at
 * a time; the buffers have room for four more). */
__attribute__((target("avx2"))) static int compress_below(const double *squared_in,
                                                           const int64_t *index_in,
                                                           Py_ssize_t count, double limit,
                                                           double *squared_out,
                                                           int64_t *index_out, int n) {
    const __m256d below = _mm256_set1_pd(limit);
    for (Py_ssize_t j = 0; j < count; j += 4) {
        const __m256d squared = _mm256_loadu_pd(squared_in + j);
        int mask = _mm256_movemask_pd(_mm256_cmp_pd(squared, below, _CMP_LT_OQ));
        if (count - j < 4) mask &= (1 << (count - j)) - 1;
        const __m256i order = _mm256_loadu_si256((const __m256i *)compress_lanes[mask]);
        _mm256_storeu_pd(squared_out + n, _mm256_castps_pd(_mm256_permutevar8x32_ps(
                                              _mm256_castpd_ps(squared), order)));
        _mm256_storeu_si256((__m256i *)(index_out + n),
                            _mm256_permutevar8x32_epi32(
                                _mm256_loadu_si256((const __m256i *)(index_in + j)), order));
        n += lanes_set[mask];
    }
    return n;
}

/* Up to this many candidates are ranked at once, without thresholds first. */
#define SMALL_POOL 16

/* Scratch of the vector path, each with room for every keypoint and some padding. */
typedef struct {
    double *squared, *pool_squared;
    int64_t *index, *pool_index;
    int *rank;
} Scratch;

/* The squared distances (and keypoints) of every keypoint within the bound of (u, v), from
 * the cells around it (AVX2, four at a time); how many. */
__attribute__((target("avx2"))) static int gather_within(const Grid *grid, double u, double v,
                                                        double bound,
                                                        const Scratch *scratch) {
    /* The cells that can hold a keypoint within the bound (cell_of is monotone). */
    const Py_ssize_t first_column = cell_of(u - bound, grid->origin_x, grid->cell, grid->columns);
    const Py_ssize_t last_column = cell_of(u + bound, grid->origin_x, grid->cell, grid->columns);
    const Py_ssize_t first_row = cell_of(v - bound, grid->origin_y, grid->cell, grid->rows);
    const Py_ssize_t last_row = cell_of(v + bound, grid->origin_y, grid->cell, grid->rows);
    const __m256d point_u = _mm256_set1_pd(u), point_v = _mm256_set1_pd(v);
    int n = 0;
    for (Py_ssize_t r = first_row; r <= last_row; r++) {
        const Py_ssize_t first = grid->start[r * grid->columns + first_column];
        const Py_ssize_t last = grid->start[r * grid->columns + last_column + 1];
        double squared[4];
        for (Py_ssize_t j = first; j < last; j += 4) {
            const __m256d dx = _mm256_sub_pd(_mm256_loadu_pd(grid->x + j), point_u);
            const __m256d dy = _mm256_sub_pd(_mm256_loadu_pd(grid->y + j), point_v);
            /* dx * dx + dy * dy, rounded as the scalar code rounds it (no fused add). */
            _mm256_storeu_pd(squared, _mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)));
            n = compress_below(squared, (const int64_t *)grid->index + j,
                               last - j < 4 ? last - j : 4, bound * bound, scratch->squared,
                               scratch->index, n);
        }
    }
    return n;
}

/* A limit that keeps the k + 1 nearest of n candidates and few more: the smallest of the
 * thresholds bound^2 m / 8 below which k + 1 lie (infinity: keep all). */
__attribute__((target("avx2"))) static double pool_limit(const Scratch *scratch, int n, int k,
                                                        double bound) {
    if (n <= k + 1 || n <= SMALL_POOL) return INFINITY;
    const double bound_squared = bound * bound;
    for (int i = 0; i < 4; i++) scratch->squared[n + i] = INFINITY;
    __m256i below[7];
    __m256d thresholds[7];
    for (int m = 0; m < 7; m++) {
        below[m] = _mm256_setzero_si256();
        thresholds[m] = _mm256_set1_pd(bound_squared * (m + 1) / 8.0);
    }
    for (int j = 0; j < n; j += 4) {
        const __m256d squared = _mm256_loadu_pd(scratch->squared + j);
        for (int m = 0; m < 7; m++) {
            below[m] = _mm256_sub_epi64(below[m], _mm256_castpd_si256(_mm256_cmp_pd(
                                                      squared, thresholds[m], _CMP_LT_OQ)));
        }
    }
    for (int m = 0; m < 7; m++) {
        int64_t lanes[4];
        _mm256_storeu_si256((__m256i *)lanes, below[m]);
        if (lanes[0] + lanes[1] + lanes[2] + lanes[3] >= k + 1) {
            return bound_squared * (m + 1) / 8.0;
        }
    }
    return INFINITY;
}

/* The k nearest of a pool, by rank (how many of the pool are nearer): rank r to slot r, the
 * next of equal rank (equal distance) to r + 1, and so on. */
__attribute__((target("avx2"))) static Found place_nearest(const Scratch *scratch, int pool,
                                                          int k, Neighbour *list) {
    Found found = {0, 0};
    for (int i = 0; i < 4; i++) scratch->pool_squared[pool + i] = INFINITY;
    int members = 0;
    for (int i = 0; i < pool; i++) {
        const __m256d distance = _mm256_set1_pd(scratch->pool_squared[i]);
        __m256i nearer = _mm256_setzero_si256();
        for (int j = 0; j < pool; j += 4) {
            nearer = _mm256_sub_epi64(nearer, _mm256_castpd_si256(_mm256_cmp_pd(
                                                  _mm256_loadu_pd(scratch->pool_squared + j),
                                                  distance, _CMP_LT_OQ)));
        }
        const __m128i halves = _mm_add_epi64(_mm256_castsi256_si128(nearer),
                                             _mm256_extracti128_si256(nearer, 1));
        scratch->rank[i] = (int)(_mm_cvtsi128_si64(halves) + _mm_extract_epi64(halves, 1));
        members += scratch->rank[i] < k;
    }
    /* More than k within the k nearest distances: the k-th and the (k+1)-th tie. */
    found.cutoff_tie = members > k;
    found.size = members < k ? members : k;
    int equal_before[64];
    for (int rank = 0; rank < k; rank++) equal_before[rank] = 0;
    int placed = 0;
    for (int i = 0; i < pool && placed < found.size; i++) {
        const int rank = scratch->rank[i];
        if (rank >= k) continue;
        int slot = rank + equal_before[rank]++;
        if (found.cutoff_tie) slot = placed; /* flagged: any k of them */
        if (slot >= found.size) continue;
        list[slot].squared = scratch->pool_squared[i];
        list[slot].index = (Py_ssize_t)scratch->pool_index[i];
        placed++;
    }
    return found;
}

/* The vector path (AVX2): every keypoint within the bound, then a pool of the nearest of
 * them (below a threshold that keeps k + 1), ranked. Equal distances are ordered by their
 * place in the pool, not by index: where that could matter the row is flagged. */
__attribute__((target("avx2"))) static Found nearest_avx2(const Grid *grid, double u, double v,
                                                         double bound, int k,
                                                         const Scratch *scratch,
                                                         Neighbour *list) {
    const int n = gather_within(grid, u, v, bound, scratch);
    if (n == 0) {
        const Found none = {0, 0};
        return none;
    }
    const double limit = pool_limit(scratch, n, k, bound);
    const int pool = compress_below(scratch->squared, scratch->index, n, limit,
                                    scratch->pool_squared, scratch->pool_index, 0);
    return place_nearest(scratch, pool, k, list);
}
#endif

/* Whether the k-d tree could answer a row differently: its order of keypoints at equal
 * distances is that of its traversal, not the index. That matters where the k-th and the
 * (k+1)-th nearest are equally far (which of them is kept), where the two nearest are (which
 * is the nearest), or where two kept ones are equally far and equally close in descriptor
 * space (which of them is chosen); elsewhere equal distances come with different scores and
 * the order does not matter. */
static int tie_matters(const Neighbour *nearest, Found found, const int32_t *hamming) {
    if (found.cutoff_tie) return 1;
    /* Which is the nearest (the choice's fallback when nothing is in reach). */
    if (found.size > 1 && nearest[0].squared == nearest[1].squared) return 1;
    for (int j = 1; j < found.size; j++) {
        for (int i = j - 1; i >= 0 && nearest[i].squared == nearest[j].squared; i--) {
            if (hamming[i] == hamming[j]) return 1;
        }
    }
    return 0;
}

/* Orders a row's candidates by Hamming distance, stably (the nearer first on equal
 * distance), so that the choice can stop at the first candidate it cannot take. Eight (the
 * default) go through a sorting network on keys hamming * 64 + slot, unique and so stable,
 * without branches (insertion sort mispredicts on every other step); other counts by
 * insertion. */
static void sort_by_hamming(int64_t *candidates, int32_t *hamming, int k) {
    if (k == 8) {
        static const int network[19][2] = {{0, 2}, {1, 3}, {4, 6}, {5, 7}, {0, 4}, {1, 5}, {2, 6},
                                           {3, 7}, {0, 1}, {2, 3}, {4, 5}, {6, 7}, {2, 4}, {3, 5},
                                           {1, 4}, {3, 6}, {1, 2}, {3, 4}, {5, 6}};
        int32_t key[8];
        int64_t slot_of[8];
        for (int j = 0; j < 8; j++) {
            key[j] = hamming[j] * 64 + j;
            slot_of[j] = candidates[j];
        }
        for (int c = 0; c < 19; c++) {
            const int32_t low = key[network[c][0]], high = key[network[c][1]];
            key[network[c][0]] = low < high ? low : high;
            key[network[c][1]] = low < high ? high : low;
        }
        for (int j = 0; j < 8; j++) {
            candidates[j] = slot_of[key[j] & 63];
            hamming[j] = key[j] >> 6;
        }
        return;
    }
    for (int j = 1; j < k; j++) {
        const int64_t candidate = candidates[j];
        const int32_t distance = hamming[j];
        int i = j;
        while (i > 0 && hamming[i - 1] > distance) {
            candidates[i] = candidates[i - 1];
            hamming[i] = hamming[i - 1];
            i--;
        }
        candidates[i] = candidate;
        hamming[i] = distance;
    }
}

/* Code paths of the search: the portable walk, and AVX2 where the CPU has it. */
enum { SEARCH_PORTABLE = 1, SEARCH_AVX2 = 2 };

static int avx2_supported(void) {
#ifdef HAVE_AVX2_PATH
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2");
#else
    return 0;
#endif
}

/* Rows found, or -1 when out of memory. */
static Py_ssize_t run_search(const Search *s) {
    Grid grid;
    const double reach = s->margin + s->bound;
    const double cell = s->path == SEARCH_AVX2 ? VECTOR_CELL_PX : SEARCH_CELL_PX;
    if (grid_build(&grid, s->query_uv, s->query_count, -reach, -reach, s->width + reach,
                   s->height + reach, cell) < 0) {
        grid_free(&grid);
        return -1;
    }
#ifdef HAVE_AVX2_PATH
    const size_t room = (size_t)s->query_count + GRID_PADDING;
    Scratch scratch = {malloc(room * sizeof(double)), malloc(room * sizeof(double)),
                       malloc(room * sizeof(int64_t)), malloc(room * sizeof(int64_t)),
                       malloc(room * sizeof(int))};
    if (scratch.squared == NULL || scratch.pool_squared == NULL || scratch.index == NULL ||
        scratch.pool_index == NULL || scratch.rank == NULL) {
        free(scratch.squared);
        free(scratch.pool_squared);
        free(scratch.index);
        free(scratch.pool_index);
        free(scratch.rank);
        grid_free(&grid);
        return -1;
    }
#endif
    const HammingRow hamming_of = hamming_row();
    Neighbour nearest[65]; /* k + 1 for the walk */
    Py_ssize_t found_rows = 0;
    for (Py_ssize_t p = 0; p < s->point_count; p++) {
        const double u = s->projected[2 * p], v = s->projected[2 * p + 1];
        if (!(s->in_front[p] && u >= -s->margin && u < s->width + s->margin &&
              v >= -s->margin && v < s->height + s->margin)) {
            continue;
        }
#ifdef HAVE_AVX2_PATH
        const Found found = s->path == SEARCH_AVX2
                                ? nearest_avx2(&grid, u, v, s->bound, s->k, &scratch, nearest)
                                : nearest_walk(&grid, u, v, s->bound, s->k, nearest);
#else
        const Found found = nearest_walk(&grid, u, v, s->bound, s->k, nearest);
#endif
        if (found.size == 0) continue; /* no keypoint near: it cannot match later either */
        int64_t *candidates = s->candidates + found_rows * s->k;
        int32_t *hamming = s->hamming + found_rows * s->k;
        for (int j = 0; j < s->k; j++) candidates[j] = j < found.size ? nearest[j].index : -1;
        s->nearest[found_rows] = nearest[0].index;
        hamming_of(candidates, s->k, s->query_words, s->point_words + 4 * p, hamming);
        s->tied[found_rows] = (uint8_t)tie_matters(nearest, found, hamming);
        sort_by_hamming(candidates, hamming, s->k);
        s->rows[found_rows] = p;
        found_rows++;
    }
#ifdef HAVE_AVX2_PATH
    free(scratch.squared);
    free(scratch.pool_squared);
    free(scratch.index);
    free(scratch.pool_index);
    free(scratch.rank);
#endif
    grid_free(&grid);
    return found_rows;
}

/* The code path of a name ("auto": the fastest this CPU runs), or 0 with a Python error
 * set. The search and the refinement have the same two. */
static int path_of(const char *name) {
    if (strcmp(name, "auto") == 0) return avx2_supported() ? SEARCH_AVX2 : SEARCH_PORTABLE;
    if (strcmp(name, "portable") == 0) return SEARCH_PORTABLE;
    if (strcmp(name, "avx2") == 0) {
        if (avx2_supported()) return SEARCH_AVX2;
        PyErr_SetString(PyExc_ValueError, "the avx2 path is not supported on this CPU");
        return 0;
    }
    PyErr_Format(PyExc_ValueError, "unknown code path '%s'; expected auto, avx2 or portable",
                 name);
    return 0;
}

static PyObject *search_paths(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return avx2_supported() ? Py_BuildValue("(ss)", "avx2", "portable")
                            : Py_BuildValue("(s)", "portable");
}

static PyObject *guided_rank(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer candidates, rows, query_words, point_words, hamming;
    if (!PyArg_ParseTuple(args, "w*y*y*y*w*:guided_rank", &candidates, &rows, &query_words,
                          &point_words, &hamming)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t count = rows.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t queries = query_words.len / (4 * (Py_ssize_t)sizeof(uint64_t));
    const Py_ssize_t points = point_words.len / (4 * (Py_ssize_t)sizeof(uint64_t));
    const Py_ssize_t k = count > 0 ? candidates.len / (count * (Py_ssize_t)sizeof(int64_t)) : 1;
    if (k < 1 || k > 64 || check_length(&rows, count, sizeof(int64_t), "rows") < 0 ||
        check_length(&candidates, count * k, sizeof(int64_t), "candidates") < 0 ||
        check_length(&hamming, count * k, sizeof(int32_t), "hamming") < 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "k must be in 1..64");
        goto done;
    }
    int64_t *candidate = candidates.buf;
    const int64_t *row = rows.buf;
    for (Py_ssize_t i = 0; i < count * k; i++) {
        if (candidate[i] >= queries) {
            PyErr_SetString(PyExc_ValueError, "a candidate is not a query keypoint");
            goto done;
        }
    }
    for (Py_ssize_t r = 0; r < count; r++) {
        if (row[r] < 0 || row[r] >= points) {
            PyErr_SetString(PyExc_ValueError, "a row is not a point");
            goto done;
        }
    }
    const HammingRow hamming_of = hamming_row();
    for (Py_ssize_t r = 0; r < count; r++) {
        int32_t *distances = (int32_t *)hamming.buf + r * k;
        hamming_of(candidate + r * k, (int)k, query_words.buf,
                   (const uint64_t *)point_words.buf + 4 * row[r], distances);
        sort_by_hamming(candidate + r * k, distances, (int)k);
    }
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&candidates);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&query_words);
    PyBuffer_Release(&point_words);
    PyBuffer_Release(&hamming);
    return result;
}

static PyObject *guided_search(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer projected, in_front, query_uv, query_words, point_words, rows, candidates,
        hamming, nearest, tied;
    double width, height, margin, bound;
    int k;
    const char *path_name = "auto";
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*ddddiw*w*w*w*w*|s:guided_search", &projected,
                          &in_front, &query_uv, &query_words, &point_words, &width, &height,
                          &margin, &bound, &k, &rows, &candidates, &hamming, &nearest, &tied,
                          &path_name)) {
        return NULL;
    }
    PyObject *result = NULL;
    const int path = path_of(path_name);
    if (path == 0) goto done;
    const Py_ssize_t points = in_front.len, queries = query_uv.len / (2 * sizeof(double));
    if (k < 1 || k > 64 || !(bound > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "k must be in 1..64 and bound positive");
        goto done;
    }
    if (check_length(&projected, 2 * points, sizeof(double), "projected") < 0 ||
        check_length(&query_uv, 2 * queries, sizeof(double), "query_uv") < 0 ||
        check_length(&query_words, 4 * queries, sizeof(uint64_t), "query_words") < 0 ||
        check_length(&point_words, 4 * points, sizeof(uint64_t), "point_words") < 0 ||
        check_length(&rows, points, sizeof(int64_t), "rows") < 0 ||
        check_length(&candidates, points * k, sizeof(int64_t), "candidates") < 0 ||
        check_length(&hamming, points * k, sizeof(int32_t), "hamming") < 0 ||
        check_length(&nearest, points, sizeof(int64_t), "nearest") < 0 ||
        check_length(&tied, points, 1, "tied") < 0) {
        goto done;
    }
    const Search search = {
        .projected = projected.buf,
        .in_front = in_front.buf,
        .query_uv = query_uv.buf,
        .query_words = query_words.buf,
        .point_words = point_words.buf,
        .point_count = points,
        .query_count = queries,
        .width = width,
        .height = height,
        .margin = margin,
        .bound = bound,
        .k = k,
        .rows = rows.buf,
        .candidates = candidates.buf,
        .hamming = hamming.buf,
        .nearest = nearest.buf,
        .tied = tied.buf,
        .path = path,
    };
    Py_ssize_t found;
    Py_BEGIN_ALLOW_THREADS;
    found = run_search(&search);
    Py_END_ALLOW_THREADS;
    if (found < 0) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyLong_FromSsize_t(found);
done:
    PyBuffer_Release(&projected);
    PyBuffer_Release(&in_front);
    PyBuffer_Release(&query_uv);
    PyBuffer_Release(&query_words);
    PyBuffer_Release(&point_words);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&candidates);
    PyBuffer_Release(&hamming);
    PyBuffer_Release(&nearest);
    PyBuffer_Release(&tied);
    return result;
}

/* ---- guided matching: the choice among the candidates --------------------------------- */

typedef struct {
    const double *projected;
    const int64_t *candidates;
    const int32_t *hamming;
    const int64_t *rows;
    const double *query_uv;
    Py_ssize_t row_count, query_count;
    int k;
    double radius, width, height;
    long long max_distance;
    int64_t *out_rows;
    int64_t *out_query;
} Selection;

/* Matches written, or -1 when out of memory. */
static Py_ssize_t run_select(const Selection *s) {
    /* Per row: its best candidate; per keypoint: the position of the row that takes it. */
    int64_t *chosen = malloc(((size_t)s->row_count + 1) * sizeof(int64_t));
    int32_t *best_hamming = malloc(((size_t)s->row_count + 1) * sizeof(int32_t));
    Py_ssize_t *owner = malloc(((size_t)s->query_count + 1) * sizeof(Py_ssize_t));
    if (chosen == NULL || best_hamming == NULL || owner == NULL) {
        free(chosen);
        free(best_hamming);
        free(owner);
        return -1;
    }
    for (Py_ssize_t q = 0; q < s->query_count; q++) owner[q] = -1;
    const double scale = 2.0 * s->radius;
    /* Squared distances clearly within or beyond the radius, whatever the rounding (a
     * relative margin of 1e-9 against errors of a few 1e-16); between them hypot decides. */
    const double within_squared = s->radius * s->radius * (1.0 - 1e-9);
    const double beyond_squared = s->radius * s->radius * (1.0 + 1e-9);
    for (Py_ssize_t r = 0; r < s->row_count; r++) {
        chosen[r] = -1;
        const double u = s->projected[2 * r], v = s->projected[2 * r + 1];
        if (!(u >= 0.0 && u < s->width && v >= 0.0 && v < s->height)) continue;
        const int64_t *candidates = s->candidates + r * s->k;
        const int32_t *hamming = s->hamming + r * s->k;
        /* The candidates come by Hamming distance (stably): the best descriptor within the
         * radius wins; among equal descriptors the smallest score hamming + d / (2 radius)
         * (the nearer keypoint), the first on an equal score, as argmin picks. The pixel
         * term is below 1, so no candidate of a larger Hamming distance can win. */
        int choice = -1;
        double best_score = INFINITY;
        for (int j = 0; j < s->k; j++) {
            const int64_t q = candidates[j];
            if (q < 0 || q >= s->query_count) break; /* the missing ones come last */
            if (choice >= 0 && hamming[j] > hamming[choice]) break;
            const double dx = s->query_uv[2 * q] - u, dy = s->query_uv[2 * q + 1] - v;
            const double squared = dx * dx + dy * dy;
            if (squared > beyond_squared) continue;
            const double distance = hypot(dx, dy);
            if (squared > within_squared && !(distance <= s->radius)) continue;
            const double score = (double)hamming[j] + distance / scale;
            if (score < best_score) {
                best_score = score;
                choice = j;
            }
        }
        if (choice < 0 || hamming[choice] > s->max_distance) continue;
        const int64_t q = candidates[choice];
        chosen[r] = q;
        best_hamming[r] = hamming[choice];
        /* Each keypoint is used once: the closest descriptor, then the lowest row. */
        if (owner[q] < 0 || best_hamming[r] < best_hamming[owner[q]]) owner[q] = r;
    }
    Py_ssize_t written = 0;
    for (Py_ssize_t r = 0; r < s->row_count; r++) {
        if (chosen[r] >= 0 && owner[chosen[r]] == r) {
            s->out_rows[written] = s->rows[r];
            s->out_query[written] = chosen[r];
            written++;
        }
    }
    free(chosen);
    free(best_hamming);
    free(owner);
    return written;
}

static PyObject *guided_select(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer projected, candidates, hamming, rows, query_uv, out_rows, out_query;
    double radius, width, height;
    long long max_distance;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*dLddw*w*:guided_select", &projected, &candidates,
                          &hamming, &rows, &query_uv, &radius, &max_distance, &width, &height,
                          &out_rows, &out_query)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t count = rows.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t queries = query_uv.len / (2 * sizeof(double));
    const Py_ssize_t k = count > 0 ? candidates.len / (count * (Py_ssize_t)sizeof(int64_t)) : 1;
    if (k < 1 || k > INT32_MAX || max_distance >= 10000) {
        PyErr_SetString(PyExc_ValueError, "need k >= 1 and max_distance < 10000");
        goto done;
    }
    if (check_length(&rows, count, sizeof(int64_t), "rows") < 0 ||
        check_length(&projected, 2 * count, sizeof(double), "projected") < 0 ||
        check_length(&candidates, count * k, sizeof(int64_t), "candidates") < 0 ||
        check_length(&hamming, count * k, sizeof(int32_t), "hamming") < 0 ||
        check_length(&query_uv, 2 * queries, sizeof(double), "query_uv") < 0 ||
        check_length(&out_rows, count, sizeof(int64_t), "out_rows") < 0 ||
        check_length(&out_query, count, sizeof(int64_t), "out_query") < 0) {
        goto done;
    }
    const Selection selection = {
        .projected = projected.buf,
        .candidates = candidates.buf,
        .hamming = hamming.buf,
        .rows = rows.buf,
        .query_uv = query_uv.buf,
        .row_count = count,
        .query_count = queries,
        .k = (int)k,
        .radius = radius,
        .width = width,
        .height = height,
        .max_distance = max_distance,
        .out_rows = out_rows.buf,
        .out_query = out_query.buf,
    };
    Py_ssize_t written;
    Py_BEGIN_ALLOW_THREADS;
    written = run_select(&selection);
    Py_END_ALLOW_THREADS;
    if (written < 0) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyLong_FromSsize_t(written);
done:
    PyBuffer_Release(&projected);
    PyBuffer_Release(&candidates);
    PyBuffer_Release(&hamming);
    PyBuffer_Release(&rows);
    PyBuffer_Release(&query_uv);
    PyBuffer_Release(&out_rows);
    PyBuffer_Release(&out_query);
    return result;
}

/* ---- the RGB-D Gauss-Newton system ------------------------------------------------------ */

typedef struct {
    const double *points;
    const double *pose; /* (4, 4) row-major cam_from_world */
    const double *keypoints_uv;
    const double *measured;
    const double *depth_scale;
    const double *weights;
    const uint8_t *usable;
    Py_ssize_t count;
    double fx, fy, cx, cy, pixel_sigma, huber;
    int vector; /* the AVX2 path */
} NormalProblem;

static inline double huber_weight(double magnitude, double huber) {
    /* np.maximum(magnitude, 1e-12): NaN stays NaN. */
    return magnitude <= huber ? 1.0
                              : huber / (isnan(magnitude) || magnitude > 1e-12 ? magnitude : 1e-12);
}

/* The sums of the normal equations: the 20 entries of the upper triangle that can be
 * nonzero (n34 cannot: u does not depend on t_y nor v on t_x), then the 6 of the gradient. */
#define SUM_COUNT 26
static const int sum_row[20] = {0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 4, 4, 5};
static const int sum_column[20] = {0, 1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 2, 3, 4, 5, 3, 5, 4, 5, 5};

/* Adds the terms of correspondences begin..end to the sums; returns how many lie in front.
 * The Jacobian rows have zeros (u does not depend on t_y, v not on t_x, z not on omega_z,
 * t_x, t_y): the sums skip them (they would add exact zeros). */
static Py_ssize_t accumulate_range(const NormalProblem *p, Py_ssize_t begin, Py_ssize_t end,
                                   double sums[SUM_COUNT]) {
    double n00 = 0.0, n01 = 0.0, n02 = 0.0, n03 = 0.0, n04 = 0.0, n05 = 0.0, n11 = 0.0;
    double n12 = 0.0, n13 = 0.0, n14 = 0.0, n15 = 0.0, n22 = 0.0, n23 = 0.0, n24 = 0.0;
    double n25 = 0.0, n33 = 0.0, n35 = 0.0, n44 = 0.0, n45 = 0.0, n55 = 0.0;
    double g0 = 0.0, g1 = 0.0, g2 = 0.0, g3 = 0.0, g4 = 0.0, g5 = 0.0;
    const double *m = p->pose;
    const double variance = p->pixel_sigma * p->pixel_sigma;
    Py_ssize_t front = 0;
    for (Py_ssize_t i = begin; i < end; i++) {
        if (!p->usable[i]) continue;
        const double *w = p->points + 3 * i;
        const double x = w[0] * m[0] + w[1] * m[1] + w[2] * m[2] + m[3];
        const double y = w[0] * m[4] + w[1] * m[5] + w[2] * m[6] + m[7];
        const double z = w[0] * m[8] + w[1] * m[9] + w[2] * m[10] + m[11];
        if (!(z > 1e-3)) continue;
        front++;
        const double inverse = 1.0 / z;
        const double a = p->fx * inverse, b = p->fy * inverse;
        const double c = -a * x * inverse, e = -b * y * inverse;
        const double residual_u =
            (p->fx * x * inverse + p->cx - p->keypoints_uv[2 * i]) / p->pixel_sigma;
        const double residual_v =
            (p->fy * y * inverse + p->cy - p->keypoints_uv[2 * i + 1]) / p->pixel_sigma;
        const double scale_z = p->depth_scale[i];
        const double error_z = z - p->measured[i];
        const double residual_z = error_z * scale_z;
        /* Jacobians of (u, v, z) under a left perturbation exp([omega, t]) of the pose:
         * u = (y c, z a - x c, -y a, a, 0, c), v = (y e - z b, -x e, x b, 0, b, e),
         * z = (y, -x, 0, 0, 0, 1). */
        const double u0 = y * c, u1 = z * a - x * c, u2 = -y * a, u3 = a, u5 = c;
        const double v0 = y * e - z * b, v1 = -x * e, v2 = x * b, v4 = b, v5 = e;
        const double z0 = y, z1 = -x, z5 = 1.0;
        /* The reprojection error as numpy's hypot, but by sqrt (hypot is slow): they differ
         * by an ulp at most, and the Huber weight is continuous at its threshold. */
        const double weight_huber_uv = huber_weight(
            sqrt(residual_u * residual_u + residual_v * residual_v), p->huber);
        const double weight_uv = weight_huber_uv * p->weights[i] / variance;
        const double weight_z =
            huber_weight(fabs(residual_z), p->huber) * p->weights[i] * (scale_z * scale_z);
        const double wu0 = u0 * weight_uv, wu1 = u1 * weight_uv, wu2 = u2 * weight_uv;
        const double wu3 = u3 * weight_uv, wu5 = u5 * weight_uv;
        const double wv0 = v0 * weight_uv, wv1 = v1 * weight_uv, wv2 = v2 * weight_uv;
        const double wv4 = v4 * weight_uv, wv5 = v5 * weight_uv;
        const double wz0 = z0 * weight_z, wz1 = z1 * weight_z, wz5 = z5 * weight_z;
        const double target_u = residual_u * p->pixel_sigma, target_v = residual_v * p->pixel_sigma;
        n00 += wu0 * u0 + wv0 * v0 + wz0 * z0;
        n01 += wu0 * u1 + wv0 * v1 + wz0 * z1;
        n02 += wu0 * u2 + wv0 * v2;
        n03 += wu0 * u3;
        n04 += wv0 * v4;
        n05 += wu0 * u5 + wv0 * v5 + wz0 * z5;
        n11 += wu1 * u1 + wv1 * v1 + wz1 * z1;
        n12 += wu1 * u2 + wv1 * v2;
        n13 += wu1 * u3;
        n14 += wv1 * v4;
        n15 += wu1 * u5 + wv1 * v5 + wz1 * z5;
        n22 += wu2 * u2 + wv2 * v2;
        n23 += wu2 * u3;
        n24 += wv2 * v4;
        n25 += wu2 * u5 + wv2 * v5;
        n33 += wu3 * u3;
        n35 += wu3 * u5;
        n44 += wv4 * v4;
        n45 += wv4 * v5;
        n55 += wu5 * u5 + wv5 * v5 + wz5 * z5;
        g0 += wu0 * target_u + wv0 * target_v + wz0 * error_z;
        g1 += wu1 * target_u + wv1 * target_v + wz1 * error_z;
        g2 += wu2 * target_u + wv2 * target_v;
        g3 += wu3 * target_u;
        g4 += wv4 * target_v;
        g5 += wu5 * target_u + wv5 * target_v + wz5 * error_z;
    }
    const double found[SUM_COUNT] = {n00, n01, n02, n03, n04, n05, n11, n12, n13,
                                     n14, n15, n22, n23, n24, n25, n33, n35, n44,
                                     n45, n55, g0,  g1,  g2,  g3,  g4,  g5};
    for (int s = 0; s < SUM_COUNT; s++) sums[s] += found[s];
    return front;
}

#ifdef HAVE_AVX2_PATH
/* Four correspondences' Jacobian rows, weights and residuals (AVX2): the same operations in
 * the same order as accumulate_range, lane by lane. Lanes not in front compute on a
 * harmless point and weigh zero. */
typedef struct {
    __m256d ju[6], jv[6], jz[6];
    __m256d weight_uv, weight_z, target_u, target_v, error_z;
    int in_front; /* a lane mask */
} Terms;

__attribute__((target("avx2"))) static Terms terms_of_four(const NormalProblem *p,
                                                          Py_ssize_t i) {
    Terms terms;
    const double *m = p->pose, *w = p->points + 3 * i, *uv = p->keypoints_uv + 2 * i;
    const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0);
    const __m256d sign = _mm256_set1_pd(-0.0), sigma = _mm256_set1_pd(p->pixel_sigma);
    const __m256d fx = _mm256_set1_pd(p->fx), fy = _mm256_set1_pd(p->fy);
    const __m256d wx = _mm256_set_pd(w[9], w[6], w[3], w[0]);
    const __m256d wy = _mm256_set_pd(w[10], w[7], w[4], w[1]);
    const __m256d wz = _mm256_set_pd(w[11], w[8], w[5], w[2]);
#define ROW(k)                                                                            \
    _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(wx, _mm256_set1_pd(m[k])),   \
                                              _mm256_mul_pd(wy, _mm256_set1_pd(m[k + 1]))), \
                                _mm256_mul_pd(wz, _mm256_set1_pd(m[k + 2]))),             \
                  _mm256_set1_pd(m[k + 3]))
    __m256d x = ROW(0), y = ROW(4), z = ROW(8);
#undef ROW
    int32_t usable_bytes;
    memcpy(&usable_bytes, p->usable + i, sizeof(usable_bytes));
    const __m256i usable = _mm256_cmpgt_epi64(
        _mm256_cvtepu8_epi64(_mm_cvtsi32_si128(usable_bytes)), _mm256_setzero_si256());
    const __m256d in_front = _mm256_and_pd(
        _mm256_castsi256_pd(usable), _mm256_cmp_pd(z, _mm256_set1_pd(1e-3), _CMP_GT_OQ));
    terms.in_front = _mm256_movemask_pd(in_front);
    x = _mm256_blendv_pd(zero, x, in_front);
    y = _mm256_blendv_pd(zero, y, in_front);
    z = _mm256_blendv_pd(one, z, in_front);
    const __m256d inverse = _mm256_div_pd(one, z);
    const __m256d a = _mm256_mul_pd(fx, inverse), b = _mm256_mul_pd(fy, inverse);
    const __m256d c = _mm256_mul_pd(_mm256_mul_pd(_mm256_xor_pd(a, sign), x), inverse);
    const __m256d e = _mm256_mul_pd(_mm256_mul_pd(_mm256_xor_pd(b, sign), y), inverse);
    const __m256d ku = _mm256_set_pd(uv[6], uv[4], uv[2], uv[0]);
    const __m256d kv = _mm256_set_pd(uv[7], uv[5], uv[3], uv[1]);
    const __m256d cx = _mm256_set1_pd(p->cx), cy = _mm256_set1_pd(p->cy);
    const __m256d residual_u = _mm256_div_pd(
        _mm256_sub_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(fx, x), inverse), cx), ku), sigma);
    const __m256d residual_v = _mm256_div_pd(
        _mm256_sub_pd(_mm256_add_pd(_mm256_mul_pd(_mm256_mul_pd(fy, y), inverse), cy), kv), sigma);
    const __m256d scale_z = _mm256_loadu_pd(p->depth_scale + i);
    terms.error_z = _mm256_sub_pd(z, _mm256_loadu_pd(p->measured + i));
    const __m256d residual_z = _mm256_mul_pd(terms.error_z, scale_z);
    const __m256d ju[6] = {_mm256_mul_pd(y, c),
                           _mm256_sub_pd(_mm256_mul_pd(z, a), _mm256_mul_pd(x, c)),
                           _mm256_mul_pd(_mm256_xor_pd(y, sign), a), a, zero, c};
    const __m256d jv[6] = {_mm256_sub_pd(_mm256_mul_pd(y, e), _mm256_mul_pd(z, b)),
                           _mm256_mul_pd(_mm256_xor_pd(x, sign), e), _mm256_mul_pd(x, b), zero, b,
                           e};
    const __m256d jz[6] = {y, _mm256_xor_pd(x, sign), zero, zero, zero, one};
    memcpy(terms.ju, ju, sizeof(ju));
    memcpy(terms.jv, jv, sizeof(jv));
    memcpy(terms.jz, jz, sizeof(jz));
    /* huber_weight: 1 within the threshold, else huber / max(magnitude, 1e-12), NaN
     * staying NaN (maxpd returns its second operand when either is NaN). */
    const __m256d huber = _mm256_set1_pd(p->huber), tiny = _mm256_set1_pd(1e-12);
#define HUBER(magnitude)                                                        \
    _mm256_blendv_pd(_mm256_div_pd(huber, _mm256_max_pd(tiny, magnitude)), one, \
                     _mm256_cmp_pd(magnitude, huber, _CMP_LE_OQ))
    const __m256d magnitude_uv = _mm256_sqrt_pd(_mm256_add_pd(
        _mm256_mul_pd(residual_u, residual_u), _mm256_mul_pd(residual_v, residual_v)));
    const __m256d weights = _mm256_loadu_pd(p->weights + i);
    const __m256d variance = _mm256_set1_pd(p->pixel_sigma * p->pixel_sigma);
    terms.weight_uv = _mm256_blendv_pd(
        zero, _mm256_div_pd(_mm256_mul_pd(HUBER(magnitude_uv), weights), variance), in_front);
    const __m256d magnitude_z = _mm256_andnot_pd(sign, residual_z);
    terms.weight_z = _mm256_blendv_pd(
        zero,
        _mm256_mul_pd(_mm256_mul_pd(HUBER(magnitude_z), weights), _mm256_mul_pd(scale_z, scale_z)),
        in_front);
#undef HUBER
    terms.target_u = _mm256_mul_pd(residual_u, sigma);
    terms.target_v = _mm256_mul_pd(residual_v, sigma);
    return terms;
}

/* accumulate_range four correspondences at a time (AVX2), sums per lane (so they add up in
 * another order: the results agree to rounding). */
__attribute__((target("avx2"))) static Py_ssize_t accumulate_range_avx2(
    const NormalProblem *p, Py_ssize_t begin, Py_ssize_t end, double sums[SUM_COUNT]) {
    __m256d total[SUM_COUNT];
    for (int s = 0; s < SUM_COUNT; s++) total[s] = _mm256_setzero_pd();
    Py_ssize_t front = 0;
    for (Py_ssize_t i = begin; i + 4 <= end; i += 4) {
        const Terms terms = terms_of_four(p, i);
        if (terms.in_front == 0) continue;
        front += lanes_set[terms.in_front];
        __m256d wu[6], wv[6], wz[6];
        for (int r = 0; r < 6; r++) {
            wu[r] = _mm256_mul_pd(terms.ju[r], terms.weight_uv);
            wv[r] = _mm256_mul_pd(terms.jv[r], terms.weight_uv);
            wz[r] = _mm256_mul_pd(terms.jz[r], terms.weight_z);
        }
        /* Each term as the scalar code adds it (wu * u + wv * v + wz * z); the zero entries
         * add exact zeros for finite values, as the scalar code's skipped terms would. */
        for (int s = 0; s < 20; s++) {
            const int r = sum_row[s], col = sum_column[s];
            const __m256d term = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(wu[r], terms.ju[col]),
                                                             _mm256_mul_pd(wv[r], terms.jv[col])),
                                               _mm256_mul_pd(wz[r], terms.jz[col]));
            total[s] = _mm256_add_pd(total[s], term);
        }
        for (int r = 0; r < 6; r++) {
            const __m256d term =
                _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(wu[r], terms.target_u),
                                            _mm256_mul_pd(wv[r], terms.target_v)),
                              _mm256_mul_pd(wz[r], terms.error_z));
            total[20 + r] = _mm256_add_pd(total[20 + r], term);
        }
    }
    for (int s = 0; s < SUM_COUNT; s++) {
        double lanes[4];
        _mm256_storeu_pd(lanes, total[s]);
        sums[s] += (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
    }
    return front;
}
#endif

/* The normal matrix (6 x 6) and gradient (6) of all correspondences: four at a time with
 * AVX2 where the path allows, the rest one by one. */
static Py_ssize_t accumulate_normal(const NormalProblem *p, double normal[36],
                                    double gradient[6]) {
    double sums[SUM_COUNT] = {0.0};
    Py_ssize_t front = 0, done = 0;
#ifdef HAVE_AVX2_PATH
    if (p->vector) {
        done = p->count - p->count % 4;
        front += accumulate_range_avx2(p, 0, done, sums);
    }
#endif
    front += accumulate_range(p, done, p->count, sums);
    for (int i = 0; i < 36; i++) normal[i] = 0.0;
    for (int s = 0; s < 20; s++) {
        normal[6 * sum_row[s] + sum_column[s]] = normal[6 * sum_column[s] + sum_row[s]] = sums[s];
    }
    for (int r = 0; r < 6; r++) gradient[r] = sums[20 + r];
    return front;
}

/* The buffers of one correspondence problem, as the wrappers below parse them. */
typedef struct {
    Py_buffer points, pose, keypoints_uv, measured, depth_scale, weights, usable;
} ProblemBuffers;

/* Checks the buffers' lengths against usable's and points the problem at them; -1 with the
 * exception set if one does not fit. */
static int problem_from(NormalProblem *problem, const ProblemBuffers *b) {
    const Py_ssize_t count = b->usable.len;
    if (check_length(&b->points, 3 * count, sizeof(double), "points") < 0 ||
        check_length(&b->pose, 16, sizeof(double), "cam_from_world") < 0 ||
        check_length(&b->keypoints_uv, 2 * count, sizeof(double), "keypoints_uv") < 0 ||
        check_length(&b->measured, count, sizeof(double), "measured") < 0 ||
        check_length(&b->depth_scale, count, sizeof(double), "depth_scale") < 0 ||
        check_length(&b->weights, count, sizeof(double), "weights") < 0) {
        return -1;
    }
    problem->points = b->points.buf;
    problem->pose = b->pose.buf;
    problem->keypoints_uv = b->keypoints_uv.buf;
    problem->measured = b->measured.buf;
    problem->depth_scale = b->depth_scale.buf;
    problem->weights = b->weights.buf;
    problem->usable = b->usable.buf;
    problem->count = count;
    return 0;
}

static void release_problem(ProblemBuffers *b) {
    PyBuffer_Release(&b->points);
    PyBuffer_Release(&b->pose);
    PyBuffer_Release(&b->keypoints_uv);
    PyBuffer_Release(&b->measured);
    PyBuffer_Release(&b->depth_scale);
    PyBuffer_Release(&b->weights);
    PyBuffer_Release(&b->usable);
}

typedef Py_ssize_t (*ProblemSums)(const NormalProblem *, double *, double *);

/* `sums` of a parsed problem into two float64 output buffers of `first_length` and
 * `second_length` values, without the GIL: the correspondences in front, or NULL with the
 * error set. Every buffer is released. */
static PyObject *sums_into(NormalProblem *problem, ProblemBuffers *b, ProblemSums sums,
                           Py_buffer *first, Py_ssize_t first_length, const char *first_name,
                           Py_buffer *second, Py_ssize_t second_length,
                           const char *second_name) {
    PyObject *result = NULL;
    if (problem_from(problem, b) == 0 &&
        check_length(first, first_length, sizeof(double), first_name) == 0 &&
        check_length(second, second_length, sizeof(double), second_name) == 0) {
        Py_ssize_t front;
        Py_BEGIN_ALLOW_THREADS;
        front = sums(problem, first->buf, second->buf);
        Py_END_ALLOW_THREADS;
        result = PyLong_FromSsize_t(front);
    }
    release_problem(b);
    PyBuffer_Release(first);
    PyBuffer_Release(second);
    return result;
}

static PyObject *rgbd_normal_equations(PyObject *self, PyObject *args) {
    (void)self;
    ProblemBuffers b;
    Py_buffer normal, gradient;
    NormalProblem problem;
    const char *path_name = "auto";
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*ddddddw*w*|s:rgbd_normal_equations", &b.points,
                          &b.pose, &b.keypoints_uv, &b.measured, &b.depth_scale, &b.weights,
                          &b.usable, &problem.fx, &problem.fy, &problem.cx, &problem.cy,
                          &problem.pixel_sigma, &problem.huber, &normal, &gradient,
                          &path_name)) {
        return NULL;
    }
    const int path = path_of(path_name);
    if (path == 0) {
        release_problem(&b);
        PyBuffer_Release(&normal);
        PyBuffer_Release(&gradient);
        return NULL;
    }
    problem.vector = path == SEARCH_AVX2;
    return sums_into(&problem, &b, accumulate_normal, &normal, 36, "normal", &gradient, 6,
                     "gradient");
}

/* x = A^-1 b for a 6 x 6 A by LU with partial pivoting (LAPACK's dgesv, which
 * np.linalg.solve calls); 0, or -1 when a pivot is exactly zero (numpy's LinAlgError). */
static int solve6(double a[36], double b[6]) {
    for (int column = 0; column < 6; column++) {
        int pivot = column;
        for (int row = column + 1; row < 6; row++) {
            if (fabs(a[6 * row + column]) > fabs(a[6 * pivot + column])) pivot = row;
        }
        if (a[6 * pivot + column] == 0.0) return -1;
        if (pivot != column) {
            for (int j = 0; j < 6; j++) {
                const double swap = a[6 * column + j];
                a[6 * column + j] = a[6 * pivot + j];
                a[6 * pivot + j] = swap;
            }
            const double swap = b[column];
            b[column] = b[pivot];
            b[pivot] = swap;
        }
        for (int row = column + 1; row < 6; row++) {
            const double factor = a[6 * row + column] / a[6 * column + column];
            for (int j = column + 1; j < 6; j++) a[6 * row + j] -= factor * a[6 * column + j];
            b[row] -= factor * b[column];
        }
    }
    for (int row = 5; row >= 0; row--) {
        double value = b[row];
        for (int j = row + 1; j < 6; j++) value -= a[6 * row + j] * b[j];
        b[row] = value / a[6 * row + row];
    }
    return 0;
}

/* The rotation matrix of a rotation vector, as cv2.Rodrigues computes it. */
static void rotation_of(const double vector[3], double rotation[9]) {
    const double theta =
        sqrt(vector[0] * vector[0] + vector[1] * vector[1] + vector[2] * vector[2]);
    if (theta < 2.220446049250313e-16) { /* DBL_EPSILON */
        for (int i = 0; i < 9; i++) rotation[i] = i % 4 == 0 ? 1.0 : 0.0;
        return;
    }
    const double c = cos(theta), s = sin(theta), c1 = 1.0 - c, inverse = 1.0 / theta;
    const double x = vector[0] * inverse, y = vector[1] * inverse, z = vector[2] * inverse;
    const double outer[9] = {x * x, x * y, x * z, x * y, y * y, y * z, x * z, y * z, z * z};
    const double cross[9] = {0.0, -z, y, z, 0.0, -x, -y, x, 0.0};
    for (int i = 0; i < 9; i++) rotation[i] = (i % 4 == 0 ? c : 0.0) + c1 * outer[i] + s * cross[i];
}

/* refine_rgbd's iterations without a prior: the system, the damped solve, the update
 * exp([omega, t]) applied on the left, until a step is below the tolerance. */
static int refine_iterations(const NormalProblem *problem, double pose[16], int iterations,
                             double tolerance) {
    NormalProblem at = *problem;
    int steps = 0;
    for (int iteration = 0; iteration < iterations; iteration++) {
        double normal[36], gradient[6];
        at.pose = pose;
        if (accumulate_normal(&at, normal, gradient) < 6) break;
        for (int i = 0; i < 6; i++) normal[7 * i] += 1e-9;
        if (solve6(normal, gradient) < 0) break;
        double step[6], rotation[9];
        for (int i = 0; i < 6; i++) step[i] = -gradient[i];
        rotation_of(step, rotation);
        double updated[16];
        for (int r = 0; r < 3; r++) {
            for (int c = 0; c < 4; c++) {
                updated[4 * r + c] = rotation[3 * r] * pose[c] + rotation[3 * r + 1] * pose[4 + c] +
                                     rotation[3 * r + 2] * pose[8 + c] +
                                     step[3 + r] * pose[12 + c];
            }
        }
        for (int c = 0; c < 4; c++) updated[12 + c] = pose[12 + c];
        memcpy(pose, updated, sizeof(updated));
        steps++;
        const double turned = sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2]);
        const double moved = sqrt(step[3] * step[3] + step[4] * step[4] + step[5] * step[5]);
        if (turned < tolerance && moved < tolerance) break;
    }
    return steps;
}

static PyObject *rgbd_refine(PyObject *self, PyObject *args) {
    (void)self;
    ProblemBuffers b;
    NormalProblem problem;
    int iterations;
    double tolerance;
    const char *path_name = "auto";
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*ddddddidw*|s:rgbd_refine", &b.points,
                          &b.keypoints_uv, &b.measured, &b.depth_scale, &b.weights, &b.usable,
                          &problem.fx, &problem.fy, &problem.cx, &problem.cy,
                          &problem.pixel_sigma, &problem.huber, &iterations, &tolerance,
                          &b.pose, &path_name)) {
        return NULL;
    }
    PyObject *result = NULL;
    const int path = path_of(path_name);
    if (path == 0) goto done;
    problem.vector = path == SEARCH_AVX2;
    if (problem_from(&problem, &b) < 0) goto done;
    int steps;
    Py_BEGIN_ALLOW_THREADS;
    steps = refine_iterations(&problem, b.pose.buf, iterations, tolerance);
    Py_END_ALLOW_THREADS;
    result = PyLong_FromLong(steps);
done:
    release_problem(&b);
    return result;
}

/* ---- the covariance's sums --------------------------------------------------------------- */

/* The two (6, 6) sums of rgbd_pose.pose_covariance over the correspondences in front at the
 * pose (its _huber_hessian and _sandwich_covariance, the same terms one point at a time):
 * the Huber cost's Gauss-Newton Hessian sum_i J_i^T C_i J_i (beyond the threshold, the
 * reprojection term along the residual and the depth term left out) and sum_i g_i g_i^T,
 * g_i = J_i^T W_i r_i. Returns how many correspondences lie in front. */
static Py_ssize_t covariance_sums(const NormalProblem *p, double hessian[36], double meat[36]) {
    memset(hessian, 0, 36 * sizeof(double));
    memset(meat, 0, 36 * sizeof(double));
    const double *m = p->pose;
    const double variance = p->pixel_sigma * p->pixel_sigma;
    Py_ssize_t front = 0;
    for (Py_ssize_t i = 0; i < p->count; i++) {
        if (!p->usable[i]) continue;
        const double *w = p->points + 3 * i;
        const double x = w[0] * m[0] + w[1] * m[1] + w[2] * m[2] + m[3];
        const double y = w[0] * m[4] + w[1] * m[5] + w[2] * m[6] + m[7];
        const double z = w[0] * m[8] + w[1] * m[9] + w[2] * m[10] + m[11];
        if (!(z > 1e-3)) continue;
        front++;
        const double inverse = 1.0 / z;
        const double a = p->fx * inverse, b = p->fy * inverse;
        const double c = -a * x * inverse, e = -b * y * inverse;
        const double ru = p->fx * x * inverse + p->cx - p->keypoints_uv[2 * i];
        const double rv = p->fy * y * inverse + p->cy - p->keypoints_uv[2 * i + 1];
        const double rz = z - p->measured[i];
        const double scale_z = p->depth_scale[i];
        const double length = sqrt(ru * ru + rv * rv);
        const double pixel_error = length / p->pixel_sigma;
        const double depth_error = fabs(rz * scale_z);
        const double weight_uv = huber_weight(pixel_error, p->huber) * p->weights[i] / variance;
        const double weight_z =
            huber_weight(depth_error, p->huber) * p->weights[i] * (scale_z * scale_z);
        const double ju[6] = {y * c, z * a - x * c, -y * a, a, 0.0, c};
        const double jv[6] = {y * e - z * b, -x * e, x * b, 0.0, b, e};
        const double jz[6] = {y, -x, 0.0, 0.0, 0.0, 1.0};
        const int beyond_uv = pixel_error > p->huber, beyond_z = depth_error > p->huber;
        double radial[6] = {0.0}, g[6];
        for (int k = 0; k < 6; k++) {
            if (beyond_uv) radial[k] = (ru / length) * ju[k] + (rv / length) * jv[k];
            g[k] = ju[k] * (weight_uv * ru) + jv[k] * (weight_uv * rv) + jz[k] * (weight_z * rz);
        }
        for (int r = 0; r < 6; r++) {
            for (int k = 0; k < 6; k++) {
                double term = weight_uv * (ju[r] * ju[k] + jv[r] * jv[k]);
                if (!beyond_z) term += weight_z * jz[r] * jz[k];
                if (beyond_uv) term -= weight_uv * radial[r] * radial[k];
                hessian[6 * r + k] += term;
                meat[6 * r + k] += g[r] * g[k];
            }
        }
    }
    return front;
}

static PyObject *rgbd_covariance_sums(PyObject *self, PyObject *args) {
    (void)self;
    ProblemBuffers b;
    Py_buffer hessian, meat;
    NormalProblem problem;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*ddddddw*w*:rgbd_covariance_sums", &b.points,
                          &b.pose, &b.keypoints_uv, &b.measured, &b.depth_scale, &b.weights,
                          &b.usable, &problem.fx, &problem.fy, &problem.cx, &problem.cy,
                          &problem.pixel_sigma, &problem.huber, &hessian, &meat)) {
        return NULL;
    }
    problem.vector = 0;
    return sums_into(&problem, &b, covariance_sums, &hessian, 36, "hessian", &meat, 36, "meat");
}

static PyMethodDef methods[] = {
    {"rgbd_covariance_sums", rgbd_covariance_sums, METH_VARARGS,
     "rgbd_covariance_sums(points, cam_from_world, keypoints_uv, measured, depth_scale,\n"
     "                     weights, usable, fx, fy, cx, cy, pixel_sigma, huber, hessian,\n"
     "                     meat) -> int\n--\n\n"
     "pose_covariance's Huber Hessian and sum of gradient outer products into (6, 6)\n"
     "float64 buffers; returns the correspondences in front of the camera."},
    {"register_depth", register_depth, METH_VARARGS,
     "register_depth(depth, direction_x, direction_y, direction_z, translation_xyz,\n"
     "               intrinsics_fxfycxcy, width, height, out)\n--\n\n"
     "The z-buffer of DepthRegistration.register into a preallocated float32 image."},
    {"transform_points", transform_points, METH_VARARGS,
     "transform_points(points, transform, out)\n--\n\n"
     "(N, 3) points moved by a (4, 4) rigid transform into a preallocated buffer."},
    {"project_points", project_points, METH_VARARGS,
     "project_points(points, cam_from_world, fx, fy, cx, cy, projected, in_front)\n--\n\n"
     "matching.project_points into preallocated (N, 2) float64 and (N,) bool buffers."},
    {"search_paths", search_paths, METH_NOARGS,
     "search_paths()\n--\n\nCode paths this CPU runs (guided_search, the refinement),\n"
     "fastest first."},
    {"guided_search", guided_search, METH_VARARGS,
     "guided_search(projected, in_front, query_uv, query_words, point_words, width, height,\n"
     "              margin, bound, k, rows, candidates, hamming, nearest, tied,\n"
     "              path='auto') -> int\n--\n\n"
     "The candidate keypoints of GuidedMatcher's search, each row's by Hamming distance\n"
     "(stably), and the nearest of each; returns the rows found."},
    {"guided_rank", guided_rank, METH_VARARGS,
     "guided_rank(candidates, rows, query_words, point_words, hamming)\n--\n\n"
     "Hamming distances of given (R, k) candidates (-1: none) of points `rows`, each row\n"
     "then ordered by them (stably), in place."},
    {"guided_select", guided_select, METH_VARARGS,
     "guided_select(projected, candidates, hamming, rows, query_uv, radius, max_distance,\n"
     "              width, height, out_rows, out_query) -> int\n--\n\n"
     "GuidedMatcher.match's choice among the candidates; returns the matches written."},
    {"rgbd_normal_equations", rgbd_normal_equations, METH_VARARGS,
     "rgbd_normal_equations(points, cam_from_world, keypoints_uv, measured, depth_scale,\n"
     "                      weights, usable, fx, fy, cx, cy, pixel_sigma, huber, normal,\n"
     "                      gradient, path='auto') -> int\n--\n\n"
     "refine_rgbd's Huber-weighted normal equations; returns the points in front."},
    {"rgbd_refine", rgbd_refine, METH_VARARGS,
     "rgbd_refine(points, keypoints_uv, measured, depth_scale, weights, usable, fx, fy, cx,\n"
     "            cy, pixel_sigma, huber, iterations, tolerance, cam_from_world,\n"
     "            path='auto') -> int\n--\n\n"
     "refine_rgbd's Gauss-Newton iterations without a prior; updates the (4, 4) pose in\n"
     "place and returns the steps taken."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_pose_kernels",
    "Inner loops of the RGB-D pose (guided matching, Gauss-Newton) and depth registration.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__pose_kernels(void) {
#ifdef HAVE_AVX2_PATH
    fill_compress_lanes();
#endif
    return PyModule_Create(&module);
}
