/* The canonical-layout codec of afrg_shared.messages, compiled.
 *
 * codec.py generates, per message class, a Python encoder/decoder of the class's canonical
 * msgpack layout (every number at full width, fields in declaration order). This module runs
 * the same layout from a table of steps ("program") built in codec.py: one C call per
 * message instead of a few dozen bytecodes, which is what a callback woken on cold caches pays
 * for. It never decides anything the Python code would not: a payload it does not accept, for
 * any reason, goes to the Python decoder (the "fallback"), which accepts the other valid
 * spellings and raises the MessageError that says why; a message it cannot encode goes to the
 * Python encoder. The differential tests hold both to the reference implementation.
 *
 * Arrays are little-endian float32/float64, one-dimensional; codec.py builds no program for
 * anything else, and only on a little-endian host.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

enum {
    OP_CONST = 0,  /* (0, bytes) */
    OP_F64 = 1,    /* (1, name, lo, hi): float64, finite, lo <= x <= hi */
    OP_I64 = 2,    /* (2, name, lo, hi): int64 in [lo, hi] */
    OP_U64 = 3,    /* (3, name, lo, hi): uint64 in [lo, hi] */
    OP_BOOL = 4,   /* (4, name): 0xc2 / 0xc3 */
    OP_STR = 5,    /* (5, name, width, max_len, choices or None): length (width bytes), UTF-8 */
    OP_FIXED = 6,  /* (6, name, dtype, itemsize, count, lo, hi): count items, exactly */
    OP_FREE = 7,   /* (7, name, dtype, itemsize, max_items, lo, hi, mid): u32 n, mid, u32 nbytes, data */
    OP_OPT = 8,    /* (8, name, header, array step): nil, or header and the array */
    OP_TAIL = 9,   /* (9, name): a float map running to the end of the payload */
};

typedef struct Step {
    int op;
    PyObject *name;      /* field name (interned str); NULL for OP_CONST */
    PyObject *bytes;     /* OP_CONST data, OP_FREE mid, OP_OPT header */
    PyObject *dtype;     /* arrays: the numpy dtype */
    PyObject *choices;   /* OP_STR: tuple of allowed str, or NULL */
    double flo, fhi;     /* float bounds (+-inf when open) */
    float flo32, fhi32;  /* float32 arrays: the same bounds, see f32_bounds */
    int64_t ilo, ihi;    /* OP_I64 */
    uint64_t ulo, uhi;   /* OP_U64 */
    Py_ssize_t width;    /* OP_STR length width; arrays: itemsize */
    Py_ssize_t max_len;  /* OP_STR max code points; OP_FIXED count; OP_FREE max_items */
    struct Step *inner;  /* OP_OPT: the array step */
} Step;

typedef struct {
    Step *steps;
    Py_ssize_t n;
} Program;

static void f32_bounds(double lo, double hi, float *lof, float *hif);

static void
program_clear(Program *prog)
{
    for (Py_ssize_t i = 0; i < prog->n; i++) {
        Step *s = &prog->steps[i];
        Py_CLEAR(s->name);
        Py_CLEAR(s->bytes);
        Py_CLEAR(s->dtype);
        Py_CLEAR(s->choices);
        if (s->inner != NULL) {
            Program sub = {s->inner, 1};
            program_clear(&sub);
            s->inner = NULL;
        }
    }
    PyMem_Free(prog->steps);
    prog->steps = NULL;
    prog->n = 0;
}

