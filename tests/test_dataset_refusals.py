"""Bad dataset input refused with one clear error naming the file, record and field: truncated images,
boxes and calibrations beyond physical bounds, two names of one file, links out of images/, deep JSON."""

import json
import math
import os
import re

import cv2
import numpy as np
import pytest
import torch

from omnidrl.camera import CalibrationError, UnifiedCamera, look_down_pose
from omnidrl.data import dataset as ds
from omnidrl.data.dataset import DatasetError, ImageRecord, PersonRecord, load_dataset, write_dataset
from omnidrl.data.render import synthetic_camera
from omnidrl.geometry import box_mask
from omnidrl.lenses import image_circle_camera
from omnidrl.ocam import OCamCamera

SIZE = 96
K = [[36.0, 0.0, 47.5], [0.0, 36.0, 47.5], [0.0, 0.0, 1.0]]
BOXES = [(2.0, 0.4, 0.0, 0.6, 1.7), (2.5, -1.2, 0.0, 0.6, 1.7), (1.8, 2.5, 0.0, 0.6, 1.7)]


@pytest.fixture(scope="module")
def camera():
    return UnifiedCamera.from_opencv(K, [0, 0, 0, 0], 0.9, (SIZE, SIZE), look_down_pose(1.3))


def images_of(camera):
    rng = np.random.default_rng(0)
    out = []
    for box in BOXES:
        image = torch.from_numpy(rng.integers(0, 120, (3, SIZE, SIZE), dtype=np.uint8))
        image[:, box_mask(camera, torch.tensor(box, dtype=torch.float64))] = 220
        out.append(image)
    return out


@pytest.fixture()
def written(tmp_path, camera):
    records = [ImageRecord("000000.png", "train", [PersonRecord(BOXES[0])]), ImageRecord("000001.png", "train", [PersonRecord(BOXES[1])]),
               ImageRecord("sub/000002.jpg", "test", [PersonRecord(BOXES[2])])]
    out = tmp_path / "data"
    write_dataset(out, camera, records, images_of(camera), progress=False)
    return out


def edit(root, i, change):
    path = root / "annotations.json"
    doc = json.loads(path.read_text())
    change(doc["images"][i])
    path.write_text(json.dumps(doc))


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# ---------------------------------------------------------------------- 1. truncated images
@pytest.mark.parametrize("index, file", [(1, "000001.png"), (2, "sub/000002.jpg")])
def test_truncated_image_is_refused_naming_it(written, index, file):
    path = written / "images" / file
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # the header (and so the size) intact
    data = load_dataset(written)  # headers only: still loads
    with pytest.raises(DatasetError) as exc:
        data.load_image(index)
    text = one_line(exc)
    assert f"image {index} ({file})" in text and str(path) in text and "truncated" in text
    with pytest.raises(DatasetError, match=rf"image {index} \({file}\): .*truncated"):
        data.verify_images()
    assert torch.equal(data.load_image(0), images_of(data.camera)[0])  # the others are fine


def test_verify_images_stops_at_the_first_bad_file(written):
    data = load_dataset(written)
    data.verify_images()
    (written / "images" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40 + b"IEND\xaeB`\x82")
    (written / "images" / "sub" / "000002.jpg").write_bytes(b"\xff\xd8" + b"\x00" * 10)
    with pytest.raises(DatasetError, match=r"image 1 \(000001.png\): .*not a readable image"):
        data.verify_images()


