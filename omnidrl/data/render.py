"""Synthetic omnidirectional indoor scenes with exact pedestrian ground truth.

Frames and pixel conventions are those of :mod:`omnidrl.camera`; boxes ``(ρ, β, z, w, h)``
are those of :mod:`omnidrl.geometry`.

Image formation
---------------
Every pixel's world ray comes from :meth:`UnifiedCamera.pixel_rays`, so the distortion of
any calibration (ξ, K, k1, k2, p1, p2, pose) is exact. Rays start at the viewpoint
``camera.center`` and meet the scene analytically: the room (an axis-aligned box: floor,
four walls, ceiling) and :class:`Part` primitives — boxes turned about Z, ellipsoids
turned about Z, capsules (any axis) and vertical cylinders. The first hit along each ray
is kept (a z-buffer over all primitives).

The mirror images a ray when its polar angle θ from the mirror axis (the camera z axis;
θ = 0 looks straight down for :func:`omnidrl.camera.look_down_pose`) satisfies
``body_angle_deg < θ ≤ 90° + max_elevation_deg`` (:func:`fov_mask`). Rays closer to the
axis see the camera body (a grey disc); everything else is black (the outer disc).

Shading is linear RGB: albedo (procedural patterns: tiles, planks, carpet, stripes,
checks, posters) times an ambient term plus Lambertian point lights with a soft
inverse-square fall-off, soft contact shadows on the floor, emissive light panels,
windows and screens (no cast shadows). An exposure factor is drawn per scene and the
result is encoded with gamma 2 (display value = √linear, material colours are given as
display values). Gaussian noise (``noise``, in [0, 1] display units) is added to the
imaged pixels, then the image is optionally blurred (Gaussian, ``blur`` pixels) and
JPEG-compressed (``jpeg_quality``); the outer disc is exactly black in the final image.

People
------
A pedestrian (:class:`PersonSpec`, :func:`person_parts`) is built from 18–19 primitives
(head, hair, neck, torso, shoulders, pelvis, upper arms, forearms, hands, thighs, shins,
feet, an optional backpack) with its standing height in ``person_height``, a standing or
walking pose, clothing colours and patterns and a skin tone. People stand on the floor
(3 mm above it, so that the box bottom z = 0 lies strictly below their pixels) at
``person_rho`` from the Z axis, in any direction allowed by the room.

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
   capsule, the rims of a cylinder, the surface of an ellipsoid (sampled on a 12 × 24
   grid: the error, under 1 % of a radius, is far below the margin).
   β is moved three times to centre the tangential extremes, then
   ``w = 2 max |q · t| + 2 margin`` and ``h = max q_z + margin`` (``box_margin``, 1 cm).

The box's z is 0 and its ρ is the plane's distance from the Z axis, so ρ is a little
less than the foot's distance (``PersonTruth.foot``). ``PersonTruth.visible`` is the
number of pixels where the person is the first surface over the number of pixels its
primitives cover when no other object is present (both counted inside the field of view).

Determinism and speed
---------------------
A scene is fully determined by an integer seed and the :class:`RenderConfig`
(:meth:`SceneRenderer.sample_scene`; the camera is not involved, so one seed gives the
same scene through any calibration). Rendering is vectorised in torch float32: rays,
field of view and an 8 × 8 pixel tile grid are cached per renderer; each primitive is only
tested on the tiles whose angular cone meets its bounding sphere's cone, with all
(primitive, pixel) pairs of one kind intersected in one batch. Equal depths go to the
primitive listed last (people after furniture). Post-processing (blur, JPEG) runs in
OpenCV on the CPU.
"""

from __future__ import annotations

import colorsys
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
    "POSES",
    "PATTERNS",
    "PART_KINDS",
    "ROOM_SURFACES",
    "RenderConfig",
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

ROOM_STYLES = ("lab", "office", "corridor")
POSES = ("standing", "walking")
PATTERNS = ("solid", "stripes", "checks", "tiles", "planks", "speckle", "mosaic", "skirting")
PART_KINDS = ("box", "ellipsoid", "capsule", "cylinder")
# Room surface ids: 2 * axis + (ray direction < 0) for the wall the ray reaches.
ROOM_SURFACES = ("wall_x_max", "wall_x_min", "wall_y_max", "wall_y_min", "ceiling", "floor")

