"""Local data feeding: read the splits, split labelled/unlabelled, stream StepInputs.

The stream is a pure function of the step index (per-epoch shuffles and per-(epoch,
scan) sampling seeds are derived from the run seed), so a resumed run sees exactly
the batches an uninterrupted one would; the only "data position" is the step.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from omnipq.config import DataConfig, JobConfig, uses_gmf, uses_unlabelled
from omnipq.data.batch import Batch, collate_scans, concat_batches
from omnipq.data.preprocess import (
    ensure_normals,
    farthest_point_indices,
    prepare_views,
    sample_scan,
    select_points,
)
from omnipq.data.scan import Scan
from omnipq.data.store import FolderReport, read_folder
from omnipq.seeds import derived_seed, scan_key
from omnipq.training.records import StepInputs

T = TypeVar("T")

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LocalData:
    """The scans of one local run.

    Fields:
        labelled: scans with walls (the supervised set), sorted by id.
        unlabelled: scans with ``walls=None`` (empty for supervised training).
        val: labelled validation scans.
        bad_files: ``(path, problem)`` of every file that was skipped, all splits.
    """

    labelled: tuple[Scan, ...]
    unlabelled: tuple[Scan, ...]
    val: tuple[Scan, ...]
    bad_files: tuple[tuple[str, str], ...] = ()

    @property
    def num_bad_files(self) -> int:
        return len(self.bad_files)


def split_labelled(
    scans: list[Scan] | tuple[Scan, ...], fraction: float
) -> tuple[list[Scan], list[Scan]]:
    """(first int(N * fraction) of the id-sorted scans, the rest): the reference's subsets."""
    ordered = sorted(scans, key=lambda s: s.scan_id)
    num_labelled = int(len(ordered) * fraction)
    return ordered[:num_labelled], ordered[num_labelled:]


def default_unlabelled(labelled: Sequence[T], rest: Sequence[T]) -> list[T]:
    """The teacher's pool when the job names no unlabelled folder: the rest of the train
    split, or, when every scan is labelled (the fully-supervised setting, D_U empty), the
    labelled scans themselves. The paper's 100 % row applies QMT and GMF there too: the
    consistency and pseudo-label terms then regularise on the labelled scans, seen by those
    terms without their walls (the caller drops them)."""
    return list(rest) if rest else list(labelled)


def strip_walls(scan: Scan) -> Scan:
    """The scan as an unlabelled one: its walls (if the file had any) are never seen."""
    return scan if scan.walls is None else scan.with_(walls=None)


def presample_indices(scan_id: str, total: int, num_points: int) -> np.ndarray:
    """(min(total, num_points),) sorted indices of :func:`presample`'s subset (all when
    ``num_points`` is 0 or not below ``total``)."""
    if num_points <= 0 or total <= num_points:
        return np.arange(total)
    rng = np.random.default_rng(scan_key(scan_id))
    return np.sort(rng.choice(total, size=num_points, replace=False))


def presample(scan: Scan, num_points: int) -> Scan:
    """A seeded random subsample to ``num_points`` (no-op when smaller or ``num_points`` is 0).

    Seeded by the scan id alone, so every run on the same data sees the same subsample and
    cached FPS views stay valid.
    """
    if num_points <= 0 or scan.num_points <= num_points:
        return scan
    return select_points(scan, presample_indices(scan.scan_id, scan.num_points, num_points))


class ViewCache:
    """FPS indices of V fixed samples per scan, in memory and optionally on disk.

    A sample is keyed by (scan id, variant) only, so runs with other seeds or methods on the
    same (presampled) data reuse it; the folder name carries the sizes it is valid for.
    """

    def __init__(self, num_variants: int, num_points: int, presample_points: int, folder: str):
        self.num_variants = num_variants
        self.num_points = num_points
        self.folder = Path(folder) / f"views-n{presample_points}-k{num_points}" if folder else None
        self._memory: dict[tuple[str, int], np.ndarray] = {}

    def indices(self, scan: Scan, variant: int) -> np.ndarray:
        key = (scan.scan_id, variant)
        if key in self._memory:
            return self._memory[key]
        path = self.folder / f"{scan.scan_id}-v{variant}.npy" if self.folder else None
        indices = None
        if path is not None and path.exists():
            try:
                indices = np.load(path, allow_pickle=False)
            except (OSError, ValueError):
                indices = None  # a torn write: recompute
            if indices is not None and (
                indices.shape != (self.num_points,) or indices.max(initial=0) >= scan.num_points
            ):
                indices = None
        if indices is None:
            seed = int(
                np.random.SeedSequence([scan_key(scan.scan_id), variant]).generate_state(1)[0]
            )
            indices = farthest_point_indices(scan.points, self.num_points, seed).astype(np.int32)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.{id(indices)}.tmp")
                with open(tmp, "wb") as handle:
                    np.save(handle, indices)
                tmp.replace(path)
        self._memory[key] = indices
        return indices

    def view(self, scan: Scan, variant: int) -> Scan:
        return select_points(scan, self.indices(scan, variant % self.num_variants))