static int
parse_step(PyObject *t, Step *s)
{
    if (!PyTuple_Check(t) || PyTuple_GET_SIZE(t) < 1) {
        PyErr_SetString(PyExc_TypeError, "a step is a non-empty tuple");
        return -1;
    }
    Py_ssize_t size = PyTuple_GET_SIZE(t);
    long op = PyLong_AsLong(PyTuple_GET_ITEM(t, 0));
    if (op == -1 && PyErr_Occurred())
        return -1;
    static const Py_ssize_t sizes[] = {2, 4, 4, 4, 2, 5, 7, 8, 4, 2};
    if (op < 0 || op > OP_TAIL || size != sizes[op]) {
        PyErr_Format(PyExc_ValueError, "bad step %R", t);
        return -1;
    }
    s->op = (int)op;
    PyObject *a1 = PyTuple_GET_ITEM(t, 1);
    if (op == OP_CONST) {
        if (!PyBytes_Check(a1)) {
            PyErr_SetString(PyExc_TypeError, "a const step holds bytes");
            return -1;
        }
        s->bytes = Py_NewRef(a1);
        return 0;
    }
    if (!PyUnicode_Check(a1)) {
        PyErr_SetString(PyExc_TypeError, "a field step starts with its name");
        return -1;
    }
    Py_INCREF(a1);
    PyUnicode_InternInPlace(&a1);
    s->name = a1;
    switch (op) {
    case OP_F64:
        s->flo = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 2));
        s->fhi = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 3));
        break;
    case OP_I64:
        s->ilo = PyLong_AsLongLong(PyTuple_GET_ITEM(t, 2));
        s->ihi = PyLong_AsLongLong(PyTuple_GET_ITEM(t, 3));
        break;
    case OP_U64:
        s->ulo = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(t, 2));
        s->uhi = PyLong_AsUnsignedLongLong(PyTuple_GET_ITEM(t, 3));
        break;
    case OP_BOOL:
    case OP_TAIL:
        break;
    case OP_STR: {
        s->width = PyLong_AsSsize_t(PyTuple_GET_ITEM(t, 2));
        s->max_len = PyLong_AsSsize_t(PyTuple_GET_ITEM(t, 3));
        PyObject *choices = PyTuple_GET_ITEM(t, 4);
        if (choices != Py_None) {
            if (!PyTuple_Check(choices)) {
                PyErr_SetString(PyExc_TypeError, "choices are a tuple of str");
                return -1;
            }
            s->choices = Py_NewRef(choices);
        }
        if (!PyErr_Occurred() && s->width != 1 && s->width != 2 && s->width != 4) {
            PyErr_SetString(PyExc_ValueError, "a string length is 1, 2 or 4 bytes wide");
            return -1;
        }
        break;
    }
    case OP_FIXED:
    case OP_FREE:
        s->dtype = PyTuple_GET_ITEM(t, 2);
        if (!PyArray_DescrCheck(s->dtype)) {
            s->dtype = NULL;
            PyErr_SetString(PyExc_TypeError, "an array step holds a numpy dtype");
            return -1;
        }
        Py_INCREF(s->dtype);
        s->width = PyLong_AsSsize_t(PyTuple_GET_ITEM(t, 3));
        s->max_len = PyLong_AsSsize_t(PyTuple_GET_ITEM(t, 4));
        s->flo = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 5));
        s->fhi = PyFloat_AsDouble(PyTuple_GET_ITEM(t, 6));
        if (op == OP_FREE) {
            PyObject *mid = PyTuple_GET_ITEM(t, 7);
            if (!PyBytes_Check(mid)) {
                PyErr_SetString(PyExc_TypeError, "an array's middle is bytes");
                return -1;
            }
            s->bytes = Py_NewRef(mid);
        }
        if (PyErr_Occurred())
            return -1;
        PyArray_Descr *descr = (PyArray_Descr *)s->dtype;
        if ((s->width != 4 && s->width != 8) || descr->kind != 'f' || PyDataType_ELSIZE(descr) != s->width
            || !PyArray_ISNBO(descr->byteorder) || s->max_len < 0) {
            PyErr_SetString(PyExc_ValueError, "arrays are native little-endian float32 or float64, counts >= 0");
            return -1;
        }
        f32_bounds(s->flo, s->fhi, &s->flo32, &s->fhi32);
        break;
    case OP_OPT: {
        PyObject *header = PyTuple_GET_ITEM(t, 2);
        if (!PyBytes_Check(header)) {
            PyErr_SetString(PyExc_TypeError, "an optional array's header is bytes");
            return -1;
        }
        s->bytes = Py_NewRef(header);
        s->inner = PyMem_Calloc(1, sizeof(Step));
        if (s->inner == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        if (parse_step(PyTuple_GET_ITEM(t, 3), s->inner) < 0)
            return -1;
        if (s->inner->op != OP_FIXED && s->inner->op != OP_FREE) {
            PyErr_SetString(PyExc_ValueError, "an optional field is an array");
            return -1;
        }
        break;
    }
    }
    return PyErr_Occurred() ? -1 : 0;
}

static int
program_parse(PyObject *steps, Program *prog)
{
    if (!PyTuple_Check(steps)) {
        PyErr_SetString(PyExc_TypeError, "the program is a tuple of steps");
        return -1;
    }
    Py_ssize_t n = PyTuple_GET_SIZE(steps);
    prog->steps = PyMem_Calloc(n ? n : 1, sizeof(Step));
    if (prog->steps == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    prog->n = n;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (parse_step(PyTuple_GET_ITEM(steps, i), &prog->steps[i]) < 0)
            return -1;
    }
    return 0;
}

/* ------------------------------------------------------------------------------------------ */
/* decoding */

static inline uint64_t
be64(const unsigned char *p)
{
    uint64_t v = 0;
    for (int k = 0; k < 8; k++)
        v = (v << 8) | p[k];
    return v;
}

