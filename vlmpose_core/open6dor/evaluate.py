"""Score Open6DOR V2 task folders: ``task_config_new5.json`` + ``output/result.json``.

Inputs (the public Open6DOR V2 release used by SoFar)::

    <task>/task_config_new5.json
        init_obj_pos         [[x, y, z, qx, qy, qz, qw, ...], ...] per object, world z-up
                             (+x front, +y right), reference object(s) first, target last
        position_tag         left | right | front | behind | top | between | center
        rotation_instruction text naming the rotation goal
        rot_tag_level        0 | 1 | 2
        anno_target.annotation.<phrase> = {"quat": [[qx,qy,qz,qw], ...] | [qx,qy,qz,qw],
                                           "axis": "x"|"y"|"z"|"n", "stage": int}
    <task>/output/result.json
        target_position      [x, y, z]  the target's final centre, world metres
        transform_matrix     3x3 delta rotation: final = transform_matrix @ initial

Criteria are those of :mod:`vlmpose_core.open6dor.criteria` (z-up frame), with the reference
evaluator's data conventions. Where the reference code (SoFar ``open6dor/eval_open6dor.py``
and Open6DOR's ``evaluator.py``) is ambiguous or self-contradictory, we chose:

1. ``between``: the reference tests ``min_x < t_x < max_x or min_y < t_x < max_y`` -- the
   second half compares the target's *x* with the references' *y* range (a typo). We use
   the target's y there.
2. Rotation threshold: the reference passes when ``int(deviation) <= 45``; truncation lets
   45 < d < 46 pass. We pass when ``deviation <= 45.0`` exactly.
3. Axis ``"n"`` (full orientation): the reference compares the annotated quaternion with
   the *delta* quaternion, not the final orientation; we compare with the final one
   (``transform_matrix @ initial``), as the ``x|y|z`` branch does.
4. Annotation choice: the first annotation phrase (in file order) contained in
   ``rotation_instruction``, as the reference does. No match, ``stage == 2``, or an axis
   other than x/y/z/n: the reference skips the task (or crashes on the last); we report
   ``rotation_success: null`` and ``success: null`` with a ``note``, and the task is left
   out of rates exactly as the reference leaves it out.
5. A missing ``output/result.json``: the reference scores ``[0, 0, 0]`` and identity; we
   score the task as failed with ``error`` set. A ``transform_matrix`` that is not a
   rotation: the reference falls back to scipy quaternion ``[1, 0, 0, 0]`` (which in
   scipy's x, y, z, w order is a 180 degree turn about x, not the identity) wherever scipy's
   ``from_matrix`` refuses it (scipy 1.17: not 3x3, not finite, determinant <= 0); we score the
   task as failed with ``error`` set. Nearly-orthonormal matrices are projected onto the
   closest rotation (SVD), as scipy's ``from_matrix`` does.
6. 6-DoF position counts: the reference appends each position outcome twice; we count it
   once. An unknown ``position_tag`` is an error here (the reference silently fails it). We
   read tags in any case and ``back`` as ``behind`` on every track; the reference matches tags
   as written (``Left`` fails) and its position track fails ``back`` (its 6-DoF track takes it).
7. Positions: ``init_obj_pos`` holds each object's simulator root position, which the
   reference treats as its centre; we do the same and compare it with ``target_position``
   as given (the RGB-D pipeline writes the centre of the target's points there).
8. Track: from the folder path (``task_refine_pos|rot|6dof``), else from the fields (a
   position tag and a matching rotation annotation: 6-DoF); ``track=`` overrides both.
9. Kept as the reference does, though one might expect otherwise: ``top`` only asks that
   the target is not below the reference (z only; nothing about being over it in x/y);
   references are compared at their *initial* positions; ``center`` uses every row but
   the last (distractors included); ``between`` uses rows 0 and 1. The reference calls
   the position levels 1 and 2 and the rotation levels 1, 2, 3; we call them 0/1 and
   0/1/2 (``rot_tag_level`` as stored).

Rules (``rules=``, ``vlmpose evaluate --rules``): ``corrected`` (the default) is the above.
``reference`` reproduces the reference code where the points above depart from it, so scores
compare with published tables: 1. ``between`` tests the target's x against the references' y
range; 2. ``int(deviation) <= 45``; 3. axis ``"n"`` compares the annotation with the delta
rotation; 5. a missing ``output/result.json`` is scored as ``[0, 0, 0]`` and the identity (with a
``note``), and a ``transform_matrix`` that is no rotation as scipy reads it (projected onto the closest
rotation, or ``[1, 0, 0, 0]``, 180 degrees about x, where scipy refuses it); 6. an unknown ``position_tag`` (and one not in lower case, and ``back`` on the position track) fails
silently, and the rates are counted as the
reference counts them (:func:`reference_rates`: ``sum / (len + 1e-5)``, the 6-DoF position list
gets every task twice, rotation-skipped tasks included). Every line names the rules it used.
``benchmarks/reference_side_by_side.py`` runs the reference code itself beside this module.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.frame import WorldFrame
from vlmpose_core.open6dor.criteria import (
    RELATIONS,
    SIDE_RELATIONS,
    angle_between_deg,
    position_success,
    rotation_success,
)

RULES = ("corrected", "reference")
"""``corrected``: the choices of the module docstring; ``reference``: the reference code's behaviour."""
CONFIG_NAME = "task_config_new5.json"
RESULT_PATH = ("output", "result.json")
_AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}


