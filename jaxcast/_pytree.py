"""A frozen dataclass registered as a JAX pytree, without running ``__init__`` on unflatten.

Public constructors validate user input; JAX rebuilds pytrees with tracers or
placeholder objects as leaves, so unflattening must bypass that validation
(:func:`unchecked`). Classes without a validating ``__init__`` (the accelerators) are
built with the generated dataclass constructor.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field kept in the treedef (hashable Python data), not as a leaf."""
    return dataclasses.field(metadata=dict(static=True), **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass and register it as a pytree.

    Fields marked with :func:`static_field` are auxiliary data; all others are leaves.
    ``cls.__init__`` may validate; unflattening uses ``object.__new__`` instead.
    """
    init = cls.__dict__.get("__init__")
    cls = dataclasses.dataclass(frozen=True, init=init is None)(cls)
    if init is not None:
        cls.__init__ = init
    fields = dataclasses.fields(cls)
    data_names = tuple(f.name for f in fields if not f.metadata.get("static"))
    meta_names = tuple(f.name for f in fields if f.metadata.get("static"))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data_names]
        return children, tuple(getattr(obj, n) for n in meta_names)

    def flatten(obj):
        return [getattr(obj, n) for n in data_names], tuple(getattr(obj, n) for n in meta_names)

    def unflatten(meta, children):
        return unchecked(cls, **dict(zip(data_names, children)), **dict(zip(meta_names, meta)))

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def unchecked(cls: type[T], **fields: Any) -> T:
    """An instance of pytree dataclass ``cls`` from all its field values, bypassing a
    validating ``__init__`` (for values that are known good, or traced)."""
    names = [f.name for f in dataclasses.fields(cls)]
    if set(fields) != set(names):
        raise TypeError(f"{cls.__name__} needs fields {names}, got {sorted(fields)}")
    obj = object.__new__(cls)
    for name in names:
        object.__setattr__(obj, name, fields[name])
    return obj


def replace(obj: T, **changes: Any) -> T:
    """A copy of a pytree dataclass with some fields changed (no validation)."""
    return unchecked(type(obj), **{f.name: changes.get(f.name, getattr(obj, f.name))
                                   for f in dataclasses.fields(obj)})
