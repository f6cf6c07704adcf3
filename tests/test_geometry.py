"""Tests of omnidrl.geometry against hand-derived values, analytic identities, OpenCV and shapely."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import shapely
import torch

from omnidrl.camera import UnifiedCamera, look_down_pose
from omnidrl.geometry import (
    box_area,
    box_corners,
    box_edges,
    box_image_bounds,
    box_iou,
    box_iou_cells,
    box_mask,
    box_outline,
    cartesian_to_cylindrical,
    check_boxes,
    cylindrical_to_cartesian,
    line_conic,
    line_moment,
    ray_hits_box,
)

F64 = torch.float64
HEIGHT = 2.5  # camera height above the floor (m)

# (rho, beta, z, w, h) pairs and what makes each one interesting
PAIRS = [
    ((2.0, 0.3, 0.0, 0.6, 1.7), (2.2, 0.4, 0.0, 0.7, 1.8)),  # partial overlap
    ((2.0, 0.3, 0.0, 0.6, 1.7), (2.0, 0.3, 0.0, 0.6, 1.7)),  # identical: 1
    ((2.0, 0.3, 0.0, 1.0, 2.0), (2.0, 0.3, 0.5, 0.4, 0.8)),  # nested: area ratio
    ((2.0, 0.3, 0.0, 0.6, 1.7), (4.0, 0.35, 0.0, 0.6, 1.7)),  # same azimuth, other distance
    ((1.0, 0.3, 0.0, 0.6, 1.7), (4.0, 0.35, 0.0, 1.5, 3.0)),  # disjoint in the image: 0
    ((3.0, -3.1, 0.0, 0.6, 1.7), (3.0, 3.1, 0.0, 0.6, 1.7)),  # across beta = +-pi
    ((0.8, 2.0, 0.5, 0.4, 3.0), (0.9, 2.1, 0.0, 0.5, 2.8)),  # both cross the camera height
    ((1.2, -1.0, 0.2, 0.9, 1.2), (1.0, -0.8, 0.0, 0.5, 1.9)),  # a cross-shaped overlap
    ((0.3, 0.0, 0.0, 1.5, 1.7), (0.3, 1.7, 0.0, 1.5, 1.7)),  # wide, near the axis: no common plane
    ((0.3, 0.0, 0.0, 1.5, 1.7), (0.3, 3.0, 0.0, 1.5, 1.7)),  # near-opposite: 0
]
# boxes whose projected region lies inside the 160 x 160 mask camera's image, or crosses its border
MASK_BOXES = [
    (2.0, 0.3, 0.0, 0.6, 1.7),
    (1.0, 2.5, 0.0, 0.8, 1.8),
    (0.4, -1.0, 0.2, 1.2, 2.0),
    (3.5, -2.5, 0.0, 0.5, 1.6),
    (1.5, 1.3, 0.0, 0.6, 3.6),  # its top leaves the image
]


def make_camera(size: int) -> UnifiedCamera:
    """A look-down camera at HEIGHT with skew and all four distortion coefficients."""
    f = 0.3 * size
    K = np.array([[f, 0.5, size / 2 + 1.3], [0.0, 0.98 * f, size / 2 - 1.1], [0.0, 0.0, 1.0]])
    return UnifiedCamera.from_opencv(K, [-0.05, 0.01, 0.001, -0.0008], 0.95, (size, size), look_down_pose(HEIGHT))


@pytest.fixture(scope="module")
def cam() -> UnifiedCamera:
    return make_camera(640)


@pytest.fixture(scope="module")
def small_cam() -> UnifiedCamera:
    return make_camera(160)


def polygon(camera: UnifiedCamera, box, samples: int = 300) -> shapely.Polygon:
    """The projected region as a shapely polygon of a dense outline."""
    poly = shapely.Polygon(box_outline(camera, torch.as_tensor(box, dtype=F64), samples).numpy())
    assert poly.is_valid
    return poly


def shapely_iou(camera, a, b) -> float:
    pa, pb = polygon(camera, a), polygon(camera, b)
    return pa.intersection(pb).area / pa.union(pb).area


def random_boxes(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.6, -math.pi, 0.0, 0.2, 0.5], dtype=F64)
    hi = torch.tensor([5.0, math.pi, 0.5, 1.4, 2.2], dtype=F64)
    return lo + (hi - lo) * torch.rand(n, 5, generator=g, dtype=F64)


# ---------------------------------------------------------------------- cylindrical coordinates, corners, edges
def test_cylindrical_coordinates():
    cyl = torch.tensor([[2.0, math.pi / 2, 1.0], [1.0, math.pi, -0.5], [3.0, -math.pi / 4, 0.0]], dtype=F64)
    s = math.sqrt(0.5)
    xyz = torch.tensor([[0.0, 2.0, 1.0], [-1.0, 0.0, -0.5], [3 * s, -3 * s, 0.0]], dtype=F64)
    torch.testing.assert_close(cylindrical_to_cartesian(cyl), xyz, rtol=0, atol=1e-15)
    torch.testing.assert_close(cartesian_to_cylindrical(xyz), cyl, rtol=0, atol=1e-15)


def test_box_corners_by_hand():
    # rho = 2, beta = pi/2: bottom centre (0, 2, 0), tangent (-1, 0, 0); w = 1, h = 1.8
    corners = box_corners(torch.tensor([2.0, math.pi / 2, 0.0, 1.0, 1.8], dtype=F64))
    expected = torch.tensor([[0.5, 2.0, 0.0], [-0.5, 2.0, 0.0], [0.5, 2.0, 1.8], [-0.5, 2.0, 1.8]], dtype=F64)
    torch.testing.assert_close(corners, expected, rtol=0, atol=1e-15)


def test_box_corners_edges_and_facing():
    boxes = random_boxes(50, seed=0)
    c = box_corners(boxes)
    rho, beta, z, w, h = boxes.unbind(-1)
    # the paper's edges (1,2), (1,3), (2,4), (3,4) are the four sides, of lengths w, h, h, w
    lengths = torch.stack([(c[:, j] - c[:, i]).norm(dim=-1) for i, j in ((0, 1), (0, 2), (1, 3), (2, 3))], -1)
    torch.testing.assert_close(lengths, torch.stack((w, h, h, w), -1))
    # (1,2) and (3,4) are horizontal, (1,3) and (2,4) vertical; z spans [z, z + h]
    torch.testing.assert_close(c[:, [0, 1], 2], z[:, None].expand(-1, 2))
    torch.testing.assert_close(c[:, [2, 3], 2], (z + h)[:, None].expand(-1, 2))
    # the rectangle faces the axis: its normal is radial and every corner lies at radial depth rho
    radial = torch.stack((torch.cos(beta), torch.sin(beta), torch.zeros_like(beta)), -1)
    normal = torch.linalg.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    torch.testing.assert_close(torch.linalg.cross(normal, radial).norm(dim=-1), torch.zeros_like(rho), rtol=0, atol=1e-12)
    torch.testing.assert_close((c * radial[:, None]).sum(-1), rho[:, None].expand(-1, 4))
    # x1 is on the beta- side, x2 on the beta+ side, both at half-angle atan(w / 2 rho) from beta
    az = cartesian_to_cylindrical(c[:, :2])[..., 1]
    half = torch.atan(w / (2 * rho))
    dev = torch.remainder(az - beta[:, None] + math.pi, 2 * math.pi) - math.pi
    torch.testing.assert_close(dev, torch.stack((-half, half), -1))


def test_box_edges():
    box = torch.tensor([2.0, 0.7, 0.1, 0.6, 1.7], dtype=F64)
    e = box_edges(box, 5)
    c = box_corners(box)
    assert e.shape == (4, 5, 3)
    for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 3), (2, 3))):
        torch.testing.assert_close(e[k, 0], c[i])
        torch.testing.assert_close(e[k, -1], c[j])
        steps = e[k, 1:] - e[k, :-1]
        torch.testing.assert_close(steps, ((c[j] - c[i]) / 4).expand(4, 3))  # evenly spaced on the segment


# ---------------------------------------------------------------------- the line-image conic
def printed_conic(l: torch.Tensor, xi: float, eta: float) -> torch.Tensor:
    """The paper's matrix as printed: entry (3,1) is l1*l2 and entry (2,2) uses eta^2."""
    l1, l2, l3 = l.unbind(-1)
    a = 1 - xi * xi
    rows = (
        (l1 * l1 * a - l3 * l3 * xi * xi, l1 * l2 * a, l1 * l3),
        (l1 * l2 * a, l2 * l2 * a - l3 * l3 * eta * eta, l2 * l3),
        (l1 * l2, l2 * l3, l3 * l3),
    )
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def conic_residuals(cam: UnifiedCamera, x1: torch.Tensor, x2: torch.Tensor, conic) -> torch.Tensor:
    """|[m, 1] C [m, 1]^T| / (|m|^2 + 1) for points m imaged from the segments x1 -> x2 (camera frame)."""
    l = line_moment(x1, x2)
    l = l / l.norm(dim=-1, keepdim=True)
    s = torch.linspace(0.02, 0.98, 25, dtype=F64)[:, None, None]
    m = cam.normalized(x1 * (1 - s) + x2 * s)  # (25, n, 2)
    mh = torch.cat((m, torch.ones_like(m[..., :1])), -1)
    C = conic(l)
    return torch.einsum("...i,...ij,...j->...", mh, C, mh).abs() / (mh * mh).sum(-1)


