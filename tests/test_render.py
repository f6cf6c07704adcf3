"""Tests of the synthetic omnidirectional scene renderer (omnidrl.data.render).

Reference values come from hand-derived formulas of the unified model, from
omnidrl.geometry.box_mask (ray casting of the boxes, independent of the renderer), from
ray marching of implicit surfaces, and from rendering a person alone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct

import numpy as np
import pytest
import torch

from omnidrl.data import (
    ROOM_STYLES,
    Material,
    Part,
    PersonSpec,
    RenderConfig,
    SceneRenderer,
    fov_mask,
    person_parts,
    synthetic_camera,
)
from omnidrl.geometry import box_mask

SIZE = 200


@pytest.fixture(scope="module")
def camera():
    return synthetic_camera(SIZE)


@pytest.fixture(scope="module")
def renderer(camera):
    return SceneRenderer(camera, RenderConfig(image_size=SIZE, num_people=(2, 4)))


@pytest.fixture(scope="module")
def clean(camera):
    """A noiseless renderer in lab rooms (10–12 m wide)."""
    return SceneRenderer(camera, RenderConfig(image_size=SIZE, room_style="lab", noise=0.0, blur=0.0))


def at(rho: float, beta: float, **kw) -> PersonSpec:
    return PersonSpec(foot=(rho * math.cos(beta), rho * math.sin(beta)), height=kw.pop("height", 1.8), **kw)


def scene_with(renderer, people=(), parts=(), seed=3):
    return dataclasses.replace(renderer.sample_scene(seed), people=tuple(people), parts=tuple(parts))


# ---------------------------------------------------------------------------- camera and field of view
def test_synthetic_camera_fits_outer_circle():
    cam = synthetic_camera(640, xi=0.9, height=1.3)
    # unified model radius of a ray at polar angle θ from the axis: f sin θ / (cos θ + ξ);
    # +30° elevation is θ = 120°: f · 0.866 / 0.4
    r_out = math.sin(math.radians(120)) / (math.cos(math.radians(120)) + 0.9)
    assert cam.K[0, 0].item() == pytest.approx(0.985 * 319.5 / r_out, rel=1e-6)
    assert cam.K[0, 2].item() == cam.K[1, 2].item() == 319.5
    assert cam.center.tolist() == pytest.approx([0.0, 0.0, 1.3])
    # the floor point below the camera images at the principal point
    assert cam.project_world(torch.zeros(3, dtype=torch.float64)).tolist() == pytest.approx([319.5, 319.5])


def test_fov_mask_is_the_annulus_between_body_and_mirror_limits(camera):
    config = RenderConfig(image_size=SIZE)
    mask = fov_mask(camera, config)
    assert mask.shape == (SIZE, SIZE) and mask.dtype == torch.bool
    f, c, xi = camera.K[0, 0].item(), camera.K[0, 2].item(), 0.9
    r_in = f * math.sin(math.radians(15)) / (math.cos(math.radians(15)) + xi)
    r_out = f * math.sin(math.radians(120)) / (math.cos(math.radians(120)) + xi)
    v, u = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    radius = torch.hypot(u - c, v - c)
    assert radius[mask].min().item() == pytest.approx(r_in, abs=1.0)
    assert radius[mask].max().item() == pytest.approx(r_out, abs=1.0)
    assert mask.sum().item() == pytest.approx(math.pi * (r_out**2 - r_in**2), rel=0.02)


def test_distorted_camera_field_of_view_fits_the_image():
    cam = synthetic_camera(SIZE, xi=0.8, distortion=(-0.02, 0.002, 0.001, -0.001))
    config = RenderConfig(image_size=SIZE)
    mask = fov_mask(cam, config)
    assert mask.any()
    # the mirror's outer rim (30° above the horizon) projects inside the image
    phi = torch.linspace(0, 2 * math.pi, 360, dtype=torch.float64)
    rim = torch.stack((2 * torch.cos(phi), 2 * torch.sin(phi), torch.full_like(phi, 1.3 + 2 * math.tan(math.radians(30)))), -1)
    pix = cam.project_world(rim)
    assert pix.min().item() >= 0 and pix.max().item() <= SIZE - 1
    # imaged pixels stay within the rim (no pixel beyond it folds back into the field of view)
    centre = cam.K[:2, 2]
    rim_radius = torch.linalg.vector_norm(pix - centre, dim=-1).max().item()
    v, u = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    radius = torch.hypot(u - centre[0], v - centre[1])
    assert radius[mask].max().item() <= rim_radius + 1.0


# ---------------------------------------------------------------------------- geometry of the rendering
def test_floor_depth_matches_analytic_intersection(camera):
    r = SceneRenderer(camera, RenderConfig(image_size=SIZE, body_angle_deg=0.0, room_style="lab", noise=0.0, blur=0.0))
    out = r.render_scene(scene_with(r), return_ids=True)
    rays, _ = camera.pixel_rays()
    down = -rays[..., 2]
    near_axis = down > math.cos(math.radians(40))  # inside 40° of straight down: the floor of a >= 10 m room
    expected = 1.3 / down[near_axis]  # camera height over the cosine to the vertical
    assert torch.allclose(out.depth[near_axis].double(), expected, rtol=1e-5)
    # the four pixels around the principal point (99.5, 99.5) see floor points centred on
    # the point below the camera, (0, 0, 0)
    c = int(camera.K[0, 2].item())
    hits = camera.center + out.depth[c : c + 2, c : c + 2, None].double() * rays[c : c + 2, c : c + 2]
    assert hits.reshape(4, 3).mean(0).abs().max().item() < 1e-6
    assert hits[..., 2].abs().max().item() < 1e-6
    assert out.depth[c, c].item() == pytest.approx(1.3, abs=1e-3)


def _first_inside(signed, origin, rays, t_max=3.5, step=5e-3):
    """Ray marching then bisection: the first t (float64) where ``signed(points) <= 0``, inf if none."""
    t = torch.arange(step, t_max, step, dtype=torch.float64)
    inside = signed(origin + t[:, None, None] * rays[None]) <= 0  # (steps, N)
    found = inside.any(0)
    hi = t[inside.float().argmax(0)]
    lo = hi - step
    for _ in range(14):
        mid = (lo + hi) / 2
        into = signed(origin + mid[:, None] * rays) <= 0
        hi, lo = torch.where(into, mid, hi), torch.where(into, lo, mid)
    return torch.where(found, hi, torch.tensor(math.inf, dtype=torch.float64))


def _rot(yaw, x, y):
    return math.cos(yaw) * x + math.sin(yaw) * y, -math.sin(yaw) * x + math.cos(yaw) * y


@pytest.mark.parametrize(
    "part, signed",
    [
        (
            Part("box", (1.6, 0.5, 0.6, 0.3, 0.2, 0.45, 0.4), Material((0.5, 0.5, 0.5))),
            lambda p: torch.stack([*(a.abs() - h for a, h in zip(_rot(0.4, p[..., 0] - 1.6, p[..., 1] - 0.5), (0.3, 0.2))),
                                   (p[..., 2] - 0.6).abs() - 0.45]).amax(0),
        ),
        (
            Part("ellipsoid", (1.5, -0.6, 1.4, 0.25, 0.12, 0.35, -0.7), Material((0.5, 0.5, 0.5))),
            lambda p: sum(((a / r) ** 2 for a, r in zip((*_rot(-0.7, p[..., 0] - 1.5, p[..., 1] + 0.6), p[..., 2] - 1.4), (0.25, 0.12, 0.35)))) - 1,
        ),
        (
            Part("capsule", (1.2, 0.9, 0.2, 1.7, 0.5, 1.5, 0.08), Material((0.5, 0.5, 0.5))),
            lambda p: _segment_distance(p, torch.tensor([1.2, 0.9, 0.2]), torch.tensor([1.7, 0.5, 1.5])) - 0.08,
        ),
        (
            Part("cylinder", (-1.4, 0.8, 0.3, 0.1, 0.9), Material((0.5, 0.5, 0.5))),
            lambda p: torch.stack((torch.hypot(p[..., 0] + 1.4, p[..., 1] - 0.8) - 0.3, 0.1 - p[..., 2], p[..., 2] - 0.9)).amax(0),
        ),
        (
            Part("tilted_ellipsoid", (1.4, 0.7, 0.9, 0.3, 0.12, 0.45, 0.5, 0.9), Material((0.5, 0.5, 0.5))),
            lambda p: _tilted_inside(p, (1.4, 0.7, 0.9), (0.3, 0.12, 0.45), 0.5, 0.9),
        ),
    ],
    ids=["box", "ellipsoid", "capsule", "cylinder", "tilted_ellipsoid"],
)
def test_primitive_depth_matches_ray_marching(camera, clean, part, signed):
    out = clean.render_scene(scene_with(clean, parts=[part]), return_ids=True)
    empty = clean.render_scene(scene_with(clean), return_ids=True)
    rays, _ = camera.pixel_rays()
    fov = fov_mask(camera, clean.config)
    # the pixels of the part (nearer than the room) and a ring of pixels around them
    on_part = (out.depth < empty.depth - 1e-4) & fov
    assert on_part.sum() > 50
    grown = torch.nn.functional.max_pool2d(on_part[None, None].float(), 5, 1, 2)[0, 0].bool() & fov
    sel = grown.nonzero()
    march = _first_inside(signed, camera.center, rays[sel[:, 0], sel[:, 1]])
    depth = out.depth[sel[:, 0], sel[:, 1]].double()
    hit = torch.isfinite(march)
    rendered = on_part[sel[:, 0], sel[:, 1]]
    # hit or miss agree (up to grazing rays the march steps over), and the distances agree
    assert (hit == rendered).float().mean() > 0.97
    both = hit & rendered
    assert (depth[both] - march[both]).abs().max() < 1e-3


def _tilted_inside(p, centre, radii, yaw, pitch):
    """Implicit function of an ellipsoid turned by yaw about Z, then pitched about its own y axis."""
    x, y, z = (p[..., i] - centre[i] for i in range(3))
    x, y = _rot(yaw, x, y)  # into the yawed frame
    # undo the pitch: the part's z axis points along (sin pitch, 0, cos pitch) of the yawed frame
    lx = math.cos(pitch) * x - math.sin(pitch) * z
    lz = math.sin(pitch) * x + math.cos(pitch) * z
    return sum((a / r) ** 2 for a, r in zip((lx, y, lz), radii)) - 1


def _segment_distance(p, a, b):
    ab = (b - a).double()
    s = (((p - a.double()) * ab).sum(-1) / (ab * ab).sum()).clamp(0, 1)
    return torch.linalg.vector_norm(p - (a.double() + s[..., None] * ab), dim=-1)


# ---------------------------------------------------------------------------- ground truth
@pytest.mark.parametrize("distorted", [False, True], ids=["ideal", "distorted"])
def test_person_pixels_lie_inside_their_box(distorted):
    if distorted:
        cam = synthetic_camera(SIZE, xi=0.8, distortion=(-0.02, 0.002, 0.001, -0.001))
    else:
        cam = synthetic_camera(SIZE)
    r = SceneRenderer(cam, RenderConfig(image_size=SIZE, num_people=(3, 5)))
    seen = 0
    for seed in range(4):
        out = r.render(seed, return_ids=True)
        for k, person in enumerate(out.people):
            pixels = out.person_ids == k
            region = box_mask(cam, torch.tensor(person.box, dtype=torch.float64))
            assert not (pixels & ~region).any(), (seed, k, person.box)
            seen += int(pixels.sum())
            assert person.box[2] == 0.0
    assert seen > 500


def test_box_is_tight(camera, clean):
    out = clean.render_scene(scene_with(clean, people=[at(2.0, 0.7, pose="walking", phase=1.0)]), return_ids=True)
    pixels = out.person_ids == 0
    box = torch.tensor(out.people[0].box, dtype=torch.float64)
    assert not (pixels & ~box_mask(camera, box)).any()
    for field, factor in ((3, 0.85), (4, 0.9)):  # narrower or lower boxes lose person pixels
        shrunk = box.clone()
        shrunk[field] *= factor
        assert (pixels & ~box_mask(camera, shrunk)).any(), field
    # the box plane is the body's front, a little nearer than the foot, at the person's azimuth
    rho, beta = box[0].item(), box[1].item()
    assert 1.5 < rho < 2.0
    assert beta == pytest.approx(0.7, abs=0.1)
    assert out.people[0].foot == pytest.approx((2.0 * math.cos(0.7), 2.0 * math.sin(0.7), 0.0))


def test_visible_fraction_with_occluding_people(clean):
    front, back = at(1.6, 0.4), at(3.2, 0.52, heading=1.0)
    out = clean.render_scene(scene_with(clean, people=[front, back]), return_ids=True)
    alone = clean.render_scene(scene_with(clean, people=[back]), return_ids=True)
    assert out.people[0].visible == 1.0
    full = int((alone.person_ids == 0).sum())
    assert alone.people[0].visible == 1.0 and full > 0
    assert 0.0 < out.people[1].visible < 1.0
    assert out.people[1].visible == pytest.approx(int((out.person_ids == 1).sum()) / full, abs=1e-12)


def test_visible_fraction_with_occluding_furniture(clean):
    person = at(3.5, -2.0)
    cabinet = Part("box", (2.2 * math.cos(-2.0), 2.2 * math.sin(-2.0), 0.6, 0.15, 0.5, 0.6, -2.0), Material((0.5, 0.5, 0.55)))
    out = clean.render_scene(scene_with(clean, people=[person], parts=[cabinet]), return_ids=True)
    alone = clean.render_scene(scene_with(clean, people=[person]), return_ids=True)
    full = int((alone.person_ids == 0).sum())
    assert 0.0 < out.people[0].visible < 0.9
    assert out.people[0].visible == pytest.approx(int((out.person_ids == 0).sum()) / full, abs=1e-12)


def test_sampled_people_respect_the_ranges(renderer):
    heights, poses = [], set()
    for seed in range(30):
        scene = renderer.sample_scene(seed)
        assert 2 <= len(scene.people) <= 4
        feet = np.array([p.foot for p in scene.people])
        rho = np.hypot(feet[:, 0], feet[:, 1])
        assert ((rho >= 1.0) & (rho <= 4.5)).all()
        gaps = np.linalg.norm(feet[:, None] - feet[None], axis=-1) + 10 * np.eye(len(feet))
        assert gaps.min() > 0.7
        for p in scene.people:
            assert scene.room.contains(*p.foot, margin=0.4)
            heights.append(p.height)
            poses.add(p.pose)
            tops = max(_top(q) for q in person_parts(p))
            if p.pose == "standing":  # the head top is the standing height
                assert tops == pytest.approx(p.height, abs=2e-3)
            else:
                assert p.height - 0.15 < tops <= p.height + 1e-6
            assert min(_bottom(q) for q in person_parts(p)) == pytest.approx(0.003, abs=1e-9)
    assert min(heights) >= 1.5 and max(heights) <= 1.95
    assert max(heights) - min(heights) > 0.3
    assert poses == {"standing", "walking"}


def _top(part: Part) -> float:
    p = part.params
    return {"box": lambda: p[2] + p[5], "ellipsoid": lambda: p[2] + p[5], "capsule": lambda: max(p[2], p[5]) + p[6],
            "cylinder": lambda: p[4]}[part.kind]()


def _bottom(part: Part) -> float:
    p = part.params
    return {"box": lambda: p[2] - p[5], "ellipsoid": lambda: p[2] - p[5], "capsule": lambda: min(p[2], p[5]) - p[6],
            "cylinder": lambda: p[3]}[part.kind]()


def test_truth_of_rendered_people(renderer):
    out = renderer.render(7)
    assert 2 <= len(out.people) <= 4
    for p in out.people:
        assert 1.5 <= p.height <= 1.95 and p.pose in ("standing", "walking")
        assert 0.0 <= p.visible <= 1.0
        rho = math.hypot(p.foot[0], p.foot[1])
        assert 0.0 < p.box[0] < rho and 0.2 < p.box[3] < 1.2 and 1.0 < p.box[4] < 2.0


# ---------------------------------------------------------------------------- image
def test_deterministic_per_seed(camera, renderer):
    a, b = renderer.render(11), renderer.render(11)
    assert torch.equal(a.image, b.image)
    assert a.people == b.people and a.room_style == b.room_style and a.seed == 11
    again = SceneRenderer(camera, renderer.config).render(11)  # no hidden state
    assert torch.equal(a.image, again.image)
    other = renderer.render(12)
    assert not torch.equal(a.image, other.image)


def regions(camera, config):
    """(imaged, camera body, outer) pixel masks; the camera looks straight down."""
    imaged = fov_mask(camera, config)
    rays, valid = camera.pixel_rays()
    body = valid & (-rays[..., 2] >= math.cos(math.radians(config.body_angle_deg)))
    return imaged, body, ~(imaged | body)


def test_black_outside_the_field_of_view(camera, renderer):
    imaged, body, outer = regions(camera, renderer.config)
    assert outer.sum() > 0.2 * SIZE * SIZE
    out = renderer.render(5)
    img = out.image
    assert img.shape == (3, SIZE, SIZE) and img.dtype == torch.uint8
    assert (img[:, outer] == 0).all()
    assert img[:, imaged].float().mean() > 40
    grey = img[:, body].float()
    assert (grey.max(0).values - grey.min(0).values).mean() < 8  # the camera body is grey
    assert 15 < grey.mean() < 120


def test_sensor_options_change_the_image(camera):
    base = RenderConfig(image_size=SIZE, noise=0.0, blur=0.0)
    plain = SceneRenderer(camera, base).render(2).image.float()
    for options in ({"noise": 0.05}, {"blur": 1.5}, {"jpeg_quality": 30}):
        img = SceneRenderer(camera, dataclasses.replace(base, **options)).render(2).image
        diff = (img.float() - plain).abs().mean().item()
        assert 0.3 < diff < 25, (options, diff)
    bright = SceneRenderer(camera, dataclasses.replace(base, exposure=(2.0, 2.0))).render(2).image.float()
    dark = SceneRenderer(camera, dataclasses.replace(base, exposure=(0.5, 0.5))).render(2).image.float()
    assert bright.mean() > plain.mean() > dark.mean()
    noisy = SceneRenderer(camera, dataclasses.replace(base, noise=0.05, blur=1.0, jpeg_quality=30)).render(2).image
    assert (noisy[:, regions(camera, base)[2]] == 0).all()


def test_room_styles(renderer, camera):
    styles = {renderer.sample_scene(s).room_style for s in range(12)}
    assert len(styles) >= 2 and styles <= set(ROOM_STYLES)
    for style in ROOM_STYLES:
        r = SceneRenderer(camera, RenderConfig(image_size=SIZE, room_style=style))
        scene = r.sample_scene(4)
        assert scene.room_style == style
        width = min(scene.room.x_max - scene.room.x_min, scene.room.y_max - scene.room.y_min)
        assert (width < 5.1) == (style == "corridor")
        assert len(scene.parts) > 10  # furniture, fixtures, light panels
        assert r.render_scene(scene).room_style == style


def test_render_many_matches_render(renderer):
    many = renderer.render_many([3, 1], progress=False)
    assert [m.seed for m in many] == [3, 1]
    assert torch.equal(many[1].image, renderer.render(1).image)


# Computed with the renderer as it was before the variety options existed (the code of the
# published synth-921 and synth-multi datasets), by the digest below: the default
# configuration must keep rendering these scenes bit for bit. Keys: image size, people
# per image, image seed (the first from the built-ins' seed sequences).
REFERENCE = {  # image and truth digests (the machine they were made on), and each channel's mean and spread
    (640, (1, 1), 2760644790): ("1dc65285efd542d16904", "28f182fc99619a4dec3e", (121.415, 121.438, 119.71), (79.399, 81.987, 83.693)),  # synth-921 image 0
    (640, (1, 1), 3096303875): ("1b30acf576a5f77447e8", "e9c9b00ac756221f4e33", (115.548, 105.942, 94.57), (71.88, 68.178, 62.909)),  # synth-921 image 1
    (640, (0, 4), 2592953886): ("6e12b0d35ec3f5d3b1cc", "e0a87b63ef871e6bf181", (110.106, 109.685, 104.702), (74.396, 74.4, 73.122)),  # synth-multi 3, 3 people
    (640, (0, 4), 3671621739): ("ec941b44b4dd500bfc2d", "dfa20be1324abb6c3eb3", (117.449, 114.791, 105.656), (73.555, 72.548, 68.318)),  # synth-multi 15, 4 people
    (160, (0, 4), 1): ("13461bc819ab38f9fc74", "09dc51f0b70847fcb5b8", (100.657, 94.013, 87.591), (69.099, 68.739, 67.339)),  # 4 people, office
    (160, (0, 4), 5): ("63043681a705f06766d5", "793fb94767b3237b98cf", (133.114, 128.602, 115.767), (84.73, 82.237, 74.253)),  # 4 people, corridor
}


def digest(out) -> tuple[str, str]:
    """sha256 prefixes of the image bytes and of the ground truth (room style, boxes, feet, visibility, poses)."""
    truth = hashlib.sha256(out.room_style.encode())
    for p in out.people:
        truth.update(struct.pack("<12d", *p.box, *p.foot, p.visible, p.height, p.heading, 0.0))
        truth.update(p.pose.encode())
    return hashlib.sha256(out.image.cpu().numpy().tobytes()).hexdigest()[:20], truth.hexdigest()[:20]


def test_default_config_renders_the_published_scenes_bit_for_bit(one_thread):
    """The scenes (rooms, people, boxes, feet, visibility, poses) are bit for bit the published ones; so are the
    images on the CPU that made the digests. Another CPU's float kernels (vectorised exp, sqrt, ...) can round a
    few pixels the other way, so there each channel's mean and spread must match to 0.05 grey levels: a moved
    person or another texture changes them by whole levels."""
    renderers = {}
    for (size, people, seed), (image_digest, truth_digest, means, stds) in REFERENCE.items():
        if (size, people) not in renderers:
            renderers[size, people] = SceneRenderer(synthetic_camera(size), RenderConfig(image_size=size, num_people=people))
        out = renderers[size, people].render(seed)
        got_image, got_truth = digest(out)
        assert got_truth == truth_digest, (size, people, seed)
        if got_image != image_digest:
            image = out.image.double()
            assert image.mean((1, 2)).tolist() == pytest.approx(means, abs=0.05), (size, people, seed)
            assert image.std((1, 2)).tolist() == pytest.approx(stds, abs=0.05), (size, people, seed)


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_people": (3, 1)}, "num_people"),
        ({"num_people": (1.5, 2)}, "num_people"),
        ({"person_rho": (0.1, 2.0)}, "person_rho"),
        ({"person_height": (1.5,)}, "person_height"),
        ({"room_style": "kitchen"}, "room_style"),
        ({"noise": -0.1}, "noise"),
        ({"blur": float("nan")}, "blur"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"jpeg_quality": 101}, "jpeg_quality"),
        ({"exposure": (0.0, 1.0)}, "exposure"),
        ({"image_size": 8}, "image_size"),
        ({"walking_fraction": 2.0}, "walking_fraction"),
        ({"body_angle_deg": 100.0}, "body_angle_deg"),
    ],
)
def test_bad_config_raises(kwargs, field):
    with pytest.raises(ValueError, match=field):
        RenderConfig(**kwargs)


def test_bad_arguments_raise(camera, renderer):
    with pytest.raises(ValueError, match="image_size"):
        SceneRenderer(camera, RenderConfig(image_size=SIZE + 1))
    with pytest.raises(TypeError, match="camera"):
        SceneRenderer("camera", RenderConfig(image_size=SIZE))
    with pytest.raises(TypeError, match="camera"):
        fov_mask(None, RenderConfig(image_size=SIZE))
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="seed"):
            renderer.render(seed)
    with pytest.raises(ValueError, match="xi"):
        synthetic_camera(SIZE, xi=0.3)  # cannot image 30° above the horizon
    with pytest.raises(ValueError, match="pose"):
        PersonSpec(foot=(2.0, 0.0), height=1.7, pose="running")
    with pytest.raises(ValueError, match="params"):
        Part("box", (0.0, 0.0, 1.0), Material((0.5, 0.5, 0.5)))
    with pytest.raises(ValueError, match="pattern"):
        Material((0.5, 0.5, 0.5), pattern="dots")
