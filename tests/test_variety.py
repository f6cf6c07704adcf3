"""The renderer's variety options (domain randomisation), the new poses and cameras on the ceiling.

References: the unchanged default renderer (an option must change its image), box_mask
ray casting of the boxes (independent of the renderer), the floor depth of a camera looking
straight down, hand-built bodies, and the lens law of a fisheye's image circle.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from omnidrl.data.render import (
    ALL_ROOM_STYLES,
    CARRIED,
    Material,
    Part,
    PersonSpec,
    RenderConfig,
    SceneRenderer,
    _body,
    ceiling_fields,
    fov_mask,
    person_box,
    person_parts,
    synthetic_camera,
)
from omnidrl.geometry import box_mask
from omnidrl.lenses import image_circle_camera

pytestmark = pytest.mark.usefixtures("one_thread")

SIZE = 112
CEILING = 2.6
FOV = 190.0


@pytest.fixture(scope="module")
def camera():
    return synthetic_camera(SIZE)


@pytest.fixture(scope="module")
def fisheye():
    return image_circle_camera(((SIZE - 1) / 2, (SIZE - 1) / 2), SIZE / 2 - 1, FOV, "equidistant", SIZE, CEILING)


def ceiling_config(**fields) -> RenderConfig:
    return RenderConfig(image_size=SIZE, person_rho=(0.5, 5.0), **ceiling_fields(CEILING, FOV), **fields)


# ---------------------------------------------------------------------------- every option changes the image, per seed
OPTIONS = [
    {"sitting_fraction": 1.0},
    {"bending_fraction": 1.0},
    {"gesture_fraction": 1.0},
    {"group_fraction": 1.0},
    {"body_variety": 1.0},
    {"clothing_variety": True},
    {"carry_fraction": 1.0},
    {"occluder_fraction": 1.0},
    {"room_styles": ("meeting", "canteen")},
    {"room_height": (2.3, 2.4)},
    {"texture_fraction": 1.0},
    {"clutter": (6, 6)},
    {"distractors": (3, 3)},
    {"light_variety": True},
    {"noise": (0.03, 0.06)},
    {"blur": (1.0, 2.0)},
    {"jpeg_quality": (10, 30)},
    {"white_balance": 0.3},
    {"vignetting": 0.9},
    {"gamma": (1.4, 1.6)},
    {"contrast": (1.4, 1.6)},
]


@pytest.fixture(scope="module")
def plain(camera):
    base = RenderConfig(image_size=SIZE, num_people=(3, 3), person_rho=(1.5, 3.5))
    return base, {seed: SceneRenderer(camera, base).render(seed) for seed in (4, 9)}


@pytest.mark.parametrize("option", OPTIONS, ids=[next(iter(o)) for o in OPTIONS])
def test_each_option_changes_the_image_and_is_deterministic(camera, plain, option):
    base, before = plain
    config = dataclasses.replace(base, **option)
    changed = 0
    for seed in (4, 9):
        out = SceneRenderer(camera, config).render(seed)
        again = SceneRenderer(camera, config).render(seed)  # a fresh renderer: no hidden state
        assert torch.equal(out.image, again.image) and out.people == again.people
        changed += not torch.equal(out.image, before[seed].image)
    assert changed == 2


def test_options_that_are_off_leave_the_base_scene_alone(camera, plain):
    """The variety streams are separate: sensor and light options keep the scene, restyling keeps the places."""
    base, _ = plain
    scene = SceneRenderer(camera, base).sample_scene(4)
    sensor = dataclasses.replace(base, noise=(0.0, 0.05), white_balance=0.2, gamma=(0.9, 1.1))
    assert SceneRenderer(camera, sensor).sample_scene(4) == scene
    lit = SceneRenderer(camera, dataclasses.replace(base, light_variety=True)).sample_scene(4)
    assert lit.people == scene.people and lit.parts == scene.parts and lit.lights != scene.lights
    styled = SceneRenderer(camera, dataclasses.replace(base, clothing_variety=True, body_variety=1.0)).sample_scene(4)
    assert [p.foot for p in styled.people] == [p.foot for p in scene.people]
    assert [p.shirt for p in styled.people] != [p.shirt for p in scene.people]


def test_everyday_clothes_are_greyer_and_plainer_than_any(camera, plain):
    """The everyday palette: shirts of lower saturation (HSV, computed here from the sRGB colours) and more plain
    cloth than the "any" palette, over the same scenes' people; the places and the rest stay."""
    import colorsys

    base, _ = plain
    stats = {}
    for palette in ("any", "everyday"):
        cfg = dataclasses.replace(base, clothing_variety=True, clothing_palette=palette, num_people=(4, 4))
        people = [p for seed in range(30) for p in SceneRenderer(camera, cfg).sample_scene(seed).people]
        sat = [colorsys.rgb_to_hsv(*p.shirt.color)[1] for p in people]
        stats[palette] = (np.mean(sat), np.mean([s < 0.1 for s in sat]), np.mean([p.shirt.pattern == "solid" for p in people]),
                          [p.foot for p in people])
    (sat_any, grey_any, solid_any, feet_any), (sat_day, grey_day, solid_day, feet_day) = stats["any"], stats["everyday"]
    assert feet_day == feet_any
    assert sat_day < sat_any - 0.1 and grey_day > grey_any + 0.15 and solid_day > solid_any + 0.1
    with pytest.raises(ValueError, match="clothing_palette"):
        RenderConfig(clothing_palette="loud")