@pytest.mark.parametrize("xi", [0.0, 0.6, 0.95, 1.0, 1.4])
def test_conic_of_projected_segments(xi):
    cam = UnifiedCamera.from_opencv(np.eye(3), np.zeros(4), xi, (640, 640), np.eye(4))
    g = torch.Generator().manual_seed(1)
    x1 = torch.randn(200, 3, generator=g, dtype=F64) * 2
    x2 = torch.randn(200, 3, generator=g, dtype=F64) * 2
    x1[:, 2], x2[:, 2] = x1[:, 2].abs() + 0.5, x2[:, 2].abs() + 0.5  # both ends in front: the segment is imaged
    good = conic_residuals(cam, x1, x2, lambda l: line_conic(l, xi))
    assert good.max() < 1e-12
    eta = xi + 0.7  # the paper's eta, a different parameter
    bad = conic_residuals(cam, x1, x2, lambda l: printed_conic(l, xi, eta))
    assert bad.median() > 1e-3


def test_box_edges_lie_on_their_conics(cam):
    # a box's outline, in the camera frame: each edge's points satisfy the conic of the edge's line
    box = torch.tensor([[1.8, 0.4, 0.0, 0.7, 1.7], [0.7, -2.0, 0.3, 1.1, 2.9]], dtype=F64)
    corners = cam.world_to_camera(box_corners(box))  # (2, 4, 3)
    for i, j in ((0, 1), (0, 2), (1, 3), (2, 3)):
        res = conic_residuals(cam, corners[:, i], corners[:, j], lambda l: line_conic(l, cam.xi))
        assert res.max() < 1e-12


