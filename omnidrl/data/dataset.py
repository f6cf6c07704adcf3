"""The on-disk dataset format, its loader and writer, and the built-in synthetic datasets.

A dataset is one folder (format ``"omnidrl-dataset"``, version 1 or 2)::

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

Version 2: a camera per image
-----------------------------
Version 2 is version 1 plus an optional top-level ``"cameras"`` object, each camera's
name and its calibration file (relative to the dataset folder and inside it; ``.yaml`` or
``.yml`` the unified model, ``.txt`` OCamCalib), and in each image record the ``"camera"``
it was taken with (required when there are several)::

    cameras/cam00.txt, cameras/cam01.txt, ...
    annotations.json    {"format": "omnidrl-dataset", "version": 2, ...,
                         "cameras": {"cam00": "cameras/cam00.txt", "cam01": "cameras/cam01.txt"},
                         "images": [{"file": "000000.png", "split": "train", "camera": "cam01",
                                     "people": [...]}, ...]}

A folder whose annotations hold ``"cameras"`` must not also hold a top-level
``calibration.yaml`` or ``calib_results.txt``; all cameras of a dataset must have one image
size (one environment batches them). Camera names are 1 to 64 letters, digits, ``_``,
``-`` and ``.`` (not first). The writer writes version 1 whenever a dataset has one camera
(older readers read it; that camera is then named by its file, ``calibration.yaml`` or
``calib_results.txt``) and version 2 only for several.

Records
-------
``file`` is relative to ``images/``: ``/`` separators, no ``.``, ``..`` or empty parts (so
each image has one spelling), and it must resolve inside ``images/`` (a symbolic link there
may point to another place inside it, not outside). Two records naming one file, or two
names of one file (links, a case-insensitive file system), are refused. Boxes are in the
world frame of :mod:`omnidrl.camera` with the parameters of :mod:`omnidrl.geometry`
(metres, radians) and must lie within physical bounds (:data:`BOX_BOUNDS`):
``0 < rho <= 100 m``, ``|beta| <= 2 pi``, ``|z| <= 10 m``, ``0 < w <= 10 m``,
``0 < h <= 10 m``. ``visible`` is the fraction of the person that is not occluded, in [0, 1];
``foot`` (optional) is the world point between the person's feet; ``tags`` (optional) are
free strings such as ``"pose:walking"`` or ``"room:lab"``. ``split`` is ``"train"``,
``"test"`` or ``"val"``. Images are decoded by :func:`omnidrl.io.decode_image` (truncated
files refused, EXIF orientation ignored since the calibration refers to the sensor's
pixels, 16-bit files read as value // 256) and held in RGB order.

:func:`load_dataset` validates everything and raises :class:`DatasetError` naming the file
and the record (images are checked from their headers; :meth:`OmniDataset.verify_images`
decodes each one). ``annotations.json`` is written last and atomically, so a folder holding
it is complete.

Builds
------
:func:`build_synthetic` (and so ``recipes/make_dataset.py`` and the built-ins) renders
into the hidden sibling folder ``.<name>.partial`` and renames it onto ``<name>`` only when
complete. The partial folder holds ``build.json`` (every setting that determines the
content: counts, seeds, fractions, calibrations, render settings, name and meta; it stays
in the finished dataset) and a lock (``fcntl.flock``) held while building. A folder that
already holds a dataset is refused unless it holds the same build (then there is nothing
to do) or ``overwrite`` is given (the old dataset is removed once the new one is in
place); a non-empty folder holding no dataset is refused even then. A partial folder of
the same settings (a killed build) is resumed, keeping the images it wrote that still
decode and removing stale ``.tmp-*`` files of :func:`omnidrl.io.atomic_write`; one of
other settings is refused (resume it with its settings, discard it with ``overwrite``, or
delete it). A concurrent build of the same settings waits for the lock, one of other
settings is refused. Folders and files follow the umask.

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
* ``synth-ceiling``: fisheyes on the ceiling looking straight down, a pool of 8 cameras
  (:func:`sample_fisheye_camera`: lens laws, 180–200° image circles of jittered radius
  and centre, 2.2–3.5 m, drawn with the seed), each image taken with one of them (a
  version-2 dataset); randomised scenes with 1–8 people 0.5–4.5 m from the axis, a third
  of them seated at tables, mostly meeting rooms and canteens; 1500 images of 512 × 512,
  80/20.
* ``synth-ceiling-everyday``: ``synth-ceiling``'s cameras and scenes with an everyday look
  (clothes mostly grey, black, white and muted colours, mostly plain; a fifth of the room's
  surfaces repainted instead of half), another seed.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import math
import os
import re
import shutil
import struct
import sys
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from ..camera import CalibrationError, UnifiedCamera, save_calibration
from ..ocam import OCamCamera, load_camera, save_ocam_calibration
from ..io import atomic_write, decode_image, write_json
from ..geometry import BOX_FIELDS, box_edges, box_outline

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FORMAT_VERSIONS",
    "SPLITS",
    "BOX_BOUNDS",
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
    "DatasetUnion",
    "build_synthetic",
    "sample_camera",
    "sample_fisheye_camera",
]

FORMAT_NAME = "omnidrl-dataset"
FORMAT_VERSION = 2  # the newest version; the writer writes 1 for datasets of one camera
FORMAT_VERSIONS = (1, 2)
SPLITS = ("train", "test", "val")
ANNOTATIONS = "annotations.json"
CALIBRATION = "calibration.yaml"
OCAM_CALIBRATION = "calib_results.txt"
IMAGES = "images"
CAMERAS = "cameras"  # the folder the writer puts a version-2 dataset's calibrations in
BUILD_SETTINGS = "build.json"
_BUILD_LOCK = ".build.lock"
_BUILD_JOURNAL = ".build-progress.jsonl"  # one line per image a build has written: its index and record
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
_CALIBRATION_SUFFIXES = (".yaml", ".yml", ".txt")
_TOP_KEYS = {1: {"format", "version", "name", "box_fields", "meta", "images"}}
_TOP_KEYS[2] = _TOP_KEYS[1] | {"cameras"}
_IMAGE_KEYS = {1: {"file", "split", "people", "tags"}}
_IMAGE_KEYS[2] = _IMAGE_KEYS[1] | {"camera"}
_PERSON_KEYS = {"box", "visible", "foot", "tags"}
_CAMERA_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")
_FOV_SAMPLES = 8  # points per box edge for the field-of-view checks

#: Physical bounds of a box's fields (metres, radians): ``low <= value <= high``, and
#: ``value > 0`` for ρ, w and h.
BOX_BOUNDS = {"rho": (0.0, 100.0), "beta": (-2 * math.pi, 2 * math.pi), "z": (-10.0, 10.0), "w": (0.0, 10.0), "h": (0.0, 10.0)}
_POSITIVE = ("rho", "w", "h")
_BOUNDS_TEXT = "physical bounds: 0 < rho <= 100 m, |beta| <= 2 pi, |z| <= 10 m, 0 < w <= 10 m, 0 < h <= 10 m"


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

    ``tags`` are free strings about the whole image, e.g. ``("room:lab",)``. ``camera``
    names the camera it was taken with, one of a version-2 dataset's ``"cameras"``
    (None in a dataset of one camera).
    """

    file: str
    split: str
    people: list[PersonRecord]
    tags: tuple[str, ...] = ()
    camera: str | None = None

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
    for field, value in zip(BOX_FIELDS, box):
        low, high = BOX_BOUNDS[field]
        if field in _POSITIVE and value <= 0:
            raise DatasetError(f"{where}: box {field} must be positive, got {value} ({_BOUNDS_TEXT}; fields {list(BOX_FIELDS)})")
        if not low <= value <= high:
            raise DatasetError(f"{where}: box {field} = {value:g} is out of bounds ({_BOUNDS_TEXT}; fields {list(BOX_FIELDS)})")
    visible = _number(person.visible, where, "visible")
    if not 0.0 <= visible <= 1.0:
        raise DatasetError(f"{where}: 'visible' must lie in [0, 1], got {visible}")
    foot = None if person.foot is None else _numbers(person.foot, 3, where, "foot")
    return PersonRecord(box, visible, foot, _tags(person.tags, where))


