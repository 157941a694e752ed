"""The geometric truth of a scene state against the instruction (below the engine, which records it).

``instructions`` (the instruction text -> a relation/orientation :class:`Goal`; the synthetic suite
writes instructions it parses), ``geometry`` (boxes in the frame's (right, front, up) words,
supports, contacts), ``orientation`` (semantic-axis constraints), ``checks`` (each constraint's
check with its measurements), ``state`` (:class:`SceneTruth` of one state, the distance to the
goal, and :class:`TruthJudge`, which caches them). The heuristic agent plays from the same checks.
"""
