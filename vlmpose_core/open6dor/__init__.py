"""Open6DOR: its success criteria (``criteria``), the prediction a run writes into a V2 task folder
(``predictions``), and scoring those folders (``evaluate``). The task folders themselves are read as
scenes by :mod:`vlmpose_core.scene.io.open6dor_task`."""
