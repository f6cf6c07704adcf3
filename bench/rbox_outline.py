"""How well a world box's image outline matches an annotator's rotated rectangle, on renders.

Overhead fisheye datasets (CEPDOF, HABBOF, WEPDTOF) annotate each person with the rotated
rectangle around the pixels they cover. A world box (ρ, β, z, w, h) is a vertical rectangle
facing the axis; seen from a ceiling it projects to a radial strip, while a person's body,
seen from above, also has depth. This benchmark renders ceiling scenes with their person-id
buffers, draws each visible person's annotator-style rectangle (OpenCV's minimum-area
rectangle around their pixels) and scores, against it, the outline of the person's
ground-truth world box and the image regions of the same box given depths d (the convex
hull of a w × d × h block centred on the box's plane: :func:`box_region`),
and the rotated rectangle enclosing the box's outline (a detection's ``rbox``),
as the rotated-box protocol does (:func:`omnidrl.rbox.region_iou`).

    python bench/rbox_outline.py --data synth-ceiling-everyday --scenes 60
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from omnidrl.data.dataset import BUILTIN_DATASETS, _builtin_kwargs, _draw_cameras  # noqa: E402
from omnidrl.data.render import RenderConfig, SceneRenderer  # noqa: E402
from omnidrl.geometry import _box_frame, box_corners, box_outline, check_boxes  # noqa: E402
from omnidrl.rbox import enclosing_rbox, rbox_corners, region_iou  # noqa: E402


def box_region(camera, box: torch.Tensor, depth: float, samples_per_edge: int = 8) -> torch.Tensor:
    """The image region ``(K, 2)`` (a convex polygon, pixels) of a block of depth ``depth`` (metres) around one
    world box ``(5,)``: the box's rectangle swept from ``depth / 2`` nearer the axis to ``depth / 2`` beyond it,
    as a body has depth where the box has none; the convex hull of its twelve edges' projections
    (``samples_per_edge`` points each). ``depth`` 0 gives the hull of :func:`box_outline`'s region."""
    check_boxes(box)
    if box.ndim != 1:
        raise ValueError(f"box_region takes one box (5,), got {tuple(box.shape)}")
    if not (math.isfinite(depth) and depth >= 0):
        raise ValueError(f"depth must be a finite number >= 0, got {depth!r}")
    corners = box_corners(box)  # (4, 3): x1, x2 bottom, x3, x4 top
    _, normal, _ = _box_frame(box)
    half = normal * (depth / 2)
    block = torch.cat((corners - half, corners + half))  # (8, 3): near face, far face
    pairs = [(0, 1), (0, 2), (1, 3), (2, 3)]
    edges = [(a, b) for i, j in pairs for a, b in ((i, j), (i + 4, j + 4))] + [(i, i + 4) for i in range(4)]
    s = torch.linspace(0, 1, samples_per_edge, dtype=box.dtype, device=box.device)[:, None]
    points = torch.cat([block[i] * (1 - s) + block[j] * s for i, j in edges])
    pixels = camera.project_world(points).detach().cpu()
    order = cv2.convexHull(pixels.numpy().astype(np.float32).reshape(-1, 1, 2), returnPoints=False).reshape(-1)
    return pixels[torch.from_numpy(order.astype(np.int64))].to(box.dtype)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="synth-ceiling-everyday", help="a built-in ceiling dataset whose cameras and scenes are drawn")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--seed", type=int, default=900_000, help="first scene seed (the datasets' own seeds are others)")
    p.add_argument("--depths", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0],
                   help="block depths, as fractions of the box's width w (0: the box's own outline)")
    p.add_argument("--min-visible", type=float, default=0.5)
    p.add_argument("--min-pixels", type=int, default=40)
    p.add_argument("--out", default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.data not in BUILTIN_DATASETS or BUILTIN_DATASETS[args.data].camera != "fisheye":
        p.error(f"--data must be a built-in ceiling dataset, got {args.data!r}")
    kw = _builtin_kwargs(BUILTIN_DATASETS[args.data])
    cameras, fields, _ = _draw_cameras(kw.pop("camera"), kw.pop("camera_params"), kw.pop("camera_pool"), kw["image_size"], kw["seed"])
    make = RenderConfig.randomised if kw["randomise"] else RenderConfig
    known = {f.name for f in dataclasses.fields(RenderConfig)}
    overrides = {k: v for k, v in kw.items() if k in known and k not in ("image_size", "num_people")}
    names = list(cameras)
    ious = {**{d: [] for d in args.depths}, "rbox": []}
    poses = []
    for i in range(args.scenes):
        name = names[i % len(names)]
        cam = cameras[name]
        config = make(image_size=kw["image_size"], num_people=tuple(kw["num_people"]), **{**fields[name], **overrides})
        scene = SceneRenderer(cam, config).render(args.seed + i, return_ids=True)
        cam64 = cam.to("cpu", torch.float64)
        for k, person in enumerate(scene.people):
            ys, xs = (scene.person_ids == k).nonzero(as_tuple=True)
            if person.visible < args.min_visible or xs.numel() < args.min_pixels:
                continue
            (cx, cy), (w, h), angle = cv2.minAreaRect(torch.stack((xs, ys), -1).numpy().astype(np.float32))
            rect = rbox_corners([cx, cy, w, h, angle])
            box = torch.tensor(person.box, dtype=torch.float64)
            for d in args.depths:
                outline = box_outline(cam64, box) if d == 0 else box_region(cam64, box, d * float(box[3]))
                ious[d].append(region_iou(outline.numpy(), rect))
            ious["rbox"].append(region_iou(rbox_corners(enclosing_rbox(box_outline(cam64, box).numpy())), rect))
            poses.append(person.pose)
    poses = np.array(poses)
    table = {}
    print(f"{len(poses)} people in {args.scenes} scenes of {args.data}'s cameras and scenes; IoU with their rectangle:")
    for d, v in ious.items():
        v = np.array(v)
        row = {"mean": float(v.mean()), "share_ge_0.5": float((v >= 0.5).mean())}
        row.update({f"mean_{pose}": float(v[poses == pose].mean()) for pose in sorted(set(poses))})
        label = "the outline's enclosing rotated rectangle" if d == "rbox" else f"depth {d:g} w"
        table["rbox" if d == "rbox" else f"{d:g}"] = row
        print(f"  {label}: mean {row['mean']:.3f}, IoU >= 0.5 for {row['share_ge_0.5']:.1%}; by pose "
              + ", ".join(f"{pose} {row['mean_' + pose]:.3f} ({(poses == pose).sum()})" for pose in sorted(set(poses))))
    if args.out:
        Path(args.out).write_text(json.dumps({"data": args.data, "scenes": args.scenes, "people": len(poses), "by_depth": table}, indent=2))
    return table


if __name__ == "__main__":
    main()
