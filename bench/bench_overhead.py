"""What Litee costs the PPO examples in steps/s: the same run with and without the bonus.

Each example runs `--repeats` times with `--litee off` and with its default
preset, alternating, one run at a time (so both variants see the same machine
load), at a budget long enough to include several PPO updates. A run's
steps/s is the last figure of its curve (steps over wall time, updates
included). The cost is the paired ratio litee / off - 1 of each repeat, mean
and 95% CI (Student t).

    python bench/bench_overhead.py              # both PPO examples, 6 repeats
    python bench/bench_overhead.py --repeats 3 --examples ppo_sparse
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

RUNS = {
    "ppo_continuous": ["--env-id", "Swimmer-v5", "--total-timesteps", "30720"],
    "ppo_sparse": ["--env-id", "MiniGrid-DoorKey-8x8-v0", "--total-timesteps", "81920"],
}

T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def steps_per_second(example: str, litee: list[str], folder: Path) -> float:
    command = [sys.executable, str(ROOT / "examples" / f"{example}.py"), *RUNS[example], *litee]
    subprocess.run([*command, "--output", str(folder), "--no-progress"], check=True, capture_output=True)
    with open(folder / "curve.csv") as f:
        return float(list(csv.DictReader(f))[-1]["sps"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--examples", nargs="+", choices=sorted(RUNS), default=sorted(RUNS))
    args = parser.parse_args()
    print(f"{'example':<16} {'off steps/s':>12} {'litee steps/s':>14} {'cost ± 95% CI':>16}")
    with tempfile.TemporaryDirectory() as scratch:
        for example in args.examples:
            off, on = [], []
            for repeat in range(args.repeats):
                off.append(steps_per_second(example, ["--litee", "off"], Path(scratch) / f"{example}-off-{repeat}"))
                on.append(steps_per_second(example, [], Path(scratch) / f"{example}-on-{repeat}"))
            cost = np.array(on) / np.array(off) - 1
            pairs = ", ".join(f"{a:,.0f}/{b:,.0f}" for a, b in zip(on, off))
            print(f"  {example} repeats, litee/off steps/s: {pairs}", flush=True)
            half = T95.get(len(cost) - 1, 1.96) * cost.std(ddof=1) / math.sqrt(len(cost)) if len(cost) > 1 else math.nan
            print(
                f"{example:<16} {np.mean(off):>12,.0f} {np.mean(on):>14,.0f} {cost.mean():>+9.1%} ± {half:.1%}",
                flush=True,
            )


if __name__ == "__main__":
    main()
