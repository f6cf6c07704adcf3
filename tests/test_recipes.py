"""Smoke runs of the recipes as subprocesses on a tiny hand-drawn dataset (4 images of 96 x 96).

The independent runs start together when the module's first test asks for one, so their
interpreter start-ups overlap; each test then waits for the run it checks.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from omnidrl.checkpoint import state_tensors


REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes"
METRIC_KEYS = {"avg_steps", "avg_iou", "correct_pct", "rmse_rho", "rmse_beta", "std_rho", "std_beta", "train_steps", "detections_per_s"}
# preset overrides of the multitask run: the classifier's start crops, the labelling oracle's trigger level, the episode rules
# and a learning-rate decay (which the resumed run continues on its own, longer plan)
OVERRIDES = ("--set", "cls_start_crops=12", "--set", "expert_trigger_iou=0.75", "--set", "cls_flip=true", "--set", "no_undo=true",
             "--set", "reward_iou=0.7", "--set", "lr_end=0.5", "--set", "lr_decay_from=0.25")
TIMEOUT = 900  # seconds per subprocess; a smoke run takes a few seconds, far more on a loaded machine


class Runs:
    """Recipe subprocesses by name: started in the background, waited for on demand."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd
        self.procs: dict[str, subprocess.Popen] = {}
        self.results: dict[str, subprocess.CompletedProcess] = {}

    def start(self, name: str, script: str, *args, background: bool = False, env: dict | None = None) -> None:
        """Run ``recipes/script args`` (``env``: variables added to the environment); ``background`` runs yield the
        CPU to the others (nice 10)."""
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1", **(env or {}))
        cmd = [sys.executable, str(RECIPES / script), *map(str, args)]
        nice = (lambda: os.nice(10)) if background and hasattr(os, "nice") else None
        self.procs[name] = subprocess.Popen(cmd, cwd=self.cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                            text=True, preexec_fn=nice)

    def result(self, name: str) -> subprocess.CompletedProcess:
        if name not in self.results:
            proc = self.procs[name]
            try:
                out, err = proc.communicate(timeout=TIMEOUT)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
                pytest.fail(f"{name} ran longer than {TIMEOUT} s\n{err[-3000:]}")
            self.results[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
        return self.results[name]

    def ok(self, name: str) -> subprocess.CompletedProcess:
        res = self.result(name)
        assert res.returncode == 0, f"{name} failed (exit {res.returncode}):\n{res.stderr[-4000:]}"
        assert "Traceback" not in res.stderr
        return res

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


@pytest.fixture(scope="module")
def runs(tmp_path_factory, write_tiny_dataset):
    base = tmp_path_factory.mktemp("recipes")
    data = write_tiny_dataset(base / "tiny")
    r = Runs(base)
    r.base, r.data = base, data
    smoke = ("--preset", "smoke", "--data", data, "--no-progress")
    # the multitask run doubles as the first half of the resume test: the critical path, at full priority
    r.start("multitask", "multitask_ddqn.py", *smoke, "--frames", 48, "--out", base / "multitask", *OVERRIDES)
    r.start("ddqn", "ddqn.py", *smoke, "--frames", 16, "--out", base / "ddqn", "--set", "n_steps=3",
            "--set", "augment=photometric-lean", background=True)
    r.start("caicedo", "caicedo.py", *smoke, "--frames", 16, "--out", base / "caicedo", background=True)
    three_tests = write_tiny_dataset(base / "tiny-3-test", train=1)  # one training image, three test images
    r.start("eval_images", "ddqn.py", "--preset", "smoke", "--data", three_tests, "--no-progress", "--frames", 16,
            "--eval-images", 2, "--out", base / "eval_images", background=True)
    r.start("caicedo_unwarp", "caicedo.py", *smoke, "--frames", 16, "--unwarp", "--out", base / "caicedo_unwarp", background=True)
    r.start("oracle", "evaluate.py", "--policy", "oracle", "--preset", "smoke", "--data", data, "--out", base / "oracle", background=True)
    garbage = base / "garbage" / "checkpoint.pt"
    garbage.parent.mkdir()
    garbage.write_bytes(b"this is not a checkpoint")
    r.start("bad_checkpoint", "evaluate.py", "--checkpoint", garbage, "--out", base / "garbage", background=True)
    r.start("bad_set", "multitask_ddqn.py", *smoke, "--set", "lr=fast", "--out", base / "bad_set", background=True)
    # the multitask run again with glibc's allocator as it comes (omnidrl.memory): the same numbers, to the bit
    r.start("multitask_malloc", "multitask_ddqn.py", *smoke, "--frames", 48, "--out", base / "multitask_malloc", *OVERRIDES,
            background=True, env={"OMNIDRL_MALLOC": "default"})
    r.start("bad_malloc", "multitask_ddqn.py", *smoke, "--out", base / "bad_malloc", background=True,
            env={"OMNIDRL_MALLOC": "jemalloc"})
    r.start("bad_value", "multitask_ddqn.py", *smoke, "--set", "crop_context=2", "--out", base / "bad_value", background=True)
    r.start("bad_augment", "multitask_ddqn.py", *smoke, "--set", "augment=sepia", "--out", base / "bad_augment", background=True)
    r.start("bad_bias", "evaluate.py", "--checkpoint", garbage, "--trigger-bias", "nan", "--out", base / "bad_bias", background=True)
    r.start("oracle_bias", "evaluate.py", "--policy", "oracle", "--trigger-bias", "0.5", "--out", base / "oracle_bias", background=True)
    yield r
    r.stop()


def check_metrics(path: Path, train_steps: int) -> dict:
    metrics = json.loads(path.read_text())
    assert METRIC_KEYS <= set(metrics), METRIC_KEYS - set(metrics)
    assert metrics["train_steps"] == train_steps
    assert 0 <= metrics["correct_pct"] <= 100 and 0 <= metrics["avg_iou"] <= 1
    assert 0 <= metrics["avg_steps"] <= 100 * 6 and metrics["detections_per_s"] > 0
    for k in ("rmse_rho", "rmse_beta", "std_rho", "std_beta"):  # null when nothing was detected
        assert metrics[k] is None or (isinstance(metrics[k], float) and metrics[k] >= 0)
    return metrics


def check_training_run(out: Path, frames: int) -> dict:
    assert (out / "checkpoint.pt").is_file() and (out / "metrics.json").is_file()
    state = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=True)  # tensors and plain data only
    assert state["training"]["frames"] == frames
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]  # atomic writes left nothing behind
    check_metrics(out / "metrics.json", frames)
    return state


