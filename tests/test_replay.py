"""The replay agent re-runs what shaped a saved session, a person's overrides included."""

import numpy as np

from scripted_agent import NO, ROLES, YES, ScriptedAgent, action, small_config
from vlmpose_core.agents.registry import Engine
from vlmpose_core.geometry.pose import action_delta, axis_length


def test_replay_follows_an_action_a_person_replaced_at_the_apply_step(kitchen_scene, tmp_path):
    agent = ScriptedAgent({"evaluator": [NO, YES], "proposer": [action((1, 0, 0))]})
    original = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        agents={r: agent for r in ROLES},
        config=small_config(max_iterations=2),
        target="mug",
        related=["plate"],
        session_dir=tmp_path / "s",
    )
    original.step()  # evaluate
    original.step()  # propose: +x
    original.step(answer=action((0, 0, -1), "y", 45))  # a person replaces it before it is applied
    first = original.run()
    original.close()
    replayed = Engine.create(
        kitchen_scene,
        "put the mug left of the plate",
        model=f"replay:{tmp_path / 's'}",
        config=small_config(max_iterations=2),
        target="mug",
        related=["plate"],
    ).run()
    assert replayed.status == first.status == "faithful"
    np.testing.assert_allclose(replayed.final_pose, first.final_pose, atol=1e-12)
    # the person's action (-z, 45 degrees about y), not the model's +x move
    mug = kitchen_scene["mug"]
    person = (
        action_delta(
            (0, 0, -1),
            axis_length(np.ptp(mug.world_aabb(), axis=0)),
            mug.world_aabb().mean(axis=0),
            axis="y",
            angle_deg=45,
        )
        @ mug.pose
    )
    np.testing.assert_allclose(first.final_pose, person, atol=1e-9)
