"""The viewer application: one viser server, the 3D view, the panel and the engine worker.

Threads: viser's callback threads only post commands (:meth:`ViewerApp.post`) or change
what is displayed; the engine worker (:mod:`.worker`) runs the engine and sends events to
:meth:`ViewerApp._on_event`, which updates the page under one lock so every browser tab
sees the same session. A ticker thread animates the status line while a step runs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

from vlmpose_core.engine.answers import EulerProposal, Evaluation, is_action, to_wire
from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.model import Scene

from . import engine_ops
from .panels import Panels
from .scene_view import SceneView
from .state import EntryView, run_totals_markdown
from .worker import EngineWorker

SPINNER = "◐◓◑◒"


class ViewerApp:
    """Build with a loaded scene; :meth:`start` opens the server and starts the engine thread."""

    def __init__(self, scene: Scene, *, instruction: str, model: str, model_note: str = "",
                 host: str = "127.0.0.1", port: int = 8080, session_dir: Path, reopen: bool = False,
                 config: Any = None, api_base: str | None = None, verbose: bool = False,
                 scene_args: dict | None = None, open_at_step: int | None = None) -> None:
        from vlmpose_core.engine.records import LoopConfig

        self.scene = scene
        self.scene_args = scene_args or ({"scene": Path(scene.source).resolve()} if scene.source else None)
        self._image_cache: dict[tuple[str, int], list] = {}
        self.instruction = instruction
        self.model = model
        self.api_base = api_base or None
        self.session_dir = Path(session_dir)
        self._open_at_step = open_at_step  # --step N: select step #N once the reopened session is shown
        self.reopen = reopen
        self.start_config = config or LoopConfig()  # for the first engine only; then the engine's config counts
        self._lock = threading.RLock()
        self.chain: list[Any] = []  # the engine's chain as the timeline shows it (refreshed from the engine)
        self.selected = -1
        self.last_rerun: tuple[Any, Any] | None = None
        self.last_error: str | None = None
        self.pausing = False  # Pause pressed while a step runs: it waits for that step
        self._shown_branch: int | None = None  # branch of the chain the timeline shows
        self._error_toasts: list[Any] = []  # red notifications still open (removed once the error is over)
        self._pending_key: Any = None  # the waiting step whose inputs the Override tab shows
        self._reset_note: str | None = None  # "new session folder" line after a Reset
        self._engines = 0
        self.model_note = model_note
        self.engine: Any = None
        self.server = viser.ViserServer(host=host, port=port, label="vlmpose viewer", verbose=verbose)
        self.view = SceneView(self.server, scene)
        self.view.on_gizmo_release = self._on_gizmo_release
        self.panels = Panels(self.server, self, model=model, model_note=model_note,
                             instruction=instruction, config=self.start_config)
        self.view.on_look_change = lambda on: setattr(self.panels.overview, "visible", on)
        self.server.on_client_connect(self._on_client_connect)
        self.server.on_client_disconnect(self._on_client_disconnect)
        self.worker = EngineWorker(self._make_engine, self._on_event)
        self._ticker = threading.Thread(target=self._tick, name="vlmpose-status", daemon=True)
        self._closed = threading.Event()

    # ---- lifecycle -------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}"

    def start(self) -> "ViewerApp":
        self.worker.start()
        self._ticker.start()
        return self

    def close(self) -> None:
        self._closed.set()
        self.worker.close()
        self.server.stop()

    def _make_engine(self) -> Any:
        if self.reopen:
            self.reopen = False
            return engine_ops.open_engine(self.session_dir, self.scene)
        return engine_ops.create_engine(self.scene, self.instruction, self.model, self.session_dir,
                                        self.start_config, api_base=self.api_base, scene_args=self.scene_args)

    def _on_client_connect(self, client: Any) -> None:
        pos, look = self.view.initial_camera()
        with client.atomic():
            client.camera.position = pos
            client.camera.look_at = look
            client.camera.up_direction = tuple(float(x) for x in self.scene.frame.up_vec)
        if self.last_error and self.engine is None:  # the loop could not start: that is still the case
            client.add_notification("Problem", self.last_error, color="red")

    # ---- what the engine and the worker say (derived, never stored) -------------------
    @property
    def busy(self) -> dict[str, Any] | None:
        """What the worker is running now (``what``, ``model``, ``started``, ``auto``), or None."""
        return self.worker.activity

    @property
    def waiting(self) -> Any:
        """The pending step when it waits for a person's answer, else None."""
        if self.engine is None or self.busy is not None or not self.engine.waiting_for_person:
            return None
        return self.engine.pending()

    @property
    def done(self) -> dict[str, Any] | None:
        """The result.json dict once the run has ended, else None."""
        if self.engine is None or self.engine.next_step() is not None:
            return None
        return self.engine.result().to_json()

    @property
    def config(self) -> Any:
        """The loop settings of the engine in use."""
        return self.engine.config if self.engine is not None else self.start_config

    # ---- commands from the page ------------------------------------------------------
    def post(self, command: str, /, **kw: Any) -> None:
        """Turn a control into a worker command (never blocks)."""
        if self.busy is not None and command not in ("pause", "stop"):
            self.notify("Busy", f"a step is running; '{command}' waits until it finishes", error=False)
        if command == "pause" and self.busy is not None:
            with self._lock:
                self.pausing = True
                self._refresh_status()
        if command == "reset":
            self._post_reset()
        elif command in ("step", "run", "pause", "stop"):
            self.worker.post(command)
        else:
            op = getattr(engine_ops, command, None) if command in engine_ops.COMMANDS else None
            if op is None:
                raise VlmposeError(f"unknown command '{command}'")
            if command in ("rewind", "rerun") and kw.get("index") is None:
                self.notify("Nothing selected", "select a step on the timeline first", error=True)
                return
            busy = f"re-run of step #{kw['index']}" if command == "rerun" else None
            self.worker.post("call", fn=lambda engine: op(self, engine, **kw), label=command, busy=busy)

    def _post_reset(self) -> None:
        p = self.panels
        try:
            config = dataclasses.replace(self.config, **p.config_changes())  # elevation, evaluator axes ... kept
        except VlmposeError as exc:
            self.notify("Reset failed", str(exc), error=True)
            return
        instruction = p.instruction.value.strip() or self.instruction
        session = engine_ops.new_session_dir(self.session_dir)

        def factory() -> Any:
            self.instruction, self.session_dir = instruction, session
            models = dict(self.engine.models) if self.engine is not None else None
            return engine_ops.create_engine(self.scene, instruction, self.model, session, config,
                                            api_base=self.api_base, scene_args=self.scene_args, models=models)

        self.worker.post("reset", factory=factory)

    def selected_index(self) -> int | None:
        with self._lock:
            if 0 <= self.selected < len(self.chain):
                return int(self.chain[self.selected].index)
            return None

    def _select_step(self, index: int) -> None:
        """Select step #index on the timeline (it must be on the current branch's chain)."""
        position = next((i for i, rec in enumerate(self.chain) if rec.index == index), None)
        if position is not None:
            self.selected = position
            self.panels.set_timeline(len(self.chain), position)
            self._show_selected()
        elif self.engine is not None and 0 <= index < len(self.engine.steps):
            branch = self.engine.steps[index].branch
            self.notify("Step on another branch", f"step #{index} is on branch {branch}; choose that branch in the "
                        "Timeline tab to see it", error=False)
        else:
            last = len(self.engine.steps) - 1 if self.engine is not None else -1
            self.notify("No such step", f"this session has steps #0 to #{last}; showing the last", error=True)

    def select(self, position: int) -> None:
        with self._lock:
            if not self.chain:
                return
            self.selected = int(np.clip(position, 0, len(self.chain) - 1))
            self._show_selected()

    def show_gizmo(self, on: bool) -> None:
        with self._lock:
            pose = self.current_target_pose() if on else None
            self.view.show_gizmo(pose)

    def _on_client_disconnect(self, client: Any) -> None:
        if not self._closed.is_set():  # a tab that looked through a camera closed: frusta back for the rest
            self.back_to_overview(None)

    def back_to_overview(self, client: Any) -> None:
        with self._lock:
            self.view.back_to_overview(client)

    def show_segmentation(self, on: bool) -> None:
        with self._lock:
            self.view.set_segmentation(on)

    def show_template(self, role: str) -> None:
        if self.engine is not None:
            self.panels.template.value = engine_ops.template_text(self.engine, role)

    def save_template(self, role: str, text: str, path: str) -> None:
        if not path.strip():
            self.notify("Save template", "type a file path in 'Save to file' first", error=True)
            return
        target = Path(path.strip()).expanduser()
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(text, encoding="utf-8")
        except OSError as exc:
            self.notify("Save template failed", f"{target}: {exc.strerror or exc}; choose another path", error=True)
            return
        self.notify("Template saved", f"{role} template written to {target}", error=False)

    def _on_gizmo_release(self, pose: np.ndarray) -> None:
        self.post("override_from_pose", pose=pose)

    # ---- events from the engine ------------------------------------------------------
    def _on_event(self, kind: str, data: Any) -> None:
        engine = data if kind == "engine" else self.engine
        if engine is not None and not engine.running:
            engine.pending()  # prepare (render) the next step outside the lock; the engine caches it
        with self._lock, self.server.atomic():
            if kind == "engine":
                first = self._engines == 0
                self._engines += 1
                self.engine = data
                self._clear_error()
                self._pending_key = None
                self.panels.export_md.content = ""
                if not first:
                    self._reset_note = f"New run: session folder `{self.session_dir}`"
                    self.notify("New session folder", f"Reset started a new run; it is saved in {self.session_dir} "
                                "(the previous run stays in its own folder)", error=False)
                if getattr(data.session, "repaired", None):
                    self.notify("Session repaired", data.session.repaired, error=False)
                self.view.sync_names()  # a reopened session may have renamed objects
                self.panels.set_objects(list(self.scene.names))
                self.last_rerun = None
                self.panels.show_config(data.config)
                self.view.set_target(*engine_ops.target_and_length(data))
                self._refresh_timeline(select_last=True)
                if first and self._open_at_step is not None:
                    self._select_step(self._open_at_step)
                note = "" if first else "\n\n_Reset started this new folder; the previous run stays in its own folder._"
                self.panels.session_md.content = f"**Session folder** (saved as it goes):\n\n`{self.session_dir}`{note}"
                self.show_template(self.panels.prompt_role.value)
                self._refresh_models()
                euler = bool(data.config.euler)
                self.panels.euler_angles.visible = euler
                self.panels.axis.visible = self.panels.angle.visible = not euler
            elif kind == "busy":
                self.last_error = None
                self.panels.set_busy(True, bool(data.get("auto")))
            elif kind == "idle":
                self.pausing = False
                self._refresh_override()
                self.panels.set_busy(False, bool(data.get("auto")))
            elif kind == "record":
                if data.error is None:
                    self._clear_error()  # a later step succeeded: the old error is over
                self._refresh_timeline()
            elif kind == "timeline":
                self._refresh_timeline()
                self._refresh_models()
            elif kind == "rerun":
                self.last_rerun = data
                self.panels.compare_md.content = engine_ops.compare_markdown(*data)
            elif kind == "waiting":
                self.panels.answer_json.value = engine_ops.answer_stub(self.engine)
                self.notify("Your turn", f"the {data.kind.replace('_', ' ')} step waits for a person: "
                            "answer it in the Override tab", error=False)
            elif kind == "done":
                pass  # the status line reads the result from the engine
            elif kind == "notice":
                body = engine_ops.people_text(data["body"]) if data.get("error") else data["body"]
                if data.get("error"):
                    self.last_error = f"{data['title']}: {body}"
                self.notify(data["title"], body, error=bool(data.get("error")))
            elif kind == "renamed":
                self.view.rename(*data)
                self.panels.set_objects(list(self.scene.names), data[1])
            elif kind == "export":
                self.panels.export_md.content = data
            elif kind == "download":
                self._send_download(*data)
            elif kind == "template":
                self.panels.template.value = data
            elif kind == "gizmo_action":
                self._fill_action(data)
            self._refresh_pending()
            self._refresh_status()
            self._refresh_controls()

    def _refresh_controls(self) -> None:
        """Buttons that cannot act now are disabled: Redo needs a step; Stop needs a step running or a run to end."""
        idle = self.busy is None
        self.panels.rewind.disabled = not idle or not self.chain
        self.panels.stop.disabled = idle and (not self.chain or self.done is not None)

    def _clear_error(self) -> None:
        self.last_error = None
        for toast in self._error_toasts:
            try:
                toast.remove()
            except Exception:  # noqa: BLE001 - the tab may be gone
                pass
        self._error_toasts = []

    def _send_download(self, client_id: Any, filename: str, content: bytes) -> None:
        """Send an exported file to the tab that asked for it (every tab when unknown)."""
        clients = self.server.get_clients()
        targets = [clients[client_id]] if client_id in clients else list(clients.values())
        for client in targets:
            client.send_file_download(filename, content, save_immediately=True)

    def _refresh_pending(self) -> None:
        """Show the inputs of the step waiting for a person (images, labels, prompt) in the Override tab."""
        pending = self.waiting
        key = None if pending is None else (str(self.engine.session_dir), pending.index, pending.kind,
                                            pending.branch, pending.prompt)
        if key == self._pending_key:
            return
        self._pending_key = key
        self.panels.show_pending(pending)

    def _refresh_timeline(self, *, select_last: bool = False) -> None:
        """Rebuild the timeline; the selection stays on the step the user chose.

        It follows the end only when a step is appended while the last step was selected (or
        on a new engine / another branch); otherwise the same step stays selected.
        """
        if self.engine is not None and self.engine.target != self.view.target:
            self.view.set_target(*engine_ops.target_and_length(self.engine))
        old_chain, old_sel = self.chain, self.selected
        self.chain = self.engine.chain() if self.engine is not None else []
        branch = engine_ops.current_branch(self.engine, self.chain)
        at_end = old_sel < 0 or old_sel >= len(old_chain) - 1
        if select_last or at_end or branch != self._shown_branch:
            self.selected = len(self.chain) - 1
        else:
            keep = old_chain[old_sel].index
            pos = next((i for i, r in enumerate(self.chain) if r.index == keep), None)
            self.selected = pos if pos is not None else len(self.chain) - 1
        self._shown_branch = branch
        branches = engine_ops.branches(self.engine)
        self.panels.set_branches(branches, branch)
        self.panels.set_timeline(len(self.chain), max(self.selected, 0))
        self.panels.totals_md.content = run_totals_markdown(self.chain)
        self._show_selected()

    def _show_selected(self) -> None:
        if not (0 <= self.selected < len(self.chain)):
            self.panels.show_entry(None)
            self.view.set_poses({})
            self.view.set_ghosts([])
            self.view.set_frusta([], [], None, key="none")
            self.panels.set_legend([])
            return
        rec = self.chain[self.selected]
        L = engine_ops.axis_length(self.engine)
        entry = EntryView(rec, self._images(rec), L)
        self.panels.show_entry(entry)
        target = rec.target or self.view.target
        pose = rec.pose_after or rec.pose_before
        poses = {target: np.asarray(pose, dtype=float)} if target and pose is not None else {}
        self.view.set_poses(poses)
        ghosts = []
        for r in self.chain[: self.selected + 1]:
            if r.kind == "propose":
                cand = engine_ops.candidate_pose(self.engine, r)
                if cand is not None:
                    ghosts.append((r.iteration - 1, cand))
        self.view.set_ghosts(ghosts)
        self.panels.set_legend([it for it, _ in ghosts])
        # frusta: the K views of this step, or for a proposal/apply those of the evaluation it acts on
        shown = entry
        if rec.kind in ("propose", "apply"):
            for prev in reversed(self.chain[: self.selected]):
                if prev.kind == "evaluate":
                    shown = EntryView(prev, self._images(prev), L)
                    break
        self.view.set_frusta([engine_ops.camera_from_dict(c) for c in shown.record.cameras], shown.images,
                             shown.supporting, key=(str(self.engine.session_dir), shown.record.index,
                                                    json.dumps(to_wire(shown.record.answer), sort_keys=True)))

    def _images(self, rec: Any) -> list:
        key = (str(self.engine.session_dir), int(rec.index))
        if key not in self._image_cache:
            if len(self._image_cache) > 64:
                self._image_cache.clear()
            self._image_cache[key] = engine_ops.step_images(self.engine, rec)
        return self._image_cache[key]

    def _fill_action(self, action: Any) -> None:
        """Show a (typed) proposer action in the Override tab's fields."""
        p = self.panels
        p.t_hat.value = tuple(float(x) for x in action.translation)
        if isinstance(action, EulerProposal):
            p.euler_angles.value = tuple(float(x) for x in action.rotation)
        else:
            p.axis.value, p.angle.value = action.dominant_rotation_axis, float(action.angle)

    def current_target_pose(self) -> np.ndarray | None:
        if self.engine is None:
            return None
        return engine_ops.current_target_pose(self.engine)

    def _refresh_override(self) -> None:
        if self.engine is None:
            return
        info = engine_ops.override_state(self.engine)
        p = self.panels
        p.apply_override.disabled = not info["action"] or self.busy is not None
        p.apply_verdict.disabled = not info["verdict"] or self.busy is not None
        p.override_md.content = info["text"]
        p.send_answer.disabled = not info.get("person") or self.busy is not None
        ans = info.get("answer")
        if is_action(ans):
            self._fill_action(ans)
        elif isinstance(ans, Evaluation):
            p.verdict.value, p.verdict_view.value = ans.faithfulness, ans.image_number
        if p.drag.value:
            self.view.show_gizmo(self.current_target_pose())

    def _refresh_models(self) -> None:
        """The Model table and the "Model:" header, both from the engine's models in use now."""
        if self.engine is not None:
            self.panels.models_md.content = engine_ops.models_markdown(self.engine)
            names = sorted({spec["model"] for spec in self.engine.models.values()})
            if names == [self.model] and f"**{self.model}**" in (self.model_note or ""):
                text = self.model_note  # the start-up note (it says why this model) is still true
            elif len(names) == 1:
                text = f"Model: **{names[0]}** (change it in the Model tab)"
            else:
                text = "Models: " + ", ".join(f"**{n}**" for n in names) + " (per role; see the Model tab)"
            self.panels.model_note.content = text

    # ---- status line -----------------------------------------------------------------
    def _refresh_status(self, frame: int = 0) -> None:
        if self.busy is not None:
            elapsed = time.time() - self.busy["started"]
            model = f" with `{self.busy['model']}`" if self.busy.get("model") else ""
            text = f"{SPINNER[frame % len(SPINNER)]} **Running {self.busy['what']}**{model} — {elapsed:.0f} s"
            if self.pausing:
                text += ("\n\n⏸ **Pausing**: the run pauses when this step finishes (a large model may take a "
                         "minute); press **Stop** to abandon the call now")
            elif self.busy.get("auto"):
                text += " (auto-run: Pause waits for this step; Stop abandons it)"
            else:
                text += " (Stop abandons it)"
        elif (waiting := self.waiting) is not None:
            text = f"**Waiting for you**: answer the {waiting.kind.replace('_', ' ')} step in the Override tab"
        elif (done := self.done) is not None:
            st = done.get("status")
            text = f"■ **Finished: {st}** after {done.get('iterations', 0)} action(s)"
            if done.get("error") and not (self.busy is None and self.last_error):
                text += f" — {engine_ops.people_text(done['error'])}"  # else the Error line says it once
            if st == "stopped":
                text += " (press Step or Run to continue it)"
        elif self.engine is None:
            text = "**Not running** — see the error below"
        else:
            text = f"● **Ready** — {len(self.chain)} step(s); press Step or Run"
        if self.busy is None and self.last_error:
            text += f"\n\n**Error: {self.last_error}**"
        if self.engine is not None:
            text += f"\n\nInstruction: *{self.engine.instruction}*"
        if self._reset_note:
            text += f"\n\n{self._reset_note}"
        self.panels.status.content = text

    def _tick(self) -> None:
        for frame in itertools.count():
            if self._closed.wait(0.25):
                return
            with self._lock:
                if self.busy is not None:
                    self._refresh_status(frame)

    def notify(self, title: str, body: str, *, error: bool) -> None:
        """A notification on every open tab (errors stay until closed, or until the error is over)."""
        for client in self.server.get_clients().values():
            handle = client.add_notification(title, body, color="red" if error else "blue",
                                             auto_close_seconds=None if error else 6.0)
            if error:
                self._error_toasts.append(handle)