static inline uint32_t
be32(const unsigned char *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

static inline double
f64_of_bits(uint64_t bits)
{
    double x;
    memcpy(&x, &bits, 8);
    return x;
}

/* The float32 bounds equivalent to double bounds [lo, hi] for finite float32 items: the
   smallest float >= lo and the largest <= hi, clamped to the finite floats so that the two
   comparisons also reject NaN and +-inf. Empty (lo > hi) when no finite float fits. */
static void
f32_bounds(double lo, double hi, float *lof, float *hif)
{
    if (lo <= -FLT_MAX)
        *lof = -FLT_MAX;
    else if (lo > FLT_MAX)
        *lof = INFINITY;
    else {
        *lof = (float)lo;
        if ((double)*lof < lo)
            *lof = nextafterf(*lof, INFINITY);
    }
    if (hi >= FLT_MAX)
        *hif = FLT_MAX;
    else if (hi < -FLT_MAX)
        *hif = -INFINITY;
    else {
        *hif = (float)hi;
        if ((double)*hif > hi)
            *hif = nextafterf(*hif, -INFINITY);
    }
}

/* All items finite and within the bounds; no branch in the float32 loop, which the compiler
   vectorises (the arrays that are long, audio, PSD and depth profiles, are float32). */
static int
f32_ok(const unsigned char *data, Py_ssize_t count, float lo, float hi)
{
    if (count > 0 && !(lo <= hi && isfinite(lo) && isfinite(hi)))
        return 0;
    int ok = 1;
    for (Py_ssize_t k = 0; k < count; k++) {
        float x;
        memcpy(&x, data + 4 * k, 4);
        ok &= (x >= lo) & (x <= hi);
    }
    return ok;
}

static int
f64_ok(const unsigned char *data, Py_ssize_t count, double lo, double hi)
{
    for (Py_ssize_t k = 0; k < count; k++) {
        double x;
        memcpy(&x, data + 8 * k, 8);
        if (!(isfinite(x) && x >= lo && x <= hi))
            return 0;
    }
    return 1;
}

/* A Decoder or an Encoder: one message class's program and the Python code it defers to. */
typedef struct {
    PyObject_HEAD
    PyObject *cls;
    PyObject *fallback;      /* the generated Python decode(payload) / encode(msg) */
    Py_ssize_t max_payload;  /* Decoder only */
    Program prog;
    Py_ssize_t nfields;
} Codec;

typedef Codec Decoder;
typedef Codec Encoder;

/* Parsed values, one per field step, in order; NULL marks "not yet". */
#define MAX_FIELDS 64

/* A float map (str keys of at most 128 code points, finite float values, at most 256 entries)
   running from *o to the end, in the spellings msgpack writes for one; 0 for anything else,
   which the Python decoder then judges (other spellings, duplicate keys and all). */
static int
decode_float_map(const unsigned char *p, Py_ssize_t len, Py_ssize_t *o, PyObject **out)
{
    Py_ssize_t at = *o, n;
    if (len - at < 1)
        return 0;
    unsigned char tag = p[at++];
    if ((tag & 0xf0) == 0x80)
        n = tag & 0x0f;
    else if (tag == 0xde && len - at >= 2) {
        n = ((Py_ssize_t)p[at] << 8) | p[at + 1];
        at += 2;
    }
    else
        return 0;
    if (n > 256)
        return 0;
    PyObject *map = PyDict_New();
    if (map == NULL)
        return -1;
    for (Py_ssize_t k = 0; k < n; k++) {
        if (len - at < 1)
            goto reject;
        unsigned char kt = p[at++];
        Py_ssize_t klen;
        if ((kt & 0xe0) == 0xa0)
            klen = kt & 0x1f;
        else if (kt == 0xd9 && len - at >= 1)
            klen = p[at++];
        else
            goto reject;
        if (len - at < klen + 9 || p[at + klen] != 0xcb)
            goto reject;
        double x = f64_of_bits(be64(p + at + klen + 1));
        if (!isfinite(x))
            goto reject;
        PyObject *key = PyUnicode_DecodeUTF8((const char *)p + at, klen, "strict");
        if (key == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_UnicodeDecodeError))
                goto error;
            PyErr_Clear();
            goto reject;
        }
        if (PyUnicode_GET_LENGTH(key) > 128 || PyDict_Contains(map, key) != 0) {
            Py_DECREF(key);
            goto reject;  /* too long, or a duplicate (or an error, which the Python path meets too) */
        }
        PyObject *value = PyFloat_FromDouble(x);
        int failed = value == NULL || PyDict_SetItem(map, key, value) < 0;
        Py_DECREF(key);
        Py_XDECREF(value);
        if (failed)
            goto error;
        at += klen + 9;
    }
    *o = at;
    *out = map;
    return 1;
