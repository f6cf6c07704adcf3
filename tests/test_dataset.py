"""The on-disk dataset format: round trips, validation errors, built-in dataset caching and generation."""

import importlib.util
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.data import dataset as ds
from omnidrl.data import render
from omnidrl.data.dataset import (
    DatasetError,
    DatasetSpec,
    ImageRecord,
    PersonRecord,
    get_dataset,
    load_dataset,
    write_dataset,
)
from omnidrl.geometry import box_mask
from omnidrl.lenses import image_circle_camera
from omnidrl.ocam import OCamCamera

SIZE = 128


@pytest.fixture(scope="module")
def camera():
    K = [[40.0, 0.0, 63.5], [0.0, 41.0, 63.0], [0.0, 0.0, 1.0]]
    return UnifiedCamera.from_opencv(K, [0.01, -0.002, 1e-4, -2e-4], 0.9, (SIZE, SIZE), look_down_pose(1.3))


def make_records():
    return [
        ImageRecord(
            "000000.png",
            "train",
            [PersonRecord((2.0, 0.3, 0.0, 0.6, 1.7), 1.0, (1.91, 0.59, 0.0), ("pose:standing",))],
            ("room:lab",),
        ),
        ImageRecord(
            "000001.png",
            "test",
            [
                PersonRecord((1.5, -2.5, 0.0, 0.5, 1.6), 0.75),
                PersonRecord((3.0, 1.9, 0.0, 0.5, 1.7), 0.5, None, ("pose:walking", "partly hidden")),
            ],
        ),
        ImageRecord("cam1/000002.jpg", "val", []),
    ]


