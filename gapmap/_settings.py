"""Every setting, declared once, in ``gapmap/data/settings.toml``; here as `SETTINGS`, with the `RULES` over keys.

Each ``[section.name]`` table of ``settings.toml`` declares one setting: ``default`` (its TOML type is the
setting's type), ``doc`` (one line for the user), an optional ``note`` (why the default is what it is, with the
measurements behind it) and the valid range (``min`` / ``max`` / ``above``, ``choices``, ``length``,
``separator``: the file's header says how). ``gapmap/data/default.toml``, what `gapmap._config` loads and users
read, is generated from these declarations (`gapmap._schema.render_toml`; ``make settings`` rewrites it) and
``tests/test_schema.py`` fails when the shipped file differs. A declaration file rather than a Python table:
the data stays data (one field a line, no code around it), and the same TOML parser reads both files.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from typing import Any, Callable, NamedTuple

INF = math.inf


class Spec(NamedTuple):
    """``kind``: ``int | float | bool | str | list``; ``lo``/``hi``: inclusive bounds (``lo_open``: ``> lo``);
    ``choices``: allowed texts (modules that dispatch on them read them from here); ``item``: element kind of a
    list, ``length``: its exact length (None: 1 to ``max_length``). List bounds apply to every element. ``sep``: a
    text of ``sep``-separated items, each one of ``choices`` (or, with ``item = int``, a whole number in range)."""

    kind: type
    lo: float = -INF
    hi: float = INF
    lo_open: bool = False
    choices: tuple[str, ...] | None = None
    item: type | None = None
    length: int | None = None
    max_length: int = 64
    sep: str | None = None


class Setting(NamedTuple):
    """One declaration: ``key`` ``"section.name"``, ``default``, ``spec``, ``doc`` (one line), ``note``."""

    key: str
    default: Any
    spec: Spec
    doc: str
    note: str = ""


class Rule(NamedTuple):
    """A check of several keys: ``problem(*values)`` is None when they agree, else the one-line message
    (naming ``keys[0]`` first)."""

    keys: tuple[str, ...]
    problem: Callable[..., str | None]


FIELDS = {"default", "doc", "note", "min", "max", "above", "choices", "length", "max_length", "separator"}


def _spec(key: str, e: dict) -> Spec:
    """The `Spec` of one ``[section.name]`` table (its ``choices`` may still name another key)."""
    unknown = set(e) - FIELDS
    if unknown or "default" not in e or "doc" not in e:
        raise ValueError(f"settings.toml [{key}]: needs default and doc; unknown fields {sorted(unknown)}")
    d = e["default"]
    kind: type = type(d)
    item = None
    if kind is list:
        item = int if all(type(v) is int for v in d) else float
    elif kind is str and "separator" in e and "choices" not in e:
        item = int
    lo, lo_open = (e["above"], True) if "above" in e else (e.get("min", -INF), False)
    choices = e.get("choices")
    return Spec(kind, lo, e.get("max", INF), lo_open, tuple(choices) if isinstance(choices, list) else choices,
                item, e.get("length"), e.get("max_length", 64), e.get("separator"))


def _load() -> tuple[str, dict[str, str], tuple[Setting, ...]]:
    text = resources.files("gapmap").joinpath("data", "settings.toml").read_text(encoding="utf-8")
    data = tomllib.loads(text)
    header, notes = "\n".join(data.pop("header")), dict(data.pop("section_notes"))
    found = [Setting(f"{section}.{name}", e["default"], _spec(f"{section}.{name}", e), e["doc"], e.get("note", ""))
             for section, table in data.items() for name, e in table.items()]
    specs = {s.key: s.spec for s in found}
    # ``choices = "frontend.backend"``: the choices of that key
    return header, notes, tuple(s._replace(spec=s.spec._replace(choices=specs[s.spec.choices].choices))
                                if isinstance(s.spec.choices, str) else s for s in found)


HEADER, SECTION_NOTES, SETTINGS = _load()


def _ldb_levels(levels: list, samples: int) -> str | None:
    if max(levels) <= samples // 2:
        return None
    return (f"frontend.ldb_levels must be grid sizes of at most frontend.ldb_patch_samples / 2 = {samples // 2}, "
            f"got {levels!r}")


def _ldb_bits(bits: int, levels: list) -> str | None:
    from .features._ldb import full_bit_count

    full = full_bit_count(tuple(levels))
    if bits == 0 or (bits % 8 == 0 and bits <= full):
        return None
    return f"frontend.ldb_bits must be 0 (all) or a multiple of 8 of at most {full} for levels {levels!r}, got {bits}"


def _tiled_method(tiled: str, method: str) -> str | None:
    if tiled not in ("tiff", "dzi", "both") or method in ("multiband", "nearest"):
        return None
    return f"mosaic.tiled = {tiled!r} needs mosaic.method \"multiband\" or \"nearest\" (tile by tile), got {method!r}"


def _tiled_blend(tiled: str, blend: bool) -> str | None:
    if tiled not in ("tiff", "dzi", "both") or not blend:
        return None
    return f"mosaic.tiled = {tiled!r} needs mosaic.blend = false (blend draws one feathered canvas)"


def _keyframe_overlaps(lo: float, hi: float) -> str | None:
    if lo <= hi:
        return None
    return f"keyframes.min_overlap ({lo}) must not exceed keyframes.max_overlap ({hi})"


def _tile_apron(tile_px: int, bands: int, method: str) -> str | None:
    from .io._mosaic._tiles import TILE_WORK_MAX, _apron

    def work(t: int) -> float:  # pixels rendered per mosaic pixel on a canvas much larger than a tile
        return ((t + 2 * _apron(method, bands)) / t) ** 2

    if work(tile_px) <= TILE_WORK_MAX:
        return None
    t = tile_px
    while work(t) > TILE_WORK_MAX:
        t *= 2
    return (f"mosaic.tile_px = {tile_px} with mosaic.bands = {bands} renders each tile with a {_apron(method, bands)} "
            f"px apron, {work(tile_px):.0f} times the mosaic's pixels: use mosaic.tile_px >= {t} or fewer mosaic.bands")


RULES: tuple[Rule, ...] = (
    Rule(("frontend.ldb_levels", "frontend.ldb_patch_samples"), _ldb_levels),
    Rule(("frontend.ldb_bits", "frontend.ldb_levels"), _ldb_bits),
    Rule(("mosaic.tiled", "mosaic.method"), _tiled_method),
    Rule(("mosaic.tiled", "mosaic.blend"), _tiled_blend),
    Rule(("keyframes.min_overlap", "keyframes.max_overlap"), _keyframe_overlaps),
    Rule(("mosaic.tile_px", "mosaic.bands", "mosaic.method"), _tile_apron),
)
