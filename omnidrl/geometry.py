"""Boxes in cylindrical world coordinates and their distorted images.

Frames and pixel conventions are those of :mod:`omnidrl.camera`.

A *box* is the paper's state, a tensor ``(..., 5)`` holding ``(ρ, β, z, w, h)``: a vertical
rectangle facing the world Z axis whose bottom edge is centred at the cylindrical point
``(ρ, β, z)``, ``w`` metres wide along the tangent ``t = (−sin β, cos β, 0)`` and ``h``
metres tall. Its corners (:func:`box_corners`) are

    x1 = c − (w/2) t        x2 = c + (w/2) t        (bottom edge, c = (ρ cos β, ρ sin β, z))
    x3 = x1 + h Z           x4 = x2 + h Z           (top edge)

so the paper's edges (1,2), (1,3), (2,4), (3,4) are bottom, β⁻ side, β⁺ side and top.

The *projected region* of a box is the set of pixels whose ray (from the viewpoint)
meets the rectangle; :func:`box_mask` and :func:`box_iou` test exactly that, ray by ray,
so they are exact up to the pixel sampling whatever the distortion.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .camera import UnifiedCamera, _check_points

__all__ = [
    "BOX_FIELDS",
    "check_boxes",
    "cylindrical_to_cartesian",
    "cartesian_to_cylindrical",
    "box_corners",
    "box_edges",
    "line_moment",
    "line_conic",
    "box_outline",
    "box_image_bounds",
    "ray_hits_box",
    "box_mask_windowed",
    "box_mask",
    "box_iou",
    "box_area",
    "box_outline_area",
    "box_overlap",
    "box_iou_cells",
]

BOX_FIELDS = ("rho", "beta", "z", "w", "h")
EDGES = ((0, 1), (0, 2), (1, 3), (2, 3))  # the paper's (1,2), (1,3), (2,4), (3,4), zero-based


def check_boxes(box: Tensor, name: str = "box") -> None:
    """Raise a clear error unless ``box`` is a finite ``(..., 5)`` float tensor with ρ, w, h > 0."""
    _check_points(box, 5, name)
    if not torch.isfinite(box).all():
        raise ValueError(f"{name} holds non-finite values")
    if (box[..., 0] <= 0).any() or (box[..., 3] <= 0).any() or (box[..., 4] <= 0).any():
        raise ValueError(f"{name}: rho, w and h must be positive (fields {BOX_FIELDS})")


def cylindrical_to_cartesian(cyl: Tensor) -> Tensor:
    """``(..., 3)`` (ρ, β, z) → ``(..., 3)`` (x, y, z) with ``x = ρ cos β, y = ρ sin β``."""
    _check_points(cyl, 3, "cyl")
    rho, beta, z = cyl.unbind(-1)
    return torch.stack((rho * torch.cos(beta), rho * torch.sin(beta), z), dim=-1)


def cartesian_to_cylindrical(xyz: Tensor) -> Tensor:
    """``(..., 3)`` (x, y, z) → ``(..., 3)`` (ρ, β, z), β in (−π, π]."""
    _check_points(xyz, 3, "xyz")
    x, y, z = xyz.unbind(-1)
    return torch.stack((torch.hypot(x, y), torch.atan2(y, x), z), dim=-1)


def _box_frame(box: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    rho, beta, z = box[..., 0], box[..., 1], box[..., 2]
    cos, sin = torch.cos(beta), torch.sin(beta)
    zero = torch.zeros_like(rho)
    centre = torch.stack((rho * cos, rho * sin, z), dim=-1)
    normal = torch.stack((cos, sin, zero), dim=-1)  # points away from the axis
    tangent = torch.stack((-sin, cos, zero), dim=-1)  # direction of growing β
    return centre, normal, tangent


def box_corners(box: Tensor) -> Tensor:
    """World corners ``(..., 4, 3)`` x1..x4 of boxes ``(..., 5)`` (see module docstring)."""
    _check_points(box, 5, "box")
    centre, _, tangent = _box_frame(box)
    half = (box[..., 3:4] / 2) * tangent
    up = torch.zeros_like(centre)
    up[..., 2] = box[..., 4]
    x1, x2 = centre - half, centre + half
    return torch.stack((x1, x2, x1 + up, x2 + up), dim=-2)


def box_edges(box: Tensor, samples_per_edge: int = 16) -> Tensor:
    """World points ``(..., 4, samples_per_edge, 3)`` along the paper's four edges, in order."""
    corners = box_corners(box)
    s = torch.linspace(0, 1, samples_per_edge, dtype=box.dtype, device=box.device)[:, None]
    edges = [corners[..., i, None, :] * (1 - s) + corners[..., j, None, :] * s for i, j in EDGES]
    return torch.stack(edges, dim=-3)


