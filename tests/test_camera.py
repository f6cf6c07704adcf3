"""Tests of omnidrl.camera against hand-derived values and OpenCV's omnidir module."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest
import torch

from omnidrl.camera import CalibrationError, UnifiedCamera, load_calibration, look_down_pose, save_calibration

# A calibration with skew and all four distortion coefficients non-zero.
K_REF = np.array([[310.0, 2.5, 322.0], [0.0, 305.0, 318.0], [0.0, 0.0, 1.0]])
D_REF = np.array([-0.12, 0.03, 0.002, -0.0015])
XI_REF = 0.9
REQUIRED_FIELDS = ("camera_matrix", "distortion_coefficients", "xi", "image_width", "image_height")

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.fixture(scope="module")
def cam() -> UnifiedCamera:
    """The reference calibration with the identity pose (world frame = camera frame)."""
    return UnifiedCamera.from_opencv(K_REF, D_REF, XI_REF, (640, 640), np.eye(4))


def simple_camera(xi: float, K=((300.0, 0.0, 320.0), (0.0, 300.0, 240.0), (0.0, 0.0, 1.0)), D=(0, 0, 0, 0), size=(640, 480)):
    return UnifiedCamera.from_opencv(np.array(K), np.array(D, dtype=float), xi, size, np.eye(4))


def random_points(n: int, seed: int, min_cos: float = 0.2) -> np.ndarray:
    """(n, 3) points at random distances whose direction has z / |x| >= min_cos."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(max(4 * n, 64), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] >= min_cos][:n]
    assert len(d) == n
    return d * rng.uniform(0.5, 20.0, size=(n, 1))


def cv2_project(points: np.ndarray, K=K_REF, D=D_REF, xi=XI_REF, rvec=np.zeros(3), tvec=np.zeros(3)) -> np.ndarray:
    flat = np.ascontiguousarray(points.reshape(1, -1, 3), dtype=np.float64)
    pix, _ = cv2.omnidir.projectPoints(flat, np.asarray(rvec, float), np.asarray(tvec, float), K, xi, D)
    return pix.reshape(*points.shape[:-1], 2)


# ---------------------------------------------------------------------- hand-derived values
def test_optical_axis_images_at_principal_point(cam):
    # m = 0 on the axis, so neither distortion nor skew moves it: (u, v) = (cx, cy).
    px = cam.project(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 7.5]], dtype=torch.float64))
    expected = torch.tensor([[322.0, 318.0]] * 2, dtype=torch.float64)
    torch.testing.assert_close(px, expected, rtol=0, atol=1e-12)


