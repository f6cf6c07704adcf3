"""Synthetic dataset builds are atomic and resumable: a folder holding another dataset or another build in
progress is refused, a killed build is resumed, concurrent builds of one folder never mix, modes follow the umask."""

import fcntl
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import torch

from omnidrl.data import dataset as ds
from omnidrl.data import render
from omnidrl.data.dataset import build_synthetic, load_dataset, write_dataset

REPO = Path(__file__).resolve().parents[1]
TINY = dict(image_size=64, num_people=(0, 2), progress=False)


@pytest.fixture()
def renders(monkeypatch):
    """The image seeds rendered in this process."""
    seeds = []
    original = render.SceneRenderer.render
    monkeypatch.setattr(render.SceneRenderer, "render", lambda self, seed: seeds.append(seed) or original(self, seed))
    return seeds


@pytest.fixture()
def interrupt_after(monkeypatch):
    """``interrupt_after(n)``: the next builds stop (KeyboardInterrupt) once they have written ``n`` images."""
    add = ds._DatasetWriter.add

    def arm(n):
        def add_then_stop(self, record, image):
            if len(self.records) == n:
                raise KeyboardInterrupt
            add(self, record, image)
        monkeypatch.setattr(ds._DatasetWriter, "add", add_then_stop)
        return lambda: monkeypatch.setattr(ds._DatasetWriter, "add", add)

    return arm


def same(a, b) -> bool:
    return a.records == b.records and a.meta == b.meta and torch.equal(a.load_images(), b.load_images())


def test_same_build_again_is_nothing_to_do_other_settings_are_refused(tmp_path, renders, one_thread):
    out = tmp_path / "data"
    first = build_synthetic(out, 4, 1, **TINY)
    assert json.loads((out / "build.json").read_text())["seed"] == 1
    before = {p.name: p.stat().st_mtime_ns for p in (out / "images").iterdir()}
    renders.clear()
    again = build_synthetic(out, 4, 1, **TINY)
    assert renders == [] and same(first, again)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "images").iterdir()} == before  # nothing rewritten
    with pytest.raises(FileExistsError, match=r"already holds a dataset built with other settings \(differing: .*seed.*\); pass "
                                              r"overwrite=True \(make_dataset.py: --overwrite\)"):
        build_synthetic(out, 4, 2, **TINY)
    assert renders == [] and same(first, load_dataset(out))
    replaced = build_synthetic(out, 4, 2, **TINY, overwrite=True)
    assert replaced.meta["generator"]["seed"] == 2 and len(renders) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # neither the old dataset nor the partial folder is left
    # a non-empty folder holding no dataset is never touched; an empty one is filled
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="is not empty and holds no dataset"):
            build_synthetic(tmp_path / "notes", 2, 1, **TINY, overwrite=overwrite)
    assert (tmp_path / "notes" / "todo.txt").read_text() == "keep me"
    (tmp_path / "empty").mkdir()
    assert len(build_synthetic(tmp_path / "empty", 2, 1, **TINY)) == 2


def test_interrupted_build_is_resumed(tmp_path, renders, interrupt_after, one_thread):
    reference = build_synthetic(tmp_path / "reference", 5, 3, **TINY)
    out = tmp_path / "data"
    restore = interrupt_after(3)
    with pytest.raises(KeyboardInterrupt):
        build_synthetic(out, 5, 3, **TINY)
    restore()
    partial = tmp_path / ".data.partial"
    assert not out.exists() and (partial / "build.json").is_file() and not (partial / "annotations.json").exists()
    # a stale temporary file of the killed writer, and one written image that is no longer readable
    (partial / "images" / ".tmp-000003.png-x1y2z3.tmp").write_bytes(b"\x89PNG half")
    first = partial / "images" / "000000.png"
    first.write_bytes(first.read_bytes()[:100])
    renders.clear()
    data = build_synthetic(out, 5, 3, **TINY)
    assert len(renders) == 3  # images 0 (unreadable), 3 and 4; 1 and 2 were kept
    assert same(data, reference) and not partial.exists()
    assert not list(out.rglob(".tmp-*")) and not list(out.glob(".build*"))