reject:
    PyErr_Clear();
    Py_DECREF(map);
    return 0;
error:
    Py_DECREF(map);
    return -1;
}

/* Parse one array step at *o. Returns 1 with *out set (a new ndarray), 0 when the payload does
   not fit the layout, -1 on a Python error. */
static int
decode_array(Decoder *self, const Step *s, PyObject *payload, Py_ssize_t *o, PyObject **out)
{
    const unsigned char *p = (const unsigned char *)PyBytes_AS_STRING(payload);
    Py_ssize_t len = PyBytes_GET_SIZE(payload);
    Py_ssize_t count, nbytes, at = *o;
    uint64_t wire_count, wire_nbytes;
    if (s->op == OP_FIXED) {
        count = s->max_len;
        nbytes = count * s->width;
    }
    else {
        Py_ssize_t mid = PyBytes_GET_SIZE(s->bytes);
        if (len - at < 8 + mid)
            return 0;
        wire_count = be32(p + at);
        if (memcmp(p + at + 4, PyBytes_AS_STRING(s->bytes), mid) != 0)
            return 0;
        wire_nbytes = be32(p + at + 4 + mid);
        at += 8 + mid;
        if (wire_count > (uint64_t)s->max_len || wire_nbytes != wire_count * (uint64_t)s->width)
            return 0;
        count = (Py_ssize_t)wire_count;  /* <= max_len: fits */
        nbytes = count * s->width;
    }
    if (len - at < nbytes)
        return 0;
    if (!(s->width == 4 ? f32_ok(p + at, count, s->flo32, s->fhi32) : f64_ok(p + at, count, s->flo, s->fhi)))
        return 0;
    /* A read-only array over the payload, which it keeps alive: what frombuffer of a slice
       gives, for a tenth of frombuffer's cost. Where the items are not aligned in the payload,
       over an (aligned) copy of them, as the Python paths give. */
    PyObject *base = payload;
    const unsigned char *data = p + at;
    if ((uintptr_t)data % (uintptr_t)s->width != 0) {
        base = PyBytes_FromStringAndSize((const char *)data, nbytes);
        if (base == NULL)
            return -1;
        data = (const unsigned char *)PyBytes_AS_STRING(base);
    }
    else
        Py_INCREF(base);
    npy_intp dims[1] = {count};
    Py_INCREF(s->dtype);  /* stolen */
    *out = PyArray_NewFromDescr(&PyArray_Type, (PyArray_Descr *)s->dtype, 1, dims, NULL, (void *)data, 0, NULL);
    if (*out == NULL) {
        Py_DECREF(base);
        return -1;
    }
    if (PyArray_SetBaseObject((PyArrayObject *)*out, base) < 0) {  /* steals base */
        Py_CLEAR(*out);
        return -1;
    }
    *o = at + nbytes;
    return 1;
}