# ---------------------------------------------------------------------- outline and bounds
@pytest.mark.omnidir
def test_box_outline_walks_the_corners(cam):
    box = torch.tensor([1.8, 0.4, 0.0, 0.7, 1.7], dtype=F64)
    n = 6
    outline = box_outline(cam, box, n)
    assert outline.shape == (4 * (n - 1), 2)
    # vertices x1, x2, x4, x3 at 0, n-1, 2(n-1), 3(n-1), against OpenCV's projection of the corners
    R = cam.camera_from_world[:3, :3].numpy()
    rvec, tvec = cv2.Rodrigues(R)[0].ravel(), cam.camera_from_world[:3, 3].numpy()
    corners = box_corners(box).numpy()[[0, 1, 3, 2]]
    ref, _ = cv2.omnidir.projectPoints(corners.reshape(1, 4, 3), rvec, tvec, cam.K.numpy(), float(cam.xi), cam.D.numpy())
    np.testing.assert_allclose(outline[:: n - 1].numpy(), ref.reshape(4, 2), rtol=0, atol=1e-9)


def test_box_image_bounds_enclose_mask(small_cam):
    boxes = torch.tensor(MASK_BOXES, dtype=F64)
    masks = box_mask(small_cam, boxes)
    bounds = box_image_bounds(small_cam, boxes)
    free = box_image_bounds(small_cam, boxes, clamp=False)
    for mask, b, f in zip(masks, bounds, free):
        v, u = torch.nonzero(mask, as_tuple=True)
        assert len(u) > 50
        tol = 0.05  # the outline's 16 samples per edge may cut a curved extreme by a few hundredths of a pixel
        assert u.min() >= b[0] - tol and v.min() >= b[1] - tol and u.max() <= b[2] + tol and v.max() <= b[3] + tol
        # clamping clips to the image and changes nothing else
        limit = torch.tensor([159.0, 159.0] * 2, dtype=F64)
        torch.testing.assert_close(b, torch.minimum(f.clamp_min(0), limit))
    assert free[4, 1] < 0 and bounds[4, 1] == 0  # the tall box leaves the image at the top