def _check_relative_path(path, where: str, field: str, inside: str, suffixes: Sequence[str], kinds: str) -> str:
    """``path`` if it is a normalised relative path (``/`` separators, no ``.``, ``..`` or empty parts) ending in ``suffixes``."""
    if not isinstance(path, str) or not path:
        raise DatasetError(f"{where}: '{field}' must be a non-empty string, got {path!r}")
    if "\\" in path or "\0" in path or any(part in ("", ".", "..") for part in path.split("/")):
        raise DatasetError(
            f"{where}: '{field}' must be a normalised relative path inside {inside} ('/' separators; no '.', '..' or "
            f"empty parts, no leading '/'), got {path!r}"
        )
    if PurePosixPath(path).suffix.lower() not in suffixes:
        raise DatasetError(f"{where}: '{field}' must be {kinds} ({', '.join(suffixes)}), got {path!r}")
    return path


def _check_file_name(file, where: str) -> str:
    return _check_relative_path(file, where, "file", f"'{IMAGES}/'", _IMAGE_SUFFIXES, "a PNG or JPEG")


def _check_camera_name(name, where: str) -> str:
    if not isinstance(name, str) or not _CAMERA_NAME.fullmatch(name):
        raise DatasetError(
            f"{where}: a camera name must be 1 to 64 letters, digits, '_', '-' or '.' (not first), got {name!r}"
        )
    return name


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
    camera = None if record.camera is None else _check_camera_name(record.camera, f"{where}: 'camera'")
    return ImageRecord(file, record.split, people, _tags(record.tags, where), camera)


def _check_field_of_view(camera, records: Sequence[ImageRecord], where, rows: Sequence[int] | None = None) -> None:
    """Every box of ``records[i]``, ``i`` in ``rows`` (default all), must be imaged entirely by ``camera``
    (all edge points visible) and meet the image.

    ``where(i)`` names image record ``i`` in the error.
    """
    rows = range(len(records)) if rows is None else rows
    index = [(i, j) for i in rows for j in range(len(records[i].people))]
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


def _inside(path: Path, folder: Path, where: str, what: str) -> Path:
    """``path``, unless it resolves (following symbolic links) outside ``folder``."""
    real, base = os.path.realpath(path), os.path.realpath(folder)
    if os.path.commonpath([real, base]) != base:
        raise DatasetError(f"{where}: {path} resolves to {real}, outside {folder} ({what} may only point inside it)")
    return path


def _image_file(root: Path, file: str, where: str) -> Path:
    return _inside(root / IMAGES / file, root / IMAGES, where, f"a symbolic link in {IMAGES}/")


def _camera_file_name(camera) -> str:
    """The file a dataset of one camera keeps it in, which also names it."""
    if isinstance(camera, UnifiedCamera):
        return CALIBRATION
    if isinstance(camera, OCamCamera):
        return OCAM_CALIBRATION
    raise TypeError(f"camera must be a UnifiedCamera or an OCamCamera, got {type(camera).__name__}")


def _named_cameras(camera, where: str) -> dict:
    """``camera`` (one camera, or a dict name → camera) as a non-empty dict name → camera of one image size."""
    named = dict(camera) if isinstance(camera, Mapping) else {_camera_file_name(camera): camera}
    if not named:
        raise DatasetError(f"{where}: no camera (a dict of cameras must hold at least one)")
    for name, cam in named.items():
        _check_camera_name(name, where)
        _camera_file_name(cam)  # a model the writer and loader know
    (first, cam0), *others = named.items()
    for name, cam in others:
        if tuple(cam.image_size) != tuple(cam0.image_size):
            raise DatasetError(
                f"{where}: all cameras must have one image size: {first!r} is {cam0.width}x{cam0.height} "
                f"but {name!r} is {cam.width}x{cam.height}"
            )
    return named


# ---------------------------------------------------------------------- the dataset
def _float64_cpu(camera):
    return camera if camera.dtype == torch.float64 and camera.device.type == "cpu" else camera.to(device="cpu", dtype=torch.float64)


class OmniDataset:
    """Records of one dataset folder, its cameras, and lazy image loading.

    Args:
        root: the dataset folder.
        camera: one camera, or a dict name → camera (several: each record names its own,
            :attr:`ImageRecord.camera`); all of one image size.
        records, name, meta: the attributes below.

    Attributes:
        root: the dataset folder.
        cameras: the calibrations (float64, CPU), of one image size.
        camera_names: their names (a version-1 dataset's camera is named by its file).
        camera_index: ``(len(records),)`` LongTensor, each image's index into ``cameras``;
            None when there is one camera.
        camera: the one camera (a :class:`DatasetError` when there are several).
        records: one :class:`ImageRecord` per image.
        name: the dataset's name (``"<name>:<split>"`` for a split).
        meta: the free ``"meta"`` object of ``annotations.json`` (generator settings, ...).

    Take parts with :meth:`split` and :meth:`subset` (same root, cameras and meta).
    """

    def __init__(self, root: Path, camera, records: list[ImageRecord], name: str, meta: dict | None = None):
        named = _named_cameras(camera, name)
        self.root = Path(root)
        self.cameras = [_float64_cpu(c) for c in named.values()]
        self.camera_names = list(named)
        self.records = list(records)
        self.name = name
        self.meta = dict(meta or {})
        position = {n: k for k, n in enumerate(self.camera_names)}
        for i, rec in enumerate(self.records):
            if rec.camera is None and len(self.cameras) > 1:
                raise DatasetError(f"{name}: image {i} ({rec.file}) names no camera, but the dataset holds {len(self.cameras)} "
                                   f"({', '.join(self.camera_names)})")
            if rec.camera is not None and rec.camera not in position:
                raise DatasetError(f"{name}: image {i} ({rec.file}): camera {rec.camera!r} is not one of the dataset's cameras "
                                   f"({', '.join(self.camera_names)})")
        self.camera_index = None if len(self.cameras) == 1 else torch.tensor(
            [position[r.camera] for r in self.records], dtype=torch.long)

    @property
    def camera(self):
        """The dataset's camera; a :class:`DatasetError` when it holds several (use ``cameras`` and ``camera_index``)."""
        if len(self.cameras) > 1:
            raise DatasetError(
                f"{self.name!r} holds {len(self.cameras)} cameras ({', '.join(self.camera_names)}), one per image: use "
                f"dataset.cameras with dataset.camera_index (or dataset.camera_of(i)) instead of dataset.camera"
            )
        return self.cameras[0]

    def camera_of(self, i: int):
        """The camera of image ``i``."""
        i = self._index(i)
        return self.cameras[0] if self.camera_index is None else self.cameras[int(self.camera_index[i])]

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        counts = {s: sum(r.split == s for r in self.records) for s in SPLITS}
        people = sum(len(r.people) for r in self.records)
        cameras = f", cameras={len(self.cameras)}" if len(self.cameras) > 1 else ""
        return (
            f"OmniDataset(name={self.name!r}, images={len(self)}, people={people}, "
            f"splits={counts}, image_size={self.cameras[0].image_size}{cameras}, root='{self.root}')"
        )

    def subset(self, records: Sequence[ImageRecord], name: str) -> "OmniDataset":
        """A dataset of ``records`` (e.g. some of this one's) with the same root, cameras and meta."""
        return OmniDataset(self.root, dict(zip(self.camera_names, self.cameras)), records, name, self.meta)

    def split(self, name: str) -> "OmniDataset":
        """The records of split ``name`` (one of :data:`SPLITS`), sharing root, cameras and meta."""
        if name not in SPLITS:
            raise ValueError(f"split name must be one of {list(SPLITS)}, got {name!r}")
        return self.subset([r for r in self.records if r.split == name], f"{self.name}:{name}")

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
        """Image ``i`` as a ``(3, H, W)`` uint8 RGB tensor (its camera's size), decoded by
        :func:`omnidrl.io.decode_image`; a :class:`DatasetError` naming the file when it is
        missing, outside ``images/``, truncated, undecodable or of another size."""
        i = self._index(i)
        rec = self.records[i]
        where = f"{self.root / ANNOTATIONS}: image {i} ({rec.file})"
        path = _image_file(self.root, rec.file, where)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(f"{where}: image file not found: {path}") from None
        except OSError as exc:
            raise DatasetError(f"{where}: cannot read image {path} ({exc})") from None
        try:
            image = decode_image(data, str(path))
        except ValueError as exc:
            raise DatasetError(f"{where}: {exc}") from None
        camera = self.camera_of(i)
        if tuple(image.shape[1:]) != (camera.height, camera.width):
            of = f"camera {rec.camera!r}" if rec.camera is not None else "calibration"
            raise DatasetError(
                f"{where}: image is {image.shape[2]}x{image.shape[1]} but the {of} is {camera.width}x{camera.height}"
            )
        return image

    def verify_images(self, progress: bool = False) -> None:
        """Decode every image once (as :meth:`load_image`): a :class:`DatasetError` for the first bad one.

        :func:`load_dataset` reads only the images' headers; run this before work that
        would otherwise fail on a truncated or corrupt file part way through.
        """
        for i in tqdm(range(len(self)), desc=f"verifying {self.name}", disable=not progress, unit="img"):
            self.load_image(i)

    def load_images(self, progress: bool = False) -> Tensor:
        """All images, ``(N, 3, H, W)`` uint8 RGB, in record order."""
        size = self.cameras[0]
        out = torch.empty((len(self), 3, size.height, size.width), dtype=torch.uint8)
        for i in tqdm(range(len(self)), desc=f"loading {self.name}", disable=not progress, unit="img"):
            out[i] = self.load_image(i)
        return out

    def boxes(self) -> tuple[Tensor, Tensor]:
        """Ground truth boxes ``(N, P, 5)`` float32 and their validity ``(N, P)`` bool.

        ``P`` is the largest number of people in one image (at least 1); rows past an
        image's people are zeros with ``valid`` False.
        """
        return _boxes(self.records)


