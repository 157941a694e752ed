"""The prompt lab: score a prompt variant on recorded steps (``vlmpose prompts compare`` / ``list``).

``sources`` finds the sessions of a SOURCE (a session folder or a ``vlmpose bench`` output) and the
task behind each; ``inputs`` rebuilds a recorded step's request with other templates; ``truth``
says what the right answer was (the task's geometric goal); ``compare`` runs the variant
concurrently and resumably; ``summary`` writes ``summary.json`` and ``report.md``; ``versions``
lists the prompt versions a SOURCE holds with their scores.
"""
