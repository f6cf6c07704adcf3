"""The photometric augmentation's cost a batch: kornia's modules called as kornia calls them, against
``PhotometricAugment.augment`` (each kornia step's own parameter draw, its transform on the images it
chose; see :mod:`omnidrl.augment`).

Both sides augment the same float crops (``--batch`` of ``--size`` px, as the main job's updates do
three times: the transitions' two observations and the classifier's start crops) from the same seed,
so their outputs are compared bit for bit as well as timed; ``LeanPhotometricAugment.augment`` (the same
distributions, other draws: only what the chosen images use) is timed beside them. They are measured
``--repeats`` times, alternately (a passing load hits all alike); the medians are printed with the ratios' ranges.

    python bench/augment.py                       # 32 crops of 84 px, one thread: about 20 s
    python bench/augment.py --batch 64 --size 64 --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from omnidrl.augment import LeanPhotometricAugment, PhotometricAugment


def per_batch_ms(fn, x: torch.Tensor, calls: int) -> float:
    for _ in range(3):
        fn(x)
    began = time.perf_counter()
    for _ in range(calls):
        fn(x)
    return (time.perf_counter() - began) / calls * 1000


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--calls", type=int, default=50, help="batches a measurement")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if min(args.batch, args.size, args.calls, args.repeats, args.threads) < 1:
        p.error("--batch, --size, --calls, --repeats and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    aug = PhotometricAugment()
    x = torch.rand(args.batch, 3, args.size, args.size, generator=torch.Generator().manual_seed(0))
    same = True
    for seed in range(20):  # the two paths give the same numbers (tests/test_replay.py checks it too)
        torch.manual_seed(seed)
        a = aug.pipeline(x)
        torch.manual_seed(seed)
        same &= torch.equal(a, aug.augment(x))
    lean = LeanPhotometricAugment()
    kornia_ms, fast_ms, lean_ms = [], [], []
    for _ in range(args.repeats):
        kornia_ms.append(per_batch_ms(aug.pipeline, x, args.calls))
        fast_ms.append(per_batch_ms(aug.augment, x, args.calls))
        lean_ms.append(per_batch_ms(lean.augment, x, args.calls))
    ratios = sorted(k / f for k, f in zip(kornia_ms, fast_ms))
    lean_ratios = sorted(f / g for f, g in zip(fast_ms, lean_ms))
    out = {"kornia_ms": statistics.median(kornia_ms), "fast_ms": statistics.median(fast_ms),
           "lean_ms": statistics.median(lean_ms), "ratio": statistics.median(ratios),
           "ratio_range": (ratios[0], ratios[-1]), "lean_ratio": statistics.median(lean_ratios),
           "lean_ratio_range": (lean_ratios[0], lean_ratios[-1]), "identical": bool(same)}
    print(f"| path ({args.batch} crops of {args.size} px, {args.threads} thread(s)) | ms a batch |\n|---|---|\n"
          f"| kornia's modules | {out['kornia_ms']:.2f} |\n| PhotometricAugment.augment | {out['fast_ms']:.2f} |\n"
          f"| LeanPhotometricAugment.augment | {out['lean_ms']:.2f} |\n\n"
          f"kornia's / PhotometricAugment's {out['ratio']:.2f} (range {ratios[0]:.2f}-{ratios[-1]:.2f} over {args.repeats} "
          f"repeats; outputs identical: {same}); PhotometricAugment's / the lean one's {out['lean_ratio']:.2f} "
          f"(range {lean_ratios[0]:.2f}-{lean_ratios[-1]:.2f})")
    return out


if __name__ == "__main__":
    main()
