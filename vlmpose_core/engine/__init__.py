"""The loop itself, on top of scene and render: the event log and its reducer, the session on disk, the Engine.

``vocab`` (roles, step kinds), ``answers`` (the wire formats, typed), ``prompts`` (templates filled),
``agent`` (the contract an agent meets, and ``AgentFactory``, what the engine is handed to make agents by
name: the engine knows no agent of its own), ``events`` (the typed session
events, the frozen ``LogState`` and the one reducer), ``config`` (``LoopConfig``, the loop settings),
``records`` (``StepRecord``, ``Override``, ``LoopResult``), ``steps`` (the pending step, the call in flight),
``session``, ``session_header``, ``session_scene``, ``session_files`` (the folder on disk), and ``engine``
(the ``Engine``, made of parts each handed what it shares: ``log``, ``roles``, ``chain``, ``inputs``,
``commands``, ``running`` and ``results``).
"""
