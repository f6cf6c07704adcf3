"""Tests of the box-search environments (omnidrl.envs) against hand-derived boxes, the geometry
module's IoU and bounds, analytic images (linear ramps) and TorchRL's own checks and collectors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import Compose, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, RandomPolicy, check_env_specs, set_exploration_type, step_mdp

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.envs import NUM_ACTIONS, TRIGGER, OmniDetectionEnv
from omnidrl.envs.base import as_pixels
from omnidrl.envs.image_box import ImageBoxEnv
from omnidrl.envs.oracle import GreedyIoUPolicy
from omnidrl.geometry import box_image_bounds, box_iou, box_mask, box_overlap
from omnidrl.modules.exploration import BoltzmannExploration

F64 = torch.float64
SIZE = 160
HEIGHT = 1.3  # camera height above the floor (m)
ALPHA = 0.2  # the environments' default step_fraction
PERSON = (2.0, 0.5, 0.0, 0.55, 1.7)  # (rho, beta, z, w, h): a pedestrian well inside the image
OTHER = (3.0, -1.0, 0.0, 0.6, 1.8)
RED, GREY = (220, 40, 40), (60, 60, 60)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def cam() -> UnifiedCamera:
    return UnifiedCamera.from_opencv([[60, 0, 80], [0, 60, 80], [0, 0, 1]], [0, 0, 0, 0], 0.9, (SIZE, SIZE), look_down_pose(HEIGHT))


def paint(cam: UnifiedCamera, boxes, colours, background=GREY) -> torch.Tensor:
    """A (3, H, W) uint8 image: ``background`` with each box's projected region in its colour."""
    img = torch.tensor(background, dtype=torch.uint8)[:, None, None].repeat(1, cam.height, cam.width)
    for box, colour in zip(boxes, colours):
        m = box_mask(cam, torch.tensor(box, dtype=F64))
        img[:, m] = torch.tensor(colour, dtype=torch.uint8)[:, None]
    return img


def dataset(cam, people_per_image):
    """images (M, 3, H, W), gt_boxes (M, P, 5), gt_valid (M, P) for lists of boxes per image."""
    p = max(len(x) for x in people_per_image)
    images = torch.stack([paint(cam, people, [RED] * len(people)) for people in people_per_image])
    gt = torch.zeros(len(people_per_image), p, 5)
    valid = torch.zeros(len(people_per_image), p, dtype=torch.bool)
    for i, people in enumerate(people_per_image):
        for j, box in enumerate(people):
            gt[i, j] = torch.tensor(box)
            valid[i, j] = True
    return images, gt, valid


def start_env(cam, box, people=((PERSON,),), images=None, num_envs=1, **kwargs) -> OmniDetectionEnv:
    """An eval-mode env whose only start box is ``box`` (z = 0), so every slot begins there."""
    imgs, gt, valid = dataset(cam, people)
    return OmniDetectionEnv(
        cam, imgs if images is None else images, gt, valid, num_envs=num_envs, crop_size=kwargs.pop("crop_size", 24),
        mode="eval", num_starts=1, start_rho=box[0], start_offset=box[1], start_size=(box[3], box[4]), **kwargs,
    )


def act(env, td, actions):
    """Step every slot with its action index; returns (the step's ``next`` TensorDict, the td to continue from)."""
    actions = torch.as_tensor(actions).reshape(env.num_envs)
    td.set("action", torch.nn.functional.one_hot(actions, NUM_ACTIONS))
    out = env.step(td)
    return out["next"], step_mdp(out)


def iou(cam, a, b) -> float:
    return float(box_iou(cam, torch.tensor(a, dtype=F64), torch.tensor(b, dtype=F64)))


def moved(box, action):
    """The move rules of omni.py's docstring, by hand, in float64 (no clamping)."""
    rho, beta, z, w, h = box
    dbeta = 2 * math.atan(w / (2 * rho))
    rules = {
        0: (rho + ALPHA * w, beta, z, w, h),
        1: (rho - ALPHA * w, beta, z, w, h),
        2: (rho, beta + ALPHA * dbeta, z, w, h),
        3: (rho, beta - ALPHA * dbeta, z, w, h),
        4: (rho, beta, z, w * (1 + ALPHA), h),
        5: (rho, beta, z, w * (1 - ALPHA), h),
        6: (rho, beta, z, w, h * (1 + ALPHA)),
        7: (rho, beta, z, w, h * (1 - ALPHA)),
        8: box,
    }
    return rules[action]


def imaged(box) -> bool:
    """Whether all four corners are imaged: z_cam / |x| > -min(xi, 1/xi) with xi = 0.9 (camera module rule)."""
    rho, beta, _, w, h = box
    horizontal = math.hypot(rho, w / 2)
    return all((HEIGHT - z) / math.hypot(horizontal, HEIGHT - z) > -0.9 for z in (0.0, h))


# ---------------------------------------------------------------------- specs
SPEC_CASES = {
    "enclosing": dict(crop_mode="enclosing"),
    "rectified": dict(crop_mode="rectified"),
    "enclosing+history+features": dict(crop_mode="enclosing", history_length=3, box_features=True),
    "rectified+history": dict(crop_mode="rectified", history_length=2),
    "enclosing+features": dict(crop_mode="enclosing", box_features=True),
    "rectified+no_undo": dict(crop_mode="rectified", history_length=2, no_undo=True),
}


