"""The on-disk dataset format, its loader and writer, and the built-in synthetic datasets.

A dataset is one folder (format ``"omnidrl-dataset"``, version 1)::

    calibration.yaml    the camera, as written by omnidrl.camera.save_calibration
    (or calib_results.txt  an OCamCalib camera, see omnidrl.ocam; exactly one of the two)
    images/             PNG or JPEG images, exactly the calibration's size
    annotations.json    {"format": "omnidrl-dataset", "version": 1, "name": ...,
                         "box_fields": ["rho", "beta", "z", "w", "h"], "meta": {...},
                         "images": [{"file": "000000.png", "split": "train", "tags": [...],
                                     "people": [{"box": [rho, beta, z, w, h], "visible": 1.0,
                                                 "foot": [x, y, z], "tags": [...]}]}]}

The camera is either the unified model (``calibration.yaml``, OpenCV omnidir
FileStorage) or Scaramuzza's OCamCalib model (``calib_results.txt`` as the OCamCalib
toolbox exports it, read by :func:`omnidrl.ocam.load_ocam_calibration`; its optional
``#camera_from_world`` section holds the pose, else :func:`omnidrl.camera.look_down_pose`
at 1 m). A folder holding both is refused.

``file`` is relative to ``images/`` (forward slashes). Boxes are in the world frame of
:mod:`omnidrl.camera` with the parameters of :mod:`omnidrl.geometry` (metres, radians);
``visible`` is the fraction of the person that is not occluded, in [0, 1]; ``foot``
(optional) is the world point between the person's feet; ``tags`` (optional) are free
strings such as ``"pose:walking"`` or ``"room:lab"``. ``split`` is ``"train"``, ``"test"``
or ``"val"``. Images are read with OpenCV, ignoring any EXIF orientation (the
calibration refers to the sensor's pixels), and held in RGB order.

:func:`load_dataset` validates everything and raises :class:`DatasetError` naming the file
and the record. ``annotations.json`` is written last and atomically, so a folder holding
it is complete.

Built-in datasets
-----------------
:data:`BUILTIN_DATASETS` are rendered by :func:`build_synthetic` into the cache on first
use (:func:`get_dataset`); each :class:`DatasetSpec` says how, and its ``meta["builtin"]``
JSON must match for a cache to be used:

* ``synth-921``: the paper's setting, 921 images of one pedestrian with the renderer's
  defaults and its robot camera (catadioptric, ξ 0.9, 1.3 m), 70/30 train/test.
* ``synth-multi``: 300 images of 0–4 pedestrians, otherwise as ``synth-921``.
* ``synth-dr``: domain randomisation on the same robot camera,
  :meth:`RenderConfig.randomised <omnidrl.data.render.RenderConfig.randomised>` with 1–4
  people (standing, walking, sitting at tables, bending, in groups, carrying things),
  every room style, repainted surfaces, clutter, distractors, varied lights and sensor;
  1500 images, 80/20.
* ``synth-ceiling``: a fisheye on the ceiling looking straight down
  (:func:`sample_fisheye_camera`: lens law, 180–200° image circle, 2.2–3.5 m, one camera
  drawn with the seed), randomised scenes with 1–8 people, a third of them seated at
  tables, mostly meeting rooms and canteens; 1500 images of 512 × 512, 80/20.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..camera import CalibrationError, UnifiedCamera, load_calibration, save_calibration
from ..ocam import OCamCamera, load_ocam_calibration, save_ocam_calibration
from ..io import atomic_write
from ..geometry import BOX_FIELDS, box_edges, box_outline

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SPLITS",
    "DatasetError",
    "PersonRecord",
    "ImageRecord",
    "OmniDataset",
    "load_dataset",
    "write_dataset",
    "DatasetSpec",
    "BUILTIN_DATASETS",
    "default_cache_dir",
    "get_dataset",
    "build_synthetic",
    "sample_camera",
    "sample_fisheye_camera",
]

FORMAT_NAME = "omnidrl-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "test", "val")
ANNOTATIONS = "annotations.json"
CALIBRATION = "calibration.yaml"
OCAM_CALIBRATION = "calib_results.txt"
IMAGES = "images"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_TOP_KEYS = {"format", "version", "name", "box_fields", "meta", "images"}
_IMAGE_KEYS = {"file", "split", "people", "tags"}
_PERSON_KEYS = {"box", "visible", "foot", "tags"}
_FOV_SAMPLES = 8  # points per box edge for the field-of-view checks


class DatasetError(ValueError):
    """A dataset folder, annotation record, image or calibration is missing or invalid."""


@dataclass
class PersonRecord:
    """One annotated person.

    Attributes:
        box: ``(ρ, β, z, w, h)`` in metres and radians, world frame (see :mod:`omnidrl.geometry`).
        visible: fraction of the person that is not occluded, in [0, 1].
        foot: optional world point ``(x, y, z)`` between the feet, metres.
        tags: free strings, e.g. ``("pose:walking",)``.
    """

    box: tuple[float, ...]
    visible: float = 1.0
    foot: tuple[float, ...] | None = None
    tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("box", "foot", "tags"):
            value = getattr(self, name)
            if isinstance(value, (list, np.ndarray, Tensor)):
                setattr(self, name, tuple(value.tolist() if not isinstance(value, list) else value))


@dataclass
class ImageRecord:
    """One image: its file (relative to ``images/``), its split and its people.

    ``tags`` are free strings about the whole image, e.g. ``("room:lab",)``.
    """

    file: str
    split: str
    people: list[PersonRecord]
    tags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.tags, list):
            self.tags = tuple(self.tags)


# ---------------------------------------------------------------------- validation
def _number(value, where: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise DatasetError(f"{where}: '{name}' must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise DatasetError(f"{where}: '{name}' must be finite, got {value}")
    return value


def _numbers(value, length: int, where: str, name: str) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise DatasetError(f"{where}: '{name}' must be a list of {length} numbers, got {value!r}")
    if len(value) != length:
        raise DatasetError(f"{where}: '{name}' must hold {length} numbers, got {len(value)}")
    return tuple(_number(v, where, f"{name}[{k}]") for k, v in enumerate(value))


def _tags(value, where: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence) or not all(isinstance(t, str) for t in value):
        raise DatasetError(f"{where}: 'tags' must be a list of strings, got {value!r}")
    return tuple(value)


def _check_person(person, where: str) -> PersonRecord:
    if not isinstance(person, PersonRecord):
        raise DatasetError(f"{where}: expected a PersonRecord, got {type(person).__name__}")
    box = _numbers(person.box, 5, where, "box")
    for k in (0, 3, 4):
        if box[k] <= 0:
            raise DatasetError(f"{where}: box {BOX_FIELDS[k]} must be positive, got {box[k]} (fields {list(BOX_FIELDS)})")
    visible = _number(person.visible, where, "visible")
    if not 0.0 <= visible <= 1.0:
        raise DatasetError(f"{where}: 'visible' must lie in [0, 1], got {visible}")
    foot = None if person.foot is None else _numbers(person.foot, 3, where, "foot")
    return PersonRecord(box, visible, foot, _tags(person.tags, where))


def _check_file_name(file, where: str) -> str:
    if not isinstance(file, str) or not file:
        raise DatasetError(f"{where}: 'file' must be a non-empty string, got {file!r}")
    path = PurePosixPath(file)
    if path.is_absolute() or "\\" in file or any(part in ("..", ".") for part in path.parts):
        raise DatasetError(f"{where}: 'file' must be a relative path inside '{IMAGES}/' with '/' separators, got {file!r}")
    if path.suffix.lower() not in _IMAGE_SUFFIXES:
        raise DatasetError(f"{where}: 'file' must be a PNG or JPEG ({', '.join(_IMAGE_SUFFIXES)}), got {file!r}")
    return file


def _check_record(record, where: str) -> ImageRecord:
    """A normalised copy of ``record`` (plain floats and tuples), or a DatasetError naming ``where``."""
    if not isinstance(record, ImageRecord):
        raise DatasetError(f"{where}: expected an ImageRecord, got {type(record).__name__}")
    file = _check_file_name(record.file, where)
    if record.split not in SPLITS:
        raise DatasetError(f"{where}: 'split' must be one of {list(SPLITS)}, got {record.split!r}")
    if not isinstance(record.people, (list, tuple)):
        raise DatasetError(f"{where}: 'people' must be a list, got {type(record.people).__name__}")
    people = [_check_person(p, f"{where}: person {j}") for j, p in enumerate(record.people)]
    return ImageRecord(file, record.split, people, _tags(record.tags, where))


def _check_field_of_view(camera: UnifiedCamera, records: Sequence[ImageRecord], where) -> None:
    """Every box must be imaged entirely (all edge points visible) and meet the image.

    ``where(i)`` names image record ``i`` in the error.
    """
    index = [(i, j) for i, rec in enumerate(records) for j in range(len(rec.people))]
    if not index:
        return
    cam = camera.to(dtype=torch.float64)
    boxes = torch.tensor([records[i].people[j].box for i, j in index], dtype=torch.float64, device=cam.device)
    imaged = cam.visible_world(box_edges(boxes, _FOV_SAMPLES)).flatten(1).all(-1)
    outline = box_outline(cam, boxes, _FOV_SAMPLES)
    inside = (
        (outline[..., 0] >= -0.5) & (outline[..., 0] <= cam.width - 0.5)
        & (outline[..., 1] >= -0.5) & (outline[..., 1] <= cam.height - 0.5)
    ).any(-1)
    for k in torch.nonzero(~imaged | ~inside).flatten().tolist():
        i, j = index[k]
        box = list(records[i].people[j].box)
        if not imaged[k]:
            raise DatasetError(f"{where(i)}: person {j}: box {box} is outside the camera's field of view (part of it cannot be imaged)")
        raise DatasetError(f"{where(i)}: person {j}: box {box} projects entirely outside the {cam.width}x{cam.height} image")


def _image_size(path: Path, where: str) -> tuple[int, int]:
    """``(width, height)`` from a PNG or JPEG header, without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(32)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                return struct.unpack(">II", head[16:24])
            if head[:2] == b"\xff\xd8":
                f.seek(2)
                while True:
                    marker = f.read(2)
                    if len(marker) < 2 or marker[0] != 0xFF:
                        break
                    if marker[1] in (0x01, 0xFF) or 0xD0 <= marker[1] <= 0xD7:  # standalone markers
                        f.seek(-1 if marker[1] == 0xFF else 0, os.SEEK_CUR)
                        continue
                    length = struct.unpack(">H", f.read(2))[0]
                    if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
                        height, width = struct.unpack(">xHH", f.read(5))
                        return width, height
                    f.seek(length - 2, os.SEEK_CUR)
    except FileNotFoundError:
        raise DatasetError(f"{where}: image file not found: {path}") from None
    except (OSError, struct.error) as exc:
        raise DatasetError(f"{where}: cannot read image {path} ({exc})") from None
    raise DatasetError(f"{where}: {path} is not a readable PNG or JPEG file")


