"""`gapmap tune --target final` under the weighted cost, as a user runs it (a subprocess), from a mis-set pixel
noise (0.1 px instead of 1): the final map's gradient comes from the implicit function theorem at the host optimum
(`FinalCorrection`, not reverse mode through optimistix's LM inside the replay, which compiled for tens of
minutes), the kept step is the one of the lowest VALIDATION objective (recomputed here at every step's values),
tuning lowers it strictly, and the numbers it reports are the objective at the values it wrote. The
``gapmap run`` command it prints, run as printed, maps with what was tuned (the weighted cost included) and moves
the map closer to the truth. Then the gradient of what the CLI minimises, built from the run it recorded, against
central differences of the host solve. Two 12-frame surveys of 256x192 (the `tiny` preset, seeds 1 and 2)."""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

import gapmap
from gapmap._checkpoint import read_events
from gapmap.evaluation import evaluate_run
from gapmap.io import read_trajectory
from gapmap.simulate import simulate_survey
from gapmap.tuning import FinalMapObjective, NoiseParams, final_correction_of
from gapmap.tuning._replay import CONFIG_KEYS
from gapmap.tuning._session import load_truth, record_run

W, H, FRAMES = 256, 192, 12
# the start: the weighted cost with the pixel noise 10x too small (the robust loss then sees every link as far off)
START = {"correction": {"cost": "weighted"}, "matching": {"pixel_noise_std_proc_px": 0.1}}


def _gapmap(*argv, timeout=600):
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, "-m", "gapmap", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    root = tmp_path_factory.mktemp("tune_final")
    surveys = []
    for seed in (1, 2):
        d = root / f"tiny_{seed}"
        simulate_survey(d, "tiny", seed=seed, n_frames=FRAMES, image_size=(W, H))
        surveys.append(d)
    out = root / "out"
    r = _gapmap("tune", surveys[0] / "images", "--validate", surveys[1] / "images", "--out", out, "--objective",
                "truth", "--target", "final", "--set", "correction.cost=weighted", "--set",
                "matching.pixel_noise_std_proc_px=0.1", "--params",
                "pixel_noise,robust_scale,obs_scale", "--steps", "3", "--learning-rate", "0.3", "--quiet",
                "--cache-dir", root / "cache")
    assert r.returncode == 0, r.stderr[-2000:]
    return dict(root=root, surveys=surveys, out=out, stdout=r.stdout, summary=json.loads((out / "tune.json").read_text()))


def _objective(tuned, folder: str, survey, **correction):
    """What the CLI minimises for one of its recorded runs (its own event log and final trajectory, recorded under
    START)."""
    run = tuned["out"] / folder
    events = read_events(run / "events.npz")
    names, traj, _ = read_trajectory(run / "trajectory.csv")
    cfg = gapmap.load_config(overrides={**START, "correction": {**START["correction"], **correction}})
    return FinalMapObjective(final_correction_of(events, traj, W, H, cfg), load_truth(survey / "groundtruth.csv", names))


def test_cli_final_target_uses_the_implicit_gradient_and_keeps_the_best_validation_step(tuned):
    s = tuned["summary"]
    assert s["gradient"].startswith("implicit") and s["target"] == "final" and s["correction_cost"] == "weighted"
    d = s["differentiated"]
    assert d["filter"] is None and "block-sparse" in d["correction"] and d["mapped_with"]
    assert s["selected_by"] == "validation" and s["stopped"] == "steps" and len(s["history"]) == 4
    vh = s["validation_history"]
    assert len(vh) == 4 and s["best_step"] == int(np.argmin(vh))  # the first minimum: step 0 wins a tie
    assert s["validation"]["before"] == pytest.approx(vh[0], rel=1e-9)
    assert s["validation"]["after"] == pytest.approx(vh[s["best_step"]], rel=1e-9)
    assert s["best_step"] > 0 and s["validation"]["after"] < s["validation"]["before"] - 1e-3  # the mis-set mended
    assert s["training"]["before"] == pytest.approx(s["initial_loss"], rel=1e-9)
    assert s["training"]["after"] == pytest.approx(s["best_loss"], rel=1e-9)
    assert any(abs(a - b) > 0 for a, b in zip(s["history"], s["history"][1:]))  # the steps moved the final map
    assert f"kept step {s['best_step']} of 3, by validation" in tuned["stdout"]
    # The reported values are the objective at the values written (re-solved from the recorded runs here), and
    # the validation history is the validation objective at every step's values: the selection is by it.
    p0 = NoiseParams.from_config(gapmap.load_config(overrides=START))
    p1 = NoiseParams.from_config(gapmap.load_config(tuned["out"] / "tuned.toml"))  # the cost comes with the file
    valid = _objective(tuned, "validate_0", tuned["surveys"][1])
    assert valid(p0) == pytest.approx(vh[0], rel=1e-9) and valid(p1) == pytest.approx(s["validation"]["after"], rel=1e-7)
    assert len(s["path"]) == 4 and s["path"][0] == s["before"] and s["path"][s["best_step"]] == s["after"]
    again = [valid(_params(values)) for values in s["path"]]
    assert again == pytest.approx(vh, rel=1e-7) and int(np.argmin(again)) == s["best_step"]


def _config(values: dict):
    """START with natural-unit noise values keyed by tunable name (``NoiseParams.values()``)."""
    ov = {sec: dict(vals) for sec, vals in START.items()}
    for name, (sec, key) in CONFIG_KEYS.items():
        ov.setdefault(sec, {})[key] = values[name]
    return gapmap.load_config(overrides=ov)


