"""Networks and exploration modules."""

from .exploration import BoltzmannExploration, GuidedExploration
from .networks import ClassifierHead, DQNNet, MultiTaskNet

__all__ = ["BoltzmannExploration", "GuidedExploration", "ClassifierHead", "DQNNet", "MultiTaskNet"]