def validation_scans(scans: Sequence[Scan], data: DataConfig) -> list[Scan]:
    """The scans a run is validated on: the labelled ones, presampled as in training, by id,
    the first ``data.max_val_scans`` of them (0: all). Every evaluation of a run's
    checkpoints uses this, so their numbers compare."""
    val = sorted(
        (presample(s, data.presample_points) for s in scans if s.walls is not None),
        key=lambda s: s.scan_id,
    )
    return val[: data.max_val_scans] if data.max_val_scans > 0 else val


class NoValidationScans(ValueError):
    """A val folder that holds no labelled scan to score."""


def read_validation_scans(
    data: DataConfig, progress: bool = False
) -> tuple[list[Scan], FolderReport]:
    """Read ``data.val`` and choose its :func:`validation_scans`.

    Raises:
        NoValidationScans naming the folder when it holds no labelled scan to score (every
            file bad or without walls): a run validated on nothing would report no number.
    """
    report = read_folder(data.val, progress=progress)
    scans = validation_scans(report.scans, data)
    if not scans:  # every scan read had no walls
        first = (
            f"; first bad file {report.errors[0][0]}: {report.errors[0][1]}"
            if report.errors
            else ""
        )
        raise NoValidationScans(
            f"{data.val}: no labelled scan to validate on ({len(report.errors)} bad files, "
            f"{report.num_ok} scans without walls){first}"
        )
    return scans, report


def load_local_data(config: JobConfig, progress: bool = False) -> LocalData:
    """Read train / unlabelled / val through the store and apply the label split.

    Raises:
        ValueError when no labelled training scan is left.
    """
    data, method = config.data, config.semi.method
    bad: list[tuple[str, str]] = []
    train = read_folder(data.train, progress=progress)
    bad += train.errors
    with_walls = [s for s in train.scans if s.walls is not None]
    if len(with_walls) < len(train.scans):
        log.warning(
            "%s: %d scans without walls are not used as labelled data",
            data.train,
            len(train.scans) - len(with_walls),
        )
    with_walls = [presample(s, data.presample_points) for s in with_walls]
    labelled, rest = split_labelled(with_walls, data.labelled_fraction)
    if not labelled:
        raise ValueError(
            f"{data.train}: no labelled scans (found {len(with_walls)} with walls, "
            f"labelled_fraction {data.labelled_fraction})"
        )
    unlabelled: list[Scan] = []
    if uses_unlabelled(method):
        if data.unlabelled:
            report = read_folder(data.unlabelled, progress=progress)
            bad += report.errors
            unlabelled = sorted(
                (presample(s, data.presample_points) for s in report.scans),
                key=lambda s: s.scan_id,
            )
        else:
            unlabelled = default_unlabelled(labelled, rest)
            if not rest:
                log.info("%s: every scan is labelled; the teacher terms read them too", data.train)
        unlabelled = [strip_walls(s) for s in unlabelled]
        if uses_gmf(method):
            # GMF needs point normals; estimate them once here rather than every step.
            unlabelled = [ensure_normals(s) for s in unlabelled]
        if not unlabelled:
            raise ValueError(f"semi.method = {method!r} but there are no unlabelled scans")
    val_scans: list[Scan] = []
    if data.val:
        val_scans, report = read_validation_scans(data, progress)
        bad += report.errors
    return LocalData(tuple(labelled), tuple(unlabelled), tuple(val_scans), tuple(bad))


_LABELLED, _UNLABELLED = 1, 2


