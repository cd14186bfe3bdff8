"""The `spinemotion` command line.

The core commands live here; each layer adds its own from a `cli.py` of its own that exposes
`register(groups: Groups)`, listed in LAYER_COMMANDS. Those modules keep their heavy imports inside
the command functions so that `spinemotion --help` stays fast. Library code raises; this module is
the one place that turns errors into messages and exit codes.
"""

from __future__ import annotations

import importlib
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import typer

from spinemotion.errors import SpinemotionError

log = logging.getLogger("spinemotion")

# Layer modules that add commands; a module that does not exist yet is skipped.
LAYER_COMMANDS = [
    "spinemotion.core_cli",
    "spinemotion.mock_hw.cli",
    "spinemotion.drivers.kuka.cli",
    "spinemotion.drivers.devices_cli",
    "spinemotion.control.cli",
    "spinemotion.control.demo_cli",
    "spinemotion.control.calibrate_cli",
    "spinemotion.perception.cli",
    "spinemotion.fusion.cli",
    "spinemotion.fuzzing",
]


@dataclass
class Groups:
    """The command groups a layer may add to."""

    root: typer.Typer
    bench: typer.Typer
    eval: typer.Typer
    sim: typer.Typer
    calibrate: typer.Typer


def build_app() -> typer.Typer:
    app = typer.Typer(
        name="spinemotion",
        help="Robotic ultrasound registered to a single CBCT: real-time 3D spinal motion.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )
    groups = Groups(
        root=app,
        bench=typer.Typer(help="Speed and memory benchmarks; each prints JSON.", no_args_is_help=True),
        eval=typer.Typer(help="Accuracy evaluations on the simulated phantom; each prints JSON.",
                         no_args_is_help=True),
        sim=typer.Typer(help="The mock_hw simulators: phantom, CBCT, B-mode.", no_args_is_help=True),
        calibrate=typer.Typer(help="The rig's calibrations: hand-eye, probe, temporal; each writes a file.",
                              no_args_is_help=True),
    )

    @app.callback()
    def _main(
        verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv: debug)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="Warnings and errors only."),
    ) -> None:
        level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
        setup_logging(level)

    for module_name in LAYER_COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name and (module_name == err.name or module_name.startswith(err.name + ".")):
                continue  # that layer has no commands (yet)
            raise
        module.register(groups)

    app.add_typer(groups.bench, name="bench")
    app.add_typer(groups.eval, name="eval")
    app.add_typer(groups.sim, name="sim")
    app.add_typer(groups.calibrate, name="calibrate")
    return app


class CurrentStderrHandler(logging.StreamHandler):
    """A stream handler on whatever `sys.stderr` is at each record, not the one at set-up: pytest and rich
    swap stderr, and a node thread that outlives the swap must not log into a closed file."""

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ assigns it; the property ignores that
        pass


def setup_logging(level: int = logging.INFO) -> None:
    """Logs to stderr with level and source; rich formatting when stderr is a terminal."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    if sys.stderr.isatty():
        from rich.logging import RichHandler

        handler: logging.Handler = RichHandler(show_path=False, rich_tracebacks=False)
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
    else:
        handler = CurrentStderrHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)


def default_config_path() -> Path | None:
    """configs/mock.yaml of the source tree, when it is there (editable install or a checkout)."""
    candidate = Path(__file__).resolve().parent.parent / "configs" / "mock.yaml"
    return candidate if candidate.exists() else None


def main() -> None:
    app = build_app()
    try:
        app()
    except SpinemotionError as err:
        log.error("%s", err)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
