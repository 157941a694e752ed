"""A session as a shareable recording: a static folder any browser plays without vlmpose.

``vlmpose-viewer --session DIR --export-recording OUT`` writes::

    OUT/index.html       the player and the step report side by side (two frames, links to each alone)
    OUT/viser.html       viser's own web client, as a viser server serves it (unchanged)
    OUT/recording.viser  the 3D scene and one frame per step of every branch
    OUT/steps.html       every step of every branch in full, as HTML (``report_html``)
    OUT/images/          the images the models saw, under their session names
    OUT/README.txt       how to serve it

Serve it with ``python -m http.server --bind 127.0.0.1 --directory OUT`` and open
``http://127.0.0.1:8000/`` (its player frame opens ``viser.html?playbackPath=recording.viser``, which is
how viser's client plays a file; the client fetches it, so the player needs the server; ``steps.html``
also opens straight from the folder).

The recording is viser's scene serializer fed by the viewer's own :class:`SceneView` on a
private loopback server: the k-th step shown is drawn from ``k * seconds_per_step`` seconds on
(the target at the step's pose, the ghosts of the proposals so far, and a label with the step's
id, kind, answer and notes), so the player's time slider is the timeline. Branch 0 comes first, then
each later branch from its fork (its label names the branch), so every recorded step is in it once.
"""

from __future__ import annotations

import contextlib
import io
import socket
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError

from .state import candidate_pose, notes_by_step, proposal_ghost

RECORDING_FILE = "recording.viser"
CLIENT_FILE = "viser.html"
SECONDS_PER_STEP = 1.0
"""Player time given to each step (the player's speed control changes it when watching)."""

