"""`gapmap tune --target final` checked as a user runs it, on cuts of the simulated 10,000-frame `dive`.

1. The gradient against central finite differences. ``gapmap tune`` maps a training cut from a mis-set noise model
   (``misset.toml``: the weighted cost, pixel noise 0.1 px, 10x too small) and records its run; the objective it
   minimises is rebuilt from that recorded run through the functions the command calls (`load_config`,
   `final_correction_of`, `FinalMapObjective`: the same code path), its value and gradient norm at the start are
   checked against what ``tune.json`` reports, and each tuned log-parameter's derivative is compared with central
   differences of the objective (a host solve per evaluation) at steps ``h`` in log space (``1e-2 .. 1e-5``;
   ``1e-4`` judged: truncation ``~h^2``, rounding of the polished solve ``~1e-13 / h``).
2. The held-out map. A SECOND cut is mapped by ``gapmap run`` with ``misset.toml`` and with the ``tuned.toml`` that
   ``gapmap tune`` wrote, by the command it printed (``INPUT`` / ``OUT_DIR`` filled in; ``--cache-dir`` and
   ``--no-pictures`` added: neither changes the trajectory), and each is scored by ``gapmap eval``: the mean
   image-centre error, px.

A cut is a folder of links to a range of the dive's frames with the matching rows of its ``groundtruth.csv`` (what
a user with one long survey would make). The dive is simulated first when ``--dive`` has none (~15 min).

    .venv/bin/python experiments/tune_final_check.py --dive /tmp/dive-10000 [--train 0:300] [--heldout 2000:2300]
        [--steps 10] [--learning-rate 0.3] [--params pixel_noise] [--work DIR]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # this checkout's gapmap, as the CLI below runs it

import gapmap  # noqa: E402,F401  (float64 before jax)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
STEPS = (1e-2, 1e-3, 1e-4, 1e-5)
JUDGED = 1e-4
MISSET = '[correction]\ncost = "weighted"\n\n[matching]\npixel_noise_std_proc_px = 0.1\n'
# tuned name -> (NoiseParams field, component or None)
DIRECTIONS = {"pixel_noise": [("log_pixel_noise", None)], "robust_scale": [("log_robust_scale", None)],
              "obs_scale": [("log_obs_scale", k) for k in range(4)]}


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def gapmap_cli(*argv) -> subprocess.CompletedProcess:
    """``gapmap ARGV`` as a user types it (this checkout's package), stdout/stderr captured, failing loudly."""
    env = {**os.environ, "PYTHONPATH": str(HERE.parent), "PYTHONWARNINGS": "ignore"}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "gapmap", *map(str, argv)], capture_output=True, text=True, env=env)
    say(f"gapmap {' '.join(map(str, argv[:2]))} ...: exit {r.returncode} in {time.perf_counter() - t0:.0f} s")
    if r.returncode != 0:
        raise SystemExit(f"gapmap {shlex.join(map(str, argv))} failed:\n{r.stderr[-3000:]}")
    return r


