"""`gapmap tune --target final` under the weighted cost, as a user runs it (a subprocess): the final map's gradient
comes from the implicit function theorem at the host optimum (`FinalCorrection`, not reverse mode through
optimistix's LM inside the replay, which compiled for tens of minutes), the kept step is the one of the lowest
VALIDATION objective (the start included), and the numbers it reports are the objective at the values it wrote.
Then the gradient of what the CLI minimises, built from the run it recorded, against central differences of the
host solve. Two 12-frame surveys of 256x192 (the `tiny` preset, seeds 1 and 2)."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import gapmap
from gapmap.io import read_trajectory
from gapmap.simulate import simulate_survey
from gapmap.tuning import FinalMapObjective, NoiseParams, final_correction_of
from gapmap.tuning._session import load_truth

W, H, FRAMES = 256, 192, 12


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
                "truth", "--target", "final", "--set", "correction.cost=weighted", "--params",
                "pixel_noise,robust_scale,obs_scale", "--steps", "3", "--learning-rate", "0.3", "--quiet",
                "--cache-dir", root / "cache")
    assert r.returncode == 0, r.stderr[-2000:]
    return dict(root=root, surveys=surveys, out=out, stdout=r.stdout, summary=json.loads((out / "tune.json").read_text()))


def _objective(tuned, folder: str, survey, **correction):
    """What the CLI minimises for one of its recorded runs (its own event log and final trajectory)."""
    run = tuned["out"] / folder
    with open(run / "events.pkl", "rb") as fh:
        events = pickle.load(fh)
    names, traj, _ = read_trajectory(run / "trajectory.csv")
    cfg = gapmap.load_config(overrides={"correction": {"cost": "weighted", **correction}})
    return FinalMapObjective(final_correction_of(events, traj, W, H, cfg), load_truth(survey / "groundtruth.csv", names))


def test_cli_final_target_uses_the_implicit_gradient_and_keeps_the_best_validation_step(tuned):
    s = tuned["summary"]
    assert s["gradient"].startswith("implicit") and s["target"] == "final" and s["correction_cost"] == "weighted"
    assert s["selected_by"] == "validation" and s["stopped"] == "steps" and len(s["history"]) == 4
    vh = s["validation_history"]
    assert len(vh) == 4 and s["best_step"] == int(np.argmin(vh))  # the first minimum: step 0 wins a tie
    assert s["validation"]["before"] == pytest.approx(vh[0], rel=1e-9)
    assert s["validation"]["after"] == pytest.approx(vh[s["best_step"]], rel=1e-9)
    assert s["validation"]["after"] <= s["validation"]["before"]  # never worse than the start on validation
    assert s["training"]["before"] == pytest.approx(s["initial_loss"], rel=1e-9)
    assert s["training"]["after"] == pytest.approx(s["best_loss"], rel=1e-9)
    assert any(abs(a - b) > 0 for a, b in zip(s["history"], s["history"][1:]))  # the steps moved the final map
    assert f"kept step {s['best_step']} of 3, by validation" in tuned["stdout"]
    # The reported values are the objective at the values written (re-solved from the recorded runs here).
    tuned_cfg = gapmap.load_config(tuned["out"] / "tuned.toml", overrides={"correction": {"cost": "weighted"}})
    p0 = NoiseParams.from_config(gapmap.load_config(overrides={"correction": {"cost": "weighted"}}))
    p1 = NoiseParams.from_config(tuned_cfg)
    valid = _objective(tuned, "validate_0", tuned["surveys"][1])
    assert valid(p0) == pytest.approx(vh[0], rel=1e-9) and valid(p1) == pytest.approx(s["validation"]["after"], rel=1e-7)


def test_gradient_of_the_cli_objective_matches_finite_differences(tuned):
    # the same run and objective, LM to 1e-12 so the central differences of the host solve resolve 1e-6
    obj = _objective(tuned, "run", tuned["surveys"][0], rtol=1e-12, atol=1e-12, max_steps=200)
    assert len(obj.fc.fixed) >= 1 and len(obj.fc.pairs) > FRAMES - 1  # loops: a correction with something to do
    p = NoiseParams.from_config(gapmap.load_config())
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
    for extra in (["--select", "validation"], ["--prior", "-1"]):
        r = _gapmap("tune", images, "--out", tuned["root"] / "refused", "--quiet", *extra, timeout=120)
        assert r.returncode == 2, (extra, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gapmap:"), (extra, r.stderr)
        assert not (tuned["root"] / "refused").exists()  # refused before anything was written
