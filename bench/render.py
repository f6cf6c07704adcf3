"""Speed of the synthetic scene renderer (omnidrl.data.render), in images per second.

    python bench/render.py --size 640 --n 20
    python bench/render.py --people 3 5 --save /tmp/render_sample.png
    python bench/render.py --threads 0        # torch's default thread count
    python bench/render.py --randomise --people 1 4                      # every variety option on
    python bench/render.py --camera fisheye --randomise --people 1 8 --size 512   # a fisheye on the ceiling

Each image is a fresh scene (sampling included). The first image, which also fills the
renderer's caches, is not timed. By default torch runs on one thread, as in a data
loading worker: on a shared machine, torch's multi-threaded kernels wait for each other
whenever another process holds a core, and can then run ten times slower. The machine's
load average is printed with the result.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

from omnidrl.data import RenderConfig, SceneRenderer, synthetic_camera
from omnidrl.data.render import ceiling_fields
from omnidrl.lenses import LENS_LAWS, image_circle_camera


def save_png(path: str | os.PathLike, image: torch.Tensor) -> None:
    """Write a ``(3, H, W)`` uint8 RGB image as PNG, atomically."""
    import cv2

    path = Path(path)
    ok, data = cv2.imencode(".png", image.permute(1, 2, 0).flip(-1).contiguous().cpu().numpy())
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent, prefix=".tmp-render-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.tobytes())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=640, help="image side in pixels (default 640)")
    parser.add_argument("--n", type=int, default=20, help="number of timed images (default 20)")
    parser.add_argument("--people", type=int, nargs=2, default=(1, 1), metavar=("MIN", "MAX"), help="people per scene")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1; 0: torch's choice)")
    parser.add_argument("--jpeg", type=int, default=None, metavar="QUALITY", help="add a JPEG round trip")
    parser.add_argument("--seed", type=int, default=0, help="seed of the untimed first image; the timed ones follow")
    parser.add_argument("--save", default=None, metavar="PNG", help="write the first image to this PNG file")
    parser.add_argument("--randomise", action="store_true", help="every variety option on (RenderConfig.randomised)")
    parser.add_argument("--camera", choices=("catadioptric", "fisheye"), default="catadioptric")
    parser.add_argument("--lens", choices=LENS_LAWS, default="equidistant", help="fisheye lens law")
    parser.add_argument("--fov", type=float, default=190.0, help="fisheye: degrees its image circle spans (default 190)")
    parser.add_argument("--height", type=float, default=2.8, help="fisheye: metres above the floor (default 2.8)")
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error(f"--n must be >= 1, got {args.n}")
    if args.threads < 0:
        parser.error(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)

    start = time.perf_counter()
    fields = dict(image_size=args.size, num_people=tuple(args.people))
    if args.jpeg is not None:
        fields["jpeg_quality"] = args.jpeg
    if args.camera == "fisheye":
        camera = image_circle_camera(((args.size - 1) / 2, (args.size - 1) / 2), args.size / 2 - 1, args.fov, args.lens, args.size, args.height)
        fields.update(ceiling_fields(args.height, args.fov), person_rho=(0.5, 5.0))
    else:
        camera = synthetic_camera(args.size)
    config = (RenderConfig.randomised if args.randomise else RenderConfig)(**fields)
    renderer = SceneRenderer(camera, config)
    first = renderer.render(args.seed)
    setup = time.perf_counter() - start
    if args.save:
        save_png(args.save, first.image)
        print(f"saved {args.save} ({first.room_style}, {len(first.people)} people)")

    seeds = range(args.seed + 1, args.seed + 1 + args.n)
    wall, cpu = time.perf_counter(), time.process_time()
    for seed in tqdm(seeds, desc="render", unit="img", leave=False):
        renderer.render(seed)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{args.camera}{' randomised' if args.randomise else ''}, "
        f"{args.size}x{args.size}, {torch.get_num_threads()} threads, {args.people[0]}-{args.people[1]} people: "
        f"{args.n / wall:.1f} images/s ({1000 * wall / args.n:.1f} ms wall, {1000 * cpu / args.n:.1f} ms CPU per image; "
        f"setup and first image {setup:.2f} s; load average {load:.2f})"
    )


if __name__ == "__main__":
    main()
