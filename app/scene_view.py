"""The 3D part of one browser tab: scene objects, the target, ghosts, the axis overlay and camera frusta.

Each tab has its own :class:`SceneView` on its client's scene API (``client.scene``), so one
tab's selection, drag preview or camera view never changes another tab's.

Geometry goes to the browser once per node (``add_mesh_*`` / ``add_point_cloud``); a pose
change afterwards only sets the node's ``position`` / ``wxyz``. Ghosts (one per proposer
iteration) are created once per iteration number and then moved. Thumbnails on the frusta
are size-capped JPEGs. All poses are (4, 4) object->world in metres.
"""

from __future__ import annotations

import colorsys
import math
import threading
from collections import OrderedDict
from typing import Any, Callable, Sequence

import numpy as np
import viser.transforms as vtf

from vlmpose_core.geometry.frame import AXIS_COLORS_RGB
from vlmpose_core.scene.model import Scene

THUMBNAIL_MAX_PX = 256
"""Longest side of a frustum thumbnail sent to the page."""
GIZMO_PIXELS = 110
"""On-screen size of the drag gizmo in pixels, whatever the zoom (sized by the object it was about 25 px)."""
GHOST_OPACITY = 0.3
FRUSTUM_SCALE = 0.045
"""Frustum depth as a fraction of the scene's radius: small enough not to cover the scene from the
default camera, large enough that the thumbnail on it can be read when zoomed in. The supporting
view's frustum has the same size; it stands out by colour and line weight."""
SCENERY_SEGMENT_COLOR = (200, 200, 200)
SHADOWS_BY_DEFAULT = False
"""Whether a tab opens with shadows and soft light (the default lights cast shadows, the environment map
lights the objects). Off: where WebGL is drawn on the CPU (a browser without a GPU, headless Chromium) each
frame of the kitchen scene costs about half as much without the shadow cascades and the environment map,
and the page's main thread waits for every frame; the Objects tab turns them on."""
SOFT_LIGHT_HDRI = "city"
"""The environment map with shadows on: viser's built-in default (the look before either was turned off)."""
FILL_LIGHTS = ((1.6, 0.9, 0.4, 2.0), (-1.0, 0.5, -1.0, 0.8))
"""Directional lights (front, up, right: where each shines from; intensity) standing in for the environment
map while it is off: one from the default camera's side, a weaker one from behind. The meshes are metallic
(glTF's default material), so ambient and hemisphere lights do not reach them; a directional light without
shadows costs little per frame."""