def start_dependents(runs) -> None:
    """Once the multitask run is done: evaluate.py on a copy of its checkpoint, and the resumed run."""
    if "resume" in runs.procs:
        return
    runs.ok("multitask")
    out = runs.base / "multitask"
    runs.first_state = check_training_run(out, 48)  # before the resumed run rewrites its files
    (runs.base / "frozen").mkdir()
    shutil.copy(out / "checkpoint.pt", runs.base / "frozen" / "checkpoint.pt")
    runs.start("evaluate", "evaluate.py", "--checkpoint", runs.base / "frozen" / "checkpoint.pt", "--no-record", background=True)
    runs.start("evaluate_accept", "evaluate.py", "--checkpoint", runs.base / "frozen" / "checkpoint.pt", "--no-record",
               "--set", "max_steps=1", "--accept-timeouts", "0", "--out", runs.base / "accept", background=True)
    for name, bias in (("always", "1e6"), ("never", "-1e6")):  # the trigger always, or never, the greedy choice
        runs.start(f"evaluate_{name}", "evaluate.py", "--checkpoint", runs.base / "frozen" / "checkpoint.pt", "--no-record",
                   "--set", "max_steps=2", f"--trigger-bias={bias}", "--out", runs.base / name, background=True)
    runs.start("resume", "multitask_ddqn.py", "--preset", "smoke", "--data", runs.data, "--frames", 96, "--out", out, "--resume", *OVERRIDES)


def test_multitask_smoke(runs):
    start_dependents(runs)  # checks the run's checkpoint and metrics.json
    state = runs.first_state
    assert state["network"]["class"] == "omnidrl.modules.networks:MultiTaskNet" and state["training"]["updates"] > 0
    assert any(k.startswith("cls_") for k in state["network"]["state_dict"])  # the classification branch is trained too
    # --set reached the config, and the checkpoint records it
    config = state["config"]
    assert config["classifier"]["cls_start_crops"] == 12 and config["expert"]["expert_trigger_iou"] == 0.75
    assert config["classifier"]["cls_flip"] is True and config["env"]["no_undo"] is True
    assert config["env"]["reward_iou"] == 0.7


