"""The grid's tables: ``semi.json`` (machine-readable), ``semi.md`` (markdown, with the
differences paired by seed) and the plot of F1 against the label fraction.

Reads finished cells' ``result.json`` files; no training here.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from omnipq.atomic import write_text_atomically
from omnipq.experiments.grid import MATCHED_CONTROLS, STUDENT_EVAL, GridSpec


def load_results(out: Path) -> list[dict]:
    """Every finished cell's ``result.json``, with ``student_eval`` added where stored; in the
    order of the cells' names with their seeds as numbers (s2 before s10), so that every
    "F1 per seed" list of the summary runs in seed order."""
    results = []
    for path in sorted(out.glob("*/result.json"), key=lambda p: _name_order(p.parent.name)):
        result = json.loads(path.read_text())
        student = path.parent / STUDENT_EVAL
        if student.exists():
            result["student_eval"] = json.loads(student.read_text())
        results.append(result)
    return results


def _name_order(name: str) -> tuple[str, int]:
    """A cell's name (``semi-qmt-p0.1-s10``) as (its name without the seed, the seed)."""
    stem, _, seed = name.rpartition("-s")
    return (stem, int(seed)) if seed.isdigit() else (name, -1)


def final_f1(result: dict, key: str = "f1") -> float:
    return float(result["summary"]["final_eval"][key])


def _student_f1(result: dict) -> float | None:
    if result["method"] == "supervised":
        return final_f1(result)
    student = result.get("student_eval")
    return None if student is None else float(student["f1"])


def table_key(method: str) -> str:
    """The name of a method's column in ``semi.json`` (the supervised run is the baseline)."""
    return "baseline" if method == "supervised" else method


def summarize(results: list[dict], spec: GridSpec) -> dict:
    """The machine-readable table (``benchmarks/results/semi.json``): ``{"fractions":
    {"0.1": {"baseline": [f1 per seed], "qmt": [...], ...}}, "omni": {"labelled_only": [...],
    "qmt_gmf": [...]}, ...}`` with F1 as a fraction."""
    table: dict = {
        "fractions": {},
        "omni": {},
        "ablations": {},
        "strict": {"fractions": {}},
        "by_seed": {},  # fraction -> method -> seed -> F1, for differences paired by seed
        "omni_by_seed": {},  # method -> seed -> F1, likewise for the omni row
        # The same cells scored with the student weights (the baseline has no teacher: its
        # own F1); only cells whose student was scored (``evaluate_student``).
        "student": {
            "fractions": {},
            "omni": {},
            "ablations": {},
            "by_seed": {},
            "omni_by_seed": {},
        },
    }
    for r in results:
        key = f"{r['fraction']:g}"
        if r["setting"] == "semi":
            _add_to_row(table, key, table_key(r["method"]), r)
        elif r["setting"] == "pretrain":
            continue
        elif r["setting"] == "omni":
            name = "labelled_only" if r["method"] == "supervised" else r["method"]
            table["omni"].setdefault(name, []).append(final_f1(r))
            table["omni_by_seed"].setdefault(name, {})[str(r["seed"])] = final_f1(r)
            student = _student_f1(r)
            if student is not None:
                table["student"]["omni"].setdefault(name, []).append(student)
                table["student"]["omni_by_seed"].setdefault(name, {})[str(r["seed"])] = student
        else:
            if abs(r["fraction"] - spec.ablation_fraction) < 1e-9:
                table["ablations"].setdefault(r["variant"], []).append(final_f1(r))
                student = _student_f1(r)
                if student is not None:
                    table["student"]["ablations"].setdefault(r["variant"], []).append(student)
            if r["variant"] in spec.controls:
                _add_to_row(table, key, r["variant"], r)
            else:
                # Also paired by seed with the baseline of the ablation's fraction: every
                # variant continues the same pretrained checkpoint of its seed.
                _add_by_seed(table, key, r["variant"], r)
    table["num_steps"] = spec.num_steps
    table["pretrain_steps"] = spec.pretrain_steps
    return table


def _add_to_row(table: dict, key: str, name: str, result: dict) -> None:
    """One cell into its label fraction's row under ``name``: its F1, strict F1, per-seed F1
    (for the paired differences) and its student's F1."""
    f1 = final_f1(result)
    table["fractions"].setdefault(key, {}).setdefault(name, []).append(f1)
    strict = table["strict"]["fractions"].setdefault(key, {})
    strict.setdefault(name, []).append(final_f1(result, "strict_f1"))
    _add_by_seed(table, key, name, result)
    student = _student_f1(result)
    if student is not None:
        row = table["student"]["fractions"].setdefault(key, {})
        row.setdefault(name, []).append(student)


