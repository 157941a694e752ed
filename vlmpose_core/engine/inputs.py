"""The inputs of the engine's next step: rendered, numbered views and the filled request.

:class:`StepInputs` is a part of :class:`vlmpose_core.engine.engine.Engine` (``engine._inputs``), handed
the :class:`~vlmpose_core.engine.log.EngineLog` and the :class:`~vlmpose_core.engine.chain.Chain`: it renders
the views each step kind needs (selection orbit, labelled view, evaluator orbit or the selection
camera, the proposer's supporting view with the axis overlay) and fills the prompt templates.
"""

from __future__ import annotations

from typing import Any, Mapping, cast

import numpy as np

from vlmpose_core.engine.agent import MemoryTurn, WorldState
from vlmpose_core.engine.answers import Evaluation
from vlmpose_core.engine.chain import Chain, ChainSummary
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.steps import PendingStep
from vlmpose_core.engine.vocab import STEP_ROLE, StepKind


def prompts_with(prompts, templates: Mapping[str, str]):
    """The templates ``prompts`` (a PromptSet), with ``templates`` (name -> text) on top (checked)."""
    if not templates:
        return prompts
    from vlmpose_core.engine.prompts import PromptSet

    return PromptSet(directory=prompts.directory, overrides={**prompts.overrides, **templates})


