"""Tests of omnidrl.ocam (Scaramuzza's OCamCalib model).

References: the real catadioptric image and calibration shipped with pyomniunwarp 0.2.5
(its own file reader, ``world2cam`` and cylindrical panorama remap), hand-derived values
of OCamCalib's formulas (``world2cam.m`` / ``cam2world.m``), numpy polynomial roots, and
the package's geometry (ray casting) for the renderer.
"""

from __future__ import annotations

import importlib.resources
import math
import types

import numpy as np
import pytest
import torch

from omnidrl.camera import CalibrationError, CameraModel, UnifiedCamera, look_down_pose, save_calibration
from omnidrl.data import ImageRecord, PersonRecord, RenderConfig, SceneRenderer, Unwarper, fov_mask, load_dataset, write_dataset
from omnidrl.data.dataset import DatasetError
from omnidrl.geometry import box_area, box_image_bounds, box_iou, box_mask, box_outline
from omnidrl.ocam import (
    CAMERA_FROM_OCAM,
    CalibrationFileNotFoundError,
    OCamCamera,
    fit_invpol,
    load_camera,
    load_ocam_calibration,
    save_ocam_calibration,
)

F64 = torch.float64

# The numbers of pyomniunwarp 0.2.5's data/calib_results.txt (a 1300x1080 crop of a 1920x1080 frame).
POL = (-2.665880e02, 0.0, 1.220001e-03, -5.781730e-07, 2.003631e-09)
INVPOL = (443.183827, 308.133563, 28.505708, 27.497972, 26.856912, 9.619478, 1.117213, 2.966127, 3.206510, 2.026977, 0.948490, 0.200601)
XC, YC = 545.872616, 674.318875  # row, column
C, D, E = 0.999998, 0.000003, 0.000026
HEIGHT, WIDTH = 1080, 1300


def calib_text(pol=POL, invpol=INVPOL, center=(XC, YC), affine=(C, D, E), size=(HEIGHT, WIDTH), extra: str = "") -> str:
    """A calib_results.txt as OCamCalib's MATLAB toolbox writes it (``invpol=None``: no such section)."""
    text = "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB). These are used by cam2world\n\n"
    text += f"{len(pol)} " + " ".join(f"{a:e}" for a in pol) + " \n\n"
    if invpol is not None:
        text += "#polynomial coefficients for the inverse mapping function (ocam_model.invpol in MATLAB). These are used by world2cam\n\n"
        text += f"{len(invpol)} " + " ".join(f"{a:f}" for a in invpol) + " \n\n"
    text += '#center: "row" and "column", starting from 0 (C convention)\n\n' + " ".join(map(str, center)) + "\n\n"
    text += '#affine parameters "c", "d", "e"\n\n' + " ".join(map(str, affine)) + "\n\n"
    text += '#image size: "height" and "width"\n\n' + " ".join(map(str, size)) + "\n\n" + extra
    return text


@pytest.fixture(scope="module")
def pyomni():
    """pyomniunwarp's data folder and its reference module (installed with ``pip install --no-deps``)."""
    pytest.importorskip("pyomniunwarp")
    from pyomniunwarp import remap

    return importlib.resources.files("pyomniunwarp") / "data", remap


@pytest.fixture(scope="module")
def real(pyomni) -> OCamCamera:
    return OCamCamera.load(pyomni[0] / "calib_results.txt")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> OCamCamera:
    """The same numbers from our own text, without pyomniunwarp."""
    path = tmp_path_factory.mktemp("ocam") / "calib_results.txt"
    path.write_text(calib_text())
    return load_ocam_calibration(path)


@pytest.fixture(scope="module")
def small() -> OCamCamera:
    """The real calibration for images scaled to 1/8 (162x135), 1.3 m above the floor."""
    cam = OCamCamera.from_ocamcalib(POL, INVPOL, xc=XC, yc=YC, c=C, d=D, e=E, width=WIDTH, height=HEIGHT)
    return cam.with_pose(look_down_pose(1.3)).scaled(0.125)