def _params(values: dict) -> NoiseParams:
    return NoiseParams.from_config(_config(values))


def test_the_printed_run_command_maps_with_what_was_tuned_and_moves_the_map(tuned):
    """``gapmap run`` as the CLI prints it (INPUT and OUT_DIR filled in): tuned.toml carries the weighted cost and
    the robust loss (without them the run maps under the paper cost, where the tuned noise moves nothing): the map
    is the one START with the tuned values gives (mapped here in-process), and it moves from the untuned one (the
    tuning's own recording of the survey under START) towards the truth."""
    lines = [ln.strip() for ln in tuned["stdout"].splitlines() if ln.strip().startswith("gapmap run ")]
    assert len(lines) == 1 and lines[0] == tuned["summary"]["run_command"]
    words = shlex.split(lines[0])
    toml = tuned["out"] / "tuned.toml"
    assert words == ["gapmap", "run", "INPUT", "--out", "OUT_DIR", "--config", str(toml)]
    written = tomllib.loads(toml.read_text())
    assert written["correction"]["cost"] == "weighted" and written["correction"]["robust_loss"] == "cauchy"
    assert written["correction"]["robust_scale"] == tuned["summary"]["after"]["robust_scale"]
    assert written["filter"]["backend"] == "auto"
    assert written["matching"]["pixel_noise_std_proc_px"] == tuned["summary"]["after"]["pixel_noise"] != 0.1
    assert "# Map with: " + lines[0] in toml.read_text()
    survey, out = tuned["surveys"][0], tuned["root"] / "advised"
    fill = {"INPUT": str(survey / "images"), "OUT_DIR": str(out)}
    r = _gapmap(*[fill.get(w, w) for w in words[1:]])
    assert r.returncode == 0, r.stderr[-2000:]
    untuned = tuned["out"] / "run"
    a, b = read_trajectory(untuned / "trajectory.csv"), read_trajectory(out / "trajectory.csv")
    assert list(a[0]) == list(b[0])
    intended = record_run(survey / "images", tuned["root"] / "intended", _config(tuned["summary"]["after"]),
                          cache_dir=tuned["root"] / "cache")
    c = read_trajectory(intended.out_dir / "trajectory.csv")
    # the same mapper, config and frames (two processes, one through the tuning's match cache): equal to the LM
    # tolerance of the correction (1e-8; measured 1.2e-8 px), where leaving the tuned observation scale out of
    # tuned.toml moved frames by 6e-2 px
    np.testing.assert_allclose(b[1], c[1], rtol=0, atol=1e-6)
    moved = np.hypot(*(np.asarray(b[1])[:, 2:] - np.asarray(a[1])[:, 2:]).T)  # px: where each frame's origin lies
    assert moved.max() > 0.05, moved
    err = [evaluate_run(d, survey / "groundtruth.csv")["centre_error"]["mean"] for d in (untuned, out)]
    assert err[1] < err[0], err


def test_gradient_of_the_cli_objective_matches_finite_differences(tuned):
    # the same run and objective, LM to 1e-12 so the central differences of the host solve resolve 1e-6
    obj = _objective(tuned, "run", tuned["surveys"][0], rtol=1e-12, atol=1e-12, max_steps=200)
    assert len(obj.fc.fixed) >= 1 and len(obj.fc.pairs) > FRAMES - 1  # loops: a correction with something to do
    p = NoiseParams.from_config(gapmap.load_config(overrides=START))
    p = dataclasses.replace(p, log_obs_scale=jnp.array([0.1, -0.2, 0.0, 0.3]))  # away from a symmetric point
    value, g = obj.value_and_grad(p)
    assert float(value) == pytest.approx(obj(p), rel=1e-10)

    def fd(field, k=None, h=3e-3):
        a = getattr(p, field)
        e = jnp.full_like(a, h) if k is None else jnp.zeros_like(a).at[k].set(h)
        return (obj(dataclasses.replace(p, **{field: a + e})) - obj(dataclasses.replace(p, **{field: a - e}))) / (2 * h)

    checks = [(float(g.log_pixel_noise), fd("log_pixel_noise")), (float(g.log_robust_scale), fd("log_robust_scale")),
              (float(g.log_obs_scale[0]), fd("log_obs_scale", 0)), (float(g.log_obs_scale[2]), fd("log_obs_scale", 2))]
    for ad, num in checks:
        assert abs(num) > 1e-3, checks  # every checked direction moves this final map
        assert ad == pytest.approx(num, rel=2e-3, abs=1e-6), checks
    assert float(jnp.abs(g.log_virtual_std).max()) == 0.0  # the final correction does not read it


def test_cli_refuses_validation_selection_without_validation_inputs_and_a_negative_prior(tuned):
    images = tuned["surveys"][0] / "images"
    flat = "add --set correction.cost=weighted"
    paper = ["--set", "correction.cost=paper"]  # the final target needs the weighted cost (the default)
    for extra in (["--select", "validation"], ["--prior", "-1"], ["--target", "final", *paper],
                  ["--set", "tune.target=final", *paper]):
        r = _gapmap("tune", images, "--out", tuned["root"] / "refused", "--quiet", *extra, timeout=120)
        assert r.returncode == 2, (extra, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gapmap:"), (extra, r.stderr)
        assert (flat in lines[0]) == ("final" in extra[1]), (extra, r.stderr)  # the final target under the paper cost
        assert not (tuned["root"] / "refused").exists()  # refused before anything was written