class DatasetUnion:
    """Several datasets used as one: ``get_dataset("synth-921+synth-dr")``.

    Records come part after part, each keeping its own images and camera; the cameras of all
    parts stand side by side (named ``<part>/<camera>``), so an environment built on the union
    searches each image through its own camera. All parts must have one image size. It offers
    what training and evaluation read of an :class:`OmniDataset`: ``records``, ``cameras``,
    ``camera_index``, ``camera_of``, ``split``, ``subset``, ``image_path``, ``load_image(s)``,
    ``verify_images`` and ``boxes``.
    """

    def __init__(self, parts: Sequence[OmniDataset], name: str | None = None) -> None:
        if len(parts) < 2:
            raise DatasetError("a union needs at least two datasets")
        size = parts[0].cameras[0].image_size
        for part in parts:
            if part.cameras[0].image_size != size:
                raise DatasetError(f"cannot join {parts[0].name!r} and {part.name!r}: their images are "
                                   f"{size[0]}x{size[1]} and {part.cameras[0].width}x{part.cameras[0].height}")
        self.parts = list(parts)
        self.name = name or "+".join(p.name for p in parts)
        self.records = [r for p in parts for r in p.records]
        self.cameras = [c for p in parts for c in p.cameras]
        self.camera_names = [f"{p.name}/{n}" for p in parts for n in p.camera_names]
        self._where = [(k, i) for k, p in enumerate(parts) for i in range(len(p))]
        offsets = np.cumsum([0] + [len(p.cameras) for p in parts])[:-1]
        index = [int(o) + (0 if p.camera_index is None else int(p.camera_index[i])) for o, p in zip(offsets, parts)
                 for i in range(len(p))]
        self.camera_index = torch.tensor(index, dtype=torch.long) if len(self.cameras) > 1 else None
        self.root = parts[0].root
        self.meta = {"parts": [p.name for p in parts]}

    @property
    def camera(self):
        if len(self.cameras) > 1:
            raise DatasetError(f"{self.name!r} holds {len(self.cameras)} cameras: use cameras with camera_index")
        return self.cameras[0]

    def camera_of(self, i: int):
        k, j = self._where[i]
        return self.parts[k].camera_of(j)

    def __len__(self) -> int:
        return len(self.records)

    def __repr__(self) -> str:
        return f"DatasetUnion(name={self.name!r}, images={len(self)}, parts={[p.name for p in self.parts]})"

    def subset(self, records: Sequence[ImageRecord], name: str):
        """The union of each part's subset holding these records (part after part)."""
        keep = {id(r) for r in records}
        parts = [p.subset([r for r in p.records if id(r) in keep], f"{p.name}[{name}]") for p in self.parts]
        parts = [p for p in parts if len(p)]
        if len(parts) == 1:
            return parts[0]
        return DatasetUnion(parts, name) if parts else self.parts[0].subset([], name)

    def split(self, name: str):
        return self.subset([r for r in self.records if r.split == name], f"{self.name}:{name}")

    def image_path(self, i: int) -> Path:
        k, j = self._where[i]
        return self.parts[k].image_path(j)

    def load_image(self, i: int) -> Tensor:
        k, j = self._where[i]
        return self.parts[k].load_image(j)

    def verify_images(self, progress: bool = False) -> None:
        for p in self.parts:
            p.verify_images(progress)

    def load_images(self, progress: bool = False) -> Tensor:
        return torch.cat([p.load_images(progress) for p in self.parts])

    def boxes(self) -> tuple[Tensor, Tensor]:
        return _boxes(self.records)


def _boxes(records: Sequence[ImageRecord]) -> tuple[Tensor, Tensor]:
    """Ground truth boxes ``(N, P, 5)`` float32 and their validity ``(N, P)`` of ``records`` (see :meth:`OmniDataset.boxes`)."""
    P = max([1] + [len(r.people) for r in records])
    boxes = torch.zeros((len(records), P, 5), dtype=torch.float32)
    valid = torch.zeros((len(records), P), dtype=torch.bool)
    for i, rec in enumerate(records):
        if rec.people:
            boxes[i, : len(rec.people)] = torch.tensor([p.box for p in rec.people], dtype=torch.float32)
            valid[i, : len(rec.people)] = True
    return boxes, valid


