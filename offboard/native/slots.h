/* Attribute reads and writes of the hot path's small objects without the generic getattr:
 * a dataclass's slot (a member descriptor: StateSample, Command, LinkStats) or a NamedTuple's field
 * (Setpoint) read at its offset or index.
 *
 *   static AttrCache c_p;            one per (call site, attribute name)
 *   PyObject *v = fast_attr(obj, name, &c_p);      a new reference, or NULL with the exception
 *
 * The first object of a type fills the cache from what the type itself resolves the name to
 * (_PyType_Lookup, as getattr does first): a member descriptor of an object slot gives its offset,
 * a NamedTuple's field getter its index; anything else (a property, a subclass that overrides the
 * name, a type with its own __getattribute__ / __getattr__ / __setattr__) leaves the cache empty
 * and the read is PyObject_GetAttr's (a member descriptor is a data descriptor: an instance
 * __dict__ cannot shadow it).
 * So the value is getattr's, always: a slot not yet set is read through getattr too (its
 * AttributeError). The cache holds a reference to the type (no other type can reuse its address).
 *
 * Why: the generic getattr of a slot costs about 150-250 instructions (the type's MRO cache, the
 * descriptor protocol); the flight client read ~40 such attributes a step (callgrind, issue 16).
 */
#ifndef OFFBOARD_SLOTS_H
#define OFFBOARD_SLOTS_H

#include <Python.h>
#include <structmember.h>

typedef struct {
    PyTypeObject *tp; /* a strong reference, or NULL */
    Py_ssize_t off;   /* the slot's offset (kind 1) or the tuple index (kind 2) */
    int kind;         /* 0: getattr */
    int set_ok;       /* kind 1 and the type's own setattr is the generic one */
} AttrCache;

static PyObject *attr_fields_name;

static void attr_cache_fill(AttrCache *c, PyTypeObject *tp, PyObject *name)
{
    Py_XSETREF(c->tp, (PyTypeObject *)Py_NewRef((PyObject *)tp));
    c->kind = 0;
    c->off = -1;
    c->set_ok = 0;
    if (tp->tp_getattro != PyObject_GenericGetAttr) return; /* __getattribute__ / __getattr__ of its own */
    PyObject *d = _PyType_Lookup(tp, name); /* borrowed */
    if (d == NULL) return;
    if (Py_TYPE(d) == &PyMemberDescr_Type) {
        PyMemberDef *m = ((PyMemberDescrObject *)d)->d_member;
        if (m->type == T_OBJECT_EX && !(m->flags & READONLY)) {
            c->kind = 1;
            c->off = m->offset;
            c->set_ok = tp->tp_setattro == PyObject_GenericSetAttr;
        }
        return;
    }
    /* a NamedTuple's field: collections' _tuplegetter, its index from the class's _fields */
    if (PyTuple_CheckExact((PyObject *)tp) || !PyType_IsSubtype(tp, &PyTuple_Type) || tp->tp_dictoffset != 0) return;
    if (strcmp(Py_TYPE(d)->tp_name, "_collections._tuplegetter") != 0) return;
    if (attr_fields_name == NULL && (attr_fields_name = PyUnicode_InternFromString("_fields")) == NULL) {
        PyErr_Clear();
        return;
    }
    PyObject *fields = _PyType_Lookup(tp, attr_fields_name);
    if (fields == NULL || !PyTuple_Check(fields)) return;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(fields); i++) {
        PyObject *f = PyTuple_GET_ITEM(fields, i);
        if (PyUnicode_Check(f) && PyUnicode_Compare(f, name) == 0) {
            c->kind = 2;
            c->off = i;
            return;
        }
    }
    if (PyErr_Occurred()) PyErr_Clear();
}

/* getattr(obj, name), a new reference (NULL with the exception) */
static inline PyObject *fast_attr(PyObject *obj, PyObject *name, AttrCache *c)
{
    PyTypeObject *tp = Py_TYPE(obj);
    if (tp != c->tp) attr_cache_fill(c, tp, name);
    if (c->kind == 1) {
        PyObject *v = *(PyObject **)((char *)obj + c->off);
        if (v != NULL) return Py_NewRef(v);
    } else if (c->kind == 2 && c->off < PyTuple_GET_SIZE(obj)) {
        return Py_NewRef(PyTuple_GET_ITEM(obj, c->off));
    }
    return PyObject_GetAttr(obj, name);
}

/* setattr(obj, name, v) (0, or -1 with the exception) */
static inline int fast_setattr(PyObject *obj, PyObject *name, PyObject *v, AttrCache *c)
{
    PyTypeObject *tp = Py_TYPE(obj);
    if (tp != c->tp) attr_cache_fill(c, tp, name);
    if (c->kind == 1 && c->set_ok) {
        PyObject **slot = (PyObject **)((char *)obj + c->off);
        Py_XSETREF(*slot, Py_NewRef(v));
        return 0;
    }
    return PyObject_SetAttr(obj, name, v);
}

#endif
