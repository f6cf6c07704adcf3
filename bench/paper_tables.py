"""Reproduce the paper's three tables on our benchmark: run every method, then tabulate.

    python bench/paper_tables.py                          # quick preset, seeds 0 1, synth-921
    python bench/paper_tables.py --seeds 0 1 2 --jobs 2   # two runs at a time (one core each)
    python bench/paper_tables.py --tables-only            # tabulate the runs already there
    python bench/paper_tables.py --dry-run                # print the commands it would run

Every method is run by its recipe into ``<runs>/<method>-s<seed>/`` (default ``logs/paper``)
and scored by the same evaluation code; a run whose ``metrics.json`` exists is not run
again, so an interrupted reproduction continues where it stopped. Methods:

=================  ======================================================================
``ours``           ``recipes/multitask_ddqn.py`` (multi-task Double DQN, world boxes)
``dqn``            ``recipes/ddqn.py`` (the same without the classification branch)
``sota``           ``recipes/caicedo.py`` (Caicedo & Lazebnik on the distorted image)
``sotau``          ``recipes/caicedo.py --unwarp`` (the same on the unwarped panorama)
``hog``            ``recipes/hog.py --mode distorted`` (OpenCV's HOG people detector, distorted image)
``hogu``           ``recipes/hog.py --mode panorama`` (HOG on the unwarped panorama)
``exhaustive``     ``recipes/exhaustive.py`` (ours' classifier over a dense grid of boxes)
``oracle``         ``recipes/evaluate.py --policy oracle`` (the greedy IoU oracle, a bound)
=================  ======================================================================

The learned methods run once per seed; HOG and the oracle are deterministic and run once;
the exhaustive search runs on each seed's ``ours`` checkpoint. Writes ``paper_tables.md``
and ``paper_tables.json`` (the tables as mean ± std over seeds, every run's metrics, the
seeds, preset, machine and wall-clock) into ``<runs>``:

- Table I, position errors of the triggered box (RMSE and std of ρ and β);
- Table II, DQN only against multi-task (avg steps, avg IoU, correct %, training steps);
- Table III, every method (the same columns plus detections/s and network evaluations).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes"

# method -> (label, recipe, extra arguments, learned: runs once per seed)
METHODS = {
    "ours": ("Multi-task (ours)", "multitask_ddqn.py", [], True),
    "dqn": ("DQN only", "ddqn.py", [], True),
    "sota": ("Caicedo, distorted (SotA)", "caicedo.py", [], True),
    "sotau": ("Caicedo, unwarped (SotAU)", "caicedo.py", ["--unwarp"], True),
    "hog": ("HOG, distorted", "hog.py", ["--mode", "distorted", "--no-progress"], False),
    "hogu": ("HOG, unwarped", "hog.py", ["--mode", "panorama", "--no-progress"], False),
    "exhaustive": ("Exhaustive search (ours' classifier)", "exhaustive.py", [], True),
    "oracle": ("Greedy IoU oracle (bound)", "evaluate.py", ["--policy", "oracle"], False),
}
TRAINED = ("ours", "dqn", "sota", "sotau")

# the paper's own figures (its 921-image lab dataset), for reference in the tables
PAPER = {
    "dqn": {"avg_steps": 27.85, "avg_iou": 0.623, "correct_pct": 71.3, "train_steps": 1.306e6,
            "rmse_rho": 0.6748, "rmse_beta": 0.0875, "std_rho": 0.4097, "std_beta": 0.0837},
    "ours": {"avg_steps": 21.39, "avg_iou": 0.718, "correct_pct": 86.5, "train_steps": 0.936e6,
             "rmse_rho": 0.5541, "rmse_beta": 0.0316, "std_rho": 0.5506, "std_beta": 0.0318},
    "sota": {"avg_steps": 62.65, "avg_iou": 0.385, "correct_pct": 83.9, "train_steps": 0.975e6},
    "sotau": {"avg_steps": 28.46, "correct_pct": 77.2, "train_steps": 1.385e6},
    "hog": {"avg_iou": 0.608, "correct_pct": 28.6},  # the paper's Faster R-CNN rows
    "hogu": {"correct_pct": 68.6},
}

PAPER_LABELS = {"hog": "Faster R-CNN, distorted", "hogu": "Faster R-CNN, unwarped"}

TABLE_I = [("rmse_rho", "RMSE ρ (m)", "{:.3f}"), ("std_rho", "std ρ (m)", "{:.3f}"),
           ("rmse_beta", "RMSE β (rad)", "{:.4f}"), ("std_beta", "std β (rad)", "{:.4f}")]
TABLE_II = [("avg_steps", "avg steps", "{:.2f}"), ("avg_iou", "avg IoU", "{:.3f}"), ("correct_pct", "correct %", "{:.1f}"),
            ("train_steps", "training steps", "{:.3g}"), ("train_seconds", "train s", "{:.0f}")]
TABLE_III = TABLE_II[:4] + [("detections_per_s", "detections/s", "{:.1f}"), ("net_evals_per_image", "net evals / image", "{:.0f}")]


def run_dir(runs: Path, method: str, seed: int | None) -> Path:
    return runs / (method if seed is None else f"{method}-s{seed}")


def command(method: str, seed: int | None, args, runs: Path) -> list[str]:
    _, recipe, extra, _ = METHODS[method]
    out = run_dir(runs, method, seed)
    cmd = [sys.executable, str(RECIPES / recipe), *extra, "--data", args.data, "--out", str(out)]
    if method in TRAINED:
        cmd += ["--preset", args.preset, "--seed", str(seed), "--no-progress"]
    elif method == "exhaustive":
        cmd += ["--checkpoint", str(run_dir(runs, "ours", seed) / "checkpoint.pt"), "--images", str(args.exhaustive_images), "--no-progress"]
    elif method == "oracle":
        cmd += ["--preset", args.preset, "--no-record"]
    return cmd


def jobs_for(args, runs: Path) -> list[tuple[str, int | None]]:
    todo = []
    for method in args.methods:
        learned = METHODS[method][3]
        for seed in (args.seeds if learned else [None]):
            todo.append((method, seed))
    return todo


def run_one(method: str, seed: int | None, args, runs: Path, finished: dict) -> tuple[str, int | None, float, int]:
    """Run one method (``finished`` maps pending jobs to events set when they end)."""
    out = run_dir(runs, method, seed)
    try:
        if (out / "metrics.json").is_file():
            return method, seed, 0.0, 0
        if method == "exhaustive":  # needs its seed's ours checkpoint
            if ("ours", seed) in finished:
                finished[("ours", seed)].wait()
            if not (run_dir(runs, "ours", seed) / "checkpoint.pt").is_file():
                print(f"  exhaustive seed {seed}: skipped, no ours checkpoint in {run_dir(runs, 'ours', seed)}")
                return method, seed, 0.0, 2
        out.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
        start = time.time()
        with open(out / "run.log", "w") as log:
            rc = subprocess.call(command(method, seed, args, runs), cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        return method, seed, time.time() - start, rc
    finally:
        if (method, seed) in finished:
            finished[(method, seed)].set()


def metrics_of(runs: Path, method: str, seed: int | None) -> dict | None:
    out = run_dir(runs, method, seed)
    for name in ("metrics.json", "eval_metrics.json"):
        path = out / name
        if path.is_file():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                sys.exit(f"error: {path} is not valid JSON ({exc})")
    return None


EMPTY = {"mean": None, "std": None, "n": 0}


def summary(values: list[float]) -> dict:
    vals = [v for v in values if isinstance(v, (int, float)) and v is not None and math.isfinite(v)]
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": statistics.mean(vals), "std": statistics.stdev(vals) if len(vals) > 1 else 0.0, "n": len(vals)}


def fmt_cell(s: dict, fmt: str) -> str:
    if s["mean"] is None:
        return "–"
    return fmt.format(s["mean"]) + (f" ± {fmt.format(s['std'])}" if s["n"] > 1 else "")


def table(title: str, methods: list[str], columns, results: dict, with_paper: bool = True) -> str:
    lines = [f"**{title}**", "", "| method | runs | " + " | ".join(c[1] for c in columns) + " |",
             "|---" * (len(columns) + 2) + "|"]
    for m in methods:
        if m not in results:
            continue
        r = results[m]
        lines.append(f"| {METHODS[m][0]} | {r['n']} | " + " | ".join(fmt_cell(r["summary"].get(k, EMPTY), f) for k, _, f in columns) + " |")
        if with_paper and m in PAPER:
            cells = [f.format(PAPER[m][k]) if k in PAPER[m] else "–" for k, _, f in columns]
            lines.append(f"| *paper: {PAPER_LABELS.get(m, METHODS[m][0])}* | – | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine() -> dict:
    import torch

    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "torch": torch.__version__, "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, default=REPO / "logs" / "paper", help="folder of the runs and the tables")
    p.add_argument("--data", default="synth-921")
    p.add_argument("--preset", default="quick")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--exhaustive-images", type=int, default=0, help="the exhaustive search on the first N test images only (0: all)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (each with --threads torch threads)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--tables-only", action="store_true", help="do not run anything; tabulate what is there")
    p.add_argument("--dry-run", action="store_true", help="print the commands that would run, and stop")
    args = p.parse_args(argv)
    if args.jobs < 1 or args.threads < 1:
        p.error("--jobs and --threads must be >= 1")
    runs = args.runs
    todo = jobs_for(args, runs)
    # trained runs first (the exhaustive search needs ours' checkpoints), deterministic baselines last
    todo.sort(key=lambda j: (j[0] == "exhaustive", j[0] not in TRAINED))
    pending = [j for j in todo if not (run_dir(runs, *j) / "metrics.json").is_file()]
    if args.dry_run:
        for method, seed in pending:
            print(" ".join(command(method, seed, args, runs)))
        return {}
    started = time.time()
    if not args.tables_only and pending:
        print(f"{len(pending)} run(s) to do, {args.jobs} at a time; logs in {runs}/<run>/run.log")
        finished = {j: threading.Event() for j in pending}
        with ThreadPoolExecutor(args.jobs) as pool:
            for method, seed, seconds, rc in pool.map(lambda j: run_one(*j, args, runs, finished), pending):
                status = "ok" if rc == 0 else f"FAILED (exit {rc}; see {run_dir(runs, method, seed)}/run.log)"
                print(f"  {method}{'' if seed is None else f' seed {seed}'}: {status}, {seconds:.0f} s", flush=True)

    results = {}
    for method in args.methods:
        seeds = args.seeds if METHODS[method][3] else [None]
        found = [(s, m) for s in seeds if (m := metrics_of(runs, method, s)) is not None]
        if not found:
            continue
        keys = {k for _, m in found for k, v in m.items() if isinstance(v, (int, float))}
        results[method] = {"n": len(found), "seeds": [s for s, _ in found],
                           "summary": {k: summary([m.get(k) for _, m in found]) for k in keys},
                           "runs": {str(s): m for s, m in found}}
    if not results:
        sys.exit(f"error: no run in {runs} has a metrics.json yet (run without --tables-only)")
    md = "\n\n".join([
        table("Table I: position errors of the triggered box (synth-921 test split)", ["dqn", "ours", "oracle"], TABLE_I, results),
        table("Table II: DQN only against multi-task", ["dqn", "ours"], TABLE_II, results),
        table("Table III: every method", list(METHODS), TABLE_III, results),
    ])
    info = {"data": args.data, "preset": args.preset, "seeds": args.seeds, "machine": machine(),
            "wall_seconds_this_call": time.time() - started,
            "train_seconds_total": sum(m.get("train_seconds", 0) or 0 for r in results.values() for m in r["runs"].values())}
    footer = (f"\n\n{args.data}, preset `{args.preset}`, seeds {args.seeds}; mean ± std over the runs of each method. "
              f"Machine: {info['machine']['platform']}, {info['machine']['cpus']} CPUs, torch {info['machine']['torch']}"
              f"{', ' + info['machine']['cuda'] if info['machine']['cuda'] else ''}. Paper rows: its own dataset "
              "(its detector rows are Faster R-CNN; ours are HOG).\n")
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "paper_tables.md").write_text(md + footer)
    (runs / "paper_tables.json").write_text(json.dumps({"info": info, "results": results}, indent=2, default=str))
    print(md + footer)
    print(f"wrote {runs}/paper_tables.md and paper_tables.json")
    return results


if __name__ == "__main__":
    main()
