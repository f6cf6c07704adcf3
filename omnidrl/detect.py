"""Detecting every person in omnidirectional frames with a trained agent, and reading frames.

:class:`Detector` runs a trained agent on a batch of frames (no ground truth):

1. **Starts.** The K start boxes of :class:`~omnidrl.envs.OmniDetectionEnv` (six in the
   paper; :meth:`Detector.from_checkpoint` adds rings of them further out, at 2 and 3 times
   the agent's start distance, :func:`detect_start_rings`) are scored by the classification
   branch (multi-task agents); the agent runs from
   every start scored at least ``select_threshold`` (in the first round, also from each
   frame's best start, as the paper's test protocol does). Agents without a classifier run
   from every start.
2. **Runs.** Each run takes at most ``max_steps`` actions; a run that ends with a trigger
   proposes its box (with ``accept_timeouts`` = P, so does a run that ran out of steps, kept
   when its score, step 3, is at least P; with ``retry_timeouts``, a run that ran out of steps
   is refined and searched again from there, and a trigger then proposes its box).
3. **Scores.** A proposal's score is the classifier's P(pedestrian) of the crop of its final
   box (multi-task agents) or the logistic of the trigger's Q-value (others); with a
   ``verifier`` (:class:`~omnidrl.verify.Verifier`), the verifier's P(box on a person), or with
   ``verifier_weight`` w < 1 the weighted geometric mean P_own^(1−w) · P_ver^w with that score.
4. **Merging.** Proposals of one frame are merged greedily by score: a proposal whose IoU
   (:func:`omnidrl.geometry.box_iou`, the paper's IoU of projected regions) with an
   already kept detection exceeds ``merge_iou`` is a duplicate and dropped.
5. **Inhibition of return.** The region of every new detection is blacked out and steps 1–4
   run again on the frames where the round found someone new (a detection whose own score,
   before any verifier, is at least ``continue_score``; ``continue_on``), looking for the people
   it missed: a frame's search goes on while it finds people, so there is no cap on people per
   frame, only the budget ``rounds`` (at most that many rounds).

Proposals without a search (``grid``, :class:`GridProposals`): boxes of a person's size on rings around
the axis, each refined where it lies, join the first round's proposals (with ``search=False`` they are
the only ones: no agent run) and are scored and merged as in steps 3 and 4. Merging measures each
proposal only against the detections kept before it, and only pairs whose outline rectangles can hold
a duplicate's overlap.

All frames of a batch are searched at once, in one batched environment, whose crops are
resampled on the CPU by OpenCV from channels-last uint8 frames (``crop_backend``,
:data:`DETECT_CROP_BACKEND`: a fraction of a grey level from the float ``grid_sample`` the
agents train with, and faster). An agent from a checkpoint is stepped by
:meth:`~omnidrl.envs.BoxSearchEnv.search`, the environment's own moves and crops without
TorchRL's step and TensorDicts (the runs :func:`~omnidrl.evaluation.run_pairs` gives, tested),
and the next batch of the same size (a camera's next frame) is searched in the same
environment with its images replaced. A detection holds
the world box ``(ρ, β, z, w, h)`` (see :mod:`omnidrl.geometry`), the floor position
``x = ρ cos β, y = ρ sin β`` of the person's feet, the score and the closed image outline in
pixels (:func:`omnidrl.geometry.box_outline`).

Two ways to build one from an agent: :meth:`Detector.for_agent` builds what ``recipes/detect.py`` builds
with no option given (a shipped agent with its refiner, verifier and settings; runs of
:data:`DETECT_MAX_STEPS`), :meth:`Detector.from_checkpoint` the agent's search alone, as trained.

:func:`read_frames` reads an image file, a folder of images or a video file with OpenCV.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from .envs import OmniDetectionEnv
from .envs.base import CROP_BACKENDS, evenly_spaced_angles
from .envs.omni import check_crop_grid
from .evaluation import blend_scores, box_scores, run_pairs
from .geometry import box_iou, box_mask_windowed, box_outline, box_outline_area

# the step limit of each run in recipes/detect.py (the agents train with 100): on synth-multi's test split the shipped
# agent's AP50 is 0.820 at 40 steps against 0.830 at 100, at twice the frames per second (docs/results.md)
DETECT_MAX_STEPS = 40
_UNSET = object()  # a Detector.for_agent argument not given: the agent's setting
# frames recipes/detect.py searches at once from files and videos (live sources: 1): every environment step and
# network call is shared by all runs of a batch, so larger batches amortise their fixed cost (docs/results.md)
DETECT_BATCH = 24
# start distances of the detector's search, in multiples of an agent's single training start distance: people stand
# anywhere up to the room's walls, and a second and third ring of starts reach those the agent does not walk to
# from the first in 40 steps (AP50 0.80 -> 0.91 on synth-multi's train frames with the shipped agent and refiner)
DETECT_RINGS = (1.0, 2.0, 3.0)
# how the detector resamples its crops on the CPU: OpenCV's remap of the uint8 frames, 2-3 times faster than the
# float grid_sample the agents train with and a fraction of a grey level from it on average (docs/results.md); on a
# GPU the agent's own
DETECT_CROP_BACKEND = "opencv"
# proposals merged in one call of Detector._overlaps (each against the detections kept before it and the chunk's
# better-ranked members): larger chunks measure more pairs whose better one turns out a duplicate, smaller ones make
# more calls
MERGE_CHUNK = 64


def detect_start_rings(trained: float | tuple[float, ...]) -> tuple[float, ...]:
    """The detector's rings of start distances for an agent trained with the start distance(s)
    ``trained``: a single distance ρ0 gives ``DETECT_RINGS`` times ρ0 (1, 2, 3 ρ0); an agent
    trained with several rings searches from its own."""
    rings = (float(trained),) if isinstance(trained, (int, float)) else tuple(float(r) for r in trained)
    return tuple(r * rings[0] for r in DETECT_RINGS) if len(rings) == 1 else rings


def detect_slots(frames: int) -> int:
    """Environment slots for a batch of ``frames``: three per frame (most frames run one to three starts at
    once), at least 6 (a frame searched alone runs more of its starts side by side: 4.1 frames/s against
    3.9 with 3 slots, docs/results.md) and at most 64."""
    return min(64, max(6, 3 * int(frames)))


__all__ = ["DETECT_MAX_STEPS", "DETECT_BATCH", "DETECT_RINGS", "DETECT_CROP_BACKEND", "detect_start_rings", "detect_slots", "Detection", "Detector",
           "GridProposals",
           "read_frames", "resolve_device", "set_threads", "coco_results", "draw_detections", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "FrameError"]


def set_threads(threads: int) -> None:
    """Run torch's CPU operations and OpenCV's (the detector's crops) on ``threads`` threads each."""
    import cv2

    if int(threads) != threads or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")
    torch.set_num_threads(int(threads))
    cv2.setNumThreads(int(threads))


def resolve_device(device: str) -> str:
    """``"auto"``: CUDA when torch sees a GPU, else the CPU; anything else as given."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


class FrameError(ValueError):
    """A frame source that cannot be read, or a frame that does not fit the calibration."""


@dataclass(frozen=True)
class GridProposals:
    """Proposals that need no search: boxes of a person's size on rings around the axis, each refined where it lies
    (R-CNN's proposals and box regression, for world boxes), a second source of proposals beside the agent's runs
    (:class:`Detector`'s ``grid``).

    Args:
        rings: the boxes' distances from the axis (metres), one ring each; spaced by about 1.3 times, the range of
            distances a refiner is trained to correct (:class:`~omnidrl.refine.RefineSettings`).
        per_ring: boxes a ring, evenly spaced in azimuth (odd rings turned by half a sector); 48 puts neighbours
            0.13 rad apart, under half a person's width at 4 m.
        size: each box's width and height (metres), between a seated and a standing person's.
        iterations: refinements in a row from each box (a box may start half a person's width away).
    """

    rings: tuple[float, ...] = (0.5, 0.65, 0.85, 1.1, 1.45, 1.9, 2.45, 3.2, 4.1)
    per_ring: int = 48
    size: tuple[float, float] = (0.6, 1.5)
    iterations: int = 3

    def __post_init__(self) -> None:
        rings = tuple(float(r) for r in self.rings)
        if not rings or not all(math.isfinite(r) and r > 0 for r in rings):
            raise ValueError(f"rings must be positive distances (metres), got {self.rings!r}")
        if int(self.per_ring) != self.per_ring or self.per_ring < 1:
            raise ValueError(f"per_ring must be a positive integer, got {self.per_ring!r}")
        size = tuple(float(v) for v in self.size)
        if len(size) != 2 or not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(f"size must be a positive (width, height) in metres, got {self.size!r}")
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"iterations must be a positive integer, got {self.iterations!r}")
        object.__setattr__(self, "rings", rings)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "per_ring", int(self.per_ring))
        object.__setattr__(self, "iterations", int(self.iterations))

    def boxes(self) -> Tensor:
        """The unrefined boxes (len(rings) · per_ring, 5) float32, ring after ring."""
        n = self.per_ring
        out = []
        for k, rho in enumerate(self.rings):
            beta = evenly_spaced_angles(n, (k % 2) * math.pi / n)
            out.append(torch.stack((torch.full((n,), rho), beta, torch.zeros(n), torch.full((n,), self.size[0]),
                                    torch.full((n,), self.size[1])), -1))
        return torch.cat(out)


@dataclass
class Detection:
    """One detected person. ``box`` is the world box (ρ, β, z, w, h), metres and radians."""

    box: tuple[float, float, float, float, float]
    score: float
    outline: np.ndarray = field(repr=False)  # (L, 2) pixels, the closed distorted outline
    search_round: int = 0  # the round (of inhibition of return) that found it
    runs: int = 1  # the proposals of its round merged into it, its own included (runs that ended on this person)

    @property
    def position(self) -> tuple[float, float]:
        """(x, y) on the floor, metres: where the person stands (the box's bottom centre)."""
        rho, beta = self.box[0], self.box[1]
        return rho * math.cos(beta), rho * math.sin(beta)

    def image_outline(self, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
        """The outline (L, 2) in the pixels of frames ``1 / scale`` times the searched size (pixel centres kept)."""
        sx, sy = scale
        return (self.outline + 0.5) / np.array([sx, sy]) - 0.5

    def to_json(self, scale: tuple[float, float] = (1.0, 1.0)) -> dict:
        """The detection as plain data; ``outline`` and ``rbox`` (the rotated rectangle enclosing
        it, ``[cx, cy, w, h, angle]`` in OpenCV's convention, degrees clockwise) in the pixels of
        frames ``1 / scale`` times the size searched (see :meth:`image_outline`)."""
        from .rbox import enclosing_rbox

        x, y = self.position
        rho, beta, z, w, h = self.box
        outline = self.image_outline(scale)
        return {
            "x": round(x, 4), "y": round(y, 4), "rho": round(rho, 4), "beta": round(beta, 5), "z": round(z, 4),
            "width": round(w, 4), "height": round(h, 4), "score": round(self.score, 5), "round": self.search_round,
            "runs": self.runs,
            "outline": np.round(outline, 2).tolist(), "rbox": [round(v, 2) for v in enclosing_rbox(outline)],
        }


class Detector:
    """Find every person in batches of frames with a trained agent (see the module docstring).

    Args:
        camera: the frames' calibration (a :class:`~omnidrl.camera.UnifiedCamera`).
        policy: the greedy agent (``pixels`` and the env's extra inputs → one-hot ``action``,
            ``action_value``), e.g. :attr:`omnidrl.agent.Agent.actor`, run through
            :func:`~omnidrl.evaluation.run_pairs`; an agent's :meth:`~omnidrl.agent.Agent.greedy_values`
            set as :attr:`values` (as :meth:`from_checkpoint` does) is run instead, without TensorDicts.
        scorer: P(pedestrian) (N,) of a TensorDict of crops (``pixels``), e.g.
            :meth:`omnidrl.agent.Agent.scorer`; None for agents without a classifier.
        env_options: keyword arguments of :class:`~omnidrl.envs.OmniDetectionEnv` the agent
            was trained with (crop_size, crop_mode, history_length, box_features, max_steps).
        select_threshold: a start runs when its score is at least this.
        continue_score: a frame is searched again (up to ``rounds``) while its last round found
            someone new: a detection scoring at least this (see ``continue_on``).
        continue_on: which score of a new detection ``continue_score`` reads: ``"own"``, the score it
            has without a verifier (the classifier's, or the trigger's confidence), so that a verifier
            re-ranks the detections without changing where the frame is searched; or ``"score"``, the
            score it is reported with (the same when there is no verifier).
        merge_iou: proposals overlapping a kept detection by more than this are duplicates.
        rounds: the most searches per frame (with inhibition of return between them), >= 1; a
            frame is searched again only while its last round found someone new.
        min_score: proposals scoring below this are dropped.
        num_envs: environment slots (runs searched at once); None: three per frame of the
            batch, at least 6 and at most 64 (:func:`detect_slots`).
        crop_grid: rectified crops are sampled at positions interpolated from a ``crop_grid``
            × ``crop_grid`` lattice projected through the camera (see
            :class:`~omnidrl.envs.OmniDetectionEnv`; 0: every pixel projected, as in training).
        skip_idle: slots without a run left are neither cropped nor given to the policy
            (:func:`~omnidrl.evaluation.run_pairs`); a policy that reads the env's whole
            batch (the greedy IoU oracle) needs False.
        refiner: a :class:`~omnidrl.refine.Refiner` that corrects every triggered box before
            it is scored, merged and reported (None: the agent's boxes as they are).
        accept_timeouts: also propose the boxes of runs that ran out of steps without a trigger,
            kept when they score at least this (None: triggers only, the paper's reading; see
            :func:`omnidrl.evaluation.evaluate`'s rule of the same name).
        retry_timeouts: a run that ran out of steps without a trigger is refined (needs a
            ``refiner``) and searched again from its refined box, with the same step limit; a
            trigger there proposes its box (:func:`omnidrl.evaluation.evaluate`'s rule).
        mirror_scores: every classifier score (of the starts and of the proposals) is the mean
            of the crop's and of its mirror image's (the crop's columns reversed), at twice the
            classifier's passes; the agents' classifiers learn from mirrored crops too.
        verifier: a :class:`~omnidrl.verify.Verifier` that scores every proposal (after the
            refiner) in place of the classifier; the classifier still selects the starts.
        verifier_weight: w in [0, 1]: a proposal scores P_own^(1−w) · P_ver^w, P_own the score it
            has without a verifier (1: the verifier's P alone).
        grid: :class:`GridProposals`, boxes refined where they lie (needs a ``refiner``), proposed in the first round
            beside the agent's runs, scored and merged with them (None: the agent's runs only).
        search: whether the agent searches (False, with a ``grid``: the grid's refined boxes are the only proposals,
            one round, no agent run).
        crop_backend: how crops are resampled (see :func:`~omnidrl.envs.base.sample_grid`):
            ``"auto"``: ``DETECT_CROP_BACKEND`` (OpenCV) on the CPU, the agent's own elsewhere;
            or ``"opencv"``, ``"kornia"``, ``"torch"``.
    """

    def __init__(
        self,
        camera,
        policy: Callable[[TensorDictBase], TensorDictBase],
        scorer: Callable[[TensorDictBase], Tensor] | None = None,
        *,
        env_options: dict | None = None,
        select_threshold: float = 0.5,
        continue_score: float = 0.5,
        continue_on: str = "own",
        merge_iou: float = 0.3,
        rounds: int = 8,
        min_score: float = 0.0,
        num_envs: int | None = None,
        crop_grid: int = 22,
        skip_idle: bool = True,
        refiner=None,
        crop_backend: str = "auto",
        device: str | torch.device = "cpu",
        accept_timeouts: float | None = None,
        retry_timeouts: bool = False,
        mirror_scores: bool = False,
        verifier=None,
        verifier_weight: float = 1.0,
        grid: GridProposals | None = None,
        search: bool = True,
    ) -> None:
        if int(rounds) != rounds or rounds < 1:
            raise ValueError(f"rounds must be an integer >= 1, got {rounds!r}")
        for name, value in (("select_threshold", select_threshold), ("continue_score", continue_score), ("merge_iou", merge_iou),
                            ("min_score", min_score)):
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        if accept_timeouts is not None and not (isinstance(accept_timeouts, (int, float)) and 0.0 <= accept_timeouts <= 1.0):
            raise ValueError(f"accept_timeouts must be a number in [0, 1] or None, got {accept_timeouts!r}")
        if retry_timeouts and refiner is None:
            raise ValueError("retry_timeouts searches again from a run's refined box: it needs a refiner")
        if retry_timeouts and accept_timeouts is not None:
            raise ValueError("accept_timeouts and retry_timeouts are two rules for the same runs: choose one")
        if grid is not None and not isinstance(grid, GridProposals):
            raise ValueError(f"grid must be a GridProposals or None, got {type(grid).__name__}")
        if grid is not None and refiner is None:
            raise ValueError("grid proposals are boxes refined where they lie: they need a refiner")
        if not search and grid is None:
            raise ValueError("search=False leaves no proposals: give a grid")
        if continue_on not in ("own", "score"):
            raise ValueError(f"continue_on must be 'own' or 'score', got {continue_on!r}")
        if not (isinstance(verifier_weight, (int, float)) and 0.0 <= verifier_weight <= 1.0):
            raise ValueError(f"verifier_weight must be a number in [0, 1], got {verifier_weight!r}")
        if num_envs is not None and (int(num_envs) != num_envs or num_envs < 1):
            raise ValueError(f"num_envs must be a positive integer or None, got {num_envs!r}")
        self.camera = camera
        self.policy = policy
        self.scorer = scorer
        self.env_options = dict(env_options or {})
        self.select_threshold = float(select_threshold)
        self.continue_score = float(continue_score)
        self.continue_on = continue_on
        self.merge_iou = float(merge_iou)
        self.rounds = int(rounds)
        self.min_score = float(min_score)
        self.num_envs = None if num_envs is None else int(num_envs)
        self.crop_grid = check_crop_grid(crop_grid)
        self.skip_idle = bool(skip_idle)
        self.refiner = refiner
        self.accept_timeouts = None if accept_timeouts is None else float(accept_timeouts)
        self.retry_timeouts = bool(retry_timeouts)
        self.mirror_scores = bool(mirror_scores)
        self.verifier = verifier
        self.verifier_weight = float(verifier_weight)
        self.grid = grid
        self.search = bool(search)
        self.device = torch.device(device)
        if crop_backend == "auto":
            crop_backend = DETECT_CROP_BACKEND if self.device.type == "cpu" else self.env_options.get("crop_backend", "kornia")
        if crop_backend not in CROP_BACKENDS:
            raise ValueError(f"crop_backend must be 'auto' or one of {CROP_BACKENDS}, got {crop_backend!r}")
        if crop_backend == "opencv" and self.device.type != "cpu":
            raise ValueError(f"crop_backend 'opencv' runs on the CPU only, got device {device!r}")
        self.crop_backend = crop_backend
        self._iou_camera = camera.to("cpu", torch.float64)
        self.net_evals = 0  # policy and classifier forward passes (per crop) so far
        self.network: torch.nn.Module | None = None  # the agent's network (from_checkpoint)
        # the greedy policy's Q-values of a dict of observation entries (from_checkpoint: Agent.greedy_values); when
        # set, runs are searched by BoxSearchEnv.search instead of run_pairs with ``policy``
        self.values: Callable[[dict], Tensor] | None = None
        self.config: dict = {}
        self.settings: dict = {}  # what for_agent chose (refiner, verifier, proposals, ...)
        # the last batch's environment and what it was built for: the next batch of the same size (a camera's next
        # frame) is searched in it, its images replaced (every round of a batch searches in one environment)
        self._last_env: tuple[tuple, OmniDetectionEnv] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, camera, *, device: str | torch.device = "cpu",
                        max_steps: int | None = None, start_rings: str | tuple[float, ...] | None = "auto",
                        trigger_bias: float = 0.0, **kwargs) -> "Detector":
        """The agent of a training recipe's ``checkpoint.pt`` with its crop and episode settings
        (``max_steps``: another limit on each run's steps than the one it was trained with;
        ``start_rings``: the start distances, metres, of the rings of starts searched: ``"auto"``
        :func:`detect_start_rings` of the agent's, None the agent's own; ``trigger_bias``: added to
        the trigger's Q-value before each greedy choice, :meth:`omnidrl.agent.Agent.greedy_values`).

        Raises :class:`FileNotFoundError` for a missing file and :class:`ValueError` naming the
        file for one that is not a weights-only checkpoint, was trained on another environment,
        or whose network does not fit its own configuration.
        """
        from .agent import Agent, check_trigger_bias, checkpoint_config
        from .checkpoint import load_checkpoint
        from .envs.factory import env_options

        trigger_bias = check_trigger_bias(trigger_bias)  # before the file is read
        state = load_checkpoint(path)
        kind = (state.get("run") or {}).get("env")
        if kind != "omni":
            raise ValueError(f"{path}: the agent was trained on the {kind!r} environment (pixel boxes); detection needs a "
                             "world-box agent trained on the 'omni' environment (multitask_ddqn.py, ddqn.py)")
        options = env_options(checkpoint_config(state, path))
        if max_steps is not None:
            if int(max_steps) != max_steps or max_steps < 1:
                raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
            options["max_steps"] = int(max_steps)
        if start_rings == "auto":
            options["start_rho"] = detect_start_rings(options.get("start_rho", 1.0))
        elif start_rings is not None:
            rings = tuple(float(r) for r in start_rings)
            if not rings or not all(math.isfinite(r) and r > 0 for r in rings):
                raise ValueError(f"start_rings must be positive distances (metres), 'auto' or None, got {start_rings!r}")
            options["start_rho"] = rings
        detector = cls(camera, None, None, env_options=options, device=device, **kwargs)
        probe = detector._env(torch.zeros(1, 3, camera.height, camera.width, dtype=torch.uint8))
        agent, _ = Agent.load(path, probe, device=detector.device)
        agent.eval()
        # the actor's greedy step as a plain function (the same actions, without a TensorDict module's bookkeeping)
        detector.policy, detector.scorer, detector.network = agent.greedy(trigger_bias), agent.scorer(), agent.network
        detector.values = agent.greedy_values(trigger_bias)  # the search then runs without TensorDicts (BoxSearchEnv.search)
        detector.config = {"run": state["run"], "config": state["config"], "network": state["network"]["class"]}
        return detector

    @classmethod
    def for_agent(cls, camera, checkpoint: str | os.PathLike | None = None, *, device: str | torch.device = "cpu",
                  refiner=_UNSET, verifier=_UNSET, proposals: str | None = None, verifier_weight: float | None = None,
                  max_steps: int | None = DETECT_MAX_STEPS, mirror: bool = False, **kwargs) -> "Detector":
        """The detector ``recipes/detect.py`` builds for ``checkpoint`` (a file or a shipped agent's name;
        None: the default agent) when given no option but its frames: each run limited to
        :data:`DETECT_MAX_STEPS` steps, and for a shipped agent its refiner, verifier and the settings
        its :data:`~omnidrl.pretrained.PRETRAINED` entry names under ``"detect"`` (for ``catadioptric``:
        refined grid boxes scored by its classifier and the ceiling verifier).

        Each argument given replaces its setting, as an option does in the recipe: ``refiner`` and
        ``verifier`` (not given: the agent's setting, else ``"auto"``) are ``"auto"`` (the one shipped with a
        shipped agent, none for a user's own), ``"none"`` or None, a file or shipped name, or a loaded
        :class:`~omnidrl.refine.Refiner` /
        :class:`~omnidrl.verify.Verifier`; ``proposals`` ``"agent"`` (the agent's search), ``"grid"``
        (:class:`GridProposals` only; pass ``grid=`` for other rings) or ``"both"``; ``mirror``
        test-time mirroring of the refiner and verifier (and ``mirror_scores``); the rest as
        :meth:`from_checkpoint` and the constructor take them. The settings it applied are in
        ``detector.settings`` (the refiner's and verifier's files). Errors as :meth:`from_checkpoint`'s, and
        a ``ValueError`` for a verifier weight without a verifier or grid proposals without a refiner.
        """
        from .pretrained import _companion_file, detect_settings, load_refiner, load_verifier, resolve_checkpoint

        path = resolve_checkpoint(checkpoint)
        own = detect_settings(checkpoint)
        settings = {"refiner": refiner if refiner is not _UNSET else own.get("refiner", "auto"),
                    "verifier": verifier if verifier is not _UNSET else own.get("verifier", "auto"),
                    "proposals": proposals if proposals is not None else own.get("proposals", "agent")}
        if settings["proposals"] not in ("agent", "grid", "both"):
            raise ValueError(f"proposals must be 'agent', 'grid' or 'both', got {settings['proposals']!r}")
        loaded = {}
        for kind, load in (("refiner", load_refiner), ("verifier", load_verifier)):  # a name or file is read, an object kept
            loaded[kind] = settings[kind]
            if loaded[kind] is None or isinstance(loaded[kind], (str, os.PathLike)):
                try:
                    file = _companion_file(loaded[kind], path, kind)
                    settings[kind] = None if file is None else str(file)
                    loaded[kind] = load(file, device=device, mirror=mirror)
                except (FileNotFoundError, ValueError) as exc:  # the error names the argument, then the file
                    raise type(exc)(f"{kind}: {exc}") from None
        refiner, verifier = loaded["refiner"], loaded["verifier"]
        if verifier is None:
            if verifier_weight is not None and verifier_weight != 1.0:
                raise ValueError(f"verifier_weight {verifier_weight} weighs a verifier's score, and this detector has none")
            verifier_weight = 1.0
        elif verifier_weight is None:
            verifier_weight = own.get("verifier_weight", 1.0)
        if settings["proposals"] != "agent":
            if refiner is None:
                raise ValueError(f"proposals {settings['proposals']!r}: grid boxes are refined where they lie: they need a refiner")
            kwargs.setdefault("grid", GridProposals())
        kwargs.setdefault("search", settings["proposals"] != "grid")
        kwargs.setdefault("mirror_scores", mirror)
        detector = cls.from_checkpoint(path, camera, device=device, max_steps=max_steps, refiner=refiner, verifier=verifier,
                                       verifier_weight=verifier_weight, **kwargs)
        detector.settings = {**{k: v if isinstance(v, (str, type(None))) else type(v).__name__ for k, v in settings.items()},
                             "verifier_weight": verifier_weight, "max_steps": max_steps,
                             "trigger_bias": float(kwargs.get("trigger_bias", 0.0))}
        return detector

    # ------------------------------------------------------------------ pieces
    def _env(self, frames: Tensor) -> OmniDetectionEnv:
        b = frames.shape[0]
        options = {**self.env_options, "crop_backend": self.crop_backend}
        return OmniDetectionEnv(
            self.camera, frames, torch.zeros(b, 1, 5), torch.zeros(b, 1, dtype=torch.bool), mode="eval",
            num_envs=self.num_envs or detect_slots(b), device=self.device, crop_grid=self.crop_grid, share_images=True,
            crop_bounds=False, **options,
        )

    def _pairs(self, scores: Tensor, first_round: bool) -> Tensor:
        """(image, start) pairs to run, from start scores (B, K)."""
        b, k = scores.shape
        if self.scorer is None:
            keep = torch.ones(b, k, dtype=torch.bool)
        else:
            keep = scores >= self.select_threshold
            if first_round:
                keep[torch.arange(b), scores.argmax(1)] = True
        img, start = keep.nonzero(as_tuple=True)
        return torch.stack((img, start), -1)

    def _search(self, env, pairs: Tensor, boxes: Tensor | None = None) -> dict[str, Tensor]:
        """The runs from ``pairs`` (from ``boxes`` when given), their steps counted in :attr:`net_evals`."""
        if self.values is not None and self.skip_idle:
            res = env.search(self.values, pairs, boxes)
        else:
            res = run_pairs(env, self.policy, pairs, skip_idle=self.skip_idle, boxes=boxes)
        self.net_evals += int(res["steps"].sum())
        return res

    def _refine(self, env, boxes: Tensor, images: Tensor) -> Tensor:
        """``boxes`` (n, D) of frames ``images`` (n,) through the refiner, its passes counted in :attr:`net_evals`."""
        self.net_evals += boxes.shape[0] * getattr(self.refiner, "passes", self.refiner.iterations)
        return self.refiner.refine(env, boxes.to(env.device), images.to(env.device), images=env.crop_images()).cpu()

    def _start_scores(self, env: OmniDetectionEnv, images: Tensor) -> Tensor:
        """P(pedestrian) (M, K) of the K test starts of frames ``images`` (M,): the crops a reset observes there, all
        in one call (:func:`~omnidrl.evaluation.score_starts` gives the same through the env's resets)."""
        k = env.num_starts
        if self.scorer is None:
            return torch.zeros(images.numel(), k)
        td = TensorDict({"pixels": env.start_pixels(images)}, batch_size=[images.numel() * k], device=env.device)
        return self._scorer(td).reshape(images.numel(), k).float().cpu()

    def _scorer(self, td: TensorDictBase) -> Tensor:
        """The classifier's P(pedestrian) of crops ``td["pixels"]`` (averaged with their mirror images' when
        :attr:`mirror_scores`), its passes counted in :attr:`net_evals`."""
        self.net_evals += td.shape[0] * (2 if self.mirror_scores else 1)
        score = self.scorer(td).reshape(-1).float()
        if self.mirror_scores:
            flipped = td.clone(False)
            flipped["pixels"] = td["pixels"].flip(-1)
            score = (score + self.scorer(flipped).reshape(-1).float()) / 2
        return score

    def _proposal_scores(self, env: OmniDetectionEnv, boxes: Tensor, images: Tensor, confidence: Tensor,
                         need_own: bool = True) -> tuple[Tensor, Tensor]:
        """The scores (n,) the proposals ``boxes`` are reported with, and their own scores (n,): the classifier's
        P(pedestrian) of their crops (the trigger's confidence through a sigmoid without a classifier), which
        a verifier replaces (``verifier_weight`` 1) or is blended with. With a verifier alone, the own scores are
        measured only when ``need_own`` (else the reported scores stand in for them)."""
        w = self.verifier_weight if self.verifier is not None else 0.0
        own = None
        if w < 1.0 or need_own:
            if self.scorer is None:
                own = torch.sigmoid(confidence.nan_to_num(0.0))
            else:
                own = box_scores(env, self._scorer, boxes, images, chunk=max(boxes.shape[0], 1))  # one call, as ever
            if w == 0.0:
                return own, own
        self.net_evals += boxes.shape[0] * self.verifier.passes
        verified = self.verifier.score(env, boxes.to(env.device), images.to(env.device), images=env.crop_images(),
                                       chunk=max(boxes.shape[0], 1))
        score = blend_scores(own, verified, w)
        return score, (score if own is None else own)

    def _overlaps(self, boxes: Tensor, rects: Tensor, areas: Tensor, images: Tensor, rank: Tensor, cand: Tensor,
                  pool: Tensor, kept_boxes: list[list[Tensor]], kept_rects: list[list[Tensor]],
                  kept_areas: list[list[Tensor]]) -> dict[int, list[tuple[int, float]]]:
        """For each proposal i of ``cand`` (indices into boxes (n, 5) float64 on frames ``images``, with their
        outline rectangles ``rects`` (pixels, a little wider than the outlines), region areas ``areas`` and ranks
        ``rank``), the IoUs with the proposals of ``pool`` ranked before it and with the detections kept in
        earlier rounds (as ``-1``) on its frame that may exceed :attr:`merge_iou`, measured in one call:
        ``{i: [(j, iou), ...]}``. Only pairs whose rectangles overlap by more than ``merge_iou`` times the larger
        region's area are measured: their IoU, at most the regions' intersection (inside the rectangles') over
        the larger region, cannot exceed it otherwise."""
        prior = [(img, box, rect, area) for img in images[cand].unique().tolist()
                 for box, rect, area in zip(kept_boxes[img], kept_rects[img], kept_areas[img])]
        pool_boxes = torch.cat([boxes[pool], *(box[None] for _, box, _, _ in prior)])
        pool_rects = torch.cat([rects[pool], *(rect[None] for _, _, rect, _ in prior)])
        pool_areas = torch.cat([areas[pool], *(area[None] for _, _, _, area in prior)])
        pool_images = torch.cat([images[pool], torch.tensor([p[0] for p in prior], dtype=images.dtype)])
        pool_rank = torch.cat([rank[pool], torch.full((len(prior),), -1, dtype=torch.long)])  # earlier rounds rank first
        pool_ids = torch.cat([pool, torch.full((len(prior),), -1, dtype=torch.long)])
        r = rects[cand]
        ix = torch.minimum(r[:, None, 2], pool_rects[None, :, 2]) - torch.maximum(r[:, None, 0], pool_rects[None, :, 0])
        iy = torch.minimum(r[:, None, 3], pool_rects[None, :, 3]) - torch.maximum(r[:, None, 1], pool_rects[None, :, 1])
        larger = torch.maximum(areas[cand][:, None], pool_areas[None, :])
        meet = ix.clamp_min(0) * iy.clamp_min(0) > self.merge_iou * larger
        pairs = meet & (images[cand][:, None] == pool_images[None, :]) & (pool_rank[None, :] < rank[cand][:, None])
        ii, jj = pairs.nonzero(as_tuple=True)
        out: dict[int, list[tuple[int, float]]] = {}
        if ii.numel():
            ious = box_iou(self._iou_camera, boxes[cand][ii], pool_boxes[jj])
            for i, j, iou in zip(cand[ii].tolist(), pool_ids[jj].tolist(), ious.tolist()):
                out.setdefault(i, []).append((j, iou))
        return out

    def _agent_proposals(self, env: OmniDetectionEnv, live: Tensor, r: int):
        """Round ``r``'s proposals of the agent on frames ``live``: the (refined) boxes (n, 5) of its runs that
        triggered (with ``accept_timeouts``, of every run), their frames (n,), the runs' final confidence (n,) and
        whether each triggered (n,); ``(None,) * 4`` when no start is run or nothing is proposed."""
        scores = self._start_scores(env, live)
        pairs = self._pairs(scores, first_round=r == 0)
        if pairs.numel() == 0:
            return (None,) * 4
        pairs[:, 0] = live[pairs[:, 0]]  # rows of the live frames -> frame indices
        res = self._search(env, pairs)
        if self.retry_timeouts and not bool(res["triggered"].all()):  # time-outs searched again from their refined box
            again = (~res["triggered"]).nonzero().flatten()
            second = self._search(env, pairs[again], self._refine(env, res["box"][again], pairs[again, 0]))
            for key in ("triggered", "box", "confidence"):
                res[key][again] = second[key]
        hit = res["triggered"] if self.accept_timeouts is None else torch.ones_like(res["triggered"])
        if not hit.any():
            return (None,) * 4
        boxes, images = res["box"][hit], pairs[hit, 0]
        if self.refiner is not None:  # the refined boxes are the proposals from here on
            boxes = self._refine(env, boxes, images)
        return boxes, images, res["confidence"][hit], res["triggered"][hit]

    def _grid_proposals(self, env: OmniDetectionEnv, live: Tensor) -> tuple[Tensor, Tensor]:
        """The :attr:`grid`'s boxes on every frame of ``live``, each refined :attr:`GridProposals.iterations` times:
        boxes (n, 5) and their frames (n,)."""
        grid = self.grid.boxes()
        boxes = grid.repeat(live.numel(), 1)
        images = live.repeat_interleave(grid.shape[0])
        refiner = copy.copy(self.refiner)
        refiner.iterations = self.grid.iterations
        self.net_evals += boxes.shape[0] * refiner.passes
        return refiner.refine(env, boxes.to(env.device), images.to(env.device), images=env.crop_images()).cpu(), images

    # ------------------------------------------------------------------ the search
    @torch.no_grad()
    def detect(self, frames: Tensor) -> list[list[Detection]]:
        """Detections of every frame of ``frames`` (B, 3, H, W) uint8, best score first."""
        if not isinstance(frames, Tensor) or frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[1] != 3:
            got = f"{frames.dtype} {tuple(frames.shape)}" if isinstance(frames, Tensor) else type(frames).__name__
            raise ValueError(f"frames must be a uint8 tensor (B, 3, H, W), got {got}")
        if tuple(frames.shape[-2:]) != (self.camera.height, self.camera.width):
            raise FrameError(
                f"frames are {frames.shape[-1]}x{frames.shape[-2]} pixels but the calibration is for "
                f"{self.camera.width}x{self.camera.height}"
            )
        b = frames.shape[0]
        key = (tuple(frames.shape), id(self.camera), self.crop_backend, self.num_envs, self.crop_grid, repr(self.env_options),
               str(self.device))
        if self._last_env is not None and self._last_env[0] == key:  # frame after frame: the last environment, new images
            env = self._last_env[1]
            env.replace_images(frames.to(env.device))
        else:  # frames copied: they are blacked out in place, and OpenCV reads them channels-last
            env = self._env(frames.clone(memory_format=torch.channels_last))
            self._last_env = (key, env)
        found: list[list[Detection]] = [[] for _ in range(b)]
        kept_boxes: list[list[Tensor]] = [[] for _ in range(b)]
        kept_rects: list[list[Tensor]] = [[] for _ in range(b)]
        kept_areas: list[list[Tensor]] = [[] for _ in range(b)]
        active = torch.ones(b, dtype=torch.bool)  # frames still searched: the last round found someone new there
        rounds = self.rounds if self.search else 1  # the grid alone is proposed once
        for r in range(rounds):
            live = active.nonzero().flatten()
            boxes, images, confidence, triggered = self._agent_proposals(env, live, r) if self.search else (None,) * 4
            if r == 0 and self.grid is not None:  # the grid's refined boxes join the first round's proposals
                g_boxes, g_images = self._grid_proposals(env, live)
                g_conf, g_trig = torch.full((g_boxes.shape[0],), math.nan), torch.ones(g_boxes.shape[0], dtype=torch.bool)
                if boxes is None:
                    boxes, images, confidence, triggered = g_boxes, g_images, g_conf, g_trig
                else:
                    boxes, images = torch.cat((boxes, g_boxes)), torch.cat((images, g_images))
                    confidence, triggered = torch.cat((confidence, g_conf)), torch.cat((triggered, g_trig))
            if boxes is None or boxes.shape[0] == 0:
                break
            # the own scores decide whether a frame is searched again: not needed in the last round
            last = r + 1 >= rounds
            score, own = self._proposal_scores(env, boxes, images, confidence, need_own=self.continue_on == "own" and not last)
            if self.continue_on == "score":
                own = score
            if self.accept_timeouts is not None:  # the time-outs scoring below the bar are no proposals
                keep = triggered | (score >= self.accept_timeouts)
                boxes, images, score, own = boxes[keep], images[keep], score[keep], own[keep]
                if not keep.any():
                    break
            active = torch.zeros(b, dtype=torch.bool)
            boxes64 = boxes.to(torch.float64)
            outlines = box_outline(self._iou_camera, boxes64)  # (n, V, 2) pixels
            rects = torch.cat((outlines.amin(1) - 2.0, outlines.amax(1) + 2.0), -1)  # (n, 4) u0, v0, u1, v1
            order = torch.argsort(-score, stable=True)
            rank = torch.empty_like(order)
            rank[order] = torch.arange(order.numel())
            areas = box_outline_area(self._iou_camera, boxes64)  # the areas box_iou divides by
            kept_now: dict[int, Detection] = {}
            earlier = ([list(x) for x in kept_boxes], [list(x) for x in kept_rects], [list(x) for x in kept_areas])  # rounds before
            # greedy merging, best first: each proposal is measured against the detections kept before it, a chunk of
            # proposals in one call (against the kept ones and the chunk's own better-ranked members)
            overlaps: dict[int, list[tuple[int, float]]] = {}
            for k, i in enumerate(order.tolist()):
                if k % MERGE_CHUNK == 0:
                    cand = order[k : k + MERGE_CHUNK]
                    pool = torch.cat((torch.tensor(list(kept_now), dtype=torch.long), cand))
                    overlaps = self._overlaps(boxes64, rects, areas, images, rank, cand, pool, *earlier)
                s = float(score[i])
                if s < self.min_score:
                    continue
                img, box = int(images[i]), boxes64[i]
                dup = [(iou, j) for j, iou in overlaps.get(i, ()) if (j < 0 or j in kept_now) and iou > self.merge_iou]
                if dup:  # a duplicate of a detection kept before (j < 0: an earlier round's)
                    j = max(dup)[1]
                    if j >= 0:  # the detection kept this round it overlaps most: one more run ended there
                        kept_now[j].runs += 1
                    continue
                outline = outlines[i].numpy()
                kept_now[i] = Detection(tuple(float(v) for v in box), s, np.concatenate((outline, outline[:1])), r)
                kept_boxes[img].append(box)
                kept_rects[img].append(rects[i])
                kept_areas[img].append(areas[i])
                found[img].append(kept_now[i])
                active[img] |= float(own[i]) >= self.continue_score  # someone new
                if not last:  # inhibition of return: the next round does not see this person
                    env.black_out(img, box_mask_windowed(self._iou_camera, box))
            if not active.any():
                break
        for dets in found:
            dets.sort(key=lambda d: -d.score)
        return found


# ---------------------------------------------------------------------- frames
def _frame_tensor(bgr: np.ndarray) -> Tensor:
    import cv2

    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    elif bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).contiguous()


def read_frames(source: str | os.PathLike) -> Iterator[tuple[str, Tensor | FrameError]]:
    """Frames ``(name, (3, H, W) uint8 RGB)`` of an image file, a folder of images (sorted by
    name), a video file, a camera (``"0"``, ``"1"``, ...: OpenCV's device index) or a stream
    URL OpenCV opens (``rtsp://``, ``http://``, ...); video and live frames are named
    ``<source>#<index>``. A live source is read until it ends (Ctrl-C stops the caller).

    An image that cannot be read (missing, truncated, not an image) comes as
    ``(name, FrameError)`` in its place, so a caller can report it and go on with the others.
    Images are decoded as datasets decode them (:func:`omnidrl.io.decode_image`: 8 bits, 16-bit
    files by value // 256, EXIF orientation ignored).

    Raises :class:`FileNotFoundError` for a missing path and :class:`FrameError` for a
    folder without images or a video with no readable frame (checked before the first frame
    is yielded).
    """
    import cv2

    text = str(source)
    if text.isdigit() or "://" in text:  # a camera or a stream
        capture = cv2.VideoCapture(int(text) if text.isdigit() else text)
        ok, first = capture.read() if capture.isOpened() else (False, None)
        if not ok or first is None:
            capture.release()
            raise FrameError(f"{text}: OpenCV could not read a frame from this camera or stream")
        return _read_video(text, capture, first)
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"input not found: {path}")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not files:
            raise FrameError(f"{path}: no image files ({', '.join(IMAGE_SUFFIXES)}) in this folder")
        return _read_images(files)
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return _read_images([path])
    capture = cv2.VideoCapture(str(path))
    ok, first = capture.read() if capture.isOpened() else (False, None)
    if not ok or first is None:
        capture.release()
        kind = "video" if path.suffix.lower() in VIDEO_SUFFIXES else "image or video"
        raise FrameError(f"{path}: not a readable {kind} (OpenCV could not decode a single frame)")
    return _read_video(path, capture, first)


def _read_images(files: list[Path]) -> Iterator[tuple[str, Tensor | FrameError]]:
    from .io import decode_image

    for f in files:
        try:
            yield str(f), decode_image(f.read_bytes(), str(f))
        except (OSError, ValueError) as exc:
            yield str(f), FrameError(str(exc) if str(f) in str(exc) else f"{f}: {exc}")


def _read_video(path, capture, first: np.ndarray) -> Iterator[tuple[str, Tensor]]:
    try:
        frame, index = first, 0
        while frame is not None:
            yield f"{path}#{index}", _frame_tensor(frame)
            ok, frame = capture.read()
            frame = frame if ok else None
            index += 1
    finally:
        capture.release()


# ---------------------------------------------------------------------- outputs
def coco_results(frames: list[dict]) -> dict:
    """A COCO-format results document of detection lines (``detections.jsonl``'s, in the input's pixels).

    ``images`` lists each frame (``id`` = its frame index, ``file_name`` its source);
    ``annotations`` each detection: ``bbox`` ``[x, y, w, h]`` enclosing its outline,
    ``segmentation`` the outline as one polygon, ``area`` the polygon's, ``score``,
    ``category_id`` 1 (person), and beyond COCO's fields ``rbox`` (the enclosing rotated box)
    and ``world`` (the floor position and box in metres: ``x, y, rho, beta, z, width, height``).
    """
    from .rbox import polygon_area

    images, annotations = [], []
    for line in frames:
        images.append({"id": line["frame"], "file_name": line["source"]})
        for d in line["detections"]:
            outline = np.asarray(d["outline"], dtype=np.float64)
            lo, hi = outline.min(0), outline.max(0)
            annotations.append({
                "id": len(annotations) + 1, "image_id": line["frame"], "category_id": 1, "score": d["score"],
                "bbox": [round(float(v), 2) for v in (lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1])],
                "segmentation": [[round(float(v), 2) for v in outline.reshape(-1)]],
                "area": round(polygon_area(outline), 2), "iscrowd": 0, "rbox": d["rbox"],
                "world": {k: d[k] for k in ("x", "y", "rho", "beta", "z", "width", "height")},
            })
    return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}


def draw_detections(image: Tensor, detections: list[dict], camera=None, scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """A BGR picture of a frame (3, H, W) uint8 RGB with each detection's outline, score and, with
    ``camera`` (the searched camera; ``scale`` maps its pixels to the frame's), its floor position."""
    import cv2

    bgr = np.ascontiguousarray(image.permute(1, 2, 0).cpu().numpy()[..., ::-1])
    thick = max(1, round(bgr.shape[0] / 320))
    for d in detections:
        outline = np.round(np.asarray(d["outline"])).astype(np.int32)
        cv2.polylines(bgr, [outline], True, (40, 40, 230), thick, cv2.LINE_AA)
        x, y = outline.min(0)
        cv2.putText(bgr, f"{d['score']:.2f}", (int(x), int(y) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick, (40, 40, 230), thick)
        if camera is not None:
            foot = torch.tensor([d["x"], d["y"], d["z"]], dtype=torch.float64)
            u, v = camera.to("cpu", torch.float64).project_world(foot).tolist()
            centre = (int(round((u + 0.5) / scale[0] - 0.5)), int(round((v + 0.5) / scale[1] - 0.5)))
            cv2.circle(bgr, centre, 2 * thick, (40, 200, 240), -1, cv2.LINE_AA)
    return bgr
