"""The built-in ``heuristic`` agent: a rule-based player of every role that reads geometry, not pixels.

``agent`` (the roles), ``orientation`` (the rotation per action), ``placement`` (the move per
action), ``views`` (which view shows a relation best). The instruction parse, the geometry and the
evaluator's checks are :mod:`vlmpose_core.truth`'s (the engine records the same truth).
"""

from vlmpose_core.agents.heuristic.agent import HeuristicAgent  # noqa: F401  (registers "heuristic")
