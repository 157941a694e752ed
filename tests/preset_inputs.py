"""What a model is shown on a small scene: every request's images and prompt texts, for the preset tests.

``capture(scene_path, **config)`` runs one scripted episode (view choice, target selection, one
evaluation that answers "No" on view 2, one proposal) and returns each request's images and texts.
``python tests/preset_inputs.py`` writes them for the sample scenes to ``tests/fixtures/paper_preset/``
(done once, from the code before presets existed: the paper preset must keep reproducing them).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).parent / "fixtures" / "paper_preset"
SCENES = ("kitchen.glb", "tabletop_position.glb")
CONFIG = dict(views=3, size=128, max_iterations=1)
ANSWERS = {
    "view_choice": [{"Image number": 1, "Reasoning": "all objects visible"}],
    "target_selection": [
        {
            "Target label": 1,
            "Target object": "first",
            "Related labels": [],
            "Related objects": [],
            "Reasoning": "scripted",
        }
    ],
    "evaluator": [{"Faithfulness": "No", "Image number": 2, "Reasoning": "not there yet"}],
    "proposer": [
        {
            "Target object": "",
            "Reasoning": "scripted move",
            "Translation": [0.5, 0, 0],
            "Dominant rotation axis": "z",
            "Angle": 0,
        }
    ],
}


def capture(scene_path: str | Path, **config) -> dict[str, dict]:
    """Role -> {"system", "user", "images": [(H, W, 3) uint8]} of the first request of each role."""
    sys.path.insert(0, str(Path(__file__).parent))
    from scripted_agent import ROLES, ScriptedAgent
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.engine.records import LoopConfig
    from vlmpose_core.scene.io import load_scene

    agent = ScriptedAgent(ANSWERS)
    engine = Engine.create(
        load_scene(scene_path),
        "put the first object to the left of the second",
        agents={r: agent for r in ROLES},
        config=LoopConfig(**{**CONFIG, **config}),
    )
    engine.run()
    out = {}
    for role in ROLES:
        [req, *_] = agent.of_role(role)
        out[role] = {"system": req.system, "user": req.user, "images": [np.asarray(i.pixels) for i in req.images]}
    return out


def write_fixture() -> None:
    import cv2

    from vlmpose_core.scene.io import sample_scene_path

    FIXTURE.mkdir(parents=True, exist_ok=True)
    texts = {}
    for scene in SCENES:
        got = capture(sample_scene_path(scene))
        for role, req in got.items():
            key = f"{Path(scene).stem}.{role}"
            texts[key] = {"system": req["system"], "user": req["user"], "images": len(req["images"])}
            for n, im in enumerate(req["images"], 1):
                cv2.imwrite(str(FIXTURE / f"{key}.{n}.png"), np.ascontiguousarray(im[:, :, ::-1]))
    (FIXTURE / "texts.json").write_text(json.dumps(texts, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


def read_fixture(scene: str) -> dict[str, dict]:
    """The fixture of ``scene`` in the shape :func:`capture` returns."""
    import cv2

    texts = json.loads((FIXTURE / "texts.json").read_text(encoding="utf-8"))
    out = {}
    for key, entry in texts.items():
        stem, role = key.split(".")
        if stem == Path(scene).stem:
            images = [cv2.imread(str(FIXTURE / f"{key}.{n}.png"))[:, :, ::-1] for n in range(1, entry["images"] + 1)]
            out[role] = {"system": entry["system"], "user": entry["user"], "images": images}
    return out


if __name__ == "__main__":
    write_fixture()
