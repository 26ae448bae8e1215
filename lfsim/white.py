"""White (uniformly lit) images of a camera, for calibrating sub-image centres (placeholder)."""


def add_white_parser(sub) -> None:
    """Register ``python -m lfsim white`` on the subcommand parser (filled in by the white-image work)."""
