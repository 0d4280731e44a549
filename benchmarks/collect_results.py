"""Assemble benchmarks/RESULTS.md from the per-benchmark tables in benchmarks/results/.

Each benchmark writes its own table (with its command, date and machine) to
``benchmarks/results/<name>.md``; this script only concatenates them in a fixed
order under a short header, plus the notes in ``benchmarks/results/notes/``.

    .venv/bin/python benchmarks/collect_results.py
"""

from __future__ import annotations

import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
SECTIONS = [
    ("claims", "Where the paper's claims stand (the summary of the sections below)"),
    ("significance", "How sure: permutation tests of the methods against their controls"),
    ("drawn_vs_exact", "Drawn relabellings against the exact permutation test"),
    ("seed_pairing", "Does a seed's method run follow its baseline run (joint10_2000)?"),
    ("semi", "Semi- and omni-supervised experiments (grid long10: 3000-step pretraining, 5-100 %)"),
    ("long10_analysis", "What the long10 grid shows"),
    (
        "pseudo_label_quality",
        "GMF pseudo-labels against the hidden GT walls of the unlabelled pool",
    ),
    (
        "gmf_filter_precision",
        "GMF's filter against the GT walls: how many candidates the mixture sees",
    ),
    ("normal_quality", "Point normals on real ScanNet walls: how many neighbours"),
    ("score_threshold", "Quadness scores: precision and recall above each score threshold"),
    ("score_support", "The points behind each kept quad: false-positive kinds and coverage"),
    ("equivariance", "QMT's own objective: how far each model's walls agree with themselves"),
    ("view_f1", "How much of a cell's F1 is its one evaluation view (the joint grid's cells)"),
    (
        "long10_pick/semi",
        "Which quad GMF refits: qmt_gmf_grow against qmt_gmf_grow_best (grid long10_pick)",
    ),
    ("long10_1000/semi", "The 10 % row over 1000 continuation steps (grid long10_1000, seeds 0-2)"),
    (
        "long10_1000_eq10/semi",
        "The 10 % row over 1000 steps with L_GMF as Eq. (10) (grid long10_1000_eq10, seeds 0-2)",
    ),
    (
        "long10_1000_cand1024/semi",
        "The 10 % row with GMF's mixture on 1024 candidates (grid long10_1000_cand1024)",
    ),
    (
        "long10_1000_strong/semi",
        "The 10 % row with each unlabelled term at about a tenth of the loss (long10_1000_strong)",
    ),
    (
        "long10_1000_m99/semi",
        "The 10 % row with the teacher's momentum capped at 0.99 (grid long10_1000_m99)",
    ),
    (
        "joint10_2000/semi",
        "The 10 % row trained jointly from a random initialisation, 2000 steps (joint10_2000)",
    ),
    (
        "joint10_2000_zero/semi",
        "joint10_2000's EMA control on other dropout masks: QMT at weight 0 (joint10_2000_zero)",
    ),
    (
        "omni_joint_2000/semi",
        "The omni row trained jointly from a random initialisation, 2000 steps (omni_joint_2000)",
    ),
    ("omni_1000/semi", "The omni row over 1000 continuation steps (grid omni_1000, seeds 0-2)"),
    (
        "omni_1000_eq10/semi",
        "The omni row over 1000 steps with L_GMF as Eq. (10) (grid omni_1000_eq10, seeds 0-2)",
    ),
    (
        "omni_1000_cand1024/semi",
        "The omni row with GMF's mixture on 1024 candidates (grid omni_1000_cand1024)",
    ),
    (
        "omni_1000_m99/semi",
        "The omni row with the teacher's momentum capped at 0.99 (grid omni_1000_m99)",
    ),
    (
        "long10_1000_support/semi",
        "An extension: the 10 % row with the support score term (grid long10_1000_support)",
    ),
    (
        "omni_1000_support/semi",
        "An extension: the omni row with the support score term (grid omni_1000_support)",
    ),
    (
        "omni_1000_support_keep/semi",
        "An extension: the omni support term at the coverage chosen on labelled rooms, with the"
        " keep anchor (grid omni_1000_support_keep)",
    ),
    (
        "omni_1000_support_balanced/semi",
        "An extension: the omni support term with the keep anchor in a mean of its own"
        " (grid omni_1000_support_balanced)",
    ),
    (
        "long10_1000_support_keep/semi",
        "An extension: the 10 % support term at the coverage chosen on labelled rooms, with the"
        " keep anchor (grid long10_1000_support_keep)",
    ),
    (
        "omni_1000_grow_best/semi",
        "The omni row with the best pick and the grown refit (grid omni_1000_grow_best)",
    ),
    (
        "omni_1000_strong/semi",
        "The omni row with each unlabelled term at about a tenth of the loss (omni_1000_strong)",
    ),
    ("priority/semi", "The first grid (priority.toml: 800-step pretraining), superseded"),
    ("semi_analysis", "What the 800-step grid showed"),
    ("semi_followups", "Semi/omni follow-ups: omni continuation at a small LR, GMF extent rule"),
    ("demo", "The demo run"),
    ("supervised", "Supervised learning curve (small model, 100 % labels)"),
    ("refine", "Test-time refit of predicted walls to the scan's points"),
    ("refine_tuning", "Test-time refit: how its settings were chosen"),
    ("recipes", "Supervised recipe trials: corner loss and quality score target"),
    ("model", "Model: inference, FLOPs, FPS and ball query, training throughput"),
    ("gather", "Row gathers: index_select against advanced indexing (speed, repeatability)"),
    (
        "gather_loaded",
        "Row gathers: the same run beside two trainings (the load shifts the threads)",
    ),
    ("train_step", "Train step by method (local mode)"),
    ("gmf", "Gamma Mixture Filtering: batched fit vs per-quad scipy"),
    ("refits", "GMF refits of one training step: one by one vs one batched fit"),
    ("ray", "Ray service: Data streaming, DDP scaling, GMF pool"),
    ("ray_data", "Ray Data vs the local loop: the full pool (32 scans, 5 pairs)"),
    ("ray_reader_ab", "Ray Data: the visits reader against the former reader (A/B, same run)"),
    ("ray_train", "Ray Train scaling and the GMF pool: full mode (20 steps), quiet machine"),
    ("ray_split", "Ray Data: direct read, in visit order, through streaming_split (diagnostic)"),
    ("ray_schedule", "GMF delivery schedule: what waiting for the refits costs"),
    ("data_start", "Ray Data: a rank's first batches, its datasets started together or not"),
    ("order", "Ray Data: what a long run's seeded order costs a rank's dataset to build"),
    ("ray_notes", "Ray service: what changed"),
    ("synth", "Synthetic generator speed and statistics"),
    ("fps", "Farthest point sampling (preprocessing)"),
    ("metric", "Metric and store speed"),
]

HEADER = """# omnipq benchmark results

Every table below was produced by the command printed with it, on the machine it
names (the development machine: 2 CPU cores, 24 GB, no GPU, shared with other
work, so absolute times are noisy; ratios were measured side by side in one run).
Regenerate this file with `.venv/bin/python benchmarks/collect_results.py`.
"""


def main() -> None:
    parts = [HEADER]
    for name, title in SECTIONS:
        path = HERE / "results" / f"{name}.md"
        if not path.exists():
            continue
        # Relative links in results/<name>.md point into results/; RESULTS.md sits one up.
        text = re.sub(r"\]\((?![a-z]+:|/|results/)", "](results/", path.read_text().strip())
        plot = path.parent / "semi_f1_vs_fraction.png"  # an experiment grid's plot, beside it
        if path.name == "semi.md" and plot.exists():
            link = plot.relative_to(HERE).as_posix()
            text += f"\n\n![F1 vs label fraction]({link})"
        parts.append(f"\n## {title}\n\n{text}\n")
    (HERE / "RESULTS.md").write_text("\n".join(parts))
    print(f"wrote {HERE / 'RESULTS.md'}")


if __name__ == "__main__":
    main()
