"""Synthetic omnidirectional indoor scenes with exact pedestrian ground truth.

Frames and pixel conventions are those of :mod:`omnidrl.camera`; boxes ``(ρ, β, z, w, h)``
are those of :mod:`omnidrl.geometry`.

Image formation
---------------
Every pixel's world ray comes from the camera's ``pixel_rays`` (any
:class:`~omnidrl.camera.CameraModel`: the unified model, or OCamCalib's for fisheyes, see
:mod:`omnidrl.lenses`), so the distortion of any calibration is exact. Rays start at the
viewpoint ``camera.center`` and meet the scene analytically: the room (an axis-aligned box:
floor, four walls, ceiling) and :class:`Part` primitives — boxes turned about Z,
ellipsoids turned about Z, tilted ellipsoids (turned, then pitched), capsules (any axis)
and vertical cylinders. The first hit along each ray is kept (a z-buffer over all
primitives). The viewpoint must lie inside the room: a camera on the ceiling needs
``RenderConfig.room_height`` just above its mount (:func:`ceiling_fields`).

The mirror images a ray when its polar angle θ from the mirror axis (the camera z axis;
θ = 0 looks straight down for :func:`omnidrl.camera.look_down_pose`) satisfies
``body_angle_deg < θ ≤ 90° + max_elevation_deg`` (:func:`fov_mask`). Rays closer to the
axis see the camera body (a grey disc); everything else is black (the outer disc). For a
fisheye the field of view is its image circle: no body (``body_angle_deg = 0``) and
``max_elevation_deg = fov / 2 − 90``.

Shading is linear RGB: albedo (procedural patterns: tiles, planks, carpet, stripes,
checks, posters; plaid, value noise, blobs, printed marks and bands of random widths;
any pattern may be turned by ``Material.angle``) times an ambient term plus Lambertian
point lights (each of its own colour) with a soft inverse-square fall-off, soft contact
shadows on the floor (optionally stronger and stretched away from the nearest light),
emissive light panels, windows and screens (no cast shadows). An exposure factor is
drawn per scene, per-channel white balance gains and a vignetting (darker towards the rim
of the field of view) are applied in linear light, and the result is encoded with gamma
2 (display value = √linear, material colours are given as display values), then
optionally passed through a tone curve (``gamma``, ``contrast``). Gaussian noise
(``noise``, in [0, 1] display units) is added to the imaged pixels, then the image is
optionally blurred (Gaussian, ``blur`` pixels) and JPEG-compressed (``jpeg_quality``); the
outer disc is exactly black in the final image. Sensor settings given as ranges are drawn
per image.

People
------
A pedestrian (:class:`PersonSpec`, :func:`person_parts`) is built from 18–19 primitives
(head, hair, neck, torso, shoulders, pelvis, upper arms, forearms, hands, thighs, shins,
feet, an optional backpack; a skirt, a cap and a carried bag, box or laptop come after
them) with its standing height in ``person_height``, one of :data:`POSES` (standing,
walking, sitting, bending), body proportions, clothing colours and patterns and a skin
tone. People stand on the floor (3 mm above it, so that the box bottom z = 0 lies
strictly below their pixels) at ``person_rho`` from the Z axis, in any direction allowed
by the room. A sitting person's thighs rest on a chair (a furniture part, not the
person's) placed under them, usually at a table in front; a bending person's upper body
pitches forward about the hips. Arms hang, swing, or reach for ``PersonSpec.hands``
(two-link inverse kinematics): the table, the lap, a carried box, a gesture.

The variety options of :class:`RenderConfig` (all off by default) restyle, pose and place
people (sitting at tables, groups, occluding furniture in front), repaint surfaces, add
clutter and person-sized distractors (coat racks, tall plants, lockers, screens, lamps,
pillars, flip charts), vary the lights and the sensor; :meth:`RenderConfig.randomised`
turns them all on. With the defaults every seed renders as before those options existed.

Ground truth box (the rule)
---------------------------
For each person, :func:`person_box` gives the tight cylindrical box whose projected
region (:func:`omnidrl.geometry.box_mask`) contains every pixel of the person:

1. Take a box azimuth β (start: the person's mean azimuth) and the plane
   ``{x : x · n = ρ}``, ``n = (cos β, sin β, 0)``, with ρ the exact minimum of ``x · n``
   over the body's surface (the front of the body along n). The viewpoint c lies on the
   near side (``c · n < ρ``), every body point p on the far side.
2. Every pixel showing the person is a ray from c to a body point p; it crosses the plane
   at ``q = c + s (p − c)`` with ``s = (ρ − c · n) / (p · n − c · n)`` in (0, 1]. The box must
   contain every such q: ``|q · t| ≤ w / 2`` (t the tangent of β) and ``0 ≤ q_z ≤ h``.
3. ``q · t`` and ``q_z`` are linear-fractional in p, so their extremes over a convex
   primitive lie on its generating set: the 8 corners of a box, the two spheres of a
   capsule, the rims of a cylinder, the surface of an ellipsoid, tilted or not (sampled on
   a 12 × 24 grid: the error, under 1 % of a radius, is far below the margin). This holds
   for every pose: the parts of sitting and bending bodies, and the things a person
   carries, are among the parts.
   β is moved three times to centre the tangential extremes, then
   ``w = 2 max |q · t| + 2 margin`` and ``h = max q_z + margin`` (``box_margin``, 1 cm).

The rule needs the viewpoint in front of the body's plane: the samplers keep every body
at least 0.2 m beyond the plane through the Z axis facing it (people may stand almost
under a camera on the ceiling, ``person_rho`` ≥ 0.5 m).

The box's z is 0 and its ρ is the plane's distance from the Z axis, so ρ is a little
less than the foot's distance (``PersonTruth.foot``). ``PersonTruth.visible`` is the
number of pixels where the person is the first surface over the number of pixels its
primitives cover when no other object is present (both counted inside the field of view).

Determinism and speed
---------------------
A scene is fully determined by an integer seed and the :class:`RenderConfig`
(:meth:`SceneRenderer.sample_scene`; the camera is not involved, so one seed gives the
same scene through any calibration). The base scene is drawn from ``default_rng(seed)``,
the variety options from ``default_rng([seed, 2])`` and the sensor ranges from
``default_rng([seed, 3])``; options that are off draw nothing. Rendering is vectorised in torch float32: rays,
field of view and an 8 × 8 pixel tile grid are cached per renderer; each primitive is only
tested on the tiles whose angular cone meets its bounding sphere's cone, with all
(primitive, pixel) pairs of one kind intersected in one batch. Equal depths go to the
primitive listed last (people after furniture). Post-processing (blur, JPEG) runs in
OpenCV on the CPU.
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from ..camera import CameraModel, UnifiedCamera, look_down_pose

__all__ = [
    "ROOM_STYLES",
    "ALL_ROOM_STYLES",
    "CLOTHING_PALETTES",
    "POSES",
    "CARRIED",
    "PATTERNS",
    "PART_KINDS",
    "ROOM_SURFACES",
    "RenderConfig",
    "ceiling_fields",
    "Material",
    "Part",
    "PersonSpec",
    "Room",
    "Light",
    "Scene",
    "PersonTruth",
    "RenderedScene",
    "SceneRenderer",
    "synthetic_camera",
    "fov_mask",
    "person_parts",
    "person_box",
]

ROOM_STYLES = ("lab", "office", "corridor")  # the styles drawn by default (RenderConfig.room_styles)
ALL_ROOM_STYLES = ROOM_STYLES + ("meeting", "canteen")
CLOTHING_PALETTES = ("any", "everyday")  # RenderConfig.clothing_palette
POSES = ("standing", "walking", "sitting", "bending")
CARRIED = ("shoulder_bag", "handbag", "box", "laptop")
# new entries go at the end: a pattern's and a kind's index take part in the rendering order
PATTERNS = ("solid", "stripes", "checks", "tiles", "planks", "speckle", "mosaic", "skirting", "plaid", "noise", "blobs", "print", "bands")
PART_KINDS = ("box", "ellipsoid", "capsule", "cylinder", "tilted_ellipsoid")
# Room surface ids: 2 * axis + (ray direction < 0) for the wall the ray reaches.
ROOM_SURFACES = ("wall_x_max", "wall_x_min", "wall_y_max", "wall_y_min", "ceiling", "floor")

_PARAMS = {
    "box": "(cx, cy, cz, hx, hy, hz, yaw): centre, half extents in the part frame, turn about Z",
    "ellipsoid": "(cx, cy, cz, rx, ry, rz, yaw): centre, radii in the part frame, turn about Z",
    "capsule": "(ax, ay, az, bx, by, bz, r): segment end points and radius",
    "cylinder": "(cx, cy, r, z0, z1): vertical axis at (cx, cy), radius, bottom and top heights",
    "tilted_ellipsoid": "(cx, cy, cz, rx, ry, rz, yaw, pitch): centre, radii, turn about Z, then the part's z axis tilted "
                        "by pitch towards its x axis",
}
_PARAM_COUNT = {"box": 7, "ellipsoid": 7, "capsule": 7, "cylinder": 5, "tilted_ellipsoid": 8}
_FLOOR_LIFT = 0.003  # metres between a person's lowest point and the floor
_TILE = 8  # pixels per side of a culling tile
_INF = float("inf")


# ---------------------------------------------------------------------------- validation
def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x))


def _check_pair(name: str, value, lo: float, hi: float, integer: bool = False) -> None:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"RenderConfig.{name} must be a (min, max) pair, got {value!r}")
    for x in value:
        if not _is_number(x) or (integer and int(x) != x):
            kind = "integers" if integer else "finite numbers"
            raise ValueError(f"RenderConfig.{name} must hold {kind}, got {value!r}")
    if value[0] > value[1]:
        raise ValueError(f"RenderConfig.{name}: min {value[0]} is larger than max {value[1]}")
    if value[0] < lo or value[1] > hi:
        raise ValueError(f"RenderConfig.{name} must lie within [{lo}, {hi}], got {tuple(value)}")


def _check_scalar(name: str, value, lo: float, hi: float, lo_open: bool = False) -> None:
    if not _is_number(value) or value < lo or value > hi or (lo_open and value == lo):
        bracket = "(" if lo_open else "["
        raise ValueError(f"RenderConfig.{name} must be a number in {bracket}{lo}, {hi}], got {value!r}")


def _check_colour(name: str, value) -> None:
    if not isinstance(value, (tuple, list)) or len(value) != 3 or not all(_is_number(c) and 0 <= c <= 1 for c in value):
        raise ValueError(f"{name} must be an (r, g, b) triple in [0, 1], got {value!r}")


def _check_spread(name: str, value, lo: float, hi: float, integer: bool = False) -> None:
    """A fixed value or a (min, max) range drawn per image."""
    if isinstance(value, (tuple, list)):
        _check_pair(name, value, lo, hi, integer)
    elif not _is_number(value) or (integer and int(value) != value) or not lo <= value <= hi:
        kind = "an integer" if integer else "a number"
        raise ValueError(f"RenderConfig.{name} must be {kind} in [{lo}, {hi}] or a (min, max) pair of them, got {value!r}")


def _spread(value) -> bool:
    """Whether a sensor setting is a range (drawn per image) rather than one value."""
    return isinstance(value, (tuple, list))


@dataclass(frozen=True)
class RenderConfig:
    """Sampling ranges and sensor settings of :class:`SceneRenderer` (all validated).

    Every option of the *variety* groups below is off by default, and an option that is
    off draws no random numbers: ``RenderConfig()`` renders every seed exactly as before
    those options existed. :meth:`randomised` turns them all on (domain randomisation);
    the variety draws come from their own streams, ``default_rng([seed, 2])`` for the
    scene and ``default_rng([seed, 3])`` for the sensor, so the room, furniture and people
    of the base scene are drawn as without them (people who sit or stand in groups are
    placed anew, and the furniture's layout then follows).

    Attributes:
        image_size: image side in pixels, or ``(width, height)``; must match the camera.
        num_people: (min, max) people per scene, inclusive.
        person_rho: (min, max) distance of a person's foot from the Z axis, metres.
        person_height: (min, max) standing height, metres.
        walking_fraction: probability that a person walks (else stands).
        room_style: one of :data:`ALL_ROOM_STYLES`, or None to draw one per seed from
            ``room_styles``.
        furniture: (min, max) floor furniture pieces tried per scene (wall fixtures such
            as doors, posters and windows come on top, per room style).
        max_elevation_deg: the mirror's outer limit, degrees above the horizon.
        body_angle_deg: the camera body disc, degrees from the mirror axis (straight down).
        noise: standard deviation of Gaussian sensor noise, in [0, 1] intensity units,
            or a (min, max) range drawn per image.
        blur: Gaussian blur standard deviation in pixels (0: none), or a (min, max) range.
        jpeg_quality: JPEG quality 1–100 of a compression round trip, None for none, or a
            (min, max) range of integers.
        exposure: (min, max) exposure factor drawn per scene.
        box_margin: metres added to each side and the top of the ground truth boxes.

    People variety:
        sitting_fraction: probability that a person sits on a chair (at a table with
            probability 0.7, else alone), thighs near horizontal, hands on the table or lap.
        bending_fraction: probability that a person bends or leans forward (torso pitched
            0.45–1.35 rad, knees bent up to 0.7 rad).
        gesture_fraction: probability that a standing or walking person holds the arms
            in a gesture: crossed, hands on the hips, texting, a phone at the ear.
        group_fraction: probability that a person joins an earlier one: standing 0.6–1 m
            from them, facing the group, or sitting at the same table.
        body_variety: 0–1, the spread of body proportions about today's: build (thin to
            heavy), leg length, shoulder width, head size, hips and belly.
        clothing_variety: clothes of any colour and texture (stripes of any angle and
            width, checks, plaid, noise, blobs, printed marks), skirts, caps, and skin and
            hair tones from continuous, wide ranges.
        clothing_palette: with ``clothing_variety``, the clothes' colours and patterns:
            ``"any"`` (any hue and saturation, any pattern) or ``"everyday"`` (mostly greys,
            blacks, whites and muted hues, a vivid colour now and then, mostly plain cloth).
        carry_fraction: probability that an upright person carries a backpack, a
            shoulder bag, a handbag, a box or a laptop (:data:`CARRIED`; part of the person).
        occluder_fraction: probability that a low piece of furniture stands between an
            upright person and the camera axis (hiding part of the person from a robot
            camera; ``PersonTruth.visible`` says how much).

    Room variety:
        room_styles: the styles drawn from, uniformly, when ``room_style`` is None (of
            :data:`ALL_ROOM_STYLES`, a style listed twice is drawn twice as often; the
            default :data:`ROOM_STYLES`).
        room_height: (min, max) room height in metres overriding the style's, or None;
            a camera on the ceiling needs rooms just taller than its mount.
        keep_clear: radius in metres around the Z axis kept free of floor furniture (the
            robot and the camera body; 0 for a camera on the ceiling).
        texture_fraction: probability that a surface (each room surface, each distinct
            furniture material) is repainted with a random colour and texture.
        clutter: (min, max) small objects on the floor and on tables (bags, boxes,
            bottles, books, papers, laptops, cups, shoes).
        distractors: (min, max) person-sized things that are not people (coat racks with
            coats, tall plants, cabinets, screens on stands, standing lamps, tall boxes,
            pillars, flip charts).

    Light and sensor variety:
        light_variety: 1–6 point lights of random colour and strength, a random ambient
            term, contact shadows of random strength stretched away from the lights.
        white_balance: largest relative deviation of the per-channel gains (0: none).
        vignetting: largest darkening at the rim of the field of view, drawn per image in
            [0, vignetting] (0: none).
        gamma: (min, max) tone curve exponent applied to display values (1: none).
        contrast: (min, max) contrast factor about mid grey (1: none).
    """

    image_size: int | tuple[int, int] = 640
    num_people: tuple[int, int] = (1, 1)
    person_rho: tuple[float, float] = (1.0, 4.5)
    person_height: tuple[float, float] = (1.5, 1.95)
    walking_fraction: float = 0.5
    room_style: str | None = None
    furniture: tuple[int, int] = (5, 10)
    max_elevation_deg: float = 30.0
    body_angle_deg: float = 15.0
    noise: float | tuple[float, float] = 0.01
    blur: float | tuple[float, float] = 0.5
    jpeg_quality: int | tuple[int, int] | None = None
    exposure: tuple[float, float] = (0.8, 1.25)
    box_margin: float = 0.01
    # people variety
    sitting_fraction: float = 0.0
    bending_fraction: float = 0.0
    gesture_fraction: float = 0.0
    group_fraction: float = 0.0
    body_variety: float = 0.0
    clothing_variety: bool = False
    clothing_palette: str = "any"
    carry_fraction: float = 0.0
    occluder_fraction: float = 0.0
    # room variety
    room_styles: tuple[str, ...] = ROOM_STYLES
    room_height: tuple[float, float] | None = None
    keep_clear: float = 0.85
    texture_fraction: float = 0.0
    clutter: tuple[int, int] = (0, 0)
    distractors: tuple[int, int] = (0, 0)
    # light and sensor variety
    light_variety: bool = False
    white_balance: float = 0.0
    vignetting: float = 0.0
    gamma: tuple[float, float] = (1.0, 1.0)
    contrast: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        size = self.image_size
        sizes = (size,) if not isinstance(size, (tuple, list)) else tuple(size)
        if len(sizes) not in (1, 2) or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) and s >= 16 for s in sizes):
            raise ValueError(f"RenderConfig.image_size must be an integer >= 16 or a (width, height) pair of them, got {size!r}")
        _check_pair("num_people", self.num_people, 0, 24, integer=True)
        _check_pair("person_rho", self.person_rho, 0.5, 5.0)
        _check_pair("person_height", self.person_height, 1.0, 2.2)
        _check_scalar("walking_fraction", self.walking_fraction, 0.0, 1.0)
        if self.room_style is not None and self.room_style not in ALL_ROOM_STYLES:
            raise ValueError(f"RenderConfig.room_style must be None or one of {ALL_ROOM_STYLES}, got {self.room_style!r}")
        _check_pair("furniture", self.furniture, 0, 30, integer=True)
        _check_scalar("max_elevation_deg", self.max_elevation_deg, -60.0, 80.0)
        _check_scalar("body_angle_deg", self.body_angle_deg, 0.0, 80.0)
        if self.body_angle_deg >= 90.0 + self.max_elevation_deg:
            raise ValueError(
                f"RenderConfig.body_angle_deg ({self.body_angle_deg}) must be less than 90 + max_elevation_deg "
                f"({90.0 + self.max_elevation_deg}): nothing would be imaged"
            )
        _check_spread("noise", self.noise, 0.0, 1.0)
        _check_spread("blur", self.blur, 0.0, 50.0)
        if self.jpeg_quality is not None:
            _check_spread("jpeg_quality", self.jpeg_quality, 1, 100, integer=True)
        _check_pair("exposure", self.exposure, 0.0, 100.0)
        if self.exposure[0] <= 0:
            raise ValueError(f"RenderConfig.exposure must be positive, got {tuple(self.exposure)}")
        _check_scalar("box_margin", self.box_margin, 0.0, 0.5)
        for name in ("sitting_fraction", "bending_fraction", "gesture_fraction", "group_fraction", "body_variety",
                     "carry_fraction", "occluder_fraction", "texture_fraction", "white_balance", "vignetting"):
            _check_scalar(name, getattr(self, name), 0.0, 1.0)
        if self.sitting_fraction + self.bending_fraction > 1.0:
            raise ValueError(
                f"RenderConfig.sitting_fraction + bending_fraction must be at most 1, got {self.sitting_fraction + self.bending_fraction}"
            )
        if self.clothing_palette not in CLOTHING_PALETTES:
            raise ValueError(f"RenderConfig.clothing_palette must be one of {CLOTHING_PALETTES}, got {self.clothing_palette!r}")
        for name in ("clothing_variety", "light_variety"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RenderConfig.{name} must be True or False, got {getattr(self, name)!r}")
        styles = self.room_styles
        if isinstance(styles, str) or not isinstance(styles, (tuple, list)) or not styles or any(x not in ALL_ROOM_STYLES for x in styles):
            raise ValueError(f"RenderConfig.room_styles must be a non-empty tuple of {ALL_ROOM_STYLES}, got {styles!r}")
        if self.room_height is not None:
            _check_pair("room_height", self.room_height, 2.0, 6.0)
        _check_scalar("keep_clear", self.keep_clear, 0.0, 3.0)
        _check_pair("clutter", self.clutter, 0, 60, integer=True)
        _check_pair("distractors", self.distractors, 0, 20, integer=True)
        _check_pair("gamma", self.gamma, 0.2, 5.0)
        _check_pair("contrast", self.contrast, 0.2, 5.0)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        if isinstance(self.image_size, (tuple, list)):
            return (int(self.image_size[0]), int(self.image_size[1]))
        return (int(self.image_size), int(self.image_size))

    @property
    def varied_people(self) -> bool:
        """Whether people are placed by the variety sampler (sitting, groups, occluders)."""
        return self.sitting_fraction > 0 or self.bending_fraction > 0 or self.group_fraction > 0 or self.occluder_fraction > 0

    @classmethod
    def randomised(cls, **fields) -> "RenderConfig":
        """Every variety option on (domain randomisation); ``fields`` override any setting.

        The ranges new synthetic datasets use: people of 1.45–2.0 m who sit (20 %), bend
        (10 %), gesture, stand in groups, carry things and wear anything; every room style
        with repainted surfaces, clutter and distractors; varied lights; exposure 0.55–1.7,
        noise 0–0.04, blur 0–1.3 px, JPEG quality 30–100, white balance ±20 %, vignetting
        up to 50 %, gamma 0.8–1.25 and contrast 0.75–1.25.
        """
        settings = dict(
            person_height=(1.45, 2.0), sitting_fraction=0.2, bending_fraction=0.1, gesture_fraction=0.3,
            group_fraction=0.35, body_variety=1.0, clothing_variety=True, carry_fraction=0.25, occluder_fraction=0.15,
            room_styles=ALL_ROOM_STYLES, texture_fraction=0.5, clutter=(4, 14), distractors=(1, 4),
            light_variety=True, exposure=(0.55, 1.7), noise=(0.0, 0.04), blur=(0.0, 1.3), jpeg_quality=(30, 100),
            white_balance=0.2, vignetting=0.5, gamma=(0.8, 1.25), contrast=(0.75, 1.25),
        )
        settings.update(fields)
        return cls(**settings)


def ceiling_fields(camera_height: float, fov_deg: float) -> dict:
    """:class:`RenderConfig` fields for a fisheye on the ceiling looking straight down.

    The field of view is the lens's image circle, ``fov_deg`` the full angle it spans
    (``max_elevation_deg = fov_deg / 2 − 90``, no camera body), rooms are 3–12 cm taller
    than the ``camera_height`` (the lens just below the ceiling) and furniture may stand
    below the camera.
    """
    if not _is_number(camera_height) or not 1.0 <= camera_height <= 5.5:
        raise ValueError(f"camera_height must be a number of metres in [1, 5.5], got {camera_height!r}")
    if not _is_number(fov_deg) or not 60.0 <= fov_deg <= 250.0:
        raise ValueError(f"fov_deg must be a number of degrees in [60, 250], got {fov_deg!r}")
    return {
        "body_angle_deg": 0.0,
        "max_elevation_deg": float(fov_deg) / 2 - 90.0,
        "room_height": (float(camera_height) + 0.03, float(camera_height) + 0.12),
        "keep_clear": 0.0,
    }


# ---------------------------------------------------------------------------- scene description
@dataclass(frozen=True)
class Material:
    """A surface: two sRGB colours in [0, 1] mixed by a procedural pattern.

    ``pattern`` is one of :data:`PATTERNS`, ``scale`` its period in metres (for
    "skirting": the skirting board's height). ``emission`` > 0 makes the surface emit
    ``emission × color`` (linear units) and ignore the lights. ``angle`` turns the
    pattern on the surface (radians; stripes at any angle).
    """

    color: tuple[float, float, float]
    color2: tuple[float, float, float] | None = None
    pattern: str = "solid"
    scale: float = 0.1
    emission: float = 0.0
    angle: float = 0.0

    def __post_init__(self) -> None:
        _check_colour("Material.color", self.color)
        object.__setattr__(self, "color", tuple(float(c) for c in self.color))
        if self.color2 is not None:
            _check_colour("Material.color2", self.color2)
            object.__setattr__(self, "color2", tuple(float(c) for c in self.color2))
        if self.pattern not in PATTERNS:
            raise ValueError(f"Material.pattern must be one of {PATTERNS}, got {self.pattern!r}")
        if not _is_number(self.scale) or self.scale <= 0:
            raise ValueError(f"Material.scale must be a positive number of metres, got {self.scale!r}")
        if not _is_number(self.emission) or self.emission < 0:
            raise ValueError(f"Material.emission must be >= 0, got {self.emission!r}")
        if not _is_number(self.angle):
            raise ValueError(f"Material.angle must be a finite number of radians, got {self.angle!r}")


@dataclass(frozen=True)
class Part:
    """One primitive in world coordinates (metres); see :data:`PART_KINDS`.

    Parameters by kind: box ``(cx, cy, cz, hx, hy, hz, yaw)``; ellipsoid
    ``(cx, cy, cz, rx, ry, rz, yaw)``; capsule ``(ax, ay, az, bx, by, bz, r)``; cylinder
    ``(cx, cy, r, z0, z1)``; tilted ellipsoid ``(cx, cy, cz, rx, ry, rz, yaw, pitch)``.
    ``yaw`` turns the part's x axis from world X towards world Y; ``pitch`` then tilts
    the part's z axis towards its x axis (a torso bending forward): the part frame is
    ``R = Rz(yaw) Ry(pitch)``.
    """

    kind: str
    params: tuple[float, ...]
    material: Material

    def __post_init__(self) -> None:
        if self.kind not in PART_KINDS:
            raise ValueError(f"Part.kind must be one of {PART_KINDS}, got {self.kind!r}")
        p = self.params
        if len(p) != _PARAM_COUNT[self.kind] or not all(_is_number(x) for x in p):
            raise ValueError(f"Part({self.kind!r}).params must be {_PARAMS[self.kind]} (finite numbers), got {p!r}")
        sizes = {"box": p[3:6], "ellipsoid": p[3:6], "capsule": p[6:7], "cylinder": (p[2], p[4] - p[3]), "tilted_ellipsoid": p[3:6]}[self.kind]
        if any(s <= 0 for s in sizes):
            raise ValueError(f"Part({self.kind!r}) sizes must be positive, got params {p!r}")


@dataclass(frozen=True)
class PersonSpec:
    """A pedestrian: where it stands, its body and its clothes (see :func:`person_parts`).

    ``foot`` is the world (x, y) of the point between the feet; ``heading`` the direction
    the person faces (radians from world X); ``height`` the standing height (top of the
    head above the floor). Walking people swing thighs by ``±stride`` radians at gait
    ``phase``; ``elbows`` are the (left, right) elbow flexions in radians.

    Proportions (1: the default body): ``legs`` scales the leg length (the standing
    height stays ``height``), ``shoulders`` the shoulder width, ``head`` the head size,
    ``hips`` the pelvis width, ``belly`` the torso depth; ``build`` scales all widths.

    Posture: ``hip_flexion`` swings both thighs forward, ``knees`` bends the knees and
    ``lean`` pitches the upper body forward about the hips (radians; None: the pose's
    default, 0 when standing or walking, a chair's posture when sitting, a bow when
    bending). Sitting and bending people keep their feet on the floor. ``hands`` are the
    (left, right) wrist positions in the person frame (x forward, y left, z up, metres,
    origin on the floor between the feet) that the arms reach for; None: hanging arms
    (the elbows' flexions), the lap when sitting, the object when carrying a box or laptop.

    Clothes and things: ``skirt`` a skirt from the hips to the knees, ``headwear`` a cap,
    ``carry`` one of :data:`CARRIED` (or None) in ``carry_material``.
    """

    foot: tuple[float, float]
    height: float
    heading: float = 0.0
    pose: str = "standing"
    phase: float = 0.0
    stride: float = 0.35
    elbows: tuple[float, float] = (0.15, 0.15)
    build: float = 1.0
    skin: tuple[float, float, float] = (0.86, 0.66, 0.52)
    hair: tuple[float, float, float] | None = (0.18, 0.12, 0.08)
    long_hair: bool = False
    shirt: Material = Material((0.25, 0.35, 0.6))
    trousers: Material = Material((0.16, 0.22, 0.38))
    shoes: tuple[float, float, float] = (0.06, 0.06, 0.06)
    long_sleeves: bool = True
    shorts: bool = False
    backpack: Material | None = None
    legs: float = 1.0
    shoulders: float = 1.0
    head: float = 1.0
    hips: float = 1.0
    belly: float = 1.0
    hip_flexion: float | None = None
    knees: float | None = None
    lean: float | None = None
    hands: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    skirt: Material | None = None
    headwear: Material | None = None
    carry: str | None = None
    carry_material: Material = Material((0.22, 0.22, 0.24))

    def __post_init__(self) -> None:
        if len(self.foot) != 2 or not all(_is_number(x) for x in self.foot):
            raise ValueError(f"PersonSpec.foot must be a finite (x, y) pair, got {self.foot!r}")
        if not _is_number(self.height) or not 0.5 <= self.height <= 2.5:
            raise ValueError(f"PersonSpec.height must be in [0.5, 2.5] metres, got {self.height!r}")
        if self.pose not in POSES:
            raise ValueError(f"PersonSpec.pose must be one of {POSES}, got {self.pose!r}")
        for name in ("heading", "phase", "stride", "build"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"PersonSpec.{name} must be a finite number, got {getattr(self, name)!r}")
        if not 0.5 <= self.build <= 1.5:
            raise ValueError(f"PersonSpec.build must be in [0.5, 1.5], got {self.build!r}")
        for name in ("legs", "shoulders", "head", "hips", "belly"):
            value = getattr(self, name)
            if not _is_number(value) or not 0.6 <= value <= 1.6:
                raise ValueError(f"PersonSpec.{name} must be a factor in [0.6, 1.6], got {value!r}")
        for name, lo, hi in (("hip_flexion", -0.6, 2.2), ("knees", 0.0, 2.6), ("lean", -0.6, 1.6)):
            value = getattr(self, name)
            if value is not None and (not _is_number(value) or not lo <= value <= hi):
                raise ValueError(f"PersonSpec.{name} must be None or radians in [{lo}, {hi}], got {value!r}")
        if self.hands is not None and (
            len(self.hands) != 2 or not all(len(h) == 3 and all(_is_number(x) for x in h) for h in self.hands)
        ):
            raise ValueError(f"PersonSpec.hands must be None or two (x, y, z) points, got {self.hands!r}")
        if self.carry is not None and self.carry not in CARRIED:
            raise ValueError(f"PersonSpec.carry must be None or one of {CARRIED}, got {self.carry!r}")
        _check_colour("PersonSpec.skin", self.skin)
        _check_colour("PersonSpec.shoes", self.shoes)
        if self.hair is not None:
            _check_colour("PersonSpec.hair", self.hair)

    def posture(self) -> tuple[float, float, float]:
        """``(hip_flexion, knees, lean)`` with the pose's defaults filled in."""
        defaults = _POSTURE[self.pose]
        return tuple(d if v is None else float(v) for v, d in zip((self.hip_flexion, self.knees, self.lean), defaults))


# (hip_flexion, knees, lean) per pose when PersonSpec leaves them None
_POSTURE = {"standing": (0.0, 0.0, 0.0), "walking": (0.0, 0.0, 0.0), "sitting": (1.45, 1.5, 0.05), "bending": (0.35, 0.35, 0.9)}


@dataclass(frozen=True)
class Room:
    """The axis-aligned room ``[x_min, x_max] × [y_min, y_max] × [0, height]`` (metres).

    ``walls`` are the materials of the x_max, x_min, y_max, y_min walls, in that order.
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    height: float
    floor: Material
    ceiling: Material
    walls: tuple[Material, Material, Material, Material]

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether the floor point (x, y) is at least ``margin`` inside the walls."""
        return self.x_min + margin <= x <= self.x_max - margin and self.y_min + margin <= y <= self.y_max - margin


@dataclass(frozen=True)
class Light:
    """A point light at ``position`` (world, metres) with a scalar ``intensity`` and a linear RGB ``color``."""

    position: tuple[float, float, float]
    intensity: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Scene:
    """Everything :meth:`SceneRenderer.render_scene` draws; :meth:`SceneRenderer.sample_scene` makes one.

    ``parts`` are the furniture, clutter and fixtures (never people); ``tint`` is the
    lights' linear RGB colour; ``ambient`` the ambient term; ``exposure`` the exposure
    factor; ``body_grey`` the sRGB grey level of the camera body disc. ``shadow`` scales
    the strength of the floor contact shadows; ``shadow_length`` > 0 stretches each one
    away from its nearest point light (its length grows by that fraction of its size
    and its centre moves half as far; 0: round shadows under the objects).
    """

    seed: int
    room_style: str
    room: Room
    parts: tuple[Part, ...]
    people: tuple[PersonSpec, ...]
    lights: tuple[Light, ...]
    ambient: float = 0.35
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    exposure: float = 1.0
    body_grey: float = 0.2
    shadow: float = 1.0
    shadow_length: float = 0.0


@dataclass
class PersonTruth:
    """Ground truth of one pedestrian.

    ``box`` is ``(ρ, β, z=0, w, h)`` (:mod:`omnidrl.geometry`), ``foot`` the world foot
    position ``(x, y, 0)``, ``visible`` the visible fraction in [0, 1], ``height`` the
    standing height in metres, ``pose`` one of :data:`POSES`, ``heading`` the facing
    direction in radians.
    """

    box: tuple[float, float, float, float, float]
    foot: tuple[float, float, float]
    visible: float
    height: float
    pose: str
    heading: float = 0.0


@dataclass
class RenderedScene:
    """A rendered image and its ground truth.

    ``image`` is ``(3, H, W)`` uint8 RGB. With ``return_ids``, ``person_ids`` is ``(H, W)``
    int64, the index into ``people`` of the person seen at each pixel (−1: none) and
    ``depth`` ``(H, W)`` float32, the distance along each pixel's unit ray from the
    viewpoint to the first surface (inf where nothing is imaged).
    """

    image: Tensor
    people: list[PersonTruth]
    room_style: str
    seed: int
    person_ids: Tensor | None = None
    depth: Tensor | None = None


# ---------------------------------------------------------------------------- camera helpers
def synthetic_camera(
    image_size: int = 640,
    xi: float = 0.9,
    focal: float | None = None,
    height: float = 1.3,
    distortion: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
    *,
    max_elevation_deg: float = 30.0,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> UnifiedCamera:
    """A square catadioptric camera on a robot: :func:`look_down_pose` at ``height`` metres.

    The principal point is the image centre ``((size − 1) / 2, (size − 1) / 2)``. With
    ``focal=None`` the focal length (fx = fy) is chosen so that the circle of rays
    ``max_elevation_deg`` above the horizon, the mirror's outer limit, distortion
    included, just fits in the image (1.5 % margin).

    >>> cam = synthetic_camera(640)
    >>> cam.project_world(torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)).tolist()
    [319.5, 319.5]
    """
    if not isinstance(image_size, numbers.Integral) or isinstance(image_size, bool) or image_size < 16:
        raise ValueError(f"image_size must be an integer >= 16, got {image_size!r}")
    if not _is_number(xi) or xi < 0:
        raise ValueError(f"xi must be a finite number >= 0, got {xi!r}")
    if not _is_number(max_elevation_deg) or not -60 <= max_elevation_deg <= 80:
        raise ValueError(f"max_elevation_deg must be in [-60, 80], got {max_elevation_deg!r}")
    if len(distortion) != 4 or not all(_is_number(k) for k in distortion):
        raise ValueError(f"distortion must be (k1, k2, p1, p2), got {distortion!r}")
    limit = min(xi, 1 / xi) if xi > 0 else 0.0
    elev = math.radians(max_elevation_deg)
    if math.sin(elev) >= limit:
        raise ValueError(
            f"xi={xi} cannot image rays {max_elevation_deg} degrees above the horizon "
            f"(needs sin(elevation) < min(xi, 1/xi) = {limit:.3f})"
        )
    centre = (image_size - 1) / 2
    if focal is None:
        unit = UnifiedCamera.from_opencv(np.eye(3), list(distortion), xi, (image_size, image_size), dtype=torch.float64)
        phi = torch.linspace(0, 2 * math.pi, 721, dtype=torch.float64)
        theta = math.pi / 2 + elev  # polar angle from the camera z axis
        rim = torch.stack((math.sin(theta) * torch.cos(phi), math.sin(theta) * torch.sin(phi), torch.full_like(phi, math.cos(theta))), -1)
        radius = torch.linalg.vector_norm(unit.project(rim), dim=-1).max().item()
        focal = 0.985 * centre / radius
    if not _is_number(focal) or focal <= 0:
        raise ValueError(f"focal must be a positive number of pixels, got {focal!r}")
    K = [[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]]
    return UnifiedCamera.from_opencv(
        K, list(distortion), xi, (image_size, image_size), look_down_pose(height, dtype), dtype=dtype, device=device
    )


def _fov_regions(camera: UnifiedCamera, config: RenderConfig) -> tuple[Tensor, Tensor]:
    """``(imaged, body)`` bool ``(H, W)``: the mirror's field of view and the camera body disc."""
    if not isinstance(camera, CameraModel):
        raise TypeError(f"camera must be an UnifiedCamera, got {type(camera).__name__}")
    if not isinstance(config, RenderConfig):
        raise TypeError(f"config must be a RenderConfig, got {type(config).__name__}")
    rays, valid = camera.pixel_rays()
    # camera frame z of each ray: rays_world = rays_cam @ R, so rays_cam = rays_world @ R^T
    cos_polar = rays @ camera.camera_from_world[2, :3].to(rays)
    outer = -math.sin(math.radians(config.max_elevation_deg))  # cos(90° + elevation)
    inner = math.cos(math.radians(config.body_angle_deg))
    body = valid & (cos_polar >= inner)
    imaged = valid & (cos_polar < inner) & (cos_polar >= outer)
    return imaged, body


def fov_mask(camera: UnifiedCamera, config: RenderConfig = RenderConfig()) -> Tensor:
    """Bool ``(H, W)``: pixels imaged by the mirror (see the module docstring).

    A pixel is imaged when its ray is valid for the camera model and its polar angle θ
    from the mirror axis (camera z) satisfies ``body_angle_deg < θ ≤ 90° + max_elevation_deg``.
    """
    return _fov_regions(camera, config)[0]


# ---------------------------------------------------------------------------- people
def _rot(heading: float, v) -> tuple[float, float]:
    c, s = math.cos(heading), math.sin(heading)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1])


def _limb(pitch: float, roll: float) -> np.ndarray:
    """Unit direction of a hanging limb swung ``pitch`` forward and ``roll`` sideways (person frame)."""
    return np.array([math.sin(pitch) * math.cos(roll), math.sin(roll), -math.cos(pitch) * math.cos(roll)])


def _unit(v: np.ndarray, fallback=(0.0, 0.0, -1.0)) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.asarray(fallback, dtype=np.float64)


def _elbow(shoulder: np.ndarray, wrist: np.ndarray, upper: float, fore: float, bend: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-link reach: the elbow and the (reachable) wrist for a wrist target, the elbow bent towards ``bend``."""
    u = _unit(wrist - shoulder)
    reach = min(max(float(np.linalg.norm(wrist - shoulder)), abs(upper - fore) + 1e-3), upper + fore - 1e-4)
    along = (upper * upper - fore * fore + reach * reach) / (2 * reach)
    w = _unit(bend - (bend @ u) * u, (0.0, 0.0, -1.0))
    return shoulder + along * u + math.sqrt(max(upper * upper - along * along, 0.0)) * w, shoulder + reach * u


def _tilt(point, pivot: np.ndarray, lean: float) -> np.ndarray:
    """``point`` turned by ``lean`` about the y axis through ``pivot`` (its z axis towards +x)."""
    p = np.asarray(point, dtype=np.float64)
    if lean == 0.0:
        return p
    c, s = math.cos(lean), math.sin(lean)
    rx, rz = p[0] - pivot[0], p[2] - pivot[2]
    return np.array([pivot[0] + c * rx + s * rz, p[1], pivot[2] + c * rz - s * rx])


def _body(person: PersonSpec) -> tuple[list[tuple[str, list[float], Material]], float, dict[str, np.ndarray]]:
    """A person's primitives in the person frame before the lift (x forward, y left, z up,
    origin between the feet), the lift that puts the lowest point 3 mm above the floor, and
    key points of the lifted body: ``hip`` (between the hip joints) and ``thigh_radius``."""
    legs = person.legs
    H = (person.height - _FLOOR_LIFT) / (1.0 + 0.48 * (legs - 1.0))  # longer legs: the same standing height
    dz = 0.48 * H * (legs - 1.0)  # the upper body's rise over the default proportions
    b, hd, sh, hp, belly = person.build, person.head, person.shoulders, person.hips, person.belly
    flexion, knees, lean = person.posture()
    skin = Material(person.skin)
    shirt, trousers = person.shirt, person.trousers
    shoes = Material(person.shoes)
    local: list[tuple[str, list[float], Material]] = []  # box/ellipsoid yaw relative to heading
    pivot = np.array([0.0, 0.0, 0.525 * H + dz])  # the upper body leans about the hips

    def ellipsoid(c, r, mat, upper=True):
        c = _tilt(c, pivot, lean) if upper else np.asarray(c, dtype=np.float64)
        if upper and lean != 0.0:
            local.append(("tilted_ellipsoid", [*c, *r, 0.0, lean], mat))
        else:
            local.append(("ellipsoid", [*c, *r, 0.0], mat))

    def capsule(a, bb, r, mat, upper=False):
        if upper:
            a, bb = _tilt(a, pivot, lean), _tilt(bb, pivot, lean)
        local.append(("capsule", [*a, *bb, r], mat))

    def box(c, half, mat, upper=True):
        if upper and lean != 0.0:  # a leaning box becomes the ellipsoid through its face centres
            ellipsoid(c, half, mat)
        else:
            local.append(("box", [*_tilt(c, pivot, lean if upper else 0.0), *half, 0.0], mat))

    # legs first (the lowest point sets the lift), emitted after the upper body
    walking = person.pose == "walking"
    swing = person.stride * math.sin(person.phase) if walking else 0.0
    legs_at = []
    for side in (1.0, -1.0):  # left (+y), right (-y)
        leg = side * swing + flexion
        flex = 0.45 * person.stride * (1 - math.cos(person.phase + (0.0 if side > 0 else math.pi))) if walking else 0.0
        spread = side * 0.03 if flexion < 0.5 else side * 0.12  # a sitting person's knees part
        hip = np.array([0.0, side * 0.047 * H * b * hp, 0.525 * H + dz])
        knee = hip + 0.24 * H * legs * _limb(leg, spread)
        ankle = knee + 0.24 * H * legs * _limb(leg - flex - knees, side * 0.01)
        shoe = [ankle[0] + 0.033 * H, ankle[1], ankle[2] - 0.0225 * H, 0.072 * H, 0.027 * H, 0.0225 * H, 0.0]
        legs_at.append((hip, knee, ankle, shoe))
    thigh_r = 0.038 * H * b
    lowest = min(min(_part_bottom("capsule", [*k, *a, 0.03 * H]), _part_bottom("box", s)) for _, k, a, s in legs_at)
    lift = _FLOOR_LIFT - lowest
    # sitting and bending bodies are moved over their feet (standing and walking ones stand on the hips' vertical)
    shift = -0.5 * (legs_at[0][2][0] + legs_at[1][2][0]) if person.pose in ("sitting", "bending") else 0.0
    to_frame = np.array([shift, 0.0, lift])

    def target(p):  # a point of the person frame in construction coordinates
        return np.asarray(p, dtype=np.float64) - to_frame

    # head, hair, neck, torso
    head_r = (0.058 * H * hd, 0.047 * H * hd, 0.067 * H * hd)
    head_top = (H if person.hair is None else H - 0.004 * H) + dz  # hair, when present, is the top
    ellipsoid((0.006 * H, 0.0, head_top - head_r[2]), head_r, skin)
    hr = None
    if person.hair is not None:
        hair = Material(person.hair, tuple(0.8 * c for c in person.hair), "speckle", 0.01)
        if person.long_hair:
            hr = (0.06 * H * hd, 0.054 * H * hd, 0.09 * H * hd)
            hair_c = (-0.016 * H, 0.0, H - hr[2] + dz)
        else:
            hr = (0.058 * H * hd, 0.05 * H * hd, 0.064 * H * hd)
            hair_c = (-0.013 * H, 0.0, H - hr[2] + dz)
        ellipsoid(hair_c, hr, hair)
    capsule((0.0, 0.0, 0.79 * H + dz), (0.003 * H, 0.0, 0.862 * H + dz), 0.024 * H, skin, upper=True)
    ellipsoid((0.0, 0.0, 0.675 * H + dz), (0.066 * H * b * belly, 0.098 * H * b * sh, 0.145 * H), shirt)
    capsule((0.0, -0.082 * H * b * sh, 0.792 * H + dz), (0.0, 0.082 * H * b * sh, 0.792 * H + dz), 0.042 * H * b, shirt, upper=True)
    ellipsoid((0.0, 0.0, 0.54 * H + dz), (0.062 * H * b * hp, 0.092 * H * b * hp, 0.068 * H), trousers, upper=False)
    if person.backpack is not None:
        box((-0.1 * H * b * belly, 0.0, 0.67 * H + dz), (0.045 * H, 0.075 * H * b, 0.1 * H), person.backpack)

    # where the hands go: the given points, the carried object, the lap
    front = 0.066 * H * b * belly  # the torso's depth in front of the spine
    carried = []  # (kind, centre, half extents) of a held object, construction frame
    hands = None if person.hands is None else [target(h) for h in person.hands]
    if person.carry == "box":
        half = (0.09 * H, 0.13 * H, 0.09 * H)
        centre = np.array([front + half[0] + 0.03 * H, 0.0, 0.5 * H + dz])
        carried.append(("box", centre, half))
        hands = hands or [centre + (0.0, s * (half[1] + 0.012 * H), 0.0) for s in (1.0, -1.0)]
    elif person.carry == "laptop":
        half = (0.07 * H, 0.1 * H, 0.008 * H)
        centre = np.array([front + half[0] + 0.06 * H, 0.0, 0.58 * H + dz])
        carried.append(("box", centre, half))
        hands = hands or [centre + (0.35 * half[0], s * 0.8 * half[1], -half[2] - 0.012 * H) for s in (1.0, -1.0)]
    if hands is None and person.pose == "sitting":  # on the lap, over the thighs
        hands = [0.45 * h + 0.55 * k + (0.0, -0.3 * s * 0.047 * H, thigh_r + 0.015 * H)
                 for (h, k, _, _), s in zip(legs_at, (1.0, -1.0))]

    hand_points = []
    for k, side in enumerate((1.0, -1.0)):
        hip, knee, ankle, shoe = legs_at[k]
        leg = side * swing + flexion
        capsule(hip, knee, thigh_r, trousers)
        capsule(knee, ankle, 0.03 * H, skin if person.shorts else trousers)
        local.append(("box", shoe, shoes))
        # arms: upper arm, forearm, hand
        shoulder = _tilt((0.0, side * 0.108 * H * b * sh, 0.79 * H + dz), pivot, lean)
        if hands is None:
            arm = -0.8 * (side * swing) if walking else 0.04
            elbow_flex = person.elbows[k]
            elbow = shoulder + 0.172 * H * _limb(arm, side * 0.09)
            wrist = elbow + 0.15 * H * _limb(arm + elbow_flex, side * 0.05)
            hand = wrist + 0.03 * H * _limb(arm + elbow_flex, side * 0.05)
        else:
            elbow, wrist = _elbow(shoulder, hands[k], 0.172 * H, 0.15 * H, np.array([-0.3, side * 0.8, -0.5]))
            hand = wrist + 0.03 * H * _unit(wrist - elbow)
        capsule(shoulder, elbow, 0.026 * H * b, shirt)
        capsule(elbow, wrist, 0.021 * H, shirt if person.long_sleeves else skin)
        local.append(("ellipsoid", [*hand, 0.016 * H, 0.011 * H, 0.026 * H, 0.0], skin))
        hand_points.append(hand)

    # clothes and things beyond the default body
    if person.skirt is not None:
        local.append(("cylinder", [0.0, 0.0, 0.105 * H * b * hp, 0.33 * H + dz, 0.565 * H + dz], person.skirt))
    if person.headwear is not None:
        cap = hr or head_r
        ellipsoid((0.0, 0.0, H + dz - 0.55 * cap[2]), (1.08 * cap[0], 1.1 * cap[1], 0.62 * cap[2]), person.headwear)
        box((0.006 * H + 0.95 * head_r[0] + 0.03 * H, 0.0, H + dz - 0.5 * cap[2]), (0.035 * H, 0.045 * H * hd, 0.004 * H), person.headwear)
    for kind, centre, half in carried:
        box(centre, half, person.carry_material, upper=False)
    if person.carry == "shoulder_bag":
        side = 1.0 if person.phase < math.pi else -1.0
        y = side * (0.108 * H * b * sh + 0.05 * H)
        box((-0.02 * H, y, 0.5 * H + dz), (0.045 * H, 0.02 * H, 0.04 * H), person.carry_material)
        capsule((0.0, side * 0.09 * H * b * sh, 0.835 * H + dz), (-0.02 * H, y, 0.54 * H + dz), 0.005 * H, person.carry_material, upper=True)
    elif person.carry == "handbag":
        hand = hand_points[1]
        box(hand - (0.0, 0.0, 0.075 * H), (0.05 * H, 0.018 * H, 0.04 * H), person.carry_material, upper=False)
    if shift:
        for kind, p, _ in local:
            p[0] += shift
            if kind == "capsule":
                p[3] += shift
    return local, lift, {"hip": 0.5 * (legs_at[0][0] + legs_at[1][0]) + to_frame, "thigh_radius": np.array([thigh_r])}


def person_parts(person: PersonSpec) -> list[Part]:
    """The primitives of a pedestrian, in world coordinates, lowest point 3 mm above the floor.

    Built in the person frame (x forward, y left, z up, origin on the floor between the
    feet) from proportions of the height, then turned by ``heading`` and moved to
    ``foot``. A standing person's head top is exactly at ``height``; walking lowers it,
    sitting and bending lower it more (the feet rest on the floor, the upper body leans
    about the hips). The default body has 18–19 primitives in a fixed order (head, hair,
    neck, torso, shoulders, pelvis, backpack, then per side thigh, shin, foot, upper arm,
    forearm, hand); a skirt, a cap and carried things come after them.
    """
    if not isinstance(person, PersonSpec):
        raise TypeError(f"person must be a PersonSpec, got {type(person).__name__}")
    local, lift, _ = _body(person)
    fx, fy = person.foot
    parts = []
    for kind, p, mat in local:
        if kind == "capsule":
            a, c = _rot(person.heading, p[0:2]), _rot(person.heading, p[3:5])
            params = (fx + a[0], fy + a[1], p[2] + lift, fx + c[0], fy + c[1], p[5] + lift, p[6])
        elif kind == "cylinder":
            c = _rot(person.heading, p[0:2])
            params = (fx + c[0], fy + c[1], p[2], p[3] + lift, p[4] + lift)
        else:
            c = _rot(person.heading, p[0:2])
            params = (fx + c[0], fy + c[1], p[2] + lift, p[3], p[4], p[5], person.heading + p[6], *p[7:])
        parts.append(Part(kind, tuple(float(x) for x in params), mat))
    return parts


def _part_bottom(kind: str, p) -> float:
    if kind in ("box", "ellipsoid"):
        return p[2] - p[5]
    if kind == "capsule":
        return min(p[2], p[5]) - p[6]
    if kind == "tilted_ellipsoid":  # the z row of R = Rz(yaw) Ry(pitch) is (-sin pitch, 0, cos pitch)
        return p[2] - math.hypot(p[3] * math.sin(p[7]), p[5] * math.cos(p[7]))
    return p[3]


def _tilted_frames(p: np.ndarray) -> np.ndarray:
    """Rotations ``R = Rz(yaw) Ry(pitch)`` (n, 3, 3), part frame to world, of tilted ellipsoid parameters (n, 8)."""
    cy, sy, cp, sp = np.cos(p[:, 6]), np.sin(p[:, 6]), np.cos(p[:, 7]), np.sin(p[:, 7])
    zero = np.zeros_like(cy)
    return np.stack((np.stack((cy * cp, -sy, cy * sp), -1), np.stack((sy * cp, cy, sy * sp), -1), np.stack((-sp, zero, cp), -1)), -2)


def _unit_sphere(lat: int = 12, lon: int = 24) -> np.ndarray:
    theta = (np.arange(lat) + 0.5) / lat * np.pi
    phi = np.arange(lon) / lon * 2 * np.pi
    t, f = np.meshgrid(theta, phi, indexing="ij")
    pts = np.stack((np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)), -1).reshape(-1, 3)
    return np.concatenate((pts, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]))


_SPHERE = _unit_sphere()  # sampling error r (1 - cos 7.5°) < 0.009 r, far below the box margin
_CIRCLE = np.stack((np.cos(np.arange(48) / 48 * 2 * np.pi), np.sin(np.arange(48) / 48 * 2 * np.pi)), -1)
_CORNERS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)


class _Hull:
    """Points generating a set of parts' convex hulls, and the exact support along a direction."""

    def __init__(self, parts: Sequence[Part]) -> None:
        by_kind = {k: np.array([p.params for p in parts if p.kind == k], dtype=np.float64).reshape(-1, _PARAM_COUNT[k]) for k in PART_KINDS}
        pts = []
        for kind in ("box", "ellipsoid"):
            p = by_kind[kind]
            local = (_CORNERS if kind == "box" else _SPHERE)[None] * p[:, None, 3:6]  # (n, k, 3)
            c, s = np.cos(p[:, 6:7]), np.sin(p[:, 6:7])
            x = c * local[..., 0] - s * local[..., 1] + p[:, 0:1]
            y = s * local[..., 0] + c * local[..., 1] + p[:, 1:2]
            pts.append(np.stack((x, y, local[..., 2] + p[:, 2:3]), -1).reshape(-1, 3))
        tilt = by_kind["tilted_ellipsoid"]
        self.tilt_frames = _tilted_frames(tilt)
        pts.append((tilt[:, None, 0:3] + np.einsum("nij,knj->nki", self.tilt_frames, _SPHERE[:, None] * tilt[None, :, 3:6])).reshape(-1, 3))
        cap = by_kind["capsule"]
        for ends in (cap[:, 0:3], cap[:, 3:6]):  # a capsule is the hull of its two end spheres
            pts.append((ends[:, None] + cap[:, None, 6:7] * _SPHERE[None]).reshape(-1, 3))
        cyl = by_kind["cylinder"]
        rim = cyl[:, None, 0:2] + cyl[:, None, 2:3] * _CIRCLE[None]  # (n, 48, 2)
        for z in (cyl[:, 3], cyl[:, 4]):
            pts.append(np.concatenate((rim, np.broadcast_to(z[:, None, None], rim.shape[:2] + (1,))), -1).reshape(-1, 3))
        self.points = np.concatenate(pts)
        self.corners = pts[0]
        self.by_kind = by_kind

    def min_along(self, n: np.ndarray) -> float:
        """Exact ``min x · n`` over the parts for a horizontal unit vector ``n`` (3,)."""
        k = self.by_kind
        values = [self.corners @ n]
        e = k["ellipsoid"]
        local = np.stack((np.cos(e[:, 6]) * n[0] + np.sin(e[:, 6]) * n[1], -np.sin(e[:, 6]) * n[0] + np.cos(e[:, 6]) * n[1],
                          np.full(len(e), n[2])), 1)  # n in each ellipsoid's frame
        values.append(e[:, 0:3] @ n - np.linalg.norm(local * e[:, 3:6], axis=1))
        t = k["tilted_ellipsoid"]
        values.append(t[:, 0:3] @ n - np.linalg.norm((self.tilt_frames.transpose(0, 2, 1) @ n) * t[:, 3:6], axis=1))
        c = k["capsule"]
        values.append(np.minimum(c[:, 0:3] @ n, c[:, 3:6] @ n) - c[:, 6])
        y = k["cylinder"]
        values.append(y[:, 0:2] @ n[:2] - y[:, 2] * math.hypot(n[0], n[1]))
        return float(min(v.min() for v in values if len(v)))


def person_box(parts: Sequence[Part], viewpoint, margin: float = 0.01, iterations: int = 3) -> tuple[float, float, float, float, float]:
    """The tight cylindrical box ``(ρ, β, 0, w, h)`` of a body seen from ``viewpoint`` (3,).

    Implements the rule of the module docstring: the box plane faces the Z axis at the
    body's front, β centres the body's projection on it, ``margin`` metres are added to
    each side and to the top. Raises ValueError when the viewpoint is not in front of
    the body's plane (a body around or behind the camera axis).
    """
    if len(parts) == 0:
        raise ValueError("parts must hold at least one Part")
    c = np.asarray(torch.as_tensor(viewpoint).detach().cpu(), dtype=np.float64).reshape(3)
    hull = _Hull(parts)
    pts = hull.points
    beta = math.atan2(pts[:, 1].mean(), pts[:, 0].mean())
    for step in range(iterations + 1):
        n = np.array([math.cos(beta), math.sin(beta), 0.0])
        tangent = np.array([-math.sin(beta), math.cos(beta), 0.0])
        rho = hull.min_along(n)
        cn = float(c @ n)
        depth = pts @ n - cn
        if rho - cn <= 1e-6 or (depth <= 0).any():
            raise ValueError(f"the viewpoint {c.tolist()} is not in front of the body (plane rho={rho:.3f} at beta={beta:.3f})")
        q = c + ((rho - cn) / depth)[:, None] * (pts - c)
        u = q @ tangent
        if step < iterations:
            beta += math.atan2((u.max() + u.min()) / 2, rho)
    w = 2 * float(np.abs(u).max()) + 2 * margin
    h = float(q[:, 2].max()) + margin
    return (float(rho), float(math.atan2(math.sin(beta), math.cos(beta))), 0.0, w, h)


# ---------------------------------------------------------------------------- scene sampling
_SKIN = ((0.96, 0.84, 0.74), (0.93, 0.76, 0.63), (0.86, 0.66, 0.52), (0.76, 0.56, 0.42),
         (0.63, 0.45, 0.32), (0.49, 0.33, 0.23), (0.36, 0.24, 0.17))
_HAIR = ((0.06, 0.05, 0.05), (0.18, 0.12, 0.08), (0.35, 0.23, 0.14), (0.72, 0.60, 0.40),
         (0.58, 0.56, 0.55), (0.50, 0.22, 0.10))
_TROUSERS = ((0.16, 0.22, 0.38), (0.24, 0.32, 0.50), (0.08, 0.08, 0.09), (0.35, 0.35, 0.37),
             (0.58, 0.51, 0.37), (0.30, 0.22, 0.15))
_SHOES = ((0.06, 0.06, 0.06), (0.88, 0.88, 0.88), (0.30, 0.20, 0.12), (0.20, 0.20, 0.26))
_WOOD = ((0.55, 0.38, 0.22), (0.70, 0.52, 0.33), (0.42, 0.28, 0.17), (0.80, 0.66, 0.47))
_METAL = ((0.55, 0.57, 0.60), (0.75, 0.76, 0.78), (0.30, 0.32, 0.35), (0.42, 0.50, 0.58))


def _clip(c) -> tuple[float, float, float]:
    return tuple(float(min(max(x, 0.0), 1.0)) for x in c)


def _scaled(c, k: float) -> tuple[float, float, float]:
    return _clip(tuple(k * x for x in c))


def _jitter(rng, c, amount: float = 0.04) -> tuple[float, float, float]:
    return _clip(np.asarray(c) * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, amount / 3, 3))


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


