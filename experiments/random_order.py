"""Random acquisition order (paper Sec. 5.3): the online mapper on shuffled frames of the dense survey.

    .venv/bin/python experiments/random_order.py [--preset dense] [--trials 100] [--out DIR]

Trial t feeds the frames in the order ``default_rng([seed, t]).permutation(N)`` (the mosaic frame is the first
frame fed); success: every joinable frame joined (no more components than the AGA graph, whose extra ones are frames
ruined by blur or lack of texture) and the worst image-centre error against the truth at most
``--recover-px`` (default half the frame diagonal). Matching comes from the match cache (a pair's result does not
depend on the order, only on its two frames, up to which is first). Writes ``random_order.csv`` / ``.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import RESULTS, load_config, log, machine_note, write_table  # noqa: E402
from _trials import reference_survey, summarise  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="dense")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--recover-px", type=float, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=RESULTS / "random_order")
    args = p.parse_args(argv)
    cfg = load_config()
    sv, mc, limit = reference_survey(args.preset, args.seed, cfg, args.workers, args.recover_px)
    trials = []
    for t in range(args.trials):
        order = np.random.default_rng([args.seed, t]).permutation(sv.n)
        params, comps, rep, dt = sv.run_mapper(cfg, mc, order=order)
        e = sv.errors(params, comps, first=int(order[0]))
        ok = rep["components"] <= sv.base_components and e["centre_error"]["max"] <= limit
        trials.append({"trial": t, "first_frame": int(order[0]), "connected": bool(rep["connected"]), "success": ok,
                       "components": rep["components"], "corrections": rep["corrections"],
                       "successfully_matched_pairs": rep["successfully_matched_pairs"],
                       "unsuccessful_attempts": rep["unsuccessful_attempts"], "mapper_s": dt,
                       **{f"proposed_{k}": v for k, v in e.items()}})
        log(f"t={t}: success={ok} components={rep['components']} centre max {e['centre_error']['max']:.1f} px "
            f"STE {e['aga_transfer_error']['mean']:.2f}, {dt:.1f} s")
        row = {"preset": args.preset, "trials": len(trials), "successes": sum(x["success"] for x in trials),
               "success_pct": 100.0 * np.mean([x["success"] for x in trials]),
               "corrections_mean": float(np.mean([x["corrections"] for x in trials])),
               "mapper_s_mean": float(np.mean([x["mapper_s"] for x in trials])),
               **summarise([x for x in trials if x["success"]] or trials, "proposed_")}
        write_table([row], args.out, "random_order", title=f"Random order: {args.preset} survey, shuffled frames",
                    notes=f"Success: as many components as AGA and centre error max <= {limit:.0f} px (paper: 100 of 100 on "
                          f"Dataset 1). Errors (px) over successful trials. {machine_note()}")
        write_table(trials, args.out, "random_order_trials")
    print((args.out / "random_order.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