# ---------------------------------------------------------------------- the dataset
class OmniDataset:
    """Records of one dataset folder, its camera, and lazy image loading.

    Attributes:
        root: the dataset folder.
        camera: the calibration (float64, CPU).
        records: one :class:`ImageRecord` per image.
        name: the dataset's name (``"<name>:<split>"`` for a split).
        meta: the free ``"meta"`` object of ``annotations.json`` (generator settings, ...).
    """

    def __init__(self, root: Path, camera: UnifiedCamera, records: list[ImageRecord], name: str, meta: dict | None = None):
        self.root = Path(root)
        self.camera = camera
        self.records = list(records)
        self.name = name
        self.meta = dict(meta or {})

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        counts = {s: sum(r.split == s for r in self.records) for s in SPLITS}
        people = sum(len(r.people) for r in self.records)
        return (
            f"OmniDataset(name={self.name!r}, images={len(self)}, people={people}, "
            f"splits={counts}, image_size={self.camera.image_size}, root='{self.root}')"
        )

    def split(self, name: str) -> "OmniDataset":
        """The records of split ``name`` (one of :data:`SPLITS`), sharing root and camera."""
        if name not in SPLITS:
            raise ValueError(f"split name must be one of {list(SPLITS)}, got {name!r}")
        return OmniDataset(self.root, self.camera, [r for r in self.records if r.split == name], f"{self.name}:{name}", self.meta)

    def image_path(self, i: int) -> Path:
        """The file of record ``i``."""
        return self.root / IMAGES / self.records[self._index(i)].file

    def _index(self, i) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"image index must be an integer, got {type(i).__name__}")
        n = len(self.records)
        if not -n <= i < n:
            raise IndexError(f"image index {i} out of range for {self.name!r} with {n} images")
        return int(i) % n

    def load_image(self, i: int) -> Tensor:
        """Image ``i`` as a ``(3, H, W)`` uint8 RGB tensor (the camera's size)."""
        import cv2

        i = self._index(i)
        path = self.root / IMAGES / self.records[i].file
        where = f"{self.root / ANNOTATIONS}: image {i} ({self.records[i].file})"
        try:
            data = np.fromfile(path, dtype=np.uint8)
        except FileNotFoundError:
            raise DatasetError(f"{where}: image file not found: {path}") from None
        except OSError as exc:
            raise DatasetError(f"{where}: cannot read image {path} ({exc})") from None
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise DatasetError(f"{where}: {path} is not a readable PNG or JPEG file")
        if bgr.shape[:2] != (self.camera.height, self.camera.width):
            raise DatasetError(
                f"{where}: image is {bgr.shape[1]}x{bgr.shape[0]} but the calibration is {self.camera.width}x{self.camera.height}"
            )
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return torch.from_numpy(rgb).permute(2, 0, 1).contiguous()

    def load_images(self, progress: bool = False) -> Tensor:
        """All images, ``(N, 3, H, W)`` uint8 RGB, in record order."""
        out = torch.empty((len(self), 3, self.camera.height, self.camera.width), dtype=torch.uint8)
        for i in tqdm(range(len(self)), desc=f"loading {self.name}", disable=not progress, unit="img"):
            out[i] = self.load_image(i)
        return out

    def boxes(self) -> tuple[Tensor, Tensor]:
        """Ground truth boxes ``(N, P, 5)`` float32 and their validity ``(N, P)`` bool.

        ``P`` is the largest number of people in one image (at least 1); rows past an
        image's people are zeros with ``valid`` False.
        """
        P = max([1] + [len(r.people) for r in self.records])
        boxes = torch.zeros((len(self), P, 5), dtype=torch.float32)
        valid = torch.zeros((len(self), P), dtype=torch.bool)
        for i, rec in enumerate(self.records):
            if rec.people:
                boxes[i, : len(rec.people)] = torch.tensor([p.box for p in rec.people], dtype=torch.float32)
                valid[i, : len(rec.people)] = True
        return boxes, valid