def _random_colour(rng, neutral: float = 0.3, sat=(0.3, 0.9), val=(0.25, 0.9)) -> tuple[float, float, float]:
    if rng.random() < neutral:
        return _clip((rng.uniform(0.08, 0.92),) * 3)
    return _clip(colorsys.hsv_to_rgb(rng.random(), rng.uniform(*sat), rng.uniform(*val)))


def _sample_person(rng, config: RenderConfig, foot: tuple[float, float]) -> PersonSpec:
    walking = rng.random() < config.walking_fraction
    elbows = tuple(float(x) for x in rng.uniform(0.05, 0.4, 2))
    if not walking and rng.random() < 0.25:  # holding a phone or a cup
        elbows = (elbows[0], float(rng.uniform(1.2, 1.6)))
    shirt_c = _random_colour(rng)
    pattern = _pick(rng, ("solid",) * 5 + ("stripes",) * 2 + ("checks", "checks", "speckle"))
    shirt = Material(shirt_c, _random_colour(rng) if pattern != "speckle" else _scaled(shirt_c, 0.7), pattern,
                     float(rng.uniform(0.05, 0.1)) if pattern != "speckle" else 0.015)
    trouser_c = _jitter(rng, _pick(rng, _TROUSERS)) if rng.random() < 0.85 else _random_colour(rng)
    trousers = Material(trouser_c, _scaled(trouser_c, 0.85), "speckle", 0.02)
    return PersonSpec(
        foot=(float(foot[0]), float(foot[1])),
        height=float(rng.uniform(*config.person_height)),
        heading=float(rng.uniform(-math.pi, math.pi)),
        pose="walking" if walking else "standing",
        phase=float(rng.uniform(0, 2 * math.pi)),
        stride=float(rng.uniform(0.25, 0.45)),
        elbows=elbows,
        build=float(rng.uniform(0.88, 1.15)),
        skin=_jitter(rng, _pick(rng, _SKIN), 0.03),
        hair=None if rng.random() < 0.1 else _jitter(rng, _pick(rng, _HAIR), 0.05),
        long_hair=bool(rng.random() < 0.3),
        shirt=shirt,
        trousers=trousers,
        shoes=_pick(rng, _SHOES),
        long_sleeves=bool(rng.random() < 0.6),
        shorts=bool(rng.random() < 0.1),
        backpack=Material(_random_colour(rng, 0.5, val=(0.1, 0.6))) if rng.random() < 0.15 else None,
    )


