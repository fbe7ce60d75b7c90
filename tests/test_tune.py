"""Noise tuning: the replay reproduces the online run, its gradients match finite differences, tuning lowers
the objective, and the CLI works end to end. One small simulated survey (24 frames, 320x240), mapped once, for
all; the correction-free replay log and its compiled loss are shared too."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

import gapmap
from gapmap._cli import main as cli
from gapmap._cache import MatchCache
from gapmap._mapper import OnlineMapper
from gapmap.io import open_frames
from gapmap.simulate import simulate_survey
from gapmap.tuning import (NoiseParams, align_truth, build_log, evaluate_many, make_objective, nll_loss,
                           parse_tunable, replay, replay_fn, trajectory_loss, tune)


# The tiny preset's first jump is at frame 22, inside a row the first row covers: the loop that closes it gives a
# correction before the end; two frames after it are enough.
N_FRAMES = 24


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """A mapped survey with an intermediate correction: events, per-frame online estimates, truth. The paper's
    correction trigger (``correction.skip_isolated = false``): with the default since 64c30d8 (true) this survey
    has only its final correction (measured), and the replay of a mid-run correction would go untested."""
    cfg = gapmap.load_config(overrides={"correction": {"skip_isolated": False}})
    d = tmp_path_factory.mktemp("tune") / "survey"
    simulate_survey(d, "tiny", seed=1, n_frames=N_FRAMES, image_size=(320, 240))
    cache = d.parent / "cache"  # the CLI test maps the same frames again: features and pairs come from here
    m = OnlineMapper(cfg, cache=MatchCache(cache))
    online, after_correction = [], []
    for fr in open_frames(str(d / "images")):
        n_corr = sum(e.type == "correction" for e in m.events)
        m.add_frame(fr.image, fr.name)
        online.append(m.trajectory()[-1])  # what the online map shows for the newest frame
        if sum(e.type == "correction" for e in m.events) > n_corr:  # the filter right after a mid-run correction
            after_correction.append((m.estimator.means(), m.covariance()))
    before_final = m.trajectory()
    m.finish()
    after_correction.append((m.estimator.means(), m.covariance()))
    truth = pd.read_csv(d / "groundtruth.csv")[["s", "theta", "tx", "ty"]].to_numpy()
    return dict(dir=d, cache=cache, cfg=cfg, events=m.events, size=m.image_size, online=np.array(online),
                before_final=before_final, final=m.trajectory(), truth=truth, after_correction=after_correction,
                marginals=m.marginals())


@pytest.fixture(scope="module")
def no_corrections(survey):
    """The replay log without the corrections (their forward path is checked by the replay test; compiling the
    LM's implicit adjoint as well takes minutes on the shared test machine): the scans and the square-root
    updates, which every gradient goes through."""
    events = [e for e in survey["events"] if e.type != "correction"]
    return build_log(events, *survey["size"], survey["cfg"])


def test_replay_reproduces_online_run(survey):
    """Means AND covariances, after every correction (mid-run ones and the final one, whose fixed frames 6 and 8
    start components apart from frame 0's: held at their filter marginal), and the online estimates."""
    kinds = [(e.type, e.final) for e in survey["events"] if e.type == "correction"]
    assert ("correction", True) in kinds and ("correction", False) in kinds  # the jump's loop closed online
    final_fixed = [e.fixed for e in survey["events"] if e.type == "correction"][-1]
    assert len(final_fixed) > 1  # an unconnected survey: held frames in the final correction
    log = build_log(survey["events"], *survey["size"], survey["cfg"])
    p0 = NoiseParams.from_config(survey["cfg"])
    r = replay(p0, log)
    n = len(survey["final"])
    scale = np.array([1e-7, 1e-7, 1e-4, 1e-4])  # s, theta; tx, ty px: two LM solvers agree to ~rtol * |t|
    assert np.all(np.abs(np.asarray(r.mean)[:n] - survey["final"]) <= scale)
    assert np.all(np.abs(np.asarray(r.online) - survey["online"]) <= scale)
    assert len(r.corrected) == len(kinds) == len(survey["after_correction"])
    for st, (mean, cov) in zip(r.corrected, survey["after_correction"]):
        k = len(mean)
        assert np.all(np.abs(np.asarray(st.mean)[:k] - mean) <= scale)
        S = np.asarray(st.sqrt_cov)[: 4 * k]
        P = S @ S.T
        P = P[:, : 4 * k]
        np.testing.assert_allclose(P, cov, rtol=1e-6, atol=1e-9 * np.abs(cov).max())
    for f in final_fixed[1:]:  # a held frame keeps its filter marginal, not zero (the replay's old drift)
        blk = survey["after_correction"][-1][1][4 * f : 4 * f + 4, 4 * f : 4 * f + 4]
        assert np.all(np.diag(blk) > 0)
    S = np.asarray(r.state.sqrt_cov)[: 4 * n]
    marg = np.einsum("fan,fbn->fab", S.reshape(n, 4, -1), S.reshape(n, 4, -1))
    sign = np.where(np.asarray(r.mean)[:n, 0] < 0, -1.0, 1.0)  # marginals() gives the canonical s > 0 form
    marg[:, 0, 1:] *= sign[:, None]
    marg[:, 1:, 0] *= sign[:, None]
    np.testing.assert_allclose(marg, survey["marginals"], rtol=1e-6, atol=1e-9 * np.abs(survey["marginals"]).max())
    assert np.isfinite(float(r.nll)) and int(r.nll_dims) > 0
    # Another noise model gives another online trajectory (the replay is not a lookup of the log).
    p1 = eqx_replace(p0, log_virtual_std=p0.log_virtual_std - 1.0)
    r1 = replay(p1, log)
    assert np.max(np.abs(np.asarray(r1.online) - survey["online"])) > 1e-3


def test_replay_reads_legacy_dict_events(survey, no_corrections):
    """A log of dicts (before typed events) replays the same; an update with correspondences but no noise is
    refused instead of guessed (the old fallback read "sigma_orig_px" and defaulted to 1.0)."""
    from gapmap._events import to_dict
    from gapmap.tuning._replay import _legacy_cov

    def legacy(e):  # the dict format the mapper wrote before typed events (ARCHITECTURE.md)
        d = to_dict(e)
        if d["type"] == "recentre":
            d["from"] = d.pop("source")
        return d

    events = [legacy(e) for e in survey["events"] if e.type != "correction"]
    log = build_log(events, *survey["size"], survey["cfg"])
    a, b = jax.tree.leaves(log), jax.tree.leaves(no_corrections)
    assert len(a) == len(b) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))
    upd = next(e for e in events if e["type"] == "update" and not e["virtual"][0])
    bare = {k: v for k, v in upd.items() if k not in ("cov", "pixel_std")}
    with pytest.raises(gapmap.InputError, match="pixel_std"):
        _legacy_cov(bare)
    again = _legacy_cov({**bare, "pixel_std": upd["pixel_std"]})
    np.testing.assert_allclose(again["cov"], upd["cov"], rtol=1e-9)


