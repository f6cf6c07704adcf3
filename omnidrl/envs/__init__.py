"""TorchRL environments: the world-frame OmniDRL environment, the image-domain baseline, the oracle."""

from .base import NUM_ACTIONS, TRIGGER, BoxSearchEnv
from .factory import ENV_KINDS, EnvFactory, env_options, first_images, make_env
from .image_box import ImageBoxEnv
from .omni import OMNI_ACTION_NAMES, OmniDetectionEnv
from .oracle import GreedyIoUPolicy, OracleLabels

ACTION_NAMES = OMNI_ACTION_NAMES

__all__ = ["ACTION_NAMES", "ENV_KINDS", "NUM_ACTIONS", "TRIGGER", "BoxSearchEnv", "EnvFactory", "GreedyIoUPolicy",
           "ImageBoxEnv", "OMNI_ACTION_NAMES", "OmniDetectionEnv", "OracleLabels", "env_options", "first_images", "make_env"]
