"""Collection that scales: frames/s and updates/s of the training loop with K collector processes.

    python bench/workers.py                          # quick's training, 10,000 frames, K = 1 and 2
    python bench/workers.py --workers 1 2 4 --frames 20000
    python bench/workers.py --collector ray --workers 2   # TorchRL's Ray collector on a local cluster

Runs ``recipes/multitask_ddqn.py`` (``--preset``, oracle aids on: guided exploration and the
margin loss read the environment's :class:`omnidrl.envs.OracleLabels`) for ``--frames`` frames
with each K, one torch thread per process, and reads the loop's throughput from its
``metrics.json``: frames per second spent waiting for the collector (``frames_per_s``) and
updates per second spent updating (``updates_per_s``), and the wall-clock of the loop (the
final evaluation runs on 6 test images only). Every
process shares this machine's cores: K workers plus the learner. Prints a Markdown table and
writes it with the raw numbers to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--collector", choices=("multiprocess", "ray"), default="multiprocess")
    p.add_argument("--preset", default="quick")
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="logs/bench-workers")
    args = p.parse_args(argv)
    if min(args.workers) < 1 or args.frames < 1:
        p.error("--workers and --frames must be >= 1")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k in args.workers:
        run = out / f"{args.collector}-k{k}"
        cmd = [sys.executable, str(REPO / "recipes/multitask_ddqn.py"), "--preset", args.preset, "--frames", str(args.frames),
               "--workers", str(k), "--collector", args.collector, "--seed", str(args.seed), "--threads", "1",
               "--set", "eval_every=0", "--eval-images", "6", "--out", str(run), "--overwrite", "--no-progress"]
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"})
        m = json.loads((run / "metrics.json").read_text())
        rows.append({"workers": k, "frames": m["train_steps"], "updates": m["updates"], "frames_per_s": m["frames_per_s"],
                     "updates_per_s": m["updates_per_s"], "collect_seconds": m["collect_seconds"],
                     "update_seconds": m["update_seconds"], "train_seconds": m["train_seconds"]})
    lines = [f"`{args.preset}`, {args.frames} frames, {args.collector} collector, {os.cpu_count()} cores "
             f"({platform.processor() or platform.machine()}), one torch thread per process", "",
             "| K | frames/s while collecting | updates/s while updating | loop frames/s (wall) | collect s | update s | train s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['workers']} | {r['frames_per_s']:.0f} | {r['updates_per_s']:.1f} | "
                     f"{r['frames'] / r['train_seconds']:.0f} | {r['collect_seconds']:.0f} | {r['update_seconds']:.0f} | "
                     f"{r['train_seconds']:.0f} |")
    table = "\n".join(lines)
    print(table)
    (out / f"workers-{args.collector}.md").write_text(table + "\n")
    (out / f"workers-{args.collector}.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
