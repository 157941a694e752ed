"""`vlmpose bench` (not built yet)."""

HELP = "bench (not built yet)"


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    from ..errors import VlmposeError

    raise VlmposeError("'vlmpose bench' is not built yet")
