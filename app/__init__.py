"""vlmpose viewer: a viser web app that watches and steers the loop.

``vlmpose-viewer --scene sample_scenes/kitchen.glb`` prints a URL (127.0.0.1 by default) carrying
this launch's token; only that page may drive the viewer.

Modules:
- ``main``: command line, scene loading (bad input -> one line, exit 1), model choice.
- ``server``: :class:`ViewerApp`, the shared part: viser server, engine worker, notifications; it applies
  each event of the worker (``ViewerApp.on_event``) and, on a ``Changed``, redraws each tab once from one
  view state.
- ``tab``: :class:`Tab`, one browser tab: its own panel, 3D view, selected step, viewed branch
  and form drafts; hotkeys (N, R, J, K, B, X) through viser's command palette.
- ``scene_view``: one tab's 3D scene (meshes sent once, nodes moved), ghosts, axes, frusta, gizmo
  (a drag fills the override form and previews the pose; it applies nothing), segmentation colours.
- ``panels``: one tab's GUI controls; callbacks only post typed commands with the values they show.
- ``commands``: one frozen dataclass per action; ``run(engine)`` acts on the engine and returns the notices
  it causes; the loop's controls (Step, Run, Pause, Stop, Reset) are commands the worker carries out.
- ``worker``: the single engine thread; runs commands in order, drives the loop through ``Engine.stream``
  and reports typed events. Stop abandons a model call in flight at once (``Engine.request_stop``); Pause
  waits for it.
- ``events``: what the worker reports: ``Changed(version)`` (each tab redraws once per version) and notices
  (``Notice``, ``Succeeded``, ``Busy``, ``Idle``, ``EngineReplaced``, ...).
- ``view_state``: :class:`AppView`, what every tab shows the same, read once per redraw; the status line.
- ``sessions``: making and reopening the engine and its session folders (start, Reset, read-only viewers).
- ``state``: display text of one timeline entry, the step list and the branch tree, the ghosts, and the one
  rewording of errors for people (``people_text``).
- ``override_view``, ``model_view``, ``diffs``: the Override tab's state, the Model tab's table, a re-run's
  comparison and diffs.
- ``plots``: per-iteration plots of a chain (target's distance from its final pose, model time per
  call by role, cumulative cost) as uPlot charts on any viser GUI (one tab's or every tab's).
- ``truth_panel``: each verdict against the geometric truth its step recorded (✓ / ✗ / ?, the first wrong step).
- ``compare``: the Compare tab (the branch shown against ``--compare B`` or another branch).
- ``lab_panel``: the Prompt lab tab (a prompt variant scored on recorded steps, on a thread of its own).
- ``live_call``, ``call_record``: the details window's "Live answer" and "Request" tabs.
- ``access``: who may open the websocket: the viewer's own page (``Origin``) with this launch's token
  (the printed URL carries it; ``--no-token`` drops it); the one patch of viser's handshake.
- ``recording``, ``report_html``: ``--export-recording``: a session as a static folder viser's own client
  plays, and its step report (``steps.html``).

An Override click, end to end (docs/ARCHITECTURE.md traces it in full): ``Panels._override_action`` builds
:class:`commands.OverrideAction` and posts it (``Tab.post`` -> ``ViewerApp.post`` -> ``EngineWorker.post``);
the worker's ``EngineWorker._run_command`` calls ``OverrideAction.run``, which calls
``Engine.answer_as_person``; the worker then sends ``Succeeded``, ``Idle`` and ``Changed``;
``ViewerApp.on_event`` keeps the version and its redraw thread (``ViewerApp._redraw_loop``) calls
``Tab.refresh`` of each tab once, from one ``AppView``.

Each tab's selection stays on the step it chose (it follows the end only when the last step
was selected); "Branch" only views a branch in that tab, "Continue this branch" makes the run
go on from it; a step waiting for a person shows its inputs in the Override tab;
errors leave the status line once a later step succeeds or on Reset; exports are also sent
to the browser as downloads.
"""
