"""Cylindrical panorama unwarping: hand-derived coordinates, invariants, and agreement of both paths."""

import math

import cv2
import numpy as np
import pytest
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.data.unwarp import Unwarper
from omnidrl.geometry import box_corners, box_mask, box_outline

HEIGHT = 1.3  # viewpoint above the floor, metres


def make_camera(distortion=(0.0, 0.0, 0.0, 0.0), size=160, focal=50.0, xi=0.9):
    c = (size - 1) / 2
    K = [[focal, 0.0, c], [0.0, focal, c], [0.0, 0.0, 1.0]]
    return UnifiedCamera.from_opencv(K, distortion, xi, (size, size), look_down_pose(HEIGHT))


@pytest.fixture(scope="module")
def camera():
    return make_camera((-0.05, 0.01, 1e-3, -1e-3))


@pytest.fixture(scope="module")
def unwarper(camera):
    return Unwarper(camera, width=256, height=64)


def test_hand_derived_coordinates():
    # elevation ±45°: ζ in [-1, 1], v = 45 (1 - ζ) - 0.5; u = (π - β) 360 / 2π - 0.5.
    uw = Unwarper(make_camera(), width=360, height=90, elevation=(-math.pi / 4, math.pi / 4))
    points = torch.tensor(
        [
            [2.0, 0.0, HEIGHT + 1.0],  # β = 0, ζ = 0.5
            [0.0, -3.0, HEIGHT - 3.0],  # β = -π/2, ζ = -1
            [0.0, 0.5, HEIGHT],  # β = π/2, ζ = 0
            [-1.0, 0.0, HEIGHT + 0.25],  # β = π (the seam), ζ = 0.25
        ],
        dtype=torch.float64,
    )
    expected = torch.tensor([[179.5, 22.0], [269.5, 89.5], [89.5, 44.5], [-0.5, 33.25]], dtype=torch.float64)
    torch.testing.assert_close(uw.world_to_panorama(points), expected, rtol=0, atol=1e-9)
    # the sampling map at panorama pixel (row 22, column 179) looks along β = π - 2π·179.5/360,
    # ζ = 1 - 2·22.5/90 = 0.5: it must sample the camera's projection of that direction
    beta = math.pi - 2 * math.pi * 179.5 / 360
    zeta = 1 - 2 * 22.5 / 90
    direction = torch.tensor([[math.cos(beta), math.sin(beta), zeta]], dtype=torch.float64)
    torch.testing.assert_close(uw.source[22, 179], uw.camera.project_world(uw.camera.center + direction)[0])


def test_vertical_world_line_is_one_column(camera, unwarper):
    # through the distorted image: project, then unproject (Newton) into the panorama
    z = torch.linspace(0.0, 1.8, 40, dtype=torch.float64)
    line = torch.stack((torch.full_like(z, 2.1 * math.cos(0.7)), torch.full_like(z, 2.1 * math.sin(0.7)), z), -1)
    pixels = camera.project_world(line)
    assert camera.visible_world(line).all()
    pano = unwarper.pixel_to_panorama(pixels)
    expected_u = (math.pi - 0.7) * 256 / (2 * math.pi) - 0.5
    torch.testing.assert_close(pano[:, 0], torch.full_like(z, expected_u), rtol=0, atol=1e-6)
    assert (pano[1:, 1] < pano[:-1, 1]).all()  # higher points are higher rows


def test_vertical_pole_unwarps_to_a_column():
    cam = make_camera(size=384, focal=120.0)
    pole = torch.tensor([2.0, -2.3, 0.0, 0.15, 1.6], dtype=torch.float64)
    mask = box_mask(cam, pole).numpy()
    image = np.zeros((384, 384, 3), np.uint8)
    image[mask] = 255
    uw = Unwarper(cam, width=720, height=120)
    pano = uw.unwarp(image)[..., 0].astype(np.float64)
    mass = pano.sum(1)
    rows = np.nonzero(mass > 0.9 * np.median(mass[mass > 0]))[0]  # rows crossing the whole pole, not its ends
    assert len(rows) > 30
    cols = np.arange(pano.shape[1])
    centroid = (pano[rows] * cols).sum(1) / pano[rows].sum(1)
    expected = (math.pi + 2.3) * 720 / (2 * math.pi) - 0.5
    # a slanted or curved image of the pole would drift by many columns over these rows
    assert abs(centroid.mean() - expected) < 0.2 and np.abs(centroid - expected).max() < 0.6


