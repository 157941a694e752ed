"""One browser tab (one viser client): its own panel, 3D view, selected step, viewed branch and drafts.

The tab keeps only what belongs to it: the step id it shows, the branch it views (None: the one
the run continues), and keys of what it last drew (so a refresh resends only what changed). The
rest is read from the engine and the app's view state (:class:`.view_state.AppView`, read once per
redraw) on every refresh (:meth:`Tab.refresh`), never copied. A command posted from a tab carries the
values that tab's own fields show; :meth:`Tab.on_event` is the tab's own reaction to the worker's
notices (:mod:`.events`).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from vlmpose_core.engine.answers import EulerProposal, Evaluation, is_action, to_wire
from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.camera import Camera

from . import commands as cmd
from .diffs import compare_diff_html, compare_markdown
from .events import Event, Renamed, RerunCompared, Succeeded
from .model_view import routing_suggestion
from .override_view import answer_stub, override_state
from .panels import Panels
from .scene_view import SceneView
from .state import (
    EntryView,
    branch_tree_html,
    filter_steps,
    notes_by_step,
    proposal_ghost,
    run_totals_markdown,
    step_list_html,
)
from .truth_panel import truth_html
from .view_state import AppView

HOTKEYS: tuple[tuple[str, str, str], ...] = (
    ("Step once", "N", "Run exactly one step"),
    ("Run / Pause", "R", "Run until the loop ends, or pause a run after its step in flight"),
    ("Next step", "J", "Select the next step on the timeline"),
    ("Previous step", "K", "Select the previous step on the timeline"),
    ("Overview camera", "B", "Back to the default camera and the frusta"),
    ("First wrong step", "X", "Select the first evaluation whose verdict the geometry contradicts (✗)"),
)
"""Command-palette entries (label, hotkey, description); labels differ from the panel's buttons. No key is one
of :data:`CAMERA_KEYS`."""
CAMERA_KEYS = frozenset("WASDQE")
"""Letters viser's page moves its camera with while they are held (and the arrow keys): a hotkey among them
would move the camera too."""
FOLLOW_AT_ONCE = (cmd.Step, cmd.Run)
"""Commands after which the tab shows the branch the run continues at once (the run moves there)."""
FOLLOW_ON_SUCCESS = (cmd.Rewind, cmd.Rerun, cmd.SendAnswer, cmd.OverrideAction, cmd.OverrideVerdict)
"""Commands after which the tab shows the branch the run continues, once the command went through."""
MAX_GHOSTS = 12
"""Ghosts drawn per tab: the candidate poses of the latest iterations up to the selected step."""


class Tab:
    """A viser client's page; ``app`` is the shared :class:`.server.ViewerApp` (engine, worker, lock)."""

    def __init__(self, app: Any, client: Any) -> None:
        self.app, self.client = app, client
        self.selected: int | None = None  # step id shown (None: the last of the chain)
        self.follow_end = True  # the selection moves to a step appended at the end
        self.viewed_branch: int | None = None  # None: the branch the run continues
        self._moves = 0  # the person's selections and branch choices so far (a command's follow must not undo one)
        self._moves_at_post = 0  # ... when the last command that follows the run on success was posted
        self._engine_seen: Any = None
        self._override_key: Any = None  # what the override form was last filled from
        self._pending_key: Any = None
        self._images_key: Any = None
        self._tree_key: Any = None
        self.drawn_version = -1  # the app's version this tab last drew
        self.redraws = 0  # redraws so far (each from one view state)
        scene = app.scene
        self.view = SceneView(client.scene, scene, client, capped=app.capped)
        self.view.on_gizmo_move = self._on_gizmo_move
        self.panels = Panels(
            client.gui,
            self,
            model=app.model,
            model_note=app.model_note,
            instruction=app.instruction,
            config=app.config,
            names=list(scene.names),
            has_points=any(o.kind == "points" for o in scene.objects),
            capped=app.capped,
        )
        self.view.on_look_change = lambda on: setattr(self.panels.overview, "visible", on)
        from .compare import ComparePanel

        self.compare = ComparePanel(self)
        self.commands = {}
        for label, key, description in HOTKEYS:
            command = client.gui.add_command(label, hotkey=key, description=description)  # the palette shows the key
            command.on_trigger(self._hotkey(label))
            self.commands[label] = command

    # ---- what the tab shows -----------------------------------------------------------
    @property
    def engine(self) -> Any:
        return self.app.engine

    def config(self) -> Any:
        """The loop settings of the engine in use (``euler``: the override form takes Euler angles)."""
        return self.app.config

    def shown_branch(self) -> int:
        """The branch this tab views: its own choice while that branch exists, else the run's."""
        engine = self.engine
        if engine is None:
            return 0
        if self.viewed_branch is not None and 0 <= self.viewed_branch < len(engine.branches):
            return self.viewed_branch
        return int(engine.branch)

    def chain(self) -> list[Any]:
        """The records of the branch shown, root first (the engine's chain, derived each time)."""
        engine = self.engine
        if engine is None:
            return []
        branch = self.shown_branch()
        if branch == int(engine.branch):
            return engine.chain()
        return engine.chain(head=engine.branch_heads().get(branch))

    def _selected_position(self, chain: list[Any]) -> int:
        """Position in ``chain`` of the selected step (the last when it follows the end or is not there)."""
        if not chain:
            return -1
        if not self.follow_end and self.selected is not None:
            for pos, rec in enumerate(chain):
                if rec.index == self.selected:
                    return pos
        return len(chain) - 1

    # ---- selection (from this tab's controls) -------------------------------------------
    def select_position(self, position: int) -> None:
        with self.app.lock:
            chain = self.chain()
            if chain:
                pos = int(np.clip(position, 0, len(chain) - 1))
                self._select(chain, pos)

    def select_nearest(self, index: int) -> None:
        """The slider moved to step id ``index``: show the chain's step nearest to it (the chain skips the
        ids of other branches)."""
        with self.app.lock:
            chain = self.chain()
            if chain:
                self._select(chain, int(np.argmin([abs(int(rec.index) - index) for rec in chain])))

    def select_step(self, index: int) -> None:
        """Show step #index; a step on another branch shows that branch."""
        with self.app.lock:
            engine = self.engine
            if engine is None:
                return
            steps = engine.records()
            if not 0 <= index < len(steps):
                if steps:
                    self.notify("No such step", f"this session has steps #0 to #{len(steps) - 1}", error=True)
                self.refresh()
                return
            chain = self.chain()
            if all(rec.index != index for rec in chain):
                self.viewed_branch = int(steps[index].branch)
                chain = self.chain()
            pos = next((p for p, rec in enumerate(chain) if rec.index == index), None)
            if pos is not None:
                self._select(chain, pos)

    def _select(self, chain: list[Any], pos: int) -> None:
        self._moves += 1
        self.selected = int(chain[pos].index)
        self.follow_end = pos == len(chain) - 1
        self.refresh()

    def step_by(self, delta: int) -> None:
        with self.app.lock:
            chain = self.chain()
            if chain:
                self.select_position(self._selected_position(chain) + delta)

    def view_branch(self, branch: int) -> None:
        """View ``branch`` in this tab (the run goes on where it was; Continue this branch moves it)."""
        with self.app.lock:
            if branch == self.shown_branch():
                return
            self._moves += 1
            self.viewed_branch = int(branch)
            self.selected, self.follow_end = None, True
            self.refresh()

    # ---- commands (each carries the values this tab shows) -------------------------------
    def post(self, command: cmd.Command, /) -> None:
        """Post a command of this tab (a loop control too: Step, Run, Pause, Stop, Reset)."""
        if isinstance(command, FOLLOW_AT_ONCE):
            with self.app.lock:  # the tab follows the run it drives
                self._follow_run()
        elif isinstance(command, FOLLOW_ON_SUCCESS):
            self._moves_at_post = self._moves
        self.app.post(command, origin=self)

    def _follow_run(self) -> None:
        self.viewed_branch, self.follow_end = None, True

    def notify(self, title: str, body: str, *, error: bool = False) -> Any:
        """A notification on this tab only; its handle (None when the tab has closed)."""
        try:
            return self.client.add_notification(
                title, body, color="red" if error else "blue", auto_close_seconds=None if error else 6.0
            )
        except Exception:  # noqa: BLE001 - the tab may have closed
            return None

    def _hotkey(self, label: str):
        def run(_event: Any) -> None:
            if label == "Step once":
                self.post(cmd.Step())
            elif label == "Run / Pause":
                busy = self.app.busy
                running = self.app.worker.auto or (busy is not None and busy.get("auto"))
                self.post(cmd.Pause() if running else cmd.Run())
            elif label == "Next step":
                self.step_by(+1)
            elif label == "Previous step":
                self.step_by(-1)
            elif label == "First wrong step":
                self.select_first_wrong()
            else:
                self.back_to_overview()

        return run

    def truth_of(self, rec: Any) -> Any:
        """The truth of the scene step ``rec`` saw (recorded, or computed for an older step)."""
        return self.engine.step_truth(rec) if self.engine is not None else None

    def select_first_wrong(self) -> None:
        """Show the first step with a wrong verdict: on the branch shown, else anywhere in the session."""
        from .truth_panel import first_wrong

        with self.app.lock:
            if self.engine is None:
                return
            found = first_wrong(self.chain(), self.truth_of) or first_wrong(self.engine.records(), self.truth_of)
            if found is None:
                self.notify("First wrong step", "no verdict in this session contradicts the geometry")
                return
            self.select_step(int(found.index))

    def back_to_overview(self) -> None:
        with self.app.lock:
            self.view.back_to_overview()

    def show_segmentation(self, on: bool) -> None:
        with self.app.lock:
            self.view.set_segmentation(on)

    def show_shadows(self, on: bool) -> None:
        with self.app.lock:
            self.view.set_shadows(on)

    def show_template(self, role: str) -> None:
        if self.engine is not None:
            self.panels.template.value = self.engine.template(role)

    def save_template(self, role: str, text: str, path: str) -> None:
        self.app.save_template(self, role, text, path)

    # ---- the gizmo: fills this tab's form and previews; never applies --------------------
    def show_gizmo(self, on: bool) -> None:
        with self.app.lock:
            self.view.show_gizmo(self.engine.pose if on and self.engine else None)
            if on:
                self.preview_override()

    def _on_gizmo_move(self, pose: np.ndarray, phase: str) -> None:
        with self.app.lock:
            engine = self.engine
            if engine is None or engine.target is None or engine.pose is None:
                return
            try:
                action = engine.action_to(pose, reasoning="dragged by a person in the viewer")
            except VlmposeError as exc:
                self.notify("Drag", str(exc), error=True)
                return
            self._fill_action(action, digits=4)
            self.view.show_preview(pose)
            if phase == "end":
                self.panels.override_md.content = (
                    "**Dragged:** the fields now hold the move you dragged (the white copy shows it). Nothing is "
                    "applied until you press **Override action**."
                )

    def preview_override(self) -> None:
        """Show the pose the override fields would give the target as a white translucent copy (while the
        gizmo is on)."""
        with self.app.lock:
            engine = self.engine
            if engine is None or engine.target is None or engine.pose is None or not self.panels.drag.value:
                self.view.show_preview(None)
                return
            try:
                action = self.override_action()
            except (VlmposeError, ValueError):
                return
            self.view.show_preview(engine.pose_after(engine.target, engine.pose, action))

    def override_action(self) -> Any:
        """The proposer action this tab's override fields hold (typed, exactly as shown)."""
        p = self.panels
        return cmd.person_action(
            self.engine, translation=p.t_hat.value, axis=p.axis.value, angle=p.angle.value, euler=p.euler_angles.value
        )

    def _fill_action(self, action: Any, digits: int | None = None) -> None:
        """Show a (typed) proposer action in this tab's override fields (``digits``: rounded, for a drag)."""
        p = self.panels
        r = (lambda x: float(x)) if digits is None else (lambda x: round(float(x), digits))  # noqa: E731
        p.t_hat.value = tuple(r(x) for x in action.translation)
        if isinstance(action, EulerProposal):
            p.euler_angles.value = tuple(r(x) for x in action.rotation)
        else:
            p.axis.value, p.angle.value = action.dominant_rotation_axis, r(action.angle)

    # ---- refresh from the engine --------------------------------------------------------
    def on_event(self, event: Event) -> None:
        """Tab-only reactions to a notice of the worker (the rest is :meth:`refresh`, once per ``Changed``)."""
        match event:
            case Succeeded(command=cmd.AddNote(), origin=origin) if origin is self:
                self.panels.note_text.value = ""  # the note is in the list now; the box is ready for the next
            case Succeeded(command=cmd.ResetTemplate(role=role), origin=origin) if origin is self:
                self.panels.template.value = self.engine.template(role)
            case Succeeded(command=command, origin=origin) if origin is self and isinstance(command, FOLLOW_ON_SUCCESS):
                if self._moves == self._moves_at_post:  # a step or branch chosen since the command stays chosen
                    self._follow_run()  # a failed command leaves the selection where it was
            case Renamed(old=old, new=new):
                self.view.scene = self.app.scene  # the engine's scene under the new name (a copy)
                self.view.rename(old, new)
                self.panels.set_objects(list(self.app.scene.names), new)
            case RerunCompared(old=old, new=new):
                self.panels.compare_md.content = compare_markdown(old, new)
                self.panels.compare_diff.content = compare_diff_html(old, new)

    def refresh(self, state: AppView | None = None) -> None:
        """Draw what the engine says now, from ``state`` (the app's view state of this redraw; None: read now);
        parts that did not change are not sent again.

        The panel goes first, as a batch of GUI updates only, which the page applies at once; the 3D
        view follows in a batch of its own, which the page applies in its next WebGL frame. Sent as one
        batch, the new step's text would wait for that frame (hundreds of ms where WebGL is drawn on
        the CPU)."""
        p = self.panels
        state = state if state is not None else self.app.view_state()
        engine = state.engine
        self.drawn_version = state.version
        self.redraws += 1
        with self.client.atomic():
            if engine is not None and engine is not self._engine_seen:
                self._new_engine(engine)
            chain = self.chain()
            pos = self._selected_position(chain)
            if pos >= 0:
                self.selected = int(chain[pos].index)
            ids = [int(rec.index) for rec in chain]
            p.set_timeline(ids, max(pos, 0))
            current = int(engine.branch) if engine is not None else 0
            shown = self.shown_branch()
            p.set_branches([b.branch for b in engine.branches] if engine is not None else [0], shown, current)
            p.step_list.content = self._step_list(chain, pos)
            self._refresh_tree(engine, shown, current)
            p.totals_md.content = run_totals_markdown(chain)
            p.plots.update(chain)
            self.compare.update(chain)
            p.link_md.content = self._link_markdown(pos >= 0)
            selected = self._show_selected(chain, pos)
            self._refresh_override(state)
            self._refresh_pending(state)
            self._refresh_controls(state, chain)
            self.refresh_status(state)
        self.app.let_batch_go(self.client)
        with self.client.atomic():
            self._draw_selected(chain, pos, selected)
        self.app.let_batch_go(self.client)  # nor does a later redraw's panel wait with this

    def _step_list(self, chain: list[Any], pos: int) -> str:
        """The step list: the chain shown, or the steps of the whole session this tab's filter finds."""
        chosen = self.panels.step_filter()
        selected = self.selected if pos >= 0 else None
        notes = notes_by_step(self.engine) if self.engine is not None else {}
        truth_of = self.truth_of
        if chosen is None or self.engine is None:
            return step_list_html(chain, selected, notes=notes, truth_of=truth_of)
        records = self.engine.records()
        return step_list_html(
            filter_steps(records, *chosen, notes=notes, truth_of=truth_of),
            selected,
            found_of=len(records),
            notes=notes,
            truth_of=truth_of,
        )

    def refresh_status(self, state: AppView | None = None, frame: int = 0) -> None:
        """The status line (and the live answer) from ``state`` (None: read now)."""
        state = state if state is not None else self.app.view_state()
        text = state.status_text(frame)
        engine = state.engine
        if engine is not None and self.shown_branch() != int(engine.branch):
            text += (
                f"\n\nThis tab shows branch **{self.shown_branch()}**; Step and Run continue branch "
                f"**{engine.branch}** (press **Continue this branch** to go on from the one shown)."
            )
        self.panels.status.content = text
        self.panels.live.show(state.busy)

    def _new_engine(self, engine: Any) -> None:
        app, p = self.app, self.panels
        first_engine = self._engine_seen is None and app.engines == 1
        self._engine_seen = engine
        self.viewed_branch, self.selected, self.follow_end = None, None, True
        self._override_key = self._pending_key = self._images_key = self._tree_key = None
        self.view.scene = engine.scene  # under the names the engine's session uses
        self.view.sync_names()
        p.set_objects(list(app.scene.names))
        p.show_config(engine.config)
        p.suggest_model(routing_suggestion(engine))
        self.view.set_target(engine.target, engine.axis_length)
        self.show_template(p.prompt_role.value)
        euler = bool(engine.config.euler)
        p.euler_angles.visible = euler
        p.axis.visible = p.angle.visible = not euler
        p.compare_md.content = p.compare_diff.content = ""
        if first_engine and app.open_at_step is not None:
            steps = engine.records()
            if 0 <= app.open_at_step < len(steps):
                self.viewed_branch = int(steps[app.open_at_step].branch)
                self.selected, self.follow_end = int(app.open_at_step), False
            else:
                self.notify(
                    "No such step", f"this session has steps #0 to #{len(steps) - 1}; showing the last", error=True
                )

    def _refresh_tree(self, engine: Any, shown: int, current: int) -> None:
        if engine is None:
            return
        key = (id(engine), len(engine.steps), len(engine.branches), shown, current)
        if key != self._tree_key:
            self._tree_key = key
            self.panels.branch_tree.content = branch_tree_html(engine.records(), engine.branches, shown, current)

    def _link_markdown(self, any_selected: bool) -> str:
        """The command line that opens this session at the selected step."""
        engine = self.engine
        if not any_selected or engine is None or engine.session_dir is None:
            return ""
        return f"Open this step again later:\n\n`vlmpose-viewer --session {engine.session_dir} --step {self.selected}`"

    def _show_selected(self, chain: list[Any], pos: int) -> tuple[Any, list] | None:
        """The panel's part of showing the selected step (its text, images and the ghosts' legend); returns
        what the 3D view draws of it (:meth:`_draw_selected`): (its entry, its ghosts), None for no step."""
        p, engine = self.panels, self.engine
        if pos < 0:
            p.show_entry(None)
            p.truth_html.content = ""
            self._images_key = None
            p.set_legend([])
            return None
        rec = chain[pos]
        images_key = (str(engine.session_dir), int(rec.index))
        entry = EntryView(
            rec,
            self.app.images(rec),
            engine.axis_length,
            source=images_key,
            notes=notes_by_step(engine).get(int(rec.index), []),
        )
        p.show_entry(entry, images=images_key != self._images_key)
        p.truth_html.content = truth_html(rec, self.truth_of(rec))
        self._images_key = images_key
        ghosts = [g for r in chain[: pos + 1] if (g := proposal_ghost(r, self.app.candidate_pose))]
        ghosts = ghosts[-MAX_GHOSTS:]
        p.set_legend([it for it, _ in ghosts])
        return entry, ghosts

    def _draw_selected(self, chain: list[Any], pos: int, selected: tuple[Any, list] | None) -> None:
        """The 3D view's part: the target at the step's pose, the ghosts, and the frusta of the step's views
        (for a proposal or an apply, those of the evaluation it acts on)."""
        view, engine = self.view, self.engine
        if engine is not None and engine.target != view.target:
            view.set_target(engine.target, engine.axis_length)
        if selected is None:
            view.set_poses({})
            view.set_ghosts([])
            view.set_frusta([], [], None, key="none")
            return
        entry, ghosts = selected
        rec = entry.record
        target = rec.target or view.target
        pose = rec.pose_after or rec.pose_before
        view.set_poses({target: np.asarray(pose, dtype=float)} if target and pose is not None else {})
        view.set_ghosts(ghosts)
        shown = entry
        if rec.kind in ("propose", "apply"):
            for prev in reversed(chain[:pos]):
                if prev.kind == "evaluate":
                    shown = EntryView(
                        prev,
                        self.app.images(prev),
                        entry.axis_length,
                        source=(str(engine.session_dir), int(prev.index)),
                    )
                    break
        view.set_frusta(
            [Camera.from_json(c) for c in shown.record.cameras],
            shown.images,
            shown.supporting,
            key=(str(engine.session_dir), shown.record.index, json.dumps(to_wire(shown.record.answer), sort_keys=True)),
            image_keys=[shown.image_key(k) for k in range(len(shown.images))],
        )

    def _refresh_override(self, state: AppView) -> None:
        """Enable the override buttons; fill the fields only when there is a new answer to edit.

        The fields are this tab's draft: a refresh (another tab's command, a model change, a
        finished step elsewhere) never overwrites what was typed; only a new proposal or verdict
        to override (or a drag in this tab) refills them.
        """
        engine, p = self.engine, self.panels
        if engine is None:
            return
        info = override_state(engine)
        idle = state.idle
        p.apply_override.disabled = not info["action"] or not idle
        p.apply_verdict.disabled = not info["verdict"] or not idle
        p.send_answer.disabled = not info.get("person") or not idle
        key = (id(engine), engine.branch, engine.head, info["action"], info["verdict"], bool(info.get("person")))
        if key == self._override_key:
            return
        self._override_key = key
        p.override_md.content = info["text"]
        ans = info.get("answer")
        if is_action(ans):
            self._fill_action(ans)
        elif isinstance(ans, Evaluation):
            p.verdict.value, p.verdict_view.value = ans.faithfulness, ans.image_number
        if p.drag.value:
            self.view.show_gizmo(engine.pose)
            self.preview_override()

    def _refresh_pending(self, state: AppView) -> None:
        """The inputs of the step waiting for a person (images, labels, prompt) and an answer skeleton."""
        pending, engine = state.waiting, state.engine
        key = (
            None
            if pending is None
            else (str(engine.session_dir), pending.index, pending.kind, pending.branch, pending.prompt)
        )
        if key == self._pending_key:
            return
        self._pending_key = key
        self.panels.show_pending(pending)
        if pending is not None:
            self.panels.answer_json.value = answer_stub(engine)

    def _refresh_controls(self, state: AppView, chain: list[Any]) -> None:
        """Buttons that cannot act now are disabled: Redo needs a step; Stop needs a step running or an auto-run."""
        p, engine = self.panels, state.engine
        p.set_busy(not state.idle, state.auto)  # Pause acts while an auto-run goes on
        idle = state.idle
        p.rewind.disabled = not idle or not chain
        no_engine = engine is None
        p.step.disabled = p.run.disabled = not idle or no_engine  # Reset makes an engine; nothing to step yet
        p.rename.disabled = not idle or no_engine or bool(engine.records())  # before the first step only
        p.stop.disabled = idle and not state.auto  # Stop ends a step in flight or an auto-run, nothing else
        p.checkout.disabled = p.checkout.disabled or not idle
        if state.read_only is not None:  # another process writes the session: nothing here may change it
            p.set_read_only()
        p.export_md.content = state.export_note
        p.session_md.content = state.session_markdown()
        p.models_md.content = state.models_markdown
        if engine is not None:
            p.show_model_in_use(engine.models)
        p.model_note.content = state.model_header()

    def close(self) -> None:
        """The tab closed: nothing to send any more (its nodes and handles went with its client); its lab run stops."""
        self.view.on_gizmo_move = None
        self.panels.lab.close()
