"""Typed stage parameters: one frozen dataclass per stage, the one home of its defaults.

Every stage module exposes ``Params``, a subclass of :class:`StageParams` whose fields are the
stage's parameters, declared with :func:`param`: the default, a one-line help, and the checks the
planner runs before anything runs (type from the annotation, range, choices). A manifest can only
override what the class declares: the corpus's ``stage_parameters.<stage>`` and a character's
``parameters.<stage>``. A field declared ``corpus="fps"`` takes the corpus manifest's
``output.fps`` when the corpus sets it (an explicit ``stage_parameters`` value still wins).
:meth:`StageParams.from_layers` applies such layers in order (class default < corpus ``output`` <
corpus ``stage_parameters`` < character ``parameters``) and says which layer set each value.

Examples
--------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Params(StageParams):
...     k: int = param(4, help="feature points blended per vertex", min=1)
>>> Params.from_mapping({"k": 3}, file="rig.yaml", key="parameters").k
3
>>> Params.from_mapping({"kk": 3}, file="rig.yaml", key="parameters")
Traceback (most recent call last):
...
pipeline.errors.ManifestError: rig.yaml at parameters.kk: unknown parameter (known: k)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import ManifestError, key_part, shorten

__all__ = ["Layer", "StageParams", "describe", "param"]

P = TypeVar("P", bound="StageParams")
_MISSING = dataclasses.MISSING
_INT_LIMIT = 2**63 - 1      # an integer parameter fits in 64 bits (numpy's int64), else it is refused


def param(
    default: Any,
    *,
    help: str = "",
    min: float | None = None,
    max: float | None = None,
    above: float | None = None,
    choices: frozenset[Any] | None = None,
    corpus: str | None = None,
) -> Any:
    """One parameter: its default and checks (``min``/``max`` inclusive, ``above`` exclusive).

    Lists and dicts are given as tuples and ``types.MappingProxyType``-free dicts; the default is
    copied per instance, so a mutable default is safe.
    """
    meta = {"help": help, "min": min, "max": max, "above": above, "choices": choices, "corpus": corpus}
    if isinstance(default, (list, dict)):
        value = default
        return dataclasses.field(default_factory=lambda: _copy(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _copy(value: Any) -> Any:
    if isinstance(value, list):
        return [_copy(v) for v in value]
    if isinstance(value, dict):
        return {k: _copy(v) for k, v in value.items()}
    return value


@dataclasses.dataclass(frozen=True)
class Layer:
    """One source of parameter values: the mapping at ``key`` in ``file``.

    ``label`` is how ``plan`` names it (``corpus output.fps``); ``keys`` gives a parameter its own
    key path where it is not ``<key>.<name>`` (the corpus ``output`` layer: ``fps -> output.fps``).
    """

    file: str | Path
    key: str
    values: Mapping[str, Any]
    label: str = ""
    keys: Mapping[str, str] | None = None

    def key_of(self, name: str) -> str:
        """The key path of parameter ``name`` in this layer's file."""
        if self.keys is not None and name in self.keys:
            return self.keys[name]
        return f"{self.key}.{name}"