def _sample_room(rng, style: str) -> Room:
    if style in ("meeting", "canteen"):
        return _sample_hall(rng, style)
    if style == "corridor":
        width, length = rng.uniform(4.0, 5.0), rng.uniform(16.0, 20.0)
        sx, sy = (length, width) if rng.random() < 0.5 else (width, length)
        off = (rng.uniform(-2.0, 2.0), rng.uniform(-0.4, 0.4)) if sx > sy else (rng.uniform(-0.4, 0.4), rng.uniform(-2.0, 2.0))
        height = rng.uniform(2.6, 3.0)
    else:
        lo, hi = (10.0, 12.0) if style == "lab" else (9.8, 11.5)
        sx, sy = rng.uniform(lo, hi, 2)
        off = rng.uniform(-0.5, 0.5, 2)
        height = rng.uniform(3.0, 3.4) if style == "lab" else rng.uniform(2.6, 3.0)
    if style == "lab":
        if rng.random() < 0.6:
            c = _jitter(rng, _pick(rng, ((0.78, 0.78, 0.76), (0.80, 0.76, 0.68), (0.70, 0.74, 0.72))))
            floor = Material(c, _scaled(c, 0.6), "tiles", float(rng.uniform(0.45, 0.62)))
        else:
            c = _jitter(rng, _pick(rng, ((0.50, 0.55, 0.52), (0.55, 0.55, 0.58), (0.62, 0.58, 0.50))))
            floor = Material(c, _scaled(c, 0.8), "speckle", 0.03)
        wall = _jitter(rng, (0.90, 0.90, 0.88), 0.03)
        walls = [Material(wall, (0.35, 0.36, 0.38), "skirting", 0.1)] * 4
    elif style == "office":
        if rng.random() < 0.6:
            c = _jitter(rng, _pick(rng, ((0.42, 0.45, 0.52), (0.48, 0.40, 0.34), (0.45, 0.50, 0.44), (0.55, 0.52, 0.48))))
            floor = Material(c, _scaled(c, 0.72), "speckle", float(rng.uniform(0.02, 0.04)))
        else:
            c = _jitter(rng, _pick(rng, _WOOD))
            floor = Material(c, _scaled(c, 0.6), "planks", float(rng.uniform(0.14, 0.2)))
        wall = _jitter(rng, _pick(rng, ((0.92, 0.88, 0.78), (0.85, 0.90, 0.85), (0.84, 0.88, 0.93), (0.93, 0.92, 0.90))), 0.03)
        skirt = _pick(rng, ((0.95, 0.95, 0.95), _pick(rng, _WOOD)))
        walls = [Material(wall, skirt, "skirting", 0.1)] * 4
        if rng.random() < 0.35:
            accent = _random_colour(rng, 0.0, sat=(0.2, 0.6), val=(0.5, 0.85))
            walls[int(rng.integers(4))] = Material(accent, skirt, "skirting", 0.1)
    else:
        c = _jitter(rng, _pick(rng, ((0.75, 0.75, 0.72), (0.70, 0.66, 0.60), (0.62, 0.66, 0.70))))
        if rng.random() < 0.5:
            floor = Material(c, _scaled(c, 0.7), "checks", float(rng.uniform(0.4, 0.6)))
        else:
            floor = Material(c, _scaled(c, 0.65), "tiles", float(rng.uniform(0.3, 0.4)))
        wall = _jitter(rng, _pick(rng, ((0.88, 0.86, 0.80), (0.80, 0.86, 0.88), (0.90, 0.90, 0.90))), 0.03)
        walls = [Material(wall, (0.25, 0.25, 0.28), "skirting", 0.12)] * 4
    if style == "corridor":
        ceiling = Material(_jitter(rng, (0.88, 0.88, 0.86), 0.02))
    else:
        cc = _jitter(rng, (0.90, 0.90, 0.88), 0.02)
        ceiling = Material(cc, _scaled(cc, 0.7), "tiles", 0.6)
    return Room(
        x_min=float(-sx / 2 + off[0]), x_max=float(sx / 2 + off[0]),
        y_min=float(-sy / 2 + off[1]), y_max=float(sy / 2 + off[1]),
        height=float(height), floor=floor, ceiling=ceiling, walls=tuple(walls),
    )


def _sample_hall(rng, style: str) -> Room:
    """A meeting room (5–9 m, carpet or wood, painted walls) or a canteen (8–13 m, tiles)."""
    lo, hi = (5.0, 9.0) if style == "meeting" else (8.0, 13.0)
    sx, sy = rng.uniform(lo, hi, 2)
    off = rng.uniform(-0.2, 0.2, 2) * (sx, sy)
    height = rng.uniform(2.6, 3.0) if style == "meeting" else rng.uniform(2.8, 3.6)
    if style == "meeting":
        c = _jitter(rng, _pick(rng, ((0.35, 0.38, 0.45), (0.45, 0.40, 0.36), (0.30, 0.33, 0.30), (0.5, 0.5, 0.52))), 0.08)
        floor = Material(c, _scaled(c, 0.75), "speckle", float(rng.uniform(0.01, 0.03))) if rng.random() < 0.65 else \
            Material(_jitter(rng, _pick(rng, _WOOD)), None, "planks", float(rng.uniform(0.12, 0.2)))
        if floor.color2 is None:
            floor = dataclasses.replace(floor, color2=_scaled(floor.color, 0.6))
    else:
        c = _jitter(rng, _pick(rng, ((0.8, 0.8, 0.78), (0.72, 0.62, 0.5), (0.6, 0.6, 0.62), (0.85, 0.8, 0.7))), 0.05)
        floor = Material(c, _scaled(c, rng.uniform(0.5, 0.8)), _pick(rng, ("tiles", "checks")), float(rng.uniform(0.3, 0.6)))
    wall = _random_colour(rng, 0.4, sat=(0.05, 0.35), val=(0.7, 0.95))
    skirt = _pick(rng, ((0.95, 0.95, 0.95), (0.3, 0.3, 0.32), _pick(rng, _WOOD)))
    if style == "canteen" and rng.random() < 0.5:
        walls = [Material(wall, _scaled(wall, 0.8), "tiles", float(rng.uniform(0.1, 0.3)))] * 4
    else:
        walls = [Material(wall, skirt, "skirting", 0.1)] * 4
    cc = _jitter(rng, (0.90, 0.90, 0.88), 0.02)
    ceiling = Material(cc, _scaled(cc, 0.7), "tiles", 0.6) if rng.random() < 0.7 else Material(cc)
    return Room(
        x_min=float(-sx / 2 + off[0]), x_max=float(sx / 2 + off[0]),
        y_min=float(-sy / 2 + off[1]), y_max=float(sy / 2 + off[1]),
        height=float(height), floor=floor, ceiling=ceiling, walls=tuple(walls),
    )


