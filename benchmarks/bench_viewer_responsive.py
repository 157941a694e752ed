"""Viewer responsiveness with the heuristic agent, through the real viewer process and websocket.

Targets: a click on Step until the new step is drawn <= 0.5 s median (4 views of
256 px); a timeline jump <= 0.2 s median; a session of 300 steps opens in <= 3 s (process start
to the page showing its last step) and its timeline stays responsive; the viewer's memory (RSS)
after 300 steps is reported.

    env -u PYTHONDONTWRITEBYTECODE .venv/bin/python benchmarks/bench_viewer_responsive.py [--steps 302]

What it does: creates an empty session of kitchen.glb with an instruction the heuristic can never
satisfy ("left of the plate and right of the plate"), so the loop runs until ``--steps`` steps;
opens it with ``vlmpose-viewer --session`` (a subprocess, as a person would); a websocket client
(tests/viser_client.py) clicks Step ``--clicks`` times, then Run to the end, then jumps the
timeline; then the same session is reopened ``--opens`` times. Prints each median and its ratio to the
target (<= 1.0 meets it) and the viewer's RSS.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from viser_client import ViserTestClient, printed_url  # noqa: E402

STEP_TARGET_S, JUMP_TARGET_S, OPEN_TARGET_S = 0.5, 0.2, 3.0
INSTRUCTION = "Place the mug to the left of the plate and to the right of the plate"  # never faithful

CONTROLS = {"step": "Step", "run": "Run", "timeline": "Timeline step", "redo": "Redo from this step"}
"""The page's controls by what they do -> their label (change here when the panel renames them)."""
ENTRY_HEADING = "### #{index} "
"""How the selected step's panel text starts (``state.EntryView.summary_markdown``)."""
READY, FINISHED = "Ready", "Finished"
"""Words of the status line when the engine is ready, and once the run has ended."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of process ``pid`` in MiB."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return tuple(int(fields[k].split()[0]) / 1024.0 for k in ("VmRSS", "VmHWM"))  # type: ignore[return-value]


def shows_step(index: int):
    heading = ENTRY_HEADING.format(index=index)
    return lambda c: any(md.startswith(heading) or f"\n{heading}" in md for md in c.markdown_texts())


class Viewer:
    """A ``vlmpose-viewer`` subprocess and a websocket client connected to it."""

    def __init__(self, args: list[str]) -> None:
        self.port = free_port()
        self.started = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-m", "vlmpose_viewer.main", "--port", str(self.port), *args],
                                     cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            url = printed_url(self.proc.stdout, 60)  # the printed URL carries the launch's token
        except TimeoutError:
            self.proc.kill()
            raise SystemExit(f"viewer did not start within 60 s: {self.proc.stderr.read()[-800:]}") from None
        self.client = ViserTestClient(url)

    def close(self) -> None:
        self.client.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def new_session(folder: Path, iterations: int, *, views: int, size: int) -> Path:
    """An empty session of the never-satisfied instruction that runs ``iterations`` actions.

    Made here rather than with ``vlmpose-viewer --max-iterations``, whose Run setup field stops at 50.
    """
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    kitchen = ROOT / "sample_scenes" / "kitchen.glb"
    Engine.create(load_scene(kitchen), INSTRUCTION, model="heuristic", session_dir=folder,
                  config=LoopConfig(views=views, size=size, max_iterations=iterations),
                  scene_args={"scene": kitchen}).close()
    return folder


def session_chain(session: Path) -> list[int]:
    """Step ids of the session's current chain, in timeline order (read without the viewer)."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.scene.io import load_scene

    engine = Engine.open(session, scene=load_scene(ROOT / "sample_scenes" / "kitchen.glb"))
    try:
        return [rec.index for rec in engine.chain()]
    finally:
        engine.close()


def time_jumps(c: ViserTestClient, ids: list[int], count: int, seed: int = 0) -> list[float]:
    """Seconds from moving the timeline to a random step of the chain until that step's panel is shown
    (the slider's values are step ids)."""
    rng = random.Random(seed)
    times, current = [], len(ids) - 1
    for _ in range(count):
        position = rng.choice([p for p in range(len(ids)) if p != current])
        t0 = time.perf_counter()
        c.set_value(CONTROLS["timeline"], ids[position])
        c.wait_for(shows_step(ids[position]), 20, f"step #{ids[position]} after a jump")
        times.append(time.perf_counter() - t0)
        current = position
    return times


def time_clicks(c: ViserTestClient, new_ids: range) -> list[float]:
    """Seconds from a click on Step until the new step (ids ``new_ids``, one per click) is shown and Step is enabled."""
    times = []
    for index in new_ids:
        t0 = time.perf_counter()
        c.click(CONTROLS["step"], timeout=60)
        c.wait_for(lambda cl, i=index: shows_step(i)(cl) and cl.enabled(CONTROLS["step"]), 60, f"step #{index}")
        times.append(time.perf_counter() - t0)
    return times