def test_randomised_turns_everything_on_and_takes_overrides():
    config = RenderConfig.randomised(image_size=SIZE, num_people=(2, 5), sitting_fraction=0.5)
    assert config.sitting_fraction == 0.5 and config.num_people == (2, 5) and config.clothing_variety and config.light_variety
    assert set(config.room_styles) == set(ALL_ROOM_STYLES)
    for field in ("bending_fraction", "gesture_fraction", "group_fraction", "body_variety", "carry_fraction",
                  "occluder_fraction", "texture_fraction", "white_balance", "vignetting"):
        assert getattr(config, field) > 0, field
    assert config.clutter[1] > 0 and config.distractors[1] > 0
    for field in ("noise", "blur", "jpeg_quality", "gamma", "contrast"):
        value = getattr(config, field)
        assert isinstance(value, tuple) and value[0] < value[1], field


def test_sensor_ranges_are_drawn_per_image(camera):
    config = RenderConfig(image_size=SIZE, noise=(0.0, 0.1), blur=(0.0, 2.0), jpeg_quality=(20, 90), gamma=(0.8, 1.2))
    renderer = SceneRenderer(camera, config)
    drawn = [renderer._sensor(seed) for seed in range(6)]
    assert len({s.noise for s in drawn}) == 6 and all(0.0 <= s.noise <= 0.1 for s in drawn)
    assert all(0.0 <= s.blur <= 2.0 and 20 <= s.jpeg_quality <= 90 and 0.8 <= s.gamma <= 1.2 for s in drawn)
    fixed = SceneRenderer(camera, RenderConfig(image_size=SIZE))._sensor(3)
    assert (fixed.noise, fixed.blur, fixed.jpeg_quality, fixed.gains, fixed.vignetting, fixed.gamma, fixed.contrast) == (
        0.01, 0.5, None, None, 0.0, 1.0, 1.0)


def test_vignetting_darkens_the_rim_more_than_the_middle(camera):
    config = RenderConfig(image_size=SIZE, noise=0.0, blur=0.0, room_style="lab")
    plain = SceneRenderer(camera, config).render(2).image.float().mean(0)
    dark = SceneRenderer(camera, dataclasses.replace(config, vignetting=1.0))
    image = dark.render(2).image.float().mean(0)
    rim = torch.zeros(SIZE * SIZE, dtype=torch.bool)
    rim[dark._fov_idx[dark._rim_radius() > 0.9]] = True
    middle = torch.zeros(SIZE * SIZE, dtype=torch.bool)
    middle[dark._fov_idx[dark._rim_radius() < 0.4]] = True
    ratio = lambda m: (image.reshape(-1)[m].mean() / plain.reshape(-1)[m].mean()).item()  # noqa: E731
    assert ratio(rim) < ratio(middle) < 1.0


