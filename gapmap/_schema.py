"""The settings schema: checks a config against the declarations of `gapmap._settings` and writes the TOML.

Design: each setting is declared once, in ``gapmap/data/settings.toml`` (default, type and range, one line of
doc, an optional note with the measurements behind the default), read by `gapmap._settings` into `SETTINGS`;
the checks of two keys are ``gapmap._settings.RULES``. ``gapmap/data/default.toml``, what users read and what
`gapmap._config` loads, is generated from the declarations by `render_toml` (``make settings`` runs
`write_toml`); ``tests/test_schema.py`` fails when the shipped file differs. `SCHEMA` (``"section.key"`` ->
`Spec`) is derived from `SETTINGS`.

`validate` checks a config in one pass before any work (the commands call it through
`gapmap._config.load_config`, `run_mapping` once more for API callers); `check` and `check_section` check the
keyword arguments of API functions that stand for settings against the same declarations, so a check lives
here only. A bad value is a `ConfigError` of one line that names the key and the range. Every float, declared
or not, must be finite: a NaN compares false with every threshold and silently switches a test off.

Ranges are what the code can use, not what is sensible: they stop NaN/inf, negative sizes and sizes whose
arrays cannot be allocated (``search.subset_size = 1e9`` asked for 29.8 GiB). Sizes that only fail together
(the filter's square-root factor, the mosaic canvas) are checked against the machine's memory by
`check_memory`.
"""

from __future__ import annotations

import json
import math
import os
import textwrap
from pathlib import Path
from typing import Any

from ._errors import ConfigError
from ._settings import HEADER, INF, RULES, SECTION_NOTES, SETTINGS, Rule, Setting, Spec

__all__ = ["SCHEMA", "SETTINGS", "RULES", "Spec", "Setting", "Rule", "describe", "check_value", "check",
           "check_section", "choices", "coerce", "validate", "check_memory", "physical_memory", "section_defaults",
           "render_toml", "write_toml"]

SCHEMA: dict[str, Spec] = {s.key: s.spec for s in SETTINGS}


def section_defaults(section: str) -> dict[str, Any]:
    """The declared defaults of one section (a fresh dict), for API callers that pass part of a section."""
    return {s.key.split(".", 1)[1]: _copy(s.default) for s in SETTINGS if s.key.startswith(section + ".")}


def choices(key: str) -> tuple[str, ...]:
    """The declared choices of text setting ``key`` (modules that dispatch on it take their list from here)."""
    found = SCHEMA[key].choices
    assert found, key
    return found


def _copy(v: Any) -> Any:
    return list(v) if isinstance(v, list) else v


def _fmt(x: float) -> str:
    if x == int(x) and abs(x) < 1e15:
        return f"{int(x):_}" if abs(x) >= 100_000 else str(int(x))
    return f"{x:g}"


def _range(spec: Spec) -> str:
    lo, hi = spec.lo, spec.hi
    if lo == -INF and hi == INF:
        return ""
    if hi == INF:
        return f" {'>' if spec.lo_open else '>='} {_fmt(lo)}"
    if lo == -INF:
        return f" <= {_fmt(hi)}"
    return f" in {'(' if spec.lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]"


def describe(spec: Spec) -> str:
    """The range in words, e.g. ``a number in (0, 1]``, ``a whole number in [1, 100]``."""
    if spec.kind is bool:
        return "true or false"
    if spec.kind is str:
        choices = spec.choices
        if spec.sep and spec.item is int:
            return f"whole numbers{_range(spec)} separated by '{spec.sep}'"
        if spec.sep:
            return "one or more of " + ", ".join(repr(c) for c in choices or ()) + f" separated by '{spec.sep}'"
        return "one of " + ", ".join(repr(c) for c in choices) if choices else "text"
    item = spec.item if spec.kind is list else spec.kind
    what = "whole number" if item is int else "finite number"
    if spec.kind is list:
        n = f"{spec.length}" if spec.length else f"1 to {spec.max_length}"
        return f"a list of {n} {what}s, each{_range(spec)}"
    return f"a {what}{_range(spec)}"


def _number_ok(v: Any, item: type, spec: Spec) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if item is int and not isinstance(v, int):
        return False
    if isinstance(v, float) and not math.isfinite(v):
        return False
    return (v > spec.lo if spec.lo_open else v >= spec.lo) and v <= spec.hi


