"""A streamed answer in the viewer: from the server sending its first token to the page showing it, and the
viewer's CPU while an answer streams.

Target: first token -> shown on the page <= 0.3 s (median), over the websocket and in headless Chromium.

    env -u PYTHONDONTWRITEBYTECODE .venv/bin/python benchmarks/bench_streaming.py \
        [--seconds 9] [--rounds 6] [--browser-rounds 3] [--no-browser]

What it does: a loopback OpenAI-compatible server (tests/openai_server.py) in this process streams each
answer as chat-completion chunks over ``--seconds`` s (``--pieces`` pieces, evenly spaced) and notes when
it sends the first piece with words in it (``time.monotonic()``, one clock for every process on the
machine). A ``vlmpose-viewer`` subprocess opens an empty session of kitchen.glb (2 views of 64 px); a
websocket client (tests/viser_client.py) presses Step twice with the heuristic agent, switches the model
to ``openai/bench`` on the server (the Model tab), then presses Step ``--rounds`` times: each model step
streams, and the time from the first piece sent to the status line showing "characters so far" is one
figure. The viewer's CPU (user + system, from /proc) over each stream, divided by the stream's wall time,
and the status-line updates the websocket received per second of streaming are printed too. Headless
Chromium (Playwright, /usr/bin/chromium) then presses Step ``--browser-rounds`` times on the same viewer
and waits for the same words on the page.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench_viewer_responsive import KITCHEN, Viewer, load, median_line  # noqa: E402
from headless_chromium import chromium  # noqa: E402
from openai_server import OpenAIServer, Reply  # noqa: E402

TARGET_S = 0.3
SHOWN = "characters so far"
"""Words of the status line while an answer streams (``app/live_call.status_markdown``)."""
INSTRUCTION = "Place the mug to the left of the plate and to the right of the plate"  # never faithful
EVALUATION = json.dumps(
    {"Faithfulness": "No", "Image number": 1, "Reasoning": "the mug is not yet where the instruction puts it; " * 6}
)
ACTION = json.dumps(
    {
        "Target object": "mug",
        "Reasoning": "move it a little to the right and turn it " * 6,
        "Translation": [0.2, 0.0, 0.0],
        "Dominant rotation axis": "z",
        "Angle": 10,
    }
)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds process ``pid`` has used."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def status_line(c) -> str:
    texts = c.markdown_texts()
    return texts[0] if texts else ""


def new_session(folder: Path) -> Path:
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        model="heuristic",
        session_dir=folder,
        config=LoopConfig(views=2, size=64, max_iterations=50),
        scene_args={"scene": KITCHEN},
    ).close()
    return folder


class StatusUpdates:
    """Counts the distinct status lines the websocket client receives while it runs (a thread)."""

    def __init__(self, c) -> None:
        self.c, self.count, self._stop = c, 0, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        last = None
        with self.c._changed:
            while not self._stop.is_set():
                text = status_line(self.c)
                if text != last and SHOWN in text:
                    self.count += 1
                last = text
                self.c._changed.wait(0.05)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join(2)
        return self.count


def first_token_sent(server: OpenAIServer, before: int, timeout: float = 60.0) -> float:
    """When the server sent the first words of the first chat request after the first ``before`` ones."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        requests = server.chat_requests
        if len(requests) > before and id(requests[before]) in server.first_sent:
            return server.first_sent[id(requests[before])]
        time.sleep(0.002)
    raise SystemExit("the viewer's model call did not reach the server")


