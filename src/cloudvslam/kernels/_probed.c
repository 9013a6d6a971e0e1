/*
 * Python binding of vocabulary-guided matching (probed_core.c).
 *
 *   knn2(descriptors, node_blocks, lane_query, words, node_count, train, offsets,
 *        train_nodes, best_index, best_distance, second_distance, threads, scan=SCAN_AUTO)
 *       a prepared query (probed.ProbedQuery: descriptors Q*32 bytes, node_blocks
 *       (node_count+1) int64, lane_query B*8 int32, words B*64 uint32), train (T*32 bytes),
 *       offsets (S+1 int64), train_nodes (T int32) are read through the buffer protocol; the
 *       three (S, Q) int32 outputs are written in place. The GIL is released while computing.
 *       `scan` is a level of probed_core.h, also module constants: SCAN_SCALAR (0), SCAN_AUTO
 *       (1, the best vector scan this CPU runs), SCAN_AVX2 (2), SCAN_AVX512 (3); True and
 *       False, as the former `vector` flag, are 1 and 0. ValueError for an unknown level or
 *       one this CPU lacks.
 *   scan_available(scan) -> bool: whether this CPU runs that scan level.
 *   scan_name(scan) -> the scan that level runs here ("avx512", "avx2", "popcnt", "scalar"),
 *       None if it is unknown or not available.
 *   prepare(descriptors, nodes, probes, node_count) -> (node_blocks, lane_query, words)
 *       a ProbedQuery's arrays, as bytearrays (int64, int32, uint32).
 *   descend(descriptors, centroids, children, branching, levels, out)
 *       the vocabulary-tree node each descriptor reaches, into out (N int32).
 *   nearest(query, centroids, count, out)
 *       the `count` (1..64) nearest centroids of each query into out (Q*count int32).
 *
 * cloudvslam/kernels/probed.py validates the arrays; the checks here only keep the C code
 * memory-safe when it is called directly.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdlib.h>
#include <string.h>

#include "probed_core.h"

#define DESCRIPTOR_BYTES 32
#define MAX_THREADS 256
#define MAX_PROBES 64

static int check_offsets(const int64_t *values, Py_ssize_t segments, Py_ssize_t rows) {
    if (values[0] != 0 || values[segments] != rows) {
        PyErr_SetString(PyExc_ValueError, "offsets must start at 0 and end at the train row count");
        return -1;
    }
    for (Py_ssize_t s = 0; s < segments; s++) {
        if (values[s + 1] < values[s]) {
            PyErr_SetString(PyExc_ValueError, "offsets must be non-decreasing");
            return -1;
        }
    }
    return 0;
}

typedef struct {
    Py_buffer descriptors, node_blocks, lane_query, words, train, offsets, train_nodes, best,
        distance, second;
} Knn2Buffers;

static void release_all(Knn2Buffers *b) {
    Py_buffer *buffers[] = {&b->descriptors, &b->node_blocks, &b->lane_query, &b->words,
                            &b->train,       &b->offsets,     &b->train_nodes, &b->best,
                            &b->distance,    &b->second};
    for (size_t i = 0; i < sizeof buffers / sizeof buffers[0]; i++) PyBuffer_Release(buffers[i]);
}

/* Sizes and the values that index memory; 0, or -1 with a Python error set. */
static int check_knn2(const Knn2Buffers *b, int node_count, int threads, const int64_t *blocks,
                      const int32_t *lanes, Py_ssize_t *query_count, Py_ssize_t *segment_count) {
    if (b->descriptors.len % DESCRIPTOR_BYTES || b->train.len % DESCRIPTOR_BYTES) {
        PyErr_SetString(PyExc_ValueError, "query and train must hold whole 32-byte descriptors");
        return -1;
    }
    if (threads < 1 || threads > MAX_THREADS) {
        PyErr_Format(PyExc_ValueError, "threads must be in 1..%d, got %d", MAX_THREADS, threads);
        return -1;
    }
    *query_count = b->descriptors.len / DESCRIPTOR_BYTES;
    const Py_ssize_t block_count = b->lane_query.len / (4 * PROBED_LANES);
    if (node_count < 0 || b->node_blocks.len != ((Py_ssize_t)node_count + 1) * 8 ||
        b->lane_query.len != block_count * 4 * PROBED_LANES ||
        b->words.len != block_count * 4 * PROBED_LANES * PROBED_WORDS) {
        PyErr_SetString(PyExc_ValueError, "inconsistent prepared query (blocks, lanes, words)");
        return -1;
    }
    if (blocks[0] != 0 || blocks[node_count] != block_count) {
        PyErr_SetString(PyExc_ValueError, "node blocks must run from 0 to the block count");
        return -1;
    }
    for (int n = 0; n < node_count; n++) {
        if (blocks[n + 1] < blocks[n]) {
            PyErr_SetString(PyExc_ValueError, "node blocks must be non-decreasing");
            return -1;
        }
    }
    for (Py_ssize_t i = 0; i < block_count * PROBED_LANES; i++) {
        if (lanes[i] < -1 || lanes[i] >= *query_count) {
            PyErr_SetString(PyExc_ValueError, "a lane names a query that does not exist");
            return -1;
        }
    }
    if (b->offsets.len % 8 || b->offsets.len < 8) {
        PyErr_SetString(PyExc_ValueError, "offsets must hold at least one int64");
        return -1;
    }
    *segment_count = b->offsets.len / 8 - 1;
    const Py_ssize_t rows = b->train.len / DESCRIPTOR_BYTES;
    if (rows > INT32_MAX || b->train_nodes.len != rows * 4) {
        PyErr_SetString(PyExc_ValueError, "train_nodes must hold one int32 per train row");
        return -1;
    }
    const Py_ssize_t cells = *segment_count * *query_count * 4;
    if (b->best.len != cells || b->distance.len != cells || b->second.len != cells) {
        PyErr_SetString(PyExc_ValueError, "each output must hold S * Q int32 values");
        return -1;
    }
    return 0;
}

