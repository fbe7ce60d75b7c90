"""Merge the Table 1 runs written to separate folders (table1/, table1_large/, table1_sparse/) into one table.

    .venv/bin/python experiments/merge_table1.py   # -> experiments/results/table1/table1_all.{csv,md}
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pandas as pd  # noqa: E402

from _common import RESULTS, machine_note, write_table  # noqa: E402

ORDER = ["dense", "large", "sparse", "sparus"]
COLUMNS = ["dataset", "method", "successfully_matched_pairs", "unsuccessful_attempts", "components",
           "aga_transfer_error_mean", "aga_transfer_error_std", "aga_transfer_error_max", "aga_centre_error_mean",
           "aga_centre_error_max", "centre_error_mean", "centre_error_max", "mosaic_error_mean", "ste_vs_aga_pct",
           "paper_ste_mean", "runtime_s"]


def main() -> int:
    frames = [pd.read_csv(f) for f in (RESULTS / d / "table1.csv" for d in ("table1", "table1_large", "table1_sparse"))
              if f.is_file()]
    df = pd.concat(frames, ignore_index=True).drop_duplicates(["dataset", "method"], keep="last")
    df["_k"] = df["dataset"].map({d: k for k, d in enumerate(ORDER)}).fillna(len(ORDER))
    df = df.sort_values(["_k"], kind="stable").drop(columns="_k")
    rows = [{k: v for k, v in r.items() if not (isinstance(v, float) and pd.isna(v))} for r in df.to_dict("records")]
    write_table(rows, RESULTS / "table1", "table1_all", COLUMNS, title="Table 1: all datasets (errors in px)",
                notes="aga_*: on the AGA correspondences; centre_error / mosaic_error: against the exact truth "
                      "(simulated data only). paper_ste_mean: the paper's Table 1 STE on its real Datasets 1-3 "
                      f"(other images: compare ratios to AGA, not values). {machine_note()}")
    print((RESULTS / "table1" / "table1_all.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
