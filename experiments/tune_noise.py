"""Tuning that moves the final map (issue 15): tune on training surveys, score the FINAL map on held-out ones;
exact gradients through the final correction (the implicit function theorem at the host solver's optimum).

1. Map every survey (sim:tiny, ``--train`` and ``--test`` seeds) once with the weighted robust correction
   (``correction.cost = "weighted"``); inject ``--wrong`` wrong loop links into each event log
   (`gapmap.tuning._inject.inject_wrong_links`: ``z`` moved by ``--offset``, the link keeps its claimed noise).
   The decisions stay as recorded. The final map under a noise model is the mapper's final correction of that log
   re-solved (`gapmap.tuning.FinalCorrection`: the host solver, the weighted robust cost with each link's noise
   ``(sigma / sigma0)^2 D C D`` and the robust scale), started from the recorded final trajectory, held frames
   where the mapper left them.
2. From each start (``--starts``): ``default`` (the shipped values), ``misset`` (pixel noise 10x too small,
   robust scale 10x too large: for the final correction the same as ``default``, experiments/README.md),
   ``loose`` (robust scale 10x too large only), ``tight`` (pixel noise 10x too small only), tune ``--params`` by
   Adam (`gapmap.tuning.tune`) on the FINAL trajectory error averaged over the training surveys, with exact
   gradients: the implicit function theorem at the host optimum (`FinalCorrection.value_and_grad`, one small
   plain-JAX program per survey; differentiating optimistix's LM instead compiled for over 30 min per survey).
3. Which step to keep (the rule of `gapmap tune`, `tune(validate=...)`): ``--select validation`` keeps the step
   whose parameters give the lowest final-map objective on the VALIDATION surveys (``--validate``, never trained
   on, never reported as held-out), the start (step 0) included; ``training`` the lowest training objective (the
   old rule). Adam's path does not depend on the rule, so one run per start gives both (``--select both``).
   ``--priors W,...``: a Gaussian prior on the log-parameters around the start (``tune(prior=W)``), one run each.
4. Report the final-map centre error (px, mean over frames, ``gapmap.evaluation.centre_error``) on training,
   validation and held-out surveys before and after, and for reference the paper's unweighted cost on the same
   final links.
The real video (the likelihood objective) is experiments/tune_noise_sparus.py.

Writes ``tune_noise.csv`` / ``.md`` / ``.json`` and ``tune_noise.png`` (training histories) into ``--out``
(default experiments/results/tune_noise); surveys, runs and the match cache go to ``--work`` (git-ignored).

    .venv/bin/python experiments/tune_noise.py [--frames 24] [--train tiny:1,tiny:2] [--validate tiny:5,tiny:6]
        [--test tiny:3,tiny:4] [--select both] [--priors 0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import gapmap
from gapmap.estimator import correct_trajectory
from gapmap.evaluation import centre_error
from gapmap.simulate import simulate_survey
from gapmap.tuning import FinalCorrection, NoiseParams, corner_sq_errors, align_truth, parse_tunable, tune
from gapmap.tuning._inject import inject_wrong_links
from gapmap.tuning._session import load_truth, record_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, WORK, machine_note, write_table  # noqa: E402

LN10 = float(np.log(10.0))


def _survey(out: Path, spec: str, frames: int, size) -> Path:
    preset, _, seed = spec.rpartition(":")
    preset = preset or "tiny"
    d = out / "surveys" / f"{preset}_{seed}_{frames}_{size[0]}x{size[1]}"
    if not (d / "meta.json").is_file():
        simulate_survey(d, preset, seed=int(seed), n_frames=frames, image_size=size, force=True)
    return d


def _start(p0: NoiseParams, name: str) -> NoiseParams:
    import dataclasses

    if name == "default":
        return p0
    if name == "misset":
        return dataclasses.replace(p0, log_pixel_noise=p0.log_pixel_noise - LN10,
                                   log_robust_scale=p0.log_robust_scale + LN10)
    if name == "loose":
        return dataclasses.replace(p0, log_robust_scale=p0.log_robust_scale + LN10)
    if name == "tight":
        return dataclasses.replace(p0, log_pixel_noise=p0.log_pixel_noise - LN10)
    raise SystemExit(f"unknown start {name!r}")


class Survey:
    """One recorded survey with injected wrong links: its final correction as a function of the noise model
    (`FinalCorrection`), the truth, the final-map errors."""

    def __init__(self, spec, d, run, truth, cfg, wrong, offset, seed):
        from gapmap.io import read_trajectory

        self.spec, self.d, self.run, self.truth = spec, d, run, truth
        self.events, self.wrong = inject_wrong_links(run.events, wrong, seed=seed, offset=offset)
        self.corr = corr = [e for e in self.events if e.type == "correction" and e.final][-1]
        _, self.init, _ = read_trajectory(run.out_dir / "trajectory.csv")  # held frames: where the mapper left them
        d0 = np.asarray(cfg["tune"]["observation_scale"], np.float64)
        c = cfg["correction"]
        self.size = run.image_size
        self.fc = FinalCorrection(self.init, corr.pairs, corr.z, np.asarray(corr.pair_cov) / (d0[:, None] * d0[None, :]),
                                  *self.size, fixed=tuple(corr.fixed), robust_loss=c["robust_loss"],
                                  pixel_noise0=float(cfg["matching"]["pixel_noise_std_proc_px"]),
                                  max_steps=int(c["max_steps"]), rtol=float(c["rtol"]), atol=float(c["atol"]))
        t = align_truth(truth)
        w, h = self.size
        self.objective = lambda x: jnp.mean(corner_sq_errors(x, t, w, h)[1:])  # final-map mean sq. corner error

    def value_and_grad(self, p: NoiseParams):
        return self.fc.value_and_grad(self.objective, p)

    def centre(self, p: NoiseParams) -> float:
        key = tuple(np.concatenate([np.ravel(np.asarray(a)) for a in jax.tree.leaves(p)]).tolist())
        cache = self.__dict__.setdefault("_centre", {})  # a host solve each: the start's is asked for again and again
        if key not in cache:
            cache[key] = float(centre_error(self.fc.params(p), self.truth, *self.size)["mean"])
        return cache[key]

    def paper_centre(self) -> float:
        """The paper's unweighted cost on the same final links (held frames where the mapper left them)."""
        if getattr(self, "_paper", None) is None:
            res = correct_trajectory(self.init, self.corr.pairs, self.corr.z, *self.size, fixed=self.corr.fixed,
                                     covariance=False)
            self._paper = float(centre_error(res.params, self.truth, *self.size)["mean"])
        return self._paper


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    ap.add_argument("--train", default="tiny:1,tiny:2", help="PRESET:SEED,... (a bare SEED means tiny)")
    ap.add_argument("--test", default="tiny:3,tiny:4", help="held-out surveys: only reported")
    ap.add_argument("--validate", default="tiny:5,tiny:6", help="validation surveys: the step is chosen on them")
    ap.add_argument("--select", default="both", choices=("both", "validation", "training"))
    ap.add_argument("--priors", default="0", help="prior weights (tune(prior=)), one Adam run each")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--wrong", type=int, default=2, help="wrong loop links injected per survey")
    ap.add_argument("--offset", default="0,0.03,15,-12", help="what a wrong link adds to z: s,theta,tx,ty")
    ap.add_argument("--params", default="pixel_noise,robust_scale")
    ap.add_argument("--name", default="tune_noise", help="output file names")
    ap.add_argument("--starts", default="misset,loose,tight,default")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--lr", type=float, default=0.2)
    args = ap.parse_args()
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    size = tuple(int(v) for v in args.size.split("x"))
    offset = [float(v) for v in args.offset.split(",")]
    cfg = gapmap.load_config(overrides={"correction": {"cost": "weighted"}})
    cache = work / "cache"
    trainable = parse_tunable(args.params)
    p0 = NoiseParams.from_config(cfg)
    t0 = time.perf_counter()

    def recorded(spec, k):
        d = _survey(work, spec, args.frames, size)
        run = record_run(d / "images", work / "runs" / f"weighted_{d.name}", cfg, cache_dir=cache)
        truth = load_truth(d / "groundtruth.csv", run.names)
        s = Survey(spec, d, run, truth, cfg, args.wrong, offset, seed=100 + k)
        print(f"[{time.perf_counter() - t0:5.0f} s] {spec}: {len(run.names)} frames, "
              f"{run.report['successfully_matched_pairs']} pairs, {run.report['corrections']} corrections, "
              f"wrong links {s.wrong}", flush=True)
        return s

    train = [recorded(s, k) for k, s in enumerate(args.train.split(","))]
    test = [recorded(s, 10 + k) for k, s in enumerate(args.test.split(","))]
    valid = [recorded(s, 20 + k) for k, s in enumerate(args.validate.split(","))] if args.validate else []
    if args.select != "training" and not valid:
        raise SystemExit("--select validation/both needs --validate surveys")
    names = {s.spec for s in train} | {s.spec for s in test}
    if any(s.spec in names for s in valid) or {s.spec for s in train} & {s.spec for s in test}:
        raise SystemExit("training, validation and held-out surveys must all differ")

    def value_and_grad(p):
        vs = [s.value_and_grad(p) for s in train]
        return sum(v for v, _ in vs) / len(vs), jax.tree.map(lambda *g: sum(g) / len(g), *[g for _, g in vs])

    def validate(p):  # the training objective (final-map mean sq. corner error) on the validation surveys
        return sum(float(s.objective(jnp.asarray(s.fc.params(p)))) for s in valid) / len(valid)

    rules = ["training", "validation"] if args.select == "both" else [args.select]
    rows, histories, values, runs = [], {}, {}, []
    for start in args.starts.split(","):
        ps = _start(p0, start)
        for prior in (float(w) for w in args.priors.split(",")):
            key = start if prior == 0 else f"{start} prior {prior:g}"
            res = tune(None, ps, trainable, steps=args.steps, learning_rate=args.lr, value_and_grad=value_and_grad,
                       validate=validate if valid else None, prior=prior,
                       callback=lambda k, v: print(f"  {key} step {k:3d}: final mean sq. corner error {v:.2f} px^2",
                                                   flush=True) if k % 5 == 0 else None)
            histories[key] = res.history
            score = [h + q for h, q in zip(res.history, res.prior_history)]
            steps = {"training": int(np.argmin(score)), "validation": res.best_step if valid else None}
            runs.append({"run": key, "start": start, "prior": prior, "history": res.history,
                         "validation_history": res.validation_history, "prior_history": res.prior_history,
                         "step_by_training": steps["training"], "step_by_validation": steps["validation"]})
            print(f"[{time.perf_counter() - t0:5.0f} s] {key}: training objective {res.initial_loss:.2f} -> "
                  f"{min(res.history):.2f} px^2; step kept by training {steps['training']}, by validation "
                  f"{steps['validation']} (validation {res.validation_history[0] if valid else float('nan'):.3f} -> "
                  f"{res.best_validation if valid else float('nan'):.3f})", flush=True)
            path = res.path  # the parameters of every step (Adam's path is the same for both rules)
            for rule in rules:
                k = steps[rule]
                pk = path[k]
                values[f"{key} / {rule}"] = {"before": ps.values(), "after": pk.values(), "step": k}
                for name in trainable:
                    print(f"    {rule} (step {k}) {name}: {ps.values()[name]} -> {pk.values()[name]}")
                for role, group in (("train", train), ("validate", valid), ("held-out", test)):
                    sel = []
                    for s in group:
                        b, a = s.centre(ps), s.centre(pk)
                        rows.append({"start": start, "prior": f"{prior:g}", "select": rule, "step": k,
                                     "sigma_x_scale_start": float(np.exp(ps.log_pixel_noise + ps.log_robust_scale)),
                                     "role": role, "survey": s.spec, "centre_before_px": b,
                                     "centre_after_px": a, "change_pct": 100.0 * (a - b) / b,
                                     "paper_cost_px": s.paper_centre(), **{f"{n}_after": pk.values()[n]
                                                                             for n in trainable}})
                        sel.append(rows[-1])
                        print(f"    {rule} {role} {s.spec}: final centre error {b:.3f} -> {a:.3f} px "
                              f"({rows[-1]['change_pct']:+.1f} %)", flush=True)
                    if sel:
                        b, a = np.mean([r["centre_before_px"] for r in sel]), np.mean([r["centre_after_px"] for r in sel])
                        rows.append({"start": start, "prior": f"{prior:g}", "select": rule, "step": k,
                                     "sigma_x_scale_start": sel[0]["sigma_x_scale_start"],
                                     "role": f"{role} mean", "survey": "", "centre_before_px": b,
                                     "centre_after_px": a, "change_pct": 100.0 * (a - b) / b,
                                     "paper_cost_px": np.mean([r["paper_cost_px"] for r in sel])})
                        print(f"    {rule} {role} mean: {b:.3f} -> {a:.3f} px ({rows[-1]['change_pct']:+.1f} %)",
                              flush=True)

    _plot(histories, out / f"{args.name}.png")
    (out / f"{args.name}.json").write_text(json.dumps(
        {"train": args.train, "validate": args.validate, "test": args.test, "runs": runs, "frames": args.frames, "size": args.size, "wrong": args.wrong,
         "offset": offset, "params": list(trainable), "rows": rows, "histories": histories, "values": values,
         "wall_s": time.perf_counter() - t0}, indent=1, default=float))
    note = ("Final-map centre error (px, mean over frames, first frames aligned) of the weighted robust final "
            "correction (the mapper's, re-solved under each noise model), before / after tuning on the training surveys (final-trajectory objective); "
            "paper_cost_px: the paper's unweighted cost on the same final links at the start values. "
            f"{args.wrong} wrong loop links per survey (z + {offset}). sigma_x_scale_start: pixel noise x robust scale "
            "at the start, the only combination of the two the weighted correction depends on (a common factor of "
            "every pair's covariance does not move its minimiser, experiments/README.md): misset (sigma / 10, scale "
            "x 10) has the defaults' product and gives the defaults' rows; loose (scale x 10) is the mis-set that "
            "moves the final map. ")
    if "misset" in histories and "default" in histories:  # the two starts the weighted correction cannot tell apart
        hm, hd = np.asarray(histories["misset"]), np.asarray(histories["default"])
        n = min(len(hm), len(hd))
        cm = np.array([r["centre_after_px"] for r in rows if r["start"] == "misset"])
        cd = np.array([r["centre_after_px"] for r in rows if r["start"] == "default"])
        note += (f"Measured: the misset and default training histories agree to "
                 f"{float(np.max(np.abs(hm[:n] - hd[:n]) / np.abs(hd[:n]))):.1e} relative over {n} values, their "
                 f"tuned centre errors to {float(np.max(np.abs(cm - cd))):.1e} px. ")
    write_table(rows, out, args.name, title=f"Tuning the noise model moves the final map ({args.frames} frames, "
                f"{args.size}); trained on {args.train}, tuned {args.params}", notes=note + machine_note())
    print((out / f"{args.name}.md").read_text())


def _plot(histories: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for name, h in histories.items():
        ax.plot(range(len(h)), h, marker=".", label=name)
    ax.set_xlabel("Adam step")
    ax.set_ylabel("training final-map mean sq. corner error (px^2)")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