/* 0 if this CPU runs the scan level, else -1 with a ValueError that says why. */
static int check_scan(int scan) {
    if (scan < PROBED_SCAN_SCALAR || scan > PROBED_SCAN_AVX512) {
        PyErr_Format(PyExc_ValueError,
                     "unknown scan level %d (%d scalar, %d auto, %d avx2, %d avx512)", scan,
                     PROBED_SCAN_SCALAR, PROBED_SCAN_AUTO, PROBED_SCAN_AVX2, PROBED_SCAN_AVX512);
        return -1;
    }
    if (!probed_scan_available(scan)) {
        PyErr_Format(PyExc_ValueError, "the %s scan is not available on this CPU",
                     scan == PROBED_SCAN_AVX2 ? "avx2" : "avx512");
        return -1;
    }
    return 0;
}

static void *copy_of(const Py_buffer *buffer) {
    void *copy = malloc(buffer->len > 0 ? (size_t)buffer->len : 1);
    if (copy != NULL) memcpy(copy, buffer->buf, (size_t)buffer->len);
    return copy;
}

static PyObject *knn2(PyObject *self, PyObject *args) {
    (void)self;
    Knn2Buffers b;
    int node_count, threads, scan = PROBED_SCAN_AUTO;
    if (!PyArg_ParseTuple(args, "y*y*y*y*iy*y*y*w*w*w*i|i:knn2", &b.descriptors, &b.node_blocks,
                          &b.lane_query, &b.words, &node_count, &b.train, &b.offsets,
                          &b.train_nodes, &b.best, &b.distance, &b.second, &threads, &scan)) {
        return NULL;
    }
    if (check_scan(scan) < 0) {
        release_all(&b);
        return NULL;
    }
    /* Private copies of what indexes memory: another Python thread must not change it while
     * the GIL is released. */
    int64_t *blocks = copy_of(&b.node_blocks), *offsets = copy_of(&b.offsets);
    int32_t *lanes = copy_of(&b.lane_query), *train_nodes = copy_of(&b.train_nodes);
    PyObject *result = NULL;
    Py_ssize_t query_count, segment_count;
    if (!blocks || !offsets || !lanes || !train_nodes) {
        PyErr_NoMemory();
    } else if (b.node_blocks.len >= 8 &&
               check_knn2(&b, node_count, threads, blocks, lanes, &query_count, &segment_count) ==
                   0 &&
               check_offsets(offsets, segment_count, b.train.len / DESCRIPTOR_BYTES) == 0) {
        const ProbedQuery query = {b.descriptors.buf, query_count, node_count,
                                   blocks,            lanes,       b.words.buf};
        int status;
        Py_BEGIN_ALLOW_THREADS;
        status = probed_knn2(&query, b.train.buf, offsets, segment_count, train_nodes, b.best.buf,
                             b.distance.buf, b.second.buf, threads, scan);
        Py_END_ALLOW_THREADS;
        if (status == PROBED_ERROR_SCAN) { /* checked above: kept for a direct caller's sake */
            PyErr_SetString(PyExc_ValueError, "scan level not available on this CPU");
        } else if (status < 0) {
            PyErr_NoMemory();
        } else {
            result = Py_NewRef(Py_None);
        }
    } else if (!PyErr_Occurred()) {
        PyErr_SetString(PyExc_ValueError, "node_blocks must hold node_count + 1 int64");
    }
    free(blocks);
    free(offsets);
    free(lanes);
    free(train_nodes);
    release_all(&b);
    return result;
}