@pytest.mark.parametrize("case", list(SPEC_CASES))
def test_check_env_specs_omni(cam, case):
    images, gt, valid = dataset(cam, [(PERSON,), (OTHER, PERSON)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=3, crop_size=24, seed=0, max_steps=4, **SPEC_CASES[case])
    check_env_specs(env, seed=0)
    ro = env.rollout(6, FixedActions([0, 2, 5, 1, 3, 6]), break_when_any_done=False)  # crosses resets (max_steps 4)
    assert env.observation_spec.is_in(ro[:, -1].exclude("action", "next"))
    keys = set(ro.keys())
    assert ("action_history" in keys) == bool(SPEC_CASES[case].get("history_length"))
    assert ("box_features" in keys) == bool(SPEC_CASES[case].get("box_features"))
    if "action_history" in keys:
        # newest first: after steps with actions a0, a1 the history holds one-hots of a1, a0
        hist = ro["next", "action_history"][:, 1].reshape(3, -1, NUM_ACTIONS)
        a = ro["action"].argmax(-1)
        assert torch.equal(hist[:, 0].argmax(-1), a[:, 1]) and torch.equal(hist[:, 1].argmax(-1), a[:, 0])


def test_check_env_specs_image_box(cam):
    images, gt, valid = dataset(cam, [(PERSON,), (OTHER, PERSON)])
    env = ImageBoxEnv.distorted(cam, images, gt, valid, num_envs=3, crop_size=24, seed=0, history_length=2, box_features=True)
    check_env_specs(env, seed=0)


def test_check_env_specs_panorama(cam):
    from omnidrl.data.unwarp import Unwarper

    images, gt, valid = dataset(cam, [(PERSON,), (OTHER,)])
    env = ImageBoxEnv.panorama(Unwarper(cam, 256, 64), images, gt, valid, num_envs=2, crop_size=24, seed=0)
    check_env_specs(env, seed=0)
    assert env.images.shape[-2:] == (64, 256)


def test_panorama_with_padded_ground_truth(cam):
    from omnidrl.data.unwarp import Unwarper

    images, gt, valid = dataset(cam, [(PERSON,), (OTHER, PERSON)])
    env = ImageBoxEnv.panorama(Unwarper(cam, 256, 64), images, gt, valid, num_envs=2, crop_size=24, seed=0)
    assert env.gt_area[0, 1] == 0 and (env.gt_area[1] > 0).all()


def test_bad_inputs_raise(cam):
    images, gt, valid = dataset(cam, [(PERSON,)])
    with pytest.raises(ValueError, match="crop_mode"):
        OmniDetectionEnv(cam, images, gt, valid, crop_mode="square")
    with pytest.raises(ValueError, match="images"):
        OmniDetectionEnv(cam, images.float(), gt, valid)
    with pytest.raises(ValueError, match="image_size"):
        OmniDetectionEnv(cam, images[..., :120], gt, valid)
    with pytest.raises(ValueError, match="rho_bounds"):
        OmniDetectionEnv(cam, images, gt, valid, rho_bounds=(2.0, 1.0))
    env = OmniDetectionEnv(cam, images, gt, valid, mode="eval")
    with pytest.raises(ValueError, match="start index"):
        env.set_eval_pairs(torch.tensor([[0, 6]]))
    with pytest.raises(ValueError, match="mode"):
        OmniDetectionEnv(cam, images, gt, valid, mode="test")


def test_wrong_box_dimension_raises_a_clear_error(cam):
    images, gt, valid = dataset(cam, [(PERSON,)])
    with pytest.raises(ValueError, match="gt_boxes"):
        OmniDetectionEnv(cam, images, gt[..., :4], valid)


# ---------------------------------------------------------------------- partial resets, determinism
def test_partial_reset_only_touches_masked_slots(cam):
    images, gt, valid = dataset(cam, [(PERSON,), (OTHER,), (PERSON, OTHER)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=4, crop_size=24, seed=1)
    td = env.reset()
    for a in (0, 2, 5):
        _, td = act(env, td, [a] * 4)
    before = {k: td[k].clone() for k in ("box", "image_index", "step_count", "pixels")}
    state = {"box": env.box.clone(), "image_index": env.image_index.clone(), "step_count": env.step_count.clone(),
             "images": env.images.clone()}
    mask = torch.tensor([True, False, True, False])
    td.set("_reset", mask[:, None])
    after = env.reset(td)
    keep = ~mask
    # both the returned observation and the env's own per-slot state of unmasked slots are untouched
    for k, v in before.items():
        assert torch.equal(after[k][keep], v[keep]), k
    for k, v in state.items():
        assert torch.equal(getattr(env, k)[keep], v[keep]), k
    assert (after["step_count"][mask] == 0).all() and (before["step_count"][mask] == 3).all()
    assert not torch.equal(after["box"][mask], before["box"][mask])  # fresh random starts
    assert torch.equal(env.images[mask], images[after["image_index"][mask]])
    # the reset slots' observation (computed for those slots only, with the start's overlap reused)
    # equals a fresh observation of every slot, and its IoU equals the geometry module's
    full = env._observe()
    for k in ("pixels", "iou", "person_coverage", "target_box", "crop_bounds"):
        assert torch.allclose(after[k][mask].float(), full[k][mask].float(), atol=1e-5), k
    for i in mask.nonzero().flatten().tolist():
        j = int(after["image_index"][i])
        ious = box_iou(cam, after["box"][i].double().expand(int(valid[j].sum()), 5), gt[j][valid[j]].double())
        assert after["iou"][i, 0].item() == pytest.approx(ious.max().item(), abs=2e-3)
    nxt, _ = act(env, after, [2] * 4)
    assert nxt["step_count"][:, 0].tolist() == [1, 4, 1, 4]


def test_crop_rectangles_matches_kornia_crop_and_resize():
    kornia = pytest.importorskip("kornia")
    from omnidrl.envs.base import crop_rectangles

    g = torch.Generator().manual_seed(0)
    images = torch.rand(5, 3, 60, 80, generator=g) * 255
    u0, v0 = torch.rand(5, generator=g) * 40, torch.rand(5, generator=g) * 30
    rects = torch.stack((u0, v0, u0 + 5 + torch.rand(5, generator=g) * 35, v0 + 5 + torch.rand(5, generator=g) * 25), -1)
    quad = rects[:, [[0, 1], [2, 1], [2, 3], [0, 3]]]  # (N, 4, 2): tl, tr, br, bl
    expected = kornia.geometry.transform.crop_and_resize(images, quad, (17, 17), align_corners=True)
    assert (crop_rectangles(images, rects, 17) - expected).abs().max() < 1e-2
    # by slot: crops of images[slots] without gathering them
    slots = torch.tensor([4, 1, 1])
    assert torch.allclose(crop_rectangles(images, rects[:3], 17, slots), crop_rectangles(images[slots], rects[:3], 17), atol=1e-5)
    # corners of the crop are the rectangle's corner pixels
    r = torch.tensor([[10.0, 5.0, 30.0, 25.0]])
    c = crop_rectangles(images[:1], r, 9)
    assert torch.allclose(c[0, :, 0, 0], images[0, :, 5, 10]) and torch.allclose(c[0, :, -1, -1], images[0, :, 25, 30])


@pytest.mark.parametrize("backend", ["kornia", "torch"])
def test_sample_grid_by_slot_reads_each_rows_image(backend):
    """Rows reading one image are sampled in one call on a tall grid: every row equals
    torch's grid_sample of its own image and grid, called alone."""
    from omnidrl.envs.base import sample_grid

    g = torch.Generator().manual_seed(1)
    images = torch.rand(5, 3, 40, 50, generator=g) * 255
    grid = torch.rand(12, 7, 9, 2, generator=g) * 2.2 - 1.1  # some samples outside: zeros
    for slots in (torch.tensor([3, 1, 3, 0, 0, 0, 4, 1, 3, 2, 2, 3]), torch.arange(5).flip(0)):
        n = slots.numel()
        got = sample_grid(images, grid[:n], slots, backend)
        for i, s in enumerate(slots.tolist()):
            alone = torch.nn.functional.grid_sample(images[s : s + 1], grid[i : i + 1], mode="bilinear", padding_mode="zeros",
                                                    align_corners=True)
            torch.testing.assert_close(got[i : i + 1], alone, rtol=0, atol=1e-4)
    assert sample_grid(images, grid[:0], torch.zeros(0, dtype=torch.long), backend).shape == (0, 3, 7, 9)


def _smooth_images(n: int, h: int, w: int, seed: int) -> torch.Tensor:
    """(n, 3, h, w) float in [0, 255]: noise blurred to a few-pixel scale (the grey-level steps of a photograph)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(n, 3, h // 4 + 2, w // 4 + 2, generator=g) * 255
    return torch.nn.functional.interpolate(noise, size=(h, w), mode="bicubic", align_corners=True).clamp(0, 255)


def test_opencv_backend_samples_within_a_grey_level_of_grid_sample():
    """OpenCV's remap against torch's grid_sample. Its positions are rounded to 1/32 pixel, so a sample can be off
    by at most a 64th of the steepest grey-level step around it (half a 32nd): on smooth images (steps of a few
    levels a pixel) a fraction of a level, at the image border (a step to the zeros outside, up to 255) at most
    255/64; uint8 images give uint8 samples, one rounding more. Zeros outside the image; rows in any slot order and
    tall grids split over several calls give the same numbers as one row alone."""
    from omnidrl.envs import base
    from omnidrl.envs.base import sample_grid

    g = torch.Generator().manual_seed(3)
    floats = _smooth_images(5, 40, 50, seed=2)
    uint8 = floats.add(0.5).to(torch.uint8)
    grid = torch.rand(12, 7, 9, 2, generator=g) * 2.4 - 1.2  # some samples outside: zeros
    grid[0, 0, 0] = torch.tensor([-3.0, 0.0])  # far outside
    slots = torch.tensor([3, 1, 3, 0, 0, 0, 4, 1, 3, 2, 2, 3])
    want = sample_grid(floats, grid, slots, "torch")
    got = sample_grid(floats, grid, slots, "opencv")
    assert got.dtype == torch.float32 and got.shape == want.shape
    u, v = (grid[..., 0] + 1) * 0.5 * 49, (grid[..., 1] + 1) * 0.5 * 39  # pixel positions
    inside = ((u >= 0) & (u <= 49) & (v >= 0) & (v <= 39))[:, None].expand_as(got)
    steps = torch.cat([floats.diff(dim=d).abs().flatten() for d in (2, 3)])
    diff = (got - want).abs()  # on average a 128th of a pixel's step (positions off by a uniform ±1/64)
    assert float(diff[inside].max()) <= float(steps.max()) / 64 + 1e-3
    assert float(diff[inside].mean()) <= float(steps.mean()) / 64
    assert float(diff.max()) <= 255 / 64 + 1e-3 and float(diff.max()) > 0  # not grid_sample's numbers
    assert float(got[0, :, 0, 0].abs().max()) == 0.0
    want8 = sample_grid(uint8.float(), grid, slots, "torch")
    got8 = sample_grid(uint8, grid, slots, "opencv")
    assert got8.dtype == torch.uint8 and got8.is_contiguous(memory_format=torch.channels_last)
    assert float((got8.float() - want8).abs().max()) <= 255 / 64 + 0.5 + 1e-3
    # a channels-last copy is read in place and gives the same; no slots: one image per grid
    assert torch.equal(sample_grid(uint8.contiguous(memory_format=torch.channels_last), grid, slots, "opencv"), got8)
    assert torch.equal(sample_grid(uint8[slots], grid, None, "opencv"), got8)
    # row by row, and with every image's tall grid split into one-row calls
    for i, s in enumerate(slots.tolist()):
        assert torch.equal(sample_grid(uint8[s : s + 1], grid[i : i + 1], None, "opencv"), got8[i : i + 1])
    old = base._CV_ROWS
    try:
        base._CV_ROWS = 7
        assert torch.equal(sample_grid(uint8, grid, slots, "opencv"), got8)
    finally:
        base._CV_ROWS = old
    assert sample_grid(uint8, grid[:0], torch.zeros(0, dtype=torch.long), "opencv").shape == (0, 3, 7, 9)
    with pytest.raises(ValueError, match="crop_backend must be one of"):
        sample_grid(uint8, grid, slots, "cv2")


@pytest.mark.parametrize("share, mode", [(True, "rectified"), (False, "rectified"), (True, "enclosing")])
def test_an_opencv_environment_observes_the_kornia_crops_within_two_grey_levels(cam, share, mode):
    """The same search through both backends, in both crop modes: uint8 pixels within 255/64 + 1 grey levels of
    each other (see the test above), a fraction of one on average, the same boxes; without crop_bounds the key is
    in neither the observation nor the spec."""
    images = _smooth_images(2, SIZE, SIZE, seed=5).add(0.5).to(torch.uint8)
    gt, valid = torch.tensor([[PERSON], [OTHER]], dtype=torch.float32), torch.ones(2, 1, dtype=torch.bool)
    obs = {}
    for backend in ("kornia", "opencv"):
        env = OmniDetectionEnv(cam, images, gt, valid, num_envs=4, mode="eval", crop_size=24, crop_mode=mode,
                               crop_grid=8, crop_backend=backend, share_images=share, crop_bounds=backend == "kornia")
        td = env.reset()
        steps = [td]
        for a in (0, 2, 4, 6):
            td = step_mdp(env.step(td.set("action", torch.nn.functional.one_hot(torch.full((4,), a), NUM_ACTIONS))))
            steps.append(td)
        obs[backend] = steps
        assert ("crop_bounds" in env.observation_spec.keys()) == (backend == "kornia")
        assert ("crop_bounds" in td.keys()) == (backend == "kornia")
        if backend == "opencv":
            check_env_specs(env)
    for a, b in zip(obs["kornia"], obs["opencv"]):
        assert b["pixels"].dtype == torch.uint8 and torch.equal(a["box"], b["box"])
        assert float(a["pixels"].float().std()) > 10
        diff = (a["pixels"].int() - b["pixels"].int()).abs()
        assert int(diff.max()) <= 5 and float(diff.float().mean()) < 0.3


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_evaluation_starts_reuse_their_sampling_positions(cam, backend):
    """An evaluation env projects the test starts' crop positions once: its observations, at the starts and after
    moves, with some slots reset part way, are the crops :meth:`crop` gives the same boxes on their own."""
    images = _smooth_images(2, SIZE, SIZE, seed=7).add(0.5).to(torch.uint8)
    env = OmniDetectionEnv(cam, images, torch.tensor([[PERSON], [OTHER]]), torch.ones(2, 1, dtype=torch.bool), num_envs=5,
                           mode="eval", crop_size=24, crop_mode="rectified", crop_grid=8, crop_backend=backend,
                           share_images=True, start_rho=(1.5, 3.0), num_starts=4)
    td = env.reset()
    for t, a in enumerate((0, 3, 5, 1)):
        direct = env.crop(env.box, env.crop_images(), env.image_index, env.image_index)[0]
        assert torch.equal(td["pixels"], as_pixels(direct)), t
        td = step_mdp(env.step(td.set("action", torch.nn.functional.one_hot(torch.full((5,), a), NUM_ACTIONS))))
        if t == 1:  # slots 1 and 3 back to (new) starts, the others part way through their runs
            td = env.reset(td.set("_reset", torch.tensor([[False], [True], [False], [True], [False]])))
    assert env._start_positions is not None and (env.step_count.flatten() == 0).sum() == 0


@pytest.mark.parametrize("backend, mode", [("kornia", "rectified"), ("opencv", "rectified"), ("kornia", "enclosing")])
def test_start_pixels_are_what_resets_observe(cam, backend, mode):
    """start_pixels crops every test start of the given images at once (from the projected start positions where
    the env keeps them): the pixels evaluation resets observe at those (image, start) pairs."""
    from omnidrl.evaluation import score_starts

    images = _smooth_images(3, SIZE, SIZE, seed=4).add(0.5).to(torch.uint8)
    env = OmniDetectionEnv(cam, images, torch.zeros(3, 1, 5), torch.zeros(3, 1, dtype=torch.bool), num_envs=5, mode="eval",
                           crop_size=24, crop_mode=mode, crop_grid=8, crop_backend=backend, share_images=True,
                           start_rho=(1.5, 3.0), num_starts=4)
    seen = []
    score_starts(env, lambda td: seen.append(td["pixels"].clone()) or torch.zeros(td.shape[0]), images=torch.tensor([2, 0]))
    k = env.num_starts
    want = torch.cat(seen)[: 2 * k]
    got = env.start_pixels(torch.tensor([2, 0]))
    assert got.dtype == torch.uint8 and got.shape == (2 * k, 3, 24, 24) and float(got.float().std()) > 10
    assert torch.equal(got, want)


@pytest.mark.parametrize("backend", ["kornia", "opencv"])
def test_replace_images_observes_as_a_new_environment(cam, backend):
    """An environment without people given new images of the same shape observes what one built on them does (its
    start positions kept); refused for an environment with people and for images of another shape or dtype."""
    first, second = (_smooth_images(2, SIZE, SIZE, seed=s).add(0.5).to(torch.uint8) for s in (1, 2))
    none, no = torch.zeros(2, 1, 5), torch.zeros(2, 1, dtype=torch.bool)
    kwargs = dict(num_envs=3, mode="eval", crop_size=24, crop_grid=8, crop_backend=backend, share_images=True)
    reused = OmniDetectionEnv(cam, first.clone(), none, no, **kwargs)
    reused.reset()
    reused.black_out(0, torch.ones(SIZE, SIZE, dtype=torch.bool))  # a detector's inhibition of return, undone by new images
    reused.replace_images(second)
    fresh = OmniDetectionEnv(cam, second.clone(), none, no, **kwargs)
    a, b = reused.reset(), fresh.reset()
    assert torch.equal(a["pixels"], b["pixels"]) and torch.equal(reused.images, fresh.images)
    assert torch.equal(reused.start_pixels(torch.arange(2)), fresh.start_pixels(torch.arange(2)))
    with pytest.raises(ValueError, match=r"images must be uint8 \(2, 3, 160, 160\)"):
        reused.replace_images(second[:1])
    with pytest.raises(ValueError, match="images must be uint8"):
        reused.replace_images(second.float())
    with pytest.raises(ValueError, match="people belong to its images"):
        OmniDetectionEnv(cam, first, torch.tensor([[PERSON], [OTHER]]), torch.ones(2, 1, dtype=torch.bool), **kwargs
                         ).replace_images(second)


def test_the_opencv_backend_is_refused_off_the_cpu(cam):
    img = torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)
    with pytest.raises(ValueError, match="runs on the CPU only"):
        OmniDetectionEnv(cam, img, torch.zeros(1, 1, 5), torch.zeros(1, 1, dtype=torch.bool), crop_backend="opencv",
                         device="meta")


def test_black_out_is_an_environment_built_on_the_blacked_out_image(cam):
    """After ``black_out(i, mask)`` every observation equals that of an env built on the
    image with those pixels set to 0 by hand; bad arguments are refused naming them."""
    box = (2.0, 0.3, 0.0, 0.8, 1.8)
    images, gt, valid = dataset(cam, [(PERSON,), (PERSON,)])
    mask = box_mask(cam, torch.tensor(PERSON, dtype=F64))
    by_hand = images.clone()
    by_hand[1][:, mask] = 0
    for share in (True, False):
        env = start_env(cam, box, people=[(PERSON,), (PERSON,)], images=images.clone(), num_envs=2, share_images=share,
                        crop_mode="rectified")
        ref = start_env(cam, box, people=[(PERSON,), (PERSON,)], images=by_hand, num_envs=2, share_images=share,
                        crop_mode="rectified")
        before = env.reset()
        env.black_out(1, mask)
        after, want = env.reset(), ref.reset()
        assert torch.equal(after["pixels"], want["pixels"]) and torch.equal(env.images, ref.images)
        assert not torch.equal(before["pixels"][1], after["pixels"][1]) and torch.equal(before["pixels"][0], after["pixels"][0])
        with pytest.raises(ValueError, match="image must be an index"):
            env.black_out(2, mask)
        with pytest.raises(ValueError, match="mask must be bool"):
            env.black_out(0, mask[:-1])


class FixedActions:
    """A policy playing a fixed sequence of action indices (the same in every slot)."""

    def __init__(self, actions):
        self.actions, self.t = list(actions), 0

    def __call__(self, td):
        a = self.actions[self.t % len(self.actions)]
        self.t += 1
        return td.set("action", torch.nn.functional.one_hot(torch.full(td.batch_size, a), NUM_ACTIONS))


def test_determinism_per_seed(cam):
    images, gt, valid = dataset(cam, [(PERSON,), (OTHER,), (PERSON, OTHER)])
    seq = [0, 2, 4, TRIGGER, 1, 3, 6, 7, TRIGGER, 5]  # triggers force resets: new images and starts

    def rollout(seed, reseed=None):
        env = OmniDetectionEnv(cam, images, gt, valid, num_envs=3, crop_size=24, seed=seed, train_start="mixed")
        if reseed is not None:
            env.set_seed(reseed)
        ro = env.rollout(20, FixedActions(seq), break_when_any_done=False)
        return torch.cat((ro["box"].flatten(1), ro["image_index"].float(), ro["next", "reward"][..., 0]), -1)

    a, b, c = rollout(5), rollout(5), rollout(6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert torch.equal(rollout(0, reseed=11), rollout(1, reseed=11))  # EnvBase.set_seed reaches the env's generator

    def oracle_rollout(seed):
        env = OmniDetectionEnv(cam, images, gt, valid, num_envs=2, crop_size=24, seed=seed, max_steps=6)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            ro = env.rollout(12, GreedyIoUPolicy(env), break_when_any_done=False)
        return torch.cat((ro["box"].flatten(1), ro["action"].long().argmax(-1).float()), -1)

    assert torch.equal(oracle_rollout(3), oracle_rollout(3))
    assert not torch.equal(oracle_rollout(3), oracle_rollout(4))


# ---------------------------------------------------------------------- actions
def test_action_rules(cam):
    start = (2.2, 0.4, 0.0, 0.7, 1.5)
    env = start_env(cam, start, num_envs=NUM_ACTIONS)
    td = env.reset()
    nxt, _ = act(env, td, list(range(NUM_ACTIONS)))
    expected = torch.tensor([moved(start, a) for a in range(NUM_ACTIONS)], dtype=torch.float32)
    torch.testing.assert_close(nxt["box"], expected, rtol=0, atol=2e-6)
    # the same rules through apply_action on a batch of arbitrary shape
    box = torch.tensor(start).expand(2, NUM_ACTIONS, 5)
    torch.testing.assert_close(env.apply_action(box, torch.arange(NUM_ACTIONS).expand(2, -1)), expected.expand(2, -1, -1), rtol=0, atol=2e-6)


def test_no_undo_forbids_reversing_the_last_move(cam):
    start = (2.2, 0.4, 0.0, 0.7, 1.5)
    env = start_env(cam, start, num_envs=4, no_undo=True)
    td = env.reset()
    assert td["action_mask"].all()  # nothing to reverse yet
    nxt, td = act(env, td, [0, 2, 4, 6])  # rho+, beta+, w+, h+
    mask = nxt["action_mask"]
    for slot, inverse in enumerate([1, 3, 5, 7]):
        assert not mask[slot, inverse] and mask[slot].sum() == NUM_ACTIONS - 1
    before = nxt["box"].clone()
    # a forbidden move is refused: the box stays, the reward is 0, and the mask stays as it was
    nxt, td = act(env, td, [1, 3, 5, 7])
    torch.testing.assert_close(nxt["box"], before)
    assert (nxt["reward"] == 0).all() and torch.equal(nxt["action_mask"], mask)
    # another move is applied; then its reverse is the one forbidden
    nxt, td = act(env, td, [2, 0, 6, 4])
    torch.testing.assert_close(nxt["box"][0], torch.tensor(moved(tuple(before[0].tolist()), 2), dtype=torch.float32), rtol=0, atol=2e-6)
    assert [int((~m).nonzero()) for m in nxt["action_mask"]] == [3, 1, 7, 5]
    # a reset clears the rule, and without the option there is no mask at all
    td.set("_reset", torch.tensor([[True], [False], [False], [False]]))
    td = env.reset(td)
    assert td["action_mask"][0].all() and not td["action_mask"][1].all()
    assert "action_mask" not in start_env(cam, start).reset().keys()


def test_no_undo_move_refused_by_bounds_is_not_a_last_move(cam):
    # rho+ cannot pass rho_bounds' 8.0 here, so the last move applied is still beta+
    env = start_env(cam, (8.0, 0.5, 0.0, 1.0, 1.0), no_undo=True)
    td = env.reset()
    _, td = act(env, td, [2])
    nxt, td = act(env, td, [0])
    assert not nxt["action_mask"][0, 3] and nxt["action_mask"][0, 1]


def test_greedy_oracle_and_q_actor_respect_the_action_mask(cam):
    """Both never pick a forbidden move, even where it is their best."""
    from omnidrl.agent import Agent

    # on the person, beta+ overshoots: the oracle's best move is then back (beta-), which no_undo forbids
    picks = {}
    for rule in (False, True):
        env = start_env(cam, PERSON, no_undo=rule)
        _, td = act(env, env.reset(), [2])
        picks[rule] = int(GreedyIoUPolicy(env, trigger_iou=0.99)(td.clone())["action"][0].argmax())
    assert picks[False] == 3 and picks[True] not in (3, TRIGGER)
    assert not td["action_mask"][0, 3]
    # a Q-actor whose highest value is the forbidden action takes the next best
    q = torch.tensor([0.0, 0.1, 0.2, 5.0, 0.3, 0.0, 0.0, 0.0, 1.0])

    class FixedQ(torch.nn.Module):
        def forward(self, pixels):
            return q.expand(pixels.shape[0], -1)

    actor = Agent(FixedQ(), env).actor
    out = actor(td.clone())
    assert out["action"][0].argmax() == TRIGGER
    assert out["action_value"][0, 3] < -1e30  # what Boltzmann and the Double-DQN target then see
    probs = BoltzmannExploration(1.0, 1.0, 10).probabilities(out["action_value"][0])
    assert probs[3] == 0 and torch.isclose(probs.sum(), torch.tensor(1.0))


@pytest.mark.parametrize(
    "start, action, expected",
    [
        ((2.0, 0.5, 0.0, 2.9, 1.7), 4, (2.0, 0.5, 0.0, 3.0, 1.7)),  # w 3.48 -> w_bounds max 3.0
        ((2.0, 0.5, 0.0, 0.55, 2.9), 6, (2.0, 0.5, 0.0, 0.55, 3.0)),  # h 3.48 -> h_bounds max 3.0
        ((2.0, 0.5, 0.0, 0.55, 0.35), 7, (2.0, 0.5, 0.0, 0.55, 0.3)),  # h 0.28 -> h_bounds min 0.3
        ((0.35, 0.5, 0.0, 0.5, 1.0), 1, (0.3, 0.5, 0.0, 0.5, 1.0)),  # rho 0.25 -> rho_bounds min 0.3
        ((7.9, 0.5, 0.0, 1.0, 1.0), 0, (8.0, 0.5, 0.0, 1.0, 1.0)),  # rho 8.1 -> rho_bounds max 8.0
    ],
)
def test_action_bounds_clamp(cam, start, action, expected):
    assert imaged(expected)
    env = start_env(cam, start)
    nxt, _ = act(env, env.reset(), [action])
    torch.testing.assert_close(nxt["box"][0], torch.tensor(expected, dtype=torch.float32), rtol=0, atol=2e-6)


def test_refused_moves_keep_the_box(cam):
    # h+ from h = 2.2 at rho = 0.5 puts the top corners at 2.64 m: below -0.9 in z/|x|, unimaged
    tall = (0.5, 0.5, 0.0, 0.5, 2.2)
    assert imaged(tall) and not imaged(moved(tall, 6))
    # w+ from w = 2.0 at rho = 0.3: angular width 2 atan(2.4 / 0.6) = 152 deg > 150 deg
    wide = (0.3, -1.0, 0.0, 2.0, 1.0)
    assert math.degrees(2 * math.atan(2.4 / 0.6)) > 150 and imaged(moved(wide, 4))
    for start, action in ((tall, 6), (wide, 4)):
        env = start_env(cam, start, people=((OTHER,),))
        td = env.reset()
        nxt, _ = act(env, td, [action])
        torch.testing.assert_close(nxt["box"][0], torch.tensor(start, dtype=torch.float32))
        assert nxt["reward"].item() == 0 and not nxt["done"].item()
        # the opposite move is allowed
        env = start_env(cam, start, people=((OTHER,),))
        nxt, _ = act(env, env.reset(), [action + 1])
        torch.testing.assert_close(nxt["box"][0], torch.tensor(moved(start, action + 1), dtype=torch.float32), rtol=0, atol=2e-6)


def test_beta_wraps(cam):
    start = (2.0, math.pi - 0.02, 0.0, 0.55, 1.7)
    env = start_env(cam, start, num_envs=2)
    td = env.reset()
    assert td["box"][0, 1] == pytest.approx(math.pi - 0.02, abs=1e-6)
    nxt, _ = act(env, td, [2, 3])
    raw = moved(start, 2)[1]
    assert raw > math.pi
    assert nxt["box"][0, 1].item() == pytest.approx(raw - 2 * math.pi, abs=1e-5)  # wrapped to (-pi, pi]
    assert nxt["box"][1, 1].item() == pytest.approx(moved(start, 3)[1], abs=1e-5)


# ---------------------------------------------------------------------- rewards and episode ends
def test_move_reward_is_the_sign_of_the_iou_change(cam):
    near = (PERSON[0] - ALPHA * PERSON[3],) + PERSON[1:]  # rho+ lands exactly on the person
    env = start_env(cam, near, num_envs=4)
    td = env.reset()
    actions = [0, 1, 4, 7]
    nxt, _ = act(env, td, actions)
    before = iou(cam, near, PERSON)
    assert td["iou"][0].item() == pytest.approx(before, abs=2e-3)
    for slot, a in enumerate(actions):
        after = iou(cam, moved(near, a), PERSON)
        assert abs(after - before) > 0.01  # a clear change, so its sign is well defined
        assert nxt["reward"][slot].item() == math.copysign(1.0, after - before), a
        assert nxt["iou"][slot].item() == pytest.approx(after, abs=2e-3)
    assert nxt["reward"][0].item() == 1.0 and nxt["reward"][1].item() == -1.0
    assert nxt["iou"][0].item() == pytest.approx(1.0, abs=1e-3)
    assert not nxt["done"].any()


def test_move_reward_zero_when_iou_unchanged(cam):
    far = (2.0, PERSON[1] + math.pi, 0.0, 0.6, 1.7)  # opposite side of the camera
    env = start_env(cam, far, num_envs=2)
    nxt, _ = act(env, env.reset(), [4, 6])
    for a in (4, 6):
        assert iou(cam, far, PERSON) == 0 and iou(cam, moved(far, a), PERSON) == 0
    assert (nxt["reward"] == 0).all() and (nxt["iou"] == 0).all()


def test_trigger_reward_and_termination(cam):
    # starts: on the person, slightly off (IoU >= 0.6), further off (0 < IoU < 0.6), away (IoU 0)
    dbeta = 2 * math.atan(PERSON[3] / (2 * PERSON[0]))
    starts = [PERSON, (PERSON[0] + 0.1,) + PERSON[1:], (PERSON[0], PERSON[1] + 0.6 * dbeta) + PERSON[2:], (2.0, -2.0, 0.0, 0.55, 1.7)]
    truth = [iou(cam, s, PERSON) for s in starts]
    assert truth[0] > 0.99 and 0.6 <= truth[1] < 0.99 and 0 < truth[2] < 0.6 and truth[3] == 0
    for start, value in zip(starts, truth):
        env = start_env(cam, start)
        td = env.reset()
        nxt, _ = act(env, td, [TRIGGER])
        assert nxt["reward"].item() == (10.0 if value >= 0.6 else -10.0), value
        assert nxt["terminated"].item() and nxt["done"].item() and not nxt["truncated"].item()
        torch.testing.assert_close(nxt["box"], td["box"])  # the trigger does not move the box
    env = start_env(cam, starts[2], iou_threshold=0.8 * truth[2], trigger_reward=3.0)  # the knobs are honoured
    assert act(env, env.reset(), [TRIGGER])[0]["reward"].item() == 3.0
    # reward_iou moves the rewarded IoU alone: a trigger between tau and it is punished
    for value, reward_iou, expected in ((truth[1], truth[1] + 0.01, -10.0), (truth[1], truth[1] - 0.01, 10.0), (truth[2], truth[2] - 0.01, 10.0)):
        env = start_env(cam, starts[truth.index(value)], reward_iou=reward_iou)
        assert env.iou_threshold == 0.6 and act(env, env.reset(), [TRIGGER])[0]["reward"].item() == expected
    with pytest.raises(ValueError, match="reward_iou"):
        start_env(cam, PERSON, reward_iou=1.5)


def test_truncation_at_max_steps(cam):
    env = start_env(cam, (2.0, -2.0, 0.0, 0.55, 1.7), num_envs=2, max_steps=3)
    td = env.reset()
    for t, actions in enumerate(([0, 2], [1, 3], [0, TRIGGER])):
        nxt, td = act(env, td, actions)
        assert nxt["step_count"].flatten().tolist() == [t + 1, t + 1]
    assert nxt["truncated"][0].item() and not nxt["terminated"][0].item() and nxt["done"][0].item()
    assert nxt["terminated"][1].item() and not nxt["truncated"][1].item()  # a trigger at the limit terminates
    env = start_env(cam, (2.0, -2.0, 0.0, 0.55, 1.7), max_steps=3)
    td = env.reset()
    for _ in range(2):
        nxt, td = act(env, td, [0])
        assert not nxt["done"].item()


# ---------------------------------------------------------------------- crops
def ramp(cam) -> torch.Tensor:
    """Channel 0 = u, channel 1 = v, channel 2 = 7: bilinear sampling of it is exact."""
    v, u = torch.meshgrid(torch.arange(cam.height, dtype=torch.float32), torch.arange(cam.width, dtype=torch.float32), indexing="ij")
    return torch.stack((u, v, torch.full_like(u, 7.0))).to(torch.uint8)[None]


@pytest.mark.parametrize("box", [(2.0, 0.3, 0.0, 0.6, 1.2), (1.2, -2.0, 0.0, 0.8, 1.0), (3.0, 2.8, 0.0, 0.5, 1.0)])
def test_enclosing_crop_samples_the_box_image_bounds(cam, box):
    s = 24
    env = start_env(cam, box, images=ramp(cam), crop_size=s)
    td = env.reset()
    bounds = box_image_bounds(cam, torch.tensor(box, dtype=F64))
    torch.testing.assert_close(td["crop_bounds"][0].double(), bounds, rtol=0, atol=1e-3)
    u0, v0, u1, v1 = bounds.tolist()
    k = torch.arange(s, dtype=F64) / (s - 1)
    px = td["pixels"][0].double()
    # output column j samples u0 + j (u1 - u0) / (s - 1), row i samples v0 + i (v1 - v0) / (s - 1); crops are rounded
    assert (px[0] - (u0 + k * (u1 - u0))[None, :]).abs().max() <= 0.5 + 1e-3
    assert (px[1] - (v0 + k * (v1 - v0))[:, None]).abs().max() <= 0.5 + 1e-3
    assert (px[2] == 7).all()


def test_rectified_crop_samples_the_rectangle(cam):
    box = (2.0, 0.3, 0.0, 0.6, 1.2)
    s = 16
    env = start_env(cam, box, images=ramp(cam), crop_size=s, crop_mode="rectified")
    px = env.reset()["pixels"][0].double()
    # by hand: row i at height h (1 - i/(s-1)), column j from the beta+ side (viewer's left) to beta-
    rho, beta, _, w, h = box
    t = torch.linspace(0, 1, s, dtype=F64)
    centre = torch.tensor([rho * math.cos(beta), rho * math.sin(beta), 0.0], dtype=F64)
    tangent = torch.tensor([-math.sin(beta), math.cos(beta), 0.0], dtype=F64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    points = centre + (w / 2 - w * t)[None, :, None] * tangent + (h * (1 - t))[:, None, None] * up
    uv = cam.project_world(points)
    assert (px[0] - uv[..., 0]).abs().max() <= 0.5 + 1e-3
    assert (px[1] - uv[..., 1]).abs().max() <= 0.5 + 1e-3


@pytest.mark.parametrize("mode", ["enclosing", "rectified"])
def test_crop_context_widens_the_crop_around_the_box(cam, mode):
    """With context c = 1/4 a 13-sample crop spans 1.5 box extents in steps of 1/8: its middle
    9 x 9 samples are the 9-sample crop without context (same points, by hand)."""
    box = (2.0, 0.3, 0.0, 0.6, 1.2)
    plain = start_env(cam, box, images=ramp(cam), crop_size=9, crop_mode=mode).reset()
    wide = start_env(cam, box, images=ramp(cam), crop_size=13, crop_mode=mode, crop_context=0.25).reset()
    diff = (wide["pixels"][0, :, 2:11, 2:11].int() - plain["pixels"][0].int()).abs()
    assert diff.max() <= 1  # both are rounded to integers
    torch.testing.assert_close(wide["crop_bounds"], plain["crop_bounds"])  # the box's own bounds
    # and the outer ring is really outside the box: the ramp's u and v reach beyond the plain crop's range
    u_plain, u_wide = plain["pixels"][0, 0].int(), wide["pixels"][0, 0].int()
    assert u_wide.max() > u_plain.max() + 2 or u_wide.min() < u_plain.min() - 2


def test_crop_context_beyond_the_field_of_view_is_black(cam):
    # a tall box far out: its context reaches past the image's edge; those samples are 0, none is NaN
    box = (4.0, 0.0, 0.0, 1.0, 2.5)
    image = torch.full((1, 3, cam.height, cam.width), 200, dtype=torch.uint8)
    env = start_env(cam, box, images=image, crop_size=24, crop_mode="rectified", crop_context=0.5)
    px = env.reset()["pixels"][0]
    assert (px == 0).any() and (px == 200).any()
    with pytest.raises(ValueError, match="crop_context"):
        start_env(cam, box, crop_context=-0.1)
    with pytest.raises(ValueError, match="crop_context"):
        start_env(cam, box, crop_context=float("nan"))


def test_rectified_crop_of_a_painted_region_is_uniform(cam):
    person = (2.0, 0.3, 0.0, 0.6, 1.2)
    image = paint(cam, [person], [RED])[None]
    env = start_env(cam, person, images=image, crop_size=20, crop_mode="rectified")
    px = env.reset()["pixels"][0].int()
    red = (px - torch.tensor(RED)[:, None, None]).abs().amax(0) <= 2
    # the outer rows and columns sample the region's edge (a crop sample is 1.5 image pixels apart here)
    assert red[3:-3, 3:-3].all() and red[1:-1, 1:-1].float().mean() >= 0.9
    # the enclosing crop of the same box also shows background around the curved region
    env = start_env(cam, person, images=image, crop_size=20)
    px = env.reset()["pixels"][0].int()
    grey = (px - torch.tensor(GREY)[:, None, None]).abs().amax(0) <= 2
    assert grey.any() and ((px - torch.tensor(RED)[:, None, None]).abs().amax(0) <= 2).float().mean() > 0.3


# ---------------------------------------------------------------------- TorchRL integration
def test_collector_with_random_policy(cam):
    images, gt, valid = dataset(cam, [(PERSON,), (OTHER,)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=2, crop_size=24, seed=0, max_steps=5, history_length=2)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=16, total_frames=32)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = batches[-1]
    assert data.batch_size == torch.Size([2, 8])
    assert data["pixels"].dtype == torch.uint8 and data["pixels"].shape[-3:] == (3, 24, 24)
    assert data["next", "reward"].shape == (2, 8, 1)
    # every episode ends by a trigger or at max_steps = 5
    steps = torch.cat([b["next", "step_count"] for b in batches], 1)[..., 0]
    done = torch.cat([b["next", "done"] for b in batches], 1)[..., 0]
    trig = torch.cat([b["action"].long().argmax(-1) == TRIGGER for b in batches], 1)
    assert (steps <= 5).all()
    assert torch.equal(done, trig | (steps == 5))


def test_torchrl_transforms(cam):
    near = (PERSON[0] - ALPHA * PERSON[3],) + PERSON[1:]  # moves from here change the IoU: non-zero rewards
    env = start_env(cam, near, num_envs=2, max_steps=50)
    counted = TransformedEnv(env, StepCounter())  # the env's own step_count key
    check_env_specs(counted, seed=0)
    assert counted.rollout(4, FixedActions([0]))["next", "step_count"][0, :, 0].tolist() == [1, 2, 3, 4]
    tenv = TransformedEnv(env, Compose(StepCounter(max_steps=3, step_count_key="episode_steps"), RewardSum()))
    check_env_specs(tenv, seed=0)
    ro = tenv.rollout(7, FixedActions([0, 2, 1, 3]), break_when_any_done=False)
    steps = ro["next", "episode_steps"][..., 0]
    assert steps[0].tolist() == [1, 2, 3, 1, 2, 3, 1]
    assert torch.equal(ro["next", "truncated"][..., 0], steps == 3)
    # RewardSum: the running sum of the episode's rewards
    r = ro["next", "reward"][..., 0]
    assert (r != 0).any()
    expected = torch.stack((r[:, 0], r[:, :2].sum(1), r[:, :3].sum(1)), 1)
    torch.testing.assert_close(ro["next", "episode_reward"][:, :3, 0], expected)


# ---------------------------------------------------------------------- inhibition of return
def test_inhibition_of_return(cam):
    a = PERSON
    dbeta = 2 * math.atan(a[3] / (2 * a[0]))
    b = (a[0], a[1] + 3 * ALPHA * dbeta) + a[2:]  # three beta+ moves from a
    assert 0 < iou(cam, a, b) < 0.6
    images, gt, valid = dataset(cam, [(a, b)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=1, crop_size=24, mode="eval", num_starts=1, start_rho=a[0],
                           start_offset=a[1], start_size=(a[3], a[4]), continue_after_trigger=True)
    td = env.reset()
    torch.testing.assert_close(td["target_box"][0], gt[0, 0])
    nxt, td = act(env, td, [TRIGGER])  # a correct trigger on a
    assert nxt["reward"].item() == 10.0 and not nxt["done"].item()
    torch.testing.assert_close(nxt["target_box"][0], gt[0, 1])  # a is found: b is the target now
    torch.testing.assert_close(nxt["box"][0], gt[0, 0])  # the search restarts from the start box
    assert nxt["iou"].item() == pytest.approx(iou(cam, a, b), abs=2e-3)
    mask_a = box_mask(cam, torch.tensor(a, dtype=F64))
    mask_b_only = box_mask(cam, torch.tensor(b, dtype=F64)) & ~mask_a
    assert (env.images[0][:, mask_a] == 0).all()  # a's region is blacked out
    assert torch.equal(env.images[0][:, ~mask_a], images[0][:, ~mask_a])
    assert mask_b_only.any() and (env.images[0][0, mask_b_only] == RED[0]).all()
    nxt, td = act(env, td, [TRIGGER])  # a wrong trigger: penalised, the episode goes on
    assert nxt["reward"].item() == -10.0 and not nxt["done"].item()
    for _ in range(3):
        nxt, td = act(env, td, [2])
        assert nxt["reward"].item() == 1.0
    assert nxt["iou"].item() > 0.99
    nxt, td = act(env, td, [TRIGGER])
    assert nxt["reward"].item() == 10.0 and nxt["terminated"].item() and nxt["done"].item()
    assert nxt["step_count"].item() == 6
    # a reset restores the image
    td = env.reset()
    assert torch.equal(env.images[0], images[0])


def test_reward_iou_does_not_change_what_is_found(cam):
    # a trigger at 0.6 <= IoU < reward_iou is punished, yet tau still marks the person found
    a = PERSON
    dbeta = 2 * math.atan(a[3] / (2 * a[0]))
    b = (a[0], a[1] + 3 * ALPHA * dbeta) + a[2:]
    near = (a[0] + 0.1,) + a[1:]
    assert 0.6 <= iou(cam, near, a) < 0.99
    images, gt, valid = dataset(cam, [(a, b)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=1, crop_size=24, mode="eval", num_starts=1, start_rho=near[0],
                           start_offset=near[1], start_size=(near[3], near[4]), continue_after_trigger=True, reward_iou=0.995)
    nxt, _ = act(env, env.reset(), [TRIGGER])
    assert nxt["reward"].item() == -10.0 and not nxt["done"].item()
    torch.testing.assert_close(nxt["target_box"][0], gt[0, 1])  # a is found: b is the target now


# ---------------------------------------------------------------------- the oracle
def test_greedy_oracle_detects_from_the_test_starts(cam):
    people = [(PERSON,), ((1.6, -2.2, 0.0, 0.6, 1.6),), ((2.5, 2.0, 0.0, 0.5, 1.8),)]
    images, gt, valid = dataset(cam, people)
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=18, crop_size=24, mode="eval", max_steps=60)
    starts = env.test_starts().double()
    td = env.reset()
    assert td["image_index"].tolist() == [i // 6 for i in range(18)] and td["start_index"].tolist() == [i % 6 for i in range(18)]
    start_iou = torch.tensor([iou(cam, tuple(starts[k].tolist()), people[i][0]) for i, k in zip(td["image_index"].tolist(), td["start_index"].tolist())])
    torch.testing.assert_close(td["iou"][:, 0], start_iou.float(), rtol=0, atol=2e-3)
    policy = GreedyIoUPolicy(env)
    finished = torch.zeros(18, dtype=torch.bool)
    final_iou, reward = torch.zeros(18), torch.zeros(18)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(60):
            td = policy(td)
            out = env.step(td)
            nxt = out["next"]
            new = nxt["done"][:, 0] & ~finished
            final_iou[new], reward[new] = nxt["iou"][new, 0], nxt["reward"][new, 0]
            finished |= nxt["done"][:, 0]
            if finished.all():
                break
            td = step_mdp(out)
    assert finished.all()
    reachable = start_iou > 0
    assert reachable.sum() >= 3 and all(reachable.view(3, 6).any(1))
    assert (final_iou[reachable] >= 0.6).all()
    assert (reward[reachable] == 10.0).all()
    # every image is found from its best start, as the test protocol needs
    best = start_iou.view(3, 6).argmax(1) + torch.arange(3) * 6
    assert (final_iou[best] >= 0.6).all()


def test_greedy_oracle_rejects_foreign_batches(cam):
    images, gt, valid = dataset(cam, [(PERSON,)])
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=2, crop_size=24)
    with pytest.raises(ValueError, match="batch"):
        GreedyIoUPolicy(env)(TensorDict({"box": torch.zeros(3, 5), "iou": torch.zeros(3, 1)}, [3]))
    with pytest.raises(TypeError):
        GreedyIoUPolicy(object())


# ---------------------------------------------------------------------- the image-domain baseline
def test_image_box_actions_and_iou(cam):
    images, gt, valid = dataset(cam, [(PERSON,)])
    starts = torch.tensor([[0.5, 0.5, 0.25, 0.25]])  # a 40 x 40 box at the image centre
    env = ImageBoxEnv.distorted(cam, images, gt, valid, mask_scale=1, starts=starts, num_envs=NUM_ACTIONS, crop_size=24, mode="eval")
    td = env.reset()
    torch.testing.assert_close(td["box"][0], torch.tensor([80.0, 80.0, 40.0, 40.0]))
    nxt, _ = act(env, td, list(range(NUM_ACTIONS)))
    d, big, small = ALPHA * 40, 40 * (1 + ALPHA), 40 * (1 - ALPHA)
    expected = torch.tensor([[80 + d, 80, 40, 40], [80 - d, 80, 40, 40], [80, 80 - d, 40, 40], [80, 80 + d, 40, 40],
                             [80, 80, big, big], [80, 80, small, small], [80, 80, 40, small], [80, 80, small, 40], [80, 80, 40, 40]])
    torch.testing.assert_close(nxt["box"], expected)
    # IoU against the person's pixel mask, counted directly (rectangle [u0, u1) x [v0, v1) of pixel indices)
    mask = box_mask(cam, torch.tensor(PERSON, dtype=F64))
    rects = torch.tensor([[120.0, 50.0, 40.0, 44.0], [133.0, 49.0, 48.0, 36.0], [80.0, 80.0, 40.0, 40.0]])
    got = env.pairwise_iou(rects.expand(NUM_ACTIONS, 3, 4), torch.arange(NUM_ACTIONS))  # (slots, 3, P)
    for k, (x, y, w, h) in enumerate(rects.tolist()):
        r = torch.zeros_like(mask)
        r[int(y - h / 2): int(y + h / 2), int(x - w / 2): int(x + w / 2)] = True
        direct = (r & mask).sum() / (r | mask).sum()
        assert got[0, k, 0].item() == pytest.approx(direct.item(), abs=1e-4)
    assert got[0, 1, 0] > 0.4  # the rectangle enclosing the curved region


def test_panorama_ground_truth_across_the_seam(cam):
    from omnidrl.data.unwarp import Unwarper

    seam = (2.0, math.pi - 0.02, 0.0, 0.55, 1.7)
    away = (2.0, 0.5, 0.0, 0.55, 1.7)  # the same person at another azimuth: the same panorama area
    images, gt, valid = dataset(cam, [(seam,), (away,)])
    env = ImageBoxEnv.panorama(Unwarper(cam, 256, 64), images, gt, valid, mask_scale=1, num_envs=1, crop_size=24)
    assert env.gt_area[0, 0].item() == pytest.approx(env.gt_area[1, 0].item(), rel=0.1)


def test_greedy_oracle_trigger_iou_refines_past_tau(cam):
    """From a box at IoU >= tau with a move that still gains, the default oracle triggers;
    with trigger_iou 0.9 it takes that move, and it triggers where no move gains."""
    start = (PERSON[0], PERSON[1], 0.0, PERSON[3] * 1.25, PERSON[4])
    env = start_env(cam, start)
    td = env.reset()
    first = float(td["iou"])
    gains = [iou(cam, moved(start, a), PERSON) for a in range(8)]
    assert first >= 0.6 and max(gains) > first  # a correct box that a move still improves
    assert GreedyIoUPolicy(env)(td.clone())["action"].argmax(-1).item() == 8
    climbing = GreedyIoUPolicy(env, trigger_iou=0.9)
    assert climbing(td.clone())["action"].argmax(-1).item() == max(range(8), key=lambda a: gains[a])
    # climbing ends in a trigger at a local maximum of the IoU, above where it started
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        roll = env.rollout(40, climbing, break_when_any_done=True)
    assert roll["action"][0, -1].argmax().item() == 8 and roll["next", "reward"][0, -1].item() == 10.0
    end = tuple(roll["next", "box"][0, -1].double().tolist())
    assert iou(cam, end, PERSON) > first + 0.05
    assert all(iou(cam, moved(end, a), PERSON) <= iou(cam, end, PERSON) + 1e-3 for a in range(8)) or iou(cam, end, PERSON) >= 0.9
    with pytest.raises(ValueError, match="trigger_iou"):
        GreedyIoUPolicy(env, trigger_iou=1.5)


def test_training_starts_prefer_starts_holding_a_person(cam):
    """positive_start_prob 1: every training episode begins at a jittered copy of a test start
    that holds part of the person (judged on the unjittered start), as ``start_holds`` says."""
    people = [(PERSON,), ((1.6, -2.2, 0.0, 0.6, 1.6),)]
    images, gt, valid = dataset(cam, people)
    env = OmniDetectionEnv(cam, images, gt, valid, num_envs=32, crop_size=24, train_start="test", positive_start_prob=1.0, seed=3)
    starts = env.test_starts().double()
    coverage = torch.tensor([[box_overlap(cam, starts[k], torch.tensor(p[0], dtype=F64))[0].item()
                              / box_overlap(cam, torch.tensor(p[0], dtype=F64), torch.tensor(p[0], dtype=F64))[0].item()
                              for k in range(starts.shape[0])] for p in people])
    holds = coverage >= env.positive_start_coverage
    assert torch.equal(env.start_holds(), holds) and holds.any(1).all() and not holds.all(1).any()
    for _ in range(3):
        td = env.reset()
        assert holds[td["image_index"], td["start_index"]].all()
        # the jitter keeps the start within half a sector of its test start's azimuth
        d = td["box"][:, 1].double() - starts[td["start_index"], 1]
        assert (torch.atan2(torch.sin(d), torch.cos(d)).abs() <= torch.pi / starts.shape[0] + 1e-5).all()


# ---------------------------------------------------------------------- several cameras in one env
def test_an_env_with_a_camera_per_image_matches_one_env_per_camera(cam):
    """Two calibrations (the catadioptric test camera and a ceiling fisheye 2.6 m up): every
    image's IoUs, crops, bounds and move validity are those of an env holding its camera alone."""
    from omnidrl.ocam import OCamCamera

    rho = torch.linspace(0, 80, 200, dtype=F64)
    theta = (math.pi / 2) * rho / 80  # equidistant, 180 degrees across the image circle
    f = torch.where(rho > 0, -rho / torch.tan(theta.clamp_min(1e-9)), torch.full_like(rho, -160 / math.pi))
    pol = torch.linalg.lstsq(torch.stack([(rho / 80) ** k for k in range(7)], -1), f[:, None] / 80).solution[:, 0] * 80 ** (1 - torch.arange(7.0, dtype=F64))
    fisheye = OCamCamera.from_ocamcalib(pol.tolist(), None, xc=79.5, yc=79.5, width=SIZE, height=SIZE, camera_from_world=look_down_pose(2.6))
    people = [[PERSON], [OTHER, PERSON], [OTHER]]
    images, gt, valid = dataset(cam, people)
    index = torch.tensor([0, 1, 1])
    options = dict(num_envs=3, crop_size=24, mode="eval", crop_mode="rectified", history_length=0, box_features=False)
    both = OmniDetectionEnv([cam, fisheye], images, gt, valid, camera_index=index, **options)
    both.set_eval_pairs(torch.tensor([[0, 1], [1, 1], [2, 1]]))  # slot i: image i from start 1
    td = both.reset()
    for k, single_cam in enumerate((cam, fisheye)):
        rows = (index == k).nonzero().flatten()
        alone = OmniDetectionEnv(single_cam, images[rows], gt[rows], valid[rows], **{**options, "num_envs": len(rows)})
        alone.set_eval_pairs(torch.stack((torch.arange(len(rows)), torch.ones(len(rows), dtype=torch.long)), -1))
        ref = alone.reset()
        slots = rows
        torch.testing.assert_close(td["iou"][slots], ref["iou"])
        torch.testing.assert_close(td["crop_bounds"][slots], ref["crop_bounds"])
        assert torch.equal(td["pixels"][slots], ref["pixels"])
        moved = both.apply_action(td["box"], torch.zeros(3, dtype=torch.long))
        torch.testing.assert_close(moved[slots], alone.apply_action(ref["box"], torch.zeros(len(rows), dtype=torch.long)))
    assert both.camera_of(2) is both.cameras[1]
    with pytest.raises(ValueError, match="holds 2 cameras"):
        both.camera
    with pytest.raises(ValueError, match="camera_index"):
        OmniDetectionEnv([cam, fisheye], images, gt, valid, camera_index=torch.tensor([0, 2, 1]), **options)


def test_linear_interpolation_matrix_is_torchs_bilinear_resize():
    from omnidrl.envs.omni import linear_interpolation_matrix

    x = torch.randn(2, 3, 7, 5, dtype=F64)
    w_rows, w_cols = linear_interpolation_matrix(7, 19), linear_interpolation_matrix(5, 12)
    ours = torch.einsum("ig,ncgh,jh->ncij", w_rows, x, w_cols)
    theirs = torch.nn.functional.interpolate(x, size=(19, 12), mode="bilinear", align_corners=True)
    torch.testing.assert_close(ours, theirs)
    assert torch.allclose(w_rows.sum(1), torch.ones(19, dtype=F64))


@pytest.mark.parametrize("context", [0.0, 0.1])
def test_rectified_crops_from_a_projected_lattice_match_the_exact_ones(context):
    """The crop from a 22 x 22 lattice of projections, interpolated, lies within a small fraction of a grey
    level of the crop projecting every pixel (a rendered 640-pixel scene: edges, textures and a person)."""
    from omnidrl.data.render import RenderConfig, SceneRenderer, synthetic_camera

    camera = synthetic_camera(640)
    scene = SceneRenderer(camera, RenderConfig()).render(7)
    person = torch.tensor([scene.people[0].box])
    boxes = torch.cat([person, torch.tensor([[1.0, 0.3, 0.0, 1.8, 2.0], [3.5, -2.0, 0.0, 0.5, 1.6]])]).float()
    crops = {}
    for g in (0, 22):
        env = OmniDetectionEnv(camera, scene.image[None], torch.zeros(1, 1, 5), torch.zeros(1, 1, dtype=torch.bool),
                               crop_size=84, crop_mode="rectified", crop_context=context, crop_grid=g, num_envs=3)
        frames = env.data_images.to(torch.float32)
        crops[g] = env.crop(boxes, frames, torch.zeros(3, dtype=torch.long), torch.zeros(3, dtype=torch.long))[0]
    diff = (crops[22] - crops[0]).abs()
    assert float(crops[0].std()) > 10  # the crops hold detail to get wrong
    assert float(diff.mean()) < 0.5 and float(diff.quantile(0.99)) < 6


def test_crop_grid_is_checked(cam):
    img = torch.zeros(1, 3, SIZE, SIZE, dtype=torch.uint8)
    for bad in (1, -2, 2.5):
        with pytest.raises(ValueError, match="crop_grid must be 0"):
            OmniDetectionEnv(cam, img, torch.zeros(1, 1, 5), torch.zeros(1, 1, dtype=torch.bool), crop_grid=bad)


def test_frames_without_people_skip_the_overlaps_and_observe_the_same(cam):
    """With no person in any image (detection), the env's targets are what the overlaps would give."""
    img = paint(cam, [PERSON], [RED])[None]
    env = OmniDetectionEnv(cam, img, torch.zeros(1, 1, 5), torch.zeros(1, 1, dtype=torch.bool), num_envs=4, mode="eval")
    env.reset()
    slots = torch.arange(4)
    shortcut = env._target(env.box, slots)
    full = env._target_from(*env.pairwise_overlap(env.box, slots), slots)
    for a, b in zip(shortcut, full):
        assert a.dtype == b.dtype and torch.equal(a, b)