def pyomni_reader(path) -> types.SimpleNamespace:
    """pyomniunwarp's own calib_results.txt reader, on a bare namespace (it only sets attributes)."""
    from pyomniunwarp.remap import OmniUnwarp

    ns = types.SimpleNamespace()
    assert OmniUnwarp.read_calib_results(ns, str(path))
    return ns


def ocam_to_camera(points: np.ndarray) -> torch.Tensor:
    """OCamCalib frame (X rows, Y columns, Z) to the camera frame: (Y, X, -Z)."""
    return torch.as_tensor(points, dtype=F64) @ torch.tensor(CAMERA_FROM_OCAM, dtype=F64).T


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.linalg.vector_norm(torch.linalg.cross(a, b, dim=-1), dim=-1), (a * b).sum(-1))


def image_pixels(cam, step: int) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(0, cam.height, step, dtype=F64), torch.arange(0, cam.width, step, dtype=F64), indexing="ij")
    return torch.stack((u, v), -1).reshape(-1, 2)


# ---------------------------------------------------------------------- (1) loading the real file
def test_loads_the_real_calibration(pyomni, real):
    p = real.to_ocamcalib()
    np.testing.assert_array_equal(p["pol"], POL)
    np.testing.assert_array_equal(p["invpol"], INVPOL)
    assert (p["xc"], p["yc"], p["c"], p["d"], p["e"]) == (XC, YC, C, D, E)
    assert real.image_size == (WIDTH, HEIGHT) and (real.width, real.height) == (1300, 1080)
    assert real.distortion_center.tolist() == [YC, XC]  # (u, v) = (column, row)
    torch.testing.assert_close(real.camera_from_world, look_down_pose(1.0))
    assert real.dtype == F64 and isinstance(real, CameraModel)
    # the same numbers as pyomniunwarp's own reader finds
    ref = pyomni_reader(pyomni[0] / "calib_results.txt").calib_results
    assert ref["ss"][1:] == list(POL) and ref["invpol"][1:] == list(INVPOL)
    assert ref["xy"] == [XC, YC] and ref["cde"] == [C, D, E] and ref["shape"] == [HEIGHT, WIDTH]


def test_field_of_view_of_the_real_calibration(real):
    # no fold in θ(ρ) up to the farthest corner (pixel edges) from the centre, in the x', y' plane
    A = np.array([[C, D], [E, 1.0]])
    corners = np.array([[r, c] for r in (-0.5, HEIGHT - 0.5) for c in (-0.5, WIDTH - 0.5)]) - [XC, YC]
    assert real.max_radius == pytest.approx(np.linalg.norm(corners @ np.linalg.inv(A).T, axis=1).max(), rel=1e-12)
    f = np.polynomial.polynomial.polyval(real.max_radius, POL)
    assert real.max_theta == pytest.approx(math.atan2(f, real.max_radius), rel=1e-12)
    assert math.degrees(real.max_theta) == pytest.approx(58.44, abs=0.01)
    # the mirror rim of pyomniunwarp's ROI (600 px) is 27° above the horizon
    assert math.degrees(math.atan2(np.polynomial.polynomial.polyval(600.0, POL), 600.0)) == pytest.approx(27.13, abs=0.01)


# ---------------------------------------------------------------------- (2) projection by hand and against pyomniunwarp
def test_optical_axis_projects_to_the_distortion_centre(synthetic):
    px = synthetic.project(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 7.5]], dtype=F64))
    torch.testing.assert_close(px, torch.tensor([[YC, XC]] * 2, dtype=F64), rtol=0, atol=1e-9)
    # and with look_down_pose the floor point below the viewpoint
    torch.testing.assert_close(synthetic.project_world(torch.zeros(3, dtype=F64)), torch.tensor([YC, XC], dtype=F64), rtol=0, atol=1e-9)


