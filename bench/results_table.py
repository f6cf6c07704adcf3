"""Gather the ``metrics.json`` of training runs into the README's results table.

    python bench/results_table.py logs/multitask_ddqn-quick-s0 logs/ddqn-quick-s0 ...

Prints a Markdown table (one row per run, then mean ± std per method when a method has
several seeds) with the paper's columns, position errors, training frames and wall-clock.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

COLUMNS = [
    ("avg_steps", "avg steps", "{:.2f}"),
    ("avg_iou", "avg IoU", "{:.3f}"),
    ("correct_pct", "correct %", "{:.1f}"),
    ("rmse_rho", "RMSE ρ (m)", "{:.3f}"),
    ("rmse_beta", "RMSE β (rad)", "{:.3f}"),
    ("train_steps", "train frames", "{:.0f}"),
    ("updates", "updates", "{:.0f}"),
    ("train_seconds", "train s", "{:.0f}"),
    ("detections_per_s", "det/s", "{:.1f}"),
]


def load(run: Path) -> dict:
    path = run / "metrics.json" if run.is_dir() else run
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        sys.exit(f"error: no metrics.json at {path}")
    except json.JSONDecodeError as exc:
        sys.exit(f"error: {path} is not valid JSON ({exc})")


def cell(value, fmt: str) -> str:
    return "–" if value is None else fmt.format(value)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders (or metrics.json files)")
    p.add_argument("--label", action="append", default=[], help="LABEL=RUN_PREFIX to name methods (default: network/env)")
    args = p.parse_args(argv)
    labels = dict(item.split("=", 1) for item in args.label)
    rows, groups = [], defaultdict(list)
    for run in args.runs:
        m = load(run)
        name = next((lab for lab, prefix in labels.items() if run.name.startswith(prefix)), f"{m.get('network')} / {m.get('env')}")
        rows.append((name, run.name, m))
        groups[name].append(m)
    head = "| method | run | seed | " + " | ".join(c[1] for c in COLUMNS) + " |"
    print(head)
    print("|" + "---|" * (3 + len(COLUMNS)))
    for name, run, m in rows:
        print(f"| {name} | {run} | {m.get('seed', '–')} | " + " | ".join(cell(m.get(k), f) for k, _, f in COLUMNS) + " |")
    multi = {n: ms for n, ms in groups.items() if len(ms) > 1}
    if multi:
        print()
        print("| method | seeds | " + " | ".join(c[1] for c in COLUMNS[:5]) + " |")
        print("|" + "---|" * (2 + 5))
        for name, ms in multi.items():
            cells = []
            for key, _, fmt in COLUMNS[:5]:
                vals = [m[key] for m in ms if m.get(key) is not None]
                cells.append(f"{fmt.format(statistics.mean(vals))} ± {fmt.format(statistics.stdev(vals))}" if len(vals) > 1 else "–")
            print(f"| {name} | {len(ms)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