def line(what: str, times: list[float], target: float) -> str:
    med = statistics.median(times)
    return (f"{what}: median {med:.3f} s over {len(times)} (min {min(times):.3f}, max {max(times):.3f}); "
            f"target {target:g} s; ratio {med / target:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=302, help="session length to build and reopen (default 302)")
    parser.add_argument("--clicks", type=int, default=20, help="timed Step clicks (default 20)")
    parser.add_argument("--jumps", type=int, default=30, help="timed timeline jumps (default 30)")
    parser.add_argument("--opens", type=int, default=3, help="timed reopenings of the long session (default 3)")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args(argv)
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print("note: PYTHONDONTWRITEBYTECODE is set, so every process compiles its imports again; "
              "measure with `env -u PYTHONDONTWRITEBYTECODE`", file=sys.stderr)
    iterations = max(1, (args.steps - 2 + 2) // 3)  # 2 selection steps, then 3 per iteration
    work = Path(tempfile.mkdtemp(prefix="vlmpose-bench-viewer-"))
    session = new_session(work / "session", iterations, views=args.views, size=args.size)
    viewer = Viewer(["--session", str(session)])
    c = viewer.client
    try:
        c.wait_for(lambda cl: any(READY in md for md in cl.markdown_texts()), 60, "the engine to be ready")
        clicks = time_clicks(c, range(args.clicks))
        t0 = time.perf_counter()
        c.click(CONTROLS["run"])
        c.wait_for(lambda cl: any(FINISHED in md for md in cl.markdown_texts()), 1800, "the run to finish")
        run_s = time.perf_counter() - t0
        rss_live = rss_mb(viewer.proc.pid)
        ids = session_chain(session)
        live_jumps = time_jumps(c, ids, args.jumps)
        rss_live_after_jumps = rss_mb(viewer.proc.pid)
        # late clicks: redo from the step `clicks` before the end, then Step on that long chain
        c.set_value(CONTROLS["timeline"], len(ids) - args.clicks)
        c.wait_for(shows_step(ids[len(ids) - args.clicks]), 20, "the step to redo from")
        c.click(CONTROLS["redo"])
        c.wait_for(lambda cl: shows_step(ids[len(ids) - args.clicks - 1])(cl) and cl.enabled(CONTROLS["step"]), 60,
                   "the new branch")
        late_clicks = time_clicks(c, range(len(ids), len(ids) + args.clicks))
    finally:
        viewer.close()
    shown_ids = session_chain(session)  # the chain the reopened viewer shows: the redone branch

    empty = new_session(work / "empty", iterations, views=args.views, size=args.size)
    empty_opens = []
    for _ in range(args.opens):
        viewer = Viewer(["--session", str(empty)])
        try:
            viewer.client.wait_for(lambda cl: any(READY in md for md in cl.markdown_texts()), 60, "an empty session")
            empty_opens.append(time.perf_counter() - viewer.started)
        finally:
            viewer.close()

    opens: list[float] = []
    reopened_jumps: list[float] = []
    rss_open = (0.0, 0.0)
    for n in range(args.opens):
        viewer = Viewer(["--session", str(session)])
        try:
            viewer.client.wait_for(shows_step(shown_ids[-1]), 60, f"the last step #{shown_ids[-1]} of the reopened session")
            opens.append(time.perf_counter() - viewer.started)
            if n == 0:
                reopened_jumps = time_jumps(viewer.client, shown_ids, args.jumps, seed=1)
                rss_open = rss_mb(viewer.proc.pid)
        finally:
            viewer.close()

    shutil.rmtree(work, ignore_errors=True)
    print(f"viewer responsiveness, heuristic agent, kitchen.glb, {args.views} views of {args.size} px "
          f"(PYTHONDONTWRITEBYTECODE {'set' if os.environ.get('PYTHONDONTWRITEBYTECODE') else 'unset'})")
    print(line("click Step -> new step drawn", clicks, STEP_TARGET_S))
    print(f"Run to {len(ids)} steps: {run_s:.1f} s ({run_s / max(len(ids) - args.clicks, 1) * 1000:.0f} ms per step)")
    print(line(f"timeline jump, live {len(ids)}-step session", live_jumps, JUMP_TARGET_S))
    print(line(f"click Step at step {len(ids) - args.clicks} of {len(ids)} (after Redo)", late_clicks,
               STEP_TARGET_S))
    total = len(ids) + args.clicks
    print(line(f"open a {total}-step session ({len(shown_ids)} on its branch; process start -> last step shown)",
               opens, OPEN_TARGET_S) + f"; an empty session: median {statistics.median(empty_opens):.3f} s")
    print(line(f"timeline jump, reopened {total}-step session", reopened_jumps, JUMP_TARGET_S))
    print(f"viewer RSS after {len(ids)} steps run live: {rss_live[0]:.0f} MiB (peak {rss_live[1]:.0f} MiB); "
          f"after {args.jumps} jumps: {rss_live_after_jumps[0]:.0f} MiB; reopened + {args.jumps} jumps: "
          f"{rss_open[0]:.0f} MiB (peak {rss_open[1]:.0f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
