/* optocool's FMI 2.0 co-simulation export library.
 *
 * Written for optocool from the FMI 2.0.x standard (Modelica Association); it takes the place of
 * pythonfmu's compiled wrapper in the plant FMU. It embeds (or joins) a CPython interpreter and
 * drives the FMU's pythonfmu slave class (``resources/slavemodule.txt`` names its module), with:
 *
 *  - a buffer path for Reals: fmi2SetReal/fmi2GetReal hand the caller's value-reference and value
 *    arrays to the slave as memoryviews over the C arrays (methods ``set_real_buffer(vrs, values)``
 *    and ``get_real_buffer(vrs, out)``), no Python object per value. A slave without these methods
 *    is driven through pythonfmu's list methods ``set_real(list, list)`` / ``get_real(list)``.
 *  - the FMI 2.0 co-simulation state machine: a call not allowed in the instance's state returns
 *    fmi2Error with a logged message and changes nothing;
 *  - fmi2Error (never a crash) for bad arguments: NULL arrays, unknown or freed instances and FMU
 *    states, a GUID that is not the FMU's; a Python exception raised by the slave is logged with
 *    its type, message and location, returns fmi2Error and puts the instance into the error state
 *    (from which fmi2Reset, fmi2SetFMUstate, fmi2GetXXX and fmi2FreeInstance are allowed);
 *  - messages with status fmi2Error or worse reach the host's logger whatever loggingOn says;
 *  - no interpreter finalisation: in a C host the library starts Python once and leaves it
 *    running until the process exits (finalising an interpreter that has imported NumPy is not
 *    supported by NumPy), and no Python object ever points into this library, so dlclose is safe.
 *
 * The calling convention of the buffer path is documented in docs/native_fmi.md.
 * SPDX-License-Identifier: MIT
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define EXPORT FMI2_Export

/* ------------------------------------------------------------------------------------------ */
/* instance and FMU-state records                                                             */

enum { ST_INSTANTIATED = 1, ST_INIT = 2, ST_STEP = 4, ST_TERMINATED = 8, ST_ERROR = 16, ST_FATAL = 32 };
#define ST_ANY (ST_INSTANTIATED | ST_INIT | ST_STEP | ST_TERMINATED | ST_ERROR)

static const char *state_name(int s) {
    switch (s) {
    case ST_INSTANTIATED: return "instantiated";
    case ST_INIT: return "initialization mode";
    case ST_STEP: return "slave initialized (stepping)";
    case ST_TERMINATED: return "terminated";
    case ST_ERROR: return "error";
    case ST_FATAL: return "fatal";
    default: return "unknown";
    }
}

typedef struct FmuState {
    struct FmuState *next;
    PyObject *state;  /* what the slave's _get_fmu_state returned */
    PyObject *bytes;  /* cached _fmu_state_to_bytes(state), or NULL */
} FmuState;

typedef struct {
    char *name;
    char *resources; /* file system path of the resources folder */
    fmi2CallbackFunctions cb;
    int logging_on;
    char **categories; /* enabled log categories (NULL: all) */
    size_t n_categories;
    int state;
    int visible;
    PyObject *cls;    /* the slave class */
    PyObject *slave;  /* its instance */
    PyObject *set_buf, *get_buf; /* bound buffer methods, or NULL (list fallback) */
    PyObject *do_step;           /* bound slave.do_step */
    /* the direct path (docs/native_fmi.md): the slave's Real buffer, settable masks, input ranges */
    int direct;
    Py_buffer reals, settable_init, settable_step, ranges;
    PyObject *strings; /* list of bytes kept alive for fmi2GetString results */
    FmuState *states;
} Component;

/* Registry of live instances: every call checks its fmi2Component against it, so a freed or
 * foreign pointer (fmi2FreeInstance twice, a handle of another FMU) is refused, never used. */
static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static Component **g_live = NULL;
static size_t g_n_live = 0, g_cap_live = 0;
static PyObject *g_boot = NULL; /* namespace of the bootstrap code below */
static PyObject *g_name_stale = NULL, *g_name_queue = NULL; /* interned attribute names */

static int registry_add(Component *c) {
    int ok = 1;
    pthread_mutex_lock(&g_lock);
    if (g_n_live == g_cap_live) {
        size_t cap = g_cap_live ? 2 * g_cap_live : 16;
        Component **p = realloc(g_live, cap * sizeof *p);
        if (p) {
            g_live = p;
            g_cap_live = cap;
        } else {
            ok = 0;
        }
    }
    if (ok) g_live[g_n_live++] = c;
    pthread_mutex_unlock(&g_lock);
    return ok;
}

static int registry_has(const void *c) {
    int found = 0;
    if (!c) return 0;
    pthread_mutex_lock(&g_lock);
    for (size_t i = 0; i < g_n_live; i++)
        if (g_live[i] == c) { found = 1; break; }
    pthread_mutex_unlock(&g_lock);
    return found;
}

static int registry_remove(const void *c) {
    int found = 0;
    pthread_mutex_lock(&g_lock);
    for (size_t i = 0; i < g_n_live; i++)
        if (g_live[i] == c) {
            g_live[i] = g_live[--g_n_live];
            found = 1;
            break;
        }
    pthread_mutex_unlock(&g_lock);
    return found;
}

__attribute__((destructor)) static void on_unload(void) {
    /* dlclose or process exit: release only C memory. Python objects of instances the host did
     * not free are left to the interpreter (touching Python here could run during or after its
     * finalisation). */
    pthread_mutex_lock(&g_lock);
    free(g_live);
    g_live = NULL;
    g_n_live = g_cap_live = 0;
    pthread_mutex_unlock(&g_lock);
}

/* ------------------------------------------------------------------------------------------ */
/* logging                                                                                    */

static int category_enabled(const Component *c, const char *category) {
    if (!c->categories) return 1;
    for (size_t i = 0; i < c->n_categories; i++)
        if (strcmp(c->categories[i], category) == 0) return 1;
    return 0;
}

/* The logger's message is a printf format (FMI 2.0, 2.1.5): pass it with '%' doubled. */
static void emit(const Component *c, fmi2Status status, const char *category, const char *msg) {
    if (!c || !c->cb.logger) return;
    if (status < fmi2Error && !(c->logging_on && category_enabled(c, category))) return;
    size_t n = 0;
    for (const char *p = msg; *p; p++) n += (*p == '%') ? 2 : 1;
    char *esc = malloc(n + 1);
    if (!esc) return;
    char *q = esc;
    for (const char *p = msg; *p; p++) {
        *q++ = *p;
        if (*p == '%') *q++ = '%';
    }
    *q = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name ? c->name : "?", status, category, esc);
    free(esc);
}

static const char *status_category(fmi2Status s) {
    switch (s) {
    case fmi2OK: return "logAll";
    case fmi2Warning: return "logStatusWarning";
    case fmi2Discard: return "logStatusDiscard";
    case fmi2Error: return "logStatusError";
    case fmi2Fatal: return "logStatusFatal";
    default: return "logAll";
    }
}

static void logf_(const Component *c, fmi2Status status, const char *fmt, ...) {
    char buf[2048];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    emit(c, status, status_category(status), buf);
}

/* A call with a handle that is not a live instance of this FMU: there is no logger to use. */
static fmi2Status bad_handle(const char *fn) {
    fprintf(stderr, "optocool FMU: %s called with an unknown or already freed instance; ignored\n", fn);
    return fmi2Error;
}

