"""Shared fixtures: the bundled sample scenes (real files, built by scripts/build_sample_scenes.py)."""

from __future__ import annotations

import os
from fnmatch import fnmatch
from pathlib import Path

import pytest

# A Ray driver replaces Python's fault handler with Ray's own, which writes into Ray's session log and, once
# ``ray.shutdown`` has closed that log, nowhere. The drivers the tests start (the commands, the helpers of
# test_bench_ray) inherit this, so a crash of one prints its Python traceback on the stderr a test shows.
os.environ.setdefault("RAY_DISABLE_FAILURE_SIGNAL_HANDLER", "1")

SAMPLE_SCENES = Path(__file__).resolve().parents[1] / "sample_scenes"


@pytest.fixture(scope="session")
def sample_scene_paths() -> dict[str, Path]:
    """Stem -> path of every bundled sample scene (``kitchen``, ``tabletop_position``, ``tabletop_rotation``)."""
    paths = {p.stem: p for p in sorted(SAMPLE_SCENES.glob("*.glb"))}
    if "kitchen" not in paths:
        pytest.fail(f"sample scenes missing in {SAMPLE_SCENES}; run: python scripts/build_sample_scenes.py")
    return paths


@pytest.fixture(scope="session")
def kitchen_path(sample_scene_paths) -> Path:
    """Path of sample_scenes/kitchen.glb."""
    return sample_scene_paths["kitchen"]


@pytest.fixture
def kitchen_scene(kitchen_path):
    """A freshly loaded kitchen scene (about 10 ms; each test gets its own, so it may change it)."""
    from vlmpose_core.scene.io import load_scene

    return load_scene(kitchen_path)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """The fault-injection and hostile-input tables (tests/fault_table.py) after a run that included their cases."""
    from fault_table import print_tables

    print_tables(terminalreporter, config)


FILE_MARKERS = {
    "viewer": ("test_viewer*.py", "test_hostile_viewer.py", "test_worker.py"),
    "ray": ("test_bench_ray*.py",),  # the one-node tests and the two-node cluster
    # the slowest of the other files (pytest --durations, about 30-40 s each on 2 cores): whole benchmark runs,
    # real retries and rate-limit waits, timeouts waited out
    "slow": ("test_bench_run.py", "test_vlm.py", "test_endpoints.py", "test_hostile_waits.py"),
}
"""Marker -> the test files whose every test gets it (registered in pyproject.toml; select with ``-m``)."""


def pytest_collection_modifyitems(config, items):
    """Mark each test by its file (:data:`FILE_MARKERS`), e.g. ``-m "not viewer and not ray"``."""
    for item in items:
        for marker, patterns in FILE_MARKERS.items():
            if any(fnmatch(item.path.name, pattern) for pattern in patterns):
                item.add_marker(marker)