# ---------------------------------------------------------------------------- people
def test_sampled_people_take_every_pose_with_their_furniture(camera):
    config = RenderConfig.randomised(image_size=SIZE, num_people=(4, 6), sitting_fraction=0.4, bending_fraction=0.3, carry_fraction=1.0)
    renderer = SceneRenderer(camera, config)
    poses, carried, seated = set(), set(), 0
    for seed in range(8):
        scene = renderer.sample_scene(seed)
        for p in scene.people:
            poses.add(p.pose)
            carried.add(p.carry if p.backpack is None else "backpack")
            if p.pose == "sitting":
                # a chair seat under the thighs: a box containing the hips' (x, y), its top just below them
                hip = _body(dataclasses.replace(p, foot=(0.0, 0.0)))[2]
                c, s = math.cos(p.heading), math.sin(p.heading)
                hx, hy = p.foot[0] + c * hip["hip"][0] - s * hip["hip"][1], p.foot[1] + s * hip["hip"][0] + c * hip["hip"][1]
                thigh_bottom = hip["hip"][2] - hip["thigh_radius"][0]
                seats = [q for q in scene.parts if q.kind == "box" and _contains(q, hx, hy) and 0 < thigh_bottom - (q.params[2] + q.params[5]) < 0.02]
                assert seats, (seed, p.foot)
                seated += 1
    assert poses == {"standing", "walking", "sitting", "bending"}
    assert seated >= 4 and carried - {None} == set(CARRIED) | {"backpack"}


def _contains(box: Part, x: float, y: float) -> bool:
    cx, cy, _, hx, hy, _, yaw = box.params
    c, s = math.cos(yaw), math.sin(yaw)
    return abs(c * (x - cx) + s * (y - cy)) <= hx and abs(-s * (x - cx) + c * (y - cy)) <= hy


@pytest.mark.parametrize("ceiling", [False, True], ids=["robot", "ceiling"])
def test_every_person_pixel_lies_inside_its_box(camera, fisheye, ceiling):
    cam = fisheye if ceiling else camera
    fields = dict(person_rho=(0.5, 5.0), **ceiling_fields(CEILING, FOV)) if ceiling else {}
    config = RenderConfig.randomised(image_size=SIZE, num_people=(3, 6), sitting_fraction=0.4, bending_fraction=0.3, **fields)
    renderer = SceneRenderer(cam, config)
    seen, poses = 0, set()
    for seed in range(5):
        out = renderer.render(seed, return_ids=True)
        for k, person in enumerate(out.people):
            pixels = out.person_ids == k
            assert not (pixels & ~box_mask(cam, torch.tensor(person.box, dtype=torch.float64))).any(), (seed, k, person.pose)
            assert 0.0 <= person.visible <= 1.0
            seen += int(pixels.sum())
            poses.add(person.pose)
    assert seen > 300 and {"sitting", "bending"} <= poses


@pytest.mark.parametrize("viewpoint", [(0.0, 0.0, 1.3), (0.0, 0.0, 2.8)], ids=["robot", "ceiling"])
def test_a_sitting_person_has_a_lower_box_than_standing(viewpoint):
    standing = PersonSpec(foot=(2.0, 0.5), height=1.75, heading=2.0)
    sitting = dataclasses.replace(standing, pose="sitting")
    bending = dataclasses.replace(standing, pose="bending")
    box = {p.pose: person_box(person_parts(p), np.array(viewpoint)) for p in (standing, sitting, bending)}
    tops = {p.pose: max(_top(q) for q in person_parts(p)) for p in (standing, sitting, bending)}
    assert tops["standing"] == pytest.approx(1.75, abs=2e-3)
    assert 1.1 < tops["sitting"] < 1.45 and tops["bending"] < 1.55
    assert box["sitting"][4] < box["standing"][4] - 0.2 and box["bending"][4] < box["standing"][4] - 0.1
    for p in (sitting, bending):  # the feet stay on the floor
        assert min(_bottom(q) for q in person_parts(p)) == pytest.approx(0.003, abs=1e-9)


def _top(part: Part) -> float:
    p = part.params
    if part.kind == "tilted_ellipsoid":
        return p[2] + math.hypot(p[3] * math.sin(p[7]), p[5] * math.cos(p[7]))
    return {"box": p[2] + p[5], "ellipsoid": p[2] + p[5], "capsule": max(p[2], p[5]) + p[6], "cylinder": p[4]}[part.kind]


def _bottom(part: Part) -> float:
    p = part.params
    if part.kind == "tilted_ellipsoid":
        return p[2] - math.hypot(p[3] * math.sin(p[7]), p[5] * math.cos(p[7]))
    return {"box": p[2] - p[5], "ellipsoid": p[2] - p[5], "capsule": min(p[2], p[5]) - p[6], "cylinder": p[3]}[part.kind]