/* ------------------------------------------------------------------------------------------ */
/* Python                                                                                     */

static const char BOOT[] =
    "import importlib, inspect, sys, traceback\n"
    "def load(resources, module_name):\n"
    "    if resources not in sys.path:\n"
    "        sys.path.insert(0, resources)\n"
    "    mod = importlib.import_module(module_name)\n"
    "    from pythonfmu.fmi2slave import Fmi2Slave\n"
    "    cands = [c for c in vars(mod).values() if inspect.isclass(c) and issubclass(c, Fmi2Slave)\n"
    "             and not inspect.isabstract(c)]\n"
    "    own = [c for c in cands if c.__module__ == mod.__name__] or cands\n"
    "    if not own:\n"
    "        raise ImportError(f'no Fmi2Slave subclass in module {module_name!r}')\n"
    "    return max(own, key=lambda c: len(c.__mro__))\n"
    "def describe(e):\n"
    "    msg = ''.join(traceback.format_exception_only(type(e), e)).strip()\n"
    "    tb = traceback.extract_tb(e.__traceback__)\n"
    "    if tb:\n"
    "        f = tb[-1]\n"
    "        msg += f' (in {f.name}, {f.filename}:{f.lineno})'\n"
    "    return msg\n"
    "def drain(slave):\n"
    "    q = getattr(slave, 'log_queue', None)\n"
    "    if not q:\n"
    "        return ()\n"
    "    out = [(int(m.status), str(m.category), str(m.msg)) for m in q]\n"
    "    q.clear()\n"
    "    return out\n";

static int g_started_python = 0; /* this library called Py_InitializeEx */
static int g_python_seen = 0;    /* an interpreter ran this library's Python code */

static int py_finalizing(void) {
#if PY_VERSION_HEX >= 0x030D0000
    return Py_IsFinalizing();
#else
    return _Py_IsFinalizing();
#endif
}

/* Make sure an interpreter runs and this thread holds the GIL; 0 (no Python call allowed) while the
 * interpreter shuts down or after it did. Py_FinalizeEx marks the runtime finalizing and not
 * initialized *before* it clears the modules, so an FMU freed from a __del__ then (libcosimpy's
 * CosimExecution at module level) must neither take the GIL nor start a second interpreter
 * (which aborted with "drop_gil: GIL is not locked"): an interpreter that ran once and is no
 * longer initialized is gone, not yet to be started. */
static int py_enter(PyGILState_STATE *g) {
    if (py_finalizing()) return 0;
    if (!Py_IsInitialized()) {
        pthread_mutex_lock(&g_lock);
        if (!Py_IsInitialized() && !g_python_seen) {
            Py_InitializeEx(0); /* no signal handlers: the host owns them */
            g_started_python = 1;
            PyEval_SaveThread();
        }
        pthread_mutex_unlock(&g_lock);
        if (!Py_IsInitialized() || py_finalizing()) return 0;
    }
    *g = PyGILState_Ensure();
    g_python_seen = 1;
    return 1;
}

#define PY_ENTER(c, fn)                                                                         \
    PyGILState_STATE gil_;                                                                      \
    if (!py_enter(&gil_)) {                                                                     \
        logf_(c, fmi2Error, "%s: the Python interpreter is shutting down", fn);                \
        return fmi2Error;                                                                       \
    }
#define PY_LEAVE() PyGILState_Release(gil_)

static PyObject *boot(void) {
    if (g_boot) return g_boot;
    PyObject *ns = PyDict_New();
    if (!ns) return NULL;
    PyObject *builtins = PyEval_GetBuiltins();
    if (PyDict_SetItemString(ns, "__builtins__", builtins) < 0) { Py_DECREF(ns); return NULL; }
    PyObject *r = PyRun_String(BOOT, Py_file_input, ns, ns);
    if (!r) { Py_DECREF(ns); return NULL; }
    Py_DECREF(r);
    g_boot = ns;
    return g_boot;
}

/* The pending Python exception as one line (type: message (in func, file:line)); clears it. */
static void exc_message(char *buf, size_t n) {
    PyObject *type, *value, *tb;
    PyErr_Fetch(&type, &value, &tb);
    PyErr_NormalizeException(&type, &value, &tb);
    snprintf(buf, n, "unknown Python error");
    if (!value) goto done;
    if (tb) PyException_SetTraceback(value, tb);
    PyObject *ns = boot();
    PyObject *fn = ns ? PyDict_GetItemString(ns, "describe") : NULL;
    PyObject *s = fn ? PyObject_CallOneArg(fn, value) : NULL;
    if (!s) {
        PyErr_Clear();
        s = PyObject_Str(value);
    }
    if (s) {
        const char *u = PyUnicode_AsUTF8(s);
        if (u) snprintf(buf, n, "%s", u);
        else PyErr_Clear();
        Py_DECREF(s);
    } else {
        PyErr_Clear();
    }
done:
    Py_XDECREF(type);
    Py_XDECREF(value);
    Py_XDECREF(tb);
}

/* Forward the slave's queued log messages to the host (call with the GIL held). */
static void drain_log(Component *c) {
    if (!c->slave || !g_boot) return;
    if (g_name_queue) { /* an empty list: nothing to forward, no Python call */
        PyObject *q = PyObject_GetAttr(c->slave, g_name_queue);
        int empty = q && PyList_CheckExact(q) && PyList_GET_SIZE(q) == 0;
        Py_XDECREF(q);
        if (!q) PyErr_Clear();
        if (empty) return;
    }
    PyObject *fn = PyDict_GetItemString(g_boot, "drain");
    PyObject *msgs = fn ? PyObject_CallOneArg(fn, c->slave) : NULL;
    if (!msgs) {
        PyErr_Clear();
        return;
    }
    Py_ssize_t n = PySequence_Size(msgs);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *m = PySequence_GetItem(msgs, i);
        int st;
        const char *cat, *txt;
        if (m && PyArg_ParseTuple(m, "iss", &st, &cat, &txt))
            emit(c, (fmi2Status)st, cat, txt);
        else
            PyErr_Clear();
        Py_XDECREF(m);
    }
    Py_DECREF(msgs);
}

/* A Python exception from the slave: forward its log, report the exception, enter the error
 * state. Returns fmi2Error. */
static fmi2Status py_failed(Component *c, const char *fn) {
    char msg[1800];
    exc_message(msg, sizeof msg);
    drain_log(c);
    logf_(c, fmi2Error, "%s: %s", fn, msg);
    c->state = ST_ERROR;
    return fmi2Error;
}

/* ------------------------------------------------------------------------------------------ */
/* checks                                                                                     */

static Component *checked(fmi2Component h, const char *fn, int allowed, fmi2Status *st) {
    if (!registry_has(h)) {
        *st = bad_handle(fn);
        return NULL;
    }
    Component *c = (Component *)h;
    if (!(c->state & allowed)) {
        logf_(c, fmi2Error, "%s is not allowed in state '%s' (FMI 2.0 co-simulation state machine)%s",
              fn, state_name(c->state),
              c->state == ST_ERROR ? "; after an error call fmi2Reset, fmi2SetFMUstate or fmi2FreeInstance" : "");
        *st = fmi2Error;
        return NULL;
    }
    return c;
}

