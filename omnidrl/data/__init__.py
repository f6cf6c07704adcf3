"""Data: synthetic omnidirectional scenes, the on-disk dataset format, and unwarping."""

from .render import (
    ALL_ROOM_STYLES,
    CARRIED,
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
    ceiling_fields,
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
    sample_fisheye_camera,
    write_dataset,
)
from .unwarp import Unwarper