def _text_ok(value: str, spec: Spec) -> bool:
    choices = spec.choices
    if not spec.sep:
        return not choices or value in choices
    parts = [p.strip() for p in value.split(spec.sep) if p.strip()]
    if spec.item is int:
        try:
            return bool(parts) and all(_number_ok(int(p), int, spec) for p in parts)
        except ValueError:
            return False
    return bool(parts) and all(p in (choices or ()) for p in parts)


def check_value(key: str, value: Any, spec: Spec | None) -> None:
    """Raise a one-line `ConfigError` unless ``value`` fits ``spec`` (without a spec: floats must be finite)."""
    if spec is None:
        vals = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in vals):
            raise ConfigError(f"{key} must be a finite number, got {value!r}")
        return
    ok: bool
    if spec.kind is bool:
        ok = isinstance(value, bool)
    elif spec.kind is str:
        ok = isinstance(value, str) and _text_ok(value, spec)
    elif spec.kind is list:
        ok = (isinstance(value, list) and 1 <= len(value) <= spec.max_length
              and (spec.length is None or len(value) == spec.length)
              and all(_number_ok(v, spec.item or float, spec) for v in value))
    else:
        ok = _number_ok(value, spec.kind, spec)
    if not ok:
        raise ConfigError(f"{key} must be {describe(spec)}, got {value!r}")


def check(key: str, value: Any, name: str | None = None) -> Any:
    """``value`` if it fits the declaration of setting ``key``, else a one-line `ConfigError` naming ``name``
    (default ``key``; e.g. ``"--steps (tune.steps)"`` for a flag). Numpy scalars count as numbers."""
    if type(value).__module__ == "numpy" and getattr(value, "ndim", None) == 0:
        value = value.item()  # numpy scalar -> Python number
    check_value(name or key, value, SCHEMA[key])
    return value


def _check_rules(get, present, touched=None) -> None:
    for rule in RULES:
        if all(k in present for k in rule.keys) and (touched is None or any(k in touched for k in rule.keys)):
            problem = rule.problem(*(get(k) for k in rule.keys))
            if problem is not None:
                raise ConfigError(problem)


def check_section(section: str, values: dict) -> dict:
    """Check the declared keys of ``values`` (a ``[section]`` table, complete or not) and the `RULES` whose keys
    all lie in it; returns ``values``. Keys not declared are left alone (a caller's own options)."""
    present = set()
    for name, value in values.items():
        key = f"{section}.{name}"
        if key in SCHEMA:
            check(key, value)
            present.add(key)
    _check_rules(lambda k: values[k.split(".", 1)[1]], present)
    return values


