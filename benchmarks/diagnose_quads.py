"""Where a checkpoint's quads go wrong: error components of the positive proposals per head.

For the first ``--num-scans`` scans of a labelled folder, every proposal that the surface
assignment (0.2 m) calls a positive is compared with its GT wall: the worst corner error
(the metric's quantity), the centre error across and along the wall and in z, the width,
height and normal-angle errors, the share within the 0.4 m tolerance, the mean quadness of
positives and negatives, and how well the final quadness ranks accurate positives above
inaccurate ones (AUC). ``--observability`` first counts the GT walls whose top edge no
scan point confirms (no point within 0.1 m of the wall rectangle reaches within 0.4 m of its
top): their height can only be guessed, an upper bound on what any model gets right.

    .venv/bin/python benchmarks/diagnose_quads.py runs/demo/checkpoint.pt data/demo/val
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from omnipq.config import LossConfig
from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import sample_scan
from omnipq.data.store import read_folder
from omnipq.evaluation.metric import corner_distance_matrix
from omnipq.losses.supervised import assign_targets, seed_to_wall_distance
from omnipq.training.checkpoint import load_model_for_inference


def error_components(pred: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """(P, 8) predictions, (P, 8) their GT walls -> per-quad error components (P,) each."""
    normal = target[:, 3:6]
    tangent = np.stack([normal[:, 1], -normal[:, 0]], 1)
    delta = pred[:, :3] - target[:, :3]
    cos = np.abs((pred[:, 3:6] * normal).sum(1))
    worst = np.array(
        [corner_distance_matrix(pred[i : i + 1], target[i : i + 1])[0, 0] for i in range(len(pred))]
    )
    return {
        "corner": worst,
        "across": np.abs((delta * normal).sum(1)),
        "along": np.abs((delta[:, :2] * tangent).sum(1)),
        "dz": np.abs(delta[:, 2]),
        "dw": np.abs(pred[:, 6] - target[:, 6]),
        "dh": np.abs(pred[:, 7] - target[:, 7]),
        "angle_deg": np.degrees(np.arccos(np.clip(cos, 0, 1))),
    }


def unobserved_tops(scans) -> tuple[int, int]:
    """(walls whose top edge no point confirms, walls) over labelled scans."""
    unobserved = total = 0
    for scan in scans:
        distance = seed_to_wall_distance(
            torch.from_numpy(scan.points[None]).float(), torch.from_numpy(scan.walls[None]).float()
        )[0].numpy()  # (N, G)
        for g, wall in enumerate(scan.walls):
            z = scan.points[distance[:, g] < 0.1, 2]
            total += 1
            unobserved += int(len(z) == 0 or z.max() < wall[2] + wall[7] / 2 - 0.4)
    return unobserved, total


def rank_auc(positive_scores: np.ndarray, negative_scores: np.ndarray) -> float:
    """P(score of a random accurate quad > that of a random inaccurate one), ties half."""
    if len(positive_scores) == 0 or len(negative_scores) == 0:
        return float("nan")
    diff = positive_scores[:, None] - negative_scores[None, :]
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data")
    parser.add_argument("--num-scans", type=int, default=16)
    parser.add_argument("--observability", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model, config = load_model_for_inference(args.checkpoint)
    model.eval()
    labelled = [s for s in read_folder(args.data).scans if s.walls is not None]
    if args.observability:
        unobserved, total = unobserved_tops(labelled)
        print(f"{unobserved} of {total} GT walls ({unobserved / total:.1%}): top edge unobserved")
    scans = labelled[: args.num_scans]
    batch = collate_scans([sample_scan(s, config.model.num_points, 0) for s in scans])
    with torch.no_grad():
        out = model(batch.points)
    rule = LossConfig(assignment="surface", positive_radius=0.2, negative_radius=0.4)
    assignment = assign_targets(
        out.proposal_xyz, batch.walls, batch.wall_mask, batch.labelled, rule
    )
    positive = assignment.positive.numpy()
    target = assignment.target.numpy()[positive]
    print(
        f"{len(scans)} scans: {positive.sum(1).mean():.1f} positive and "
        f"{assignment.negative.numpy().sum(1).mean():.1f} negative proposals per scan of "
        f"{positive.shape[1]}"
    )
    for index, head in enumerate(out.heads):
        pred = torch.cat([head.center, head.normal, head.size], -1).numpy()[positive]
        parts = error_components(pred, target)
        quadness = head.quadness.numpy()
        accurate = parts["corner"] <= 0.4
        medians = " ".join(f"{k} {np.median(v):.2f}" for k, v in parts.items())
        on_walls, off_walls = quadness[positive], quadness[assignment.negative.numpy()]
        auc = rank_auc(on_walls[accurate], on_walls[~accurate])
        print(
            f"head {index}: median {medians}; within 0.4 m {accurate.mean():.3f}; quadness "
            f"pos {on_walls.mean():.2f} neg {off_walls.mean():.2f}; AUC accurate vs not {auc:.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
