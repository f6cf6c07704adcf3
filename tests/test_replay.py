"""Prioritized sampling without TorchRL's compiled extension, against the formulas of Schaul et al.
(P(i) = p_i^α / Σ p^α, weights (p_i / p_min)^-β), and the exploration example's action mask."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule

from omnidrl.replay import MinTree, SumTree, TorchPrioritizedSampler

CHI2_5DOF_P001 = 20.515  # 99.9 % quantile, 5 degrees of freedom


def test_trees_answer_like_plain_sums_and_minima():
    g = torch.Generator().manual_seed(0)
    values = torch.rand(50, generator=g, dtype=torch.float64) + 0.1
    s, m = SumTree(64), MinTree(64)
    s[torch.arange(50)] = values
    m[torch.arange(50)] = values
    assert s.query(0, 50) == pytest.approx(float(values.sum()))
    assert s.query(10, 20) == pytest.approx(float(values[10:20].sum()))
    assert m.query(0, 50) == pytest.approx(float(values.min())) and m.query(50, 64) == float("inf")
    assert s[3] == pytest.approx(float(values[3])) and torch.equal(s[torch.tensor([1, 2])], values[1:3])
    # the lower bound of a mass is the first index whose prefix sum exceeds it
    prefix = values.cumsum(0)
    mass = torch.tensor([0.0, float(prefix[0]) * 0.5, float(prefix[7]) + 1e-9, float(prefix[-1]) - 1e-9], dtype=torch.float64)
    assert s.scan_lower_bound(mass).tolist() == [0, 0, 8, 49]
    with pytest.raises(ValueError, match="capacity"):
        SumTree(0)


def test_prioritized_sampler_frequencies_and_weights_follow_the_priorities():
    alpha, beta, eps = 0.7, 0.5, 1e-8
    priority = torch.tensor([0.5, 1.0, 2.0, 4.0, 0.1, 3.0])
    sampler = TorchPrioritizedSampler(6, alpha=alpha, beta=beta, eps=eps)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(6), sampler=sampler, batch_size=20_000)
    buffer.extend(TensorDict({"x": torch.arange(6)}, [6]))
    buffer.update_priority(torch.arange(6), priority)
    torch.manual_seed(0)
    import numpy as np

    np.random.seed(0)  # TorchRL's sampler draws its masses from NumPy's global generator
    batch = buffer.sample()
    counts = torch.bincount(batch["x"], minlength=6).double()
    p = (priority.double() + eps) ** alpha
    expected = p / p.sum() * counts.sum()
    assert float(((counts - expected) ** 2 / expected).sum()) < CHI2_5DOF_P001
    weights = batch["priority_weight"].double()
    torch.testing.assert_close(weights, (p[batch["x"]] / p.min()) ** -beta, rtol=1e-5, atol=1e-6)


def test_td_errors_become_priorities_after_an_update():
    """What the Trainer does after each update: TD errors written by the loss become priorities."""
    sampler = TorchPrioritizedSampler(8, alpha=1.0, beta=0.4, eps=0.0)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(8), sampler=sampler, priority_key="td_error", batch_size=8)
    buffer.extend(TensorDict({"x": torch.arange(8.0)}, [8]))
    batch = buffer.sample()
    batch["td_error"] = batch["x"] * 0 + batch["index"].double() + 1.0  # as DQNLoss writes it, one per sample
    buffer.update_tensordict_priority(batch)
    stored = sampler._sum_tree[torch.arange(8)]
    seen = batch["index"].unique()
    torch.testing.assert_close(stored[seen], seen.double() + 1.0)


def test_egreedy_with_the_action_mask_never_takes_a_forbidden_action():
    """TorchRL's EGreedyModule given ``action_mask`` (recipes/examples/egreedy.py): random and greedy
    actions alike stay within the allowed ones; without the mask, random actions break it."""
    from torchrl.data import OneHot

    n = 4000
    g = torch.Generator().manual_seed(0)
    mask = torch.ones(n, 9, dtype=torch.bool)
    mask[torch.arange(n), torch.randint(0, 8, (n,), generator=g)] = False  # one forbidden move per slot
    greedy = torch.nn.functional.one_hot(torch.full((n,), 8), 9)
    td = TensorDict({"action": greedy, "action_mask": mask}, [n])
    torch.manual_seed(0)
    with_mask = EGreedyModule(OneHot(9), eps_init=1.0, eps_end=1.0, annealing_num_steps=1, action_mask_key="action_mask")
    without = EGreedyModule(OneHot(9), eps_init=1.0, eps_end=1.0, annealing_num_steps=1)
    taken = with_mask(td.clone())["action"].bool()
    assert not (taken & ~mask).any()
    taken = without(td.clone())["action"].bool()
    assert (taken & ~mask).any(-1).float().mean() > 0.05  # about 1 in 9 draws is the forbidden move


# ---------------------------------------------------------------------- augmentation
def test_colour_transform_identities():
    """Against colour science identities: a hue turn keeps the luminance (Y of YIQ) and a full
    turn is the identity; saturation 0 leaves the luminance in every channel; brightness scales;
    contrast 0 leaves the mean luminance everywhere."""
    from omnidrl.augment import colour_transform

    g = torch.Generator().manual_seed(0)
    x = torch.rand(4, 3, 6, 5, generator=g, dtype=torch.float64) * 0.5 + 0.25  # no clipping in play
    one, zero = torch.ones(4, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    w = torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64)
    luma = lambda t: torch.einsum("j,njhw->nhw", w, t)  # noqa: E731
    torch.testing.assert_close(colour_transform(x, zero, one, one, one), x)
    torch.testing.assert_close(colour_transform(x, one, one, one, one), x)  # a full turn
    turned = colour_transform(x, torch.full((4,), 0.1, dtype=torch.float64), one, one, one)
    torch.testing.assert_close(luma(turned), luma(x))
    assert (turned - x).abs().max() > 0.01
    grey = colour_transform(x, zero, zero, one, one)
    for c in range(3):
        torch.testing.assert_close(grey[:, c], luma(x))
    torch.testing.assert_close(colour_transform(x, zero, one, 1.2 * one, one), 1.2 * x)
    flat = colour_transform(x, zero, one, one, zero)
    torch.testing.assert_close(flat, luma(x).mean((-1, -2))[:, None, None, None].expand_as(x))


def test_photometric_augment_keeps_shapes_and_changes_crops():
    from omnidrl.augment import PhotometricAugment

    torch.manual_seed(0)
    td = TensorDict({"pixels": torch.randint(0, 256, (64, 3, 20, 20), dtype=torch.uint8),
                     "next": {"pixels": torch.randint(0, 256, (64, 3, 20, 20), dtype=torch.uint8)},
                     "person_coverage": torch.rand(64, 1)}, [64])
    before = td.clone()
    out = PhotometricAugment(1.0)(td)
    assert out["pixels"].dtype == torch.uint8 and out["pixels"].shape == before["pixels"].shape
    changed = (out["pixels"] != before["pixels"]).flatten(1).any(1).float().mean()
    assert changed > 0.7  # colour jitter alone touches 80 % of the crops
    assert torch.equal(out["person_coverage"], before["person_coverage"])  # labels stand
    assert torch.equal(PhotometricAugment(0.0)(before.clone())["pixels"], before["pixels"])
    with pytest.raises(ValueError, match="strength"):
        PhotometricAugment(1.5)


@pytest.mark.parametrize("strength", [1.0, 0.4])
def test_photometric_augment_gives_kornias_numbers(strength):
    """The fast path (each kornia step's own parameter draw, its transform on the images it chose)
    against kornia's modules called as kornia calls them: the same numbers to the bit and the same
    draws from torch's generator, whatever the batch (one image, none chosen, more than 32)."""
    from omnidrl.augment import PhotometricAugment

    aug = PhotometricAugment(strength)
    assert aug._fast  # the installed kornia draws where the fast path reads (else the modules run as they are)
    for seed, n in enumerate([1, 2, 5, 32, 33, 64] * 3):
        x = torch.rand(n, 3, 24, 20, generator=torch.Generator().manual_seed(100 + seed))
        torch.manual_seed(seed)
        expected, after = aug.pipeline(x.clone()), torch.rand(4)
        torch.manual_seed(seed)
        got, after_fast = aug.augment(x.clone()), torch.rand(4)
        assert torch.equal(got, expected), (seed, n)
        assert torch.equal(after_fast, after)  # the generator advanced as far
    assert not torch.equal(got, x)


def test_colour_jitter_is_the_plain_formula():
    """The in-place blend and the batched product give the numbers of the plain expression
    c·M x + (1 − c)·mean luminance, bit for bit (training reproduces its runs)."""
    from omnidrl.augment import _YIQ, colour_transform

    g = torch.Generator().manual_seed(3)
    x = torch.rand(7, 3, 9, 11, generator=g)
    hue, sat, bright, con = (torch.rand(7, generator=g) for _ in range(4))
    got = colour_transform(x, hue - 0.5, sat + 0.5, bright + 0.5, con + 0.5)
    yiq = _YIQ.to(x)
    theta = 2 * math.pi * (hue - 0.5)
    rot = torch.zeros(7, 3, 3)
    rot[:, 0, 0] = 1
    rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = theta.cos(), -theta.sin(), theta.sin(), theta.cos()
    s = (sat + 0.5)[:, None, None]
    m = (bright + 0.5)[:, None, None] * (s * torch.eye(3) + (1 - s) * (torch.ones(3, 1) @ yiq[:1]))
    m = m @ torch.linalg.inv(yiq) @ rot @ yiq
    y = torch.einsum("nij,njhw->nihw", m, x)
    luma = torch.einsum("j,njhw->nhw", yiq[0], y).mean((-1, -2))
    c = (con + 0.5)[:, None, None, None]
    assert torch.equal(got, (c * y + (1 - c) * luma[:, None, None, None]).clamp(0, 1))


def test_lean_colour_step_is_colour_transform():
    """The lean colour step (contrast folded into one affine product) against :func:`colour_transform` on the
    factors drawn from the same uniforms: the same images to float rounding."""
    from omnidrl.augment import LeanPhotometricAugment, colour_transform

    aug = LeanPhotometricAugment(1.0)
    g = torch.Generator().manual_seed(4)
    x, u = torch.rand(40, 3, 13, 17, generator=g), torch.rand(40, 15, generator=g)
    on = u[:, 4] < 0.8
    factor = lambda k: torch.where(on, 1 + (2 * u[:, k] - 1) * 0.4, 1.0)  # noqa: E731
    hue = torch.where(on, (2 * u[:, 0] - 1) * 0.08, 0.0)
    expected = colour_transform(x.clone(), hue, factor(1), factor(2), factor(3))
    torch.testing.assert_close(aug._colour(x.clone(), u), expected, atol=2e-6, rtol=0)
    assert 0 < int((~on).sum()) < 40
    torch.testing.assert_close(aug._colour(x[~on], u[~on]), x[~on], atol=2e-6, rtol=0)  # unjittered images stay


def test_lean_blur_is_kornias_gaussian_blur():
    """The lean blur (two grouped 1-D convolutions) against kornia's ``gaussian_blur2d`` with the same σ per image."""
    from kornia.filters import gaussian_blur2d

    from omnidrl.augment import LeanPhotometricAugment

    g = torch.Generator().manual_seed(5)
    x, sigma = torch.rand(6, 3, 16, 21, generator=g), 0.1 + 1.5 * torch.rand(6, generator=g)
    expected = gaussian_blur2d(x, (5, 5), sigma[:, None].expand(-1, 2), border_type="reflect")
    torch.testing.assert_close(LeanPhotometricAugment._blur(x, sigma), expected, atol=1e-6, rtol=0)


def test_lean_augment_draws_as_kornia_does():
    """On many flat crops, each step's rate and the erased rectangles' sizes match kornia's modules of the same
    settings (greyscale 0.1, noise 0.3 with σ 0.04, erasing 0.3 of 2-15 % of the area): the distributions
    stand though the draws differ. Flat crops show each step: greyed ones have R = G = B (unless noise follows),
    noisy ones spread, erased pixels are exactly 0 (nothing else reaches 0 from grey 0.5)."""
    import kornia.augmentation as K

    from omnidrl.augment import LeanPhotometricAugment

    torch.manual_seed(0)
    n = 6000
    x = torch.tensor([0.45, 0.5, 0.55]).reshape(1, 3, 1, 1).expand(n, 3, 24, 24).contiguous()
    out = LeanPhotometricAugment(1.0).augment(x.clone())
    kept = out != 0
    grey = ((out[:, 0] - out[:, 1]).abs().amax((-1, -2)) < 1e-6) & ((out[:, 1] - out[:, 2]).abs().amax((-1, -2)) < 1e-6)
    area = (~kept).all(1).flatten(1).float().mean(1)
    spread = out[area == 0].flatten(2).std(2).mean(1)  # each channel's spread over the crop, of crops not erased
    # kornia's modules on the same flat crops, each alone
    torch.manual_seed(1)
    k_erased = K.RandomErasing(scale=(0.02, 0.15), ratio=(0.3, 3.3), p=0.3)(x.clone())
    k_area = (k_erased == 0).all(1).flatten(1).float().mean(1)
    k_noisy = K.RandomGaussianNoise(mean=0.0, std=0.04, p=0.3)(x[:2000].clone())
    k_spread = (k_noisy - x[:2000]).flatten(1).std(1)
    assert abs(grey.float().mean() - 0.1 * 0.7) < 0.012  # greyed and then not noisy
    assert abs((spread > 0.02).float().mean() - (k_spread > 0.02).float().mean()) < 0.04  # noise's rate
    assert abs(spread[spread > 0.02].median() - k_spread[k_spread > 0.02].median()) < 0.004  # and its σ
    assert abs((area > 0).float().mean() - (k_area > 0).float().mean()) < 0.03  # erasing's rate
    assert abs(area[area > 0].mean() - k_area[k_area > 0].mean()) < 0.006  # and its areas
    assert area.max() <= 0.2 and area[area > 0].min() >= 0.005


def test_lean_augment_keeps_the_interface():
    """Like :class:`PhotometricAugment`: uint8 crops of the same shape, labels untouched, strength 0 the identity,
    config ``photometric-lean`` builds it; and fewer random numbers drawn than kornia's (the point of it)."""
    from omnidrl.augment import LeanPhotometricAugment, PhotometricAugment, make_augmentation
    from omnidrl.config import AugmentConfig

    torch.manual_seed(0)
    crops = torch.randint(0, 256, (64, 3, 20, 20), dtype=torch.uint8)
    td = TensorDict({"pixels": crops, "next": {"pixels": crops.clone()}, "person_coverage": torch.rand(64, 1)}, [64])
    before = td.clone()
    out = LeanPhotometricAugment(1.0)(td)
    assert out["pixels"].dtype == torch.uint8 and out["pixels"].shape == before["pixels"].shape
    assert (out["pixels"] != before["pixels"]).flatten(1).any(1).float().mean() > 0.7
    differ = (out["pixels"] != out["next", "pixels"]).flatten(1).any(1).float().mean()
    assert differ > 0.7  # the same crops in both keys, each drawn for on its own
    assert torch.equal(out["person_coverage"], before["person_coverage"])
    assert torch.equal(LeanPhotometricAugment(0.0)(before.clone())["pixels"], before["pixels"])
    assert type(make_augmentation(AugmentConfig(augment="photometric-lean"))) is LeanPhotometricAugment
    with pytest.raises(ValueError, match="augment must be one of"):
        make_augmentation(AugmentConfig(augment="photometric-fast"))
    x = torch.rand(32, 3, 20, 20)
    state = torch.get_rng_state()
    LeanPhotometricAugment(1.0).augment(x.clone())
    lean_draws = torch.rand(1)
    torch.set_rng_state(state)
    PhotometricAugment(1.0).augment(x.clone())
    assert not torch.equal(torch.rand(1), lean_draws)  # a different stream: runs with it are new runs
    # crops of another shape (one image, or greyscale) are refused by both, naming the key
    for bad in (torch.zeros(3, 20, 20, dtype=torch.uint8), torch.zeros(4, 1, 20, 20, dtype=torch.uint8)):
        for cls in (LeanPhotometricAugment, PhotometricAugment):
            with pytest.raises(ValueError, match=r"augmentation: 'pixels' must hold crops of shape \(n, 3, H, W\), got "):
                cls(1.0)(TensorDict({"pixels": bad}, []))


def _episodes(rewards, done, trailing=True):
    """A collected batch (E, T) whose ``next`` observation of step t is t + 1 (and the env's index times 100)."""
    rewards, done = torch.as_tensor(rewards, dtype=torch.float32), torch.as_tensor(done, dtype=torch.bool)
    e, t = rewards.shape
    obs = torch.arange(t)[None].expand(e, t) + 100 * torch.arange(e)[:, None]
    shape = (e, t, 1) if trailing else (e, t)
    nxt = TensorDict({"pixels": (obs + 1).float().reshape(e, t, 1), "reward": rewards.reshape(shape), "done": done.reshape(shape),
                      "terminated": done.reshape(shape).clone(), "truncated": torch.zeros(shape, dtype=torch.bool)}, [e, t])
    return TensorDict({"pixels": obs.float().reshape(e, t, 1), "action": torch.zeros(e, t, 9), "next": nxt}, [e, t])


def test_n_step_returns_by_hand():
    """Sums of discounted rewards up to n steps that stop at an episode's end and at the batch's, the next entries
    (flags included) of the step they stop at, steps_to_next_obs; n = 1 changes nothing; the input is kept."""
    from omnidrl.replay import n_step_returns

    data = _episodes([[1, 2, 3, 4, 5, 6], [10, 20, 30, 40, 50, 60]], [[0, 0, 1, 0, 0, 0], [1, 0, 0, 0, 1, 0]])
    before = data.clone()
    out = n_step_returns(data, 3, 0.5)
    assert out["next", "reward"][0].flatten().tolist() == [1 + 1 + 0.75, 2 + 1.5, 3, 4 + 2.5 + 1.5, 5 + 3, 6]
    assert out["next", "reward"][1].flatten().tolist() == [10, 20 + 15 + 10, 30 + 20 + 12.5, 40 + 25, 50, 60]
    assert out["steps_to_next_obs"].squeeze(-1).tolist() == [[3, 2, 1, 3, 2, 1], [1, 3, 3, 2, 1, 1]]
    assert out["next", "pixels"].squeeze(-1).tolist() == [[3, 3, 3, 6, 6, 6], [101, 104, 105, 105, 105, 106]]
    assert out["next", "terminated"].squeeze(-1).tolist() == [[True] * 3 + [False] * 3, [True, False, True, True, True, False]]
    assert torch.equal(out["pixels"], data["pixels"]) and torch.equal(out["action"], data["action"])
    assert all(torch.equal(data[k], before[k]) for k in before.keys(True, True))
    one = n_step_returns(data, 1, 0.5)
    assert all(torch.equal(one[k], data[k]) for k in data.keys(True, True)) and (one["steps_to_next_obs"] == 1).all()
    flat = n_step_returns(_episodes([[1, 2, 3]], [[0, 0, 0]], trailing=False)[0], 2, 0.9)  # one env's (T,) batch
    assert flat["next", "reward"].tolist() == pytest.approx([1 + 1.8, 2 + 2.7, 3])
    for n, gamma in ((0, 0.9), (2.5, 0.9), (2, 0.0), (2, 1.5)):
        with pytest.raises(ValueError, match="n must be|gamma must be"):
            n_step_returns(data, n, gamma)