def test_round_trips(camera, unwarper):
    gen = torch.Generator().manual_seed(0)
    pano = torch.rand(500, 2, generator=gen, dtype=torch.float64) * torch.tensor([256.0, 64.0]) - 0.5
    pixels = unwarper.panorama_to_pixel(pano)
    keep = torch.isfinite(pixels).all(-1)
    assert keep.sum() > 400
    torch.testing.assert_close(unwarper.pixel_to_panorama(pixels[keep]), pano[keep], rtol=0, atol=1e-6)
    # and the other way, from pixels inside the image disc that the panorama covers
    pix = torch.rand(500, 2, generator=gen, dtype=torch.float64) * 159
    back = unwarper.panorama_to_pixel(unwarper.pixel_to_panorama(pix))
    ok = torch.isfinite(back).all(-1)
    assert ok.sum() > 300
    torch.testing.assert_close(back[ok], pix[ok], rtol=0, atol=1e-6)


def test_dtype_follows_input(unwarper):
    p = torch.tensor([[1.0, 1.0, 0.5]], dtype=torch.float32)
    assert unwarper.world_to_panorama(p).dtype == torch.float32
    assert unwarper.panorama_to_pixel(unwarper.world_to_panorama(p)).dtype == torch.float32
    torch.testing.assert_close(
        unwarper.world_to_panorama(p).double(), unwarper.world_to_panorama(p.double()), rtol=0, atol=1e-4
    )