/* Returns 1 with values filled, 0 when the payload does not fit, -1 on a Python error. */
static int
decode_fields(Decoder *self, PyObject *payload, PyObject **values)
{
    const unsigned char *p = (const unsigned char *)PyBytes_AS_STRING(payload);
    Py_ssize_t len = PyBytes_GET_SIZE(payload), o = 0, f = 0;
    for (Py_ssize_t i = 0; i < self->prog.n; i++) {
        const Step *s = &self->prog.steps[i];
        PyObject *value = NULL;
        switch (s->op) {
        case OP_CONST: {
            Py_ssize_t n = PyBytes_GET_SIZE(s->bytes);
            if (len - o < n || memcmp(p + o, PyBytes_AS_STRING(s->bytes), n) != 0)
                return 0;
            o += n;
            continue;
        }
        case OP_F64: {
            if (len - o < 8)
                return 0;
            double x = f64_of_bits(be64(p + o));
            if (!(isfinite(x) && x >= s->flo && x <= s->fhi))
                return 0;
            o += 8;
            value = PyFloat_FromDouble(x);
            break;
        }
        case OP_I64: {
            if (len - o < 8)
                return 0;
            int64_t x = (int64_t)be64(p + o);
            if (x < s->ilo || x > s->ihi)
                return 0;
            o += 8;
            value = PyLong_FromLongLong(x);
            break;
        }
        case OP_U64: {
            if (len - o < 8)
                return 0;
            uint64_t x = be64(p + o);
            if (x < s->ulo || x > s->uhi)
                return 0;
            o += 8;
            value = PyLong_FromUnsignedLongLong(x);
            break;
        }
        case OP_BOOL:
            if (len - o < 1 || (p[o] != 0xc2 && p[o] != 0xc3))
                return 0;
            value = Py_NewRef(p[o] == 0xc3 ? Py_True : Py_False);
            o += 1;
            break;
        case OP_STR: {
            if (len - o < s->width)
                return 0;
            uint64_t wire_n = s->width == 1 ? p[o] : s->width == 2 ? ((uint64_t)p[o] << 8) | p[o + 1] : be32(p + o);
            o += s->width;
            if ((uint64_t)(len - o) < wire_n)
                return 0;
            Py_ssize_t n = (Py_ssize_t)wire_n;
            if (s->choices != NULL) {
                for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(s->choices); k++) {
                    PyObject *c = PyTuple_GET_ITEM(s->choices, k);
                    Py_ssize_t clen;
                    const char *cs = PyUnicode_AsUTF8AndSize(c, &clen);
                    if (cs == NULL)
                        return -1;
                    if (clen == n && memcmp(cs, p + o, n) == 0) {
                        value = Py_NewRef(c);
                        break;
                    }
                }
                if (value == NULL)
                    return 0;
            }
            else {
                value = PyUnicode_DecodeUTF8((const char *)p + o, n, "strict");
                if (value == NULL) {
                    if (!PyErr_ExceptionMatches(PyExc_UnicodeDecodeError))
                        return -1;
                    PyErr_Clear();
                    return 0;
                }
                if (PyUnicode_GET_LENGTH(value) > s->max_len) {
                    Py_DECREF(value);
                    return 0;
                }
            }
            o += n;
            break;
        }
        case OP_FIXED:
        case OP_FREE: {
            int r = decode_array(self, s, payload, &o, &value);
            if (r <= 0)
                return r;
            break;
        }
        case OP_OPT: {
            if (len - o >= 1 && p[o] == 0xc0) {
                value = Py_NewRef(Py_None);
                o += 1;
                break;
            }
            Py_ssize_t n = PyBytes_GET_SIZE(s->bytes);
            if (len - o < n || memcmp(p + o, PyBytes_AS_STRING(s->bytes), n) != 0)
                return 0;
            o += n;
            int r = decode_array(self, s->inner, payload, &o, &value);
            if (r <= 0)
                return r;
            break;
        }
        case OP_TAIL: {
            int r = decode_float_map(p, len, &o, &value);
            if (r <= 0)
                return r;
            break;
        }
        }
        if (value == NULL)
            return -1;
        values[f++] = value;
    }
    return o == len ? 1 : 0;
}

static PyObject *
Decoder_call(Decoder *self, PyObject *args, PyObject *kwargs)
{
    PyObject *payload;
    if (self->cls == NULL) {
        PyErr_SetString(PyExc_TypeError, "the codec was not initialised");
        return NULL;
    }
    if (kwargs != NULL && PyDict_GET_SIZE(kwargs) != 0) {
        PyErr_SetString(PyExc_TypeError, "decode() takes no keyword arguments");
        return NULL;
    }
    if (!PyArg_UnpackTuple(args, "decode", 1, 1, &payload))
        return NULL;
    if (!PyBytes_CheckExact(payload) || PyBytes_GET_SIZE(payload) > self->max_payload)
        return PyObject_CallOneArg(self->fallback, payload);

    PyObject *values[MAX_FIELDS] = {NULL};
    int r = decode_fields(self, payload, values);
    PyObject *msg = NULL;
    if (r == 1) {
        static PyObject *empty = NULL;
        if (empty == NULL && (empty = PyTuple_New(0)) == NULL)
            goto done;
        msg = PyBaseObject_Type.tp_new((PyTypeObject *)self->cls, empty, NULL);
        if (msg == NULL)
            goto done;
        Py_ssize_t f = 0;
        for (Py_ssize_t i = 0; i < self->prog.n; i++) {
            const Step *s = &self->prog.steps[i];
            if (s->op == OP_CONST)
                continue;
            /* object.__setattr__: a frozen dataclass's own __setattr__ refuses */
            if (PyObject_GenericSetAttr(msg, s->name, values[f++]) < 0) {
                Py_CLEAR(msg);
                goto done;
            }
        }
    }
done:
    for (Py_ssize_t k = 0; k < self->nfields; k++)
        Py_XDECREF(values[k]);
    if (r == 0)
        return PyObject_CallOneArg(self->fallback, payload);
    return msg;
}

static int
count_fields(const Program *prog, Py_ssize_t *nfields)
{
    *nfields = 0;
    for (Py_ssize_t i = 0; i < prog->n; i++)
        *nfields += prog->steps[i].op != OP_CONST;
    if (*nfields > MAX_FIELDS) {
        PyErr_Format(PyExc_ValueError, "at most %d fields", MAX_FIELDS);
        return -1;
    }
    return 0;
}

