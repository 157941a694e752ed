"""Open6DOR: its success criteria (``criteria``), its V2 task folders in and predictions out (``task``),
and scoring those folders (``evaluate``)."""
