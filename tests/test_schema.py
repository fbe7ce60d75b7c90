"""The settings schema (gapmap/_schema.py): every default key has a declared type and range, every range is
enforced with one line naming the key, NaN/inf never pass, sizes that cannot be allocated are refused; the
example configs a user copies (configs/*.toml) are valid partial overrides."""

from __future__ import annotations

import math

import pytest

from conftest import REPO

from gapmap import ConfigError, default_config, load_config
from gapmap._schema import SCHEMA, check_memory, describe, validate

DEFAULT_KEYS = [f"{s}.{k}" for s, sec in default_config().items() for k in sec]


def test_every_default_key_has_a_declared_range():
    missing = [k for k in DEFAULT_KEYS if k not in SCHEMA]
    assert not missing, f"keys of gapmap/data/default.toml without a range in gapmap/_schema.py: {missing}"
    stale = [k for k in SCHEMA if k not in DEFAULT_KEYS]
    assert not stale, f"gapmap/_schema.py declares keys that default.toml no longer has: {stale}"


def test_the_defaults_are_inside_their_ranges():
    validate(default_config())


def _outside(key: str) -> list:
    """Values just outside the declared range of ``key`` (and the non-finite ones for float keys)."""
    spec = SCHEMA[key]
    item = spec.item if spec.kind is list else spec.kind
    bad = []
    if item in (int, float):
        if spec.lo != -math.inf:
            bad.append(spec.lo if spec.lo_open else (spec.lo - 1 if item is int else spec.lo - 1e-6 * max(1, abs(spec.lo))))
        if spec.hi != math.inf:
            bad.append(spec.hi + 1 if item is int else spec.hi * (1 + 1e-6) + 1e-9)
        if item is float:
            bad += [math.nan, math.inf, -math.inf]
    if spec.kind is list:
        default = default_config()[key.split(".")[0]][key.split(".")[1]]
        return [[b] * len(default) for b in bad] + ([default[:-1]] if spec.length else [])
    if spec.kind is str and spec.choices:
        bad.append("no-such-choice")
    return bad


@pytest.mark.parametrize("key", sorted(SCHEMA))
def test_every_range_is_enforced_with_one_line_naming_the_key(key):
    section, name = key.split(".")
    for value in _outside(key):
        cfg = default_config()
        cfg[section][name] = value
        with pytest.raises(ConfigError) as e:
            validate(cfg)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(key), msg
        assert describe(SCHEMA[key]) in msg or "memory" in msg, msg


@pytest.mark.parametrize("item", [
    "search.overlap_threshold=nan",      # issue 12: silently switched the loop search off
    "matching.ratio=inf",                # issue 12: accepted
    "search.subset_size=1e9",            # issue 12: a 29.8 GiB MemoryError traceback
    "matching.ratio=-0.5", "search.overlap_threshold=1.5", "filter.virtual_std=[1, 2, nan, 4]",
    "filter.generic_std=[1, 2, 3]", "correction.solver=newton", "frontend.process_width=0",
    "frontend.max_features=-5", "tune.objective=whatever", "run.checkpoint_every=0",
])
def test_absurd_settings_are_refused_at_load(item):
    with pytest.raises(ConfigError, match=item.split("=")[0].replace(".", r"\.")):
        load_config(sets=[item])