_PARAMS = {
    "box": "(cx, cy, cz, hx, hy, hz, yaw): centre, half extents in the part frame, turn about Z",
    "ellipsoid": "(cx, cy, cz, rx, ry, rz, yaw): centre, radii in the part frame, turn about Z",
    "capsule": "(ax, ay, az, bx, by, bz, r): segment end points and radius",
    "cylinder": "(cx, cy, r, z0, z1): vertical axis at (cx, cy), radius, bottom and top heights",
}
_PARAM_COUNT = {"box": 7, "ellipsoid": 7, "capsule": 7, "cylinder": 5}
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


@dataclass(frozen=True)
class RenderConfig:
    """Sampling ranges and sensor settings of :class:`SceneRenderer` (all validated).

    Attributes:
        image_size: image side in pixels, or ``(width, height)``; must match the camera.
        num_people: (min, max) people per scene, inclusive.
        person_rho: (min, max) distance of a person's foot from the Z axis, metres.
        person_height: (min, max) standing height, metres.
        walking_fraction: probability that a person walks (else stands).
        room_style: one of :data:`ROOM_STYLES`, or None to draw one per seed.
        furniture: (min, max) floor furniture pieces tried per scene (wall fixtures such
            as doors, posters and windows come on top, per room style).
        max_elevation_deg: the mirror's outer limit, degrees above the horizon.
        body_angle_deg: the camera body disc, degrees from the mirror axis (straight down).
        noise: standard deviation of Gaussian sensor noise, in [0, 1] intensity units.
        blur: Gaussian blur standard deviation in pixels (0: none).
        jpeg_quality: JPEG quality 1–100 of a compression round trip, or None for none.
        exposure: (min, max) exposure factor drawn per scene.
        box_margin: metres added to each side and the top of the ground truth boxes.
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
    noise: float = 0.01
    blur: float = 0.5
    jpeg_quality: int | None = None
    exposure: tuple[float, float] = (0.8, 1.25)
    box_margin: float = 0.01

    def __post_init__(self) -> None:
        size = self.image_size
        sizes = (size,) if not isinstance(size, (tuple, list)) else tuple(size)
        if len(sizes) not in (1, 2) or not all(isinstance(s, numbers.Integral) and not isinstance(s, bool) and s >= 16 for s in sizes):
            raise ValueError(f"RenderConfig.image_size must be an integer >= 16 or a (width, height) pair of them, got {size!r}")
        _check_pair("num_people", self.num_people, 0, 12, integer=True)
        _check_pair("person_rho", self.person_rho, 0.5, 5.0)
        _check_pair("person_height", self.person_height, 1.0, 2.2)
        _check_scalar("walking_fraction", self.walking_fraction, 0.0, 1.0)
        if self.room_style is not None and self.room_style not in ROOM_STYLES:
            raise ValueError(f"RenderConfig.room_style must be None or one of {ROOM_STYLES}, got {self.room_style!r}")
        _check_pair("furniture", self.furniture, 0, 30, integer=True)
        _check_scalar("max_elevation_deg", self.max_elevation_deg, -60.0, 80.0)
        _check_scalar("body_angle_deg", self.body_angle_deg, 0.0, 80.0)
        if self.body_angle_deg >= 90.0 + self.max_elevation_deg:
            raise ValueError(
                f"RenderConfig.body_angle_deg ({self.body_angle_deg}) must be less than 90 + max_elevation_deg "
                f"({90.0 + self.max_elevation_deg}): nothing would be imaged"
            )
        _check_scalar("noise", self.noise, 0.0, 1.0)
        _check_scalar("blur", self.blur, 0.0, 50.0)
        if self.jpeg_quality is not None and (
            not isinstance(self.jpeg_quality, numbers.Integral) or isinstance(self.jpeg_quality, bool) or not 1 <= self.jpeg_quality <= 100
        ):
            raise ValueError(f"RenderConfig.jpeg_quality must be None or an integer in [1, 100], got {self.jpeg_quality!r}")
        _check_pair("exposure", self.exposure, 0.0, 100.0)
        if self.exposure[0] <= 0:
            raise ValueError(f"RenderConfig.exposure must be positive, got {tuple(self.exposure)}")
        _check_scalar("box_margin", self.box_margin, 0.0, 0.5)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        if isinstance(self.image_size, (tuple, list)):
            return (int(self.image_size[0]), int(self.image_size[1]))
        return (int(self.image_size), int(self.image_size))


# ---------------------------------------------------------------------------- scene description
@dataclass(frozen=True)
class Material:
    """A surface: two sRGB colours in [0, 1] mixed by a procedural pattern.

    ``pattern`` is one of :data:`PATTERNS`, ``scale`` its period in metres (for
    "skirting": the skirting board's height). ``emission`` > 0 makes the surface emit
    ``emission × color`` (linear units) and ignore the lights.
    """

    color: tuple[float, float, float]
    color2: tuple[float, float, float] | None = None
    pattern: str = "solid"
    scale: float = 0.1
    emission: float = 0.0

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


@dataclass(frozen=True)
class Part:
    """One primitive in world coordinates (metres); see :data:`PART_KINDS`.

    Parameters by kind: box ``(cx, cy, cz, hx, hy, hz, yaw)``; ellipsoid
    ``(cx, cy, cz, rx, ry, rz, yaw)``; capsule ``(ax, ay, az, bx, by, bz, r)``; cylinder
    ``(cx, cy, r, z0, z1)``. ``yaw`` turns the part's x axis from world X towards world Y.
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
        sizes = {"box": p[3:6], "ellipsoid": p[3:6], "capsule": p[6:7], "cylinder": (p[2], p[4] - p[3])}[self.kind]
        if any(s <= 0 for s in sizes):
            raise ValueError(f"Part({self.kind!r}) sizes must be positive, got params {p!r}")


@dataclass(frozen=True)
class PersonSpec:
    """A pedestrian: where it stands, its body and its clothes (see :func:`person_parts`).

    ``foot`` is the world (x, y) of the point between the feet; ``heading`` the direction
    the person faces (radians from world X); ``height`` the standing height (top of the
    head above the floor). Walking people swing thighs by ``±stride`` radians at gait
    ``phase``; ``elbows`` are the (left, right) elbow flexions in radians.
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
        _check_colour("PersonSpec.skin", self.skin)
        _check_colour("PersonSpec.shoes", self.shoes)
        if self.hair is not None:
            _check_colour("PersonSpec.hair", self.hair)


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
    """A point light at ``position`` (world, metres) with a scalar ``intensity``."""

    position: tuple[float, float, float]
    intensity: float


@dataclass(frozen=True)
class Scene:
    """Everything :meth:`SceneRenderer.render_scene` draws; :meth:`SceneRenderer.sample_scene` makes one.

    ``parts`` are the furniture, clutter and fixtures (never people); ``tint`` is the
    lights' linear RGB colour; ``ambient`` the ambient term; ``exposure`` the exposure
    factor; ``body_grey`` the sRGB grey level of the camera body disc.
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


@dataclass
class PersonTruth:
    """Ground truth of one pedestrian.

    ``box`` is ``(ρ, β, z=0, w, h)`` (:mod:`omnidrl.geometry`), ``foot`` the world foot
    position ``(x, y, 0)``, ``visible`` the visible fraction in [0, 1], ``height`` the
    standing height in metres, ``pose`` "standing" or "walking", ``heading`` the facing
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


def person_parts(person: PersonSpec) -> list[Part]:
    """The primitives of a pedestrian, in world coordinates, lowest point 3 mm above the floor.

    Built in the person frame (x forward, y left, z up, origin on the floor between the
    feet) from proportions of the height, then turned by ``heading`` and moved to
    ``foot``. A standing person's head top is exactly at ``height``; walking lowers it.
    """
    if not isinstance(person, PersonSpec):
        raise TypeError(f"person must be a PersonSpec, got {type(person).__name__}")
    H = person.height - _FLOOR_LIFT
    b = person.build
    skin = Material(person.skin)
    shirt, trousers = person.shirt, person.trousers
    shoes = Material(person.shoes)
    local: list[tuple[str, list[float], Material]] = []  # person frame; box/ellipsoid yaw relative to heading

    def ellipsoid(c, r, mat):
        local.append(("ellipsoid", [*c, *r, 0.0], mat))

    def capsule(a, bb, r, mat):
        local.append(("capsule", [*a, *bb, r], mat))

    # head, hair, neck, torso
    head_r = (0.058 * H, 0.047 * H, 0.067 * H)
    head_top = H if person.hair is None else H - 0.004 * H  # hair, when present, is the top
    ellipsoid((0.006 * H, 0.0, head_top - head_r[2]), head_r, skin)
    if person.hair is not None:
        hair = Material(person.hair, tuple(0.8 * c for c in person.hair), "speckle", 0.01)
        if person.long_hair:
            hr = (0.06 * H, 0.054 * H, 0.09 * H)
            ellipsoid((-0.016 * H, 0.0, H - hr[2]), hr, hair)
        else:
            hr = (0.058 * H, 0.05 * H, 0.064 * H)
            ellipsoid((-0.013 * H, 0.0, H - hr[2]), hr, hair)
    capsule((0.0, 0.0, 0.79 * H), (0.003 * H, 0.0, 0.862 * H), 0.024 * H, skin)
    ellipsoid((0.0, 0.0, 0.675 * H), (0.066 * H * b, 0.098 * H * b, 0.145 * H), shirt)
    capsule((0.0, -0.082 * H * b, 0.792 * H), (0.0, 0.082 * H * b, 0.792 * H), 0.042 * H * b, shirt)
    ellipsoid((0.0, 0.0, 0.54 * H), (0.062 * H * b, 0.092 * H * b, 0.068 * H), trousers)
    if person.backpack is not None:
        local.append(("box", [-0.1 * H * b, 0.0, 0.67 * H, 0.045 * H, 0.075 * H * b, 0.1 * H, 0.0], person.backpack))

    walking = person.pose == "walking"
    swing = person.stride * math.sin(person.phase) if walking else 0.0
    for side in (1.0, -1.0):  # left (+y), right (-y)
        leg = side * swing
        flex = 0.45 * person.stride * (1 - math.cos(person.phase + (0.0 if side > 0 else math.pi))) if walking else 0.0
        # legs: thigh and shin capsules, foot box
        hip = np.array([0.0, side * 0.047 * H * b, 0.525 * H])
        knee = hip + 0.24 * H * _limb(leg, side * 0.03)
        ankle = knee + 0.24 * H * _limb(leg - flex, side * 0.01)
        capsule(hip, knee, 0.038 * H * b, trousers)
        capsule(knee, ankle, 0.03 * H, skin if person.shorts else trousers)
        local.append(("box", [ankle[0] + 0.033 * H, ankle[1], ankle[2] - 0.0225 * H, 0.072 * H, 0.027 * H, 0.0225 * H, 0.0], shoes))
        # arms: upper arm, forearm, hand
        arm = -0.8 * leg if walking else 0.04
        elbow_flex = person.elbows[0 if side > 0 else 1]
        shoulder = np.array([0.0, side * 0.108 * H * b, 0.79 * H])
        elbow = shoulder + 0.172 * H * _limb(arm, side * 0.09)
        wrist = elbow + 0.15 * H * _limb(arm + elbow_flex, side * 0.05)
        hand = wrist + 0.03 * H * _limb(arm + elbow_flex, side * 0.05)
        capsule(shoulder, elbow, 0.026 * H * b, shirt)
        capsule(elbow, wrist, 0.021 * H, shirt if person.long_sleeves else skin)
        ellipsoid(hand, (0.016 * H, 0.011 * H, 0.026 * H), skin)

    lowest = min(_part_bottom(kind, p) for kind, p, _ in local)
    lift = _FLOOR_LIFT - lowest
    fx, fy = person.foot
    parts = []
    for kind, p, mat in local:
        if kind == "capsule":
            a, c = _rot(person.heading, p[0:2]), _rot(person.heading, p[3:5])
            params = (fx + a[0], fy + a[1], p[2] + lift, fx + c[0], fy + c[1], p[5] + lift, p[6])
        else:
            c = _rot(person.heading, p[0:2])
            params = (fx + c[0], fy + c[1], p[2] + lift, p[3], p[4], p[5], person.heading + p[6])
        parts.append(Part(kind, tuple(float(x) for x in params), mat))
    return parts


def _part_bottom(kind: str, p) -> float:
    if kind in ("box", "ellipsoid"):
        return p[2] - p[5]
    if kind == "capsule":
        return min(p[2], p[5]) - p[6]
    return p[3]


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
    def __init__(self, rng, room: Room, people: Sequence[PersonSpec]) -> None:
        self.rng, self.room = rng, room
        self.feet = [p.foot for p in people]
        self.circles: list[tuple[float, float, float]] = []
        self.spans: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}
        r = room
        self.walls = (
            ((r.y_min, r.y_max), lambda s, d: (r.x_max - d, s), math.pi / 2),
            ((r.y_min, r.y_max), lambda s, d: (r.x_min + d, s), -math.pi / 2),
            ((r.x_min, r.x_max), lambda s, d: (s, r.y_max - d), math.pi),
            ((r.x_min, r.x_max), lambda s, d: (s, r.y_min + d), 0.0),
        )

    def _free(self, x: float, y: float, radius: float) -> bool:
        if math.hypot(x, y) - radius < 0.85:  # the robot and the camera body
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
    top_c = _jitter(rng, _pick(rng, _WOOD)) if wood else _jitter(rng, _pick(rng, ((0.85, 0.85, 0.83), (0.6, 0.62, 0.6), (0.3, 0.3, 0.32))))
    top = Material(top_c, _scaled(top_c, 0.7), "planks" if wood else "solid", 0.12)
    legs = Material(_pick(rng, _METAL))
    pc.box(0, 0, h - 0.04, h, w / 2, d / 2, top)
    for sx in (-1, 1):
        for sy in (-1, 1):
            pc.cylinder(sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), 0.025, 0.0, h - 0.04, legs)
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
    pc.box(0, 0, 0.42, 0.48, 0.23, 0.23, mat)
    pc.box(0, -0.21, 0.55, 0.95, 0.22, 0.025, mat)
    pc.cylinder(0, 0, 0.025, 0.08, 0.42, dark)
    pc.cylinder(0, 0, 0.3, 0.03, 0.08, dark)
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


_FURNITURE = {
    "lab": (("table", 4), ("cabinet", 3), ("tall_cabinet", 3), ("shelf", 2), ("boxes", 3), ("chair", 3), ("bin", 1), ("rack", 2), ("plant", 1)),
    "office": (("desk", 4), ("chair", 4), ("plant", 3), ("shelf", 3), ("cabinet", 2), ("couch", 1), ("bin", 1), ("boxes", 1)),
    "corridor": (("bench", 2), ("plant", 2), ("bin", 2), ("tall_cabinet", 2), ("extinguisher", 1), ("boxes", 1), ("chair", 1)),
}
_FIXTURES = {  # (builder, min, max) wall fixtures per style
    "lab": (("door", 1, 2), ("whiteboard", 0, 2), ("poster", 1, 3), ("window", 0, 2)),
    "office": (("door", 1, 2), ("poster", 2, 4), ("window", 1, 2)),
    "corridor": (("door", 3, 6), ("poster", 2, 5), ("window", 0, 1)),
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


_HIT = {"box": _hit_box, "ellipsoid": _hit_ellipsoid, "capsule": _hit_capsule, "cylinder": _hit_cylinder}
_SURFACE = {"box": _surface_box, "ellipsoid": _surface_ellipsoid, "capsule": _surface_capsule, "cylinder": _surface_cylinder}


def _pack(kind: str, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kernel parameters ``(k, n)``, bounding sphere centres ``(n, 3)`` and radii ``(n,)``."""
    p = params
    if kind in ("box", "ellipsoid"):
        size = p[:, 3:6] if kind == "box" else 1.0 / p[:, 3:6]
        q = np.concatenate((p[:, 0:3], size, np.cos(p[:, 6:7]), np.sin(p[:, 6:7])), 1)
        radius = np.linalg.norm(p[:, 3:6], axis=1) if kind == "box" else p[:, 3:6].max(1)
        return q.T, p[:, 0:3], radius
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
    raise KeyError(name)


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
        camera: any :class:`UnifiedCamera`; its viewpoint must lie inside the rooms
            (the default rooms are 2.6–3.4 m high around the world origin).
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

    # ------------------------------------------------------------------ sampling
    def sample_scene(self, seed: int) -> Scene:
        """The scene of ``seed``: room, furniture, fixtures, lights and people (no rendering)."""
        seed = _check_seed(seed)
        cfg = self.config
        rng = np.random.default_rng(seed)
        style = cfg.room_style if cfg.room_style is not None else ROOM_STYLES[int(rng.integers(len(ROOM_STYLES)))]
        room = _sample_room(rng, style)
        people = _sample_people(rng, cfg, room)
        lay = _Layout(rng, room, people)
        parts: list[Part] = []
        for name, lo, hi in _FIXTURES[style]:
            for _ in range(int(rng.integers(lo, hi + 1))):
                parts += _build(name, rng, lay, style)
        names, weights = zip(*_FURNITURE[style])
        prob = np.asarray(weights, dtype=np.float64) / sum(weights)
        for _ in range(int(rng.integers(cfg.furniture[0], cfg.furniture[1] + 1))):
            parts += _build(names[int(rng.choice(len(names), p=prob))], rng, lay, style)
        lights, panels = _sample_lights(rng, style, room)
        tint = _pick(rng, ((1.0, 0.93, 0.82), (1.0, 1.0, 1.0), (0.92, 0.97, 1.05)))
        return Scene(
            seed=seed, room_style=style, room=room, parts=tuple(parts + panels), people=tuple(people), lights=tuple(lights),
            ambient=float(rng.uniform(0.25, 0.45)), tint=tuple(float(x) for x in tint),
            exposure=float(rng.uniform(*cfg.exposure)), body_grey=float(rng.uniform(0.12, 0.3)),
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
        colour = self._shade(scene, list(materials), depth[:F], features, uv, mat, floor, parts)
        image = self._finish(scene, colour)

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

    def _shade(self, scene: Scene, mats: list[Material], t, features, uv, mat, floor, parts) -> Tensor:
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
        shade = lin[:k].clamp_min_(0).mul_(fall).mul_(fall).mul_(fall).sum(0).add_(scene.ambient)
        shadow = self._floor_shadows(scene, floor, parts)
        if shadow is not None:
            shade *= shadow
        # exposure, then gamma 2 to [0, 255]: 255 sqrt(x) = sqrt(255² x); + 0.5 rounds when cast to uint8
        gain = scene.exposure * 255.0**2
        tint = torch.tensor(scene.tint, dtype=torch.float32, device=dev)[:, None] * gain
        colour = albedo.mul_(torch.addcmul(rows[7] * gain, shade, tint))
        colour.clamp_(0, 255.0**2).sqrt_().add_(0.5)
        if self.config.noise > 0:
            # sensor noise: a window of a fixed Gaussian field at a per-scene offset, with a per-scene sign
            if self._noise_bank is None:
                gen = torch.Generator(device="cpu").manual_seed(0)
                self._noise_bank = torch.randn((3, F + 4096), generator=gen).to(dev)
            offset, sign = np.random.default_rng([scene.seed, 1]).integers(0, 4096, 2)
            colour.add_(self._noise_bank[:, offset : offset + F], alpha=255.0 * self.config.noise * (1 if sign % 2 else -1))
        return colour

    def _floor_shadows(self, scene: Scene, floor: Tensor, parts: Sequence[Part]) -> Tensor | None:
        """Soft contact shadows at floor positions ``floor`` under people and floor-standing parts: factors (F,)."""
        blobs = []  # x, y, rx, ry, yaw, strength
        for p in scene.people:
            blobs.append((p.foot[0], p.foot[1], 0.32 * p.build, 0.22 * p.build, p.heading, 0.45))
        for part in parts:
            k, q = part.kind, part.params
            if part.material.emission > 0 or _part_bottom(k, q) > 0.05:
                continue
            if k == "box" and min(q[3], q[4]) > 0.03:
                blobs.append((q[0], q[1], 1.15 * q[3] + 0.05, 1.15 * q[4] + 0.05, q[6], 0.35))
            elif k == "cylinder" and q[2] > 0.05:
                blobs.append((q[0], q[1], 1.3 * q[2] + 0.03, 1.3 * q[2] + 0.03, 0.0, 0.35))
        if not blobs or floor.numel() == 0:
            return None
        dev, F = self._device, self._n
        b = np.array(blobs, dtype=np.float64)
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

    def _finish(self, scene: Scene, colour: Tensor) -> Tensor:
        """The image from imaged colours (3, F) in [0, 255], with blur and JPEG: ``(3, H, W)`` uint8."""
        import cv2

        cfg = self.config
        H, W = self._shape
        img = torch.zeros((3, self._hw), dtype=torch.float32, device=self._device)
        img.index_copy_(1, self._fov_idx, colour).index_fill_(1, self._body_idx, 255.0 * scene.body_grey + 0.5)
        planes = img.reshape(3, H, W).cpu().numpy()
        if cfg.blur > 0:
            planes = np.stack([cv2.GaussianBlur(p, (0, 0), cfg.blur) for p in planes])
        out = np.clip(planes, 0, 255, out=planes).astype(np.uint8)
        if cfg.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[::-1].transpose(1, 2, 0)), [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR).transpose(2, 0, 1)[::-1])
        image = torch.from_numpy(out).reshape(3, -1).index_fill_(1, self._outer_cpu, 0)
        return image.reshape(3, H, W).to(self._device)


def _check_seed(seed) -> int:
    if not isinstance(seed, numbers.Integral) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)