#define CHECK(fn, allowed)                                                                      \
    fmi2Status st_ = fmi2OK;                                                                    \
    Component *c = checked(h, fn, allowed, &st_);                                               \
    if (!c) return st_;

#define NEED(ptr, what, fn)                                                                     \
    if ((ptr) == NULL) {                                                                        \
        logf_(c, fmi2Error, "%s: %s is NULL", fn, what);                                        \
        return fmi2Error;                                                                       \
    }

/* ------------------------------------------------------------------------------------------ */
/* creating the slave                                                                         */

static char *dupstr(const char *s) {
    size_t n = strlen(s) + 1;
    char *d = malloc(n);
    if (d) memcpy(d, s, n);
    return d;
}

/* file:///a/b, file:/a/b, file://localhost/a/b (percent-encoded) -> /a/b; NULL if not a file URI. */
static char *uri_to_path(const char *uri) {
    const char *p;
    if (strncmp(uri, "file://localhost/", 17) == 0) p = uri + 16;
    else if (strncmp(uri, "file:///", 8) == 0) p = uri + 7;
    else if (strncmp(uri, "file:/", 6) == 0) p = uri + 5;
    else return NULL;
    char *out = malloc(strlen(p) + 1), *q = out;
    if (!out) return NULL;
    for (; *p; p++) {
        if (p[0] == '%' && p[1] && p[2]) {
            char hex[3] = {p[1], p[2], 0};
            char *end;
            long v = strtol(hex, &end, 16);
            if (*end == 0) {
                *q++ = (char)v;
                p += 2;
                continue;
            }
        }
        *q++ = *p;
    }
    *q = '\0';
    size_t n = strlen(out);
    while (n > 1 && out[n - 1] == '/') out[--n] = '\0';
    return out;
}

/* Contents of resources/<name> with trailing white space removed, or NULL. */
static char *read_resource(const char *resources, const char *name) {
    size_t n = strlen(resources) + strlen(name) + 2;
    char *path = malloc(n);
    if (!path) return NULL;
    snprintf(path, n, "%s/%s", resources, name);
    FILE *f = fopen(path, "rb");
    free(path);
    if (!f) return NULL;
    char *buf = malloc(4096);
    size_t k = buf ? fread(buf, 1, 4095, f) : 0;
    fclose(f);
    if (!buf) return NULL;
    buf[k] = '\0';
    while (k && (buf[k - 1] == '\n' || buf[k - 1] == '\r' || buf[k - 1] == ' ' || buf[k - 1] == '\t'))
        buf[--k] = '\0';
    return buf;
}

static void release_direct(Component *c) {
    if (!c->direct) return;
    PyBuffer_Release(&c->reals);
    PyBuffer_Release(&c->settable_init);
    PyBuffer_Release(&c->settable_step);
    PyBuffer_Release(&c->ranges);
    c->direct = 0;
}

/* Take the slave's real_buffers() = (reals, settable_init, settable_step, ranges) for the direct
 * path: one C-contiguous float64 array of every Real by value reference, two bool masks of the same
 * length, and float64 rows [first vr, stop vr, lo, hi] of value ranges. Returns 1 if the direct
 * path is on. GIL held; a slave without real_buffers just has no direct path. */
static int take_direct(Component *c) {
    release_direct(c);
    if (!g_name_stale && !(g_name_stale = PyUnicode_InternFromString("outputs_stale"))) return 0;
    if (!g_name_queue && !(g_name_queue = PyUnicode_InternFromString("log_queue"))) return 0;
    PyObject *t = PyObject_HasAttrString(c->slave, "real_buffers") ? PyObject_CallMethod(c->slave, "real_buffers", NULL)
                                                                    : NULL;
    if (!t || !PyTuple_Check(t) || PyTuple_GET_SIZE(t) != 4) {
        Py_XDECREF(t);
        PyErr_Clear();
        return 0;
    }
    Py_buffer *bufs[4] = {&c->reals, &c->settable_init, &c->settable_step, &c->ranges};
    const int flags[4] = {PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT,
                          PyBUF_C_CONTIGUOUS | PyBUF_FORMAT, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT};
    int got = 0;
    while (got < 4 && PyObject_GetBuffer(PyTuple_GET_ITEM(t, got), bufs[got], flags[got]) == 0) got++;
    Py_DECREF(t);
    int ok = got == 4 && c->reals.itemsize == 8 && c->reals.format && strcmp(c->reals.format, "d") == 0;
    for (int i = 1; ok && i < 3; i++)
        ok = bufs[i]->itemsize == 1 && bufs[i]->len == c->reals.len / 8 && bufs[i]->format &&
             strcmp(bufs[i]->format, "?") == 0;
    ok = ok && c->ranges.itemsize == 8 && c->ranges.format && strcmp(c->ranges.format, "d") == 0 &&
         c->ranges.len % 32 == 0;
    if (!ok) {
        for (int i = 0; i < got; i++) PyBuffer_Release(bufs[i]);
        PyErr_Clear();
        return 0;
    }
    c->direct = 1;
    return 1;
}

/* 1 if every value set to a reference inside a range row [first, stop, lo, hi] lies in [lo, hi]
 * (NaN does not). The rows are read at every call: the slave updates them in place. */
static int in_ranges(const Component *c, const fmi2ValueReference vr[], size_t nvr, const double *x, int run) {
    const double *rows = (const double *)c->ranges.buf;
    const size_t k = (size_t)(c->ranges.len / 32);
    for (size_t j = 0; j < k; j++) {
        const double a = rows[4 * j], b = rows[4 * j + 1], lo = rows[4 * j + 2], hi = rows[4 * j + 3];
        if (!(a >= 0 && b >= a && b <= 4294967296.0)) return 0; /* not a row of references */
        const size_t first = (size_t)a, stop = (size_t)b;
        if (run) { /* the overlap of [vr[0], vr[0] + nvr) with [first, stop) */
            const size_t v0 = vr[0], v1 = v0 + nvr;
            for (size_t i = (first > v0 ? first : v0); i < (stop < v1 ? stop : v1); i++)
                if (!(x[i - v0] >= lo && x[i - v0] <= hi)) return 0;
        } else {
            for (size_t i = 0; i < nvr; i++)
                if (vr[i] >= first && vr[i] < stop && !(x[i] >= lo && x[i] <= hi)) return 0;
        }
    }
    return 1;
}

/* Create c->slave (a fresh instance of c->cls) and look up its methods and buffers. GIL held. */
static int make_slave(Component *c) {
    release_direct(c);
    Py_CLEAR(c->set_buf);
    Py_CLEAR(c->get_buf);
    Py_CLEAR(c->do_step);
    Py_CLEAR(c->slave);
    PyObject *args = PyTuple_New(0);
    PyObject *kw = Py_BuildValue("{s:s,s:s,s:O}", "instance_name", c->name, "resources", c->resources,
                                 "visible", c->visible ? Py_True : Py_False);
    if (args && kw) c->slave = PyObject_Call(c->cls, args, kw);
    Py_XDECREF(args);
    Py_XDECREF(kw);
    if (!c->slave) return 0;
    c->do_step = PyObject_GetAttrString(c->slave, "do_step");
    if (!c->do_step) return 0;
    c->set_buf = PyObject_GetAttrString(c->slave, "set_real_buffer");
    if (!c->set_buf) PyErr_Clear();
    c->get_buf = PyObject_GetAttrString(c->slave, "get_real_buffer");
    if (!c->get_buf) PyErr_Clear();
    take_direct(c);
    return 1;
}

