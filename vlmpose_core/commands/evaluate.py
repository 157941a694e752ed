"""`vlmpose evaluate` (not built yet)."""

HELP = "evaluate (not built yet)"


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    from ..errors import VlmposeError

    raise VlmposeError("'vlmpose evaluate' is not built yet")
