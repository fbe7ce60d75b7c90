"""The config: defaults file is complete and overrides are checked."""

import subprocess
import sys

import pytest

from gapmap import ConfigError, default_config, load_config
from gapmap._config import frontend_key


def test_defaults_hold_the_papers_values():
    cfg = default_config()
    assert cfg["search"]["overlap_threshold"] == 0.9
    assert cfg["search"]["subset_size"] == 5
    assert (cfg["frontend"]["process_width"], cfg["frontend"]["process_height"]) == (256, 192)


def test_set_overrides_are_coerced():
    cfg = load_config(sets=["search.subset_size=3", "search.overlap_threshold=0.75", "mosaic.blend=true",
                            "filter.virtual_std=[1, 2, 3, 4]"])
    assert cfg["search"]["subset_size"] == 3 and isinstance(cfg["search"]["subset_size"], int)
    assert cfg["search"]["overlap_threshold"] == 0.75
    assert cfg["mosaic"]["blend"] is True
    assert cfg["filter"]["virtual_std"] == [1.0, 2.0, 3.0, 4.0]


@pytest.mark.parametrize("item", ["search.nonsense=1", "nosection.key=1", "search.subset_size=abc",
                                  "search.subset_size=2.5", "subset_size=3", "mosaic.blend=maybe"])
def test_bad_overrides_are_clear_errors(item):
    with pytest.raises(ConfigError):
        load_config(sets=[item])


def test_config_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[search]\nsubset_size = 2\n")
    assert load_config(f)["search"]["subset_size"] == 2
    f.write_text("[search\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_frontend_key_changes_only_with_matching_settings():
    a = default_config()
    b = load_config(sets=["search.subset_size=1"])
    c = load_config(sets=["matching.ratio=0.7"])
    assert frontend_key(a) == frontend_key(b) != frontend_key(c)


def test_cli_unknown_command_and_option_are_one_line_errors():
    for argv in (["nonsense"], ["run", "--no-such-flag"]):
        p = subprocess.run([sys.executable, "-m", "gapmap", *argv], capture_output=True, text=True)
        assert p.returncode == 2
        assert p.stderr.strip().count("\n") == 0 and p.stderr.startswith("gapmap:")
