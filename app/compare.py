"""Two runs side by side in one tab: the branch the tab shows (A) against another session (``--compare B``)
or another branch of the same session.

The alignment is :mod:`vlmpose_core.lab.alignment`'s, the one ``vlmpose compare`` prints: a table by
iteration (verdict, truth, action, tokens, seconds) with the first divergence highlighted. Both runs'
target poses are ghosts in the tab's 3D scene (A blue, B orange) and both truth distances share one
chart. Session B is opened read-only through the engine's normal session loading (confined, bounded),
with a copy of this viewer's scene, so a session of another scene is refused; no command ever reaches it.
"""

from __future__ import annotations

import copy
import html
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.errors import VlmposeError
from vlmpose_core.lab.alignment import align, divergence_words, iteration_cells, iterations_of

from .plots import (
    add_distance_chart,
    distance_range,
    distance_scales,
    target_pose_by_iteration,
    truth_distance_by_iteration,
)

COLORS = {"A": (43, 123, 214), "B": (230, 126, 34)}
"""Each run's colour: its ghosts in the 3D view and its line in the distance chart."""
NOTHING = "nothing"
SESSION_B = "session B (--compare)"
GHOST_OPACITY = 0.35
MAX_COMPARE_GHOSTS = 12
"""Ghosts per run: the poses of its latest iterations."""


def open_compared(folder: str | Path, scene: Any) -> Any:
    """Session B for ``--compare``: its engine (read only), or VlmposeError in one line naming --compare
    (not a session, a bench output, damaged, or a session of another scene)."""
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.cli.fields import as_flags
    from vlmpose_core.lab.sources import session_folders

    try:
        folders, bench = session_folders(folder)
        if bench is not None:
            raise VlmposeError(f"{folder} is a bench output; give one session folder (e.g. {folders[0]})")
        _check_same_scene(folders[0], scene)
        return Engine.open(folders[0], scene=copy.deepcopy(scene))  # its renames stay in its own copy
    except VlmposeError as exc:
        said = as_flags(str(exc).splitlines()[0], {"session_dir": "--compare"})
        raise VlmposeError(f"--compare {folder}: {said}") from None


def _check_same_scene(folder: Path, scene: Any) -> None:
    """Refuse a session recorded on another scene (its recorded scene file's sha256 is not this scene's)."""
    from vlmpose_core.engine.session_scene import check_session_scene

    from .sessions import session_header

    try:
        check_session_scene(session_header(folder), Path(folder), scene.source)
    except VlmposeError:
        raise VlmposeError(
            f"a session of another scene (not {Path(scene.source).name}); compare two sessions of the same scene"
        ) from None


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#%02x%02x%02x" % rgb


def _run_cell(cells: list[str]) -> str:
    """One run's part of a row, stacked to fit the panel: verdict · truth, then the action, then tokens · s."""
    verdict, truth, action, tokens, seconds = (html.escape(c) for c in cells)
    first = " · ".join(x for x in (f"<b>{verdict}</b>" if verdict else "", truth) if x)
    last = " · ".join(
        x
        for x in (f"{tokens} tokens" if tokens and tokens != "–" else tokens, f"{seconds} s" if seconds != "–" else "")
        if x
    )
    return "<br>".join(x for x in (first, action, last) if x)


def aligned_table_html(rows: list[Any]) -> str:
    """The aligned table: one row per iteration, A's cell then B's (each: verdict · truth, action,
    tokens · seconds); the first divergence highlighted."""
    head = ["it"] + [f"{run} verdict · truth / action / tokens · s" for run in "AB"]
    widths = ["14%", "43%", "43%"]
    ths = "".join(f"<th style='text-align:left;padding:1px 3px;width:{w}'>{h}</th>" for h, w in zip(head, widths))
    body = []
    for row in rows:
        style = "background:#ffd6d6;font-weight:600" if row.first else ""
        number = "sel" if row.number == 0 else str(row.number)
        cells = [
            html.escape(number + (" ▶ first divergence" if row.first else "")),
            _run_cell(iteration_cells(row.a)),
            _run_cell(iteration_cells(row.b)),
        ]
        tds = "".join(
            f"<td style='padding:2px 3px;vertical-align:top;border-top:1px solid #ddd'>{c}</td>" for c in cells
        )
        body.append(f"<tr style='{style}' data-differs='{html.escape(row.differs or '')}'>{tds}</tr>")
    return (
        "<table style='border-collapse:collapse;font-size:0.75em;width:100%;table-layout:fixed;"
        "overflow-wrap:anywhere'>"
        f"<thead><tr>{ths}</tr></thead><tbody>{''.join(body)}</tbody></table>"
    )


def distance_pair(a_chain: list[Any], b_chain: list[Any]) -> tuple[np.ndarray, ...]:
    """(iterations, A's distance, B's distance) over the iterations either has (NaN where one has none)."""
    (xa, ya), (xb, yb) = truth_distance_by_iteration(a_chain), truth_distance_by_iteration(b_chain)
    x = np.union1d(xa, xb)
    out = []
    for xs, ys in ((xa, ya), (xb, yb)):
        y = np.full(len(x), np.nan)
        y[np.searchsorted(x, xs)] = ys
        out.append(y)
    return (x.astype(np.float64), *out)