def _add_by_seed(table: dict, key: str, name: str, result: dict) -> None:
    """A cell's F1, and its student's, by seed (for the paired differences)."""
    seed = str(result["seed"])
    table["by_seed"].setdefault(key, {}).setdefault(name, {})[seed] = final_f1(result)
    student = _student_f1(result)
    if student is not None:
        table["student"]["by_seed"].setdefault(key, {}).setdefault(name, {})[seed] = student


def _cell_text(values: list[float]) -> str:
    if not values:
        return "-"
    median = statistics.median(values)
    if len(values) == 1:
        return f"{100 * median:.1f} (n=1)"  # one seed has no spread to show
    spread = (max(values) - min(values)) / 2
    return f"{100 * median:.1f} ± {100 * spread:.1f} (n={len(values)})"


def paired_differences(
    table: dict,
    reference: str = "baseline",
    omni: bool = False,
    reference_f1: dict[str, float] | None = None,
) -> list[tuple[str, str, list[tuple[str, float]]]]:
    """(fraction, method, [(seed, F1 - reference F1)]) for every method and seed that has a
    ``reference`` cell (a method or ablation of the row) of the same seed; with ``omni``
    the omni row's (its fraction given as "omni", its baseline called labelled_only).
    ``reference_f1`` (row key -> seed -> F1, the omni row's key being "omni") replaces the
    reference cell's own F1, e.g. by its student's."""
    rows = {"omni": table.get("omni_by_seed", {})} if omni else table.get("by_seed", {})
    out = []
    for key in rows if omni else sorted(rows, key=float):
        row = rows[key]
        base = row.get(reference, {}) if reference_f1 is None else reference_f1.get(key, {})
        for method, per_seed in sorted(row.items()):
            if method in ("baseline", "labelled_only", reference):
                continue
            diffs = [
                (seed, f1 - base[seed])
                for seed, f1 in sorted(per_seed.items(), key=lambda item: int(item[0]))
                if seed in base
            ]
            if diffs:
                out.append((key, method, diffs))
    return out


def _seed_text(diffs: list[tuple[str, float]]) -> str:
    return ", ".join(f"s{seed}: {100 * d:+.1f}" for seed, d in diffs)


def _mean_text(diffs: list[tuple[str, float]]) -> str:
    return f"{100 * sum(d for _, d in diffs) / len(diffs):+.1f}"


def _columns(spec: GridSpec) -> tuple[str, ...]:
    """The columns of the per-fraction tables: the methods, then the controls."""
    return spec.methods + spec.controls


def _fraction_rows(fractions: dict, spec: GridSpec) -> list[str]:
    """One markdown row per label fraction: each method's F1 over seeds."""
    return [
        f"| {float(key) * 100:g} % | "
        + " | ".join(_cell_text(fractions[key].get(table_key(m), [])) for m in _columns(spec))
        + " |"
        for key in sorted(fractions, key=float)
    ]