def _sample_people(rng, config: RenderConfig, room: Room) -> list[PersonSpec]:
    count = int(rng.integers(config.num_people[0], config.num_people[1] + 1))
    feet: list[tuple[float, float]] = []
    for _ in range(count):
        for _attempt in range(2000):
            rho = rng.uniform(*config.person_rho)
            beta = rng.uniform(-math.pi, math.pi)
            x, y = rho * math.cos(beta), rho * math.sin(beta)
            if room.contains(x, y, 0.5) and all(math.hypot(x - a, y - b) > 0.75 for a, b in feet):
                feet.append((x, y))
                break
        else:
            raise RuntimeError(
                f"could not place {count} people at rho {config.person_rho} in a {room.x_max - room.x_min:.1f} x "
                f"{room.y_max - room.y_min:.1f} m room; lower RenderConfig.num_people or person_rho"
            )
    return [_sample_person(rng, config, f) for f in feet]


class _Piece:
    """Parts of one furniture piece, placed in a local frame at (x, y) turned by yaw."""

    def __init__(self, x: float, y: float, yaw: float) -> None:
        self.x, self.y, self.yaw = x, y, yaw
        self.parts: list[Part] = []

    def at(self, lx: float, ly: float) -> tuple[float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (self.x + c * lx - s * ly, self.y + s * lx + c * ly)

    def box(self, lx, ly, z0, z1, hx, hy, mat, dyaw=0.0) -> None:
        cx, cy = self.at(lx, ly)
        self.parts.append(Part("box", (cx, cy, (z0 + z1) / 2, hx, hy, (z1 - z0) / 2, self.yaw + dyaw), mat))

    def cylinder(self, lx, ly, r, z0, z1, mat) -> None:
        cx, cy = self.at(lx, ly)
        self.parts.append(Part("cylinder", (cx, cy, r, z0, z1), mat))

    def ellipsoid(self, lx, ly, z, rx, ry, rz, mat) -> None:
        cx, cy = self.at(lx, ly)
        self.parts.append(Part("ellipsoid", (cx, cy, z, rx, ry, rz, self.yaw), mat))

    def capsule(self, a, b, r, mat) -> None:
        ax, ay = self.at(a[0], a[1])
        bx, by = self.at(b[0], b[1])
        self.parts.append(Part("capsule", (ax, ay, a[2], bx, by, b[2], r), mat))


class _Layout:
    """Free floor and wall space: keeps furniture off people, the robot and each other."""

    # walls: (along axis, fixed coordinate, inward normal, yaw turning local +y inward)
    def __init__(self, rng, room: Room, people: Sequence[PersonSpec], keep_clear: float = 0.85) -> None:
        self.rng, self.room, self.keep_clear = rng, room, keep_clear
        self.feet = [p.foot for p in people]
        self.circles: list[tuple[float, float, float]] = []
        self.tops: list[tuple[_Piece, float, float, float]] = []  # table tops: piece, half width, half depth, height
        self.spans: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}
        r = room
        self.walls = (
            ((r.y_min, r.y_max), lambda s, d: (r.x_max - d, s), math.pi / 2),
            ((r.y_min, r.y_max), lambda s, d: (r.x_min + d, s), -math.pi / 2),
            ((r.x_min, r.x_max), lambda s, d: (s, r.y_max - d), math.pi),
            ((r.x_min, r.x_max), lambda s, d: (s, r.y_min + d), 0.0),
        )

    def _free(self, x: float, y: float, radius: float) -> bool:
        if math.hypot(x, y) - radius < self.keep_clear:  # the robot and the camera body
            return False
        if any(math.hypot(x - a, y - b) < radius + 0.45 for a, b in self.feet):
            return False
        return all(math.hypot(x - a, y - b) > 0.85 * (radius + rr) for a, b, rr in self.circles)

    def wall(self, width: float, depth: float, walls: Sequence[int] = (0, 1, 2, 3), floor: bool = True, tries: int = 25):
        """A ``_Piece`` backed against a wall (local +y into the room), or None."""
        for _ in range(tries):
            k = int(walls[int(self.rng.integers(len(walls)))])
            (lo, hi), point, yaw = self.walls[k]
            if hi - lo < width + 0.6:
                continue
            s = self.rng.uniform(lo + width / 2 + 0.3, hi - width / 2 - 0.3)
            if any(s + width / 2 + 0.1 > a and s - width / 2 - 0.1 < b for a, b in self.spans[k]):
                continue
            x, y = point(s, depth / 2 + 0.01)
            radius = math.hypot(width, depth) / 2
            if floor and not self._free(x, y, radius):
                continue
            self.spans[k].append((s - width / 2, s + width / 2))
            if floor:
                self.circles.append((x, y, radius))
            return _Piece(x, y, yaw)
        return None

    def floor(self, radius: float, aligned: bool = True, tries: int = 30):
        """A free-standing ``_Piece`` of bounding radius ``radius``, or None."""
        r = self.room
        for _ in range(tries):
            x = self.rng.uniform(r.x_min + radius + 0.05, r.x_max - radius - 0.05)
            y = self.rng.uniform(r.y_min + radius + 0.05, r.y_max - radius - 0.05)
            if not self._free(x, y, radius):
                continue
            self.circles.append((x, y, radius))
            if aligned:
                yaw = float(self.rng.integers(4)) * math.pi / 2 + self.rng.normal(0, 0.05)
            else:
                yaw = self.rng.uniform(-math.pi, math.pi)
            return _Piece(x, y, yaw)
        return None


def _table(rng, lay: _Layout, wood: bool) -> list[Part]:
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.9), rng.uniform(0.72, 0.9)
    pc = lay.floor(math.hypot(w, d) / 2)
    if pc is None:
        return []
    return _table_parts(rng, lay, pc, w, d, h, wood)


def _table_parts(rng, lay: _Layout, pc: _Piece, w: float, d: float, h: float, wood: bool, monitor: bool = True) -> list[Part]:
    """A ``w`` × ``d`` table ``h`` high (top, four legs, maybe a monitor and a few things); its top joins ``lay.tops``."""
    top_c = _jitter(rng, _pick(rng, _WOOD)) if wood else _jitter(rng, _pick(rng, ((0.85, 0.85, 0.83), (0.6, 0.62, 0.6), (0.3, 0.3, 0.32))))
    top = Material(top_c, _scaled(top_c, 0.7), "planks" if wood else "solid", 0.12)
    legs = Material(_pick(rng, _METAL))
    pc.box(0, 0, h - 0.04, h, w / 2, d / 2, top)
    lay.tops.append((pc, w / 2, d / 2, h))
    for sx in (-1, 1):
        for sy in (-1, 1):
            pc.cylinder(sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), 0.025, 0.0, h - 0.04, legs)
    if not monitor:
        return pc.parts
    if rng.random() < 0.6:  # a monitor
        lx = rng.uniform(-w / 4, w / 4)
        pc.cylinder(lx, -d / 4, 0.02, h, h + 0.12, Material((0.1, 0.1, 0.1)))
        screen = Material((0.25, 0.35, 0.5), (0.8, 0.8, 0.8), "mosaic", 0.06, emission=0.6) if rng.random() < 0.6 else Material((0.05, 0.05, 0.06))
        pc.box(lx, -d / 4, h + 0.1, h + 0.42, 0.26, 0.02, screen)
    for _ in range(int(rng.integers(0, 3))):  # papers, boxes, mugs
        lx, ly = rng.uniform(-w / 2 + 0.15, w / 2 - 0.15), rng.uniform(0, d / 2 - 0.1)
        kind = rng.integers(3)
        if kind == 0:
            pc.box(lx, ly, h, h + 0.01, 0.11, 0.15, Material((0.95, 0.95, 0.93)), rng.normal(0, 0.3))
        elif kind == 1:
            s = rng.uniform(0.08, 0.2)
            pc.box(lx, ly, h, h + 2 * s, s, s * rng.uniform(0.7, 1.3), Material(_random_colour(rng)), rng.normal(0, 0.3))
        else:
            pc.cylinder(lx, ly, 0.04, h, h + 0.1, Material(_random_colour(rng)))
    return pc.parts


def _chair(rng, lay: _Layout) -> list[Part]:
    pc = lay.floor(0.35, aligned=False)
    if pc is None:
        return []
    c = _random_colour(rng, 0.6, val=(0.1, 0.6))
    mat, dark = Material(c, _scaled(c, 0.8), "speckle", 0.02), Material((0.12, 0.12, 0.13))
    return _chair_parts(pc, mat, dark, (0.42, 0.48), (0.55, 0.95), 0.3)


def _chair_parts(pc: _Piece, mat: Material, dark: Material, seat, back, base: float | None) -> list[Part]:
    """A chair facing local +y: seat (z0, z1), backrest (z0, z1) behind it, on a pedestal
    with a round foot of radius ``base``, or on four legs (``base`` None)."""
    pc.box(0, 0, seat[0], seat[1], 0.23, 0.23, mat)
    pc.box(0, -0.21, back[0], back[1], 0.22, 0.025, mat)
    if base is None:
        for sx in (-1, 1):
            for sy in (-1, 1):
                pc.cylinder(sx * 0.2, sy * 0.2, 0.018, 0.0, seat[0], dark)
        for sx in (-1, 1):  # the backrest's posts
            pc.cylinder(sx * 0.2, -0.21, 0.015, seat[1], back[0], dark)
    else:
        pc.cylinder(0, 0, 0.025, 0.08, seat[0], dark)
        pc.cylinder(0, 0, base, 0.03, 0.08, dark)
    return pc.parts


def _cabinet(rng, lay: _Layout, tall: bool) -> list[Part]:
    w, d = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6)
    h = rng.uniform(1.6, 2.1) if tall else rng.uniform(0.8, 1.1)
    pc = lay.wall(w, d)
    if pc is None:
        return []
    c = _jitter(rng, _pick(rng, _METAL + ((0.9, 0.9, 0.88), (0.35, 0.45, 0.6))))
    body = Material(c)
    pc.box(0, 0, 0.0, h, w / 2, d / 2, body)
    doors = int(rng.integers(1, 3))
    dw = w / doors
    for i in range(doors):
        lx = -w / 2 + dw * (i + 0.5)
        pc.box(lx, d / 2 + 0.005, 0.05, h - 0.05, dw / 2 - 0.01, 0.006, Material(_scaled(c, 0.93)))
        pc.box(lx + (dw / 2 - 0.06) * (1 if i % 2 == 0 else -1), d / 2 + 0.02, h * 0.45, h * 0.45 + 0.15, 0.012, 0.012,
               Material((0.2, 0.2, 0.2)))
    if rng.random() < 0.5:  # something on top
        s = rng.uniform(0.12, 0.25)
        pc.box(rng.uniform(-w / 4, w / 4), 0, h, h + 2 * s, s * 1.3, s, Material((0.62, 0.47, 0.3), (0.5, 0.37, 0.22), "speckle", 0.05))
    return pc.parts


def _shelf(rng, lay: _Layout) -> list[Part]:
    w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.3, 0.45), rng.uniform(1.4, 2.1)
    pc = lay.wall(w, d)
    if pc is None:
        return []
    c = _jitter(rng, _pick(rng, _WOOD + ((0.85, 0.85, 0.85), (0.3, 0.3, 0.3))))
    frame = Material(c, _scaled(c, 0.75), "planks", 0.1)
    t = 0.02
    pc.box(-w / 2 + t, 0, 0, h, t, d / 2, frame)
    pc.box(w / 2 - t, 0, 0, h, t, d / 2, frame)
    pc.box(0, -d / 2 + 0.01, 0, h, w / 2, 0.01, frame)
    levels = int(rng.integers(3, 6))
    for i in range(levels + 1):
        z = 0.05 + i * (h - 0.07) / levels
        pc.box(0, 0, z, z + t, w / 2 - t, d / 2, frame)
        if i < levels and rng.random() < 0.85:
            bh = min(0.3, (h - 0.07) / levels - 0.05)
            bw = (w / 2 - 2 * t) * rng.uniform(0.4, 1.0)
            books = Material(_random_colour(rng, 0.1), _random_colour(rng, 0.1), "mosaic", float(rng.uniform(0.03, 0.05)))
            pc.box(-w / 2 + 2 * t + bw, 0, z + t, z + t + bh * rng.uniform(0.7, 1.0), bw, d / 2 - 0.03, books)
    return pc.parts


def _plant(rng, lay: _Layout) -> list[Part]:
    r = rng.uniform(0.14, 0.25)
    spread = rng.uniform(0.25, 0.45)
    pc = lay.floor(max(r, spread), aligned=False)
    if pc is None:
        return []
    ph = rng.uniform(0.25, 0.5)
    pot = Material(_pick(rng, ((0.66, 0.36, 0.22), (0.9, 0.9, 0.88), (0.3, 0.3, 0.32), (0.5, 0.42, 0.32))))
    pc.cylinder(0, 0, r, 0, ph, pot)
    green = _jitter(rng, _pick(rng, ((0.18, 0.38, 0.14), (0.25, 0.45, 0.2), (0.14, 0.3, 0.16))), 0.1)
    leaves = Material(green, _scaled(green, 0.55), "speckle", 0.035)
    top = ph + rng.uniform(0.2, 1.0)
    pc.capsule((0, 0, ph), (0, 0, top), 0.02, Material((0.35, 0.25, 0.15)))
    for _ in range(int(rng.integers(2, 5))):
        pc.ellipsoid(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), top + rng.uniform(-0.2, 0.15),
                     spread * rng.uniform(0.5, 0.9), spread * rng.uniform(0.5, 0.9), rng.uniform(0.15, 0.35), leaves)
    return pc.parts


def _boxes(rng, lay: _Layout) -> list[Part]:
    s = rng.uniform(0.2, 0.35)
    pc = lay.floor(s * 1.6, aligned=False)
    if pc is None:
        return []
    z = 0.0
    for _ in range(int(rng.integers(1, 4))):
        hx, hy, hz = s * rng.uniform(0.8, 1.2), s * rng.uniform(0.6, 1.0), s * rng.uniform(0.5, 0.9)
        c = _jitter(rng, (0.66, 0.5, 0.32), 0.08)
        pc.box(rng.normal(0, 0.03), rng.normal(0, 0.03), z, z + 2 * hz, hx, hy, Material(c, _scaled(c, 0.85), "speckle", 0.05),
               rng.normal(0, 0.2))
        z += 2 * hz
        s *= 0.85
    return pc.parts


def _bin(rng, lay: _Layout) -> list[Part]:
    r = rng.uniform(0.13, 0.2)
    pc = lay.floor(r, aligned=False)
    if pc is None:
        return []
    pc.cylinder(0, 0, r, 0, rng.uniform(0.35, 0.65), Material(_random_colour(rng, 0.5, val=(0.15, 0.7))))
    return pc.parts


def _couch(rng, lay: _Layout) -> list[Part]:
    w, d = rng.uniform(1.4, 2.2), rng.uniform(0.8, 0.95)
    pc = lay.wall(w, d)
    if pc is None:
        return []
    c = _random_colour(rng, 0.4, sat=(0.2, 0.6), val=(0.2, 0.6))
    mat = Material(c, _scaled(c, 0.8), "speckle", 0.02)
    pc.box(0, 0.05, 0.08, 0.45, w / 2 - 0.12, d / 2 - 0.05, mat)
    pc.box(0, -d / 2 + 0.1, 0.08, 0.85, w / 2, 0.1, mat)
    for sx in (-1, 1):
        pc.box(sx * (w / 2 - 0.1), 0, 0.08, 0.62, 0.1, d / 2, mat)
    pc.box(0, 0, 0.0, 0.08, w / 2 - 0.05, d / 2 - 0.05, Material((0.1, 0.1, 0.1)))
    return pc.parts


def _bench(rng, lay: _Layout) -> list[Part]:
    w = rng.uniform(1.2, 2.0)
    pc = lay.wall(w, 0.45)
    if pc is None:
        return []
    seat = Material(_jitter(rng, _pick(rng, _WOOD)), None, "solid")
    pc.box(0, 0, 0.42, 0.47, w / 2, 0.2, seat)
    for sx in (-1, 1):
        pc.box(sx * (w / 2 - 0.1), 0, 0.0, 0.42, 0.03, 0.18, Material(_pick(rng, _METAL)))
    return pc.parts


def _rack(rng, lay: _Layout) -> list[Part]:
    w, d = rng.uniform(0.6, 0.8), rng.uniform(0.6, 0.9)
    pc = lay.wall(w, d)
    if pc is None:
        return []
    h = rng.uniform(1.6, 2.0)
    pc.box(0, 0, 0, h, w / 2, d / 2, Material((0.12, 0.12, 0.14)))
    pc.box(0, d / 2 + 0.005, 0.1, h - 0.1, w / 2 - 0.04, 0.005, Material((0.2, 0.22, 0.25), (0.3, 0.8, 0.4), "mosaic", 0.05, 0.3))
    return pc.parts


def _extinguisher(rng, lay: _Layout) -> list[Part]:
    pc = lay.wall(0.25, 0.2)
    if pc is None:
        return []
    pc.cylinder(0, 0, 0.08, 0.05, 0.6, Material((0.75, 0.08, 0.06)))
    pc.cylinder(0, 0, 0.03, 0.6, 0.7, Material((0.1, 0.1, 0.1)))
    return pc.parts


def _door(rng, lay: _Layout, style: str) -> list[Part]:
    w, h = rng.uniform(0.85, 1.0), rng.uniform(2.0, 2.15)
    pc = lay.wall(w + 0.12, 0.06, floor=False)
    if pc is None:
        return []
    if style == "office" or rng.random() < 0.4:
        c = _jitter(rng, _pick(rng, _WOOD))
        leaf = Material(c, _scaled(c, 0.7), "planks", 0.12)
    else:
        leaf = Material(_jitter(rng, _pick(rng, ((0.3, 0.4, 0.55), (0.6, 0.62, 0.64), (0.55, 0.25, 0.2), (0.85, 0.85, 0.82)))))
    pc.box(0, -0.01, 0, h + 0.06, w / 2 + 0.06, 0.02, Material(_pick(rng, ((0.9, 0.9, 0.9), (0.3, 0.3, 0.32), (0.5, 0.5, 0.52)))))
    pc.box(0, 0.0, 0, h, w / 2, 0.025, leaf)
    pc.box(w / 2 - 0.1, 0.035, 0.98, 1.02, 0.07, 0.015, Material((0.75, 0.75, 0.72)))
    return pc.parts


def _poster(rng, lay: _Layout) -> list[Part]:
    w, h = rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.1)
    pc = lay.wall(w, 0.02, floor=False)
    if pc is None:
        return []
    z = rng.uniform(1.2, 1.7)
    content = Material(_random_colour(rng, 0.1), _random_colour(rng, 0.2), _pick(rng, ("mosaic", "mosaic", "stripes", "checks")),
                       float(rng.uniform(0.06, 0.2)))
    pc.box(0, 0, z - h / 2 - 0.03, z + h / 2 + 0.03, w / 2 + 0.03, 0.006, Material(_pick(rng, ((0.95, 0.95, 0.95), (0.1, 0.1, 0.1)))))
    pc.box(0, 0.007, z - h / 2, z + h / 2, w / 2, 0.004, content)
    return pc.parts


def _whiteboard(rng, lay: _Layout) -> list[Part]:
    w = rng.uniform(1.2, 2.4)
    pc = lay.wall(w, 0.03, floor=False)
    if pc is None:
        return []
    pc.box(0, 0, 0.88, 2.02, w / 2 + 0.03, 0.012, Material((0.6, 0.62, 0.64)))
    pc.box(0, 0.012, 0.9, 2.0, w / 2, 0.005, Material((0.96, 0.96, 0.95)))
    return pc.parts


def _window(rng, lay: _Layout) -> list[Part]:
    w = rng.uniform(1.0, 2.2)
    pc = lay.wall(w, 0.04, floor=False)
    if pc is None:
        return []
    sky = _jitter(rng, _pick(rng, ((0.75, 0.85, 1.0), (0.9, 0.92, 0.95), (0.6, 0.75, 0.95))), 0.05)
    pc.box(0, 0, 0.85, 2.25, w / 2 + 0.05, 0.015, Material((0.85, 0.85, 0.85)))
    pc.box(0, 0.015, 0.9, 2.2, w / 2, 0.005, Material(sky, None, "solid", 0.1, emission=float(rng.uniform(0.7, 1.3))))
    pc.box(0, 0.022, 0.9, 2.2, 0.02, 0.004, Material((0.85, 0.85, 0.85)))
    return pc.parts


def _meeting_table(rng, lay: _Layout) -> list[Part]:
    """A long table with empty chairs around it."""
    w, d = rng.uniform(1.8, 3.6), rng.uniform(0.9, 1.3)
    pc = lay.floor(math.hypot(w, d) / 2 + 0.45)
    if pc is None:
        return []
    parts = _table_parts(rng, lay, pc, w, d, rng.uniform(0.72, 0.78), rng.random() < 0.6, monitor=False)
    c = _random_colour(rng, 0.4, val=(0.1, 0.6))
    mat, dark = Material(c, _scaled(c, 0.8), "speckle", 0.02), Material((0.12, 0.12, 0.13))
    legs = None if rng.random() < 0.5 else 0.26
    n = max(1, int(w / 0.7))
    for k in range(n):
        for side in (1.0, -1.0):
            if rng.random() < 0.75:
                lx, ly = -w / 2 + (k + 0.5) * w / n + rng.normal(0, 0.05), side * (d / 2 + rng.uniform(0.15, 0.45))
                x, y = pc.at(lx, ly)
                chair = _Piece(x, y, pc.yaw + (0.0 if side < 0 else math.pi) + rng.normal(0, 0.3))
                parts += _chair_parts(chair, mat, dark, (0.42, 0.48), (0.55, 0.95), legs)
    return parts


def _cafe_table(rng, lay: _Layout) -> list[Part]:
    """A small square or round table with two to four chairs."""
    pc = lay.floor(1.0, aligned=False)
    if pc is None:
        return []
    s, h = rng.uniform(0.35, 0.45), rng.uniform(0.72, 0.76)
    top = Material(_random_colour(rng, 0.5, val=(0.3, 0.95)))
    if rng.random() < 0.5:
        parts = _table_parts(rng, lay, pc, 2 * s, 2 * s, h, rng.random() < 0.5, monitor=False)
    else:
        pc.cylinder(0, 0, s, h - 0.03, h, top)
        pc.cylinder(0, 0, 0.03, 0.0, h - 0.03, Material(_pick(rng, _METAL)))
        pc.cylinder(0, 0, 0.22, 0.0, 0.02, Material(_pick(rng, _METAL)))
        lay.tops.append((pc, 0.7 * s, 0.7 * s, h))
        parts = pc.parts
    c = _random_colour(rng, 0.3)
    mat, dark = Material(c), Material(_pick(rng, _METAL))
    for k in range(int(rng.integers(2, 5))):
        a = k * math.pi / 2 + rng.normal(0, 0.15)
        x, y = pc.at((s + 0.3) * math.cos(a), (s + 0.3) * math.sin(a))
        chair = _Piece(x, y, pc.yaw + a + math.pi / 2 + rng.normal(0, 0.2))
        parts += _chair_parts(chair, mat, dark, (0.42, 0.47), (0.55, 0.9), None)
    return parts


