"""Are GMF's pseudo-labels nearer the truth than the teacher quads they refine?

GMF (Sec. III-B) replaces one teacher quad y_T per unlabelled scene by its refit y_TR,
and L_GMF (Eq. 10) pulls the student towards y_TR. That can only help if y_TR is closer to
the real wall than y_T. The synthetic unlabelled scans keep their GT walls (training never
reads them), so this measures it: for ``--num-scans`` scans of the unlabelled pool (the
sorted ids after the first int(N * fraction)), ``--views`` FPS views each, the teacher
picks one quad above the score threshold as the train step does (``request_refits``, with
the job's ``semi.gmf_pick`` rule or ``--pick``), and every refit rule below refits that same
quad on the same points. Each quad is scored
against the GT wall nearest the teacher quad (worst-corner distance, the metric's
quantity; Eq. (1)'s quad distance) and split into its errors across the wall (along the
GT normal), along it, in z, and of width and height.

    .venv/bin/python benchmarks/pseudo_label_quality.py \
        benchmarks/results/long10/cells/semi-qmt_gmf-p0.2-s2/checkpoint.pt \
        data/experiments/synth-scannet/train --fraction 0.2
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace

import numpy as np
import torch

from omnipq.config import QUAD_PICK_RULES, SemiConfig
from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import ensure_normals, sample_scan
from omnipq.data.store import read_folder
from omnipq.evaluation.metric import corner_distance_matrix
from omnipq.geometry.quads import normalize_horizontal
from omnipq.semi.qmt import quad_distance
from omnipq.semi.refiner import refine_request
from omnipq.training.checkpoint import load_model_for_inference
from omnipq.training.step import request_refits


def refit_rules(semi: SemiConfig) -> dict[str, SemiConfig]:
    """The pseudo-label rules compared: the job's own (the paper's mixture filter and
    quantile sizes unless it says otherwise), the fixed epsilon_D ablation, the extent
    size rule, and the test-time refit (extent, three steps on the quad grown by 0.5 m)."""
    return {
        "GMF (job's rule)": semi,
        "fixed epsilon_D = 0.2 m": replace(semi, gmf_filter="fixed", gmf_epsilon=0.2),
        "GMF, extent sizes": replace(semi, gmf_size_rule="extent"),
        "GMF, extent, 3 steps grown 0.5 m": replace(
            semi, gmf_size_rule="extent", gmf_refit_steps=3, gmf_reach=0.5
        ),
    }


@dataclass
class Errors:
    """Per-quad errors against one GT wall (metres, except ``eq1``)."""

    corner: list[float]
    eq1: list[float]
    across: list[float]
    along: list[float]
    z: list[float]
    width: list[float]
    height: list[float]

    @classmethod
    def empty(cls) -> Errors:
        return cls([], [], [], [], [], [], [])

    def add(self, quad: np.ndarray, wall: np.ndarray) -> None:
        """quad, wall: (8,) ``[c, n, w, h]``."""
        self.corner.append(float(corner_distance_matrix(quad[None], wall[None])[0, 0]))
        t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        self.eq1.append(
            float(quad_distance(t(quad[:3]), t(quad[3:6]), t(quad[6:8]),
                                t(wall[:3]), t(wall[3:6]), t(wall[6:8])))
        )  # fmt: skip
        normal = normalize_horizontal(wall[None, 3:6].astype(np.float64))[0]
        tangent = np.array([-normal[1], normal[0], 0.0])
        offset = quad[:3].astype(np.float64) - wall[:3]
        self.across.append(abs(float(offset @ normal)))
        self.along.append(abs(float(offset @ tangent)))
        self.z.append(abs(float(offset[2])))
        self.width.append(float(quad[6] - wall[6]))
        self.height.append(float(quad[7] - wall[7]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a cell's checkpoint (or weights.pt)")
    parser.add_argument("folder", help="the training folder (labelled + unlabelled scans)")
    parser.add_argument("--fraction", type=float, default=0.1, help="labelled share to skip")
    parser.add_argument("--num-scans", type=int, default=64)
    parser.add_argument("--views", type=int, default=2, help="FPS views per scan")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--pick", choices=QUAD_PICK_RULES, help="quad pick rule (default: the job's gmf_pick)"
    )
    parser.add_argument(
        "--weights", default="teacher", choices=("teacher", "student"), help="which to score"
    )
    parser.add_argument(
        "--candidates", type=int, help="semi.gmf_num_candidates (default: the job's)"
    )
    args = parser.parse_args()

    teacher, config = load_model_for_inference(args.checkpoint, "cpu", args.weights)
    pick = args.pick or config.semi.gmf_pick
    if args.candidates:
        config = replace(config, semi=replace(config.semi, gmf_num_candidates=args.candidates))
    scans = sorted(read_folder(args.folder).scans, key=lambda s: s.scan_id)
    pool = scans[int(len(scans) * args.fraction) :][: args.num_scans]
    rng = np.random.default_rng(args.seed)
    rules = refit_rules(config.semi)
    errors = {"teacher quad y_T": Errors.empty(), **{name: Errors.empty() for name in rules}}
    invalid = dict.fromkeys(rules, 0)
    closer = dict.fromkeys(rules, 0)
    picked = 0
    for i, scan in enumerate(pool):
        walls = np.asarray(scan.walls, dtype=np.float64)
        unlabelled = ensure_normals(scan.with_(walls=None))
        for v in range(args.views):
            view = sample_scan(unlabelled, config.model.num_points, args.seed + 1000 * v + i)
            batch = collate_scans([view])
            with torch.no_grad():
                pred = teacher(batch.points).final
            requests = request_refits(pred, batch, 0, config.semi.gmf_min_score, rng, pick)
            if not requests:
                continue
            (request,) = requests
            picked += 1
            y_t = np.asarray(request.quad, dtype=np.float64)
            wall = walls[int(np.argmin(corner_distance_matrix(y_t[None], walls)[0]))]
            errors["teacher quad y_T"].add(y_t, wall)
            base = errors["teacher quad y_T"].corner[-1]
            for name, semi in rules.items():
                generator = torch.Generator().manual_seed(args.seed + picked)
                result = refine_request(request, semi, generator)
                if result.quad is None:
                    invalid[name] += 1
                    continue
                errors[name].add(result.quad.astype(np.float64), wall)
                closer[name] += errors[name].corner[-1] < base

    print(f"checkpoint `{args.checkpoint}` ({args.weights}); {len(pool)} unlabelled scans x "
          f"{args.views} views; {picked} teacher quads picked ({pick}); mixture on "
          f"{config.semi.gmf_num_candidates} candidates; errors against the GT wall "
          "nearest each teacher quad; medians unless said")  # fmt: skip
    tolerance = config.eval.corner_tolerance  # the metric's test, all four corners within it
    print()
    print(
        f"| quad | valid | worst corner (m) | within {tolerance:g} m | corner below y_T's "
        "| Eq. (1) d, mean / median "
        "| across | along | z | width (signed) | height (signed) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, e in errors.items():
        n = len(e.corner)
        if n == 0:
            print(f"| {name} | 0 | | | | | | | | | |")
            continue
        valid = f"{n}" if name not in invalid else f"{n} (+{invalid[name]} invalid)"
        share = f"{100 * closer[name] / n:.0f} %" if name in closer else "-"
        within = 100 * np.mean(np.asarray(e.corner) <= tolerance)
        med = lambda x: float(np.median(x))  # noqa: E731
        print(
            f"| {name} | {valid} | {med(e.corner):.3f} | {within:.0f} % | {share} | "
            f"{np.mean(e.eq1):.3f} / {med(e.eq1):.3f} | {med(e.across):.3f} | {med(e.along):.3f} | "
            f"{med(e.z):.3f} | {med(e.width):+.3f} | {med(e.height):+.3f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
