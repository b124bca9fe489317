"""Helpers for config dataclasses: to/from plain JSON-able dicts.

Every model and training job is described by a dataclass with a docstring under each field
(CleanRL style). They are saved next to checkpoints as JSON and rebuilt from it, so nested
dataclasses and tuples must round-trip.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-able dict of a (possibly nested) config dataclass."""
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"expected a dataclass instance, got {type(config).__name__}")
    return _plain(dataclasses.asdict(config))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild ``cls`` from :func:`to_dict` output; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - names
    if unknown:
        raise ValueError(
            f"unknown fields {sorted(unknown)} for {cls.__name__}; known fields: {sorted(names)}"
        )
    kwargs = {}
    for name, value in data.items():
        try:
            kwargs[name] = _coerce(hints[name], value)
        except TypeError as exc:
            raise TypeError(f"{cls.__name__}.{name}: {exc}") from None
    return cls(**kwargs)


_SCALARS: dict[Any, tuple[type, ...]] = {
    bool: (bool,),
    int: (int,),
    float: (int, float),
    str: (str,),
}


def _coerce(hint: Any, value: Any) -> Any:
    """``value`` as a field of type ``hint``; a plain value of the wrong type is a TypeError
    (so that an override like ``{"lr": "fast"}`` is refused when the config is built, not
    deep inside a training run)."""
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value)
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, list | tuple):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v) for v in value)
        return tuple(_coerce(a, v) for a, v in zip(args, value, strict=True))
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            try:
                return _coerce(arg, value)
            except TypeError:
                continue
        raise TypeError(f"expected {_name(hint)}, got {value!r}")
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise TypeError(f"expected one of {list(typing.get_args(hint))}, got {value!r}")
        return value
    if hint in _SCALARS:
        allowed = _SCALARS[hint]
        if not isinstance(value, allowed) or (hint is not bool and isinstance(value, bool)):
            raise TypeError(f"expected {hint.__name__}, got {value!r}")
    return value


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def replace(config: T, **changes: Any) -> T:
    """``dataclasses.replace`` that also accepts dotted keys for nested configs
    (``replace(cfg, **{"model.latent_size": 32})``)."""
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            direct[key] = value
    for head, sub in nested.items():
        direct[head] = replace(getattr(config, head), **sub)
    return dataclasses.replace(config, **direct)  # type: ignore[type-var]
