"""TorchRL environments: the world-frame OmniDRL environment and the image-domain baseline."""

from .base import NUM_ACTIONS, TRIGGER, BoxSearchEnv
from .omni import OMNI_ACTION_NAMES, OmniDetectionEnv

ACTION_NAMES = OMNI_ACTION_NAMES

__all__ = ["ACTION_NAMES", "NUM_ACTIONS", "TRIGGER", "BoxSearchEnv", "OMNI_ACTION_NAMES", "OmniDetectionEnv"]