def eqx_replace(p, **kw):
    import dataclasses

    return dataclasses.replace(p, **kw)


def test_gradients_match_finite_differences(survey, no_corrections):
    log = no_corrections
    truth = align_truth(survey["truth"])

    def loss(p):  # the likelihood and the online trajectory error
        r = replay_fn(p, log)
        return nll_loss(r) + 1e-4 * trajectory_loss(r, log, truth, "online")

    p0 = NoiseParams.from_config(survey["cfg"])
    p0 = eqx_replace(p0, log_obs_scale=jnp.array([0.1, -0.2, 0.3, 0.0]))  # away from any symmetric point
    # One compiled program gives the gradient and, at the shifted points, the values for the differences.
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    f = lambda p: float(value_and_grad(p)[0])  # noqa: E731
    v0, g = value_and_grad(p0)
    assert np.isfinite(float(v0))
    # h = 1e-3 (log units): the diffuse generic prior (std 1e4 px) costs the filter about 6 digits, so smaller
    # steps are round-off bound; central differences at 1e-3 are accurate to about 1e-6 times the 3rd derivative.
    h = 1e-3
    checks = [("log_pixel_noise", None), ("log_virtual_std", 1), ("log_virtual_std", 2), ("log_obs_scale", 1)]
    for name, idx in checks:
        base = getattr(p0, name)
        e = jnp.ones_like(base) if idx is None else jnp.zeros_like(base).at[idx].set(1.0)
        fd = (f(eqx_replace(p0, **{name: base + h * e})) - f(eqx_replace(p0, **{name: base - h * e}))) / (2 * h)
        ad = float(getattr(g, name) if idx is None else getattr(g, name)[idx])
        assert abs(fd) > 1e-4, (name, idx, fd)  # the direction matters, so the check can fail
        assert ad == pytest.approx(fd, rel=3e-3, abs=1e-4), (name, idx)