def smooth_image(size, seed=1):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (size // 8, size // 8, 3)).astype(np.float32)
    return cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def test_torch_and_opencv_unwarps_agree(camera, unwarper):
    images = np.stack([smooth_image(160, s) for s in range(3)])
    batch = torch.from_numpy(images).permute(0, 3, 1, 2)
    out = unwarper.unwarp_batch(batch)
    assert out.shape == (3, 3, 64, 256) and out.dtype == torch.uint8
    out_f = unwarper.unwarp_batch(batch.float())
    assert out_f.dtype == torch.float32
    for k in range(3):
        ref = unwarper.unwarp(images[k]).astype(np.float64)
        assert ref.shape == (64, 256, 3)
        diff = np.abs(out[k].permute(1, 2, 0).numpy() - ref)
        assert diff.mean() < 0.5 and np.percentile(diff, 99.5) <= 2
        assert np.abs(out_f[k].permute(1, 2, 0).numpy() - ref).mean() < 0.5
    # panorama pixels whose source is not imaged or over a pixel outside the image are black
    src = unwarper.source
    near = torch.isfinite(src).all(-1) & (src > -1).all(-1) & (src < 160).all(-1)
    assert (~near).sum() > 100
    assert (unwarper.unwarp(images[0])[~near.numpy()] == 0).all()
    assert (out[0].permute(1, 2, 0)[~near] == 0).all()
    # a panorama pixel samples the image where `source` says (nearest pixel, smooth image)
    i, j = 40, 100
    u, v = unwarper.source[i, j].tolist()
    assert np.abs(unwarper.unwarp(images[0])[i, j].astype(float) - images[0][round(v), round(u)]).max() < 12


def test_input_validation(camera, unwarper):
    with pytest.raises(ValueError, match="elevation"):
        Unwarper(camera, elevation=(0.5, 0.2))
    with pytest.raises(ValueError, match="width"):
        Unwarper(camera, width=0)
    with pytest.raises(ValueError, match="image must have shape"):
        unwarper.unwarp(np.zeros((100, 160, 3), np.uint8))
    with pytest.raises(ValueError, match="images must have shape"):
        unwarper.unwarp_batch(torch.zeros(3, 160, 160, dtype=torch.uint8))
    with pytest.raises(ValueError, match="u0 <= u1"):
        unwarper.panorama_rect_to_pixels(torch.tensor([5.0, 1.0, 4.0, 2.0]))


def surface_points(box, n=40):
    """World points (..., n*n, 3) on the rectangles of boxes (..., 5), from their corners."""
    c = box_corners(box)
    s = torch.linspace(0, 1, n, dtype=box.dtype)
    bottom = c[..., 0, None, :] + s[:, None] * (c[..., 1, None, :] - c[..., 0, None, :])
    up = (c[..., 2, :] - c[..., 0, :])[..., None, None, :]
    return (bottom[..., None, :, :] + s[:, None, None] * up).flatten(-3, -2)


BOXES = torch.tensor(
    [
        [2.0, 0.4, 0.0, 0.6, 1.7],
        [1.2, -2.0, 0.0, 0.8, 1.8],  # head above the viewpoint
        [3.5, math.pi, 0.0, 0.7, 1.7],  # straddles the seam
        [0.9, -math.pi + 0.1, 0.2, 1.0, 0.6],  # straddles the seam, entirely below the viewpoint
        [2.5, 1.5, 1.5, 0.5, 0.5],  # entirely above the viewpoint
    ],
    dtype=torch.float64,
)


def test_box_to_panorama_encloses_box_points(unwarper):
    rect = unwarper.box_to_panorama(BOXES)
    pts = unwarper.world_to_panorama(surface_points(BOXES))  # (B, K, 2), u in [-0.5, 255.5)
    u0, v0, u1, v1 = (rect[:, None, k] for k in range(4))
    u = torch.where(pts[..., 0] < u0 - 1e-9, pts[..., 0] + 256, pts[..., 0])
    eps = 1e-9
    assert ((u >= u0 - eps) & (u <= u1 + eps)).all()
    assert ((pts[..., 1] >= v0 - eps) & (pts[..., 1] <= v1 + eps)).all()
    # tight: dense samples reach every bound (the samples include the rows' extremes)
    assert torch.allclose(u.amin(-1), u0[:, 0], atol=1e-6) and torch.allclose(u.amax(-1), u1[:, 0], atol=1e-6)
    assert torch.allclose(pts[..., 1].amin(-1), v0[:, 0], atol=0.05)
    assert torch.allclose(pts[..., 1].amax(-1), v1[:, 0], atol=0.05)
    # the seam boxes: u0 in [-0.5, width - 0.5), u1 past the right edge
    assert (rect[:, 0] >= -0.5).all() and (rect[:, 0] < 255.5).all()
    assert (rect[2:4, 2] > 255.5).all() and (rect[[0, 1, 4], 2] < 255.5).all()
    # hand check for box 0: its sides are at β ± atan(w/2 / ρ)
    half = math.atan(0.3 / 2.0)
    expected_u0 = (math.pi - 0.4 - half) * 256 / (2 * math.pi) - 0.5
    assert rect[0, 0].item() == pytest.approx(expected_u0, abs=1e-9)
    assert (rect[0, 2] - rect[0, 0]).item() == pytest.approx(2 * half * 256 / (2 * math.pi), abs=1e-9)


def signed_area(p):
    """Shoelace area of a closed polygon (K, 2); its sign is the orientation."""
    return 0.5 * (p[:, 0] * p.roll(-1, 0)[:, 1] - p.roll(-1, 0)[:, 0] * p[:, 1]).sum()


def test_rect_outline_encloses_projected_box(camera, unwarper):
    boxes = BOXES[[0, 1, 2]]
    outline = unwarper.panorama_rect_to_pixels(unwarper.box_to_panorama(boxes), samples=64)
    assert outline.shape == (3, 4 * 63, 2)
    pixels = camera.project_world(surface_points(boxes, 12))
    for k in range(3):
        poly = outline[k].numpy().astype(np.float32).reshape(-1, 1, 2)
        dist = [cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in pixels[k].tolist()]
        assert min(dist) > -0.05  # inside, up to the polygon's sampling of the curved sides
        # same orientation as geometry.box_outline (x1 -> x2 -> x4 -> x3)
        assert torch.sign(signed_area(outline[k])) == torch.sign(signed_area(box_outline(camera, boxes[k])))