def test_the_allocator_setting_leaves_training_bit_identical(runs):
    start_dependents(runs)
    runs.ok("multitask_malloc")
    state = check_training_run(runs.base / "multitask_malloc", 48)
    ours, theirs = state_tensors(runs.first_state), state_tensors(state)
    assert ours.keys() == theirs.keys() and any("/network/state_dict/" in k for k in ours)
    different = [k for k in ours if ours[k].shape != theirs[k].shape or not torch.equal(ours[k], theirs[k])]
    assert not different, different
    assert runs.first_state["training"]["updates"] == state["training"]["updates"] > 0
    res = runs.result("bad_malloc")  # a value the setting does not know: one line naming it, nothing written
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert "error: OMNIDRL_MALLOC must be 'reuse' or 'default', got 'jemalloc'" in res.stderr
    assert not (runs.base / "bad_malloc").exists()


def test_bad_preset_override_is_one_clear_error(runs):
    res = runs.result("bad_set")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "error: --set 'lr=fast': lr takes a float" in res.stderr
    assert not (runs.base / "bad_set").exists()  # refused before anything was written
    # a well-formed value the environment rejects: one line naming it, nothing written either
    res = runs.result("bad_value")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "error: preset 'smoke': crop_context must be in [0, 1], got 2.0" in res.stderr
    assert not (runs.base / "bad_value").exists()
    # an augmentation by a name no class has: one line naming the value and the choices, nothing written
    res = runs.result("bad_augment")
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "error: augment must be one of ('none', 'photometric', 'photometric-lean'), got 'sepia'" in res.stderr
    assert not (runs.base / "bad_augment").exists()


def test_multitask_resume(runs):
    start_dependents(runs)
    first = runs.first_state
    assert first["training"]["frames"] == 48
    res = runs.ok("resume")
    second = check_training_run(runs.base / "multitask", 96)
    assert second["training"]["updates"] > first["training"]["updates"]
    # every planned update ran, and Adam's learning rate is where each run's own plan puts its last update:
    # the first run decays over its 48 frames' updates, the resumed one over the 96 frames' (to lr_end = 0.5)
    from omnidrl.config import Config
    from omnidrl.trainer import LinearDecay, planned_updates

    for state in (first, second):
        cfg, updates = Config.from_dict(state["config"]), state["training"]["updates"]
        assert planned_updates(cfg) == updates and cfg.optim.lr_end == 0.5
        decay = LinearDecay(round(0.25 * updates), updates, 0.5)
        lr = state["training"]["state"]["optimizer"]["param_groups"][0]["lr"]
        assert lr == pytest.approx(cfg.optim.lr * decay(updates)) and lr == pytest.approx(0.5 * cfg.optim.lr)
        assert state["training"]["state"]["scheduler"]["last_epoch"] == updates
    assert second["training"]["state"]["scheduler"]["lr_lambdas"][0]["total"] == second["training"]["updates"]
    # the first run's recording is kept; the resumed run records into a second segment
    assert (runs.base / "multitask" / "recording.rrd").stat().st_size > 0
    assert (runs.base / "multitask" / "recording-2.rrd").is_file()
    # the progress bar of the resumed run starts at frame 48 of 96: it collected only the missing 48 frames
    counts = [int(m) for m in re.findall(r"\b(\d+)/96\b", res.stderr)]
    assert counts and counts[0] == 48 and counts[-1] == 96, res.stderr[-2000:]
    # the learning curve survives the resume: the first run's evaluation at 48, the second's at 96, then the final one
    curve = json.loads((runs.base / "multitask" / "metrics.json").read_text())["curve"]
    assert [p["frames"] for p in curve] == [48, 96, 96]
    assert all(0 <= p["correct_pct"] <= 100 and 0 <= p["avg_iou"] <= 1 for p in curve)
    assert curve[0]["images"] == 1 and curve[-1]["images"] == 1  # the preset's eval_images (2) capped by the 1 test image


