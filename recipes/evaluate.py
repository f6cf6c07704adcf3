"""Evaluate a trained agent (or the greedy IoU oracle) with the paper's test protocol.

    python recipes/evaluate.py --checkpoint logs/multitask_ddqn-quick-s0/checkpoint.pt
    python recipes/evaluate.py --policy oracle [--data synth-921] [--env omni]

Prints the paper's table, writes ``metrics.json`` and a Rerun recording of every test
episode to ``--out`` (default: beside the checkpoint, or ``logs/eval-oracle``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

from omnidrl.agent import Agent, checkpoint_config
from omnidrl.checkpoint import load_checkpoint
from omnidrl.pretrained import AGENTS_DIR, PRETRAINED, load_refiner, resolve_checkpoint
from omnidrl.cli import user_errors
from omnidrl.config import get_preset, parse_overrides
from omnidrl.data import get_dataset
from omnidrl.data.unwarp import Unwarper
from omnidrl.envs import GreedyIoUPolicy, first_images, make_env
from omnidrl.evaluation import evaluate, format_paper_table
from omnidrl.io import write_json
from omnidrl.logging import RerunLogger
from omnidrl.memory import reuse_freed_memory


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="a checkpoint.pt written by a training recipe, or the name of a shipped agent "
                     f"({', '.join(sorted(PRETRAINED))})")
    who.add_argument("--policy", choices=("oracle",), help="evaluate the greedy IoU oracle instead")
    p.add_argument("--data", default=None, help="dataset name or folder (default: the checkpoint's, or synth-921)")
    p.add_argument("--split", default="test")
    p.add_argument("--images", type=int, default=0, help="evaluate only the first N images (0: all)")
    p.add_argument("--min-people", type=int, default=0,
                   help="only images with at least this many people (e.g. 1 on a dataset with person-free images, "
                        "which the single-detection protocol can only count as misses)")
    p.add_argument("--env", default=None, choices=("omni", "image", "panorama"), help="oracle only (default omni)")
    p.add_argument("--preset", default="quick", help="oracle only: the preset giving crop size and episode rules")
    p.add_argument("--device", default="cpu")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--out", default=None)
    p.add_argument("--no-record", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="change a field of the checkpoint's (or --preset's) preset for this evaluation, e.g. --set no_undo=true "
                        "or --set max_steps=200; repeatable")
    p.add_argument("--refiner", default=None, help="a box refiner (recipes/refine_boxes.py's refiner.pt, or the name of a "
                   "shipped one; 'auto': the one shipped with a shipped agent) that corrects every detection's world box before it is scored")
    p.add_argument("--refine-iterations", type=int, default=None, help="refinements in a row (default: the refiner's own)")
    p.add_argument("--refine-mirror", action="store_true",
                   help="each refinement the mean of the crop's and of its mirror image's (twice the refiner's passes)")
    p.add_argument("--accept-timeouts", type=float, default=None, metavar="P",
                   help="beyond the paper's protocol: a run that ran out of steps is refined (with --refiner), and its box is "
                        "the detection when the agent's classifier gives its crop P(pedestrian) >= P (multi-task agents)")
    p.add_argument("--retry-timeouts", action="store_true",
                   help="beyond the paper's protocol: a run that ran out of steps is refined (needs --refiner) and searched "
                        "again from its refined box with the same step limit; a trigger there is the detection")
    p.add_argument("--trigger-bias", type=float, default=0.0, metavar="D",
                   help="beyond the paper's protocol: add D to the trigger's Q-value before the greedy action is taken, so "
                        "a run ends where the agent rates stopping within D of its best move (0: the agent as trained)")
    p.add_argument("--rerun-spawn", action="store_true")
    p.add_argument("--rerun-connect", default=None, metavar="URL")
    args = p.parse_args(argv)
    with user_errors():  # freed tensors' memory is kept for the next ones (omnidrl.memory)
        reuse_freed_memory()
    if not math.isfinite(args.trigger_bias):
        p.error(f"--trigger-bias must be a finite number, got {args.trigger_bias}")
    if args.trigger_bias and not args.checkpoint:
        p.error("--trigger-bias changes a trained agent's greedy choice: it needs --checkpoint")
    if args.refine_iterations is not None and args.refine_iterations < 1:
        p.error("--refine-iterations must be >= 1")
    if args.refine_mirror and not args.refiner:
        p.error("--refine-mirror mirrors the refiner's crops: it needs --refiner")
    if args.accept_timeouts is not None and not 0.0 <= args.accept_timeouts <= 1.0:
        p.error(f"--accept-timeouts must be a probability in [0, 1], got {args.accept_timeouts}")
    if args.accept_timeouts is not None and not args.checkpoint:
        p.error("--accept-timeouts needs --checkpoint: a multi-task agent, whose classifier judges the runs' boxes")
    if args.retry_timeouts and not args.refiner:
        p.error("--retry-timeouts searches again from a run's refined box: it needs --refiner")
    if args.retry_timeouts and args.accept_timeouts is not None:
        p.error("--retry-timeouts and --accept-timeouts are two rules for the same runs: choose one")
    refiner = None
    if args.refiner:  # read first: a wrong file fails before the data is loaded
        with user_errors("--refiner: "):
            refiner = load_refiner(args.refiner, args.checkpoint, iterations=args.refine_iterations,
                                   mirror=args.refine_mirror, device=args.device)

    state = None
    if args.checkpoint:
        with user_errors():
            args.checkpoint = resolve_checkpoint(args.checkpoint)
            state = load_checkpoint(args.checkpoint)  # weights only: a file that needs code to unpickle is refused
            preset = checkpoint_config(state, args.checkpoint)
        run = state["run"]
        kind, data = run["env"], args.data or run["data"]
        # results go beside the checkpoint, or under logs/ for a shipped agent (never into the installed package)
        shipped = args.checkpoint.resolve().parent == AGENTS_DIR
        out = Path(args.out or (f"logs/eval-{args.checkpoint.stem}" if shipped else args.checkpoint.parent))
        name = f"{run['recipe']} ({state['network']['class'].rpartition(':')[2]}, {kind})"
    else:
        preset, kind, data = get_preset(args.preset), args.env or "omni", args.data or "synth-921"
        out = Path(args.out or f"logs/eval-oracle-{kind}")
        name = f"oracle ({kind})"

    with user_errors():
        overrides = parse_overrides(args.overrides)
        preset = preset.replace(**overrides)
    with user_errors(f"--data {data}: "):
        dataset = get_dataset(data)
        test_set = dataset.split(args.split)
    if args.min_people > 0:
        test_set = test_set.subset([r for r in test_set.records if len(r.people) >= args.min_people],
                                   f"{test_set.name}[people>={args.min_people}]")
    test_set = first_images(test_set, args.images)
    if len(test_set) == 0:
        sys.exit(f"error: the {args.split!r} split of {data} has no images")
    with user_errors(f"--data {data}: "):
        unwarper = Unwarper(dataset.camera) if kind == "panorama" else None
    with user_errors(f"preset {preset.name!r}: "):  # a preset value the environment rejects (e.g. from --set)
        env = make_env(test_set, preset, kind=kind, mode="eval", num_envs=min(args.num_envs, 6 * len(test_set)),
                       device=args.device, unwarper=unwarper)

    if state is not None:
        with user_errors():
            agent, _ = Agent.load(args.checkpoint, env, device=args.device)
        agent.eval()
        # TorchRL's greedy actor, or with a trigger bias the same greedy step on the biased values
        policy, scorer = (agent.greedy(args.trigger_bias) if args.trigger_bias else agent.actor), agent.scorer()
        train_steps = (state.get("training") or {}).get("frames", 0)
    else:
        policy = GreedyIoUPolicy(env)
        scorer = lambda td: td.get("iou").reshape(-1)  # noqa: E731 - the oracle's "classifier": the true IoU
        train_steps = 0

    on_step = None
    logger = None
    if not args.no_record:
        logger = RerunLogger(out.name, out.parent, spawn=args.rerun_spawn, connect=args.rerun_connect,
                             env_indices=None, file_name="evaluation.rrd", action_names=env.action_names)
        steps = {"n": 0}

        def on_step(env_, td):
            steps["n"] += 1
            logger.log_env_step(env_, td, step=steps["n"])

    if refiner is not None:
        if kind != "omni":
            sys.exit("error: --refiner corrects world boxes: it needs the 'omni' environment")
        name += " + refiner"
    if args.accept_timeouts is not None:
        if scorer is None:
            sys.exit("error: --accept-timeouts: this agent has no classifier to judge the runs' boxes (a multi-task agent has)")
        name += f" (time-outs accepted at P >= {args.accept_timeouts:g})"
    if args.retry_timeouts:
        name += " (time-outs searched again)"
    if args.trigger_bias:
        name += f" (trigger bias {args.trigger_bias:g})"

    threshold = 1e-6 if state is None else 0.5
    with torch.no_grad():
        metrics, records = evaluate(env, policy, scorer, select_threshold=threshold, on_step=on_step, refiner=refiner,
                                    accept_timeouts=args.accept_timeouts, retry_timeouts=args.retry_timeouts)
    metrics["train_steps"] = train_steps
    if logger is not None:
        logger.log_eval(metrics)
        logger.close()
    write_json(out / ("metrics.json" if state is None else "eval_metrics.json"),
               {"method": name, "data": data, "split": args.split, "min_people": args.min_people, "overrides": overrides,
                "refiner": args.refiner, "accept_timeouts": args.accept_timeouts,
                "retry_timeouts": args.retry_timeouts, "refine_mirror": args.refine_mirror,
                "trigger_bias": args.trigger_bias, **metrics})
    print(format_paper_table({name: metrics}))
    extra = {k: round(metrics[k], 4) for k in ("rmse_rho", "rmse_beta", "std_rho", "std_beta", "detections_per_s") if k in metrics}
    print(extra)
    return metrics


if __name__ == "__main__":
    main()
