"""The viewer application: one viser server, the engine worker, and one :class:`.tab.Tab` per browser tab.

Threads: viser's callback threads only post commands (:meth:`ViewerApp.post`) or change what
one tab displays; the engine worker (:mod:`.worker`) runs the engine and sends typed events
(:mod:`.events`) to :meth:`ViewerApp.on_event`, which applies each under one lock; a
:class:`.events.Changed` moves :attr:`ViewerApp.version` on and wakes the redraw thread, which
computes the shared view state once (:meth:`ViewerApp.view_state`) and redraws each tab from it
(a burst of changes, one redraw with the latest: a tab redraws at most once per version). Each
tab has its own panel, 3D view, selection and drafts (built on its client's GUI and scene API
when it connects); this object keeps only what is global: the engine, the worker, the last
error and notes about the run. A ticker thread animates the status line while a step runs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import threading
import time
import traceback
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.engine.answers import to_wire
from vlmpose_core.errors import VlmposeError
from vlmpose_core.process import give_back_free_memory
from vlmpose_core.scene.model import Scene

from . import access, live_call, sessions
from .commands import NEEDS_SELECTION, Command, LoopControl, Pause, Reset, Stop
from .events import Busy, Changed, EngineReplaced, Event, Exported, Notice, Succeeded, WaitingForPerson
from .scene_view import SHRINK_BASE_PX, CappedImages
from .state import candidate_pose, people_text, step_images
from .tab import Tab
from .view_state import AppView
from .worker import EngineWorker

BATCH_WAIT_S = 0.1
"""How long a redraw waits for viser's sender to take the panel's batch before it queues the 3D view's."""
LOOP_TURNS = 8
"""Event-loop turns that take a woken message window: wake, the flush wait, the window gathered (with room)."""
IMAGE_CACHE_BYTES = 16 * 2**20
"""Step images kept in memory for the tabs while a step is first shown (least recently read dropped first),
each shrunk as it is read to the largest size the page shows (``SHRINK_BASE_PX``): one step of 10 views is
7.5 MB (30 MB at full size, 1024 px). What the page shows of them is kept longer, JPEG-encoded at each size it
uses (``CappedImages``): a step shown before is not read again."""


