"""Careless and hostile use: nothing already written is lost or silently replaced, bad input is
refused before work starts with one line naming it. (Dataset files: see test_dataset.py.)"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def recipe(name: str):
    sys.path.insert(0, str(REPO / "recipes"))
    try:
        module = __import__(name)
    finally:
        sys.path.pop(0)
    return module


def exit_message(fn, *args, capsys=None) -> str:
    with pytest.raises(SystemExit) as exc:
        fn([str(a) for a in args])
    assert exc.value.code not in (0, None)
    text = str(exc.value.code)
    if capsys is not None:
        text += capsys.readouterr().err
    assert "Traceback" not in text
    return text


@pytest.fixture(scope="module")
def trained(tmp_path_factory, write_tiny_dataset):
    """A finished smoke run of the main recipe, and the tiny dataset it trained on."""
    base = tmp_path_factory.mktemp("robust")
    data = write_tiny_dataset(base / "tiny")
    out = base / "run"
    recipe("multitask_ddqn").main(["--preset", "smoke", "--data", str(data), "--out", str(out), "--no-progress",
                                   "--set", "cls_start_crops=12"])
    return base, data, out


def smoke(data, out, *extra):
    return [str(a) for a in ("--preset", "smoke", "--data", data, "--out", out, "--no-progress", "--set", "cls_start_crops=12", *extra)]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


class Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_checkpoint_runs_nothing_in_any_reader(trained, tmp_path, capsys):
    """evaluate.py, detect.py and --resume each refuse a checkpoint carrying a pickle payload, in one line."""
    base, data, out = trained
    marker = tmp_path / "marker"
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    state["run"]["note"] = Payload(marker)  # otherwise a normal, loadable checkpoint
    crafted = tmp_path / "crafted" / "checkpoint.pt"
    crafted.parent.mkdir()
    torch.save(state, crafted)
    text = exit_message(recipe("evaluate").main, "--checkpoint", crafted, "--no-record", capsys=capsys)
    assert "refused: not a weights-only checkpoint" in text
    text = exit_message(recipe("detect").main, "--checkpoint", crafted, "--data", data, "--out", tmp_path / "d", "--no-progress",
                        capsys=capsys)
    assert "refused: not a weights-only checkpoint" in text
    text = exit_message(recipe("multitask_ddqn").main, *smoke(data, crafted.parent, "--resume"), capsys=capsys)
    assert "refused: not a weights-only checkpoint" in text
    assert not marker.exists()


def test_a_finished_run_is_never_overwritten_silently(trained, tmp_path, capsys):
    base, data, out = trained
    before = snapshot(out)
    text = exit_message(recipe("multitask_ddqn").main, *smoke(data, out), capsys=capsys)
    assert f"{out} already holds a run (checkpoint.pt, metrics.json, recording.rrd)" in text and "--resume" in text
    assert snapshot(out) == before
    # --overwrite replaces it on purpose
    copy = tmp_path / "copy"
    copy.mkdir()
    for name, data_bytes in before.items():
        (copy / name).write_bytes(data_bytes)
    (copy / "recording-2.rrd").write_bytes(b"an old segment")
    recipe("multitask_ddqn").main(smoke(data, copy, "--overwrite", "--frames", "16"))
    assert torch.load(copy / "checkpoint.pt", weights_only=True)["training"]["frames"] == 16
    assert not (copy / "recording-2.rrd").exists()


def test_resume_refuses_another_run_and_keeps_the_recording(trained, capsys):
    base, data, out = trained
    before = snapshot(out)
    for extra, what in ((("--seed", "1"), "seed 0 there, 1 asked"), (("--set", "lr=1e-3"), "optim.lr 0.0001 there, 0.001 asked"),
                        (("--set", "crop_size=64"), "env.crop_size 48 there, 64 asked"),
                        (("--data", str(base)), "data")):
        args = smoke(data, out, "--resume", *extra)
        if extra[0] == "--data":
            args[args.index("--data") + 1] = extra[1]
        text = exit_message(recipe("multitask_ddqn").main, *args, capsys=capsys)
        assert "is another run" in text and what in text
    assert snapshot(out) == before
    with pytest.raises(SystemExit, match="contradict"):
        recipe("multitask_ddqn").main(smoke(data, out, "--resume", "--overwrite"))


def test_values_the_network_rejects_are_one_line(trained, tmp_path, capsys):
    base, data, _ = trained
    text = exit_message(recipe("multitask_ddqn").main, *smoke(data, tmp_path / "small", "--set", "crop_size=32"), capsys=capsys)
    assert "error: preset 'smoke': crop_size must be >= 36" in text
    assert not (tmp_path / "small").exists()


def test_bad_output_folders_are_refused_before_anything_loads(trained, tmp_path, capsys):
    base, data, out = trained
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for fn, args in ((recipe("multitask_ddqn").main, smoke(data, a_file / "run")),
                     (recipe("detect").main, ["--checkpoint", out / "checkpoint.pt", "--data", data, "--out", a_file, "--no-progress"])):
        text = exit_message(fn, *args, capsys=capsys)
        assert str(a_file) in text and ("not a folder" in text)
    if Path("/proc").is_dir():  # writable by its permissions for root, yet nothing can be created there
        text = exit_message(recipe("detect").main, "--checkpoint", out / "checkpoint.pt", "--data", data, "--out",
                            "/proc/omnidrl-out", "--no-progress", capsys=capsys)
        assert "cannot create anything in /proc" in text
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        text = exit_message(recipe("multitask_ddqn").main, *smoke(data, locked / "run"), capsys=capsys)
        assert "not writable" in text


def test_sigterm_writes_a_checkpoint_like_ctrl_c(trained, tmp_path):
    base, data, _ = trained
    out = tmp_path / "term"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = smoke(data, out, "--frames", "100000", "--set", "eval_every=0")
    proc = subprocess.Popen([sys.executable, str(REPO / "recipes" / "multitask_ddqn.py"), *map(str, args)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "checkpoint.pt").exists():  # the loop checkpoints every 48 frames
        time.sleep(0.2)
    first = torch.load(out / "checkpoint.pt", weights_only=True)["training"]["frames"]
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode != 0 and "checkpoint written" in err and "--resume" in err and "Traceback" not in err
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["training"]["frames"] >= first > 0


def test_stale_temporary_files_are_removed_when_a_run_starts(tmp_path):
    from omnidrl.config import get_preset
    from omnidrl.run import RunFolder

    folder = tmp_path / "run"
    folder.mkdir()
    stale = folder / ".tmp-checkpoint.pt-abc123.tmp"
    stale.write_bytes(b"half")
    keep = folder / "notes.txt"
    keep.write_text("mine")
    run = RunFolder.prepare(folder, resume=False, overwrite=False, config=get_preset("smoke"), run={})
    run.start()
    assert not stale.exists() and keep.exists()


def test_atomic_writes_follow_the_umask(tmp_path):
    from omnidrl.io import atomic_write, write_json

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "m.json", {"a": 1})
        atomic_write(tmp_path / "b.bin", lambda tmp: Path(tmp).write_bytes(b"x"))
    finally:
        os.umask(old)
    for name in ("m.json", "b.bin"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644


@pytest.fixture(scope="module")
def frames(tmp_path_factory, write_tiny_dataset):
    """A folder of frames of the tiny dataset's camera, one corrupt and one of the wrong size, and a checkpoint."""
    from omnidrl.agent import Agent, extra_dim
    from omnidrl.camera import save_calibration
    from omnidrl.config import get_preset
    from omnidrl.data import get_dataset
    from omnidrl.envs import make_env
    from omnidrl.modules import MultiTaskNet

    base = tmp_path_factory.mktemp("frames")
    ds = get_dataset(str(write_tiny_dataset(base / "tiny")), progress=False)
    save_calibration(base / "calibration.yaml", ds.camera)
    folder = base / "camA"
    folder.mkdir()
    for i in range(4):
        cv2.imwrite(str(folder / f"{i}.png"), cv2.cvtColor(ds.load_image(i).permute(1, 2, 0).numpy(), cv2.COLOR_RGB2BGR))
    good = (folder / "1.png").read_bytes()
    (folder / "1.png").write_bytes(good[: len(good) // 2])  # truncated, header intact
    cv2.imwrite(str(folder / "2.png"), np.zeros((50, 60, 3), np.uint8))  # the wrong size
    cfg = get_preset("smoke")
    env = make_env(ds, cfg, mode="eval", num_envs=1)
    Agent(MultiTaskNet(cfg.env.crop_size, extra_dim(env)), env).save(base / "ckpt.pt", config=cfg, run={"env": "omni"})
    return base, folder


def test_detect_writes_every_good_frame_and_reports_each_bad_one(frames, capsys):
    base, folder = frames
    out = base / "out"
    args = ["--checkpoint", base / "ckpt.pt", "--input", folder, "--calibration", base / "calibration.yaml", "--out", out,
            "--batch", "4", "--no-progress", "--no-record"]
    text = exit_message(recipe("detect").main, *args, capsys=capsys)
    assert "1.png" in text and "truncated" in text and "2.png" in text and "calibration is for 96x96" in text
    lines = [json.loads(line) for line in (out / "detections.jsonl").read_text().splitlines()]
    assert [ln["frame"] for ln in lines] == [0, 3]  # the good frames of the batch, at their input positions
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 2 and [f["frame"] for f in metrics["failed_frames"]] == [1, 2]
    # a second run into the same folder is refused, the results stay
    before = (out / "detections.jsonl").read_text()
    text = exit_message(recipe("detect").main, *args, capsys=capsys)
    assert "already holds results" in text and (out / "detections.jsonl").read_text() == before


def test_detect_default_output_is_unique_per_input(frames, monkeypatch):
    base, folder = frames
    other = base / "camB"
    other.mkdir()
    (other / "0.png").write_bytes((folder / "0.png").read_bytes())
    monkeypatch.chdir(base)
    outs = []
    for cam in ("camA", "camB"):
        m = recipe("detect").main(["--checkpoint", str(base / "ckpt.pt"), "--input", str(base / cam / "0.png"),
                                   "--calibration", str(base / "calibration.yaml"), "--no-progress", "--no-record"])
        assert m["frames"] == 1
    outs = sorted(p.name for p in (base / "logs").iterdir())
    assert len(outs) == 2 and all(name.startswith("detect-0-") for name in outs)


def test_sixteen_bit_frames_read_as_datasets_read_them(tmp_path):
    """One pixel-scaling rule: detection's frames and dataset images both take value // 256."""
    from omnidrl.detect import read_frames
    from omnidrl.io import decode_image

    img = (np.arange(12 * 10 * 3).reshape(12, 10, 3) * 600 % 65536).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), img)
    (_, frame), = list(read_frames(tmp_path / "deep.png"))
    expected = torch.from_numpy((img >> 8).astype(np.uint8)[..., ::-1].copy()).permute(2, 0, 1)
    assert torch.equal(frame, expected)
    assert torch.equal(decode_image((tmp_path / "deep.png").read_bytes(), "deep.png"), expected)


