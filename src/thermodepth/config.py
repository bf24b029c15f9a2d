"""Strict conversion of YAML mappings into typed, frozen dataclasses.

Every stage reads its hyperparameters through :func:`from_mapping`, so that a typo in
``params.yaml`` is an error instead of a silently ignored key (a loader that drops unknown keys
runs a typo'd experiment with the default value and says nothing).

Supported field types: ``bool``, ``int``, ``float`` (ints are accepted), ``str``, ``X | None``,
``Literal[...]``, ``list[X]``, ``tuple[X, ...]``, ``dict[str, X]`` and nested dataclasses.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class P:
    ...     n: int
    >>> from_mapping(P, {"n": 3}, source="params.yaml", prefix="demo")
    P(n=3)
"""

from __future__ import annotations

import dataclasses
import math
import re
import reprlib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")

# Bounds on YAML read from user files (params, profiles, calibration). A real params.yaml is
# ~10 KB with ~200 values; an alias bomb ("billion laughs") is a few hundred bytes that expand
# to 10^9 values in any walk over the tree, so both the bytes and the expanded size are capped.
MAX_YAML_BYTES = 1_000_000
MAX_YAML_NODES = 100_000

# Values quoted in error messages: a few items per level, a few levels, short strings.
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict = 3, 6, 6, 6
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 60, 60, 40


class ParamsError(ValueError):
    """A parameter file does not match its schema. The message names the file and the key."""


def short_repr(value: Any) -> str:
    """``repr(value)`` bounded in size and time (shared sub-lists are not expanded)."""
    return _REPR.repr(value)


def _fail(source: str, key: str, problem: str) -> typing.NoReturn:
    raise ParamsError(f"{source}: {key}: {problem}" if key else f"{source}: {problem}")


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping (PyYAML keeps the last
    silently; DVC's parser refuses it, and so do we)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
    loader.flatten_mapping(node)
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if isinstance(key, typing.Hashable) and key in seen:
            line = key_node.start_mark.line + 1
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {short_repr(key)} (line {line})", key_node.start_mark
            )
        if isinstance(key, typing.Hashable):
            seen[key] = True
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_StrictLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,
)


def expanded_size(data: Any, limit: int) -> int:
    """Number of values in ``data`` with every shared (aliased) sub-tree counted each time it
    occurs — what a walk over the tree would visit — stopping once it passes ``limit``."""
    memo: dict[int, int] = {}

    def size(obj: Any) -> int:
        if isinstance(obj, dict):
            children = [*obj.keys(), *obj.values()]
        elif isinstance(obj, list | tuple):
            children = list(obj)
        else:
            return 1
        key = id(obj)
        if key not in memo:
            total = 1
            for child in children:
                total += size(child)
                if total > limit:
                    break
            memo[key] = total
        return memo[key]

    return size(data)


def load_yaml_text(text: str, source: str) -> Any:
    """Parse YAML from a user file: duplicate keys, documents over :data:`MAX_YAML_BYTES` and
    trees over :data:`MAX_YAML_NODES` expanded values are ``ParamsError`` lines naming ``source``.
    """
    if len(text) > MAX_YAML_BYTES:
        raise ParamsError(f"{source}: {len(text)} characters, more than the {MAX_YAML_BYTES} a "
                          "YAML file of this project may have")  # fmt: skip
    try:
        data = yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass
    except yaml.YAMLError as err:
        first = " ".join(str(err).split())
        raise ParamsError(f"{source}: not valid YAML ({first[:300]})") from None
    n = expanded_size(data, MAX_YAML_NODES)
    if n > MAX_YAML_NODES:
        raise ParamsError(
            f"{source}: more than {MAX_YAML_NODES} values once aliases are expanded "
            "(a YAML alias bomb?); refusing to read it"
        )
    return data


def load_yaml_file(path: str | Path, what: str = "YAML file") -> Any:
    """Read and parse a user's YAML file (:func:`load_yaml_text`); every failure is one
    ``ParamsError`` line naming the file (missing, a directory, not UTF-8, too large, ...)."""
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > MAX_YAML_BYTES:
            raise ParamsError(f"{path}: {path.stat().st_size} bytes, more than the "
                              f"{MAX_YAML_BYTES} a YAML file of this project may have")  # fmt: skip
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ParamsError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ParamsError(f"{path}: is a directory, expected a {what}") from None
    except UnicodeDecodeError as err:
        raise ParamsError(
            f"{path}: not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start})"
        ) from None
    except OSError as err:
        raise ParamsError(f"{path}: cannot read the {what} ({err.strerror})") from None
    return load_yaml_text(text, str(path))


_PLAIN_TYPES = {int: "an integer", float: "a number", str: "a string", bool: "a boolean"}


def _described(tp: Any) -> str:
    """A type as the error messages say it: ``int | Literal["auto"] | None`` → ``an integer or
    'auto' or null``."""
    if tp is type(None):
        return "null"
    if tp in _PLAIN_TYPES:
        return _PLAIN_TYPES[tp]
    if get_origin(tp) is Literal:
        return " or ".join(repr(a) for a in get_args(tp))
    if get_origin(tp) in (typing.Union, types.UnionType):
        return " or ".join(_described(a) for a in get_args(tp))
    return str(tp)


