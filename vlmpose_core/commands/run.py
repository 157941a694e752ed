"""`vlmpose run` (not built yet)."""

HELP = "run (not built yet)"


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    from ..errors import VlmposeError

    raise VlmposeError("'vlmpose run' is not built yet")