def line_moment(x1: Tensor, x2: Tensor) -> Tensor:
    """The moment ``l = x1 × x2`` ``(..., 3)`` of the line through two camera frame points."""
    _check_points(x1, 3, "x1")
    _check_points(x2, 3, "x2")
    return torch.linalg.cross(x1, x2, dim=-1)


def line_conic(moment: Tensor, xi: Tensor | float) -> Tensor:
    """The conic ``C`` ``(..., 3, 3)`` of a 3D line's image on the normalised plane.

    A normalised point ``m`` (see :meth:`UnifiedCamera.normalized`) lies on the image of the
    line with moment ``l`` (camera frame) iff ``[m, 1] C [m, 1]^T = 0``. This is the paper's
    equation with its two typos corrected (entry (3,1) is l1·l3, entry (2,2) uses ξ²)::

        [ l1²(1-ξ²) - l3²ξ²    l1 l2 (1-ξ²)        l1 l3 ]
        [ l1 l2 (1-ξ²)         l2²(1-ξ²) - l3²ξ²   l2 l3 ]
        [ l1 l3                l2 l3               l3²   ]
    """
    _check_points(moment, 3, "moment")
    xi = torch.as_tensor(xi, dtype=moment.dtype, device=moment.device)
    if (xi < 0).any():
        raise ValueError(f"xi must be >= 0, got {xi}")
    l1, l2, l3 = moment.unbind(-1)
    a = 1 - xi * xi
    row0 = torch.stack((l1 * l1 * a - l3 * l3 * xi * xi, l1 * l2 * a, l1 * l3), dim=-1)
    row1 = torch.stack((l1 * l2 * a, l2 * l2 * a - l3 * l3 * xi * xi, l2 * l3), dim=-1)
    row2 = torch.stack((l1 * l3, l2 * l3, l3 * l3), dim=-1)
    return torch.stack((row0, row1, row2), dim=-2)


def box_outline(camera: UnifiedCamera, box: Tensor, samples_per_edge: int = 16) -> Tensor:
    """The closed distorted outline ``(..., 4 * (samples_per_edge - 1), 2)`` in pixels.

    Walks x1 → x2 → x4 → x3 → back to x1 (bottom, β⁺ side, top, β⁻ side); each edge's
    points are projections of points on the 3D segment, i.e. on the arc of its conic.
    """
    check_boxes(box)
    if samples_per_edge < 2:
        raise ValueError(f"samples_per_edge must be >= 2, got {samples_per_edge}")
    e = box_edges(box, samples_per_edge)  # bottom(1,2), side(1,3), side(2,4), top(3,4)
    loop = torch.cat(
        (e[..., 0, :-1, :], e[..., 2, :-1, :], e[..., 3, :, :].flip(-2)[..., :-1, :], e[..., 1, :, :].flip(-2)[..., :-1, :]),
        dim=-2,
    )
    return camera.project_world(loop)


def box_image_bounds(camera: UnifiedCamera, box: Tensor, samples_per_edge: int = 16, clamp: bool = True) -> Tensor:
    """Axis-aligned pixel rectangle ``(..., 4)`` = (u_min, v_min, u_max, v_max) enclosing the outline.

    These are the crop limits of the paper's state I(·). With ``clamp`` the rectangle is
    clipped to the image (``[0, width-1] × [0, height-1]``).
    """
    outline = box_outline(camera, box, samples_per_edge)
    lo = outline.amin(dim=-2)
    hi = outline.amax(dim=-2)
    bounds = torch.cat((lo, hi), dim=-1)
    if clamp:
        limit = torch.tensor([camera.width - 1, camera.height - 1] * 2, dtype=bounds.dtype, device=bounds.device)
        bounds = torch.minimum(bounds.clamp_min(0), limit)
    return bounds