def _truncate_test_image(data: Path) -> str:
    doc = json.loads((data / "annotations.json").read_text())
    name = next(r["file"] for r in doc["images"] if r["split"] == "test")
    path = data / "images" / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # the header (and so the size) intact
    return name


def _huge_test_box(data: Path) -> str:
    path = data / "annotations.json"
    doc = json.loads(path.read_text())
    record = next(r for r in doc["images"] if r["split"] == "test")
    record["people"][0]["box"][3] = 1e300
    path.write_text(json.dumps(doc))
    return "w = 1e+300"


def _deep_json(data: Path) -> str:
    (data / "annotations.json").write_text("[" * 100_000 + "]" * 100_000)
    return "nested too deeply"


@pytest.mark.parametrize("spoil", [_truncate_test_image, _huge_test_box, _deep_json], ids=["truncated", "box", "deep"])
def test_training_refuses_bad_data_before_it_starts(spoil, tmp_path, write_tiny_dataset, capsys):
    """A bad file anywhere in the data (the test split included, read only at the first evaluation) stops a
    training run before it starts, in one line naming the file; no run folder is made."""
    data = write_tiny_dataset(tmp_path / "tiny")
    what = spoil(data)
    out = tmp_path / "run"
    text = exit_message(recipe("multitask_ddqn").main, *smoke(data, out), capsys=capsys)
    first = text.strip().splitlines()[0]
    assert first.startswith("error: --data") and str(data) in first and what in first
    assert not out.exists()


def test_the_default_run_folder_is_never_overwritten_either(tmp_path, write_tiny_dataset, monkeypatch, capsys):
    data = write_tiny_dataset(tmp_path / "tiny")
    monkeypatch.chdir(tmp_path)
    args = ["--preset", "smoke", "--data", str(data), "--no-progress", "--set", "cls_start_crops=12"]
    recipe("multitask_ddqn").main(args)
    folder = tmp_path / "logs" / "multitask_ddqn-smoke-s0"
    before = snapshot(folder)
    assert {"checkpoint.pt", "metrics.json", "recording.rrd"} <= set(before)
    text = exit_message(recipe("multitask_ddqn").main, *args, capsys=capsys)
    assert "already holds a run" in text and "--resume" in text and "--overwrite" in text
    assert snapshot(folder) == before