static void free_states(Component *c) {
    FmuState *s = c->states;
    while (s) {
        FmuState *n = s->next;
        Py_XDECREF(s->state);
        Py_XDECREF(s->bytes);
        free(s);
        s = n;
    }
    c->states = NULL;
}

static void free_categories(Component *c) {
    for (size_t i = 0; i < c->n_categories; i++) free(c->categories[i]);
    free(c->categories);
    c->categories = NULL;
    c->n_categories = 0;
}

static void free_component(Component *c, int with_python) {
    if (with_python) {
        free_states(c);
        release_direct(c);
        Py_CLEAR(c->do_step);
        Py_CLEAR(c->set_buf);
        Py_CLEAR(c->get_buf);
        Py_CLEAR(c->strings);
        Py_CLEAR(c->slave);
        Py_CLEAR(c->cls);
    }
    free_categories(c);
    free(c->name);
    free(c->resources);
    free(c);
}

/* ------------------------------------------------------------------------------------------ */
/* FMI 2.0: inquiry, instantiation, life cycle                                                */

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn) {
    if (!functions || !functions->logger) {
        fprintf(stderr, "optocool FMU: fmi2Instantiate: no callback functions / logger given\n");
        return NULL;
    }
    Component *c = calloc(1, sizeof *c);
    if (!c) return NULL;
    c->cb = *functions;
    c->logging_on = loggingOn ? 1 : 0;
    c->visible = visible ? 1 : 0;
    c->name = dupstr(instanceName ? instanceName : "");
    if (!c->name) { free(c); return NULL; }
    if (!instanceName || !*instanceName) {
        logf_(c, fmi2Error, "fmi2Instantiate: instanceName must be a non-empty string");
        goto fail;
    }
    if (fmuType != fmi2CoSimulation) {
        logf_(c, fmi2Error, "fmi2Instantiate: fmuType = %d: this FMU supports co-simulation (fmi2CoSimulation = 1) only",
              (int)fmuType);
        goto fail;
    }
    if (!fmuResourceLocation || !(c->resources = uri_to_path(fmuResourceLocation))) {
        logf_(c, fmi2Error, "fmi2Instantiate: fmuResourceLocation = '%s': must be a file: URI of the FMU's resources folder",
              fmuResourceLocation ? fmuResourceLocation : "(null)");
        goto fail;
    }
    char *guid = read_resource(c->resources, "fmu_guid.txt");
    if (!guid) {
        logf_(c, fmi2Error, "fmi2Instantiate: cannot read %s/fmu_guid.txt (not an optocool native FMU's resources?)",
              c->resources);
        goto fail;
    }
    if (!fmuGUID || strcmp(guid, fmuGUID) != 0) {
        logf_(c, fmi2Error, "fmi2Instantiate: fmuGUID = '%s' is not this FMU's GUID '%s' (model description of another FMU?)",
              fmuGUID ? fmuGUID : "(null)", guid);
        free(guid);
        goto fail;
    }
    free(guid);
    char *module = read_resource(c->resources, "slavemodule.txt");
    if (!module) {
        logf_(c, fmi2Error, "fmi2Instantiate: cannot read %s/slavemodule.txt", c->resources);
        goto fail;
    }
    PyGILState_STATE g;
    if (!py_enter(&g)) {
        free(module);
        logf_(c, fmi2Error, "fmi2Instantiate: the Python interpreter is shutting down");
        goto fail;
    }
    int ok = 0;
    PyObject *ns = boot();
    if (ns) {
        PyObject *load = PyDict_GetItemString(ns, "load");
        c->cls = load ? PyObject_CallFunction(load, "ss", c->resources, module) : NULL;
        ok = c->cls && make_slave(c);
    }
    free(module);
    if (!ok) {
        char msg[1800];
        exc_message(msg, sizeof msg);
        drain_log(c);
        logf_(c, fmi2Error, "fmi2Instantiate: the Python slave could not be created: %s", msg);
        free_states(c);
        release_direct(c);
        Py_CLEAR(c->do_step);
        Py_CLEAR(c->set_buf);
        Py_CLEAR(c->get_buf);
        Py_CLEAR(c->slave);
        Py_CLEAR(c->cls);
        PyGILState_Release(g);
        goto fail;
    }
    drain_log(c);
    PyGILState_Release(g);
    c->state = ST_INSTANTIATED;
    if (!registry_add(c)) {
        logf_(c, fmi2Error, "fmi2Instantiate: out of memory");
        if (py_enter(&g)) {
            free_component(c, 1);
            PyGILState_Release(g);
        }
        return NULL;
    }
    return c;
fail:
    free_component(c, 0);
    return NULL;
}

EXPORT void fmi2FreeInstance(fmi2Component h) {
    if (!registry_remove(h)) {
        if (h) bad_handle("fmi2FreeInstance");
        return;
    }
    Component *c = (Component *)h;
    PyGILState_STATE g;
    if (py_enter(&g)) {
        free_component(c, 1);
        PyGILState_Release(g);
    } else {
        free_component(c, 0); /* interpreter gone: its objects went with it */
    }
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component h, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[]) {
    CHECK("fmi2SetDebugLogging", ST_ANY);
    if (nCategories > 0 && !categories) {
        logf_(c, fmi2Error, "fmi2SetDebugLogging: categories is NULL but nCategories = %zu", nCategories);
        return fmi2Error;
    }
    free_categories(c);
    c->logging_on = loggingOn ? 1 : 0;
    if (nCategories > 0) {
        c->categories = calloc(nCategories, sizeof(char *));
        if (!c->categories) return fmi2Error;
        for (size_t i = 0; i < nCategories; i++) {
            c->categories[i] = dupstr(categories[i] ? categories[i] : "");
            if (c->categories[i]) c->n_categories = i + 1;
        }
    }
    return fmi2OK;
}

/* Call slave.<method>(*args) with no result needed. GIL held. Returns 1 on success. */
static int call_void(Component *c, const char *method, const char *fmt, ...) {
    PyObject *m = PyObject_GetAttrString(c->slave, method);
    if (!m) return 0;
    PyObject *args;
    va_list ap;
    va_start(ap, fmt);
    args = Py_VaBuildValue(fmt, ap);
    va_end(ap);
    if (!args) { Py_DECREF(m); return 0; }
    if (!PyTuple_Check(args)) {
        PyObject *t = PyTuple_Pack(1, args);
        Py_DECREF(args);
        args = t;
        if (!args) { Py_DECREF(m); return 0; }
    }
    PyObject *r = PyObject_Call(m, args, NULL);
    Py_DECREF(args);
    Py_DECREF(m);
    if (!r) return 0;
    Py_DECREF(r);
    return 1;
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component h, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                                      fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    CHECK("fmi2SetupExperiment", ST_INSTANTIATED);
    if (stopTimeDefined && stopTime < startTime) {
        logf_(c, fmi2Error, "fmi2SetupExperiment: stopTime = %g is before startTime = %g", stopTime, startTime);
        return fmi2Error;
    }
    PY_ENTER(c, "fmi2SetupExperiment");
    PyObject *stop = stopTimeDefined ? PyFloat_FromDouble(stopTime) : (Py_INCREF(Py_None), Py_None);
    PyObject *tol = toleranceDefined ? PyFloat_FromDouble(tolerance) : (Py_INCREF(Py_None), Py_None);
    int ok = stop && tol && call_void(c, "setup_experiment", "(dOO)", startTime, stop, tol);
    Py_XDECREF(stop);
    Py_XDECREF(tol);
    fmi2Status st = ok ? fmi2OK : py_failed(c, "fmi2SetupExperiment");
    if (ok) drain_log(c);
    PY_LEAVE();
    return st;
}

