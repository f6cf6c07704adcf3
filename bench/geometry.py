"""Throughput of the camera model and the box geometry on this machine.

Measures points projected and pixels unprojected per second, IoU pairs per second
(:func:`~omnidrl.geometry.box_iou` and the patch-sampling :func:`~omnidrl.geometry.box_iou_cells`),
crop bounds per second and full-resolution masks per second, in float32 and float64, for a
640 × 640 camera with skew and distortion looking down from 2.5 m. Prints one table.

    python bench/geometry.py            # full sizes
    python bench/geometry.py --quick    # small sizes, a few seconds
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import dataclass
from typing import Callable

import torch
from tqdm import tqdm

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.geometry import box_image_bounds, box_iou, box_iou_cells, box_mask

IMAGE = 640
HEIGHT = 2.5


@dataclass
class Case:
    name: str
    dtype: torch.dtype
    items: int  # what one call processes (points, pairs, boxes, masks)
    unit: str
    fn: Callable[[], object]


def make_camera(device: torch.device) -> UnifiedCamera:
    f = 0.3 * IMAGE
    K = [[f, 0.5, IMAGE / 2 + 1.3], [0.0, 0.98 * f, IMAGE / 2 - 1.1], [0.0, 0.0, 1.0]]
    return UnifiedCamera.from_opencv(K, [-0.05, 0.01, 0.001, -0.0008], 0.95, (IMAGE, IMAGE), look_down_pose(HEIGHT), device=device)


def random_boxes(n: int, generator: torch.Generator, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(n, 5) pedestrian-like boxes (ρ in [1, 5] m, any β, w in [0.3, 1] m, h in [1.2, 2] m)."""
    lo = torch.tensor([1.0, -math.pi, 0.0, 0.3, 1.2], dtype=torch.float64)
    hi = torch.tensor([5.0, math.pi, 0.3, 1.0, 2.0], dtype=torch.float64)
    return (lo + (hi - lo) * torch.rand(n, 5, generator=generator, dtype=torch.float64)).to(device=device, dtype=dtype)


def partner_boxes(boxes: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Boxes near ``boxes`` (as an agent's moved box is near the ground truth), so most pairs overlap."""
    scale = torch.tensor([0.3, 0.08, 0.05, 0.1, 0.2], dtype=torch.float64)
    noise = (torch.randn(boxes.shape, generator=generator, dtype=torch.float64) * scale).to(boxes)
    out = boxes + noise
    out[:, [0, 3, 4]] = out[:, [0, 3, 4]].abs() + 0.05
    return out


def time_call(fn: Callable[[], object], device: torch.device, min_time: float, min_repeats: int = 3) -> float:
    """Median seconds per call, after one warm-up call, over at least ``min_time`` seconds."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    fn()
    sync()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def build_cases(camera: UnifiedCamera, quick: bool) -> list[Case]:
    device = camera.device
    n_points = 2**16 if quick else 2**20
    n_pairs = 512 if quick else 4096
    n_cell_pairs = 64 if quick else 512
    n_masks = 4 if quick else 16
    cases: list[Case] = []
    for dtype in (torch.float32, torch.float64):
        g = torch.Generator().manual_seed(0)
        cam = camera.to(dtype=dtype)
        points = torch.randn(n_points, 3, generator=g, dtype=torch.float64)
        points[:, 2] = points[:, 2].abs() + 0.1  # in front, where the distortion is invertible
        points = points.to(device=device, dtype=dtype)
        pixels = cam.project(points)
        boxes = random_boxes(n_pairs, g, dtype, device)
        partners = partner_boxes(boxes, g)
        cases += [
            Case("project", dtype, n_points, "points", lambda c=cam, p=points: c.project(p)),
            Case("unproject (8 Newton steps)", dtype, n_points, "pixels", lambda c=cam, p=pixels: c.unproject(p)),
            Case("box_iou", dtype, n_pairs, "pairs", lambda c=cam, a=boxes, b=partners: box_iou(c, a, b)),
            Case(
                "box_iou_cells (48x48)",
                dtype,
                n_cell_pairs,
                "pairs",
                lambda c=cam, a=boxes[:n_cell_pairs], b=partners[:n_cell_pairs]: box_iou_cells(c, a, b),
            ),
            Case("box_image_bounds", dtype, n_pairs, "boxes", lambda c=cam, a=boxes: box_image_bounds(c, a)),
            # the camera's per-pixel rays are built once (first call, the warm-up) and cached
            Case(f"box_mask {IMAGE}x{IMAGE}", dtype, n_masks, "masks", lambda c=cam, a=boxes[:n_masks]: box_mask(c, a)),
        ]
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and short timings")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    args = parser.parse_args()
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    camera = make_camera(device)
    min_time = 0.1 if args.quick else 0.5

    t0 = time.perf_counter()
    camera.pixel_rays()
    ray_build = time.perf_counter() - t0

    rows = []
    for case in tqdm(build_cases(camera, args.quick), desc="benchmark", unit="case"):
        seconds = time_call(case.fn, device, min_time)
        rows.append((case.name, str(case.dtype).removeprefix("torch."), case.items, seconds * 1e3, case.items / seconds, case.unit))

    print(f"\ndevice {device}, torch threads {torch.get_num_threads()}, camera {IMAGE}x{IMAGE}, "
          f"pixel_rays built in {ray_build * 1e3:.0f} ms (float64, cached)")
    header = f"{'operation':<28} {'dtype':<8} {'batch':>8} {'ms/call':>10} {'throughput':>16}"
    print(header)
    print("-" * len(header))
    for name, dtype, items, ms, rate, unit in rows:
        print(f"{name:<28} {dtype:<8} {items:>8} {ms:>10.2f} {rate:>10.3g} {unit}/s")


if __name__ == "__main__":
    main()
