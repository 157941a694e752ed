"""Agents that play the loop's roles (the contract they meet is :mod:`vlmpose_core.engine.agent`).

``vlm`` (any model litellm routes; ``vlm_messages`` builds the chat, ``vlm_failures`` sorts
provider errors into retry / re-ask / give up), ``cache`` (answers kept by request hash),
``human`` (a person answers in the viewer), ``replay`` (a recorded session's answers, in order),
``heuristic/`` (a rule-based player of every role, offline).
"""
