"""The GLSL programs of the renderer: lit (optionally textured) meshes, point splats, the
shadow map, the background clear and the axis overlay.

Every scene program writes three targets: colour, object id (``int``, -1 background) and
depth along the camera z (metres, 0 background).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # only for the annotations: moderngl is imported where a context is made
    import moderngl

_V = "#version 330\n"
_OUTPUTS = (
    "layout(location = 0) out vec4 f_rgb;\nlayout(location = 1) out int f_id;\n"
    "layout(location = 2) out float f_depth;\n"
)  # colour, object id, depth along camera z

_MESH_VS = (
    _V
    + """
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
)

_MESH_FS = (
    _V
    + _OUTPUTS
    + """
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
)

_POINT_VS = (
    _V
    + """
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
)

_POINT_FS = (
    _V
    + _OUTPUTS
    + """
uniform int u_id;
in vec3 v_col; in float v_z;
void main() {
    vec2 d = gl_PointCoord * 2.0 - 1.0;
    if (dot(d, d) > 1.0) discard;  // round splats
    f_rgb = vec4(v_col, 1.0); f_id = u_id; f_depth = v_z;
}
"""
)

_SHADOW_VS = (
    _V
    + """
uniform mat4 u_light_vp; uniform mat4 u_model;
in vec3 in_pos;
void main() { gl_Position = u_light_vp * u_model * vec4(in_pos, 1.0); }
"""
)
_SHADOW_FS = _V + "void main() { }\n"

_BG_VS = (
    _V
    + """
void main() {  // one triangle covering the screen, on the far plane
    gl_Position = vec4(float((gl_VertexID & 1) * 4 - 1), float((gl_VertexID & 2) * 2 - 1), 1.0, 1.0);
}
"""
)
_BG_FS = (
    _V
    + _OUTPUTS
    + """
uniform vec3 u_bg;
void main() { f_rgb = vec4(u_bg, 1.0); f_id = -1; f_depth = 0.0; }
"""
)

_OVERLAY_VS = (
    _V
    + """
uniform mat4 u_vp;
in vec3 in_pos; in vec3 in_nrm; in vec3 in_col;
out vec3 v_world; out vec3 v_nrm; out vec3 v_col;
void main() { v_world = in_pos; v_nrm = in_nrm; v_col = in_col; gl_Position = u_vp * vec4(in_pos, 1.0); }
"""
)
_OVERLAY_FS = (
    _V
    + """
uniform vec3 u_cam_pos;
in vec3 v_world; in vec3 v_nrm; in vec3 v_col;
layout(location = 0) out vec4 f_rgb;
void main() {  // nearly flat colour, so the arrows read as exactly red, green and blue
    float l = abs(dot(normalize(v_nrm), normalize(u_cam_pos - v_world)));
    f_rgb = vec4(v_col * (0.72 + 0.28 * l), 1.0);
}
"""
)


_SHARED: dict[int, "ShaderPrograms"] = {}
"""id(GL context) -> its programs (the process has one context: :func:`vlmpose_core.render.gl.gl_context`)."""


@dataclass(frozen=True)
class ShaderPrograms:
    """The compiled programs, one set per GL context, shared by every
    :class:`~vlmpose_core.render.renderer.Renderer` in it (each render sets every uniform it uses
    while it holds the context's lock, so renderers never see each other's values)."""

    mesh: moderngl.Program
    textured: moderngl.Program
    points: moderngl.Program
    shadow: moderngl.Program
    overlay: moderngl.Program
    background: moderngl.Program

    @classmethod
    def compile(cls, ctx) -> "ShaderPrograms":
        """Compile every program in ``ctx`` (call with the context current)."""
        # no discard in the mesh shaders, so llvmpipe can reject hidden fragments before shading them
        return cls(
            mesh=ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS),
            textured=ctx.program(
                vertex_shader=_MESH_VS, fragment_shader=_MESH_FS.replace(_V, _V + "#define TEXTURED\n", 1)
            ),
            points=ctx.program(vertex_shader=_POINT_VS, fragment_shader=_POINT_FS),
            shadow=ctx.program(vertex_shader=_SHADOW_VS, fragment_shader=_SHADOW_FS),
            overlay=ctx.program(vertex_shader=_OVERLAY_VS, fragment_shader=_OVERLAY_FS),
            background=ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS),
        )

    @classmethod
    def shared(cls, ctx) -> tuple["ShaderPrograms", bool]:
        """The programs of ``ctx`` (compiled on first use, with it current); True when just compiled.

        Compiling (and llvmpipe's first draw with each program) costs ~0.1 s: once per
        process instead of once per renderer, e.g. once per benchmark worker, not per episode.
        """
        key = id(ctx)
        if key not in _SHARED:
            _SHARED[key] = cls.compile(ctx)
            return _SHARED[key], True
        return _SHARED[key], False

    def mesh_programs(self) -> tuple:
        """The untextured and the textured mesh program (they share their uniforms)."""
        return self.mesh, self.textured

    def release(self) -> None:
        for prog in (self.mesh, self.textured, self.points, self.shadow, self.overlay, self.background):
            prog.release()
