"""One tab's GUI panel: status, run controls, timeline, run setup, model, override, prompts, prompt lab,
objects, export.

Built on one client's GUI API (``client.gui``), so every browser tab has its own drafts and
selection. Every control callback only posts a command (``controller.post``, the tab, which
adds the values this panel shows) or changes what this tab displays; nothing here waits on a
model call. Labels are unique on the page so people (and the protocol tests) can find each
control by its label.
"""

from __future__ import annotations

import asyncio
import collections
import traceback
from typing import Any, Callable

import numpy as np

from vlmpose_core.engine.events import NOTE_SCORES
from vlmpose_core.engine.config import LOOP_BOUNDS
from vlmpose_core.engine.vocab import PRESETS

from . import commands as cmd
from .lab_panel import LabPanel
from .call_record import RequestView
from .live_call import LiveAnswer
from .plots import PlotsPanel
from .state import MODEL_PRESETS, ROLE_CHOICES, SHOW_CHOICES, TEMPLATE_CHOICES, EntryView, wrapped_text

NOTE_SCORE_CHOICES = ("no score", *(str(n) for n in range(NOTE_SCORES[0], NOTE_SCORES[1] + 1)))
"""The note's Score dropdown: none, or a whole number of ``events.NOTE_SCORES``."""
SUPPORT_VIEW_MAX_PX = 512
THUMB_MAX_PX = 160
MAX_THUMBS = 12


