/*
 * The __slots__ of a Python class as offsets, for the compiled modules that make or read an object of
 * that class for every chunk of a read pass (drivers/formats/_node_frame_accel.c: FrameRows;
 * hmcs_daemon/_pass_accel.c: FrameRows, NodeBlock).
 *
 * PyObject_SetAttr / PyObject_GetAttr on a slot goes through the type's attribute lookup and the slot's
 * member descriptor, about 200 instructions a slot; a class's slots are plain PyObject pointers at
 * fixed offsets in its instances (the descriptor's PyMemberDef says where), so once the offsets are
 * known a slot is one load or store. slots_init finds them by name and fails (AttributeError or
 * TypeError naming the attribute) unless each name is a writable object slot of the class: renaming a
 * slot in Python fails here, at the first call, not silently.
 */
#ifndef HMCS_SLOTS_H
#define HMCS_SLOTS_H

#include <Python.h>
#include <structmember.h>

#define SLOTS_MAX 24

typedef struct {
    PyTypeObject *type;  /* the class the offsets are of (NULL: not looked up yet; a reference is kept, so
                            that another class can never come to its address) */
    int n;
    Py_ssize_t off[SLOTS_MAX];
} Slots;

/* the offsets of names[0..n) in instances of cls (names interned); 0, or -1 with an exception */
static int slots_init(Slots *s, PyObject *cls, PyObject *const *names, int n)
{
    Py_CLEAR(s->type);
    if (!PyType_Check(cls) || n > SLOTS_MAX) {
        PyErr_SetString(PyExc_TypeError, "slots_init: a class and at most SLOTS_MAX names");
        return -1;
    }
    for (int k = 0; k < n; k++) {
        PyObject *d = PyObject_GetAttr(cls, names[k]);  /* a slot's member descriptor, read on the class */
        if (d == NULL) return -1;
        int ok = Py_IS_TYPE(d, &PyMemberDescr_Type);
        PyMemberDef *m = ok ? ((PyMemberDescrObject *)d)->d_member : NULL;
        ok = ok && m->type == T_OBJECT_EX && !(m->flags & READONLY)
             && PyType_IsSubtype((PyTypeObject *)cls, PyDescr_TYPE(d));
        if (ok) s->off[k] = m->offset;
        Py_DECREF(d);
        if (!ok) {
            PyErr_Format(PyExc_TypeError, "%s.%U is not a writable __slots__ entry", ((PyTypeObject *)cls)->tp_name,
                         names[k]);
            return -1;
        }
    }
    s->n = n;
    Py_INCREF(cls);
    s->type = (PyTypeObject *)cls;
    return 0;
}

/* the slots of cls, looked up again when cls is not the class of the last lookup: 0 or -1 */
static inline int slots_of(Slots *s, PyObject *cls, PyObject *const *names, int n)
{
    return s->type == (PyTypeObject *)cls ? 0 : slots_init(s, cls, names, n);
}

/* obj's slot k (a new reference), or NULL with AttributeError when it is unset (as getattr raises) */
static inline PyObject *slot_get(const Slots *s, PyObject *obj, int k)
{
    PyObject *v = *(PyObject **)((char *)obj + s->off[k]);
    if (v == NULL) {
        PyErr_SetString(PyExc_AttributeError, "a slot of the object is not set");
        return NULL;
    }
    Py_INCREF(v);
    return v;
}

/* obj's slot k set to v (a new reference to v is taken; the old value released), as setattr does */
static inline void slot_set(const Slots *s, PyObject *obj, int k, PyObject *v)
{
    PyObject **p = (PyObject **)((char *)obj + s->off[k]);
    PyObject *old = *p;
    Py_INCREF(v);
    *p = v;
    Py_XDECREF(old);
}

/* a new instance of s->type with every slot set to values[k] (new references taken), or NULL */
static PyObject *slots_new(const Slots *s, PyObject *const *values)
{
    static PyObject *no_args;
    if (no_args == NULL && (no_args = PyTuple_New(0)) == NULL) return NULL;
    PyObject *obj = PyBaseObject_Type.tp_new(s->type, no_args, NULL);  /* object.__new__: no __init__ */
    if (obj == NULL) return NULL;
    if (!PyObject_TypeCheck(obj, s->type)) {
        Py_DECREF(obj);
        PyErr_SetString(PyExc_TypeError, "slots_new: the class made an object of another class");
        return NULL;
    }
    for (int k = 0; k < s->n; k++) slot_set(s, obj, k, values[k]);
    return obj;
}

#endif