def test_horizon_with_parabolic_mirror_by_hand():
    # xi = 1, a horizontal point (X, 0, 0): x_s = (1, 0, 0), m = (1 / (0 + 1), 0) = (1, 0), r^2 = 1:
    #   x_d = 1 (1 + k1 + k2) + 2 p1 * 0 + p2 (1 + 2) = 1 + k1 + k2 + 3 p2,   y_d = p1 (1 + 0) = p1.
    # A point (0, Y, 0): m = (0, 1):  x_d = p2,   y_d = 1 + k1 + k2 + 3 p1.
    # Pixels: u = cx + fx x_d + s y_d, v = cy + fy y_d.
    k1, k2, p1, p2 = D_REF
    (fx, s, cx), (_, fy, cy) = K_REF[0], K_REF[1]
    cam = UnifiedCamera.from_opencv(K_REF, D_REF, 1.0, (640, 640), np.eye(4))
    px = cam.project(torch.tensor([[3.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64))
    xd, yd = 1 + k1 + k2 + 3 * p2, p1
    xd2, yd2 = p2, 1 + k1 + k2 + 3 * p1
    expected = torch.tensor([[cx + fx * xd + s * yd, cy + fy * yd], [cx + fx * xd2 + s * yd2, cy + fy * yd2]], dtype=torch.float64)
    torch.testing.assert_close(px, expected, rtol=0, atol=1e-12)


def test_worked_example_by_hand():
    # xi = 0.8, x = (1, 2, 2): |x| = 3, x_s = (1/3, 2/3, 2/3), x_s3 + xi = 2/3 + 4/5 = 22/15,
    # m = (1/3, 2/3) * 15/22 = (5/22, 10/22).  K = [[300, 4, 320], [0, 308, 240]], no distortion:
    # u = 320 + 300 * 5/22 + 4 * 10/22 = 320 + 1540/22 = 390,   v = 240 + 308 * 10/22 = 240 + 140 = 380.
    cam = simple_camera(0.8, K=((300.0, 4.0, 320.0), (0.0, 308.0, 240.0), (0.0, 0.0, 1.0)))
    x = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64)
    torch.testing.assert_close(cam.normalized(x), torch.tensor([5 / 22, 10 / 22], dtype=torch.float64), rtol=0, atol=1e-15)
    torch.testing.assert_close(cam.project(x), torch.tensor([390.0, 380.0], dtype=torch.float64), rtol=0, atol=1e-12)
    # the same point through a pinhole (xi = 0): m = (x/z, y/z) = (0.5, 1)
    torch.testing.assert_close(simple_camera(0.0).normalized(x), torch.tensor([0.5, 1.0], dtype=torch.float64))


def test_unproject_by_hand():
    # principal point -> optical axis; xi = 1: m = (1, 0) -> factor (1 + 1) / 2 = 1 -> (1, 0, 0), the horizon;
    # xi = 0 (pinhole): m = (1, 1) -> (1, 1, 1) / sqrt(3).
    para, pin = simple_camera(1.0), simple_camera(0.0)
    px = torch.tensor([[320.0, 240.0], [620.0, 240.0], [620.0, 540.0]], dtype=torch.float64)
    r3 = 1 / math.sqrt(3)
    torch.testing.assert_close(para.unproject(px[:2]), torch.tensor([[0.0, 0, 1], [1, 0, 0]], dtype=torch.float64), rtol=0, atol=1e-15)
    torch.testing.assert_close(pin.unproject(px[2]), torch.tensor([r3, r3, r3], dtype=torch.float64), rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "xi, z_visible, z_hidden",
    [(0.0, 0.01, 0.0), (0.5, -0.49, -0.51), (1.0, -0.99, -1.0), (2.0, -0.49, -0.51)],
)
def test_visible_limit(xi, z_visible, z_hidden):
    # imaged iff z/|x| > -min(xi, 1/xi): for xi = 2 the projection centre (0, 0, -2) sees the sphere down to z = -1/2
    cam = simple_camera(xi)
    pts = []
    for z in (z_visible, z_hidden):
        pts.append([math.sqrt(1 - z * z), 0.0, z])
    pts = torch.tensor(pts, dtype=torch.float64) * 3.0
    vis = cam.visible(torch.cat((pts, torch.tensor([[0.0, 0, 0], [math.nan, 0, 1]], dtype=torch.float64))))
    assert vis.tolist() == [True, False, False, False]


def test_hyperbolic_mirror_image_disc_and_root():
    # xi = 2: the image is the disc |m| <= 1/sqrt(xi^2 - 1) = 0.577; beyond it there is no ray.
    cam = simple_camera(2.0)
    rays = cam.unproject(torch.tensor([[320.0 + 300 * 0.6, 240.0], [320.0 + 300 * 0.5, 240.0]], dtype=torch.float64))
    assert torch.isnan(rays[0]).all() and torch.isfinite(rays[1]).all()
    # both sphere points of a line through (0, 0, -2) share a pixel: unproject must return the visible one
    z = -0.3
    x = torch.tensor([math.sqrt(1 - z * z), 0.0, z], dtype=torch.float64)
    torch.testing.assert_close(cam.unproject(cam.project(x)), x, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- OpenCV reference
@pytest.mark.omnidir
def test_project_matches_opencv(cam):
    pts = random_points(300, seed=0, min_cos=-0.3)
    ours = cam.project(torch.from_numpy(pts)).numpy()
    np.testing.assert_allclose(ours, cv2_project(pts), rtol=0, atol=1e-9)


@pytest.mark.omnidir
def test_project_world_matches_opencv_with_pose():
    rvec = np.array([0.3, -0.2, 0.9])
    tvec = np.array([0.1, -0.4, 1.5])
    R, _ = cv2.Rodrigues(rvec)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, tvec
    cam = UnifiedCamera.from_opencv(K_REF, D_REF, XI_REF, (640, 640), pose)
    world = np.random.default_rng(1).uniform(-3, 3, size=(200, 3))
    world = world[cam.visible_world(torch.from_numpy(world)).numpy()]
    ours = cam.project_world(torch.from_numpy(world)).numpy()
    np.testing.assert_allclose(ours, cv2_project(world, rvec=rvec, tvec=tvec), rtol=1e-12, atol=1e-9)


@pytest.mark.omnidir
def test_unproject_matches_opencv_undistort(cam):
    # cv2.omnidir.undistortPoints (R = I) returns the perspective normalised point (x/z, y/z) of the ray
    pix = cv2_project(random_points(300, seed=2))
    und = cv2.omnidir.undistortPoints(pix.reshape(1, -1, 2), K_REF, D_REF, np.array(XI_REF), np.eye(3)).reshape(-1, 2)
    rays = cam.unproject(torch.from_numpy(pix)).numpy()
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rays[:, :2] / rays[:, 2:], und, rtol=0, atol=1e-9)


def test_round_trips_with_distortion(cam):
    pts = torch.from_numpy(random_points(500, seed=3, min_cos=-0.4))
    rays = cam.unproject(cam.project(pts))
    torch.testing.assert_close(rays, pts / pts.norm(dim=-1, keepdim=True), rtol=0, atol=1e-10)
    v, u = torch.meshgrid(torch.linspace(40, 600, 15, dtype=torch.float64), torch.linspace(40, 600, 15, dtype=torch.float64), indexing="ij")
    pix = torch.stack((u, v), -1)
    torch.testing.assert_close(cam.project(cam.unproject(pix)), pix, rtol=0, atol=1e-8)


# ---------------------------------------------------------------------- pose convention
def test_look_down_pose_directions():
    h = 2.5
    cam = UnifiedCamera.from_opencv(K_REF, D_REF, XI_REF, (640, 640), look_down_pose(h))
    torch.testing.assert_close(cam.center, torch.tensor([0.0, 0.0, h], dtype=torch.float64))
    origin = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(cam.world_to_camera(origin), torch.tensor([0.0, 0.0, h], dtype=torch.float64))
    # a floor point below the camera images at the principal point (distortion and skew do not move it)
    torch.testing.assert_close(cam.project_world(origin), torch.tensor([322.0, 318.0], dtype=torch.float64), rtol=0, atol=1e-12)
    # world +X images to the right of the centre, world +Y above it (smaller v)
    px, py = cam.project_world(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64))
    assert px[0] > 322.0 + 50 and abs(px[1] - 318.0) < 2.0
    assert py[1] < 318.0 - 50 and abs(py[0] - 322.0) < 2.0
    # the straight-down ray, and a round trip of the frames
    torch.testing.assert_close(cam.rays_to_world(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)), torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    world = torch.from_numpy(np.random.default_rng(4).normal(size=(20, 3)))
    torch.testing.assert_close(cam.camera_to_world(cam.world_to_camera(world)), world)


