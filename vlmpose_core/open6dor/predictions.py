"""The prediction file of an Open6DOR V2 task folder: ``<task>/output/result.json``, from a vlmpose result."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.files import atomic_write_bytes


def write_prediction(task_dir: str | Path, result: Mapping) -> Path | None:
    """Write ``<task>/output/result.json`` from a vlmpose result dict (docs/contracts.md).

    target_position : (3,) world xyz of the target's final centre (its points' centroid:
        the object frame origin of a lifted object), ``final_pose`` translation.
    transform_matrix : (3, 3) delta rotation, ``delta[:3, :3]`` (final = it @ initial).
    Also ``init_position``, ``delta_position`` and a ``vlmpose`` block (status, target,
    iterations, model). Returns the path, or None when the result has no poses (an error
    before any pose existed); nothing is written then.
    """
    d = Path(task_dir)
    if result.get("final_pose") is None or result.get("initial_pose") is None:
        return None
    try:
        final = np.asarray(result["final_pose"], dtype=float).reshape(4, 4)
        initial = np.asarray(result["initial_pose"], dtype=float).reshape(4, 4)
        delta = np.asarray(
            result.get("delta") if result.get("delta") is not None else final @ np.linalg.inv(initial), dtype=float
        ).reshape(4, 4)
    except (TypeError, ValueError) as exc:
        raise VlmposeError(f"result poses must be 4x4 matrices: {exc}") from None
    u, _, vt = np.linalg.svd(delta[:3, :3])
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    init_pos, target_pos = initial[:3, 3], final[:3, 3]
    out = {
        "init_position": [round(float(x), 6) for x in init_pos],
        "target_position": [round(float(x), 6) for x in target_pos],
        "delta_position": [round(float(x), 6) for x in target_pos - init_pos],
        "transform_matrix": [[round(float(x), 9) for x in row] for row in rot],
        "vlmpose": {k: result.get(k) for k in ("status", "target", "related", "iterations", "model", "instruction")},
    }
    path = d / "output" / "result.json"
    atomic_write_bytes(path, json.dumps(out, indent=2).encode())
    return path