def make_cut(dive: Path, span: str, out: Path) -> Path:
    """``out/images`` (links to the dive's frames ``a..b-1``) and ``out/groundtruth.csv`` (their rows)."""
    a, b = (int(v) for v in span.split(":"))
    if (out / "groundtruth.csv").is_file():
        return out
    (out / "images").mkdir(parents=True, exist_ok=True)
    with open(dive / "groundtruth.csv", newline="") as f:
        rows = list(csv.reader(f))
    with open(out / "groundtruth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(rows[0])
        for k, row in enumerate(rows[1 + a: 1 + b]):
            link = out / "images" / row[1]
            if not link.exists():
                link.symlink_to((dive / "images" / row[1]).resolve())
            w.writerow([k, *row[1:]])
    return out


def fd_check(tune_dir: Path, cut: Path, misset: Path, tuned: list[str], steps=STEPS) -> dict:
    """The objective of ``gapmap tune`` rebuilt from its recorded run; its gradient against central differences."""
    from gapmap import load_config
    from gapmap._checkpoint import EVENTS, read_events
    from gapmap.io import read_json, read_trajectory
    from gapmap.tuning import FinalCorrection, FinalMapObjective, NoiseParams, final_correction_of
    from gapmap.tuning._session import load_truth

    cfg = load_config(misset)
    run = tune_dir / "run"
    names, traj, _ = read_trajectory(run / "trajectory.csv")
    w, h = read_json(run / "report.json")["image_size"]
    fc = final_correction_of(read_events(run / EVENTS), traj, w, h, cfg)
    truth = load_truth(cut / "groundtruth.csv", list(names))
    obj = FinalMapObjective(fc, truth)
    p0 = NoiseParams.from_config(cfg)
    t0 = time.perf_counter()
    value, grad = obj.value_and_grad(p0)
    t_grad = time.perf_counter() - t0
    summary = json.loads((tune_dir / "tune.json").read_text())
    dirs = [d for name in tuned for d in DIRECTIONS.get(name, [])]
    ad = {f"{f}[{k}]" if k is not None else f: float(getattr(grad, f) if k is None else getattr(grad, f)[k])
          for f, k in dirs}
    out = {"frames": len(names), "pairs": len(fc.pairs), "held": list(fc.fixed), "newton_steps": fc.newton_taken,
           "value": float(value), "tune_json_value": summary["history"][0],
           "grad_norm": float(np.linalg.norm([float(getattr(grad, f) if k is None else getattr(grad, f)[k])
                                              for n in summary["tuned"] for f, k in DIRECTIONS.get(n, [])])),
           "tune_json_grad_norm": summary["grad_norms"][0],
           "gradient": ad, "fd": {}, "seconds_value_and_grad": t_grad}

    def at(field, k, step):
        a = getattr(p0, field)
        e = jnp.full_like(a, step) if k is None else jnp.zeros_like(a).at[k].set(step)
        return dataclasses.replace(p0, **{field: a + e})

    t0 = time.perf_counter()
    for f, k in dirs:
        key = f"{f}[{k}]" if k is not None else f
        out["fd"][key] = {}
        for step in steps:
            d = (obj(at(f, k, step)) - obj(at(f, k, -step))) / (2 * step)
            out["fd"][key][f"{step:g}"] = {"fd": d, "rel": abs(d - ad[key]) / abs(ad[key])}
            say(f"  {key} h={step:g}: implicit {ad[key]:.10g}, central {d:.10g}, rel {out['fd'][key][f'{step:g}']['rel']:.2e}")
    out["seconds_per_solve"] = (time.perf_counter() - t0) / max(1, 2 * len(dirs) * len(steps))
    judged = [out["fd"][key][f"{JUDGED:g}"] for key in ad]
    vec_fd = np.array([j["fd"] for j in judged])
    vec_ad = np.array(list(ad.values()))
    out["judged_h"] = JUDGED
    out["max_rel_error"] = max(j["rel"] for j in judged)
    out["vector_rel_error"] = float(np.linalg.norm(vec_fd - vec_ad) / np.linalg.norm(vec_ad))
    # what the gradient was without the Newton polish (the host LM's stopping point), same direction, h = JUDGED
    f0, k0 = dirs[0]
    raw = FinalCorrection(fc.init, fc.pairs, fc.z, fc.cov0, *fc.size, fixed=fc.fixed, robust_loss=fc.loss,
                          pixel_noise0=fc.sigma0, **fc.lm, newton_steps=0)
    robj = FinalMapObjective(raw, truth)
    g_raw = robj.value_and_grad(p0)[1]
    key = f"{f0}[{k0}]" if k0 is not None else f0
    g_raw = float(getattr(g_raw, f0) if k0 is None else getattr(g_raw, f0)[k0])
    d_raw = (robj(at(f0, k0, JUDGED)) - robj(at(f0, k0, -JUDGED))) / (2 * JUDGED)
    out["unpolished"] = {"direction": key, "implicit": g_raw, "central": d_raw, "rel": abs(d_raw - g_raw) / abs(g_raw)}
    return out


def heldout(cut: Path, work: Path, misset: Path, command: str) -> dict:
    """The held-out cut mapped with the mis-set config and with the printed command; ``gapmap eval`` of both."""
    rows = {}
    tuned_argv = [w for w in shlex.split(command)[2:]]
    for name, argv in (("misset", [str(cut / "images"), "--out", "OUT_DIR", "--config", str(misset)]),
                       ("tuned", tuned_argv)):
        out = work / f"heldout_{name}"
        argv = [str(cut / "images") if w == "INPUT" else str(out) if w == "OUT_DIR" else w for w in argv]
        if "--out" in argv:
            argv[argv.index("--out") + 1] = str(out)
        gapmap_cli("run", *argv, "--cache-dir", work / "cache_heldout", "--no-pictures", "--force", "--quiet")
        gapmap_cli("eval", out, "--truth", cut / "groundtruth.csv")
        m = json.loads((out / "metrics.json").read_text())
        rows[name] = {"centre_error_mean": m["centre_error"]["mean"], "centre_error_max": m["centre_error"]["max"],
                      "transfer_error_mean": m["transfer_error"]["mean"], "command": shlex.join(["gapmap", "run", *argv])}
        say(f"  held-out {name}: centre error {rows[name]['centre_error_mean']:.4g} px")
    rows["reduction"] = 1.0 - rows["tuned"]["centre_error_mean"] / rows["misset"]["centre_error_mean"]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dive", required=True, help="the simulated dive (gapmap simulate DIR --preset dive)")
    ap.add_argument("--work", default=str(HERE / "results" / "_work" / "tune_final_check"))
    ap.add_argument("--train", default="0:300", help="training cut, frames a:b of the dive")
    ap.add_argument("--heldout", default="2000:2300", help="held-out cut, frames a:b")
    ap.add_argument("--params", default="pixel_noise")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--learning-rate", type=float, default=0.3)
    ap.add_argument("--skip-fd", action="store_true")
    ap.add_argument("--fd-params", default=None,
                    help="directions to check (default: the tuned ones), e.g. pixel_noise,robust_scale,obs_scale")
    ap.add_argument("--fd-steps", default=",".join(f"{h:g}" for h in STEPS), help="central-difference steps h")
    ap.add_argument("--skip-heldout", action="store_true")
    ap.add_argument("--json", default=None, help="write the figures here too")
    ap.add_argument("--reuse-tune", action="store_true",
                    help="keep a finished gapmap tune of an earlier run of this script (its tune.json and run)")
    args = ap.parse_args()
    dive, work = Path(args.dive), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if not (dive / "groundtruth.csv").is_file():
        gapmap_cli("simulate", dive, "--preset", "dive")
    misset = work / "misset.toml"
    misset.write_text(MISSET)
    train = make_cut(dive, args.train, work / f"cut_{args.train.replace(':', '_')}")
    tune_dir = work / f"tune_{args.train.replace(':', '_')}"
    if args.reuse_tune and (tune_dir / "tune.json").is_file():
        command = json.loads((tune_dir / "tune.json").read_text())["run_command"]
        say(f"reusing {tune_dir} (gapmap tune done before)")
    else:
        r = gapmap_cli("tune", train / "images", "--out", tune_dir, "--config", misset, "--target", "final",
                       "--params", args.params, "--steps", args.steps, "--learning-rate", args.learning_rate,
                       "--cache-dir", work / "cache_train", "--quiet")
        print(r.stdout, end="")
        command = r.stdout.strip().splitlines()[-1].strip()
    assert command.startswith("gapmap run "), command
    summary = json.loads((tune_dir / "tune.json").read_text())
    result = {"train": args.train, "heldout": args.heldout, "params": args.params, "steps": args.steps,
              "learning_rate": args.learning_rate, "tune": {k: summary[k] for k in ("history", "grad_norms", "before",
                                                                                     "after", "best_step")}}
    if not args.skip_fd:
        fd = result["fd_check"] = fd_check(tune_dir, train, misset, args.fd_params.split(",") if args.fd_params else summary["tuned"],
                                             tuple(float(h) for h in args.fd_steps.split(",")))
        print(f"gradient check on {fd['frames']} frames ({fd['pairs']} pairs, held {fd['held']}, "
              f"{fd['newton_steps']} Newton steps after the host LM): value {fd['value']:.10g} "
              f"(tune.json {fd['tune_json_value']:.10g}), |grad| over the tuned {fd['grad_norm']:.6g} (tune.json "
              f"{fd['tune_json_grad_norm']:.6g})")
        for key, rows in fd["fd"].items():
            print(f"  {key}: implicit {fd['gradient'][key]:.10g}; central differences "
                  + ", ".join(f"h={h}: rel {v['rel']:.1e}" for h, v in rows.items()))
        print(f"  at h = {JUDGED:g}: max relative error {fd['max_rel_error']:.2e}, vector {fd['vector_rel_error']:.2e}"
              f" ({fd['seconds_per_solve']:.1f} s per host solve, {fd['seconds_value_and_grad']:.1f} s value+gradient)")
        if "unpolished" in fd:
            u = fd["unpolished"]
            print(f"  without the Newton polish ({u['direction']}): implicit {u['implicit']:.6g}, central "
                  f"{u['central']:.6g}, rel {u['rel']:.2e}")
    if not args.skip_heldout:
        held = make_cut(dive, args.heldout, work / f"cut_{args.heldout.replace(':', '_')}")
        ho = result["heldout_map"] = heldout(held, work, misset, command)
        print(f"held-out cut {args.heldout}: centre error {ho['misset']['centre_error_mean']:.4g} px (mis-set) -> "
              f"{ho['tuned']['centre_error_mean']:.4g} px (tuned.toml): {100 * ho['reduction']:.1f} % lower")
        print(f"  {ho['tuned']['command']}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