def make_images(camera, records, seed=0):
    rng = np.random.default_rng(seed)
    images = []
    for rec in records:
        small = rng.uniform(0, 120, (SIZE // 16, SIZE // 16, 3)).astype(np.float32)
        smooth = cv2.resize(small, (SIZE, SIZE), interpolation=cv2.INTER_LINEAR).astype(np.uint8)
        img = torch.from_numpy(smooth).permute(2, 0, 1).contiguous()
        for k, p in enumerate(rec.people):
            mask = box_mask(camera, torch.tensor(p.box, dtype=torch.float64))
            img[:, mask] = torch.tensor([200, 50 + 100 * k, 30], dtype=torch.uint8)[:, None]
        images.append(img)
    return images


@pytest.fixture()
def written(tmp_path, camera):
    records = make_records()
    images = make_images(camera, records)
    out = tmp_path / "data"
    write_dataset(out, camera, records, iter(images), progress=False, name="hand", meta={"source": "test"})
    return out, records, images


def test_round_trip(written, camera):
    out, records, images = written
    data = load_dataset(out)
    assert data.records == records
    assert data.name == "hand" and data.meta == {"source": "test"} and len(data) == 3
    for name in ("K", "D", "xi", "camera_from_world"):
        torch.testing.assert_close(getattr(data.camera, name), getattr(camera, name), rtol=1e-15, atol=0)
    assert data.camera.image_size == camera.image_size
    for i in (0, 1):  # PNG: lossless
        assert torch.equal(data.load_image(i), images[i])
    jpeg = data.load_image(2)
    assert jpeg.shape == (3, SIZE, SIZE) and jpeg.dtype == torch.uint8
    assert (jpeg.float() - images[2].float()).abs().mean() < 1.5  # JPEG quality 95, smooth image
    bgr = cv2.imread(str(out / "images" / "cam1" / "000002.jpg"))
    assert torch.equal(jpeg, torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1))
    assert torch.equal(data.load_images(), torch.stack([data.load_image(i) for i in range(3)]))
    assert torch.equal(data.load_image(-1), jpeg)
    with pytest.raises(IndexError, match="out of range"):
        data.load_image(3)
    # the JSON on disk is what the format documents
    doc = json.loads((out / "annotations.json").read_text())
    assert doc["format"] == "omnidrl-dataset" and doc["version"] == 1
    assert doc["images"][1]["people"][0] == {"box": [1.5, -2.5, 0.0, 0.5, 1.6], "visible": 0.75}
    assert (out / "images" / "cam1" / "000002.jpg").is_file()


def test_images_are_rgb_on_disk_bgr(tmp_path, camera):
    image = torch.zeros(3, SIZE, SIZE, dtype=torch.uint8)
    image[0] = 255  # pure red
    rec = ImageRecord("red.png", "train", [])
    data = write_dataset(tmp_path / "d", camera, [rec], [image], progress=False)
    on_disk = cv2.imread(str(tmp_path / "d" / "images" / "red.png"))
    assert (on_disk[..., 2] == 255).all() and (on_disk[..., :2] == 0).all()  # OpenCV reads BGR
    assert torch.equal(data.load_image(0), image)


def test_boxes_and_splits(written):
    data = load_dataset(written[0])
    boxes, valid = data.boxes()
    assert boxes.shape == (3, 2, 5) and boxes.dtype == torch.float32 and valid.shape == (3, 2)
    assert valid.tolist() == [[True, False], [True, True], [False, False]]
    assert boxes[1, 1].tolist() == pytest.approx([3.0, 1.9, 0.0, 0.5, 1.7])
    assert (boxes[~valid] == 0).all()
    test = data.split("test")
    assert len(test) == 1 and test.records[0].file == "000001.png" and test.camera is data.camera
    assert torch.equal(test.load_image(0), data.load_image(1))
    empty = data.split("train").split("val")
    assert len(empty) == 0 and empty.boxes()[0].shape == (0, 1, 5)
    assert empty.load_images().shape == (0, 3, SIZE, SIZE)
    with pytest.raises(ValueError, match="split name"):
        data.split("validation")


def edit_record(root, change):
    path = root / "annotations.json"
    doc = json.loads(path.read_text())
    change(doc["images"][1])
    path.write_text(json.dumps(doc))


def _set_box(k, value):
    def change(rec):
        rec["people"][0]["box"][k] = value

    return change


BAD_RECORDS = {
    "missing split": (lambda r: r.pop("split"), "missing key"),
    "missing box": (lambda r: r["people"][0].pop("box"), "missing key"),
    "unknown key": (lambda r: r["people"][0].update(visibility=0.5), "unknown key"),
    "short box": (lambda r: r["people"][0]["box"].pop(), "must hold 5 numbers"),
    "long foot": (lambda r: r["people"][0].update(foot=[0.0, 1.0, 0.0, 1.0]), "must hold 3 numbers"),
    "nan": (_set_box(2, math.nan), "finite"),
    "string number": (_set_box(0, "2.0"), "must be a number"),
    "negative w": (_set_box(3, -0.5), "w must be positive"),
    "negative h": (_set_box(4, -1.0), "h must be positive"),
    "zero rho": (_set_box(0, 0.0), "rho must be positive"),
    "visible above 1": (lambda r: r["people"][0].update(visible=1.5), r"\[0, 1\]"),
    "bad split": (lambda r: r.update(split="training"), "split"),
    "tags not strings": (lambda r: r["people"][1].update(tags=[1, 2]), "tags"),
    "escaping path": (lambda r: r.update(file="../000001.png"), "relative path"),
    "not an image suffix": (lambda r: r.update(file="000001.bmp"), "PNG or JPEG"),
    "people not a list": (lambda r: r.update(people={"box": [1, 0, 0, 1, 1]}), "list"),
    # a box high above the viewpoint: its directions lie beyond the mirror's limit, z/|x| < -ξ
    "box not imaged": (lambda r: r["people"][0].update(box=[0.3, 0.0, 2.5, 0.2, 0.5]), "field of view"),
    # a box on a wall 2 m away, 1.2-2.2 m above the viewpoint: imaged, but beyond the image border
    "box outside image": (lambda r: r["people"][0].update(box=[2.0, 0.0, 2.5, 0.6, 1.0]), "entirely outside"),
}


@pytest.mark.parametrize("case", sorted(BAD_RECORDS))
def test_bad_record_is_named(written, case):
    out = written[0]
    change, message = BAD_RECORDS[case]
    edit_record(out, change)
    with pytest.raises(DatasetError, match=message) as info:
        load_dataset(out)
    text = str(info.value)
    assert str(out / "annotations.json") in text and "image 1" in text
    if case not in ("escaping path", "not an image suffix"):
        assert "(000001.png)" in text
    if "box" in case or case in ("nan", "negative w", "negative h", "zero rho", "string number", "visible above 1"):
        assert "person 0" in text


def test_missing_image(written):
    out = written[0]
    os.remove(out / "images" / "000001.png")
    with pytest.raises(DatasetError, match="image file not found") as info:
        load_dataset(out)
    assert "image 1 (000001.png)" in str(info.value)


def test_image_size_must_match_calibration(written):
    out = written[0]
    cv2.imwrite(str(out / "images" / "000001.png"), np.zeros((SIZE, SIZE + 2, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"image is 130x128 but the calibration .* is 128x128") as info:
        load_dataset(out)
    assert "image 1 (000001.png)" in str(info.value)
    cv2.imwrite(str(out / "images" / "cam1" / "000002.jpg"), np.zeros((SIZE - 8, SIZE, 3), np.uint8))
    edit_record(out, lambda r: None)
    (out / "images" / "000001.png").write_bytes(b"")
    with pytest.raises(DatasetError, match="not a readable PNG or JPEG"):
        load_dataset(out)


def test_jpeg_size_is_read_from_its_header(written):
    out = written[0]
    cv2.imwrite(str(out / "images" / "cam1" / "000002.jpg"), np.zeros((SIZE - 8, SIZE, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"image 2 \(cam1/000002.jpg\): image is 128x120"):
        load_dataset(out)


def test_duplicate_files(written):
    out = written[0]
    edit_record(out, lambda r: r.update(file="000000.png"))
    with pytest.raises(DatasetError, match="same file as image 0"):
        load_dataset(out)


def test_calibration_missing_field(written):
    out = written[0]
    path = out / "calibration.yaml"
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("xi:"))
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith(" "))
    path.write_text("\n".join(lines[:start] + lines[end:]) + "\n")
    with pytest.raises(DatasetError, match="missing field 'xi'") as info:
        load_dataset(out)
    assert str(path) in str(info.value)
    os.remove(path)
    with pytest.raises(DatasetError, match="calibration file not found"):
        load_dataset(out)


def test_bad_annotation_file(written, tmp_path):
    out = written[0]
    path = out / "annotations.json"
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "version": 3}))
    with pytest.raises(DatasetError, match="version 3 is not supported"):
        load_dataset(out)
    path.write_text(json.dumps({**doc, "format": "coco"}))
    with pytest.raises(DatasetError, match="'format' must be"):
        load_dataset(out)
    path.write_text("{" + json.dumps(doc))
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(out)
    with pytest.raises(DatasetError, match="annotation file not found"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="dataset folder not found"):
        load_dataset(tmp_path / "nowhere")


