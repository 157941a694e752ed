"""PNG figures beside the tables of ``report.md`` (``vlmpose bench``), ``compare.md`` (``vlmpose
bench compare``) and the prompt lab's ``report.md``.

Each figure has a ``*_data`` function that takes its numbers from the summary (or the compared
groups) and nothing else, so a figure shows exactly the table beside it, and a ``plot_*``
function that draws those numbers. Drawing uses matplotlib's object API on the Agg canvas (no
display, no global pyplot state, safe in any thread) and imports matplotlib only when a figure
is drawn, so commands that draw nothing do not pay its start-up. Every PNG is ``SIZE_PX``
pixels. Rates are drawn in percent.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

FIG_INCHES = (6.4, 4.0)
DPI = 100
SIZE_PX = (int(FIG_INCHES[0] * DPI), int(FIG_INCHES[1] * DPI))
"""(width, height) in pixels of every figure."""

TRACK_LEVEL_COLUMNS = (
    ("position", "level0", "Pos. L0"),
    ("position", "level1", "Pos. L1"),
    ("position", "overall", "Pos."),
    ("rotation", "level0", "Rot. L0"),
    ("rotation", "level1", "Rot. L1"),
    ("rotation", "level2", "Rot. L2"),
    ("rotation", "overall", "Rot."),
    ("6dof", "position", "6-DoF pos."),
    ("6dof", "rotation", "6-DoF rot."),
    ("6dof", "overall", "6-DoF"),
)
"""(track, key of summary["tracks"][track], label): the bars of the success figure, as report.md's table."""


def _percent(rate: float | None) -> float:
    return math.nan if rate is None else 100.0 * rate


# ----------------------------------------------------------------------------- data (tested)


def track_level_data(summary: Mapping) -> dict:
    """``{"labels": [...], "configs": {name: [percent or nan, ...]}}``: success per track and level."""
    configs = summary.get("configs") or {summary.get("config", "default"): summary}
    return {
        "labels": [label for _t, _k, label in TRACK_LEVEL_COLUMNS],
        "configs": {
            name: [_percent(s["tracks"][t][k]["success_rate"]) for t, k, _l in TRACK_LEVEL_COLUMNS]
            for name, s in configs.items()
        },
    }


def iterations_data(series: Mapping[str, Mapping[str, float | None]]) -> dict:
    """``{track: ([m, ...], [percent, ...])}`` from ``{track: {"m": rate}}`` (report.success_vs_iterations)."""
    return {
        track: ([int(m) for m in sorted(rates, key=int)], [_percent(rates[m]) for m in sorted(rates, key=int)])
        for track, rates in series.items()
    }


def calls_seconds_data(summary: Mapping) -> dict:
    """``{"configs": [...], "evaluator": [...], "proposer": [...], "seconds": [...]}``: per-task means per config."""
    configs = summary.get("configs") or {summary.get("config", "default"): summary}
    return {
        "configs": list(configs),
        "evaluator": [s["calls"]["evaluator"]["per_task"] for s in configs.values()],
        "proposer": [s["calls"]["proposer"]["per_task"] for s in configs.values()],
        "seconds": [s["seconds_per_task"]["mean"] for s in configs.values()],
    }


def compare_data(groups: Sequence[Mapping]) -> dict:
    """``{"labels", "a", "b", "difference", "low", "high"}`` (percent) from bench compare's groups.

    low, high : the paired 95% interval of B - A (Agresti-Min, :func:`vlmpose_core.bench.stats.matched_interval`);
    nan where there is none (fewer than two tasks).
    """
    labels, a, b, diff, low, high = [], [], [], [], [], []
    for g in groups:
        level = "all" if g["level"] is None else f"L{g['level']}"
        labels.append(f"{g['config']} {g['track']}" + ("" if g["track"] == "all" else f" {level}"))
        a.append(_percent(g["a"]))
        b.append(_percent(g["b"]))
        diff.append(_percent(g["difference"]))
        low.append(math.nan if g["ci95"] is None else 100.0 * g["ci95"][0])
        high.append(math.nan if g["ci95"] is None else 100.0 * g["ci95"][1])
    return {"labels": labels, "a": a, "b": b, "difference": diff, "low": low, "high": high}


def lab_data(summary: Mapping) -> dict:
    """``{"labels", "values", "difference", "low", "high"}`` (percent): the lab's agreement and each
    side's accuracy, and the paired accuracy difference (variant - recorded) with its 95% interval
    (nan where the steps have no truth, or fewer than two do)."""
    acc = summary.get("accuracy") or {}
    ci = acc.get("ci95")
    return {
        "labels": ["agreement", "accuracy recorded", "accuracy variant"],
        "values": [_percent(summary.get("agreement")), _percent(acc.get("recorded")), _percent(acc.get("variant"))],
        "difference": _percent(acc.get("difference")),
        "low": math.nan if not ci else 100.0 * ci[0],
        "high": math.nan if not ci else 100.0 * ci[1],
    }