@pytest.mark.parametrize("phi", [math.pi / 2, 0.7, -2.0], ids=["column axis", "diagonal", "other"])
@pytest.mark.parametrize("theta", [-1.2, -0.3, 0.4])
def test_projection_by_hand(synthetic, theta, phi):
    # OCamCalib point (X, Y, Z) = (cos θ cos φ, cos θ sin φ, sin θ): elevation θ, azimuth φ from the row axis.
    ocam = np.array([math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)])
    point = ocam_to_camera(ocam) * 3.0
    # world2cam: ρ = Σ p_i θ^i, (x', y') = ρ (cos φ, sin φ), row = c x' + d y' + xc, column = e x' + y' + yc
    rho_inv = sum(p * theta**i for i, p in enumerate(INVPOL))
    # exact: the root of f(ρ) cos θ − ρ sin θ (the ray of radius ρ has elevation θ), by numpy
    poly = np.array(POL) * math.cos(theta)
    poly[1] -= math.sin(theta)
    roots = np.polynomial.polynomial.polyroots(poly)
    rho_exact = min(r.real for r in roots if abs(r.imag) < 1e-9 and 0 < r.real < synthetic.max_radius)
    for rho, exact, tol in ((rho_inv, False, 1e-9), (rho_exact, True, 1e-9)):
        x, y = rho * math.cos(phi), rho * math.sin(phi)
        expected = torch.tensor([E * x + y + YC, C * x + D * y + XC], dtype=F64)
        torch.testing.assert_close(synthetic.project(point, exact=exact), expected, rtol=0, atol=tol)
    assert abs(rho_inv - rho_exact) < 0.06  # invpol fits pol's inverse to OCamCalib's accuracy


def test_unprojection_by_hand(synthetic):
    # cam2world: [x', y'] = A⁻¹ [row − xc, column − yc], ray ∝ (x', y', f(ρ)); camera frame (y', x', −f)
    u, v = 900.25, 130.5
    xp, yp = np.linalg.solve(np.array([[C, D], [E, 1.0]]), [v - XC, u - YC])
    f = np.polynomial.polynomial.polyval(math.hypot(xp, yp), POL)
    expected = torch.tensor([yp, xp, -f], dtype=F64)
    torch.testing.assert_close(synthetic.unproject(torch.tensor([u, v], dtype=F64)), expected / expected.norm(), rtol=0, atol=1e-15)
    # the distortion centre's ray is the camera z axis
    torch.testing.assert_close(synthetic.unproject(torch.tensor([YC, XC], dtype=F64)), torch.tensor([0.0, 0.0, 1.0], dtype=F64))


def test_projection_matches_pyomniunwarp_world2cam(pyomni, real):
    model = pyomni[1].ScaramuzzaOcamModel(param=pyomni_reader(pyomni[0] / "calib_results.txt").calib_results)
    rng = np.random.default_rng(0)
    ocam = rng.normal(size=(400, 3)) * rng.uniform(0.5, 5.0, size=(400, 1))
    point = ocam_to_camera(ocam)
    keep = real.visible(point)
    assert keep.float().mean() > 0.8
    ref = np.array([model.world2cam(list(p)) for p in ocam[keep.numpy()]])  # pyomniunwarp gives (u, v) = (column, row)
    torch.testing.assert_close(real.project(point[keep], exact=False), torch.from_numpy(ref), rtol=0, atol=1e-9)
    inside = (ref[:, 0] > 0) & (ref[:, 0] < WIDTH) & (ref[:, 1] > 0) & (ref[:, 1] < HEIGHT)
    assert np.abs(real.project(point[keep]).numpy() - ref)[inside].max() < 0.06  # invpol's own error


# ---------------------------------------------------------------------- (3) round trips
def test_round_trips_over_the_image(synthetic):
    pixels = image_pixels(synthetic, 5)  # every 5th pixel, mirror and corners alike
    rays = synthetic.unproject(pixels)
    assert torch.isfinite(rays).all() and synthetic.visible(rays).all()
    assert (synthetic.project(rays) - pixels).norm(dim=-1).max() < 1e-6
    # directions: a random sample of those imaged inside the image
    d = torch.nn.functional.normalize(torch.randn(20000, 3, dtype=F64, generator=torch.Generator().manual_seed(1)), dim=-1)
    px = synthetic.project(d)
    inside = synthetic.visible(d) & (px[:, 0] > -0.5) & (px[:, 0] < WIDTH - 0.5) & (px[:, 1] > -0.5) & (px[:, 1] < HEIGHT - 0.5)
    assert inside.sum() > 5000
    assert angle_between(synthetic.unproject(px[inside]), d[inside]).max() < 1e-9


