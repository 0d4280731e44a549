"""How much of a semi-supervised cell's loss its unlabelled terms carry.

Reads the train records of each cell's ``metrics.jsonl`` and prints, over the last
``--last`` logged steps, the mean supervised loss, the weighted QMT term
(``qmt_weight * qmt``, the ramp-up included) and the weighted GMF term
(``semi.gmf_weight * gmf``), and the weighted support term of the extension
(``semi.support_weight * support``, 0 without it), each as a share of the total, and the
proposals the support term pushed to "no wall" and held at "wall" per logged step.

    .venv/bin/python benchmarks/loss_shares.py benchmarks/results/long10/cells/semi-qmt_gmf-p0.1-s*
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def shares(cell: Path, last: int) -> dict[str, float]:
    config = json.loads((cell / "result.json").read_text())["config"]
    rows = [json.loads(line) for line in (cell / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("kind") == "train"][-last:]
    supervised = np.mean([r["supervised"] for r in rows])
    qmt = np.mean([r.get("qmt_weight", 0.0) * r.get("qmt", 0.0) for r in rows])
    gmf = np.mean([config["semi"]["gmf_weight"] * r.get("gmf", 0.0) for r in rows])
    support_weight = config["semi"].get("support_weight", 0.0)
    support = np.mean([support_weight * r.get("support", 0.0) for r in rows])
    total = supervised + qmt + gmf + support
    unsupported = np.mean([r.get("support_unsupported", 0) for r in rows])
    supported = np.mean([r.get("support_supported", 0) for r in rows])
    return {
        "supervised": supervised,
        "qmt_weighted": qmt,
        "gmf_weighted": gmf,
        "support_weighted": support,
        "qmt_share": qmt / total,
        "gmf_share": gmf / total,
        "support_share": support / total,
        "support_unsupported": unsupported,
        "support_supported": supported,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("cells", nargs="+", type=Path)
    parser.add_argument("--last", type=int, default=10, help="logged steps to average")
    args = parser.parse_args()
    print(
        "| cell | supervised | QMT (weighted) | GMF (weighted) | support (weighted) | "
        "QMT share | GMF share | support share | pushed to no wall | held at wall |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cell in args.cells:
        s = shares(cell, args.last)
        print(
            f"| {cell.name} | {s['supervised']:.3f} | {s['qmt_weighted']:.4f} | "
            f"{s['gmf_weighted']:.5f} | {s['support_weighted']:.4f} | "
            f"{100 * s['qmt_share']:.2f} % | {100 * s['gmf_share']:.3f} % | "
            f"{100 * s['support_share']:.2f} % | {s['support_unsupported']:.0f} | "
            f"{s['support_supported']:.1f} |"
        )


if __name__ == "__main__":
    main()
