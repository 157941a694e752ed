"""`vlmpose render` (not built yet)."""

HELP = "render (not built yet)"


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    from ..errors import VlmposeError

    raise VlmposeError("'vlmpose render' is not built yet")
