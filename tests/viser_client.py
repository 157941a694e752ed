"""A small client that speaks viser's websocket protocol, for end-to-end viewer tests.

It does what the browser does at the wire level: connects with the ``viser-v<version>``
subprotocol, decodes the server's frames (zstd-compressed msgpack + raw binary buffers, numpy
arrays resolved to their raw bytes),
keeps a mirror of the GUI components (by uuid) and scene nodes (by name), and sends the
same messages a person's clicks send (``GuiUpdateMessage`` for buttons and inputs,
``SceneNodeClickMessage``, ``TransformControlsUpdateMessage``).

The mirror is read from the test thread; a background thread runs the asyncio loop.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any, Callable

import msgspec.msgpack
import viser
import websockets
import zstandard


def websocket_url(target: Any, host: str = "127.0.0.1") -> str:
    """The websocket address of a viewer: ``target`` is the URL it printed or its ``.url`` (``http://...
    /?token=...``: the token goes along), a ViewerApp, or a bare port (a plain viser server, no token)."""
    if isinstance(target, int):
        return f"ws://{host}:{target}"
    url = getattr(target, "url", target)
    if not str(url).startswith("http://"):
        raise ValueError(f"expected the viewer's http:// URL, got {url!r}")
    return "ws://" + str(url)[len("http://") :]


def printed_url(stream: Any, timeout: float = 60.0) -> str:
    """The URL in the ``vlmpose-viewer: serving URL`` line of a viewer subprocess's stdout (text mode)."""
    found: list[str] = []

    def read() -> None:
        for line in stream:
            if line.startswith("vlmpose-viewer: serving "):
                found.append(line.split()[2])
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    if not found:
        raise TimeoutError(f"no 'vlmpose-viewer: serving' line within {timeout:g} s")
    return found[0]


