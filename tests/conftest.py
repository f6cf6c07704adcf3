"""Fixtures shared by the test files."""

from pathlib import Path

import pytest
import torch


def pytest_collection_modifyitems(config, items):
    """``omnidir`` tests compare with ``cv2.omnidir``, which only OpenCV's contrib build has (the
    project depends on opencv-python-headless; CI runs them in a second environment with the contrib build)."""
    import cv2

    if hasattr(cv2, "omnidir"):
        return
    skip = pytest.mark.skip(reason="cv2.omnidir is in opencv-contrib-python-headless only (CI's second environment)")
    for item in items:
        if "omnidir" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def one_thread():
    """One intra-op thread: these batches are tiny, and on a loaded 2-core machine torch's
    extra threads only add wake-up latency (a reduction over 6 x 4 values took 10 ms with 2)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def never_trigger():
    """A policy that always moves (rho+): every run ends at the step limit without a trigger."""
    from tensordict.nn import TensorDictModuleBase

    from omnidrl.envs import NUM_ACTIONS

    class NeverTrigger(TensorDictModuleBase):
        in_keys = ["step_count"]
        out_keys = ["action", "action_value"]

        def forward(self, td):
            action = torch.nn.functional.one_hot(torch.zeros(td.shape[0], dtype=torch.long), NUM_ACTIONS)
            td.set("action", action)
            td.set("action_value", action.float())
            return td

    return NeverTrigger()


TINY_BOXES = [(2.0, 0.4, 0.0, 0.6, 1.7), (2.5, -1.2, 0.0, 0.6, 1.7), (1.8, 2.5, 0.0, 0.6, 1.7), (2.2, -0.3, 0.0, 0.6, 1.7)]


@pytest.fixture(scope="session")
def write_tiny_dataset():
    """A writer of a tiny dataset: four 96 × 96 images (camera 1.3 m up), one painted pedestrian
    each, the first ``train`` in the train split and the rest in the test split."""
    from omnidrl.camera import UnifiedCamera, look_down_pose
    from omnidrl.data.dataset import ImageRecord, PersonRecord, write_dataset
    from omnidrl.geometry import box_mask

    def write(root: Path, train: int = 3, size: int = 96) -> Path:
        f = 0.375 * size
        cam = UnifiedCamera.from_opencv([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], [0, 0, 0, 0], 0.9, (size, size), look_down_pose(1.3))
        records, images = [], []
        for i, box in enumerate(TINY_BOXES):
            img = torch.full((3, size, size), 60, dtype=torch.uint8)
            mask = box_mask(cam, torch.tensor(box, dtype=torch.float64))
            img[0][mask], img[1][mask] = 220, 40
            images.append(img)
            records.append(ImageRecord(file=f"{i:04d}.png", split="train" if i < train else "test", people=[PersonRecord(box=box)]))
        write_dataset(root, cam, records, images, progress=False, name="tiny")
        return root

    return write
