"""The ``dbff`` command line (typer). Heavy imports live inside commands so ``--help`` is instant."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="dbff",
    help="Dense 2 cm BEV maps for off-road robots with Deep Bayesian Future Fusion.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def main() -> None:
    """Console-script entry point."""
    app()
