"""``python -m vlmpose_core.cli`` runs the ``vlmpose`` command line."""

import sys

from vlmpose_core.cli.main import main

sys.exit(main())
