"""Environment steps per second: one batched OmniDetectionEnv against separate batch-1 envs.

Both sides step the same number of slots (``--num-envs``, 64) with the same random actions
on the same images (rendered synthetic 640 x 640 scenes, or hand-drawn ones when the
renderer is unavailable), crops of ``--crop-size`` (84) pixels, resets included (TorchRL's
``step_and_maybe_reset``). The batched env does one ``step`` for all slots; the loop does
one ``step`` per slot. Prints both rates (slot steps per second) and their ratio, and the
batched rate with the eight moves only (no trigger, hence no resets), which isolates what
the resets cost. With ``--repeats R`` both sides are measured R times, alternately (so a
passing load hits both alike), and the medians are reported with the range of the ratio.

Each crop backend (``--backends``: ``kornia``, the environment's default, resamples with
kornia's ``remap``; ``torch`` calls ``grid_sample`` itself) is measured in turn, and a last
table times the crop alone: N crops of rectangles by each backend and by kornia's general
``crop_and_resize`` (a perspective warp, which the environment does not use for that reason).

    python bench/env.py                 # 16 rendered images, about a minute on a CPU
    python bench/env.py --quick         # 4 images, fewer steps: a few seconds
    python bench/env.py --crop-mode rectified --repeats 3
    python bench/env.py --device cuda --threads 4
"""

from __future__ import annotations

import argparse
import math
import time

import torch
from tqdm import tqdm

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.envs import NUM_ACTIONS, OmniDetectionEnv
from omnidrl.envs.base import CROP_BACKENDS, crop_rectangles
from omnidrl.geometry import box_mask


