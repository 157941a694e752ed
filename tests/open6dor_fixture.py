"""Open6DOR V2 task folders made from our scenes, for tests and benchmarks (the real dataset is not needed).

:func:`make_task_folder` renders a scene with our renderer from the fixed Open6DOR camera
(:mod:`vlmpose_core.scene.io.open6dor_task`) and writes the same layout a task folder of the
release has.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.scene.io.open6dor_task import (
    CAMERA_TARGET,
    CONFIG_NAME,
    HFOV_DEG,
    IMAGE_SIZE,
    camera_to_world,
    intrinsics,
)
from vlmpose_core.scene.model import Scene, SceneObject

TABLE_TOP_Z = 0.3
"""Height of the table top used by :func:`make_task_folder`, metres."""
POSITION_PHRASES = {
    "left": "to the left of the {ref}",
    "right": "to the right of the {ref}",
    "front": "in front of the {ref}",
    "behind": "behind the {ref}",
    "top": "on top of the {ref}",
    "between": "between the {ref} and the {ref2}",
    "center": "at the center of all the objects",
}


def render_camera(width: int = IMAGE_SIZE[0], height: int = IMAGE_SIZE[1]):
    """The fixed view as a :class:`vlmpose_core.geometry.camera.Camera`."""
    from vlmpose_core.geometry.camera import Camera

    k = intrinsics(width, height)
    return Camera(k.width, k.height, k.fx, k.fy, k.cx, k.cy, camera_to_world())


def to_benchmark_world(
    scene: Scene, *, table_top: float = TABLE_TOP_Z, center_xy: Sequence[float] = (CAMERA_TARGET[0], CAMERA_TARGET[1])
) -> Scene:
    """Copy of ``scene`` moved into the benchmark's world: its up -> +z, its front -> +x, the
    movable objects' AABB centre over ``center_xy`` and the support top (or their lowest
    point) at ``table_top``. Adds a table box when the scene has no scenery. Geometry is shared."""
    import trimesh

    z_up = WorldFrame.z_up()
    src = scene.frame
    R = np.stack([z_up.right_vec, z_up.up_vec, z_up.front_vec], axis=1) @ np.stack(
        [src.right_vec, src.up_vec, src.front_vec]
    )
    M = np.eye(4)
    M[:3, :3] = R
    movable = scene.movable_names or scene.names
    box = scene.aabb(movable)
    corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in box[:, 2]]) @ R.T
    centre = (corners.min(axis=0) + corners.max(axis=0)) / 2
    bottom = corners[:, 2].min()
    M[:3, 3] = [center_xy[0] - centre[0], center_xy[1] - centre[1], table_top - bottom]
    objects = [
        SceneObject(
            name=o.name,
            kind=o.kind,
            pose=M @ o.pose,
            mesh=o.mesh,
            points=o.points,
            point_colors=o.point_colors,
            semantic_axes=dict(o.semantic_axes),
            scenery=o.scenery,
            extras=dict(o.extras),
        )
        for o in scene.objects
    ]
    if not any(o.scenery for o in objects):
        span = corners.max(axis=0) - corners.min(axis=0)
        ext = [max(0.8, span[0] + 0.4), max(1.0, span[1] + 0.4), 0.04]
        slab = trimesh.creation.box(extents=ext)
        slab.visual = trimesh.visual.ColorVisuals(
            slab, vertex_colors=np.tile([150, 110, 70, 255], (len(slab.vertices), 1))
        )
        pose = np.eye(4)
        pose[:3, 3] = [center_xy[0], center_xy[1], table_top - ext[2] / 2]
        objects.insert(0, SceneObject(name="table", kind="mesh", pose=pose, mesh=slab, scenery=True))
    return Scene(objects=objects, frame=z_up, source=scene.source, metadata=dict(scene.metadata))


def make_task_folder(
    task_dir: str | Path,
    scene: Scene,
    *,
    target: str,
    references: Sequence[str] = (),
    position_tag: str | None,
    instruction: str | None = None,
    rotation_instruction: str = "",
    goal_quat: Sequence[float] | None = None,
    axis: str = "z",
    size: tuple[int, int] = (720, 480),
    views: Sequence[int] = (1,),
    table_top: float = TABLE_TOP_Z,
) -> Path:
    """Render ``scene`` from the fixed Open6DOR camera and write an Open6DOR V2 task folder.

    scene : any vlmpose scene (moved into the benchmark world by :func:`to_benchmark_world`).
    target, references : object names; ``init_obj_pos`` lists the references first, the other
        movable objects next and the target last (each row: AABB centre, quaternion x, y, z, w
        of the pose, six zero velocities).
    position_tag : ``left|right|front|behind|top|between|center``, or None for a rotation-only task.
    goal_quat : (4,) x, y, z, w goal orientation of the target for the rotation annotation
        (default: its current one, so the identity rotation passes); ``axis`` its
        evaluation axis (``x|y|z|n``).
    size : (width, height) of the images (the simulator uses 2160x1440; keep the 3:2 aspect).
    Returns the folder. Depth is written the Isaac Gym way (negative, -inf on no hit).
    """
    from PIL import Image

    from vlmpose_core.render.renderer import Renderer

    if position_tag is not None and position_tag not in POSITION_PHRASES:
        raise VlmposeError(f"position_tag '{position_tag}' is not one of {', '.join(POSITION_PHRASES)} (or None)")
    if position_tag is not None and not references and position_tag != "center":
        raise VlmposeError(f"position_tag '{position_tag}' needs at least one reference object")
    world = to_benchmark_world(scene, table_top=table_top)
    world.check_names([target, *references])
    d = Path(task_dir)
    d.mkdir(parents=True, exist_ok=True)
    cam = render_camera(*size)
    with Renderer(world) as renderer:
        view = renderer.render([cam], number_views=False)[0]
    for k in views:
        Image.fromarray(view.rgb).save(d / f"isaac_render-rgb-0-{k}.png")
        np.save(d / f"isaac_render-depth-0-{k}.npy", np.where(view.depth > 0, -view.depth, -np.inf).astype(np.float32))
    order = [*references, *[n for n in world.movable_names if n != target and n not in references], target]
    rows = []
    for name in order:
        obj = world[name]
        box = obj.world_aabb()
        rows.append([*((box[0] + box[1]) / 2).tolist(), *_matrix_to_quat(obj.pose[:3, :3]), *[0.0] * 6])
    ref_words = [r.replace("_", " ") for r in references] + ["", ""]
    position_instruction = (
        ""
        if position_tag is None
        else (
            f"Place the {target.replace('_', ' ')} "
            + POSITION_PHRASES[position_tag].format(ref=ref_words[0], ref2=ref_words[1])
            + " on the table. "
        )
    )
    goal = list(goal_quat) if goal_quat is not None else rows[-1][3:7]
    rot_text = rotation_instruction or ""
    config = {
        "position_tag": position_tag,
        "rotation": "None" if not rotation_instruction else rotation_instruction,
        "selected_obj_names": [n.replace("_", " ") for n in order],
        "target_obj_name": target.replace("_", " "),
        "instruction": instruction
        or (position_instruction + rot_text).strip()
        or f"Pick the {target.replace('_', ' ')}.",
        "position_instruction": position_instruction,
        "rotation_instruction": rot_text,
        "rotation_instruction_label": "custom" if rot_text else "None",
        "rot_tag_level": 0,
        "init_obj_pos": rows,
        "anno_target": {
            "category": target.replace("_", " "),
            "annotation": {rot_text: {"quat": [goal], "axis": axis, "stage": 1}},
        },
        "vlmpose_synthetic": {"camera_to_world": camera_to_world().tolist(), "size": list(size), "hfov_deg": HFOV_DEG},
    }
    (d / CONFIG_NAME).write_text(json.dumps(config, indent=2))
    return d


def _matrix_to_quat(R: np.ndarray) -> list[float]:
    """(3, 3) rotation -> [x, y, z, w] (scipy / Isaac Gym order)."""
    from scipy.spatial.transform import Rotation

    return [float(x) for x in Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()]
