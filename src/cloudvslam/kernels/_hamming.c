/*
 * Python binding of the exact Hamming 2-NN kernel (hamming_core.c: the code paths, the work
 * split and the tie rule).
 *
 *   knn2(query, train, offsets, best_index, best_distance, second_distance, threads, path,
 *        window_rows=2**23)
 *       query (Q*32 bytes), train (T*32 bytes), offsets (S+1 int64) are read through the
 *       buffer protocol; the three (S, Q) int32 outputs are written in place. The GIL is
 *       released while computing. `path` is one of the names of supported_paths() or "auto".
 *       window_rows only exists so that tests can reach the merge of key windows of the
 *       vector paths with small inputs.
 *   supported_paths() -> tuple of code-path names this CPU can run, fastest first.
 *   known_paths() -> tuple of every code-path name, fastest first.
 *
 * cloudvslam/kernels/native.py validates the arrays; the checks here only keep the C code
 * memory-safe when it is called directly.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdlib.h>
#include <string.h>

#include "hamming_core.h"

static int parse_path(const char *name) {
    if (strcmp(name, "auto") == 0) return hamming_fastest_path();
    const int path = hamming_path_from_name(name);
    if (path < 0) {
        PyErr_Format(PyExc_ValueError,
                     "unknown code path '%s'; expected 'auto', 'avx512', 'avx2', 'neon', "
                     "'popcnt' or 'scalar'",
                     name);
        return -1;
    }
    if (!hamming_path_supported(path)) {
        PyErr_Format(PyExc_ValueError, "code path '%s' is not supported on this CPU", name);
        return -1;
    }
    return path;
}

static int check_buffers(const Py_buffer *query, const Py_buffer *train, const Py_buffer *offsets,
                         const Py_buffer *outputs[3], Py_ssize_t *query_count,
                         Py_ssize_t *segment_count) {
    if (query->len % HAMMING_DESCRIPTOR_BYTES || train->len % HAMMING_DESCRIPTOR_BYTES) {
        PyErr_SetString(PyExc_ValueError, "query and train must hold whole 32-byte descriptors");
        return -1;
    }
    if (offsets->len % 8 || offsets->len < 8) {
        PyErr_SetString(PyExc_ValueError, "offsets must hold at least one int64");
        return -1;
    }
    *query_count = query->len / HAMMING_DESCRIPTOR_BYTES;
    *segment_count = offsets->len / 8 - 1;
    const Py_ssize_t train_count = train->len / HAMMING_DESCRIPTOR_BYTES;
    if (train_count > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "train has more rows than an int32 index can hold");
        return -1;
    }
    const char *wrong = hamming_check_offsets(offsets->buf, *segment_count, train_count);
    if (wrong != NULL) {
        PyErr_SetString(PyExc_ValueError, wrong);
        return -1;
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

/* Everything but the computation; 0, or -1 with a Python error set. */
static int check_arguments(int path, long long window_rows, int threads) {
    if (path < 0) return -1;
    if (window_rows < 1 || window_rows > HAMMING_MAX_WINDOW_ROWS) {
        PyErr_Format(PyExc_ValueError, "window_rows must be in 1..%lld",
                     (long long)HAMMING_MAX_WINDOW_ROWS);
        return -1;
    }
    if (threads < 1 || threads > HAMMING_MAX_THREADS) {
        PyErr_Format(PyExc_ValueError, "threads must be in 1..%d, got %d", HAMMING_MAX_THREADS,
                     threads);
        return -1;
    }
    return 0;
}

static PyObject *knn2(PyObject *self, PyObject *args) {
    (void)self;
    Py_buffer query, train, offsets, best_index, best_distance, second_distance;
    int threads;
    const char *path_name;
    long long window_rows = HAMMING_MAX_WINDOW_ROWS;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*w*is|L:knn2", &query, &train, &offsets, &best_index,
                          &best_distance, &second_distance, &threads, &path_name,
                          &window_rows)) {
        return NULL;
    }
    PyObject *result = NULL;
    const Py_buffer *outputs[3] = {&best_index, &best_distance, &second_distance};
    Py_ssize_t query_count, segment_count;
    const int path = parse_path(path_name);
    if (check_arguments(path, window_rows, threads) < 0 ||
        check_buffers(&query, &train, &offsets, outputs, &query_count, &segment_count) < 0) {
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
    const HammingProblem problem = {
        .query = query.buf,
        .train = train.buf,
        .offsets = offsets_copy,
        .best_index = best_index.buf,
        .best_distance = best_distance.buf,
        .second_distance = second_distance.buf,
        .query_count = query_count,
        .segment_count = segment_count,
        .path = path,
        .window_rows = window_rows,
    };
    int status;
    Py_BEGIN_ALLOW_THREADS;
    status = hamming_run(&problem, threads);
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

/* Names of the paths, fastest first: all of them, or only those this CPU runs. */
static PyObject *path_names(int only_supported) {
    PyObject *names = PyList_New(0);
    if (names == NULL) return NULL;
    for (int path = HAMMING_PATH_COUNT - 1; path >= 0; path--) {
        if (only_supported && !hamming_path_supported(path)) continue;
        PyObject *name = PyUnicode_FromString(hamming_path_name(path));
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

static PyObject *supported_paths(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return path_names(1);
}

static PyObject *known_paths(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return path_names(0);
}

static PyMethodDef methods[] = {
    {"knn2", knn2, METH_VARARGS,
     "knn2(query, train, offsets, best_index, best_distance, second_distance, threads, path,\n"
     "     window_rows=2**23)\n"
     "--\n\n"
     "Per-segment exact 2-NN Hamming matching into preallocated (S, Q) int32 buffers.\n"
     "window_rows (for tests) shortens the key windows of the vector paths."},
    {"supported_paths", supported_paths, METH_NOARGS,
     "supported_paths()\n--\n\nNames of the code paths this CPU can run, fastest first."},
    {"known_paths", known_paths, METH_NOARGS,
     "known_paths()\n--\n\nNames of all code paths, fastest first."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_hamming",
    "Native exact Hamming 2-NN matching of 256-bit descriptors (AVX-512, AVX2, NEON and "
    "scalar paths).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__hamming(void) { return PyModule_Create(&module); }