def markdown_tables(table: dict, spec: GridSpec) -> str:
    if spec.pretrain_steps > 0:
        schedule = (
            f"{spec.pretrain_steps} supervised pretraining steps, then {spec.num_steps} "
            "steps per method"
        )
        pairing = (
            "every method of a seed continues the same pretrained checkpoint, so this removes "
            "the pretraining spread"
        )
    else:
        schedule = f"{spec.num_steps} steps per method from a random initialisation"
        pairing = (
            "every method of a seed starts from the same initial weights, so this removes the "
            "spread between seeds"
        )
    lines = [
        "F1 (%) under the standard protocol on the held-out val split; median over seeds ± half "
        f"the range; {schedule}. Cells of other n are medians over other seeds: compare methods "
        "by the paired differences below.",
    ]
    if table["fractions"]:  # an omni-only grid has no fraction rows
        lines += ["", "| labelled | " + " | ".join(_columns(spec)) + " |"]
        lines += ["|---|" + "---|" * len(_columns(spec))]
        lines += _fraction_rows(table["fractions"], spec)
    student = table.get("student", {})
    # Only where some method has a teacher (the baseline's student row is its own F1).
    if any(set(row) - {"baseline"} for row in student.get("fractions", {}).values()):
        lines += [
            "",
            "The same cells scored with the student weights (the numbers above are the EMA "
            "teacher's for qmt, gmf and qmt_gmf):",
            "",
            "| labelled | " + " | ".join(_columns(spec)) + " |",
            "|---|" + "---|" * len(_columns(spec)),
        ]
        lines += _fraction_rows(student["fractions"], spec)
    references = {
        "baseline": f"Difference to the baseline in F1 points, paired by seed ({pairing}):",
        "ema_control": "Difference to ema_control (the baseline's own training with an EMA "
        "teacher, no unlabelled scan): what the unlabelled scans add beyond the averaging:",
    }
    for reference, title in references.items():
        paired = paired_differences(table, reference)
        if not paired:
            continue
        lines += ["", title, "", "| labelled | method | per seed | mean |", "|---|---|---|---|"]
        lines += [
            f"| {float(key) * 100:g} % | {method} | {_seed_text(diffs)} | {_mean_text(diffs)} |"
            for key, method, diffs in paired
        ]
    lines += _against_the_controls_student(table)
    controlled = [
        (key, method, diffs)
        for variant, control in MATCHED_CONTROLS.items()
        for key, method, diffs in paired_differences(table, control)
        if method == variant
    ]
    if controlled:
        lines += [
            "",
            "Difference to each ablation's matched control (the same training without the "
            "unlabelled scans; for qmt_gmf_no_transforms, ema_control with the labelled scans "
            "unaugmented too; for ema_control_restream, ema_control itself, so its row is the "
            "run-to-run noise of one continuation):",
            "",
            "| labelled | method | control | per seed | mean |",
            "|---|---|---|---|---|",
        ]
        lines += [
            f"| {float(key) * 100:g} % | {method} | {MATCHED_CONTROLS[method]} "
            f"| {_seed_text(diffs)} "
            f"| {_mean_text(diffs)} |"
            for key, method, diffs in controlled
        ]
    if table["omni"]:
        lines += [
            "",
            "Omni-supervised (labelled scannet-like, unlabelled arkit-like, test arkit-like):",
            "",
        ]
        lines += ["| method | F1 |", "|---|---|"]
        omni_student = table.get("student", {}).get("omni", {})
        lines += [
            f"| {k} | {_cell_text(v)} (student: {_cell_text(omni_student.get(k, []))}) |"
            for k, v in table["omni"].items()
        ]
        omni_references = {
            "labelled_only": "Omni, difference to labelled_only in F1 points, paired by seed:",
            "supervised_ema": "Omni, difference to supervised_ema (labelled_only's training "
            "with an EMA teacher, no arkit-like scan): what the unlabelled domain adds:",
        }
        for reference, title in omni_references.items():
            paired = paired_differences(table, reference, omni=True)
            if paired:
                lines += ["", title, "", "| method | per seed | mean |", "|---|---|---|"]
                lines += [
                    f"| {method} | {_seed_text(diffs)} | {_mean_text(diffs)} |"
                    for _, method, diffs in paired
                ]
        lines += _omni_against_labelled_only_student(table)
    if table["ablations"]:
        lines += ["", f"Ablations at {spec.ablation_fraction * 100:g} % labels:", ""]
        lines += ["| variant | F1 | student F1 |", "|---|---|---|"]
        ablation_student = table.get("student", {}).get("ablations", {})
        lines += [
            f"| {k} | {_cell_text(v)} | {_cell_text(ablation_student.get(k, []))} |"
            for k, v in table["ablations"].items()
        ]
    return "\n".join(lines) + "\n"


def _control_student_baselines(table: dict) -> dict[str, dict[str, float]]:
    """{fraction key: {seed: F1}} of the EMA control's student, in each row without a
    supervised cell: there that student is the baseline (the supervised training itself)."""
    students = table.get("student", {}).get("by_seed", {})
    return {
        key: students.get(key, {}).get("ema_control", {})
        for key, row in table.get("by_seed", {}).items()
        if "baseline" not in row
    }


def _against_the_controls_student(table: dict) -> list[str]:
    """Markdown lines: each method paired with the EMA control's student, in a fraction row
    without a supervised baseline cell. That student is the baseline's training itself (its
    EMA teacher never feeds back, ``test_supervised_ema_is_the_supervised_student_with_an_
    ema_teacher``), so this is the issue's comparison with the supervised baseline."""
    reference = _control_student_baselines(table)
    paired = [
        (key, method, diffs)
        for key, method, diffs in paired_differences(table, "ema_control", reference_f1=reference)
        if method != "ema_control_restream"  # its own pairing with the control is its noise
    ]
    if not paired:
        return []
    return [
        "",
        "Difference to the supervised baseline (ema_control's student weights: the baseline's "
        "own supervised steps, no EMA), paired by seed:",
        "",
        "| labelled | method | per seed | mean |",
        "|---|---|---|---|",
        *(
            f"| {float(key) * 100:g} % | {m} | {_seed_text(diffs)} | {_mean_text(diffs)} |"
            for key, m, diffs in paired
        ),
    ]


