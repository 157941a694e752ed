"""What the model is shown, measured per preset: arrow sizes, named views, hidden or cut arrows, labels.

For each case (sample scenes with a small or far target, and tasks of the synthetic suite, z-up) and
each preset, one scripted episode runs with the evaluator choosing view 1, 2, ... K in turn, so the
proposer is shown every view direction once. Printed per preset:

- arrow length: each arrow not pointing within 25° of the view direction, its projected length in
  the proposer image where it is longest, as a fraction of the image side (min, 10th percentile,
  median) and the share of arrows at least 8 % of the side;
- proposer requests where every such arrow reaches 8 % (item "arrows a model can read");
- views with a named side: evaluator images whose caption, and the prompt, name the side;
- arrows hidden: the tip behind an object in every proposer image and not drawn through it;
- arrows cut: the tip, its head or its letter outside every proposer image;
- label overlap: in the target-selection image, the share of each labelled object's mask its
  number label covers (mean, max).

Usage: ``python benchmarks/bench_views.py [--views 6] [--size 512] [--tasks 6]``
(renders only, no model; about a minute on two cores).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

SAMPLE_CASES = (
    ("kitchen", "teacup", ["teapot"]),
    ("kitchen", "spoon", ["bowl"]),
    ("kitchen", "mug", ["plate"]),
    ("tabletop_position", "ball", ["box"]),
    ("tabletop_rotation", "teacup", []),
)
MIN_FRACTION = 0.08
BESIDE = 0.2  # overlay.BESIDE_SHARE


def cases(n_tasks: int):
    from vlmpose_core.bench.suite import generate_suite
    from vlmpose_core.scene.io import load_scene, sample_scene_path

    for stem, target, related in SAMPLE_CASES:
        yield f"{stem}:{target}", load_scene(sample_scene_path(stem)), f"move the {target}", target, related
    for task in generate_suite(n_tasks, seed=0):
        yield task.task_id, task.scene, task.instruction, task.target, list(task.related)


def episode(scene, instruction, target, related, preset, views, size):
    from scripted_agent import NO, ROLES, ScriptedAgent, action
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig

    evaluations = [{**NO, "Image number": n} for n in range(1, views + 1)]
    agent = ScriptedAgent({"evaluator": evaluations, "proposer": [action((0, 0, 0))]})
    engine = Engine.create(
        scene,
        instruction,
        agents={r: agent for r in ROLES},
        target=target,
        related=related,
        config=LoopConfig(views=views, size=size, max_iterations=views, preset=preset),
    )
    engine.run()
    return engine, agent


def arrow_figures(engine, request, renderer):
    """Per arrow of one proposer request: (longest fraction or None when end-on, hidden, cut)."""
    from vlmpose_core.render.overlay import LETTER_OFFSET, axis_arrows, end_on

    st = request.state
    arrows = axis_arrows(st.scene, st.target, st.poses, st.axis_length)
    depth = [v.depth for v in renderer.render(list(st.cameras), poses=st.poses, number_views=False)]
    readable = engine.config.preset != "paper"
    out = []
    for name in "xyz":
        tip, d = arrows.tips[name], arrows.directions[name]
        letter = tip + d * LETTER_OFFSET * arrows.length
        lengths, hidden, cut = [], [], []
        for cam, dep in zip(st.cameras, depth):
            uv, z = cam.project(np.stack([arrows.starts[name], tip, letter]))
            lengths.append(float(np.linalg.norm(uv[1] - uv[0])) / cam.width)
            inside = (
                (z > 0).all() and (uv >= 0).all() and (uv[:, 0] < cam.width).all() and (uv[:, 1] < cam.height).all()
            )
            cut.append(not inside)
            u, v = uv[1]
            behind = False
            if 0 <= u < cam.width and 0 <= v < cam.height:
                dd = dep[int(v), int(u)]
                behind = bool(0 < dd < z[1] - 0.02 * arrows.length - 1e-3)
            hidden.append(behind and not readable)
        facing = all(end_on(arrows, cam, name) for cam in st.cameras)
        out.append((None if facing else max(lengths), all(hidden) and not facing, all(cut)))
    return out


def label_overlap(scene, size: int, preset: str, views: int) -> list[float]:
    """Share of each labelled object's mask covered by its label box, in the selection image of each of
    the ``views`` selection views (as the target-selection step would label it)."""
    from vlmpose_core.render.framing import orbit_cameras
    from vlmpose_core.render.overlay import label_placements
    from vlmpose_core.render.renderer import Renderer

    renderer = Renderer(scene)
    shares = []
    for view in renderer.render(
        orbit_cameras(scene, scene.movable_names, n_views=views, size=size), number_views=False
    ):
        for p in label_placements(view, scene, scene.movable_names, beside=preset != "paper"):
            mask = view.ids == scene.index(p.name)
            x0, y0, x1, y1 = p.box
            shares.append(float(mask[y0 : y1 + 1, x0 : x1 + 1].sum()) / max(int(mask.sum()), 1))
    renderer.close()
    return shares


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--tasks", type=int, default=6)
    args = ap.parse_args()
    from vlmpose_core.engine.prompts import image_captions
    from vlmpose_core.engine.vocab import PRESETS
    from vlmpose_core.render.renderer import Renderer

    all_cases = list(cases(args.tasks))
    label_scenes = [
        (c[0], c[1]) for c in all_cases if c[0].split(":")[0] in ("kitchen", "tabletop_position", "tabletop_rotation")
    ]
    label_scenes = list({stem.split(":")[0]: (stem, scene) for stem, scene in label_scenes}.values())
    for preset in ("paper", *[p for p in PRESETS if p != "paper"]):
        fractions, hidden, cut, arrows, requests_ok, requests = [], 0, 0, 0, 0, 0
        suite_ok, suite_requests, short = 0, 0, []
        named, evaluator_images = 0, 0
        for case_id, scene, instruction, target, related in all_cases:
            engine, agent = episode(scene, instruction, target, related, preset, args.views, args.size)
            renderer = Renderer(scene)
            for req in agent.of_role("proposer"):
                figures = arrow_figures(engine, req, renderer)
                requests += 1
                seen = [f for f, _, _ in figures if f is not None]
                ok = all(f >= MIN_FRACTION for f in seen)
                requests_ok += ok
                if ":" not in case_id:  # a synthetic-suite task
                    suite_ok, suite_requests = suite_ok + ok, suite_requests + 1
                if not ok:
                    short.append(case_id)
                fractions += seen
                hidden += sum(h for _, h, _ in figures)
                cut += sum(c for _, _, c in figures)
                arrows += len(figures)
            for req in agent.of_role("evaluator")[:1]:
                for caption in image_captions("evaluate", req.state.cameras, req.state.frame):
                    evaluator_images += 1
                    named += " · " in caption and f'"{caption}"' in req.system
            renderer.close()
            engine.close()
        overlaps = [s for stem, scene in label_scenes for s in label_overlap(scene, args.size, preset, args.views)]
        q = np.quantile(fractions, [0.0, 0.1, 0.5])
        print(
            f"preset {preset}: {len(all_cases)} cases, {requests} proposer requests, {args.views} views, {args.size} px"
        )
        print(
            f"  arrow length / image side: min {q[0]:.3f}, p10 {q[1]:.3f}, median {q[2]:.3f}; "
            f">= {MIN_FRACTION:.0%}: {np.mean(np.asarray(fractions) >= MIN_FRACTION):.0%} of {len(fractions)} arrows"
        )
        print(
            f"  proposer requests with every arrow >= {MIN_FRACTION:.0%}: {requests_ok}/{requests} "
            f"(synthetic suite {suite_ok}/{suite_requests}; short in: "
            f"{', '.join(sorted(set(short))) or 'none'})"
        )
        print(f"  evaluator views with a named side: {named}/{evaluator_images}")
        print(f"  arrows hidden: {hidden}/{arrows}; arrows cut: {cut}/{arrows}")
        print(
            f"  selection labels over their object: mean {statistics.mean(overlaps):.0%} of the mask, "
            f"max {max(overlaps):.0%}, over {BESIDE:.0%}: {np.mean(np.asarray(overlaps) > BESIDE):.0%} "
            f"({len(overlaps)} labels, {len(label_scenes)} sample scenes x {args.views} views)"
        )


if __name__ == "__main__":
    main()