class StepInputStream:
    """An infinite, seeded iterator of :class:`StepInputs` starting at ``start_step``.

    Each step takes ``batch_size`` labelled scans and, for the methods that use unlabelled scans,
    ``num_unlabelled`` unlabelled ones, walking through each set in a fresh
    permutation per epoch. One batch is prepared ahead on a worker thread
    (sampling is numpy/open3d and releases the GIL), overlapping the train step.
    """

    def __init__(
        self,
        labelled: tuple[Scan, ...] | list[Scan],
        unlabelled: tuple[Scan, ...] | list[Scan],
        *,
        num_points: int,
        batch_size: int,
        num_unlabelled: int,
        with_teacher_view: bool,
        seed: int,
        start_step: int = 0,
        prefetch: bool = True,
        view_cache: ViewCache | None = None,
    ):
        if not labelled:
            raise ValueError("StepInputStream: no labelled scans")
        if with_teacher_view and num_unlabelled > 0 and not unlabelled:
            raise ValueError("StepInputStream: unlabelled scans requested but none given")
        self.labelled = tuple(labelled)
        self.unlabelled = tuple(unlabelled)
        self.num_points = num_points
        self.batch_size = batch_size
        self.num_unlabelled = num_unlabelled if with_teacher_view else 0
        self.with_teacher_view = with_teacher_view
        self.seed = seed
        self.step = start_step
        self.view_cache = view_cache
        self._pool = ThreadPoolExecutor(max_workers=1) if prefetch else None
        self._pending: Future | None = None

    @classmethod
    def from_config(
        cls, data: LocalData, config: JobConfig, start_step: int = 0, prefetch: bool = True
    ) -> StepInputStream:
        with_unlabelled = uses_unlabelled(config.semi.method)
        return cls(
            data.labelled,
            data.unlabelled,
            num_points=config.model.num_points,
            batch_size=config.train.batch_size,
            num_unlabelled=(config.semi.unlabelled_per_batch or config.train.batch_size)
            if with_unlabelled
            else 0,
            with_teacher_view=with_unlabelled,
            seed=config.train.seed,
            start_step=start_step,
            prefetch=prefetch,
            view_cache=ViewCache(
                config.data.num_view_variants,
                config.model.num_points,
                config.data.presample_points,
                config.data.view_cache,
            )
            if config.data.num_view_variants > 0
            else None,
        )

    def _picks(
        self, scans: tuple[Scan, ...], per_step: int, step: int, role: int
    ) -> list[tuple[int, int]]:
        """(epoch, index into ``scans``) of the ``per_step`` scans of ``step``."""
        picks = []
        n = len(scans)
        for k in range(step * per_step, (step + 1) * per_step):
            epoch, position = divmod(k, n)
            order = np.random.default_rng(derived_seed(self.seed, role, epoch)).permutation(n)
            picks.append((epoch, int(order[position])))
        return picks

    def _views(self, scan: Scan, epoch: int, index: int, role: int) -> tuple[Scan, Scan | None]:
        if self.view_cache is not None:
            # Cycle the cached samples; student and teacher take two different ones.
            offset = derived_seed(self.seed, role, index) % self.view_cache.num_variants
            student = self.view_cache.view(scan, 2 * epoch + offset)
            if not self.with_teacher_view:
                return student, None
            return student, self.view_cache.view(scan, 2 * epoch + offset + 1)
        seed = derived_seed(self.seed, role, epoch, index, 7)
        if self.with_teacher_view:
            return prepare_views(scan, self.num_points, seed)
        return sample_scan(scan, self.num_points, seed), None

    def batch_at(self, step: int) -> StepInputs:
        """The inputs of ``step`` (a pure function of the step and the seed)."""
        parts: list[tuple[Batch, Batch | None]] = []
        for role, scans, per_step in (
            (_LABELLED, self.labelled, self.batch_size),
            (_UNLABELLED, self.unlabelled, self.num_unlabelled),
        ):
            if per_step == 0:
                continue
            views = [
                self._views(scans[index], epoch, index, role)
                for epoch, index in self._picks(scans, per_step, step, role)
            ]
            # Each role is collated on its own: only the unlabelled scans carry the normals
            # GMF reads, and one collate over both would drop them when the labelled have none.
            parts.append(
                (
                    collate_scans([s for s, _ in views]),
                    collate_scans([t for _, t in views]) if self.with_teacher_view else None,
                )
            )
        student, teacher = parts[0]
        for more_student, more_teacher in parts[1:]:
            student = concat_batches(student, more_student)
            teacher = concat_batches(teacher, more_teacher)
        return StepInputs(student_view=student, teacher_view=teacher)

    def __iter__(self) -> StepInputStream:
        return self

    def __next__(self) -> StepInputs:
        if self._pool is None:
            inputs = self.batch_at(self.step)
        else:
            if self._pending is None:
                self._pending = self._pool.submit(self.batch_at, self.step)
            inputs = self._pending.result()
            self._pending = self._pool.submit(self.batch_at, self.step + 1)
        self.step += 1
        return inputs

    def close(self) -> None:
        if self._pool is not None:
            if self._pending is not None:
                self._pending.cancel()
            self._pool.shutdown(wait=True)
            self._pool = None
