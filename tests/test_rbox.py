"""Rotated-box annotations (CEPDOF-style) and scoring outlines against them, against hand-derived areas."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from omnidrl.rbox import RBoxError, enclosing_rbox, load_rbox_annotations, rbox_corners, region_iou, score_against_rboxes


def square(x0, y0, side):
    return np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]], dtype=np.float64)


def test_region_iou_by_hand():
    a = square(10, 10, 40)
    assert region_iou(a, a) == pytest.approx(1.0)
    # shifted by half its side: intersection 20 x 40 = 800, union 2 * 1600 - 800 = 2400
    assert region_iou(a, square(30, 10, 40)) == pytest.approx(1 / 3)
    assert region_iou(a, square(200, 200, 10)) == 0.0
    # a square inside another: 10^2 / 40^2
    assert region_iou(square(20, 20, 10), a) == pytest.approx(100 / 1600)
    # a concave L shape (three 10 x 10 cells) against the square holding it (four cells), and against one
    # cell-sized square over its notch and one cell: 100 of 300 + 100 - 100
    L = np.array([[0, 0], [20, 0], [20, 10], [10, 10], [10, 20], [0, 20]], dtype=np.float64)
    assert region_iou(L, square(0, 0, 20)) == pytest.approx(0.75)
    assert region_iou(L, np.array([[5, 5], [15, 5], [15, 15], [5, 15]], dtype=np.float64)) == pytest.approx(75 / (300 + 100 - 75))
    # a square turned 45 degrees inside an axis-aligned one: the diamond's area, half the square's
    diamond = np.array([[20, 0], [40, 20], [20, 40], [0, 20]], dtype=np.float64)
    assert region_iou(diamond, square(0, 0, 40)) == pytest.approx(0.5)


def test_rbox_corners_follow_opencv_and_clockwise_degrees():
    c = rbox_corners([100, 50, 40, 20, 90])  # turned a quarter: 20 wide along x, 40 tall along y
    assert c[:, 0].max() - c[:, 0].min() == pytest.approx(20) and c[:, 1].max() - c[:, 1].min() == pytest.approx(40)
    assert c.mean(0) == pytest.approx([100, 50])
    # 30 degrees clockwise in the image (y down): the long side's direction is (cos 30, sin 30)
    c = rbox_corners([0, 0, 40, 4, 30])
    edges = np.diff(np.concatenate((c, c[:1])), axis=0)
    long = edges[np.argmax(np.linalg.norm(edges, axis=1))]
    assert abs(math.degrees(math.atan2(long[1], long[0])) % 180 - 30) < 1e-4


def test_enclosing_rbox_of_a_rotated_rectangle_is_itself():
    rect = [320.0, 240.0, 80.0, 30.0, 25.0]
    box = enclosing_rbox(rbox_corners(rect))
    assert box[2] * box[3] == pytest.approx(80 * 30, rel=1e-3)
    assert region_iou(rbox_corners(box), rbox_corners(rect)) == pytest.approx(1.0, abs=1e-4)


def test_scoring_counts_matches_once_and_ap_by_hand():
    gt = [np.array([[50, 50, 40, 40, 0], [200, 200, 40, 40, 0]]), np.array([[100, 100, 30, 30, 0]])]
    det = [
        # a perfect match (0.9), a duplicate of it (0.8: a false positive), a miss of nobody (0.3)
        ([rbox_corners(gt[0][0]), rbox_corners(gt[0][0]), square(400, 400, 10)], [0.9, 0.8, 0.3]),
        # the second image's person at IoU 1/3 (shifted by half): below 0.5, a false positive (0.7)
        ([rbox_corners([115, 100, 30, 30, 0])], [0.7]),
    ]
    m = score_against_rboxes(det, gt)
    assert m["people"] == 3 and m["detections"] == 4 and m["true_positives"] == 1
    assert m["precision"] == pytest.approx(0.25) and m["recall"] == pytest.approx(1 / 3)
    # ranked 0.9 (tp), 0.8, 0.7, 0.3: precision 1 up to recall 1/3, nothing beyond -> 34 of 101 points
    assert m["ap50"] == pytest.approx(34 / 101)
    assert m["matched_iou"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same images"):
        score_against_rboxes(det[:1], gt)


def write(tmp_path, data, name="ann.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


GOOD = {"images": [{"id": 1, "file_name": "a.jpg", "width": 100, "height": 80}, {"id": "b", "file_name": "b.jpg", "width": 100, "height": 80}],
        "annotations": [{"image_id": 1, "bbox": [10, 20, 5, 8, -12.5], "category_id": 1},
                        {"image_id": 1, "bbox": [1, 2, 3, 4, 0], "category_id": 2},
                        {"image_id": "b", "bbox": [50, 40, 10, 20, 90], "category_id": 1, "iscrowd": 1}],
        "categories": [{"id": 1, "name": "person"}]}


def test_load_rbox_annotations(tmp_path):
    images = load_rbox_annotations(write(tmp_path, GOOD))
    assert [i.file_name for i in images] == ["a.jpg", "b.jpg"] and (images[0].width, images[0].height) == (100, 80)
    assert images[0].rboxes.tolist() == [[10, 20, 5, 8, -12.5]]  # other categories and crowds are left out
    assert images[1].rboxes.shape == (0, 5)


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("images"), "'images' and 'annotations'"),
    (lambda d: d["images"][0].pop("width"), r"images\[0\]: needs id"),
    (lambda d: d["images"].append(dict(d["images"][0])), "used twice"),
    (lambda d: d["annotations"][0].update(image_id=9), "not among the images"),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, 3]), r"annotations\[0\]: bbox must be"),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, float("nan"), 4, 0]), "finite number"),
    (lambda d: d["annotations"][0].update(bbox=[1, 2, -3, 4, 0]), "positive"),
])
def test_bad_rbox_annotations_name_the_entry(tmp_path, change, message):
    data = json.loads(json.dumps(GOOD))
    change(data)
    text = json.dumps(data).replace("NaN", "NaN")
    with pytest.raises(RBoxError, match=message):
        load_rbox_annotations(write(tmp_path, text))


def test_unreadable_rbox_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_rbox_annotations(tmp_path / "missing.json")
    with pytest.raises(RBoxError, match="not valid JSON"):
        load_rbox_annotations(write(tmp_path, "{'images': ["))
    with pytest.raises(RBoxError, match="nested too deeply"):
        load_rbox_annotations(write(tmp_path, "[" * 100_000 + "]" * 100_000))


# ------------------------------------------------------------------ world boxes fitted to rotated boxes
def _fisheye(size=256, height=2.6):
    from omnidrl.lenses import image_circle_camera

    return image_circle_camera(((size - 1) / 2, (size - 1) / 2), size / 2 - 2, 180.0, "equidistant", size, height)


@pytest.mark.parametrize("box", [(1.6, 0.4, 0.0, 0.6, 1.7), (2.8, -2.2, 0.0, 0.8, 1.25), (0.9, 3.0, 0.0, 0.5, 1.1)])
def test_fit_world_box_recovers_a_projected_box(box):
    import torch

    from omnidrl.geometry import box_outline
    from omnidrl.rbox import fit_world_box

    cam = _fisheye()
    truth = torch.tensor([box], dtype=torch.float64)
    outline = box_outline(cam, truth)[0].numpy()
    rbox = enclosing_rbox(outline)
    truth_iou = region_iou(outline, rbox_corners(rbox))  # the true box is one candidate: the fit must do as well
    fitted, iou = fit_world_box(cam, rbox)
    assert fitted.shape == (5,) and fitted[2] == 0.0
    assert iou == pytest.approx(region_iou(box_outline(cam, torch.from_numpy(fitted[None]))[0].numpy(), rbox_corners(rbox)), abs=1e-9)
    assert iou >= truth_iou - 0.02
    assert abs(math.remainder(fitted[1] - box[1], 2 * math.pi)) < 0.05  # the azimuth is the rectangle's
    assert abs(fitted[0] - box[0]) < 0.35 * box[0]


def test_fit_world_box_refuses_a_rectangle_off_the_floor():
    from omnidrl.rbox import fit_world_box

    cam = _fisheye()
    with pytest.raises(ValueError, match="never meets the plane"):
        fit_world_box(cam, [127.5, 127.5, 10, 10, 0], z=5.0)  # the plane above the camera
    for bad in ([127.5, 127.5, 10, 10], [127.5, float("nan"), 10, 10, 0], [127.5, 127.5, -1, 10, 0], "box"):
        with pytest.raises(ValueError, match="rbox must be"):
            fit_world_box(cam, bad)


def _rbox_frames(tmp_path, cam, boxes_per_image, size):
    import cv2
    import torch

    from omnidrl.geometry import box_outline

    (tmp_path / "frames").mkdir()
    images, annotations = [], []
    rng = np.random.default_rng(0)
    for i, boxes in enumerate(boxes_per_image):
        name = f"f{i}.jpg"
        cv2.imwrite(str(tmp_path / "frames" / name), rng.integers(0, 255, (size, size, 3), dtype=np.uint8))
        images.append({"id": i, "file_name": name, "width": size, "height": size})
        for b in boxes:
            rb = enclosing_rbox(box_outline(cam, torch.tensor([b], dtype=torch.float64))[0].numpy())
            annotations.append({"image_id": i, "bbox": rb, "category_id": 1})
    return write(tmp_path, {"images": images, "annotations": annotations})


def test_import_rbox_dataset_writes_world_boxes_of_scaled_frames(tmp_path):
    import torch

    from omnidrl.data.dataset import load_dataset
    from omnidrl.geometry import box_outline
    from omnidrl.rbox import import_rbox_dataset

    cam = _fisheye(256)
    people = [[(1.6, 0.4, 0.0, 0.6, 1.7), (2.5, -2.0, 0.0, 0.7, 1.2)], [(1.2, 2.5, 0.0, 0.6, 1.6)]]
    ann = _rbox_frames(tmp_path, cam, people, 256)
    ds = import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, scale=0.5, progress=False)
    again = load_dataset(tmp_path / "ds")
    assert [len(r.people) for r in again.records] == [2, 1] and {r.split for r in again.records} == {"test"}
    small = again.cameras[0]
    assert (small.width, small.height) == (128, 128)
    assert ds.meta["rbox_import"]["people"] == 3
    for rec, boxes in zip(again.records, people):
        for person, truth in zip(rec.people, boxes):
            iou = float(person.tags[0].split(":")[1])
            assert iou > 0.6
            # the stored box, through the stored (halved) camera, overlaps the halved rectangle as tagged
            full = enclosing_rbox(box_outline(cam, torch.tensor([truth], dtype=torch.float64))[0].numpy())
            half = [(full[0] + 0.5) / 2 - 0.5, (full[1] + 0.5) / 2 - 0.5, full[2] / 2, full[3] / 2, full[4]]
            got = region_iou(box_outline(small, torch.tensor([person.box], dtype=torch.float64))[0].numpy(), rbox_corners(half))
            assert got == pytest.approx(iou, abs=2e-3)
            assert abs(math.remainder(person.box[1] - truth[1], 2 * math.pi)) < 0.06
    with pytest.raises(FileExistsError):
        import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, scale=0.5, progress=False)
    kept = import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, scale=0.5, min_iou=0.999, overwrite=True,
                               progress=False)
    assert sum(len(r.people) for r in kept.records) == 0  # nobody fits that well


def test_import_rbox_dataset_holds_one_frame_at_a_time(tmp_path, monkeypatch):
    """The frames are read, resized and written one by one: when a frame is decoded, no frame decoded
    before it but the last is still alive (a whole sequence of thousands of frames never sits in memory),
    and the images written are the frames."""
    import gc
    import weakref

    import cv2

    import omnidrl.io
    from omnidrl.rbox import import_rbox_dataset

    cam = _fisheye(256)
    ann = _rbox_frames(tmp_path, cam, [[(1.6, 0.4, 0.0, 0.6, 1.7)]] * 4, 256)
    decode, alive, most = omnidrl.io.decode_image, [], [0]

    def counting(data, where):
        gc.collect()
        most[0] = max(most[0], sum(r() is not None for r in alive))
        image = decode(data, where)
        alive.append(weakref.ref(image))
        return image

    monkeypatch.setattr(omnidrl.io, "decode_image", counting)
    ds = import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, progress=False)
    assert len(alive) == 8 and most[0] <= 1  # each frame read twice (checked and fitted, then written)
    written = cv2.imread(str(tmp_path / "ds" / "images" / "f2.png"))
    assert np.array_equal(written, cv2.imread(str(tmp_path / "frames" / "f2.jpg"))) and len(ds) == 4


def test_import_rbox_dataset_refuses_bad_frames(tmp_path):
    from omnidrl.rbox import import_rbox_dataset

    cam = _fisheye(256)
    ann = _rbox_frames(tmp_path, cam, [[(1.6, 0.4, 0.0, 0.6, 1.7)]], 256)
    with pytest.raises(FileNotFoundError, match="f0.jpg"):
        import_rbox_dataset(tmp_path / "ds", tmp_path / "elsewhere", ann, cam, progress=False)
    with pytest.raises(RBoxError, match="the calibration 128x128"):
        import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam.scaled(0.5), progress=False)
    for bad in (0, -1, float("nan"), 5, True):
        with pytest.raises(ValueError, match="scale"):
            import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, scale=bad, progress=False)
    with pytest.raises(ValueError, match="split"):
        import_rbox_dataset(tmp_path / "ds", tmp_path / "frames", ann, cam, split="all", progress=False)
    assert not (tmp_path / "ds" / "annotations.json").exists()


def test_import_rboxes_recipe(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from omnidrl.data.dataset import load_dataset

    cam = _fisheye(256)
    ann = _rbox_frames(tmp_path, cam, [[(1.6, 0.4, 0.0, 0.6, 1.7)], [(2.0, -1.0, 0.0, 0.6, 1.3)]], 256)
    recipe = Path(__file__).resolve().parents[1] / "recipes" / "import_rboxes.py"
    circle = (tmp_path / "circle.json")
    circle.write_text(json.dumps({"default": {"cx": 127.5, "cy": 127.5, "r": 126.0}}))  # the camera _fisheye models
    args = [sys.executable, str(recipe), "--images", str(tmp_path / "frames"), "--annotations", str(ann), "--circle-json",
            str(circle), "--size", "128", "--out", str(tmp_path / "ds"), "--no-progress"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "2 frames, 2 people" in done.stdout
    ds = load_dataset(tmp_path / "ds")
    assert ds.cameras[0].width == 128 and all(float(r.people[0].tags[0].split(":")[1]) > 0.6 for r in ds.records)
    again = subprocess.run(args, capture_output=True, text=True, timeout=600)  # a dataset there: refused, not replaced
    assert again.returncode != 0 and "error:" in again.stderr and "Traceback" not in again.stderr
    circle.write_text("{")
    bad = subprocess.run(args[:-2] + [str(tmp_path / "ds2"), "--no-progress"], capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "circle.json" in bad.stderr and "Traceback" not in bad.stderr