def quat_to_matrix(q) -> np.ndarray:
    """(4,) quaternion in x, y, z, w order (scipy / Isaac Gym) -> (3, 3) rotation."""
    x, y, z, w = np.asarray(q, dtype=float).reshape(4) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def nearest_rotation(m) -> np.ndarray:
    """(3, 3) closest proper rotation to ``m`` (SVD); raises when ``m`` is far from one."""
    m = np.asarray(m, dtype=float)
    if m.shape != (3, 3) or not np.isfinite(m).all():
        raise VlmposeError(f"transform_matrix must be a 3x3 matrix of numbers, got shape {m.shape}")
    u, s, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0 or np.abs(s - 1).max() > 0.05:
        raise VlmposeError(
            "transform_matrix is not a rotation (its singular values are "
            f"{np.round(s, 3).tolist()}, det {np.linalg.det(m):.3f})"
        )
    return r


def projection_deviation_deg(r_goal: np.ndarray, r_final: np.ndarray, axis: np.ndarray) -> float:
    """Open6DOR's ``projection``: the object axis the goal rotation carries onto world ``axis``,
    carried instead by the final rotation, and its angle to ``axis`` (degrees)."""
    v = np.linalg.inv(r_goal) @ axis
    return angle_between_deg(r_final @ v, axis)


