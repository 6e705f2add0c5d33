"""What the config dataclasses say about themselves: checked field types, the comment
that documents each field, and plain-dict nodes for Hydra's ``ConfigStore``.

The dataclasses (``PolicyConfig``'s sections, ``TrainConfig``, ...) are the one source of
truth: the recipes' Hydra schemas are generated from them (``to_node``), their ``--help``
lists every field with its comment (``field_docs``), and a value of the wrong type is an
error that names the field before any work starts (``check_types``).
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import types
import typing
from typing import Any, Literal, Union

_FIELD = re.compile(r"^\s+(\w+)\s*:\s*[^=#]+(?:=[^#]*)?(?:#\s*(.*))?$")
_COMMENT = re.compile(r"^\s+#\s?(.*)$")


def to_node(obj: Any) -> Any:
    """A dataclass instance as nested plain dicts / lists (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_node(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_node(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_node(v) for k, v in obj.items()}
    return obj


def field_docs(cls: type) -> dict[str, str]:
    """``{field: doc}`` of a dataclass, from the comments in its source: the comment at the
    end of the field's line, else the comment lines just above it."""
    try:
        lines = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    docs, above = {}, []
    for line in lines:
        comment = _COMMENT.match(line)
        if comment:
            above.append(comment.group(1).strip())
            continue
        field = _FIELD.match(line)
        if field:
            docs[field.group(1)] = (field.group(2) or " ".join(above)).strip()
        above = []
    return docs


def help_lines(cls: type, prefix: str = "") -> list[str]:
    """``key = default  # doc`` for every field of a dataclass, nested sections flattened."""
    docs, out = field_docs(cls), []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        default = _default(f)
        if dataclasses.is_dataclass(default):
            out += help_lines(type(default), f"{key}.")
            continue
        doc = docs.get(f.name, "")
        out.append(f"  {key} = {to_node(default)!r}" + (f"  # {doc}" if doc else ""))
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def check_types(obj: Any, where: str = "") -> None:
    """Raise a ``TypeError`` naming the field if a field of the dataclass ``obj`` (and its
    nested sections) holds a value of another type than its annotation says (ints are
    accepted for floats, lists for tuples)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{where}{f.name}"
        if dataclasses.is_dataclass(value):
            check_types(value, f"{name}.")
            continue
        hint = hints.get(f.name, Any)
        if not _matches(value, hint):
            raise TypeError(f"{name}={value!r} must be {_describe(hint)}")


def _matches(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin is Literal:
        return value in args
    if origin in (Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (list, tuple) or hint in (list, tuple):
        if not isinstance(value, (list, tuple)):
            return False
        inner = [a for a in args if a is not Ellipsis]
        return not inner or all(_matches(v, inner[0]) for v in value)
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    return isinstance(value, origin or hint) if isinstance(origin or hint, type) else True


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if hint is type(None):
        return "None"
    name = getattr(hint, "__name__", str(hint))
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"