def test_body_proportions_keep_the_standing_height():
    base = PersonSpec(foot=(2.0, 0.0), height=1.8)
    for fields in ({"legs": 1.12}, {"legs": 0.88}, {"head": 1.15, "shoulders": 1.2, "hips": 1.2, "belly": 1.35, "build": 1.4}):
        parts = person_parts(dataclasses.replace(base, **fields))
        assert max(_top(q) for q in parts) == pytest.approx(1.8, abs=2e-3), fields
    # the legs' share: knee height = H' (0.24 legs + 0.045) + 3 mm, the body scale H' = (height - 3 mm) / (1 + 0.48 (legs - 1))
    for legs in (0.88, 1.0, 1.12):
        scale = (1.8 - 0.003) / (1 + 0.48 * (legs - 1))
        shins = [q for q in person_parts(dataclasses.replace(base, legs=legs)) if q.kind == "capsule" and q.params[6] == pytest.approx(0.03 * scale)]
        assert len(shins) == 2
        assert max(q.params[2] for q in shins) == pytest.approx(scale * (0.24 * legs + 0.045) + 0.003, abs=1e-4), legs  # legs roll 0.01-0.03 rad


def test_hands_reach_their_targets():
    target = ((0.35, 0.2, 1.0), (0.3, -0.15, 1.1))
    parts = person_parts(PersonSpec(foot=(0.0, 0.0), height=1.75, heading=0.0, hands=target))
    hands = [q for q in parts if q.kind == "ellipsoid" and q.params[3:6] == pytest.approx((0.016 * 1.747, 0.011 * 1.747, 0.026 * 1.747))]
    wrists = [q.params[3:6] for q in parts if q.kind == "capsule" and q.params[6] == pytest.approx(0.021 * 1.747)]
    assert len(hands) == 2 and len(wrists) == 2
    for wrist, goal in zip(wrists, target):  # forearms end at the targets (within reach)
        assert np.linalg.norm(np.subtract(wrist, goal)) < 1e-6


def test_carried_things_are_part_of_the_person():
    base = PersonSpec(foot=(2.0, 0.0), height=1.7)
    n = len(person_parts(base))
    for thing in CARRIED:
        parts = person_parts(dataclasses.replace(base, carry=thing, carry_material=Material((0.9, 0.1, 0.1))))
        assert len(parts) > n and any(q.material.color == (0.9, 0.1, 0.1) for q in parts), thing


# ---------------------------------------------------------------------------- a fisheye on the ceiling
def test_ceiling_camera_images_the_floor_below_at_the_centre_and_heads_farther_out(fisheye):
    config = ceiling_config(room_style="lab", noise=0.0, blur=0.0, furniture=(0, 0))
    renderer = SceneRenderer(fisheye, config)
    base = renderer.sample_scene(1)
    person = PersonSpec(foot=(1.5 * math.cos(0.8), 1.5 * math.sin(0.8)), height=1.8, heading=0.8)
    scene = dataclasses.replace(base, parts=tuple(p for p in base.parts if p.material.emission > 0), people=(person,))
    out = renderer.render_scene(scene, return_ids=True)
    rays, _ = fisheye.pixel_rays()
    # the field of view is the image circle (no camera body), the rest is black
    mask = fov_mask(fisheye, config)
    v, u = torch.meshgrid(torch.arange(SIZE), torch.arange(SIZE), indexing="ij")
    centre = (SIZE - 1) / 2
    radius = torch.hypot(u - centre, v - centre)
    assert mask[radius < SIZE / 2 - 2].all() and not mask[radius > SIZE / 2].any()
    assert (out.image[:, ~mask] == 0).all() and (out.image[:, radius < 10].float().mean(0) > 0).all()
    # the pixels around the circle's centre see the floor point below the camera
    c = int(centre)
    hits = fisheye.center + out.depth[c : c + 2, c : c + 2, None].double() * rays[c : c + 2, c : c + 2]
    assert hits.reshape(4, 3).mean(0).abs().max().item() < 1e-3
    assert out.depth[c, c].item() == pytest.approx(CEILING, abs=1e-2)
    # a standing person's head images farther from the centre than its feet (and shins)
    pixels = out.person_ids == 0
    points = fisheye.center + out.depth[pixels, None].double() * rays[pixels]
    r = radius[pixels]
    head, feet = points[:, 2] > 1.55, points[:, 2] < 0.4
    assert head.sum() > 3 and feet.sum() > 3
    assert r[head].min() > r[feet].max()


