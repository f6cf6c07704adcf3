"""Generalisation: agents tested on renderer configurations, calibrations and cameras they were not trained on.

    python bench/generalisation.py --agent quick=logs/multitask_ddqn-quick-s0/checkpoint.pt \\
        --agent general=logs/multitask_ddqn-general-s0/checkpoint.pt --images 100 \\
        [--real ../shared/real-dev/cepdof-lunch3]

Test sets (rendered once into ``--data-dir``, default ``logs/data``; the built-ins come from the cache):

==============  ===========================================================================
``classic``     synth-921's test split: the robot's catadioptric camera, the renderer's default scenes
``dr``          synth-dr's test split: every randomisation on (people, rooms, lights, sensor)
``people``      default rooms and light, randomised people only (bodies, clothing, poses, groups, bags)
``rooms``       default people, randomised rooms only (textures, clutter, distractors, lights, sensor)
``xi06``        default scenes through another calibration: a mirror of xi 0.6, 1.6 m up
``ceiling``     synth-ceiling's test split: fisheye cameras on the ceiling, seated and standing people
==============  ===========================================================================

Every agent runs the paper's test protocol on every set (``recipes/evaluate.py``; images with at
least one person, the first ``--images`` of each): correct %, IoU and steps. On the multi-person
sets (``dr``, ``ceiling``) it also detects every person (``recipes/detect.py``): AP50. With
``--real``, ``bench/real_dev.py`` scores each agent on real rotated-box-annotated fisheye frames.
Writes ``generalisation.md`` and ``generalisation.json`` to ``--out`` (default ``logs/generalisation``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "recipes"))
sys.path.insert(0, str(REPO / "bench"))

SETS = ("classic", "dr", "people", "rooms", "xi06", "ceiling")
BUILTIN = {"classic": "synth-921", "dr": "synth-dr", "ceiling": "synth-ceiling"}
MULTI = ("dr", "ceiling")
RENDERED = {  # name: (num_people, camera arguments of sample_camera, RenderConfig overrides on the defaults)
    "people": ((1, 2), {}, dict(sitting_fraction=0.2, bending_fraction=0.1, gesture_fraction=0.3, group_fraction=0.35,
                               body_variety=1.0, clothing_variety=True, carry_fraction=0.25, person_height=(1.45, 2.0))),
    "rooms": ((1, 2), {}, dict(room_styles=("lab", "office", "corridor", "meeting", "canteen"), texture_fraction=0.5,
                              clutter=(4, 14), distractors=(1, 4), light_variety=True, exposure=(0.55, 1.7),
                              noise=(0.0, 0.04), blur=(0.0, 1.3), jpeg_quality=(30, 100), white_balance=0.2,
                              vignetting=0.5, gamma=(0.8, 1.25), contrast=(0.75, 1.25))),
    "xi06": ((1, 1), {"xi": 0.6, "height": 1.6}, {}),
}


def test_set(name: str, data_dir: Path, images: int) -> str:
    """The dataset (a built-in name or a folder) of test set ``name``, rendered if missing."""
    if name in BUILTIN:
        return BUILTIN[name]
    from omnidrl.data.dataset import build_synthetic, get_dataset, sample_camera

    folder = data_dir / f"test-{name}"
    if not (folder / "annotations.json").is_file():
        people, camera_args, overrides = RENDERED[name]
        build_synthetic(folder, images, seed=7000 + SETS.index(name), num_people=people,
                        camera=sample_camera(640, 7000, **camera_args) if camera_args else None, test_fraction=0.99,
                        name=f"test-{name}", progress=True, **overrides)
    get_dataset(str(folder), progress=False)
    return str(folder)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", action="append", required=True, metavar="NAME=CHECKPOINT")
    p.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    p.add_argument("--images", type=int, default=100, help="test images per set")
    p.add_argument("--real", default=None, help="a folder of real rotated-box-annotated frames (bench/real_dev.py)")
    p.add_argument("--data-dir", default=str(REPO / "logs" / "data"))
    p.add_argument("--out", default=str(REPO / "logs" / "generalisation"))
    p.add_argument("--no-detect", action="store_true", help="skip the AP50 runs on the multi-person sets")
    args = p.parse_args(argv)
    agents = dict(a.split("=", 1) for a in args.agent)

    import torch

    torch.set_num_threads(1)
    import detect
    import evaluate
    import real_dev

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = {s: test_set(s, Path(args.data_dir), max(args.images + 2, 110)) for s in args.sets}
    results: dict = {}
    for name, ckpt in agents.items():
        row = results[name] = {}
        for s in args.sets:
            folder = out / name / s
            m = evaluate.main(["--checkpoint", ckpt, "--data", data[s], "--images", str(args.images), "--min-people", "1",
                               "--no-record", "--out", str(folder)])
            row[s] = {k: m[k] for k in ("correct_pct", "avg_iou", "avg_steps")}
            if s in MULTI and not args.no_detect:
                d = detect.main(["--checkpoint", ckpt, "--data", data[s], "--images", str(args.images), "--no-record",
                                 "--no-progress", "--out", str(folder / "detect"), "--overwrite", "--rounds", "3", "--threads", "1"])
                row[s]["ap50"] = d["ap50"]
        if args.real:
            r = real_dev.main(["--checkpoint", ckpt, "--frames", args.real, "--out", str(out / name / "real"), "--draw", "3"])
            row["real"] = {"ap50": r["ap50"], "precision": r["precision"], "recall": r["recall"], "matched_iou": r["matched_iou"]}
    columns = list(args.sets) + (["real"] if args.real else [])
    lines = ["| agent | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name, row in results.items():
        cells = []
        for c in columns:
            v = row.get(c, {})
            if c == "real":
                cells.append(f"AP50 {v['ap50']:.3f} (P {v['precision']:.2f}, R {v['recall']:.2f})")
            else:
                cells.append(f"{v['correct_pct']:.1f} %" + (f", AP50 {v['ap50']:.3f}" if "ap50" in v else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (out / "generalisation.md").write_text(table + "\n")
    (out / "generalisation.json").write_text(json.dumps({"agents": agents, "images": args.images, "results": results}, indent=2))
    print(table)
    return results


if __name__ == "__main__":
    main()