def pose_to_viser(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) object->world -> (wxyz (4,), position (3,)) for a viser node."""
    m = np.asarray(pose, dtype=float).reshape(4, 4)
    return vtf.SO3.from_matrix(m[:3, :3]).wxyz, m[:3, 3].copy()


def viser_to_pose(wxyz: Sequence[float], position: Sequence[float]) -> np.ndarray:
    """(wxyz (4,), position (3,)) of a viser node -> (4, 4) object->world."""
    m = np.eye(4)
    m[:3, :3] = vtf.SO3(np.asarray(wxyz, dtype=float)).as_matrix()
    m[:3, 3] = np.asarray(position, dtype=float)
    return m


def iteration_color(i: int) -> tuple[int, int, int]:
    """A distinct RGB colour for iteration ``i`` (0-based), stepping round the hue circle."""
    r, g, b = colorsys.hsv_to_rgb((0.08 + 0.17 * i) % 1.0, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def cap_image(pixels: np.ndarray, max_px: int = THUMBNAIL_MAX_PX) -> np.ndarray:
    """(H, W, 3) uint8 -> the same image shrunk so its longest side is at most ``max_px``."""
    img = np.asarray(pixels)
    h, w = img.shape[:2]
    scale = max(h, w) / float(max_px)
    if scale <= 1.0:
        return img
    from PIL import Image

    size = (max(1, round(w / scale)), max(1, round(h / scale)))
    return np.asarray(Image.fromarray(img[..., :3].astype(np.uint8)).resize(size, Image.Resampling.BILINEAR))


SHRINK_BASE_PX = 512
"""The largest size the page shows (the supporting view); the smaller ones are made from it."""
CAPPED_CACHE_BYTES = 48 * 2**20
"""Shrunk images kept for the page, JPEG-encoded: a step of 10 views of 1024 px at the three sizes the page
uses (10 frustum pictures of 256 px, 10 thumbnails of 160 px, one supporting view of 512 px) is about
0.2 MB, so the evaluations of a 700-step chain are kept and a jump back to any step shown before decodes no
PNG. With the 16 MB of read images (``server.IMAGE_CACHE_BYTES``) the viewer keeps at most 64 MB of images."""
PREVIEW_JPEG_QUALITY = 92
"""Quality of the kept previews (viser encodes what the page gets again, as JPEG of quality 75-80)."""


class CappedImages:
    """Images shrunk for the page (thumbnails, the supporting view, frustum pictures), each made once per
    (image, longest side) and kept JPEG-encoded in a bounded LRU shared by every tab (least recently used
    dropped first).

    key : what identifies the image, e.g. (session folder, step id, 0-based view); None: not cached.
    pixels : (H, W, 3) uint8, or a function giving it, called only when the size asked for is not kept.
    """

    def __init__(self, max_bytes: int = CAPPED_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._cache: OrderedDict[tuple, bytes] = OrderedDict()
        self._sizes: dict[Any, int] = {}  # image key -> how many of its sizes are kept
        self._bytes = 0
        self._lock = threading.Lock()  # tabs redraw on viser's threads and the redraw thread

    def holds(self, key: Any) -> bool:
        """Whether some size of image ``key`` is kept (its step was read and shown before)."""
        with self._lock:
            return key in self._sizes

    def get(self, key: Any, pixels: np.ndarray | Callable[[], np.ndarray], max_px: int) -> np.ndarray:
        """``pixels`` shrunk to a longest side of at most ``max_px``."""
        if key is None:
            return cap_image(_resolve(pixels), max_px)
        full = (key, int(max_px))
        with self._lock:
            data = self._cache.get(full)
            if data is not None:
                self._cache.move_to_end(full)
        if data is not None:
            return _decode_jpeg(data)
        small = cap_image(_resolve(pixels), max_px)
        data = _encode_jpeg(small)
        with self._lock:
            if full not in self._cache:
                self._cache[full] = data
                self._sizes[key] = self._sizes.get(key, 0) + 1
                self._bytes += len(data)
                while self._bytes > self.max_bytes and len(self._cache) > 1:
                    (old, _), dropped = self._cache.popitem(last=False)
                    self._bytes -= len(dropped)
                    self._sizes[old] -= 1
                    if not self._sizes[old]:
                        del self._sizes[old]
        return small


def _resolve(pixels: np.ndarray | Callable[[], np.ndarray]) -> np.ndarray:
    return pixels() if callable(pixels) else pixels


def _encode_jpeg(pixels: np.ndarray) -> bytes:
    import cv2

    bgr = pixels if pixels.ndim == 2 else np.ascontiguousarray(pixels[..., 2::-1])
    _, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, PREVIEW_JPEG_QUALITY])
    return data.tobytes()


def _decode_jpeg(data: bytes) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:  # pragma: no cover - the bytes are this module's own JPEG
        raise ValueError("not a JPEG image")
    return np.ascontiguousarray(bgr[..., ::-1])


def _mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """Vertices (N, 3) float32, faces (M, 3) uint32 and a mean colour of a trimesh mesh."""
    color = (180, 180, 180)
    try:
        vc = mesh.visual.to_color().vertex_colors
        if vc is not None and len(vc):
            r, g, b = (int(c) for c in np.asarray(vc)[:, :3].mean(axis=0))
            color = (r, g, b)
    except Exception:  # noqa: BLE001 - textures without colour info: keep grey
        pass
    return (np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32), color)


class SceneView:
    """Owns every scene node the viewer puts in one tab's viser scene.

    api : the scene API to draw on (``client.scene`` for one tab).
    client : the tab's client handle (its camera), or None.
    """

    def __init__(self, api: Any, scene: Scene, client: Any = None, capped: CappedImages | None = None) -> None:
        self.api = api
        self.capped = capped or CappedImages()
        self.client = client
        self.scene = scene
        self.nodes: dict[str, Any] = {}
        self._point_colors: dict[str, Any] = {}  # point-cloud object -> its own colours (segmentation off)
        self.segmentation = False
        self.ghosts: dict[int, Any] = {}
        self.frusta: list[Any] = []
        self._frustum_cameras: list[Any] = []
        self.looking_fov: float | None = None  # the tab's fov before it looked through a camera, while it does
        self.on_look_change: Callable[[bool], None] | None = None
        self.target: str | None = None
        self.axis_length: float | None = None
        self.gizmo: Any = None
        self._axes: Any = None
        self.on_gizmo_move: Callable[[np.ndarray, str], None] | None = None
        self.preview: Any = None  # translucent copy of the target at the dragged pose
        up = scene.frame.up_vec
        api.set_up_direction(tuple(float(x) for x in up))
        self.shadows = SHADOWS_BY_DEFAULT
        self._fill_lights = self._add_fill_lights()
        self._apply_lighting()
        self._names: list[str] = []  # the name each object's node is keyed by, in object order (see sync_names)
        self._add_objects()
        self._frame_default_camera()

    # ---- objects ---------------------------------------------------------------------
    def _add_objects(self) -> None:
        s = self.api
        for obj in self.scene.objects:
            key = obj.name  # read once: a tab is built outside the app lock, while the engine may rename objects
            self._names.append(key)
            wxyz, pos = pose_to_viser(obj.pose)
            name = f"/scene/{_node_name(key)}"
            if obj.kind == "mesh":
                self.nodes[key] = s.add_mesh_trimesh(name, obj.mesh, wxyz=wxyz, position=pos)
            else:
                pts = np.asarray(obj.points, dtype=np.float32)
                colors = obj.point_colors if obj.point_colors is not None else (160, 160, 160)
                self._point_colors[key] = colors
                ext = np.ptp(pts, axis=0).max() if len(pts) else 1.0
                self.nodes[key] = s.add_point_cloud(
                    name, pts, colors, point_size=float(ext) / 150.0, wxyz=wxyz, position=pos
                )

    def set_segmentation(self, on: bool) -> None:
        """Colour each point-cloud object by its segment (one colour per object) or back to its own colours."""
        self.segmentation = bool(on)
        movable = [o.name for o in self.scene.objects if not o.scenery]
        for obj in self.scene.objects:
            points = obj.points
            if points is None or obj.name not in self._point_colors:
                continue
            if on:
                rgb = SCENERY_SEGMENT_COLOR if obj.scenery else iteration_color(movable.index(obj.name))
                colors = np.tile(np.asarray(rgb, np.uint8), (len(points), 1))
            else:
                colors = self._point_colors[obj.name]
                if not isinstance(colors, np.ndarray):
                    colors = np.tile(np.asarray(colors, np.uint8), (len(points), 1))
            self.nodes[obj.name].colors = np.asarray(colors, np.uint8)

    def set_shadows(self, on: bool) -> None:
        """Shadows and soft light (objects cast shadows on the table, the environment map lights them) or
        the cheaper fill lights."""
        self.shadows = bool(on)
        self._apply_lighting()

    def _add_fill_lights(self) -> list[Any]:
        f = self.scene.frame
        lights = []
        for k, (front, up, right, intensity) in enumerate(FILL_LIGHTS):
            toward = front * f.front_vec + up * f.up_vec + right * f.right_vec  # a light shines toward the origin
            lights.append(
                self.api.add_light_directional(
                    f"/fill_light_{k}", intensity=intensity, cast_shadow=False, position=tuple(float(x) for x in toward)
                )
            )
        return lights

    def _apply_lighting(self) -> None:
        self.api.configure_default_lights(enabled=True, cast_shadow=self.shadows)
        self.api.configure_environment_map(SOFT_LIGHT_HDRI if self.shadows else None)
        for light in self._fill_lights:
            light.visible = not self.shadows

    def rename(self, old: str, new: str) -> None:
        """The scene object ``old`` is now called ``new`` (its node and geometry stay)."""
        self.sync_names()
        if self.target == old:
            self.target = new

    def sync_names(self) -> None:
        """Re-key the nodes after objects were renamed in the scene (nodes follow the objects, in order)."""
        by_object = dict(zip(self._names, self.scene.objects))
        self.nodes = {by_object[n].name: node for n, node in self.nodes.items()}
        self._point_colors = {by_object[n].name: c for n, c in self._point_colors.items()}
        self._names = list(self.scene.names)

    def _frame_default_camera(self) -> None:
        box = self.scene.aabb()
        self.center = box.mean(axis=0)
        self.radius = float(np.linalg.norm(box[1] - box[0])) / 2.0 or 1.0

    def initial_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), look_at (3,)) of a default view: in front of and above the scene."""
        return self.default_camera(self.scene)

    @staticmethod
    def default_camera(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), look_at (3,)) in front of and above ``scene``'s bounding box centre."""
        box = scene.aabb()
        center = box.mean(axis=0)
        radius = float(np.linalg.norm(box[1] - box[0])) / 2.0 or 1.0
        f = scene.frame
        return center + radius * (1.6 * f.front_vec + 0.9 * f.up_vec + 0.4 * f.right_vec), center

    def set_poses(self, poses: dict[str, np.ndarray]) -> None:
        """Move object nodes to ``poses`` (name -> (4, 4)); missing names go back to their initial pose."""
        for obj in self.scene.objects:
            pose = poses.get(obj.name, obj.pose)
            wxyz, pos = pose_to_viser(pose)
            node = self.nodes[obj.name]
            node.wxyz = wxyz
            node.position = pos
        if self.target is not None:
            self._draw_axes(self.scene.pose_of(self.target, poses))

    # ---- target, axes, ghosts --------------------------------------------------------
    def set_target(self, target: str | None, axis_length: float | None) -> None:
        if target != self.target:
            for ghost in self.ghosts.values():
                ghost.remove()
            self.ghosts = {}
            if self._axes is not None:
                self._axes.visible = target is not None
            self._drop_target_handles()
        self.target, self.axis_length = target, axis_length
        if target is None:
            return
        pose = self.scene.pose_of(target)
        self._draw_axes(pose)
        if self.gizmo is None:
            wxyz, pos = pose_to_viser(pose)
            self.gizmo = self.api.add_transform_controls(
                "/override_gizmo",
                scale=GIZMO_PIXELS,
                fixed=True,
                wxyz=wxyz,
                position=pos,
                visible=False,
                depth_test=False,
            )

            @self.gizmo.on_update
            def _(event: Any) -> None:  # fills the tab's form; never applies anything
                if self.on_gizmo_move is not None:  # the handle holds the latest pose, whatever the order
                    self.on_gizmo_move(
                        viser_to_pose(self.gizmo.wxyz, self.gizmo.position), str(getattr(event, "phase", "end"))
                    )

    def _drop_target_handles(self) -> None:
        """Remove the drag preview (a copy of the old target's shape) and the gizmo (sized for it); they are
        made again for the new target when next shown."""
        for handle in (self.preview, self.gizmo):
            if handle is not None:
                handle.remove()
        self.preview = self.gizmo = None

    def show_gizmo(self, pose: np.ndarray | None) -> None:
        """Show the transform gizmo at ``pose`` (the target's current pose), or hide it with ``None``."""
        if self.gizmo is None:
            return
        if pose is None:
            self.gizmo.visible = False
            self.show_preview(None)
            return
        wxyz, pos = pose_to_viser(pose)
        self.gizmo.wxyz, self.gizmo.position = wxyz, pos
        self.gizmo.visible = True

    def show_preview(self, pose: np.ndarray | None) -> None:
        """A translucent copy of the target at ``pose`` (the pose the override form would give), or hidden."""
        if self.target is None or pose is None:
            if self.preview is not None:
                self.preview.visible = False
            return
        wxyz, pos = pose_to_viser(pose)
        if self.preview is None:
            self.preview = self._add_copy("/override_preview", self.scene[self.target], (255, 255, 255), wxyz, pos)
        else:
            self.preview.wxyz, self.preview.position, self.preview.visible = wxyz, pos, True

    def _add_copy(self, name: str, obj: Any, color: tuple[int, int, int], wxyz: Any, pos: Any) -> Any:
        """A translucent copy of ``obj`` (mesh or points) as node ``name``."""
        if obj.kind == "mesh":
            v, f, _ = _mesh_arrays(obj.mesh)
            return self.api.add_mesh_simple(
                name, v, f, color=color, opacity=GHOST_OPACITY, wxyz=wxyz, position=pos, cast_shadow=False
            )
        return self.api.add_point_cloud(
            name, np.asarray(obj.points, np.float32), color, point_size=0.003, wxyz=wxyz, position=pos
        )

    def _draw_axes(self, pose: np.ndarray) -> None:
        """Three arrows of length L from the +x, +y, +z face centres of the target's AABB."""
        if self.target is None or not self.axis_length:
            return
        box = self.scene[self.target].world_aabb(pose)
        c = box.mean(axis=0)
        segs, cols = [], []
        for i, axis in enumerate("xyz"):
            start = c.copy()
            start[i] = box[1][i]
            end = start.copy()
            end[i] += self.axis_length
            segs.append([start, end])
            cols.append([AXIS_COLORS_RGB[axis]] * 2)
        pts = np.asarray(segs, dtype=np.float32)
        colors = np.asarray(cols, dtype=np.uint8)
        thick = max(self.axis_length * 0.04, 1e-3)
        if self._axes is None:
            self._axes = self.api.add_line_segments("/target_axes", pts, colors, thickness=thick)
        else:
            self._axes.points = pts
            self._axes.visible = True

    def set_ghosts(self, candidates: Sequence[tuple[int, np.ndarray]]) -> None:
        """One translucent copy of the target per ``(iteration, pose)``; others hidden."""
        if self.target is None:
            return
        obj = self.scene[self.target]
        wanted = {it for it, _ in candidates}
        for it, pose in candidates:
            wxyz, pos = pose_to_viser(pose)
            ghost = self.ghosts.get(it)
            if ghost is None:
                ghost = self._add_copy(f"/ghosts/iter_{it}", obj, iteration_color(it), wxyz, pos)
                self.ghosts[it] = ghost
            else:
                ghost.wxyz, ghost.position, ghost.visible = wxyz, pos, True
        for it, ghost in self.ghosts.items():
            if it not in wanted:
                ghost.visible = False

    # ---- camera frusta ---------------------------------------------------------------
    def set_frusta(
        self,
        cameras: Sequence[Any],
        images: Sequence[np.ndarray | None],
        supporting: int | None,
        key: Any = None,
        image_keys: Sequence[Any] | None = None,
    ) -> None:
        """Show the K cameras of a step with their thumbnails; ``supporting`` (0-based) highlighted.

        cameras : objects with ``width, height, fy, cam_to_world`` (OpenCV convention, (4, 4)).
        key : identifies what is shown; the same key again keeps the frusta already sent.
        image_keys : per image, what identifies it for the shrunk-image cache (None: not cached).
        Frusta already on the page are moved and given their new picture; only a change in their number
        adds or removes nodes.
        """
        if key is not None and key == getattr(self, "_frusta_key", None):
            return
        self._frusta_key = key
        for handle in self.frusta[len(cameras) :]:
            handle.remove()
        self.frusta, self._frustum_cameras = self.frusta[: len(cameras)], list(cameras)
        scale = max(self.radius * FRUSTUM_SCALE, 0.01)
        for k, cam in enumerate(cameras):
            img = images[k] if k < len(images) else None
            if img is not None:
                img = self.capped.get(image_keys[k] if image_keys else None, img, THUMBNAIL_MAX_PX)
            w, h = float(cam.width), float(cam.height)
            fov = 2.0 * math.atan(h / (2.0 * float(cam.fy)))
            wxyz, pos = pose_to_viser(np.asarray(cam.cam_to_world))
            highlighted = supporting is not None and k == supporting
            color = (255, 170, 0) if highlighted else (110, 110, 130)
            thickness = scale * (0.07 if highlighted else 0.02)
            if k < len(self.frusta):  # move the node already there (no new node, no new click handler)
                handle = self.frusta[k]
                handle.fov, handle.aspect, handle.color, handle.thickness = fov, w / h, color, thickness
                handle.image = img
                handle.wxyz, handle.position = wxyz, pos
                continue
            handle = self.api.add_camera_frustum(
                f"/frusta/view_{k + 1}",
                fov=fov,
                aspect=w / h,
                scale=scale,
                color=color,
                thickness=thickness,
                image=img,
                format="jpeg",
                jpeg_quality=80,
                wxyz=wxyz,
                position=pos,
                visible=self.looking_fov is None,
                cast_shadow=False,
                receive_shadow=False,
            )
            handle.on_click(self._look_through(k))
            self.frusta.append(handle)

    def _look_through(self, k: int) -> Callable[[Any], None]:
        def callback(_event: Any) -> None:
            self.look_through(k)

        return callback

    def look_through(self, k: int) -> None:
        """Put the tab's camera at view ``k`` (0-based) of the shown frusta; the frusta are hidden
        meanwhile (the camera would sit inside one), :meth:`back_to_overview` brings them back."""
        cam, client = self._frustum_cameras[k], self.client
        c2w = np.asarray(cam.cam_to_world, dtype=float)
        forward = c2w[:3, 2]
        if self.looking_fov is None:
            self.looking_fov = float(client.camera.fov)
        for handle in self.frusta:
            handle.visible = False
        if self.on_look_change is not None:
            self.on_look_change(True)
        with client.atomic():
            client.camera.fov = 2.0 * math.atan(float(cam.height) / (2.0 * float(cam.fy)))
            client.camera.position = c2w[:3, 3]
            client.camera.look_at = c2w[:3, 3] + forward * self.radius
            client.camera.up_direction = -c2w[:3, 1]

    def back_to_overview(self) -> None:
        """The tab's camera back to the default view (and its fov); the frusta are shown again."""
        fov, self.looking_fov = self.looking_fov, None
        pos, look = self.initial_camera()
        with self.client.atomic():
            if fov is not None:
                self.client.camera.fov = fov
            self.client.camera.position = pos
            self.client.camera.look_at = look
            self.client.camera.up_direction = tuple(float(x) for x in self.scene.frame.up_vec)
        for handle in self.frusta:
            handle.visible = True
        if self.on_look_change is not None:
            self.on_look_change(False)


def _node_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "_-" else "_" for ch in name)
