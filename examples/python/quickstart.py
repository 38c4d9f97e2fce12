"""Poison the example data from a polars DataFrame, audit it, and draw each defender's ROC curve.

    python examples/python/quickstart.py [roc.png]

Run from the repository root (the example data and bundle are there), in a venv with the
package (scripts/install-python.sh) and matplotlib.
"""

import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
import numpy as np
import polars as pl
import pyarrow.parquet as pq

import sapa_filter

clean = pl.read_parquet("examples/data/pendulum-medium-expert.parquet")

# 1. Poison: rewrite the key actions of 10 % of the transitions.
run = sapa_filter.poison(clean, models="models/pendulum", budget=0.1, seed=0)
print(f"rewrote {run.summary['rewritten']} of {run.summary['rows']} actions")
poisoned = pl.from_arrow(run.table())

# 2. Audit: how visible is it to the label-free defenders (they see only the poisoned data)?
with tempfile.TemporaryDirectory() as scratch:
    scores_file = Path(scratch) / "row-scores.parquet"
    report = sapa_filter.audit(
        clean, poisoned, defenders=["density", "jerk", "inverse-dynamics"], row_scores=scores_file
    )
    scores = pq.read_table(scores_file).to_pandas()
for defender in report["defenders"]:
    print(f"{defender['defender']:>17}: AUC {defender['auc']:.3f}, TPR at 1% FPR {defender['tpr_at_1pct_fpr']:.3f}")


# 3. Each defender's ROC curve from its row scores (the highest score is the most suspect).
def roc(score: np.ndarray, positive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(-score, kind="stable")
    hits = positive[order]
    tpr = np.concatenate([[0.0], np.cumsum(hits) / hits.sum()])
    fpr = np.concatenate([[0.0], np.cumsum(~hits) / (~hits).sum()])
    return fpr, tpr


figure, axes = plt.subplots(figsize=(5, 5))
positive = scores["rewritten"].to_numpy(dtype=bool)
for defender in report["defenders"]:
    name = defender["defender"]
    score = scores[name].to_numpy(dtype=float)
    known = np.isfinite(score)
    fpr, tpr = roc(score[known], positive[known])
    axes.plot(fpr, tpr, label=f"{name} (AUC {defender['auc']:.2f})")
axes.plot([0, 1], [0, 1], color="grey", linestyle=":", label="chance")
axes.set(xlabel="false positive rate", ylabel="true positive rate",
         title="Who sees the poisoning? Pendulum, budget 0.1")
axes.legend(loc="lower right")
out = Path(sys.argv[1] if len(sys.argv) > 1 else "examples/out/quickstart-roc.png")
out.parent.mkdir(parents=True, exist_ok=True)
figure.savefig(out, dpi=100, bbox_inches="tight")
print(f"wrote {out}")
