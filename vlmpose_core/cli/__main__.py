"""``python -m vlmpose_core.cli`` runs the ``vlmpose`` command line."""

from vlmpose_core.cli.main import entry

entry()
