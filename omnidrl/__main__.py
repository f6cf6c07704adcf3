"""The ``omnidrl`` command: ``omnidrl train|ddqn|caicedo|evaluate|detect|refine|verify|make-dataset|export [options]``.

Each subcommand runs the recipe of the same job (``recipes/multitask_ddqn.py`` for ``train``, and so
on) with the options given; ``omnidrl <subcommand> --help`` shows them. The recipes are part of
the project's checkout (an editable install, ``pip install -e .``), not of the package itself.
``omnidrl export CHECKPOINT OUT.pt`` writes a run's agent without its training state, as the
shipped agents are (:mod:`omnidrl.pretrained`).
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
COMMANDS = {
    "train": "multitask_ddqn.py",
    "ddqn": "ddqn.py",
    "caicedo": "caicedo.py",
    "evaluate": "evaluate.py",
    "detect": "detect.py",
    "refine": "refine_boxes.py",
    "verify": "verify_boxes.py",
    "make-dataset": "make_dataset.py",
}


def export(argv: list[str]) -> None:
    import argparse

    from .pretrained import export_agent

    p = argparse.ArgumentParser(prog="omnidrl export", description="Write a checkpoint's agent without its training "
                                "state (optimizer, replay position, random generators): a file to ship or share.")
    p.add_argument("checkpoint", help="a checkpoint.pt written by a training recipe")
    p.add_argument("out", help="the file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    args = p.parse_args(argv)
    try:
        state = export_agent(args.checkpoint, args.out, overwrite=args.overwrite)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    run = state["run"]
    print(f"wrote {args.out}: {state['network']['class']}, {run.get('recipe')} on {run.get('data')}, "
          f"seed {run.get('seed')}, {run['export'].get('frames')} frames")


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "export":
        return export(argv[1:])
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        known = ", ".join([*COMMANDS, "export"])
        message = __doc__.split("\n")[0].replace("``", "") + f"\n\nsubcommands: {known}"
        if argv and argv[0] not in ("-h", "--help"):
            sys.exit(f"error: unknown subcommand {argv[0]!r} (choose one of {known})")
        print(message)
        return
    script = RECIPES / COMMANDS[argv[0]]
    if not script.is_file():
        sys.exit(f"error: {script} not found: the recipes come with the project's checkout (pip install -e . from it)")
    sys.argv = [f"omnidrl {argv[0]}", *argv[1:]]
    sys.path.insert(0, str(RECIPES))
    runpy.run_path(str(script), run_name="__main__")


if __name__ == "__main__":
    main()
