"""Diagnostic A/B of the Ray Data reader, same run, alternated.

The former reader (``read_binary_files``, the preparation fused into its read task) against
the visits reader of ``omnipq.distributed.data`` (``from_items`` of (path, epoch) pairs,
each task reading its own files): steady-state scans/s into the driver at 0.25 and 0.5 CPU
per task. K = 4096 points, each file met 4 times (4 epochs); the first epoch is the warm-up.

    .venv/bin/python benchmarks/ab_ray_reader.py FOLDER_OF_SCANS REPEATS
"""

from __future__ import annotations

import sys
import time

import numpy as np
import ray

from omnipq.config import RayConfig
from omnipq.data.preprocess import prepare_views
from omnipq.data.store import decode_scan, list_scan_paths
from omnipq.distributed.data import epoch_order, scan_dataset, scan_seed

K = 4096
EPOCHS = 4


def former_block(batch: dict) -> dict:
    """The former reader's preparation: bytes in, two views out (no normals, no walls)."""
    student, teacher = [], []
    for data, path in zip(batch["bytes"], batch["path"], strict=True):
        scan = decode_scan(bytes(data), str(path))
        s, t = prepare_views(scan, K, scan_seed(0, scan.scan_id, 0))
        student.append(s.points)
        teacher.append(t.points)
    return {"student_points": np.stack(student), "teacher_points": np.stack(teacher)}


def former_dataset(paths: list[str], share: float):
    files = [visit.path for visit in epoch_order(paths, EPOCHS, 0)]
    ds = ray.data.read_binary_files(
        files,
        include_paths=True,
        shuffle=None,
        override_num_blocks=len(files) // 4,
        num_cpus=share,
    )
    return ds.map_batches(former_block, batch_size=None, batch_format="numpy", num_cpus=share)


def visits_dataset(paths: list[str], share: float):
    config = RayConfig(cpus_per_data_task=share)
    return scan_dataset(paths, None, K, 0, False, False, config, num_passes=EPOCHS)


def steady_rate(ds, warmup: int) -> float:
    """Rows per second after the first ``warmup`` rows."""
    count, start = 0, 0.0
    for _ in ds.iter_batches(batch_size=1):
        count += 1
        if count == warmup:
            start = time.perf_counter()
    return (count - warmup) / (time.perf_counter() - start)


def main() -> None:
    paths = list_scan_paths(sys.argv[1])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    for rep in range(int(sys.argv[2])):
        for share in (0.25, 0.5):
            old = steady_rate(former_dataset(paths, share), len(paths))
            new = steady_rate(visits_dataset(paths, share), len(paths))
            ratio = new / old
            print(f"rep {rep} share {share}: former {old:.2f} visits {new:.2f} ratio {ratio:.2f}")


if __name__ == "__main__":
    main()
