"""RGB-D input: one colour + depth frame lifted to an editable scene of point-cloud objects.

:func:`load_rgbd` reads a frame folder (:mod:`~vlmpose_core.scene.rgbd.capture`: colour,
depth, ``camera.json``, optional masks), lifts every pixel with valid depth through the
intrinsics and builds the scene (:mod:`~vlmpose_core.scene.rgbd.lift`): the support plane
(RANSAC, Open3D ``segment_plane``) becomes a scenery points object ``table``, the objects come
from the masks or, without masks, from clustering what is above the plane (DBSCAN, Open3D
``cluster_dbscan``), each without its outliers (:mod:`~vlmpose_core.scene.rgbd.segment`).

Open6DOR V2 task folders (``task_config_new5.json``) are delegated to
:func:`vlmpose_core.scene.io.open6dor_task.load_task` through the folder-kind table of
:mod:`vlmpose_core.scene.io.folder_kinds`.
"""

from __future__ import annotations

from pathlib import Path

from vlmpose_core.errors import SceneError
from vlmpose_core.scene.model import Scene
from vlmpose_core.scene.rgbd.capture import (
    Intrinsics,
    RGBDFrame,
    read_camera,
    read_color,
    read_depth,
    read_frame,
    read_masks,
    write_frame,
)
from vlmpose_core.scene.rgbd.lift import (
    PLAUSIBLE_DEPTH_M,
    SUPPORT_NAME,
    camera_of,
    lift_depth,
    scene_from_frame,
    table_frame_transform,
)
from vlmpose_core.scene.rgbd.segment import (
    SegmentOptions,
    cluster_points,
    fit_plane,
    inlier_mask,
    merge_minor_clusters,
    voxel_groups,
)

__all__ = [
    "PLAUSIBLE_DEPTH_M",
    "SUPPORT_NAME",
    "Intrinsics",
    "RGBDFrame",
    "SegmentOptions",
    "camera_of",
    "cluster_points",
    "fit_plane",
    "inlier_mask",
    "lift_depth",
    "load_rgbd",
    "merge_minor_clusters",
    "read_camera",
    "read_color",
    "read_depth",
    "read_frame",
    "read_masks",
    "scene_from_frame",
    "table_frame_transform",
    "voxel_groups",
    "write_frame",
]


def load_rgbd(
    path: str | Path, *, up: str | None = None, front: str | None = None, depth_scale: float = 1000.0, **options
) -> Scene:
    """Scene of point-cloud objects from an RGB-D frame folder (or an Open6DOR V2 task folder).

    path : folder (see :mod:`~vlmpose_core.scene.rgbd.capture` for its files).
    up, front : world axes (``"+z"`` ...); see :mod:`~vlmpose_core.scene.rgbd.lift` for the defaults.
    depth_scale : units per metre of ``depth.png`` (1000 = millimetres); unused for depth.npy.
    options : :class:`SegmentOptions` fields (``outlier="both"``, ``dbscan_eps=0.02`` ...).
    Raises :class:`SceneError` with one line naming the file and the problem.
    """
    from vlmpose_core.scene.io.folder_kinds import folder_kind_of, load_folder_kind  # its readers use this package

    folder = Path(path)
    special = folder_kind_of(folder)
    if special is not None:
        return load_folder_kind(*special, up=up, front=front, **options)
    if not folder.is_dir():
        raise SceneError(
            f"RGB-D input {folder} is not a folder; give a folder with color.png, depth.png|npy and camera.json"
        )
    opts = SegmentOptions.from_options(options)
    frame = read_frame(folder, depth_scale=depth_scale)
    return scene_from_frame(frame, up=up, front=front, options=opts)
