"""vlmpose viewer: a viser web app that watches and steers the loop.

``vlmpose-viewer --scene sample_scenes/kitchen.glb`` prints a URL (127.0.0.1 by default).

Modules:
- ``main``: command line, scene loading (bad input -> one line, exit 1), model choice.
- ``server``: :class:`ViewerApp`, the viser server wiring, status line, notifications.
- ``scene_view``: the 3D scene (meshes sent once, nodes moved), ghosts, axes, frusta, gizmo,
  segmentation colours of point-cloud objects.
- ``panels``: the GUI controls; callbacks only post commands.
- ``worker``: the single engine thread; emits events the app turns into page updates. Stop
  abandons a model call in flight at once (``Engine.request_stop``); Pause waits for it.
- ``engine_ops``: the thin adapter to :class:`vlmpose_core.engine.engine.Engine` (commands + read-only views).
- ``state``: display text of one timeline entry.
- ``plots``: per-iteration plots of a chain (target's distance from its final pose, model time per
  call by role, cumulative cost) as uPlot charts on any viser GUI (one tab's or every tab's).
- ``recording``: ``--export-recording``: a session as a static folder viser's own client plays.

The timeline selection stays on the step the user chose (it follows the end only when the
last step was selected); a step waiting for a person shows its inputs in the Override tab;
errors leave the status line once a later step succeeds or on Reset; exports are also sent
to the browser as downloads.
"""
