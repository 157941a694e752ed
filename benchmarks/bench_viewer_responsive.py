"""Viewer responsiveness and memory at the defaults a user gets (10 views of 1024 px, heuristic agent),
through the real viewer process, measured both over the websocket and in headless Chromium.

Targets (ratio = median / target; <= 1.0 meets it): a click on Step until the new step is shown
<= 0.5 s; a timeline jump (slider over the websocket, the J / K keys in the browser) <= 0.2 s; a
1,500-step session (4 views of 128 px) opens in <= 3 s (process start to its last step shown); the
viewer's memory (RSS) after ``--steps`` steps run live <= 500 MB, and it stops growing with length
(RSS at a third of the run and at its end are both printed).

    env -u PYTHONDONTWRITEBYTECODE .venv/bin/python benchmarks/bench_viewer_responsive.py \
        [--baseline main] [--steps 300] [--clicks 20] [--jumps 20] [--long 1500] [--no-browser]

``--baseline REV`` runs the same measurements on git revision REV (checked out in a temporary
``git worktree``, imported through a PYTHONPATH of links to its packages, the same venv) in the
same run, and prints both figures side by side. The load average is printed with the figures:
on a shared machine, medians move with it.

What it does: makes an empty session of kitchen.glb with an instruction the heuristic can never
satisfy, so the loop runs until ``--steps`` steps; opens it with ``vlmpose-viewer --session`` (a
subprocess, as a person would); a websocket client (tests/viser_client.py) clicks Step
``--clicks`` times, then Run to the end, then jumps the timeline; headless Chromium (Playwright,
/usr/bin/chromium) then clicks Step and presses J / K on the same viewer. A ``--long``-step session
of 4 views of 128 px is built once with the engine and reopened ``--opens`` times.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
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
from headless_chromium import CHROMIUM, chromium  # noqa: E402
from viser_client import ViserTestClient, printed_url  # noqa: E402

STEP_TARGET_S, JUMP_TARGET_S, OPEN_TARGET_S, RSS_TARGET_MB = 0.5, 0.2, 3.0, 500.0
INSTRUCTION = "Place the mug to the left of the plate and to the right of the plate"  # never faithful
KITCHEN = ROOT / "sample_scenes" / "kitchen.glb"
PACKAGES = {
    "vlmpose_core": "vlmpose_core",
    "vlmpose_viewer": "app",
    "vlmpose_prompts": "static_prompts",
    "vlmpose_samples": "sample_scenes",
}
"""Import name -> folder in a checkout (pyproject's package-dir), for ``--baseline``."""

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


def shown_step(c: ViserTestClient) -> int:
    """The step id the page's step panel shows (-1: none)."""
    found = [int(m.group(1)) for md in c.markdown_texts() for m in [re.search(r"(?:^|\n)### #(\d+) ", md)] if m]
    return max(found, default=-1)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


class Viewer:
    """A ``vlmpose-viewer`` subprocess and a websocket client connected to it."""

    def __init__(self, args: list[str]) -> None:
        self.port = free_port()
        self.started = time.perf_counter()
        # -P: the checkout's own vlmpose_core/ folder (cwd) must not come before the PYTHONPATH's packages
        self.proc = subprocess.Popen(
            [sys.executable, "-P", "-m", "vlmpose_viewer.main", "--port", str(self.port), *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            self.url = printed_url(self.proc.stdout, 60)  # the printed URL carries the launch's token
        except TimeoutError:
            self.proc.kill()
            raise SystemExit(f"viewer did not start within 60 s: {self.proc.stderr.read()[-800:]}") from None
        self.client = ViserTestClient(self.url)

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

    Engine.create(
        load_scene(KITCHEN),
        INSTRUCTION,
        model="heuristic",
        session_dir=folder,
        config=LoopConfig(views=views, size=size, max_iterations=iterations),
        scene_args={"scene": KITCHEN},
    ).close()
    return folder


def run_session(folder: Path, steps: int) -> Path:
    """A session of ``steps`` recorded steps (4 views of 128 px), run with the engine (no viewer).

    A branch holds at most 302 steps (100 iterations, the bound of ``max_iterations``), so a longer
    session is several branches: run to the end, then redo from step #2 (a new branch), as a person
    trying the run again would; the viewer opens it on the last branch."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.scene.io import load_scene

    new_session(folder, iterations_for(min(steps, 302)), views=4, size=128)
    engine = Engine.open(folder, scene=load_scene(KITCHEN))
    try:
        while len(engine.records()) < steps:
            if engine.pending() is None:
                engine.rewind(2)
            engine.step()
    finally:
        engine.close()
    return folder


def iterations_for(steps: int) -> int:
    return max(1, (steps - 2 + 2) // 3)  # 2 selection steps, then 3 per iteration


def session_chain(session: Path) -> list[int]:
    """Step ids of the session's current chain, in timeline order (read without the viewer)."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.scene.io import load_scene

    engine = Engine.open(session, scene=load_scene(KITCHEN))
    try:
        return [rec.index for rec in engine.chain()]
    finally:
        engine.close()


def time_jumps(c: ViserTestClient, ids: list[int], count: int, seed: int = 0) -> list[float]:
    """Seconds from moving the timeline to a random step of the chain until that step's panel is shown
    (the slider's values are step ids); none when the chain has fewer than two steps to jump between."""
    rng = random.Random(seed)
    times, current = [], len(ids) - 1
    if len(ids) < 2:
        return times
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


def browser_times(url: str, first_new: int, clicks: int, jumps: int) -> tuple[list[float], list[float], float]:
    """In headless Chromium: seconds from a click on Step until the new step's heading is on the page (and
    Step is enabled again), and from a J / K key press until the neighbouring step's heading is; the
    seconds from opening the page to the last step's heading shown."""

    def heading(page, index: int):
        return page.locator("h3").filter(has_text=re.compile(rf"^#{index} "))

    step_times, jump_times = [], []
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        t0 = time.perf_counter()
        page.goto(url, wait_until="domcontentloaded", timeout=60_000)
        heading(page, first_new - 1).first.wait_for(timeout=60_000)
        page_open = time.perf_counter() - t0
        step = page.get_by_role("button", name=CONTROLS["step"], exact=True).first
        for index in range(first_new, first_new + clicks):
            step.wait_for(timeout=60_000)
            page.wait_for_function("b => !b.disabled", arg=step.element_handle(), timeout=60_000)
            t0 = time.perf_counter()
            step.click()
            heading(page, index).first.wait_for(timeout=60_000)
            page.wait_for_function("b => !b.disabled", arg=step.element_handle(), timeout=60_000)
            step_times.append(time.perf_counter() - t0)
        page.evaluate("document.activeElement && document.activeElement.blur()")  # keys go to the page
        shown = first_new + clicks - 1
        for n in range(jumps):
            key, target = ("k", shown - 1) if n % 2 == 0 else ("j", shown + 1)
            t0 = time.perf_counter()
            page.keyboard.press(key)
            heading(page, target).first.wait_for(timeout=20_000)
            jump_times.append(time.perf_counter() - t0)
            shown = target
    return step_times, jump_times, page_open


def median_line(what: str, times: list[float], target: float, unit: str = "s") -> str:
    """The line of one measurement; "not measured" when it was asked for zero times (``--opens 0`` ...)."""
    if not times:
        return f"{what}: not measured"
    med = statistics.median(times)
    return (
        f"{what}: median {med:.3f} {unit} over {len(times)} (min {min(times):.3f}, max {max(times):.3f}); "
        f"target {target:g} {unit}; ratio {med / target:.2f}"
    )


def medians(**times: list[float]) -> dict[str, float]:
    """The median of each measurement that was taken (one asked for zero times has none)."""
    return {key: statistics.median(values) for key, values in times.items() if values}


def measure(args: argparse.Namespace) -> dict:
    """Every figure, as a dict (``lines``: the printed lines)."""
    work = Path(tempfile.mkdtemp(prefix="vlmpose-bench-viewer-"))
    lines = [f"load average before: {load()}"]
    out: dict = {"lines": lines}
    try:
        session = new_session(work / "session", iterations_for(args.steps), views=args.views, size=args.size)
        viewer = Viewer(["--session", str(session)])
        c = viewer.client
        try:
            c.wait_for(lambda cl: any(READY in md for md in cl.markdown_texts()), 120, "the engine to be ready")
            clicks = time_clicks(c, range(args.clicks))
            lines.append(median_line("websocket: click Step -> new step shown", clicks, STEP_TARGET_S))
            browser = not args.no_browser and args.clicks > 0  # the page's figures start from a stepped session
            if not args.no_browser and not browser:
                lines.append("browser: not measured (--clicks 0)")
            if browser:
                b_steps, b_jumps, b_open = browser_times(viewer.url, args.clicks, args.clicks, args.jumps)
                lines.append(
                    median_line("browser: click Step -> new step's heading on the page", b_steps, STEP_TARGET_S)
                )
                lines.append(median_line("browser: J / K -> neighbouring step's heading", b_jumps, JUMP_TARGET_S))
                lines.append(f"browser: page open -> step #{args.clicks - 1} shown: {b_open:.2f} s")
            done = 2 * args.clicks if browser else args.clicks
            ws_jumps = time_jumps(c, list(range(done)), args.jumps)
            lines.append(median_line(f"websocket: timeline jump, {done}-step session", ws_jumps, JUMP_TARGET_S))
            third = max(args.steps // 3, done)
            rss_third = None
            t0 = time.perf_counter()
            c.click(CONTROLS["run"])
            if third < args.steps:
                c.wait_for(lambda cl: shown_step(cl) >= third, 3600, f"step #{third}")  # a redraw may skip a step
                rss_third = rss_mb(viewer.proc.pid)
            c.wait_for(lambda cl: any(FINISHED in md for md in cl.markdown_texts()), 3600, "the run to finish")
            run_s = time.perf_counter() - t0
            rss_end = rss_mb(viewer.proc.pid)
            ids = session_chain(session)
            live_jumps = time_jumps(c, ids, args.jumps)
            lines.append(
                f"Run to {len(ids)} steps: {run_s:.1f} s ({run_s / max(len(ids) - done, 1) * 1000:.0f} ms per step)"
            )
            lines.append(
                median_line(f"websocket: timeline jump, live {len(ids)}-step session", live_jumps, JUMP_TARGET_S)
            )
            grew = (
                ""
                if rss_third is None
                else (
                    f"; at step #{third}: {rss_third[0]:.0f} MiB (growth over the last "
                    f"{len(ids) - third} steps {rss_end[0] - rss_third[0]:+.0f} MiB)"
                )
            )
            lines.append(
                f"viewer RSS after {len(ids)} steps run live: {rss_end[0]:.0f} MiB (peak {rss_end[1]:.0f} "
                f"MiB); target {RSS_TARGET_MB:g} MiB; ratio {rss_end[0] / RSS_TARGET_MB:.2f}{grew}"
            )
            out.update(medians(step_ws=clicks, jump_ws=live_jumps), rss=rss_end[0])
            if browser:
                out.update(medians(step_browser=b_steps, jump_browser=b_jumps))
        finally:
            viewer.close()

        long_session = Path(args.long_session)
        # nothing to open: the long session is not read (a baseline may not read the format it is in)
        shown = session_chain(long_session) if args.opens else []
        opens: list[float] = []
        rss_open = (0.0, 0.0)
        long_jumps: list[float] = []
        for n in range(args.opens):
            viewer = Viewer(["--session", str(long_session)])
            try:
                viewer.client.wait_for(shows_step(shown[-1]), 120, f"the last step #{shown[-1]}")
                opens.append(time.perf_counter() - viewer.started)
                if n == 0:
                    long_jumps = time_jumps(viewer.client, shown, args.jumps, seed=1)
                    rss_open = rss_mb(viewer.proc.pid)
            finally:
                viewer.close()
        lines.append(
            median_line(
                f"open a {args.long}-step session of 4 x 128 px ({len(shown)} steps on the branch "
                "shown; process start -> its last step shown)",
                opens,
                OPEN_TARGET_S,
            )
        )
        lines.append(
            median_line(f"websocket: timeline jump, reopened {len(shown)}-step session", long_jumps, JUMP_TARGET_S)
        )
        if opens:  # the RSS is read on the first opening
            lines.append(
                f"viewer RSS, reopened {len(shown)}-step session + {args.jumps} jumps: {rss_open[0]:.0f} MiB "
                f"(peak {rss_open[1]:.0f} MiB)"
            )
            out.update(rss_long=rss_open[0])
        else:
            lines.append(f"viewer RSS, reopened {len(shown)}-step session: not measured")
        out.update(medians(open=opens))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    lines.append(f"load average after: {load()}")
    return out


def package_links(tree: Path, links: Path) -> Path:
    """A folder of links named as the packages import, to their folders in checkout ``tree``."""
    links.mkdir(parents=True)
    for name, folder in PACKAGES.items():
        (links / name).symlink_to(tree / folder)
    return links


def with_path(links: Path) -> dict:
    return dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(links), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    )


def use_this_checkout(work: Path) -> None:
    """Import (here and in the viewers started) the packages of the checkout this script is in, whichever
    checkout the venv was installed from."""
    links = package_links(ROOT, work / "this")
    os.environ.update(PYTHONPATH=with_path(links)["PYTHONPATH"])
    sys.path.insert(0, str(links))


def baseline_env(rev: str, work: Path) -> tuple[Path, dict]:
    """A temporary worktree of ``rev`` and the environment that imports its packages instead of ours."""
    tree = work / "tree"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return tree, with_path(package_links(tree, work / "links"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="steps to run live before measuring memory (300)")
    parser.add_argument("--clicks", type=int, default=20, help="timed Step clicks, websocket and browser each (20)")
    parser.add_argument("--jumps", type=int, default=20, help="timed timeline jumps per measurement (20)")
    parser.add_argument("--opens", type=int, default=3, help="timed reopenings of the long session (3)")
    parser.add_argument("--long", type=int, default=1500, help="steps of the long session, 4 x 128 px (1500)")
    parser.add_argument(
        "--long-session",
        help="the long session's folder: used when it exists, else built there "
        "and kept (default: built in a temporary folder)",
    )
    parser.add_argument("--views", type=int, default=10)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--no-browser", action="store_true", help="skip the Chromium measurements")
    parser.add_argument("--baseline", metavar="REV", help="measure git revision REV too, in the same run")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # a baseline child's output
    args = parser.parse_args(argv)
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print(
            "note: PYTHONDONTWRITEBYTECODE is set, so every process compiles its imports again; "
            "measure with `env -u PYTHONDONTWRITEBYTECODE`",
            file=sys.stderr,
        )
    if args.no_browser is False and not os.path.exists(CHROMIUM):
        print(f"note: {CHROMIUM} not found; the browser figures are skipped", file=sys.stderr)
        args.no_browser = True
    work = Path(tempfile.mkdtemp(prefix="vlmpose-bench-long-"))
    try:
        if not args.json:  # a baseline child imports its revision's packages (PYTHONPATH set by the parent)
            use_this_checkout(work)
        if args.long_session is None or not Path(args.long_session).exists():
            t0 = time.perf_counter()
            args.long_session = str(run_session(Path(args.long_session or work / "long"), args.long))
            print(f"built the {args.long}-step session in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        if args.json:
            print(json.dumps(measure(args)))
            return 0
        results = {}
        if args.baseline:
            tree, env = baseline_env(args.baseline, work / "baseline")
            try:
                child = [sys.executable, __file__, *(argv if argv is not None else sys.argv[1:])]
                i = child.index("--baseline")
                del child[i : i + 2]
                child += ["--json", "--long-session", args.long_session]
                done = subprocess.run(child, env=env, cwd=ROOT, capture_output=True, text=True)
                if done.returncode:
                    raise SystemExit(f"the baseline run failed: {done.stderr[-1500:]}")
                results[f"baseline {args.baseline}"] = json.loads(done.stdout.strip().splitlines()[-1])
                for text in results[f"baseline {args.baseline}"]["lines"]:  # seen even if the rest fails
                    print(f"baseline {args.baseline}: {text}", file=sys.stderr, flush=True)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
        rev = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
        results[f"this checkout ({rev}{' + changes' if dirty else ''})"] = measure(args)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        f"viewer responsiveness, heuristic agent, kitchen.glb, {args.views} views of {args.size} px, "
        f"{os.cpu_count()} cores (PYTHONDONTWRITEBYTECODE {'set' if os.environ.get('PYTHONDONTWRITEBYTECODE') else 'unset'})"
    )
    for name, res in results.items():
        print(f"-- {name}")
        for text in res["lines"]:
            print("  " + text)
    if len(results) == 2:
        (_, before), (_, after) = results.items()
        print("-- after / before")
        for key in ("step_ws", "step_browser", "jump_ws", "jump_browser", "open", "rss", "rss_long"):
            if key in before and key in after:
                print(f"  {key}: {before[key]:.3f} -> {after[key]:.3f} ({after[key] / before[key]:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