KILLED_BUILD = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from omnidrl.data import dataset as ds
    from omnidrl.io import atomic_write
    write_whole = ds._atomic_write

    def write(path, data):
        if path.name == "000002.png":  # killed (kill -9) half way through writing the third image
            def half(tmp):
                Path(tmp).write_bytes(data[: len(data) // 2])
                os.kill(os.getpid(), signal.SIGKILL)
            atomic_write(path, half)
        write_whole(path, data)

    ds._atomic_write = write
    ds.build_synthetic(sys.argv[1], 4, 7, image_size=64, num_people=(0, 2), progress=False)
""")


def test_build_killed_with_sigkill_is_resumed(tmp_path, renders, one_thread):
    out = tmp_path / "data"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", KILLED_BUILD, str(out)], cwd=REPO, env=env, capture_output=True, timeout=300)
    assert done.returncode == -signal.SIGKILL, done.stderr.decode()[-2000:]
    partial = tmp_path / ".data.partial"
    assert not out.exists() and list((partial / "images").glob(".tmp-000002.png-*"))
    data = build_synthetic(out, 4, 7, **TINY)
    assert len(renders) == 2  # images 2 and 3
    assert same(data, build_synthetic(tmp_path / "reference", 4, 7, **TINY))
    assert not partial.exists() and not list(out.rglob(".tmp-*"))


def test_interrupted_build_of_other_settings_is_refused(tmp_path, renders, interrupt_after, one_thread):
    out = tmp_path / "data"
    restore = interrupt_after(2)
    with pytest.raises(KeyboardInterrupt):
        build_synthetic(out, 4, 1, **TINY)
    restore()
    partial = tmp_path / ".data.partial"
    kept = sorted(p.name for p in (partial / "images").iterdir())
    with pytest.raises(FileExistsError, match=r"\.data\.partial holds an interrupted build of .*data with other settings "
                                              r"\(differing: .*seed.*\); rerun with its settings .*build.json\) to resume it, pass "
                                              r"overwrite=True \(make_dataset.py: --overwrite\) to discard it, or delete"):
        build_synthetic(out, 4, 2, **TINY)
    assert sorted(p.name for p in (partial / "images").iterdir()) == kept and not out.exists()
    renders.clear()
    data = build_synthetic(out, 4, 2, **TINY, overwrite=True)
    assert len(renders) == 4 and data.meta["generator"]["seed"] == 2 and not partial.exists()


def test_concurrent_builds_of_one_folder(tmp_path, interrupt_after, one_thread):
    out = tmp_path / "data"
    restore = interrupt_after(1)
    with pytest.raises(KeyboardInterrupt):
        build_synthetic(out, 3, 1, **TINY)
    restore()
    lock = os.open(tmp_path / ".data.partial" / ".build.lock", os.O_RDWR)
    fcntl.flock(lock, fcntl.LOCK_EX)  # as a build of seed 1 running in another process holds it
    try:
        with pytest.raises(FileExistsError, match=r"another build with other settings \(differing: .*seed.*\) is running into "
                                                  r".*data \(it holds the lock .*\.build\.lock\); wait for it to finish"):
            build_synthetic(out, 3, 2, **TINY)
        results = []
        waiting = threading.Thread(target=lambda: results.append(build_synthetic(out, 3, 1, **TINY)))
        waiting.start()
        time.sleep(1.0)
        assert waiting.is_alive() and not out.exists()  # a build of the same settings waits for the lock
    finally:
        os.close(lock)
    waiting.join(120)
    assert not waiting.is_alive() and len(results[0]) == 3 and results[0].meta["generator"]["seed"] == 1


def test_two_make_dataset_runs_with_other_seeds_never_mix(tmp_path):
    out = tmp_path / "data"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    runs = [subprocess.Popen([sys.executable, str(REPO / "recipes" / "make_dataset.py"), "--out", str(out), "--num-images", "6",
                              "--seed", str(seed), "--image-size", "64"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for seed in (11, 12)]
    results = [(run.wait(300), run.stderr.read()) for run in runs]
    for run in runs:
        run.stdout.close()
        run.stderr.close()
    codes = [code for code, _ in results]
    assert sorted(code == 0 for code in codes) == [False, True], results
    winner = codes.index(0)
    assert "other settings" in results[1 - winner][1] and "Traceback" not in results[1 - winner][1]
    data = load_dataset(out)
    assert data.meta["generator"]["seed"] == (11, 12)[winner]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


@pytest.mark.parametrize("umask, folder, file", [(0o002, 0o775, 0o664), (0o027, 0o750, 0o640)])
def test_builds_follow_the_umask(tmp_path, umask, folder, file, one_thread):
    old = os.umask(umask)
    try:
        data = build_synthetic(tmp_path / "data", 2, 1, **TINY)
    finally:
        os.umask(old)
    for path in (data.root, data.root / "images"):
        assert stat.S_IMODE(path.stat().st_mode) == folder, path
    for path in (data.root / "annotations.json", data.root / "build.json", data.root / "calibration.yaml", data.image_path(0)):
        assert stat.S_IMODE(path.stat().st_mode) == file, path


def test_builtins_build_where_the_cache_is(tmp_path, monkeypatch, one_thread):
    monkeypatch.setitem(ds.BUILTIN_DATASETS, "tiny", ds.DatasetSpec(num_images=2, image_size=64, num_people=(1, 1), seed=3))
    old = os.umask(0o002)
    try:
        data = ds.get_dataset("tiny", cache_dir=tmp_path / "cache", progress=False)
    finally:
        os.umask(old)
    assert stat.S_IMODE(data.root.stat().st_mode) == 0o775  # not mkdtemp's 0700
    (data.root / "annotations.json").unlink()
    with pytest.raises(ds.DatasetError, match=r"cannot build 'tiny': .* is not empty and holds no dataset"):
        ds.get_dataset("tiny", cache_dir=tmp_path / "cache", progress=False)


def test_write_dataset_removes_stale_temporaries(tmp_path):
    from omnidrl.data.render import synthetic_camera

    out = tmp_path / "data"
    (out / "images" / "sub").mkdir(parents=True)
    stale = [out / ".tmp-annotations.json-abc.tmp", out / "images" / "sub" / ".tmp-000000.png-def.tmp"]
    for path in stale:
        path.write_bytes(b"half")
    (out / "images" / "keep.txt").write_text("not ours to remove")
    camera = synthetic_camera(64)
    write_dataset(out, camera, [ds.ImageRecord("sub/000000.png", "train", [])], [torch.zeros(3, 64, 64, dtype=torch.uint8)], progress=False)
    assert not any(p.exists() for p in stale) and (out / "images" / "keep.txt").exists()