static PyObject *scan_available(PyObject *self, PyObject *args) {
    (void)self;
    int scan;
    if (!PyArg_ParseTuple(args, "i:scan_available", &scan)) return NULL;
    return PyBool_FromLong(probed_scan_available(scan));
}

static PyObject *scan_name(PyObject *self, PyObject *args) {
    (void)self;
    int scan;
    if (!PyArg_ParseTuple(args, "i:scan_name", &scan)) return NULL;
    const char *name = probed_scan_name(scan);
    return name == NULL ? Py_NewRef(Py_None) : PyUnicode_FromString(name);
}

static PyObject *nearest(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer query, centroids, out;
    int count;
    if (!PyArg_ParseTuple(args, "y*y*iw*:nearest", &query, &centroids, &count, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t queries = query.len / DESCRIPTOR_BYTES;
    if (query.len % DESCRIPTOR_BYTES || centroids.len % DESCRIPTOR_BYTES) {
        PyErr_SetString(PyExc_ValueError, "query and centroids must hold whole descriptors");
    } else if (count < 1 || count > MAX_PROBES) {
        PyErr_Format(PyExc_ValueError, "count must be in 1..%d, got %d", MAX_PROBES, count);
    } else if (out.len != queries * count * 4) {
        PyErr_SetString(PyExc_ValueError, "out must hold Q * count int32 values");
    } else {
        Py_BEGIN_ALLOW_THREADS;
        probed_nearest_centroids(query.buf, queries, centroids.buf,
                                 centroids.len / DESCRIPTOR_BYTES, count, out.buf);
        Py_END_ALLOW_THREADS;
        result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&query);
    PyBuffer_Release(&centroids);
    PyBuffer_Release(&out);
    return result;
}

static PyObject *descend(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer descriptors, centroids, children, out;
    int branching, levels;
    if (!PyArg_ParseTuple(args, "y*y*y*iiw*:descend", &descriptors, &centroids, &children,
                          &branching, &levels, &out)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_ssize_t count = descriptors.len / DESCRIPTOR_BYTES;
    const Py_ssize_t nodes = centroids.len / DESCRIPTOR_BYTES;
    if (descriptors.len % DESCRIPTOR_BYTES || centroids.len % DESCRIPTOR_BYTES || nodes < 1 ||
        nodes > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "descriptors and centroids must hold whole descriptors");
    } else if (branching < 1 || levels < 0 || children.len != nodes * branching * 4) {
        PyErr_SetString(PyExc_ValueError, "children must hold node_count * branching int32");
    } else if (out.len != count * 4) {
        PyErr_SetString(PyExc_ValueError, "out must hold one int32 per descriptor");
    } else {
        Py_BEGIN_ALLOW_THREADS;
        probed_descend(descriptors.buf, count, centroids.buf, children.buf, (int32_t)nodes,
                       branching, levels, out.buf);
        Py_END_ALLOW_THREADS;
        result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&descriptors);
    PyBuffer_Release(&centroids);
    PyBuffer_Release(&children);
    PyBuffer_Release(&out);
    return result;
}

static PyObject *prepare(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer descriptors, nodes;
    int probes, node_count;
    if (!PyArg_ParseTuple(args, "y*y*ii:prepare", &descriptors, &nodes, &probes, &node_count)) {
        return NULL;
    }
    PyObject *result = NULL, *blocks = NULL, *lanes = NULL, *words = NULL;
    const Py_ssize_t queries = descriptors.len / DESCRIPTOR_BYTES;
    int64_t *node_blocks = NULL;
    if (descriptors.len % DESCRIPTOR_BYTES || probes < 1 || probes > MAX_PROBES ||
        node_count < 0 || nodes.len != queries * probes * 4) {
        PyErr_SetString(PyExc_ValueError, "nodes must hold Q * probes int32 (probes 1..64)");
        goto done;
    }
    blocks = PyByteArray_FromStringAndSize(NULL, ((Py_ssize_t)node_count + 1) * 8);
    if (blocks == NULL) goto done;
    node_blocks = (int64_t *)PyByteArray_AS_STRING(blocks);
    const int64_t block_count =
        probed_count_blocks(nodes.buf, queries, probes, node_count, node_blocks);
    const Py_ssize_t lane_count = (Py_ssize_t)block_count * PROBED_LANES;
    lanes = PyByteArray_FromStringAndSize(NULL, lane_count * 4);
    words = PyByteArray_FromStringAndSize(NULL, lane_count * PROBED_WORDS * 4);
    if (lanes == NULL || words == NULL) goto done;
    memset(PyByteArray_AS_STRING(lanes), 0xFF, (size_t)lane_count * 4); /* -1: padding */
    memset(PyByteArray_AS_STRING(words), 0, (size_t)lane_count * PROBED_WORDS * 4);
    if (probed_fill_blocks(descriptors.buf, queries, nodes.buf, probes, node_count, node_blocks,
                           (int32_t *)PyByteArray_AS_STRING(lanes),
                           (uint32_t *)PyByteArray_AS_STRING(words)) < 0) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyTuple_Pack(3, blocks, lanes, words);
done:
    Py_XDECREF(blocks);
    Py_XDECREF(lanes);
    Py_XDECREF(words);
    PyBuffer_Release(&descriptors);
    PyBuffer_Release(&nodes);
    return result;
}

static PyMethodDef methods[] = {
    {"prepare", prepare, METH_VARARGS,
     "prepare(descriptors, nodes, probes, node_count)\n--\n\n"
     "A ProbedQuery's (node_blocks, lane_query, words) as bytearrays."},
    {"descend", descend, METH_VARARGS,
     "descend(descriptors, centroids, children, branching, levels, out)\n--\n\n"
     "The vocabulary-tree node each descriptor reaches after `levels` steps, into out."},
    {"knn2", knn2, METH_VARARGS,
     "knn2(descriptors, node_blocks, lane_query, words, node_count, train, offsets,\n"
     "     train_nodes, best_index, best_distance, second_distance, threads, scan=SCAN_AUTO)\n"
     "--\n\n"
     "Per-segment 2-NN among the rows in each query's nodes, into (S, Q) int32 buffers;\n"
     "scan is SCAN_SCALAR, SCAN_AUTO (the best this CPU runs), SCAN_AVX2 or SCAN_AVX512."},
    {"scan_available", scan_available, METH_VARARGS,
     "scan_available(scan)\n--\n\nWhether this CPU runs that scan level."},
    {"scan_name", scan_name, METH_VARARGS,
     "scan_name(scan)\n--\n\n"
     "The scan a level runs here (avx512, avx2, popcnt, scalar); None if not available."},
    {"nearest", nearest, METH_VARARGS,
     "nearest(query, centroids, count, out)\n--\n\n"
     "The count nearest centroids of each query (distance, then index) into out."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_probed",
    "Vocabulary-guided exact Hamming 2-NN of 256-bit descriptors (see probed.py).", -1, methods,
};

PyMODINIT_FUNC PyInit__probed(void) {
    PyObject *created = PyModule_Create(&module);
    if (created == NULL) return NULL;
    if (PyModule_AddIntConstant(created, "SCAN_SCALAR", PROBED_SCAN_SCALAR) < 0 ||
        PyModule_AddIntConstant(created, "SCAN_AUTO", PROBED_SCAN_AUTO) < 0 ||
        PyModule_AddIntConstant(created, "SCAN_AVX2", PROBED_SCAN_AVX2) < 0 ||
        PyModule_AddIntConstant(created, "SCAN_AVX512", PROBED_SCAN_AVX512) < 0) {
        Py_DECREF(created);
        return NULL;
    }
    return created;
}
