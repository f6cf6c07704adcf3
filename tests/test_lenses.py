"""Fisheye cameras from an image circle (omnidrl.lenses).

References: the lens laws by hand (a floor point at horizontal distance d below a camera
at height H is seen at θ = atan(d / H) from the axis), the closed form of the stereographic
law in OCamCalib's terms, the circle's rim, and round trips through OCamCalib's formulas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from omnidrl.lenses import LENS_LAWS, circle_focal, image_circle_camera, lens_angle, lens_radius
from omnidrl.ocam import OCamCamera, load_ocam_calibration, save_ocam_calibration

F64 = torch.float64
CENTRE, RADIUS, HEIGHT = (331.0, 318.5), 312.0, 2.7


def radius_by_hand(lens: str, theta: float, fov_deg: float) -> float:
    """Image radius of a ray at theta from the axis, for a circle of RADIUS pixels spanning fov_deg."""
    half = math.radians(fov_deg) / 2
    if lens == "equidistant":  # r = f θ, f = R / half
        return RADIUS * theta / half
    if lens == "equisolid":  # r = 2 f sin(θ / 2), f = R / (2 sin(half / 2))
        return RADIUS * math.sin(theta / 2) / math.sin(half / 2)
    return RADIUS * math.tan(theta / 2) / math.tan(half / 2)  # stereographic: r = 2 f tan(θ / 2)


@pytest.mark.parametrize("lens", LENS_LAWS)
@pytest.mark.parametrize("fov", [180.0, 190.0, 200.0])
def test_floor_points_image_at_the_lens_law_radius(lens, fov):
    cam = image_circle_camera(CENTRE, RADIUS, fov, lens, (660, 640), HEIGHT)
    d = torch.tensor([0.0, 0.3, 1.0, 2.5, 6.0, 40.0], dtype=F64)
    for azimuth in (0.0, 1.0, -2.5):
        floor = torch.stack((d * math.cos(azimuth), d * math.sin(azimuth), torch.zeros_like(d)), -1)
        pix = cam.project_world(floor)
        expected = torch.tensor([radius_by_hand(lens, math.atan2(x, HEIGHT), fov) for x in d.tolist()], dtype=F64)
        # look_down_pose: camera x along world X, camera y along world -Y; u, v follow camera x, y
        direction = torch.tensor([math.cos(azimuth), -math.sin(azimuth)], dtype=F64)
        torch.testing.assert_close(pix, torch.tensor(CENTRE, dtype=F64) + expected[:, None] * direction, rtol=0, atol=5e-3)


@pytest.mark.parametrize("lens", LENS_LAWS)
def test_the_rim_of_the_field_of_view_images_on_the_circle(lens):
    fov = 195.0
    cam = image_circle_camera(CENTRE, RADIUS, fov, lens, 640, HEIGHT)
    phi = torch.linspace(0, 2 * math.pi, 17, dtype=F64)
    theta = math.radians(fov / 2)
    rays = torch.stack((math.sin(theta) * torch.cos(phi), math.sin(theta) * torch.sin(phi), torch.full_like(phi, math.cos(theta))), -1)
    r = torch.linalg.vector_norm(cam.project(rays) - torch.tensor(CENTRE, dtype=F64), dim=-1)
    torch.testing.assert_close(r, torch.full_like(r, RADIUS), rtol=0, atol=5e-3)
    assert cam.visible(rays).all() and cam.max_radius > RADIUS


def test_stereographic_is_exactly_quadratic():
    # -ρ / tan θ with θ = 2 atan(ρ / 2f) is -(f - ρ² / 4f): OCamCalib's pol = (-f, 0, 1 / 4f)
    cam = image_circle_camera(CENTRE, RADIUS, 190.0, "stereographic", 640, HEIGHT)
    f = RADIUS / (2 * math.tan(math.radians(95.0) / 2))
    assert circle_focal("stereographic", RADIUS, 190.0) == pytest.approx(f, rel=1e-12)
    np.testing.assert_allclose(cam.pol.numpy(), [-f, 0.0, 1 / (4 * f)], rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("lens", LENS_LAWS)
def test_round_trips(lens):
    cam = image_circle_camera(CENTRE, RADIUS, 200.0, lens, 640, HEIGHT)
    v, u = torch.meshgrid(torch.arange(0, 640, 7, dtype=F64), torch.arange(0, 640, 7, dtype=F64), indexing="ij")
    pixels = torch.stack((u, v), -1).reshape(-1, 2)
    inside = torch.linalg.vector_norm(pixels - torch.tensor(CENTRE, dtype=F64), dim=-1) <= RADIUS
    rays = cam.unproject(pixels[inside])
    assert torch.isfinite(rays).all()
    torch.testing.assert_close(cam.project(rays), pixels[inside], rtol=0, atol=1e-6)
    # and the ray angle is the lens law's
    theta = torch.arccos(rays[:, 2].clamp(-1, 1))
    r = torch.linalg.vector_norm(pixels[inside] - torch.tensor(CENTRE, dtype=F64), dim=-1)
    torch.testing.assert_close(theta, torch.as_tensor(lens_angle(lens, r.numpy(), circle_focal(lens, RADIUS, 200.0))), rtol=0, atol=2e-5)
    # world points: project then back along the ray
    points = torch.tensor([[0.7, -1.2, 0.0], [3.0, 2.0, 1.6], [-4.0, 0.5, 2.6]], dtype=F64)
    back = cam.rays_to_world(cam.unproject(cam.project_world(points)))
    toward = points - cam.center
    torch.testing.assert_close(back, toward / torch.linalg.vector_norm(toward, dim=-1, keepdim=True), rtol=0, atol=1e-8)


def test_large_circles_fit_as_well(tmp_path):
    """The fit is in ρ / R: a 2048-pixel circle is as accurate as a small one, and its file loads back."""
    cam = image_circle_camera((1023.5, 1023.5), 1024.0, 190.0, "equisolid", 2048, 2.6)
    theta = torch.linspace(0, math.radians(95.0), 50, dtype=F64)
    rays = torch.stack((torch.sin(theta), torch.zeros_like(theta), torch.cos(theta)), -1)
    r = cam.project(rays)[:, 0] - 1023.5
    expected = lens_radius("equisolid", theta.numpy(), circle_focal("equisolid", 1024.0, 190.0))
    np.testing.assert_allclose(r.numpy(), expected, rtol=0, atol=2e-2)
    path = tmp_path / "calib_results.txt"
    save_ocam_calibration(path, cam)
    again = load_ocam_calibration(path)
    torch.testing.assert_close(again.project(rays), cam.project(rays), rtol=0, atol=1e-9)
    torch.testing.assert_close(again.camera_from_world, cam.camera_from_world)


def test_lens_laws_by_hand():
    assert lens_radius("equidistant", math.pi / 2, 100.0) == pytest.approx(50 * math.pi)
    assert lens_radius("equisolid", math.pi / 2, 100.0) == pytest.approx(200 * math.sin(math.pi / 4))
    assert lens_radius("stereographic", math.pi / 2, 100.0) == pytest.approx(200.0)
    for lens in LENS_LAWS:
        theta = np.linspace(0, 1.7, 9)
        np.testing.assert_allclose(lens_angle(lens, lens_radius(lens, theta, 321.0), 321.0), theta, atol=1e-12)
        assert circle_focal(lens, 300.0, 180.0) * {"equidistant": math.pi / 2, "equisolid": 2 * math.sin(math.pi / 4),
                                                   "stereographic": 2.0}[lens] == pytest.approx(300.0)


def test_camera_looks_down_from_its_height():
    cam = image_circle_camera(CENTRE, RADIUS, 185.0, "equidistant", 640, HEIGHT)
    assert isinstance(cam, OCamCamera) and cam.image_size == (640, 640)
    assert cam.center.tolist() == pytest.approx([0.0, 0.0, HEIGHT])
    assert cam.project_world(torch.zeros(3, dtype=F64)).tolist() == pytest.approx(list(CENTRE))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lens": "fisheye"}, "lens"),
        ({"radius": 0.0}, "radius"),
        ({"radius": float("nan")}, "radius"),
        ({"fov_deg": -10.0}, "fov_deg"),
        ({"fov_deg": 260.0}, "fov_deg"),
        ({"center": (1.0,)}, "center"),
        ({"image_size": 8}, "image_size"),
        ({"height": 0.0}, "height"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    args = {"center": CENTRE, "radius": RADIUS, "fov_deg": 190.0, "lens": "equidistant", "image_size": 640, "height": HEIGHT}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        image_circle_camera(**args)
