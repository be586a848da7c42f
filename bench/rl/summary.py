"""The study at a glance: for every task with runs on disk, each variant's final return against
no bonus (`off`) and against E3B, one row a task, from the same runs and the same statistics as
each task's results.md (bench/rl/run.py).

A cell is the difference of final returns +- its 95% CI (Welch), and names the verdict only when
the interval excludes 0: "gain" or "loss". Only variants with at least five seeds appear (fewer is
a pilot; see the task's results.md); a blank cell is a variant not run to five seeds there.

    python bench/rl/summary.py            # every task under bench/rl/results
    python bench/rl/summary.py --results DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from run import BAND_SEEDS, RESULTS, TASKS, compare, final_returns, load


def cell(variant: np.ndarray, baseline: np.ndarray) -> str:
    difference, verdict = compare(variant, baseline)
    return difference + ("" if verdict == "no clear difference" else f" **{verdict}**")


def table(title: str, baseline: str, finals: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """One row per task that has `baseline`; one column per variant any such task compares with it."""
    rows = {task: variants for task, variants in finals.items() if baseline in variants}
    columns = list(dict.fromkeys(v for variants in rows.values() for v in variants if v != baseline))
    if not columns:
        return []
    lines = [
        f"**{title}** (difference of final returns ± 95% CI)",
        "",
        f"| task (budget) | {baseline}'s final return | " + " | ".join(columns) + " |",
        "|---" * (len(columns) + 2) + "|",
    ]
    for task, variants in rows.items():
        base = variants[baseline]
        cells = [cell(variants[v], base) if v in variants else "" for v in columns]
        budget = f"{TASKS[task]['budget']:,}"
        lines.append(f"| {task} ({budget}) | {base.mean():.3g} | " + " | ".join(cells) + " |")
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=RESULTS, help="the folder holding each task's folder")
    args = parser.parse_args()
    finals = {}
    for name, task in TASKS.items():
        loaded = load(task, args.results / name)
        kept = {v: final_returns(task, runs) for v, runs in loaded.items() if len(runs.seeds) >= BAND_SEEDS}
        if "off" in kept and len(kept) > 1:
            finals[name] = kept
    lines = table("Against no bonus", "off", finals) + table("Against E3B", "e3b", finals)
    print("\n".join(lines) if lines else f"no task under {args.results} has five seeds of off and a bonus")


if __name__ == "__main__":
    main()