# ----------------------------------------------------------------------------- drawing


def _figure(ncols: int = 1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=FIG_INCHES, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, ncols, squeeze=False)[0]


def warm_up() -> None:
    """Import matplotlib and load its font by drawing a throwaway figure (the first figure of a process
    costs 0.5-1 s more than the next ones): call it on a thread while model calls wait, and join that
    thread before drawing (matplotlib's first-use caches are not meant to be filled by two threads).
    Never raises: drawing the real figure reports any problem, in its own words."""
    import io

    try:
        fig, axes = _figure()
        axes[0].set_title("warm-up")
        fig.savefig(io.BytesIO(), format="png", dpi=DPI)
    except Exception:
        pass


def _save(fig, path: Path) -> Path:
    fig.savefig(path, format="png", dpi=DPI)
    return path


def _bars(ax, labels: Sequence[str], series: Mapping[str, Sequence[float]]) -> None:
    n = max(1, len(series))
    width = 0.8 / n
    for i, (name, values) in enumerate(series.items()):
        xs = [j + (i - (n - 1) / 2) * width for j in range(len(labels))]
        ax.bar(xs, [0.0 if math.isnan(v) else v for v in values], width, label=name)
    ax.set_xticks(range(len(labels)), labels, rotation=35, ha="right", fontsize=7)


def plot_track_level(data: Mapping, path: Path) -> Path:
    fig, (ax,) = _figure()
    _bars(ax, data["labels"], data["configs"])
    ax.set_ylim(0, 100)
    ax.set_ylabel("success (%)")
    ax.set_title("Success per track and level", fontsize=10)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_iterations(data: Mapping, path: Path, config: str) -> Path:
    fig, (ax,) = _figure()
    for track, (ms, rates) in data.items():
        ax.plot(ms, rates, marker="o", label=track)
    ax.set_ylim(0, 100)
    ax.set_xlabel("max iterations")
    ax.set_ylabel("success (%)")
    ax.set_title(f"Success vs. max iterations ({config})", fontsize=10)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_calls_seconds(data: Mapping, path: Path) -> Path:
    fig, (left, right) = _figure(2)
    nan = (
        [math.nan if v is None else v for v in data["evaluator"]],
        [math.nan if v is None else v for v in data["proposer"]],
    )
    _bars(left, data["configs"], {"evaluator": nan[0], "proposer": nan[1]})
    left.set_ylabel("calls per task")
    left.legend(fontsize=7)
    _bars(right, data["configs"], {"seconds": [math.nan if v is None else v for v in data["seconds"]]})
    right.set_ylabel("seconds per task (mean)")
    fig.suptitle("Calls and seconds per task", fontsize=10)
    return _save(fig, path)


def _interval_bars(ax, labels, values, low, high) -> None:
    xs = range(len(labels))
    ax.bar(xs, [0.0 if math.isnan(v) else v for v in values], 0.6)
    for x, v, lo, hi in zip(xs, values, low, high):
        if not (math.isnan(lo) or math.isnan(hi)):
            ax.errorbar([x], [v], yerr=[[v - lo], [hi - v]], color="black", capsize=3)
    ax.set_xticks(list(xs), labels, rotation=35, ha="right", fontsize=7)


def plot_compare(data: Mapping, path: Path) -> Path:
    fig, (left, right) = _figure(2)
    _bars(left, data["labels"], {"A": data["a"], "B": data["b"]})
    left.set_ylim(0, 100)
    left.set_ylabel("success (%)")
    left.legend(fontsize=7)
    _interval_bars(right, data["labels"], data["difference"], data["low"], data["high"])
    right.axhline(0.0, color="grey", linewidth=0.8)
    right.set_ylim(-100, 100)
    right.set_ylabel("B - A (%), paired 95% interval")
    fig.suptitle("Success per track and level, A vs. B", fontsize=10)
    return _save(fig, path)


def plot_lab(data: Mapping, path: Path, title: str) -> Path:
    fig, (left, right) = _figure(2)
    _interval_bars(left, data["labels"], data["values"], [math.nan] * 3, [math.nan] * 3)
    left.set_ylim(0, 100)
    left.set_ylabel("%")
    _interval_bars(right, ["variant - recorded"], [data["difference"]], [data["low"]], [data["high"]])
    right.axhline(0.0, color="grey", linewidth=0.8)
    right.set_ylim(-100, 100)
    right.set_ylabel("accuracy difference (%), paired 95% interval")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)
