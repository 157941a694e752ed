"""Open6DOR V2 task folders: made with our renderer, loaded in the benchmark frame, predicted, scored."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from vlmpose_core.scene import assets
import open6dor_fixture as fixture
from vlmpose_core.open6dor.predictions import write_prediction
from vlmpose_core.scene.io.open6dor_task import load_task
from vlmpose_core.errors import VlmposeError
from vlmpose_core.render.renderer import Renderer
from vlmpose_core.scene.rgbd import load_rgbd

SIZE = (480, 320)  # the simulator's 3:2 aspect, small


def _scene():
    return assets.tabletop_scene(
        [
            assets.Placement("mug", -0.15, 0.0, yaw_deg=30),
            assets.Placement("box", 0.1, -0.05),
            assets.Placement("ball", 0.05, 0.15),
        ]
    )


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    root = tmp_path_factory.mktemp("open6dor")
    d = root / "task_refine_6dof" / "left" / "Place_the_mug_to_the_left_of_the_box" / "20240101-000000_no_interaction"
    fixture.make_task_folder(
        d,
        _scene(),
        target="mug",
        references=["box"],
        position_tag="left",
        rotation_instruction="the mug stays upright.",
        size=SIZE,
    )
    return d


def test_folder_has_the_open6dor_layout(task):
    assert (task / "isaac_render-rgb-0-1.png").is_file()
    depth = np.load(task / "isaac_render-depth-0-1.npy")
    assert depth.shape == (SIZE[1], SIZE[0])
    hit = np.isfinite(depth)
    assert (depth[hit] < 0).all() and np.isneginf(depth[~hit]).all()  # Isaac Gym's sign and no-hit fill
    cfg = json.loads((task / "task_config_new5.json").read_text())
    assert cfg["selected_obj_names"][0] == "box" and cfg["selected_obj_names"][-1] == "mug"
    assert cfg["target_obj_name"] == "mug" and cfg["position_tag"] == "left"
    assert all(len(row) == 13 for row in cfg["init_obj_pos"])
    annot = cfg["anno_target"]["annotation"]["the mug stays upright."]
    assert annot["axis"] == "z" and annot["stage"] == 1 and len(annot["quat"][0]) == 4
    assert "to the left of the box" in cfg["instruction"]
    # every object sits on the 0.3 m table in front of the camera
    pos = np.array([r[:3] for r in cfg["init_obj_pos"]])
    assert np.all(np.abs(pos[:, 0] - 0.5) < 0.25) and np.all(pos[:, 2] > fixture.TABLE_TOP_Z)


def test_load_task_lifts_into_the_benchmark_frame(task):
    scene = load_rgbd(task)  # delegates on task_config_new5.json
    assert scene.frame.to_json() == {"up": "+z", "front": "+x"}
    assert sorted(scene.movable_names) == ["ball", "box", "mug"]
    assert scene.metadata["open6dor_task"] == str(task)
    assert scene.metadata["open6dor"]["target"] == "mug"
    assert "mug" in scene.metadata["instruction"]
    table_z = np.median(scene["table"].world_vertices()[:, 2])
    assert abs(table_z - fixture.TABLE_TOP_Z) < 0.004
    # each lifted centroid matches the visible surface of the mesh seen by the same camera
    world = fixture.to_benchmark_world(_scene())
    cam = fixture.render_camera(*SIZE)
    with Renderer(world) as r:
        view = r.render([cam], number_views=False)[0]
    for name in ("mug", "box", "ball"):
        rows, cols = np.nonzero(view.ids == world.index(name))
        z = view.depth[rows, cols].astype(float)
        pc = np.stack([(cols - cam.cx) / cam.fx * z, (rows - cam.cy) / cam.fy * z, z], axis=1)
        truth = (pc @ cam.cam_to_world[:3, :3].T + cam.cam_to_world[:3, 3]).mean(axis=0)
        assert np.linalg.norm(scene[name].pose[:3, 3] - truth) < 0.01, name
    # the mug is left of the box: -y in this frame (+y is right)
    assert scene["mug"].pose[1, 3] < scene["box"].pose[1, 3]
    generic = load_task(task, names="generic")
    assert sorted(generic.movable_names) == ["object_1", "object_2", "object_3"]


def _result(scene, dy, angle_deg=0.0):
    init = scene["mug"].pose
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    delta = np.eye(4)
    delta[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]  # about world x: tips the mug over
    delta[:3, 3] = init[:3, 3] - delta[:3, :3] @ init[:3, 3] + [0, dy, 0]
    return {
        "status": "faithful",
        "target": "mug",
        "iterations": 1,
        "initial_pose": init.tolist(),
        "final_pose": (delta @ init).tolist(),
        "delta": delta.tolist(),
    }


def test_write_prediction_is_scored_by_the_open6dor_evaluator(task):
    from vlmpose_core.open6dor.evaluate import score_task_folder

    scene = load_task(task)
    path = write_prediction(task, _result(scene, -0.2))
    out = json.loads(path.read_text())
    assert path == task / "output" / "result.json"
    assert np.allclose(out["target_position"], scene["mug"].pose[:3, 3] + [0, -0.2, 0], atol=1e-6)
    assert np.allclose(out["transform_matrix"], np.eye(3))
    line = score_task_folder(task)
    assert line["track"] == "6dof" and line["position_success"] and line["rotation_success"] and line["success"]
    write_prediction(task, _result(scene, +0.3))  # to the right: wrong side
    assert score_task_folder(task)["position_success"] is False
    write_prediction(task, _result(scene, -0.2, angle_deg=90))  # lying down: not upright
    line = score_task_folder(task)
    assert line["position_success"] and not line["rotation_success"]
    assert line["rotation_deviation_deg"] == pytest.approx(90, abs=0.5)
    assert write_prediction(task, {"status": "error", "final_pose": None, "initial_pose": None}) is None


def test_vlmpose_run_heuristic_writes_a_scored_prediction(tmp_path_factory):
    from vlmpose_core.open6dor.evaluate import score_task_folder

    root = tmp_path_factory.mktemp("o6run")
    d = root / "task_refine_pos" / "left" / "Place_the_mug_to_the_left_of_the_box" / "run"
    fixture.make_task_folder(d, _scene(), target="mug", references=["box"], position_tag="left", size=SIZE)
    instruction = json.loads((d / "task_config_new5.json").read_text())["instruction"]
    # no --instruction: a task folder carries its own
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmpose_core.cli.main",
            "run",
            "--scene",
            str(d),
            "--model",
            "heuristic",
            "--size",
            "192",
            "--views",
            "3",
            "--max-iterations",
            "3",
            "--out",
            str(root / "session"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((root / "session" / "result.json").read_text())["instruction"] == instruction
    result = json.loads((d / "output" / "result.json").read_text())
    assert len(result["target_position"]) == 3 and np.array(result["transform_matrix"]).shape == (3, 3)
    assert result["vlmpose"]["target"] == "mug"
    line = score_task_folder(d)
    assert line["error"] is None and line["position_success"], line


def test_bad_task_folders(tmp_path, task):
    with pytest.raises(VlmposeError, match="no isaac_render-rgb"):
        d = tmp_path / "empty"
        d.mkdir()
        (d / "task_config_new5.json").write_text(json.dumps({"init_obj_pos": [[0] * 7]}))
        load_rgbd(d)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "task_config_new5.json").write_text(json.dumps({"instruction": "x"}))
    with pytest.raises(VlmposeError, match="init_obj_pos must be a list"):
        load_task(tmp_path / "bad")
    d = tmp_path / "nodepth"
    d.mkdir()
    for f in ("task_config_new5.json", "isaac_render-rgb-0-1.png"):
        (d / f).write_bytes((task / f).read_bytes())
    np.save(d / "isaac_render-depth-0-1.npy", np.full((SIZE[1], SIZE[0]), -np.inf, np.float32))
    with pytest.raises(VlmposeError, match="no valid depth"):
        load_task(d)
    np.save(d / "isaac_render-depth-0-1.npy", np.full((10, 10), -1.0, np.float32))
    with pytest.raises(VlmposeError, match="same size"):
        load_task(d)
    with pytest.raises(VlmposeError, match=r"\+z up"):
        load_task(task, up="+y")


def test_a_small_table_above_a_large_floor_is_the_support(tmp_path):
    import trimesh

    from vlmpose_core.scene.model import SceneObject

    scene = assets.tabletop_scene(
        [assets.Placement("mug", -0.12, 0.0), assets.Placement("box", 0.08, -0.05)], table_size=(0.5, 0.4)
    )
    floor = trimesh.creation.box(extents=[4, 0.02, 4])
    floor.visual = trimesh.visual.ColorVisuals(floor, vertex_colors=np.tile([90, 90, 100, 255], (8, 1)))
    pose = np.eye(4)
    pose[1, 3] = -0.01
    scene.objects.append(SceneObject(name="floor", kind="mesh", pose=pose, mesh=floor, scenery=True))
    d = fixture.make_task_folder(
        tmp_path / "t", scene, target="mug", references=["box"], position_tag="left", size=SIZE
    )
    lifted = load_task(d)
    assert sorted(lifted.movable_names) == ["box", "mug"] and not lifted.warnings
    assert abs(np.median(lifted["table"].world_vertices()[:, 2]) - fixture.TABLE_TOP_Z) < 0.004


def test_rotation_task_scores_the_final_orientation_not_the_delta(tmp_path):
    from scipy.spatial.transform import Rotation

    from vlmpose_core.open6dor.evaluate import score_task_folder

    # (a second object: the evaluator in this tree wants two init_obj_pos rows; see the report)
    scene = assets.tabletop_scene([assets.Placement("box", 0.2, -0.1), assets.Placement("mug", 0.0, 0.0, rest="side")])
    d = tmp_path / "task_refine_rot" / "upright" / "mug_upright" / "run"
    m = fixture.to_benchmark_world(scene)["mug"].pose[:3, :3]  # lying on its side
    r_goal = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # the mug's own up (+y) along world +z
    fixture.make_task_folder(
        d,
        scene,
        target="mug",
        position_tag=None,
        rotation_instruction="it stands upright.",
        goal_quat=Rotation.from_matrix(r_goal).as_quat().tolist(),
        size=SIZE,
    )
    cfg = json.loads((d / "task_config_new5.json").read_text())
    assert cfg["position_tag"] is None and cfg["instruction"] == "it stands upright."
    lifted = load_task(d)
    assert sorted(lifted.movable_names) == ["box", "mug"]
    assert lifted.metadata["instruction"] == "Pick the mug. it stands upright."
    init = lifted["mug"].pose
    for rot, ok in ((r_goal @ m.T, True), (np.eye(3), False)):
        delta = np.eye(4)
        delta[:3, :3] = rot
        write_prediction(
            d, {"initial_pose": init.tolist(), "final_pose": (delta @ init).tolist(), "delta": delta.tolist()}
        )
        line = score_task_folder(d)
        assert line["track"] == "rotation" and line["rotation_success"] is ok, line


def test_two_runs_writing_one_task_prediction_at_once_leave_one_whole_file(tmp_path):
    """Two runs of the same task folder (two bench processes, a rerun) may write its prediction at the same
    moment: neither fails, and the file is always one of the two whole predictions."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    def moved_by(dx: float) -> dict:
        final = np.eye(4)
        final[0, 3] = dx
        return {"status": "faithful", "initial_pose": np.eye(4).tolist(), "final_pose": final.tolist()}

    results = [moved_by(0.1), moved_by(0.2)]
    start = threading.Barrier(2)

    def writer(result) -> None:
        try:
            for _ in range(200):
                start.wait(10)
                write_prediction(tmp_path, result)
        except BaseException:
            start.abort()  # the other writer stops waiting too
            raise

    with ThreadPoolExecutor(2) as pool:
        errors = [done.exception(60) for done in [pool.submit(writer, r) for r in results]]
    assert errors == [None, None], [e for e in errors if not isinstance(e, threading.BrokenBarrierError)]
    out = json.loads((tmp_path / "output" / "result.json").read_text())
    assert out["delta_position"] in ([0.1, 0.0, 0.0], [0.2, 0.0, 0.0])
    assert sorted(os.listdir(tmp_path / "output")) == ["result.json"]  # no temporary file left behind