def test_write_validates_records_and_images(tmp_path, camera):
    records = make_records()
    images = make_images(camera, records)
    bad = make_records()
    bad[1].people[0].box = (1.5, -2.5, 0.0, -0.5, 1.6)
    with pytest.raises(DatasetError, match=r"record 1 \(000001.png\): person 0: box w must be positive"):
        write_dataset(tmp_path / "a", camera, bad, images, progress=False)
    with pytest.raises(DatasetError, match=r"record 0 \(000000.png\): image must be a uint8 RGB tensor"):
        write_dataset(tmp_path / "b", camera, records, [im.float() for im in images], progress=False)
    with pytest.raises(DatasetError, match="gave 2 images for 3 records"):
        write_dataset(tmp_path / "c", camera, records, images[:2], progress=False)
    with pytest.raises(DatasetError, match="more images"):
        write_dataset(tmp_path / "d", camera, records[:2], images, progress=False)
    for name in "abcd":  # nothing that looks like a dataset was left behind
        assert not (tmp_path / name / "annotations.json").exists()
    write_dataset(tmp_path / "e", camera, records, images, progress=False)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_dataset(tmp_path / "e", camera, records, images, progress=False)
    again = write_dataset(tmp_path / "e", camera, records[:1], images[:1], progress=False, overwrite=True)
    assert len(again) == 1