def test_16_bit_images_lose_their_low_byte(tmp_path, camera):
    values = np.arange(SIZE * SIZE * 3, dtype=np.int64).reshape(SIZE, SIZE, 3) * 151 % 65536
    records = [ImageRecord("deep.png", "train", [])]
    data = write_dataset(tmp_path / "d", camera, records, [torch.zeros(3, SIZE, SIZE, dtype=torch.uint8)], progress=False)
    cv2.imwrite(str(tmp_path / "d" / "images" / "deep.png"), values.astype(np.uint16))  # BGR on disk
    expected = torch.from_numpy((values[..., ::-1] // 256).astype(np.uint8).copy()).permute(2, 0, 1)
    assert torch.equal(data.load_image(0), expected)


# ---------------------------------------------------------------------- 2. physical bounds
def _box(k, value):
    def change(rec):
        rec["people"][0]["box"][k] = value
    return change


BAD_BOXES = {
    "w of a million metres": (_box(3, 1e6), "box w = 1e+06 is out of bounds"),
    "z 50 m below the floor": (_box(2, -50.0), "box z = -50 is out of bounds"),
    "a box of 1e300": (lambda r: r["people"][0].update(box=[1e300] * 5), "box rho = 1e+300 is out of bounds"),
    "rho beyond 100 m": (_box(0, 150.0), "box rho = 150 is out of bounds"),
    "h of 11 m": (_box(4, 11.0), "box h = 11 is out of bounds"),
    "beta beyond two turns": (_box(1, 7.0), "box beta = 7 is out of bounds"),
    "negative w": (_box(3, -0.5), "box w must be positive"),
}


@pytest.mark.parametrize("case", sorted(BAD_BOXES))
def test_boxes_beyond_physical_bounds_are_refused_by_the_loader(written, case):
    change, message = BAD_BOXES[case]
    edit(written, 1, change)
    with pytest.raises(DatasetError, match=re.escape(message)) as exc:
        load_dataset(written)
    text = one_line(exc)
    assert "image 1 (000001.png): person 0" in text
    assert "physical bounds: 0 < rho <= 100 m, |beta| <= 2 pi, |z| <= 10 m, 0 < w <= 10 m, 0 < h <= 10 m" in text


def test_boxes_beyond_physical_bounds_are_refused_by_the_writer(tmp_path, camera):
    images = images_of(camera)
    for box, message in (((2.0, 0.4, 0.0, 1e6, 1.7), "box w = 1e+06"), ((2.0, 0.4, -50.0, 0.6, 1.7), "box z = -50"),
                         ((1e300,) * 5, "box rho = 1e+300")):
        with pytest.raises(DatasetError, match=re.escape(f"record 0 (a.png): person 0: {message} is out of bounds (physical bounds")):
            write_dataset(tmp_path / "w", camera, [ImageRecord("a.png", "train", [PersonRecord(box)])], images[:1], progress=False)
    assert ds.BOX_BOUNDS == {"rho": (0.0, 100.0), "beta": (-2 * math.pi, 2 * math.pi), "z": (-10.0, 10.0), "w": (0.0, 10.0), "h": (0.0, 10.0)}


GOOD = {"K": [[300.0, 0.5, 320.0], [0.0, 301.0, 240.0], [0.0, 0.0, 1.0]], "D": [-0.1, 0.02, 1e-3, -1e-3], "xi": 0.9,
        "image_size": (640, 480), "camera_from_world": look_down_pose(1.3).numpy()}


def _K(row, col, value):
    K = [list(r) for r in GOOD["K"]]
    K[row][col] = value
    return {"K": K}


def _pose(t):
    pose = look_down_pose(1.3).numpy().copy()
    pose[:3, 3] = t
    return {"camera_from_world": pose}


BAD_CALIBRATIONS = {
    "fx 1e-300": (_K(0, 0, 1e-300), r"focal length fx \(K\[0,0\]\) must lie in \[1, 64000\] pixels"),
    "fy a million": (_K(1, 1, 1e6), r"focal length fy \(K\[1,1\]\) must lie in"),
    "skew 1e4": (_K(0, 1, 1e4), r"skew s \(K\[0,1\]\) must satisfy \|s\| <= 10 fx"),
    "cx far left": (_K(0, 2, -700.0), r"principal point cx \(K\[0,2\]\) must lie in \[-640, 1280\]"),
    "cy far below": (_K(1, 2, 1000.0), r"principal point cy \(K\[1,2\]\) must lie in \[-480, 960\]"),
    "xi 1000": ({"xi": 1000.0}, "xi must be <= 100"),
    "k1 1000": ({"D": [1000.0, 0, 0, 0]}, r"distortion coefficient k1 must satisfy \|k1\| <= 100"),
    "p2 -1000": ({"D": [0, 0, 0, -1000.0]}, r"distortion coefficient p2 must satisfy \|p2\| <= 100"),
    "pose 10 km away": (_pose([1e4, 0.0, 0.0]), r"translation t must be at most 1000 m long, got \|t\| = 10000 m"),
}


@pytest.mark.parametrize("case", sorted(BAD_CALIBRATIONS))
def test_calibrations_beyond_sanity_bounds_are_refused(case):
    change, message = BAD_CALIBRATIONS[case]
    with pytest.raises(CalibrationError, match=message):
        UnifiedCamera.from_opencv(**{**GOOD, **change})


def test_existing_cameras_lie_inside_the_calibration_bounds():
    UnifiedCamera.from_opencv(**GOOD)
    UnifiedCamera.from_opencv(np.eye(3), [0, 0, 0, 0], 0.9, (2048, 2048))  # the normalised plane (synthetic_camera's helper)
    for size in (16, 640, 2048):
        synthetic_camera(size)
        synthetic_camera(size, xi=1.4, distortion=(-0.05, 0.01, 1e-3, -1e-3), max_elevation_deg=20.0)
    for size, lens in ((16, "equisolid"), (512, "equidistant"), (2048, "stereographic")):
        image_circle_camera(((size - 1) / 2, (size - 1) / 2), size / 2, 200.0, lens, size, 3.5).scaled(0.5)
    for seed in range(20):
        ds.sample_fisheye_camera(64, seed, lens=("equidistant", "equisolid", "stereographic"))


def test_a_dataset_calibration_beyond_bounds_is_named(written):
    path = written / "calibration.yaml"
    text = path.read_text()
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("camera_matrix:"))
    data_line = next(i for i in range(start, len(lines)) if "data:" in lines[i])
    lines[data_line] = lines[data_line].replace("data: [ 36.", "data: [ 1.0e-300")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"calibration.yaml: K's focal length fx \(K\[0,0\]\) must lie in") as exc:
        load_dataset(written)
    assert str(path) in one_line(exc)