# ---------------------------------------------------------------------- reading
def _load_json(path: Path) -> tuple[dict, int]:
    """The validated top level of ``annotations.json`` and its format version."""
    if not path.is_file():
        raise DatasetError(f"{path}: annotation file not found (is {path.parent} a dataset folder?)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: not UTF-8 text ({exc})") from None
    except RecursionError:
        raise DatasetError(f"{path}: JSON nested too deeply to read (arrays or objects inside one another "
                           f"beyond {sys.getrecursionlimit()} levels)") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: the top level must be a JSON object")
    if data.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path}: 'format' must be {FORMAT_NAME!r}, got {data.get('format')!r:.80}")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"{path}: 'version' must be an integer, got {version!r:.80}")
    if version not in FORMAT_VERSIONS:
        raise DatasetError(f"{path}: format version {version} is not supported (this library reads versions "
                           f"{', '.join(map(str, FORMAT_VERSIONS))})")
    unknown = set(data) - _TOP_KEYS[version]
    if unknown:
        raise DatasetError(f"{path}: unknown top-level keys {sorted(unknown)} for version {version} (allowed: {sorted(_TOP_KEYS[version])})")
    if "box_fields" in data and (not isinstance(data["box_fields"], list) or data["box_fields"] != list(BOX_FIELDS)):
        raise DatasetError(f"{path}: 'box_fields' must be {list(BOX_FIELDS)}, got {data['box_fields']!r:.80}")
    if not isinstance(data.get("name", ""), str):
        raise DatasetError(f"{path}: 'name' must be a string, got {data['name']!r:.80}")
    if not isinstance(data.get("meta", {}), dict):
        raise DatasetError(f"{path}: 'meta' must be an object, got {data['meta']!r:.80}")
    if not isinstance(data.get("images"), list):
        raise DatasetError(f"{path}: 'images' must be a list of image records")
    return data, version


def _keys(obj, required: set[str], allowed: set[str], where: str) -> None:
    if not isinstance(obj, dict):
        raise DatasetError(f"{where}: must be a JSON object, got {obj!r:.80}")
    missing = required - set(obj)
    if missing:
        raise DatasetError(f"{where}: missing key(s) {sorted(missing)}")
    unknown = set(obj) - allowed
    if unknown:
        raise DatasetError(f"{where}: unknown key(s) {sorted(unknown)} (allowed: {sorted(allowed)})")


def _parse_record(obj, i: int, path: Path, version: int) -> ImageRecord:
    file = obj.get("file") if isinstance(obj, dict) else None
    where = f"{path}: image {i}" + (f" ({file})" if isinstance(file, str) else "")
    _keys(obj, {"file", "split", "people"}, _IMAGE_KEYS[version], where)
    if not isinstance(obj["people"], list):
        raise DatasetError(f"{where}: 'people' must be a list, got {obj['people']!r:.80}")
    people = []
    for j, p in enumerate(obj["people"]):
        _keys(p, {"box"}, _PERSON_KEYS, f"{where}: person {j}")
        people.append(PersonRecord(p["box"], p.get("visible", 1.0), p.get("foot"), p.get("tags", ())))
    return _check_record(ImageRecord(obj["file"], obj["split"], people, obj.get("tags", ()), obj.get("camera")), where)


def _load_one_camera(path: Path, where: str | None = None):
    """The camera of calibration file ``path``; errors prefixed with ``where`` (they name the file)."""
    prefix = f"{where}: " if where else ""
    try:
        return load_camera(path)
    except FileNotFoundError:
        raise DatasetError(f"{prefix}{path}: calibration file not found") from None
    except CalibrationError as exc:
        raise DatasetError(f"{prefix}{exc}") from exc


def _load_cameras(root: Path, data: dict, ann: Path) -> tuple[dict, dict]:
    """The dataset's cameras and their files, as dicts by camera name."""
    top = [root / f for f in (CALIBRATION, OCAM_CALIBRATION) if (root / f).is_file()]
    if "cameras" not in data:
        if len(top) == 2:
            raise DatasetError(f"{root}: holds both {CALIBRATION} and {OCAM_CALIBRATION}; keep the one camera it was taken with")
        if not top:
            raise DatasetError(f"{root / CALIBRATION}: calibration file not found (nor {OCAM_CALIBRATION})")
        return {top[0].name: _load_one_camera(top[0])}, {top[0].name: top[0]}
    if top:
        raise DatasetError(
            f"{root}: holds both per-image cameras ('cameras' in {ANNOTATIONS}) and a top-level {top[0].name}; "
            f"keep one of the two (remove {top[0].name}, or the 'cameras' entry and each image's 'camera')"
        )
    entries = data["cameras"]
    if not isinstance(entries, dict) or not entries:
        raise DatasetError(f"{ann}: 'cameras' must be a non-empty object of camera name -> calibration file, got {entries!r:.80}")
    cameras, paths = {}, {}
    for name, file in entries.items():
        where = f"{ann}: camera {name!r}"
        _check_camera_name(name, where)
        rel = _check_relative_path(file, where, "cameras", "the dataset folder", _CALIBRATION_SUFFIXES,
                                   "a calibration file (.yaml/.yml: unified model, .txt: OCamCalib)")
        path = _inside(root / rel, root, where, "a calibration file")
        cameras[name], paths[name] = _load_one_camera(path, where), path
    _named_cameras(cameras, str(ann))  # one image size
    return cameras, paths


def load_dataset(path: str | os.PathLike) -> OmniDataset:
    """Read and validate a dataset folder (see the module docstring for the format).

    Checks the annotation structure and values, the calibrations, that every image exists
    inside ``images/`` once and has its camera's size (from its header), and that every box
    is imaged by its camera and meets the image. Raises :class:`DatasetError` naming the
    file and record.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder not found")
    ann = root / ANNOTATIONS
    data, version = _load_json(ann)
    cameras, paths = _load_cameras(root, data, ann)
    names = list(cameras)
    records = [_parse_record(obj, i, ann, version) for i, obj in enumerate(data["images"])]
    where = lambda i: f"{ann}: image {i} ({records[i].file})"  # noqa: E731
    for i, rec in enumerate(records):
        if rec.camera is None and len(names) > 1:
            raise DatasetError(f"{where(i)}: 'camera' is required: the dataset holds {len(names)} cameras ({', '.join(names)})")
        if rec.camera is not None and "cameras" not in data:
            raise DatasetError(f"{where(i)}: names camera {rec.camera!r}, but {ANNOTATIONS} names no 'cameras'")
        if rec.camera is not None and rec.camera not in cameras:
            raise DatasetError(f"{where(i)}: camera {rec.camera!r} is not one of the dataset's cameras ({', '.join(names)})")
        if "cameras" in data:
            rec.camera = rec.camera or names[0]
    by_name: dict[str, int] = {}
    by_file: dict[tuple[int, int], int] = {}
    for i, rec in enumerate(records):
        if rec.file in by_name:
            raise DatasetError(f"{where(i)}: the same file as image {by_name[rec.file]}")
        by_name[rec.file] = i
        file = _image_file(root, rec.file, where(i))
        try:
            stat = file.stat()
        except FileNotFoundError:
            raise DatasetError(f"{where(i)}: image file not found: {file}") from None
        except OSError as exc:
            raise DatasetError(f"{where(i)}: cannot read image {file} ({exc})") from None
        key = (stat.st_dev, stat.st_ino)
        if key in by_file:
            j = by_file[key]
            raise DatasetError(f"{where(i)}: the same file as image {j} ({records[j].file}): both resolve to {os.path.realpath(file)}")
        by_file[key] = i
        size = _image_size(file, where(i))
        name = rec.camera or names[0]
        camera = cameras[name]
        if size != camera.image_size:
            raise DatasetError(
                f"{where(i)}: image is {size[0]}x{size[1]} but the calibration {paths[name]} is {camera.width}x{camera.height}"
            )
    for name, camera in cameras.items():
        rows = [i for i, rec in enumerate(records) if (rec.camera or names[0]) == name]
        _check_field_of_view(camera, records, where, rows)
    return OmniDataset(root, cameras, records, data.get("name") or root.name, data.get("meta"))


# ---------------------------------------------------------------------- writing
def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def _remove_stale_temporaries(root: Path) -> None:
    """Delete the ``.tmp-*`` files :func:`omnidrl.io.atomic_write` leaves when its process is killed."""
    for folder, dirs, files in os.walk(root):
        for name in files:
            if name.startswith(".tmp-"):
                Path(folder, name).unlink(missing_ok=True)


def _save_camera(path: Path, camera) -> None:
    if isinstance(camera, OCamCamera):
        save_ocam_calibration(path, camera)
    else:
        save_calibration(path, camera)


def _camera_path(name: str, camera) -> str:
    """Where a version-2 dataset's writer keeps camera ``name``, relative to the folder."""
    return f"{CAMERAS}/{name}{'.txt' if isinstance(camera, OCamCamera) else '.yaml'}"


