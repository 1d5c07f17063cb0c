"""Frozen-dataclass configurations to and from JSON and command-line flags.

Defaults live in the dataclasses; a JSON file overrides them (``--config FILE``); ``--set
path=value`` flags override the file (``--set model.sdf_net.width=256``,
``--set stages.2.steps=4000``). Field docstrings are read from the source, so ``ngif train
--list-options`` documents every setting without a second copy of the text.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
import typing
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration file or override is malformed; the message names the field."""


def to_dict(cfg: Any) -> Any:
    """A dataclass tree -> plain JSON-able values (tuples become lists)."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    return cfg


def flat_dict(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict (``to_dict`` of a config) as ``{"a.b.c": value}``, the paths ``--set`` takes."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def differing_fields(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The flattened paths (``sdf_net.width``) where two saved configurations differ, sorted; a
    field only one of them has differs too."""
    fa, fb = flat_dict(a), flat_dict(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected an object for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, where)
    if origin is typing.Union or str(origin) == "types.UnionType":
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {value!r} fits none of {tp}")
    if origin in (tuple, list):
        if isinstance(value, str):  # ``--set a.b=x,y`` on the command line
            value = [_parse_value(v.strip()) for v in value.split(",")] if value.strip() else []
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(args, value)))
        return [_coerce(v, args[0] if args else Any, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
    """Build ``cls`` from a (partial) dict: missing fields keep their defaults; unknown ones are errors."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where.rstrip(':')}: unknown field {unknown[0]!r} (known: {', '.join(sorted(names))})")
    defaults = cls()
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        cur = getattr(defaults, f.name)
        val = data[f.name]
        tp = hints[f.name]
        # A partial object merges into the default object of that field, and each object of a list
        # into the default list's object at its place (a config's "stages": [{"steps": 20}, ...]
        # keeps each stage's networks and losses, as --set stages.0.steps=20 does).
        if dataclasses.is_dataclass(cur) and isinstance(val, dict):
            val = _merged(to_dict(cur), val)
        elif isinstance(cur, (list, tuple)) and isinstance(val, list):
            val = [_merged(to_dict(cur[i]), v) if i < len(cur) and dataclasses.is_dataclass(cur[i])
                   and isinstance(v, dict) else v for i, v in enumerate(val)]
        kwargs[f.name] = _coerce(val, tp, _child(where, f.name))
    return dataclasses.replace(defaults, **kwargs)


def _child(where: str, name: str) -> str:
    """The label of field ``name`` under ``where``: ``--set model.sdf_net`` (the flag, then the
    field's path as --set writes it), ``cfg.json: model.sdf_net`` (a file or preset, whose label
    :func:`load_config` ends with a colon), ``model.sdf_net.width`` below them."""
    if where == "--set":
        return f"--set {name}"
    if where.endswith(":"):
        return f"{where} {name}"
    return f"{where}.{name}"


def _merged(default: Any, given: Any) -> Any:
    """``given`` laid over ``default``, objects merged key by key at every depth."""
    if isinstance(default, dict) and isinstance(given, dict):
        return {**default, **{k: _merged(default.get(k), v) if k in default else v for k, v in given.items()}}
    return given


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare string


def apply_overrides(data: dict[str, Any], overrides: list[str], defaults: Any) -> dict[str, Any]:
    """Apply ``path=value`` strings (dots between fields, numbers index lists) to a dict tree."""
    data = json.loads(json.dumps(data))
    base = to_dict(defaults)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected PATH=VALUE, e.g. model.sdf_net.width=256")
        path, text = item.split("=", 1)
        keys = path.strip().split(".")
        node, ref = data, base
        for k in keys[:-1]:
            if isinstance(ref, list):
                i = _index(k, ref, path)
                if not isinstance(node, list):
                    node = ref
                node, ref = node[i], ref[i]
            else:
                if k not in ref:
                    raise ConfigError(f"--set {path}: no field {k!r}")
                if k not in node:
                    node[k] = json.loads(json.dumps(ref[k]))
                node, ref = node[k], ref[k]
        last = keys[-1]
        if isinstance(node, list):
            node[_index(last, node, path)] = _parse_value(text)
        else:
            if not isinstance(ref, dict) or last not in ref:
                raise ConfigError(f"--set {path}: no field {last!r}")
            node[last] = _parse_value(text)
    return data


def _index(k: str, seq: list, path: str) -> int:
    try:
        i = int(k)
    except ValueError:
        raise ConfigError(f"--set {path}: {k!r} is not a list index") from None
    if not seq:
        raise ConfigError(f"--set {path}: the list is empty; set it whole, e.g. --set {path.rsplit('.', 1)[0]}='[...]'")
    if not 0 <= i < len(seq):
        raise ConfigError(f"--set {path}: index {i} outside 0..{len(seq) - 1}")
    return i


def load_config(cls: type, file: str | Path | None = None, overrides: list[str] | None = None,
                presets: dict[str, Any] | None = None) -> Any:
    """Defaults (or the preset ``file`` names), then the JSON ``file``, then the ``overrides``."""
    data: dict[str, Any] = {}
    where = "config"
    if file is not None and presets and str(file) in presets:
        data = to_dict(presets[str(file)]())
        where = str(file)
    elif file is not None:
        path = Path(file)
        try:
            data = json.loads(path.read_text())
        except OSError as e:
            known = f" (or a preset: {', '.join(presets)})" if presets else ""
            raise ConfigError(f"{path}: cannot read ({e.strerror}){known}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a JSON object")
        where = str(path)
    defaults = from_dict(cls, data, where + ":") if data else cls()
    if overrides:
        data = apply_overrides(to_dict(defaults), overrides, defaults)
        return from_dict(cls, data, "--set")
    return defaults


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> the docstring written under it in the class body."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def describe(cfg: Any, prefix: str = "") -> list[str]:
    """One line per leaf setting: ``path = value  # doc``."""
    lines = []
    docs = field_docs(type(cfg))
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        path = f"{prefix}{f.name}"
        doc = f"  # {docs[f.name]}" if docs.get(f.name) else ""
        if dataclasses.is_dataclass(v):
            lines.append(f"{path}:{doc}")
            lines += describe(v, path + ".")
        elif isinstance(v, tuple) and v and dataclasses.is_dataclass(v[0]):
            lines.append(f"{path}:{doc}")
            for i, item in enumerate(v):
                lines += describe(item, f"{path}.{i}.")
        else:
            lines.append(f"{path} = {json.dumps(to_dict(v))}{doc}")
    return lines
