"""Scene files: TOML in, validated flat dict out, and back to TOML.

A scene is a TOML document of tables (``[material]``, ``[impact]`` ...) whose keys are listed in
`jsph.core.keys.KEYS`. Built-in scenes live in ``jsph/scenes/*.toml``; `load(name_or_path)` accepts
either. `--set table.key=value` overrides are parsed as TOML values (``600``, ``2.5e-6``,
``false``, ``inf``, ``"hcp"``). Every problem raises `SceneError` naming the key, the value and
the allowed range.
"""
from __future__ import annotations

import math
import pathlib
import tomllib

from ..core.keys import KEYS, SceneError, suggest  # noqa: F401 (SceneError: jsph.scenes.scene.SceneError)
from ..core.keys import value as key_value

SCENE_DIR = pathlib.Path(__file__).parent          # the *.toml beside this module


def builtin_names() -> list[str]:
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def flatten(doc: dict, prefix: str = "", sep: str = ".") -> dict:
    """Nested dicts to one level, keys joined by `sep` ("material.E"; HDF5 paths use "/")."""
    out = {}
    for k, v in doc.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + sep, sep))
        else:
            out[name] = v
    return out


def load(name_or_path: str, overrides=()) -> dict:
    """The flat, validated scene {dotted key: value} of a built-in name or a TOML path, with
    `overrides` ("key=value" strings or (key, value) pairs) applied."""
    p = pathlib.Path(name_or_path)
    if name_or_path in builtin_names():
        p = SCENE_DIR / f"{name_or_path}.toml"
    elif not p.exists():
        raise SceneError(f"scene {name_or_path!r} is neither a built-in scene "
                         f"({', '.join(builtin_names())}) nor an existing file")
    try:
        doc = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{p}: not valid TOML: {e}") from None
    flat = flatten(doc)
    for item in overrides:
        key, value = parse_override(item) if isinstance(item, str) else item
        flat[key] = value
    return validate(flat)


def parse_override(text: str):
    if "=" not in text:
        raise SceneError(f"--set expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw                      # a bare word: take it as a string
    return key, value


def validate(flat: dict) -> dict:
    """Check every key against the schema; coerce ints to floats where a float is expected."""
    out = {}
    for key, value in flat.items():
        spec = KEYS.get(key)
        if spec is None:
            raise SceneError(f"unknown key {key!r}{suggest(key)}")
        if spec.type is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SceneError(f"{key} = {value!r}: expected a number in {spec.unit or 'no unit'}, "
                                 f"allowed {spec.range_text()}")
            value = float(value)
        elif spec.type is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise SceneError(f"{key} = {value!r}: expected an integer, allowed {spec.range_text()}")
        elif spec.type is bool:
            if not isinstance(value, bool):
                raise SceneError(f"{key} = {value!r}: expected true or false")
        elif spec.type is str:
            if not isinstance(value, str):
                raise SceneError(f"{key} = {value!r}: expected a string, allowed {spec.range_text()}")
        elif spec.type is list:
            if not isinstance(value, list) or not all(isinstance(x, (int, float)) and x > 0 for x in value):
                raise SceneError(f"{key} = {value!r}: expected a list of positive lengths in {spec.unit}")
            value = [float(x) for x in value]
        if not spec.in_range(value):
            what = "not allowed" if spec.choices else "out of range"
            raise SceneError(f"{key} = {value!r} is {what}: allowed {spec.range_text()}"
                             f"{' ' + spec.unit if spec.unit and not spec.choices else ''}"
                             f"{'; ' + spec.hint if spec.hint else ''}")
        out[key] = value
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def dumps(flat: dict) -> str:
    """The scene as TOML, one table per prefix, keys in schema order, each with its unit."""
    tables: dict[str, list] = {}
    order = list(KEYS)
    for key in sorted(flat, key=lambda k: order.index(k) if k in order else len(order)):
        table, name = key.rsplit(".", 1)
        tables.setdefault(table, []).append((name, flat[key], KEYS.get(key)))
    lines = [f"# jsph scene {key_value(flat, 'scene.name')!r}, fully resolved. Edit and run it with "
             f"`jsph run FILE.toml`;", "# every key, its unit (SI) and allowed range: "
             "`jsph show --help-keys`.", ""]
    for table, items in tables.items():
        lines.append(f"[{table}]")
        for name, v, spec in items:
            unit = f"  # [{spec.unit}] {spec.doc}" if spec and spec.unit else (f"  # {spec.doc}" if spec else "")
            lines.append(f"{name} = {_fmt(v)}{unit}")
        lines.append("")
    return "\n".join(lines)


def params_of(flat: dict) -> dict:
    """The differentiable leaves: every float key marked `param` in the schema."""
    return {k: v for k, v in flat.items() if KEYS[k].param}
