"""Panoramas per second: cv2.remap one image at a time vs torch grid_sample in batches.

    python bench/unwarp.py                      # CPU, 640x640 input, 1024x256 panoramas
    python bench/unwarp.py --device cuda --seconds 3
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from omnidrl.data.render import synthetic_camera
from omnidrl.data.unwarp import Unwarper


def rate(step, count: int, seconds: float, sync=lambda: None) -> float:
    """Items per second of ``step()`` (which handles ``count`` items), timed for about ``seconds``."""
    step()
    sync()  # warm-up: first-call allocations and kernel selection
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        step()
        n += 1
    sync()
    return n * count / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image-size", type=int, default=640)
    p.add_argument("--width", type=int, default=1024)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seconds", type=float, default=2.0, help="timing duration per path")
    p.add_argument("--threads", type=int, default=None, help="torch and OpenCV CPU threads (default: library defaults)")
    args = p.parse_args()
    if args.threads is not None:
        import cv2

        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    unwarper = Unwarper(synthetic_camera(image_size=args.image_size), args.width, args.height)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (args.image_size, args.image_size, 3), dtype=np.uint8)
    batch = torch.from_numpy(rng.integers(0, 256, (args.batch, 3, args.image_size, args.image_size), dtype=np.uint8)).to(device)

    cv_rate = rate(lambda: unwarper.unwarp(image), 1, args.seconds)
    torch_rate = rate(lambda: unwarper.unwarp_batch(batch), args.batch, args.seconds, sync)
    float_batch = batch.float()
    torch_float_rate = rate(lambda: unwarper.unwarp_batch(float_batch), args.batch, args.seconds, sync)
    print(f"input {args.image_size}x{args.image_size} -> panorama {args.width}x{args.height}, "
          f"torch threads {torch.get_num_threads()}, device {device}")
    print(f"cv2.remap, single image            : {cv_rate:8.1f} panoramas/s")
    print(f"torch grid_sample, batch {args.batch:<3d}uint8: {torch_rate:8.1f} panoramas/s")
    print(f"torch grid_sample, batch {args.batch:<3d}float: {torch_float_rate:8.1f} panoramas/s")


if __name__ == "__main__":
    main()
