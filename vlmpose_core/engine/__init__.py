"""The loop itself, on top of scene and render: the event log and its reducer, the session on disk, the Engine.

``vocab`` (roles, step kinds), ``answers`` (the wire formats, typed), ``prompts`` (templates filled),
``agent`` (the contract an agent meets, and the registry that makes one by name), ``events`` (the typed
session events and the one reducer), ``records`` (LoopConfig, StepRecord, LoopResult), ``steps`` (the
pending step, the call in flight), ``inputs`` (what the next step sees), ``session``, ``session_header``,
``session_scene`` (the folder on disk), and ``engine`` (the Engine, made of ``chain``, ``commands``,
``running`` and ``results``).
"""