class Panels:
    """Handles of every GUI element; ``controller`` receives the user's commands."""

    def __init__(
        self,
        gui: Any,
        controller: Any,
        *,
        model: str,
        model_note: str,
        instruction: str,
        config: Any,
        names: list[str],
        has_points: bool,
        capped: Any = None,
    ) -> None:
        from .scene_view import CappedImages

        self.gui = gui
        self.c = controller
        self.capped = capped or CappedImages()  # shrunk images, made once per (image, size)
        self._moves: collections.deque = collections.deque()  # a person's changes not yet acted on, oldest first
        gui.configure_theme(control_width="large")
        self.status = gui.add_markdown("**Starting…**")
        self.progress = gui.add_progress_bar(100.0, animated=True, visible=False)
        self.model_note = gui.add_markdown(model_note)
        self.overview = gui.add_button(
            "Back to overview", visible=False, hint="Leave the camera view: the default view and the frusta come back"
        )
        self.overview.on_click(lambda _e: self.c.back_to_overview())
        with gui.add_folder("Controls"):
            self.run = gui.add_button("Run", hint="Run until the loop ends (faithful, max iterations, stop)")
            self.pause = gui.add_button(
                "Pause",
                hint="Pause after the current step (a model call in flight finishes first; Stop abandons it)",
                disabled=True,
            )
            self.step = gui.add_button("Step", hint="Run exactly one step")
            self.stop = gui.add_button(
                "Stop",
                hint="Stop now: a model call in flight is abandoned (the session "
                "keeps every finished step; Step or Run continues)",
            )
            self.reset = gui.add_button("Reset", hint="Start a new run with the settings in 'Run setup'")
        for button, control in (
            (self.run, cmd.Run()),
            (self.pause, cmd.Pause()),
            (self.step, cmd.Step()),
            (self.stop, cmd.Stop()),
            (self.reset, cmd.Reset()),
        ):
            button.on_click(self._post(control))

        tabs = self.tabs = gui.add_tab_group()  # a tab may add its own (compare.ComparePanel)
        self.timeline_tab = tabs.add_tab("Timeline")  # the slider is rebuilt into it when its marks change
        with self.timeline_tab:
            self.timeline = gui.add_slider("Timeline step", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.goto = gui.add_number(
                "Go to step #",
                0,
                min=0,
                step=1,
                hint="A step id (#N) of any branch; that branch is shown (J / K: next / previous)",
            )
            self.show_steps = gui.add_dropdown(
                "Show steps",
                SHOW_CHOICES,
                initial_value=SHOW_CHOICES[0],
                hint="all steps of the branch shown, or the steps of every branch "
                "that failed, that a person answered or overrode, whose "
                "verdict changed or whose verdict the geometry contradicts",
            )
            self.search_steps = gui.add_text(
                "Search steps",
                "",
                hint="words of the answer, raw text or error; "
                "role:evaluator, model:gpt, prompt:VERSION, kind:propose, branch:1",
            )
            self.step_list = gui.add_html("")
            self.branch = gui.add_dropdown(
                "Branch",
                ["0"],
                initial_value="0",
                hint="The branch this tab shows (the run goes on where the status says)",
            )
            self.checkout = gui.add_button(
                "Continue this branch", hint="Make the branch shown here the one Step and Run continue", disabled=True
            )
            self.branch_tree = gui.add_html("")
            self.totals_md = gui.add_markdown("")
            self.entry_md = gui.add_markdown("_No steps yet: press **Step** or **Run**._")
            with gui.add_folder("Truth of this step"):  # truth_panel.truth_html: the verdict beside the geometry
                self.truth_html = gui.add_html("")
            self.legend = gui.add_html("")
            self.support_img = gui.add_image(
                np.full((8, 8, 3), 240, np.uint8), label="Supporting view", format="jpeg", visible=False
            )
            self.rationale = gui.add_markdown("")
            with gui.add_folder("All views", expand_by_default=False):
                self.thumbs = [
                    gui.add_image(
                        np.full((8, 8, 3), 240, np.uint8), label=f"View {k + 1}", format="jpeg", visible=False
                    )
                    for k in range(MAX_THUMBS)
                ]
            self.rewind = gui.add_button(
                "Redo from this step",
                hint="Go back to just before the selected step "
                "and continue from there as a new branch (the old branch stays)",
            )
            with gui.add_folder("Note on this step", expand_by_default=False):
                self.note_text = gui.add_text(
                    "Note", "", multiline=True, hint="your comment on the selected step (kept in the session)"
                )
                self.note_score = gui.add_dropdown(
                    "Score",
                    NOTE_SCORE_CHOICES,
                    initial_value=NOTE_SCORE_CHOICES[0],
                    hint="1: the step got it wrong … 5: right",
                )
                self.add_note = gui.add_button(
                    "Add note",
                    hint="Keep the note (and score) with the selected step: "
                    "the step list, the search and the exported recording show it",
                )
            self.link_md = gui.add_markdown("")
        self._timeline_marks: tuple[tuple[int, str], ...] | None = None
        self._on_timeline_move = self._in_order(lambda value: self.c.select_nearest(int(value)))
        self.timeline.on_update(self._on_timeline_move)
        self.goto.on_update(self._in_order(lambda value: self.c.select_step(int(value))))
        for handle in (self.show_steps, self.search_steps):
            handle.on_update(self._in_order(lambda _value: self.c.refresh()))
        self.branch.on_update(self._in_order(lambda value: self.c.view_branch(int(value))))
        self.checkout.on_click(lambda _e: self.c.post(cmd.SwitchBranch(int(self.branch.value))))
        self.rewind.on_click(lambda _e: self.c.post(cmd.Rewind(self.c.selected)))
        self.add_note.on_click(
            lambda _e: self.c.post(
                cmd.AddNote(
                    self.c.selected,
                    self.note_text.value,
                    None if self.note_score.value == NOTE_SCORE_CHOICES[0] else int(self.note_score.value),
                )
            )
        )

        with tabs.add_tab("Plots"):
            gui.add_markdown("Per iteration, for the branch shown in the Timeline tab.")
            self.plots = PlotsPanel(gui)
        with tabs.add_tab("Run setup"):
            self.instruction = gui.add_text("Instruction", instruction, multiline=True)

            def bounded(label: str, name: str, step: int):  # the bounds vlmpose run and session headers have
                low, high = LOOP_BOUNDS[name]
                return gui.add_number(label, int(getattr(config, name)), min=low, max=high, step=step)

            self.max_iter = bounded("Max iterations", "max_iterations", 1)
            self.views = bounded("Views", "views", 1)
            self.size = bounded("Image size", "size", 32)
            self.multiview = gui.add_checkbox("Multi-view", bool(config.multiview))
            self.axes = gui.add_checkbox("Coordinate overlay", bool(config.axes))
            self.euler = gui.add_checkbox("Euler rotation", bool(config.euler))
            self.memory = gui.add_checkbox("Context memory", bool(config.memory))
            self.view_preset = gui.add_dropdown(
                "What the model sees",
                PRESETS,
                initial_value=config.preset,
                hint="paper: the paper's images and wording; default: views that "
                "name their side, one unit, readable arrows",
            )
            self.top_view = gui.add_checkbox(
                "Top-down view",
                bool(config.top_view),
                hint="one more image looking straight down (not with the paper preset)",
            )
            gui.add_markdown("_These settings apply to the next run: press **Reset**._")

        with tabs.add_tab("Model"):
            self.models_md = gui.add_markdown("")
            self.role = gui.add_dropdown("Role", ROLE_CHOICES, initial_value="all roles")
            self.preset = gui.add_dropdown(
                "Preset", MODEL_PRESETS, initial_value=model if model in MODEL_PRESETS else MODEL_PRESETS[0]
            )
            self.model_name = gui.add_text("Model name", model, hint="litellm name, or heuristic / human / replay:DIR")
            self.api_base = gui.add_text("API base", "", hint="e.g. http://127.0.0.1:1234/v1 for a local server")
            self.apply_model = gui.add_button("Use this model", hint="Takes effect at the next step")
        self.preset.on_update(self._in_order(lambda value: setattr(self.model_name, "value", value)))
        self._models_shown: Any = None  # (role, models in use) the Preset was last set from
        self.role.on_update(self._in_order(lambda _value: self.c.refresh()))  # the Preset shows that role's model
        self.apply_model.on_click(
            lambda _e: self.c.post(
                cmd.SetModel(self.role.value, self.model_name.value.strip(), self.api_base.value.strip())
            )
        )

        with tabs.add_tab("Override"):
            with gui.add_folder("Step waiting for you"):
                self.pending_md = gui.add_markdown(NO_PENDING)
                self.pending_img = gui.add_image(
                    np.full((8, 8, 3), 240, np.uint8), label="Pending image", format="jpeg", visible=False
                )
                self.pending_thumbs = [
                    gui.add_image(
                        np.full((8, 8, 3), 240, np.uint8), label=f"Pending view {k + 1}", format="jpeg", visible=False
                    )
                    for k in range(MAX_THUMBS)
                ]
                with gui.add_folder("Pending prompt", expand_by_default=False):
                    self.pending_prompt = gui.add_html("")
            self.override_md = gui.add_markdown(
                "_Nothing to override: an action can be edited after the proposer answers and before it is applied._"
            )
            self.t_hat = gui.add_vector3("Translation t̂ (axis units)", (0.0, 0.0, 0.0), step=0.05)
            self.axis = gui.add_dropdown("Rotation axis", ("x", "y", "z"), initial_value="y")
            self.angle = gui.add_number("Angle (deg)", 0.0, step=1.0)
            self.euler_angles = gui.add_vector3(
                "Euler rx, ry, rz (deg)", (0.0, 0.0, 0.0), step=1.0, visible=bool(config.euler)
            )
            self.apply_override = gui.add_button(
                "Override action", disabled=True, hint="Apply this action instead of the proposer's"
            )
            self.drag = gui.add_checkbox(
                "Drag the target", False, hint="Move the target with the gizmo; the result becomes t̂ / axis / angle"
            )
            gui.add_divider()
            self.verdict = gui.add_dropdown("Verdict", ("Yes", "No"), initial_value="No")
            self.verdict_view = gui.add_number("Supporting view", 1, min=1, max=24, step=1)
            self.apply_verdict = gui.add_button("Override verdict", disabled=True)
            gui.add_divider()
            self.answer_json = gui.add_text(
                "Answer (JSON)", "", multiline=True, hint="for the human agent: the answer in the model's JSON format"
            )
            self.send_answer = gui.add_button("Send answer", disabled=True)
        self.apply_override.on_click(lambda _e: self._override_action())
        self.send_answer.on_click(lambda _e: self.c.post(cmd.SendAnswer(self.answer_json.value)))
        self.apply_verdict.on_click(
            lambda _e: self.c.post(cmd.OverrideVerdict(self.verdict.value == "Yes", int(self.verdict_view.value)))
        )
        self.drag.on_update(self._in_order(lambda on: self.c.show_gizmo(bool(on))))
        for handle in (self.t_hat, self.axis, self.angle, self.euler_angles):
            handle.on_update(lambda _e: self.c.preview_override())

        with tabs.add_tab("Prompts"):
            self.prompt_role = gui.add_dropdown("Template", TEMPLATE_CHOICES, initial_value="evaluator")
            self.template = gui.add_text(
                "Template text",
                "",
                multiline=True,
                hint="drag the lower edge to make the box taller; the full text is below",
            )
            self.use_template = gui.add_button("Use edited template", hint="Used from the next step on")
            self.rerun = gui.add_button(
                "Re-run selected step",
                hint="Ask again with the edited template, as a new "
                "branch; the edit applies to that step only (Use edited template keeps it)",
            )
            self.template_path = gui.add_text("Save to file", "", hint="path of a .txt file")
            self.save_template = gui.add_button("Save template")
            self.reset_template = gui.add_button("Reset to shipped")
            self.compare_md = gui.add_markdown("")
            self.compare_diff = gui.add_html("")
            with gui.add_folder("Template text in full", expand_by_default=False):
                self.template_full = gui.add_html("")
        self.template.on_update(lambda _e: setattr(self.template_full, "content", wrapped_text(self.template.value)))
        self.prompt_role.on_update(self._in_order(lambda role: self.c.show_template(role)))
        self.use_template.on_click(lambda _e: self.c.post(cmd.SetTemplate(self.prompt_role.value, self.template.value)))
        self.rerun.on_click(
            lambda _e: self.c.post(cmd.Rerun(self.c.selected, self.prompt_role.value, self.template.value))
        )
        self.save_template.on_click(
            lambda _e: self.c.save_template(self.prompt_role.value, self.template.value, self.template_path.value)
        )
        self.reset_template.on_click(lambda _e: self.c.post(cmd.ResetTemplate(self.prompt_role.value)))

        with tabs.add_tab("Prompt lab"):
            self.lab = LabPanel(gui, controller)

        with tabs.add_tab("Objects"):
            self.segmentation = gui.add_checkbox(
                "Segmentation colours", False, visible=has_points, hint="Colour each point-cloud object by its segment"
            )
            self.shadows = gui.add_checkbox(
                "Shadows and soft light",
                False,
                hint="Objects cast shadows, lit by an environment map (slower where the browser has no GPU)",
            )
            self.object_name = gui.add_dropdown("Object", names, initial_value=names[0])
            self.new_name = gui.add_text("New name", "", hint="e.g. mug; the prompts and the timeline use it")
            self.rename = gui.add_button("Rename object", hint="Before the first step of a run (Reset starts one)")
            self.objects_md = gui.add_markdown(
                "_Names are what the model reads and the timeline shows; rename "
                "segmented objects (object_1 …) before the run starts._"
            )
        self.segmentation.on_update(self._in_order(lambda on: self.c.show_segmentation(bool(on))))
        self.shadows.on_update(self._in_order(lambda on: self.c.show_shadows(bool(on))))
        self.rename.on_click(lambda _e: self.c.post(cmd.RenameObject(self.object_name.value, self.new_name.value)))

        with tabs.add_tab("Export"):
            self.session_md = gui.add_markdown("")
            self.export_glb = gui.add_button("Export final scene (.glb)")
            self.export_result = gui.add_button("Write result.json")
            self.export_md = gui.add_markdown("")
        self.export_glb.on_click(lambda e: self.c.post(cmd.ExportGlb(e.client_id)))
        self.export_result.on_click(lambda e: self.c.post(cmd.ExportResult(e.client_id)))

        # the selected step's raw answer and filled prompt at full length, in a window one can move and resize
        self.details = gui.add_panel()
        with self.details.add_tab("Raw answer"):
            self.raw_md = gui.add_html("")
        with self.details.add_tab("Filled prompt"):
            self.prompt_md = gui.add_html("")
        with self.details.add_tab("Live answer"):
            self.live = LiveAnswer(gui)  # the call in flight, as it streams in
        with self.details.add_tab("Request"):
            self.request_view = RequestView(gui, controller)  # what each attempt of the selected step sent
        self.details.float(x=12, y=-12, width=460, height=260)

    def _post(self, command: cmd.Command) -> Callable[[Any], None]:
        return lambda _event: self.c.post(command)

    def _override_action(self) -> None:
        """Post the action in the fields; every field is sent back first, so what the page shows is what
        is applied (a field left blank or with text that is not a number shows its value again)."""
        t_hat = [float(x) for x in self.t_hat.value]
        angle = float(self.angle.value)
        euler = [float(x) for x in self.euler_angles.value]
        for handle, value in ((self.t_hat, tuple(t_hat)), (self.angle, angle), (self.euler_angles, tuple(euler))):
            resend(handle, value)
        if self.c.config().euler:
            what = f"t̂ = {t_hat}, Euler rx, ry, rz = {euler}°"
        else:
            what = f"t̂ = {t_hat}, {angle:g}° about {self.axis.value}"
        self.c.notify("Override action", f"applying {what}")
        self.c.post(cmd.OverrideAction(tuple(t_hat), self.axis.value, angle, tuple(euler)))

    def show_pending(self, pending: Any) -> None:
        """What a person answering a step sees: its images, the labels (target selection) and the prompt."""
        if pending is None:
            self.pending_md.content = NO_PENDING
            self.pending_prompt.content = ""
            self.pending_img.visible = False
            for t in self.pending_thumbs:
                t.visible = False
            return
        images = list(pending.images)
        kind = pending.kind
        lines = [
            f"**Step #{pending.index} waits for you: {kind.replace('_', ' ')}**"
            + (f" (iteration {pending.iteration})" if pending.iteration else "")
        ]
        if kind == "select_target" and pending.labels:
            lines.append(
                "**Labels in the image:**\n\n"
                + "\n".join(f"- {n}: {name}" for n, name in sorted(dict(pending.labels).items()))
            )
        if images:
            lines.append(
                f"{len(images)} image(s) below: the model would see exactly these; the prompt is "
                "under **Pending prompt**."
            )
        self.pending_md.content = "\n\n".join(lines)
        self.pending_prompt.content = wrapped_text(pending.prompt or "(no prompt)")
        big = {
            "select_target": "Labelled image (target selection)",
            "propose": "Supporting view (the proposer's input)",
        }.get(kind)
        if big and images:
            self.pending_img.image = _cap(images[0], SUPPORT_VIEW_MAX_PX)
            self.pending_img.label = big
            self.pending_img.visible = True
        else:
            self.pending_img.visible = False
        _show_thumbnails(self.pending_thumbs, images if len(images) > 1 or not big else [])

    # ---- updates from the controller -------------------------------------------------
    def set_busy(self, busy: bool, running_auto: bool) -> None:
        """Disable controls that conflict with a step in flight."""
        idle_again = [self.step, self.run, self.reset, self.rewind, self.rerun]
        idle_again += [self.use_template, self.reset_template, self.rename]
        # the override and answer buttons are enabled by the step they apply to (tab.py), not by the worker idling
        for handle in [*idle_again, self.apply_override, self.apply_verdict, self.send_answer] if busy else idle_again:
            handle.disabled = busy
        self.pause.disabled = not running_auto
        self.progress.visible = busy

    def set_read_only(self) -> None:
        """Disable every control that would change the session (another process writes it)."""
        for handle in (
            self.step,
            self.run,
            self.pause,
            self.stop,
            self.reset,
            self.rewind,
            self.rerun,
            self.checkout,
            self.apply_override,
            self.apply_verdict,
            self.send_answer,
            self.use_template,
            self.reset_template,
            self.rename,
            self.apply_model,
            self.export_result,
            self.export_glb,
            self.add_note,
        ):
            handle.disabled = True

    def show_config(self, config: Any) -> None:
        """Show the run settings of the engine in use (a reopened session's, not the defaults)."""
        for handle, value in (
            (self.max_iter, config.max_iterations),
            (self.views, config.views),
            (self.size, config.size),
        ):
            handle.max = max(handle.max, int(value))  # a recorded session may go beyond the usual range
            handle.value = int(value)
        self.multiview.value, self.axes.value = bool(config.multiview), bool(config.axes)
        self.euler.value, self.memory.value = bool(config.euler), bool(config.memory)
        self.view_preset.value, self.top_view.value = config.preset, bool(config.top_view)

    def show_model_in_use(self, models: dict[str, Any]) -> None:
        """The Preset dropdown shows the model playing the Role chosen (for all roles: the evaluator's, or the
        one model every role has) once the models in use or the Role change; a name that is no preset is added
        to its choices. The Model name field is the person's draft and is left as typed."""
        role = self.role.value
        key = (role, tuple(sorted((r, spec["model"]) for r, spec in models.items())))
        if key == self._models_shown:  # nothing changed: a preset the person picked since stays picked
            return
        self._models_shown = key
        names = {spec["model"] for spec in models.values()}
        if role in models:
            name = models[role]["model"]
        elif len(names) == 1:
            name = next(iter(names))
        else:
            name = models.get("evaluator", {}).get("model", MODEL_PRESETS[0])
        options = MODEL_PRESETS if name in MODEL_PRESETS else (*MODEL_PRESETS, name)
        if tuple(self.preset.options) != tuple(options):
            self.preset.options = options
        if self.preset.value != name:
            self.preset.value = name

    def suggest_model(self, suggestion: tuple[str, str, str] | None) -> None:
        """Fill the Model tab with a reopened session's recorded model and API base (``model_view.routing_suggestion``):
        a suggestion, used only once the person presses Use this model."""
        if suggestion is None:
            return
        self.role.value, self.model_name.value, self.api_base.value = suggestion

    def config_changes(self) -> dict[str, Any]:
        """The LoopConfig fields the Run setup tab sets (the others stay as the engine in use has them)."""
        return {
            "views": int(self.views.value),
            "size": int(self.size.value),
            "max_iterations": int(self.max_iter.value),
            "multiview": bool(self.multiview.value),
            "axes": bool(self.axes.value),
            "euler": bool(self.euler.value),
            "memory": bool(self.memory.value),
            "preset": self.view_preset.value,
            "top_view": bool(self.top_view.value),
        }

    def set_objects(self, names: list[str], selected: str | None = None) -> None:
        self.object_name.options = list(names)
        if selected in names:
            self.object_name.value = selected

    def set_timeline(self, ids: list[int], selected: int) -> None:
        """The slider over the step ids of the chain shown, so its number is always a step id; marks name
        the first and last id and, at a fork, the last id before it (#N); the thumb and the number beside
        the slider show the selection.

        ids : step ids of the chain shown, oldest first.  selected : position of the selected step in ``ids``.
        A value between two ids of the chain (the gap a branch leaves) snaps to the nearest (``Tab.select_nearest``).
        """
        n = len(ids)
        marks = timeline_marks(ids)
        if marks != self._timeline_marks:
            self._rebuild_timeline(marks, ids[selected] if n else int(self.timeline.value))
        self.timeline.disabled = n <= 1
        if not n:
            return
        self.timeline.min = ids[0]
        self.timeline.max = max(ids[-1], ids[0] + 1)
        if int(self.timeline.value) != ids[selected]:
            self.timeline.value = ids[selected]
        if int(self.goto.value) != ids[selected]:
            self.goto.value = ids[selected]

    def _rebuild_timeline(self, marks: tuple[tuple[int, str], ...] | None, value: int) -> None:
        """A new timeline slider with ``marks`` in the old one's place (same tab, same ``order``): viser
        sets a slider's marks only when it is made. Only the chain changes marks, never a selection, so
        a person dragging the slider keeps hold of it."""
        old = self.timeline
        low, high = (marks[0][0], max(marks[-1][0], marks[0][0] + 1)) if marks else (int(old.min), int(old.max))
        disabled, order = old.disabled, old.order
        old.remove()
        with self.timeline_tab:
            self.timeline = self.gui.add_slider(
                "Timeline step",
                min=low,
                max=high,
                step=1,
                initial_value=min(max(int(value), low), high),
                marks=marks,
                disabled=disabled,
                order=order,
            )
        self.timeline.on_update(self._on_timeline_move)
        self._timeline_marks = marks

    def _in_order(self, act: Callable[[Any], None]) -> Callable[[Any], Any]:
        """A control's callback that acts on each of a person's changes in the order the page sent them.

        viser runs a plain callback on a thread pool, where two quick moves of the slider can take the app
        lock in either order (and a value read there may be one the server has set since). A coroutine
        callback runs on the event loop, in message order, while the control holds that message's value:
        it queues ``act`` with the value, and a pool thread acts on the queue, oldest first, under the lock.
        A value the server sets (``event.client`` is None) is not a person's change and is not acted on."""

        async def on_update(event: Any) -> None:
            if event.client is None:
                return
            self._moves.append((act, event.target.value))
            asyncio.get_running_loop().run_in_executor(None, self._act_on_moves)

        return on_update

    @property
    def moves_waiting(self) -> int:
        """A person's changes of this tab's controls not yet acted on."""
        return len(self._moves)

    def _act_on_moves(self) -> None:
        with self.c.app.lock:
            while self._moves:
                act, value = self._moves.popleft()
                try:
                    act(value)
                except Exception:  # a defect in one control's handling: said on stderr, the rest still act
                    traceback.print_exc()

    def step_filter(self) -> tuple[str, str] | None:
        """(Show steps, Search steps) as this tab has them, or None for the plain list of the branch shown."""
        show, search = str(self.show_steps.value), str(self.search_steps.value).strip()
        return None if show == SHOW_CHOICES[0] and not search else (show, search)

    def set_branches(self, branches: list[int], shown: int, current: int) -> None:
        """The branch dropdown (``shown``: the one this tab views); Continue acts when it is not the run's."""
        options = [str(b) for b in branches] or ["0"]
        if tuple(self.branch.options) != tuple(options):
            self.branch.options = options
        if self.branch.value != str(shown):
            self.branch.value = str(shown)
        self.checkout.disabled = shown == current

    def set_legend(self, iterations: list[int]) -> None:
        """Colour key of the ghosts (0-based iteration numbers shown in the 3D view)."""
        from .scene_view import iteration_color

        if not iterations:
            self.legend.content = ""
            return
        items = "".join(
            f'<span style="color: rgb{iteration_color(i)}; font-size: 1.2em">■</span>&nbsp;{i + 1}&nbsp;&nbsp;'
            for i in iterations
        )
        self.legend.content = f'<div style="font-size: 0.85em">Ghost candidate poses by iteration: {items}</div>'

    def show_entry(self, entry: EntryView | None, *, images: bool = True) -> None:
        """Show one step; ``images=False`` keeps the images already sent (the same step again)."""
        self.request_view.show(entry.record if entry is not None else None)
        if entry is None:
            self.entry_md.content = "_No steps yet: press **Step** or **Run**._"
            for h in (self.rationale, self.raw_md, self.prompt_md):
                h.content = ""
            self.support_img.visible = False
            for t in self.thumbs:
                t.visible = False
            return
        self.entry_md.content = entry.summary_markdown()
        self.rationale.content = ("**Rationale**\n\n" + entry.rationale) if entry.rationale else ""
        self.raw_md.content = entry.calls_html()
        self.prompt_md.content = wrapped_text(entry.prompt or "(no prompt for this step)")
        if not images:
            return
        views = entry.images
        sup = entry.supporting
        if views:
            k = sup if sup is not None and 0 <= sup < len(views) else 0
            self.support_img.image = self.capped.get(entry.image_key(k), views[k], SUPPORT_VIEW_MAX_PX)
            if entry.record.kind == "propose":
                self.support_img.label = "Supporting view (the proposer's input)"
            elif entry.record.kind == "select_view":
                self.support_img.label = f"Chosen view {k + 1}"
            else:
                self.support_img.label = f"Supporting view {k + 1}" if sup is not None else f"View {k + 1}"
            self.support_img.visible = True
        else:
            self.support_img.visible = False
        _show_thumbnails(self.thumbs, views, lambda k: self.capped.get(entry.image_key(k), views[k], THUMB_MAX_PX))


def _show_thumbnails(handles, images, small=None) -> None:
    """Fill the first ``len(images)`` thumbnail handles (size-capped; ``small(k)``: image k shrunk) and hide
    the rest."""
    for k, t in enumerate(handles):
        if k < len(images):
            t.image = small(k) if small is not None else _cap(images[k], THUMB_MAX_PX)
            t.visible = True
        else:
            t.visible = False


NO_PENDING = "_No step is waiting for a person now._"


def timeline_marks(ids: list[int]) -> tuple[tuple[int, str], ...] | None:
    """The timeline slider's marks for a chain of step ids: its first and last id and the last id before
    each fork, as ``(id, "#id")``; None (viser's own min / max labels) for no steps."""
    if not ids:
        return None
    forks = [a for a, b in zip(ids, ids[1:]) if b != a + 1]
    return tuple((i, f"#{i}") for i in sorted({ids[0], ids[-1], *forks}))


def resend(handle: Any, value: Any) -> None:
    """Send ``value`` to the tab's input even when the server already holds it (viser skips unchanged
    values, but the browser may show a blank or a stale text): the input is set to another value first,
    so the page ends on ``value`` (viser's send queue keeps only the later of two unsent updates)."""
    handle.value = tuple(float(v) + 1.0 for v in value) if isinstance(value, tuple) else value + 1
    handle.value = value


def _cap(pixels: np.ndarray, max_px: int) -> np.ndarray:
    from .scene_view import cap_image

    return cap_image(pixels, max_px)
