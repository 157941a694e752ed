"""The viewer answers only its own page: the websocket handshake of the real ``vlmpose-viewer`` process
(real viser server) is refused for a foreign ``Origin`` and without this launch's token; ``--no-token``
drops the token but keeps the ``Origin`` rule. Raw handshakes with ``websockets``; the page in headless
Chromium (skipped without /usr/bin/chromium or playwright)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest
import viser
import websockets

from ports import free_port
from fault_table import hostile_case
from headless_chromium import chromium, has_chromium
from viser_client import ViserTestClient, printed_url, websocket_url

ROOT = Path(__file__).resolve().parents[1]
KITCHEN = ROOT / "sample_scenes" / "kitchen.glb"
GROUP = "viewer access"


class Viewer:
    """A ``vlmpose-viewer`` process on a free loopback port: its printed URL and its stderr so far."""

    def __init__(self, tmp: Path, *extra: str) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "vlmpose_viewer.main",
                "--scene",
                str(KITCHEN),
                "--port",
                str(self.port),
                "--views",
                "2",
                "--size",
                "64",
                "--session",
                str(tmp / "session"),
                *extra,
            ],
            cwd=tmp,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.url = printed_url(self.proc.stdout, 60)
        self.origin = f"http://127.0.0.1:{self.port}"

    def close(self) -> str:
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return err


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    v = Viewer(tmp_path_factory.mktemp("token"))
    yield v
    v.close()


@pytest.fixture(scope="module")
def open_viewer(tmp_path_factory):
    v = Viewer(tmp_path_factory.mktemp("no_token"), "--no-token")
    yield v
    v.close()


def handshake(url: str, origin: str | None = None, cookie: str | None = None) -> int | list:
    """Open a websocket as a browser page would (``origin``): the HTTP status of a refusal, else
    [size of the first frame the server sends] (one arrives at once: the GUI backlog)."""

    async def go() -> int | list:
        headers = {"Cookie": cookie} if cookie else None
        try:
            async with websockets.connect(
                url,
                origin=origin,
                additional_headers=headers,
                open_timeout=10,
                subprotocols=[f"viser-v{viser.__version__}"],
                max_size=None,
                close_timeout=0.2,
            ) as ws:
                frame = await asyncio.wait_for(ws.recv(), 10)
                return [len(frame)]
        except websockets.exceptions.InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(go())


def without_token(url: str) -> str:
    return url.split("?", 1)[0]


def test_printed_url_carries_a_fresh_token(viewer, tmp_path, record_property):
    hostile_case(record_property, GROUP, "the printed URL carries this launch's token (a new one each start)")
    token = parse_qs(urlsplit(viewer.url).query)["token"][0]
    assert viewer.url.startswith(f"http://127.0.0.1:{viewer.port}/?token=") and len(token) >= 32
    again = Viewer(tmp_path)
    try:
        assert parse_qs(urlsplit(again.url).query)["token"][0] != token
    finally:
        again.close()


def test_foreign_origin_with_the_token_is_refused(viewer, record_property):
    hostile_case(
        record_property,
        GROUP,
        "a page of another site (Origin http://evil.example) with the right token: handshake refused, no GUI sent",
    )
    assert handshake(websocket_url(viewer.url), origin="http://evil.example") == 403
    assert handshake(websocket_url(viewer.url), origin=f"http://127.0.0.1:{viewer.port + 1}") == 403


def test_own_origin_without_or_with_a_wrong_token_is_refused(viewer, record_property):
    hostile_case(
        record_property,
        GROUP,
        "the viewer's own Origin, or no Origin (a local process), without the token or with a wrong one: refused",
    )
    bare = websocket_url(without_token(viewer.url))
    assert handshake(bare, origin=viewer.origin) == 403
    assert handshake(bare) == 403
    assert handshake(bare + "?token=wrong", origin=viewer.origin) == 403
    assert handshake(bare, origin=viewer.origin, cookie=f"vlmpose-viewer-{viewer.port}=wrong") == 403


def test_own_origin_with_the_token_gets_the_gui(viewer, record_property):
    hostile_case(
        record_property,
        GROUP,
        "own Origin with the token (URL or the page's cookie), or a client without Origin with the token: gets the GUI",
    )
    token = parse_qs(urlsplit(viewer.url).query)["token"][0]
    for origin in (viewer.origin, f"http://localhost:{viewer.port}", None):
        assert isinstance(handshake(websocket_url(viewer.url), origin=origin), list)
    cookie = f"vlmpose-viewer-{viewer.port}={token}"
    assert isinstance(handshake(websocket_url(without_token(viewer.url)), origin=viewer.origin, cookie=cookie), list)
    c = ViserTestClient(viewer.url)
    try:
        c.component("Step", "Button", timeout=30)
    finally:
        c.close()


def test_no_token_lets_local_clients_in_but_not_other_sites(open_viewer, record_property):
    hostile_case(
        record_property,
        GROUP,
        "--no-token: no token needed (and the start-up line says what that means), a foreign Origin still refused",
    )
    assert "?token=" not in open_viewer.url
    assert isinstance(handshake(websocket_url(open_viewer.url), origin=open_viewer.origin), list)
    assert isinstance(handshake(websocket_url(open_viewer.url)), list)
    assert handshake(websocket_url(open_viewer.url), origin="http://evil.example") == 403


def test_no_token_start_up_line(tmp_path, record_property):
    hostile_case(record_property, GROUP, "--no-token says on start-up that any local process can drive the viewer")
    v = Viewer(tmp_path, "--no-token")
    err = v.close()
    lines = [line for line in err.splitlines() if "--no-token" in line]
    assert len(lines) == 1 and "any process on this machine can drive it" in lines[0]
    assert "Traceback" not in err


# ---- the page in a real browser ----------------------------------------------------------------------
def test_browser_opens_the_printed_url_and_without_token_is_told_why(viewer, record_property):
    hostile_case(
        record_property,
        GROUP,
        "Chromium: the printed URL shows the panel; the URL without its token shows a page saying which link to open",
    )
    if not has_chromium():
        pytest.skip("needs /usr/bin/chromium and playwright")
    with chromium() as browser:
        page = browser.new_page()
        page.goto(without_token(viewer.url), wait_until="domcontentloaded", timeout=30_000)
        page.get_by_text("This vlmpose viewer needs its link").wait_for(timeout=10_000)
        page = browser.new_context().new_page()
        page.goto(viewer.url, wait_until="domcontentloaded", timeout=30_000)
        page.get_by_text("Step", exact=True).first.wait_for(timeout=30_000)
        page.reload(wait_until="domcontentloaded")  # the cookie keeps a reload working
        page.get_by_text("Step", exact=True).first.wait_for(timeout=30_000)


def test_bound_to_every_address_the_page_is_its_own_only_with_the_token(record_property):
    hostile_case(
        record_property,
        GROUP,
        "--host 0.0.0.0: the page opened at the machine's address passes with "
        "the token; with --no-token only loopback pages do",
    )
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from vlmpose_viewer.access import Guard

    def request(path: str, origin: str, host: str) -> Request:
        return Request(path, Headers({"Host": host, "Origin": origin, "Upgrade": "websocket"}))

    with_token, without = Guard("0.0.0.0", "t" * 43), Guard("0.0.0.0", None)
    with_token.port = without.port = 8080
    assert with_token.refusal(request("/?token=" + "t" * 43, "http://10.1.2.3:8080", "10.1.2.3:8080")) is None
    assert with_token.refusal(request("/?token=" + "t" * 43, "http://evil.example", "10.1.2.3:8080"))
    assert without.refusal(request("/", "http://10.1.2.3:8080", "10.1.2.3:8080"))
    assert without.refusal(request("/", "http://127.0.0.1:8080", "127.0.0.1:8080")) is None
