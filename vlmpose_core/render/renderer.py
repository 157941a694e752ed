"""The headless scene renderer (moderngl on EGL, Mesa llvmpipe).

:class:`Renderer` uploads a scene once and then renders any number of views per call:
lit, textured RGB with a shadow map from a key light, a per-pixel object-id mask
(visible surfaces only) and metric depth along the camera z, all from one pass. The GL
context is process-wide and guarded by a lock, so renderers may be built and used from
any thread, several at once. Cameras are :class:`vlmpose_core.geometry.camera.Camera`;
:func:`vlmpose_core.render.framing.orbit_cameras` builds the orbit views around objects.
The pieces: :mod:`.gl` (context, lock, projection), :mod:`.shaders` (GLSL programs),
:mod:`.buffers` (meshes, textures and point splats uploaded to the GPU).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.geometry.camera import Camera, aabb_corners
from vlmpose_core.render.buffers import point_lod, upload_object
from vlmpose_core.render.gl import gl_context, gl_current, gl_projection, release_later, set_uniform, uniform
from vlmpose_core.render.shaders import ShaderPrograms
from vlmpose_core.scene.model import Poses, Scene

BACKGROUND_RGB = (0.96, 0.96, 0.95)


# ----------------------------------------------------------------------------- outputs


@dataclass
class RenderedView:
    """One rendered view.

    rgb : (H, W, 3) uint8.
    ids : (H, W) int32, -1 background, else the object's index in ``scene.objects`` (visible surface).
    depth : (H, W) float32 metres along the camera z, 0 where nothing was hit.
    camera : the :class:`Camera` it was rendered from.
    number : 1-based view number (as drawn in the top-left corner when numbered).
    """

    rgb: np.ndarray
    ids: np.ndarray
    depth: np.ndarray
    camera: Camera
    number: int

    def mask(self, index: int) -> np.ndarray:
        """(H, W) bool visible pixels of object ``index``."""
        return self.ids == int(index)


_SHADOW_MAPS: dict[tuple[int, int], tuple] = {}


def shared_shadow_map(ctx, size: int) -> tuple:
    """(depth texture, framebuffer) of the key light's ``size`` x ``size`` shadow map in ``ctx``.

    One per context and size, like the shader programs: every render clears and redraws it
    under the GL lock before use, so renderers can share it, and an episode's renderer
    does not allocate (and zero) 16 MB of depth texture. Call with ``ctx`` current.
    """
    import moderngl

    key = (id(ctx), int(size))
    if key not in _SHADOW_MAPS:
        tex = ctx.depth_texture((int(size),) * 2)
        tex.compare_func = "<="
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = False
        _SHADOW_MAPS[key] = (tex, ctx.framebuffer(depth_attachment=tex))
    return _SHADOW_MAPS[key]


class Renderer:
    """Renders a :class:`Scene` headlessly; geometry and textures are uploaded once.

    Safe to use from any thread; calls are serialised on the process-wide GL lock.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        shadow_size: int = 2048,
        background: Sequence[float] = BACKGROUND_RGB,
        warm_up: bool = True,
        lod_spacing_px: float = 1.5,
    ) -> None:
        self.scene = scene
        self.lod_spacing_px = float(lod_spacing_px)
        self.background = tuple(float(c) for c in background)
        self._shadow_size = int(shadow_size)
        self._fbos: dict[tuple[int, int, int], tuple] = {}  # (width, height, slot) -> framebuffers
        self._closed = False
        ctx = gl_context()
        with gl_current(ctx):
            self.ctx = ctx
            self._progs, fresh = ShaderPrograms.shared(ctx)
            self._bg_vao = ctx.vertex_array(self._progs.background, [])
            self._shadow_tex, self._shadow_fbo = shared_shadow_map(ctx, self._shadow_size)
            self._items = [upload_object(ctx, self._progs, index, obj) for index, obj in enumerate(scene.objects)]
        if warm_up and fresh and scene.objects:  # the programs' first draw, once per process
            self._warm_up()

    def _warm_up(self) -> None:
        """Draw one tiny view with every program so llvmpipe compiles its shaders now, not in the first render."""
        from vlmpose_core.render.overlay import axis_arrows

        first = self.scene.objects[0].name
        box = self.scene.aabb()
        centre = (box[0] + box[1]) / 2.0
        eye = centre + self.scene.frame.front_vec * (np.linalg.norm(box[1] - box[0]) + 1.0)
        cam = Camera.look_at(eye, centre, self.scene.frame.up_vec, width=32, height=32)
        self.render([cam], axes=axis_arrows(self.scene, first, None, 0.01, letters=False), number_views=False)

    def _targets(self, width: int, height: int, slot: int = 0):
        key = (width, height, slot)
        if key not in self._fbos:
            ctx = self.ctx
            rgb = ctx.texture((width, height), 4)
            ids = ctx.texture((width, height), 1, dtype="i4")
            lin = ctx.texture((width, height), 1, dtype="f4")
            depth = ctx.depth_renderbuffer((width, height))
            main = ctx.framebuffer(color_attachments=[rgb, ids, lin], depth_attachment=depth)
            over = ctx.framebuffer(color_attachments=[rgb], depth_attachment=depth)
            self._fbos[key] = (main, over, (rgb, ids, lin, depth))
        return self._fbos[key]

    # -- render
    def render(
        self,
        cameras: Sequence[Camera],
        *,
        poses: Poses | None = None,
        axes=None,
        number_views: bool = True,
        hidden: Iterable[str] = (),
        first_number: int = 1,
        captions: Sequence[str] | None = None,
    ) -> list[RenderedView]:
        """Render each camera; returns one :class:`RenderedView` per camera, numbered from ``first_number``.

        poses : name -> (4, 4) current object->world (missing names keep the initial pose).
        axes : an ``overlay.AxisArrows`` (or a target name, which uses that object's Eq. 4
            length from its initial AABB) drawn into the 3D scene; occluded like geometry,
            never written into ``ids``/``depth``.
        number_views : draw the view number in each image's top-left corner.
        hidden : names of objects not to draw.
        captions : with ``number_views``, each view's top-left words instead of its number alone
            (``overlay.view_caption``: "1 · front"), one per camera.
        """
        import moderngl

        from vlmpose_core.render.overlay import AxisArrows, axis_arrows, default_axis_length, draw_view_number

        if self._closed:
            raise VlmposeError("this renderer was closed; create a new Renderer")
        cameras = list(cameras)
        if poses:
            self.scene.check_names(poses)
        hidden = set(self.scene.check_names(hidden))
        if isinstance(axes, str):
            axes = axis_arrows(self.scene, axes, poses, default_axis_length(self.scene, axes))
        if axes is not None and not isinstance(axes, AxisArrows):
            raise VlmposeError("axes= must be an overlay.AxisArrows or an object name")
        models = {o.name: self.scene.pose_of(o.name, poses) for o in self.scene.objects}
        for name, m in models.items():
            if m.shape != (4, 4) or not np.isfinite(m).all():
                raise VlmposeError(f"pose of '{name}' must be a finite 4x4 object->world matrix, got shape {m.shape}")
        drawn = [it for it in self._items if it["name"] not in hidden and it["kind"] != "empty"]
        lo, hi = self._bounds(drawn, models, axes)
        centres = {
            it["name"]: self.scene.objects[it["index"]].world_aabb(models[it["name"]]).mean(axis=0) for it in drawn
        }
        light_vp, to_light = self._light_matrix(lo, hi)
        views: list[RenderedView] = []
        with gl_current(self.ctx):
            ctx = self.ctx
            ctx.enable(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
            ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            self._shadow_pass(drawn, models, light_vp)
            overlay_vao = None
            if axes is not None:
                obuf = ctx.buffer(
                    np.concatenate([axes.vertices, axes.normals, axes.colors.astype("f4") / 255.0], axis=1)
                    .astype("f4")
                    .tobytes()
                )
                overlay_vao = ctx.vertex_array(self._progs.overlay, [(obuf, "3f 3f 3f", "in_pos", "in_nrm", "in_col")])
            try:
                # double-buffered: view k is drawn (binned on this thread) while llvmpipe's
                # threads still rasterise view k-1, which is read back only afterwards
                pending = None
                for k, cam in enumerate(cameras):
                    main = self._draw_view(cam, k % 2, drawn, models, centres, light_vp, to_light, lo, hi, overlay_vao)
                    if pending is not None:
                        views.append(self._read_view(*pending))
                    pending = (main, cam, k + first_number)
                if pending is not None:
                    views.append(self._read_view(*pending))
            finally:
                if overlay_vao is not None:
                    overlay_vao.release()
                    obuf.release()
        if axes is not None and axes.letters:
            from vlmpose_core.render.overlay import draw_axis_letters

            for v in views:
                draw_axis_letters(v, axes)
        if number_views and captions is not None:
            from vlmpose_core.render.overlay import draw_view_caption

            for v, caption in zip(views, captions, strict=True):
                v.rgb = draw_view_caption(v.rgb, caption)
        elif number_views:
            for v in views:
                v.rgb = draw_view_number(v.rgb, v.number)
        return views

    def _bounds(self, drawn, models, axes) -> tuple[np.ndarray, np.ndarray]:
        boxes = [self.scene.objects[it["index"]].world_aabb(models[it["name"]]) for it in drawn]
        if axes is not None:
            boxes.append(np.stack([axes.vertices.min(axis=0), axes.vertices.max(axis=0)]))
        if not boxes:
            return np.zeros(3) - 1, np.zeros(3) + 1
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def _light_matrix(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(4, 4) world -> shadow clip space of a directional key light above, front-right, and
        the (3,) unit direction toward that light."""
        fr = self.scene.frame
        to_light = 1.0 * fr.up_vec + 0.45 * fr.front_vec + 0.35 * fr.right_vec
        to_light /= np.linalg.norm(to_light)
        centre = (lo + hi) / 2.0
        radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-3)
        cam = Camera.look_at(
            centre + 2.0 * radius * to_light,
            centre,
            fr.front_vec if abs(to_light @ fr.up_vec) > 0.99 else fr.up_vec,
            width=16,
            height=16,
        )
        view = cam.world_to_cam
        # orthographic: camera x,y in [-r, r], z in [r, 3r] (OpenCV camera: y down -> flip)
        proj = np.diag([1.0 / radius, -1.0 / radius, 1.0 / radius, 1.0])
        proj[2, 3] = -2.0
        return proj @ view, to_light

    def _shadow_pass(self, drawn, models, light_vp) -> None:
        self._shadow_fbo.use()
        self._shadow_fbo.clear(depth=1.0)
        uniform(self._progs.shadow, "u_light_vp").write(light_vp.T.astype("f4").tobytes())
        for it in drawn:  # meshes cast shadows; point clouds carry their captured shading already
            if it["kind"] == "mesh":
                uniform(self._progs.shadow, "u_model").write(models[it["name"]].T.astype("f4").tobytes())
                it["svao"].render()

    def _draw_view(self, cam: Camera, slot: int, drawn, models, centres, light_vp, to_light, lo, hi, overlay_vao):
        """Issue the draws of one view into framebuffer set ``slot``; returns the framebuffer to read."""
        W, H = cam.width, cam.height
        main, over, _ = self._targets(W, H, slot)
        view = cam.world_to_cam
        corners = aabb_corners(np.stack([lo, hi]))
        zc = corners @ view[:3, :3].T + view[:3, 3]
        zc = zc[:, 2]
        far = max(float(zc.max()) * 1.05, 1e-2)
        near = max(float(zc.min()) * 0.95, far * 1e-4, 1e-3)
        proj = gl_projection(cam, near, far)
        vp = (proj @ view).T.astype("f4").tobytes()
        main.use()
        main.viewport = (0, 0, W, H)
        # one full-screen pass clears everything: colour, id -1, depth 0 and the depth buffer (far plane);
        # a float clear colour cannot fill the integer attachment
        self.ctx.depth_func = "1"
        uniform(self._progs.background, "u_bg").value = self.background
        self._bg_vao.render(vertices=3)
        self.ctx.depth_func = "<"
        cam_pos = cam.position.astype("f4")
        pp = self._progs.points
        light = light_vp.T.astype("f4").tobytes()
        view_b = view.T.astype("f4").tobytes()
        for mp in self._progs.mesh_programs():
            set_uniform(mp, "u_vp", vp)
            set_uniform(mp, "u_view", view_b)
            set_uniform(mp, "u_light_vp", light)
            set_uniform(mp, "u_cam_pos", tuple(cam_pos))
            set_uniform(mp, "u_to_light", tuple(to_light.astype("f4")))
            set_uniform(mp, "u_up", tuple(self.scene.frame.up_vec.astype("f4")))
            set_uniform(mp, "u_shadow", 1)
            set_uniform(mp, "u_tex", 0)
            set_uniform(mp, "u_texel", 1.0 / self._shadow_size)
        self._shadow_tex.use(1)
        set_uniform(pp, "u_vp", vp)
        set_uniform(pp, "u_view", view_b)
        set_uniform(pp, "u_focal", float(cam.fy))
        # front to back, scenery (large supports) last: hidden fragments fail the depth test early
        order = sorted(
            drawn,
            key=lambda it: (
                self.scene.objects[it["index"]].scenery,
                float(view[2, :3] @ centres[it["name"]] + view[2, 3]),
            ),
        )
        for it in order:
            model = models[it["name"]].T.astype("f4").tobytes()
            if it["kind"] == "points":
                set_uniform(pp, "u_model", model)
                set_uniform(pp, "u_id", it["index"])
                count, radius = point_lod(it, models[it["name"]], cam, self.lod_spacing_px)
                set_uniform(pp, "u_radius", radius)
                it["vao"].render(mode=0, vertices=count)
            else:
                mp = self._progs.mesh if it["tex"] is None else self._progs.textured
                set_uniform(mp, "u_model", model)
                set_uniform(mp, "u_id", it["index"])
                if it["tex"] is not None:
                    it["tex"].use(0)
                it["vao"].render()
        if overlay_vao is not None:
            over.use()
            uniform(self._progs.overlay, "u_vp").write(vp)
            uniform(self._progs.overlay, "u_cam_pos").value = tuple(cam_pos)
            overlay_vao.render()
        return main

    def _read_view(self, main, cam: Camera, number: int) -> RenderedView:
        import cv2

        W, H = cam.width, cam.height
        # the projection renders upside down, so GL's bottom-first rows come out top-first
        rgba = np.empty((H, W, 4), np.uint8)
        ids = np.empty((H, W), np.int32)
        depth = np.empty((H, W), np.float32)
        main.read_into(rgba, components=4, attachment=0)
        main.read_into(ids, components=1, attachment=1, dtype="i4")
        main.read_into(depth, components=1, attachment=2, dtype="f4")
        rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
        return RenderedView(rgb=rgb, ids=ids, depth=depth, camera=cam, number=number)

    # -- lifetime
    def close(self) -> None:
        """Release GL objects of this renderer (the shared context stays)."""
        if self._closed:
            return
        owned = self._owned()
        with gl_current(self.ctx):
            for obj in owned:
                obj.release()
        self._items, self._fbos, self._closed = [], {}, True

    def _owned(self) -> list:
        """This renderer's GL objects (the shader programs and the shadow map are the context's, shared: not these)."""
        owned = [it[k] for it in self._items for k in ("vao", "svao", "vbo", "tex") if it.get(k) is not None]
        owned += [x for main, over, attachments in self._fbos.values() for x in (main, over, *attachments)]
        owned.append(self._bg_vao)
        return owned

    def __del__(self) -> None:  # a forgotten close() must not leak GL memory in the shared context
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            release_later(self._owned())  # no GL here: see release_later
        except (AttributeError, TypeError):  # built only in part, or collected at interpreter exit
            pass

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