static fmi2Status simple_call(fmi2Component h, const char *fn, int allowed, const char *method, int next) {
    CHECK(fn, allowed);
    PY_ENTER(c, fn);
    fmi2Status st;
    if (call_void(c, method, "()")) {
        drain_log(c);
        c->state = next;
        st = fmi2OK;
    } else {
        st = py_failed(c, fn);
    }
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component h) {
    return simple_call(h, "fmi2EnterInitializationMode", ST_INSTANTIATED, "enter_initialization_mode", ST_INIT);
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component h) {
    return simple_call(h, "fmi2ExitInitializationMode", ST_INIT, "exit_initialization_mode", ST_STEP);
}

EXPORT fmi2Status fmi2Terminate(fmi2Component h) {
    return simple_call(h, "fmi2Terminate", ST_STEP, "terminate", ST_TERMINATED);
}

EXPORT fmi2Status fmi2Reset(fmi2Component h) {
    CHECK("fmi2Reset", ST_ANY);
    PY_ENTER(c, "fmi2Reset");
    fmi2Status st = fmi2OK;
    Py_CLEAR(c->strings);
    /* a fresh slave: every variable back to its start value (FMU states stay valid) */
    if (make_slave(c)) {
        drain_log(c);
        c->state = ST_INSTANTIATED;
    } else {
        st = py_failed(c, "fmi2Reset");
    }
    PY_LEAVE();
    return st;
}

/* ------------------------------------------------------------------------------------------ */
/* Reals: the buffer path                                                                     */

#define GET_STATES (ST_INIT | ST_STEP | ST_TERMINATED | ST_ERROR)
#define SET_STATES (ST_INSTANTIATED | ST_INIT | ST_STEP)

/* Release a memoryview the slave was handed; fails if the slave kept an export of it. */
static int release_view(PyObject *mv) {
    /* Only the library holds the view: no export of it can be alive (an export, e.g. an array made
     * with np.frombuffer, holds a reference to the view), so dropping it is enough. */
    if (Py_REFCNT(mv) == 1) return 1;
    PyObject *r = PyObject_CallMethod(mv, "release", NULL);
    if (!r) return 0;
    Py_DECREF(r);
    return 1;
}

/* Fallback for slaves without the buffer methods: Python lists of ints. */
static PyObject *vr_list(const fmi2ValueReference vr[], size_t nvr) {
    PyObject *l = PyList_New((Py_ssize_t)nvr);
    if (!l) return NULL;
    for (size_t i = 0; i < nvr; i++) {
        PyObject *v = PyLong_FromUnsignedLong(vr[i]);
        if (!v) { Py_DECREF(l); return NULL; }
        PyList_SET_ITEM(l, (Py_ssize_t)i, v);
    }
    return l;
}

/* 1 if vr[i] = vr[0] + i for all i (a run of consecutive references: hosts usually send one). */
static int is_run(const fmi2ValueReference vr[], size_t n) {
    const fmi2ValueReference v0 = vr[0];
    fmi2ValueReference d = 0;
    for (size_t i = 0; i < n; i++) d |= vr[i] ^ (v0 + (fmi2ValueReference)i);
    return d == 0;
}

/* (bits & exponent mask) + 2^52 carries into bit 63 only when the exponent field is all ones
 * (NaN or infinity): OR-ing that over the values tests them all without a branch. */
#define EXP_MASK 0x7ff0000000000000ULL
#define EXP_ONE 0x0010000000000000ULL

/* 1 if no x[i] is NaN or infinite. */
static int all_finite(const double *x, size_t n) {
    uint64_t bad = 0;
    for (size_t i = 0; i < n; i++) {
        uint64_t b;
        memcpy(&b, x + i, sizeof b);
        bad |= (b & EXP_MASK) + EXP_ONE;
    }
    return !(bad >> 63);
}

/* dst[i] = src[i] for all i, in one pass with the test of all_finite; 1 if every value is finite. */
static int copy_finite(double *dst, const double *src, size_t n) {
    uint64_t bad = 0;
    for (size_t i = 0; i < n; i++) {
        uint64_t b;
        memcpy(&b, src + i, sizeof b);
        bad |= (b & EXP_MASK) + EXP_ONE;
        memcpy(dst + i, &b, sizeof b);
    }
    return !(bad >> 63);
}

/* The direct path (docs/native_fmi.md): copy between the caller's array and the slave's Real
 * buffer here, when that is all the slave would do. Set: every reference settable in this state
 * and every value finite and within its range; then the slave's outputs_stale becomes True. Get: outputs_stale is
 * False (every calculated output current) and every reference valid. Otherwise returns 0 and the
 * call goes to the slave's buffer methods, which check and report. GIL held. */
static int direct_io(Component *c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[], int set) {
    double *r = (double *)c->reals.buf;
    const size_t n = (size_t)(c->reals.len / 8);
    const size_t v0 = vr[0];
    const int run = v0 + nvr <= n && is_run(vr, nvr);
    if (set) {
        const char *ok = (const char *)(c->state == ST_STEP ? c->settable_step.buf : c->settable_init.buf);
        if (!in_ranges(c, vr, nvr, value, run)) return 0;
        if (run) {
            if (memchr(ok + v0, 0, nvr)) return 0;
            /* copy and check in one pass; a non-finite value goes to the slave's set_real_buffer,
             * which stores the same values and reports (it stores non-finite ones too) */
            if (!copy_finite(r + v0, value, nvr)) return 0;
        } else {
            if (!all_finite(value, nvr)) return 0;
            for (size_t i = 0; i < nvr; i++)
                if (vr[i] >= n || !ok[vr[i]]) return 0;
            for (size_t i = 0; i < nvr; i++) r[vr[i]] = value[i];
        }
        if (PyObject_SetAttr(c->slave, g_name_stale, Py_True) < 0) {
            PyErr_Clear(); /* cannot happen for a plain attribute; the Python path would say why */
            return 0;
        }
        return 1;
    }
    PyObject *stale = PyObject_GetAttr(c->slave, g_name_stale);
    int current = stale == Py_False;
    Py_XDECREF(stale);
    if (!stale) PyErr_Clear();
    if (!current) return 0;
    if (run) {
        memcpy(value, r + v0, nvr * sizeof *value);
        return 1;
    }
    for (size_t i = 0; i < nvr; i++)
        if (vr[i] >= n) return 0;
    for (size_t i = 0; i < nvr; i++) value[i] = r[vr[i]];
    return 1;
}

