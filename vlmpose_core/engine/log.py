"""What the parts of an engine share, handed to each one: the recorded state, the scene, the session, the lock.

An :class:`~vlmpose_core.engine.engine.Engine` is made of parts (``roles``, ``chain``, ``inputs``,
``results``, ``commands``, ``runner``); none reads another's private attributes. What they all read is
one :class:`EngineLog`: the log state the reducer (:func:`~vlmpose_core.engine.events.apply_event`) made
last, the scene under the names in use, and the session written to.
"""

from __future__ import annotations

import threading
from typing import Any

from vlmpose_core.engine.events import LogState, RenameEvent, RecordedEvent, apply_event


class EngineLog:
    """The recorded state of one engine and what follows from it directly.

    state : the :class:`LogState` the reducer made last (each event replaces it; none is ever changed).
    version : moves on with each event applied (a prepared step is prepared again after one).
    loaded_scene : the scene under the names its file gives them (a rename never changes it).
    scene : ``loaded_scene`` under the names in use (``state.renames`` applied to a copy).
    session : the session written to (None: in memory only).
    lock : the engine's lock: state changes and the read accessors (the viewer reads from other threads).
    """

    def __init__(self, state: LogState, loaded_scene: Any, lock: threading.RLock) -> None:
        self.state = state
        self.version = 0
        self.loaded_scene = loaded_scene
        self.scene = loaded_scene
        self.session: Any = None
        self.lock = lock

    def apply(self, event: RecordedEvent) -> None:
        """The state after ``event`` (the reducer's), and the scene under the names it leaves in use."""
        self.state = apply_event(self.state, event)
        if isinstance(event, RenameEvent):
            self.scene = self.loaded_scene.renamed(self.state.renames)
        self.version += 1
