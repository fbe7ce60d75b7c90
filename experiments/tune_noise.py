"""Tuning that moves the final map (issue 15): tune on training surveys, score the FINAL map on held-out ones;
the likelihood objective on the real AUV video, scored by the STE on AGA correspondences.

1. Map every survey (sim:tiny, ``--train`` and ``--test`` seeds) once with the weighted robust correction
   (``correction.cost = "weighted"``); inject ``--wrong`` wrong loop links into each event log
   (`gapmap.tuning._inject.inject_wrong_links`: ``z`` moved by ``--offset``, the link keeps its claimed noise).
   The decisions stay as recorded. The final map under a noise model is the final correction of that log
   (`estimator.corrected_params`, the weighted robust cost with each link's noise ``(sigma / sigma0)^2 D C D`` and
   the robust scale), started from the recorded final trajectory, held frames where the mapper left them: the
   mapper's own final correction at the recorded values. (The whole replay with gradients through its three
   corrections compiled for over 30 min on the loaded 2-core machine; this is the part of it that moves the final
   map: virtual and generic stds act only through the held frames' filter means, kept as recorded.)
2. From each start (``--starts``): ``default`` (the shipped values), ``misset`` (pixel noise 10x too small,
   robust scale 10x too large), ``loose`` (robust scale 10x too large only), ``tight`` (pixel noise 10x too small
   only), tune ``--params`` by the FINAL trajectory error summed over the training surveys (gradients through the
   correction's implicit adjoint).
3. Report the final-map centre error (px, mean over frames, ``gapmap.evaluation.centre_error``) on training and
   held-out surveys before and after, and for reference the paper's unweighted cost on the same final links.
4. Real video (``--video``, ``--video-frames``): tune by the innovation NLL (no truth; the replay's filter without
   its corrections, for the compile time); map again with the tuned values and score both maps by the symmetric
   transfer error on all-pairs (AGA) correspondences.

Writes ``tune_noise.csv`` / ``.md`` / ``.json`` and ``tune_noise.png`` (training histories) into ``--out``
(default experiments/results/tune_noise); surveys, runs and the match cache go to ``--work`` (git-ignored).

    .venv/bin/python experiments/tune_noise.py [--frames 24] [--train tiny:1,tiny:2] [--test tiny:3,tiny:4]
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
from gapmap._config import merge
from gapmap.estimator import correct_trajectory
from gapmap.evaluation import centre_error
from gapmap.simulate import simulate_survey
from gapmap.tuning import NoiseParams, build_log, make_objective, parse_tunable, sum_objectives, tune
from gapmap.tuning._inject import inject_wrong_links
from gapmap.tuning._session import load_truth, record_run, tuned_overrides

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, SPARUS as VIDEO, WORK, machine_note, write_table  # noqa: E402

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
    """One recorded survey with injected wrong links: its final correction as a differentiable function of the
    noise model, the truth, and the final-map errors."""

    def __init__(self, spec, d, run, truth, cfg, wrong, offset, seed):
        from gapmap.estimator import corrected_params
        from gapmap.io import read_trajectory
        from gapmap.tuning import align_truth, corner_sq_errors

        self.spec, self.d, self.run, self.truth = spec, d, run, truth
        self.events, self.wrong = inject_wrong_links(run.events, wrong, seed=seed, offset=offset)
        self.corr = corr = [e for e in self.events if e.type == "correction" and e.final][-1]
        _, self.init, _ = read_trajectory(run.out_dir / "trajectory.csv")  # held frames: where the mapper left them
        d0 = np.asarray(cfg["tune"]["observation_scale"], np.float64)
        C0 = jnp.asarray(np.asarray(corr.pair_cov) / (d0[:, None] * d0[None, :]))
        sigma0 = float(cfg["matching"]["pixel_noise_std_proc_px"])
        c = cfg["correction"]
        self.size = run.image_size
        w, h = self.size
        t = align_truth(truth)

        def final(p: NoiseParams):
            dd = jnp.exp(p.log_obs_scale)
            pc = jnp.exp(2.0 * (p.log_pixel_noise - np.log(sigma0))) * C0 * dd[:, None] * dd[None, :]
            return corrected_params(self.init, corr.pairs, corr.z, w, h, fixed=tuple(corr.fixed), cost="weighted",
                                    pair_cov=pc, robust_loss=c["robust_loss"], robust_scale=jnp.exp(p.log_robust_scale),
                                    max_steps=int(c["max_steps"]), rtol=float(c["rtol"]), atol=float(c["atol"]))

        self.objective = lambda p: jnp.mean(corner_sq_errors(final(p), t, w, h)[1:])
        self.final = jax.jit(final)

    def centre(self, p: NoiseParams) -> float:
        return float(centre_error(np.asarray(self.final(p)), self.truth, *self.size)["mean"])

    def paper_centre(self, p: NoiseParams) -> float:
        """The paper's unweighted cost on the same final links (held frames where the mapper left them)."""
        res = correct_trajectory(self.init, self.corr.pairs, self.corr.z, *self.size, fixed=self.corr.fixed,
                                 covariance=False)
        return float(centre_error(res.params, self.truth, *self.size)["mean"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    ap.add_argument("--train", default="tiny:1,tiny:2", help="PRESET:SEED,... (a bare SEED means tiny)")
    ap.add_argument("--test", default="tiny:3,tiny:4")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--wrong", type=int, default=2, help="wrong loop links injected per survey")
    ap.add_argument("--offset", default="0,0.03,15,-12", help="what a wrong link adds to z: s,theta,tx,ty")
    ap.add_argument("--params", default="pixel_noise,robust_scale,obs_scale")
    ap.add_argument("--video-params", default="pixel_noise,obs_scale,virtual_std")
    ap.add_argument("--starts", default="misset,loose,tight,default")
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--lr", type=float, default=0.2)
    ap.add_argument("--video", default=str(VIDEO))
    ap.add_argument("--video-frames", type=int, default=22)
    ap.add_argument("--video-steps", type=int, default=10)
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
    objective = sum_objectives([s.objective for s in train])

    rows, histories, values = [], {}, {}
    for start in args.starts.split(","):
        ps = _start(p0, start)
        res = tune(objective, ps, trainable, steps=args.steps, learning_rate=args.lr,
                   callback=lambda k, v: print(f"  {start} step {k:3d}: final mean sq. corner error {v:.2f} px^2",
                                               flush=True) if k % 5 == 0 else None)
        histories[start] = res.history
        values[start] = {"before": ps.values(), "after": res.params.values()}
        print(f"[{time.perf_counter() - t0:5.0f} s] {start}: training objective {res.initial_loss:.2f} -> "
              f"{res.best_loss:.2f} px^2 (best step {res.best_step})", flush=True)
        for name in trainable:
            print(f"    {name}: {ps.values()[name]} -> {res.params.values()[name]}")
        for role, group in (("train", train), ("held-out", test)):
            for s in group:
                b, a = s.centre(ps), s.centre(res.params)
                rows.append({"start": start, "role": role, "survey": s.spec, "centre_before_px": b,
                             "centre_after_px": a, "change_pct": 100.0 * (a - b) / b,
                             "paper_cost_px": s.paper_centre(ps)})
                print(f"    {role} {s.spec}: final centre error {b:.3f} -> {a:.3f} px ({rows[-1]['change_pct']:+.1f} %)"
                      f"; paper cost {rows[-1]['paper_cost_px']:.3f} px", flush=True)
        for role in ("train", "held-out"):
            sel = [r for r in rows if r["start"] == start and r["role"] == role]
            b, a = np.mean([r["centre_before_px"] for r in sel]), np.mean([r["centre_after_px"] for r in sel])
            rows.append({"start": start, "role": f"{role} mean", "survey": "", "centre_before_px": b,
                         "centre_after_px": a, "change_pct": 100.0 * (a - b) / b,
                         "paper_cost_px": np.mean([r["paper_cost_px"] for r in sel])})

    video = _video(args, cfg, p0, parse_tunable(args.video_params), work, cache) if args.video and Path(args.video).is_file() else {}
    _plot(histories, out / "tune_noise.png")
    (out / "tune_noise.json").write_text(json.dumps(
        {"train": args.train, "test": args.test, "frames": args.frames, "size": args.size, "wrong": args.wrong,
         "offset": offset, "params": list(trainable), "rows": rows, "histories": histories, "values": values,
         "video": video, "wall_s": time.perf_counter() - t0}, indent=1, default=float))
    note = ("Final-map centre error (px, mean over frames, first frames aligned) of the weighted robust final "
            "correction (the mapper's, re-solved under each noise model), before / after tuning on the training surveys (final-trajectory objective); "
            "paper_cost_px: the paper's unweighted cost on the same final links at the start values. "
            f"{args.wrong} wrong loop links per survey (z + {offset}). ")
    if "ste_default" in video:
        note += (f"Sparus video ({video['frames']} frames): innovation NLL per component {video['nll_default']:.3f} -> "
                 f"{video['nll_tuned']:.3f}; STE on AGA correspondences {video['ste_default']:.3f} -> "
                 f"{video['ste_tuned']:.3f} px (default -> tuned map). ")
    write_table(rows, out, "tune_noise", title=f"Tuning the noise model moves the final map ({args.frames} frames, "
                f"{args.size}); trained on {args.train}, tuned {args.params}", notes=note + machine_note())
    print((out / "tune_noise.md").read_text())


def _video(args, cfg, p0, trainable, work, cache) -> dict:
    """Tune by the innovation likelihood on the real video; STE on AGA correspondences of the default / tuned maps."""
    from gapmap.evaluation import evaluate_against_aga
    from gapmap.baselines import run_baseline

    t = time.perf_counter()
    run = record_run(args.video, work / "runs" / "sparus_default", cfg, cache_dir=cache, end=args.video_frames)
    aga_dir = work / "runs" / "sparus_aga"
    if not (aga_dir / "correspondences.npz").is_file():
        run_baseline("aga", args.video, aga_dir, cfg, cache_dir=cache, end=args.video_frames, force=True)
    log = build_log([e for e in run.events if e.type != "correction"], *run.image_size, cfg)
    try:
        r = tune(make_objective(log, "nll"), p0, trainable, steps=args.video_steps, learning_rate=args.lr)
    except gapmap.GapmapError as e:
        print(f"sparus video: {e}")
        return {"error": str(e)}
    tuned_cfg = merge(cfg, tuned_overrides(r), where="tuned")
    tuned = record_run(args.video, work / "runs" / "sparus_tuned", tuned_cfg, cache_dir=cache, end=args.video_frames)
    s0 = evaluate_against_aga(run.out_dir, aga_dir)["aga_transfer_error"]["mean"]
    s1 = evaluate_against_aga(tuned.out_dir, aga_dir)["aga_transfer_error"]["mean"]
    video = {"frames": len(run.names), "nll_default": r.initial_loss, "nll_tuned": r.best_loss,
             "ste_default": float(s0), "ste_tuned": float(s1),
             "tuned": {n: r.params.values()[n] for n in trainable}, "history": r.history,
             "report": {k: run.report.get(k) for k in ("successfully_matched_pairs", "unsuccessful_attempts",
                                                       "virtual_links_added", "corrections")},
             "wall_s": time.perf_counter() - t}
    print(f"sparus video ({len(run.names)} frames): NLL {r.initial_loss:.3f} -> {r.best_loss:.3f}; STE on AGA "
          f"correspondences {s0:.3f} -> {s1:.3f} px; tuned {video['tuned']}", flush=True)
    return video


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
