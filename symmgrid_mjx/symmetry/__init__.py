"""SymmGrid's symmetry engine: grid, homographies and the batched warp, and transition transforms.

Imports neither envs nor agents; it works on arrays plus a declared `TransitionLayout`.
"""

from symmgrid_mjx.symmetry.grid import (
    GridParams,
    SymmetryConfig,
    copy_translation,
    grid_offsets,
    grid_params,
    grid_translations,
    identity_copy_index,
)
from symmgrid_mjx.symmetry.homography import (
    Calibration,
    calibrate_homography,
    camera_plane_homography,
    crop_homography,
    intrinsics_from_fovy,
    inverse_shift_homographies,
    learning_homography,
    mujoco_camera_to_opencv,
    precompute_inverse_homographies,
    project,
    rescale_homography,
    shift_homography,
    translation_matrix,
    warp_images,
)
from symmgrid_mjx.symmetry.transforms import (
    TCP_POSITION,
    PositionEntry,
    TransitionLayout,
    apply_copy,
    base_to_relative,
    copy_displacements,
    draw_copies,
    homography_in_reset_frame,
    relative_to_base,
    tcp_box_xy,
    translate_state,
)

__all__ = [
    "TCP_POSITION", "Calibration", "GridParams", "PositionEntry", "SymmetryConfig", "TransitionLayout",
    "apply_copy", "base_to_relative", "calibrate_homography", "camera_plane_homography", "copy_displacements",
    "copy_translation", "crop_homography", "draw_copies", "grid_offsets", "grid_params", "grid_translations",
    "homography_in_reset_frame",
    "identity_copy_index", "intrinsics_from_fovy", "inverse_shift_homographies", "learning_homography",
    "mujoco_camera_to_opencv",
    "precompute_inverse_homographies", "project", "relative_to_base", "rescale_homography",
    "shift_homography", "tcp_box_xy", "translate_state", "translation_matrix", "warp_images",
]
