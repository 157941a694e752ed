"""An installed wheel carries the prompt templates and the console scripts (not only a source checkout)."""

import shutil
import subprocess
import sys
import zipfile

import pytest

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    # build from a copy of the tracked files, so the checkout gets no build/ or egg-info of its own
    src = tmp_path_factory.mktemp("src")
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, (f.decode() for f in files)):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(src), "-w", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if proc.returncode != 0 and "setuptools" in proc.stderr and "No module named" in proc.stderr:
        pytest.skip("setuptools is not installed in this environment")
    assert proc.returncode == 0, proc.stderr[-2000:]
    [path] = list(out.glob("vlmpose-*.whl"))
    return path


def test_wheel_ships_templates_and_entry_points(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    templates = {
        n.removeprefix("vlmpose_prompts/") for n in names if n.startswith("vlmpose_prompts/") and n.endswith(".txt")
    }
    folder = ROOT / "static_prompts"  # tracked: the test copies git's files; default/ is the default preset's
    shipped = {p.relative_to(folder).as_posix() for p in [*folder.glob("*.txt"), *folder.glob("default/*.txt")]}
    assert shipped and templates == shipped
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "vlmpose = vlmpose_core.cli.main:entry" in text and "vlmpose-viewer = vlmpose_viewer.main:entry" in text


def _run_unpacked(wheel, folder, code: str) -> list[str]:
    """The words ``code`` prints, run with only the unpacked ``wheel`` on the path (no checkout)."""
    zipfile.ZipFile(wheel).extractall(folder)
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=folder,
        env={"PYTHONPATH": str(folder), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.split()


def test_templates_load_from_the_unpacked_wheel(wheel, tmp_path):
    where, length = _run_unpacked(
        wheel,
        tmp_path,
        "import vlmpose_prompts, vlmpose_core.engine.prompts as p; "
        "print(vlmpose_prompts.__file__); print(len(p.PromptSet().text('evaluator')))",
    )
    assert where.startswith(str(tmp_path)) and int(length) > 200


def test_sample_scenes_load_from_the_unpacked_wheel(wheel, tmp_path):
    """A node with vlmpose pip-installed (no checkout) has the bundled scenes: a Ray worker's warm-up uses them."""
    where, count = _run_unpacked(
        wheel,
        tmp_path,
        "from vlmpose_core.scene.io import sample_scene_path, load_scene; "
        "p = sample_scene_path('kitchen'); print(p); print(len(load_scene(p).objects))",
    )
    assert where.startswith(str(tmp_path)) and int(count) > 3