def test_beta_grows_counter_clockwise_as_displayed():
    # fx = fy, no skew or distortion: the displayed angle atan2(cy - v, u - cx) of a floor point is exactly beta
    cam = UnifiedCamera.from_opencv([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]], [0, 0, 0, 0], 0.9, (640, 480), look_down_pose(2.0))
    beta = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64)
    floor = torch.stack((1.5 * torch.cos(beta), 1.5 * torch.sin(beta), torch.zeros_like(beta)), -1)
    pix = cam.project_world(floor)
    shown = torch.atan2(240.0 - pix[:, 1], pix[:, 0] - 320.0)
    torch.testing.assert_close(shown, beta, rtol=0, atol=1e-12)


def test_pixel_rays():
    # integer principal point, so pixel (row 24, column 32) is the optical axis; xi = 1, no distortion:
    # pixel (row 24, column 32 + fx) is the horizon along world +X
    cam = UnifiedCamera.from_opencv([[20.0, 0, 32], [0, 20.0, 24], [0, 0, 1]], [0, 0, 0, 0], 1.0, (64, 48), look_down_pose(2.0))
    rays, valid = cam.pixel_rays()
    assert rays.shape == (48, 64, 3) and valid.shape == (48, 64) and valid.all()
    torch.testing.assert_close(rays[24, 32], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(rays[24, 52], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(rays.norm(dim=-1), torch.ones(48, 64, dtype=torch.float64))
    assert cam.pixel_rays()[0] is rays  # cached
    # re-imaging each ray from the viewpoint gives back its pixel centre (u, v) = (column, row)
    v, u = torch.meshgrid(torch.arange(48, dtype=torch.float64), torch.arange(64, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(cam.project_world(cam.center + rays), torch.stack((u, v), -1), rtol=0, atol=1e-9)
    # xi = 2: pixels outside the image disc have no ray
    hyper = UnifiedCamera.from_opencv([[20.0, 0, 32], [0, 20.0, 24], [0, 0, 1]], [0, 0, 0, 0], 2.0, (64, 48))
    _, valid = hyper.pixel_rays()
    assert valid[24, 32] and not valid[0, 0] and 0 < valid.sum() < 48 * 64


# ---------------------------------------------------------------------- gradients, batches, dtypes, devices
def test_gradcheck_project_and_unproject(cam):
    x = torch.tensor([[0.3, -0.2, 1.0], [1.0, 0.5, 0.2], [-0.4, 0.8, -0.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cam.project, (x,))
    px = cam.project(x).detach().requires_grad_()
    assert torch.autograd.gradcheck(cam.unproject, (px,))


@pytest.mark.omnidir
@pytest.mark.parametrize("shape", [(), (1,), (2,), (2, 3)])
def test_batch_shapes(cam, shape):
    n = math.prod(shape)
    pts = random_points(n, seed=5).reshape(*shape, 3)
    px = cam.project(torch.from_numpy(pts))
    assert px.shape == (*shape, 2)
    np.testing.assert_allclose(px.numpy(), cv2_project(pts), rtol=0, atol=1e-9)
    rays = cam.unproject(px)
    assert rays.shape == (*shape, 3)
    assert cam.visible(torch.from_numpy(pts)).shape == shape
    assert cam.world_to_camera(torch.from_numpy(pts)).shape == (*shape, 3)


@pytest.mark.parametrize("device", DEVICES)
def test_dtype_and_device_follow_input(cam, device):
    pts64 = torch.from_numpy(random_points(50, seed=6))
    ref = cam.project(pts64)
    for camera in (cam.to(device), cam.to(device, torch.float32)):
        pts = pts64.to(device=device, dtype=torch.float32)
        px = camera.project(pts)
        assert px.dtype == torch.float32 and px.device == pts.device
        torch.testing.assert_close(px.cpu().double(), ref, rtol=0, atol=1e-3)
        rays = camera.unproject(px)
        assert rays.dtype == torch.float32 and rays.device == pts.device
        world = camera.project_world(pts)
        assert world.dtype == torch.float32 and world.device == pts.device
    cam32 = cam.to(dtype=torch.float32)
    assert cam32.dtype == torch.float32 and cam32.xi.dtype == torch.float32 and cam32.camera_from_world.dtype == torch.float32


# ---------------------------------------------------------------------- bad input
def test_bad_points_raise(cam):
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\)"):
        cam.project(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(TypeError, match="points must be a torch.Tensor"):
        cam.project(np.zeros(3))
    with pytest.raises(TypeError, match="points must be a floating point tensor"):
        cam.project(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"pixels must have shape \(\.\.\., 2\)"):
        cam.unproject(torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="rays"):
        cam.rays_to_world(torch.zeros(2, dtype=torch.float64))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"xi": -0.1}, "xi must be >= 0"),
        ({"xi": math.nan}, "xi must be finite"),
        ({"K": [[300.0, 0, math.inf], [0, 300, 240], [0, 0, 1]]}, "K must be finite"),
        ({"K": [[300.0, 0, 320], [0, 300, 240]]}, r"K must have shape \(3, 3\)"),
        ({"K": [[300.0, 0, 320], [0, 300, 240], [0, 0, 2]]}, "K must be upper triangular"),
        ({"K": [[-300.0, 0, 320], [0, 300, 240], [0, 0, 1]]}, "focal lengths must be positive"),
        ({"D": [0.0, 0.0, 0.0]}, r"D must have shape \(4,\)"),
        ({"D": [0.0, math.nan, 0.0, 0.0]}, "D must be finite"),
        ({"image_size": (640,)}, "image_size"),
        ({"image_size": (0, 480)}, "image_size"),
        ({"image_size": (640.5, 480)}, "image_size"),
        ({"camera_from_world": np.diag([2.0, 2.0, 2.0, 1.0])}, "camera_from_world must be a rigid transform"),
        ({"camera_from_world": np.diag([1.0, 1.0, -1.0, 1.0])}, "camera_from_world must be a rigid transform"),
        ({"camera_from_world": np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]])}, "camera_from_world must be a rigid"),
        ({"camera_from_world": np.eye(4)[:3]}, r"camera_from_world must have shape \(4, 4\)"),
        ({"camera_from_world": np.full((4, 4), math.nan)}, "camera_from_world must be finite"),
    ],
)
def test_bad_parameters_raise(kwargs, match):
    args = {"K": K_REF, "D": D_REF, "xi": XI_REF, "image_size": (640, 640), "camera_from_world": None} | kwargs
    with pytest.raises(CalibrationError, match=match):
        UnifiedCamera.from_opencv(**args)
    assert issubclass(CalibrationError, ValueError)


