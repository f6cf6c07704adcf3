"""Networks and exploration modules."""

from .exploration import BoltzmannExploration, GuidedExploration
from .networks import ClassifierHead, DQNNet, MultiTaskNet, QNetwork, check_pixels

__all__ = ["BoltzmannExploration", "GuidedExploration", "ClassifierHead", "DQNNet", "MultiTaskNet", "QNetwork", "check_pixels"]