# ---------------------------------------------------------------------- rays, masks, areas
def test_ray_hits_box_by_hand():
    # box in the plane y = 2, x in [-0.5, 0.5], z in [0, 1.8]; rays from the viewpoint (0, 0, 1)
    origin = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    box = torch.tensor([2.0, math.pi / 2, 0.0, 1.0, 1.8], dtype=F64)
    rays = torch.tensor(
        [
            [0.0, 1.0, -0.25],  # hits (0, 2, 0.5)
            [0.2, 1.0, 0.3],  # hits (0.4, 2, 1.6)
            [0.0, -1.0, -0.25],  # the plane is behind
            [1.0, 1.0, 0.0],  # hits the plane at x = 2 > w/2
            [0.0, 1.0, 0.5],  # hits the plane at z = 2 > 1.8
            [0.0, 1.0, -0.6],  # hits the plane at z = -0.2 < 0
            [1.0, 0.0, 0.0],  # parallel to the plane
        ],
        dtype=F64,
    )
    assert ray_hits_box(origin, rays, box).tolist() == [True, True, False, False, False, False, False]


def test_box_mask_matches_shapely(small_cam):
    boxes = torch.tensor(MASK_BOXES, dtype=F64)
    masks = box_mask(small_cam, boxes)
    assert masks.shape == (5, 160, 160) and masks.dtype == torch.bool
    v, u = np.mgrid[0:160, 0:160]
    for box, mask in zip(MASK_BOXES, masks.numpy()):
        poly = polygon(small_cam, box, 400)
        inside = shapely.contains_xy(poly, u, v)
        wrong = inside != mask
        # only pixel centres on the (densely sampled) boundary itself may disagree
        if wrong.any():
            assert shapely.distance(poly.exterior, shapely.points(u[wrong], v[wrong])).max() < 0.05
        assert mask.sum() > 50


def test_box_area_matches_shapely(cam):
    boxes = torch.tensor([p[0] for p in PAIRS[:5]], dtype=F64)  # all inside the 640 x 640 image
    ref = torch.tensor([polygon(cam, b).area for b in boxes.tolist()], dtype=F64)
    torch.testing.assert_close(box_area(cam, boxes), ref, rtol=5e-3, atol=0)


# ---------------------------------------------------------------------- IoU
def test_box_iou_matches_shapely(cam):
    a = torch.tensor([p[0] for p in PAIRS], dtype=F64)
    b = torch.tensor([p[1] for p in PAIRS], dtype=F64)
    ref = torch.tensor([shapely_iou(cam, p, q) for p, q in PAIRS], dtype=F64)
    iou = box_iou(cam, a, b)
    torch.testing.assert_close(iou, ref, rtol=0, atol=0.01)
    torch.testing.assert_close(box_iou(cam, b, a), iou, rtol=0, atol=1e-9)
    assert iou[1] > 0.999 and iou[4] == 0 and iou[9] == 0
    torch.testing.assert_close(box_iou(cam, a[8], b[8]), iou[8])  # the no-common-plane fallback, unbatched
    # nested: the intersection is the small box, so IoU is the area ratio
    torch.testing.assert_close(float(iou[2]), polygon(cam, PAIRS[2][1]).area / polygon(cam, PAIRS[2][0]).area, rtol=0, atol=0.01)