def _counter(rng, lay: _Layout) -> list[Part]:
    w, d = rng.uniform(1.5, 3.5), rng.uniform(0.55, 0.75)
    pc = lay.wall(w, d)
    if pc is None:
        return []
    h = rng.uniform(0.9, 1.05)
    c = _random_colour(rng, 0.5, val=(0.3, 0.9))
    pc.box(0, 0, 0.0, h - 0.04, w / 2, d / 2, Material(c, _scaled(c, 0.85), "planks", 0.3))
    pc.box(0, 0.02, h - 0.04, h, w / 2 + 0.02, d / 2 + 0.02, Material(_pick(rng, ((0.2, 0.2, 0.22), (0.85, 0.85, 0.83), (0.6, 0.5, 0.4)))))
    lay.tops.append((pc, w / 2, d / 2, h))
    return pc.parts


def _wall_screen(rng, lay: _Layout) -> list[Part]:
    w = rng.uniform(1.0, 1.8)
    pc = lay.wall(w, 0.06, floor=False)
    if pc is None:
        return []
    z = rng.uniform(1.1, 1.5)
    pc.box(0, 0, z, z + 0.5625 * w, w / 2 + 0.02, 0.03, Material((0.06, 0.06, 0.07)))
    if rng.random() < 0.7:
        pc.box(0, 0.031, z + 0.02, z + 0.5625 * w - 0.02, w / 2 - 0.01, 0.002,
               Material(_random_colour(rng, 0.2), _random_colour(rng, 0.2), "mosaic", float(rng.uniform(0.05, 0.15)), emission=0.9))
    return pc.parts


_FURNITURE = {
    "lab": (("table", 4), ("cabinet", 3), ("tall_cabinet", 3), ("shelf", 2), ("boxes", 3), ("chair", 3), ("bin", 1), ("rack", 2), ("plant", 1)),
    "office": (("desk", 4), ("chair", 4), ("plant", 3), ("shelf", 3), ("cabinet", 2), ("couch", 1), ("bin", 1), ("boxes", 1)),
    "corridor": (("bench", 2), ("plant", 2), ("bin", 2), ("tall_cabinet", 2), ("extinguisher", 1), ("boxes", 1), ("chair", 1)),
    "meeting": (("meeting_table", 4), ("chair", 3), ("plant", 1), ("cabinet", 1), ("shelf", 1), ("bin", 1)),
    "canteen": (("cafe_table", 6), ("chair", 2), ("plant", 1), ("bin", 2), ("counter", 1), ("boxes", 1)),
}
_FIXTURES = {  # (builder, min, max) wall fixtures per style
    "lab": (("door", 1, 2), ("whiteboard", 0, 2), ("poster", 1, 3), ("window", 0, 2)),
    "office": (("door", 1, 2), ("poster", 2, 4), ("window", 1, 2)),
    "corridor": (("door", 3, 6), ("poster", 2, 5), ("window", 0, 1)),
    "meeting": (("door", 1, 2), ("whiteboard", 1, 2), ("window", 1, 3), ("poster", 0, 2), ("wall_screen", 0, 1)),
    "canteen": (("door", 1, 3), ("window", 1, 3), ("poster", 1, 3), ("counter", 0, 1)),
}


def _build(name: str, rng, lay: _Layout, style: str) -> list[Part]:
    builders = {
        "table": lambda: _table(rng, lay, wood=False),
        "desk": lambda: _table(rng, lay, wood=True),
        "cabinet": lambda: _cabinet(rng, lay, tall=False),
        "tall_cabinet": lambda: _cabinet(rng, lay, tall=True),
        "shelf": lambda: _shelf(rng, lay),
        "boxes": lambda: _boxes(rng, lay),
        "chair": lambda: _chair(rng, lay),
        "bin": lambda: _bin(rng, lay),
        "rack": lambda: _rack(rng, lay),
        "plant": lambda: _plant(rng, lay),
        "couch": lambda: _couch(rng, lay),
        "bench": lambda: _bench(rng, lay),
        "extinguisher": lambda: _extinguisher(rng, lay),
        "door": lambda: _door(rng, lay, style),
        "poster": lambda: _poster(rng, lay),
        "whiteboard": lambda: _whiteboard(rng, lay),
        "window": lambda: _window(rng, lay),
        "meeting_table": lambda: _meeting_table(rng, lay),
        "cafe_table": lambda: _cafe_table(rng, lay),
        "counter": lambda: _counter(rng, lay),
        "wall_screen": lambda: _wall_screen(rng, lay),
    }
    return builders[name]()


def _sample_lights(rng, style: str, room: Room) -> tuple[list[Light], list[Part]]:
    """Ceiling light panels (emissive parts) and point lights just below some of them."""
    sx, sy = room.x_max - room.x_min, room.y_max - room.y_min
    nx = max(1, int(round(sx / rng.uniform(2.8, 3.8))))
    ny = max(1, int(round(sy / rng.uniform(2.8, 3.8))))
    panel = Material(_jitter(rng, (1.0, 0.98, 0.94), 0.02), None, "solid", 0.1, emission=float(rng.uniform(2.0, 3.0)))
    parts, spots = [], []
    long_x = sx >= sy
    for i in range(nx):
        for j in range(ny):
            x = room.x_min + (i + 0.5) * sx / nx
            y = room.y_min + (j + 0.5) * sy / ny
            hx, hy = (0.6, 0.3) if long_x else (0.3, 0.6)
            parts.append(Part("box", (x, y, room.height - 0.01, hx, hy, 0.01, 0.0), panel))
            spots.append((x, y))
    order = rng.permutation(len(spots))[: int(rng.integers(2, 5))]
    total = rng.uniform(7.0, 10.0)
    lights = [Light((spots[k][0], spots[k][1], room.height - 0.3), float(total / len(order))) for k in order]
    return lights, parts


# ---------------------------------------------------------------------------- variety (domain randomisation)
# Everything below draws from the scene's variety stream (RenderConfig docstring) and
# runs only for the options that are on.
_HAIR_NATURAL = ((0.05, 0.04, 0.04), (0.14, 0.09, 0.06), (0.30, 0.19, 0.11), (0.50, 0.26, 0.12),
                 (0.78, 0.64, 0.40), (0.92, 0.84, 0.62), (0.55, 0.54, 0.53), (0.86, 0.86, 0.84))
_GARMENT_PATTERNS = (("solid", 7), ("stripes", 3), ("bands", 2), ("checks", 1), ("plaid", 2), ("noise", 2),
                     ("blobs", 1), ("print", 2), ("speckle", 1))
_BOTTOM_PATTERNS = (("solid", 6), ("speckle", 4), ("noise", 2), ("plaid", 1), ("stripes", 1), ("checks", 1))
# everyday clothes (RenderConfig.clothing_palette = "everyday"): mostly plain cloth
_EVERYDAY_GARMENT_PATTERNS = (("solid", 12), ("speckle", 3), ("stripes", 1), ("bands", 1), ("checks", 1), ("plaid", 1),
                              ("print", 1))
_EVERYDAY_BOTTOM_PATTERNS = (("solid", 10), ("speckle", 4), ("noise", 1))
_SURFACE_PATTERNS = (("solid", 3), ("stripes", 1), ("bands", 1), ("checks", 1), ("tiles", 2), ("planks", 2), ("speckle", 2),
                     ("mosaic", 1), ("plaid", 1), ("noise", 2), ("blobs", 1), ("print", 1))
_PATTERN_SCALE = {"stripes": (0.012, 0.15), "bands": (0.02, 0.2), "checks": (0.03, 0.25), "plaid": (0.05, 0.3),
                  "noise": (0.04, 0.6), "blobs": (0.03, 0.2), "print": (0.1, 0.35), "speckle": (0.008, 0.04),
                  "tiles": (0.15, 0.8), "planks": (0.08, 0.25), "mosaic": (0.02, 0.2), "solid": (0.1, 0.1)}
_GESTURES = ("crossed", "hips", "texting", "phone")


def _weighted(rng, table):
    names, weights = zip(*table)
    return names[int(rng.choice(len(names), p=np.asarray(weights, dtype=np.float64) / sum(weights)))]


def _any_colour(rng, val=(0.04, 0.97)) -> tuple[float, float, float]:
    """A colour from anywhere: greys, pastels, saturated and dark colours."""
    if rng.random() < 0.25:
        return _clip((rng.uniform(*val),) * 3)
    return _clip(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.05, 1.0), rng.uniform(*val)))


def _everyday_colour(rng, val=(0.04, 0.95)) -> tuple[float, float, float]:
    """A colour as everyday clothes have them: greys, blacks and whites (45 %), muted hues (40 %:
    saturation 0.08–0.45, value up to 0.75), now and then a vivid one (saturation 0.45–0.9)."""
    u = rng.random()
    if u < 0.45:
        return _clip((rng.uniform(*val),) * 3)
    if u < 0.85:
        return _clip(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.08, 0.45), rng.uniform(val[0], min(val[1], 0.75))))
    return _clip(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.45, 0.9), rng.uniform(max(val[0], 0.25), min(val[1], 0.85))))


def _textured(rng, table, colour=None, period=None, palette=_any_colour) -> Material:
    """A random material: a colour (``colour`` or one of ``palette``), a second colour and a pattern of ``table``."""
    pattern = _weighted(rng, table)
    c = colour if colour is not None else palette(rng)
    c2 = palette(rng) if rng.random() < 0.6 else _scaled(c, rng.uniform(0.4, 1.6))
    lo, hi = period or _PATTERN_SCALE[pattern]
    scale = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    angle = 0.0 if rng.random() < 0.4 else float(rng.uniform(-math.pi / 2, math.pi / 2))
    return Material(c, c2, pattern, scale, angle=angle)


def _any_skin(rng) -> tuple[float, float, float]:
    """A skin tone from a continuous range, very light to very dark."""
    t = rng.uniform(0, len(_SKIN) - 1)
    k = min(int(t), len(_SKIN) - 2)
    base = np.asarray(_SKIN[k]) * (k + 1 - t) + np.asarray(_SKIN[k + 1]) * (t - k)
    return _jitter(rng, base * rng.uniform(0.85, 1.08), 0.05)


def _any_hair(rng) -> tuple[float, float, float]:
    if rng.random() < 0.05:  # dyed
        return _clip(colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.8)))
    a, b = _pick(rng, _HAIR_NATURAL), _pick(rng, _HAIR_NATURAL)
    return _jitter(rng, np.asarray(a) + rng.uniform(0, 0.4) * (np.asarray(b) - np.asarray(a)), 0.06)


def _restyle(rng, cfg: RenderConfig, spec: PersonSpec, pose: str) -> PersonSpec:
    """``spec`` in ``pose`` with varied proportions, clothes, carried things and gestures (per the options on)."""
    fields: dict = {"pose": pose}
    if pose == "sitting":
        fields.update(hip_flexion=float(rng.uniform(1.3, 1.62)), knees=float(rng.uniform(1.2, 1.9)),
                      lean=float(rng.uniform(-0.12, 0.3)), backpack=None)
    elif pose == "bending":
        knees = float(rng.uniform(0.0, 0.7))
        fields.update(hip_flexion=float(knees / 2 + rng.uniform(-0.05, 0.15)), knees=knees, lean=float(rng.uniform(0.45, 1.35)))
    if cfg.body_variety > 0:
        v = cfg.body_variety
        build = 1.0 + v * rng.uniform(-0.25, 0.4)
        fields.update(
            build=float(build), legs=float(1.0 + v * rng.uniform(-0.1, 0.1)), shoulders=float(1.0 + v * rng.uniform(-0.12, 0.18)),
            head=float(1.0 + v * rng.uniform(-0.1, 0.14)), hips=float(1.0 + v * rng.uniform(-0.1, 0.22)),
            belly=float(np.clip(1.0 + v * (rng.uniform(-0.1, 0.25) + 0.7 * (build - 1.0)), 0.7, 1.6)),
        )
    if cfg.clothing_variety:
        everyday = cfg.clothing_palette == "everyday"
        palette = _everyday_colour if everyday else _any_colour
        tops, bottoms = (_EVERYDAY_GARMENT_PATTERNS, _EVERYDAY_BOTTOM_PATTERNS) if everyday else (_GARMENT_PATTERNS, _BOTTOM_PATTERNS)
        shirt = _textured(rng, tops, palette=palette)
        bottom = _textured(rng, bottoms, _jitter(rng, _pick(rng, _TROUSERS), 0.1) if rng.random() < 0.55 else None, palette=palette)
        fields.update(
            shirt=shirt, trousers=bottom, skin=_any_skin(rng), hair=None if rng.random() < 0.08 else _any_hair(rng),
            long_hair=bool(rng.random() < 0.35), shoes=palette(rng, (0.03, 0.9)), long_sleeves=bool(rng.random() < 0.6),
            shorts=bool(rng.random() < 0.1),
            skirt=_textured(rng, bottoms, palette=palette) if pose != "sitting" and rng.random() < 0.12 else None,
            headwear=Material(palette(rng)) if rng.random() < 0.1 else None,
        )
    upright = pose in ("standing", "walking")
    busy = False  # hands holding something
    if cfg.carry_fraction > 0 and pose != "sitting" and rng.random() < cfg.carry_fraction:
        thing = _pick(rng, ("backpack", "backpack", "shoulder_bag", "shoulder_bag", "handbag", "box", "laptop") if upright else ("backpack",))
        mat = Material(_any_colour(rng, (0.05, 0.75)), None, "solid")
        if thing == "backpack":
            fields["backpack"] = _textured(rng, _BOTTOM_PATTERNS, _any_colour(rng, (0.05, 0.7)))
        else:
            if thing == "box":
                c = _jitter(rng, (0.66, 0.5, 0.32), 0.1)
                mat = Material(c, _scaled(c, 0.8), "speckle", 0.04) if rng.random() < 0.7 else _textured(rng, _SURFACE_PATTERNS)
            elif thing == "laptop":
                mat = Material(_pick(rng, ((0.12, 0.12, 0.13), (0.7, 0.72, 0.74), (0.3, 0.3, 0.32))))
            fields.update(carry=thing, carry_material=mat)
            busy = thing in ("box", "laptop", "handbag")
    if cfg.gesture_fraction > 0 and upright and not busy and rng.random() < cfg.gesture_fraction:
        fields["hands"] = _gesture(_pick(rng, _GESTURES), spec.height, fields.get("build", spec.build))
    return dataclasses.replace(spec, **fields)


