"""What `gapmap tune` writes into tuned.toml and the command it prints, without mapping (fast): the tuned values,
every setting the objective reads (the cost, robust loss and scale, the estimator) and every key the user gave by
``--config`` or ``--set`` (a default given explicitly too); loading the file gives the tuned config back. The final
target under the paper cost is refused in one line naming the cost to set."""

from __future__ import annotations

import argparse
import shlex
import tomllib

import pytest

import gapmap
from gapmap._commands.tune import run_command
from gapmap._config import merge
from gapmap.tuning import NoiseParams, tune
from gapmap.tuning._session import (OBJECTIVE_KEYS, explicit_keys, overrides_toml, refuse_flat_final, tuned_config,
                                    tuned_overrides)


def _tuned(cfg):
    """A `TuneResult` that moved the pixel noise and the robust scale of ``cfg``'s noise model."""
    p0 = NoiseParams.from_config(cfg)
    f = lambda p: (p.log_pixel_noise - 0.5) ** 2 + (p.log_robust_scale - 2.0) ** 2  # noqa: E731
    res = tune(f, p0, ("pixel_noise", "robust_scale"), steps=5, learning_rate=0.1)
    assert res.best_step > 0
    return res


def test_tuned_toml_holds_the_objective_settings_and_the_users_keys(tmp_path):
    user = tmp_path / "user.toml"
    user.write_text('[search]\nsubset_size = 3\n\n[mosaic]\nmethod = "multiband"\n')  # method: its default
    sets = ["correction.cost=weighted", "correction.robust_loss=huber", "frontend.max_features=200"]
    cfg = gapmap.load_config(user, sets)
    assert explicit_keys(user, sets) == ["search.subset_size", "mosaic.method", "correction.cost",
                                         "correction.robust_loss", "frontend.max_features"]
    res = _tuned(cfg)
    written = tuned_config(cfg, res, explicit_keys(user, sets))
    keys = {f"{s}.{k}" for s, vals in written.items() for k in vals}
    assert set(OBJECTIVE_KEYS) | set(explicit_keys(user, sets)) == keys  # robust_scale, pixel noise: both kinds
    assert written["correction"]["cost"] == "weighted" and written["correction"]["robust_loss"] == "huber"
    assert written["filter"]["backend"] == cfg["filter"]["backend"] and written["mosaic"]["method"] == "multiband"
    tuned_scale = res.params.values()["robust_scale"]
    assert written["correction"]["robust_scale"] == tuned_scale != cfg["correction"]["robust_scale"]
    path = tmp_path / "tuned.toml"
    path.write_text(overrides_toml(written, "tuned on something\n\nMap with: x",
                                   {"correction.robust_scale": "tuned; start 3"}))
    text = path.read_text()
    assert text.startswith("# tuned on something\n#\n# Map with: x\n") and "robust_scale = " in text
    assert tomllib.loads(text)["correction"]["robust_scale"] == written["correction"]["robust_scale"]
    # exactly the tuned config: the user's settings, the tuned values, nothing else changed
    assert gapmap.load_config(path) == merge(cfg, tuned_overrides(res))
    assert gapmap.load_config(path) != merge(gapmap.load_config(), tuned_overrides(res))  # what the keys alone gave


def test_the_run_command_carries_the_frame_selection_and_seed(tmp_path):
    toml = tmp_path / "a dir" / "tuned.toml"
    plain = argparse.Namespace(every=1, start=None, end=None, seed=0)
    assert shlex.split(run_command(toml, plain)) == ["gapmap", "run", "INPUT", "--out", "OUT_DIR", "--config",
                                                     str(toml)]
    picked = argparse.Namespace(every=2, start="10", end="12.5s", seed=3)
    assert shlex.split(run_command(toml, picked))[7:] == ["--every", "2", "--start", "10", "--end", "12.5s",
                                                          "--seed", "3"]


def test_the_final_target_under_the_paper_cost_is_refused():
    paper, weighted = gapmap.load_config(sets=["correction.cost=paper"]), gapmap.load_config()  # weighted: default
    with pytest.raises(gapmap.ConfigError, match="add --set correction.cost=weighted") as e:
        refuse_flat_final("final", paper)
    assert "\n" not in str(e.value)
    refuse_flat_final("final", weighted)
    refuse_flat_final("online", paper)