static int
Codec_setup(Codec *self, PyObject *cls, PyObject *program, PyObject *fallback)
{
    if (self->prog.steps != NULL) {
        PyErr_SetString(PyExc_TypeError, "a codec is initialised once");
        return -1;
    }
    if (program_parse(program, &self->prog) < 0 || count_fields(&self->prog, &self->nfields) < 0) {
        program_clear(&self->prog);
        return -1;
    }
    self->cls = Py_NewRef(cls);
    self->fallback = Py_NewRef(fallback);
    return 0;
}

static int
Codec_traverse(Codec *self, visitproc visit, void *arg)
{
    Py_VISIT(self->cls);
    Py_VISIT(self->fallback);
    return 0;
}

static int
Codec_clear(Codec *self)
{
    Py_CLEAR(self->cls);
    Py_CLEAR(self->fallback);
    return 0;
}

static void
Codec_dealloc(Codec *self)
{
    PyObject_GC_UnTrack(self);
    Codec_clear(self);
    program_clear(&self->prog);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int
Decoder_init(Decoder *self, PyObject *args, PyObject *kwargs)
{
    static char *kwlist[] = {"cls", "program", "fallback", "max_payload", NULL};
    PyObject *cls, *program, *fallback;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "O!OOn", kwlist, &PyType_Type, &cls, &program, &fallback,
                                     &self->max_payload))
        return -1;
    return Codec_setup(self, cls, program, fallback);
}

static PyTypeObject DecoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "afrg_shared._ccodec.Decoder",
    .tp_doc = PyDoc_STR("Decoder(cls, program, fallback, max_payload)(payload)"),
    .tp_basicsize = sizeof(Codec),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Decoder_init,
    .tp_call = (ternaryfunc)Decoder_call,
    .tp_traverse = (traverseproc)Codec_traverse,
    .tp_clear = (inquiry)Codec_clear,
    .tp_dealloc = (destructor)Codec_dealloc,
};

/* ------------------------------------------------------------------------------------------ */
/* encoding */


static inline void
put_be64(unsigned char *p, uint64_t v)
{
    for (int k = 7; k >= 0; k--) {
        p[k] = (unsigned char)v;
        v >>= 8;
    }
}

static inline void
put_be32(unsigned char *p, uint32_t v)
{
    p[0] = (unsigned char)(v >> 24);
    p[1] = (unsigned char)(v >> 16);
    p[2] = (unsigned char)(v >> 8);
    p[3] = (unsigned char)v;
}

/* What one field contributes: filled by the sizing pass, written by the second. */
typedef struct {
    PyObject *obj;     /* the attribute (new reference) */
    Py_buffer view;    /* arrays */
    int has_view;
    const char *utf8;  /* OP_STR */
    Py_ssize_t size;   /* OP_STR bytes; arrays: item count */
    uint64_t bits;     /* numbers */
} Part;

/* Size of one array part, or -1 when the value cannot be encoded here. */
static Py_ssize_t
size_array(const Step *s, Part *part)
{
    if (!PyArray_CheckExact(part->obj)
        || !PyArray_EquivTypes(PyArray_DESCR((PyArrayObject *)part->obj), (PyArray_Descr *)s->dtype))
        return -1;  /* what the constructor would not have let through: the Python path decides */
    if (PyObject_GetBuffer(part->obj, &part->view, PyBUF_C_CONTIGUOUS) < 0) {
        PyErr_Clear();
        return -1;
    }
    part->has_view = 1;
    if (part->view.ndim != 1 || part->view.itemsize != s->width || part->view.len % s->width != 0)
        return -1;
    part->size = part->view.len / s->width;
    if (s->op == OP_FIXED)
        return part->size == s->max_len ? part->view.len : -1;
    if (part->size > UINT32_MAX || part->view.len > UINT32_MAX)
        return -1;
    return 8 + PyBytes_GET_SIZE(s->bytes) + part->view.len;
}

/* Packed size of a float map as msgpack writes it (fixmap/map16, fixstr/str8 keys, float64
   values), or -1 when it is anything the Python encoder should handle. */
static Py_ssize_t
size_float_map(PyObject *map)
{
    if (!PyDict_CheckExact(map) || PyDict_GET_SIZE(map) > 0xffff)
        return -1;
    Py_ssize_t n = PyDict_GET_SIZE(map), total = n <= 15 ? 1 : 3, pos = 0, klen;
    PyObject *k, *v;
    while (PyDict_Next(map, &pos, &k, &v)) {
        if (!PyUnicode_CheckExact(k) || !PyFloat_CheckExact(v))
            return -1;
        if (PyUnicode_AsUTF8AndSize(k, &klen) == NULL) {
            PyErr_Clear();
            return -1;
        }
        if (klen > 0xff)
            return -1;
        total += (klen <= 31 ? 1 : 2) + klen + 9;
    }
    return total;
}