def test_box_iou_random_pairs_match_shapely(cam):
    a = random_boxes(40, seed=2)
    g = torch.Generator().manual_seed(3)
    b = a + torch.randn(40, 5, generator=g, dtype=F64) * torch.tensor([0.3, 0.1, 0.1, 0.15, 0.3], dtype=F64)
    b[:, [0, 3, 4]] = b[:, [0, 3, 4]].abs() + 0.05
    iou = box_iou(cam, a, b)
    ref = torch.tensor([shapely_iou(cam, p, q) for p, q in zip(a.tolist(), b.tolist())], dtype=F64)
    assert (ref > 0.1).sum() > 15  # the sample exercises real overlaps
    torch.testing.assert_close(iou, ref, rtol=0, atol=0.01)


def test_box_iou_cells_matches_shapely_inside_image(cam):
    # patch sampling counts only what is inside the image, so use pairs that stay inside it
    pairs = [PAIRS[i] for i in (0, 2, 3, 5, 7, 8)]
    a = torch.tensor([p[0] for p in pairs], dtype=F64)
    b = torch.tensor([p[1] for p in pairs], dtype=F64)
    ref = torch.tensor([shapely_iou(cam, p, q) for p, q in pairs], dtype=F64)
    torch.testing.assert_close(box_iou_cells(cam, a, b), ref, rtol=0, atol=0.03)


def test_box_iou_broadcasts_and_keeps_dtype(cam):
    a = torch.tensor([p[0] for p in PAIRS[:2]], dtype=F64)[:, None, :]  # (2, 1, 5)
    b = torch.tensor([p[1] for p in PAIRS[:3]], dtype=F64)  # (3, 5)
    iou = box_iou(cam, a, b)
    assert iou.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert abs(iou[i, j] - shapely_iou(cam, a[i, 0].tolist(), b[j].tolist())) < 0.01
    iou32 = box_iou(cam, a.float(), b.float())
    assert iou32.dtype == torch.float32
    torch.testing.assert_close(iou32.double(), iou, rtol=0, atol=1e-4)


# ---------------------------------------------------------------------- gradients, batches, dtypes
def test_gradcheck_box_outline(cam):
    box = torch.tensor([[1.8, 0.4, 0.1, 0.7, 1.7], [0.9, -2.0, 0.0, 0.5, 1.2]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda b: box_outline(cam, b, 4), (box,))
    c = torch.tensor([[1.0, 0.3, -0.2]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: box_corners(torch.cat((x, torch.tensor([[0.6, 1.7]], dtype=F64)), -1)), (c,))


@pytest.mark.parametrize("shape", [(), (1,), (2,), (2, 3)])
def test_batch_shapes(small_cam, shape):
    n = math.prod(shape)
    boxes = torch.tensor((MASK_BOXES * 2)[:n], dtype=F64).reshape(*shape, 5)
    assert box_corners(boxes).shape == (*shape, 4, 3)
    assert box_edges(boxes, 5).shape == (*shape, 4, 5, 3)
    outline = box_outline(small_cam, boxes, 5)
    assert outline.shape == (*shape, 16, 2)
    assert box_image_bounds(small_cam, boxes).shape == (*shape, 4)
    masks = box_mask(small_cam, boxes)
    assert masks.shape == (*shape, 160, 160)
    iou = box_iou(small_cam, boxes, boxes)
    assert iou.shape == shape and (iou > 0.999).all()
    assert box_area(small_cam, boxes, cells=4).shape == shape
    # each batch element equals its own unbatched result
    flat = boxes.reshape(-1, 5)
    for k in range(n):
        torch.testing.assert_close(outline.reshape(-1, 16, 2)[k], box_outline(small_cam, flat[k], 5))
        assert torch.equal(masks.reshape(-1, 160, 160)[k], box_mask(small_cam, flat[k]))


def test_float32_in_float32_out(small_cam):
    boxes = torch.tensor(MASK_BOXES, dtype=torch.float32)
    ref = torch.tensor(MASK_BOXES, dtype=F64)
    for fn in (box_corners, lambda b: box_outline(small_cam, b), lambda b: box_image_bounds(small_cam, b)):
        out = fn(boxes)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out.double(), fn(ref), rtol=1e-5, atol=1e-3)
    assert box_iou(small_cam, boxes, boxes.flip(0)).dtype == torch.float32
    assert box_area(small_cam, boxes, cells=4).dtype == torch.float32
    m32 = box_mask(small_cam, boxes)
    # float32 rays may flip a few pixel centres that lie on the boundary
    assert (m32 != box_mask(small_cam, ref)).sum() <= 5
    assert line_conic(torch.ones(3), 0.5).dtype == torch.float32


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "box, error, match",
    [
        (torch.ones(4, dtype=F64), ValueError, r"box must have shape \(\.\.\., 5\)"),
        (torch.ones(5, dtype=torch.int64), TypeError, "box must be a floating point tensor"),
        ([2.0, 0.0, 0.0, 0.5, 1.7], TypeError, "box must be a torch.Tensor"),
        (torch.tensor([2.0, math.nan, 0.0, 0.5, 1.7], dtype=F64), ValueError, "box holds non-finite values"),
        (torch.tensor([0.0, 0.0, 0.0, 0.5, 1.7], dtype=F64), ValueError, "rho, w and h must be positive"),
        (torch.tensor([2.0, 0.0, 0.0, -0.5, 1.7], dtype=F64), ValueError, "rho, w and h must be positive"),
        (torch.tensor([2.0, 0.0, 0.0, 0.5, 0.0], dtype=F64), ValueError, "rho, w and h must be positive"),
    ],
)
def test_bad_boxes_raise(small_cam, box, error, match):
    with pytest.raises(error, match=match):
        check_boxes(box)
    with pytest.raises(error, match=match):
        box_outline(small_cam, box)
    with pytest.raises(error, match=match):
        box_mask(small_cam, box)
    good = torch.tensor(MASK_BOXES[0], dtype=F64)
    with pytest.raises(error, match=match.replace("box", "box_b")):
        box_iou(small_cam, good, box)


