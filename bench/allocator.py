"""The training loop with glibc's allocator as it comes and with freed memory kept (omnidrl.memory).

    python bench/allocator.py                       # general, 12,000 frames, each setting twice, alternating
    python bench/allocator.py --frames 20000 --repeats 3

Runs ``recipes/multitask_ddqn.py --preset general`` (the main job) for ``--frames`` frames,
one torch thread, with ``OMNIDRL_MALLOC=default`` (glibc as it comes) and without it (freed
blocks kept for reuse: :func:`omnidrl.memory.reuse_freed_memory`), the two settings
alternating ``--repeats`` times so a machine that slows or speeds meanwhile touches both
alike. From each run's ``metrics.json``: updates per second while updating, frames per
second while collecting and the training seconds; from the kernel, the run's minor page
faults (``getrusage`` of the finished child, start-up included); and whether its checkpoint's tensors equal
those of the first run (they should: the setting changes no arithmetic). Prints a Markdown
table and writes it with the raw numbers to ``--out``. Run it alone: the two settings'
difference (about 5 % of an update here) is less than a second job beside it takes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
from pathlib import Path

import torch

from omnidrl.checkpoint import state_tensors

REPO = Path(__file__).resolve().parents[1]
SETTINGS = {"as it comes": "default", "freed memory kept": "reuse"}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="general")
    p.add_argument("--frames", type=int, default=12_000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="logs/bench-allocator")
    args = p.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        p.error("--frames and --repeats must be >= 1")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows, first = [], None
    clean = {k: v for k, v in os.environ.items() if k != "OMNIDRL_MALLOC" and not k.startswith("MALLOC_")}
    for repeat in range(args.repeats):
        for label, value in SETTINGS.items():
            run = out / f"{value}-{repeat}"
            cmd = [sys.executable, str(REPO / "recipes/multitask_ddqn.py"), "--preset", args.preset, "--frames", str(args.frames),
                   "--seed", str(args.seed), "--threads", "1", "--set", "eval_every=0", "--eval-images", "6",
                   "--out", str(run), "--overwrite", "--no-progress"]
            print(f"$ OMNIDRL_MALLOC={value}", " ".join(cmd), flush=True)
            faults = resource.getrusage(resource.RUSAGE_CHILDREN).ru_minflt
            subprocess.run(cmd, check=True, cwd=REPO, env={**clean, "OMP_NUM_THREADS": "1", "OMNIDRL_MALLOC": value},
                           stdout=subprocess.DEVNULL)
            faults = resource.getrusage(resource.RUSAGE_CHILDREN).ru_minflt - faults
            m = json.loads((run / "metrics.json").read_text())
            state = state_tensors(torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=True))
            first = first or state
            same = first.keys() == state.keys() and all(torch.equal(first[k], state[k]) for k in first)
            rows.append({"setting": label, "repeat": repeat, "updates": m["updates"], "updates_per_s": m["updates_per_s"],
                         "frames_per_s": m["frames_per_s"], "train_seconds": m["train_seconds"], "minor_faults": faults,
                         "identical_to_first": same})
    lines = [f"`{args.preset}`, {args.frames} frames ({rows[0]['updates']} updates), {os.cpu_count()} cores "
             f"({platform.processor() or platform.machine()}), one torch thread, the settings alternating", "",
             "| allocator | runs | updates/s while updating (each run) | frames/s while collecting | train s | minor faults (the run) | "
             "checkpoint equal to the first run's |", "|---|---|---|---|---|---|---|"]
    for label in SETTINGS:
        mine = [r for r in rows if r["setting"] == label]
        med = lambda key: statistics.median(r[key] for r in mine)  # noqa: E731
        each = ", ".join(f"{r['updates_per_s']:.2f}" for r in mine)
        lines.append(f"| {label} | {len(mine)} | {med('updates_per_s'):.2f} ({each}) | "
                     f"{med('frames_per_s'):.0f} | {med('train_seconds'):.0f} | {med('minor_faults') / 1e6:.2f} M | "
                     f"{'yes' if all(r['identical_to_first'] for r in mine) else 'no'} |")
    table = "\n".join(lines)
    print(table)
    (out / "allocator.md").write_text(table + "\n")
    (out / "allocator.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
