"""The machinery shared by the box-search environments: specs, episodes, rewards, starts.

A box-search environment holds ``N`` image slots (``batch_size=[N]``). Each slot shows one
image and one box; the agent moves the box with eight moves and ends the search with a
trigger (Caicedo & Lazebnik's formulation, which the paper follows):

- a move's reward is the sign of the IoU change with the target person
  (+1 better, −1 worse, 0 unchanged);
- the trigger's reward is ``+trigger_reward`` when IoU ≥ ``iou_threshold``, else
  ``−trigger_reward`` (τ = 0.6 and η = 10 by default, see the project's paper notes);
  ``reward_iou`` can set a stricter IoU for that reward alone (a training margin: a
  detection is still judged correct at τ);
- the target is the person the current box overlaps most (re-chosen after every move);
- an episode ends on the trigger (``terminated``) or after ``max_steps`` steps
  (``truncated``). With ``continue_after_trigger`` a correct trigger instead marks that
  person as found (inhibition of return: found people are no longer targets and their
  region is blacked out in the image); every trigger restarts the box from a start, and
  the episode goes on until every person is found.
- with ``no_undo``, a move may not reverse the last move applied (ρ+ right after ρ−, and so
  on; :attr:`BoxSearchEnv.inverse_actions`): a greedy agent cannot then swing between two
  boxes beside a person until it runs out of steps, and must trigger or try another move.
  The allowed actions are in the observation's ``action_mask``, which TorchRL's
  ``QValueActor(action_mask_key="action_mask")`` respects; a forbidden move is refused
  (the box stays, reward 0), like a move out of bounds.

Subclasses define the box parameterisation: how actions move a box, the IoU, the crop,
and the start boxes. Observations (all in the root of the TensorDict):

``pixels`` uint8 (N, 3, S, S)
    the crop the network sees.
``box`` float32 (N, D)
    the current box (D = 5 for world boxes, 4 for pixel rectangles).
``iou`` float32 (N, 1), ``target_box`` float32 (N, D)
    IoU with, and box of, the target person (0 and the first person when none overlaps).
``person_coverage`` float32 (N, 1)
    the largest fraction of any (unfound) person's region that lies inside the box: the
    privileged label source of the classification branch, not meant as a network input.
``crop_bounds`` float32 (N, 4), unless ``crop_bounds=False``
    the pixel rectangle (u0, v0, u1, v1) the crop was taken from (for loggers).
``image_index`` int64 (N,), ``start_index`` int64 (N,), ``step_count`` int64 (N, 1)
    which dataset image, which start box, and how many actions so far.
``action_history`` float32 (N, 9 · L), optional
    the last L actions, one-hot, newest first.
``box_features`` float32 (N, F), optional
    the box normalised to roughly [−1, 1] (subclass-defined).
``action_mask`` bool (N, 9), with ``no_undo``
    the actions allowed next (all but the reverse of the last move applied).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

__all__ = ["BoxSearchEnv", "CROP_BACKENDS", "NUM_ACTIONS", "TRIGGER", "crop_rectangles", "sample_grid"]

NUM_ACTIONS = 9
TRIGGER = 8


def _check_images(images: Tensor, gt_boxes: Tensor, gt_valid: Tensor, box_dim: int) -> None:
    if not isinstance(images, Tensor) or images.ndim != 4 or images.shape[1] != 3 or images.dtype != torch.uint8:
        raise ValueError(f"images must be a uint8 tensor (M, 3, H, W), got {getattr(images, 'dtype', type(images))} {tuple(getattr(images, 'shape', ()))}")
    m = images.shape[0]
    if m == 0:
        raise ValueError("images is empty: the environment needs at least one image")
    if gt_boxes.ndim != 3 or gt_boxes.shape[0] != m or gt_boxes.shape[2] != box_dim:
        raise ValueError(f"gt_boxes must have shape ({m}, P, {box_dim}), got {tuple(gt_boxes.shape)}")
    if gt_valid.shape != gt_boxes.shape[:2] or gt_valid.dtype != torch.bool:
        raise ValueError(f"gt_valid must be a bool tensor of shape {tuple(gt_boxes.shape[:2])}, got {gt_valid.dtype} {tuple(gt_valid.shape)}")
    if not torch.isfinite(gt_boxes[gt_valid]).all():
        raise ValueError("gt_boxes holds non-finite values")


class BoxSearchEnv(EnvBase):
    """Base class of batched box-search environments (see the module docstring).

    Args:
        images: (M, 3, H, W) uint8 images of the dataset (kept on ``device``).
        gt_boxes: (M, P, D) ground-truth boxes, padded; ``gt_valid`` (M, P) marks real ones.
        num_envs: N, the batch size.
        crop_size: S, the side of the square crop (224 in the paper, 84 for CPU presets).
        mode: ``"train"`` draws a random image and a random start at each reset;
            ``"eval"`` walks (image, start) pairs in order (all of them, image-major, or
            those given to :meth:`set_eval_pairs`), cycling when they run out.
        train_start: ``"random"`` (uniform boxes), ``"test"`` (a jittered test start) or
            ``"mixed"`` (a quarter random boxes, the rest jittered test starts).
        positive_start_prob: the chance that a jittered test start is drawn among those
            holding at least ``positive_start_coverage`` of a person's region (when the
            image has any, judged on the unjittered start), as the classifier's choice does at
            test time; otherwise any.
        history_length: L, the number of past actions in ``action_history`` (0: none).
        box_features: whether to add ``box_features`` to the observation.
        step_fraction: α, the size of a move relative to the box (0.2).
        iou_threshold: τ; trigger_reward: η; max_steps: the truncation limit.
        reward_iou: the IoU from which a trigger earns ``+trigger_reward`` (None: τ); τ
            still judges a detection and marks a person found.
        continue_after_trigger: inhibition of return (see the module docstring).
        no_undo: forbid reversing the last move (see the module docstring).
        crop_backend: how crops are resampled: ``"kornia"`` (kornia's ``remap``) or
            ``"torch"`` (``grid_sample``), which give the same numbers, or ``"opencv"``
            (``cv2.remap``: CPU only, faster, a fraction of a grey level from them on average; with
            ``share_images`` the crops read a channels-last uint8 copy of the images and are
            uint8 themselves). See :func:`sample_grid`.
        share_images: crop every slot from one copy of its dataset image (float, or uint8 for
            the ``"opencv"`` backend) instead of a copy per slot made at each reset (the same
            crops; for a few images, as a detector searches, the resets then cost nothing). Not
            with ``continue_after_trigger``, whose inhibition of return changes a slot's own copy.
        crop_bounds: observe ``crop_bounds``, the pixel rectangle each crop covers (for loggers;
            False spares a detector its cost).
        device, seed: where tensors live; the seed of the env's own generator.
    """

    box_dim: int = 5
    action_names: tuple[str, ...] = ()
    inverse_actions: tuple[int, ...] = (-1,) * NUM_ACTIONS  # the move reversing each action (-1: none)

    def __init__(
        self,
        images: Tensor,
        gt_boxes: Tensor,
        gt_valid: Tensor,
        *,
        num_envs: int = 1,
        crop_size: int = 84,
        mode: str = "train",
        train_start: str = "mixed",
        history_length: int = 0,
        box_features: bool = False,
        step_fraction: float = 0.2,
        iou_threshold: float = 0.6,
        trigger_reward: float = 10.0,
        reward_iou: float | None = None,
        max_steps: int = 100,
        continue_after_trigger: bool = False,
        no_undo: bool = False,
        crop_backend: str = "kornia",
        share_images: bool = False,
        crop_bounds: bool = True,
        positive_start_prob: float = 0.75,
        positive_start_coverage: float = 0.3,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        _check_images(images, gt_boxes, gt_valid, self.box_dim)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if crop_size < 8:
            raise ValueError(f"crop_size must be >= 8, got {crop_size}")
        if mode not in ("train", "eval"):
            raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
        if train_start not in ("random", "test", "mixed"):
            raise ValueError(f"train_start must be 'random', 'test' or 'mixed', got {train_start!r}")
        if not 0 < step_fraction < 1:
            raise ValueError(f"step_fraction must be in (0, 1), got {step_fraction}")
        if not 0 < iou_threshold <= 1:
            raise ValueError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
        if reward_iou is not None and not 0 < reward_iou <= 1:
            raise ValueError(f"reward_iou must be in (0, 1] or None, got {reward_iou}")
        _check_backend(crop_backend)
        if crop_backend == "opencv" and torch.device(device).type != "cpu":
            raise ValueError(f"crop_backend 'opencv' runs on the CPU only, got device {device!r}")
        if max_steps < 1 or history_length < 0:
            raise ValueError(f"max_steps must be >= 1 and history_length >= 0, got {max_steps}, {history_length}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.data_images = images.to(self.device)
        self.data_boxes = gt_boxes.to(self.device, torch.float32)
        self.data_valid = gt_valid.to(self.device)
        self.num_envs = num_envs
        self.crop_size = crop_size
        self.mode = mode
        self.train_start = train_start
        self.history_length = history_length
        self.use_box_features = box_features
        self.step_fraction = step_fraction
        self.iou_threshold = iou_threshold
        self.trigger_reward = trigger_reward
        self.reward_iou = iou_threshold if reward_iou is None else float(reward_iou)
        self.max_steps = max_steps
        self.continue_after_trigger = continue_after_trigger
        self.no_undo = bool(no_undo)
        self.crop_backend = crop_backend
        self.observe_bounds = bool(crop_bounds)
        if not 0 <= positive_start_prob <= 1 or not 0 < positive_start_coverage <= 1:
            raise ValueError(f"positive_start_prob must be in [0, 1] and positive_start_coverage in (0, 1], got {positive_start_prob}, {positive_start_coverage}")
        self.positive_start_prob = positive_start_prob
        self.positive_start_coverage = positive_start_coverage
        self.rng = torch.Generator(device="cpu")
        self.rng.manual_seed(0 if seed is None else seed)
        self._eval_counter = 0
        self._eval_pairs: Tensor | None = None
        self._eval_boxes: Tensor | None = None  # (Q, D) start boxes of the eval pairs, None: their test starts
        self._slot_pair = torch.zeros(num_envs, dtype=torch.long, device=self.device)  # each slot's eval pair
        self._start_target: tuple[Tensor, Tensor, Tensor] | None = None
        self._start_holds: tuple[float, Tensor] | None = None
        n, p = num_envs, gt_boxes.shape[1]
        h, w = images.shape[-2:]
        dev = self.device
        # per-slot state
        self.image_index = torch.zeros(n, dtype=torch.long, device=dev)
        self.start_index = torch.zeros(n, dtype=torch.long, device=dev)
        self.box = torch.zeros(n, self.box_dim, device=dev)
        self.step_count = torch.zeros(n, 1, dtype=torch.long, device=dev)
        self.history = torch.zeros(n, max(history_length, 1), NUM_ACTIONS, device=dev)
        self.found = torch.zeros(n, p, dtype=torch.bool, device=dev)
        self.last_move = torch.full((n,), -1, dtype=torch.long, device=dev)  # the last move applied (-1: none yet)
        self._inverse = torch.tensor(self.inverse_actions, dtype=torch.long, device=dev)
        # every slot's image is copied in at its first reset: uninitialised until then (a 640 x 640 float image is
        # 4.9 MB a slot, so zeroing them first would cost more than a detection batch's first round)
        self._images = torch.empty(n, 3, h, w, dtype=torch.uint8, device=dev)
        self._images_stale = torch.ones(n, dtype=torch.bool)  # slots whose uint8 copy lags images_float
        if share_images and continue_after_trigger:
            raise ValueError("share_images cannot be used with continue_after_trigger (inhibition of return edits each slot's image)")
        self.share_images = bool(share_images)
        # the images the crops read: with share_images one copy of the dataset's, float or (opencv) channels-last uint8;
        # otherwise each slot's float copy (channels-last for opencv, which then reads it in place)
        layout = torch.channels_last if crop_backend == "opencv" else torch.contiguous_format
        if not share_images:
            self._shared = None
        elif crop_backend == "opencv":
            self._shared = self.data_images.contiguous(memory_format=torch.channels_last)
        else:
            self._shared = self.data_images.to(torch.float32)
        self.images_float = torch.empty(n if not share_images else 0, 3, h, w, dtype=torch.float32,
                                        device=dev).contiguous(memory_format=layout)
        # slots whose observation nobody reads (a search with fewer runs left than slots): None or bool (N,); their
        # crops are not computed (zeros), everything else is
        self.idle: Tensor | None = None
        self._make_specs()

    @property
    def images(self) -> Tensor:
        """(N, 3, H, W) uint8: the image each slot holds, inhibited regions blacked out.

        A view for loggers and tests; the crops read ``images_float``. Slots reset since the
        last access are copied in on access, so resets pay for one image copy, not two.
        """
        if self._images_stale.any():
            for slot in self._images_stale.nonzero().flatten().tolist():
                self._images[slot].copy_(self.data_images[self.image_index[slot]])
            self._images_stale.zero_()
        return self._images

    def crop_images(self) -> Tensor:
        """(M, 3, H, W): the dataset's images as :meth:`crop` reads them with this environment's
        backend, blacked-out regions included: float32, or for ``"opencv"`` a channels-last uint8
        copy (the shared copy with ``share_images``, so nothing is copied)."""
        if self._shared is not None:
            return self._shared
        if self.crop_backend == "opencv":
            return self.data_images.contiguous(memory_format=torch.channels_last)
        return self.data_images.to(torch.float32)

    def replace_images(self, images: Tensor) -> None:
        """Put ``images`` (M, 3, H, W) uint8, of the dataset images' shape, in their place (copied in, and into the
        shared copy the crops read): a detector's next batch of frames in the same environment, whose specs, start
        boxes and projected start positions stay. For environments without people only (theirs belong to the
        images they came with); every slot reads the new images from its next reset on, and evaluation resets
        walk their (image, start) pairs from the first again."""
        if bool(self.data_valid.any()):
            raise ValueError("replace_images: this environment's people belong to its images; build a new environment")
        if not isinstance(images, Tensor) or images.dtype != torch.uint8 or images.shape != self.data_images.shape:
            got = f"{images.dtype} {tuple(images.shape)}" if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be uint8 {tuple(self.data_images.shape)} like the environment's, got {got}")
        self.data_images.copy_(images)
        if self._shared is not None and self._shared is not self.data_images:
            self._shared.copy_(images)
        self._images_stale[:] = True
        self._eval_counter = 0

    def black_out(self, image: int, mask: Tensor) -> None:
        """Black out the pixels ``mask`` (H, W) bool of dataset image ``image``, in place (its
        shared copy the crops read too, with ``share_images``): every observation from the next one on sees
        them black (without ``share_images``: every slot loaded with the image from its next
        reset on). The detector's inhibition of return between rounds, in one environment.
        """
        if not 0 <= int(image) < self.data_images.shape[0]:
            raise ValueError(f"image must be an index into the {self.data_images.shape[0]} images, got {image}")
        if mask.shape != self.data_images.shape[-2:] or mask.dtype != torch.bool:
            raise ValueError(f"mask must be bool {tuple(self.data_images.shape[-2:])}, got {mask.dtype} {tuple(mask.shape)}")
        mask = mask.to(self.device)
        rows, cols = mask.any(1).nonzero(), mask.any(0).nonzero()
        if rows.numel():  # only the window holding the mask is touched (a person is a few thousand pixels of a frame)
            window = (slice(None), slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
            part = mask[window[1:]]
            self.data_images[image][window].masked_fill_(part, 0)  # (h, w) broadcast over the channels
            if self._shared is not None and self._shared is not self.data_images:
                self._shared[image][window].masked_fill_(part, 0)
        self._images_stale |= (self.image_index == image).cpu()

    # ------------------------------------------------------------------ subclass hooks
    @property
    def num_starts(self) -> int:
        return self.test_starts().shape[0]

    def test_starts(self) -> Tensor:
        """(K, D) the evaluation start boxes."""
        raise NotImplementedError

    def random_boxes(self, n: int) -> Tensor:
        """(n, D) random training start boxes (drawn with ``self.rng``)."""
        raise NotImplementedError

    def apply_action(self, box: Tensor, action: Tensor, slots: Tensor | None = None) -> Tensor:
        """Boxes (n, ..., D) after move ``action`` (n, ...) (the trigger leaves them unchanged), kept
        valid; row i belongs to slot ``slots[i]`` (default: slot i)."""
        raise NotImplementedError

    def image_overlap(self, box: Tensor, image_idx: Tensor) -> tuple[Tensor, Tensor]:
        """IoU and person coverage (n, ..., P) of boxes (n, ..., D) with every person of the
        dataset images ``image_idx`` (n,); coverage is the fraction of the person's region inside the box."""
        raise NotImplementedError

    def pairwise_overlap(self, box: Tensor, slots: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`image_overlap` with the images the ``slots`` (n,) hold."""
        return self.image_overlap(box, self.image_index[slots])

    def start_holds(self) -> Tensor:
        """(M, K) bool: whether test start k holds at least ``positive_start_coverage`` of some
        person of dataset image m. Computed once (per coverage level) for every image."""
        key = self.positive_start_coverage
        if self._start_holds is None or self._start_holds[0] != key:
            starts = self.test_starts().to(self.device)
            parts = []
            for first in range(0, self.data_images.shape[0], 256):
                idx = torch.arange(first, min(first + 256, self.data_images.shape[0]), device=self.device)
                _, coverage = self.image_overlap(starts.expand(idx.numel(), *starts.shape), idx)  # (b, K, P)
                usable = self.data_valid[idx][:, None, :]
                parts.append(torch.where(usable, coverage, torch.zeros_like(coverage)).amax(-1) >= key)
            self._start_holds = (key, torch.cat(parts))
        return self._start_holds[1]

    def pairwise_iou(self, box: Tensor, slots: Tensor) -> Tensor:
        """IoU (len(slots), ..., P) of boxes (len(slots), ..., D) with every person of those slots' images."""
        return self.pairwise_overlap(box, slots)[0]

    def crop(self, box: Tensor, images: Tensor, slots: Tensor | None = None,
             image_idx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The crops (n, 3, S, S) of boxes (n, D) in images (n, 3, H, W), float in [0, 255] (uint8
        from the ``"opencv"`` backend on uint8 images, see :func:`as_pixels`), and their pixel
        bounds (n, 4) (None where the environment does not observe ``crop_bounds`` and the crop
        does not need them). With ``slots`` (n,), box ``i`` is cropped from ``images[slots[i]]``
        (see :func:`sample_grid`); ``image_idx`` (n,) names each box's dataset image
        (environments with one camera per image need it)."""
        raise NotImplementedError

    def _crop_observation(self, box: Tensor, images: Tensor, slots: Tensor | None, rows: Tensor) -> tuple[Tensor, Tensor | None]:
        """:meth:`crop` of the boxes (n, D) of the env slots ``rows`` (n,) for an observation (a subclass may
        reuse work it knows to be done)."""
        return self.crop(box, images, slots, self.image_index[rows])

    def normalise_box(self, box: Tensor) -> Tensor:
        """Box features (N, F) in roughly [−1, 1]."""
        raise NotImplementedError

    def inhibit(self, slots: Tensor, box: Tensor) -> None:
        """Black out the region of ``box`` (len(slots), D) in those slots' images."""
        raise NotImplementedError

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, s, d = self.num_envs, self.crop_size, self.box_dim
        shape = (n,)
        obs = {
            "pixels": Bounded(0, 255, shape=(n, 3, s, s), dtype=torch.uint8, device=self.device),
            "box": Unbounded(shape=(n, d), device=self.device),
            "iou": Bounded(0.0, 1.0, shape=(n, 1), device=self.device),
            "person_coverage": Bounded(0.0, 1.0, shape=(n, 1), device=self.device),
            "target_box": Unbounded(shape=(n, d), device=self.device),
            **({"crop_bounds": Unbounded(shape=(n, 4), device=self.device)} if self.observe_bounds else {}),
            "image_index": Unbounded(shape=shape, dtype=torch.long, device=self.device),
            "start_index": Unbounded(shape=shape, dtype=torch.long, device=self.device),
            "step_count": Unbounded(shape=(n, 1), dtype=torch.long, device=self.device),
        }
        if self.history_length:
            obs["action_history"] = Bounded(0.0, 1.0, shape=(n, NUM_ACTIONS * self.history_length), device=self.device)
        if self.use_box_features:
            f = self.normalise_box(self.box).shape[-1]
            obs["box_features"] = Unbounded(shape=(n, f), device=self.device)
        if self.no_undo:
            obs["action_mask"] = Categorical(2, shape=(n, NUM_ACTIONS), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(obs, shape=shape, device=self.device)
        self.action_spec = OneHot(NUM_ACTIONS, shape=(n, NUM_ACTIONS), device=self.device)
        self.reward_spec = Unbounded(shape=(n, 1), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            shape=shape,
            device=self.device,
        )

    # ------------------------------------------------------------------ the no-undo rule
    def _reverse_of_last(self, slots: Tensor | None = None) -> Tensor:
        """(n,) the move that would reverse each slot's last move (-1: none)."""
        last = self.last_move if slots is None else self.last_move[slots]
        return torch.where(last >= 0, self._inverse[last.clamp_min(0)], torch.full_like(last, -1))

    def action_mask(self, slots: Tensor | None = None) -> Tensor:
        """(n, 9) bool: the actions allowed next in ``slots`` (all slots by default); with
        ``no_undo``, every action but the reverse of the slot's last move."""
        n = self.num_envs if slots is None else slots.numel()
        mask = torch.ones(n, NUM_ACTIONS, dtype=torch.bool, device=self.device)
        if self.no_undo:
            inv = self._reverse_of_last(slots)
            rows = (inv >= 0).nonzero().flatten()
            mask[rows, inv[rows]] = False
        return mask

    # ------------------------------------------------------------------ per-slot views
    @property
    def gt_boxes(self) -> Tensor:
        """(N, P, D) the ground-truth boxes of each slot's image (padding where ``gt_valid`` is False)."""
        return self.data_boxes[self.image_index]

    @property
    def gt_valid(self) -> Tensor:
        """(N, P) bool: which of ``gt_boxes`` are real people."""
        return self.data_valid[self.image_index]

    # ------------------------------------------------------------------ helpers
    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))

    def _target(self, box: Tensor, slots: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """IoU (n,) with, and index (n,) of, the best-overlapping unfound person of each slot,
        and the largest coverage (n,) of any unfound person."""
        if not bool(self.data_valid.any()):  # no person anywhere (detection): what the overlaps would give, unmeasured
            zeros = torch.zeros(box.shape[0], device=box.device)
            return zeros, torch.zeros(box.shape[0], dtype=torch.long, device=box.device), zeros.clone()
        return self._target_from(*self.pairwise_overlap(box, slots), slots)

    def _target_from(self, iou: Tensor, coverage: Tensor, slots: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_target` from the slots' pairwise IoUs and coverages (n, P)."""
        usable = self.data_valid[self.image_index[slots]] & ~self.found[slots]
        iou = torch.where(usable, iou, torch.full_like(iou, -1.0))
        best, idx = iou.max(-1)
        coverage = torch.where(usable, coverage, torch.zeros_like(coverage)).amax(-1)
        return best.clamp_min(0.0), idx, coverage

    def _start_boxes(self, slots: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor] | None]:
        """Start boxes (n, D) of the slots and, when it was computed on the way, their :meth:`_target`."""
        n = slots.numel()
        starts = self.test_starts().to(self.device)
        if self.mode == "eval":
            if self._eval_boxes is not None:
                return self._eval_boxes[self._slot_pair[slots]], None
            return starts[self.start_index[slots]], None
        k = starts.shape[0]
        # most training episodes begin at a jittered test start that holds part of a person (as the
        # classifier's choice does at test time), the rest at any test start or (train_start "mixed": a
        # quarter; "random": all) at a random box. Whether a start holds someone is read off its
        # unjittered box (cached per image), so only the chosen box's overlap is computed here.
        holds = self.start_holds()[self.image_index[slots]]  # (n, K)
        weights = torch.where(holds.any(-1, keepdim=True), holds.to(torch.float32), torch.ones_like(holds, dtype=torch.float32))
        positive = torch.multinomial(weights.cpu(), 1, generator=self.rng).squeeze(-1)
        anywhere = torch.randint(0, k, (n,), generator=self.rng)
        pick_positive = torch.rand(n, generator=self.rng) < self.positive_start_prob
        choice = torch.where(pick_positive, positive, anywhere).to(self.device)
        self.start_index[slots] = choice
        box = self.jitter(starts[choice])
        if self.train_start == "random":
            box = self.random_boxes(n).to(self.device)
        elif self.train_start == "mixed":
            pick = (torch.rand(n, generator=self.rng) < 0.25).to(self.device)
            box = torch.where(pick[:, None], self.random_boxes(n).to(self.device), box)
        return box, self._target_from(*self.pairwise_overlap(box, slots), slots)

    def jitter(self, box: Tensor) -> Tensor:
        """Randomly perturbed copies of start boxes (n, D) (for training)."""
        return box

    def _observe(self, target: tuple[Tensor, Tensor, Tensor] | None = None, slots: Tensor | None = None) -> TensorDict:
        """The observation of the current boxes; ``target`` from :meth:`_target` if known.

        With ``slots``, only those slots are recomputed (a partial reset); the others keep
        the observation of the previous call.
        """
        every = slots is None
        idx_slots = torch.arange(self.num_envs, device=self.device) if every else slots
        box = self.box if every else self.box[slots]
        idle = None if self.idle is None else self.idle.to(self.device)[idx_slots]
        busy = None if idle is None or not idle.any() else (~idle).nonzero().flatten()  # None: every row is cropped
        rows = idx_slots if busy is None else idx_slots[busy]
        if self.share_images:  # each row reads its dataset image
            source, index = self._shared, self.image_index[rows]
        else:  # each row reads its slot's copy (all slots at once: the whole batch)
            source, index = self.images_float, None if every and busy is None else rows
        if busy is None:
            crops, bounds = self._crop_observation(box, source, index, rows)
            crops = as_pixels(crops)
        else:
            crops = torch.zeros(idx_slots.numel(), 3, self.crop_size, self.crop_size, dtype=torch.uint8, device=self.device)
            bounds = torch.zeros(idx_slots.numel(), 4, device=self.device) if self.observe_bounds else None
            if busy.numel():
                part, part_bounds = self._crop_observation(box[busy], source, index, rows)
                crops[busy] = as_pixels(part)
                if bounds is not None:
                    bounds[busy] = part_bounds.to(bounds.dtype)
        if target is None:
            target = self._target(box, idx_slots)
        iou, idx, coverage = target
        image_index = self.image_index[idx_slots]
        out = {
            "pixels": crops,
            "box": box.clone(),
            "iou": iou[:, None].to(torch.float32),
            "person_coverage": coverage[:, None].to(torch.float32),
            "target_box": self.data_boxes[image_index, idx],
            **({"crop_bounds": bounds.to(torch.float32)} if self.observe_bounds else {}),
            "image_index": image_index.clone(),
            "start_index": self.start_index[idx_slots].clone(),
            "step_count": self.step_count[idx_slots].clone(),
        }
        if self.history_length:
            out["action_history"] = self.history[idx_slots, : self.history_length].flatten(1).clone()
        if self.use_box_features:
            out["box_features"] = self.normalise_box(box).to(torch.float32)
        if self.no_undo:
            out["action_mask"] = self.action_mask(idx_slots)
        if every:
            self._current_iou = iou
            self._last_obs = TensorDict(out, batch_size=self.batch_size, device=self.device)
        else:
            self._current_iou = self._current_iou.clone()  # the step's old IoU may still be referenced
            self._current_iou[slots] = iou
            # in place: only clones of the last observation ever leave the env
            self._last_obs[slots] = TensorDict(out, batch_size=[slots.numel()], device=self.device)
        return self._last_obs.clone()

    def _load_slots(self, slots: Tensor) -> None:
        n = slots.numel()
        if self.mode == "train":
            idx = torch.randint(0, self.data_images.shape[0], (n,), generator=self.rng).to(self.device)
        else:
            pairs = self.eval_pairs()
            c = torch.arange(self._eval_counter, self._eval_counter + n) % pairs.shape[0]
            self._eval_counter += n
            self._slot_pair[slots] = c.to(self.device)
            idx = pairs[c, 0].to(self.device)
            self.start_index[slots] = pairs[c, 1].to(self.device)
        self.image_index[slots] = idx
        if not self.share_images:
            for slot, i in zip(slots.tolist(), idx.tolist()):  # in place: far cheaper than advanced indexing
                self.images_float[slot].copy_(self.data_images[i])
        self._images_stale[slots.cpu()] = True
        self.found[slots] = False
        self.step_count[slots] = 0
        self.history[slots] = 0
        self.last_move[slots] = -1
        box, self._start_target = self._start_boxes(slots)
        self.box[slots] = box.to(self.box.dtype)

    def eval_pairs(self) -> Tensor:
        """(Q, 2) the (image index, start index) pairs walked by evaluation resets, in order."""
        if self._eval_pairs is None:
            m, k = self.data_images.shape[0], self.num_starts
            img, start = torch.meshgrid(torch.arange(m), torch.arange(k), indexing="ij")
            self._eval_pairs = torch.stack((img.reshape(-1), start.reshape(-1)), -1)
        return self._eval_pairs

    def set_eval_pairs(self, pairs: Tensor | None, boxes: Tensor | None = None) -> None:
        """Walk these (Q, 2) (image, start) pairs from the next evaluation reset on (None: all, in order).

        ``boxes`` (Q, D): each run starts at its own box instead of its test start (whose index is still
        reported as ``start_index``), e.g. to search again from where an earlier run ended."""
        if pairs is not None:
            pairs = torch.as_tensor(pairs, dtype=torch.long).cpu()
            if pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.shape[0] == 0:
                raise ValueError(f"pairs must have shape (Q, 2) with Q >= 1, got {tuple(pairs.shape)}")
            if (pairs[:, 0] < 0).any() or (pairs[:, 0] >= self.data_images.shape[0]).any():
                raise ValueError("pairs: image index out of range")
            if (pairs[:, 1] < 0).any() or (pairs[:, 1] >= self.num_starts).any():
                raise ValueError("pairs: start index out of range")
        if boxes is not None:
            if pairs is None:
                raise ValueError("boxes needs the pairs they start")
            boxes = torch.as_tensor(boxes)
            if boxes.shape != (pairs.shape[0], self.box_dim):
                raise ValueError(f"boxes must have shape ({pairs.shape[0]}, {self.box_dim}), one per pair, got {tuple(boxes.shape)}")
            if not bool(torch.isfinite(boxes).all()):
                raise ValueError("boxes must be finite")
            boxes = boxes.to(self.device, self.box.dtype)
        self._eval_pairs = pairs
        self._eval_boxes = boxes
        self._eval_counter = 0

    # ------------------------------------------------------------------ a search without TensorDicts
    def policy_inputs(self, rows: Tensor) -> dict[str, Tensor]:
        """What a policy reads of the observation of slots ``rows`` (n,), computed for those slots only and
        without a TensorDict: ``pixels`` (uint8) and, where the environment observes them,
        ``action_history``, ``box_features`` and ``action_mask``: the values :meth:`_observe` writes."""
        box = self.box[rows]
        if self.share_images:
            source, index = self._shared, self.image_index[rows]
        else:
            source, index = self.images_float, rows
        crops, _ = self._crop_observation(box, source, index, rows)
        out = {"pixels": as_pixels(crops)}
        if self.history_length:
            out["action_history"] = self.history[rows, : self.history_length].flatten(1)
        if self.use_box_features:
            out["box_features"] = self.normalise_box(box).to(torch.float32)
        if self.no_undo:
            out["action_mask"] = self.action_mask(rows)
        return out

    def start_pixels(self, images: Tensor) -> Tensor:
        """The ``pixels`` (M·K, 3, S, S) a reset observes at each of the K test starts of dataset images ``images``
        (M,), image-major: every start of a frame in one call, for scoring them (uint8)."""
        starts = self.test_starts().to(self.device)
        idx = images.to(self.device).repeat_interleave(starts.shape[0])
        crops, _ = self.crop(starts.repeat(images.numel(), 1), self.crop_images(), idx, idx)
        return as_pixels(crops)

    def advance(self, rows: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Take ``action`` (n,) (indices) in slots ``rows`` (n,) as :meth:`_step` does (the move, the no-undo rule,
        the step count and the action history), without rewards, targets or observations; returns
        ``(triggered, truncated)`` (n,) bool. Not with ``continue_after_trigger``, whose trigger restarts the run."""
        if self.continue_after_trigger:
            raise ValueError("advance runs one search a slot: not with continue_after_trigger")
        trigger = self._move(rows, action)
        truncated = (self.step_count[rows, 0] >= self.max_steps) & ~trigger
        return trigger, truncated

    def _move(self, rows: Tensor, action: Tensor) -> Tensor:
        """Apply ``action`` (n,) to the boxes of slots ``rows`` (n,) (refused and, with the no-undo rule, forbidden
        moves keep the box; the trigger too), count the step and record it in the history; the trigger mask (n,).
        What every step does, :meth:`_step`'s and :meth:`advance`'s."""
        box = self.box[rows]
        trigger = action == TRIGGER
        new_box = self.apply_action(box, action, rows)  # a trigger leaves the box as it is
        if self.no_undo:
            inv = self._reverse_of_last(rows)
            forbidden = (inv >= 0) & (action == inv)
            new_box = torch.where(forbidden[:, None], box, new_box)
            applied = (new_box != box).any(-1) & ~trigger
            self.last_move[rows] = torch.where(applied, action, self.last_move[rows])
        self.box[rows] = new_box
        self.step_count[rows] += 1
        if self.history_length:
            history = torch.roll(self.history[rows], 1, dims=1)
            history[:, 0] = torch.nn.functional.one_hot(action, NUM_ACTIONS).to(history.dtype)
            self.history[rows] = history
        return trigger

    def search(self, values: Callable[[dict[str, Tensor]], Tensor], pairs: Tensor, boxes: Tensor | None = None) -> dict[str, Tensor]:
        """Run a greedy policy from each (image, start) pair (R, 2) until it triggers or the run is truncated, as
        :func:`omnidrl.evaluation.run_pairs` with ``skip_idle`` does through TorchRL's ``step`` and TensorDicts,
        here with :meth:`policy_inputs` and :meth:`advance` (the same runs, tested; what a detector calls).

        ``values(inputs)`` gives the Q-values (n, 9) of :meth:`policy_inputs`, forbidden actions already at the
        lowest value (e.g. :meth:`omnidrl.agent.Agent.greedy_values`); the action is the first highest. Slots
        take the pairs in order as runs finish; once fewer runs are left than slots the spare ones sit idle.
        Returns per-run tensors (R, …): ``triggered``, ``steps``, ``box`` (the last box) and ``confidence``
        (the trigger's value at the last step). ``boxes`` (R, D): each run starts at its own box
        (:meth:`set_eval_pairs`). Evaluation mode only."""
        if self.mode != "eval":
            raise ValueError("search walks (image, start) pairs: the environment must be in eval mode")
        if self.continue_after_trigger:
            raise ValueError("search runs one search a slot: not with continue_after_trigger")
        r = pairs.shape[0]
        self.set_eval_pairs(pairs, boxes)
        out = {"triggered": torch.zeros(r, dtype=torch.bool), "steps": torch.zeros(r, dtype=torch.long),
               "box": torch.zeros(r, self.box_dim), "confidence": torch.full((r,), math.nan)}
        n = self.num_envs
        rows = torch.arange(min(n, r), device=self.device)  # the slots holding a run
        run = torch.arange(rows.numel())  # which run each of them holds
        next_run = rows.numel()
        self._load_slots(rows)
        while rows.numel():
            q = values(self.policy_inputs(rows))
            action = q.argmax(-1)
            trigger, truncated = self.advance(rows, action)
            done = (trigger | truncated).cpu()
            if not bool(done.any()):
                continue
            ended, finished = rows[done.to(rows.device)], run[done]
            out["triggered"][finished] = trigger.cpu()[done]
            out["steps"][finished] = self.step_count[ended, 0].cpu()
            out["box"][finished] = self.box[ended].cpu().to(out["box"].dtype)
            out["confidence"][finished] = q[:, TRIGGER].float().cpu()[done]
            more = min(int(done.sum()), r - next_run)  # runs still to start: in the first slots that ended
            reused = done.nonzero().flatten()[:more]
            if more:
                self._load_slots(ended[:more])
                run[reused] = torch.arange(next_run, next_run + more)
                next_run += more
            keep = ~done
            keep[reused] = True
            rows, run = rows[keep.to(rows.device)], run[keep]
        return out

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
        slots = torch.arange(self.num_envs, device=self.device)
        if mask is not None:
            slots = slots[mask.to(self.device)]
        if slots.numel():
            self._load_slots(slots)
        partial = mask is not None and getattr(self, "_last_obs", None) is not None
        target, self._start_target = self._start_target if slots.numel() else None, None
        if target is not None and not partial and slots.numel() < self.num_envs:
            target = None  # a first reset of some slots: every slot is observed, so every target is computed
        out = self._observe(target, slots=slots if partial else None)
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape[-1] == NUM_ACTIONS and action.ndim == 2:
            action = action.to(torch.float32).argmax(-1)
        action = action.reshape(self.num_envs).to(self.device)
        slots = torch.arange(self.num_envs, device=self.device)
        old_iou = self._current_iou
        trigger = self._move(slots, action)
        new_target = self._target(self.box, slots)
        new_iou = new_target[0]
        move_reward = torch.sign(new_iou - old_iou)
        hit = old_iou >= self.reward_iou
        trigger_reward = torch.where(hit, self.trigger_reward, -self.trigger_reward)
        reward = torch.where(trigger, trigger_reward, move_reward)
        terminated = trigger.clone()
        if self.continue_after_trigger:
            # every trigger restarts the search; a correct one also marks its person found
            found_now = trigger & (old_iou >= self.iou_threshold)
            if found_now.any():
                s = slots[found_now]
                idx = self._target(self.box[s], s)[1]
                self.found[s, idx] = True
                self.inhibit(s, self.box[s])
            if trigger.any():
                s = slots[trigger]
                self.box[s] = self._start_boxes(s)[0].to(self.box.dtype)
                self.last_move[s] = -1
            remaining = (self.data_valid[self.image_index] & ~self.found).any(-1)
            terminated = trigger & ~remaining
        truncated = (self.step_count.squeeze(-1) >= self.max_steps) & ~terminated
        out = self._observe() if self.continue_after_trigger else self._observe(new_target)
        out.update(
            {
                "reward": reward[:, None].to(torch.float32),
                "done": (terminated | truncated)[:, None],
                "terminated": terminated[:, None],
                "truncated": truncated[:, None],
            }
        )
        return out


CROP_BACKENDS = ("kornia", "torch", "opencv")
_CV_ROWS = 16384  # output rows of one cv2.remap call (its maps are limited to 32767 a side)


def _check_backend(backend: str) -> None:
    if backend not in CROP_BACKENDS:
        raise ValueError(f"crop_backend must be one of {CROP_BACKENDS}, got {backend!r}")


def as_pixels(crops: Tensor) -> Tensor:
    """Crops as the networks' uint8 pixels: float samples in [0, 255] clamped and rounded half
    up (in place), uint8 ones (the ``"opencv"`` backend's on uint8 images) as they are."""
    if crops.dtype == torch.uint8:
        return crops
    return crops.clamp_(0, 255).add_(0.5).to(torch.uint8)


def _remap(images: Tensor, grid: Tensor, backend: str) -> Tensor:
    """Bilinear samples of ``images`` (n, C, H, W) at normalised ``grid`` (n, h, w, 2), zeros outside."""
    if backend == "kornia":
        from kornia.geometry.transform import remap

        return remap(images, grid[..., 0], grid[..., 1], mode="bilinear", padding_mode="zeros", align_corners=True,
                     normalized_coordinates=True)
    return torch.nn.functional.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _sample_opencv(images: Tensor, grid: Tensor, slots: Tensor) -> Tensor:
    """``cv2.remap`` (bilinear, zeros outside) of ``images[slots[i]]`` at grid ``i`` (n, h, w, 2): (n, C, h, w) of
    the images' dtype, channels-last. The rows are grouped by image and each group's samples written by one call
    straight into the output; a channels-last image (the environment's copy for this backend) is read in place.
    OpenCV rounds the positions to 1/32 pixel, so its samples differ from ``grid_sample``'s by at most a 64th of
    the steepest grey-level step around them (up to 4 levels at a black-to-white edge), a fraction of a level on
    average."""
    import cv2

    n, h, w = grid.shape[:3]
    c, height, width = images.shape[1:]
    if c > 4 or images.device.type != "cpu":
        raise ValueError(f"the opencv crop backend reads CPU images of at most 4 channels, got {c} on {images.device}")
    buf = np.empty((n * h, w, c), dtype=torch.empty(0, dtype=images.dtype).numpy().dtype)
    if n:
        in_order = n == 1 or bool((slots[1:] >= slots[:-1]).all())  # a search's rows mostly are (one frame: always)
        order = None if in_order else torch.argsort(slots, stable=True)
        g = (grid if in_order else grid[order]).detach().to(torch.float32)
        u = g[..., 0].add(1.0).mul_(0.5 * (width - 1)).reshape(n * h, w).numpy()
        v = g[..., 1].add(1.0).mul_(0.5 * (height - 1)).reshape(n * h, w).numpy()
        distinct, counts = torch.unique_consecutive(slots if in_order else slots[order], return_counts=True)
        first = 0
        for image, k in zip(distinct.tolist(), counts.tolist()):
            src = images[image].permute(1, 2, 0)
            src = (src if src.is_contiguous() else src.contiguous()).numpy()
            for a in range(first * h, (first + k) * h, _CV_ROWS):
                rows = slice(a, min(a + _CV_ROWS, (first + k) * h))
                out = cv2.remap(src, u[rows], v[rows], cv2.INTER_LINEAR, dst=buf[rows], borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
                if not np.shares_memory(out, buf):
                    buf[rows] = out.reshape(buf[rows].shape)
            first += k
    samples = torch.from_numpy(buf).reshape(n, h, w, c)
    if n and not in_order:
        samples = samples.index_copy(0, order, samples)  # back to the rows' order
    return samples.permute(0, 3, 1, 2)


def sample_grid(images: Tensor, grid: Tensor, slots: Tensor | None = None, backend: str = "kornia") -> Tensor:
    """Bilinear samples (n, C, h, w) of ``images`` at the normalised ``grid`` (n, h, w, 2)
    (``grid_sample``'s convention, ``align_corners=True``, zeros outside), by kornia's
    ``remap`` (``backend="kornia"``) or torch's ``grid_sample`` (``"torch"``), which give the
    same numbers (kornia's remap of a normalised grid is a grid_sample), or OpenCV's ``remap``
    (``"opencv"``, CPU only: faster, and on uint8 images it returns uint8 samples rounded to
    the nearest grey level; a float image gives float samples. Its weights are fixed-point,
    so its numbers are not grid_sample's: the detector's choice, not training's).

    Without ``slots``, ``images`` is (n, C, H, W), one per grid. With ``slots`` (n,), grid
    ``i`` samples ``images[slots[i]]``: one call per distinct image on a view, because
    gathering the slots' images into a batch would copy every one of them (4.9 MB for a
    640×640 image) to read a few thousand pixels. The grids of rows reading one image are
    stacked into one tall grid (every sample is computed on its own, so the numbers are
    those of one call per row).
    """
    _check_backend(backend)
    if backend == "opencv":
        return _sample_opencv(images, grid, torch.arange(grid.shape[0]) if slots is None else slots.cpu())
    if slots is None:
        return _remap(images, grid, backend)
    n, h, w = grid.shape[:3]
    if n == 0:
        return images.new_zeros(0, images.shape[1], h, w)
    distinct, inverse = torch.unique(slots, return_inverse=True)
    out = images.new_empty(n, images.shape[1], h, w)
    for k, s in enumerate(distinct.tolist()):
        rows = (inverse == k).nonzero().flatten()
        tall = grid[rows].reshape(1, rows.numel() * h, w, 2)
        out[rows] = _remap(images[s : s + 1], tall, backend).reshape(images.shape[1], rows.numel(), h, w).transpose(0, 1)
    return out


def crop_rectangles(images: Tensor, rects: Tensor, size: int, slots: Tensor | None = None, backend: str = "kornia") -> Tensor:
    """Bilinear crops (N, C, size, size) of the pixel rectangles ``rects`` (N, 4) = (u0, v0, u1, v1)
    (of ``images[slots]`` when ``slots`` is given, see :func:`sample_grid`).

    The rectangle's corner pixel centres map to the crop's corner pixel centres
    (``align_corners=True``), which is what ``kornia.geometry.transform.crop_and_resize``
    gives for an axis-aligned quadrilateral (the tests compare the two); samples outside
    the image are 0. The sampling grid is separable, so it is built directly and resampled
    by :func:`sample_grid` (kornia's ``remap`` by default) rather than by kornia's general
    perspective warp, which costs 7–12 times more at these sizes (``bench/env.py``).
    """
    n, (h, w) = rects.shape[0], images.shape[-2:]
    # the grid in floating point whatever the images hold (uint8 frames of the opencv backend included)
    dtype = images.dtype if images.dtype.is_floating_point else torch.float32
    t = torch.linspace(0.0, 1.0, size, device=images.device, dtype=dtype)
    rects = rects.to(dtype)
    u = rects[:, 0:1] + t * (rects[:, 2:3] - rects[:, 0:1])  # (N, size)
    v = rects[:, 1:2] + t * (rects[:, 3:4] - rects[:, 1:2])
    gx = (2 * u / max(w - 1, 1) - 1)[:, None, :].expand(n, size, size)
    gy = (2 * v / max(h - 1, 1) - 1)[:, :, None].expand(n, size, size)
    return sample_grid(images, torch.stack((gx, gy), -1), slots, backend)


def evenly_spaced_angles(k: int, offset: float = 0.0) -> Tensor:
    """(k,) angles ``offset + 2π i / k`` wrapped to (−π, π]."""
    a = offset + 2 * math.pi * torch.arange(k, dtype=torch.float32) / k
    return torch.atan2(torch.sin(a), torch.cos(a))


def parse_bounds(name: str, value: Sequence[float]) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"{name} must be (low, high) with 0 < low < high, got {tuple(value)}")
    return lo, hi