def websocket_rounds(viewer: Viewer, server: OpenAIServer, rounds: int, seconds: float):
    c = viewer.client
    latencies, cpu, updates = [], [], []
    for _ in range(rounds):
        c.wait_for(lambda cl: cl.enabled("Step") and SHOWN not in status_line(cl), 120, "Step enabled")
        before = len(server.chat_requests)
        watcher = StatusUpdates(c)
        cpu0, wall0 = cpu_seconds(viewer.proc.pid), time.monotonic()
        c.click("Step")
        while True:  # an apply step calls no model: press Step again
            try:
                sent = first_token_sent(server, before, timeout=5)
                break
            except SystemExit:
                c.wait_for(lambda cl: cl.enabled("Step"), 60, "Step enabled")
                c.click("Step")
        c.wait_for(lambda cl: SHOWN in status_line(cl), 60, "the first words on the page")
        latencies.append(time.monotonic() - sent)
        c.wait_for(lambda cl: SHOWN not in status_line(cl), seconds + 60, "the step to end")
        wall = time.monotonic() - wall0
        cpu.append((cpu_seconds(viewer.proc.pid) - cpu0) / wall)
        updates.append(watcher.stop() / seconds)
    return latencies, cpu, updates


def browser_rounds(url: str, server: OpenAIServer, rounds: int, seconds: float) -> list[float]:
    latencies = []
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url, wait_until="domcontentloaded", timeout=60_000)
        step = page.get_by_role("button", name="Step", exact=True).first
        shown = page.get_by_text(SHOWN).first
        while len(latencies) < rounds:
            step.wait_for(timeout=60_000)
            page.wait_for_function("b => !b.disabled", arg=step.element_handle(), timeout=120_000)
            before = len(server.chat_requests)
            step.click()
            try:
                sent = first_token_sent(server, before, timeout=5)
            except SystemExit:  # an apply step: no model call
                continue
            shown.wait_for(timeout=60_000)
            latencies.append(time.monotonic() - sent)
            shown.wait_for(state="detached", timeout=(seconds + 60) * 1000)
    return latencies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=9.0, help="each answer streams over this long")
    parser.add_argument("--pieces", type=int, default=60, help="pieces (chunks with words) per answer")
    parser.add_argument("--rounds", type=int, default=6, help="streamed steps measured over the websocket")
    parser.add_argument("--browser-rounds", type=int, default=3, help="streamed steps measured in Chromium")
    parser.add_argument("--no-browser", action="store_true")
    args = parser.parse_args(argv)

    def answer(request) -> Reply:
        text = ACTION if " ".join(request.texts()[:1]).startswith("You are the proposer") else EVALUATION
        return Reply(text, pieces=args.pieces, piece_delay=args.seconds / args.pieces)

    work = Path(tempfile.mkdtemp(prefix="vlmpose-bench-stream-"))
    lines = [f"load average before: {load()}; {os.cpu_count()} cores"]
    try:
        with OpenAIServer() as server:
            server.responder = answer
            viewer = Viewer(["--session", str(new_session(work / "session"))])
            c = viewer.client
            try:
                c.wait_for(lambda cl: "Ready" in status_line(cl), 120, "the engine to be ready")
                for heading in ("### #0 ", "### #1 "):
                    c.click("Step", timeout=60)
                    c.wait_for(lambda cl: any(md.startswith(heading) for md in cl.markdown_texts()), 60, heading)
                c.set_value("Model name", "openai/bench")
                c.set_value("API base", server.url)
                c.click("Use this model")
                c.wait_for(lambda cl: any("`openai/bench`" in md for md in cl.markdown_texts()), 30, "the model")
                ws, cpu, updates = websocket_rounds(viewer, server, args.rounds, args.seconds)
                lines.append(
                    median_line(
                        f"websocket: first token sent -> shown in the status line ({args.seconds:g} s "
                        f"streams of {args.pieces} pieces)",
                        ws,
                        TARGET_S,
                    )
                )
                lines.append(
                    f"viewer CPU while streaming: median {statistics.median(cpu) * 100:.0f} % of one core "
                    f"(min {min(cpu) * 100:.0f} %, max {max(cpu) * 100:.0f} %)"
                )
                lines.append(
                    f"status-line updates received while streaming: median {statistics.median(updates):.1f} "
                    f"per second ({args.pieces / args.seconds:.1f} pieces per second sent)"
                )
                if not args.no_browser:
                    br = browser_rounds(viewer.url, server, args.browser_rounds, args.seconds)
                    lines.append(median_line("browser: first token sent -> shown on the page", br, TARGET_S))
            finally:
                viewer.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines.append(f"load average after: {load()}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
