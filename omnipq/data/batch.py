"""The batch record the model, the losses and the train step consume."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from omnipq.data.scan import MAX_WALLS, WALL_DIM, Scan


@dataclass(frozen=True)
class Batch:
    """B scans of N points each (already sampled to the model's input size).

    Fields:
        scan_ids: B names.
        points: (B, N, 3) float32.
        normals: (B, N, 3) float32 or None (needed by GMF only).
        walls: (B, G, 8) float32, zero-padded to G = max walls in the batch (>= 1).
        wall_mask: (B, G) bool, True where ``walls`` holds a real wall.
        labelled: (B,) bool, True for scans that came with wall labels.
    """

    scan_ids: tuple[str, ...]
    points: torch.Tensor
    normals: torch.Tensor | None
    walls: torch.Tensor
    wall_mask: torch.Tensor
    labelled: torch.Tensor

    @property
    def size(self) -> int:
        return len(self.scan_ids)

    def to(self, device: torch.device | str) -> Batch:
        move = lambda t: None if t is None else t.to(device, non_blocking=True)  # noqa: E731
        return replace(
            self,
            points=move(self.points),
            normals=move(self.normals),
            walls=move(self.walls),
            wall_mask=move(self.wall_mask),
            labelled=move(self.labelled),
        )


def collate_scans(scans: list[Scan]) -> Batch:
    """Stack scans that all have the same number of points into a :class:`Batch`.

    Sampling to a common size happens before (``omnipq.data.preprocess``).
    """
    if not scans:
        raise ValueError("collate_scans: empty list")
    num_points = {s.num_points for s in scans}
    if len(num_points) != 1:
        raise ValueError(
            f"collate_scans: scans have different sizes {sorted(num_points)}; sample first"
        )
    num_walls = max(1, max((0 if s.walls is None else len(s.walls)) for s in scans))
    num_walls = min(num_walls, MAX_WALLS)
    walls = np.zeros((len(scans), num_walls, WALL_DIM), np.float32)
    mask = np.zeros((len(scans), num_walls), bool)
    for i, scan in enumerate(scans):
        if scan.walls is not None and len(scan.walls):
            walls[i, : len(scan.walls)] = scan.walls
            mask[i, : len(scan.walls)] = True
    have_normals = all(s.normals is not None for s in scans)
    return Batch(
        scan_ids=tuple(s.scan_id for s in scans),
        points=torch.from_numpy(np.stack([s.points for s in scans])),
        normals=torch.from_numpy(np.stack([s.normals for s in scans])) if have_normals else None,
        walls=torch.from_numpy(walls),
        wall_mask=torch.from_numpy(mask),
        labelled=torch.tensor([s.is_labelled for s in scans]),
    )


def concat_batches(first: Batch, second: Batch) -> Batch:
    """``first``'s scans then ``second``'s (labelled, then unlabelled), walls padded to one G.

    A part without point normals gets zeros: only the unlabelled scans' normals are read
    (by GMF), and labelled scans converted without normals must not drop them.
    """
    slots = max(first.walls.shape[1], second.walls.shape[1])

    def pad(b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        extra = slots - b.walls.shape[1]
        walls = torch.nn.functional.pad(b.walls, (0, 0, 0, extra))
        mask = torch.nn.functional.pad(b.wall_mask, (0, extra), value=False)
        return walls, mask

    (w1, m1), (w2, m2) = pad(first), pad(second)
    normals = None
    if first.normals is not None or second.normals is not None:
        normals = torch.cat(
            [
                b.normals if b.normals is not None else torch.zeros_like(b.points)
                for b in (first, second)
            ]
        )
    return Batch(
        scan_ids=first.scan_ids + second.scan_ids,
        points=torch.cat([first.points, second.points]),
        normals=normals,
        walls=torch.cat([w1, w2]),
        wall_mask=torch.cat([m1, m2]),
        labelled=torch.cat([first.labelled, second.labelled]),
    )
