"""The training loop, taking every component as an argument.

:class:`Learner` is one optimisation update: TorchRL's Double-DQN loss (with its hard
target updater) plus, when given, DQfD's expert margin on the same Q-values and the
classification branch's loss, alternating with the DQN step as in the paper (or summed), and
the learning-rate schedule when a run has one (:func:`lr_schedule`, over :func:`planned_updates`).

:class:`Trainer` is the loop: collect a batch with TorchRL's ``Collector`` → store it in the
replay buffer → update from replayed samples (and the buffer's priorities, when it has
them) → advance the exploration schedules → evaluate periodically → checkpoint; it resumes
from its own checkpoints. Nothing in it knows which network, buffer, exploration or loss it
runs: a recipe builds those and hands them over.

:class:`Evaluator` runs the paper's test protocol on (a subset of) the test split.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from .agent import Agent
from .checkpoint import rng_state, set_rng_state
from .config import Config
from .envs.base import BoxSearchEnv
from .envs.factory import first_images, make_env
from .evaluation import evaluate, format_paper_table
from .io import write_json
from .objectives import dqn_loss_with_values
from .replay import n_step_returns, replay_view
from .run import RunFolder

__all__ = ["Learner", "Trainer", "Evaluator", "LinearDecay", "lr_schedule", "planned_updates", "log_collected",
           "stop_on_signals", "StopRequest"]


def planned_updates(config: Config) -> int:
    """The updates a run of ``config`` makes: its pre-training updates, then ``updates_per_batch``
    after each collected batch from the first that finds the buffer (demonstrations included)
    holding ``warmup_frames`` transitions."""
    train, expert = config.train, config.expert
    batches = math.ceil(train.total_frames / train.frames_per_batch)
    first = max(1, math.ceil((train.warmup_frames - expert.demo_frames) / train.frames_per_batch))
    return expert.pretrain_updates + max(batches - first + 1, 0) * train.updates_per_batch


class LinearDecay:
    """A learning-rate factor for :class:`torch.optim.lr_scheduler.LambdaLR`: 1 for the first
    ``hold`` updates, then linear to ``end`` at update ``total``, and ``end`` after.

    Plain data only, so the scheduler's ``state_dict`` (which keeps this object's attributes)
    loads with ``torch.load(weights_only=True)``.
    """

    def __init__(self, hold: int, total: int, end: float) -> None:
        if not 0 <= hold <= total or total < 1:
            raise ValueError(f"need 0 <= hold <= total and total >= 1, got hold={hold}, total={total}")
        if not (math.isfinite(end) and 0 < end <= 1):
            raise ValueError(f"end must be in (0, 1], got {end}")
        self.hold, self.total, self.end = int(hold), int(total), float(end)

    def __call__(self, update: int) -> float:
        if update <= self.hold:
            return 1.0
        frac = min((update - self.hold) / max(self.total - self.hold, 1), 1.0)
        return 1.0 + frac * (self.end - 1.0)


def lr_schedule(optimizer: torch.optim.Optimizer, config: Config):
    """``config.optim``'s learning-rate decay over :func:`planned_updates`, as torch's
    :class:`~torch.optim.lr_scheduler.LambdaLR` stepped once an update; None when it is
    constant (``lr_end`` = 1, every preset)."""
    optim = config.optim  # (its ranges are checked where it is built, omnidrl.config.OptimConfig)
    if optim.lr_end == 1.0:
        return None
    total = max(planned_updates(config), 1)
    decay = LinearDecay(round(optim.lr_decay_from * total), total, optim.lr_end)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, decay)


class Learner:
    """One update of the agent's losses (see the module docstring).

    Args:
        dqn_loss: TorchRL's :class:`~torchrl.objectives.DQNLoss` (Double DQN, delayed target).
        target_updater: its target updater (e.g. :class:`~torchrl.objectives.HardUpdate`).
        optimizer: over every parameter the losses train.
        grad_clip: the gradient norm clip of every step.
        margin_loss, margin_weight: :class:`~omnidrl.objectives.ExpertMarginLoss` and its
            weight (None: off); it reads the TD loss's own Q-values.
        classification_loss: :class:`~omnidrl.objectives.ClassificationLoss` (None: no
            classifier). Its batch is the replayed batch, or part of it and a sample of
            ``start_crops`` (a replay buffer of start crops, see
            :func:`omnidrl.replay.make_start_crops`).
        cls_mode: ``"alternate"`` (a separate classifier step after each DQN step, the
            paper) or ``"sum"`` (one step on the summed losses); cls_weight: its weight.
        augment: called on each replayed batch before the losses (e.g.
            :class:`omnidrl.augment.PhotometricAugment`); None: none.
        scheduler: a torch learning-rate scheduler of ``optimizer``, stepped once an update
            (e.g. :func:`lr_schedule`); None: the learning rate stays.
    """

    def __init__(self, dqn_loss, target_updater, optimizer: torch.optim.Optimizer, *, grad_clip: float = 10.0,
                 margin_loss=None, margin_weight: float = 0.0, classification_loss=None, start_crops=None,
                 cls_mode: str = "alternate", cls_weight: float = 1.0,
                 augment: Callable[[TensorDictBase], TensorDictBase] | None = None, scheduler=None) -> None:
        if cls_mode not in ("alternate", "sum"):
            raise ValueError(f"cls_mode must be 'alternate' or 'sum', got {cls_mode!r}")
        self.dqn_loss, self.target_updater, self.optimizer = dqn_loss, target_updater, optimizer
        self.parameters = [p for group in optimizer.param_groups for p in group["params"]]
        self.grad_clip = grad_clip
        self.margin_loss, self.margin_weight = margin_loss, margin_weight
        self.classification_loss, self.start_crops = classification_loss, start_crops
        self.cls_mode, self.cls_weight = cls_mode, cls_weight
        self.augment = augment
        if scheduler is not None and getattr(scheduler, "optimizer", None) is not optimizer:
            raise ValueError("scheduler must schedule the learner's optimizer")
        self.scheduler = scheduler

    def classifier_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """The classifier's batch: the replayed crops, or some of them and start crops."""
        if self.start_crops is None:
            return batch
        starts = self.start_crops.sample().select("pixels", "person_coverage").to(batch.device)
        replayed = max(batch.shape[0] - starts.shape[0], 0)
        return torch.cat((batch[:replayed].select("pixels", "person_coverage"), starts))

    def _optimise(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.parameters, self.grad_clip)
        self.optimizer.step()

    def step(self, batch: TensorDictBase) -> dict[str, float]:
        """One Double-DQN step (and its classifier step): the losses and accuracies as floats.

        The batch gets the loss's ``td_error`` (the priority of prioritized replay).
        """
        if self.augment is not None:
            batch = self.augment(batch)
        out: dict[str, float] = {}
        loss_td, q_values = dqn_loss_with_values(self.dqn_loss, batch)  # the Q-values also serve the margin loss
        loss = loss_td["loss"]
        if self.margin_loss is not None:
            m = self.margin_loss(batch, action_value=q_values)
            loss = loss + self.margin_weight * m["loss_margin"]
            out["margin_loss"], out["expert_agreement"] = m["loss_margin"].item(), m["expert_agreement"].item()
        if self.classification_loss is not None and self.cls_mode == "sum":
            c = self.classification_loss(self.classifier_batch(batch))
            loss = loss + self.cls_weight * c["loss_classification"]
            out["classification_loss"], out["cls_accuracy"] = c["loss_classification"].item(), c["accuracy"].item()
        self._optimise(loss)
        self.target_updater.step()
        if self.classification_loss is not None and self.cls_mode == "alternate":
            c = self.classification_loss(self.classifier_batch(batch))
            self._optimise(self.cls_weight * c["loss_classification"])
            out["classification_loss"], out["cls_accuracy"] = c["loss_classification"].item(), c["accuracy"].item()
        if self.scheduler is not None:
            self.scheduler.step()
        out["dqn_loss"] = loss_td["loss"].item()
        return out

    def state_dict(self) -> dict:
        state = {"dqn_loss": self.dqn_loss.state_dict(), "optimizer": self.optimizer.state_dict()}
        if self.scheduler is not None:
            state["scheduler"] = self.scheduler.state_dict()
        return state

    def load_state_dict(self, state: Mapping) -> None:
        self.dqn_loss.load_state_dict(state["dqn_loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None:
            if "scheduler" not in state:
                raise ValueError("the checkpoint has no learning-rate schedule state, but this run decays its learning rate")
            stored = dict(state["scheduler"])
            if "lr_lambdas" in stored:  # keep this run's plan (a resumed run may be given more frames): only the count loads
                stored["lr_lambdas"] = [None] * len(stored["lr_lambdas"])
            self.scheduler.load_state_dict(stored)
            if isinstance(self.scheduler, torch.optim.lr_scheduler.LambdaLR):
                for group, base, factor in zip(self.optimizer.param_groups, self.scheduler.base_lrs, self.scheduler.lr_lambdas):
                    group["lr"] = base * factor(self.scheduler.last_epoch)


@dataclass
class Evaluator:
    """The paper's test protocol on the first ``images`` test images (all when 0), with the agent greedy.

    Builds a fresh evaluation environment each call (``config``'s crop and episode rules),
    puts the network in eval mode for the run and back in train mode after.
    """

    test_set: object
    config: Config
    agent: Agent
    kind: str = "omni"
    device: str = "cpu"
    seed: int = 0
    unwarper: object = None
    progress: bool = True

    def __call__(self, images: int = 0) -> dict:
        eval_set = first_images(self.test_set, images)
        env = make_env(eval_set, self.config, kind=self.kind, mode="eval", num_envs=min(64, 6 * len(eval_set)),
                       device=self.device, seed=self.seed, unwarper=self.unwarper)
        self.agent.network.eval()
        try:
            metrics, _ = evaluate(env, self.agent.actor, self.agent.scorer(), progress=self.progress)
        finally:
            self.agent.network.train()
        return metrics


COLLECTORS = ("multiprocess", "ray")


def ray_collector(factories: list, policy, *, frames_per_batch: int, total_frames: int):
    """TorchRL's ``RayCollector``: one remote collector (one CPU) per environment factory, batches
    gathered synchronously (``frames_per_batch`` in all, as ``MultiSyncCollector``'s).

    It joins the Ray cluster ``$RAY_ADDRESS`` names (``ray start --head`` on one machine,
    ``ray start --address HEAD:6379`` on the others), else starts a local one for the run. Every
    node needs the dataset (a built-in one renders itself into each node's cache on first use; a
    folder must be at the same path everywhere). Needs Ray (``pip install "omnidrl[distributed]"``;
    :class:`Trainer` checks for it when it is built).
    """
    import os

    from tensordict import TensorDict
    from torchrl.collectors.distributed import RayCollector
    from torchrl.collectors.weight_update import RayWeightUpdater

    class ObjectStoreWeights(RayWeightUpdater):
        """TorchRL's object-store weight updater, reading the collector's remote collectors when it syncs
        (its default scheme rendezvouses through a torch.distributed store, which timed out on
        loaded machines)."""

        def __init__(self, weights):
            super().__init__(policy_weights=weights, remote_collectors=[], max_interval=0)

        @property
        def remote_collectors(self):
            return [] if self.collector is None else self.collector.remote_collectors

        @remote_collectors.setter
        def remote_collectors(self, value):
            pass

        def _skip_update(self, worker_id: int) -> bool:
            return False

        def _sync_weights_with_worker(self, worker_id: int, server_weights) -> None:
            self.remote_collectors[worker_id].update_policy_weights_.remote(policy_weights=server_weights)

    init = {"include_dashboard": False, "log_to_driver": False}
    if not os.environ.get("RAY_ADDRESS"):
        init["num_cpus"] = len(factories)
    return RayCollector(factories, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
                        num_collectors=len(factories), sync=True, ray_init_config=init, remote_configs={"num_cpus": 1},
                        weight_updater=ObjectStoreWeights(TensorDict.from_module(policy).data.lock_()))


def log_collected(logger, env: BoxSearchEnv, data: TensorDictBase, step: int, env_index: int = 0) -> None:
    """Stream one env slot's transitions of a collected batch (N, T) to a :class:`~omnidrl.logging.RerunLogger`.

    Images and ground truth are looked up by each transition's ``image_index``, so this
    stays right across the resets that happened inside the batch.
    """
    if data.ndim != 2:
        raise ValueError(f"data must be a collected batch with dims (N, T), got batch size {tuple(data.batch_size)}")
    one = data[env_index : env_index + 1]
    for t in range(one.shape[1]):
        td = one[:, t]
        idx = td.get("image_index")
        camera = env.camera_of(int(idx[0])) if hasattr(env, "camera_of") else None  # None: pixel boxes (ImageBoxEnv)
        logger.log_transition(
            td, camera, env.data_images[idx], env.data_boxes[idx], env.data_valid[idx],
            step=step - one.shape[1] + t + 1, env_indices=(0,),
        )


def _scalar(value):
    """A float of a number or one-element tensor (e.g. EGreedyModule's ``eps`` buffer), None stays None."""
    return None if value is None else float(value)


class StopRequest:
    """Ctrl-C and SIGTERM as a request to stop at the next safe point (see :func:`stop_on_signals`)."""

    def __init__(self) -> None:
        self.requested = False

    def check(self) -> None:
        """Raise :class:`KeyboardInterrupt` here, at a safe point, when a stop was asked for."""
        if self.requested:
            raise KeyboardInterrupt


@contextmanager
def stop_on_signals():
    """Within the block, the first SIGINT (Ctrl-C) or SIGTERM only sets ``requested`` on the
    :class:`StopRequest` it yields, which the loop checks between updates: an interrupt raised in
    the middle of a library call could leave it half done (TorchRL's loss turns one into another
    error). A second signal interrupts at once."""
    stop = StopRequest()

    def handler(signum, frame):
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    try:
        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread: leave signals alone
        yield stop
        return
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@dataclass
class Trainer:
    """Collect → store → update → schedules → evaluate → checkpoint (see the module docstring).

    Args:
        env: the training environment (its slots collect with ``policy``).
        policy: the acting policy: the agent's actor, exploration and any expert modules.
        agent: the agent being trained (saved in checkpoints).
        buffer: the replay buffer (uniform or prioritized: one with
            ``update_tensordict_priority`` gets the TD errors of every update).
        learner: the update (:class:`Learner`).
        schedules: annealed modules advanced by the frames collected (exploration, guided
            exploration), by name; their states are checkpointed.
        config: the run's configuration (its ``train`` section drives the loop).
        evaluator: the periodic and final evaluation (:class:`Evaluator`).
        folder: the run's :class:`~omnidrl.run.RunFolder` (checkpoints and ``metrics.json`` go
            there; a folder prepared with ``--resume`` is continued from its checkpoint).
        run: plain data stored with checkpoints and metrics (recipe, environment, data, seed).
        demonstrations: an oracle policy whose transitions seed the buffer (``config.expert``).
        env_factory, workers: with ``workers > 1``, TorchRL's ``MultiSyncCollector`` over
            ``workers`` environments ``env_factory()`` builds (an
            :class:`~omnidrl.envs.EnvFactory`'s seed is offset by 1000 per worker).
        collector: ``"multiprocess"`` (the above) or ``"ray"``: TorchRL's ``RayCollector``, one
            remote collector per worker (any ``workers`` >= 1) on the Ray cluster that
            ``$RAY_ADDRESS`` names, or on a local one started for the run (README, "A cluster").
        final_images: the final evaluation on the first N test images (0: the whole test split).
    """

    env: BoxSearchEnv
    policy: Callable
    agent: Agent
    buffer: object
    learner: Learner
    config: Config
    evaluator: Callable[[int], dict]
    folder: RunFolder
    run: dict
    schedules: dict = field(default_factory=dict)
    demonstrations: Callable | None = None
    env_factory: Callable | None = None
    workers: int = 1
    collector: str = "multiprocess"
    device: str = "cpu"
    progress: bool = True
    name: str = "train"
    final_images: int = 0

    def __post_init__(self) -> None:
        from .envs.oracle import GreedyIoUPolicy

        if self.collector not in COLLECTORS:
            raise ValueError(f"collector must be one of {COLLECTORS}, got {self.collector!r}")
        if isinstance(self.final_images, bool) or int(self.final_images) != self.final_images or self.final_images < 0:
            raise ValueError(f"final_images must be an integer >= 0, got {self.final_images!r}")
        if self.collector == "ray":  # before anything runs: a missing Ray is a one-line error, not one at collection
            try:
                import ray  # noqa: F401
            except ImportError:
                raise ValueError("--collector ray needs Ray: pip install 'omnidrl[distributed]'") from None
        n = getattr(getattr(self.config, "loss", None), "n_steps", 1)
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"loss.n_steps must be an integer >= 1, got {n!r}")
        remote = self._remote = self.workers > 1 or self.collector == "ray"
        if remote and any(isinstance(m, GreedyIoUPolicy) for m in self.policy.modules()):
            raise ValueError("with workers > 1 the oracle cannot be a policy module (it reads the environment of this "
                             "process): label in the environment instead, make_env(..., oracle_labels=True)")
        self.checkpoint_path = self.folder.checkpoint_path
        self.logger = None
        self.frames, self.updates, self.elapsed_before = 0, 0, 0.0
        self.curve: list[dict] = []
        self.stats: dict[str, float] = {}
        self._start = time.time()
        if self.folder.checkpoint is not None:
            self.restore(self.folder.checkpoint["training"])

    # ------------------------------------------------------------------ state
    def elapsed(self) -> float:
        return self.elapsed_before + time.time() - self._start

    def training_state(self) -> dict:
        return {"frames": self.frames, "updates": self.updates, "elapsed": self.elapsed(), "curve": self.curve,
                "rng": rng_state(), "env_rng": self.env.rng.get_state(),
                "state": {**self.learner.state_dict(), **{k: s.state_dict() for k, s in self.schedules.items()}}}

    def save(self) -> None:
        """Write the checkpoint (atomically)."""
        self.agent.save(self.checkpoint_path, config=self.config, run=self.run, training=self.training_state())

    def restore(self, training: Mapping) -> None:
        """Continue from a checkpoint's ``training`` entry: counters, curve, every state, RNGs."""
        self.learner.load_state_dict(training["state"])
        for name, module in self.schedules.items():
            module.load_state_dict(training["state"][name], strict=False)
        self.frames, self.updates = int(training["frames"]), int(training["updates"])
        self.curve = list(training.get("curve", []))
        self.elapsed_before = float(training["elapsed"])
        set_rng_state(training["rng"])
        self.env.rng.set_state(training["env_rng"])

    # ------------------------------------------------------------------ pieces
    def update(self, batch: TensorDictBase) -> None:
        self.stats = self.learner.step(batch)
        update_priority = getattr(self.buffer, "update_tensordict_priority", None)
        if update_priority is not None:
            update_priority(batch)
        self.updates += 1

    def _demonstrate(self) -> None:
        """DQfD's seeding: the oracle's transitions fill the buffer, then optional pre-training on them."""
        expert = self.config.expert
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            demos = self.env.rollout(expert.demo_frames // self.env.num_envs + 1, self.demonstrations, break_when_any_done=False)
        demos.set("expert_action", demos.get("action"))
        self.buffer.extend(self._replay(demos)[: expert.demo_frames])
        for _ in tqdm(range(expert.pretrain_updates), desc="pre-training on demonstrations", unit="update", disable=not self.progress):
            self.update(self.buffer.sample().to(self.device))

    def _replay(self, data: TensorDictBase) -> TensorDictBase:
        """What of collected (or demonstrated) transitions (..., T) the buffer stores, flat: with
        ``config.loss.n_steps`` > 1 as n-step transitions (:func:`~omnidrl.replay.n_step_returns`)."""
        n = self.config.loss.n_steps
        if n > 1:
            data = n_step_returns(data, n, self.config.loss.gamma)
        return replay_view(data.reshape(-1))

    def _point(self, metrics: dict) -> dict:
        return {"frames": self.frames, "updates": self.updates, "seconds": round(self.elapsed(), 1),
                **{k: metrics[k] for k in ("correct_pct", "avg_iou", "avg_steps", "images")}}

    def _collector(self, remaining: int):
        frames_per_batch = self.config.train.frames_per_batch
        total = max(remaining, frames_per_batch)
        if self.workers > 1 or self.collector == "ray":  # each worker's environment draws its own images and starts
            seeded = dataclasses.is_dataclass(self.env_factory) and hasattr(self.env_factory, "seed")
            factories = [dataclasses.replace(self.env_factory, seed=self.env_factory.seed + 1000 * k) if seeded
                         else self.env_factory for k in range(self.workers)]
            if self.collector == "ray":
                return ray_collector(factories, self.policy, frames_per_batch=frames_per_batch, total_frames=total)
            return MultiSyncCollector(factories, self.policy, frames_per_batch=frames_per_batch, total_frames=total,
                                      device=self.device)
        return Collector(self.env, self.policy, frames_per_batch=frames_per_batch, auto_register_policy_transforms=False,
                         total_frames=total, device=self.device)

    # ------------------------------------------------------------------ the loop
    def fit(self, logger=None) -> dict:
        """Train to ``config.train.total_frames``, checkpoint, evaluate on the whole test split,
        write ``metrics.json`` and print the paper's table; returns the final metrics (with the
        learning curve under ``curve``).

        ``logger``: a :class:`~omnidrl.logging.RerunLogger` (or None) streaming env slot 0's
        transitions, every update's scalars and every evaluation.
        Ctrl-C or SIGTERM (:func:`stop_on_signals`) stops after the current update, writes a
        checkpoint, then exits with a message naming ``--resume``.
        """
        train = self.config.train
        self.logger = logger
        if logger is not None:
            logger.log_hparams({**self.run, "config": self.config.to_dict()})
        if self.demonstrations is not None and self.config.expert.demo_frames and self.folder.checkpoint is None:
            self._demonstrate()
        collector = self._collector(train.total_frames - self.frames)
        bar = tqdm(total=train.total_frames, initial=self.frames, desc=self.name, unit="frame", disable=not self.progress)
        last_ckpt = last_eval = self.frames
        temperature = self.schedules.get("exploration")
        collect_s = update_s = 0.0  # time waiting for the collector, and in updates
        frames_before, updates_before = self.frames, self.updates
        waited = time.perf_counter()
        try:
            with stop_on_signals() as stop:
                for data in collector:
                    collect_s += time.perf_counter() - waited
                    stop.check()
                    if self.frames >= train.total_frames:
                        break
                    self.frames += data.numel()
                    bar.update(data.numel())
                    if not self._remote and self.logger is not None:  # (remote envs' images are not here)
                        log_collected(self.logger, self.env, data if data.ndim == 2 else data.unsqueeze(0), self.frames)
                    self.buffer.extend(self._replay(data))
                    for module in self.schedules.values():
                        module.step(data.numel())
                    if len(self.buffer) >= train.warmup_frames:
                        began = time.perf_counter()
                        for _ in range(train.updates_per_batch):
                            stop.check()
                            self.update(self.buffer.sample().to(self.device))
                        collector.update_policy_weights_()
                        update_s += time.perf_counter() - began
                    if self.logger is not None:
                        guided = self.schedules.get("guided")
                        self.logger.log_update(self.frames, temperature=getattr(temperature, "temperature", None),
                                               epsilon=_scalar(getattr(temperature, "eps", None)),
                                               guided_probability=getattr(guided, "probability", None),
                                               lr=self.learner.optimizer.param_groups[0]["lr"], replay_fill=len(self.buffer),
                                               updates=self.updates, mean_q=data["chosen_action_value"].mean().item(), **self.stats)
                    episode_reward = data["next", "reward"][data["next", "done"]].float()
                    bar.set_postfix(loss=f"{self.stats.get('dqn_loss', float('nan')):.3f}",
                                    agree=f"{self.stats.get('expert_agreement', float('nan')):.2f}",
                                    T=f"{temperature.temperature:.2f}" if hasattr(temperature, "temperature") else "",
                                    trig=f"{episode_reward.mean().item():.1f}" if episode_reward.numel() else "")
                    if train.eval_every and self.frames - last_eval >= train.eval_every:
                        point = self.evaluator(train.eval_images)
                        self.curve.append(self._point(point))
                        tqdm.write(f"{self.name}: frame {self.frames}, {self.updates} updates, {self.elapsed():.0f} s: "
                                   f"{point['correct_pct']:.1f} % correct, IoU {point['avg_iou']:.3f}, "
                                   f"{point['avg_steps']:.1f} steps on {int(point['images'])} test images", file=sys.stderr)
                        if self.logger is not None:
                            self.logger.log_eval(point, self.frames)
                        last_eval = self.frames
                    if self.frames - last_ckpt >= train.checkpoint_every:
                        self.save()
                        last_ckpt = self.frames
                    waited = time.perf_counter()
        except KeyboardInterrupt:
            self.save()
            collector.shutdown()
            bar.close()
            sys.exit(f"\ninterrupted at frame {self.frames}: checkpoint written to {self.checkpoint_path}; "
                     "continue with --resume")
        collector.shutdown()
        bar.close()
        self.save()
        train_seconds = self.elapsed()
        metrics = self.evaluator(self.final_images)
        # throughput of this session's loop: frames per second spent waiting for the collector, updates per second
        # spent updating (the rest: storing, logging, periodic evaluations and checkpoints)
        metrics.update(train_seconds=train_seconds, wall_seconds=self.elapsed(), updates=self.updates,
                       train_steps=self.frames, curve=self.curve + [self._point(metrics)], workers=self.workers,
                       collect_seconds=collect_s, update_seconds=update_s,
                       frames_per_s=(self.frames - frames_before) / collect_s if collect_s else 0.0,
                       updates_per_s=(self.updates - updates_before) / update_s if update_s else 0.0)
        if self.logger is not None:
            self.logger.log_eval({k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
                                 self.frames)
        metrics.update(preset=self.config.name, **{k: v for k, v in self.run.items() if k in ("recipe", "env", "data", "seed")})
        write_json(self.folder.metrics_path, metrics)
        print(format_paper_table({f"{self.name}": metrics}))
        recording = f", {logger.file_name}" if logger is not None else ""
        print(f"wrote {self.folder.path}/checkpoint.pt, metrics.json{recording}")
        return metrics