@pytest.mark.parametrize("height", [0.0, -1.0, math.nan, math.inf])
def test_look_down_pose_rejects_bad_height(height):
    with pytest.raises(ValueError, match="height"):
        look_down_pose(height)


# ---------------------------------------------------------------------- calibration files
def write_storage(path, fields: dict) -> None:
    """Write a FileStorage YAML by hand, as an omnidir user would."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, value in fields.items():
        fs.write(name, value)
    fs.release()


def omnidir_fields() -> dict:
    return {
        "image_width": 640,
        "image_height": 480,
        "camera_matrix": K_REF,
        "distortion_coefficients": D_REF.reshape(1, 4),
        "xi": XI_REF,  # a plain real, as many omnidir calibration files store it
    }


def test_calibration_round_trip(tmp_path):
    rvec, tvec = np.array([0.1, 0.2, -0.3]), np.array([0.5, -1.0, 2.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = cv2.Rodrigues(rvec)[0], tvec
    cam = UnifiedCamera.from_opencv(K_REF, D_REF, XI_REF, (640, 480), pose)
    path = tmp_path / "sub" / "calib.yaml"
    save_calibration(path, cam)
    save_calibration(path, cam)  # overwriting works too
    assert os.listdir(path.parent) == ["calib.yaml"]  # no temporary file left behind
    loaded = load_calibration(path)
    assert loaded.image_size == (640, 480) and loaded.dtype == torch.float64
    for a, b in ((loaded.K, K_REF), (loaded.D, D_REF), (loaded.camera_from_world, pose)):
        np.testing.assert_allclose(a.numpy(), b, rtol=1e-15, atol=0)
    assert float(loaded.xi) == XI_REF
    # the file holds what an OpenCV reader expects under the omnidir names
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), K_REF)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(), D_REF)
    fs.release()
    assert load_calibration(path, dtype=torch.float32).dtype == torch.float32


def test_load_hand_written_omnidir_file(tmp_path):
    path = tmp_path / "omni.yml"
    write_storage(path, {"calibration_time": "today", "nFrames": 12, **omnidir_fields()})
    cam = load_calibration(path)
    np.testing.assert_array_equal(cam.K.numpy(), K_REF)
    np.testing.assert_array_equal(cam.D.numpy(), D_REF)
    assert float(cam.xi) == XI_REF and cam.image_size == (640, 480)
    # no pose in the file: the default look-down pose at 1 m
    np.testing.assert_array_equal(cam.camera_from_world.numpy(), look_down_pose(1.0).numpy())
    # xi as a 1x1 matrix loads the same
    write_storage(path, omnidir_fields() | {"xi": np.array([[XI_REF]])})
    assert float(load_calibration(path).xi) == XI_REF


@pytest.mark.parametrize("missing", REQUIRED_FIELDS)
def test_load_names_missing_field(tmp_path, missing):
    path = tmp_path / "calib.yaml"
    fields = omnidir_fields()
    del fields[missing]
    write_storage(path, fields)
    with pytest.raises(CalibrationError, match=f"calib.yaml: missing field '{missing}'"):
        load_calibration(path)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"xi": "abc"}, "field 'xi' is not a number or matrix"),
        ({"image_width": "wide"}, "field 'image_width' is not a number or matrix"),
        ({"xi": -0.5}, "xi must be >= 0"),
        ({"xi": np.array([[0.9, 1.0]])}, "field 'xi' must hold one number"),
        ({"distortion_coefficients": np.zeros((1, 5))}, "field 'distortion_coefficients' must hold 4 numbers"),
        ({"image_height": 480.5}, "image_size"),
        ({"camera_from_world": np.diag([1.0, 2.0, 1.0, 1.0])}, "camera_from_world must be a rigid transform"),
    ],
)
def test_load_rejects_bad_fields(tmp_path, change, match):
    path = tmp_path / "calib.yaml"
    write_storage(path, omnidir_fields() | change)
    with pytest.raises(CalibrationError, match=match) as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_load_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.yaml"):
        load_calibration(tmp_path / "nothere.yaml")
    junk = tmp_path / "junk.yaml"
    junk.write_text("this is: [not, { valid\n")
    with pytest.raises(CalibrationError, match="junk.yaml"):
        load_calibration(junk)