def _convert(tp: Any, value: Any, source: str, key: str) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        for arg in non_none:
            try:
                return _convert(arg, value, source, key)
            except ParamsError:
                continue
        _fail(source, key, f"expected {_described(tp)}, got {short_repr(value)}")
    if origin is Literal:
        if value not in args:
            _fail(source, key, f"must be one of {list(args)}, got {short_repr(value)}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, source=source, prefix=key)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(source, key, f"expected a boolean (true/false), got {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, key, f"expected an integer, got {short_repr(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(source, key, f"expected a number, got {short_repr(value)}")
        try:
            number = float(value)
        except OverflowError:
            _fail(source, key, f"number out of range: {short_repr(value)}")
        if not math.isfinite(number):  # .nan / .inf pass every range check downstream
            _fail(source, key, f"expected a finite number, got {number}")
        return number
    if tp is str:
        if not isinstance(value, str):
            _fail(source, key, f"expected a string, got {short_repr(value)}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            _fail(source, key, f"expected a list, got {short_repr(value)}")
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                _fail(source, key, f"expected a list of {len(args)} items, got {short_repr(value)}")
            items = [
                _convert(a, v, source, f"{key}[{i}]")
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            ]
            return tuple(items)
        item_tp = args[0] if args else Any
        items = [_convert(item_tp, v, source, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            _fail(source, key, f"expected a mapping, got {short_repr(value)}")
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _convert(key_tp, k, source, f"{key}.{k}"): _convert(val_tp, v, source, f"{key}.{k}")
            for k, v in value.items()
        }
    raise TypeError(f"config: unsupported field type {tp!r} for {key}")


def from_mapping(cls: type[T], data: Any, *, source: str, prefix: str) -> T:
    """Build dataclass ``cls`` from ``data``; unknown, missing or mistyped keys raise ParamsError.

    Args:
        cls: a dataclass type (nested dataclasses, lists, dicts and literals are converted too).
        data: the mapping read from YAML.
        source: the file name, quoted in error messages.
        prefix: the dotted key of ``data`` inside the file (e.g. ``"train"``).
    """
    if not isinstance(data, Mapping):
        got = "an empty file" if data is None and not prefix else short_repr(data)
        _fail(source, prefix, f"expected a mapping of keys, got {got}")
    hints = get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else str(unknown[0])
        _fail(source, key, f"unknown key (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name in fields:
        key = f"{prefix}.{name}" if prefix else name
        if name not in data:
            # No silent defaults: params.yaml is the one place a value is chosen.
            _fail(source, key, "missing key")
        kwargs[name] = _convert(hints[name], data[name], source, key)
    try:
        obj = cls(**kwargs)
    except ParamsError:
        raise
    except ValueError as err:  # __post_init__ validation
        _fail(source, prefix, str(err))
    return obj


def to_dict(obj: Any) -> Any:
    """Plain-Python (YAML/JSON/MLflow-friendly) view of a params dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}`` (lists are kept as values), for MLflow params."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def apply_overlay(base: Mapping[str, Any], overlay: Mapping[str, Any], prefix: str = "") -> dict:
    """Recursively replace values of ``base`` by those of ``overlay`` (a profile such as
    ``profiles/paper.yaml``). Overlay keys must exist in ``base``: a typo is an error."""
    out = dict(base)
    for key, value in overlay.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if key not in base:
            raise ParamsError(f"overlay: {dotted}: unknown key")
        if isinstance(value, Mapping) and isinstance(base[key], Mapping):
            out[key] = apply_overlay(base[key], value, dotted)
        else:
            out[key] = value
    return out


_PLAIN_STRING = re.compile(r"^[A-Za-z_][A-Za-z0-9_./-]*$")
_YAML_WORDS = {"true", "false", "null", "yes", "no", "on", "off", "nan", "inf"}


def _override_value(value: Any) -> str:
    """``value`` in the override grammar of ``dvc exp run -S`` (Hydra's): YAML-like literals."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ",".join(_override_value(v) for v in value) + "]"
    if isinstance(value, str):
        if _PLAIN_STRING.match(value) and value.lower() not in _YAML_WORDS:
            return value
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    raise TypeError(f"no override syntax for {type(value).__name__} value {value!r}")


def set_param_args(overlay: Mapping[str, Any]) -> list[str]:
    """``dvc exp run`` arguments that apply a params overlay: ``["-S", "train.epochs=200", ...]``.

    One ``-S dotted.key=value`` per leaf of ``overlay`` (nested sections become dotted keys; lists
    stay values), so a profile runs as an experiment without rewriting params.yaml.

    Example:
        >>> set_param_args({"train": {"epochs": 200, "betas": [0.9, 0.999]}})
        ['-S', 'train.epochs=200', '-S', 'train.betas=[0.9,0.999]']
    """
    args: list[str] = []
    for key, value in flatten(overlay).items():
        args += ["-S", f"{key}={_override_value(value)}"]
    return args
