"""The ``pestloc`` command: a thin Typer adapter over the library.

Each subcommand lives in ``pestloc.commands.<name>`` and exposes
``register(app)``; this module only assembles them, configures logging and
turns `PestLocError` into one clear line and a non-zero exit.
"""

from __future__ import annotations

import importlib
import logging
import sys

import typer

from . import __version__
from .errors import PestLocError

_COMMANDS = ("calibrate", "synth", "locate", "demo", "evaluate", "bench", "dataset", "train", "export",
             "fit_nir", "train_refiner")

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Locate caterpillars in calibrated stereo pairs: 3D laser strike points in mm.")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pestloc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit."),
          verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


for _name in _COMMANDS:
    try:
        _mod = importlib.import_module(f".commands.{_name}", __package__)
    except ModuleNotFoundError as _e:  # a command not written yet
        if _e.name != f"{__package__}.commands.{_name}":
            raise
        continue
    _mod.register(app)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (used by tests and the console script)."""
    try:
        rc = app(args=argv, standalone_mode=False)
    except PestLocError as e:
        typer.echo(f"error: {e}", err=True)
        return 2
    except typer.Exit as e:
        return int(e.exit_code or 0)
    except typer.Abort:
        typer.echo("aborted", err=True)
        return 130
    except Exception as e:  # click usage errors (typer may bundle its own click)
        if hasattr(e, "show") and hasattr(e, "exit_code"):
            e.show()
            return int(e.exit_code)
        raise
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())


def run() -> None:
    """Console-script entry point."""
    sys.exit(main())