def ray_hits_box(origin: Tensor, rays: Tensor, box: Tensor) -> Tensor:
    """Bool ``(...)``: whether rays from ``origin`` (3,) with directions ``(..., 3)`` meet boxes ``(..., 5)``.

    All in world coordinates; ``rays`` and ``box`` broadcast over their leading shapes.
    """
    centre, normal, tangent = _box_frame(box)
    denom = (rays * normal).sum(-1)
    t = ((centre - origin) * normal).sum(-1) / denom
    hit = origin + t.unsqueeze(-1) * rays
    u = ((hit - centre) * tangent).sum(-1)
    dz = hit[..., 2] - box[..., 2]
    return (t > 0) & (u.abs() <= box[..., 3] / 2) & (dz >= 0) & (dz <= box[..., 4])


def box_mask(camera: UnifiedCamera, box: Tensor) -> Tensor:
    """Bool ``(..., height, width)``: the projected region of each box at full image resolution."""
    check_boxes(box)
    rays, valid = camera.pixel_rays()
    rays = rays.to(box.dtype)
    origin = camera.center.to(box.dtype)
    b = box[..., None, None, :]
    return ray_hits_box(origin, rays, b) & valid


def box_mask_windowed(camera: UnifiedCamera, box: Tensor, margin: int = 2) -> Tensor:
    """:func:`box_mask` of one box ``(5,)``, ``(height, width)``, testing only the pixels of the
    rectangle enclosing its outline (:func:`box_image_bounds`) grown by ``margin``: a person's
    region is a few thousand of a frame's pixels, so this is what the detector's inhibition
    of return uses."""
    check_boxes(box)
    if box.shape != (5,):
        raise ValueError(f"box must be one box (5,), got {tuple(box.shape)}")
    rays, valid = camera.pixel_rays()
    u0, v0, u1, v1 = box_image_bounds(camera, box).tolist()
    u0, v0 = max(int(math.floor(u0)) - margin, 0), max(int(math.floor(v0)) - margin, 0)
    u1, v1 = min(int(math.ceil(u1)) + margin + 1, camera.width), min(int(math.ceil(v1)) + margin + 1, camera.height)
    mask = torch.zeros(camera.height, camera.width, dtype=torch.bool, device=valid.device)
    window = rays[v0:v1, u0:u1].to(box.dtype)
    mask[v0:v1, u0:u1] = ray_hits_box(camera.center.to(box.dtype), window, box) & valid[v0:v1, u0:u1]
    return mask


def _surface_cells(camera: UnifiedCamera, box: Tensor, cells: int) -> tuple[Tensor, Tensor]:
    """Cell centres ``(..., cells², 3)`` on each rectangle and their pixel areas ``(..., cells²)``.

    The rectangle is cut into ``cells × cells`` patches; a patch's area is the shoelace area
    of its projected corners, zero where the patch centre is not imaged or falls outside
    the image.
    """
    corners = box_corners(box)
    s = torch.linspace(0, 1, cells + 1, dtype=box.dtype, device=box.device)
    bottom = corners[..., 0, None, :] + s[:, None] * (corners[..., 1, None, :] - corners[..., 0, None, :])  # (..., c+1, 3)
    up = torch.zeros_like(bottom[..., :1, :])
    up[..., 2] = box[..., 4, None]
    grid = bottom[..., None, :, :] + s[:, None, None] * up[..., None, :, :]  # (..., c+1 rows(t), c+1 cols(s), 3)
    pix = camera.project_world(grid)
    p00, p01, p10, p11 = pix[..., :-1, :-1, :], pix[..., :-1, 1:, :], pix[..., 1:, :-1, :], pix[..., 1:, 1:, :]
    # shoelace of the quadrilateral p00 -> p01 -> p11 -> p10
    area = 0.5 * ((p11[..., 0] - p00[..., 0]) * (p10[..., 1] - p01[..., 1]) - (p10[..., 0] - p01[..., 0]) * (p11[..., 1] - p00[..., 1])).abs()
    centres = 0.25 * (grid[..., :-1, :-1, :] + grid[..., :-1, 1:, :] + grid[..., 1:, :-1, :] + grid[..., 1:, 1:, :])
    centre_pix = 0.25 * (p00 + p01 + p10 + p11)
    inside = (
        camera.visible_world(centres)
        & (centre_pix[..., 0] >= -0.5) & (centre_pix[..., 0] <= camera.width - 0.5)
        & (centre_pix[..., 1] >= -0.5) & (centre_pix[..., 1] <= camera.height - 0.5)
    )
    area = torch.where(inside, area, torch.zeros_like(area))
    return centres.flatten(-3, -2), area.flatten(-2)