# ---------------------------------------------------------------------- reading
def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: annotation file not found (is {path.parent} a dataset folder?)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: the top level must be a JSON object")
    if data.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: 'format' must be {FORMAT_NAME!r}, got {data.get('format')!r}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"{path}: 'version' must be an integer, got {version!r}")
    if version != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {version} is not supported (this library reads version {FORMAT_VERSION})")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise DatasetError(f"{path}: unknown top-level keys {sorted(unknown)} (allowed: {sorted(_TOP_KEYS)})")
    if "box_fields" in data and list(data["box_fields"]) != list(BOX_FIELDS):
        raise DatasetError(f"{path}: 'box_fields' must be {list(BOX_FIELDS)}, got {data['box_fields']!r}")
    if not isinstance(data.get("name", ""), str):
        raise DatasetError(f"{path}: 'name' must be a string, got {data['name']!r}")
    if not isinstance(data.get("meta", {}), dict):
        raise DatasetError(f"{path}: 'meta' must be an object, got {data['meta']!r}")
    if not isinstance(data.get("images"), list):
        raise DatasetError(f"{path}: 'images' must be a list of image records")
    return data


def _keys(obj, required: set[str], allowed: set[str], where: str) -> None:
    if not isinstance(obj, dict):
        raise DatasetError(f"{where}: must be a JSON object, got {obj!r}")
    missing = required - set(obj)
    if missing:
        raise DatasetError(f"{where}: missing key(s) {sorted(missing)}")
    unknown = set(obj) - allowed
    if unknown:
        raise DatasetError(f"{where}: unknown key(s) {sorted(unknown)} (allowed: {sorted(allowed)})")