static unsigned char *
write_float_map(PyObject *map, unsigned char *w)
{
    Py_ssize_t n = PyDict_GET_SIZE(map), pos = 0, klen;
    PyObject *k, *v;
    if (n <= 15)
        *w++ = (unsigned char)(0x80 | n);
    else {
        *w++ = 0xde;
        *w++ = (unsigned char)(n >> 8);
        *w++ = (unsigned char)n;
    }
    while (PyDict_Next(map, &pos, &k, &v)) {
        const char *key = PyUnicode_AsUTF8AndSize(k, &klen);  /* cached by the sizing pass */
        if (klen <= 31)
            *w++ = (unsigned char)(0xa0 | klen);
        else {
            *w++ = 0xd9;
            *w++ = (unsigned char)klen;
        }
        memcpy(w, key, klen);
        w += klen;
        *w++ = 0xcb;
        double d = PyFloat_AS_DOUBLE(v);
        uint64_t bits;
        memcpy(&bits, &d, 8);
        put_be64(w, bits);
        w += 8;
    }
    return w;
}

static unsigned char *
write_array(const Step *s, const Part *part, unsigned char *w)
{
    if (s->op == OP_FREE) {
        Py_ssize_t mid = PyBytes_GET_SIZE(s->bytes);
        put_be32(w, (uint32_t)part->size);
        memcpy(w + 4, PyBytes_AS_STRING(s->bytes), mid);
        put_be32(w + 4 + mid, (uint32_t)part->view.len);
        w += 8 + mid;
    }
    memcpy(w, part->view.buf, part->view.len);
    return w + part->view.len;
}

/* Total payload size, or -1 (fall back) / -2 (Python error). */
static Py_ssize_t
size_fields(Encoder *self, PyObject *msg, Part *parts)
{
    Py_ssize_t total = 0, f = 0;
    for (Py_ssize_t i = 0; i < self->prog.n; i++) {
        const Step *s = &self->prog.steps[i];
        if (s->op == OP_CONST) {
            total += PyBytes_GET_SIZE(s->bytes);
            continue;
        }
        Part *part = &parts[f++];
        part->obj = PyObject_GetAttr(msg, s->name);
        if (part->obj == NULL)
            return -2;
        PyObject *x = part->obj;
        switch (s->op) {
        case OP_F64: {
            if (!PyFloat_CheckExact(x))
                return -1;
            double d = PyFloat_AS_DOUBLE(x);
            memcpy(&part->bits, &d, 8);
            total += 8;
            break;
        }
        case OP_I64:
        case OP_U64: {
            if (!PyLong_CheckExact(x))
                return -1;
            if (s->op == OP_I64) {
                long long v = PyLong_AsLongLong(x);
                if (v == -1 && PyErr_Occurred()) {
                    PyErr_Clear();
                    return -1;
                }
                part->bits = (uint64_t)v;
            }
            else {
                unsigned long long v = PyLong_AsUnsignedLongLong(x);
                if (v == (unsigned long long)-1 && PyErr_Occurred()) {
                    PyErr_Clear();
                    return -1;
                }
                part->bits = v;
            }
            total += 8;
            break;
        }
        case OP_BOOL:
            if (x != Py_True && x != Py_False)
                return -1;
            total += 1;
            break;
        case OP_STR: {
            if (!PyUnicode_CheckExact(x))
                return -1;
            part->utf8 = PyUnicode_AsUTF8AndSize(x, &part->size);
            if (part->utf8 == NULL) {  /* surrogates: the Python path raises what msgpack would */
                PyErr_Clear();
                return -1;
            }
            Py_ssize_t most = s->width == 1 ? 0xFF : s->width == 2 ? 0xFFFF : (Py_ssize_t)UINT32_MAX;
            if (part->size > most)
                return -1;
            total += s->width + part->size;
            break;
        }
        case OP_FIXED:
        case OP_FREE: {
            Py_ssize_t n = size_array(s, part);
            if (n < 0)
                return -1;
            total += n;
            break;
        }
        case OP_OPT:
            if (x == Py_None) {
                total += 1;
            }
            else {
                Py_ssize_t n = size_array(s->inner, part);
                if (n < 0)
                    return -1;
                total += PyBytes_GET_SIZE(s->bytes) + n;
            }
            break;
        case OP_TAIL: {
            Py_ssize_t n = size_float_map(x);
            if (n < 0)
                return -1;
            total += n;
            break;
        }
        }
    }
    return total;
}