@dataclasses.dataclass(frozen=True)
class StageParams:
    """Base of every stage's ``Params``; subclasses are frozen dataclasses of :func:`param` fields."""

    @classmethod
    def from_mapping(cls: type[P], values: Mapping[str, Any] | None, *, file: str | Path = "<parameters>",
                     key: str = "parameters") -> P:
        """Defaults overridden by ``values``, every value checked; a ManifestError names file and key."""
        values = dict(values or {})
        names = [f.name for f in dataclasses.fields(cls)]
        for name in values:
            if name not in names:
                raise ManifestError(file, f"{key}.{key_part(name)}", f"unknown parameter (known: {', '.join(names)})")
        hints = _hints(cls)  # type: ignore[arg-type]
        checked: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name in values:
                checked[f.name] = _check(values[f.name], hints[f.name], f, file=file, key=f"{key}.{f.name}")
        try:
            out = cls(**checked)
            out.check()
        except ValueError as exc:
            raise ManifestError(file, key, str(exc)) from None
        return out

    @classmethod
    def from_layers(cls: type[P], layers: list[Layer]) -> tuple[P, dict[str, Layer]]:
        """Defaults overridden by each layer in turn, every value checked where it is written.

        Returns the parameters and, per parameter a layer set, that layer (the last one wins).
        A ManifestError names the file and key path of the offending value; a cross-field
        :meth:`check` failure names the last layer that set any value.
        """
        fields = {f.name: f for f in dataclasses.fields(cls)}
        hints = _hints(cls)  # type: ignore[arg-type]
        merged: dict[str, Any] = {}
        origin: dict[str, Layer] = {}
        for layer in layers:
            for name, value in (layer.values or {}).items():
                key = layer.key_of(key_part(name))
                if name not in fields:
                    raise ManifestError(layer.file, key, f"unknown parameter (known: {', '.join(fields)})")
                merged[name] = _check(value, hints[name], fields[name], file=layer.file, key=key)
                origin[name] = layer
        try:
            out = cls(**merged)
            out.check()
        except ValueError as exc:
            last = next((la for la in reversed(layers) if la.values), None)
            raise ManifestError(last.file if last else "<defaults>", last.key if last else cls.__qualname__,
                                str(exc)) from None
        return out, origin

    def check(self) -> None:
        """Checks across fields; raise ValueError naming the fields."""

    def to_dict(self) -> dict[str, Any]:
        """Every parameter as JSON-able data (tuples become lists): what goes into the cache key."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def corpus_fields(cls) -> dict[str, str]:
        """Field name -> the ``output`` key of the corpus manifest that overrides its default."""
        return {f.name: f.metadata["corpus"] for f in dataclasses.fields(cls) if f.metadata.get("corpus")}


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "null"
    if origin is not None:
        return {list: "a list", tuple: "a list", dict: "a mapping"}.get(origin, str(origin))
    return {bool: "true or false", int: "an integer (of at most 64 bits)", float: "a number",
            str: "a string"}.get(tp, str(tp))


def _check(value: Any, tp: Any, f: dataclasses.Field, *, file: str | Path, key: str) -> Any:
    """``value`` converted to the annotated type (int -> float, list -> tuple), or a ManifestError."""
    converted = _convert(value, tp)
    if converted is _MISSING:
        raise ManifestError(file, key, f"expected {_type_name(tp)}, got {shorten(value)}")
    meta = f.metadata
    if meta.get("choices") is not None and converted not in meta["choices"]:
        raise ManifestError(file, key, f"expected one of {', '.join(map(str, sorted(meta['choices'], key=str)))}, "
                            f"got {shorten(value)}")
    if isinstance(converted, (int, float)) and not isinstance(converted, bool):
        lo, hi, above = meta.get("min"), meta.get("max"), meta.get("above")
        if (lo is not None and converted < lo) or (hi is not None and converted > hi) or \
                (above is not None and converted <= above):
            bounds = [f">= {lo}" if lo is not None else "", f"> {above}" if above is not None else "",
                      f"<= {hi}" if hi is not None else ""]
            raise ManifestError(file, key, f"expected a value {' and '.join(b for b in bounds if b)}, "
                                f"got {shorten(value)}")
    return converted


def _convert(value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in args:
            out = _convert(value, arg)
            if out is not _MISSING:
                return out
        return _MISSING
    if tp is type(None):
        return None if value is None else _MISSING
    if tp is bool:
        return value if isinstance(value, bool) else _MISSING
    if tp is int:
        if isinstance(value, bool):
            return _MISSING
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        return value if isinstance(value, int) and abs(value) <= _INT_LIMIT else _MISSING
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return _MISSING
        return float(value)
    if tp is str:
        return value if isinstance(value, str) else _MISSING
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return _MISSING
        if origin is tuple and args and args[-1] is not Ellipsis and len(args) != len(value):
            return _MISSING
        item_types = [args[0]] * len(value) if (origin is list or (args and args[-1] is Ellipsis)) else list(args)
        items = [_convert(v, t) for v, t in zip(value, item_types or [Any] * len(value), strict=True)]
        if any(i is _MISSING for i in items):
            return _MISSING
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            return _MISSING
        kt, vt = args or (Any, Any)
        out = {}
        for k, v in value.items():
            ck, cv = _convert(k, kt), _convert(v, vt)
            if ck is _MISSING or cv is _MISSING:
                return _MISSING
            out[ck] = cv
        return out
    return value if isinstance(value, tp) else _MISSING


def describe(cls: type[StageParams]) -> list[dict[str, Any]]:
    """One row per parameter: name, type, default, constraints and help (``python -m pipeline params``)."""
    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not _MISSING else f.default_factory()  # type: ignore[misc,operator]
        meta = f.metadata
        limits = []
        if meta.get("min") is not None:
            limits.append(f">= {meta['min']}")
        if meta.get("above") is not None:
            limits.append(f"> {meta['above']}")
        if meta.get("max") is not None:
            limits.append(f"<= {meta['max']}")
        if meta.get("choices") is not None:
            limits.append("one of " + " | ".join(map(str, sorted(meta["choices"], key=str))))
        rows.append({"name": f.name, "type": _type_name(hints[f.name]), "default": _plain(default),
                     "limits": ", ".join(limits), "corpus": meta.get("corpus"), "help": meta.get("help", "")})
    return rows