def _gesture(name: str, height: float, build: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Wrist positions (left, right) of a gesture, person frame."""
    H, b = height, build
    if name == "crossed":
        return ((0.1 * H * b, -0.06 * H, 0.66 * H), (0.085 * H * b, 0.06 * H, 0.64 * H))
    if name == "hips":
        return ((-0.01 * H, 0.12 * H * b, 0.56 * H), (-0.01 * H, -0.12 * H * b, 0.56 * H))
    if name == "texting":
        return ((0.17 * H, 0.03 * H, 0.62 * H), (0.17 * H, -0.03 * H, 0.62 * H))
    return ((0.02 * H, 0.14 * H * b, 0.44 * H), (0.03 * H, -0.05 * H, 0.9 * H))  # a phone at the right ear


class _Placement:
    """Where people and the furniture placed with them stand: keeps bodies apart and inside the room."""

    def __init__(self, rng, cfg: RenderConfig, room: Room) -> None:
        self.rng, self.cfg, self.room = rng, cfg, room
        self.people: list[PersonSpec] = []
        self.keys: list[tuple[float, float, float]] = []  # a body's footprint: x, y, radius
        self.rects: list[tuple[float, float, float, float, float]] = []  # furniture: x, y, yaw, half x, half y
        self.parts: list[Part] = []
        self.tables: list[dict] = []  # seating tables with free places
        self.lay = _Layout(rng, room, [], cfg.keep_clear)  # builds furniture (and records table tops)

    # ------------------------------------------------------------------ checks
    def _in_rect(self, x, y, r, rect) -> bool:
        cx, cy, yaw, hx, hy = rect
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
        return abs(lx) < hx + r and abs(ly) < hy + r

    def body_ok(self, spec: PersonSpec, key: tuple[float, float, float], own: Sequence[int] = ()) -> bool:
        """Feet within ``person_rho``, in the room, clear of other bodies and furniture (but ``own``), and the
        whole body in front of a viewpoint on the Z axis (so that :func:`person_box` is defined)."""
        fx, fy = spec.foot
        x, y, r = key
        if not self.cfg.person_rho[0] <= math.hypot(fx, fy) <= self.cfg.person_rho[1]:
            return False
        if not (self.room.contains(fx, fy, 0.35) and self.room.contains(x, y, r + 0.05)):
            return False
        if any(math.hypot(x - a, y - b) < r + rr for a, b, rr in self.keys):
            return False
        if any(self._in_rect(x, y, r, rect) for k, rect in enumerate(self.rects) if k not in own):
            return False
        hull = _Hull(person_parts(spec))
        n = hull.points[:, :2].mean(0)
        n = np.array([*(n / max(np.linalg.norm(n), 1e-9)), 0.0])
        return hull.min_along(n) > 0.2

    def rect_ok(self, rect, keys_too: bool = True) -> bool:
        x, y, yaw, hx, hy = rect
        radius = math.hypot(hx, hy)
        if math.hypot(x, y) - radius < self.cfg.keep_clear:
            return False
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex, ey = c * hx + s * hy, s * hx + c * hy  # the axis-aligned extent
        r = self.room
        if not (r.x_min + ex + 0.05 <= x <= r.x_max - ex - 0.05 and r.y_min + ey + 0.05 <= y <= r.y_max - ey - 0.05):
            return False
        if keys_too and any(self._in_rect(a, b, rr, rect) for a, b, rr in self.keys):
            return False
        return not any(math.hypot(x - a[0], y - a[1]) < 0.9 * (radius + math.hypot(a[3], a[4])) for a in self.rects)

    def add(self, spec: PersonSpec, key) -> None:
        self.people.append(spec)
        self.keys.append(key)

    def add_rect(self, rect, parts: Sequence[Part]) -> int:
        self.rects.append(rect)
        self.parts += parts
        return len(self.rects) - 1

    # ------------------------------------------------------------------ people
    def random_foot(self) -> tuple[float, float]:
        rho, beta = self.rng.uniform(*self.cfg.person_rho), self.rng.uniform(-math.pi, math.pi)
        return (rho * math.cos(beta), rho * math.sin(beta))

    def upright(self, spec: PersonSpec) -> bool:
        """Place a standing, walking or bending person: in a group with probability ``group_fraction``."""
        rng, cfg = self.rng, self.cfg
        others = [p for p in self.people if p.pose != "sitting"]
        grouped = bool(others) and cfg.group_fraction > 0 and rng.random() < cfg.group_fraction
        for attempt in range(200):
            if grouped and attempt < 30:
                mate = others[int(rng.integers(len(others)))]
                if spec.pose == "walking" and mate.pose == "walking":  # side by side
                    side = rng.choice((-1.0, 1.0)) * rng.uniform(0.55, 0.8)
                    foot = (mate.foot[0] - side * math.sin(mate.heading), mate.foot[1] + side * math.cos(mate.heading))
                    heading = mate.heading + rng.normal(0, 0.1)
                else:  # facing the others
                    angle, gap = rng.uniform(-math.pi, math.pi), rng.uniform(0.6, 1.0)
                    foot = (mate.foot[0] + gap * math.cos(angle), mate.foot[1] + gap * math.sin(angle))
                    heading = angle + math.pi + rng.normal(0, 0.35)
            else:  # the base scene's place first, then anywhere
                foot = spec.foot if attempt == (30 if grouped else 0) else self.random_foot()
                heading = spec.heading
            candidate = dataclasses.replace(spec, foot=(float(foot[0]), float(foot[1])), heading=float(heading))
            reach = 0.28 * candidate.build if spec.pose != "bending" else 0.4 * candidate.build
            cx = foot[0] + (0.12 * math.cos(heading) if spec.pose == "bending" else 0.0)
            cy = foot[1] + (0.12 * math.sin(heading) if spec.pose == "bending" else 0.0)
            if self.body_ok(candidate, (cx, cy, reach)):
                self.add(candidate, (cx, cy, reach))
                if cfg.occluder_fraction > 0 and rng.random() < cfg.occluder_fraction:
                    self.occluder(candidate)
                return True
        return False

    def occluder(self, spec: PersonSpec) -> None:
        """A low piece of furniture between ``spec`` and the camera axis."""
        rng = self.rng
        rho = math.hypot(*spec.foot)
        if rho < 1.4:
            return
        beta = math.atan2(spec.foot[1], spec.foot[0])
        gap = rng.uniform(0.45, 0.8)
        x, y = (rho - gap) * math.cos(beta), (rho - gap) * math.sin(beta)
        kind = _pick(rng, ("table", "counter", "boxes", "plant", "chair"))
        yaw = beta + math.pi / 2 + rng.normal(0, 0.15)  # local +y faces the person
        pc = _Piece(x, y, yaw)
        if kind == "table":
            w, d = rng.uniform(0.9, 1.5), rng.uniform(0.5, 0.75)
            parts = _table_parts(rng, self.lay, pc, w, d, rng.uniform(0.7, 0.78), rng.random() < 0.5, monitor=False)
            half = (w / 2, d / 2)
        elif kind == "counter":
            w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.4, 0.6), rng.uniform(0.8, 1.15)
            pc.box(0, 0, 0.0, h, w / 2, d / 2, _textured(rng, _SURFACE_PATTERNS))
            parts, half = pc.parts, (w / 2, d / 2)
        elif kind == "boxes":
            _stack(rng, pc, rng.uniform(0.22, 0.35), int(rng.integers(2, 5)))
            parts, half = pc.parts, (0.4, 0.4)
        elif kind == "plant":
            _tall_plant(rng, pc, rng.uniform(0.9, 1.4))
            parts, half = pc.parts, (0.35, 0.35)
        else:
            seat = rng.uniform(0.42, 0.5)
            c = _any_colour(rng, (0.05, 0.7))
            parts = _chair_parts(pc, Material(c, _scaled(c, 0.8), "speckle", 0.02), Material((0.12, 0.12, 0.13)),
                                 (seat - 0.06, seat), (seat + 0.07, seat + 0.47), None if rng.random() < 0.5 else 0.28)
            half = (0.3, 0.3)
        rect = (x, y, yaw, *half)
        if self.rect_ok(rect):
            self.add_rect(rect, parts)

    def sitting(self, spec: PersonSpec) -> bool:
        """Seat a person: at a table with free places (with probability ``group_fraction``),
        at a new table (probability 0.7) or on a chair alone."""
        rng, cfg = self.rng, self.cfg
        free = [t for t in self.tables if t["places"]]
        if free and cfg.group_fraction > 0 and rng.random() < cfg.group_fraction:
            table = free[int(rng.integers(len(free)))]
            for k in rng.permutation(len(table["places"])):
                if self._seat_at(spec, table, table["places"][int(k)]):
                    del table["places"][int(k)]
                    return True
        for _ in range(40):
            if rng.random() < 0.7:
                table = self._new_table()
                if table is not None:
                    k = int(rng.integers(len(table["places"])))
                    if self._seat_at(spec, table, table["places"][k]):
                        del table["places"][k]
                        self._commit_table(table)
                        return True
            else:
                hips = self.random_foot()
                yaw = rng.uniform(-math.pi, math.pi)
                if self._seat_alone(dataclasses.replace(spec, heading=float(yaw)), hips):
                    return True
        return False

    def _new_table(self) -> dict | None:
        rng = self.rng
        w, d = rng.uniform(0.8, 2.6), rng.uniform(0.7, 1.1)
        rho, beta = rng.uniform(max(0.0, self.cfg.person_rho[0] - 0.5), self.cfg.person_rho[1] - 0.3), rng.uniform(-math.pi, math.pi)
        yaw = float(rng.integers(4)) * math.pi / 2 + rng.normal(0, 0.08) if rng.random() < 0.7 else rng.uniform(-math.pi, math.pi)
        rect = (rho * math.cos(beta), rho * math.sin(beta), yaw, w / 2, d / 2)
        if not self.rect_ok(rect):
            return None
        n = max(1, int(w / 0.62))
        places = [(-w / 2 + (k + 0.5) * w / n, side) for side in (1.0, -1.0) for k in range(n)]
        if rng.random() < 0.4 and d > 0.8:  # the table's ends
            places += [(end * (w / 2), 0.0) for end in (1.0, -1.0)]
        return {"rect": rect, "w": w, "d": d, "h": float(rng.uniform(0.72, 0.78)), "wood": bool(rng.random() < 0.5),
                "places": places, "index": None}

    def _commit_table(self, table: dict) -> None:
        x, y, yaw, hx, hy = table["rect"]
        pc = _Piece(x, y, yaw)
        table["index"] = self.add_rect(table["rect"], _table_parts(self.rng, self.lay, pc, table["w"], table["d"], table["h"], table["wood"], monitor=False))
        self.tables.append(table)
        if self.rng.random() < 0.5:  # empty chairs at some free places
            for place in list(table["places"]):
                if self.rng.random() < 0.5:
                    self._empty_chair(table, place)

    def _place_frame(self, table: dict, place) -> tuple[float, float, float, float]:
        """Where a seated person's hips go, the direction it faces and the hips' distance
        from the table's edge, for a place at ``table``."""
        x, y, yaw, hx, hy = table["rect"]
        along, side = place
        edge = self.rng.uniform(0.16, 0.3)
        if side == 0.0:  # at an end, facing along the table
            lx, ly, face = along + math.copysign(edge, along), 0.0, yaw + (math.pi if along > 0 else 0.0)
        else:
            lx, ly, face = along, side * (hy + edge), yaw - side * math.pi / 2
        c, s = math.cos(yaw), math.sin(yaw)
        return x + c * lx - s * ly, y + s * lx + c * ly, face, edge

    def _seated(self, spec: PersonSpec, hx: float, hy: float, heading: float, table: dict | None, edge: float = 0.0) -> tuple[PersonSpec, dict]:
        """``spec`` sitting with its hips over (hx, hy), facing ``heading``; hands on the
        table (its edge ``edge`` metres in front of the hips) or on the lap."""
        rng = self.rng
        spec = dataclasses.replace(spec, heading=float(heading), foot=(0.0, 0.0), hands=None)
        _, _, key = _body(spec)
        hip = key["hip"]
        hands = None
        if table is not None and rng.random() < 0.65:  # forearms on the table
            z = table["h"] + 0.021 * spec.height + 0.005
            hands = tuple((float(hip[0] + edge + rng.uniform(0.08, 0.3)), float(s * rng.uniform(0.08, 0.22)), float(z)) for s in (1.0, -1.0))
        c, s = math.cos(heading), math.sin(heading)
        foot = (hx - c * hip[0] + s * hip[1], hy - s * hip[0] - c * hip[1])
        return dataclasses.replace(spec, foot=(float(foot[0]), float(foot[1])), hands=hands), key

    def _chair_under(self, spec: PersonSpec, key: dict, hx: float, hy: float) -> tuple[tuple, list[Part]]:
        """The chair a seated person sits on: its seat just under the thighs."""
        rng = self.rng
        top = float(key["hip"][2] - key["thigh_radius"][0] - 0.006)
        c = _any_colour(rng, (0.05, 0.7))
        mat = Material(c, _scaled(c, 0.8), "speckle", 0.02)
        ch, sh = math.cos(spec.heading), math.sin(spec.heading)
        pc = _Piece(hx - 0.02 * ch, hy - 0.02 * sh, spec.heading - math.pi / 2)
        parts = _chair_parts(pc, mat, Material((0.12, 0.12, 0.13)), (top - 0.06, top), (top + 0.07, top + rng.uniform(0.35, 0.55)),
                             None if rng.random() < 0.5 else 0.26)
        return (pc.x, pc.y, pc.yaw, 0.26, 0.26), parts

    def _seat_at(self, spec: PersonSpec, table: dict, place) -> bool:
        hx, hy, heading, edge = self._place_frame(table, place)
        seated, key = self._seated(spec, hx, hy, heading, table, edge)
        knees = float(key["hip"][2] + key["thigh_radius"][0] + 0.03)
        if knees > table["h"] - 0.04:  # the knees must pass under the top: raise a table that is not built yet
            if table["index"] is not None or knees > 0.9:
                return False
            table["h"] = knees + 0.05
            seated, key = self._seated(spec, hx, hy, heading, table, edge)
        body = (hx, hy, 0.22 * seated.build)
        if not self._guest_ok(seated, body, table):
            return False
        rect, parts = self._chair_under(seated, key, hx, hy)
        self.add(seated, body)
        self.add_rect(rect, parts)
        self._table_things(seated, table)
        return True

    def _guest_ok(self, seated: PersonSpec, body, table: dict) -> bool:
        """The body check of a person seated at ``table``, whose legs may reach under it."""
        if table["index"] is not None:
            return self.body_ok(seated, body, [table["index"]])
        saved = self.rects  # a table not built yet counts as built, for this check
        self.rects = saved + [table["rect"]]
        try:
            return self.body_ok(seated, body, [len(saved)])
        finally:
            self.rects = saved

    def _seat_alone(self, spec: PersonSpec, hips) -> bool:
        seated, key = self._seated(spec, hips[0], hips[1], spec.heading, None)
        body = (hips[0], hips[1], 0.22 * seated.build)
        rect, parts = self._chair_under(seated, key, hips[0], hips[1])
        if not self.rect_ok(rect, keys_too=False) or not self.body_ok(seated, body):
            return False
        self.add(seated, body)
        self.add_rect(rect, parts)
        return True

    def _empty_chair(self, table: dict, place) -> None:
        hx, hy, heading, _ = self._place_frame(table, place)
        if any(math.hypot(hx - a, hy - b) < 0.45 + rr for a, b, rr in self.keys):
            return
        seat = self.rng.uniform(0.44, 0.5)
        c = _any_colour(self.rng, (0.05, 0.7))
        pc = _Piece(hx, hy, heading - math.pi / 2 + self.rng.normal(0, 0.25))
        parts = _chair_parts(pc, Material(c, _scaled(c, 0.8), "speckle", 0.02), Material((0.12, 0.12, 0.13)),
                             (seat - 0.06, seat), (seat + 0.07, seat + 0.47), None if self.rng.random() < 0.5 else 0.26)
        rect = (hx, hy, pc.yaw, 0.26, 0.26)
        if self.rect_ok(rect):
            self.add_rect(rect, parts)
            table["places"].remove(place)

    def _table_things(self, seated: PersonSpec, table: dict) -> None:
        """A laptop, papers or a cup in front of a seated person."""
        rng = self.rng
        if rng.random() < 0.55:
            return
        c, s = math.cos(seated.heading), math.sin(seated.heading)
        # 15 cm beyond the feet, which are under the table, 0.3-0.5 m from its edge
        pc = _Piece(seated.foot[0] + 0.15 * c, seated.foot[1] + 0.15 * s, seated.heading + math.pi / 2 + rng.normal(0, 0.2))
        _table_object(rng, pc, _pick(rng, ("laptop", "laptop", "papers", "cup", "book")), table["h"])
        self.parts += pc.parts


def _table_object(rng, pc: _Piece, kind: str, z: float) -> None:
    """A small object standing on a surface at height ``z`` (local +y: towards its user)."""
    if kind == "laptop":
        body = Material(_pick(rng, ((0.12, 0.12, 0.13), (0.72, 0.73, 0.75), (0.3, 0.3, 0.33))))
        pc.box(0, 0, z, z + 0.018, 0.16, 0.11, body)
        screen = Material((0.2, 0.3, 0.45), (0.85, 0.85, 0.85), "mosaic", 0.03, emission=0.5) if rng.random() < 0.7 else body
        pc.box(0, -0.115, z + 0.018, z + 0.23, 0.16, 0.008, screen)
    elif kind == "papers":
        pc.box(rng.normal(0, 0.03), 0, z, z + 0.004, 0.105, 0.148, Material((0.95, 0.95, 0.93), (0.2, 0.2, 0.2), "print", 0.12), rng.normal(0, 0.4))
    elif kind == "cup":
        pc.cylinder(rng.normal(0, 0.05), rng.normal(0, 0.05), 0.04, z, z + 0.1, Material(_any_colour(rng)))
    elif kind == "bottle":
        r = rng.uniform(0.03, 0.045)
        mat = Material(_any_colour(rng))
        pc.cylinder(0, 0, r, z, z + rng.uniform(0.15, 0.25), mat)
    else:  # books
        top = z
        for _ in range(int(rng.integers(1, 4))):
            t = rng.uniform(0.02, 0.05)
            pc.box(rng.normal(0, 0.02), rng.normal(0, 0.02), top, top + t, rng.uniform(0.08, 0.12), rng.uniform(0.11, 0.16),
                   _textured(rng, _SURFACE_PATTERNS), rng.normal(0, 0.3))
            top += t


def _stack(rng, pc: _Piece, size: float, count: int) -> None:
    """A stack of ``count`` boxes, the lowest about ``size`` metres in half width."""
    z, s = 0.0, size
    for _ in range(count):
        hx, hy, hz = s * rng.uniform(0.8, 1.2), s * rng.uniform(0.6, 1.0), s * rng.uniform(0.5, 0.9)
        c = _jitter(rng, (0.66, 0.5, 0.32), 0.08) if rng.random() < 0.6 else _any_colour(rng)
        mat = Material(c, _scaled(c, 0.85), "speckle", 0.05) if rng.random() < 0.7 else _textured(rng, _SURFACE_PATTERNS, c)
        pc.box(rng.normal(0, 0.03), rng.normal(0, 0.03), z, z + 2 * hz, hx, hy, mat, rng.normal(0, 0.2))
        z += 2 * hz
        s *= rng.uniform(0.8, 1.0)


def _tall_plant(rng, pc: _Piece, height: float) -> None:
    r = rng.uniform(0.15, 0.26)
    ph = rng.uniform(0.3, 0.55)
    pc.cylinder(0, 0, r, 0, ph, Material(_any_colour(rng, (0.1, 0.9))))
    pc.capsule((0, 0, ph), (rng.normal(0, 0.05), rng.normal(0, 0.05), height - 0.2), 0.025, Material((0.35, 0.25, 0.15)))
    green = _jitter(rng, _pick(rng, ((0.18, 0.38, 0.14), (0.25, 0.45, 0.2), (0.14, 0.3, 0.16), (0.3, 0.4, 0.12))), 0.15)
    leaves = Material(green, _scaled(green, 0.55), _pick(rng, ("speckle", "noise", "blobs")), float(rng.uniform(0.02, 0.06)))
    for _ in range(int(rng.integers(3, 7))):
        z = ph + (height - ph) * rng.uniform(0.45, 0.85)
        spread = rng.uniform(0.15, 0.35)
        pc.ellipsoid(rng.normal(0, 0.1), rng.normal(0, 0.1), z, spread, spread * rng.uniform(0.6, 1.0), rng.uniform(0.15, 0.35), leaves)


def _distractor(rng, lay: _Layout, room: Room) -> list[Part]:
    """A person-sized thing that is not a person."""
    kind = _pick(rng, ("coat_rack", "coat_rack", "plant", "locker", "screen", "lamp", "tall_boxes", "pillar", "flip_chart"))
    pc = lay.floor({"coat_rack": 0.4, "plant": 0.4, "locker": 0.55, "screen": 0.5, "lamp": 0.3, "tall_boxes": 0.45,
                    "pillar": 0.45, "flip_chart": 0.45}[kind], aligned=kind in ("locker", "pillar"))
    if pc is None:
        return []
    dark = Material(_pick(rng, _METAL + ((0.1, 0.1, 0.1),)))
    if kind == "coat_rack":
        h = rng.uniform(1.65, 1.95)
        pc.cylinder(0, 0, 0.02, 0.0, h, dark)
        pc.cylinder(0, 0, 0.22, 0.0, 0.03, dark)
        for k in range(int(rng.integers(1, 4))):  # coats hanging from the hooks
            a = rng.uniform(-math.pi, math.pi)
            ox, oy = 0.12 * math.cos(a), 0.12 * math.sin(a)
            coat = _textured(rng, _GARMENT_PATTERNS)
            length = rng.uniform(0.6, 1.05)
            pc.ellipsoid(ox, oy, h - 0.08 - length / 2, rng.uniform(0.1, 0.14), rng.uniform(0.18, 0.24), length / 2, coat)
            for s in (-1.0, 1.0):
                pc.capsule((ox - s * 0.2 * math.sin(a), oy + s * 0.2 * math.cos(a), h - 0.15),
                           (ox - s * 0.22 * math.sin(a), oy + s * 0.22 * math.cos(a), h - 0.7), 0.045, coat)
        if rng.random() < 0.3:  # a hat on top
            pc.ellipsoid(0, 0, h + 0.05, 0.12, 0.12, 0.07, Material(_any_colour(rng)))
    elif kind == "plant":
        _tall_plant(rng, pc, rng.uniform(1.4, 2.1))
    elif kind == "locker":
        w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.6), rng.uniform(1.4, 2.0)
        body = _textured(rng, _SURFACE_PATTERNS) if rng.random() < 0.4 else Material(_any_colour(rng))
        pc.box(0, 0, 0.0, h, w / 2, d / 2, body)
        pc.box(0, d / 2 + 0.005, h * 0.45, h * 0.45 + 0.15, 0.012, 0.012, Material((0.2, 0.2, 0.2)))
    elif kind == "screen":
        h = rng.uniform(1.2, 1.8)
        pc.cylinder(0, 0, 0.03, 0.0, h, dark)
        pc.box(0, 0, 0.0, 0.04, 0.3, 0.25, dark)
        w, sh = rng.uniform(0.45, 0.8), rng.uniform(0.3, 0.5)
        on = rng.random() < 0.6
        face = Material(_any_colour(rng), _any_colour(rng), "mosaic", float(rng.uniform(0.03, 0.1)), emission=0.8) if on else Material((0.05, 0.05, 0.06))
        pc.box(0, 0.03, h, h + sh, w / 2, 0.025, face)
    elif kind == "lamp":
        h = rng.uniform(1.4, 1.9)
        pc.cylinder(0, 0, 0.015, 0.0, h, dark)
        pc.cylinder(0, 0, 0.16, 0.0, 0.025, dark)
        shade = Material(_jitter(rng, (1.0, 0.9, 0.75), 0.05), None, "solid", 0.1, emission=float(rng.uniform(0.6, 1.6)))
        pc.cylinder(0, 0, rng.uniform(0.14, 0.24), h - 0.05, h + rng.uniform(0.15, 0.3), shade)
    elif kind == "tall_boxes":
        _stack(rng, pc, rng.uniform(0.2, 0.32), int(rng.integers(3, 6)))
    elif kind == "pillar":
        mat = _textured(rng, _SURFACE_PATTERNS) if rng.random() < 0.5 else Material(_any_colour(rng, (0.5, 0.95)))
        if rng.random() < 0.5:
            pc.cylinder(0, 0, rng.uniform(0.15, 0.35), 0.0, room.height, mat)
        else:
            s = rng.uniform(0.15, 0.35)
            pc.box(0, 0, 0.0, room.height, s, s, mat)
    else:  # a flip chart on an easel
        h = rng.uniform(1.6, 1.9)
        for a in (0.0, 2.1, -2.1):
            pc.capsule((0.3 * math.sin(a), -0.3 * math.cos(a) * 0.6, 0.0), (0.0, 0.0, h), 0.015, dark)
        pc.box(0, 0.05, h - 0.9, h - 0.05, 0.34, 0.01, Material((0.96, 0.96, 0.95), _any_colour(rng), "print", 0.25))
    return pc.parts


def _clutter(rng, lay: _Layout) -> list[Part]:
    """A small object on a table top (when there is one, usually) or on the floor."""
    if lay.tops and rng.random() < 0.6:
        base, hx, hy, h = lay.tops[int(rng.integers(len(lay.tops)))]
        lx, ly = rng.uniform(-hx + 0.12, hx - 0.12), rng.uniform(-hy + 0.1, hy - 0.1)
        x, y = base.at(lx, ly)
        pc = _Piece(x, y, base.yaw + rng.normal(0, 0.5))
        _table_object(rng, pc, _pick(rng, ("laptop", "papers", "cup", "bottle", "book")), h)
        return pc.parts
    kind = _pick(rng, ("bag", "box", "bottle", "ball", "shoes", "papers", "rug", "backpack"))
    pc = lay.floor(1.0 if kind == "rug" else 0.3, aligned=False)
    if pc is None:
        return []
    if kind == "bag":
        mat = Material(_any_colour(rng, (0.05, 0.8)))
        w = rng.uniform(0.15, 0.25)
        pc.box(0, 0, 0.0, rng.uniform(0.2, 0.35), w, rng.uniform(0.06, 0.1), mat)
        pc.capsule((-0.6 * w, 0.0, 0.3), (0.6 * w, 0.0, 0.3), 0.012, mat)
    elif kind == "box":
        _stack(rng, pc, rng.uniform(0.1, 0.25), 1)
    elif kind == "bottle":
        _table_object(rng, pc, "bottle", 0.0)
    elif kind == "ball":
        r = rng.uniform(0.08, 0.14)
        pc.ellipsoid(0, 0, r + 0.001, r, r, r, _textured(rng, _GARMENT_PATTERNS))
    elif kind == "shoes":
        mat = Material(_any_colour(rng, (0.03, 0.9)))
        for s in (-1.0, 1.0):
            pc.box(s * 0.07, rng.normal(0, 0.03), 0.0, 0.07, 0.045, 0.13, mat, rng.normal(0, 0.2))
    elif kind == "papers":
        for _ in range(int(rng.integers(1, 5))):
            pc.box(rng.normal(0, 0.15), rng.normal(0, 0.15), 0.0, 0.003, 0.105, 0.148, Material((0.95, 0.95, 0.93), (0.2, 0.2, 0.2), "print", 0.12),
                   rng.uniform(-math.pi, math.pi))
    elif kind == "rug":
        pc.box(0, 0, 0.0, 0.006, rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.8), _textured(rng, _SURFACE_PATTERNS))
    else:
        mat = _textured(rng, _BOTTOM_PATTERNS, _any_colour(rng, (0.05, 0.7)))
        pc.ellipsoid(0, 0, 0.2, 0.12, 0.17, 0.2, mat)
    return pc.parts


def _vary_lights(rng, room: Room) -> tuple[list[Light], float, tuple[float, float, float], float, float]:
    """1–6 point lights of random colour and strength, ambient, tint, shadow strength and length."""
    n = int(rng.integers(1, 7))
    weights = rng.dirichlet(np.ones(n))
    total = rng.uniform(3.0, 18.0)
    lights = []
    for k in range(n):
        x, y = rng.uniform(room.x_min + 0.3, room.x_max - 0.3), rng.uniform(room.y_min + 0.3, room.y_max - 0.3)
        z = room.height - rng.uniform(0.15, 0.9)
        if rng.random() < 0.12:  # a coloured light
            colour = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.3, 0.8), 1.0)
        else:  # warm to cool white
            t = rng.random()
            colour = tuple(w * (1 - t) + c * t for w, c in zip((1.0, 0.8, 0.58), (0.82, 0.92, 1.1)))
        lights.append(Light((float(x), float(y), float(z)), float(total * weights[k]), tuple(float(c) for c in colour)))
    tint = tuple(float(x) for x in rng.uniform(0.88, 1.1, 3))
    return lights, float(rng.uniform(0.1, 0.6)), tint, float(rng.uniform(0.3, 1.8)), float(rng.uniform(0.0, 1.5))


def _repaint(rng, fraction: float, room: Room, parts: Sequence[Part]) -> tuple[Room, list[Part]]:
    """Each room surface and each distinct non-emissive furniture material, with probability ``fraction``, in a random texture."""
    new: dict[Material, Material] = {}

    def paint(m: Material) -> Material:
        if m.emission > 0:
            return m
        if m not in new:
            new[m] = _textured(rng, _SURFACE_PATTERNS) if rng.random() < fraction else m
        return new[m]

    walls = tuple(paint(m) for m in room.walls)
    if rng.random() < fraction:  # one wall unlike the others
        k = int(rng.integers(4))
        walls = walls[:k] + (_textured(rng, _SURFACE_PATTERNS),) + walls[k + 1:]
    room = dataclasses.replace(room, floor=paint(room.floor), ceiling=paint(room.ceiling), walls=walls)
    return room, [dataclasses.replace(p, material=paint(p.material)) for p in parts]


def _vary_people(rng, cfg: RenderConfig, room: Room, people: Sequence[PersonSpec]) -> _Placement:
    """People of the base scene restyled, posed and placed anew (sitting, in groups, behind occluders)."""
    place = _Placement(rng, cfg, room)
    posing = cfg.sitting_fraction + cfg.bending_fraction > 0
    for spec in people:
        u = rng.random() if posing else 1.0  # else the base scene's standing or walking
        pose = "sitting" if u < cfg.sitting_fraction else "bending" if u < cfg.sitting_fraction + cfg.bending_fraction else spec.pose
        styled = _restyle(rng, cfg, spec, pose)
        if not cfg.varied_people:
            place.add(styled, (*spec.foot, 0.3))  # the base scene's place
            continue
        if pose == "sitting" and place.sitting(styled):
            continue
        if pose == "sitting":  # no seat found: stand instead
            styled = _restyle(rng, cfg, spec, spec.pose)
        if not place.upright(styled):
            raise RuntimeError(
                f"could not place {len(people)} people at rho {cfg.person_rho} in a {room.x_max - room.x_min:.1f} x "
                f"{room.y_max - room.y_min:.1f} m room; lower RenderConfig.num_people or person_rho"
            )
    return place


