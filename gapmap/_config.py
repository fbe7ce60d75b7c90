"""Configuration: `gapmap/data/default.toml` (package data, read through `importlib.resources`; generated from
the declarations of ``gapmap/data/settings.toml``) holds every tunable.

A config is a nested ``dict`` (section -> key -> value). User files and ``--set key=value`` overrides may
only change keys that exist in the defaults, with a value of a compatible type and inside the key's declared
range (`gapmap._schema.SCHEMA`, checked by `gapmap._schema.validate`); anything else is a `ConfigError` with one
clear line.
"""

from __future__ import annotations

import copy
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from ._errors import ConfigError
from ._schema import coerce, validate


Config = dict[str, dict[str, Any]]


def default_config() -> Config:
    """The defaults from the package's ``data/default.toml`` (a fresh copy; works from a wheel or a zip too)."""
    return tomllib.loads(resources.files("gapmap").joinpath("data", "default.toml").read_text(encoding="utf-8"))


def merge(base: Config, updates: dict[str, Any], where: str = "config") -> Config:
    """``base`` with ``updates`` applied; only known keys, type-checked."""
    out = copy.deepcopy(base)
    touched = []
    for section, values in updates.items():
        if section in out and not isinstance(values, dict):
            raise ConfigError(f"{section} in {where} must be a [{section}] table of keys, got {type(values).__name__}")
        if section not in out:
            if not isinstance(values, dict):  # a top-level key: TOML puts it before any [section]
                raise ConfigError(f"{section} = ... in {where} is outside any [section] (known: {', '.join(out)})")
            raise ConfigError(f"unknown config section {section!r} in {where} (known: {', '.join(out)})")
        for key, value in values.items():
            if key not in out[section]:
                raise ConfigError(f"unknown config key {section}.{key} in {where}")
            out[section][key] = coerce(f"{section}.{key}", value, out[section][key])
            touched.append(f"{section}.{key}")
    return validate(out, touched)


def parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["search.subset_size=3", ...]`` -> ``{"search": {"subset_size": "3"}}`` (coerced by `merge`)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set expects section.key=value, got {item!r}")
        key, value = item.split("=", 1)
        section, name = key.strip().split(".", 1)
        out.setdefault(section, {})[name] = value.strip()
    return out


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """A user's TOML file, or a `ConfigError` naming ``what`` (e.g. "config file") when missing or invalid."""
    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError(f"{what} {p} is a folder, not a TOML file")
        if not p.is_file():
            raise ConfigError(f"{what} not found: {p}")
        with open(p, "rb") as f:
            return tomllib.load(f)
    except OSError as e:  # no read permission, or none to search its folder
        raise ConfigError(f"cannot read {what} {p}: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{what} {p} is not valid TOML: {e}") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays and inline tables
        raise ConfigError(f"{what} {p} nests arrays or tables too deeply to be a config") from None


def load_config(path: str | Path | None = None, sets: list[str] | None = None,
                overrides: dict[str, Any] | None = None) -> Config:
    """Defaults, then the TOML file at ``path``, then ``overrides``, then ``--set`` items."""
    cfg = default_config()
    if path is not None:
        cfg = merge(cfg, read_toml(path, "config file"), where=str(path))
    if overrides:
        cfg = merge(cfg, overrides, where="overrides")
    if sets:
        cfg = merge(cfg, parse_set(sets), where="--set")
    return validate(cfg)


def frontend_key(cfg: Config) -> str:
    """A stable text key of everything that changes a matching result (for the match cache)."""
    return json.dumps({"frontend": cfg["frontend"], "matching": cfg["matching"]}, sort_keys=True)