def rendered_dataset(num_images: int, size: int) -> tuple[UnifiedCamera, torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """Images (M, 3, H, W) uint8, boxes (M, P, 5), valid (M, P) from the synthetic renderer."""
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera

    camera = synthetic_camera(size)
    scenes = SceneRenderer(camera, RenderConfig(image_size=(size, size))).render_many(range(num_images), progress=True)
    p = max(1, max(len(s.people) for s in scenes))
    boxes = torch.zeros(num_images, p, 5)
    valid = torch.zeros(num_images, p, dtype=torch.bool)
    for i, scene in enumerate(scenes):
        for j, person in enumerate(scene.people):
            boxes[i, j] = torch.tensor(person.box)
            valid[i, j] = True
    return camera, torch.stack([s.image for s in scenes]), boxes, valid, "rendered"


def drawn_dataset(num_images: int, size: int) -> tuple[UnifiedCamera, torch.Tensor, torch.Tensor, torch.Tensor, str]:
    """The same, hand-drawn: one pedestrian region painted on a noisy background per image."""
    f = 0.3 * size
    camera = UnifiedCamera.from_opencv([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], [0, 0, 0, 0], 0.9, (size, size), look_down_pose(1.3))
    g = torch.Generator().manual_seed(0)
    images = torch.randint(40, 90, (num_images, 3, size, size), generator=g, dtype=torch.uint8)
    boxes = torch.zeros(num_images, 1, 5)
    for i in range(num_images):
        u = torch.rand(2, generator=g).tolist()
        boxes[i, 0] = torch.tensor([1.2 + 3.0 * u[0], (2 * u[1] - 1) * math.pi, 0.0, 0.6, 1.7])
        images[i, 0][box_mask(camera, boxes[i, 0].double())] = 220
    return camera, images, boxes, torch.ones(num_images, 1, dtype=torch.bool), "hand-drawn"


def make_dataset(num_images: int, size: int):
    try:
        return rendered_dataset(num_images, size)
    except Exception as exc:  # noqa: BLE001 - any renderer failure: fall back, and say so
        print(f"renderer unavailable ({type(exc).__name__}: {exc}); using hand-drawn images")
        return drawn_dataset(num_images, size)


def slot_steps_per_second(envs: list[OmniDetectionEnv], actions: torch.Tensor, warmup: int, sync) -> float:
    """Slot steps per second of stepping ``envs`` (each a batch of ``actions.shape[1] // len(envs)``)
    through ``actions`` (T, N) action indices, resetting finished slots."""
    n = actions.shape[1]
    per = n // len(envs)
    tds = [env.reset() for env in envs]

    def step(t: int) -> None:
        for k, env in enumerate(envs):
            a = actions[t, k * per : (k + 1) * per].to(env.device)
            tds[k].set("action", torch.nn.functional.one_hot(a, NUM_ACTIONS))
            _, tds[k] = env.step_and_maybe_reset(tds[k])

    for t in range(warmup):
        step(t)
    sync()
    steps = actions.shape[0] - warmup
    start = time.perf_counter()
    for t in tqdm(range(warmup, actions.shape[0]), desc=f"{len(envs)} env(s) x {per} slot(s)", unit="step", leave=False):
        step(t)
    sync()
    return steps * n / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-envs", type=int, default=64, help="N, the slots stepped on each side")
    p.add_argument("--crop-size", type=int, default=84)
    p.add_argument("--images", type=int, default=16)
    p.add_argument("--image-size", type=int, default=640)
    p.add_argument("--steps", type=int, default=60, help="timed steps of every slot")
    p.add_argument("--crop-mode", default="enclosing", choices=("enclosing", "rectified"))
    p.add_argument("--backends", nargs="+", default=list(CROP_BACKENDS), choices=CROP_BACKENDS, help="crop backends to measure")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1, help="measure both sides this many times, alternately; report medians")
    p.add_argument("--quick", action="store_true", help="4 images and 10 steps: a check that it runs")
    args = p.parse_args()
    if args.quick:
        args.images, args.steps = min(args.images, 4), min(args.steps, 10)
    if args.num_envs < 1 or args.steps < 1 or args.images < 1 or args.repeats < 1:
        p.error("--num-envs, --steps, --images and --repeats must be >= 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    camera, images, boxes, valid, source = make_dataset(args.images, args.image_size)
    print(f"{args.images} {source} images {args.image_size}x{args.image_size}, crops {args.crop_size}x{args.crop_size} "
          f"({args.crop_mode}), N = {args.num_envs}, {args.steps} timed steps, device {device}, "
          f"torch threads {torch.get_num_threads()}" + (f", median of {args.repeats} alternate runs" if args.repeats > 1 else ""))
    print("| crop backend | one batched env (slot steps/s) | batch-1 envs in a loop | ratio | batched, moves only |")
    print("|---|---|---|---|---|")
    for backend in args.backends:
        print(measure_backend(backend, camera, images, boxes, valid, args, device, sync))
    print(crop_table(images, args, device, sync))


def measure_backend(backend: str, camera, images, boxes, valid, args, device, sync) -> str:
    """One table row: the batched env against the loop of batch-1 envs, with this crop backend."""
    options = dict(crop_size=args.crop_size, crop_mode=args.crop_mode, history_length=10, box_features=True,
                   device=device, seed=args.seed, crop_backend=backend)
    batched = OmniDetectionEnv(camera, images, boxes, valid, num_envs=args.num_envs, **options)
    singles = [OmniDetectionEnv(camera, images, boxes, valid, num_envs=1, **options) for _ in range(args.num_envs)]
    warmup = 3
    g = torch.Generator().manual_seed(args.seed)
    actions = torch.randint(0, NUM_ACTIONS, (warmup + args.steps, args.num_envs), generator=g)
    batched_rates, loop_rates, moves_rates = [], [], []
    for _ in range(args.repeats):
        batched_rates.append(slot_steps_per_second([batched], actions, warmup, sync))
        loop_rates.append(slot_steps_per_second(singles, actions, warmup, sync))
        # the same batched env with the eight moves only: no episode ends (for --steps < max_steps - 3 = 97), so
        # no resets; the difference with the first rate is what the resets cost
        moves_rates.append(slot_steps_per_second([batched], actions % (NUM_ACTIONS - 1), warmup, sync))
    median = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    ratios = [b / l for b, l in zip(batched_rates, loop_rates)]
    spread = f" ({min(ratios):.1f}x to {max(ratios):.1f}x)" if args.repeats > 1 else ""
    return (f"| {backend} | {median(batched_rates):.0f} | {median(loop_rates):.0f} | "
            f"{median(batched_rates) / median(loop_rates):.1f}x{spread} | {median(moves_rates):.0f} |")


def crop_table(images, args, device, sync, calls: int = 20) -> str:
    """Milliseconds per call cropping N rectangles from N images, by each backend and by kornia's crop_and_resize."""
    from kornia.geometry.transform import crop_and_resize

    n = args.num_envs
    src = images[torch.arange(n) % images.shape[0]].to(device, torch.float32)
    g = torch.Generator().manual_seed(args.seed)
    lo = torch.rand(n, 2, generator=g) * (args.image_size * 0.6)
    rects = torch.cat((lo, lo + 40 + torch.rand(n, 2, generator=g) * args.image_size * 0.3), 1).to(device)
    u0, v0, u1, v1 = rects.unbind(-1)
    quads = torch.stack((torch.stack((u0, v0), -1), torch.stack((u1, v0), -1), torch.stack((u1, v1), -1), torch.stack((u0, v1), -1)), 1)
    ways = {f"crop_rectangles, {b}": (lambda b=b: crop_rectangles(src, rects, args.crop_size, backend=b)) for b in CROP_BACKENDS}
    ways["kornia crop_and_resize (perspective warp)"] = lambda: crop_and_resize(src, quads, (args.crop_size, args.crop_size),
                                                                                align_corners=True)
    lines = [f"\n| crop of {n} rectangles ({args.crop_size}x{args.crop_size}) | ms per call |", "|---|---|"]
    for name, fn in ways.items():
        fn()
        sync()
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        sync()
        lines.append(f"| {name} | {1e3 * (time.perf_counter() - start) / calls:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