class StepInputs:
    """Preparation of a :class:`PendingStep` (from the scene, config, prompts and models in use)."""

    def __init__(self, log: EngineLog, chain: Chain, instruction: str) -> None:
        self._log = log
        self._chain = chain
        self.instruction = instruction
        self._renderer: Any = None

    @property
    def scene(self):
        return self._log.scene

    @property
    def frame(self):
        return self._log.scene.frame

    @property
    def config(self):
        return self._log.state.config

    def close(self) -> None:
        """Free the renderer (made again on next use; also after a rename: it keeps object names)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def prepare(self, st: ChainSummary, kind: StepKind, iteration: int) -> PendingStep:
        """The step ``kind`` (iteration ``iteration``) after the chain ``st``, its inputs made."""
        from vlmpose_core.engine.prompts import build_request, image_captions, prompt_texts

        log = self._log.state
        role = STEP_ROLE[kind]
        templates = dict(log.step_templates.get(log.position) or {})
        prompts = prompts_with(log.prompts, templates)
        common: dict[str, Any] = dict(
            index=len(log.steps),
            kind=kind,
            iteration=iteration,
            branch=log.branch,
            role=role,
            pose_before=st.pose,
            templates=templates,
        )
        if kind == "apply" or role is None:
            return PendingStep(model=None, request=None, action=st.chain[-1].answer, **common)
        target = cast(str, st.target)  # known from evaluate on
        poses = self._chain.poses()
        paper = self.config.preset == "paper"
        labels: dict[int, str] = {}
        if kind == "select_view":
            # frame the objects that can be named (not the table), so small objects stay legible
            cameras = self._orbit(self.scene.movable_names or self.scene.names, poses)
            images = self._render(cameras, poses, axes=False)
        elif kind == "select_target":
            from vlmpose_core.render.overlay import label_objects

            cameras = [self._camera(st.selection_camera)]
            view = self._renderer_for().render(cameras, poses=poses, number_views=False)[0]
            rgb, labels = label_objects(view, self.scene, self.scene.movable_names, beside=not paper)
            images = [rgb]
            labels = {int(k): v for k, v in labels.items()}
        elif kind == "evaluate":
            focus = [target, *st.related]
            if self.config.multiview:
                cameras = self._orbit(focus, poses)
            elif st.selection_camera is not None:
                cameras = [self._camera(st.selection_camera)]
            else:
                cameras = self._orbit(focus, poses)[:1]
            if self.config.top_view:
                cameras = [*cameras, self._top(focus, poses)]
            captions = None if paper else image_captions(kind, cameras, self.frame)
            images = self._render(
                cameras, poses, axes=self.config.axes and self.config.evaluator_axes, target=target, captions=captions
            )
        elif paper:  # propose, as the paper preset shows it: the supporting view alone
            ev = st.chain[-1]
            number = cast(Evaluation, ev.answer).image_number
            cameras = [self._camera(ev.cameras[number - 1])]
            if self.config.axes:  # the arrows and their letters are what it measures with: all inside
                cameras = [self._framing_arrows(cameras[0], target, poses)]
            # drawn with the evaluator's number, so the image and the prompt's "its view N" agree
            images = self._render(cameras, poses, axes=self.config.axes, target=target, first_number=number)
        else:  # propose: the supporting view under the evaluator's caption, then a close-up of the arrows
            from vlmpose_core.render.overlay import camera_side

            ev = st.chain[-1]
            number = cast(Evaluation, ev.answer).image_number
            seen = self._camera(ev.cameras[number - 1])
            whole = self._framing_arrows(seen, target, poses) if self.config.axes else seen
            cameras = [
                whole,
                self._close_up(seen, target, poses, image_captions(kind, [seen, seen], self.frame, st.chain)[1]),
            ]
            top = self._camera(ev.cameras[-1])  # the evaluator's top-down view, its last, goes along too
            if self.config.top_view and number != len(ev.cameras) and camera_side(top, self.frame) == "top":
                cameras.append(top)
            captions = image_captions(kind, cameras, self.frame, st.chain)
            images = self._render(cameras, poses, axes=self.config.axes, target=target, captions=captions)
        state = WorldState(
            scene=self.scene,
            frame=self.frame,
            instruction=self.instruction,
            poses=poses,
            target=st.target,
            related=tuple(st.related),
            axis_length=self._chain.axis_length(),
            cameras=tuple(cameras),
            labels=labels,
            iteration=iteration,
        )
        memory: tuple[MemoryTurn, ...] = ()
        if self.config.memory:  # the proposer gets the current evaluation in its own message, not as memory
            from vlmpose_core.engine.prompts import memory_turns

            memory = memory_turns(st.chain[:-1] if kind == "propose" else st.chain, prompts, self.frame)
        request = build_request(kind, prompts, self.config, state, images, memory, st.chain)
        return PendingStep(
            model=log.models[role].model,
            request=request,
            cameras=tuple(cameras),
            labels=labels,
            waits_for_person=self._chain.waiting_for_person(),
            prompt_texts=prompt_texts(prompts, kind, self.config, memory),
            **common,
        )

    def _framing_arrows(self, camera, target: str, poses):
        """``camera`` pulled back (same direction) until the target and its arrows, letters included, fit."""
        from vlmpose_core.geometry.camera import aabb_corners
        from vlmpose_core.render.framing import pull_back_to_fit
        from vlmpose_core.render.overlay import arrow_extent_points, letter_margin_px

        arrows = self._arrows(target, poses)
        box = self.scene[target].world_aabb(self.scene.pose_of(target, poses))
        points = np.concatenate([aabb_corners(box), arrow_extent_points(arrows)])
        return pull_back_to_fit(camera, points, letter_margin_px(camera.height))

    def _arrows(self, target: str, poses):
        from vlmpose_core.render.overlay import axis_arrows

        return axis_arrows(self.scene, target, poses, self._chain.axis_length(), readable=self.config.preset != "paper")

    def _close_up(self, camera, target: str, poses, caption: str):
        """A camera of ``camera``'s direction as close to the target's arrows as fits them whole, letters
        included (clear of the caption): the arrows as large as the image allows (without arrows: the target)."""
        from vlmpose_core.geometry.camera import aabb_corners
        from vlmpose_core.render.framing import close_up
        from vlmpose_core.render.overlay import arrow_extent_points, caption_box_px, letter_margin_px

        if self.config.axes:  # the arrows whole (from their bases to their letters), the target as it falls
            arrows = self._arrows(target, poses)
            points = np.concatenate([np.stack(list(arrows.starts.values())), arrow_extent_points(arrows)])
        else:
            points = aabb_corners(self.scene[target].world_aabb(self.scene.pose_of(target, poses)))
        return close_up(camera, points, letter_margin_px(camera.height), caption_box_px(caption, camera.height))

    def _top(self, focus: list[str], poses):
        from vlmpose_core.render.framing import top_camera
        from vlmpose_core.render.overlay import letter_margin_px

        return top_camera(
            self.scene, focus, poses=poses, size=self.config.size, margin_px=2 * letter_margin_px(self.config.size)
        )  # room for the proposer's arrows

    def _renderer_for(self):
        if self._renderer is None:
            from vlmpose_core.render.renderer import Renderer

            self._renderer = Renderer(self.scene)
        return self._renderer

    def _orbit(self, names: list[str], poses) -> list:
        from vlmpose_core.render.framing import orbit_cameras

        c = self.config
        return orbit_cameras(
            self.scene, names, poses=poses, n_views=c.views, size=c.size, elevation_deg=c.elevation_deg
        )

    def _camera(self, data: Any):
        from vlmpose_core.geometry.camera import Camera

        return data if isinstance(data, Camera) else Camera.from_json(data)

    def _render(
        self,
        cameras: list,
        poses,
        *,
        axes: bool,
        target: str | None = None,
        first_number: int = 1,
        captions: list[str] | None = None,
    ) -> list[np.ndarray]:
        """(H, W, 3) uint8 views numbered from ``first_number`` (or under ``captions``); the axis overlay on
        ``target`` when ``axes``."""
        arrows = self._arrows(target, poses) if axes and target is not None else None
        views = self._renderer_for().render(
            cameras, poses=poses, axes=arrows, number_views=True, first_number=first_number, captions=captions
        )
        return [v.rgb for v in views]
