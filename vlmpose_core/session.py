"""The on-disk session: a versioned folder written as the loop goes, readable back.

Layout of a session folder::

    session.json     {"version": 1, "created", "instruction", "frame": {"up", "front"},
                      "scene_path", "scene": {"source", "args", "objects"}, "config" (LoopConfig),
                      "target", "related" (given names or None), "prompt_dir",
                      "models": {role: {"model", "options"}}}  (options never hold a key)
    steps.jsonl      append-only events, one JSON object a line, each with an "event" tag:
                     "step" (a StepRecord), "override", "branch", "checkout", "stop",
                     "set_agent", "set_template", "config"
    images/          PNG files referenced by name from step records
    result.json      written by ``vlmpose run`` (DESIGN.md schema)
    .lock            flock'ed by the one process writing the session (readers never lock)

Every write is atomic (temporary file + ``os.replace``), so a crash leaves either the old
or the new file, never half of one; a step in flight at a crash is simply not recorded
and is pending again on reopen. No API key or Authorization header is ever written: the
header keeps only the *name* of the environment variable (``api_key_env``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, Mapping

import numpy as np

from .errors import VlmposeError

SESSION_VERSION = 1
HEADER_FILE = "session.json"
EVENTS_FILE = "steps.jsonl"
IMAGES_DIR = "images"
LOCK_FILE = ".lock"
_HELD_LOCKS: dict[str, list] = {}  # resolved root -> [locked file, number of Session objects sharing it]
StepKind = Literal["select_view", "select_target", "evaluate", "propose", "apply"]
STEP_KINDS: tuple[StepKind, ...] = ("select_view", "select_target", "evaluate", "propose", "apply")
Status = Literal["running", "waiting", "faithful", "max_iterations", "stopped", "error"]
"""``running``: a step is pending; ``waiting``: the pending step waits for a person's answer;
the other four are terminal and match ``result.json``'s ``status``."""
SECRET_OPTION_WORDS = ("api_key", "authorization", "header", "token", "secret", "password")
"""Agent options whose name contains one of these are never written (api_key_env is allowed)."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(data, indent=1, default=_json_default) + "\n").encode())


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


class Session:
    """A session folder. Use :meth:`create` for a new one and :meth:`open` to read one back."""

    def __init__(self, root: Path, header: dict[str, Any]) -> None:
        self.root = Path(root)
        self.header = header
        self._lines: list[bytes] = []
        self._lock = None

    def _writable(self) -> None:
        """Take the folder's write lock on the first write, so two processes never write one session.

        The lock (``flock`` on ``.lock``) is released when the process ends, even on a crash.
        Several Session objects of one process share it (the viewer may reopen a session it wrote).
        """
        if self._lock is not None:
            return
        key = str(self.root.resolve())
        held = _HELD_LOCKS.get(key)
        if held is None:
            import fcntl

            fh = open(self.root / LOCK_FILE, "a+b")
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                raise VlmposeError(f"another process is writing the session in {self.root}; wait for it to "
                                   "finish or stop it, or choose another --out") from None
            held = _HELD_LOCKS[key] = [fh, 0]
        held[1] += 1
        self._lock = key

    def close(self) -> None:
        """Release this object's share of the write lock."""
        if self._lock is None:
            return
        held = _HELD_LOCKS.get(self._lock)
        if held is not None:
            held[1] -= 1
            if held[1] <= 0:
                held[0].close()
                del _HELD_LOCKS[self._lock]
        self._lock = None

    @classmethod
    def create(cls, root: Path, header: Mapping[str, Any]) -> "Session":
        """Start a new session in ``root`` (which must not hold one yet)."""
        root = Path(root)
        if (root / HEADER_FILE).exists():
            raise VlmposeError(f"{root} already holds a session; open it to resume, or choose another --out")
        head = {"version": SESSION_VERSION, "created": time.time(), **dict(header)}
        (root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
        session = cls(root, head)
        session._writable()
        atomic_write_json(root / HEADER_FILE, head)
        atomic_write_bytes(root / EVENTS_FILE, b"")
        return session

    @classmethod
    def exists(cls, root: Path) -> bool:
        return (Path(root) / HEADER_FILE).is_file()

    @classmethod
    def open(cls, root: Path) -> "Session":
        """Read a session folder back (any version this code knows)."""
        root = Path(root)
        path = root / HEADER_FILE
        if not path.is_file():
            raise VlmposeError(f"{root} is not a vlmpose session (no {HEADER_FILE}); pass a folder written by "
                               "'vlmpose run --out' or the viewer")
        try:
            header = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise VlmposeError(f"{path} cannot be read ({exc}); the session is damaged") from None
        version = header.get("version")
        if version != SESSION_VERSION:
            raise VlmposeError(f"{path} has session format version {version!r}; this vlmpose reads version "
                               f"{SESSION_VERSION}")
        session = cls(root, header)
        events = root / EVENTS_FILE
        if events.is_file():
            session._lines = [ln for ln in events.read_bytes().splitlines(keepends=True) if ln.strip()]
        return session

    def events(self) -> Iterator[dict[str, Any]]:
        """The events in the order written (a damaged trailing line is skipped)."""
        for line in self._lines:
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                continue

    def append(self, event: Mapping[str, Any]) -> None:
        """Append one event; the whole events file is replaced atomically."""
        self._writable()
        line = (json.dumps(dict(event), default=_json_default) + "\n").encode()
        self._lines.append(line)
        atomic_write_bytes(self.root / EVENTS_FILE, b"".join(self._lines))

    def write_header(self, header: Mapping[str, Any]) -> None:
        self._writable()
        self.header = {**dict(header), "version": SESSION_VERSION}
        atomic_write_json(self.root / HEADER_FILE, self.header)

    def image_path(self, name: str) -> Path:
        return self.root / IMAGES_DIR / name

    def write_image(self, name: str, rgb: np.ndarray) -> str:
        """Save an (H, W, 3) uint8 image as PNG under ``images/``; returns its name."""
        self._writable()
        import io

        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))).save(buf, format="PNG", compress_level=1)
        atomic_write_bytes(self.image_path(name), buf.getvalue())
        return name

    def read_image(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 image recorded under ``name``."""
        from PIL import Image

        path = self.image_path(name)
        if not path.is_file():
            raise VlmposeError(f"session image {path} is missing")
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))

    def write_json(self, name: str, data: Any) -> Path:
        self._writable()
        path = self.root / name
        atomic_write_json(path, data)
        return path


@dataclass
class LoopConfig:
    """Everything that shapes a run besides scene, instruction and models.

    views : K, number of views per evaluation (and for view choice).
    size : square image size in pixels.
    elevation_deg : camera elevation above the horizontal plane of the world frame.
    max_iterations : maximum proposer actions (paper: 5).
    multiview, axes, euler, memory : the four ablation switches (True = paper default).
    evaluator_axes : also draw the axis overlay on the evaluator's views (paper: optional).
    final_check : evaluate once more after the last allowed action (off: paper call counts).
    """

    views: int = 10
    size: int = 1024
    elevation_deg: float = 20.0
    max_iterations: int = 5
    multiview: bool = True
    axes: bool = True
    euler: bool = False
    memory: bool = True
    evaluator_axes: bool = False
    final_check: bool = False

    def __post_init__(self) -> None:
        if int(self.views) < 1:
            raise VlmposeError(f"--views must be at least 1, got {self.views}")
        if int(self.size) < 32:
            raise VlmposeError(f"--size must be at least 32 pixels, got {self.size}")
        if int(self.max_iterations) < 0:
            raise VlmposeError(f"--max-iterations must be 0 or more, got {self.max_iterations}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "LoopConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class StepRecord:
    """One finished step, exactly as written to the session (``steps.jsonl``, ``event: "step"``).

    index : position in the session (0-based, over all branches).
    parent : index of the previous step on this step's chain (None for the first step).
    branch : branch id (0 = the first run; :meth:`Engine.rewind` opens new ones).
    iteration : 1-based iteration for evaluate/propose/apply (0 for selection steps).
    role, model : role played and the model name that answered (``"person"`` if a person did).
    system, user : the filled prompt texts; ``memory`` the context turns as dicts.
    image_files : PNG names inside the session's ``images/`` folder, 1-based image n = [n-1].
    cameras : camera dicts (ARCHITECTURE.md cameras.json entries) of those images.
    labels : selection labels (label number -> object name) for ``select_target``.
    raw : the model's raw text (None if a person answered).
    answer : the applied answer in DESIGN.md wire format (after any override).
    model_answer : what the model answered (wire), kept when overridden.
    override : None or ``{"by": str, "answer": wire, "replaced": wire | None}``.
    attempts : one dict per model call (``Attempt`` fields).
    pose_before, pose_after : (4, 4) nested lists, target object->world (None before selection).
    target, related : the target and related objects after this step.
    error : one line when the step failed for good (the run then ends with status "error").
    """

    index: int
    kind: StepKind
    branch: int
    parent: int | None
    iteration: int = 0
    role: str | None = None
    model: str | None = None
    system: str = ""
    user: str = ""
    memory: list[dict[str, str]] = field(default_factory=list)
    image_files: list[str] = field(default_factory=list)
    cameras: list[dict[str, Any]] = field(default_factory=list)
    labels: dict[int, str] = field(default_factory=dict)
    raw: str | None = None
    answer: dict[str, Any] | None = None
    model_answer: dict[str, Any] | None = None
    override: dict[str, Any] | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)
    pose_before: list[list[float]] | None = None
    pose_after: list[list[float]] | None = None
    target: str | None = None
    related: list[str] = field(default_factory=list)
    error: str | None = None
    started_at: float = 0.0
    seconds: float = 0.0
    event: Literal["step"] = "step"

    @property
    def overridden(self) -> bool:
        return self.override is not None

    @property
    def faithful(self) -> bool | None:
        """For evaluate steps: the applied verdict; None for other kinds."""
        if self.kind != "evaluate" or self.answer is None:
            return None
        return str(self.answer.get("Faithfulness")) == "Yes"

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["labels"] = {str(k): v for k, v in self.labels.items()}
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "StepRecord":
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in names}
        kwargs["labels"] = {int(k): v for k, v in (data.get("labels") or {}).items()}
        return cls(**kwargs)


@dataclass
class LoopResult:
    """How a run ended; ``to_json()`` is DESIGN.md's result.json."""

    status: Status
    error: str | None
    instruction: str
    model: str
    target: str | None
    related: list[str]
    iterations: int
    initial_pose: np.ndarray | None
    final_pose: np.ndarray | None
    axis_length: float | None
    calls: list[dict[str, Any]]

    @property
    def delta(self) -> np.ndarray | None:
        """(4, 4) world-frame delta: final_world_points = delta @ initial_world_points."""
        if self.initial_pose is None or self.final_pose is None:
            return None
        return self.final_pose @ np.linalg.inv(self.initial_pose)

    def to_json(self) -> dict[str, Any]:
        def mat(m: np.ndarray | None) -> list[list[float]] | None:
            return None if m is None else np.asarray(m, dtype=float).tolist()

        return {"status": self.status, "error": self.error, "instruction": self.instruction,
                "model": self.model, "target": self.target, "related": list(self.related),
                "iterations": int(self.iterations), "initial_pose": mat(self.initial_pose),
                "final_pose": mat(self.final_pose), "delta": mat(self.delta),
                "axis_length": self.axis_length, "calls": list(self.calls)}


def agent_options_for_disk(options: Mapping[str, Any]) -> dict[str, Any]:
    """Agent options safe to write: drops anything key/secret-like (keeps ``api_key_env``, a NAME)."""
    safe: dict[str, Any] = {}
    for key, value in options.items():
        low = key.lower()
        if low != "api_key_env" and any(word in low for word in SECRET_OPTION_WORDS):
            continue
        if isinstance(value, (str, int, float, bool, type(None))):
            safe[key] = value
        elif isinstance(value, Path):
            safe[key] = str(value)
    return safe


def jsonable_scene_args(args: Mapping[str, Any] | None) -> dict[str, Any]:
    """Scene-loading arguments (``loaders.add_scene_arguments`` dests) as JSON values; paths made absolute."""
    out: dict[str, Any] = {}
    for key, value in (args or {}).items():
        if isinstance(value, Path):
            value = str(value.resolve())
        if isinstance(value, (list, tuple)):
            value = [str(v) for v in value]
        if isinstance(value, (str, int, float, bool, type(None), list)):
            out[key] = value
    return out


def load_session_scene(header: Mapping[str, Any], root: Path):
    """The scene of a session, loaded from its recorded arguments (or its source path)."""
    import argparse

    scene_info = header.get("scene") or {}
    args = scene_info.get("args") or {}
    try:
        from .loaders import load_scene, scene_from_args
    except ImportError as exc:
        raise VlmposeError(f"cannot load the session's scene: {exc}") from None
    if args:
        return scene_from_args(argparse.Namespace(**args))
    if scene_info.get("source"):
        frame = header.get("frame") or {}
        return load_scene(scene_info["source"], up=frame.get("up"), front=frame.get("front"))
    raise VlmposeError(f"session {root} does not record its scene; pass the scene explicitly")