def coerce(key: str, value: Any, like: Any) -> Any:
    """``value`` (from a TOML file, or a ``--set`` text) as the type of the default ``like`` of ``key``."""
    if isinstance(like, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{key} must be true or false, got {value!r}")
    if isinstance(like, (int, float)):
        if isinstance(value, str):
            try:
                value = float(value) if (isinstance(like, float) or any(c in value for c in ".eE")) else int(value)
            except ValueError:
                raise ConfigError(f"{key} must be a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        if isinstance(like, int) and isinstance(value, float):
            if not value.is_integer():
                raise ConfigError(f"{key} must be a whole number, got {value!r}")
            value = int(value)
        return float(value) if isinstance(like, float) else value
    if isinstance(like, list):
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                raise ConfigError(f"{key} must be a list like [1, 2], got {value!r}") from None
        if not isinstance(value, list) or not value:
            raise ConfigError(f"{key} must be a non-empty list like {like!r}, got {value!r}")
        # Element types follow the default's; the length is checked by `validate`.
        return [coerce(key, v, like[min(k, len(like) - 1)]) for k, v in enumerate(value)]
    if isinstance(like, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be text, got {value!r}")
        return value
    return value


def physical_memory() -> int:
    """Bytes of RAM of this machine (a large number where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 1 << 50


# Bytes per mosaic canvas pixel at most: BGR uint8 canvas, a coverage mask and (blend) float32 sums + weight.
_MOSAIC_BYTES_PER_PX = 20


def check_memory(cfg: dict, memory: int | None = None) -> None:
    """Refuse sizes whose first allocation cannot fit in ``memory`` (default: this machine's RAM)."""
    memory = physical_memory() if memory is None else memory
    limit = 0.8 * memory
    gib = 1 << 30
    needs = []
    f = cfg.get("filter", {})
    if "initial_capacity" in f:  # the square-root factor S (4C x 4C float64), a working copy in the update
        cap = int(f["initial_capacity"])
        needs.append(("filter.initial_capacity", 2 * (4 * cap) ** 2 * 8))
    s = cfg.get("search", {})
    if "subset_size" in s and "initial_capacity" in f:  # stacked update rows: K x 4 x 4C
        k = max(int(s["subset_size"]) + 1, int(f.get("max_observations_per_frame", 1)))
        needs.append(("search.subset_size", k * 4 * 4 * int(f["initial_capacity"]) * 8 * 4))
    m = cfg.get("mosaic", {})
    if "max_pixels" in m:
        needs.append(("mosaic.max_pixels", int(m["max_pixels"]) * _MOSAIC_BYTES_PER_PX))
    for key, need in needs:
        if need > limit:
            raise ConfigError(f"{key} = {cfg[key.split('.')[0]][key.split('.')[1]]} needs about {need / gib:.1f} GiB "
                              f"of memory, more than this machine's {memory / gib:.1f} GiB allows")


def validate(cfg: dict, keys: list[str] | None = None) -> dict:
    """Check ``cfg`` (every key, or only ``keys`` given as ``"section.key"``) against `SCHEMA` and the `RULES`
    that involve those keys; returns it.

    Sections / keys not in the schema (a section a caller added) get the finite-float check only.
    """
    if keys is None:
        keys = [f"{s}.{k}" for s, sec in cfg.items() if isinstance(sec, dict) for k in sec]
    for key in keys:
        section, name = key.split(".", 1)
        check_value(key, cfg[section][name], SCHEMA.get(key))
    present = {f"{s}.{k}" for s, sec in cfg.items() if isinstance(sec, dict) for k in sec}
    _check_rules(lambda k: cfg[k.split(".")[0]][k.split(".", 1)[1]], present, set(keys))
    check_memory(cfg)
    return cfg


# ------------------------------------------------------------------------------------------ the TOML
_DOC_COLUMN = 29  # where a key's comment starts
_WIDTH = 118


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return f"{v:_}" if abs(v) >= 100_000 else str(v)
    if isinstance(v, float):
        text = repr(v)
        if v.is_integer() and abs(v) >= 1e4:  # 10000.0 -> 1.0e4
            text = f"{v:e}"
        if "e" in text:
            mantissa, exp = text.split("e")
            mantissa = mantissa.rstrip("0") if "." in mantissa else mantissa + "."
            text = f"{mantissa}{'0' if mantissa.endswith('.') else ''}e{int(exp)}"
        return text
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _comment(text: str, indent: int) -> list[str]:
    width = _WIDTH - indent - 2
    return [" " * indent + "# " + line for line in textwrap.wrap(text, width, break_on_hyphens=False)]


def render_toml() -> str:
    """``gapmap/data/default.toml`` as generated from `SETTINGS`: per key ``name = default  # doc``, then its
    note as comment lines below; the sections in declaration order."""
    out = ["# " + line if line else "#" for line in HEADER.splitlines()]
    section = None
    for s in SETTINGS:
        sec, name = s.key.split(".", 1)
        if sec != section:
            section = sec
            out += ["", f"[{sec}]"]
            if sec in SECTION_NOTES:
                out += _comment(SECTION_NOTES[sec], 0)
        line = f"{name} = {_toml_value(s.default)}"
        out.append(f"{line:<{_DOC_COLUMN - 1}} # {s.doc}")
        if s.note:
            out += _comment(s.note, _DOC_COLUMN)
    return "\n".join(out) + "\n"


DEFAULT_TOML = Path(__file__).parent / "data" / "default.toml"


def write_toml() -> Path:
    """Regenerate ``gapmap/data/default.toml`` from `SETTINGS` (``make settings``); returns its path."""
    DEFAULT_TOML.write_text(render_toml(), encoding="utf-8")
    return DEFAULT_TOML
