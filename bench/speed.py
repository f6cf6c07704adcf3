"""Speed of every method side by side, and how the cost grows with image size and batch size.

    python bench/speed.py --checkpoint logs/paper/ours-s0/checkpoint.pt     # about 10 minutes on 1 core
    python bench/speed.py --quick                                           # a check that it runs
    python bench/speed.py --checkpoint catadioptric --detect-only --images 48  # detection speed and its overhead

0. **Detection** by the agent's search as ``recipes/detect.py --proposals agent --refiner auto --verifier none``
   runs it (the shipped agent by name, or a checkpoint):
   frames/s, network evaluations per frame, the time spent inside the networks' own forward
   passes for those evaluations (the modules' ``forward`` and ``classify``, the refiner's
   ``forward``), the time of the policy's and classifier's calls as made (with their input handling) and
   the overhead ratio (the search's time over the networks' own), with the rectified crop's
   sampling positions interpolated from a 22 × 22 projected lattice (the detector's default)
   for ``--detect-batches`` frames searched at once (1: a live camera); at the recipe's default
   batch also resampled by kornia (as in training) instead of OpenCV, and projected at every
   pixel (as in training).

On the same freshly rendered scenes (one person each, ``synthetic_camera`` of each size):

1. **Methods at 640×640**: detections per second and network evaluations per detection of
   the agent (the paper's test protocol, :func:`omnidrl.evaluation.evaluate`), of HOG on the
   distorted image and on the unwarped panorama (evaluations: HOG windows), and of the
   exhaustive search (the agent's classifier over :func:`omnidrl.baselines.exhaustive_grid`);
   and the cost of unwarping itself.
2. **Image size** (480, 640, 960, 1280): rendering, unwarping, batched environment steps
   (N = 64 slots, random actions), the agent's detections/s and HOG-on-panorama's.
3. **Batch size** (16, 64, 256 slots at 640): environment slot steps per second and the
   agent's detections per second.

Prints Markdown tables and writes them with the raw numbers to ``--out`` (``speed.md``,
``speed.json``). Without a checkpoint an untrained multi-task network is timed (it rarely
triggers, so it runs all 100 steps of every start: an upper bound on the agent's cost).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


class Scenes:
    """K rendered scenes of one image size, as a minimal dataset for ``make_env``."""

    def __init__(self, size: int, k: int, seed: int = 0) -> None:
        from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera

        self.camera = synthetic_camera(size)
        renderer = SceneRenderer(self.camera, RenderConfig(image_size=(size, size)))
        start = time.perf_counter()
        scenes = [renderer.render(seed * 1000 + i) for i in range(k)]
        self.render_s = (time.perf_counter() - start) / k
        self.images = torch.stack([s.image for s in scenes])
        p = max(1, max(len(s.people) for s in scenes))
        self.gt = torch.zeros(k, p, 5)
        self.valid = torch.zeros(k, p, dtype=torch.bool)
        for i, s in enumerate(scenes):
            for j, person in enumerate(s.people):
                self.gt[i, j], self.valid[i, j] = torch.tensor(person.box), True

    def __len__(self) -> int:
        return self.images.shape[0]

    def boxes(self):
        return self.gt, self.valid

    def load_images(self, progress: bool = False):
        return self.images


def load_agent(checkpoint: Path | None):
    """The checkpoint's config and path, or the quick preset for an untrained multi-task network."""
    from omnidrl.agent import checkpoint_config
    from omnidrl.checkpoint import load_checkpoint
    from omnidrl.config import get_preset
    from omnidrl.pretrained import PRETRAINED, pretrained_path

    if checkpoint is not None and str(checkpoint) in PRETRAINED and not checkpoint.exists():
        checkpoint = pretrained_path(str(checkpoint))
    if checkpoint is not None and checkpoint.is_file():
        return checkpoint_config(load_checkpoint(checkpoint), checkpoint), checkpoint, str(checkpoint)
    return get_preset("quick"), None, "untrained multi-task network"


def agent_rate(scenes: Scenes, preset, checkpoint, num_envs: int = 64) -> dict:
    from omnidrl.agent import Agent, extra_dim
    from omnidrl.envs import make_env
    from omnidrl.evaluation import evaluate
    from omnidrl.modules import MultiTaskNet

    env = make_env(scenes, preset, mode="eval", num_envs=num_envs)
    agent = Agent.load(checkpoint, env)[0] if checkpoint is not None else Agent(MultiTaskNet(preset.env.crop_size, extra_dim(env)), env)
    agent.eval()
    with torch.no_grad():
        m, _ = evaluate(env, agent.actor, agent.scorer(), progress=False)
    return {"detections_per_s": m["detections_per_s"], "net_evals": m["net_evals_per_image"], "correct_pct": m["correct_pct"]}, env, agent.network