def test_tuning_lowers_objective_and_vmap(survey, no_corrections):
    log = no_corrections
    f = make_objective(log, "truth", truth=survey["truth"])
    p0 = NoiseParams.from_config(survey["cfg"])
    # A generic translation prior of 1e3 px instead of 1e4: the diffuse prior costs the filter digits, and the
    # batched replay must reproduce the single ones to 1e-9 (at 1e4 px round-off alone reaches ~1e-8 here).
    p0 = eqx_replace(p0, log_generic_std=p0.log_generic_std - jnp.log(jnp.array([1.0, 1.0, 10.0, 10.0])))
    res = tune(f, p0, parse_tunable("pixel_noise,virtual_std"), steps=8, learning_rate=0.25, max_log_change=3.0)
    assert res.best_loss < 0.97 * res.initial_loss and res.best_step > 0  # the error of jumps stays: no noise fixes it
    assert res.history[0] == pytest.approx(res.initial_loss)
    moved = np.abs(np.asarray(res.params.log_virtual_std) - np.asarray(p0.log_virtual_std))
    assert np.all(moved <= 3.0 + 1e-12) and moved.max() > 0.1
    assert np.array_equal(np.asarray(res.params.log_generic_std), np.asarray(p0.log_generic_std))  # not tuned
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), p0, res.params)
    both = np.asarray(evaluate_many(f, batch))
    assert both == pytest.approx([res.initial_loss, res.best_loss], rel=1e-9)
    with pytest.raises(gapmap.ConfigError):
        parse_tunable("pixel_noise,bogus")
    with pytest.raises(gapmap.InputError):
        make_objective(log, "truth", truth=None)


def test_tune_cli(survey, tmp_path, capsys):
    d = survey["dir"]
    out = tmp_path / "tuned"
    # Frames 10-21 (the end of a track, a turn, loops to the frames before last; no blurred or textureless frame,
    # no jump): the likelihood objective has no correction to differentiate through (its implicit adjoint
    # compiles for a minute); the fixture's match cache spares the front-end.
    # The same frames twice, the second held out: the validation run is the training run again (through the
    # match cache), so its losses before/after must equal the training ones: the plumbing can fail this.
    rc = cli(["tune", str(d / "images"), str(d / "images"), "--holdout", "1", "--out", str(out), "--objective", "nll",
              "--steps", "3", "--quiet", "--start", "10", "--end", "22", "--cache-dir", str(survey["cache"])])
    assert rc == 0
    summary = json.loads((out / "tune.json").read_text())
    assert summary["objective"] == "nll" and len(summary["history"]) == 4 and summary["stopped"] == "steps"
    assert len(summary["inputs"]) == 1 and len(summary["validate"]) == 1
    tr, va = summary["training"], summary["validation"]
    assert tr["before"] == pytest.approx(summary["initial_loss"], rel=1e-9)
    assert tr["after"] == pytest.approx(summary["best_loss"], rel=1e-9)
    assert va["before"] == pytest.approx(tr["before"], rel=1e-9) and va["after"] == pytest.approx(tr["after"], rel=1e-9)
    tuned = gapmap.load_config(out / "tuned.toml")  # a valid config file for gapmap run --config
    # The reported best loss is the objective at the values written (re-evaluated from the run's own log), and
    # it is below the start: both can fail (a best-of-history that is never re-read could not).
    from gapmap._checkpoint import read_events

    events = read_events(out / "run" / "events.npz")
    log = build_log(events, *survey["size"], survey["cfg"], final_correction=False)
    f = make_objective(log, "nll")
    # (rel 1e-8: the values written are natural units, read back through a log, 1 ulp from the tuned log values,
    # and this objective moves by up to 7.5e-9 across such an ulp: measured, f(L - 1 ulp) = the reported loss)
    assert float(f(NoiseParams.from_config(tuned))) == pytest.approx(summary["best_loss"], rel=1e-8)
    assert float(f(NoiseParams.from_config(survey["cfg"]))) == pytest.approx(summary["initial_loss"], rel=1e-9)
    assert summary["best_loss"] < summary["initial_loss"] - 1e-6
    assert tuned["filter"]["virtual_std"] == pytest.approx(summary["after"]["virtual_std"])
    assert (out / "tune_history.png").is_file()
    capsys.readouterr()
    assert cli(["tune", str(tmp_path / "missing"), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gapmap:")
    assert cli(["tune", str(d / "images"), "--out", str(out), "--params", "nope"]) == 2


def test_tune_help_states_when_the_final_map_moves(capsys):
    with pytest.raises(SystemExit) as exc:
        cli(["tune", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "correction.cost = weighted" in text and "does not depend on the noise values" in text
    assert "--validate" in text and "--holdout" in text