class ViewerApp:
    """Build with a loaded scene; :meth:`start` opens the server and starts the engine thread."""

    def __init__(
        self,
        scene: Scene,
        *,
        instruction: str,
        model: str,
        model_note: str = "",
        host: str = "127.0.0.1",
        port: int = 8080,
        session_dir: Path,
        reopen: bool = False,
        config: Any = None,
        agent_options: dict | None = None,
        verbose: bool = False,
        scene_args: dict | None = None,
        open_at_step: int | None = None,
        require_token: bool = True,
        compare: Any = None,
        compare_dir: Path | None = None,
    ) -> None:
        from vlmpose_core.engine.config import LoopConfig

        self._loaded_scene = scene
        self.compared, self.compared_dir = compare, compare_dir  # --compare B: its engine, opened read-only
        self.scene_args = scene_args or ({"scene": Path(scene.source).resolve()} if scene.source else None)
        self._image_cache: OrderedDict[tuple[str, int], list] = OrderedDict()  # oldest use first
        self._image_bytes = 0  # bytes of the arrays in _image_cache
        self._ghost_cache: dict[tuple, Any] = {}
        self.capped = CappedImages()  # images shrunk for the page, shared by the tabs
        self.version = 0  # the latest Changed of the worker; each tab redraws once per version
        self._stale = threading.Event()  # set: some tab has not drawn the latest version yet
        self._start_instruction = instruction  # for the first engine only; then the engine's counts
        self.model = model
        self.model_note = model_note
        self.agent_options = dict(agent_options or {})  # the command line's (loop_options.agent_options)
        self._start_session_dir = Path(session_dir)
        self._gone: set[int] = set()  # clients that disconnected before their connect callback ended
        self.open_at_step = open_at_step  # --step N: each tab opens the reopened session at step #N
        self.reopen = reopen
        self.read_only: str | None = None  # why the session is shown read-only (another process writes it)
        self.start_config = config or LoopConfig()  # for the first engine only; then the engine's config counts
        self.lock = threading.RLock()
        self.tabs: dict[int, Tab] = {}  # client id -> its tab
        self.last_error: str | None = None
        self.export_note = ""  # what the last export wrote
        self._error_toasts: list[Any] = []  # red notifications still open (removed once the error is over)
        self.reset_note: str | None = None  # "new session folder" line after a Reset
        self.engines = 0  # engines made so far (start, each Reset)
        self.engine: Any = None
        self.token = access.new_token() if require_token else None  # this launch's; the printed URL carries it
        self.server, self.guard = access.guarded_viser_server(
            host, port, self.token, label="vlmpose viewer", verbose=verbose
        )
        self._set_initial_camera()
        self.server.on_client_connect(self._on_client_connect)
        self.server.on_client_disconnect(self._on_client_disconnect)
        self.worker = EngineWorker(self._make_engine, self.on_event, self._on_partial)
        self._partial = threading.Event()  # a streamed answer grew: the status thread draws it (throttled)
        self._ticker = threading.Thread(target=self._tick, name="vlmpose-status", daemon=True)
        self._redrawer = threading.Thread(target=self._redraw_loop, name="vlmpose-redraw", daemon=True)
        self._closed = threading.Event()

    # ---- lifecycle -------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        """The address to open: the page, with this launch's token when there is one."""
        query = f"?token={self.token}" if self.token is not None else ""
        return f"http://{access.url_host(self.server.get_host())}:{self.port}/{query}"

    def start(self) -> "ViewerApp":
        self.worker.start()
        self._ticker.start()
        self._redrawer.start()
        return self

    def close(self) -> None:
        self._closed.set()
        self.worker.close()
        self.server.stop()
        if self.compared is not None:
            self.compared.close()

    @property
    def instruction(self) -> str:
        """The instruction of the run shown (the engine's; the start value until an engine exists)."""
        return self.engine.instruction if self.engine is not None else self._start_instruction

    @property
    def scene(self) -> Scene:
        """The scene under the names in use: the engine's (its renames), the one loaded until an engine exists."""
        engine = getattr(self, "engine", None)
        return self._loaded_scene if engine is None else engine.scene

    @property
    def session_dir(self) -> Path:
        """The session folder of the run shown (the engine's; the start value until an engine exists)."""
        if self.engine is not None and self.engine.session_dir is not None:
            return Path(self.engine.session_dir)
        return self._start_session_dir

    def _make_engine(self) -> Any:
        if self.reopen:
            self.reopen = False
            engine, self.read_only = sessions.open_engine(self._start_session_dir, self.scene, self.agent_options)
            return engine
        return sessions.create_engine(
            self.scene,
            self._start_instruction,
            self.model,
            self._start_session_dir,
            self.start_config,
            agent_options=self.agent_options,
            scene_args=self.scene_args,
        )

    def _on_client_connect(self, client: Any) -> None:
        """A new tab: its own panel and 3D view, drawn from the engine's state now."""
        tab = Tab(self, client)  # outside the lock: sending the scene takes a moment (the camera starts at
        # the server's initial camera, set once: moving each client's camera on connect raced its first frame)
        cid = int(client.client_id)
        with self.lock:
            if cid in self._gone or cid not in self.server.get_clients():  # closed while its tab was built
                self._gone.discard(cid)
                tab.close()
                return
            self.tabs[cid] = tab
            tab.refresh()
        if self.last_error and self.engine is None:  # the loop could not start: that is still the case
            client.add_notification("Problem", self.last_error, color="red")

    def _on_client_disconnect(self, client: Any) -> None:
        with self.lock:
            tab = self.tabs.pop(int(client.client_id), None)
            if tab is not None:
                tab.close()
            else:  # its connect callback still runs (viser calls both on its thread pool)
                self._gone.add(int(client.client_id))

    def _set_initial_camera(self) -> None:
        """Every tab starts at (and "Reset View" returns to) the default view, with the scene's up."""
        up = tuple(float(x) for x in self.scene.frame.up_vec)
        self.server.scene.set_up_direction(up)
        position, look_at = self.initial_camera()
        camera = self.server.initial_camera
        camera.position, camera.look_at, camera.up = position, look_at, up

    def initial_camera(self) -> tuple[Any, Any]:
        """(position (3,), look_at (3,)) every tab starts with."""
        from .scene_view import SceneView

        return SceneView.default_camera(self.scene)

    # ---- what the engine and the worker say (derived, never stored) -------------------
    @property
    def busy(self) -> dict[str, Any] | None:
        """What the worker is running now (``what``, ``model``, ``started``, ``auto``), or None."""
        return self.worker.activity

    @property
    def config(self) -> Any:
        """The loop settings of the engine in use."""
        return self.engine.config if self.engine is not None else self.start_config

    def images(self, rec: Any) -> list:
        """The images step ``rec`` refers to, at most ``SHRINK_BASE_PX`` on a side (read once per step, shared
        by the tabs). For a step shown before, each is a function that reads the step again only if the size
        the page asks for is no longer kept (``CappedImages.get`` calls it on a miss)."""
        key = (str(self.engine.session_dir), int(rec.index))
        cache = self._image_cache
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        files = list(getattr(rec, "image_files", None) or [])
        if files and all(self.capped.holds((*key, k)) for k in range(len(files))):
            return [functools.partial(self._step_image, rec, k) for k in range(len(files))]
        return self._read_images(key, rec)

    def _read_images(self, key: tuple[str, int], rec: Any) -> list:
        cache = self._image_cache
        images = cache[key] = step_images(self.engine, rec, SHRINK_BASE_PX)
        self._image_bytes += _nbytes(images)
        while self._image_bytes > IMAGE_CACHE_BYTES and len(cache) > 1:  # least recently used go first
            self._image_bytes -= _nbytes(cache.popitem(last=False)[1])
        return images

    def _step_image(self, rec: Any, k: int) -> Any:
        """Image ``k`` (0-based) of step ``rec`` at most ``SHRINK_BASE_PX`` on a side, read with the step's others
        (a grey square if the step can no longer be read: it was read before, so its file was damaged since)."""
        key = (str(self.engine.session_dir), int(rec.index))
        images = self._image_cache[key] if key in self._image_cache else self._read_images(key, rec)
        return images[k] if k < len(images) else np.full((8, 8, 3), 200, np.uint8)

    def candidate_pose(self, rec: Any) -> Any:
        """(4, 4) pose proposal ``rec``'s answer gives the target (its ghost), computed once per answer."""
        key = (
            str(self.engine.session_dir),
            int(rec.index),
            json.dumps(to_wire(rec.answer), sort_keys=True) if rec.answer is not None else None,
        )
        if key not in self._ghost_cache:
            if len(self._ghost_cache) > 4096:
                self._ghost_cache.clear()
            self._ghost_cache[key] = candidate_pose(self.engine, rec)
        return self._ghost_cache[key]

    def let_batch_go(self, client: Any) -> None:
        """Send what was queued for ``client`` now, as a batch of its own: viser's sender (on its event loop)
        takes the queued messages before anything queued after this returns joins them. Bounded: on a
        busy loop it waits at most ``BATCH_WAIT_S``, and the next messages may then travel with these."""
        client.flush()
        loop = self.server.get_event_loop()
        if loop.is_closed() or not loop.is_running():  # the server is stopping: nothing to wait for
            return
        turned = threading.Event()

        def turn(left: int = LOOP_TURNS) -> None:  # a few turns of the loop, as callbacks (no task is left)
            if left <= 0:
                turned.set()
            else:
                loop.call_soon(turn, left - 1)

        try:
            loop.call_soon_threadsafe(turn)
        except RuntimeError:  # the loop closed just now
            return
        turned.wait(BATCH_WAIT_S)  # a busy loop: the next messages may travel with these

    # ---- commands from the page ------------------------------------------------------
    def post(self, command: Command, /, origin: Tab | None = None) -> None:
        """Hand a typed command (:mod:`.commands`) to the engine worker (never blocks); ``origin`` is the tab that
        asked. A Reset gets the factory of its new engine here (the asking tab's Run setup)."""
        say = (
            origin.notify
            if origin is not None
            else (lambda title, body, error=False: self.notify(title, body, error=error))
        )
        if self.read_only is not None:
            say("Read-only session", self.read_only, error=True)
            return
        if self.busy is not None and not isinstance(command, (Pause, Stop)):
            say("Busy", f"a step is running; '{command.words}' waits until it finishes", error=False)
        if isinstance(command, Reset):
            self._post_reset(origin, say)
            return
        if isinstance(command, NEEDS_SELECTION) and command.index is None:
            say("Nothing selected", "select a step on the timeline first", error=True)
            return
        # a loop control's failure is news of the run (every tab); a page command's, a mistake of the asking tab
        self.worker.post(command, origin=None if isinstance(command, LoopControl) else origin)
        if isinstance(command, (Pause, Stop)):
            with self.lock:
                self._refresh_status()

    def _post_reset(self, origin: Tab | None, say: Any) -> None:
        """A new run with the settings the asking tab shows (its Run setup tab and instruction)."""
        p = origin.panels if origin is not None else None
        try:
            changes = p.config_changes() if p is not None else {}
            config = dataclasses.replace(self.config, **changes)  # elevation, evaluator axes ... kept
        except VlmposeError as exc:
            say("Reset failed", str(exc), error=True)
            return
        instruction = (p.instruction.value.strip() if p is not None else "") or self.instruction
        session = sessions.new_session_dir(self.session_dir)
        say("Reset", "starting a new run in a new session folder…", error=False)

        def factory() -> Any:
            engine = self.engine
            models = None if engine is None else sessions.models_to_keep(engine, self.model, self.agent_options)
            return sessions.create_engine(
                self.scene,
                instruction,
                self.model,
                session,
                config,
                agent_options=self.agent_options,
                scene_args=self.scene_args,
                models=models,
            )

        self.worker.post(Reset(factory))
        with self.lock:
            self._refresh_status()

    def save_template(self, tab: Tab, role: str, text: str, path: str) -> None:
        if not path.strip():
            tab.notify("Save template", "type a file path in 'Save to file' first", error=True)
            return
        target = Path(path.strip()).expanduser()
        try:
            from vlmpose_core.engine.session import atomic_write_bytes

            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(target, text.encode("utf-8"))  # never seen half-written
        except OSError as exc:
            tab.notify("Save template failed", f"{target}: {exc.strerror or exc}; choose another path", error=True)
            return
        tab.notify("Template saved", f"{role} template written to {target}")

    # ---- events from the engine ------------------------------------------------------
    def on_event(self, event: Event) -> None:
        """Apply one event of the worker (and each tab's own reaction, :meth:`.tab.Tab.on_event`); a
        :class:`.events.Changed` keeps its version and wakes :meth:`_redraw_loop`, which calls each tab's
        :meth:`.tab.Tab.refresh` once for the latest version."""
        with self.lock:
            self._apply_event(event)
            for tab in self.live_tabs():
                self._tab_do(tab, tab.on_event, event)
            if isinstance(event, Changed):
                self.version = event.version
                self._stale.set()

    def view_state(self) -> AppView:
        """What every tab shows the same now, read once (from the engine and the worker) for one redraw."""
        with self.lock:
            return AppView.of(self)

    def _redraw_loop(self) -> None:
        """Redraw each tab that has not drawn the latest version, once, from one view state; then the worker
        may prepare (render) the next step while nobody waits for it."""
        while not self._closed.is_set():
            if not self._stale.wait(0.25):
                continue
            self._stale.clear()
            with self.lock:
                stale = [tab for tab in self.live_tabs() if tab.drawn_version != self.version]
                view = self.view_state() if stale else None
                for tab in stale:
                    self._tab_do(tab, tab.refresh, view)
            give_back_free_memory()  # the images a step freed: else glibc keeps their pages
            self.worker.prepare_next()

    def _tab_do(self, tab: Tab, act: Any, *args: Any) -> None:
        """One tab reacts or redraws; a bug there is printed and told to that tab, the others go on."""
        try:
            act(*args)
        except Exception as exc:  # noqa: BLE001 - one tab's bug must not stop the other tabs or the worker
            if int(tab.client.client_id) not in self.server.get_clients():
                return  # the tab closed mid-refresh
            traceback.print_exc()
            tab.notify(
                "This tab could not redraw",
                f"{type(exc).__name__}: {exc} (the run goes on; reload the page if it looks wrong)",
                error=True,
            )

    def _apply_event(self, event: Event) -> None:
        """What an event changes beyond what the engine holds: errors, notes, notifications, downloads."""
        match event:
            case EngineReplaced(engine=engine):
                first = self.engines == 0
                self.engines += 1
                self.engine = engine
                self._clear_error()
                self.export_note = ""
                if not first:
                    self.reset_note = f"New run: session folder `{self.session_dir}`"
                    self.notify(
                        "New session folder",
                        f"Reset started a new run; it is saved in {self.session_dir} "
                        "(the previous run stays in its own folder)",
                        error=False,
                    )
                if getattr(engine.session, "repaired", None):
                    self.notify("Session repaired", engine.session.repaired, error=False)
            case Busy() | Succeeded():
                self._clear_error()  # a later step or command went through (or begins): the old error is over
            case WaitingForPerson(kind=kind):
                self.notify(
                    "Your turn",
                    f"the {kind.replace('_', ' ')} step waits for a person: answer it in the Override tab",
                    error=False,
                )
            case Notice(title=title, body=body, error=error, origin=origin):
                body = people_text(body) if error else body
                if origin is not None:  # a command of that tab failed: its mistake, not a problem of the run
                    toast = origin.notify(title, body, error=error)
                    if toast is not None and error:
                        self._error_toasts.append(toast)  # closed once a later step or command goes through
                    return
                if error:
                    self.last_error = f"{title}: {body}"
                self.notify(title, body, error=error)
            case Exported(client_id=client_id, filename=filename, content=content, note=note):
                if self._send_download(client_id, filename, content):
                    self.export_note = note
                else:
                    self.export_note = (
                        f"`{filename}` is written in the session folder; the tab that asked for it "
                        "has closed, so it was sent to no browser"
                    )

    def _clear_error(self) -> None:
        self.last_error = None
        for toast in self._error_toasts:
            try:
                toast.remove()
            except Exception:  # noqa: BLE001 - the tab may be gone
                pass
        self._error_toasts = []

    def _send_download(self, client_id: Any, filename: str, content: bytes) -> bool:
        """Send an exported file to the tab that asked for it; False when that tab has closed (sent to none)."""
        client = self.server.get_clients().get(client_id)
        if client is None:
            return False
        client.send_file_download(filename, content, save_immediately=True)
        return True

    def live_tabs(self) -> list[Tab]:
        """The tabs whose browser is still connected (a closing one is dropped by its disconnect callback)."""
        alive = self.server.get_clients()
        return [tab for cid, tab in list(self.tabs.items()) if cid in alive]

    def _refresh_status(self, frame: int = 0) -> None:
        view = self.view_state()
        for tab in self.live_tabs():
            try:
                tab.refresh_status(view, frame)
            except Exception:  # noqa: BLE001 - the tab may be gone
                pass

    def _on_partial(self, progress: Any) -> None:
        """A streamed answer grew (on the model call's thread): wake the status thread, which draws it."""
        self._partial.set()

    def _tick(self) -> None:
        """Redraw the status line (and the live answer) every 0.25 s while something runs, and as a streamed
        answer grows, at most :data:`live_call.MOST_UPDATES_PER_S` times a second."""
        gap = 1.0 / live_call.MOST_UPDATES_PER_S
        drawn = 0.0
        while not self._closed.is_set():
            self._partial.wait(max(0.0, min(0.25, drawn + 0.25 - time.monotonic())))
            wait = drawn + gap - time.monotonic()
            if wait > 0 and self._closed.wait(wait):
                return
            self._partial.clear()
            if self._closed.is_set():
                return
            drawn = time.monotonic()
            with self.lock:
                if self.busy is not None:
                    self._refresh_status(int(drawn / 0.25))

    def notify(self, title: str, body: str, *, error: bool) -> None:
        """A notification on every open tab (errors stay until closed, or until the error is over)."""
        for client in self.server.get_clients().values():
            try:
                handle = client.add_notification(
                    title, body, color="red" if error else "blue", auto_close_seconds=None if error else 6.0
                )
            except Exception:  # noqa: BLE001 - the tab may be gone
                continue
            if error:
                self._error_toasts.append(handle)


def _nbytes(images: list) -> int:
    return sum(int(getattr(im, "nbytes", 0)) for im in images)
