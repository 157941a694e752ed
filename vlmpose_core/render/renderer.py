"""A headless renderer (moderngl on EGL, Mesa llvmpipe); cameras live in ``camera.py``.

``Camera`` and ``orbit_cameras`` are re-exported here, so ``from vlmpose_core.render.renderer
import Camera`` keeps working.

:class:`Renderer` uploads a scene once and then renders any number of views per call:
lit, textured RGB with a shadow map from a key light, a per-pixel object-id mask
(visible surfaces only) and metric depth along the camera z, all from one pass. The GL
context is process-wide and guarded by a lock, so renderers may be built and used from
any thread, several at once.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.model import Poses, Scene

BACKGROUND_RGB = (0.96, 0.96, 0.95)
_EGL_HELP = ("no headless OpenGL (EGL) context could be created ({why}); install Mesa's EGL, e.g. "
             "'apt-get install -y libegl1 libegl-mesa0 libgl1-mesa-dri', then retry")


from vlmpose_core.geometry.camera import Camera, _aabb_corners, intrinsics_from_lens, orbit_cameras  # noqa: F401 (re-exported)


# ----------------------------------------------------------------------------- GL context

_GL_LOCK = threading.RLock()
_GL_CTX = None


def gl_context():
    """The process-wide moderngl EGL context (created on first use). Use it under :data:`_GL_LOCK`."""
    global _GL_CTX
    with _GL_LOCK:
        if _GL_CTX is None:
            try:
                import moderngl
            except ImportError as exc:  # pragma: no cover - dependency of the package
                raise VlmposeError(f"the renderer needs moderngl ({exc}); run 'pip install moderngl'") from None
            try:
                ctx = moderngl.create_standalone_context(backend="egl", require=330)
            except Exception as exc:  # noqa: BLE001 - any failure here means no EGL
                raise VlmposeError(_EGL_HELP.format(why=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)) from None
            ctx.__exit__(None, None, None)  # not current on the creating thread; every user enters it
            _GL_CTX = ctx
        return _GL_CTX


_GL_DEPTH = threading.local()


@contextmanager
def _GLCurrent(ctx):
    """Hold the GL lock with ``ctx`` current on this thread; re-entrant per thread."""
    with _GL_LOCK:
        depth = getattr(_GL_DEPTH, "n", 0)
        if depth == 0:
            ctx.__enter__()
        _GL_DEPTH.n = depth + 1
        try:
            yield ctx
        finally:
            _GL_DEPTH.n = depth
            if depth == 0:
                ctx.__exit__(None, None, None)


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


# ----------------------------------------------------------------------------- geometry upload

def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray | None]:
    """Flatten a trimesh into per-corner vertex data for drawing.

    Returns ``data`` (3F, 12) float32 rows ``[x y z, nx ny nz, u v, r g b a]`` (object
    frame; colours 0..1, multiplied with the texture) and ``image`` (H, W, 4) uint8 (row 0
    = top) or None. Corners whose vertex normal bends more than ~37 degrees from the face
    normal use the face normal, so boxes keep sharp edges.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 12), np.float32), None
    fn = np.asarray(mesh.face_normals, dtype=np.float64)
    vn = np.asarray(mesh.vertex_normals, dtype=np.float64)
    corner_n = vn[f]
    sharp = (corner_n * fn[:, None, :]).sum(-1) < 0.8
    corner_n = np.where(sharp[..., None], fn[:, None, :], corner_n)
    from vlmpose_core.scene.visuals import flat_color_of, texture_of

    uv = np.zeros((len(f), 3, 2))
    image = None
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        col = np.asarray(visual.vertex_colors, dtype=float)[f] / 255.0
    elif kind == "face":
        col = np.repeat(np.asarray(visual.face_colors, dtype=float)[:, None, :] / 255.0, 3, axis=1)
    else:
        textured = texture_of(mesh)
        # a glTF base colour factor tints its texture; an OBJ texture replaces the diffuse colour
        factor = getattr(getattr(visual, "material", None), "baseColorFactor", None)
        rgba = flat_color_of(mesh) if textured is None else (
            np.asarray(factor, dtype=np.uint8) if factor is not None else np.full(4, 255, np.uint8))
        col = np.broadcast_to(rgba.astype(float)[:4] / 255.0, (len(f), 3, 4))
        if textured is not None:
            uv = np.nan_to_num(textured[0])[f]
            image = np.asarray(textured[1].convert("RGBA"), dtype=np.uint8)
    data = np.concatenate([v[f], corner_n, uv, col], axis=2).reshape(-1, 12)
    return data.astype(np.float32), image


