"""Networks and exploration modules."""

from .exploration import BoltzmannExploration
from .networks import ClassifierHead, DQNNet, MultiTaskNet

__all__ = ["BoltzmannExploration", "ClassifierHead", "DQNNet", "MultiTaskNet"]
