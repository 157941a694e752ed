"""scripts/setup.sh: after the first set-up, starting ./demo.sh or ./test.sh needs no network."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NETWORK_TOOLS = ("apt-get", "apt", "sudo", "pip", "pip3", "curl", "wget")


def _tripwire_bin(folder: Path, log: Path) -> Path:
    """A folder of stand-ins for the tools that reach the network: each logs its call and fails loudly."""
    folder.mkdir()
    for tool in NETWORK_TOOLS:
        script = folder / tool
        script.write_text(
            f'#!/bin/sh\necho "{tool} $*" >> "{log}"\n'
            f'echo "TRIPWIRE: {tool} was called (no network allowed)" >&2\nexit 97\n'
        )
        script.chmod(0o755)
    return folder


def _offline_prefix() -> list[str]:
    """``unshare -rn`` (a private network namespace: no network at all) where the kernel allows it."""
    unshare = shutil.which("unshare")
    if unshare and subprocess.run([unshare, "-rn", "true"], capture_output=True).returncode == 0:
        return [unshare, "-rn"]
    return []


def test_second_setup_needs_no_network(tmp_path):
    stamps = list((ROOT / ".venv").glob(".vlmpose-installed-*-1"))
    if not stamps:
        pytest.skip("this checkout's .venv was not made by scripts/setup.sh --test")
    log = tmp_path / "calls.log"
    fake = _tripwire_bin(tmp_path / "bin", log)
    env = dict(
        os.environ,
        PATH=f"{fake}{os.pathsep}{os.environ.get('PATH', '')}",
        PIP_NO_INDEX="1",
        PIP_INDEX_URL="http://127.0.0.1:9/simple",
        PIP_FIND_LINKS="",
    )
    for _ in range(2):
        done = subprocess.run(
            [*_offline_prefix(), "bash", "scripts/setup.sh", "--test"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        assert not log.exists(), f"setup called a network tool: {log.read_text()}"
        assert "installing" not in done.stderr, done.stderr
