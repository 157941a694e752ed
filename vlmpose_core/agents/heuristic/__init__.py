"""The built-in ``heuristic`` agent: a rule-based player of every role that reads geometry, not pixels.

``agent`` (the roles), ``geometry`` (boxes in (right, front, up), supports, contacts), ``checks``
(the evaluator's checks), ``orientation`` (the rotation per action), ``placement`` (the move per
action), ``views`` (which view shows a relation best), ``instructions`` (the instruction text ->
a relation/orientation goal; the synthetic task suite uses it too).
"""

from vlmpose_core.agents.heuristic.agent import HeuristicAgent  # noqa: F401  (registers "heuristic")
