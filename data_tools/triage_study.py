"""Does an outlier detector over a batch's per-scan figures find the bad maps better than the flag?

``python -m data_tools.triage_study OUT/bench_faust OUT/bench_faust_inter`` reads the
reports of ``scanmatch bench faust-scans`` runs and compares, for the scans whose
direct error exceeds 10 (x100), the precision and recall of: the matcher's own
``flagged`` rule (scanmatch.confidence), scikit-learn's IsolationForest and
LocalOutlierFactor over the figures a batch table holds (objective, orientation
score, distortion, coverage of the template, genus, confidence), and the flag
combined with either (and / or). Needs scikit-learn (``pip install scikit-learn``),
which scanmatch itself does not: the study found no detector worth shipping.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from scanmatch.bench import FAILED_ERROR_X100
from scanmatch.pipeline import map_confidence

FIGURES = ("objective", "orientation_score", "distortion", "coverage", "genus", "confidence")


def scan_figures(bench: Path) -> list[dict]:
    """One row per pair of a faust-scans benchmark folder: its direct error and batch-table figures."""
    rows = []
    for pair in csv.DictReader(open(bench / "per_pair.csv", encoding="utf-8")):
        report = json.loads((bench / "runs" / pair["pair"] / "report.json").read_text())
        stages = report["stages"]
        confidence = map_confidence(stages)
        template_vertices = report.get("template_vertices") or 6890  # FAUST's, in reports older than the field
        rows.append({"pair": pair["pair"], "direct": float(pair["direct"]), "flagged": bool(confidence["flagged"]),
                     "objective": stages["match"]["objective"], "orientation_score": confidence["orientation_score"],
                     "distortion": confidence["distortion"],
                     "coverage": stages["export"]["template_vertices_hit"] / template_vertices,
                     "genus": stages["remesh"]["topology"]["genus"], "confidence": confidence["score"]})
    return rows


def precision_recall(marked: np.ndarray, bad: np.ndarray) -> dict:
    hits = int((marked & bad).sum())
    return {"marked": int(marked.sum()), "hits": hits, "precision": round(hits / max(1, marked.sum()), 3),
            "recall": round(hits / max(1, bad.sum()), 3)}


def main() -> None:
    from sklearn.ensemble import IsolationForest
    from sklearn.neighbors import LocalOutlierFactor
    from sklearn.preprocessing import RobustScaler

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("benches", nargs="+", type=Path, help="output folders of scanmatch bench faust-scans")
    args = parser.parse_args()
    rows = [row for bench in args.benches for row in scan_figures(bench)]
    bad = np.array([row["direct"] > FAILED_ERROR_X100 for row in rows])
    flagged = np.array([row["flagged"] for row in rows])
    X = RobustScaler().fit_transform(np.array([[row[f] for f in FIGURES] for row in rows], dtype=float))
    detectors = {f"isolation_forest_seed{seed}": IsolationForest(random_state=seed).fit(X).predict(X) == -1
                 for seed in range(3)}
    detectors.update({f"lof_k{k}": LocalOutlierFactor(n_neighbors=k).fit_predict(X) == -1 for k in (5, 10)})
    results = {"scans": len(rows), "bad_scans": int(bad.sum()), "rule_flagged": precision_recall(flagged, bad)}
    for name, marked in detectors.items():
        results[name] = precision_recall(marked, bad)
        results[f"flagged_and_{name}"] = precision_recall(flagged & marked, bad)
        results[f"flagged_or_{name}"] = precision_recall(flagged | marked, bad)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