class ComparePanel:
    """The Compare tab of one browser tab (``tab``: its :class:`.tab.Tab`)."""

    def __init__(self, tab: Any) -> None:
        self.tab = tab
        gui = tab.client.gui
        compared = tab.app.compared
        with tab.panels.tabs.add_tab("Compare"):
            self.what = gui.add_markdown("")
            self.choice = gui.add_dropdown(
                "Compare with",
                self._options(),
                initial_value=SESSION_B if compared is not None else NOTHING,
                hint="the branch this tab shows (A) against the session given with "
                "--compare, or against another branch of this session (B)",
            )
            self.divergence = gui.add_markdown("")
            self.table = gui.add_html("")
            self.distance = add_distance_chart(
                gui, (("A", _hex(COLORS["A"])), ("B", _hex(COLORS["B"]))), title="Truth: distance to the goal, A and B"
            )
        self.choice.on_update(self._changed)
        self._ghosts: dict[tuple[str, int], Any] = {}
        self._key: Any = None
        self._range = (0.0, 1.0)

    def _options(self) -> list[str]:
        engine = self.tab.engine
        branches = [f"branch {b.branch}" for b in engine.branches] if engine is not None else []
        return [NOTHING, *([SESSION_B] if self.tab.app.compared is not None else []), *branches]

    def _changed(self, event: Any) -> None:
        if event.client is None:  # the server set it
            return
        with self.tab.app.lock:
            self.tab.refresh()

    def _b(self) -> tuple[Any, list[Any], str] | None:
        """(B's engine, B's chain, what B is) for the choice, or None."""
        choice, app, engine = str(self.choice.value), self.tab.app, self.tab.engine
        if choice == SESSION_B and app.compared is not None:
            return app.compared, app.compared.chain(), f"session `{app.compared_dir}` (read-only)"
        if choice.startswith("branch ") and engine is not None:
            branch = int(choice.split()[1])
            head = engine.branch_heads().get(branch)
            if head is not None or branch == int(engine.branch):
                chain = engine.chain() if branch == int(engine.branch) else engine.chain(head=head)
                return engine, chain, f"branch {branch} of this session"
        return None

    def update(self, a_chain: list[Any]) -> None:
        """Redraw for the chain this tab shows (A); nothing is sent when nothing changed."""
        options = self._options()
        if tuple(self.choice.options) != tuple(options):
            value = self.choice.value
            self.choice.options = options
            self.choice.value = value if value in options else NOTHING
        engine, compared = self.tab.engine, self.tab.app.compared
        b = self._b()
        key = (
            id(engine),
            len(engine.steps) if engine is not None else 0,
            self.tab.shown_branch(),
            str(self.choice.value),
            id(compared),
            tuple(int(r.index) for r in a_chain[-1:]),
        )
        if key == self._key:
            return
        self._key = key
        if b is None or engine is None:
            self.what.content = (
                "_Choose what to compare the branch shown with: another branch, or the session "
                "given with `vlmpose-viewer --compare B`._"
            )
            self.divergence.content = self.table.content = ""
            self.distance.data = (np.zeros(0),) * 3
            self._show_ghosts({})
            return
        b_engine, b_chain, what = b
        rows, first = align(iterations_of(engine, a_chain), iterations_of(b_engine, b_chain))
        self.what.content = f"**A** (blue): branch {self.tab.shown_branch()} of this session · **B** (orange): {what}"
        self.divergence.content = "**" + divergence_words(first) + "**"
        self.table.content = aligned_table_html(rows)
        data = distance_pair(a_chain, b_chain)
        self.distance.data = data
        y_range = distance_range(data[1:])
        if y_range != self._range:
            self._range = y_range
            self.distance.scales = distance_scales(y_range)
        self._show_ghosts({"A": a_chain, "B": b_chain})

    def _show_ghosts(self, chains: dict[str, list[Any]]) -> None:
        """Each run's target at each iteration's pose, in the run's colour; the other ghosts hidden."""
        scene, wanted = self.tab.app.scene, set()
        for run, chain in chains.items():
            target = next((r.target for r in reversed(chain) if r.target), None)
            if target is None or target not in scene.names:
                continue
            iterations, poses = target_pose_by_iteration(chain)
            for it, pose in list(zip(iterations.tolist(), poses))[-MAX_COMPARE_GHOSTS:]:
                wanted.add((run, it))
                self._ghost(run, it, scene[target], pose)
        for key, handle in self._ghosts.items():
            if key not in wanted:
                handle.visible = False

    def _ghost(self, run: str, it: int, obj: Any, pose: np.ndarray) -> None:
        from .scene_view import pose_to_viser

        wxyz, pos = pose_to_viser(pose)
        handle = self._ghosts.get((run, it))
        if handle is not None:
            handle.wxyz, handle.position, handle.visible = wxyz, pos, True
            return
        api, name = self.tab.client.scene, f"/compare/{run}/iter_{it}"
        if obj.kind == "mesh":
            handle = api.add_mesh_simple(
                name,
                np.asarray(obj.mesh.vertices, np.float32),
                np.asarray(obj.mesh.faces, np.uint32),
                color=COLORS[run],
                opacity=GHOST_OPACITY,
                wxyz=wxyz,
                position=pos,
                cast_shadow=False,
            )
        else:
            handle = api.add_point_cloud(
                name, np.asarray(obj.points, np.float32), COLORS[run], point_size=0.003, wxyz=wxyz, position=pos
            )
        self._ghosts[(run, it)] = handle