def test_nan_in_a_config_file_is_refused(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[search]\noverlap_threshold = nan\n")
    with pytest.raises(ConfigError, match=r"search\.overlap_threshold must be a finite number in \[0, 1\]"):
        load_config(f)


def test_a_float_key_without_a_declared_range_is_still_finite():
    cfg = default_config()
    cfg["extra"] = {"x": math.nan}
    with pytest.raises(ConfigError, match="extra.x must be a finite number"):
        validate(cfg)


def test_sizes_that_cannot_fit_in_memory_are_refused_before_allocation():
    cfg = default_config()
    check_memory(cfg, memory=8 << 30)  # the defaults fit a small machine
    cfg["filter"]["initial_capacity"] = 20_000  # 2 x (80000^2) float64 = 95 GiB
    with pytest.raises(ConfigError, match=r"filter\.initial_capacity = 20000 needs about \d+\.\d GiB"):
        check_memory(cfg, memory=24 << 30)
    cfg = default_config()
    cfg["mosaic"]["max_pixels"] = 2_000_000_000
    with pytest.raises(ConfigError, match=r"mosaic\.max_pixels"):
        check_memory(cfg, memory=24 << 30)


EXAMPLES = sorted((REPO / "configs").glob("*.toml"))


def test_the_example_configs_are_there():
    assert {p.stem for p in EXAMPLES} >= {"paper", "large_survey", "real_drone"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_each_example_config_loads_as_a_partial_override(path):
    import tomllib

    cfg = load_config(path)
    given = tomllib.loads(path.read_text())
    defaults = default_config()
    for section, values in given.items():
        assert values, f"{path.name}: empty section [{section}]"
        for key, value in values.items():
            assert cfg[section][key] == value
    changed = {(s, k) for s in defaults for k in defaults[s] if cfg[s][k] != defaults[s][k]}
    assert changed <= {(s, k) for s, v in given.items() for k in v}  # partial: nothing else moves


# ------------------------------------------------------------------ one declaration per setting
def test_the_shipped_toml_is_the_one_generated_from_the_declarations():
    from gapmap._schema import DEFAULT_TOML, render_toml

    assert DEFAULT_TOML.read_text(encoding="utf-8") == render_toml(), (
        "gapmap/data/default.toml differs from gapmap/data/settings.toml: run `make settings`")


def test_the_toml_keys_types_and_defaults_are_the_declared_ones():
    from gapmap._schema import SETTINGS

    declared = {}
    for s in SETTINGS:
        section, name = s.key.split(".", 1)
        declared.setdefault(section, {})[name] = s.default
    loaded = default_config()
    assert list(loaded) == list(declared)
    for section, values in declared.items():
        assert list(loaded[section]) == list(values), section
    for s in SETTINGS:
        section, name = s.key.split(".", 1)
        value = loaded[section][name]
        assert value == s.default and type(value) is s.spec.kind, s.key
        if s.spec.kind is list:
            assert all(type(v) is s.spec.item for v in value), s.key


def test_every_setting_has_one_line_of_doc_and_one_declaration():
    from gapmap._schema import SETTINGS

    keys = [s.key for s in SETTINGS]
    assert len(keys) == len(set(keys)) == len(SCHEMA)
    for s in SETTINGS:
        assert s.doc.strip() and "\n" not in s.doc and len(s.doc) <= 110, s.key
        assert "\n" not in s.note, s.key


@pytest.mark.parametrize("items, key", [
    (["frontend.ldb_levels=[2, 3, 13]"], "frontend.ldb_levels"),                  # > ldb_patch_samples / 2
    (["frontend.ldb_patch_samples=8"], "frontend.ldb_levels"),                   # the same, from the other key
    (["frontend.ldb_bits=100"], "frontend.ldb_bits"),                            # not a multiple of 8
    (["frontend.ldb_levels=[2]", "frontend.ldb_bits=256"], "frontend.ldb_bits"),  # more than the 18 bits
    (["mosaic.tiled=tiff", "mosaic.method=feather"], "mosaic.tiled"),
    (["mosaic.tiled=dzi", "mosaic.blend=true"], "mosaic.tiled"),
    (["tune.params=pixel_noise,bogus"], "tune.params"),
    (["tune.params= , "], "tune.params"),
    (["sweep.seeds=1,x"], "sweep.seeds"),
    (["sweep.seeds=-1"], "sweep.seeds"),
])
def test_rules_of_several_keys_are_refused_at_load_with_one_line(items, key):
    with pytest.raises(ConfigError) as e:
        load_config(sets=items)
    msg = str(e.value)
    assert msg.startswith(key) and "\n" not in msg, msg


def test_rules_pass_where_the_keys_agree():
    cfg = load_config(sets=["frontend.ldb_levels=[2]", "frontend.ldb_bits=16", "mosaic.tiled=tiff",
                            "tune.params=obs_scale, robust_scale", "sweep.seeds=0,1,2"])
    assert cfg["frontend"]["ldb_bits"] == 16 and cfg["mosaic"]["tiled"] == "tiff"
    load_config(sets=["frontend.ldb_bits=0", "mosaic.method=feather", "mosaic.tiled=auto"])


def test_api_arguments_are_checked_against_the_same_declarations():
    import numpy as np

    from gapmap._schema import check, check_section, section_defaults

    assert check("mosaic.bands", np.int64(4)) == 4 and type(check("mosaic.bands", np.int64(4))) is int
    with pytest.raises(ConfigError, match=r"^--steps \(tune\.steps\) must be a whole number in"):
        check("tune.steps", -1, "--steps (tune.steps)")
    fe = section_defaults("frontend")
    assert fe == default_config()["frontend"] and check_section("frontend", fe) is fe
    check_section("frontend", {"ldb_bits": 100, "unknown_option": object()})  # the rule needs both keys
    with pytest.raises(ConfigError, match=r"^frontend\.ldb_bits must be 0 \(all\) or a multiple of 8"):
        check_section("frontend", {**fe, "ldb_bits": 100})
