"""Example: the main recipe (``recipes/multitask_ddqn.py``) with ε-greedy exploration.

    python recipes/examples/egreedy.py --preset smoke --out logs/example-egreedy

The one change: TorchRL's ``EGreedyModule`` replaces Boltzmann exploration, ε annealed
linearly over ``exploration.anneal_frames`` (``--set epsilon=1.0,0.05``). It is given the
env's ``action_mask``, so with the no-undo rule its random actions, like the greedy ones, are
drawn among the allowed moves only.
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl.modules import EGreedyModule

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # recipes/, for the main recipe
import multitask_ddqn  # noqa: E402


def make_exploration(cfg, env):
    """THE CHANGE: epsilon-greedy within the allowed actions (the no-undo rule's action_mask)."""
    return EGreedyModule(env.action_spec, *cfg.exploration.epsilon, cfg.exploration.anneal_frames,
                         action_mask_key="action_mask" if env.no_undo else None)


if __name__ == "__main__":
    multitask_ddqn.main(recipe="egreedy", make_exploration=make_exploration)
