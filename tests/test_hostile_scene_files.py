"""Scene files from elsewhere: the files a .gltf or .obj names stay in its own folder.

A glTF names its buffers and images by URI and an OBJ its material and texture files; a scene someone
hands you could name ``/home/you/.ssh/id_rsa`` or ``../../secret`` there. Before, such a file was read
into the scene (and drawn into the images a model is sent), and ``--embed-scene`` copied it into the
session (and wrote it outside the session's ``scene/`` folder when the name held ``..``). Each case is
a real scene written by trimesh, edited as an attacker would, given to ``vlmpose run``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import trimesh

from fault_table import hostile_case
from vlmpose_core.cli.main import main
from command_lines import run_argv

OUTSIDE = "reads and writes outside the session"
SMALL = ["--model", "heuristic", "--views", "2", "--size", "64", "--max-iterations", "1"]
INSTRUCTION = "Put the box to the left of the table"


def gltf_scene(folder: Path, name: str = "scene.gltf") -> tuple[Path, dict, dict[str, bytes]]:
    """A two-object .gltf in ``folder`` with its buffer files beside it: (path, its JSON, the buffers)."""
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((0.1, 0.1, 0.1)), node_name="box", geom_name="box")
    scene.add_geometry(trimesh.creation.box((0.4, 0.02, 0.4)), node_name="table", geom_name="table")
    files = scene.export(file_type="gltf")
    doc = json.loads(files.pop("model.gltf"))
    folder.mkdir(parents=True, exist_ok=True)
    for buffer_name, data in files.items():
        (folder / buffer_name).write_bytes(data)
    path = folder / name
    path.write_text(json.dumps(doc))
    return path, doc, files


def run(capsys, scene: Path, out: Path, *extra: str) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main(run_argv(scene, INSTRUCTION, out, *SMALL, *extra))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, [line for line in err.splitlines() if "error" in line]


def moved_out(tmp_path: Path, how: str) -> Path:
    """The scene with its first buffer moved to ``tmp_path/outside/`` and named there by a ``how`` URI."""
    path, doc, files = gltf_scene(tmp_path / "scene")
    first = doc["buffers"][0]["uri"]
    (tmp_path / "outside").mkdir()
    secret = tmp_path / "outside" / "secret.bin"
    secret.write_bytes(files[first])  # valid buffer bytes: without the check the scene loads from them
    (tmp_path / "scene" / first).unlink()
    doc["buffers"][0]["uri"] = (
        "../outside/secret.bin"
        if how == "relative"
        else secret.as_uri().removeprefix("file://")
        if how == "absolute"
        else secret.as_uri()
    )
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("how", ["relative", "absolute", "file-uri"])
def test_a_gltf_buffer_named_outside_its_folder_is_refused_and_never_copied(how, tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        f"a .gltf whose buffer URI is {how} and leads out of its folder, run "
        "with --embed-scene: one line naming the buffer; nothing read or copied",
    )
    scene = moved_out(tmp_path, how)
    out = tmp_path / "session"
    code, errors = run(capsys, scene, out, "--embed-scene")
    assert code == 1 and len(errors) == 1, errors
    assert "buffer file" in errors[0] and "secret.bin" in errors[0] and "its own folder" in errors[0]
    copies = [p for p in tmp_path.rglob("secret.bin") if p.parent.name != "outside"]
    assert copies == [] and not (out / "scene").exists()


def test_an_obj_material_named_outside_its_folder_is_refused(tmp_path, capsys, record_property):
    hostile_case(
        record_property,
        OUTSIDE,
        "an .obj whose mtllib leads out of its folder: one line naming it; the material file is never opened",
    )
    folder = tmp_path / "scene"
    folder.mkdir()
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "m.mtl").write_text("newmtl m\nKd 1 0 0\n")
    for name, size in (("box", 0.1), ("table", 0.4)):
        text = trimesh.creation.box((size, 0.02, size)).export(file_type="obj")
        (folder / f"{name}.obj").write_text(f"mtllib ../outside/m.mtl\n{text}" if name == "box" else text)
    code, errors = run(capsys, folder, tmp_path / "session")
    assert code == 1 and len(errors) == 1, errors
    assert "material file '../outside/m.mtl'" in errors[0] and "box.obj" in errors[0]