# ---------------------------------------------------------------------------- ray casting kernels
# Kernels work on structure-of-arrays tensors: the viewpoint o as three floats, ray
# directions d (3, N) and the packed parameters q (k, N) of the primitive paired with each
# ray. Hit kernels return t (N,) (inf: miss); surface kernels return world normals (3, N)
# and pattern coordinates uv (2, N) in metres.
def _to_part_frame(o, d: Tensor, q: Tensor):
    cs, sn = q[6], q[7]
    px, py, pz = o[0] - q[0], o[1] - q[1], o[2] - q[2]
    return (cs * px + sn * py, cs * py - sn * px, pz), (cs * d[0] + sn * d[1], cs * d[1] - sn * d[0], d[2])


def _to_world(q: Tensor, nx: Tensor, ny: Tensor, nz: Tensor) -> Tensor:
    cs, sn = q[6], q[7]
    n = torch.stack((cs * nx - sn * ny, sn * nx + cs * ny, nz))
    return n * torch.rsqrt((n * n).sum(0))


def _hit_box(o, d, q):  # q: cx, cy, cz, hx, hy, hz, cos, sin
    lp, ld = _to_part_frame(o, d, q)
    near = far = None
    for i in range(3):
        h, inv = q[3 + i], 1.0 / ld[i]
        t1, t2 = (-h - lp[i]) * inv, (h - lp[i]) * inv
        lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
        near = lo if near is None else torch.maximum(near, lo)
        far = hi if far is None else torch.minimum(far, hi)
    return torch.where((near <= far) & (near > 0), near, _INF)


def _surface_box(o, d, t, q):
    lp, ld = _to_part_frame(o, d, q)
    hit = [lp[i] + t * ld[i] for i in range(3)]
    # the face hit is the axis where |hit| / half extent is largest (1 on the surface)
    ax, ay, az = (hit[i].abs() / q[3 + i] for i in range(3))
    on_x = (ax >= ay) & (ax >= az)
    on_z = ~on_x & (az >= ay)
    on_y = ~(on_x | on_z)
    nx, ny, nz = (torch.where(on, torch.sign(h), 0.0) for on, h in zip((on_x, on_y, on_z), hit))
    cx, cy, cz = (hit[i] + q[3 + i] for i in range(3))  # from the box's corner
    u = torch.where(on_x, cy, cx)
    v = torch.where(on_z, cy, cz)
    return _to_world(q, nx, ny, nz), torch.stack((u, v))


def _hit_ellipsoid(o, d, q):  # q: cx, cy, cz, 1/rx, 1/ry, 1/rz, cos, sin
    lp, ld = _to_part_frame(o, d, q)
    sp = [lp[i] * q[3 + i] for i in range(3)]
    sd = [ld[i] * q[3 + i] for i in range(3)]
    a = sd[0] * sd[0] + sd[1] * sd[1] + sd[2] * sd[2]
    b = sp[0] * sd[0] + sp[1] * sd[1] + sp[2] * sd[2]
    c = sp[0] * sp[0] + sp[1] * sp[1] + sp[2] * sp[2] - 1
    disc = b * b - a * c
    t = (-b - disc.clamp_min(0).sqrt()) / a
    return torch.where((disc >= 0) & (t > 0), t, _INF)


def _surface_ellipsoid(o, d, t, q):
    lp, ld = _to_part_frame(o, d, q)
    hit = [lp[i] + t * ld[i] for i in range(3)]
    normal = _to_world(q, hit[0] * q[3] * q[3], hit[1] * q[4] * q[4], hit[2] * q[5] * q[5])
    u = torch.atan2(hit[1], hit[0]) * (q[3] * q[4]).rsqrt()
    return normal, torch.stack((u, hit[2] + 1.0 / q[5]))


def _tilted_frame(o, d: Tensor, q: Tensor):
    """Viewpoint and directions in the frames of tilted ellipsoids (q rows 6-14: R row by row, x_local = R^T (x - c))."""
    px, py, pz = o[0] - q[0], o[1] - q[1], o[2] - q[2]
    R = q[6:15]
    lp = tuple(R[i] * px + R[3 + i] * py + R[6 + i] * pz for i in range(3))
    ld = tuple(R[i] * d[0] + R[3 + i] * d[1] + R[6 + i] * d[2] for i in range(3))
    return lp, ld


def _ellipsoid_t(lp, ld, q):
    """First hit distance of rays (lp, ld) with the ellipsoids of inverse radii q[3:6], in their frames."""
    sp = [lp[i] * q[3 + i] for i in range(3)]
    sd = [ld[i] * q[3 + i] for i in range(3)]
    a = sd[0] * sd[0] + sd[1] * sd[1] + sd[2] * sd[2]
    b = sp[0] * sd[0] + sp[1] * sd[1] + sp[2] * sd[2]
    c = sp[0] * sp[0] + sp[1] * sp[1] + sp[2] * sp[2] - 1
    disc = b * b - a * c
    t = (-b - disc.clamp_min(0).sqrt()) / a
    return torch.where((disc >= 0) & (t > 0), t, _INF)


def _hit_tilted(o, d, q):  # q: cx, cy, cz, 1/rx, 1/ry, 1/rz, R (9, row by row)
    lp, ld = _tilted_frame(o, d, q)
    return _ellipsoid_t(lp, ld, q)


def _surface_tilted(o, d, t, q):
    lp, ld = _tilted_frame(o, d, q)
    hit = [lp[i] + t * ld[i] for i in range(3)]
    g = [hit[i] * q[3 + i] * q[3 + i] for i in range(3)]  # the gradient in the part frame
    R = q[6:15]
    n = torch.stack([R[3 * i] * g[0] + R[3 * i + 1] * g[1] + R[3 * i + 2] * g[2] for i in range(3)])
    u = torch.atan2(hit[1], hit[0]) * (q[3] * q[4]).rsqrt()
    return n * torch.rsqrt((n * n).sum(0)), torch.stack((u, hit[2] + 1.0 / q[5]))


def _hit_capsule(o, d, q):  # q: ax, ay, az, unit axis wx, wy, wz, length, radius
    ox, oy, oz = o[0] - q[0], o[1] - q[1], o[2] - q[2]
    wx, wy, wz, length, r = q[3], q[4], q[5], q[6], q[7]
    dw = d[0] * wx + d[1] * wy + d[2] * wz
    ow = ox * wx + oy * wy + oz * wz
    # components perpendicular to the axis
    dpx, dpy, dpz = d[0] - dw * wx, d[1] - dw * wy, d[2] - dw * wz
    opx, opy, opz = ox - ow * wx, oy - ow * wy, oz - ow * wz
    A = dpx * dpx + dpy * dpy + dpz * dpz
    B = opx * dpx + opy * dpy + opz * dpz
    r2 = r * r
    C = opx * opx + opy * opy + opz * opz - r2
    disc = B * B - A * C
    tb = (-B - disc.clamp_min(0).sqrt()) / A.clamp_min(1e-12)
    y = ow + tb * dw
    t = torch.where((disc >= 0) & (A > 1e-10) & (tb > 0) & (y >= 0) & (y <= length), tb, _INF)
    b1 = d[0] * ox + d[1] * oy + d[2] * oz
    oo = ox * ox + oy * oy + oz * oz
    for bb, cc in ((b1, oo - r2), (b1 - length * dw, oo - 2 * length * ow + length * length - r2)):
        h = bb * bb - cc
        ts = -bb - h.clamp_min(0).sqrt()
        t = torch.minimum(t, torch.where((h >= 0) & (ts > 0), ts, _INF))
    return t


def _surface_capsule(o, d, t, q):
    rel = torch.stack((o[0] - q[0] + t * d[0], o[1] - q[1] + t * d[1], o[2] - q[2] + t * d[2]))
    w = q[3:6]
    y = torch.minimum((rel * w).sum(0).clamp_min(0), q[6])
    n = rel - y * w
    n = n * torch.rsqrt((n * n).sum(0).clamp_min(1e-18))
    return n, torch.stack((torch.atan2(n[1], n[0]) * q[7], y))


def _hit_cylinder(o, d, q):  # q: cx, cy, r, z0, z1
    px, py = o[0] - q[0], o[1] - q[1]
    dx, dy, dz = d[0], d[1], d[2]
    r2, z0, z1 = q[2] * q[2], q[3], q[4]
    A = dx * dx + dy * dy
    B = px * dx + py * dy
    C = px * px + py * py - r2
    disc = B * B - A * C
    ts = (-B - disc.clamp_min(0).sqrt()) / A.clamp_min(1e-12)
    zs = o[2] + ts * dz
    t = torch.where((disc >= 0) & (A > 1e-10) & (ts > 0) & (zs >= z0) & (zs <= z1), ts, _INF)
    for zc in (z0, z1):
        tc = (zc - o[2]) / dz
        hx, hy = px + tc * dx, py + tc * dy
        t = torch.minimum(t, torch.where((tc > 0) & (hx * hx + hy * hy <= r2), tc, _INF))
    return t


def _surface_cylinder(o, d, t, q):
    hx, hy = o[0] - q[0] + t * d[0], o[1] - q[1] + t * d[1]
    hz = o[2] + t * d[2]
    r, z0, z1 = q[2], q[3], q[4]
    radial = torch.sqrt(hx * hx + hy * hy)
    top, bottom = hz >= z1 - 1e-4, hz <= z0 + 1e-4
    cap = (top | bottom) & (radial < r * 0.999)
    inv = 1.0 / radial.clamp_min(1e-9)
    zero = torch.zeros_like(hx)
    normal = torch.stack((torch.where(cap, zero, hx * inv), torch.where(cap, zero, hy * inv),
                          torch.where(cap, torch.where(top, 1.0, -1.0), zero)))
    u = torch.where(cap, hx, torch.atan2(hy, hx) * r)
    v = torch.where(cap, hy, hz - z0)
    return normal, torch.stack((u, v))


_HIT = {"box": _hit_box, "ellipsoid": _hit_ellipsoid, "capsule": _hit_capsule, "cylinder": _hit_cylinder, "tilted_ellipsoid": _hit_tilted}
_SURFACE = {"box": _surface_box, "ellipsoid": _surface_ellipsoid, "capsule": _surface_capsule, "cylinder": _surface_cylinder,
            "tilted_ellipsoid": _surface_tilted}