_SPLAT_FACTOR = 1.1


def point_arrays(obj) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 object-frame points and (N, 3) float32 colours in 0..1 of a point object."""
    pts = np.asarray(obj.points, dtype=np.float32).reshape(-1, 3)
    if obj.point_colors is None:
        cols = np.full((len(pts), 3), 0.7, np.float32)
    else:
        cols = np.asarray(obj.point_colors, dtype=np.float32).reshape(-1, 3)
        if cols.max(initial=0) > 1.0:
            cols = cols / 255.0
    return pts, cols


def splat_radius(points: np.ndarray, sample: int = 2000) -> float:
    """Splat radius in metres that closes a cloud's surface: 1.1 x the median 4th-neighbour distance.

    That covers a regular grid (RGB-D lifting: radius 1.1 x spacing) and about 99 % of a
    uniformly random surface sample."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.005
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    pick = pts[rng.choice(len(pts), size=min(sample, len(pts)), replace=False)]
    d, _ = cKDTree(pts).query(pick, k=min(5, len(pts)))
    spacing = float(np.median(d[:, -1]))
    return max(_SPLAT_FACTOR * spacing, 1e-4)


# ----------------------------------------------------------------------------- shaders

_V = "#version 330\n"
_OUTPUTS = ("layout(location = 0) out vec4 f_rgb;\nlayout(location = 1) out int f_id;\n"
            "layout(location = 2) out float f_depth;\n")  # colour, object id, depth along camera z

_MESH_VS = _V + """
uniform mat4 u_vp; uniform mat4 u_model; uniform mat4 u_light_vp; uniform mat4 u_view;
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv; in vec4 in_col;
out vec3 v_world; out vec3 v_nrm; out vec2 v_uv; out vec4 v_col; out vec4 v_light; out float v_z;
void main() {
    vec4 w = u_model * vec4(in_pos, 1.0);
    v_world = w.xyz; v_nrm = mat3(u_model) * in_nrm; v_uv = in_uv; v_col = in_col;
    v_light = u_light_vp * w; v_z = (u_view * w).z;
    gl_Position = u_vp * w;
}
"""

_MESH_FS = _V + _OUTPUTS + """
uniform sampler2D u_tex; uniform sampler2DShadow u_shadow;
uniform vec3 u_cam_pos; uniform vec3 u_to_light; uniform vec3 u_up;
uniform int u_id; uniform float u_texel;
in vec3 v_world; in vec3 v_nrm; in vec2 v_uv; in vec4 v_col; in vec4 v_light; in float v_z;
void main() {
#ifdef TEXTURED
    vec4 albedo = texture(u_tex, v_uv) * v_col;
#else
    vec4 albedo = v_col;
#endif
    vec3 n = normalize(v_nrm);
    vec3 V = normalize(u_cam_pos - v_world);
    if (dot(n, V) < 0.0) n = -n;  // two-sided: thin shells and open meshes light from both sides
    float ndl = max(dot(n, u_to_light), 0.0);
    vec3 s = v_light.xyz / v_light.w * 0.5 + 0.5;
    float slope = clamp(sqrt(max(1.0 - ndl * ndl, 0.0)) / max(ndl, 0.05), 0.0, 6.0);
    float sh = texture(u_shadow, vec3(s.xy, s.z - u_texel * (1.5 + 1.5 * slope)));  // linear: 2x2 PCF
    vec3 ambient = mix(vec3(0.30, 0.29, 0.28), vec3(0.50, 0.51, 0.54), 0.5 + 0.5 * dot(n, u_up));
    float spec = pow(max(dot(n, normalize(u_to_light + V)), 0.0), 48.0) * 0.18 * sh;
    float fill = 0.14 * max(dot(n, V), 0.0);
    f_rgb = vec4(min(albedo.rgb * (ambient + 0.78 * ndl * sh + fill) + vec3(spec), vec3(1.0)), 1.0);
    f_id = u_id; f_depth = v_z;
}
"""

