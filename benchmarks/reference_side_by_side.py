"""Our Open6DOR V2 evaluator side by side with the reference evaluator's own code.

The reference code (SoFar's ``open6dor/eval_open6dor.py`` and ``open6dor/evaluator.py``) is
imported from ``--reference-code`` at run time; nothing of it, nor of its task data, is kept in
this repository. For every real task folder under ``--tasks`` (``task_config_new5.json``) the
script writes ``--per-task`` predictions (``output/result.json``) into a scratch folder, placed
around that task's decision boundaries: the target just either side of each position test, the
rotation deviation just either side of 45 degrees (45 < d < 46 is where the reference's
``int(deviation) <= 45`` differs), matrices that are no rotation, and a missing result file. The
predictions are deterministic (``--seed``).

Each prediction is scored by the reference (its track's ``evaluate_spatial_*`` on that one task
folder: the verdict is the rate it prints, the deviation the one it writes) and by ours
(``score_task_folder``, what ``vlmpose evaluate`` runs) under both rules. Printed: the deviations'
largest difference, the verdict agreement under each of our rules, and each disagreement with the
documented departure (``vlmpose_core/open6dor/evaluate.py``, points 1-6) that explains it; then
the rates over all predictions as the reference prints them beside ``reference_rates``. Exits 1
when our reference rules differ from the reference code anywhere (a verdict, or a deviation by
more than 1e-3 degrees).

``--derived`` adds variants of each real task with one field changed (the position tag, the
annotation's axis or stage, the track) so the departures the real tasks cannot reach are checked
against the reference code too; they are reported apart and named ``<task>~<change>``.

    python benchmarks/reference_side_by_side.py --reference-code SOFAR_CHECKOUT --tasks TASKS_DIR
        [--per-task 77] [--derived] [--seed 0] [--work DIR] [--show-agreeing]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib.util
import io
import json
import re
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vlmpose_core.open6dor.evaluate import (  # noqa: E402 (after the path is set)
    CONFIG_NAME,
    RULES,
    detect_track,
    find_task_folders,
    quat_to_matrix,
    reference_rates,
    score_task_folder,
    why_rules_differ,
)

TRACK_DIR = {"position": "task_refine_pos", "rotation": "task_refine_rot", "6dof": "task_refine_6dof"}
REFERENCE_FUNCTION = {
    "position": "evaluate_spatial_pos",
    "rotation": "evaluate_spatial_rot",
    "6dof": "evaluate_spatial_6dof",
}
VERDICT_RATE = {"position": "all acc", "rotation": "all acc", "6dof": "6-dof all acc"}
DEVIATIONS = (0.0, 20.0, 44.9, 44.9999, 45.0001, 45.2, 45.5, 45.8, 45.9999, 46.0001, 46.5, 90.0, 179.0)
"""Rotation deviations (degrees) the predictions aim at: around 45 and the truncation band 45..46."""


# ----------------------------------------------------------------------------- the reference code


def load_reference(code: Path):
    """The reference's ``eval_open6dor`` module, imported from a SoFar checkout (or its open6dor/)."""
    folder = code / "open6dor" if (code / "open6dor" / "eval_open6dor.py").is_file() else code
    if not (folder / "eval_open6dor.py").is_file() or not (folder / "evaluator.py").is_file():
        sys.exit(f"reference_side_by_side: no eval_open6dor.py and evaluator.py in {code} or {code / 'open6dor'}")
    sys.path.insert(0, str(folder))  # eval_open6dor does `import evaluator`
    spec = importlib.util.spec_from_file_location("reference_eval_open6dor", folder / "eval_open6dor.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module, folder


def reference_verdict(ref, track: str, config_path: Path, scratch: Path) -> dict:
    """The reference's outcome on one task folder: ``success`` (None: it skips the task), ``deviation``,
    ``position_success`` (6-DoF), ``printed`` (its rate lines), or ``crash`` (its exception)."""
    out = io.StringIO()
    eval_file = scratch / "reference_eval.json"
    try:
        with contextlib.redirect_stdout(out), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy on a NaN matrix
            getattr(ref, REFERENCE_FUNCTION[track])([str(config_path)], str(eval_file))
    except Exception as exc:  # the reference crashes on some inputs; that is a finding, not our error
        return {"crash": f"{type(exc).__name__}: {exc}"}
    printed = parse_rates(out.getvalue())
    entry = next(iter(json.loads(eval_file.read_text()).values()))
    deviation = entry.get("deviation")
    skipped = track != "position" and isinstance(deviation, str)
    return {
        "success": None if skipped else printed[VERDICT_RATE[track]] > 0.5,
        "deviation": deviation if isinstance(deviation, (int, float)) else None,
        "position_success": bool(entry["pos_success"]) if "pos_success" in entry else None,
        "printed": printed,
    }


def parse_rates(text: str) -> dict[str, float]:
    """``{"level1 acc": 0.99, ...}`` from the lines the reference prints."""
    return {m.group(1).strip(): float(m.group(2)) for m in re.finditer(r"^(.*acc):\s*(\S+)\s*$", text, re.M)}


# ----------------------------------------------------------------------------- the predictions


def rot(axis, deg: float) -> np.ndarray:
    """(3, 3) rotation of ``deg`` degrees about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    a = np.radians(deg)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def annotation(config: dict) -> dict | None:
    instruction = str(config.get("rotation_instruction") or "")
    for phrase, annot in ((config.get("anno_target") or {}).get("annotation") or {}).items():
        if phrase and phrase in instruction:
            return annot
    return None


def position_cases(config: dict) -> list[tuple[str, list[float]]]:
    """(label, target position) pairs just either side of the task's position test."""
    objs = np.array([r[:3] for r in config["init_obj_pos"]], dtype=float)
    base = objs[-1].copy()
    tag = str(config.get("position_tag", "")).lower()
    steps = (-0.03, -1e-4, 0.0, 1e-4, 0.03)

    def at(**coords) -> list[float]:
        p = base.copy()
        for name, v in coords.items():
            p["xyz".index(name)] = v
        return p.tolist()

    side = {"front": "x", "behind": "x", "back": "x", "left": "y", "right": "y", "top": "z"}
    if tag in side:
        k = side[tag]
        ref = objs[0]["xyz".index(k)]
        return [(f"{k} = ref {d:+g}", at(**{k: ref + d})) for d in steps]
    if tag in ("between", "center"):
        refs = objs[:2] if tag == "between" else objs[:-1]
        (x0, y0), (x1, y1) = refs[:, :2].min(axis=0), refs[:, :2].max(axis=0)
        xm, ym, far_x, far_y = (x0 + x1) / 2, (y0 + y1) / 2, x1 + 0.2, y1 + 0.2
        in_y_range_x = ym if not x0 < ym < x1 else (y0 + ym) / 2  # an x inside the y range: the typo's case
        cases = [
            ("inside both ranges", at(x=xm, y=ym)),
            ("x inside, y outside", at(x=xm, y=far_y)),
            ("x outside, y inside", at(x=far_x, y=ym)),
            ("both outside", at(x=far_x, y=far_y)),
            ("x outside but in the y range, y outside", at(x=in_y_range_x, y=far_y)),
            ("x on the x range's edge", at(x=x1, y=far_y)),
            ("x just inside", at(x=x1 - 1e-4, y=far_y)),
            ("y just inside, x outside", at(x=far_x, y=y1 - 1e-4)),
        ]
        return cases
    return [("anywhere (unknown tag)", base.tolist()), ("origin", [0.0, 0.0, 0.0])]


def rotation_cases(config: dict, rng: np.random.Generator) -> list[tuple[str, object]]:
    """(label, transform_matrix) pairs: deviations around 45 degrees, then matrices that are no rotation.

    The delta ``transform_matrix`` carries the initial orientation to ``R_tilt @ R_spin @ R_goal``
    (x|y|z axes: a spin about the goal axis keeps the deviation, a tilt about a perpendicular axis is
    the deviation); axis ``n``: half the cases put the full angle on the final orientation, half on
    the delta (where the reference looks).
    """
    annot = annotation(config) or {}
    quats = annot.get("quat") or [[0.0, 0.0, 0.0, 1.0]]
    goal = quat_to_matrix(quats[0] if isinstance(quats[0], (list, tuple)) else quats)
    init = quat_to_matrix(np.asarray(config["init_obj_pos"][-1][3:7], dtype=float))
    axis_name = str(annot.get("axis", "z")).lower()
    cases: list[tuple[str, object]] = []
    for dev in DEVIATIONS:
        if axis_name in ("x", "y", "z"):
            axis = np.eye(3)["xyz".index(axis_name)]
            perp = np.cross(axis, rng.normal(size=3))
            final = rot(perp, dev) @ rot(axis, rng.uniform(0, 360)) @ goal
            cases.append((f"deviation {dev:g}", final @ init.T))
        else:
            u = rng.normal(size=3)
            cases.append((f"final {dev:g} from the goal", goal @ rot(u, dev) @ init.T))
            cases.append((f"delta {dev:g} from the goal", goal @ rot(u, dev)))
    good = goal @ init.T
    noise = rng.normal(size=(3, 3))
    cases += [
        ("1.5 x a rotation", 1.5 * good),
        ("a rotation + 1% noise", good + 0.01 * noise),
        ("a rotation + 10% noise", good + 0.1 * noise),
        ("a reflection", good @ np.diag([1.0, 1.0, -1.0])),
        ("zeros", np.zeros((3, 3))),
        ("NaN", np.full((3, 3), np.nan)),
        ("2 x 2", np.eye(2)),
    ]
    return cases


def predictions(config: dict, track: str, n: int, seed: int) -> list[tuple[str, dict | None]]:
    """``n`` (label, result.json dict or None for no file) for one task, deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    pos = position_cases(config) if track != "rotation" else [("initial position", config["init_obj_pos"][-1][:3])]
    rots = rotation_cases(config, rng) if track != "position" else [("identity", np.eye(3))]
    out: list[tuple[str, dict | None]] = [("no output/result.json", None)]
    i = 0
    while len(out) < n:
        (pl, p), (rl, r) = pos[(i + i // len(rots)) % len(pos)], rots[i % len(rots)]  # each rotation meets
        # every position in turn
        label = pl if track == "position" else rl if track == "rotation" else f"{pl}; {rl}"
        matrix = np.asarray(r, dtype=float)
        out.append(
            (
                label,
                {
                    "target_position": [float(v) for v in p],
                    "transform_matrix": [[float(v) for v in row] for row in matrix],
                },
            )
        )
        i += 1
    return out


def write_prediction_folder(root: Path, config: dict, name: str, result: dict | None) -> Path:
    folder = root / name
    folder.mkdir(parents=True)
    (folder / CONFIG_NAME).write_text(json.dumps(config))
    if result is not None:
        (folder / "output").mkdir()
        (folder / "output" / "result.json").write_text(json.dumps(result, allow_nan=True))
    return folder


# ----------------------------------------------------------------------------- derived tasks


def derived_tasks(name: str, config: dict) -> list[tuple[str, str, dict]]:
    """(name, track, config) variants of a real task, one field changed each."""
    out = []
    for tag in ("left", "right", "front", "top", "between", "center", "back"):
        if tag != config.get("position_tag"):
            out.append((f"{name}~tag={tag}", "6dof", {**config, "position_tag": tag}))
    out.append((f"{name}~tag=back,position-track", "position", {**config, "position_tag": "back"}))
    out.append((f"{name}~tag=Left,position-track", "position", {**config, "position_tag": "Left"}))
    out.append((f"{name}~position-track", "position", config))
    out.append((f"{name}~rotation-track", "rotation", config))
    for change, fields in (("axis=n", {"axis": "n"}), ("axis=x", {"axis": "x"}), ("stage=2", {"stage": 2})):
        c = copy.deepcopy(config)
        for annot in c["anno_target"]["annotation"].values():
            annot.update(fields)
        out.append((f"{name}~{change}", "6dof", c))
    c = {**config, "rotation_instruction": "a phrase no annotation holds"}
    out.append((f"{name}~no-matching-annotation", "6dof", c))
    return out


# ----------------------------------------------------------------------------- side by side


def score_both(folder: Path, track: str) -> dict[str, dict]:
    return {rules: score_task_folder(folder, track=track, rules=rules) for rules in RULES}


def run_task_set(ref, name: str, track: str, config: dict, n: int, seed: int, work: Path) -> list[dict]:
    """Every prediction of one task: the reference's outcome and our lines under both rules."""
    rows = []
    root = work / TRACK_DIR[track] / name.replace("/", "_")
    for i, (label, result) in enumerate(predictions(config, track, n, seed)):
        folder = write_prediction_folder(root, config, f"pred{i:03d}", result)
        ours = score_both(folder, track)
        rows.append(
            {
                "task": name,
                "track": track,
                "i": i,
                "label": label,
                "folder": folder,
                "config": config,
                "reference": reference_verdict(ref, track, folder / CONFIG_NAME, work),
                "ours": ours,
            }
        )
    return rows


def summarize(rows: list[dict], title: str, show_agreeing: bool) -> int:
    """The table: deviations, verdict agreement per rules, each disagreement and its departure.

    Returns how many predictions our reference rules get wrong (a verdict, or a deviation off by
    more than 1e-3 degrees): 0 is the target."""
    print(f"\n## {title}: {len(rows)} predictions on {len({r['task'] for r in rows})} task(s)")
    crashed = [r for r in rows if "crash" in r["reference"]]
    scored = [r for r in rows if "crash" not in r["reference"]]
    for rules in RULES:
        diffs = [
            abs(r["reference"]["deviation"] - r["ours"][rules]["rotation_deviation_deg"])
            for r in scored
            if r["reference"]["deviation"] is not None and r["ours"][rules]["rotation_deviation_deg"] is not None
        ]
        far = [
            r
            for r in scored
            if r["reference"]["deviation"] is not None
            and r["ours"][rules]["rotation_deviation_deg"] is not None
            and abs(r["reference"]["deviation"] - r["ours"][rules]["rotation_deviation_deg"]) > 1e-3
        ]
        agree = sum(r["reference"]["success"] == r["ours"][rules]["success"] for r in scored)
        print(
            f"- {rules:9s} rules: deviations compared {len(diffs)}, max |diff| "
            f"{max(diffs) if diffs else float('nan'):.2e} deg ({len(far)} over 1e-3); "
            f"verdicts agree {agree}/{len(scored)}"
        )
        for r in far:
            print(
                f"    deviation differs, {r['task']} #{r['i']} ({r['label']}): reference "
                f"{r['reference']['deviation']:.4f}, ours {r['ours'][rules]['rotation_deviation_deg']:.4f} "
                f"({explain_deviation(r)})"
            )
    word = {True: "success", False: "failure", None: "skipped"}
    print("\n| task | # | prediction | reference code | ours, reference rules | ours, corrected rules | why |")
    print("|---|---|---|---|---|---|---|")
    for r in scored:
        ref_ok, ours = r["reference"]["success"], r["ours"]
        if not show_agreeing and ref_ok == ours["reference"]["success"] == ours["corrected"]["success"]:
            continue
        why = why_rules_differ(r["config"], ours["corrected"], ours["reference"]) or ""
        if ref_ok != ours["reference"]["success"]:
            why = "UNEXPLAINED: our reference rules disagree with the reference code"
        print(
            f"| {r['task']} | {r['i']} | {r['label']} | {word[ref_ok]} | {word[ours['reference']['success']]} | "
            f"{word[ours['corrected']['success']]} | {why} |"
        )
    for r in crashed:
        print(
            f"| {r['task']} | {r['i']} | {r['label']} | crashed: {r['reference']['crash'][:80]} | "
            f"{word[r['ours']['reference']['success']]} | {word[r['ours']['corrected']['success']]} | "
            "the reference raises (ours: a null verdict with a note, point 4) |"
        )
    why_counts: dict[str, int] = {}
    for r in scored:
        w = why_rules_differ(r["config"], r["ours"]["corrected"], r["ours"]["reference"])
        if w:
            key = w.split(":")[0]
            why_counts[key] = why_counts.get(key, 0) + 1
    print(
        "\ncorrected vs. reference verdicts differ by departure: "
        + (", ".join(f"point {k}: {v}" for k, v in sorted(why_counts.items())) or "none")
    )
    wrong = [
        r
        for r in scored
        if r["reference"]["success"] != r["ours"]["reference"]["success"]
        or (
            r["reference"]["deviation"] is not None
            and r["ours"]["reference"]["rotation_deviation_deg"] is not None
            and abs(r["reference"]["deviation"] - r["ours"]["reference"]["rotation_deviation_deg"]) > 1e-3
        )
    ]
    return len(wrong)


def explain_deviation(r: dict) -> str:
    annot = annotation(r["config"]) or {}
    if str(annot.get("axis", "")).lower() == "n":
        return "point 3: axis 'n', corrected compares the final orientation, the reference the delta"
    if r["ours"]["corrected"]["error"]:
        return "point 5: no rotation; corrected fails it, the reference reads it as 180 degrees about x"
    return "no documented departure"


def rates_side_by_side(ref, rows: list[dict], work: Path) -> None:
    """The reference's rates over all predictions of a track at once, beside :func:`reference_rates`."""
    print("\nRates over all predictions (the reference's printed rates | ours, reference_rates):")
    for track in ("position", "rotation", "6dof"):
        mine = [r for r in rows if r["track"] == track and "crash" not in r["reference"]]
        if not mine:
            continue
        out = io.StringIO()
        with contextlib.redirect_stdout(out), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy on a NaN matrix
            getattr(ref, REFERENCE_FUNCTION[track])(
                [str(r["folder"] / CONFIG_NAME) for r in mine], str(work / "reference_eval_all.json")
            )
        theirs = parse_rates(out.getvalue())
        ours = reference_rates([r["ours"]["reference"] for r in mine]).get(track, {})
        names = {
            "level1 acc": "level1",
            "level2 acc": "level2",
            "level3 acc": "level3",
            "all acc": "all",
            "6-dof pos acc": "pos",
            "6-dof rot acc": "rot",
            "6-dof all acc": "all",
        }
        cells = [f"{k} {v:.5f} | {ours.get(names.get(k, k), 0.0):.5f}" for k, v in theirs.items()]
        print(f"- {track} ({len(mine)}): " + "; ".join(cells))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--reference-code",
        type=Path,
        required=True,
        help="a SoFar checkout (or its open6dor/ folder) holding eval_open6dor.py and evaluator.py",
    )
    parser.add_argument("--tasks", type=Path, required=True, help="folder with Open6DOR V2 task folders")
    parser.add_argument("--per-task", type=int, default=77, help="predictions per real task (default 77)")
    parser.add_argument("--per-derived", type=int, default=30, help="predictions per derived task (default 30)")
    parser.add_argument("--derived", action="store_true", help="also score variants of each task, one field changed")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, help="scratch folder (default: a temporary one, removed)")
    parser.add_argument("--show-agreeing", action="store_true", help="list predictions all three agree on too")
    args = parser.parse_args(argv)
    ref, folder = load_reference(args.reference_code.expanduser())
    tasks = find_task_folders(args.tasks)
    if not tasks:
        sys.exit(f"reference_side_by_side: no {CONFIG_NAME} under {args.tasks}")
    work = args.work or Path(tempfile.mkdtemp(prefix="vlmpose-side-by-side-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"reference code: {folder}; tasks: {', '.join(str(t) for t in tasks)}; seed {args.seed}")
    try:
        real, derived = [], []
        for k, task in enumerate(tasks):
            config = json.loads((task / CONFIG_NAME).read_text())
            track = detect_track(task, config)
            real += run_task_set(ref, task.name, track, config, args.per_task, args.seed + k, work)
            if args.derived:
                for name, dtrack, dconfig in derived_tasks(task.name, config):
                    derived += run_task_set(ref, name, dtrack, dconfig, args.per_derived, args.seed + k, work)
        wrong = summarize(real, "Real tasks", args.show_agreeing)
        rates_side_by_side(ref, real, work)
        if derived:
            wrong += summarize(derived, "Derived tasks (one field of a real task changed)", args.show_agreeing)
            rates_side_by_side(ref, derived, work)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    print(
        f"\n{'OK' if not wrong else 'MISMATCH'}: our reference rules differ from the reference code on {wrong} of "
        f"{len(real) + len(derived)} predictions"
    )
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
