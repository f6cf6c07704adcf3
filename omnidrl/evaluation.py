"""The paper's test protocol and its metrics.

Protocol (for every test image):

1. The K start boxes (six in the paper) are scored: by the classification branch's
   P(pedestrian) for the multi-task agent, by the true IoU for the oracle; agents with no
   scorer give every start the same score.
2. The starts whose score is at least ``select_threshold`` are run, best first (if none
   reaches it, the single best start is run; with no scorer all starts run, in order).
3. Each run takes at most ``max_steps`` actions. The image's search stops at the first
   trigger: that box is the detection. Steps are counted from the first start's first
   action until that trigger (runs that ended without a trigger count all their steps).

Beyond the paper (``evaluate(..., accept_timeouts=p)``, multi-task agents): a run that ran out
of steps without triggering is refined too (with a refiner), and when the classifier gives the
crop of its box P(pedestrian) ≥ p it is *accepted*: the search stops there as at a trigger,
and that box is the detection.

Runs are executed batched and in parallel; the sequential reading above is applied
afterwards, which gives the same result as running them one after the other.

Metrics (:func:`detection_metrics`): ``avg_steps`` (mean steps per image), ``avg_iou``
(mean IoU of the detections), ``correct_pct`` (percentage of images whose detection has
IoU ≥ τ), ``rmse_rho``/``std_rho`` (metres) and ``rmse_beta``/``std_beta`` (radians) of the
detection's position error against the person it overlaps most (NaN for pixel boxes,
which have no world position, and when nothing is detected),
``detections`` and ``images``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm.auto import tqdm

from .envs.base import TRIGGER, BoxSearchEnv, as_pixels

__all__ = [
    "RunRecords", "run_pairs", "score_starts", "box_scores", "blend_scores", "select_pairs", "detection_metrics", "evaluate", "format_paper_table",
    "match_detections", "matched_ious", "average_precision", "roc_auc", "multi_person_metrics",
]


@dataclass
class RunRecords:
    """One row per run (an image and a start). All tensors (R,) unless noted.

    image_index, start_index: which run; score: its start's score; triggered: whether
    it ended with a trigger; steps: actions taken; iou: IoU with the target when it
    ended; box, target_box (R, D): the final box and its target; confidence: the
    trigger's action value at the end (NaN when the policy gives none); accepted: runs
    that ran out of steps yet end in a detection: their box accepted by the classifier, or a
    trigger when searched again from it (None: no such rule);
    verified: the classifier's P(pedestrian) of each run's final box (None: not scored).
    """

    image_index: Tensor
    start_index: Tensor
    score: Tensor
    triggered: Tensor
    steps: Tensor
    iou: Tensor
    box: Tensor
    target_box: Tensor
    confidence: Tensor
    accepted: Tensor | None = None
    verified: Tensor | None = None


def score_starts(env: BoxSearchEnv, scorer: Callable[[TensorDictBase], Tensor] | None, num_images: int | None = None,
                 images: Tensor | None = None) -> Tensor:
    """Scores (M, K) of every image's K start boxes; ``scorer`` maps a reset TensorDict to (N,) scores.

    ``images`` (M,): score only these dataset images (default: the first ``num_images``, or all).
    """
    if images is None:
        images = torch.arange(env.data_images.shape[0] if num_images is None else num_images)
    m, k = images.numel(), env.num_starts
    if scorer is None:
        return torch.zeros(m, k)
    img, start = torch.meshgrid(images.cpu(), torch.arange(k), indexing="ij")
    pairs = torch.stack((img.reshape(-1), start.reshape(-1)), -1)
    env.set_eval_pairs(pairs)
    scores = torch.empty(pairs.shape[0])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for first in range(0, pairs.shape[0], env.num_envs):
            td = env.reset()
            s = scorer(td).reshape(-1).float().cpu()
            take = min(env.num_envs, pairs.shape[0] - first)
            scores[first : first + take] = s[:take]
    return scores.reshape(m, k)


def select_pairs(scores: Tensor, select_threshold: float | None) -> tuple[Tensor, Tensor]:
    """The (image, start) pairs (R, 2) to run, and their rank (R,) within the image (0 = first).

    With ``select_threshold`` None every start runs, in start order.
    """
    m, k = scores.shape
    if select_threshold is None:
        order = torch.arange(k).expand(m, k)
    else:
        order = torch.argsort(-scores, dim=1, stable=True)  # (M, K) best first
    ranked = torch.gather(scores, 1, order)
    if select_threshold is None:
        keep = torch.ones_like(ranked, dtype=torch.bool)
    else:
        keep = ranked >= select_threshold
        keep[:, 0] = True
    img = torch.arange(m)[:, None].expand(m, k)
    rank = torch.arange(k)[None, :].expand(m, k)
    return torch.stack((img[keep], order[keep]), -1), rank[keep]


def run_pairs(
    env: BoxSearchEnv,
    policy: TensorDictModuleBase,
    pairs: Tensor,
    progress: bool = False,
    on_step: Callable[[BoxSearchEnv, TensorDictBase], None] | None = None,
    skip_idle: bool = False,
    boxes: Tensor | None = None,
) -> dict[str, Tensor]:
    """Run ``policy`` from each (image, start) pair (R, 2) until trigger or truncation.

    ``on_step(env, td)`` is called after every step, before finished slots are reset
    (e.g. :meth:`omnidrl.logging.RerunLogger.log_env_step`). With ``skip_idle``, slots
    holding no run (fewer runs left than slots) are neither cropped nor given to the policy
    (they take a move that nobody reads): the same results for a fraction of the work once
    most runs are done, as the detector uses. Off by default, so the test protocol runs
    every slot as it always has (the network's batch size can change its last bits).
    ``boxes`` (R, D): each run starts at its own box, not at its test start.

    Returns per-run tensors (R, …): ``triggered``, ``steps``, ``iou``, ``box``, ``target_box``,
    ``confidence``. Slots that finish are reset to the next pair, so all env slots stay busy.
    """
    r = pairs.shape[0]
    env.set_eval_pairs(pairs, boxes)
    d = env.box_dim
    out = {
        "triggered": torch.zeros(r, dtype=torch.bool),
        "steps": torch.zeros(r, dtype=torch.long),
        "iou": torch.zeros(r),
        "box": torch.zeros(r, d),
        "target_box": torch.zeros(r, d),
        "confidence": torch.full((r,), math.nan),
    }
    n = env.num_envs
    slot_run = torch.arange(n)  # which run each slot holds (>= r: a spare slot)
    next_run = n
    done_runs = 0
    bar = tqdm(total=r, desc="evaluating", unit="run", disable=not progress, leave=False)
    if skip_idle:
        env.idle = slot_run >= r
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            while done_runs < r:
                busy = slot_run < r
                if skip_idle and not bool(busy.all()):
                    rows = busy.nonzero().flatten().to(td.device)
                    acted = policy(td[rows])
                    chosen = torch.zeros(n, acted.get("action").shape[-1], dtype=acted.get("action").dtype, device=td.device)
                    chosen[:, 0] = 1  # the idle slots' move, never read
                    chosen[rows] = acted.get("action")
                    td.set("action", chosen)
                    if "action_value" in acted.keys():
                        full = torch.zeros(n, *acted.get("action_value").shape[1:], dtype=acted.get("action_value").dtype, device=td.device)
                        full[rows] = acted.get("action_value")
                        td.set("action_value", full)
                else:
                    td = policy(td)
                action = td.get("action").argmax(-1).cpu()
                value = td.get("action_value", None)
                td = env.step(td)
                if on_step is not None:
                    on_step(env, td)
                nxt = td.get("next")
                done = nxt.get("done").reshape(n).cpu()
                finished = done & busy
                if finished.any():
                    runs = slot_run[finished]
                    out["triggered"][runs] = (action[finished] == TRIGGER)
                    out["steps"][runs] = nxt.get("step_count").reshape(n).cpu()[finished]
                    out["iou"][runs] = nxt.get("iou").reshape(n).cpu()[finished]
                    out["box"][runs] = nxt.get("box").cpu()[finished]
                    out["target_box"][runs] = nxt.get("target_box").cpu()[finished]
                    if value is not None:
                        out["confidence"][runs] = value[..., TRIGGER].reshape(n).float().cpu()[finished]
                    done_runs += int(finished.sum())
                    bar.update(int(finished.sum()))
                td = step_mdp(td)
                if done.any():
                    # reset finished slots; they pick up the next pairs in order
                    slot_run[done] = torch.arange(next_run, next_run + int(done.sum()))
                    next_run += int(done.sum())
                    if skip_idle:
                        env.idle = slot_run >= r
                    td.set("_reset", done.reshape(n, 1).to(env.device))
                    td = env.reset(td)
    finally:  # the env is left as it was, whatever happened
        env.idle = None
        bar.close()
    return out


def detection_metrics(records: RunRecords, rank: Tensor, num_images: int, iou_threshold: float = 0.6, world_boxes: bool = True) -> dict[str, float]:
    """Apply the sequential reading of the protocol to runs and compute the paper's metrics.

    Args:
        records: the runs; rank: each run's order within its image (0 first).
        num_images: the number of test images (images with no run count as misses).
        iou_threshold: τ.
        world_boxes: whether boxes are (ρ, β, z, w, h), so position errors apply.
    """
    steps_total = torch.zeros(num_images)
    det_run = torch.full((num_images,), -1, dtype=torch.long)
    order = torch.argsort(records.image_index * 1000 + rank)
    for i in order.tolist():
        img = int(records.image_index[i])
        if det_run[img] >= 0:
            continue  # the search of this image already stopped at a trigger
        steps_total[img] += float(records.steps[i])
        if bool(records.triggered[i]) or (records.accepted is not None and bool(records.accepted[i])):
            det_run[img] = i
    detected = det_run >= 0
    runs = det_run[detected]
    ious = records.iou[runs]
    correct = ious >= iou_threshold
    metrics = {
        "images": float(num_images),
        "detections": float(detected.sum()),
        "avg_steps": float(steps_total.mean()),
        "avg_iou": float(ious.mean()) if runs.numel() else 0.0,
        "correct_pct": 100.0 * float(correct.sum()) / max(num_images, 1),
    }
    if records.accepted is not None:  # detections that are accepted time-outs, not triggers
        metrics["accepted_detections"] = float(records.accepted[runs].sum())
    if world_boxes and runs.numel():
        err_rho = records.box[runs, 0] - records.target_box[runs, 0]
        d = records.box[runs, 1] - records.target_box[runs, 1]
        err_beta = torch.atan2(torch.sin(d), torch.cos(d))
        metrics.update(
            rmse_rho=float(err_rho.pow(2).mean().sqrt()),
            rmse_beta=float(err_beta.pow(2).mean().sqrt()),
            std_rho=float(err_rho.std(unbiased=False)),
            std_beta=float(err_beta.std(unbiased=False)),
        )
    else:  # nothing detected, or pixel boxes: no world position to compare
        metrics.update(rmse_rho=math.nan, rmse_beta=math.nan, std_rho=math.nan, std_beta=math.nan)
    return metrics


def blend_scores(own: Tensor, verified: Tensor, weight: float) -> Tensor:
    """The weighted geometric mean ``own^(1−weight) · verified^weight`` of two probabilities (n,) (``weight`` 1: the
    verifier's alone, 0: the own score), each clamped at 1e-12 so that a zero does not make the other irrelevant
    by NaN."""
    w = float(weight)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"weight must be in [0, 1], got {weight!r}")
    if w == 1.0:
        return verified
    if w == 0.0:
        return own
    return own.clamp_min(1e-12) ** (1 - w) * verified.clamp_min(1e-12) ** w


def box_scores(env: BoxSearchEnv, scorer: Callable[[TensorDictBase], Tensor], box: Tensor, image_index: Tensor,
               chunk: int = 256) -> Tensor:
    """The scorer's (N,) values for the crops of boxes ``box`` (N, D) on the env's images ``image_index`` (N,),
    cropped as the environment observes them."""
    out = torch.empty(box.shape[0])
    images = env.crop_images()
    for s in range(0, box.shape[0], chunk):
        idx = image_index[s : s + chunk].to(env.device)
        crops, _ = env.crop(box[s : s + chunk].to(env.device, torch.float32), images, idx, idx)
        td = TensorDict({"pixels": as_pixels(crops)}, batch_size=[idx.numel()], device=env.device)
        out[s : s + chunk] = scorer(td).reshape(-1).float().cpu()
    return out


def evaluate(
    env: BoxSearchEnv,
    policy: TensorDictModuleBase,
    scorer: Callable[[TensorDictBase], Tensor] | None = None,
    select_threshold: float | None = 0.5,
    progress: bool = True,
    on_step: Callable[[BoxSearchEnv, TensorDictBase], None] | None = None,
    refiner=None,
    accept_timeouts: float | None = None,
    retry_timeouts: bool = False,
) -> tuple[dict[str, float], RunRecords]:
    """Run the test protocol (module docstring) on every image of an eval-mode ``env``.

    ``scorer`` maps a TensorDict of start observations to (N,) scores (None: all starts
    run). ``refiner`` (an :class:`omnidrl.refine.Refiner`) corrects every triggered box
    before it is scored, which is then judged against the person it overlaps most.
    ``accept_timeouts`` (needs a ``scorer``): a run that ran out of steps is refined too and
    accepted as the detection when the scorer gives the crop of its box at least this.
    ``retry_timeouts`` (needs a ``refiner``): a run that ran out of steps is refined and searched
    again from its refined box, with the same step limit; a trigger there (refined as any) is the
    detection, and the steps of both searches count. Returns
    the metrics (plus ``detections_per_s`` and ``net_evals_per_image``, the policy and scorer
    forward passes per image) and the per-run records.
    """
    if env.mode != "eval":
        raise ValueError("evaluate needs an environment built with mode='eval'")
    if accept_timeouts is not None:
        if scorer is None:
            raise ValueError("accept_timeouts needs a scorer (a multi-task agent's classifier) to judge the runs' boxes")
        if not 0.0 <= float(accept_timeouts) <= 1.0:  # NaN fails the comparison too
            raise ValueError(f"accept_timeouts must be a probability in [0, 1], got {accept_timeouts}")
    if retry_timeouts:
        if refiner is None:
            raise ValueError("retry_timeouts searches again from a run's refined box: it needs a refiner")
        if accept_timeouts is not None:
            raise ValueError("accept_timeouts and retry_timeouts are two rules for the same runs: choose one")
    m = env.data_images.shape[0]
    start = time.perf_counter()
    scores = score_starts(env, scorer, m)
    pairs, rank = select_pairs(scores, select_threshold if scorer is not None else None)
    res = run_pairs(env, policy, pairs, progress=progress, on_step=on_step)
    if refiner is not None:
        res = refiner.refine_runs(env, pairs[:, 0], res, every_run=accept_timeouts is not None or retry_timeouts)
    verified = accepted = None
    if retry_timeouts:
        accepted = torch.zeros_like(res["triggered"])
        again = (~res["triggered"]).nonzero().flatten()
        if again.numel():
            second = run_pairs(env, policy, pairs[again], progress=progress, on_step=on_step, boxes=res["box"][again])
            second = refiner.refine_runs(env, pairs[again, 0], second)
            accepted[again] = second["triggered"]
            res["steps"][again] += second["steps"]
            for key in ("iou", "box", "target_box", "confidence"):  # where the run ends now: the second search's end
                res[key][again] = second[key]
    if accept_timeouts is not None:
        verified = box_scores(env, scorer, res["box"], pairs[:, 0])
        accepted = ~res["triggered"] & (verified >= float(accept_timeouts))
    elapsed = time.perf_counter() - start
    records = RunRecords(
        image_index=pairs[:, 0],
        start_index=pairs[:, 1],
        score=scores[pairs[:, 0], pairs[:, 1]],
        **res,
        accepted=accepted,
        verified=verified,
    )
    metrics = detection_metrics(records, rank, m, env.iou_threshold, world_boxes=env.box_dim == 5)
    metrics["detections_per_s"] = m / elapsed
    metrics["net_evals_per_image"] = (float(res["steps"].sum()) + (m * env.num_starts if scorer is not None else 0)) / m
    metrics["eval_seconds"] = elapsed
    env.set_eval_pairs(None)
    return metrics, records


_PAPER_COLUMNS = (("avg_steps", "avg steps", "{:.2f}"), ("avg_iou", "avg IoU", "{:.3f}"), ("correct_pct", "correct %", "{:.1f}"), ("train_steps", "training steps", "{:.3g}"))


def format_paper_table(rows: dict[str, dict[str, float]]) -> str:
    """A Markdown table in the layout of the paper's Table II (method → metrics)."""
    lines = ["| method | " + " | ".join(c[1] for c in _PAPER_COLUMNS) + " |", "|---" * (len(_PAPER_COLUMNS) + 1) + "|"]
    for name, m in rows.items():
        cells = [fmt.format(m[key]) if key in m and m[key] == m[key] else "–" for key, _, fmt in _PAPER_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------- many people per image
def match_detections(scores: Tensor, ious: Tensor, iou_threshold: float = 0.5) -> Tensor:
    """COCO's matching in one image: bool (D,) true positives of detections with ``scores``
    (D,) against ground truth, given their IoUs (D, G).

    Detections are taken best score first; each takes the unmatched ground truth it overlaps
    most, if that IoU is at least ``iou_threshold``; a ground truth matches at most once.
    """
    return matched_ious(scores, ious, iou_threshold)[0]


def matched_ious(scores: Tensor, ious: Tensor, iou_threshold: float = 0.5) -> tuple[Tensor, Tensor]:
    """:func:`match_detections`'s true positives (D,) and the IoU (D,) of each with the ground
    truth it matched (0 where none)."""
    d = scores.shape[0]
    tp = torch.zeros(d, dtype=torch.bool)
    out = torch.zeros(d, dtype=torch.float64)
    if d == 0 or ious.shape[-1] == 0:
        return tp, out
    free = torch.ones(ious.shape[1], dtype=torch.bool)
    for i in torch.argsort(-scores, stable=True).tolist():
        cand = torch.where(free, ious[i], torch.full_like(ious[i], -1.0))
        best = int(cand.argmax())
        if float(cand[best]) >= iou_threshold:
            tp[i], out[i] = True, float(cand[best])
            free[best] = False
    return tp, out


def average_precision(scores: Tensor, true_positive: Tensor, num_ground_truth: int, recall_points: int = 101) -> float:
    """COCO-style AP: the precision envelope averaged at ``recall_points`` recalls in [0, 1].

    ``scores`` (D,) and ``true_positive`` (D,) over all images' detections; recalls the
    detections never reach count precision 0. NaN when there is no ground truth.
    """
    if num_ground_truth <= 0:
        return math.nan
    if scores.numel() == 0:
        return 0.0
    order = torch.argsort(-scores.double(), stable=True)
    tp = true_positive[order].double()
    ctp, cfp = tp.cumsum(0), (1 - tp).cumsum(0)
    recall = ctp / num_ground_truth
    precision = ctp / (ctp + cfp)
    envelope = torch.flip(torch.cummax(torch.flip(precision, [0]), 0).values, [0])  # max precision at recall >= r
    total = 0.0
    for r in torch.linspace(0, 1, recall_points, dtype=torch.float64).tolist():
        reach = (recall >= r - 1e-12).nonzero()
        total += float(envelope[reach[0, 0]]) if reach.numel() else 0.0
    return total / recall_points


def roc_auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """ROC AUC of ``scores`` (N,) for binary ``labels`` (N,): the probability that a random positive
    scores above a random negative, ties counting half (the Mann–Whitney statistic); NaN without
    positives or negatives."""
    pos, neg = scores[labels == 1].double(), scores[labels == 0].double()
    if pos.numel() == 0 or neg.numel() == 0:
        return float("nan")
    ordered = torch.cat((pos, neg)).sort().values
    # each positive's mid-rank among all scores (1-based; tied scores share the mean of their ranks)
    r = ((torch.searchsorted(ordered, pos, right=False) + torch.searchsorted(ordered, pos, right=True)).double() + 1).sum() / 2
    return float((r - pos.numel() * (pos.numel() + 1) / 2) / (pos.numel() * neg.numel()))


def multi_person_metrics(
    detections: list[tuple[Tensor, Tensor]],
    ground_truth: list[Tensor],
    iou: Callable[[Tensor, Tensor], Tensor] | Sequence[Callable[[Tensor, Tensor], Tensor]],
    iou_threshold: float = 0.5,
) -> dict[str, float]:
    """Precision, recall and AP of detections over images with several people.

    ``detections[i]`` is (boxes (D, 5), scores (D,)) of image i, ``ground_truth[i]`` its
    people (G, 5); ``iou(a (D, 1, 5), b (1, G, 5))`` the IoU (D, G) (e.g. :func:`omnidrl.geometry.box_iou`
    with the camera), or one such function per image (images of several cameras). Precision
    and recall count every reported detection.
    """
    if len(detections) != len(ground_truth):
        raise ValueError(f"detections ({len(detections)}) and ground_truth ({len(ground_truth)}) must list the same images")
    ious_of = list(iou) if isinstance(iou, Sequence) else [iou] * len(detections)
    all_scores, all_tp, num_gt = [], [], 0
    for (boxes, scores), gt, image_iou in zip(detections, ground_truth, ious_of):
        num_gt += gt.shape[0]
        if boxes.shape[0] and gt.shape[0]:
            ious = image_iou(boxes[:, None, :], gt[None, :, :])
        else:
            ious = torch.zeros(boxes.shape[0], gt.shape[0])
        all_tp.append(match_detections(scores.cpu(), ious.cpu(), iou_threshold))
        all_scores.append(scores.cpu().double())
    scores, tp = torch.cat(all_scores) if all_scores else torch.zeros(0), torch.cat(all_tp) if all_tp else torch.zeros(0, dtype=torch.bool)
    n_det, n_tp = int(scores.numel()), int(tp.sum())
    return {
        "images": float(len(detections)),
        "people": float(num_gt),
        "detections": float(n_det),
        "true_positives": float(n_tp),
        "precision": n_tp / n_det if n_det else math.nan,
        "recall": n_tp / num_gt if num_gt else math.nan,
        "ap50": average_precision(scores, tp, num_gt),
    }