class Timed:
    """A callable's wrapper that adds the seconds spent inside it to ``self.seconds``."""

    def __init__(self, fn) -> None:
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start


def time_forward(module: torch.nn.Module) -> dict:
    """``{"seconds": ...}``: the time spent inside ``module``'s forward passes from now on (hooks)."""
    clock = {"seconds": 0.0, "start": 0.0}
    module.register_forward_pre_hook(lambda m, args: clock.__setitem__("start", time.perf_counter()))
    module.register_forward_hook(lambda m, args, out: clock.__setitem__("seconds", clock["seconds"] + time.perf_counter() - clock["start"]))
    return clock


def detection_rate(scenes: Scenes, checkpoint, crop_grid: int, batch: int | None = None, crop_backend: str = "auto") -> dict:
    """``recipes/detect.py``'s agent search (:class:`omnidrl.detect.Detector`, its defaults; ``--proposals agent``) over the scenes: frames/s,
    network evaluations per frame, and the overhead: the search's time over the time spent inside the networks'
    own forward passes (the Q-network's ``forward``, its ``classify`` and the refiner's ``forward``) for the same
    evaluations; also the time of the policy's Q-values, the classifier and the refiner as the search calls them
    (their input handling included)."""
    from omnidrl.detect import DETECT_BATCH, DETECT_MAX_STEPS, Detector
    from omnidrl.evaluation import multi_person_metrics
    from omnidrl.geometry import box_iou

    from omnidrl.pretrained import load_refiner

    batch = batch or DETECT_BATCH
    refiner = load_refiner("auto", checkpoint)  # recipes/detect.py's --refiner auto
    detector = Detector.from_checkpoint(checkpoint, scenes.camera, crop_grid=crop_grid, max_steps=DETECT_MAX_STEPS,
                                        refiner=refiner, crop_backend=crop_backend)
    detector.detect(scenes.images[:1])  # warm-up
    net = detector.network
    q_forward = time_forward(net)
    if callable(getattr(net, "classify", None)):
        net.classify = Timed(net.classify)  # the classifier's TensorDict module calls it
    detector.policy, detector.scorer = Timed(detector.policy), Timed(detector.scorer) if detector.scorer else None
    detector.values = Timed(detector.values) if detector.values is not None else None  # what the search calls
    refining = time_forward(detector.refiner.net) if detector.refiner is not None else {"seconds": 0.0}
    detector.net_evals = 0
    results, start = [], time.perf_counter()
    for i in range(0, len(scenes), batch):
        for dets in detector.detect(scenes.images[i : i + batch]):
            results.append((torch.tensor([d.box for d in dets], dtype=torch.float64).reshape(-1, 5),
                            torch.tensor([d.score for d in dets], dtype=torch.float64)))
    total = time.perf_counter() - start
    calls = (detector.policy.seconds + (detector.values.seconds if detector.values is not None else 0.0)
             + (detector.scorer.seconds if detector.scorer else 0.0) + refining["seconds"])
    network = q_forward["seconds"] + (net.classify.seconds if isinstance(net.__dict__.get("classify"), Timed) else 0.0) + refining["seconds"]
    cam = scenes.camera.to("cpu", torch.float64)
    truth = [scenes.gt[k][scenes.valid[k]].to(torch.float64) for k in range(len(scenes))]
    m = multi_person_metrics(results, truth, lambda a, b: box_iou(cam, a, b))
    return {"frames_per_s": len(scenes) / total, "net_evals_per_frame": detector.net_evals / len(scenes),
            "network_ms_per_frame": 1e3 * network / len(scenes), "calls_ms_per_frame": 1e3 * calls / len(scenes),
            "crop_backend": detector.crop_backend, "ms_per_frame": 1e3 * total / len(scenes),
            "overhead": total / max(network, 1e-9), "recall": m["recall"], "ap50": m["ap50"]}