OCAM = dict(pol=[-60.0, 0.0, 0.004], invpol=None, xc=47.5, yc=47.5, width=SIZE, height=SIZE)
BAD_OCAM = {
    "pol[0] tiny": ({"pol": [-1e-6, 0.0, 1e-3]}, r"\|pol\[0\]\| <= 9600 pixels .*got -1e-06"),
    "pol[0] huge": ({"pol": [-1e9, 0.0, 1e-3]}, r"0.96 <= \|pol\[0\]\| <= 9600"),
    "centre row far off": ({"xc": 1e5}, r"the centre's row xc must lie in \[-96, 192\]"),
    "centre column far off": ({"yc": -1e3}, r"the centre's column yc must lie in \[-96, 192\]"),
    "stretch c 50": ({"c": 50.0}, r"affine parameters must satisfy 0.1 <= c <= 10"),
    "pose 10 km away": ({"camera_from_world": _pose([0.0, 1e4, 0.0])["camera_from_world"]}, "translation t must be at most 1000 m"),
    "not finite": ({"pol": [-60.0, math.nan]}, "pol must be finite"),
}


@pytest.mark.parametrize("case", sorted(BAD_OCAM))
def test_ocamcalib_calibrations_beyond_sanity_bounds_are_refused(case):
    change, message = BAD_OCAM[case]
    with pytest.raises(CalibrationError, match=message):
        OCamCamera.from_ocamcalib(**{**OCAM, **change})


def test_a_dataset_ocamcalib_calibration_beyond_bounds_is_named(tmp_path):
    camera = OCamCamera.from_ocamcalib(**OCAM, camera_from_world=look_down_pose(2.6))
    data = write_dataset(tmp_path / "o", camera, [ImageRecord("a.png", "train", [])], [torch.zeros(3, SIZE, SIZE, dtype=torch.uint8)],
                         progress=False)
    path = data.root / "calib_results.txt"
    path.write_text(path.read_text().replace("47.5 47.5", "47.5 4750.0"))
    with pytest.raises(DatasetError, match=r"calib_results.txt: the centre's column yc must lie in") as exc:
        load_dataset(data.root)
    one_line(exc)


