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

from .evaluation import average_precision, matched_ious

__all__ = ["RBoxError", "RBoxImage", "load_rbox_annotations", "rbox_corners", "enclosing_rbox", "polygon_area",
           "clip_to_convex", "region_iou", "score_against_rboxes"]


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
