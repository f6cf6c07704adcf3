"""Dataset format version 2: a camera per image (writing, loading, refusals, environments, synthetic camera pools)."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose, save_calibration
from omnidrl.config import get_preset
from omnidrl.data import dataset as ds
from omnidrl.data import render
from omnidrl.data.dataset import DatasetError, ImageRecord, PersonRecord, load_dataset, write_dataset
from omnidrl.envs import first_images, make_env
from omnidrl.geometry import box_mask
from omnidrl.lenses import image_circle_camera
from omnidrl.ocam import OCamCamera

SIZE = 128
BOX = (2.0, 0.3, 0.0, 0.6, 1.7)  # imaged by all three cameras
HIGH_BOX = (0.3, 0.0, 2.5, 0.2, 0.4)  # 1.2-1.6 m above the robots' viewpoint, beyond their mirrors; below the ceiling camera


@pytest.fixture(scope="module")
def cameras():
    robot = UnifiedCamera.from_opencv([[40.0, 0, 63.5], [0, 41.0, 63.0], [0, 0, 1]], [0.01, -0.002, 1e-4, -2e-4], 0.9,
                                      (SIZE, SIZE), look_down_pose(1.3))
    tall = UnifiedCamera.from_opencv([[34.0, 0, 64.0], [0, 34.0, 63.5], [0, 0, 1]], [0, 0, 0, 0], 1.0, (SIZE, SIZE), look_down_pose(1.6))
    ceiling = image_circle_camera((63.5, 63.5), 63.0, 190.0, "equidistant", SIZE, 3.0)
    return {"robot": robot, "ceiling": ceiling, "tall": tall}


def painted(camera, boxes, shade):
    image = torch.full((3, SIZE, SIZE), shade, dtype=torch.uint8)
    for box in boxes:
        image[:, box_mask(camera, torch.tensor(box, dtype=torch.float64))] = torch.tensor([200, 60, 30], dtype=torch.uint8)[:, None]
    return image


def several(cameras):
    """Records of four images taken with three cameras, and their images."""
    plan = [("robot", "train", [BOX]), ("ceiling", "test", [BOX, HIGH_BOX]), ("tall", "train", []), ("ceiling", "train", [HIGH_BOX])]
    records = [ImageRecord(f"{i:03d}.png", split, [PersonRecord(b) for b in boxes], camera=name)
               for i, (name, split, boxes) in enumerate(plan)]
    images = [painted(cameras[r.camera], [p.box for p in r.people], 40 + 30 * i) for i, r in enumerate(records)]
    return records, images


@pytest.fixture()
def written(tmp_path, cameras):
    records, images = several(cameras)
    out = tmp_path / "multi"
    write_dataset(out, cameras, records, images, progress=False, name="multi")
    return out, records, images


def test_several_cameras_round_trip(written, cameras):
    out, records, images = written
    doc = json.loads((out / "annotations.json").read_text())
    assert doc["version"] == 2
    assert doc["cameras"] == {"robot": "cameras/robot.yaml", "ceiling": "cameras/ceiling.txt", "tall": "cameras/tall.yaml"}
    assert [r["camera"] for r in doc["images"]] == ["robot", "ceiling", "tall", "ceiling"]
    assert not (out / "calibration.yaml").exists() and not (out / "calib_results.txt").exists()
    data = load_dataset(out)
    assert data.records == records and data.camera_names == ["robot", "ceiling", "tall"]
    assert data.camera_index.dtype == torch.long and data.camera_index.tolist() == [0, 1, 2, 1]
    assert isinstance(data.cameras[1], OCamCamera) and torch.equal(data.cameras[1].pol, cameras["ceiling"].pol)
    for name in ("robot", "tall"):
        cam = data.cameras[data.camera_names.index(name)]
        assert cam.dtype == torch.float64 and cam.device.type == "cpu"
        for field in ("K", "D", "xi", "camera_from_world"):
            assert torch.equal(getattr(cam, field), getattr(cameras[name], field))
    with pytest.raises(DatasetError, match=r"'multi' holds 3 cameras \(robot, ceiling, tall\).*dataset.cameras with dataset.camera_index"):
        data.camera
    assert data.camera_of(3) is data.cameras[1] and data.camera_of(-2) is data.cameras[2]
    for i in range(4):
        assert torch.equal(data.load_image(i), images[i])
    train = data.split("train")
    assert train.cameras == data.cameras and train.camera_names == data.camera_names and train.camera_index.tolist() == [0, 2, 1]
    part = data.subset(data.records[1:2], "one")
    assert part.root == data.root and part.meta == data.meta and part.camera_index.tolist() == [1] and part.cameras == data.cameras
    head = first_images(data, 2)
    assert head.name == "multi[:2]" and head.camera_index.tolist() == [0, 1] and head.cameras is not data.cameras
    assert "cameras=3" in repr(data)


def test_one_camera_is_written_as_version_1(tmp_path, cameras):
    records = [ImageRecord("a.png", "train", [PersonRecord(BOX)], camera="robot"), ImageRecord("b.png", "test", [])]
    images = [painted(cameras["robot"], [BOX], 50), painted(cameras["robot"], [], 60)]
    data = write_dataset(tmp_path / "one", {"robot": cameras["robot"]}, records, images, progress=False)
    doc = json.loads((tmp_path / "one" / "annotations.json").read_text())
    assert doc["version"] == 1 and "cameras" not in doc and all("camera" not in r for r in doc["images"])
    assert (tmp_path / "one" / "calibration.yaml").is_file() and not (tmp_path / "one" / "cameras").exists()
    assert data.camera_names == ["calibration.yaml"] and data.camera_index is None and len(data.cameras) == 1
    assert data.camera is data.cameras[0] and [r.camera for r in data.records] == [None, None]
    with pytest.raises(DatasetError, match="the dataset's one camera is 'calibration.yaml'"):
        write_dataset(tmp_path / "two", cameras["robot"], [ImageRecord("a.png", "train", [], camera="robot")], images[:1], progress=False)


def test_writer_refusals(tmp_path, cameras):
    records, images = several(cameras)
    nameless = [ImageRecord(r.file, r.split, r.people) for r in records]
    with pytest.raises(DatasetError, match=r"record 0 \(000.png\): 'camera' must name one of the dataset's cameras"):
        write_dataset(tmp_path / "a", cameras, nameless, images, progress=False)
    big = UnifiedCamera.from_opencv([[40.0, 0, 80], [0, 40.0, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))
    with pytest.raises(DatasetError, match=r"all cameras must have one image size: 'robot' is 128x128 but 'big' is 160x160"):
        write_dataset(tmp_path / "b", {"robot": cameras["robot"], "big": big}, records[:1], images[:1], progress=False)
    with pytest.raises(DatasetError, match="camera name"):
        write_dataset(tmp_path / "c", {"robot": cameras["robot"], "../up": cameras["tall"]}, records[:1], images[:1], progress=False)
    # the high box is not imaged by the robot camera: refused for it, fine for the ceiling camera
    wrong = [ImageRecord("x.png", "train", [PersonRecord(HIGH_BOX)], camera="robot")]
    with pytest.raises(DatasetError, match=r"record 0 \(x.png\): person 0: .* outside the camera's field of view"):
        write_dataset(tmp_path / "d", cameras, wrong, [images[3]], progress=False)


def edit(root: Path, change) -> None:
    path = root / "annotations.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def _set_camera(i, name):
    def change(doc):
        doc["images"][i]["camera"] = name
    return change


BAD_VERSION_2 = {
    "camera missing": (lambda d: d["images"][1].pop("camera"), r"image 1 \(001.png\): 'camera' is required: the dataset holds 3 cameras"),
    "unknown camera": (_set_camera(2, "side"), r"image 2 \(002.png\): camera 'side' is not one of the dataset's cameras \(robot, ceiling, tall\)"),
    "camera not a name": (_set_camera(0, 7), r"image 0 \(000.png\): 'camera': a camera name must be"),
    "wrong camera for its box": (_set_camera(3, "robot"), r"image 3 \(003.png\): person 0: .* outside the camera's field of view"),
    "escaping calibration": (lambda d: d["cameras"].update(tall="../tall.yaml"), "camera 'tall': 'cameras' must be a normalised relative path"),
    "absolute calibration": (lambda d: d["cameras"].update(tall="/etc/tall.yaml"), "camera 'tall': 'cameras' must be a normalised relative path"),
    "not a calibration": (lambda d: d["cameras"].update(tall="cameras/tall.json"), "must be a calibration file"),
    "missing calibration": (lambda d: d["cameras"].update(tall="cameras/gone.yaml"), r"camera 'tall': .*gone.yaml: calibration file not found"),
    "bad camera name": (lambda d: d["cameras"].update({".hidden": "cameras/tall.yaml"}), "camera '.hidden': a camera name must be"),
    "no cameras": (lambda d: d.update(cameras={}), "'cameras' must be a non-empty object"),
    "cameras in version 1": (lambda d: d.update(version=1), r"unknown top-level keys \['cameras'\] for version 1"),
}


@pytest.mark.parametrize("case", sorted(BAD_VERSION_2))
def test_bad_version_2_annotations_are_named(written, case):
    out = written[0]
    change, message = BAD_VERSION_2[case]
    edit(out, change)
    with pytest.raises(DatasetError, match=message) as info:
        load_dataset(out)
    assert str(out) in str(info.value)


def test_version_2_folder_refusals(written, cameras):
    out = written[0]
    save_calibration(out / "calibration.yaml", cameras["robot"])
    with pytest.raises(DatasetError, match=r"holds both per-image cameras \('cameras' in annotations.json\) and a top-level calibration.yaml"):
        load_dataset(out)
    (out / "calibration.yaml").unlink()
    big = UnifiedCamera.from_opencv([[40.0, 0, 80], [0, 40.0, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (160, 160), look_down_pose(1.3))
    save_calibration(out / "cameras" / "tall.yaml", big)
    with pytest.raises(DatasetError, match=r"all cameras must have one image size: 'robot' is 128x128 but 'tall' is 160x160"):
        load_dataset(out)
    # a calibration reached through a link that leaves the folder
    outside = out.parent / "elsewhere.yaml"
    save_calibration(outside, cameras["tall"])
    (out / "cameras" / "tall.yaml").unlink()
    (out / "cameras" / "tall.yaml").symlink_to(outside)
    with pytest.raises(DatasetError, match=r"camera 'tall': .* resolves to .*elsewhere.yaml, outside"):
        load_dataset(out)


def test_version_1_records_may_not_name_cameras(tmp_path, cameras):
    records = [ImageRecord("a.png", "train", [PersonRecord(BOX)])]
    write_dataset(tmp_path / "v1", cameras["robot"], records, [painted(cameras["robot"], [BOX], 50)], progress=False)
    edit(tmp_path / "v1", _set_camera(0, "robot"))
    with pytest.raises(DatasetError, match=r"image 0 \(a.png\): unknown key\(s\) \['camera'\]"):
        load_dataset(tmp_path / "v1")
    edit(tmp_path / "v1", lambda d: d.update(version=2))  # version 2 without 'cameras': one top-level calibration
    with pytest.raises(DatasetError, match="names camera 'robot', but annotations.json names no 'cameras'"):
        load_dataset(tmp_path / "v1")
    edit(tmp_path / "v1", lambda d: d["images"][0].pop("camera"))
    data = load_dataset(tmp_path / "v1")
    assert data.camera_index is None and data.camera_names == ["calibration.yaml"]


def test_environments_over_several_cameras(written, one_thread):
    data = load_dataset(written[0])
    config = get_preset("smoke")
    env = make_env(data, config, mode="eval", num_envs=2)
    assert len(env.cameras) == 3 and torch.equal(env.camera_index, data.camera_index)
    for i in range(len(data)):  # each image is seen through its own calibration
        point = torch.tensor([1.0, 0.5, 0.2], dtype=torch.float64)
        torch.testing.assert_close(env.camera_of(i).project_world(point.float()).double(),
                                   data.camera_of(i).project_world(point), rtol=0, atol=1e-3)
    with pytest.raises(ValueError, match=r"kind='image' needs a dataset of one camera, but 'multi' holds 3"):
        make_env(data, config, kind="image", mode="eval", num_envs=2)
    one = make_env(data.subset([r for r in data.records if r.camera == "ceiling"], "ceiling only"), config, mode="eval", num_envs=2)
    assert len(one.cameras) == 3 and one.camera_index.tolist() == [1, 1]


# ---------------------------------------------------------------------- synthetic camera pools
def test_build_synthetic_camera_pool(tmp_path, monkeypatch, one_thread):
    built = []
    init = render.SceneRenderer.__init__
    monkeypatch.setattr(render.SceneRenderer, "__init__", lambda self, camera, config: built.append(camera) or init(self, camera, config))
    params = {"lens": ("equidistant", "stereographic"), "fov": (185.0, 195.0), "height": (2.4, 3.0)}
    data = ds.build_synthetic(tmp_path / "pool", 6, seed=3, image_size=96, num_people=(1, 2), camera="fisheye", camera_params=params,
                              camera_pool=3, progress=False)
    assert data.camera_names == ["cam00", "cam01", "cam02"] and json.loads((data.root / "annotations.json").read_text())["version"] == 2
    assert len(built) == len(set(data.camera_index.tolist())) <= 3  # one renderer per camera used, built once
    seeds = data.meta["generator"]["image_seeds"]
    for k, name in enumerate(data.camera_names):
        reference, drawn = ds.sample_fisheye_camera(96, (3, k), **params)  # camera k is drawn with (seed, k)
        assert torch.equal(data.cameras[k].pol, reference.pol) and torch.equal(data.cameras[k].camera_from_world, reference.camera_from_world)
        assert data.meta["cameras"][name] == json.loads(json.dumps(drawn))
        assert 2.4 <= drawn["height"] <= 3.0 and 185 <= drawn["fov_deg"] <= 195
    assert len({round(d["height"], 9) for d in data.meta["cameras"].values()}) == 3
    # every image is the renderer's, through the camera its record names
    for i in (0, 5):
        k = data.camera_index[i].item()
        drawn = data.meta["cameras"][data.camera_names[k]]
        config = render.RenderConfig(image_size=96, num_people=(1, 2), **render.ceiling_fields(drawn["height"], drawn["fov_deg"]))
        scene = render.SceneRenderer(data.cameras[k].to(dtype=torch.float64), config).render(seeds[i])
        assert torch.equal(data.load_image(i), scene.image)
        assert [p.box for p in data.records[i].people] == [tuple(float(x) for x in p.box) for p in scene.people]
    with pytest.raises(ValueError, match="camera_params and camera_pool go with a camera kind"):
        ds.build_synthetic(tmp_path / "x", 2, seed=3, image_size=96, camera=data.cameras[0], camera_pool=2, progress=False)
    with pytest.raises(ValueError, match="camera_pool must be a non-negative integer"):
        ds.build_synthetic(tmp_path / "x", 2, seed=3, image_size=96, camera="fisheye", camera_pool=-1, progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / ".x.partial").exists()  # refused before any work


def _recipe():
    path = Path(__file__).resolve().parents[1] / "recipes" / "make_dataset.py"
    spec = importlib.util.spec_from_file_location("make_dataset", path)
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    return recipe


def test_make_dataset_camera_pool(tmp_path, one_thread):
    recipe = _recipe()
    recipe.main(["--out", str(tmp_path / "robots"), "--num-images", "4", "--seed", "1", "--image-size", "64",
                 "--xi", "0.8", "1.0", "--camera-height", "1.2", "1.5", "--camera-pool", "2"])
    data = load_dataset(tmp_path / "robots")
    assert data.camera_names == ["cam00", "cam01"] and all(isinstance(c, UnifiedCamera) for c in data.cameras)
    xis = [c.xi.item() for c in data.cameras]
    assert xis[0] != xis[1] and all(0.8 <= x <= 1.0 for x in xis)
    assert [data.meta["cameras"][n]["xi"] for n in data.camera_names] == xis
    recipe.main(["--out", str(tmp_path / "ceilings"), "--num-images", "3", "--seed", "2", "--image-size", "64",
                 "--camera", "fisheye", "--camera-pool", "3"])
    data = load_dataset(tmp_path / "ceilings")
    assert len(data.cameras) == 3 and all(isinstance(c, OCamCamera) for c in data.cameras)
    with pytest.raises(SystemExit):
        recipe.parse_args(["--out", str(tmp_path / "x"), "--num-images", "1", "--seed", "0", "--camera-pool", "-2"])


def test_a_union_of_datasets_keeps_each_images_camera_and_splits(tmp_path, write_tiny_dataset):
    """get_dataset("a+b"): records part after part, cameras side by side, splits and subsets per part,
    and an environment over it that crops each image through its own camera."""
    import torch

    from omnidrl.config import get_preset
    from omnidrl.data.dataset import DatasetUnion, get_dataset
    from omnidrl.envs import first_images, make_env

    a = write_tiny_dataset(tmp_path / "a", train=2)
    b = write_tiny_dataset(tmp_path / "b", train=3)
    union = get_dataset(f"{a}+{b}", progress=False)
    assert isinstance(union, DatasetUnion) and len(union) == 8 and union.camera_index.tolist() == [0] * 4 + [1] * 4
    assert [r.split for r in union.split("train").records] == ["train"] * 5
    assert len(union.split("test")) == 3
    single_a, single_b = get_dataset(str(a), progress=False), get_dataset(str(b), progress=False)
    assert torch.equal(union.load_image(5), single_b.load_image(1)) and union.image_path(5) == single_b.image_path(1)
    boxes, valid = union.boxes()
    assert torch.equal(boxes[:4], single_a.boxes()[0]) and valid.shape == (8, 1)
    assert first_images(union.split("test"), 1).records == single_a.split("test").records[:1]
    env = make_env(union.split("test"), get_preset("smoke"), mode="eval", num_envs=3)
    assert len(env.cameras) == 2 and env.reset()["pixels"].shape == (3, 3, 48, 48)
    with pytest.raises(Exception, match="at least two"):
        DatasetUnion([single_a])
