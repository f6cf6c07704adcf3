"""Rotated-box annotations of the public overhead-fisheye datasets, and scoring detections against them.

CEPDOF, HABBOF, MW-R and WEPDTOF (and RAPiD's evaluation) annotate people with COCO-like
JSON whose ``bbox`` is a rotated rectangle ``[cx, cy, w, h, angle]``: centre and size in
pixels (x right, y down, :mod:`omnidrl.camera`'s pixel convention), ``angle`` in degrees,
clockwise in the image, as OpenCV's ``RotatedRect`` takes it, so
``cv2.boxPoints(((cx, cy), (w, h), angle))`` gives the corners::

    {"images": [{"id": 7, "file_name": "Lunch3_000001.jpg", "width": 2048, "height": 2048}, ...],
     "annotations": [{"image_id": 7, "bbox": [1442.5, 1364.5, 257.0, 510.9, -22.9], "category_id": 1, ...}, ...],
     "categories": [{"id": 1, "name": "person"}]}

:func:`load_rbox_annotations` reads and validates such a file (:class:`RBoxError`, naming the
file and the entry). A detection's image outline (its world box's distorted outline,
:func:`omnidrl.geometry.box_outline`) is scored against the rectangles by the IoU of the two
regions (:func:`region_iou`, exact polygon areas), matched as COCO does (best score first,
each person at most once, IoU ≥ 0.5), with precision, recall and AP50 by COCO's 101-point
interpolation (:func:`score_against_rboxes`). :func:`enclosing_rbox` gives a detection's own
rotated box (the smallest rectangle enclosing its outline) in the same convention.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from .evaluation import average_precision, matched_ious

__all__ = ["RBoxError", "RBoxImage", "load_rbox_annotations", "rbox_corners", "enclosing_rbox", "polygon_area",
           "clip_to_convex", "region_iou", "score_against_rboxes", "fit_world_box",
           "import_rbox_dataset"]


class RBoxError(ValueError):
    """A rotated-box annotation file that cannot be read or holds an invalid entry."""


@dataclass(frozen=True)
class RBoxImage:
    """One annotated image: its file name, size and people (``(P, 5)`` float64 ``[cx, cy, w, h, angle]``)."""

    file_name: str
    width: int
    height: int
    rboxes: np.ndarray


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RBoxError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def load_rbox_annotations(path: str | os.PathLike, category_id: int | None = 1) -> list[RBoxImage]:
    """The images of a rotated-box annotation file, in file order, each with its people.

    Only annotations of ``category_id`` (1, person; None: all) are kept; ``iscrowd``
    annotations are left out. Raises :class:`FileNotFoundError` or :class:`RBoxError`
    naming the file and the entry (malformed JSON, a missing key, a non-finite or
    non-positive size, an annotation of an unknown image, a duplicate image id).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file not found: {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RBoxError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise RBoxError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) or not isinstance(data.get("annotations"), list):
        raise RBoxError(f"{path}: expected an object with 'images' and 'annotations' lists (COCO-like)")
    images: dict = {}
    order = []
    for k, img in enumerate(data["images"]):
        where = f"{path}: images[{k}]"
        if not isinstance(img, dict) or not {"id", "file_name", "width", "height"} <= set(img):
            raise RBoxError(f"{where}: needs id, file_name, width and height")
        key = img["id"]
        if not isinstance(key, (int, str)) or isinstance(key, bool):
            raise RBoxError(f"{where}: id must be an integer or a string, got {key!r}")
        if key in images:
            raise RBoxError(f"{where}: id {key!r} is used twice")
        w, h = img["width"], img["height"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
            raise RBoxError(f"{where}: width and height must be positive integers, got {w!r}, {h!r}")
        if not isinstance(img["file_name"], str) or not img["file_name"]:
            raise RBoxError(f"{where}: file_name must be a non-empty string")
        images[key] = (img["file_name"], w, h, [])
        order.append(key)
    for k, ann in enumerate(data["annotations"]):
        where = f"{path}: annotations[{k}]"
        if not isinstance(ann, dict) or "image_id" not in ann or "bbox" not in ann:
            raise RBoxError(f"{where}: needs image_id and bbox")
        if ann["image_id"] not in images:
            raise RBoxError(f"{where}: image_id {ann['image_id']!r} is not among the images")
        if category_id is not None and ann.get("category_id", category_id) != category_id or ann.get("iscrowd", 0):
            continue
        box = ann["bbox"]
        if not isinstance(box, list) or len(box) != 5:
            raise RBoxError(f"{where}: bbox must be [cx, cy, w, h, angle], got {box!r}")
        cx, cy, w, h, angle = (_number(v, f"{where}: bbox") for v in box)
        if w <= 0 or h <= 0:
            raise RBoxError(f"{where}: bbox width and height must be positive, got {w}, {h}")
        images[ann["image_id"]][3].append((cx, cy, w, h, angle))
    return [RBoxImage(images[k][0], images[k][1], images[k][2], np.asarray(images[k][3], dtype=np.float64).reshape(-1, 5))
            for k in order]


def rbox_corners(rbox: Sequence[float]) -> np.ndarray:
    """The (4, 2) corners of ``[cx, cy, w, h, angle]`` (``cv2.boxPoints``)."""
    import cv2

    cx, cy, w, h, angle = (float(v) for v in rbox)
    return cv2.boxPoints(((cx, cy), (w, h), angle)).astype(np.float64)


def enclosing_rbox(outline: np.ndarray) -> list[float]:
    """The smallest rotated rectangle enclosing an outline (L, 2), as ``[cx, cy, w, h, angle]`` (``cv2.minAreaRect``)."""
    import cv2

    (cx, cy), (w, h), angle = cv2.minAreaRect(np.asarray(outline, dtype=np.float32).reshape(-1, 1, 2))
    return [float(cx), float(cy), float(w), float(h), float(angle)]


def polygon_area(poly: np.ndarray) -> float:
    """The area of a simple polygon (L, 2) (shoelace formula)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_to_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """The part of polygon ``subject`` (L, 2; any simple polygon) inside the convex polygon ``clip`` (K, 2),
    by Sutherland–Hodgman clipping (exact; a concave subject may keep zero-width bridges, which add no area)."""
    clip = np.asarray(clip, dtype=np.float64)
    x, y = clip[:, 0], clip[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:
        clip = clip[::-1]  # counter-clockwise (in x right, y up terms): inside is to the left of every edge
    out = np.asarray(subject, dtype=np.float64)
    for a, b in zip(clip, np.roll(clip, -1, axis=0)):
        if len(out) == 0:
            break
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside
        nxt, nside = np.roll(out, -1, axis=0), np.roll(side, -1)
        kept = []
        for p, q, sp, sq in zip(out, nxt, side, nside):
            if sp >= 0:
                kept.append(p)
            if (sp >= 0) != (sq >= 0):
                kept.append(p + (q - p) * (sp / (sp - sq)))
        out = np.asarray(kept).reshape(-1, 2)
    return out


def region_iou(outline: np.ndarray, rect: np.ndarray) -> float:
    """IoU of the regions of a polygon ``outline`` (L, 2; e.g. a detection's distorted outline)
    and a convex polygon ``rect`` (K, 2; e.g. :func:`rbox_corners`), in pixels: exact polygon areas."""
    outline, rect = np.asarray(outline, dtype=np.float64), np.asarray(rect, dtype=np.float64)
    inter = polygon_area(clip_to_convex(outline, rect)) if len(outline) >= 3 else 0.0
    union = polygon_area(outline) + polygon_area(rect) - inter
    return inter / union if union > 0 else 0.0


def score_against_rboxes(detections: Sequence[tuple[Sequence[np.ndarray], Sequence[float]]],
                         annotations: Sequence[np.ndarray], iou_threshold: float = 0.5) -> dict:
    """Precision, recall, AP (COCO's 101-point interpolation) and the matches' mean IoU.

    ``detections[i]`` is (outlines (each (L, 2) pixels), scores) of image i in the
    annotations' pixels; ``annotations[i]`` its people (P, 5) ``[cx, cy, w, h, angle]``.
    """
    if len(detections) != len(annotations):
        raise ValueError(f"detections ({len(detections)}) and annotations ({len(annotations)}) must list the same images")
    all_scores, all_tp, matched, people = [], [], [], 0
    for (outlines, scores), rboxes in zip(detections, annotations):
        rboxes = np.asarray(rboxes, dtype=np.float64).reshape(-1, 5)
        people += len(rboxes)
        corners = [rbox_corners(r) for r in rboxes]
        ious = torch.tensor([[region_iou(np.asarray(o), c) for c in corners] for o in outlines], dtype=torch.float64)
        ious = ious.reshape(len(outlines), len(rboxes))
        s = torch.as_tensor(list(scores), dtype=torch.float64)
        tp, match = matched_ious(s, ious, iou_threshold)
        all_scores.append(s)
        all_tp.append(tp)
        matched += match[tp].tolist()
    scores = torch.cat(all_scores) if all_scores else torch.zeros(0, dtype=torch.float64)
    tp = torch.cat(all_tp) if all_tp else torch.zeros(0, dtype=torch.bool)
    n_det, n_tp = int(scores.numel()), int(tp.sum())
    return {"images": float(len(detections)), "people": float(people), "detections": float(n_det),
            "true_positives": float(n_tp), "precision": n_tp / n_det if n_det else math.nan,
            "recall": n_tp / people if people else math.nan, "ap50": average_precision(scores, tp, people),
            "matched_iou": float(np.mean(matched)) if matched else math.nan}


def _nelder_mead(f, x0: np.ndarray, step: np.ndarray, iterations: int, tol: float = 1e-6) -> tuple[np.ndarray, float]:
    """The minimum of ``f`` found by the Nelder–Mead simplex (the standard coefficients 1, 2, ½, ½)."""
    n = len(x0)
    simplex = [np.asarray(x0, dtype=np.float64)] + [x0 + np.eye(n)[i] * step[i] for i in range(n)]
    values = [f(x) for x in simplex]
    for _ in range(iterations):
        order = np.argsort(values)
        simplex, values = [simplex[i] for i in order], [values[i] for i in order]
        if values[-1] - values[0] < tol:
            break
        centroid = np.mean(simplex[:-1], axis=0)
        reflected = centroid + (centroid - simplex[-1])
        fr = f(reflected)
        if fr < values[0]:
            expanded = centroid + 2.0 * (centroid - simplex[-1])
            fe = f(expanded)
            simplex[-1], values[-1] = (expanded, fe) if fe < fr else (reflected, fr)
        elif fr < values[-2]:
            simplex[-1], values[-1] = reflected, fr
        else:
            contracted = centroid + 0.5 * (simplex[-1] - centroid)
            fc = f(contracted)
            if fc < values[-1]:
                simplex[-1], values[-1] = contracted, fc
            else:
                simplex = [simplex[0]] + [simplex[0] + 0.5 * (x - simplex[0]) for x in simplex[1:]]
                values = [values[0]] + [f(x) for x in simplex[1:]]
    best = int(np.argmin(values))
    return simplex[best], float(values[best])


def fit_world_box(camera, rbox: Sequence[float], *, z: float = 0.0, heights: Sequence[float] = (0.9, 1.3, 1.7),
                  iterations: int = 150) -> tuple[np.ndarray, float]:
    """The world box ``(ρ, β, z, w, h)`` whose image outline best overlaps a rotated rectangle.

    The box stands on the plane at height ``z`` (the floor) and its ρ, β, w and h are found by
    the Nelder–Mead simplex maximising :func:`region_iou` of its outline
    (:func:`omnidrl.geometry.box_outline` through ``camera``) with ``rbox`` (``[cx, cy, w, h,
    angle]`` in ``camera``'s pixels), from a start below the rectangle's centre (the floor point
    its centre's ray meets) for each of ``heights``. Returns the box (5,) and its IoU: the
    world box a person annotated only in the image is given, e.g. to score an agent's search
    of real frames with the paper's protocol (the IoU says how well such a box can match the
    annotation at all).
    """
    from .geometry import box_corners, box_outline

    values = list(rbox) if isinstance(rbox, (list, tuple, np.ndarray)) else None
    if values is None or len(values) != 5 or not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)
                                                      for v in values) or values[2] <= 0 or values[3] <= 0:
        raise ValueError(f"rbox must be [cx, cy, w, h, angle] with finite numbers and w, h > 0, got {rbox!r}")
    rect = rbox_corners(rbox)
    if not math.isfinite(z):
        raise ValueError(f"z must be finite, got {z!r}")
    dtype = camera.dtype
    centre = torch.tensor([[float(rbox[0]), float(rbox[1])]], dtype=dtype)
    ray = camera.rays_to_world(camera.unproject(centre))[0].double()
    origin = camera.camera_to_world(torch.zeros(1, 3, dtype=dtype))[0].double()
    if abs(float(ray[2])) < 1e-9 or (z - float(origin[2])) / float(ray[2]) <= 0:
        raise ValueError(f"the ray through the rectangle's centre {tuple(rbox[:2])} never meets the plane z = {z}")
    foot = origin + ray * (z - float(origin[2])) / float(ray[2])
    rho0, beta0 = max(math.hypot(float(foot[0]), float(foot[1])), 0.05), math.atan2(float(foot[1]), float(foot[0]))

    def box(x: np.ndarray) -> Tensor:
        return torch.tensor([[math.exp(x[0]), x[1], z, math.exp(x[2]), math.exp(x[3])]], dtype=dtype)

    def cost(x: np.ndarray) -> float:
        if not np.all(np.isfinite(x)) or np.any(np.abs(x[[0, 2, 3]]) > 4.0):
            return 1.0
        b = box(x)
        if not bool(camera.visible_world(box_corners(b)).all()):
            return 1.0
        return -region_iou(box_outline(camera, b)[0].double().numpy(), rect)

    best_x, best = None, math.inf
    for h in heights:
        x0 = np.array([math.log(rho0 * 0.85), beta0, math.log(0.6), math.log(float(h))])
        x, value = _nelder_mead(cost, x0, np.array([0.15, 0.05, 0.3, 0.2]), iterations)
        if value < best:
            best_x, best = x, value
    return box(best_x)[0].double().numpy(), -best


def import_rbox_dataset(out_dir: str | os.PathLike, images_dir: str | os.PathLike, annotations: str | os.PathLike, camera, *,
                        scale: float = 1.0, split: str = "test", min_iou: float = 0.0, name: str | None = None,
                        overwrite: bool = False, progress: bool = True):
    """An OmniDRL dataset (format version 1) of rotated-box annotated frames, each person given
    the world box :func:`fit_world_box` fits to their rectangle.

    ``camera`` is the frames' calibration at their full size; frames and calibration are resized
    by ``scale`` (OpenCV's area interpolation; the calibration by its ``scaled``, the rectangles
    alike). Every image goes to ``split``; a person is tagged ``rbox-iou:<IoU>`` (how well the
    world box can match the annotation) and left out if that IoU is below ``min_iou``. The
    returned dataset's ``meta`` records the sources, the scale and the fits' mean IoU; with
    :func:`omnidrl.data.dataset.load_dataset` or a recipe's ``--data FOLDER``, an agent's search of
    real frames is scored by the paper's protocol. Raises :class:`FileNotFoundError` for a missing
    frame and :class:`RBoxError` for a frame of another size than its annotation says.
    """
    import cv2
    from tqdm.auto import tqdm

    from .data.dataset import ImageRecord, PersonRecord, write_dataset
    from .io import decode_image

    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale <= 4:
        raise ValueError(f"scale must be a number in (0, 4], got {scale!r}")
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
    frames = load_rbox_annotations(annotations)
    root = Path(images_dir)
    search = camera.scaled(scale) if scale != 1 else camera
    sx, sy = search.width / camera.width, search.height / camera.height

    def read(frame) -> torch.Tensor:
        path = root / frame.file_name
        if not path.is_file():
            raise FileNotFoundError(f"{annotations}: image {frame.file_name!r} not found in {root}")
        image = decode_image(path.read_bytes(), str(path))
        if tuple(image.shape[1:]) != (frame.height, frame.width) or (frame.width, frame.height) != (camera.width, camera.height):
            raise RBoxError(f"{path}: {image.shape[2]}x{image.shape[1]} pixels, its annotation says {frame.width}x{frame.height} "
                            f"and the calibration {camera.width}x{camera.height}")
        return image

    # first every frame checked and every person fitted (nothing written yet, one frame in memory at a time) ...
    records, fits = [], []
    for frame in tqdm(frames, desc="fitting world boxes", unit="frame", disable=not progress):
        read(frame)
        people = []
        for rb in frame.rboxes:
            cx, cy, w, h, angle = (float(v) for v in rb)
            scaled_rb = [sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5, w * sx, h * sy, angle]
            box, iou = fit_world_box(search, scaled_rb)
            fits.append(iou)
            if iou >= min_iou:
                people.append(PersonRecord(box=tuple(float(v) for v in box), tags=(f"rbox-iou:{iou:.3f}",)))
        records.append(ImageRecord(file=Path(frame.file_name).stem + ".png", split=split, people=people))

    def pictures():  # ... then the frames read again, resized and written one by one
        for frame in frames:
            image = read(frame)
            if (search.width, search.height) != (camera.width, camera.height):
                small = cv2.resize(image.permute(1, 2, 0).numpy(), (search.width, search.height), interpolation=cv2.INTER_AREA)
                image = torch.from_numpy(small).permute(2, 0, 1).contiguous()
            yield image

    meta = {"rbox_import": {"images": str(root), "annotations": str(annotations), "scale": float(scale), "min_iou": float(min_iou),
                            "people": len(fits), "mean_fit_iou": float(np.mean(fits)) if fits else None}}
    return write_dataset(out_dir, search, records, pictures(), progress=progress, name=name, meta=meta, overwrite=overwrite)