def env_rate(scenes: Scenes, preset, num_envs: int, steps: int) -> float:
    from omnidrl.envs import NUM_ACTIONS, OmniDetectionEnv
    from omnidrl.envs import env_options

    env = OmniDetectionEnv(scenes.camera, scenes.images, scenes.gt, scenes.valid, num_envs=num_envs,
                           **env_options(preset))
    g = torch.Generator().manual_seed(0)
    td = env.reset()
    for t in range(steps + 3):
        if t == 3:
            start = time.perf_counter()
        td.set("action", torch.nn.functional.one_hot(torch.randint(0, NUM_ACTIONS, (num_envs,), generator=g), NUM_ACTIONS))
        _, td = env.step_and_maybe_reset(td)
    return steps * num_envs / (time.perf_counter() - start)


def hog_rate(scenes: Scenes, mode: str) -> dict:
    from omnidrl.baselines import HOGBaseline

    hog = HOGBaseline(scenes.camera, mode)
    images = [scenes.images[i].permute(1, 2, 0).contiguous().numpy() for i in range(len(scenes))]
    start = time.perf_counter()
    dets = [hog.detect(img) for img in images]
    elapsed = time.perf_counter() - start
    return {"detections_per_s": len(images) / elapsed, "net_evals": float(np.mean([d.windows for d in dets])),
            "unwarp_ms": 1e3 * float(np.mean([d.unwarp_s for d in dets]))}


def exhaustive_rate(scenes: Scenes, env, net, images: int) -> dict:
    from omnidrl.baselines import ExhaustiveSearch, exhaustive_grid

    search = ExhaustiveSearch(env, net, exhaustive_grid())
    start = time.perf_counter()
    with torch.no_grad():
        for i in range(images):
            search.detect(scenes.images[i])
    return {"detections_per_s": images / (time.perf_counter() - start), "net_evals": float(search.evaluations)}


