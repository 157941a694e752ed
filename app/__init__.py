"""vlmpose viewer: a viser web app that watches and steers the loop.

``vlmpose-viewer --scene sample_scenes/kitchen.glb`` prints a URL (127.0.0.1 by default) carrying
this launch's token; only that page may drive the viewer.

Modules:
- ``main``: command line, scene loading (bad input -> one line, exit 1), model choice.
- ``server``: :class:`ViewerApp`, the shared part: viser server, engine worker, status line,
  notifications; on every engine event it refreshes each tab from the engine.
- ``tab``: :class:`Tab`, one browser tab: its own panel, 3D view, selected step, viewed branch
  and form drafts; hotkeys (S, R, J, K, B) through viser's command palette.
- ``scene_view``: one tab's 3D scene (meshes sent once, nodes moved), ghosts, axes, frusta, gizmo
  (a drag fills the override form and previews the pose; it applies nothing), segmentation colours.
- ``panels``: one tab's GUI controls; callbacks only post commands with the values they show.
- ``worker``: the single engine thread; emits events the app turns into page updates. Stop
  abandons a model call in flight at once (``Engine.request_stop``); Pause waits for it.
- ``engine_ops``: the thin adapter to :class:`vlmpose_core.engine.engine.Engine` (commands + read-only views).
- ``state``: display text of one timeline entry, the step list and the branch tree.
- ``plots``: per-iteration plots of a chain (target's distance from its final pose, model time per
  call by role, cumulative cost) as uPlot charts on any viser GUI (one tab's or every tab's).
- ``access``: who may open the websocket: the viewer's own page (``Origin``) with this launch's token
  (the printed URL carries it; ``--no-token`` drops it); the one patch of viser's handshake.
- ``recording``: ``--export-recording``: a session as a static folder viser's own client plays.

Each tab's selection stays on the step it chose (it follows the end only when the last step
was selected); "Branch" only views a branch in that tab, "Continue this branch" makes the run
go on from it; a step waiting for a person shows its inputs in the Override tab;
errors leave the status line once a later step succeeds or on Reset; exports are also sent
to the browser as downloads.
"""