def _omni_against_labelled_only_student(table: dict) -> list[str]:
    """Markdown lines: the omni methods paired with supervised_ema's student, for a grid
    without a labelled_only cell. That student is labelled_only's training itself (its EMA
    teacher never feeds back, ``test_supervised_ema_is_the_supervised_student_with_an_
    ema_teacher``), so this is the comparison with the labelled domain alone over the same
    steps.
    """
    if "labelled_only" in table["omni_by_seed"]:
        return []
    student = table["student"].get("omni_by_seed", {}).get("supervised_ema", {})
    paired = paired_differences(table, "supervised_ema", omni=True, reference_f1={"omni": student})
    if not paired:
        return []
    return [
        "",
        "Omni, difference to labelled-only training (supervised_ema's student weights: the "
        "same supervised steps on the labelled domain, no EMA):",
        "",
        "| method | per seed | mean |",
        "|---|---|---|",
        *(f"| {m} | {_seed_text(diffs)} | {_mean_text(diffs)} |" for _, m, diffs in paired),
    ]


#: The plot's name for the EMA control's student where a row has no supervised cell: that
#: student is the supervised training itself (``_control_student_baselines``).
CONTROL_STUDENT_BASELINE = "baseline (ema_control student)"


def common_seed_medians(table: dict, spec: GridSpec) -> dict[str, tuple[int, dict[str, float]]]:
    """Per label fraction: (n, {method: median F1 over the n seeds that every method of the
    row has}), with each control that ran on those n seeds too, and, in a row without a
    supervised cell, the EMA control's student as the baseline. A median over other seeds
    than its neighbours' compares seeds, not methods: the pretrained checkpoints of two
    seeds differ by up to 12 points at 10 %."""
    out = {}
    control_students = _control_student_baselines(table)
    for key, row in table.get("by_seed", {}).items():
        per_method = {m: row[table_key(m)] for m in spec.methods if row.get(table_key(m))}
        if not per_method:
            continue
        seeds = set.intersection(*(set(v) for v in per_method.values()))
        if seeds:
            per_method |= {c: row[c] for c in spec.controls if seeds <= set(row.get(c, {}))}
            control_student = control_students.get(key, {})
            if seeds <= set(control_student):  # seeds is not empty here
                per_method[CONTROL_STUDENT_BASELINE] = control_student
            medians = {m: statistics.median(v[s] for s in seeds) for m, v in per_method.items()}
            out[key] = (len(seeds), medians)
    return out


def plot_fractions(table: dict, spec: GridSpec, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = common_seed_medians(table, spec)
    fractions = sorted(rows, key=float)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method in (*_columns(spec), CONTROL_STUDENT_BASELINE):
        keys = [k for k in fractions if method in rows[k][1]]
        if keys:
            xs = [100 * float(k) for k in keys]
            style = "--" if method in spec.controls else "-"
            ys = [100 * rows[k][1][method] for k in keys]
            ax.plot(xs, ys, style, marker="o", label=method)
    for key in fractions:
        ax.annotate(
            f"n={rows[key][0]}",
            (100 * float(key), 0),
            xycoords=("data", "axes fraction"),
            xytext=(0, 3),
            textcoords="offset points",
            ha="center",
            fontsize=7,
        )
    ax.margins(y=0.12)  # room under the lowest point for the n= labels
    # Log scale: the paper's fractions (5 to 100 %) spread evenly.
    ax.set_xscale("log")
    ax.set_xticks([100 * float(k) for k in fractions], [f"{100 * float(k):g}" for k in fractions])
    ax.minorticks_off()
    ax.set_xlabel("labelled scans (%)")
    ax.set_ylabel("F1 (%)")
    ax.set_title("median over the seeds each row's methods share (n)", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(out: Path, spec: GridSpec, results_dir: Path) -> dict:
    table = summarize(load_results(out), spec)
    results_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomically(results_dir / "semi.json", json.dumps(table, indent=2))
    write_text_atomically(results_dir / "semi.md", markdown_tables(table, spec))
    if table["fractions"]:
        plot_fractions(table, spec, results_dir / "semi_f1_vs_fraction.png")
    return table