_POINT_VS = _V + """
uniform mat4 u_vp; uniform mat4 u_model; uniform mat4 u_view; uniform float u_focal; uniform float u_radius;
in vec3 in_pos; in vec3 in_col;
out vec3 v_col; out float v_z;
void main() {
    vec4 w = u_model * vec4(in_pos, 1.0);
    v_z = (u_view * w).z; v_col = in_col;
    gl_Position = u_vp * w;
    gl_PointSize = clamp(2.0 * u_radius * u_focal / max(v_z, 1e-4), 1.0, 64.0);  // splat sized by depth
}
"""

_POINT_FS = _V + _OUTPUTS + """
uniform int u_id;
in vec3 v_col; in float v_z;
void main() {
    vec2 d = gl_PointCoord * 2.0 - 1.0;
    if (dot(d, d) > 1.0) discard;  // round splats
    f_rgb = vec4(v_col, 1.0); f_id = u_id; f_depth = v_z;
}
"""

_SHADOW_VS = _V + """
uniform mat4 u_light_vp; uniform mat4 u_model;
in vec3 in_pos;
void main() { gl_Position = u_light_vp * u_model * vec4(in_pos, 1.0); }
"""
_SHADOW_FS = _V + "void main() { }\n"

_BG_VS = _V + """
void main() {  // one triangle covering the screen, on the far plane
    gl_Position = vec4(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1), 1.0, 1.0);
}
"""
_BG_FS = _V + _OUTPUTS + """
uniform vec3 u_bg;
void main() { f_rgb = vec4(u_bg, 1.0); f_id = -1; f_depth = 0.0; }
"""

_OVERLAY_VS = _V + """
uniform mat4 u_vp;
in vec3 in_pos; in vec3 in_nrm; in vec3 in_col;
out vec3 v_world; out vec3 v_nrm; out vec3 v_col;
void main() { v_world = in_pos; v_nrm = in_nrm; v_col = in_col; gl_Position = u_vp * vec4(in_pos, 1.0); }
"""
_OVERLAY_FS = _V + """
uniform vec3 u_cam_pos;
in vec3 v_world; in vec3 v_nrm; in vec3 v_col;
layout(location = 0) out vec4 f_rgb;
void main() {  // nearly flat colour, so the arrows read as exactly red, green and blue
    float l = abs(dot(normalize(v_nrm), normalize(u_cam_pos - v_world)));
    f_rgb = vec4(v_col * (0.72 + 0.28 * l), 1.0);
}
"""