static fmi2Status real_io(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[],
                          int set) {
    const char *fn = set ? "fmi2SetReal" : "fmi2GetReal";
    CHECK(fn, set ? SET_STATES : GET_STATES);
    if (nvr == 0) return fmi2OK;
    NEED(vr, "vr", fn);
    NEED(value, "value", fn);
    PY_ENTER(c, fn);
    if (c->direct && direct_io(c, vr, nvr, value, set)) {
        PY_LEAVE();
        return fmi2OK;
    }
    fmi2Status st = fmi2OK;
    PyObject *method = set ? c->set_buf : c->get_buf;
    if (method) {
        PyObject *mv_vr = PyMemoryView_FromMemory((char *)vr, (Py_ssize_t)(nvr * sizeof *vr), PyBUF_READ);
        PyObject *mv_x = PyMemoryView_FromMemory((char *)value, (Py_ssize_t)(nvr * sizeof *value),
                                                 set ? PyBUF_READ : PyBUF_WRITE);
        PyObject *r = (mv_vr && mv_x) ? PyObject_CallFunctionObjArgs(method, mv_vr, mv_x, NULL) : NULL;
        if (!r) st = py_failed(c, fn);
        Py_XDECREF(r);
        int kept = 0;
        if (st != fmi2OK) PyErr_Clear();
        if (mv_vr && !release_view(mv_vr)) { kept = 1; PyErr_Clear(); }
        if (mv_x && !release_view(mv_x)) { kept = 1; PyErr_Clear(); }
        if (kept) {
            /* the slave still holds the caller's memory: nothing safe can follow */
            logf_(c, fmi2Fatal, "%s: the slave kept a reference to the caller's array (a violation of "
                  "the buffer calling convention, docs/native_fmi.md); the instance is unusable", fn);
            c->state = ST_FATAL;
            st = fmi2Fatal;
        }
        Py_XDECREF(mv_vr);
        Py_XDECREF(mv_x);
    } else {
        PyObject *vrs = vr_list(vr, nvr), *r = NULL;
        if (vrs && set) {
            PyObject *vals = PyList_New((Py_ssize_t)nvr);
            for (size_t i = 0; vals && i < nvr; i++) PyList_SET_ITEM(vals, (Py_ssize_t)i, PyFloat_FromDouble(value[i]));
            if (vals) r = PyObject_CallMethod(c->slave, "set_real", "OO", vrs, vals);
            Py_XDECREF(vals);
        } else if (vrs) {
            r = PyObject_CallMethod(c->slave, "get_real", "O", vrs);
            if (r) {
                PyObject *seq = PySequence_Fast(r, "get_real must return a sequence");
                if (seq && PySequence_Fast_GET_SIZE(seq) == (Py_ssize_t)nvr) {
                    for (size_t i = 0; i < nvr; i++) value[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
                    if (PyErr_Occurred()) Py_CLEAR(r);
                } else {
                    if (seq) PyErr_Format(PyExc_ValueError, "get_real returned %zd values for %zu references",
                                          PySequence_Fast_GET_SIZE(seq), nvr);
                    Py_CLEAR(r);
                }
                Py_XDECREF(seq);
            }
        }
        if (!r) st = py_failed(c, fn);
        Py_XDECREF(r);
        Py_XDECREF(vrs);
    }
    if (st == fmi2OK) drain_log(c);
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2SetReal(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    return real_io(h, vr, nvr, (fmi2Real *)value, 1);
}

EXPORT fmi2Status fmi2GetReal(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    return real_io(h, vr, nvr, value, 0);
}

/* ------------------------------------------------------------------------------------------ */
/* Integer, Boolean, String (few values: pythonfmu's list methods)                            */

enum { T_INT, T_BOOL, T_STR };

static fmi2Status other_get(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, void *value, int type) {
    static const char *fns[] = {"fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString"};
    static const char *methods[] = {"get_integer", "get_boolean", "get_string"};
    const char *fn = fns[type];
    CHECK(fn, GET_STATES);
    if (nvr == 0) return fmi2OK;
    NEED(vr, "vr", fn);
    NEED(value, "value", fn);
    PY_ENTER(c, fn);
    fmi2Status st = fmi2OK;
    PyObject *vrs = vr_list(vr, nvr);
    PyObject *r = vrs ? PyObject_CallMethod(c->slave, methods[type], "O", vrs) : NULL;
    PyObject *seq = r ? PySequence_Fast(r, "the slave's getter must return a sequence") : NULL;
    PyObject *keep = NULL;
    int ok = seq != NULL;
    if (ok && PySequence_Fast_GET_SIZE(seq) != (Py_ssize_t)nvr) {
        PyErr_Format(PyExc_ValueError, "%s returned %zd values for %zu references", methods[type],
                     PySequence_Fast_GET_SIZE(seq), nvr);
        ok = 0;
    }
    if (ok && type == T_STR) keep = PyList_New((Py_ssize_t)nvr);
    if (type == T_STR && !keep) ok = 0;
    for (size_t i = 0; ok && i < nvr; i++) {
        PyObject *x = PySequence_Fast_GET_ITEM(seq, i);
        if (type == T_INT) {
            int overflow = 0;
            long v = PyLong_AsLongAndOverflow(x, &overflow);
            if (v == -1 && PyErr_Occurred()) ok = 0;
            else if (overflow || v > INT32_MAX || v < INT32_MIN) {
                PyErr_Format(PyExc_OverflowError, "Integer value reference %u does not fit in fmi2Integer", vr[i]);
                ok = 0;
            } else ((fmi2Integer *)value)[i] = (fmi2Integer)v;
        } else if (type == T_BOOL) {
            int t = PyObject_IsTrue(x);
            if (t < 0) ok = 0;
            else ((fmi2Boolean *)value)[i] = t ? fmi2True : fmi2False;
        } else {
            PyObject *s = PyObject_Str(x);
            PyObject *b = s ? PyUnicode_AsUTF8String(s) : NULL;
            Py_XDECREF(s);
            if (!b) ok = 0;
            else {
                PyList_SET_ITEM(keep, (Py_ssize_t)i, b);
                ((fmi2String *)value)[i] = PyBytes_AS_STRING(b);
            }
        }
    }
    if (ok && type == T_STR) { /* valid until the next fmi2GetString or fmi2FreeInstance */
        Py_XSETREF(c->strings, keep);
        keep = NULL;
    }
    Py_XDECREF(keep);
    Py_XDECREF(seq);
    Py_XDECREF(r);
    Py_XDECREF(vrs);
    if (!ok) st = py_failed(c, fn);
    else drain_log(c);
    PY_LEAVE();
    return st;
}

static fmi2Status other_set(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, const void *value, int type) {
    static const char *fns[] = {"fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString"};
    static const char *methods[] = {"set_integer", "set_boolean", "set_string"};
    const char *fn = fns[type];
    CHECK(fn, SET_STATES);
    if (nvr == 0) return fmi2OK;
    NEED(vr, "vr", fn);
    NEED(value, "value", fn);
    if (type == T_STR)
        for (size_t i = 0; i < nvr; i++)
            if (!((const fmi2String *)value)[i]) {
                logf_(c, fmi2Error, "%s: value[%zu] (value reference %u) is NULL", fn, i, vr[i]);
                return fmi2Error;
            }
    PY_ENTER(c, fn);
    PyObject *vrs = vr_list(vr, nvr);
    PyObject *vals = PyList_New((Py_ssize_t)nvr);
    for (size_t i = 0; vals && i < nvr; i++) {
        PyObject *x;
        if (type == T_INT) x = PyLong_FromLong(((const fmi2Integer *)value)[i]);
        else if (type == T_BOOL) x = PyBool_FromLong(((const fmi2Boolean *)value)[i] != fmi2False);
        else x = PyUnicode_FromString(((const fmi2String *)value)[i]);
        if (!x) { Py_CLEAR(vals); break; }
        PyList_SET_ITEM(vals, (Py_ssize_t)i, x);
    }
    PyObject *r = (vrs && vals) ? PyObject_CallMethod(c->slave, methods[type], "OO", vrs, vals) : NULL;
    fmi2Status st = r ? fmi2OK : py_failed(c, fn);
    if (r) drain_log(c);
    Py_XDECREF(r);
    Py_XDECREF(vals);
    Py_XDECREF(vrs);
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    return other_get(h, vr, nvr, value, T_INT);
}
EXPORT fmi2Status fmi2GetBoolean(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    return other_get(h, vr, nvr, value, T_BOOL);
}
EXPORT fmi2Status fmi2GetString(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    return other_get(h, vr, nvr, (void *)value, T_STR);
}
EXPORT fmi2Status fmi2SetInteger(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    return other_set(h, vr, nvr, value, T_INT);
}
EXPORT fmi2Status fmi2SetBoolean(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    return other_set(h, vr, nvr, value, T_BOOL);
}
EXPORT fmi2Status fmi2SetString(fmi2Component h, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    return other_set(h, vr, nvr, value, T_STR);
}

/* ------------------------------------------------------------------------------------------ */
/* FMU state (the slave's _get_fmu_state / _set_fmu_state / _fmu_state_to_bytes / _from_bytes)   */

static FmuState *find_state(Component *c, fmi2FMUstate s) {
    for (FmuState *p = c->states; p; p = p->next)
        if ((void *)p == (void *)s) return p;
    return NULL;
}

#define STATE_STATES (ST_INIT | ST_STEP | ST_TERMINATED | ST_ERROR)
#define SETSTATE_STATES (ST_INSTANTIATED | ST_INIT | ST_STEP | ST_TERMINATED | ST_ERROR)

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component h, fmi2FMUstate *FMUstate) {
    CHECK("fmi2GetFMUstate", STATE_STATES);
    NEED(FMUstate, "FMUstate", "fmi2GetFMUstate");
    FmuState *s = NULL;
    if (*FMUstate) {
        s = find_state(c, *FMUstate);
        if (!s) {
            logf_(c, fmi2Error, "fmi2GetFMUstate: *FMUstate is not NULL and not a state of this instance");
            return fmi2Error;
        }
    }
    PY_ENTER(c, "fmi2GetFMUstate");
    fmi2Status st = fmi2OK;
    PyObject *obj = PyObject_CallMethod(c->slave, "_get_fmu_state", NULL);
    if (!obj) {
        st = py_failed(c, "fmi2GetFMUstate");
    } else if (s) { /* overwrite the given state (FMI 2.0, 2.1.8) */
        Py_XSETREF(s->state, obj);
        Py_CLEAR(s->bytes);
    } else if (!(s = calloc(1, sizeof *s))) {
        Py_DECREF(obj);
        logf_(c, fmi2Error, "fmi2GetFMUstate: out of memory");
        st = fmi2Error;
    } else {
        s->state = obj;
        s->next = c->states;
        c->states = s;
        *FMUstate = (fmi2FMUstate)s;
    }
    if (st == fmi2OK) drain_log(c);
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component h, fmi2FMUstate FMUstate) {
    CHECK("fmi2SetFMUstate", SETSTATE_STATES);
    FmuState *s = find_state(c, FMUstate);
    if (!s) {
        logf_(c, fmi2Error, "fmi2SetFMUstate: FMUstate is not a state of this instance (NULL, freed or foreign)");
        return fmi2Error;
    }
    PY_ENTER(c, "fmi2SetFMUstate");
    fmi2Status st = fmi2OK;
    PyObject *r = PyObject_CallMethod(c->slave, "_set_fmu_state", "O", s->state);
    if (!r) {
        st = py_failed(c, "fmi2SetFMUstate");
    } else {
        Py_DECREF(r);
        drain_log(c);
        /* the instance is where the state was taken: its mode decides the FMI state */
        PyObject *mode = PyObject_GetAttrString(c->slave, "_mode");
        const char *m = mode && PyUnicode_Check(mode) ? PyUnicode_AsUTF8(mode) : NULL;
        if (m && strcmp(m, "step") == 0) c->state = ST_STEP;
        else if (m && strcmp(m, "init") == 0) c->state = ST_INIT;
        else if (m && strcmp(m, "instantiated") == 0) c->state = ST_INSTANTIATED;
        else if (c->state == ST_ERROR) c->state = ST_STEP; /* a slave without _mode: assume stepping */
        PyErr_Clear();
        Py_XDECREF(mode);
    }
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component h, fmi2FMUstate *FMUstate) {
    CHECK("fmi2FreeFMUstate", ST_ANY);
    NEED(FMUstate, "FMUstate", "fmi2FreeFMUstate");
    if (!*FMUstate) return fmi2OK; /* FMI 2.0: freeing NULL is a no-op */
    FmuState **pp = &c->states;
    while (*pp && (void *)*pp != (void *)*FMUstate) pp = &(*pp)->next;
    if (!*pp) {
        logf_(c, fmi2Error, "fmi2FreeFMUstate: not a state of this instance (freed twice or foreign)");
        return fmi2Error;
    }
    FmuState *s = *pp;
    *pp = s->next;
    PY_ENTER(c, "fmi2FreeFMUstate");
    Py_XDECREF(s->state);
    Py_XDECREF(s->bytes);
    PY_LEAVE();
    free(s);
    *FMUstate = NULL;
    return fmi2OK;
}

static int state_bytes(Component *c, FmuState *s) { /* GIL held */
    if (s->bytes) return 1;
    PyObject *b = PyObject_CallMethod(c->slave, "_fmu_state_to_bytes", "O", s->state);
    if (!b) return 0;
    if (!PyBytes_Check(b)) {
        PyErr_Format(PyExc_TypeError, "_fmu_state_to_bytes returned %s, not bytes", Py_TYPE(b)->tp_name);
        Py_DECREF(b);
        return 0;
    }
    s->bytes = b;
    return 1;
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component h, fmi2FMUstate FMUstate, size_t *size) {
    CHECK("fmi2SerializedFMUstateSize", ST_ANY);
    NEED(size, "size", "fmi2SerializedFMUstateSize");
    FmuState *s = find_state(c, FMUstate);
    if (!s) {
        logf_(c, fmi2Error, "fmi2SerializedFMUstateSize: FMUstate is not a state of this instance");
        return fmi2Error;
    }
    PY_ENTER(c, "fmi2SerializedFMUstateSize");
    fmi2Status st = state_bytes(c, s) ? fmi2OK : py_failed(c, "fmi2SerializedFMUstateSize");
    if (st == fmi2OK) *size = (size_t)PyBytes_GET_SIZE(s->bytes);
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component h, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                        size_t size) {
    CHECK("fmi2SerializeFMUstate", ST_ANY);
    NEED(serializedState, "serializedState", "fmi2SerializeFMUstate");
    FmuState *s = find_state(c, FMUstate);
    if (!s) {
        logf_(c, fmi2Error, "fmi2SerializeFMUstate: FMUstate is not a state of this instance");
        return fmi2Error;
    }
    PY_ENTER(c, "fmi2SerializeFMUstate");
    fmi2Status st = state_bytes(c, s) ? fmi2OK : py_failed(c, "fmi2SerializeFMUstate");
    if (st == fmi2OK) {
        size_t n = (size_t)PyBytes_GET_SIZE(s->bytes);
        if (size < n) {
            logf_(c, fmi2Error, "fmi2SerializeFMUstate: size = %zu, the state needs %zu bytes "
                  "(fmi2SerializedFMUstateSize)", size, n);
            st = fmi2Error;
        } else {
            memcpy(serializedState, PyBytes_AS_STRING(s->bytes), n);
        }
    }
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component h, const fmi2Byte serializedState[], size_t size,
                                          fmi2FMUstate *FMUstate) {
    CHECK("fmi2DeSerializeFMUstate", SETSTATE_STATES);
    NEED(serializedState, "serializedState", "fmi2DeSerializeFMUstate");
    NEED(FMUstate, "FMUstate", "fmi2DeSerializeFMUstate");
    FmuState *s = calloc(1, sizeof *s);
    if (!s) return fmi2Error;
    PY_ENTER(c, "fmi2DeSerializeFMUstate");
    fmi2Status st = fmi2OK;
    PyObject *b = PyBytes_FromStringAndSize(serializedState, (Py_ssize_t)size);
    PyObject *obj = b ? PyObject_CallMethod(c->slave, "_fmu_state_from_bytes", "O", b) : NULL;
    if (!obj) {
        Py_XDECREF(b);
        free(s);
        /* a corrupt byte string is bad input, not a broken instance: keep the instance's state */
        int keep = c->state;
        st = py_failed(c, "fmi2DeSerializeFMUstate");
        c->state = keep;
    } else {
        s->state = obj;
        s->bytes = b;
        s->next = c->states;
        c->states = s;
        *FMUstate = (fmi2FMUstate)s;
        drain_log(c);
    }
    PY_LEAVE();
    return st;
}

/* ------------------------------------------------------------------------------------------ */
/* co-simulation                                                                              */

EXPORT fmi2Status fmi2DoStep(fmi2Component h, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                             fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK("fmi2DoStep", ST_STEP);
    PY_ENTER(c, "fmi2DoStep");
    fmi2Status st;
    PyObject *args[2] = {PyFloat_FromDouble(currentCommunicationPoint), PyFloat_FromDouble(communicationStepSize)};
    PyObject *r = (args[0] && args[1]) ? PyObject_Vectorcall(c->do_step, args, 2, NULL) : NULL;
    Py_XDECREF(args[0]);
    Py_XDECREF(args[1]);
    if (!r) {
        st = py_failed(c, "fmi2DoStep");
    } else {
        int ok = PyObject_IsTrue(r);
        Py_DECREF(r);
        if (ok < 0) {
            st = py_failed(c, "fmi2DoStep");
        } else {
            drain_log(c);
            st = ok ? fmi2OK : fmi2Discard; /* the slave logged why it refused the step */
        }
    }
    PY_LEAVE();
    return st;
}

EXPORT fmi2Status fmi2CancelStep(fmi2Component h) {
    CHECK("fmi2CancelStep", ST_STEP);
    logf_(c, fmi2Error, "fmi2CancelStep: fmi2DoStep never returns fmi2Pending here, nothing to cancel");
    return fmi2Error;
}

static fmi2Status no_status(fmi2Component h, const char *fn) {
    CHECK(fn, ST_STEP);
    logf_(c, fmi2Discard, "%s: no asynchronous step is pending (fmi2DoStep never returns fmi2Pending)", fn);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetStatus(fmi2Component h, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return no_status(h, "fmi2GetStatus");
}
/* The slave's attribute `name` as a new reference (NULL with no error set when it is missing). */
static PyObject *slave_attr(Component *c, const char *name) {
    PyObject *v = PyObject_GetAttrString(c->slave, name);
    if (!v) PyErr_Clear();
    return v;
}

/* fmi2LastSuccessfulTime: the slave's time (the end of the last accepted step; a refused step
 * leaves it unchanged), as the Modelica Reference-FMUs report it. */
EXPORT fmi2Status fmi2GetRealStatus(fmi2Component h, const fmi2StatusKind s, fmi2Real *value) {
    if (s != fmi2LastSuccessfulTime) return no_status(h, "fmi2GetRealStatus");
    CHECK("fmi2GetRealStatus", ST_STEP | ST_TERMINATED);
    NEED(value, "value", "fmi2GetRealStatus");
    PY_ENTER(c, "fmi2GetRealStatus");
    PyObject *t = slave_attr(c, "_time");
    double v = t ? PyFloat_AsDouble(t) : -1.0;
    fmi2Status st = fmi2OK;
    if (!t || (v == -1.0 && PyErr_Occurred())) {
        PyErr_Clear();
        logf_(c, fmi2Discard, "fmi2GetRealStatus: the slave keeps no time (_time)");
        st = fmi2Discard;
    } else {
        *value = v;
    }
    Py_XDECREF(t);
    PY_LEAVE();
    return st;
}
EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component h, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return no_status(h, "fmi2GetIntegerStatus");
}
EXPORT fmi2Status fmi2GetStringStatus(fmi2Component h, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return no_status(h, "fmi2GetStringStatus");
}
/* fmi2Terminated, asked by a master after fmi2DoStep returned fmi2Discard (FMI 2.0, 4.2.3): true
 * while the slave's last step was refused (its step_refused holds the reason, logged again here).
 * A refused step leaves the state unchanged and fails the same way when retried with the same
 * inputs, so the slave cannot go on by itself: a master that retries discarded steps (fmpy's
 * simulate_fmu) stops there instead of retrying forever. After an accepted step it is false. */
EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component h, const fmi2StatusKind s, fmi2Boolean *value) {
    if (s != fmi2Terminated) return no_status(h, "fmi2GetBooleanStatus");
    CHECK("fmi2GetBooleanStatus", ST_STEP | ST_TERMINATED);
    NEED(value, "value", "fmi2GetBooleanStatus");
    PY_ENTER(c, "fmi2GetBooleanStatus");
    PyObject *why = c->state == ST_STEP ? slave_attr(c, "step_refused") : NULL;
    int refused = why && why != Py_None;
    *value = (refused || c->state == ST_TERMINATED) ? fmi2True : fmi2False;
    if (refused) {
        const char *u = PyUnicode_Check(why) ? PyUnicode_AsUTF8(why) : NULL;
        if (!u) PyErr_Clear();
        logf_(c, fmi2Warning, "fmi2Terminated = true: the last fmi2DoStep was refused and would be refused "
              "again with the same inputs: %s", u ? u : "(no reason recorded)");
    }
    Py_XDECREF(why);
    PY_LEAVE();
    return fmi2OK;
}

/* capabilities this FMU does not declare: fmi2Error with a message */
static fmi2Status unsupported(fmi2Component h, const char *fn, const char *why) {
    CHECK(fn, ST_ANY);
    logf_(c, fmi2Error, "%s is not supported (%s)", fn, why);
    return fmi2Error;
}

EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component h, const fmi2ValueReference vr[], size_t nvr,
                                              const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(h, "fmi2SetRealInputDerivatives", "canInterpolateInputs is false");
}
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component h, const fmi2ValueReference vr[], size_t nvr,
                                               const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(h, "fmi2GetRealOutputDerivatives", "maxOutputDerivativeOrder is 0");
}
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component h, const fmi2ValueReference vUnknown_ref[],
                                               size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                               size_t nKnown, const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return unsupported(h, "fmi2GetDirectionalDerivative", "providesDirectionalDerivative is false");
}