def unwarp_ms(scenes: Scenes) -> float:
    from omnidrl.data.unwarp import Unwarper

    unwarper = Unwarper(scenes.camera)
    images = [scenes.images[i].permute(1, 2, 0).contiguous().numpy() for i in range(len(scenes))]
    unwarper.unwarp(images[0])  # builds the remap tables once
    start = time.perf_counter()
    for img in images:
        unwarper.unwarp(img)
    return 1e3 * (time.perf_counter() - start) / len(images)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(header) + " |", "|---" * len(header) + "|"] + ["| " + " | ".join(r) + " |" for r in rows])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, default=REPO / "logs" / "paper" / "ours-s0" / "checkpoint.pt")
    p.add_argument("--images", type=int, default=24, help="scenes per image size")
    p.add_argument("--sizes", type=int, nargs="+", default=[480, 640, 960, 1280])
    p.add_argument("--batches", type=int, nargs="+", default=[16, 64, 256])
    p.add_argument("--env-steps", type=int, default=30)
    p.add_argument("--exhaustive-images", type=int, default=3, help="the exhaustive search is slow: images it times")
    p.add_argument("--detect-batches", type=int, nargs="+", default=[1, 8, 24], help="detection: frames searched at once")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=REPO / "logs" / "speed")
    p.add_argument("--quick", action="store_true", help="3 scenes, sizes 480 and 640, batches 16 and 64")
    p.add_argument("--detect-only", action="store_true", help="only the detection table (0.)")
    args = p.parse_args(argv)
    if args.quick:
        args.images, args.sizes, args.batches, args.env_steps, args.exhaustive_images = 3, [480, 640], [16, 64], 5, 1
        args.detect_batches = [1, 3]
    from omnidrl.detect import set_threads

    set_threads(args.threads)
    preset, weights, agent_name = load_agent(args.checkpoint)
    result: dict = {"agent": agent_name, "threads": args.threads, "machine": platform.platform(), "torch": torch.__version__,
                    "images_per_size": args.images, "crop_size": preset.env.crop_size}

    # 0. detection as recipes/detect.py runs it, with the projected crop lattice (its default) and every pixel projected
    scenes = {640: Scenes(640, args.images)}
    text = []
    if weights is not None:
        from omnidrl.detect import DETECT_BATCH

        runs = [(22, b, "auto") for b in args.detect_batches] + [(22, DETECT_BATCH, "kornia"), (0, DETECT_BATCH, "auto")]
        detection = {f"{g}/{b}/{c}": {"crop_grid": g, "batch": b, **detection_rate(scenes[640], weights, g, b, c)} for g, b, c in runs}
        result["detection_640"] = detection
        rows = [[f"{d['crop_grid']} × {d['crop_grid']}" if d["crop_grid"] else "every pixel", d["crop_backend"], str(d["batch"]),
                 f"{d['frames_per_s']:.2f}", f"{d['ms_per_frame']:.0f}", f"{d['net_evals_per_frame']:.0f}",
                 f"{d['network_ms_per_frame']:.0f}", f"{d['calls_ms_per_frame']:.0f}", f"{d['overhead']:.2f}×",
                 f"{d['recall']:.3f}", f"{d['ap50']:.3f}"]
                for d in detection.values()]
        text += [f"**Detection (`recipes/detect.py`'s search; its default batch is {DETECT_BATCH} frames), 640×640**", "",
                 md_table(["crop lattice projected", "resampling", "frames a batch", "frames/s", "ms / frame",
                           "network evaluations / frame", "network ms / frame", "policy and classifier calls ms / frame",
                           "overhead (search / network)", "recall", "AP50"], rows), ""]
    if args.detect_only:
        md = "\n".join(text + [f"Agent: {agent_name}; {args.images} scenes; torch threads {args.threads}; {result['machine']}."])
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "speed-detect.md").write_text(md + "\n")
        (args.out / "speed-detect.json").write_text(json.dumps(result, indent=2))
        print(md)
        return result

    # 1. every method at 640
    agent, env, net = agent_rate(scenes[640], preset, weights)
    methods = {"agent (multi-task, test protocol)": agent}
    for mode, label in (("distorted", "HOG on the distorted image"), ("panorama", "HOG on the unwarped panorama")):
        methods[label] = hog_rate(scenes[640], mode)
    methods["exhaustive search (agent's classifier)"] = exhaustive_rate(scenes[640], env, net, min(args.exhaustive_images, args.images))
    result["methods_640"] = methods
    result["unwarp_ms_640"] = unwarp_ms(scenes[640])
    rows = [[name, f"{m['detections_per_s']:.2f}", f"{m['net_evals']:.0f}", f"{m['unwarp_ms']:.1f}" if "unwarp_ms" in m else "–"]
            for name, m in methods.items()]
    text += ["**Methods, 640×640**", "", md_table(["method", "detections/s", "evaluations / detection (network or HOG windows)", "unwarp ms"], rows),
            "", f"Unwarping alone (`Unwarper`, 1024×256 panorama, OpenCV remap): {result['unwarp_ms_640']:.1f} ms per 640×640 image; "
            "the HOG panorama row unwarps to its own 2048-pixel-wide square-pixel panorama (its unwarp ms)."]

    # 2. image size
    sizes = {}
    for size in args.sizes:
        s = scenes.get(size) or Scenes(size, args.images)
        a = agent if size == 640 else agent_rate(s, preset, weights)[0]
        sizes[size] = {"render_ms": 1e3 * s.render_s, "unwarp_ms": unwarp_ms(s), "env_steps_per_s": env_rate(s, preset, 64, args.env_steps),
                       "agent_detections_per_s": a["detections_per_s"], "hog_panorama_detections_per_s": hog_rate(s, "panorama")["detections_per_s"]}
    result["image_size"] = sizes
    rows = [[f"{k}×{k}", f"{v['render_ms']:.0f}", f"{v['unwarp_ms']:.1f}", f"{v['env_steps_per_s']:.0f}", f"{v['agent_detections_per_s']:.2f}",
             f"{v['hog_panorama_detections_per_s']:.2f}"] for k, v in sizes.items()]
    text += ["", "**Image size**", "", md_table(["image", "render ms", "unwarp ms", "env slot steps/s (N = 64)", "agent det/s", "HOG panorama det/s"], rows)]

    # 3. batch size
    batches = {}
    for n in args.batches:
        batches[n] = {"env_steps_per_s": env_rate(scenes[640], preset, n, args.env_steps),
                      "agent_detections_per_s": agent_rate(scenes[640], preset, weights, num_envs=n)[0]["detections_per_s"]}
    result["batch_size"] = batches
    rows = [[str(n), f"{v['env_steps_per_s']:.0f}", f"{v['agent_detections_per_s']:.2f}"] for n, v in batches.items()]
    text += ["", "**Batch size (640×640)**", "", md_table(["slots N", "env slot steps/s", "agent det/s"], rows),
             "", f"Agent: {agent_name}; {args.images} scenes per size; torch threads {args.threads}; {result['machine']}."]
    md = "\n".join(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed.md").write_text(md + "\n")
    (args.out / "speed.json").write_text(json.dumps(result, indent=2))
    print(md)
    print(f"wrote {args.out}/speed.md and speed.json")
    return result


if __name__ == "__main__":
    main()