def _record_json(rec: ImageRecord) -> dict:
    people = []
    for p in rec.people:
        d = {"box": list(p.box), "visible": p.visible}
        if p.foot is not None:
            d["foot"] = list(p.foot)
        if p.tags:
            d["tags"] = list(p.tags)
        people.append(d)
    d = {"file": rec.file, "split": rec.split}
    if rec.camera is not None:
        d["camera"] = rec.camera
    d["people"] = people
    if rec.tags:
        d["tags"] = list(rec.tags)
    return d


class _DatasetWriter:
    """Writes a dataset image by image; :meth:`finish` writes ``annotations.json`` last.

    ``camera`` is one camera or a dict name → camera: one camera gives a version-1 folder
    (``calibration.yaml`` or ``calib_results.txt``), several a version-2 one (``cameras/``).
    """

    def __init__(self, out_dir, camera, overwrite: bool):
        self.root = Path(out_dir)
        self.cameras = _named_cameras(camera, str(self.root))
        ann = self.root / ANNOTATIONS
        if ann.exists():
            if not overwrite:
                raise FileExistsError(f"{ann} exists: {self.root} already holds a dataset (pass overwrite=True to replace it)")
            ann.unlink()  # the folder is incomplete until the new annotations are written
        if self.root.is_dir():
            _remove_stale_temporaries(self.root)
        (self.root / IMAGES).mkdir(parents=True, exist_ok=True)
        if len(self.cameras) == 1:
            (camera,) = self.cameras.values()
            own = _camera_file_name(camera)
            _save_camera(self.root / own, camera)
            (self.root / ({CALIBRATION, OCAM_CALIBRATION} - {own}).pop()).unlink(missing_ok=True)  # a replaced dataset's other camera
        else:
            for name, camera in self.cameras.items():
                _save_camera(self.root / _camera_path(name, camera), camera)
            for top in (CALIBRATION, OCAM_CALIBRATION):  # a replaced dataset's one camera
                (self.root / top).unlink(missing_ok=True)
        self.records: list[ImageRecord] = []
        self._files: set[str] = set()

    def _accept(self, record, where: str) -> tuple[ImageRecord, object]:
        """``record`` validated (its camera resolved: None in a dataset of one camera) and its camera."""
        record = _check_record(record, where)
        if record.file in self._files:
            raise DatasetError(f"{where}: file {record.file!r} is used by an earlier record")
        names = list(self.cameras)
        if len(names) > 1:
            if record.camera not in self.cameras:
                raise DatasetError(f"{where}: 'camera' must name one of the dataset's cameras ({', '.join(names)}), got {record.camera!r}")
            return record, self.cameras[record.camera]
        if record.camera not in (None, names[0]):
            raise DatasetError(f"{where}: names camera {record.camera!r}, but the dataset's one camera is {names[0]!r}")
        return dataclasses.replace(record, camera=None), self.cameras[names[0]]

    def _where(self, record) -> str:
        name = record.file if isinstance(record, ImageRecord) else None
        return f"{self.root}: record {len(self.records)}" + (f" ({name})" if isinstance(name, str) else "")

    def add(self, record: ImageRecord, image: Tensor) -> None:
        import cv2

        where = self._where(record)
        record, camera = self._accept(record, where)
        _check_field_of_view(camera, [record], lambda _: where)
        expected = (3, camera.height, camera.width)
        if not isinstance(image, Tensor) or image.dtype != torch.uint8 or tuple(image.shape) != expected:
            got = f"{image.dtype} {tuple(image.shape)}" if isinstance(image, Tensor) else type(image).__name__
            raise DatasetError(f"{where}: image must be a uint8 RGB tensor of shape {expected}, got {got}")
        bgr = np.ascontiguousarray(image.detach().cpu().permute(1, 2, 0).numpy()[..., ::-1])
        suffix = PurePosixPath(record.file).suffix.lower()
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if suffix != ".png" else []
        ok, encoded = cv2.imencode(suffix, bgr, params)
        if not ok:
            raise DatasetError(f"{where}: OpenCV could not encode the image as {suffix}")
        path = _image_file(self.root, record.file, where)
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, encoded.tobytes())
        self.records.append(record)
        self._files.add(record.file)

    def adopt(self, record: ImageRecord) -> None:
        """Take ``record`` whose image an earlier, interrupted build of the same settings wrote."""
        record, _ = self._accept(record, self._where(record))
        self.records.append(record)
        self._files.add(record.file)

    def finish(self, name: str | None, meta: dict | None) -> OmniDataset:
        doc = {
            "format": FORMAT_NAME,
            "version": 1 if len(self.cameras) == 1 else 2,
            "name": name or self.root.name,
            "box_fields": list(BOX_FIELDS),
            "meta": meta or {},
        }
        if len(self.cameras) > 1:
            doc["cameras"] = {n: _camera_path(n, c) for n, c in self.cameras.items()}
        doc["images"] = [_record_json(r) for r in self.records]
        try:
            text = json.dumps(doc, indent=1, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{self.root / ANNOTATIONS}: meta is not JSON serialisable ({exc})") from None
        _atomic_write(self.root / ANNOTATIONS, (text + "\n").encode("utf-8"))
        return load_dataset(self.root)


def write_dataset(
    out_dir: str | os.PathLike,
    camera,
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
            :class:`~omnidrl.ocam.OCamCamera` to ``calib_results.txt``); or a dict name →
            camera (one image size), each record naming its own (:attr:`ImageRecord.camera`):
            several are written to ``cameras/<name>.yaml`` / ``.txt`` (format version 2), one
            as a single calibration (version 1, the name is not kept).
        records: one :class:`ImageRecord` per image; ``file`` picks the name under
            ``images/`` and the format (``.png`` lossless, ``.jpg``/``.jpeg`` quality 95).
        images: ``(3, H, W)`` uint8 RGB tensors in record order (a list or any iterator,
            consumed one at a time), of the cameras' size.
        name, meta: stored in ``annotations.json`` (``meta`` must be JSON serialisable).
        overwrite: replace a dataset already in ``out_dir`` (refused otherwise).

    Every record is validated as :func:`load_dataset` would; each image file and finally
    ``annotations.json`` are written atomically, so an interrupted write leaves a folder
    without annotations, which no loader takes for a dataset. Stale ``.tmp-*`` files of an
    earlier, killed write are removed first.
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


# ---------------------------------------------------------------------- atomic, resumable builds
def _read_json_object(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when it is missing or unreadable."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return value if isinstance(value, dict) else None


def _differing(a: dict, b: dict) -> str:
    return ", ".join(sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))) or "none"