def test_other_bad_input_raises(small_cam):
    good = torch.tensor(MASK_BOXES[0], dtype=F64)
    with pytest.raises(ValueError, match="samples_per_edge must be >= 2"):
        box_outline(small_cam, good, 1)
    with pytest.raises(ValueError, match="xi must be >= 0"):
        line_conic(torch.ones(3, dtype=F64), -0.5)
    with pytest.raises(ValueError, match=r"moment must have shape \(\.\.\., 3\)"):
        line_conic(torch.ones(2, dtype=F64), 0.5)
    with pytest.raises(ValueError, match="x2 must have shape"):
        line_moment(torch.ones(3, dtype=F64), torch.ones(4, dtype=F64))
    with pytest.raises(ValueError, match="cyl must have shape"):
        cylindrical_to_cartesian(torch.ones(2, dtype=F64))
    with pytest.raises(ValueError, match="xyz must have shape"):
        cartesian_to_cylindrical(torch.ones(5, dtype=F64))


def test_windowed_box_mask_is_the_full_mask():
    """The detector's inhibition mask, computed in the outline's enclosing rectangle, is box_mask's: for boxes near
    and far, wide and narrow, at the image border and straddling the view's limits."""
    from omnidrl.data.render import synthetic_camera
    from omnidrl.geometry import box_mask, box_mask_windowed

    camera = synthetic_camera(320)
    gen = torch.Generator().manual_seed(3)
    boxes = torch.cat([
        torch.tensor([[0.3, 0.0, 0.0, 0.3, 1.8], [0.5, 2.0, 0.0, 1.5, 2.5], [7.5, -1.0, 0.0, 0.6, 1.7], [2.0, 3.1, 0.0, 2.9, 0.4]]),
        torch.stack([0.4 + 6 * torch.rand(40, generator=gen), (2 * torch.rand(40, generator=gen) - 1) * math.pi, torch.zeros(40),
                     0.2 + 2 * torch.rand(40, generator=gen), 0.4 + 2 * torch.rand(40, generator=gen)], -1),
    ]).to(torch.float64)
    for box in boxes:
        full = box_mask(camera, box)
        assert torch.equal(box_mask_windowed(camera, box), full), box
    assert sum(int(box_mask(camera, b).sum()) > 0 for b in boxes) >= 40