_INDEX_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>vlmpose recording</title><link rel="icon" href="data:,">
<style>
html,body{{margin:0;height:100%;font:14px system-ui,sans-serif}}
body{{display:flex;flex-direction:column}}
nav{{padding:4px 10px;border-bottom:1px solid #ccc}}nav a{{margin-right:14px}}
main{{flex:1;display:flex;min-height:0}}iframe{{border:0;height:100%}}
#player{{flex:3}}#report{{flex:2;border-left:1px solid #ccc}}
</style></head><body>
<nav><a href="{client}?playbackPath={recording}">3D recording alone</a><a href="{report}">Step report alone</a>
<span>(served folder needed for the 3D player; the report also opens from the folder)</span></nav>
<main><iframe id="player" name="player" title="3D recording" src="{client}?playbackPath={recording}"></iframe>
<iframe id="report" name="report" title="step report" src="{report}"></iframe></main>
</body></html>
"""

_README = """vlmpose session recording of session {session}: every branch ({branches}), {steps} steps in all.

Serve this folder and open it in a browser (no vlmpose needed; viser's player is viser.html).
From inside this folder:

    python -m http.server 8000 --bind 127.0.0.1
    then open http://127.0.0.1:8000/

The time slider at the bottom walks through the steps ({seconds:g} s of player time each): branch 0
first, then each later branch from the step it continues after.

steps.html (shown beside the player, and openable by itself straight from this folder) holds every
step in full: verdict or action, truth, rationale, prompt, raw answers, timing, notes, and the
{images} images the models saw (images/, full size, shown scaled down).
"""


def client_page(server: Any) -> bytes:
    """viser's web client (one self-contained HTML file) as ``server``, a loopback viser server, serves it
    at ``/``: the page a browser gets, without reading viser's package layout."""
    no_proxy = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback: never through a proxy
    try:
        with no_proxy.open(f"http://127.0.0.1:{int(server.get_port())}/", timeout=60) as response:
            page = response.read()
    except OSError as exc:
        raise VlmposeError(
            f"viser's web client could not be read from its server ({exc}); "
            "reinstall viser (pip install --force-reinstall viser)"
        ) from None
    if b"<html" not in page[:4096].lower():
        raise VlmposeError(
            "viser's server sent no web client page; reinstall viser (pip install --force-reinstall viser)"
        )
    return page


def step_label(rec: Any, notes: Sequence[Any] = ()) -> str:
    """One line naming step ``rec``, what it decided and the people's ``notes`` on it:
    ``#7 Apply action (iteration 2): ... — note: score 4/5 · ...``."""
    from .state import KIND_TITLES, answer_text, answered_by_text, notes_line

    title = KIND_TITLES.get(rec.kind, rec.kind)
    it = f" (iteration {rec.iteration})" if rec.iteration else ""
    what = " ".join(t for t in (answer_text(rec), answered_by_text(rec)) if t)
    noted = f" — {notes_line(list(notes))}" if notes else ""
    return f"#{rec.index} {title}{it}: {what}{noted}"


def target_pose(rec: Any) -> np.ndarray | None:
    """(4, 4) the target's pose shown for step ``rec`` (after it, else before it; None before selection)."""
    pose = rec.pose_after if rec.pose_after is not None else rec.pose_before
    return None if pose is None else np.asarray(pose, dtype=float)


def branch_segments(engine: Any) -> list[tuple[int, list[Any], list[Any]]]:
    """Every branch of the session as ``(branch, steps before its fork, its own steps)``, by branch id: each
    recorded step (abandoned ones aside) is in exactly one segment, after the steps it continues from."""
    heads = engine.branch_heads()
    segments = []
    for branch in sorted(heads):
        chain = engine.chain(head=heads[branch])
        own = [rec for rec in chain if int(rec.branch) == branch]
        if own:
            segments.append((branch, [rec for rec in chain if int(rec.branch) != branch], own))
    return segments


def record_session(engine: Any, *, seconds_per_step: float = SECONDS_PER_STEP) -> tuple[bytes, int, int, bytes]:
    """The ``.viser`` bytes of every branch of the session, how many steps and branches it holds, and the web
    client page that plays it (:func:`client_page`)."""
    import viser

    segments = branch_segments(engine)
    if not segments:
        raise VlmposeError(f"session {engine.session_dir} has no steps yet; run a step, then export it")
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner names a server nobody should open
        server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
        try:
            data = _record(server, engine, segments, seconds_per_step)
            return data, sum(len(own) for _, _, own in segments), len(segments), client_page(server)
        finally:
            server.stop()


def _record(server: Any, engine: Any, segments: Sequence[tuple[int, list, list]], seconds_per_step: float) -> bytes:
    """Draw each step of each branch segment on ``server``'s scene while its serializer records; the file's bytes.

    A branch starts from its fork: the target where the step it continues after left it, with the ghosts of
    the proposals before the fork; with several branches each label says which branch it is on."""
    from .scene_view import SceneView

    view = SceneView(server.scene, engine.scene)
    notes = notes_by_step(engine)
    target = engine.target
    view.set_target(target, engine.axis_length)
    box = engine.scene.aabb()
    above = box.mean(axis=0) + engine.scene.frame.up_vec * 0.45 * float(np.linalg.norm(box[1] - box[0]))
    several = len(segments) > 1

    def text(branch: int, rec: Any) -> str:
        label = step_label(rec, notes.get(int(rec.index), ()))
        return f"branch {branch} · {label}" if several else label

    first_branch, _, first_own = segments[0]
    label = server.scene.add_label(
        "/vlmpose_step", text(first_branch, first_own[0]), position=tuple(float(x) for x in above)
    )
    recorder = server.get_scene_serializer()
    position, look_at = view.initial_camera()  # the live viewer's default view, where the player starts
    server.initial_camera.position, server.initial_camera.look_at = position, look_at
    ghost_of = lambda r: proposal_ghost(r, lambda q: candidate_pose(engine, q))  # noqa: E731
    for branch, before, own in segments:
        ghosts = [g for r in before if (g := ghost_of(r)) is not None]  # those of the proposals so far
        view.set_ghosts(ghosts)
        for rec in own:
            pose = target_pose(rec)
            view.set_poses({target: pose} if target and pose is not None else {})
            if (ghost := ghost_of(rec)) is not None:
                ghosts.append(ghost)
                view.set_ghosts(ghosts)
            label.text = text(branch, rec)
            recorder.insert_sleep(seconds_per_step)
    return recorder.serialize()


@dataclass
class Exported:
    """What an export wrote: its folder, the steps and branches it holds, the images, the folder's bytes."""

    out: Path
    steps: int
    branches: int
    images: int
    bytes: int
    unreadable: int = 0

    def line(self) -> str:
        """``wrote OUT (every branch: 42 steps on 3 branches, 118 images, 7.4 MB)``."""
        from .report_html import size_text

        return (
            f"wrote {self.out} (every branch: {self.steps} steps on {self.branches} "
            f"branch{'es' if self.branches != 1 else ''}, {self.images} image{'s' if self.images != 1 else ''}, "
            f"{size_text(self.bytes)}{self._unreadable_text()})"
        )

    def _unreadable_text(self) -> str:
        if not self.unreadable:
            return ""
        return f"; {self.unreadable} session image{'s' if self.unreadable != 1 else ''} unreadable, named in steps.html"


def export_recording(
    session_dir: str | Path, out_dir: str | Path, *, scene: Any = None, seconds_per_step: float = SECONDS_PER_STEP
) -> Exported:
    """Write the static recording folder of a session (see the module docstring); what it holds.

    scene : the loaded scene (default: loaded as the session records it). ``out_dir`` must be
    new or empty, so nothing is overwritten.
    """
    from vlmpose_core.agents.registry import Engine

    from .report_html import REPORT_FILE, folder_bytes, write_report

    session_dir, out = Path(session_dir).expanduser(), Path(out_dir).expanduser()
    if not (session_dir / "session.json").is_file():
        raise VlmposeError(
            f"{session_dir} is not a session folder (no session.json); give the folder "
            "vlmpose-viewer or vlmpose run --out wrote"
        )
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise VlmposeError(f"{out} already exists and is not an empty folder; choose a new --export-recording folder")
    engine = Engine.open(session_dir, scene=scene)
    try:
        data, steps, branches, client = record_session(engine, seconds_per_step=seconds_per_step)
        try:
            out.mkdir(parents=True, exist_ok=True)
            report = write_report(engine, out, branch_segments(engine))
            (out / CLIENT_FILE).write_bytes(client)
            (out / RECORDING_FILE).write_bytes(data)
            (out / "index.html").write_text(
                _INDEX_HTML.format(client=CLIENT_FILE, recording=RECORDING_FILE, report=REPORT_FILE), encoding="utf-8"
            )
            (out / "README.txt").write_text(
                _README.format(
                    steps=steps,
                    session=session_dir.name,
                    branches=branches,
                    seconds=seconds_per_step,
                    images=report.images,
                ),
                encoding="utf-8",
            )
        except OSError as exc:
            raise VlmposeError(f"cannot write the recording to {out}: {exc.strerror or exc}") from None
    finally:
        engine.close()
    return Exported(out, steps, branches, report.images, folder_bytes(out), len(report.unreadable))


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])