class _PartialBuild:
    """A build into the hidden sibling ``.<name>.partial`` of ``target``, under its lock, renamed
    onto ``target`` when complete (the module docstring's "Builds").

    A context manager: on entry, ``finished`` is the dataset already in place when ``target``
    holds this build (nothing to do); otherwise the lock is held, ``partial`` is ready and
    ``done`` maps the index of each image a killed build of the same settings wrote to its
    record. Write into ``partial``, :meth:`log` each image written, then :meth:`commit`.
    Leaving without committing keeps ``partial`` for a later build to resume.
    """

    def __init__(self, target: Path, settings: dict, overwrite: bool, progress: bool):
        self.target = Path(target) if Path(target).name not in ("", ".", "..") else Path(os.path.abspath(target))
        self.partial = self.target.parent / f".{self.target.name}.partial"
        self.settings = settings
        self.overwrite = overwrite
        self.progress = progress
        self.finished: OmniDataset | None = None
        self.done: dict[int, ImageRecord] = {}
        self._lock_fd: int | None = None
        self._journal = None

    def _say(self, message: str) -> None:
        if self.progress:
            print(message, file=sys.stderr)

    def __enter__(self) -> "_PartialBuild":
        self.target.parent.mkdir(parents=True, exist_ok=True)
        while True:
            if self._in_place():
                return self
            try:
                self.partial.mkdir(exist_ok=True)
                fd = os.open(self.partial / _BUILD_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            except FileNotFoundError:  # a concurrent build renamed it into place meanwhile
                continue
            if self._lock(fd):
                break
        self._lock_fd = fd
        try:
            if self._in_place():  # finished by a concurrent build before this one made its partial folder
                self._remove_if_unused()
                self._close()
                return self
            self._prepare()
        except BaseException:
            self._remove_if_unused()
            self._close()
            raise
        return self

    def _remove_if_unused(self) -> None:
        """Remove ``partial`` (the lock held) if it holds nothing of a build: this call made it."""
        if set(os.listdir(self.partial)) <= {_BUILD_LOCK}:
            shutil.rmtree(self.partial, ignore_errors=True)

    def __exit__(self, *exc) -> None:
        self._close()

    def _close(self) -> None:
        if self._journal is not None:
            self._journal.close()
            self._journal = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the lock
            self._lock_fd = None

    def _in_place(self) -> bool:
        """Whether ``target`` holds this build (then ``finished`` is set); raises when it holds something else."""
        ann = self.target / ANNOTATIONS
        if ann.is_file():
            if self.overwrite:
                return False
            recorded = _read_json_object(self.target / BUILD_SETTINGS)
            if recorded == self.settings:
                self.finished = load_dataset(self.target)
                self._say(f"{self.target} already holds this build: nothing to do")
                return True
            if recorded is None:
                raise FileExistsError(
                    f"{ann} exists: {self.target} already holds a dataset, with no {BUILD_SETTINGS} to compare; pass "
                    f"overwrite=True (make_dataset.py: --overwrite) to replace it, or choose another output folder"
                )
            raise FileExistsError(
                f"{self.target} already holds a dataset built with other settings (differing: {_differing(recorded, self.settings)}); "
                f"pass overwrite=True (make_dataset.py: --overwrite) to replace it, or choose another output folder"
            )
        if self.target.exists() and (not self.target.is_dir() or any(self.target.iterdir())):
            raise FileExistsError(f"{self.target} is not empty and holds no dataset ({ANNOTATIONS} missing); choose another "
                                  f"output folder, or empty it (overwrite replaces datasets only)")
        return False

    def _lock(self, fd: int) -> bool:
        """Take the lock on ``fd`` (waiting for a build of the same settings): False when ``fd`` is no longer the
        partial folder's lock file (its build finished meanwhile) and the state must be looked at again."""
        lock = self.partial / _BUILD_LOCK
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            running = _read_json_object(self.partial / BUILD_SETTINGS)
            if running is not None and running != self.settings:
                os.close(fd)
                raise FileExistsError(
                    f"another build with other settings (differing: {_differing(running, self.settings)}) is running into "
                    f"{self.target} (it holds the lock {lock}); wait for it to finish, or choose another output folder"
                ) from None
            self._say(f"waiting for another build of {self.target} with the same settings (it holds the lock {lock}) ...")
            fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            current = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            current = False
        if not current:
            os.close(fd)
        return current

    def _prepare(self) -> None:
        recorded = _read_json_object(self.partial / BUILD_SETTINGS)
        if recorded is not None and recorded != self.settings and not self.overwrite:
            raise FileExistsError(
                f"{self.partial} holds an interrupted build of {self.target} with other settings (differing: "
                f"{_differing(recorded, self.settings)}); rerun with its settings ({self.partial / BUILD_SETTINGS}) to resume "
                f"it, pass overwrite=True (make_dataset.py: --overwrite) to discard it, or delete {self.partial}"
            )
        if recorded == self.settings and not self.overwrite:
            self._say(f"resuming the interrupted build in {self.partial}")
            _remove_stale_temporaries(self.partial)
            self.done = self._read_journal()
        else:
            for child in self.partial.iterdir():
                if child.name != _BUILD_LOCK:
                    shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
            write_json(self.partial / BUILD_SETTINGS, self.settings)
        self._journal = open(self.partial / _BUILD_JOURNAL, "a", encoding="utf-8")

    def _read_journal(self) -> dict[int, ImageRecord]:
        path = self.partial / _BUILD_JOURNAL
        done: dict[int, ImageRecord] = {}
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            return done
        for line in lines:
            try:
                entry = json.loads(line)
                index = entry["index"]
                record = _parse_record(entry["record"], index, path, FORMAT_VERSION)
            except (ValueError, KeyError, TypeError, RecursionError):  # a line cut short by a killed build
                continue
            if isinstance(index, int) and not isinstance(index, bool):
                done[index] = record
        return done

    def log(self, index: int, record: ImageRecord) -> None:
        """Note that image ``index`` and its file are written (``record`` as the writer holds it)."""
        self._journal.write(json.dumps({"index": index, "record": _record_json(record)}) + "\n")
        self._journal.flush()

    def commit(self, dataset: OmniDataset) -> OmniDataset:
        """Rename the complete ``partial`` (loaded as ``dataset``) onto ``target``; ``dataset`` there."""
        self._journal.close()
        self._journal = None
        replaced = self.target.parent / f".{self.target.name}.replaced"
        if replaced.exists():
            shutil.rmtree(replaced)
        if self.target.is_dir() and not any(self.target.iterdir()):
            self.target.rmdir()
        elif self.target.exists():  # overwrite: the old dataset goes only once the new one is complete
            os.rename(self.target, replaced)
        os.rename(self.partial, self.target)
        for leftover in (_BUILD_JOURNAL, _BUILD_LOCK):
            (self.target / leftover).unlink(missing_ok=True)
        shutil.rmtree(replaced, ignore_errors=True)
        return OmniDataset(self.target, dict(zip(dataset.camera_names, dataset.cameras)), dataset.records, dataset.name, dataset.meta)


# ---------------------------------------------------------------------- built-in datasets
@dataclass(frozen=True)
class DatasetSpec:
    """How a built-in synthetic dataset is generated (arguments of :func:`build_synthetic`).

    ``camera`` is ``"catadioptric"`` (:func:`sample_camera`; with no ``camera_params`` and
    no pool the renderer's default robot camera) or ``"fisheye"`` (:func:`sample_fisheye_camera`
    on the ceiling, with :func:`omnidrl.data.render.ceiling_fields`); ``camera_params``
    are that function's keyword arguments as ``(name, value)`` pairs, drawn with the
    dataset's seed; ``camera_pool`` K > 0 draws K cameras from them and takes each image
    with one (0: one camera). ``randomise`` starts from :meth:`RenderConfig.randomised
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
    camera_pool: int = 0


# the ceiling built-ins' pool of cameras and their scenes
_CEILING_CAMERAS = (("lens", ("equidistant", "equisolid", "stereographic")), ("fov", (180.0, 200.0)), ("height", (2.2, 3.5)),
                    ("radius", (0.95, 1.0)), ("shift", (-0.01, 0.01)))
_CEILING_SCENES = (("person_rho", (0.5, 4.5)), ("sitting_fraction", 0.35), ("bending_fraction", 0.1),
                   ("room_styles", ("meeting", "meeting", "canteen", "office", "lab")))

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
        camera_params=_CEILING_CAMERAS,
        camera_pool=8,
        randomise=True,
        render=_CEILING_SCENES,
        description=(
            "Fisheyes on the ceiling looking straight down: a pool of 8 cameras drawn with the seed from lens laws "
            "(equidistant, equisolid, stereographic), fields of view 180-200 degrees, circle radius 0.95-1 of half "
            "the side with its centre jittered by up to 1 % of the side, heights 2.2-3.5 m, each image taken with "
            "one of them; 512x512 images of randomised scenes with 1 to 8 people 0.5-4.5 m from the axis, standing, "
            "walking, sitting on chairs at tables (35 %) and bending (10 %), mostly in meeting rooms and canteens; "
            "1500 images, 80/20 train/test split."
        ),
    ),
}
BUILTIN_DATASETS["synth-ceiling-everyday"] = dataclasses.replace(
    BUILTIN_DATASETS["synth-ceiling"],
    seed=2022,
    render=_CEILING_SCENES + (("clothing_palette", "everyday"), ("texture_fraction", 0.2)),
    description=(
        "synth-ceiling's cameras and scenes with an everyday look: clothes mostly grey, black, white and of muted "
        "colours, mostly plain cloth (clothing_palette='everyday'), and a fifth of the surfaces repainted, not half; "
        "another seed; 1500 images, 80/20 train/test split."
    ),
)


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
    for field in ("camera", "camera_params", "randomise", "render", "camera_pool"):
        if settings[field] == _SPEC_DEFAULTS[field]:
            del settings[field]
    return json.loads(json.dumps(settings))


_SPEC_DEFAULTS = {f.name: f.default for f in dataclasses.fields(DatasetSpec)}


def _builtin_kwargs(spec: DatasetSpec) -> dict:
    """The arguments of :func:`build_synthetic` for ``spec`` (all but the folder, name, meta and progress)."""
    if spec.camera not in ("catadioptric", "fisheye"):
        raise ValueError(f"DatasetSpec.camera must be 'catadioptric' or 'fisheye', got {spec.camera!r}")
    robot = spec.camera == "catadioptric" and not spec.camera_params and not spec.camera_pool
    return dict(
        num_images=spec.num_images, seed=spec.seed, image_size=spec.image_size, num_people=spec.num_people,
        camera=None if robot else spec.camera, camera_params=None if robot else dict(spec.camera_params),
        camera_pool=spec.camera_pool, test_fraction=spec.test_fraction, val_fraction=spec.val_fraction,
        randomise=spec.randomise, **dict(spec.render),
    )


def get_dataset(name_or_path: str | os.PathLike, cache_dir: str | os.PathLike | None = None, progress: bool = True) -> OmniDataset:
    """A built-in dataset by name (generated on first use) or a dataset folder by path.

    Built-ins (:data:`BUILTIN_DATASETS`) live in ``cache_dir/<name>`` (default
    :func:`default_cache_dir`), built by :func:`build_synthetic` in the hidden
    ``.<name>.partial`` beside it and renamed into place when complete (the module
    docstring's "Builds"): a build killed part way is resumed by the next call, and
    concurrent calls wait for the one build. Folders that builds of earlier versions left
    (``.<name>.partial-*``) are removed. Built-in names take precedence over folders of the
    same name (write ``./synth-921`` for a local folder).
    """
    key = str(name_or_path)
    if "+" in key and not Path(key).expanduser().is_dir():
        return DatasetUnion([get_dataset(part, cache_dir, progress) for part in key.split("+")], key)
    if key in BUILTIN_DATASETS:
        spec = BUILTIN_DATASETS[key]
        base = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        target = base / key
        if (target / ANNOTATIONS).is_file():
            dataset = load_dataset(target)
        else:
            try:
                dataset = build_synthetic(target, name=key, meta={"builtin": _spec_json(spec)}, progress=progress,
                                          **_builtin_kwargs(spec))
            except FileExistsError as exc:
                raise DatasetError(f"cannot build {key!r}: {exc}") from None
        if dataset.meta.get("builtin") != _spec_json(spec):
            raise DatasetError(f"{target}: was generated with other settings than {key!r} has now; delete it to regenerate")
        for stale in base.glob(f".{key}.partial-*"):
            shutil.rmtree(stale, ignore_errors=True)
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


def _camera_rng(seed) -> np.random.Generator:
    """The calibration draws' generator: ``default_rng([seed, 1])``, or ``default_rng([*seed, 1])`` for a tuple."""
    entropy = [int(seed)] if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]
    return np.random.default_rng([*entropy, 1])


def sample_camera(
    image_size: int = 640,
    seed: int | tuple[int, ...] = 0,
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
    with ``numpy.random.default_rng([seed, 1])`` (``seed`` may be a tuple of integers,
    ``default_rng([*seed, 1])``: :func:`build_synthetic` draws camera k of a pool with
    ``(seed, k)``); ``focal=None`` keeps the renderer's default focal length, ``height`` is
    the viewpoint's height in metres.
    """
    from .render import synthetic_camera

    rng = _camera_rng(seed)
    values = {n: _value_or_range(v, rng, n) for n, v in (("xi", xi), ("height", height), ("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2))}
    f = None if focal is None else _value_or_range(focal, rng, "focal")
    return synthetic_camera(
        image_size=image_size, xi=values["xi"], focal=f, height=values["height"],
        distortion=(values["k1"], values["k2"], values["p1"], values["p2"]),
    )


def sample_fisheye_camera(
    image_size: int = 640,
    seed: int | tuple[int, ...] = 0,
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
    ranges are drawn uniformly with ``numpy.random.default_rng([seed, 1])`` (``seed`` may be
    a tuple of integers, as for :func:`sample_camera`).

    Returns the camera and the drawn parameters (``lens``, ``fov_deg``, ``radius``,
    ``center``, ``height``): :func:`omnidrl.data.render.ceiling_fields` takes the height
    and field of view.
    """
    from ..lenses import LENS_LAWS, image_circle_camera

    rng = _camera_rng(seed)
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


_CAMERA_KINDS = ("catadioptric", "fisheye")


def _draw_cameras(kind: str, params: dict, pool: int, image_size: int, seed: int) -> tuple[dict, dict, dict]:
    """Cameras of ``kind`` drawn from ``params`` (numbers or ranges): one with ``seed`` (``pool`` 0), or ``pool``
    of them, camera k with ``(seed, k)`` and named ``cam<k>``. Returns dicts by name: the cameras, the
    RenderConfig fields each needs (a fisheye's :func:`~omnidrl.data.render.ceiling_fields`) and the drawn values."""
    from .render import ceiling_fields

    if kind not in _CAMERA_KINDS:
        raise ValueError(f"camera must be a camera, a dict of them, None or one of {_CAMERA_KINDS}, got {kind!r}")
    cameras, fields, drawn = {}, {}, {}
    for k, draw in enumerate([seed] if pool == 0 else [(seed, k) for k in range(pool)]):
        if kind == "fisheye":
            camera, values = sample_fisheye_camera(image_size, draw, **params)
            extra = ceiling_fields(values["height"], values["fov_deg"])
        else:
            camera = sample_camera(image_size, draw, **params)
            values = {"xi": camera.xi.item(), "focal": camera.K[0, 0].item(), "height": camera.center[2].item(),
                      "distortion": camera.D.tolist()}
            extra = {}
        name = _camera_file_name(camera) if pool == 0 else f"cam{k:02d}"
        cameras[name], fields[name], drawn[name] = camera, extra, values
    return cameras, fields, drawn


def _camera_json(camera) -> dict:
    """A camera's parameters as JSON (what a build's settings record)."""
    if isinstance(camera, OCamCamera):
        return {"model": "ocamcalib", **{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in camera.to_ocamcalib().items()}}
    return {"model": "unified", **{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in camera.to_opencv().items()}}


def _camera_choice(image_seed: int, count: int) -> int:
    """The pool camera an image is taken with: drawn with ``default_rng([image seed, 2])``."""
    return int(np.random.default_rng([image_seed, 2]).integers(count))


def _decodes(path: Path, camera) -> bool:
    """Whether ``path`` holds a complete image of ``camera``'s size."""
    try:
        image = decode_image(path.read_bytes(), str(path))
    except (OSError, ValueError):
        return False
    return tuple(image.shape[1:]) == (camera.height, camera.width)


def _split_assignment(num_images: int, seed: int, test_fraction: float, val_fraction: float) -> list[str]:
    """Shuffle indices with ``default_rng(seed)``: the first ``round(test·N)`` are test, then val, the rest train."""
    order = np.random.default_rng(seed).permutation(num_images)
    n_test = round(test_fraction * num_images)
    n_val = round(val_fraction * num_images)
    splits = ["train"] * num_images
    for k, i in enumerate(order[: n_test + n_val]):
        splits[i] = "test" if k < n_test else "val"
    return splits


def _as_json(value):
    """``value`` as JSON gives it back (tuples as lists; values JSON cannot hold as their ``str``)."""
    return json.loads(json.dumps(value, default=str))


def build_synthetic(
    out_dir: str | os.PathLike,
    num_images: int,
    seed: int,
    image_size: int = 640,
    num_people: tuple[int, int] = (1, 1),
    camera=None,
    test_fraction: float = 0.3,
    val_fraction: float = 0.0,
    *,
    camera_params: Mapping | None = None,
    camera_pool: int = 0,
    image_format: str = "png",
    name: str | None = None,
    meta: dict | None = None,
    overwrite: bool = False,
    progress: bool = True,
    randomise: bool = False,
    **render_config_overrides,
) -> OmniDataset:
    """Render a synthetic dataset with :class:`omnidrl.data.render.SceneRenderer` into ``out_dir``.

    The build is atomic and resumable (the module docstring's "Builds"): a folder holding
    another dataset is refused unless ``overwrite``, one holding this build is returned as
    it is, and an interrupted build of the same settings is resumed.

    Image ``i`` is rendered with seed ``SeedSequence(seed).generate_state(num_images)[i]``
    (so a smaller dataset with the same seed holds the first images of a larger one);
    splits are drawn as in :func:`_split_assignment` (default 70/30 train/test). People
    carry the tag ``"pose:<pose>"`` and images ``"room:<style>"``.

    ``camera`` is one of:

    * None: ``synthetic_camera(image_size)``, the renderer's robot camera;
    * a camera (``image_size`` square; an :class:`~omnidrl.ocam.OCamCamera` too, whose
      renderer settings :func:`omnidrl.data.render.ceiling_fields` gives), or a dict
      name → camera (several: each image is taken with one, see below);
    * ``"catadioptric"`` or ``"fisheye"``: drawn with the seed from ``camera_params``, the
      keyword arguments (numbers or ranges) of :func:`sample_camera` or
      :func:`sample_fisheye_camera`; a fisheye gets its ``ceiling_fields``. ``camera_pool``
      K > 0 draws K of them (camera k with seed ``(seed, k)``, named ``cam00``, ``cam01``,
      ...); the drawn values go to ``meta["camera"]`` (one) or ``meta["cameras"]``.

    With several cameras each image is taken with the one drawn by
    ``default_rng([image seed, 2])`` (a version-2 dataset; one renderer per camera, built
    once). ``randomise`` starts from :meth:`RenderConfig.randomised
    <omnidrl.data.render.RenderConfig.randomised>` instead of the defaults; further keyword
    arguments override :class:`~omnidrl.data.render.RenderConfig` fields (over a fisheye's
    ceiling fields).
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
    if isinstance(camera_pool, bool) or not isinstance(camera_pool, (int, np.integer)) or camera_pool < 0:
        raise ValueError(f"camera_pool must be a non-negative integer, got {camera_pool!r}")
    known = {f.name for f in dataclasses.fields(RenderConfig)}
    unknown = set(render_config_overrides) - known
    if unknown:
        raise ValueError(f"unknown RenderConfig fields {sorted(unknown)} (known: {sorted(known)})")
    camera_meta: dict = {}
    if isinstance(camera, str):
        cameras, camera_fields, drawn = _draw_cameras(camera, dict(camera_params or {}), int(camera_pool), image_size, int(seed))
        camera_meta = {"camera": next(iter(drawn.values()))} if camera_pool == 0 else {"cameras": drawn}
    else:
        if camera_params is not None or camera_pool:
            raise ValueError(f"camera_params and camera_pool go with a camera kind {_CAMERA_KINDS}, not with camera={type(camera).__name__}")
        cameras = _named_cameras(synthetic_camera(image_size=image_size) if camera is None else camera, "camera")
        camera_fields = {n: {} for n in cameras}
    for camera_name, cam in cameras.items():
        if tuple(cam.image_size) != (image_size, image_size):
            raise ValueError(f"camera {camera_name!r}: image_size {tuple(cam.image_size)} does not match image_size {image_size}")
    make_config = RenderConfig.randomised if randomise else RenderConfig
    configs = {n: make_config(image_size=image_size, num_people=tuple(num_people), **{**camera_fields[n], **render_config_overrides})
               for n in cameras}
    config_json = {n: _as_json(dataclasses.asdict(c)) for n, c in configs.items()}
    target = Path(out_dir)
    try:
        user_meta = json.loads(json.dumps(meta or {}, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{target / ANNOTATIONS}: meta is not JSON serialisable ({exc})") from None
    seeds = [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(int(num_images))]
    splits = _split_assignment(int(num_images), int(seed), test_fraction, val_fraction)
    names = list(cameras)
    taken_with = [names[_camera_choice(s, len(names))] if len(names) > 1 else names[0] for s in seeds]
    generator = {"seed": int(seed), "num_images": int(num_images), "test_fraction": test_fraction, "val_fraction": val_fraction}
    if len(names) == 1:
        generator["render_config"] = config_json[names[0]]
    else:
        generator["render_configs"] = config_json
    generator["image_seeds"] = seeds
    full_meta = {**user_meta, **_as_json(camera_meta), "generator": generator}
    settings = _as_json({
        "builder": "omnidrl.data.dataset.build_synthetic", "num_images": int(num_images), "seed": int(seed),
        "test_fraction": test_fraction, "val_fraction": val_fraction, "image_format": image_format, "name": name,
        "cameras": {n: _camera_json(c) for n, c in cameras.items()}, "render_configs": config_json, "meta": full_meta,
    })
    with _PartialBuild(target, settings, overwrite, progress) as build:
        if build.finished is not None:
            return build.finished
        writer = _DatasetWriter(build.partial, cameras, overwrite=True)
        renderers: dict[str, SceneRenderer] = {}
        for i in tqdm(range(num_images), desc=f"rendering {name or target.name}", disable=not progress, unit="img"):
            cam_name = taken_with[i]
            record_camera = cam_name if len(names) > 1 else None
            file = f"{i:06d}.{image_format}"
            earlier = build.done.get(i)
            if earlier is not None and (earlier.file, earlier.split, earlier.camera) == (file, splits[i], record_camera) \
                    and _decodes(build.partial / IMAGES / file, cameras[cam_name]):
                writer.adopt(earlier)
                continue
            if cam_name not in renderers:
                renderers[cam_name] = SceneRenderer(cameras[cam_name], configs[cam_name])
            scene = renderers[cam_name].render(seeds[i])
            people = [
                PersonRecord(tuple(float(x) for x in p.box), float(p.visible), tuple(float(x) for x in p.foot), (f"pose:{p.pose}",))
                for p in scene.people
            ]
            writer.add(ImageRecord(file, splits[i], people, (f"room:{scene.room_style}",), record_camera), scene.image)
            build.log(i, writer.records[-1])
        return build.commit(writer.finish(name or target.name, full_meta))
