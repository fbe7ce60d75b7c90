"""Table 2 of the paper (and its sparse-recovery experiment): consecutive links removed at random, seeded trials.

    .venv/bin/python experiments/table2.py [--preset dense] [--removed 25,50,100,200] [--trials 100]
    .venv/bin/python experiments/table2.py --preset sparse --removed 10 --trials 100 --name sparse_recovery
    .venv/bin/python experiments/table2.py --costs paper,weighted --trials 5 --name table2_costs

``--costs paper,weighted``: every trial maps the SAME removed links once per correction cost
(``correction.cost``: the paper's unweighted corner error, the weighted robust cost of issue 15); the tables get a
``cost`` column (AGA does not depend on it: one AGA re-alignment per trial).

For each count r and trial t (seeded by ``(seed, r, t)``): r of the consecutive pairs that AGA matched are
removed (their matches fail); the online mapper runs on the survey, and AGA is re-aligned without them.
Matching comes from the match cache of the AGA run, so a trial costs estimator time.

- ``connectable``: the AGA pairs left still join every frame (else no method can recover the topology);
- ``recovered``: the mapper ends with every joinable frame joined (no more components than the full AGA graph:
  frames ruined by blur or lack of texture match nothing and stay apart in every method) and its worst image-centre error against the truth
  is at most ``--recover-px`` (default: half the frame diagonal); the rate is over connectable trials.
Errors (px, against the truth; STE on every AGA correspondence): means of per-trial means and stds, the max of
per-trial maxima (the paper's convention). Writes ``<name>.csv``, ``<name>.md``, ``<name>_trials.csv`` and
``<name>.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import RESULTS, load_config, log, machine_note, write_table  # noqa: E402
from _trials import reference_survey, summarise  # noqa: E402

PAPER = {25: (4.30, 5.86, 5.98), 50: (5.02, 5.93, 6.01), 100: (8.22, 6.13, 6.07), 200: (12.59, 6.49, 6.20)}


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4), dpi=130)
    costs = list(dict.fromkeys(row.get("cost", "") for row in rows))
    for n, cost in enumerate(costs):
        sel = [row for row in rows if row.get("cost", "") == cost]
        r = [row["removed"] for row in sel]
        tag = f" ({cost})" if len(costs) > 1 else ""
        ax[0].plot(r, [row["recovery_pct"] for row in sel], "o-" if n == 0 else "^-", color="k" if n == 0 else "r",
                   label=f"proposed{tag}")
        for key, lab, st in (("proposed_aga_transfer_error_mean", "proposed STE", "o-"),
                             ("proposed_centre_error_mean", "proposed centre", "o--")):
            ax[1].plot(r, [row.get(key, np.nan) for row in sel], st, color="k" if n == 0 else "r", label=lab + tag)
        if n == 0:
            for key, lab, st in (("aga_aga_transfer_error_mean", "AGA STE", "s-b"),
                                 ("aga_centre_error_mean", "AGA centre", "s--b")):
                ax[1].plot(r, [row.get(key, np.nan) for row in sel], st, label=lab)
    ax[0].set_ylim(-5, 105)
    ax[0].set_xlabel("removed consecutive links")
    ax[0].set_ylabel("recovered (% of connectable trials)")
    if len(costs) > 1:
        ax[0].legend()
    ax[1].set_xlabel("removed consecutive links")
    ax[1].set_ylabel("error (px, mean)")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="dense")
    p.add_argument("--seed", type=int, default=0, help="survey seed (trials are seeded from it)")
    p.add_argument("--removed", default="25,50,100,200", help="comma list of link counts")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--recover-px", type=float, default=None, help="default: half the frame diagonal")
    p.add_argument("--workers", type=int, default=2, help="processes for the AGA matching")
    p.add_argument("--name", default="table2")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--costs", default=None, metavar="A,B",
                   help="correction costs to compare on the same trials (paper, weighted); default: the config's")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    args = p.parse_args(argv)
    out = args.out or RESULTS / args.name
    cfg = load_config(sets=args.set)
    sv, mc, limit = reference_survey(args.preset, args.seed, cfg, args.workers, args.recover_px)
    C = sv.consecutive_matched
    log(f"{args.preset}: {sv.n} frames, {len(C)} matched consecutive pairs, recovery limit {limit:.0f} px")
    costs = [c.strip() for c in args.costs.split(",")] if args.costs else [str(cfg["correction"]["cost"])]
    cfgs = {c: load_config(sets=list(args.set) + [f"correction.cost={c}"]) for c in costs}
    rows, trial_rows = [], []
    for r in [int(v) for v in args.removed.split(",")]:
        trials = {c: [] for c in costs}
        for t in range(args.trials):
            rng = np.random.default_rng([args.seed, r, t])
            removed = {C[k] for k in rng.choice(len(C), size=min(r, len(C)), replace=False)}
            a_params, a_comps, connectable = sv.aga_after_removal(cfg, removed)
            ea = sv.errors(a_params, a_comps)
            for cost in costs:
                params, comps, rep, dt = sv.run_mapper(cfgs[cost], mc, removed)
                e = sv.errors(params, comps)
                connected = rep["components"] <= sv.base_components  # every joinable frame joined
                rec = connected and e["centre_error"]["max"] <= limit
                row = {"cost": cost, "removed": r, "trial": t, "connectable": connectable, "connected": connected,
                       "recovered": rec, "corrections": rep["corrections"],
                       "virtual_links_added": rep["virtual_links_added"], "mapper_s": dt,
                       **{f"proposed_{k}": v for k, v in e.items()}, **{f"aga_{k}": v for k, v in ea.items()}}
                trials[cost].append(row)
                trial_rows.append(row)
                log(f"{cost} r={r} t={t}: connectable={connectable} connected={connected} recovered={rec} "
                    f"centre max {e['centre_error']['max']:.1f} px, STE {e['aga_transfer_error']['mean']:.2f} "
                    f"(AGA {ea['aga_transfer_error']['mean']:.2f}), corrections {rep['corrections']}, {dt:.1f} s")
        for cost in costs:
            tr = trials[cost]
            conn = [x for x in tr if x["connectable"]]
            rec_ok = [x for x in conn if x["recovered"]]
            row = {"cost": cost, "removed": r, "trials": len(tr), "connectable": len(conn), "recovered": len(rec_ok),
                   "recovery_pct": 100.0 * len(rec_ok) / max(len(conn), 1),
                   "corrections_mean": float(np.mean([x["corrections"] for x in tr])),
                   "mapper_s_mean": float(np.mean([x["mapper_s"] for x in tr])),
                   **summarise(rec_ok or tr, "proposed_"), **summarise(tr, "aga_")}
            if args.preset == "dense" and r in PAPER:
                row["paper_proposed_centre_mean"], row["paper_proposed_ste_mean"], row["paper_aga_ste_mean"] = PAPER[r]
            rows.append(row)
        cols = ["cost", "removed", "trials", "connectable", "recovered", "recovery_pct",
                "proposed_centre_error_mean", "proposed_centre_error_std", "proposed_centre_error_max",
                "proposed_aga_transfer_error_mean", "proposed_aga_transfer_error_std",
                "proposed_aga_transfer_error_max", "proposed_mosaic_error_mean", "proposed_mosaic_error_max",
                "aga_centre_error_mean", "aga_centre_error_max", "aga_aga_transfer_error_mean",
                "aga_aga_transfer_error_std", "aga_aga_transfer_error_max", "aga_mosaic_error_mean",
                "paper_proposed_centre_mean", "paper_proposed_ste_mean", "paper_aga_ste_mean",
                "corrections_mean", "mapper_s_mean"]
        write_table(rows, out, args.name, cols,
                    title=f"{args.name}: {args.preset} survey ({sv.n} frames), consecutive links removed at random",
                    notes=f"Errors in px against the exact truth; STE (aga_transfer_error) on every AGA "
                          f"correspondence. proposed_* over recovered trials. Recovered: no more components than AGA and "
                          f"centre error max <= {limit:.0f} px. cost: correction.cost of the mapper (AGA does not "
                          f"depend on it; the same removed links for every cost). {machine_note()}")
        write_table(trial_rows, out, f"{args.name}_trials")
    plot(rows, out / f"{args.name}.png", f"{args.preset}: links removed, {args.trials} trials each")
    print((out / f"{args.name}.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