class Renderer:
    """Renders a :class:`Scene` headlessly; geometry and textures are uploaded once.

    Safe to use from any thread; calls are serialised on the process-wide GL lock.
    """

    def __init__(self, scene: Scene, *, shadow_size: int = 2048, background: Sequence[float] = BACKGROUND_RGB,
                 warm_up: bool = True, lod_spacing_px: float = 1.5) -> None:
        import moderngl

        self.scene = scene
        self.lod_spacing_px = float(lod_spacing_px)
        self.background = tuple(float(c) for c in background)
        self._shadow_size = int(shadow_size)
        self._fbos: dict[tuple[int, int], tuple] = {}
        self._closed = False
        ctx = gl_context()
        with _GLCurrent(ctx):
            self.ctx = ctx
            # no discard in these shaders, so llvmpipe can reject hidden fragments before shading them
            self._mesh_prog = ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
            self._tex_prog = ctx.program(vertex_shader=_MESH_VS,
                                         fragment_shader=_MESH_FS.replace(_V, _V + "#define TEXTURED\n", 1))
            self._point_prog = ctx.program(vertex_shader=_POINT_VS, fragment_shader=_POINT_FS)
            self._shadow_prog = ctx.program(vertex_shader=_SHADOW_VS, fragment_shader=_SHADOW_FS)
            self._overlay_prog = ctx.program(vertex_shader=_OVERLAY_VS, fragment_shader=_OVERLAY_FS)
            self._bg_prog = ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
            self._bg_vao = ctx.vertex_array(self._bg_prog, [])
            self._shadow_tex = ctx.depth_texture((self._shadow_size,) * 2)
            self._shadow_tex.compare_func = "<="
            self._shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self._shadow_tex.repeat_x = self._shadow_tex.repeat_y = False
            self._shadow_fbo = ctx.framebuffer(depth_attachment=self._shadow_tex)
            self._items = []
            for index, obj in enumerate(scene.objects):
                self._items.append(self._upload(index, obj))
        if warm_up and scene.objects:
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

    # -- upload
    def _upload(self, index: int, obj) -> dict:
        ctx = self.ctx
        if obj.kind == "points":
            pts, cols = point_arrays(obj)
            # shuffled once, so any prefix is a uniform subsample (level of detail per view)
            order = np.random.default_rng(0).permutation(len(pts))
            pts, cols = pts[order], cols[order]
            vbo = ctx.buffer(np.concatenate([pts, cols], axis=1).astype("f4").tobytes())
            vao = ctx.vertex_array(self._point_prog, [(vbo, "3f 3f", "in_pos", "in_col")])
            return {"kind": "points", "vbo": vbo, "vao": vao, "svao": None, "tex": None,
                    "radius": splat_radius(pts), "count": len(pts), "centre": pts.mean(axis=0) if len(pts) else np.zeros(3),
                    "name": obj.name, "index": index}
        arrays, image = mesh_arrays(obj.mesh)
        if len(arrays) == 0:
            return {"kind": "empty", "vbo": None, "vao": None, "svao": None, "tex": None, "name": obj.name, "index": index}
        vbo = ctx.buffer(arrays.tobytes())
        prog = self._mesh_prog if image is None else self._tex_prog
        vao = ctx.vertex_array(prog, [(vbo, "3f 3f 2f 4f", "in_pos", "in_nrm", "in_uv", "in_col")],
                                    skip_errors=True)
        svao = ctx.vertex_array(self._shadow_prog, [(vbo, "3f 36x", "in_pos")])
        tex = None
        if image is not None:
            import moderngl

            tex = ctx.texture(image.shape[1::-1], 4, np.ascontiguousarray(image[::-1]).tobytes())
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        return {"kind": "mesh", "vbo": vbo, "vao": vao, "svao": svao, "tex": tex, "name": obj.name, "index": index}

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
    def render(self, cameras: Sequence[Camera], *, poses: Poses | None = None, axes=None, number_views: bool = True,
               hidden: Iterable[str] = (), first_number: int = 1) -> list[RenderedView]:
        """Render each camera; returns one :class:`RenderedView` per camera, numbered from ``first_number``.

        poses : name -> (4, 4) current object->world (missing names keep the initial pose).
        axes : an ``overlay.AxisArrows`` (or a target name, which uses that object's Eq. 4
            length from its initial AABB) drawn into the 3D scene; occluded like geometry,
            never written into ``ids``/``depth``.
        number_views : draw the view number in each image's top-left corner.
        hidden : names of objects not to draw.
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
        centres = {it["name"]: self.scene.objects[it["index"]].world_aabb(models[it["name"]]).mean(axis=0) for it in drawn}
        light_vp, to_light = self._light_matrix(lo, hi)
        views: list[RenderedView] = []
        with _GLCurrent(self.ctx):
            ctx = self.ctx
            ctx.enable(moderngl.DEPTH_TEST | moderngl.PROGRAM_POINT_SIZE)
            ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            self._shadow_pass(drawn, models, light_vp)
            overlay_vao = None
            if axes is not None:
                obuf = ctx.buffer(np.concatenate([axes.vertices, axes.normals, axes.colors.astype("f4") / 255.0],
                                                 axis=1).astype("f4").tobytes())
                overlay_vao = ctx.vertex_array(self._overlay_prog, [(obuf, "3f 3f 3f", "in_pos", "in_nrm", "in_col")])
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
        if number_views:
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
        cam = Camera.look_at(centre + 2.0 * radius * to_light, centre, fr.front_vec if abs(to_light @ fr.up_vec) > 0.99 else fr.up_vec,
                             width=16, height=16)
        view = cam.world_to_cam
        # orthographic: camera x,y in [-r, r], z in [r, 3r] (OpenCV camera: y down -> flip)
        proj = np.diag([1.0 / radius, -1.0 / radius, 1.0 / radius, 1.0])
        proj[2, 3] = -2.0
        return proj @ view, to_light

    def _shadow_pass(self, drawn, models, light_vp) -> None:
        self._shadow_fbo.use()
        self._shadow_fbo.clear(depth=1.0)
        self._shadow_prog["u_light_vp"].write(light_vp.T.astype("f4").tobytes())
        for it in drawn:  # meshes cast shadows; point clouds carry their captured shading already
            if it["kind"] == "mesh":
                self._shadow_prog["u_model"].write(models[it["name"]].T.astype("f4").tobytes())
                it["svao"].render()

    def _draw_view(self, cam: Camera, slot: int, drawn, models, centres, light_vp, to_light, lo, hi, overlay_vao):
        """Issue the draws of one view into framebuffer set ``slot``; returns the framebuffer to read."""
        W, H = cam.width, cam.height
        main, over, _ = self._targets(W, H, slot)
        view = cam.world_to_cam
        corners = _aabb_corners(np.stack([lo, hi]))
        zc = corners @ view[:3, :3].T + view[:3, 3]
        zc = zc[:, 2]
        far = max(float(zc.max()) * 1.05, 1e-2)
        near = max(float(zc.min()) * 0.95, far * 1e-4, 1e-3)
        proj = _gl_projection(cam, near, far)
        vp = (proj @ view).T.astype("f4").tobytes()
        main.use()
        main.viewport = (0, 0, W, H)
        # one full-screen pass clears everything: colour, id -1, depth 0 and the depth buffer (far plane);
        # a float clear colour cannot fill the integer attachment
        self.ctx.depth_func = "1"
        self._bg_prog["u_bg"].value = self.background
        self._bg_vao.render(vertices=3)
        self.ctx.depth_func = "<"
        cam_pos = cam.position.astype("f4")
        pp = self._point_prog
        light = light_vp.T.astype("f4").tobytes()
        view_b = view.T.astype("f4").tobytes()
        for mp in (self._mesh_prog, self._tex_prog):
            _set(mp, "u_vp", vp)
            _set(mp, "u_view", view_b)
            _set(mp, "u_light_vp", light)
            _set(mp, "u_cam_pos", tuple(cam_pos))
            _set(mp, "u_to_light", tuple(to_light.astype("f4")))
            _set(mp, "u_up", tuple(self.scene.frame.up_vec.astype("f4")))
            _set(mp, "u_shadow", 1)
            _set(mp, "u_tex", 0)
            _set(mp, "u_texel", 1.0 / self._shadow_size)
        self._shadow_tex.use(1)
        _set(pp, "u_vp", vp)
        _set(pp, "u_view", view_b)
        _set(pp, "u_focal", float(cam.fy))
        # front to back, scenery (large supports) last: hidden fragments fail the depth test early
        order = sorted(drawn, key=lambda it: (self.scene.objects[it["index"]].scenery,
                                              float(view[2, :3] @ centres[it["name"]] + view[2, 3])))
        for it in order:
            model = models[it["name"]].T.astype("f4").tobytes()
            if it["kind"] == "points":
                _set(pp, "u_model", model)
                _set(pp, "u_id", it["index"])
                count, radius = self._point_lod(it, models[it["name"]], cam)
                _set(pp, "u_radius", radius)
                it["vao"].render(mode=0, vertices=count)
            else:
                mp = self._mesh_prog if it["tex"] is None else self._tex_prog
                _set(mp, "u_model", model)
                _set(mp, "u_id", it["index"])
                if it["tex"] is not None:
                    it["tex"].use(0)
                it["vao"].render()
        if overlay_vao is not None:
            over.use()
            self._overlay_prog["u_vp"].write(vp)
            self._overlay_prog["u_cam_pos"].value = tuple(cam_pos)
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

    def _point_lod(self, item: dict, model: np.ndarray, cam: Camera) -> tuple[int, float]:
        """How many of a cloud's (shuffled) points to draw in ``cam`` and their splat radius (metres).

        Where the cloud is denser on screen than ``lod_spacing_px`` between points, a uniform
        prefix is drawn with proportionally larger splats: same coverage, far fewer points.
        """
        scale = float(np.cbrt(abs(np.linalg.det(model[:3, :3])))) or 1.0
        radius = float(item["radius"]) * scale
        n = int(item["count"])
        centre = model[:3, :3] @ item["centre"] + model[:3, 3]
        z = float((cam.world_to_cam[:3, :3] @ centre + cam.world_to_cam[:3, 3])[2])
        if z <= 1e-6 or n == 0:
            return n, radius
        spacing_px = (radius / _SPLAT_FACTOR) * cam.fy / z
        if spacing_px >= self.lod_spacing_px:
            return n, radius
        fraction = (spacing_px / self.lod_spacing_px) ** 2
        count = max(1, min(n, int(np.ceil(n * fraction))))
        return count, radius * float(np.sqrt(n / count))

    # -- lifetime
    def close(self) -> None:
        """Release GL objects of this renderer (the shared context stays)."""
        if self._closed:
            return
        owned = [it[k] for it in self._items for k in ("vao", "svao", "vbo", "tex") if it.get(k) is not None]
        owned += [x for main, over, attachments in self._fbos.values() for x in (main, over, *attachments)]
        owned += [self._bg_vao, self._bg_prog, self._shadow_fbo, self._shadow_tex, self._mesh_prog, self._tex_prog,
                  self._point_prog, self._shadow_prog, self._overlay_prog]
        with _GLCurrent(self.ctx):
            for obj in owned:
                obj.release()
        self._items, self._fbos, self._closed = [], {}, True

    def __del__(self) -> None:  # a forgotten close() must not leak GL memory in the shared context
        try:
            if not getattr(self, "_closed", True):
                self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown or context already gone
            pass

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _set(prog, name: str, value) -> None:
    """Set a uniform if the program uses it (GLSL compilers drop unused ones)."""
    if name in prog:
        if isinstance(value, bytes):
            prog[name].write(value)
        else:
            prog[name].value = value


def _gl_projection(cam: Camera, near: float, far: float) -> np.ndarray:
    """(4, 4) OpenCV camera coordinates -> GL clip space, matching :meth:`Camera.project` pixel centres."""
    W, H = cam.width, cam.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * cam.fx / W
    P[0, 2] = 2.0 * (cam.cx + 0.5) / W - 1.0
    P[1, 1] = 2.0 * cam.fy / H  # image row 0 at GL's bottom row: read-back needs no flip
    P[1, 2] = 2.0 * (cam.cy + 0.5) / H - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P
