"""Data: synthetic omnidirectional scenes, the on-disk dataset format, and unwarping."""

from .render import (
    PART_KINDS,
    PATTERNS,
    POSES,
    ROOM_STYLES,
    Light,
    Material,
    Part,
    PersonSpec,
    PersonTruth,
    RenderConfig,
    RenderedScene,
    Room,
    Scene,
    SceneRenderer,
    fov_mask,
    person_box,
    person_parts,
    synthetic_camera,
)
from .dataset import (
    BUILTIN_DATASETS,
    DatasetError,
    DatasetSpec,
    ImageRecord,
    OmniDataset,
    PersonRecord,
    build_synthetic,
    get_dataset,
    load_dataset,
    write_dataset,
)
from .unwarp import Unwarper
