"""How often Eq. (10)'s student quad P(y_T) differs from the one nearest to the refit y_TR.

L_GMF = d(P(y_T), y_TR) pulls the student quad matched to the teacher quad y_T (Eq. 2)
towards the refit y_TR. Until commit 8513028 the train step matched the student to y_TR
instead; this measures, on a trained checkpoint, how often the two choices pick different
student quads, and how far the refit moved the centre. For each of ``--num-scans`` scans
(the unlabelled pool: the sorted ids after the first int(N * fraction)), the teacher and
the student see the same FPS view; one teacher quad above the score threshold is refitted
(the train step's own ``request_refits`` and ``refine_request``).

    .venv/bin/python benchmarks/diagnose_gmf_matching.py \
        benchmarks/results/long10_1000/cells/semi-qmt_gmf-p0.1-s0/checkpoint.pt \
        data/experiments/synth-scannet/train --fraction 0.1
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import ensure_normals, sample_scan
from omnipq.data.store import read_folder
from omnipq.semi.qmt import match_teacher_to_student, quad_distance
from omnipq.semi.refiner import InProcessRefiner
from omnipq.training.checkpoint import load_model_for_inference
from omnipq.training.step import request_refits


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("folder", help="the training folder (labelled + unlabelled scans)")
    parser.add_argument("--fraction", type=float, default=0.1, help="labelled share to skip")
    parser.add_argument("--num-scans", type=int, default=48)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    teacher, config = load_model_for_inference(args.checkpoint, "cpu", "teacher")
    student, _ = load_model_for_inference(args.checkpoint, "cpu", "student")
    scans = sorted(read_folder(args.folder).scans, key=lambda s: s.scan_id)
    pool = scans[int(len(scans) * args.fraction) :][: args.num_scans]
    rng = np.random.default_rng(args.seed)
    refiner = InProcessRefiner(config.semi, seed=args.seed)
    same = differ = invalid = 0
    shifts, apart, loss_teacher, loss_refit = [], [], [], []
    for i, scan in enumerate(pool):
        view = sample_scan(ensure_normals(scan.with_(walls=None)), config.model.num_points, i)
        batch = collate_scans([view])  # no walls: an unlabelled scene
        with torch.no_grad():
            teacher_pred = teacher(batch.points).final
            student_pred = student(batch.points).final
        requests = request_refits(teacher_pred, batch, 0, config.semi.gmf_min_score, rng)
        if not requests:
            continue
        refiner.submit(requests)
        (result,) = refiner.poll()
        if result.quad is None:
            invalid += 1
            continue
        anchors = torch.as_tensor(np.stack([result.teacher_quad, result.quad])[None, :, 0:3])
        by_teacher, by_refit = match_teacher_to_student(anchors, student_pred.center)[0].tolist()
        same += by_teacher == by_refit
        differ += by_teacher != by_refit
        shifts.append(float(np.linalg.norm(result.quad[:3] - result.teacher_quad[:3])))
        centres = student_pred.center[0, [by_teacher, by_refit]]
        apart.append(float(torch.linalg.norm(centres[0] - centres[1])))
        target = torch.as_tensor(result.quad)
        for index, out in ((by_teacher, loss_teacher), (by_refit, loss_refit)):
            pred = (student_pred.center[0, index], student_pred.normal[0, index])
            out.append(
                float(quad_distance(*pred, student_pred.size[0, index], *target.split([3, 3, 2])))
            )
    valid = same + differ
    print(
        "| checkpoint | scans | valid refits | P(y_T) != nearest to y_TR "
        "| refit centre shift (m), median / max | the two student picks apart (m), median "
        "| L_GMF with P(y_T) / with nearest to y_TR, mean |"
    )
    print("|---|---|---|---|---|---|---|")
    print(
        f"| `{args.checkpoint}` | {len(pool)} | {valid} (+{invalid} invalid) | "
        f"{differ} ({100 * differ / max(valid, 1):.0f} %) | "
        f"{np.median(shifts):.3f} / {np.max(shifts):.3f} | {np.median(apart):.3f} | "
        f"{np.mean(loss_teacher):.3f} / {np.mean(loss_refit):.3f} |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