def test_interrupted_write_is_not_a_dataset(tmp_path, camera):
    records = make_records()
    images = make_images(camera, records)

    def stream():
        yield images[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_dataset(tmp_path / "x", camera, records, stream(), progress=False)
    assert (tmp_path / "x" / "images" / "000000.png").is_file()
    with pytest.raises(DatasetError, match="annotation file not found"):
        load_dataset(tmp_path / "x")
    assert not [p for p in (tmp_path / "x").rglob(".tmp-*")]


def test_get_dataset_paths_and_names(written):
    assert get_dataset(written[0]).records == written[1]
    assert len(get_dataset(str(written[0]))) == 3
    with pytest.raises(DatasetError, match="unknown dataset 'no-such-set'"):
        get_dataset("no-such-set")
    assert {"synth-921", "synth-multi"} <= set(ds.BUILTIN_DATASETS)
    assert ds.BUILTIN_DATASETS["synth-921"].num_images == 921
    assert ds.BUILTIN_DATASETS["synth-921"].test_fraction == 0.3


def test_builtin_cache_and_atomic_build(tmp_path, monkeypatch, one_thread):
    spec = DatasetSpec(num_images=3, image_size=SIZE, num_people=(0, 2), seed=5)
    monkeypatch.setitem(ds.BUILTIN_DATASETS, "tiny", spec)
    reference = ds.build_synthetic(tmp_path / "reference", 3, 5, image_size=SIZE, num_people=(0, 2), progress=False)
    renders = []
    original = render.SceneRenderer.render
    monkeypatch.setattr(render.SceneRenderer, "render", lambda self, seed: renders.append(seed) or original(self, seed))
    add = ds._DatasetWriter.add

    def interrupted(self, record, image):
        if len(self.records) == 1:  # the first build is interrupted after its first image
            raise KeyboardInterrupt
        add(self, record, image)

    monkeypatch.setattr(ds._DatasetWriter, "add", interrupted)
    cache = tmp_path / "cache"
    legacy = cache / ".tiny.partial-k2j4x1"  # what builds of earlier versions left behind
    legacy.mkdir(parents=True)
    with pytest.raises(KeyboardInterrupt):
        get_dataset("tiny", cache_dir=cache, progress=False)
    # nothing is named "tiny" before it is complete; the partial build stays to be resumed
    assert sorted(p.name for p in cache.iterdir()) == [".tiny.partial", ".tiny.partial-k2j4x1"]
    assert not (cache / ".tiny.partial" / "annotations.json").exists()
    monkeypatch.setattr(ds._DatasetWriter, "add", add)
    renders.clear()
    data = get_dataset("tiny", cache_dir=cache, progress=False)
    assert len(renders) == 2  # resumed: the image written before the interruption is kept
    assert data.root == cache / "tiny" and data.name == "tiny" and len(data) == 3
    assert data.records == reference.records and torch.equal(data.load_images(), reference.load_images())
    assert [p.name for p in cache.iterdir()] == ["tiny"]  # the old leftover is gone too
    assert sorted(p.name for p in (cache / "tiny").iterdir()) == ["annotations.json", "build.json", "calibration.yaml", "images"]
    assert get_dataset("tiny", cache_dir=cache).records == data.records
    assert len(renders) == 2  # reused, not rebuilt
    monkeypatch.setenv("OMNIDRL_CACHE", str(cache))
    assert get_dataset("tiny").root == cache / "tiny" and len(renders) == 2
    # a cached build whose settings differ from the registered spec is not silently reused
    monkeypatch.setitem(ds.BUILTIN_DATASETS, "tiny", DatasetSpec(3, SIZE, (0, 2), seed=6))
    with pytest.raises(DatasetError, match="other settings"):
        get_dataset("tiny")


def test_build_synthetic_is_deterministic(tmp_path):
    camera = render.synthetic_camera(image_size=SIZE)
    a = ds.build_synthetic(tmp_path / "a", 6, seed=3, image_size=SIZE, num_people=(1, 2), progress=False)
    b = ds.build_synthetic(tmp_path / "b", 6, seed=3, image_size=SIZE, num_people=(1, 2), camera=camera, progress=False)
    c = ds.build_synthetic(tmp_path / "c", 3, seed=4, image_size=SIZE, num_people=(1, 2), progress=False)
    assert a.records == b.records
    assert torch.equal(a.load_images(), b.load_images())
    assert [r.split for r in a.records].count("test") == 2  # round(0.3 * 6)
    assert all(1 <= len(r.people) <= 2 for r in a.records)
    assert all(t.startswith("room:") for r in a.records for t in r.tags)
    assert a.records[:3] != c.records
    torch.testing.assert_close(a.camera.K, camera.K)
    # every stored box is the renderer's truth for its image seed
    seeds = a.meta["generator"]["image_seeds"]
    scene = render.SceneRenderer(camera, render.RenderConfig(image_size=SIZE, num_people=(1, 2))).render(seeds[4])
    assert [p.box for p in a.records[4].people] == [tuple(float(x) for x in p.box) for p in scene.people]
    assert torch.equal(a.load_image(4), scene.image)


def test_sample_camera_ranges():
    fixed = ds.sample_camera(96, seed=0, xi=0.8, height=1.5, k1=0.01)
    reference = render.synthetic_camera(96, xi=0.8, height=1.5, distortion=(0.01, 0.0, 0.0, 0.0))
    for name in ("K", "D", "xi", "camera_from_world"):
        assert torch.equal(getattr(fixed, name), getattr(reference, name))
    drawn = [ds.sample_camera(96, seed=s, xi=(0.8, 1.0), height=(1.1, 1.6), focal=(20.0, 30.0)) for s in (0, 0, 1)]
    for cam in drawn:
        assert 0.8 <= cam.xi.item() <= 1.0 and 1.1 <= cam.center[2].item() <= 1.6 and 20 <= cam.K[0, 0].item() <= 30
    assert torch.equal(drawn[0].K, drawn[1].K) and drawn[0].xi == drawn[1].xi
    assert drawn[0].xi != drawn[2].xi
    with pytest.raises(ValueError, match="xi range"):
        ds.sample_camera(96, xi=(1.0, 0.8))


def test_make_dataset_recipe_smoke(tmp_path):
    path = Path(__file__).resolve().parents[1] / "recipes" / "make_dataset.py"
    spec = importlib.util.spec_from_file_location("make_dataset", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    out = tmp_path / "made"
    recipe.main(["--out", str(out), "--num-images", "3", "--seed", "2", "--people", "0", "2", "--image-size", "64",
                 "--xi", "0.85", "0.95", "--camera-height", "1.4", "--test-fraction", "0.34", "--image-format", "jpg"])
    data = load_dataset(out)
    assert len(data) == 3 and [r.split for r in data.records].count("test") == 1
    assert all(r.file.endswith(".jpg") and len(r.people) <= 2 for r in data.records)
    assert 0.85 <= data.camera.xi.item() <= 0.95 and data.camera.center[2].item() == pytest.approx(1.4)
    with pytest.raises(SystemExit):
        recipe.parse_args(["--out", str(out), "--num-images", "3", "--seed", "2", "--xi", "1", "2", "3"])
    # bad settings, or an existing dataset without --overwrite: one message, and the dataset already there is kept
    for extra, message in ((["--test-fraction", "1.0"], "test_fraction"), ([], "overwrite")):
        with pytest.raises(SystemExit) as exc:
            recipe.main(["--out", str(out), "--num-images", "3", "--seed", "2", "--image-size", "64", *extra])
        assert message in str(exc.value.code)
    assert len(load_dataset(out)) == 3


# ---------------------------------------------------------------------- cameras on the ceiling, randomised built-ins
def test_published_builtins_keep_their_spec_json():
    """The JSON stored in the caches of synth-921 and synth-multi: a change would refuse them."""
    assert ds._spec_json(ds.BUILTIN_DATASETS["synth-921"]) == {
        "num_images": 921, "image_size": 640, "num_people": [1, 1], "seed": 921, "test_fraction": 0.3, "val_fraction": 0.0}
    assert ds._spec_json(ds.BUILTIN_DATASETS["synth-multi"]) == {
        "num_images": 300, "image_size": 640, "num_people": [0, 4], "seed": 4242, "test_fraction": 0.3, "val_fraction": 0.0}


def test_randomised_builtins():
    dr, ceiling = ds.BUILTIN_DATASETS["synth-dr"], ds.BUILTIN_DATASETS["synth-ceiling"]
    assert dr.randomise and dr.camera == "catadioptric" and dr.num_people == (1, 4) and dr.description
    assert ds._spec_json(dr) == {"num_images": 1500, "image_size": 640, "num_people": [1, 4], "seed": 2017, "test_fraction": 0.2,
                                 "val_fraction": 0.0, "randomise": True}
    kwargs = ds._builtin_kwargs(dr)
    assert kwargs["camera"] is None and kwargs["camera_params"] is None and kwargs["camera_pool"] == 0 and kwargs["randomise"]
    assert ceiling.randomise and ceiling.camera == "fisheye" and ceiling.image_size == 512 and ceiling.num_people == (1, 8)
    assert ceiling.camera_pool == 8 and dict(ceiling.render)["person_rho"] == (0.5, 4.5)
    params = dict(ceiling.camera_params)
    assert params == {"lens": ("equidistant", "equisolid", "stereographic"), "fov": (180.0, 200.0), "height": (2.2, 3.5),
                      "radius": (0.95, 1.0), "shift": (-0.01, 0.01)}
    # the rest of the ceiling preset is as it was
    assert (ceiling.num_images, ceiling.seed, ceiling.test_fraction) == (1500, 2021, 0.2)
    assert dict(ceiling.render) == {"person_rho": (0.5, 4.5), "sitting_fraction": 0.35, "bending_fraction": 0.1,
                                    "room_styles": ("meeting", "meeting", "canteen", "office", "lab")}
    cameras, fields, drawn = ds._draw_cameras("fisheye", params, 8, ceiling.image_size, ceiling.seed)
    assert list(cameras) == [f"cam{k:02d}" for k in range(8)]
    assert len({d["lens"] for d in drawn.values()}) > 1 and len({round(d["height"], 6) for d in drawn.values()}) == 8
    for name, camera in cameras.items():
        assert isinstance(camera, OCamCamera) and camera.image_size == (512, 512)
        height = drawn[name]["height"]
        assert 2.2 <= height <= 3.5 and camera.center[2].item() == pytest.approx(height)
        assert 180 <= drawn[name]["fov_deg"] <= 200 and fields[name]["body_angle_deg"] == 0.0
        assert fields[name]["room_height"][0] > height
        render.RenderConfig.randomised(image_size=512, num_people=ceiling.num_people, **{**fields[name], **dict(ceiling.render)})


def test_everyday_ceiling_builtin_differs_from_synth_ceiling_only_in_its_look_and_seed():
    ceiling, everyday = ds.BUILTIN_DATASETS["synth-ceiling"], ds.BUILTIN_DATASETS["synth-ceiling-everyday"]
    assert everyday.camera_params == ceiling.camera_params and everyday.camera_pool == ceiling.camera_pool
    assert (everyday.num_images, everyday.image_size, everyday.num_people) == (ceiling.num_images, ceiling.image_size, ceiling.num_people)
    assert everyday.seed != ceiling.seed
    assert dict(everyday.render) == {**dict(ceiling.render), "clothing_palette": "everyday", "texture_fraction": 0.2}
    kwargs = ds._builtin_kwargs(everyday)
    render.RenderConfig.randomised(image_size=512, **{k: v for k, v in kwargs.items() if k in dict(everyday.render)})


def test_fisheye_builtin_is_generated_and_cached(tmp_path, monkeypatch, one_thread):
    spec = DatasetSpec(num_images=2, image_size=96, num_people=(1, 3), seed=7, test_fraction=0.5, camera="fisheye",
                       camera_params=(("fov", (185.0, 195.0)), ("height", 2.4)), randomise=True, render=(("sitting_fraction", 0.5),))
    monkeypatch.setitem(ds.BUILTIN_DATASETS, "tiny-ceiling", spec)
    data = get_dataset("tiny-ceiling", cache_dir=tmp_path, progress=False)
    assert (data.root / "calib_results.txt").is_file() and isinstance(data.camera, OCamCamera) and data.camera_index is None
    assert data.camera.center[2].item() == pytest.approx(2.4) and data.meta["camera"]["height"] == 2.4
    assert data.meta["builtin"] == ds._spec_json(spec) and data.meta["generator"]["render_config"]["clothing_variety"] is True
    assert len(data) == 2 and all(t.startswith("pose:") for r in data.records for p in r.people for t in p.tags)
    assert get_dataset("tiny-ceiling", cache_dir=tmp_path).records == data.records  # reused


def test_sample_fisheye_camera_ranges():
    fixed, drawn = ds.sample_fisheye_camera(128, seed=3, lens="equisolid", fov=190.0, height=2.5, radius=1.0, shift=0.0)
    reference = image_circle_camera((63.5, 63.5), 64.0, 190.0, "equisolid", 128, 2.5)
    for name in ("pol", "invpol", "distortion_center", "camera_from_world"):
        assert torch.equal(getattr(fixed, name), getattr(reference, name)), name
    assert drawn == {"lens": "equisolid", "fov_deg": 190.0, "radius": 64.0, "center": [63.5, 63.5], "height": 2.5}
    runs = [ds.sample_fisheye_camera(128, seed=s, lens=("equidistant", "stereographic"))[1] for s in (0, 0, 1, 2, 3)]
    assert runs[0] == runs[1] and runs[0] != runs[2]
    for d in runs:
        assert d["lens"] in ("equidistant", "stereographic") and 180 <= d["fov_deg"] <= 200 and 2.2 <= d["height"] <= 3.5
        assert 0.95 * 64 <= d["radius"] <= 64 and all(abs(c - 63.5) <= 1.28 for c in d["center"])
    with pytest.raises(ValueError, match="lens"):
        ds.sample_fisheye_camera(128, lens="pinhole")
    with pytest.raises(ValueError, match="fov range"):
        ds.sample_fisheye_camera(128, fov=(200.0, 180.0))


def _recipe():
    path = Path(__file__).resolve().parents[1] / "recipes" / "make_dataset.py"
    spec = importlib.util.spec_from_file_location("make_dataset", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


def test_make_dataset_recipe_fisheye_and_randomised(tmp_path, one_thread):
    recipe = _recipe()
    out = tmp_path / "ceiling"
    recipe.main(["--out", str(out), "--num-images", "3", "--seed", "4", "--people", "2", "4", "--image-size", "128",
                 "--camera", "fisheye", "--lens", "equidistant", "stereographic", "--fov", "185", "195", "--camera-height", "2.3", "3.1",
                 "--randomise", "--test-fraction", "0.34"])
    data = load_dataset(out)
    assert len(data) == 3 and isinstance(data.camera, OCamCamera) and data.camera.image_size == (128, 128)
    assert 2.3 <= data.camera.center[2].item() <= 3.1 and data.meta["camera"]["lens"] in ("equidistant", "stereographic")
    assert all(2 <= len(r.people) <= 4 for r in data.records)
    assert data.meta["generator"]["render_config"]["body_angle_deg"] == 0.0
    robot = tmp_path / "robot"
    recipe.main(["--out", str(robot), "--num-images", "2", "--seed", "4", "--image-size", "128", "--randomise", "--xi", "0.85"])
    data = load_dataset(robot)
    assert len(data) == 2 and data.camera.xi.item() == 0.85 and data.meta["generator"]["render_config"]["light_variety"] is True
    for argv in (["--camera", "fisheye", "--xi", "0.9"], ["--lens", "equisolid"], ["--fov", "190"], ["--fov", "1", "2", "3"]):
        with pytest.raises(SystemExit):
            recipe.parse_args(["--out", str(tmp_path / "x"), "--num-images", "1", "--seed", "0", *argv])


def test_every_preset_trains_on_built_ins():
    """Each preset's dataset (or every part of a union a+b) is a built-in, so its command needs no data of the user's."""
    from omnidrl.config import PRESETS

    for name, config in PRESETS.items():
        parts = config.data.dataset.split("+")
        assert all(p in ds.BUILTIN_DATASETS for p in parts), (name, config.data.dataset)
    assert PRESETS["ceiling"].data.dataset.split("+") == ["synth-ceiling", "synth-ceiling-everyday"]
