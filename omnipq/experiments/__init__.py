"""The resumable experiment grid of the paper's Tables 1-5, on the embedded benchmark.

A *cell* is one training run (setting x method x label fraction x seed). As in
the released Omni-PQ recipe, every method starts from one supervised checkpoint
per (fraction, seed) (the ``pretrain`` cell, ``pretrain_steps`` steps on the
labelled scans), then trains ``num_steps`` more steps; the supervised baseline
is the same continuation without unlabelled data, so all methods see the same
number of labelled steps. Each
finished cell is stored as ``<out>/<cell>/result.json`` with its full config and
its final validation metrics; a rerun skips finished cells, so the grid can be
computed in several sittings (``--max-hours`` bounds one sitting).

Settings:
- ``semi``: labelled = first int(N p) sorted ids of the synthetic scannet-like
  train split, unlabelled = the rest, test on the scannet-like val split.
- ``omni``: labelled = all of the scannet-like train split, unlabelled = the
  arkit-like train split, test on the arkit-like val split.
- ``ablation``: the 10 % semi cell with one component changed (plain Mean
  Teacher, fixed epsilon filter, transforms off). An ablation named in the grid's
  ``controls`` (the EMA teacher without unlabelled scans) runs at every label
  fraction and joins each row's table as a column: the reference that tells what
  the unlabelled scans add from what the teacher's averaging alone gives.

The package: ``grid`` (what runs), ``runner`` (running it), ``summary`` (the tables).
"""

from omnipq.experiments.grid import (
    ABLATIONS,
    GROWN_REFIT,
    MATCHED_CONTROLS,
    METHODS,
    PRETRAIN_WEIGHTS,
    STUDENT_EVAL,
    Cell,
    GridSpec,
    cell_model_file,
    cell_overrides,
    dataset_folders,
    ensure_datasets,
    grid_cells,
    load_grid,
    method_reads,
    selected_cells,
    stale_keys,
)
from omnipq.experiments.runner import (
    cell_lock,
    evaluate_student,
    pretrain_weights_ready,
    run_cell,
    run_environment,
    run_experiment,
)
from omnipq.experiments.summary import (
    CONTROL_STUDENT_BASELINE,
    common_seed_medians,
    final_f1,
    load_results,
    markdown_tables,
    paired_differences,
    summarize,
    write_summary,
)

__all__ = [
    "ABLATIONS",
    "CONTROL_STUDENT_BASELINE",
    "GROWN_REFIT",
    "MATCHED_CONTROLS",
    "METHODS",
    "PRETRAIN_WEIGHTS",
    "STUDENT_EVAL",
    "Cell",
    "GridSpec",
    "cell_lock",
    "cell_model_file",
    "cell_overrides",
    "common_seed_medians",
    "dataset_folders",
    "ensure_datasets",
    "evaluate_student",
    "final_f1",
    "grid_cells",
    "load_grid",
    "load_results",
    "markdown_tables",
    "method_reads",
    "paired_differences",
    "pretrain_weights_ready",
    "run_cell",
    "run_environment",
    "run_experiment",
    "selected_cells",
    "stale_keys",
    "summarize",
    "write_summary",
]