# ---------------------------------------------------------------------- 3. one file, one name
@pytest.mark.parametrize("alias", ["./000000.png", "sub//000002.jpg", "sub/./000002.jpg", "sub/", "/000000.png"])
def test_unnormalised_names_are_refused(written, alias):
    edit(written, 1, lambda r: r.update(file=alias))
    with pytest.raises(DatasetError, match=r"'file' must be a normalised relative path inside 'images/' \('/' separators; "
                                           r"no '.', '..' or empty parts") as exc:
        load_dataset(written)
    assert "image 1" in one_line(exc)


def test_the_writer_refuses_unnormalised_names(tmp_path, camera):
    records = [ImageRecord("000004.png", "train", []), ImageRecord("./000004.png", "train", [])]
    with pytest.raises(DatasetError, match=r"record 1 \(./000004.png\): 'file' must be a normalised relative path"):
        write_dataset(tmp_path / "w", camera, records, images_of(camera)[:2], progress=False)


@pytest.mark.parametrize("link", ["symbolic", "hard"])
def test_two_names_of_one_file_are_duplicates(written, link):
    images = written / "images"
    alias = images / "alias.png"
    if link == "symbolic":
        alias.symlink_to("000000.png")
    else:
        os.link(images / "000000.png", alias)
    edit(written, 1, lambda r: r.update(file="alias.png"))
    with pytest.raises(DatasetError, match=r"image 1 \(alias.png\): the same file as image 0 \(000000.png\): both resolve to") as exc:
        load_dataset(written)
    one_line(exc)


# ---------------------------------------------------------------------- 4. links out of images/
def test_links_out_of_images_are_refused(written, tmp_path):
    images = written / "images"
    outside = tmp_path / "outside.png"
    outside.write_bytes((images / "000001.png").read_bytes())
    (images / "000001.png").unlink()
    (images / "000001.png").symlink_to(outside)
    with pytest.raises(DatasetError, match=r"image 1 \(000001.png\): .*000001.png resolves to .*outside.png, outside .*images "
                                           r"\(a symbolic link in images/ may only point inside it\)") as exc:
        load_dataset(written)
    one_line(exc)
    (images / "000001.png").unlink()
    (images / "000001.png").write_bytes(outside.read_bytes())
    data = load_dataset(written)
    # a linked folder
    other = tmp_path / "other"
    os.rename(images / "sub", other)
    (images / "sub").symlink_to(other, target_is_directory=True)
    with pytest.raises(DatasetError, match=r"image 2 \(sub/000002.jpg\): .* outside .*\(a symbolic link in images/"):
        load_dataset(written)
    with pytest.raises(DatasetError, match="outside"):
        data.load_image(2)  # a dataset loaded before the link appeared


def test_links_inside_images_are_fine(written):
    images = written / "images"
    (images / "view").symlink_to("sub", target_is_directory=True)
    edit(written, 2, lambda r: r.update(file="view/000002.jpg"))
    data = load_dataset(written)
    assert data.load_image(2).shape == (3, SIZE, SIZE)


# ---------------------------------------------------------------------- 5. deep JSON
@pytest.mark.parametrize("where", ["top", "meta"])
def test_deeply_nested_annotations_give_one_line(written, where):
    path = written / "annotations.json"
    deep = "[" * 100_000 + "]" * 100_000
    if where == "top":
        path.write_text(deep)
    else:
        doc = json.loads(path.read_text())
        path.write_text(json.dumps(doc).replace('"meta": {}', f'"meta": {{"x": {deep}}}'))
    with pytest.raises(DatasetError, match=r"annotations.json: JSON nested too deeply to read") as exc:
        load_dataset(written)
    assert exc.value.__suppress_context__
    one_line(exc)