static void
write_fields(Encoder *self, const Part *parts, unsigned char *w)
{
    Py_ssize_t f = 0;
    for (Py_ssize_t i = 0; i < self->prog.n; i++) {
        const Step *s = &self->prog.steps[i];
        if (s->op == OP_CONST) {
            Py_ssize_t n = PyBytes_GET_SIZE(s->bytes);
            memcpy(w, PyBytes_AS_STRING(s->bytes), n);
            w += n;
            continue;
        }
        const Part *part = &parts[f++];
        switch (s->op) {
        case OP_F64:
        case OP_I64:
        case OP_U64:
            put_be64(w, part->bits);
            w += 8;
            break;
        case OP_BOOL:
            *w++ = part->obj == Py_True ? 0xc3 : 0xc2;
            break;
        case OP_STR:
            if (s->width == 1)
                *w = (unsigned char)part->size;
            else if (s->width == 2) {
                w[0] = (unsigned char)(part->size >> 8);
                w[1] = (unsigned char)part->size;
            }
            else
                put_be32(w, (uint32_t)part->size);
            w += s->width;
            memcpy(w, part->utf8, part->size);
            w += part->size;
            break;
        case OP_FIXED:
        case OP_FREE:
            w = write_array(s, part, w);
            break;
        case OP_OPT:
            if (part->obj == Py_None) {
                *w++ = 0xc0;
            }
            else {
                Py_ssize_t n = PyBytes_GET_SIZE(s->bytes);
                memcpy(w, PyBytes_AS_STRING(s->bytes), n);
                w = write_array(s->inner, part, w + n);
            }
            break;
        case OP_TAIL:
            w = write_float_map(part->obj, w);
            break;
        }
    }
}

static PyObject *
Encoder_call(Encoder *self, PyObject *args, PyObject *kwargs)
{
    PyObject *msg;
    if (self->cls == NULL) {
        PyErr_SetString(PyExc_TypeError, "the codec was not initialised");
        return NULL;
    }
    if (kwargs != NULL && PyDict_GET_SIZE(kwargs) != 0) {
        PyErr_SetString(PyExc_TypeError, "encode() takes no keyword arguments");
        return NULL;
    }
    if (!PyArg_UnpackTuple(args, "encode", 1, 1, &msg))
        return NULL;
    if ((PyObject *)Py_TYPE(msg) != self->cls)  /* a subclass has its own codec */
        return PyObject_CallOneArg(self->fallback, msg);

    Part parts[MAX_FIELDS];
    memset(parts, 0, sizeof(Part) * (size_t)self->nfields);
    PyObject *out = NULL;
    Py_ssize_t total = size_fields(self, msg, parts);
    if (total >= 0) {
        out = PyBytes_FromStringAndSize(NULL, total);
        if (out != NULL)
            write_fields(self, parts, (unsigned char *)PyBytes_AS_STRING(out));
    }
    for (Py_ssize_t k = 0; k < self->nfields; k++) {
        if (parts[k].has_view)
            PyBuffer_Release(&parts[k].view);
        Py_XDECREF(parts[k].obj);
    }
    if (total == -1)
        return PyObject_CallOneArg(self->fallback, msg);
    return out;
}

/* An unbound method: ``msg.encode()`` calls it with the message. */
static PyObject *
Encoder_get(PyObject *self, PyObject *obj, PyObject *type)
{
    if (obj == NULL || obj == Py_None)
        return Py_NewRef(self);
    return PyMethod_New(self, obj);
}

static int
Encoder_init(Encoder *self, PyObject *args, PyObject *kwargs)
{
    static char *kwlist[] = {"cls", "program", "fallback", NULL};
    PyObject *cls, *program, *fallback;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "O!OO", kwlist, &PyType_Type, &cls, &program, &fallback))
        return -1;
    return Codec_setup(self, cls, program, fallback);
}

static PyTypeObject EncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "afrg_shared._ccodec.Encoder",
    .tp_doc = PyDoc_STR("Encoder(cls, program, fallback)(msg), usable as a method"),
    .tp_basicsize = sizeof(Codec),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC | Py_TPFLAGS_METHOD_DESCRIPTOR,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Encoder_init,
    .tp_call = (ternaryfunc)Encoder_call,
    .tp_descr_get = Encoder_get,
    .tp_traverse = (traverseproc)Codec_traverse,
    .tp_clear = (inquiry)Codec_clear,
    .tp_dealloc = (destructor)Codec_dealloc,
};

static struct PyModuleDef ccodec_module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "afrg_shared._ccodec",
    .m_doc = "The canonical-layout message codec, compiled (see codec.py).",
    .m_size = -1,
};

PyMODINIT_FUNC
PyInit__ccodec(void)
{
    import_array();
    if (PyType_Ready(&DecoderType) < 0 || PyType_Ready(&EncoderType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&ccodec_module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "Decoder", (PyObject *)&DecoderType) < 0
        || PyModule_AddObjectRef(m, "Encoder", (PyObject *)&EncoderType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