def box_outline_area(camera: UnifiedCamera, box: Tensor, samples_per_edge: int = 12) -> Tensor:
    """Pixel area ``(...)`` of the projected region of boxes ``(..., 5)``, from its outline
    (each edge sampled ``samples_per_edge`` times; parts beyond the image border count):
    the areas :func:`box_overlap` uses."""
    return _shoelace(box_outline(camera, box, samples_per_edge + 1)).abs()


def box_area(camera: UnifiedCamera, box: Tensor, cells: int = 24) -> Tensor:
    """Pixel area ``(...)`` of the projected region of boxes ``(..., 5)`` (inside the image)."""
    check_boxes(box)
    return _surface_cells(camera, box, cells)[1].sum(-1)


def _cross2(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_convex(points: Tensor, poly: Tensor, eps: float) -> Tensor:
    """Bool ``(..., P)``: points ``(..., P, 2)`` inside the counter-clockwise convex polygon ``(..., V, 2)``."""
    edge = poly.roll(-1, dims=-2) - poly  # (..., V, 2)
    rel = points[..., :, None, :] - poly[..., None, :, :]  # (..., P, V, 2)
    return (_cross2(edge[..., None, :, :], rel) >= -eps).all(-1)


def _convex_intersection(qa: Tensor, qb: Tensor) -> tuple[Tensor, Tensor]:
    """The intersection of two counter-clockwise convex quadrilaterals ``(..., 4, 2)``.

    Returns its vertices ``(..., V, 2)`` in counter-clockwise order, padded by repeating
    the last vertex (zero-length edges), and whether it is non-empty ``(...)``. The
    vertices are the candidates of the classic construction: corners of each polygon
    inside the other and the crossings of their edges, with repeats (a corner on the
    other polygon's edge is found as both) merged. Two convex quadrilaterals meet in at
    most 8 vertices, so V is 8 (24, every candidate, only if rounding left more).
    """
    scale = (qa.abs().amax((-1, -2)) + qb.abs().amax((-1, -2)))[..., None]
    eps = (1e-9 * scale * scale)[..., None]
    a_in_b = _inside_convex(qa, qb, eps)
    b_in_a = _inside_convex(qb, qa, eps)
    pa, da = qa, qa.roll(-1, dims=-2) - qa  # edges p + t d
    pb, db = qb, qb.roll(-1, dims=-2) - qb
    pa, da = pa[..., :, None, :], da[..., :, None, :]
    pb, db = pb[..., None, :, :], db[..., None, :, :]
    denom = _cross2(da, db)
    rel = pb - pa
    safe = torch.where(denom.abs() > 1e-30, denom, torch.ones_like(denom))
    t = _cross2(rel, db) / safe
    u = _cross2(rel, da) / safe
    crossing = (denom.abs() > 1e-30) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    cross_pts = (pa + t[..., None] * da).flatten(-3, -2)  # (..., 16, 2)
    points = torch.cat((qa, qb, cross_pts), dim=-2)
    valid = torch.cat((a_in_b, b_in_a, crossing.flatten(-2)), dim=-1)
    count = valid.sum(-1, keepdim=True)
    w = valid.to(points.dtype)[..., None]
    centroid = (points * w).sum(-2) / count.clamp_min(1).to(points.dtype)
    angle = torch.atan2(points[..., 1] - centroid[..., None, 1], points[..., 0] - centroid[..., None, 0])
    angle = torch.where(valid, angle, torch.full_like(angle, 10.0))  # invalid ones sort last
    order = angle.argsort(dim=-1)
    points = torch.gather(points, -2, order[..., None].expand_as(points))
    valid = torch.gather(valid, -1, order)
    angle = torch.gather(angle, -1, order)
    # merge repeats: in angular order they are neighbours (or the first and the last valid vertex)
    tol = 1e-7 * scale  # (..., 1)
    repeat = valid & valid.roll(1, dims=-1) & ((points - points.roll(1, dims=-2)).abs().amax(-1) <= tol)
    repeat[..., 0] = False
    last_idx = (count - 1).clamp_min(0)  # (..., 1)
    last_pt = torch.gather(points, -2, last_idx[..., None].expand(*points.shape[:-2], 1, 2))  # (..., 1, 2)
    wraps = (count > 1) & ((last_pt[..., 0, :] - points[..., 0, :]).abs().amax(-1, keepdim=True) <= tol)  # (..., 1)
    repeat = repeat | (wraps & (torch.arange(points.shape[-2], device=points.device) == last_idx))
    valid = valid & ~repeat
    count = valid.sum(-1, keepdim=True)
    order = torch.where(valid, angle, torch.full_like(angle, 10.0)).argsort(dim=-1)
    keep = 8 if count.numel() == 0 or int(count.max()) <= 8 else points.shape[-2]
    order = order[..., :keep]
    points = torch.gather(points, -2, order[..., None].expand(*order.shape, 2))
    valid = torch.gather(valid, -1, order)
    last = torch.gather(points, -2, (count - 1).clamp_min(0)[..., None].expand(*points.shape[:-2], 1, 2))
    points = torch.where(valid[..., None], points, last)
    return points, count.squeeze(-1) >= 3


def _shoelace(loop: Tensor) -> Tensor:
    return 0.5 * _cross2(loop, loop.roll(-1, dims=-2)).sum(-1)


def _plane_polygon_area(camera: UnifiedCamera, origin: Tensor, m: Tensor, e1: Tensor, poly: Tensor, samples: int) -> Tensor:
    """Pixel area of the image of a polygon ``(..., V, 2)`` drawn on the ray plane ``origin + m + x e1 + y Z``."""
    s = torch.arange(samples, dtype=poly.dtype, device=poly.device) / samples
    nxt = poly.roll(-1, dims=-2)
    pts = (poly[..., :, None, :] + s[:, None] * (nxt - poly)[..., :, None, :]).flatten(-3, -2)  # (..., V*samples, 2)
    up = torch.zeros_like(m)
    up[..., 2] = 1
    world = origin + m[..., None, :] + pts[..., 0:1] * e1[..., None, :] + pts[..., 1:2] * up[..., None, :]
    return _shoelace(camera.project_world(world)).abs()


def box_iou(camera: UnifiedCamera, box_a: Tensor, box_b: Tensor, samples_per_edge: int = 12) -> Tensor:
    """IoU ``(...)`` of the projected image regions of boxes ``(..., 5)`` (the paper's IoU).

    See :func:`box_overlap` for how the areas are measured.
    """
    inter, area_a, area_b = box_overlap(camera, box_a, box_b, samples_per_edge)
    return inter / (area_a + area_b - inter).clamp_min(1e-12)


def box_overlap(camera: UnifiedCamera, box_a: Tensor, box_b: Tensor, samples_per_edge: int = 12,
                area_b: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel areas ``(...)`` of the intersection and of each of two boxes' projected regions.

    Areas are measured in pixels, in the image plane (parts beyond the image border
    count), so this is the IoU of the distorted regions as the camera forms them.
    Both rectangles are centrally projected from the viewpoint onto one vertical plane
    facing their mean azimuth, where they become convex quadrilaterals whose intersection
    is exact; the pixel areas of the two regions and of the intersection then come from
    their projected boundaries, each polygon edge sampled ``samples_per_edge`` times (the
    edges are conic arcs in the image). Pairs that cannot be mapped onto one plane (more
    than 180° apart around the viewpoint) fall back to :func:`box_iou_cells`.
    Boxes broadcast against each other. ``area_b``: box_b's areas if already known (e.g.
    the ground truth's, computed once), broadcastable to box_b's shape.
    """
    check_boxes(box_a, "box_a")
    check_boxes(box_b, "box_b")
    shape = torch.broadcast_shapes(box_a.shape, box_b.shape)[:-1]
    # each box's own area once, before broadcasting (one box against P people: P times fewer)
    area_a = box_outline_area(camera, box_a, samples_per_edge).expand(shape)
    if area_b is None:
        area_b = box_outline_area(camera, box_b, samples_per_edge)
    area_b = area_b.expand(shape)
    box_a, box_b = torch.broadcast_tensors(box_a, box_b)
    origin = camera.center.to(box_a.dtype)
    ca, cb = box_corners(box_a), box_corners(box_b)  # (..., 4, 3)
    dir_a = (ca - origin)[..., :2].mean(-2)
    dir_b = (cb - origin)[..., :2].mean(-2)
    mean = dir_a / torch.linalg.vector_norm(dir_a, dim=-1, keepdim=True) + dir_b / torch.linalg.vector_norm(dir_b, dim=-1, keepdim=True)
    norm = torch.linalg.vector_norm(mean, dim=-1, keepdim=True)
    mh = mean / norm.clamp_min(1e-12)
    zero = torch.zeros_like(mh[..., :1])
    m = torch.cat((mh, zero), -1)
    e1 = torch.cat((-mh[..., 1:2], mh[..., 0:1], zero), -1)

    def to_plane(corners: Tensor) -> tuple[Tensor, Tensor]:
        d = corners - origin
        depth = (d * m[..., None, :]).sum(-1)
        x = (d * e1[..., None, :]).sum(-1) / depth
        y = d[..., 2] / depth
        # corner order x1, x2, x4, x3 walks the rectangle's boundary
        q = torch.stack((x, y), -1)[..., [0, 1, 3, 2], :]
        return q, (depth > 1e-9).all(-1)

    qa, ok_a = to_plane(ca)
    qb, ok_b = to_plane(cb)
    mappable = ok_a & ok_b & (norm.squeeze(-1) > 1e-6)
    # orient both quadrilaterals counter-clockwise
    qa = torch.where((_shoelace(qa) < 0)[..., None, None], qa.flip(-2), qa)
    qb = torch.where((_shoelace(qb) < 0)[..., None, None], qb.flip(-2), qb)
    qa = torch.where(mappable[..., None, None], qa, torch.eye(4, 2, dtype=qa.dtype, device=qa.device))
    qb = torch.where(mappable[..., None, None], qb, torch.eye(4, 2, dtype=qb.dtype, device=qb.device))
    poly, nonempty = _convex_intersection(qa, qb)
    inter = _plane_polygon_area(camera, origin, m, e1, poly, samples_per_edge)
    inter = torch.where(nonempty & mappable, torch.minimum(inter, torch.minimum(area_a, area_b)), torch.zeros_like(inter))
    if not bool(mappable.all()):
        # regions can only meet if the boxes' azimuth ranges, seen from the viewpoint, meet
        fallback = ~mappable & _azimuths_overlap(ca, cb, origin)
        if bool(fallback.any()):
            iou = box_iou_cells(camera, box_a[fallback], box_b[fallback])
            aa, ab = area_a[fallback], area_b[fallback]
            inter = inter.clone()
            inter[fallback] = iou * (aa + ab) / (1 + iou)
    return inter, area_a.contiguous(), area_b.contiguous()


def _azimuths_overlap(ca: Tensor, cb: Tensor, origin: Tensor) -> Tensor:
    """Bool (...): whether the azimuth ranges of two boxes' corners (..., 4, 3) around ``origin`` meet."""

    def interval(c: Tensor) -> tuple[Tensor, Tensor]:
        d = c[..., :2] - origin[:2]
        mid = d[..., 0, :] + d[..., 1, :]
        phi_mid = torch.atan2(mid[..., 1], mid[..., 0])
        phi = torch.atan2(d[..., 1], d[..., 0])
        off = torch.remainder(phi - phi_mid[..., None] + math.pi, 2 * math.pi) - math.pi
        return phi_mid, off.abs().amax(-1)

    pa, ha = interval(ca)
    pb, hb = interval(cb)
    gap = (torch.remainder(pa - pb + math.pi, 2 * math.pi) - math.pi).abs()
    return gap <= ha + hb + 1e-6


def box_iou_cells(camera: UnifiedCamera, box_a: Tensor, box_b: Tensor, cells: int = 48) -> Tensor:
    """IoU ``(...)`` of projected regions by patch sampling: a slower, first-order estimate.

    Each rectangle is cut into ``cells × cells`` patches whose pixel areas come from their
    projected corners (:func:`box_area`); the intersection adds the areas of the patches
    of one box whose centre ray meets the other box, averaged over both directions. It
    needs no common plane, so :func:`box_iou` uses it for pairs it cannot map; it also
    counts only what falls inside the image. Error about 1/cells.
    """
    check_boxes(box_a, "box_a")
    check_boxes(box_b, "box_b")
    box_a, box_b = torch.broadcast_tensors(box_a, box_b)
    origin = camera.center.to(box_a.dtype)
    centres_a, area_a = _surface_cells(camera, box_a, cells)
    centres_b, area_b = _surface_cells(camera, box_b, cells)
    a_in_b = ray_hits_box(origin, centres_a - origin, box_b[..., None, :])
    b_in_a = ray_hits_box(origin, centres_b - origin, box_a[..., None, :])
    inter = 0.5 * ((area_a * a_in_b).sum(-1) + (area_b * b_in_a).sum(-1))
    total_a, total_b = area_a.sum(-1), area_b.sum(-1)
    union = total_a + total_b - inter
    return torch.where(union > 0, inter / union.clamp_min(1e-12), torch.zeros_like(union))