class ViserTestClient:
    """Connect to a viewer (see :func:`websocket_url` for ``target``) and mirror what the server shows."""

    def __init__(self, target: Any, host: str = "127.0.0.1") -> None:
        self.url = websocket_url(target, host)
        self.gui: dict[str, dict[str, Any]] = {}
        self.scene: dict[str, dict[str, Any]] = {}
        self.notifications: dict[str, dict[str, Any]] = {}
        self.created_counts: dict[str, int] = {}
        """scene node name -> how many times a create message for it arrived."""
        self.camera_messages: list[dict[str, Any]] = []
        self.commands: dict[str, dict[str, Any]] = {}
        """command-palette label -> {"uuid", "hotkey", ...} of each command the server registered."""
        self.batches: list[list[tuple[str, str | None]]] = []
        """Per frame received (one batch of the server's messages, applied by the page together): each message's
        type and, for a markdown update, its text."""
        self.downloads: dict[str, bytes] = {}
        """file name -> content of each complete file download the server sent (``send_file_download``)."""
        self.lights: dict[str, Any] | None = None
        """The last default-lights setting the server sent (``enabled``, ``cast_shadow``), or None."""
        self.environment_map: dict[str, Any] | None = None
        """The last environment map the server sent (``on``: it carries an image; ``environment_intensity``),
        or None (the page then shows viser's built-in map)."""
        self.marks = 0
        """How many panel-label messages arrived: a test's server sends one as a marker that everything it
        sent this page before has arrived (a page's messages arrive in order)."""
        self._transfers: dict[str, dict[str, Any]] = {}
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._loop = asyncio.new_event_loop()
        self._ws = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._connected = threading.Event()
        self._thread.start()
        if not self._connected.wait(10):
            raise RuntimeError(f"could not connect to {self.url}: {self._error}")

    # ---- transport -------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:  # noqa: BLE001 - surfaced through wait_for
            self._error = exc
            self._connected.set()

    async def _main(self) -> None:
        async with websockets.connect(
            self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, close_timeout=0.2
        ) as ws:
            self._ws = ws
            # the server registers a client only after its first camera report
            await ws.send(
                msgspec.msgpack.encode(
                    {
                        "type": "ViewerCameraMessage",
                        "wxyz": (1.0, 0.0, 0.0, 0.0),
                        "position": (0.0, 0.0, 3.0),
                        "fov": 1.0,
                        "near": 0.01,
                        "far": 100.0,
                        "image_height": 720,
                        "image_width": 1280,
                        "look_at": (0.0, 0.0, 0.0),
                        "up_direction": (0.0, 1.0, 0.0),
                    }
                )
            )
            self._connected.set()
            async for frame in ws:
                self._handle_frame(frame)

    def _handle_frame(self, frame: bytes) -> None:
        raw_len = int.from_bytes(frame[0:8], "little")
        comp_len = int.from_bytes(frame[8:16], "little")
        inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + comp_len], max_output_size=raw_len)
        payload = msgspec.msgpack.decode(inner)
        lengths = payload.get("binaryBufferLengths") or ()
        if lengths:  # numpy arrays travel as raw buffers after the compressed part, each 8-byte aligned
            buffers, offset = [], 16 + comp_len
            for n in lengths:
                offset += (8 - offset % 8) % 8
                buffers.append(bytes(frame[offset : offset + n]))
                offset += n
            payload["messages"] = _resolve_buffers(payload["messages"], buffers)
        with self._changed:
            self.batches.append(
                [(m.get("type", ""), (m.get("updates") or {}).get("_markdown")) for m in payload["messages"]]
            )
            for message in payload["messages"]:
                self._apply(message)
            self._changed.notify_all()

    def _apply(self, m: dict[str, Any]) -> None:
        kind = m.get("type", "")
        if (
            kind.startswith("Gui")
            and "uuid" in m
            and "props" in m
            and kind.endswith("Message")
            and kind not in ("GuiUpdateMessage",)
        ):
            self.gui[m["uuid"]] = {
                "type": kind,
                "value": m.get("value"),
                "props": dict(m["props"]),
                "container": m.get("container_uuid"),
            }
        elif kind == "GuiUpdateMessage":
            entry = self.gui.get(m["uuid"])
            if entry is not None:
                for key, value in m["updates"].items():
                    if key == "value":
                        entry["value"] = value
                    else:
                        entry["props"][key] = value
        elif kind == "RegisterCommandMessage":
            self.commands[m["props"]["label"]] = {"uuid": m["uuid"], **dict(m["props"])}
        elif kind == "RemoveCommandMessage":
            self.commands = {k: v for k, v in self.commands.items() if v["uuid"] != m["uuid"]}
        elif kind == "GuiRemoveMessage":
            self.gui.pop(m["uuid"], None)
        elif kind in ("NotificationShowMessage", "NotificationUpdateMessage"):
            self.notifications[m["uuid"]] = dict(m["props"])
        elif kind == "RemoveNotificationMessage":
            self.notifications.pop(m["uuid"], None)
        elif kind == "RemoveSceneNodeMessage":
            self.scene.pop(m["name"], None)
        elif kind in ("SetPositionMessage", "SetOrientationMessage"):
            node = self.scene.setdefault(m["name"], {"type": None, "props": {}})
            key = "position" if kind == "SetPositionMessage" else "wxyz"
            node[key] = tuple(m[key])
        elif kind == "SceneNodeUpdateMessage":
            node = self.scene.setdefault(m["name"], {"type": None, "props": {}})
            for key, value in m["updates"].items():
                if key in ("position", "wxyz"):
                    node[key] = tuple(value)
                else:
                    node["props"][key] = value
        elif kind == "SetSceneNodeVisibilityMessage":
            node = self.scene.setdefault(m["name"], {"type": None, "props": {}})
            node["visible"] = m.get("visible")
        elif kind == "EnableLightsMessage":
            self.lights = {"enabled": m.get("enabled"), "cast_shadow": m.get("cast_shadow")}
        elif kind == "EnvironmentMapMessage":
            self.environment_map = {
                "on": m.get("hdri_data") is not None,
                "environment_intensity": m.get("environment_intensity"),
            }
        elif kind == "SetGuiPanelLabelMessage":
            self.marks += 1
        elif kind.startswith("SetCamera"):
            self.camera_messages.append(m)
        elif kind == "FileTransferStartDownload":
            self._transfers[m["transfer_uuid"]] = {"filename": m["filename"], "count": m["part_count"], "parts": {}}
        elif kind == "FileTransferPart" and m.get("transfer_uuid") in self._transfers:
            t = self._transfers[m["transfer_uuid"]]
            t["parts"][m["part_index"]] = bytes(m["content"])
            if len(t["parts"]) == t["count"]:
                self.downloads[t["filename"]] = b"".join(t["parts"][i] for i in range(t["count"]))
                del self._transfers[m["transfer_uuid"]]
        elif "name" in m and "props" in m:
            old = self.scene.get(m["name"], {})
            self.scene[m["name"]] = {
                "type": kind,
                "props": dict(m["props"]),
                "position": old.get("position"),
                "wxyz": old.get("wxyz"),
                "visible": old.get("visible", True),
                "owner": m.get("owner", ""),
            }
            self.created_counts[m["name"]] = self.created_counts.get(m["name"], 0) + 1

    def send(self, message: dict[str, Any]) -> None:
        """Send one client->server message (a dict with ``type`` and its fields)."""
        data = msgspec.msgpack.encode(message)
        fut = asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop)
        fut.result(5)

    def close(self) -> None:
        if self._ws is not None and self._thread.is_alive():
            try:  # drop the TCP connection: viser's reply to a close handshake can take seconds
                self._loop.call_soon_threadsafe(self._ws.transport.abort)
            except Exception:  # noqa: BLE001 - the server or the loop may already be gone
                pass
        self._thread.join(5)

    # ---- queries ---------------------------------------------------------------------
    def wait_for(
        self, predicate: Callable[["ViserTestClient"], Any], timeout: float = 20.0, what: str = "condition"
    ) -> Any:
        """Block until ``predicate(self)`` is truthy (evaluated under the mirror's lock). A component the
        predicate asks for that the page has not been sent yet (``KeyError``, ``TypeError`` of a missing
        entry) counts as "not yet": the panel is built and updated in several messages."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                try:
                    result = predicate(self)
                except (KeyError, TypeError):
                    result = None
                if result:
                    return result
                if self._error is not None:
                    raise RuntimeError(f"connection failed: {self._error}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
                self._changed.wait(min(left, 0.2))

    def find(self, label: str, type_contains: str = "") -> tuple[str, dict[str, Any]] | None:
        """(uuid, entry) of the GUI component with this exact label (``None`` if absent)."""
        for uuid, entry in self.gui.items():
            if entry["props"].get("label") == label and type_contains in entry["type"]:
                return uuid, entry
        return None

    def component(self, label: str, type_contains: str = "", timeout: float = 10.0) -> tuple[str, dict[str, Any]]:
        return self.wait_for(lambda c: c.find(label, type_contains), timeout, f"GUI component '{label}'")

    def value(self, label: str) -> Any:
        with self._lock:
            found = self.find(label)
        if found is None:
            raise KeyError(f"no GUI component labelled {label!r}")
        return found[1]["value"]

    def markdown_texts(self) -> list[str]:
        with self._lock:
            return [e["props"].get("_markdown", "") for e in self.gui.values() if e["type"] == "GuiMarkdownMessage"]

    def html_texts(self) -> list[str]:
        with self._lock:
            return [e["props"].get("content", "") for e in self.gui.values() if e["type"] == "GuiHtmlMessage"]

    def enabled(self, label: str) -> bool:
        with self._lock:
            found = self.find(label)
        return found is not None and not found[1]["props"].get("disabled", False)

    # ---- actions ---------------------------------------------------------------------
    def click(self, label: str, timeout: float = 10.0) -> None:
        """Press the button labelled ``label`` once it is present and enabled."""
        uuid, _ = self.wait_for(
            lambda c: (f := c.find(label, "Button")) and not f[1]["props"].get("disabled") and f,
            timeout,
            f"enabled button '{label}'",
        )
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": True}})

    def set_local_value(self, label: str, value: Any) -> None:
        """What the browser's field shows changes, but nothing is sent (e.g. text typed in a number input)."""
        uuid, _ = self.component(label)
        with self._lock:
            self.gui[uuid]["value"] = value

    def visible(self, label: str) -> bool:
        with self._lock:
            found = self.find(label)
        return found is not None and found[1]["props"].get("visible", True) is not False

    def set_value(self, label: str, value: Any, timeout: float = 10.0) -> None:
        """Change an input (text, number, dropdown, checkbox, slider, vector) like a user."""
        uuid, _ = self.component(label, timeout=timeout)
        with self._lock:
            self.gui[uuid]["value"] = value
        self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def owner(self, name: str) -> str:
        """The owner id the server stamped on node ``name`` (a tab's own nodes carry its client's); the
        browser echoes it in every message about that node."""
        with self._lock:
            return str(self.scene.get(name, {}).get("owner") or "")

    def press_hotkey(self, key: str, timeout: float = 10.0) -> None:
        """What the browser sends when a command's hotkey (e.g. "S") is pressed: that command's trigger."""
        command = self.wait_for(
            lambda c: next((v for v in c.commands.values() if v.get("hotkey") == key), None),
            timeout,
            f"a command with hotkey {key}",
        )
        self.send({"type": "CommandTriggerMessage", "uuid": command["uuid"]})

    def click_node(self, name: str) -> None:
        self.send(
            {
                "type": "SceneNodeClickMessage",
                "name": name,
                "instance_index": None,
                "ray_origin": (0.0, 0.0, 0.0),
                "ray_direction": (0.0, 0.0, 1.0),
                "screen_pos": (0.5, 0.5),
                "modifier": None,
                "owner": self.owner(name),
            }
        )

    def drag_gizmo(
        self, name: str, wxyz: tuple[float, float, float, float], position: tuple[float, float, float]
    ) -> None:
        """Move transform controls as a finished drag (start, update, end)."""
        owner = self.owner(name)
        self.send({"type": "TransformControlsDragStartMessage", "name": name, "owner": owner})
        self.send(
            {
                "type": "TransformControlsUpdateMessage",
                "name": name,
                "wxyz": tuple(float(x) for x in wxyz),
                "position": tuple(float(x) for x in position),
                "owner": owner,
            }
        )
        self.send({"type": "TransformControlsDragEndMessage", "name": name, "owner": owner})


def _resolve_buffers(obj: Any, buffers: list[bytes]) -> Any:
    """Replace viser's ``{"__binary_index": i, "dtype": ...}`` placeholders by the raw bytes of buffer i."""
    if isinstance(obj, list):
        return [_resolve_buffers(v, buffers) for v in obj]
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return buffers[int(obj["__binary_index"])]
        return {k: _resolve_buffers(v, buffers) for k, v in obj.items()}
    return obj