def test_rooms_for_the_ceiling_camera_are_just_taller(fisheye):
    renderer = SceneRenderer(fisheye, ceiling_config(num_people=(1, 3)))
    for seed in range(5):
        scene = renderer.sample_scene(seed)
        assert CEILING + 0.03 <= scene.room.height <= CEILING + 0.12
    with pytest.raises(ValueError, match="outside the scene's room"):
        SceneRenderer(fisheye, RenderConfig(image_size=SIZE, **{**ceiling_fields(CEILING, FOV), "room_height": (2.2, 2.3)})).render(0)


def test_ceiling_fields():
    assert ceiling_fields(2.5, 180.0) == {"body_angle_deg": 0.0, "max_elevation_deg": 0.0, "room_height": (2.53, 2.62), "keep_clear": 0.0}
    assert ceiling_fields(3.0, 200.0)["max_elevation_deg"] == 10.0
    for bad in ((0.5, 190.0), (2.5, 300.0), (float("nan"), 190.0)):
        with pytest.raises(ValueError):
            ceiling_fields(*bad)


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"sitting_fraction": 1.5}, "sitting_fraction"),
        ({"sitting_fraction": 0.7, "bending_fraction": 0.5}, "sitting_fraction"),
        ({"bending_fraction": -0.1}, "bending_fraction"),
        ({"gesture_fraction": "a lot"}, "gesture_fraction"),
        ({"group_fraction": float("nan")}, "group_fraction"),
        ({"body_variety": 2.0}, "body_variety"),
        ({"clothing_variety": 1}, "clothing_variety"),
        ({"carry_fraction": 1.2}, "carry_fraction"),
        ({"occluder_fraction": -1.0}, "occluder_fraction"),
        ({"room_styles": ()}, "room_styles"),
        ({"room_styles": ("lab", "kitchen")}, "room_styles"),
        ({"room_styles": "lab"}, "room_styles"),
        ({"room_style": "kitchen"}, "room_style"),
        ({"room_height": (3.0, 2.5)}, "room_height"),
        ({"room_height": (1.0, 2.5)}, "room_height"),
        ({"keep_clear": -0.1}, "keep_clear"),
        ({"texture_fraction": 1.1}, "texture_fraction"),
        ({"clutter": (2, 1)}, "clutter"),
        ({"distractors": (0, 1.5)}, "distractors"),
        ({"light_variety": "yes"}, "light_variety"),
        ({"noise": (0.1, 0.05)}, "noise"),
        ({"noise": (0.0, 2.0)}, "noise"),
        ({"blur": (-1.0, 1.0)}, "blur"),
        ({"jpeg_quality": (0, 50)}, "jpeg_quality"),
        ({"jpeg_quality": (50, 60.5)}, "jpeg_quality"),
        ({"jpeg_quality": True}, "jpeg_quality"),
        ({"white_balance": 1.5}, "white_balance"),
        ({"vignetting": -0.2}, "vignetting"),
        ({"gamma": (0.0, 1.0)}, "gamma"),
        ({"contrast": (1.2, 1.1)}, "contrast"),
    ],
)
def test_bad_variety_values_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        RenderConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"pose": "lying"}, "pose"),
        ({"legs": 2.0}, "legs"),
        ({"head": 0.1}, "head"),
        ({"lean": 3.0}, "lean"),
        ({"knees": -0.5}, "knees"),
        ({"hip_flexion": float("inf")}, "hip_flexion"),
        ({"hands": ((0.0, 0.0, 1.0),)}, "hands"),
        ({"carry": "umbrella"}, "carry"),
    ],
)
def test_bad_person_values_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PersonSpec(foot=(2.0, 0.0), height=1.7, **kwargs)


def test_bad_material_and_part_values_raise():
    with pytest.raises(ValueError, match="angle"):
        Material((0.5, 0.5, 0.5), angle=float("nan"))
    with pytest.raises(ValueError, match="tilted_ellipsoid"):
        Part("tilted_ellipsoid", (0.0, 0.0, 1.0, 0.1, 0.1, 0.1, 0.0), Material((0.5, 0.5, 0.5)))
