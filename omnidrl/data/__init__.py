"""Data: synthetic omnidirectional scenes (and, later, datasets)."""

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