def full_deviation_deg(r_goal: np.ndarray, r_final: np.ndarray) -> float:
    """Geodesic angle (degrees) between two (3, 3) rotations."""
    c = (np.trace(r_goal.T @ r_final) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in ``path``; a missing file (``what`` says what it should hold), bad JSON or any
    other value is one clear VlmposeError."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise VlmposeError(f"{path} does not exist; {what}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise VlmposeError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise VlmposeError(f"{path} must hold a JSON object")
    return data


def detect_track(task_dir: Path, config: dict) -> str:
    """``position``, ``rotation`` or ``6dof`` for a task folder (see the module docstring, 8)."""
    parts = [p.lower() for p in task_dir.resolve().parts]
    for key, track in (("task_refine_pos", "position"), ("task_refine_rot", "rotation"), ("task_refine_6dof", "6dof")):
        if key in parts:
            return track
    has_pos = str(config.get("position_tag", "")).lower() in RELATIONS + ("back",)
    has_rot = _annotation(config)[0] is not None
    if has_pos and has_rot:
        return "6dof"
    return "rotation" if has_rot else "position"


def _annotation(config: dict) -> tuple[str | None, dict | None]:
    instruction = str(config.get("rotation_instruction") or "")
    annotations = (config.get("anno_target") or {}).get("annotation") or {}
    if not instruction or not isinstance(annotations, dict):
        return None, None
    for phrase, annot in annotations.items():
        if phrase and phrase in instruction:
            return phrase, annot
    return None, None


def _init_objects(config: dict) -> np.ndarray:
    rows = config.get("init_obj_pos")
    try:
        if not isinstance(rows, list):
            raise TypeError("not a list")
        arr = [np.asarray(r[:7], dtype=float) for r in rows]
    except (TypeError, ValueError):
        raise VlmposeError("init_obj_pos must be a list of [x, y, z, qx, qy, qz, qw, ...] rows") from None
    if not arr or any(a.shape != (7,) for a in arr):
        raise VlmposeError("init_obj_pos needs one row of [x, y, z, qx, qy, qz, qw, ...] per object")
    return np.stack(arr)


def _check_rules(rules: str) -> None:
    if rules not in RULES:
        raise VlmposeError(f"rules must be one of {', '.join(RULES)}, got {rules!r}")


def score_position(
    config: dict, target_position, rules: str = "corrected", track: str = "6dof"
) -> tuple[bool, int | None]:
    """(success, level) of the position goal: level 0 for side relations, 1 for between/center.

    rules : ``reference`` keeps the reference's ``between`` typo and fails an unknown tag (level
        None): tags are matched as written (``Left`` is unknown), and ``back`` is known to the 6-DoF
        track only (the reference's position track lists ``behind`` alone).
    """
    raw = str(config.get("position_tag", ""))
    if rules == "reference" and (raw != raw.lower() or (raw == "back" and track == "position")):
        return False, None
    tag = raw.lower()
    tag = "behind" if tag == "back" else tag
    objs = _init_objects(config)
    if len(objs) < 2:
        raise VlmposeError("init_obj_pos has one row, but a position goal needs the reference object(s) and the target")
    frame = WorldFrame.z_up()
    if tag in SIDE_RELATIONS:
        return position_success(tag, target_position, [objs[0, :3]], frame), 0
    if tag == "between" and rules == "reference":  # the target's x against the y range too (point 1)
        t = np.asarray(target_position, dtype=float).reshape(3)
        xs, ys = objs[:2, 0], objs[:2, 1]
        return bool(xs.min() < t[0] < xs.max() or ys.min() < t[0] < ys.max()), 1
    if tag == "between":
        return position_success(tag, target_position, [objs[0, :3], objs[1, :3]], frame), 1
    if tag == "center":
        return position_success(tag, target_position, list(objs[:-1, :3]), frame), 1
    if rules == "reference":
        return False, None
    raise VlmposeError(f"position_tag '{config.get('position_tag')}' is not one of {', '.join(RELATIONS)}")


def rotation_passes(deviation_deg: float, rules: str = "corrected") -> bool:
    """The rotation criterion: ``deviation <= 45`` (corrected) or ``int(deviation) <= 45`` (reference)."""
    return int(deviation_deg) <= 45 if rules == "reference" else rotation_success(deviation_deg)


def _reference_delta(transform_matrix) -> np.ndarray:
    """The delta rotation as the reference reads it (scipy's ``from_matrix``): projected onto the closest
    rotation, or 180 degrees about x where scipy refuses it (not 3x3, not finite, determinant <= 0)."""
    try:
        m = np.asarray(transform_matrix, dtype=float)
        if m.shape != (3, 3) or not np.isfinite(m).all() or np.linalg.det(m) <= 0:
            raise ValueError
        u, _s, vt = np.linalg.svd(m)
        return u @ vt
    except (ValueError, TypeError, np.linalg.LinAlgError):
        return quat_to_matrix([1.0, 0.0, 0.0, 0.0])


def score_rotation(config: dict, transform_matrix, rules: str = "corrected") -> tuple[float | None, str | None]:
    """(deviation in degrees, note); deviation None when the reference skips the task.

    rules : ``reference`` reads a bad matrix as the reference does and compares axis ``n`` with the delta.
    """
    phrase, annot = _annotation(config)
    if annot is None:
        return None, "no annotation phrase occurs in rotation_instruction (the reference skips this task)"
    if int(annot.get("stage", 1) or 1) == 2:
        return None, f"annotation '{phrase}' is stage 2 (the reference skips this task)"
    axis_name = str(annot.get("axis", "")).lower()
    if axis_name not in ("x", "y", "z", "n"):
        return None, f"annotation '{phrase}' has no usable axis ({annot.get('axis')!r})"
    quats = annot.get("quat")
    if not quats:
        return None, f"annotation '{phrase}' has no quat"
    if not isinstance(quats[0], (list, tuple)):
        quats = [quats]
    r_init = quat_to_matrix(_init_objects(config)[-1, 3:7])
    r_delta = _reference_delta(transform_matrix) if rules == "reference" else nearest_rotation(transform_matrix)
    r_final = r_delta @ r_init
    devs = []
    for q in quats:
        r_goal = quat_to_matrix(q)
        if axis_name == "n":
            devs.append(full_deviation_deg(r_goal, r_delta if rules == "reference" else r_final))
        else:
            devs.append(projection_deviation_deg(r_goal, r_final, _AXES[axis_name]))
    return float(min(devs)), None


def score_task_folder(task_dir: str | Path, *, track: str | None = None, rules: str = "corrected") -> dict:
    """One JSON-ready line for an Open6DOR V2 task folder (its ``output/result.json``).

    Keys: ``task``, ``track``, ``level``, ``position_tag``, ``position_success``,
    ``rotation_success``, ``success``, ``rotation_deviation_deg``, ``error``, ``note``.
    Prediction errors (missing or malformed ``output/result.json``) are failures with
    ``error`` set; a malformed ``task_config_new5.json`` raises :class:`VlmposeError`.
    """
    d = Path(task_dir)
    config = read_json_object(d / CONFIG_NAME, "an Open6DOR V2 task folder holds task_config_new5.json")
    try:
        result = read_json_object(d.joinpath(*RESULT_PATH), "the method writes its prediction there")
        error = None
    except VlmposeError as exc:
        result, error = None, str(exc)
    return score_prediction(
        config, result, track=track or detect_track(d, config), name=d.name, error=error, rules=rules
    )


def score_prediction(
    config: dict, result: dict | None, *, track: str, name: str = "", error: str | None = None, rules: str = "corrected"
) -> dict:
    """Score one prediction dict (``target_position``, ``transform_matrix``) against a task config.

    ``result`` None (with ``error`` saying why) scores as a failure (``reference`` rules: as the
    origin and the identity). See :func:`score_task_folder`; the line's ``rules`` names the rules.
    """
    _check_rules(rules)
    reference_note = None
    if result is None and rules == "reference":
        result = {"target_position": [0.0, 0.0, 0.0], "transform_matrix": np.eye(3).tolist()}
        reference_note = (
            f"no prediction ({error or 'none given'}): scored as [0, 0, 0] and no rotation, as the reference does"
        )
    trk = track
    if trk not in ("position", "rotation", "6dof"):
        raise VlmposeError(f"track must be position, rotation or 6dof, got {trk!r}")
    line = {
        "task": name,
        "track": trk,
        "level": None,
        "position_tag": config.get("position_tag"),
        "position_success": None,
        "rotation_success": None,
        "success": None,
        "rotation_deviation_deg": None,
        "error": None,
        "note": reference_note,
        "rules": rules,
    }
    wants_pos, wants_rot = trk in ("position", "6dof"), trk in ("rotation", "6dof")
    if wants_pos:
        line["level"] = score_position(config, [0.0, 0.0, 0.0], rules, trk)[1]  # validates the config first
    if wants_rot:
        line["level"] = config.get("rot_tag_level")
    try:
        if result is None:
            raise VlmposeError(error or "no prediction")
        pos_ok = rot_dev = None
        if wants_pos:
            if "target_position" not in result:
                raise VlmposeError("output/result.json has no target_position")
            pos_ok, _ = score_position(config, result["target_position"], rules, trk)
        if wants_rot:
            if "transform_matrix" not in result:
                raise VlmposeError("output/result.json has no transform_matrix")
            rot_dev, note = score_rotation(config, result["transform_matrix"], rules)
            line["note"] = note or line["note"]
    except VlmposeError as exc:
        line.update(
            error=str(exc),
            success=False,
            position_success=False if wants_pos else None,
            rotation_success=False if wants_rot else None,
        )
        return line
    line["position_success"] = pos_ok
    if rot_dev is not None:
        line["rotation_deviation_deg"] = round(rot_dev, 4)
        line["rotation_success"] = rotation_passes(rot_dev, rules)
    if wants_rot and rot_dev is None:
        line["success"] = None  # skipped, as the reference skips it
    else:
        line["success"] = bool(all(v for v in (pos_ok, line["rotation_success"]) if v is not None))
    return line


def find_task_folders(root: str | Path) -> list[Path]:
    """Every folder under (or equal to) ``root`` holding ``task_config_new5.json``, sorted (links not followed)."""
    return list(walk_task_folders(Path(root), (CONFIG_NAME,), follow_links=False))


class TooManyEntries(VlmposeError):
    """A folder walked for task folders lists more files and folders than the walk was allowed."""


def walk_task_folders(
    root: Path, marks: tuple[str, ...], *, follow_links: bool = True, max_entries: int | None = None
) -> Iterator[Path]:
    """Task folders under (or equal to) ``root``, those holding a file named in ``marks``, one by one in
    sorted order, found lazily.

    A depth-first walk with each folder's subfolders sorted (the order of ``sorted()`` on the
    paths); it never looks inside a task folder once it is known as one (an Open6DOR folder's
    images are never listed) and holds only the folders on the current path.
    follow_links : walk into linked folders (a suite the user gave); False for one a file names.
    max_entries : raise :class:`TooManyEntries` once the folders walked list more files and folders.
    """
    seen = 0
    for here, subdirs, files in os.walk(root, followlinks=follow_links):
        seen += len(subdirs) + len(files)
        if max_entries is not None and seen > max_entries:
            raise TooManyEntries(f"{root} holds more than {max_entries:,} files and folders")
        if any(mark in files for mark in marks):
            subdirs.clear()
            yield Path(here)
        else:
            subdirs.sort()


def reference_rates(lines: list[dict]) -> dict[str, dict[str, float]]:
    """Track -> the rates the reference prints (``sum / (len + 1e-5)``), from score lines.

    position: ``level1``, ``level2`` (levels 0 and 1; an unknown tag only in ``all``), ``all``;
    rotation: ``level1`` to ``level3`` and ``all``, skipped tasks left out; 6dof: ``pos`` (every
    task twice, skipped rotations included), ``rot`` and ``all`` (skipped tasks left out).
    """
    lists: dict[str, dict[str, list[int]]] = {}
    for line in lines:
        track = line["track"]
        mine = lists.setdefault(track, {})
        if track == "position":
            ok = int(bool(line["position_success"]))
            if line["level"] is not None:
                mine.setdefault(f"level{line['level'] + 1}", []).append(ok)
            mine.setdefault("all", []).append(ok)
        elif track == "rotation":
            if line["success"] is None:  # skipped (an error line is a failure, not a skip)
                continue
            ok = int(bool(line["rotation_success"]))
            mine.setdefault(f"level{int(line['level'] or 0) + 1}", []).append(ok)
            mine.setdefault("all", []).append(ok)
        else:
            mine.setdefault("pos", []).extend([int(bool(line["position_success"]))] * 2)
            if line["success"] is None:  # skipped (an error line is a failure, not a skip)
                continue
            mine.setdefault("rot", []).append(int(bool(line["rotation_success"])))
            mine.setdefault("all", []).append(int(bool(line["success"])))
    return {
        track: {name: sum(v) / (len(v) + 1e-5) for name, v in sorted(named.items())}
        for track, named in sorted(lists.items())
    }


def why_rules_differ(config: dict, corrected: dict, reference: dict) -> str | None:
    """Which documented departure (module docstring, points 1-6) makes the two lines' verdicts differ.

    corrected, reference : :func:`score_prediction` lines of one prediction under each rules.
    Returns None when both give the same ``success``.
    """
    if corrected["success"] == reference["success"]:
        return None
    if reference.get("note") and "as the reference does" in str(reference["note"]) and corrected.get("error"):
        return "5: no prediction; the reference scores it as [0, 0, 0] and no rotation"
    reasons = []
    if corrected["position_success"] != reference["position_success"] and not corrected.get("error"):
        tag = str(config.get("position_tag", "")).lower()
        reasons.append(
            "1: 'between' tests the target's x against the references' y range"
            if tag == "between"
            else "6: the reference fails an unknown position_tag silently (tags as written; no back on the position track)"
        )
    if corrected["rotation_success"] != reference["rotation_success"]:
        axis = str((_annotation(config)[1] or {}).get("axis", "")).lower()
        dev = reference.get("rotation_deviation_deg")
        if corrected.get("error"):
            reasons.append(
                "5: a transform_matrix that is no rotation fails here; the reference projects it onto "
                "the closest rotation, or reads it as 180 degrees about x where scipy refuses it"
            )
        elif axis == "n":
            reasons.append("3: axis 'n' compares the annotation with the delta rotation")
        elif dev is not None and 45.0 < dev < 46.0:
            reasons.append(f"2: int(deviation) <= 45 passes a deviation of {dev:.4f} degrees")
    return "; ".join(reasons) or "the reference's rules"