def test_visible_is_the_elevation_limit(synthetic):
    theta = torch.tensor([-math.pi / 2, 0.0, synthetic.max_theta - 1e-9, synthetic.max_theta + 1e-6, math.pi / 2], dtype=F64)
    ocam = torch.stack((torch.cos(theta), torch.zeros_like(theta), torch.sin(theta)), -1)
    assert synthetic.visible(ocam_to_camera(ocam.numpy())).tolist() == [True, True, True, False, False]
    assert not synthetic.visible(torch.zeros(3, dtype=F64)) and not synthetic.visible(torch.tensor([math.nan, 0, 1], dtype=F64))
    # invisible points still give finite pixels, clamped to the limit
    assert torch.isfinite(synthetic.project(torch.tensor([0.0, 0.3, -1.0], dtype=F64))).all()


def test_field_of_view_stops_where_the_elevation_folds(tmp_path):
    # f(ρ) = −100 + 0.004 ρ² − 4e-8 ρ⁴: ρ f' − f = 100 + 0.004 ρ² − 1.2e-7 ρ⁴ vanishes at ρ² = (0.004 + √(0.004² + 4·1.2e-7·100)) / 2.4e-7
    pol = (-100.0, 0.0, 0.004, 0.0, -4e-8)
    cam = OCamCamera.from_ocamcalib(pol, None, xc=299.5, yc=299.5, width=600, height=600)
    fold = math.sqrt((0.004 + math.sqrt(0.004**2 + 4 * 1.2e-7 * 100)) / 2.4e-7)
    assert cam.max_radius == pytest.approx(fold, rel=1e-9) and fold < 299.5 * math.sqrt(2)
    rays = cam.unproject(torch.tensor([[299.5 + fold - 1.0, 299.5], [299.5 + fold + 1.0, 299.5]], dtype=F64))
    assert torch.isfinite(rays[0]).all() and torch.isnan(rays[1]).all()
    _, valid = cam.pixel_rays()
    u = torch.arange(600, dtype=F64)
    radius = torch.hypot(u[None, :] - 299.5, u[:, None] - 299.5)
    assert torch.equal(valid, radius <= fold * (1 + 1e-6))
    # the fitted invpol starts Newton close enough for exact round trips up to the fold
    pix = torch.tensor([[299.5 + 0.99 * fold, 299.5], [299.5, 299.5 + 0.5 * fold]], dtype=F64)
    torch.testing.assert_close(cam.project(cam.unproject(pix)), pix, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------- (4) unwarping the real image
def test_unwarp_real_image_matches_pyomniunwarp_panorama(pyomni, real):
    import cv2

    data, remap = pyomni
    ns = pyomni_reader(data / "calib_results.txt")
    image = remap.OmniUnwarp.crop_img(ns, cv2.imread(str(data / "example.jpg")))  # the calibration's 1300x1080 crop
    assert image.shape == (HEIGHT, WIDTH, 3)
    low, high = math.radians(-40.0), math.radians(25.0)
    uw = Unwarper(real, width=1440, height=320, elevation=(low, high))
    pano = uw.unwarp(image)
    assert pano.shape == (320, 1440, 3)
    assert (pano.max(-1) > 10).mean() > 0.95 and uw.valid.float().mean() > 0.95

    # pyomniunwarp's cylinder panorama: row i samples image radius ρ_i = Rmax − (Rmax − Rmin) i / H along the
    # image angle φ_j = −2π j / W (offset ρ (sin φ, cos φ) in (column, row)); a narrow ring keeps its Python loop short
    model = remap.ScaramuzzaOcamModel(param=ns.calib_results)
    model.Rmax, model.Rmin = 520, 470
    theirs = model.cylinder_rectify(image)[0]
    H, W = theirs.shape[:2]
    i, j = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rho = model.Rmax - (model.Rmax - model.Rmin) / H * i
    # by hand, the same directions in the world frame of look_down_pose (camera x = X, y = −Y, z = −Z):
    # elevation atan2(f(ρ), ρ); an image offset (sin φ, cos φ) = (cos β, −sin β) has azimuth β = φ − π/2
    elevation = np.arctan2(np.polynomial.polynomial.polyval(rho, POL), rho)
    beta = -2 * np.pi * j / W - np.pi / 2
    d = np.stack((np.cos(beta) * np.cos(elevation), np.sin(beta) * np.cos(elevation), np.sin(elevation)), -1)
    where = uw.world_to_panorama(torch.from_numpy(d) + real.center).numpy().astype(np.float32)
    ours = cv2.remap(pano, where[..., 0], where[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    a = cv2.cvtColor(theirs, cv2.COLOR_BGR2GRAY).astype(np.float64).ravel()
    b = cv2.cvtColor(ours, cv2.COLOR_BGR2GRAY).astype(np.float64).ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.98
    assert np.abs(a - b).mean() < 4.0  # grey levels, after two bilinear resamplings
    # a mirrored panorama (β = −φ + π/2) would not match
    mirrored = uw.world_to_panorama(torch.from_numpy(d * [1, -1, 1]) + real.center).numpy().astype(np.float32)
    c = cv2.cvtColor(cv2.remap(pano, mirrored[..., 0], mirrored[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP), cv2.COLOR_BGR2GRAY)
    assert np.corrcoef(a, c.astype(np.float64).ravel())[0, 1] < 0.5


# ---------------------------------------------------------------------- (5) geometry, (6) renderer
def test_geometry_works_unchanged(small):
    assert small.image_size == (162, 135)
    box = torch.tensor([[2.0, 0.5, 0.0, 0.6, 1.7], [3.0, -2.5, 0.0, 0.8, 1.8]], dtype=F64)
    bounds = box_image_bounds(small, box)
    outline = box_outline(small, box)
    assert torch.isfinite(outline).all() and small.visible_world(torch.tensor([[2.0, 0.0, 1.7]], dtype=F64)).all()
    for k in range(2):
        mask = box_mask(small, box[k])
        assert mask.shape == (135, 162) and mask.sum() > 100
        v, u = torch.nonzero(mask, as_tuple=True)
        u0, v0, u1, v1 = bounds[k].tolist()
        assert u0 - 1 <= u.min() and u.max() <= u1 + 1 and v0 - 1 <= v.min() and v.max() <= v1 + 1
        assert box_area(small, box[k]).item() == pytest.approx(mask.sum().item(), rel=0.05)
    torch.testing.assert_close(box_iou(small, box, box), torch.ones(2, dtype=F64), rtol=0, atol=1e-6)
    assert box_iou(small, box[0], box[1]).item() == pytest.approx(0.0, abs=1e-9)


def test_renderer_works_unchanged(small):
    config = RenderConfig(image_size=small.image_size, num_people=(2, 3), noise=0.0, blur=0.0)
    renderer = SceneRenderer(small, config)
    fov = fov_mask(small, config)
    assert fov.shape == (135, 162) and 0.3 < fov.float().mean() < 0.9
    seen = 0
    for seed in range(2):
        out = renderer.render(seed, return_ids=True)
        assert out.image.shape == (3, 135, 162) and out.image.dtype == torch.uint8
        assert out.image[:, ~fov].float().mean() < out.image[:, fov].float().mean()
        for k, person in enumerate(out.people):
            pixels = out.person_ids == k
            assert not (pixels & ~box_mask(small, torch.tensor(person.box, dtype=F64))).any(), (seed, k)
            seen += int(pixels.sum())
    assert seen > 200


def test_scaled_camera_maps_pixels_with_the_image(real):
    half = real.scaled(0.5)
    assert half.image_size == (650, 540)
    d = torch.nn.functional.normalize(torch.randn(500, 3, dtype=F64, generator=torch.Generator().manual_seed(2)), dim=-1)
    d = d[real.visible(d)]
    torch.testing.assert_close(half.project(d), (real.project(d) + 0.5) * 0.5 - 0.5, rtol=0, atol=1e-9)
    # uneven rounding: different factors along u and v
    odd = real.scaled(0.123)
    sx, sy = odd.width / WIDTH, odd.height / HEIGHT
    assert sx != sy
    expected = torch.stack(((real.project(d)[:, 0] + 0.5) * sx - 0.5, (real.project(d)[:, 1] + 0.5) * sy - 0.5), -1)
    torch.testing.assert_close(odd.project(d), expected, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------- (7) files and bad input
def test_save_load_round_trip(tmp_path, small):
    path = tmp_path / "calib_results.txt"
    small.save(path)
    back = OCamCamera.load(path)
    for name in ("pol", "invpol", "distortion_center", "affine", "camera_from_world"):
        assert torch.equal(getattr(back, name), getattr(small, name)), name
    assert back.image_size == small.image_size and back.max_radius == small.max_radius
    # OCamCalib's layout: the data of the five sections on lines 3, 7, 11, 15 and 19
    lines = path.read_text().splitlines()
    assert lines[2].split()[0] == "5" and lines[6].split()[0] == str(len(small.invpol))
    assert [float(x) for x in lines[10].split()] == [small.to_ocamcalib()["xc"], small.to_ocamcalib()["yc"]]
    assert lines[18].split() == ["135", "162"] and lines[20].startswith("#camera_from_world")
    assert not list(tmp_path.glob(".tmp-*"))
    save_ocam_calibration(path, back.with_pose(look_down_pose(2.0)))
    assert OCamCamera.load(path).center.tolist() == [0.0, 0.0, 2.0]


def test_missing_invpol_is_fitted(tmp_path, synthetic):
    for name, text in (("absent", calib_text(invpol=None)), ("empty", calib_text().replace(calib_text().splitlines()[6], "0"))):
        path = tmp_path / f"{name}.txt"
        path.write_text(text)
        cam = load_ocam_calibration(path)
        d = ocam_to_camera(np.random.default_rng(3).normal(size=(300, 3)))
        d = d[cam.visible(d)]
        torch.testing.assert_close(cam.project(d), synthetic.project(d), rtol=0, atol=1e-7)
        assert (cam.project(d, exact=False) - synthetic.project(d)).norm(dim=-1).max() < 0.01  # findinvpoly's tolerance
    coef = fit_invpol(POL, 600.0, tolerance=1e-3)
    rho = np.linspace(0, 600, 301)
    theta = np.arctan2(np.polynomial.polynomial.polyval(rho, POL), rho)
    assert np.abs(np.polynomial.polynomial.polyval(theta, coef) - rho).max() <= 1e-3


def test_extra_sections_are_ignored(tmp_path, synthetic):
    path = tmp_path / "calib_results.txt"
    path.write_text(calib_text(extra="#ROI max min radius\n\n600 235\n\n#left right cropped pixel\n\n300 320"))
    assert torch.equal(load_ocam_calibration(path).pol, synthetic.pol)


def mutate(line: int, new: str):
    """A calib_results.txt with 1-based line ``line`` replaced."""
    lines = calib_text().splitlines()
    lines[line - 1] = new
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "text, match",
    [
        (mutate(3, "5 -266.588 0 0.00122"), r"line 3: pol declares 5 coefficients but holds 3"),
        (mutate(3, "5.5 -266.588 0 0.00122 0 0"), r"line 3: pol must start with its number of coefficients"),
        (mutate(7, "12 443.18 308.13"), r"line 7: invpol declares 12 coefficients but holds 2"),
        (mutate(11, "545.87 nan"), r"line 11: center must be finite, got 'nan'"),
        (mutate(11, "545.87"), r"line 11: the center section must hold 2 numbers"),
        (mutate(11, "545.87 6x4"), r"line 11: center holds '6x4', not a number"),
        (mutate(15, "1 0"), r"line 15: the affine section must hold 3 numbers"),
        (mutate(19, "0 1300"), r"line 19: the image size must be positive integers"),
        (mutate(19, "1080 -5"), r"line 19: the image size must be positive integers"),
        (mutate(19, "1080.5 1300"), r"line 19: the image size must be positive integers"),
        ("\n".join(calib_text().splitlines()[:16]), r"missing the image size section"),
        ("# nothing here\n", r"missing the pol section"),
        (mutate(3, "5 266.588 0 0.00122 0 0"), r"pol\[0\] must be negative"),
        (mutate(15, "1 2 1"), r"positive determinant"),
        (calib_text(extra="#camera_from_world\n\n1 0 0 0 0 1 0 0 0 0 1 0\n"), r"camera_from_world must hold 16 numbers"),
        (calib_text(extra="#camera_from_world\n\n1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 2\n"), r"rigid transform"),
    ],
    ids=[
        "pol-too-few", "pol-count", "invpol-too-few", "nan", "center-too-few", "not-a-number", "affine-too-few",
        "zero-height", "negative-width", "fractional-size", "truncated", "empty", "pol0-positive", "affine-det",
        "pose-too-few", "pose-not-rigid",
    ],
)
def test_bad_files_raise(tmp_path, text, match):
    path = tmp_path / "calib_results.txt"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=match) as info:
        load_ocam_calibration(path)
    assert str(info.value).startswith(str(path))


def test_missing_file_and_bad_arguments(tmp_path, synthetic):
    missing = tmp_path / "nope" / "calib_results.txt"
    for error in (CalibrationError, FileNotFoundError):
        with pytest.raises(error, match="calibration file not found: .*nope"):
            OCamCamera.load(missing)
    assert issubclass(CalibrationFileNotFoundError, CalibrationError)
    with pytest.raises(CalibrationError, match="width"):
        OCamCamera.from_ocamcalib(POL, INVPOL, xc=XC, yc=YC, width=0, height=HEIGHT)
    with pytest.raises(CalibrationError, match="invpol must be finite"):
        OCamCamera.from_ocamcalib(POL, [1.0, math.inf], xc=XC, yc=YC, width=WIDTH, height=HEIGHT)
    with pytest.raises(CalibrationError, match="camera_from_world"):
        synthetic.with_pose(torch.eye(3))
    with pytest.raises(ValueError, match="factor"):
        synthetic.scaled(0)
    with pytest.raises(TypeError, match="points"):
        synthetic.project([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="pixels"):
        synthetic.unproject(torch.zeros(3, dtype=F64))
    with pytest.raises(TypeError, match="OCamCamera"):
        save_ocam_calibration(tmp_path / "x.txt", "camera")


def test_load_camera_dispatches_on_the_extension(tmp_path, synthetic):
    txt = tmp_path / "calib_results.txt"
    synthetic.save(txt)
    assert isinstance(load_camera(txt), OCamCamera)
    yaml = tmp_path / "calibration.yml"
    save_calibration(yaml, UnifiedCamera.from_opencv([[300, 0, 320], [0, 300, 320], [0, 0, 1]], [0, 0, 0, 0], 0.9, (640, 640)))
    assert isinstance(load_camera(yaml), UnifiedCamera)
    with pytest.raises(CalibrationError, match=r"unknown calibration format '\.json'"):
        load_camera(tmp_path / "camera.json")


# ---------------------------------------------------------------------- (8) dtype and device
def test_to_float32(synthetic):
    cam32 = synthetic.to(dtype=torch.float32)
    assert cam32.dtype == torch.float32 and cam32.camera_from_world.dtype == torch.float32 and cam32.invpol.dtype == torch.float32
    assert synthetic.dtype == F64  # a copy
    pixels = image_pixels(synthetic, 40)
    rays32 = cam32.unproject(pixels.float())
    assert rays32.dtype == torch.float32
    assert angle_between(rays32.double(), synthetic.unproject(pixels)).max() < 1e-5
    assert (cam32.project(rays32).double() - pixels).norm(dim=-1).max() < 0.02
    rays, valid = cam32.pixel_rays()
    assert rays.dtype == torch.float32 and rays.shape == (HEIGHT, WIDTH, 3) and valid.all()
    assert cam32.to(dtype=F64).project(torch.tensor([0.0, 0.0, 1.0], dtype=F64)).dtype == F64


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.mark.parametrize("device", DEVICES)
def test_to_device(synthetic, device):
    cam = synthetic.to(device)
    assert cam.device.type == device and cam.dtype == F64
    pixels = image_pixels(synthetic, 50)
    rays = cam.unproject(pixels.to(device))
    assert rays.device.type == device
    torch.testing.assert_close(rays.cpu(), synthetic.unproject(pixels), rtol=0, atol=1e-12)
    torch.testing.assert_close(cam.project(rays).cpu(), pixels, rtol=0, atol=1e-6)
    assert cam.pixel_rays()[1].all() and cam.center.device.type == device


# ---------------------------------------------------------------------- dataset folders
def test_dataset_folder_with_ocamcalib_calibration(tmp_path, small):
    records = [ImageRecord("000000.png", "train", [PersonRecord((2.0, 0.5, 0.0, 0.6, 1.7))])]
    image = torch.zeros((3, 135, 162), dtype=torch.uint8)
    data = write_dataset(tmp_path / "ds", small, records, [image], progress=False)
    assert (tmp_path / "ds" / "calib_results.txt").is_file() and not (tmp_path / "ds" / "calibration.yaml").exists()
    assert isinstance(data.camera, OCamCamera) and torch.equal(data.camera.pol, small.pol)
    assert torch.equal(load_dataset(tmp_path / "ds").camera.camera_from_world, small.camera_from_world)
    assert data.load_image(0).shape == (3, 135, 162)
    save_calibration(tmp_path / "ds" / "calibration.yaml", UnifiedCamera.from_opencv(np.eye(3), [0, 0, 0, 0], 0.9, (162, 135)))
    with pytest.raises(DatasetError, match="holds both calibration.yaml and calib_results.txt"):
        load_dataset(tmp_path / "ds")
    # rewriting with the other model leaves one calibration
    write_dataset(tmp_path / "ds", small, records, [image], progress=False, overwrite=True)
    assert not (tmp_path / "ds" / "calibration.yaml").exists()
    (tmp_path / "ds" / "calib_results.txt").write_text(mutate(19, "135 0"))
    with pytest.raises(DatasetError, match=r"calib_results.txt: line 19"):
        load_dataset(tmp_path / "ds")


@pytest.mark.parametrize("crop_mode", ["enclosing", "rectified"])
def test_environment_and_detector_work_unchanged(small, crop_mode):
    from omnidrl.detect import Detector
    from omnidrl.envs import NUM_ACTIONS, TRIGGER, OmniDetectionEnv
    from omnidrl.envs.oracle import GreedyIoUPolicy

    person = torch.tensor([[2.0, 0.5, 0.0, 0.6, 1.7]])
    image = torch.full((1, 3, 135, 162), 50, dtype=torch.uint8)
    image[0, 0][box_mask(small, person[0].double())] = 230
    env = OmniDetectionEnv(small, image, person[None], torch.ones(1, 1, dtype=torch.bool), num_envs=1, crop_size=16,
                           crop_mode=crop_mode, mode="eval")
    starts = env.test_starts().double()
    best = int(box_iou(small, starts, person.double().expand(len(starts), 5)).argmax())
    env.set_eval_pairs([[0, best]])  # from the start that overlaps the person most
    roll = env.rollout(60, GreedyIoUPolicy(env), break_when_any_done=True)
    assert roll["action"][0, -1].argmax().item() == TRIGGER  # the oracle, through this camera, reached the person
    iou_env = roll["iou"][0, -1].item()
    assert iou_env >= 0.6
    # the environment's IoU is the geometry module's, through this camera
    assert box_iou(small, roll["box"][0, -1].double(), person[0].double()).item() == pytest.approx(iou_env, abs=2e-3)

    def trigger(td):
        n = td.batch_size[0]
        td.set("action_value", torch.zeros(n, NUM_ACTIONS))
        return td.set("action", torch.nn.functional.one_hot(torch.full((n,), TRIGGER), NUM_ACTIONS))

    found = Detector(small, trigger, None, env_options={"crop_size": 16, "crop_mode": crop_mode}, rounds=1).detect(image)
    assert len(found[0]) >= 1 and all(d.outline.shape[1] == 2 for d in found[0])