def test_final_evaluation_on_the_first_test_images(runs):
    """--eval-images N: the final evaluation runs on the first N of the three test images."""
    runs.ok("eval_images")
    metrics = json.loads((runs.base / "eval_images" / "metrics.json").read_text())
    assert metrics["images"] == 2 and metrics["curve"][-1]["images"] == 2


def test_ddqn_smoke(runs):
    runs.ok("ddqn")
    state = check_training_run(runs.base / "ddqn", 16)
    assert state["network"]["class"] == "omnidrl.modules.networks:DQNNet"
    assert not any(k.startswith("cls_") for k in state["network"]["state_dict"])  # no classification branch
    assert state["config"]["loss"]["n_steps"] == 3 and state["training"]["updates"] > 0  # trained on 3-step returns
    assert state["config"]["augment"]["augment"] == "photometric-lean"  # on augmented crops, the lean draws


def test_caicedo_smoke(runs):
    runs.ok("caicedo")
    state = check_training_run(runs.base / "caicedo", 16)
    assert state["run"]["env"] == "image"


def test_caicedo_unwarp_smoke(runs):
    runs.ok("caicedo_unwarp")
    state = check_training_run(runs.base / "caicedo_unwarp", 16)
    assert state["run"]["env"] == "panorama"


def test_evaluate_checkpoint(runs):
    start_dependents(runs)
    res = runs.ok("evaluate")
    metrics = check_metrics(runs.base / "frozen" / "eval_metrics.json", 48)  # train_steps: the checkpoint's frames
    assert metrics["images"] == 1 and "avg steps" in res.stdout
    # time-outs accepted at P >= 0 after one step a run: the image's first run is its detection, a time-out or a trigger
    res = runs.ok("evaluate_accept")
    accept = json.loads((runs.base / "accept" / "eval_metrics.json").read_text())
    assert accept["accept_timeouts"] == 0.0 and accept["detections"] == 1 and accept["avg_steps"] == 1.0
    assert accept["accepted_detections"] in (0.0, 1.0) and "time-outs accepted at P >= 0" in res.stdout


def test_evaluate_with_a_trigger_bias(runs):
    """A bias far above any Q-value makes every run trigger at its first step (the image's first run is its
    detection, one step); far below, no run ever triggers (no detection; every run selected takes its two steps)."""
    start_dependents(runs)
    res = runs.ok("evaluate_always")
    always = json.loads((runs.base / "always" / "eval_metrics.json").read_text())
    assert always["trigger_bias"] == 1e6 and always["detections"] == 1 and always["avg_steps"] == 1.0
    assert "trigger bias 1e+06" in res.stdout
    runs.ok("evaluate_never")
    never = json.loads((runs.base / "never" / "eval_metrics.json").read_text())
    assert never["detections"] == 0 and never["correct_pct"] == 0.0
    assert never["avg_steps"] >= 2 and never["avg_steps"] % 2 == 0
    for name, message in (("bad_bias", "--trigger-bias must be a finite number, got nan"),
                          ("oracle_bias", "--trigger-bias changes a trained agent's greedy choice: it needs --checkpoint")):
        res = runs.result(name)
        assert res.returncode != 0 and "Traceback" not in res.stderr and message in res.stderr, (name, res.stderr[-500:])
    assert not (runs.base / "bad_bias").exists() and not (runs.base / "oracle_bias").exists()


def test_evaluate_oracle(runs):
    res = runs.ok("oracle")
    metrics = check_metrics(runs.base / "oracle" / "metrics.json", 0)
    # the painted test person is found from the start that overlaps it most
    assert metrics["correct_pct"] == 100.0 and metrics["avg_iou"] >= 0.6 and metrics["detections"] == 1
    assert metrics["rmse_rho"] < 1.0 and metrics["rmse_beta"] < 0.2  # the distance is the loosest (paper: 0.55 m)
    assert (runs.base / "oracle" / "evaluation.rrd").is_file()
    assert "oracle" in res.stdout


def test_evaluate_bad_checkpoint(runs):
    # load_checkpoint's other refusals (missing file, foreign pickle) are tested in test_agent.py
    res = runs.result("bad_checkpoint")
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    assert "error" in res.stderr and str(runs.base / "garbage" / "checkpoint.pt") in res.stderr
    assert "not a readable checkpoint" in res.stderr
