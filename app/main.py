"""``vlmpose-viewer`` entry point (not built yet)."""

import sys


def main(argv=None) -> int:
    print("vlmpose-viewer: not built yet", file=sys.stderr)
    return 1
