"""The example recipes (recipes/examples/): each trains with the smoke preset, and its checkpoint is
evaluated by recipes/evaluate.py and run by recipes/detect.py naming nothing but the checkpoint."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = ("residual_qnet", "prioritized_replay", "egreedy")
TIMEOUT = 900
NET = {"residual_qnet": "ResidualQNet", "prioritized_replay": "MultiTaskNet", "egreedy": "MultiTaskNet"}


def start(script: Path, *args, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, str(script), *map(str, args)], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen) -> subprocess.CompletedProcess:
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    res = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    assert res.returncode == 0 and "Traceback" not in res.stderr, f"{proc.args} failed:\n{res.stderr[-3000:]}"
    return res


@pytest.fixture(scope="module")
def trained(tmp_path_factory, write_tiny_dataset):
    base = tmp_path_factory.mktemp("examples")
    data = write_tiny_dataset(base / "tiny")
    procs = {name: start(REPO / "recipes" / "examples" / f"{name}.py", "--preset", "smoke", "--data", data, "--no-progress",
                         "--out", base / name, "--set", "no_undo=true", "--set", "cls_start_crops=12", cwd=base)
             for name in EXAMPLES}
    for proc in procs.values():
        finish(proc)
    return base, data


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_trains_and_its_checkpoint_evaluates_and_detects(trained, name):
    base, data = trained
    ckpt = base / name / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=True)
    assert state["network"]["class"].endswith(":" + NET[name]) and state["training"]["frames"] == 96
    if name == "residual_qnet":  # defined in the example file: the checkpoint names the file
        assert Path(state["network"]["file"]) == (REPO / "recipes" / "examples" / "residual_qnet.py").resolve()
    evaluate = start(REPO / "recipes" / "evaluate.py", "--checkpoint", ckpt, "--no-record", cwd=base)
    detect = start(REPO / "recipes" / "detect.py", "--checkpoint", ckpt, "--data", data, "--no-record", "--no-progress",
                   "--out", base / f"detect-{name}", cwd=base)
    res = finish(evaluate)
    assert f"| {name} ({NET[name]}, omni) |" in res.stdout
    metrics = json.loads((base / name / "eval_metrics.json").read_text())
    assert metrics["images"] == 1 and metrics["train_steps"] == 96
    finish(detect)
    assert json.loads((base / f"detect-{name}" / "metrics.json").read_text())["frames"] == 1


def test_the_omnidrl_command_runs_the_recipes(tmp_path, write_tiny_dataset):
    """``omnidrl <subcommand>`` (``[project.scripts]``) is the recipe of that job with the same options."""
    data = write_tiny_dataset(tmp_path / "tiny")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = lambda *args: subprocess.run([sys.executable, "-m", "omnidrl", *map(str, args)], capture_output=True, text=True,  # noqa: E731
                                       cwd=tmp_path, env=env, timeout=TIMEOUT)
    res = run("--help")
    assert res.returncode == 0 and "train, ddqn, caicedo, evaluate, detect, refine, verify, make-dataset" in res.stdout
    res = run("evaluate", "--policy", "oracle", "--preset", "smoke", "--data", data, "--no-record", "--out", tmp_path / "oracle")
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((tmp_path / "oracle" / "metrics.json").read_text())["correct_pct"] == 100.0
    res = run("nope")
    assert res.returncode != 0 and "unknown subcommand 'nope'" in res.stderr