def _parse_record(obj, i: int, path: Path) -> ImageRecord:
    file = obj.get("file") if isinstance(obj, dict) else None
    where = f"{path}: image {i}" + (f" ({file})" if isinstance(file, str) else "")
    _keys(obj, {"file", "split", "people"}, _IMAGE_KEYS, where)
    if not isinstance(obj["people"], list):
        raise DatasetError(f"{where}: 'people' must be a list, got {obj['people']!r}")
    people = []
    for j, p in enumerate(obj["people"]):
        _keys(p, {"box"}, _PERSON_KEYS, f"{where}: person {j}")
        people.append(PersonRecord(p["box"], p.get("visible", 1.0), p.get("foot"), p.get("tags", ())))
    return _check_record(ImageRecord(obj["file"], obj["split"], people, obj.get("tags", ())), where)


def load_dataset(path: str | os.PathLike) -> OmniDataset:
    """Read and validate a dataset folder (see the module docstring for the format).

    Checks the annotation structure and values, the calibration, that every image exists
    and has the calibration's size (from its header), and that every box is imaged by the
    camera and meets the image. Raises :class:`DatasetError` naming the file and record.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder not found")
    ann = root / ANNOTATIONS
    data = _load_json(ann)
    calibration = root / CALIBRATION
    if (root / OCAM_CALIBRATION).is_file():
        if calibration.is_file():
            raise DatasetError(f"{root}: holds both {CALIBRATION} and {OCAM_CALIBRATION}; keep the one camera it was taken with")
        calibration = root / OCAM_CALIBRATION
    try:
        camera = load_ocam_calibration(calibration) if calibration.name == OCAM_CALIBRATION else load_calibration(calibration)
    except FileNotFoundError:
        raise DatasetError(f"{calibration}: calibration file not found (nor {OCAM_CALIBRATION})") from None
    except CalibrationError as exc:
        raise DatasetError(str(exc)) from exc
    records = [_parse_record(obj, i, ann) for i, obj in enumerate(data["images"])]
    where = lambda i: f"{ann}: image {i} ({records[i].file})"  # noqa: E731
    seen: dict[str, int] = {}
    for i, rec in enumerate(records):
        if rec.file in seen:
            raise DatasetError(f"{where(i)}: the same file as image {seen[rec.file]}")
        seen[rec.file] = i
        size = _image_size(root / IMAGES / rec.file, where(i))
        if size != camera.image_size:
            raise DatasetError(
                f"{where(i)}: image is {size[0]}x{size[1]} but the calibration {calibration} is "
                f"{camera.width}x{camera.height}"
            )
    _check_field_of_view(camera, records, where)
    return OmniDataset(root, camera, records, data.get("name") or root.name, data.get("meta"))


# ---------------------------------------------------------------------- writing
def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def _record_json(rec: ImageRecord) -> dict:
    people = []
    for p in rec.people:
        d = {"box": list(p.box), "visible": p.visible}
        if p.foot is not None:
            d["foot"] = list(p.foot)
        if p.tags:
            d["tags"] = list(p.tags)
        people.append(d)
    d = {"file": rec.file, "split": rec.split, "people": people}
    if rec.tags:
        d["tags"] = list(rec.tags)
    return d


class _DatasetWriter:
    """Writes a dataset image by image; :meth:`finish` writes ``annotations.json`` last."""

    def __init__(self, out_dir, camera: UnifiedCamera, overwrite: bool):
        if not isinstance(camera, (UnifiedCamera, OCamCamera)):
            raise TypeError(f"camera must be a UnifiedCamera or an OCamCamera, got {type(camera).__name__}")
        self.root = Path(out_dir)
        ann = self.root / ANNOTATIONS
        if ann.exists():
            if not overwrite:
                raise FileExistsError(f"{ann} exists: {self.root} already holds a dataset (pass overwrite=True to replace it)")
            ann.unlink()  # the folder is incomplete until the new annotations are written
        (self.root / IMAGES).mkdir(parents=True, exist_ok=True)
        if isinstance(camera, OCamCamera):
            save_ocam_calibration(self.root / OCAM_CALIBRATION, camera)
            (self.root / CALIBRATION).unlink(missing_ok=True)  # a replaced dataset's other camera
        else:
            save_calibration(self.root / CALIBRATION, camera)
            (self.root / OCAM_CALIBRATION).unlink(missing_ok=True)
        self.camera = camera
        self.records: list[ImageRecord] = []
        self._files: set[str] = set()

    def add(self, record: ImageRecord, image: Tensor) -> None:
        import cv2

        i = len(self.records)
        name = record.file if isinstance(record, ImageRecord) else None
        where = f"{self.root}: record {i}" + (f" ({name})" if isinstance(name, str) else "")
        record = _check_record(record, where)
        if record.file in self._files:
            raise DatasetError(f"{where}: file {record.file!r} is used by an earlier record")
        _check_field_of_view(self.camera, [record], lambda _: where)
        expected = (3, self.camera.height, self.camera.width)
        if not isinstance(image, Tensor) or image.dtype != torch.uint8 or tuple(image.shape) != expected:
            got = f"{image.dtype} {tuple(image.shape)}" if isinstance(image, Tensor) else type(image).__name__
            raise DatasetError(f"{where}: image must be a uint8 RGB tensor of shape {expected}, got {got}")
        bgr = np.ascontiguousarray(image.detach().cpu().permute(1, 2, 0).numpy()[..., ::-1])
        suffix = PurePosixPath(record.file).suffix.lower()
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if suffix != ".png" else []
        ok, encoded = cv2.imencode(suffix, bgr, params)
        if not ok:
            raise DatasetError(f"{where}: OpenCV could not encode the image as {suffix}")
        path = self.root / IMAGES / record.file
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, encoded.tobytes())
        self.records.append(record)
        self._files.add(record.file)

    def finish(self, name: str | None, meta: dict | None) -> OmniDataset:
        doc = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": name or self.root.name,
            "box_fields": list(BOX_FIELDS),
            "meta": meta or {},
            "images": [_record_json(r) for r in self.records],
        }
        try:
            text = json.dumps(doc, indent=1, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{self.root / ANNOTATIONS}: meta is not JSON serialisable ({exc})") from None
        _atomic_write(self.root / ANNOTATIONS, (text + "\n").encode("utf-8"))
        return load_dataset(self.root)


def write_dataset(
    out_dir: str | os.PathLike,
    camera: UnifiedCamera,
    records: Sequence[ImageRecord],
    images: Iterable[Tensor],
    progress: bool = True,
    *,
    name: str | None = None,
    meta: dict | None = None,
    overwrite: bool = False,
) -> OmniDataset:
    """Write a dataset folder and return it loaded.

    Args:
        out_dir: the folder (created if needed).
        camera: the calibration, written to ``calibration.yaml`` (an
            :class:`~omnidrl.ocam.OCamCamera` to ``calib_results.txt``).
        records: one :class:`ImageRecord` per image; ``file`` picks the name under
            ``images/`` and the format (``.png`` lossless, ``.jpg``/``.jpeg`` quality 95).
        images: ``(3, H, W)`` uint8 RGB tensors in record order (a list or any iterator,
            consumed one at a time), of the camera's size.
        name, meta: stored in ``annotations.json`` (``meta`` must be JSON serialisable).
        overwrite: replace a dataset already in ``out_dir`` (refused otherwise).

    Every record is validated as :func:`load_dataset` would; each image file and finally
    ``annotations.json`` are written atomically, so an interrupted write leaves a folder
    without annotations, which no loader takes for a dataset.
    """
    records = list(records)
    writer = _DatasetWriter(out_dir, camera, overwrite)
    it = iter(images)
    for i, record in enumerate(tqdm(records, desc=f"writing {writer.root.name}", disable=not progress, unit="img")):
        image = next(it, None)
        if image is None:
            raise DatasetError(f"images gave {i} images for {len(records)} records")
        writer.add(record, image)
    if next(it, None) is not None:
        raise DatasetError(f"images gave more images than the {len(records)} records")
    return writer.finish(name, meta)


# ---------------------------------------------------------------------- built-in datasets
@dataclass(frozen=True)
class DatasetSpec:
    """How a built-in synthetic dataset is generated (arguments of :func:`build_synthetic`).

    ``camera`` is ``"catadioptric"`` (:func:`sample_camera`; with no ``camera_params``
    the renderer's default robot camera) or ``"fisheye"`` (:func:`sample_fisheye_camera`
    on the ceiling, with :func:`omnidrl.data.render.ceiling_fields`); ``camera_params``
    are that function's keyword arguments as ``(name, value)`` pairs, drawn with the
    dataset's seed. ``randomise`` starts from :meth:`RenderConfig.randomised
    <omnidrl.data.render.RenderConfig.randomised>`, ``render`` overrides
    :class:`~omnidrl.data.render.RenderConfig` fields (``(name, value)`` pairs).
    """

    num_images: int
    image_size: int
    num_people: tuple[int, int]
    seed: int
    test_fraction: float = 0.3
    val_fraction: float = 0.0
    description: str = ""
    camera: str = "catadioptric"
    camera_params: tuple[tuple[str, object], ...] = ()
    randomise: bool = False
    render: tuple[tuple[str, object], ...] = ()


BUILTIN_DATASETS: dict[str, DatasetSpec] = {
    "synth-921": DatasetSpec(
        num_images=921,
        image_size=640,
        num_people=(1, 1),
        seed=921,
        test_fraction=0.3,
        description="The paper's setting: 921 images, one pedestrian each, the renderer's room styles, 70/30 train/test split.",
    ),
    "synth-multi": DatasetSpec(
        num_images=300,
        image_size=640,
        num_people=(0, 4),
        seed=4242,
        test_fraction=0.3,
        description="0 to 4 pedestrians per image, 70/30 train/test split.",
    ),
    "synth-dr": DatasetSpec(
        num_images=1500,
        image_size=640,
        num_people=(1, 4),
        seed=2017,
        test_fraction=0.2,
        randomise=True,
        description=(
            "Domain randomisation on the robot's catadioptric camera (xi 0.9, 1.3 m, as synth-921): "
            "RenderConfig.randomised() with 1 to 4 people who stand, walk, sit at tables, bend, gesture and carry "
            "things, in every room style with repainted surfaces, clutter, distractors, varied lights and sensor; "
            "1500 images, 80/20 train/test split."
        ),
    ),
    "synth-ceiling": DatasetSpec(
        num_images=1500,
        image_size=512,
        num_people=(1, 8),
        seed=2021,
        test_fraction=0.2,
        camera="fisheye",
        camera_params=(("lens", ("equidistant", "equisolid", "stereographic")), ("fov", (180.0, 200.0)), ("height", (2.2, 3.5))),
        randomise=True,
        render=(("person_rho", (0.5, 5.0)), ("sitting_fraction", 0.35), ("bending_fraction", 0.1),
                ("room_styles", ("meeting", "meeting", "canteen", "office", "lab"))),
        description=(
            "A fisheye on the ceiling looking straight down, one camera drawn with the seed from lens laws, fields "
            "of view 180-200 degrees, circle radius and centre, heights 2.2-3.5 m (seed 2021: equidistant, 186 "
            "degrees, 2.93 m); 512x512 images of randomised scenes with 1 to 8 people standing, walking, sitting on "
            "chairs at tables (35 %) and bending (10 %), mostly in meeting rooms and canteens; 1500 images, 80/20 "
            "train/test split."
        ),
    ),
}


def default_cache_dir() -> Path:
    """Where built-in datasets are generated: ``$OMNIDRL_CACHE`` or ``~/.cache/omnidrl``."""
    env = os.environ.get("OMNIDRL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "omnidrl"


def _spec_json(spec: DatasetSpec) -> dict:
    """The settings that determine a built-in's content, as stored in its ``meta["builtin"]``.

    Fields added after the first built-ins are left out at their default values, so
    that the JSON of those built-ins, and the caches holding it, stay valid.
    """
    settings = dataclasses.asdict(spec)
    del settings["description"]
    for field in ("camera", "camera_params", "randomise", "render"):
        if settings[field] == _SPEC_DEFAULTS[field]:
            del settings[field]
    return json.loads(json.dumps(settings))


_SPEC_DEFAULTS = {f.name: f.default for f in dataclasses.fields(DatasetSpec)}


def _builtin_setup(spec: DatasetSpec) -> tuple[UnifiedCamera | OCamCamera | None, dict, dict]:
    """A built-in's camera (None: the renderer's default), RenderConfig overrides and camera meta."""
    params = dict(spec.camera_params)
    render = dict(spec.render)
    if spec.camera == "fisheye":
        from .render import ceiling_fields

        camera, drawn = sample_fisheye_camera(spec.image_size, spec.seed, **params)
        return camera, {**ceiling_fields(drawn["height"], drawn["fov_deg"]), **render}, {"camera": drawn}
    if spec.camera != "catadioptric":
        raise ValueError(f"DatasetSpec.camera must be 'catadioptric' or 'fisheye', got {spec.camera!r}")
    return (sample_camera(spec.image_size, spec.seed, **params) if params else None), render, {}


def get_dataset(name_or_path: str | os.PathLike, cache_dir: str | os.PathLike | None = None, progress: bool = True) -> OmniDataset:
    """A built-in dataset by name (generated on first use) or a dataset folder by path.

    Built-ins (:data:`BUILTIN_DATASETS`) live in ``cache_dir/<name>`` (default
    :func:`default_cache_dir`). They are generated into a hidden temporary folder beside
    it and renamed into place when complete, so an interrupted build leaves nothing that
    looks like a dataset. Built-in names take precedence over folders of the same name
    (write ``./synth-921`` for a local folder).
    """
    key = str(name_or_path)
    if key in BUILTIN_DATASETS:
        spec = BUILTIN_DATASETS[key]
        base = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        target = base / key
        if not (target / ANNOTATIONS).is_file():
            if target.exists():
                raise DatasetError(f"{target}: exists but holds no {ANNOTATIONS}; delete it to regenerate {key!r}")
            base.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.partial-", dir=base))
            try:
                camera, overrides, camera_meta = _builtin_setup(spec)
                build_synthetic(
                    tmp, spec.num_images, spec.seed, image_size=spec.image_size, num_people=spec.num_people, camera=camera,
                    test_fraction=spec.test_fraction, val_fraction=spec.val_fraction, name=key,
                    meta={"builtin": _spec_json(spec), **camera_meta}, progress=progress, randomise=spec.randomise, **overrides,
                )
                os.rename(tmp, target)
            except OSError:
                if not (target / ANNOTATIONS).is_file():  # not a concurrent build that finished first
                    raise
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
        dataset = load_dataset(target)
        if dataset.meta.get("builtin") != _spec_json(spec):
            raise DatasetError(f"{target}: was generated with other settings than {key!r} has now; delete it to regenerate")
        return dataset
    path = Path(name_or_path).expanduser()
    if path.is_dir():
        return load_dataset(path)
    raise DatasetError(f"unknown dataset {key!r}: neither a built-in ({', '.join(BUILTIN_DATASETS)}) nor a folder")


def _value_or_range(value, rng: np.random.Generator, name: str) -> float:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, Sequence) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
        lo, hi = float(value[0]), float(value[1])
        if not lo <= hi:
            raise ValueError(f"{name} range must be (low, high) with low <= high, got {value!r}")
        return float(rng.uniform(lo, hi))
    raise ValueError(f"{name} must be a number or a (low, high) range, got {value!r}")


def sample_camera(
    image_size: int = 640,
    seed: int = 0,
    *,
    xi=0.9,
    focal=None,
    height=1.3,
    k1=0.0,
    k2=0.0,
    p1=0.0,
    p2=0.0,
) -> UnifiedCamera:
    """A synthetic camera (:func:`omnidrl.data.render.synthetic_camera`) with parameters drawn from ranges.

    Each parameter is a number (used as is) or a ``(low, high)`` range drawn uniformly
    with ``numpy.random.default_rng([seed, 1])``; ``focal=None`` keeps the renderer's
    default focal length, ``height`` is the viewpoint's height in metres.
    """
    from .render import synthetic_camera

    rng = np.random.default_rng([seed, 1])
    values = {n: _value_or_range(v, rng, n) for n, v in (("xi", xi), ("height", height), ("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2))}
    f = None if focal is None else _value_or_range(focal, rng, "focal")
    return synthetic_camera(
        image_size=image_size, xi=values["xi"], focal=f, height=values["height"],
        distortion=(values["k1"], values["k2"], values["p1"], values["p2"]),
    )


def sample_fisheye_camera(
    image_size: int = 640,
    seed: int = 0,
    *,
    lens="equidistant",
    fov=(180.0, 200.0),
    height=(2.2, 3.5),
    radius=(0.95, 1.0),
    shift=(-0.01, 0.01),
) -> tuple[OCamCamera, dict]:
    """A fisheye on the ceiling looking straight down (:func:`omnidrl.lenses.image_circle_camera`), drawn from ranges.

    ``lens`` is a lens law of :data:`omnidrl.lenses.LENS_LAWS` or a sequence of them (one
    is drawn); ``fov`` the full angle of the image circle in degrees, ``height`` the
    viewpoint's height in metres, ``radius`` the circle's radius as a fraction of half the
    image side, ``shift`` the offsets of its centre from the image centre as fractions of
    the image side (drawn for u and v). Numbers are used as they are, ``(low, high)``
    ranges are drawn uniformly with ``numpy.random.default_rng([seed, 1])``.

    Returns the camera and the drawn parameters (``lens``, ``fov_deg``, ``radius``,
    ``center``, ``height``): :func:`omnidrl.data.render.ceiling_fields` takes the height
    and field of view.
    """
    from ..lenses import LENS_LAWS, image_circle_camera

    rng = np.random.default_rng([seed, 1])
    lenses = (lens,) if isinstance(lens, str) else tuple(lens)
    if not lenses or any(x not in LENS_LAWS for x in lenses):
        raise ValueError(f"lens must be one of {LENS_LAWS} or a sequence of them, got {lens!r}")
    law = lenses[int(rng.integers(len(lenses)))]
    fov_deg = _value_or_range(fov, rng, "fov")
    h = _value_or_range(height, rng, "height")
    r = _value_or_range(radius, rng, "radius") * image_size / 2
    du, dv = _value_or_range(shift, rng, "shift") * image_size, _value_or_range(shift, rng, "shift") * image_size
    centre = ((image_size - 1) / 2 + du, (image_size - 1) / 2 + dv)
    camera = image_circle_camera(centre, r, fov_deg, law, image_size, h)
    return camera, {"lens": law, "fov_deg": fov_deg, "radius": r, "center": list(centre), "height": h}


def _split_assignment(num_images: int, seed: int, test_fraction: float, val_fraction: float) -> list[str]:
    """Shuffle indices with ``default_rng(seed)``: the first ``round(test·N)`` are test, then val, the rest train."""
    order = np.random.default_rng(seed).permutation(num_images)
    n_test = round(test_fraction * num_images)
    n_val = round(val_fraction * num_images)
    splits = ["train"] * num_images
    for k, i in enumerate(order[: n_test + n_val]):
        splits[i] = "test" if k < n_test else "val"
    return splits


def build_synthetic(
    out_dir: str | os.PathLike,
    num_images: int,
    seed: int,
    image_size: int = 640,
    num_people: tuple[int, int] = (1, 1),
    camera: UnifiedCamera | OCamCamera | None = None,
    test_fraction: float = 0.3,
    val_fraction: float = 0.0,
    *,
    image_format: str = "png",
    name: str | None = None,
    meta: dict | None = None,
    overwrite: bool = False,
    progress: bool = True,
    randomise: bool = False,
    **render_config_overrides,
) -> OmniDataset:
    """Render a synthetic dataset with :class:`omnidrl.data.render.SceneRenderer` and write it.

    Image ``i`` is rendered with seed ``SeedSequence(seed).generate_state(num_images)[i]``
    (so a smaller dataset with the same seed holds the first images of a larger one);
    splits are drawn as in :func:`_split_assignment` (default 70/30 train/test). People
    carry the tag ``"pose:<pose>"`` and images ``"room:<style>"``. ``camera`` defaults to
    ``synthetic_camera(image_size)`` and must be ``image_size`` square (an
    :class:`~omnidrl.ocam.OCamCamera` too, e.g. from :func:`sample_fisheye_camera`, whose
    renderer settings :func:`omnidrl.data.render.ceiling_fields` gives). ``randomise``
    starts from :meth:`RenderConfig.randomised <omnidrl.data.render.RenderConfig.randomised>`
    instead of the defaults; further keyword arguments override
    :class:`~omnidrl.data.render.RenderConfig` fields.
    """
    from .render import RenderConfig, SceneRenderer, synthetic_camera

    if isinstance(num_images, bool) or not isinstance(num_images, (int, np.integer)) or num_images < 1:
        raise ValueError(f"num_images must be a positive integer, got {num_images!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (0 <= test_fraction < 1 and 0 <= val_fraction < 1 and test_fraction + val_fraction < 1):
        raise ValueError(f"test_fraction and val_fraction must be in [0, 1) with a sum below 1, got {test_fraction}, {val_fraction}")
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    known = {f.name for f in dataclasses.fields(RenderConfig)}
    unknown = set(render_config_overrides) - known
    if unknown:
        raise ValueError(f"unknown RenderConfig fields {sorted(unknown)} (known: {sorted(known)})")
    camera = synthetic_camera(image_size=image_size) if camera is None else camera
    if camera.image_size != (image_size, image_size):
        raise ValueError(f"camera.image_size {camera.image_size} does not match image_size {image_size}")
    make_config = RenderConfig.randomised if randomise else RenderConfig
    config = make_config(image_size=image_size, num_people=tuple(num_people), **render_config_overrides)
    renderer = SceneRenderer(camera, config)
    seeds = [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(int(num_images))]
    splits = _split_assignment(int(num_images), int(seed), test_fraction, val_fraction)
    generator = {
        "seed": int(seed),
        "num_images": int(num_images),
        "test_fraction": test_fraction,
        "val_fraction": val_fraction,
        "render_config": json.loads(json.dumps(dataclasses.asdict(config), default=str)),
        "image_seeds": seeds,
    }
    writer = _DatasetWriter(out_dir, camera, overwrite)
    for i in tqdm(range(num_images), desc=f"rendering {name or writer.root.name}", disable=not progress, unit="img"):
        scene = renderer.render(seeds[i])
        people = [
            PersonRecord(tuple(float(x) for x in p.box), float(p.visible), tuple(float(x) for x in p.foot), (f"pose:{p.pose}",))
            for p in scene.people
        ]
        writer.add(ImageRecord(f"{i:06d}.{image_format}", splits[i], people, (f"room:{scene.room_style}",)), scene.image)
    return writer.finish(name, {**(meta or {}), "generator": generator})