def _pack(kind: str, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kernel parameters ``(k, n)``, bounding sphere centres ``(n, 3)`` and radii ``(n,)``."""
    p = params
    if kind in ("box", "ellipsoid"):
        size = p[:, 3:6] if kind == "box" else 1.0 / p[:, 3:6]
        q = np.concatenate((p[:, 0:3], size, np.cos(p[:, 6:7]), np.sin(p[:, 6:7])), 1)
        radius = np.linalg.norm(p[:, 3:6], axis=1) if kind == "box" else p[:, 3:6].max(1)
        return q.T, p[:, 0:3], radius
    if kind == "tilted_ellipsoid":
        q = np.concatenate((p[:, 0:3], 1.0 / p[:, 3:6], _tilted_frames(p).reshape(-1, 9)), 1)
        return q.T, p[:, 0:3], p[:, 3:6].max(1)
    if kind == "capsule":
        axis = p[:, 3:6] - p[:, 0:3]
        length = np.linalg.norm(axis, axis=1)
        unit = np.where(length[:, None] > 1e-9, axis / np.maximum(length, 1e-9)[:, None], [0.0, 0.0, 1.0])
        q = np.concatenate((p[:, 0:3], unit, length[:, None], p[:, 6:7]), 1)
        return q.T, (p[:, 0:3] + p[:, 3:6]) / 2, length / 2 + p[:, 6]
    centre = np.stack((p[:, 0], p[:, 1], (p[:, 3] + p[:, 4]) / 2), 1)
    return p.T, centre, np.hypot(p[:, 2], (p[:, 4] - p[:, 3]) / 2)


# ---------------------------------------------------------------------------- patterns
_HASH_TABLE = torch.rand(1 << 16, generator=torch.Generator().manual_seed(0))  # fixed pseudo-random values


def _hash01(a: Tensor, b: Tensor, salt: Tensor) -> Tensor:
    """Deterministic pseudo-random values in [0, 1) for int32 cells (a, b) and a salt (a table lookup)."""
    table = _HASH_TABLE.to(a.device)
    return table.index_select(0, (a * 1237 + b * 7919 + salt * 2713) & 0xFFFF)


def _pattern(name: str, u: Tensor, v: Tensor, salt: Tensor) -> tuple[Tensor, Tensor | None]:
    """Mix factor towards ``color2`` and a brightness factor; u, v are in pattern periods."""
    fu, fv = torch.floor(u), torch.floor(v)
    if name == "stripes":
        return (v - fv < 0.5).to(u.dtype), None
    if name == "checks":
        return torch.remainder(fu + fv, 2.0), None
    if name == "tiles":
        grout = ((u - fu) < 0.035) | ((v - fv) < 0.035)
        return grout.to(u.dtype), 0.9 + 0.2 * _hash01(fu.int(), fv.int(), salt)
    if name == "planks":
        row = fv.int()
        along = u * 0.25 + 7.0 * _hash01(row, torch.zeros_like(row), salt)
        seam = ((v - fv) < 0.05) | ((along - torch.floor(along)) < 0.012)
        grain = 0.5 + 0.5 * torch.sin(u * 5.0 + 2.0 * torch.sin(v * 9.0 + fv))
        bright = 0.85 + 0.3 * _hash01(row, torch.floor(along).int(), salt + 1)
        return torch.where(seam, 1.0, 0.35 * grain), bright
    if name == "speckle":
        return _hash01(fu.int(), fv.int(), salt), None
    if name == "mosaic":
        cu, cv = fu.int(), fv.int()
        return (_hash01(cu, cv, salt) > 0.55).to(u.dtype), 0.7 + 0.6 * _hash01(cu, cv, salt + 7)
    if name == "skirting":
        return (v < 1.0).to(u.dtype), None
    if name == "plaid":  # two crossing sets of bands of unequal width, with thin lines
        a, b = (u - fu < 0.38).to(u.dtype), (v - fv < 0.3).to(u.dtype)
        thin = ((u - fu - 0.65).abs() < 0.035) | ((v - fv - 0.62).abs() < 0.035)
        return 0.5 * (a + b), torch.where(thin, 0.7, 1.0)
    if name == "noise":  # three octaves of value noise
        mix = torch.zeros_like(u)
        for octave, weight in ((1.0, 0.55), (2.7, 0.3), (7.3, 0.15)):
            mix += weight * _value_noise(u * octave, v * octave, salt + int(octave * 10))
        return ((mix - 0.5) * 2.2 + 0.5).clamp_(0, 1), None
    if name == "blobs":  # a disc of random size and place in each cell
        cu, cv = fu.int(), fv.int()
        du, dv = u - fu - 0.5 - 0.25 * (_hash01(cu, cv, salt) - 0.5), v - fv - 0.5 - 0.25 * (_hash01(cu, cv, salt + 3) - 0.5)
        radius = 0.12 + 0.25 * _hash01(cu, cv, salt + 5)
        return ((du * du + dv * dv < radius * radius) & (_hash01(cu, cv, salt + 9) < 0.8)).to(u.dtype), None
    if name == "print":  # printed marks: a logo or lines of text-like dashes in each cell
        cu, cv = fu.int(), fv.int()
        x, y = u - fu, v - fv
        kind = _hash01(cu, cv, salt)
        row = torch.floor(y * 7)
        word = torch.floor(x * (5 + 4 * _hash01(cu, cv, salt + 1)))
        text = (y * 7 - row > 0.35) & (row >= 1) & (row <= 5) & (x > 0.1) & (x < 0.9)
        text &= _hash01(word.int() + cu * 31, row.int() + cv * 17, salt + 2) > 0.3
        logo = ((x - 0.5) ** 2 + (y - 0.5) ** 2 < 0.09) & ((_hash01(cu, cv, salt + 4) > 0.5) | ((x - 0.5).abs() > 0.08))
        return torch.where(kind < 0.35, logo, text & (kind < 0.8)).to(u.dtype), None
    if name == "bands":  # stripes of random widths and shades
        cv = fv.int()
        return (_hash01(cv, torch.zeros_like(cv), salt) > 0.5).to(u.dtype), 0.8 + 0.4 * _hash01(cv, torch.ones_like(cv), salt)
    raise KeyError(name)


def _value_noise(u: Tensor, v: Tensor, salt: Tensor) -> Tensor:
    """Smooth noise in [0, 1): bilinear interpolation (smoothstep weights) of hashed lattice values."""
    fu, fv = torch.floor(u), torch.floor(v)
    a, b = fu.int(), fv.int()
    x, y = u - fu, v - fv
    x, y = x * x * (3 - 2 * x), y * y * (3 - 2 * y)
    top = torch.lerp(_hash01(a, b, salt), _hash01(a + 1, b, salt), x)
    bottom = torch.lerp(_hash01(a, b + 1, salt), _hash01(a + 1, b + 1, salt), x)
    return torch.lerp(top, bottom, y)


def _linear(c) -> list[float]:
    """Display colour to linear light; the renderer encodes with gamma 2 (``sqrt``)."""
    return [float(x) ** 2 for x in c]


def _nonzero(mask: Tensor) -> Tensor:
    """Indices ``(K,)`` of the true entries of a 1-D bool tensor."""
    return mask.nonzero().squeeze(1)


# ---------------------------------------------------------------------------- renderer
class SceneRenderer:
    """Samples and renders synthetic scenes for one camera.

    Args:
        camera: any camera model (:class:`UnifiedCamera`, :class:`~omnidrl.ocam.OCamCamera`);
            its viewpoint must lie inside the rooms (the default rooms are 2.6–3.4 m high
            around the world origin; ``config.room_height`` sets them for a camera on the
            ceiling).
        config: sampling ranges and sensor settings; ``config.size`` must equal the
            camera's ``image_size``.

    The imaged pixels' rays (float32), the field of view and the culling tiles are
    computed once here, on the camera's device; internally, pixels are numbered in the
    order of the imaged pixels (F of them), with F as a sentinel.
    """

    def __init__(self, camera: UnifiedCamera, config: RenderConfig = RenderConfig()) -> None:
        if not isinstance(camera, CameraModel):
            raise TypeError(f"camera must be an UnifiedCamera, got {type(camera).__name__}")
        if not isinstance(config, RenderConfig):
            raise TypeError(f"config must be a RenderConfig, got {type(config).__name__}")
        if tuple(camera.image_size) != config.size:
            raise ValueError(
                f"config.image_size {config.size} (width, height) does not match camera.image_size {tuple(camera.image_size)}"
            )
        imaged, body = _fov_regions(camera, config)
        self.camera, self.config = camera, config
        dev = camera.device
        self._device = dev
        W, H = camera.image_size
        self._shape = (H, W)
        self._hw = hw = H * W
        self._viewpoint = camera.center.detach().cpu().double().numpy()
        self._o = tuple(float(x) for x in self._viewpoint)
        rays64 = camera.pixel_rays()[0].reshape(-1, 3)
        flat = imaged.reshape(-1)
        self._fov_idx = _nonzero(flat)  # (F,) pixel of each imaged position
        F = self._n = len(self._fov_idx)
        self._body_idx = _nonzero(body.reshape(-1))
        self._outer_cpu = _nonzero(~(flat | body.reshape(-1))).cpu()
        fov_rays = torch.cat((rays64.index_select(0, self._fov_idx), rays64.new_tensor([[0.0, 0.0, 1.0]])))
        self._d = fov_rays.T.to(torch.float32).contiguous()  # (3, F + 1), sentinel ray at F
        d = self._d[:, :F]
        self._neg = d < 0
        self._inv = 1.0 / torch.where(d == 0, torch.full_like(d, 1e-30), d)
        # the room surface (ROOM_SURFACES) each ray reaches if it ends on an x, y or z wall
        self._surf_code = self._neg.long() + torch.tensor([[0], [2], [4]], device=dev)
        # culling tiles: imaged positions (T, TILE²) (F where none), cone axes and angular radii
        position = torch.full((hw + 1,), F, dtype=torch.long, device=dev)
        position[self._fov_idx] = torch.arange(F, device=dev)
        ty, tx = -(-H // _TILE), -(-W // _TILE)
        r = torch.arange(ty, device=dev)[:, None, None, None] * _TILE + torch.arange(_TILE, device=dev)[None, None, :, None]
        c = torch.arange(tx, device=dev)[None, :, None, None] * _TILE + torch.arange(_TILE, device=dev)[None, None, None, :]
        idx = position[torch.where((r < H) & (c < W), r * W + c, hw).reshape(-1, _TILE * _TILE)]
        idx = idx[(idx < F).any(1)]
        inside = idx < F
        tile_rays = fov_rays[idx] * inside[..., None]
        axis = tile_rays.sum(1)
        axis = axis / torch.linalg.vector_norm(axis, dim=1, keepdim=True)
        cos = torch.where(inside, (tile_rays * axis[:, None]).sum(-1), torch.ones_like(idx, dtype=fov_rays.dtype))
        radius = torch.arccos(cos.amin(1).clamp(-1, 1)) + 1e-4
        self._tile_idx = idx
        self._tile_count = inside.sum(1)
        self._tile_axis = axis.T.to(torch.float32).contiguous()  # (3, T)
        self._tile_cos = torch.cos(radius).to(torch.float32)
        self._tile_sin = torch.sin(radius).to(torch.float32)
        self._noise_bank: Tensor | None = None
        self._rim: Tensor | None = None

    # ------------------------------------------------------------------ sampling
    def sample_scene(self, seed: int) -> Scene:
        """The scene of ``seed``: room, furniture, fixtures, lights and people (no rendering).

        The base scene comes from ``default_rng(seed)``; the variety options that are on
        (see :class:`RenderConfig`) draw from ``default_rng([seed, 2])``.
        """
        seed = _check_seed(seed)
        cfg = self.config
        rng = np.random.default_rng(seed)
        vary = np.random.default_rng([seed, 2])
        style = cfg.room_style if cfg.room_style is not None else cfg.room_styles[int(rng.integers(len(cfg.room_styles)))]
        room = _sample_room(rng, style)
        if cfg.room_height is not None:
            room = dataclasses.replace(room, height=float(vary.uniform(*cfg.room_height)))
        people = _sample_people(rng, cfg, room)
        parts: list[Part] = []
        placed = None
        if cfg.varied_people or cfg.body_variety > 0 or cfg.clothing_variety or cfg.carry_fraction > 0 or cfg.gesture_fraction > 0:
            placed = _vary_people(vary, cfg, room, people)
            people = placed.people
            parts += placed.parts
        lay = _Layout(rng, room, people, cfg.keep_clear)
        if placed is not None:
            lay.circles += [(x, y, math.hypot(hx, hy)) for x, y, _, hx, hy in placed.rects]
            lay.tops += placed.lay.tops
        for name, lo, hi in _FIXTURES[style]:
            for _ in range(int(rng.integers(lo, hi + 1))):
                parts += _build(name, rng, lay, style)
        names, weights = zip(*_FURNITURE[style])
        prob = np.asarray(weights, dtype=np.float64) / sum(weights)
        for _ in range(int(rng.integers(cfg.furniture[0], cfg.furniture[1] + 1))):
            parts += _build(names[int(rng.choice(len(names), p=prob))], rng, lay, style)
        lights, panels = _sample_lights(rng, style, room)
        tint = _pick(rng, ((1.0, 0.93, 0.82), (1.0, 1.0, 1.0), (0.92, 0.97, 1.05)))
        ambient, exposure, body_grey = float(rng.uniform(0.25, 0.45)), float(rng.uniform(*cfg.exposure)), float(rng.uniform(0.12, 0.3))
        shadow, shadow_length = 1.0, 0.0
        lay.rng = vary  # what follows belongs to the variety options
        if cfg.distractors[1] > 0:
            for _ in range(int(vary.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
                parts += _distractor(vary, lay, room)
        if cfg.clutter[1] > 0:
            for _ in range(int(vary.integers(cfg.clutter[0], cfg.clutter[1] + 1))):
                parts += _clutter(vary, lay)
        if cfg.light_variety:
            lights, ambient, tint, shadow, shadow_length = _vary_lights(vary, room)
        if cfg.texture_fraction > 0:
            room, parts = _repaint(vary, cfg.texture_fraction, room, parts)
        return Scene(
            seed=seed, room_style=style, room=room, parts=tuple(parts + panels), people=tuple(people), lights=tuple(lights),
            ambient=ambient, tint=tuple(float(x) for x in tint), exposure=exposure, body_grey=body_grey,
            shadow=shadow, shadow_length=shadow_length,
        )

    def render(self, seed: int, return_ids: bool = False) -> RenderedScene:
        """Sample and render the scene of ``seed`` (see :meth:`render_scene`)."""
        return self.render_scene(self.sample_scene(seed), return_ids=return_ids)

    def render_many(self, seeds: Sequence[int], progress: bool = False) -> list[RenderedScene]:
        """:meth:`render` for each seed, in order, with a tqdm bar when ``progress``."""
        from tqdm import tqdm

        return [self.render(s) for s in tqdm(list(seeds), desc="render", unit="img", disable=not progress)]

    # ------------------------------------------------------------------ rendering
    def render_scene(self, scene: Scene, return_ids: bool = False) -> RenderedScene:
        """Render ``scene``: image ``(3, H, W)`` uint8 and per-person ground truth.

        With ``return_ids`` the person-id and depth buffers are filled (see
        :class:`RenderedScene`).
        """
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
        room = scene.room
        ox, oy, oz = self._o
        if not (room.contains(ox, oy) and 0 < oz < room.height):
            raise ValueError(f"the camera viewpoint {self._viewpoint.tolist()} is outside the scene's room")
        dev, F, long = self._device, self._n, torch.long

        # primitives (people's last) and materials (the 6 room surfaces first)
        body_parts = [person_parts(p) for p in scene.people]
        parts = list(scene.parts) + [q for pp in body_parts for q in pp]
        owners = [-1] * len(scene.parts) + [k for k, pp in enumerate(body_parts) for _ in pp]
        materials: dict[Material, int] = {}
        room_mats = [materials.setdefault(m, len(materials)) for m in (*room.walls, room.ceiling, room.floor)]
        part_mat = [materials.setdefault(p.material, len(materials)) for p in parts]

        # the room, everywhere: distance, surface id (ROOM_SURFACES), normal, pattern coordinates,
        # material; the normals live in rows 0-2 of the shading features (see _shade)
        features = torch.empty((9, F), dtype=torch.float32, device=dev)
        normal = features[0:3]
        depth, surf, uv = self._room(room, normal)
        mat = torch.tensor(room_mats, dtype=long, device=dev).index_select(0, surf)
        depth = torch.cat((depth, depth.new_full((1,), _INF)))  # (F + 1,)

        # candidate (primitive, position) pairs from one cull over all parts, sorted by kind;
        # a primitive's global id is its rank in `order`
        order, packed = [], []
        for kind in PART_KINDS:
            index = [i for i, p in enumerate(parts) if p.kind == kind]
            if index:
                packed.append((kind, len(order), *_pack(kind, np.array([parts[i].params for i in index], dtype=np.float64))))
                order += index
        cand, kinds = [], {}
        if order:
            prim, pos = self._cull(np.concatenate([p[3] for p in packed]), np.concatenate([p[4] for p in packed]))
            bounds = torch.searchsorted(prim, torch.tensor([p[1] for p in packed] + [len(order)], device=dev)).tolist()
            for (kind, off, q, _, _), lo, hi in zip(packed, bounds[:-1], bounds[1:]):
                qt = torch.as_tensor(q, dtype=torch.float32, device=dev)
                kinds[kind] = (qt, off)
                if hi > lo:
                    pk, ps = prim[lo:hi], pos[lo:hi]
                    t = _HIT[kind](self._o, self._d.index_select(1, ps), qt.index_select(1, pk - off))
                    keep = _nonzero(t < depth.index_select(0, ps))
                    cand.append((kind, pk.index_select(0, keep), ps.index_select(0, keep), t.index_select(0, keep)))
        order_t = torch.tensor(order, dtype=long, device=dev)
        mat_of = torch.tensor(part_mat, dtype=long, device=dev).index_select(0, order_t) if order else order_t
        own_of = torch.tensor(owners, dtype=long, device=dev).index_select(0, order_t) if order else order_t

        # z-buffer: the nearest hit per position, ties to the larger id
        winner = torch.full((F + 1,), -1, dtype=long, device=dev)
        n_people = len(scene.people)
        covered = torch.zeros(n_people, dtype=long, device=dev)
        if cand:
            gid = torch.cat([c[1] for c in cand])
            pos = torch.cat([c[2] for c in cand])
            t = torch.cat([c[3] for c in cand])
            depth.scatter_reduce_(0, pos, t, "amin")
            front = _nonzero(t == depth.index_select(0, pos))
            winner.scatter_reduce_(0, pos.index_select(0, front), gid.index_select(0, front), "amax")
            win = torch.zeros_like(t, dtype=torch.bool).index_fill_(0, front, True)
            win &= gid == winner.index_select(0, pos)
            if n_people:  # positions each person covers with no other object
                who = own_of.index_select(0, gid)
                mine = _nonzero(who >= 0)
                cover = torch.zeros(n_people * (F + 1), dtype=torch.bool, device=dev)
                cover.index_fill_(0, who.index_select(0, mine) * (F + 1) + pos.index_select(0, mine), True)
                covered = cover.view(n_people, F + 1).sum(1)
            start = 0
            for kind, g, _, _ in cand:
                stop = start + len(g)
                w = _nonzero(win[start:stop])
                if len(w):
                    gw, pw, tw = g.index_select(0, w), pos[start:stop].index_select(0, w), t[start:stop].index_select(0, w)
                    qt, off = kinds[kind]
                    n, c = _SURFACE[kind](self._o, self._d.index_select(1, pw), tw, qt.index_select(1, gw - off))
                    normal.index_copy_(1, pw, n)
                    uv.index_copy_(1, pw, c)
                    mat.index_copy_(0, pw, mat_of.index_select(0, gw))
                start = stop
        seen = winner[:F]
        floor = _nonzero((surf == 5) & (seen < 0))
        sensor = self._sensor(scene.seed)
        colour = self._shade(scene, list(materials), depth[:F], features, uv, mat, floor, parts, sensor)
        image = self._finish(scene, colour, sensor)

        # ground truth
        visible = torch.zeros(n_people, dtype=long, device=dev)
        if n_people and order:
            who = own_of.index_select(0, seen.index_select(0, _nonzero(seen >= 0)))
            visible = torch.bincount(who.index_select(0, _nonzero(who >= 0)), minlength=n_people)
        people = []
        for k, (spec, pp) in enumerate(zip(scene.people, body_parts)):
            total = int(covered[k])
            people.append(PersonTruth(
                box=person_box(pp, self._viewpoint, self.config.box_margin), foot=(spec.foot[0], spec.foot[1], 0.0),
                visible=float(visible[k]) / total if total else 0.0, height=spec.height, pose=spec.pose, heading=spec.heading,
            ))
        ids = dep = None
        if return_ids:
            lookup = torch.cat((torch.tensor([-1], dtype=long, device=dev), own_of))  # shifted: winner -1 -> -1
            ids = torch.full((self._hw,), -1, dtype=long, device=dev)
            ids.index_copy_(0, self._fov_idx, lookup.index_select(0, seen + 1))
            dep = torch.full((self._hw,), _INF, dtype=torch.float32, device=dev).index_copy_(0, self._fov_idx, depth[:F])
            ids, dep = ids.reshape(self._shape), dep.reshape(self._shape)
        return RenderedScene(image=image, people=people, room_style=scene.room_style, seed=scene.seed, person_ids=ids, depth=dep)

    # ------------------------------------------------------------------ internals
    def _cull(self, centre: np.ndarray, radius: np.ndarray) -> tuple[Tensor, Tensor]:
        """(primitive, position) pairs whose tile cone meets the cone of the primitive's bounding sphere."""
        v = centre - self._viewpoint
        dist = np.maximum(np.linalg.norm(v, axis=1), 1e-6)
        f32 = dict(dtype=torch.float32, device=self._device)
        axis = torch.as_tensor(v / dist[:, None], **f32)
        sin_a = np.minimum(radius / dist, 1.0)
        cos_a = torch.as_tensor(np.sqrt(1 - sin_a * sin_a), **f32)
        sin_a = torch.as_tensor(sin_a, **f32)
        # the angle between the cone axes must not exceed the sum of the half angles
        threshold = torch.outer(cos_a, self._tile_cos) - torch.outer(sin_a, self._tile_sin) - 1e-5
        hit = axis @ self._tile_axis >= threshold
        hit |= torch.as_tensor(radius >= dist, device=self._device)[:, None]
        prim, tile = hit.nonzero(as_tuple=True)
        pos = self._tile_idx.index_select(0, tile).view(-1)
        pos = pos.index_select(0, _nonzero(pos < self._n))  # row by row, so each tile's positions stay together
        return prim.repeat_interleave(self._tile_count.index_select(0, tile)), pos

    def _room(self, room: Room, normal: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Room hits at every imaged position: distance (F,), surface id (F,), uv (2, F); normals into ``normal`` (3, F)."""
        ox, oy, oz = self._o
        neg, inv, d = self._neg, self._inv, self._d[:, : self._n]
        tx = torch.where(neg[0], room.x_min - ox, room.x_max - ox).mul_(inv[0])
        ty = torch.where(neg[1], room.y_min - oy, room.y_max - oy).mul_(inv[1])
        tz = torch.where(neg[2], -oz, room.height - oz).mul_(inv[2])
        t = torch.minimum(torch.minimum(tx, ty), tz)
        on_x, on_z = tx == t, (tz == t) & (tx != t)
        surf = torch.where(on_x, self._surf_code[0], torch.where(on_z, self._surf_code[2], self._surf_code[1]))
        normals = torch.tensor([[-1, 1, 0, 0, 0, 0], [0, 0, -1, 1, 0, 0], [0, 0, 0, 0, -1, 1]], dtype=torch.float32, device=d.device)
        hx, hy, hz = ox + t * d[0], oy + t * d[1], oz + t * d[2]
        uv = torch.stack((torch.where(on_x, hy, hx), torch.where(on_z, hy, hz)))
        torch.index_select(normals, 1, surf, out=normal)
        return t, surf, uv

    def _shade(self, scene: Scene, mats: list[Material], t, features, uv, mat, floor, parts, sensor: "_Sensor") -> Tensor:
        """Linear shading, exposure and gamma-2 encoding: colours (3, F) in [0, 255].

        ``features`` (9, F) holds the normals in rows 0-2; the other rows are filled here.
        """
        dev, F = self._device, self._n
        table = torch.tensor(
            [[*_linear(m.color), *_linear(m.color2 if m.color2 is not None else m.color), 1 / m.scale, m.emission] for m in mats],
            dtype=torch.float32, device=dev,
        ).T
        rows = table.index_select(1, mat)  # (8, F): colour 1, colour 2, 1 / scale, emission
        pattern = torch.tensor([PATTERNS.index(m.pattern) for m in mats], dtype=torch.uint8, device=dev).index_select(0, mat)
        u, v = uv[0] * rows[6], uv[1] * rows[6]
        if any(m.angle for m in mats):  # turned patterns
            angle = torch.tensor([m.angle for m in mats], dtype=torch.float32, device=dev).index_select(0, mat)
            c, s = torch.cos(angle), torch.sin(angle)
            u, v = u * c - v * s, u * s + v * c
        salt = mat.int()
        mix = torch.zeros_like(t)
        bright = torch.ones_like(t)
        counts = torch.bincount(pattern, minlength=len(PATTERNS)).tolist()
        for k, name in enumerate(PATTERNS):
            if k == 0 or counts[k] == 0:
                continue
            if counts[k] > F // 4:  # common: evaluate everywhere and merge, cheaper than gathering
                m, b = _pattern(name, u, v, salt)
                here = pattern == k
                mix = torch.where(here, m, mix)
                if b is not None:
                    bright = torch.where(here, b, bright)
            else:
                sel = _nonzero(pattern == k)
                m, b = _pattern(name, u.index_select(0, sel), v.index_select(0, sel), salt.index_select(0, sel))
                mix.index_copy_(0, sel, m)
                if b is not None:
                    bright.index_copy_(0, sel, b)
        albedo = torch.lerp(rows[0:3], rows[3:6], mix).mul_(bright)

        # Lambertian point lights with a soft inverse-square fall-off I (n · l) / (|l|² + 1)^1.5,
        # l = L - p, all lights in one matrix product: n · l and |l|² + 1 are linear in the
        # per-pixel features (n, -n · p, p, |p|² + 1, 1)
        d = self._d[:, :F]
        nx, ny, nz = features[0], features[1], features[2]
        px, py, pz = (torch.mul(d[i], t, out=features[4 + i]).add_(self._o[i]) for i in range(3))
        torch.mul(nx, px, out=features[3]).addcmul_(ny, py).addcmul_(nz, pz).neg_()
        torch.mul(px, px, out=features[7]).addcmul_(py, py).addcmul_(pz, pz).add_(1)
        features[8].fill_(1)
        L = np.array([light.position for light in scene.lights], dtype=np.float64).reshape(-1, 3)
        intensity = np.array([light.intensity for light in scene.lights], dtype=np.float64)
        k = len(L)
        coef = np.zeros((2 * k, 9))
        coef[:k, 0:3], coef[:k, 3] = L * intensity[:, None], intensity
        coef[k:, 4:7], coef[k:, 7], coef[k:, 8] = -2 * L, 1.0, (L * L).sum(1)
        lin = torch.as_tensor(coef, dtype=torch.float32, device=dev) @ features
        fall = lin[k:].rsqrt_()
        terms = lin[:k].clamp_min_(0).mul_(fall).mul_(fall).mul_(fall)
        if any(light.color != (1.0, 1.0, 1.0) for light in scene.lights):  # one colour per light: (3, F)
            colours = torch.tensor([light.color for light in scene.lights], dtype=torch.float32, device=dev).reshape(-1, 3)
            shade = (colours.T @ terms).add_(scene.ambient)
        else:
            shade = terms.sum(0).add_(scene.ambient)
        shadow = self._floor_shadows(scene, floor, parts)
        if shadow is not None:
            shade *= shadow
        # exposure, then gamma 2 to [0, 255]: 255 sqrt(x) = sqrt(255² x); + 0.5 rounds when cast to uint8
        gain = scene.exposure * 255.0**2
        tint = torch.tensor(scene.tint, dtype=torch.float32, device=dev)[:, None] * gain
        colour = albedo.mul_(torch.addcmul(rows[7] * gain, shade, tint))
        if sensor.gains is not None:  # white balance
            colour.mul_(torch.tensor(sensor.gains, dtype=torch.float32, device=dev)[:, None])
        if sensor.vignetting > 0:
            colour.mul_(1 - sensor.vignetting * self._rim_radius() ** 2.5)
        colour.clamp_(0, 255.0**2).sqrt_()
        if sensor.gamma != 1.0 or sensor.contrast != 1.0:  # tone curve on display values, about mid grey
            colour.div_(255.0).pow_(sensor.gamma).sub_(0.5).mul_(sensor.contrast).add_(0.5).clamp_(0, 1).mul_(255.0)
        colour.add_(0.5)
        if sensor.noise > 0:
            # sensor noise: a window of a fixed Gaussian field at a per-scene offset, with a per-scene sign
            if self._noise_bank is None:
                gen = torch.Generator(device="cpu").manual_seed(0)
                self._noise_bank = torch.randn((3, F + 4096), generator=gen).to(dev)
            offset, sign = np.random.default_rng([scene.seed, 1]).integers(0, 4096, 2)
            colour.add_(self._noise_bank[:, offset : offset + F], alpha=255.0 * sensor.noise * (1 if sign % 2 else -1))
        return colour

    def _rim_radius(self) -> Tensor:
        """Each imaged position's distance from the image of the optical axis over the largest one (F,)."""
        if self._rim is None:
            centre = self.camera.project(torch.tensor([0.0, 0.0, 1.0], dtype=self.camera.dtype, device=self._device))
            H, W = self._shape
            v, u = self._fov_idx // W, self._fov_idx % W
            r = torch.hypot(u.to(centre.dtype) - centre[0], v.to(centre.dtype) - centre[1])
            self._rim = (r / r.max().clamp_min(1e-9)).to(torch.float32)
        return self._rim

    def _sensor(self, seed: int) -> "_Sensor":
        """The sensor settings of one image: fixed values as configured, ranges drawn from ``default_rng([seed, 3])``."""
        cfg = self.config
        rng = np.random.default_rng([seed, 3])
        noise = float(rng.uniform(*cfg.noise)) if _spread(cfg.noise) else cfg.noise
        blur = float(rng.uniform(*cfg.blur)) if _spread(cfg.blur) else cfg.blur
        jpeg = cfg.jpeg_quality
        if _spread(jpeg):
            jpeg = int(rng.integers(jpeg[0], jpeg[1] + 1))
        gains = tuple(float(g) for g in rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3)) if cfg.white_balance > 0 else None
        vignetting = float(rng.uniform(0, cfg.vignetting)) if cfg.vignetting > 0 else 0.0
        gamma = float(rng.uniform(*cfg.gamma)) if tuple(cfg.gamma) != (1.0, 1.0) else 1.0
        contrast = float(rng.uniform(*cfg.contrast)) if tuple(cfg.contrast) != (1.0, 1.0) else 1.0
        return _Sensor(noise, blur, jpeg, gains, vignetting, gamma, contrast)

    def _floor_shadows(self, scene: Scene, floor: Tensor, parts: Sequence[Part]) -> Tensor | None:
        """Soft contact shadows at floor positions ``floor`` under people and floor-standing parts: factors (F,)."""
        blobs = []  # x, y, rx, ry, yaw, strength
        person, thing = min(0.45 * scene.shadow, 0.95), min(0.35 * scene.shadow, 0.95)
        for p in scene.people:
            blobs.append((p.foot[0], p.foot[1], 0.32 * p.build, 0.22 * p.build, p.heading, person))
        for part in parts:
            k, q = part.kind, part.params
            if part.material.emission > 0 or _part_bottom(k, q) > 0.05:
                continue
            if k == "box" and min(q[3], q[4]) > 0.03:
                blobs.append((q[0], q[1], 1.15 * q[3] + 0.05, 1.15 * q[4] + 0.05, q[6], thing))
            elif k == "cylinder" and q[2] > 0.05:
                blobs.append((q[0], q[1], 1.3 * q[2] + 0.03, 1.3 * q[2] + 0.03, 0.0, thing))
        if not blobs or floor.numel() == 0:
            return None
        dev, F = self._device, self._n
        b = np.array(blobs, dtype=np.float64)
        if scene.shadow_length > 0 and scene.lights:  # stretched away from the nearest light
            L = np.array([light.position[:2] for light in scene.lights], dtype=np.float64)
            away = b[:, None, :2] - L[None]
            away = away[np.arange(len(b)), np.argmin((away * away).sum(-1), 1)]
            away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
            size = 0.5 * (b[:, 2] + b[:, 3])
            b[:, :2] += (0.5 * scene.shadow_length * size)[:, None] * away
            b[:, 2], b[:, 3], b[:, 4] = size * (1 + scene.shadow_length), size, np.arctan2(away[:, 1], away[:, 0])
        # cut at 1.6 radii, where the factor is within 4 % of 1
        prim, pos = self._cull(np.stack((b[:, 0], b[:, 1], np.zeros(len(b))), 1), 1.6 * np.maximum(b[:, 2], b[:, 3]))
        is_floor = torch.zeros(F + 1, dtype=torch.bool, device=dev).index_fill_(0, floor, True)
        keep = _nonzero(is_floor.index_select(0, pos))
        prim, pos = prim.index_select(0, keep), pos.index_select(0, keep)
        factor = torch.ones(F, dtype=torch.float32, device=dev)
        if pos.numel():
            q = torch.as_tensor(np.concatenate((b[:, :2], 1 / b[:, 2:4], np.cos(b[:, 4:5]), np.sin(b[:, 4:5]), b[:, 5:6]), 1).T,
                                dtype=torch.float32, device=dev).index_select(1, prim)
            d = self._d.index_select(1, pos)
            t = -self._o[2] / d[2]
            x = self._o[0] - q[0] + t * d[0]
            y = self._o[1] - q[1] + t * d[1]
            lx, ly = (q[4] * x + q[5] * y) * q[2], (q[4] * y - q[5] * x) * q[3]
            factor.scatter_reduce_(0, pos, 1 - q[6] * torch.exp(-(lx * lx + ly * ly)), "prod")
        return factor

    def _finish(self, scene: Scene, colour: Tensor, sensor: "_Sensor") -> Tensor:
        """The image from imaged colours (3, F) in [0, 255], with blur and JPEG: ``(3, H, W)`` uint8."""
        import cv2

        H, W = self._shape
        img = torch.zeros((3, self._hw), dtype=torch.float32, device=self._device)
        img.index_copy_(1, self._fov_idx, colour).index_fill_(1, self._body_idx, 255.0 * scene.body_grey + 0.5)
        planes = img.reshape(3, H, W).cpu().numpy()
        if sensor.blur > 0:
            planes = np.stack([cv2.GaussianBlur(p, (0, 0), sensor.blur) for p in planes])
        out = np.clip(planes, 0, 255, out=planes).astype(np.uint8)
        if sensor.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[::-1].transpose(1, 2, 0)), [cv2.IMWRITE_JPEG_QUALITY, int(sensor.jpeg_quality)])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR).transpose(2, 0, 1)[::-1])
        image = torch.from_numpy(out).reshape(3, -1).index_fill_(1, self._outer_cpu, 0)
        return image.reshape(3, H, W).to(self._device)


@dataclass(frozen=True)
class _Sensor:
    """One image's sensor settings (see :class:`RenderConfig`)."""

    noise: float
    blur: float
    jpeg_quality: int | None
    gains: tuple[float, float, float] | None
    vignetting: float
    gamma: float
    contrast: float


def _check_seed(seed) -> int:
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)
