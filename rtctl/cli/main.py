"""The ``rtctl`` command line: simulate, run the loop, serve, and talk to the service.

Options override files, files override defaults, and everything passes through the same
validation, so an error names the field (and the option that set it) and its allowed range.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rtctl.cli import doctor as cli_doctor
from rtctl.cli import identify as cli_identify
from rtctl.cli import jitter as cli_jitter
from rtctl.cli import margins as cli_margins
from rtctl.cli import service as cli_service
from rtctl.cli import telemetry as cli_telemetry
from rtctl.cli.common import SIM_OPTIONS
from rtctl.errors import CommandError, ConfigError, RtctlError, ServiceUnavailableError

__all__ = ["HANDLERS", "main"]

_SIGPIPE_EXIT = 141  # 128 + SIGPIPE: what a shell reports for a writer whose reader left


class _Parser(argparse.ArgumentParser):
    """A parser that takes no option prefixes (``--amp`` for ``--amplitude-um``): a prefix
    that is unique today means another option once one is added. Subparsers inherit it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)


class _VersionAction(argparse.Action):
    """``--version``: the installed package's version, looked up only when asked for."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print rtctl's version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> None:
        import rtctl

        print(f"rtctl {rtctl.__version__}")
        parser.exit()


def _add_run_inputs(p: argparse.ArgumentParser, plant_help: str) -> None:
    """What ``sim`` and ``run`` both read: the config, scenario, plant and controller model
    files, and the SIM_OPTIONS overrides."""
    p.add_argument("--config", type=Path, help="rtctl TOML config (controller and model)")
    p.add_argument("--scenario", type=Path, help="TOML with [trajectory], [sim], [plant]")
    p.add_argument("--plant", type=Path, help=plant_help)
    p.add_argument("--model", type=Path, help="controller model TOML (rtctl identify's)")
    for opt, (path, typ) in SIM_OPTIONS.items():
        p.add_argument("--" + opt.replace("_", "-"), dest=opt, type=typ, help=path)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="rtctl", description=__doc__.splitlines()[0])
    p.add_argument("--version", action=_VersionAction)
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("model", help="print the modal model derived from Table 1")
    src = m.add_mutually_exclusive_group()
    src.add_argument("--config", type=Path, help="rtctl TOML config (uses its [model])")
    src.add_argument("--model", type=Path, help="model TOML ([actuator], [dynamics])")
    m.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("sim", help="offline closed-loop simulation on the compiled kernels")
    _add_run_inputs(s, plant_help="plant TOML in the model schema (mismatch)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.add_argument("--save", type=Path, help="write the trace to this .npz file")

    r = sub.add_parser("run", help="the paced 20 kHz loop in the foreground on a driver")
    r.add_argument("--driver", help="driver backend (default: the config's driver.backend)")
    _add_run_inputs(r, plant_help="sim driver: plant TOML in the model schema")
    r.add_argument("--no-realtime", action="store_true", help="ask for no RT privileges")
    r.add_argument("--cpu", type=int, action="append", help="pin the loop thread (repeatable)")
    r.add_argument(
        "--fault",
        action="append",
        metavar="KIND:AT_TICK:LENGTH[:VALUE]",
        help="sim driver: inject a fault for LENGTH reads from read AT_TICK (repeatable); "
        "KIND: dropout, error_value, nan, stuck, write_fail, stall (VALUE: us per read)",
    )
    r.add_argument("--json", action="store_true", help="machine-readable output")

    sub.add_parser("config-schema", help="list every configuration field and its range")
    pr = sub.add_parser("probe", help="the rig: devices, ranges, tick I/O time, laser stream")
    pr.add_argument("--config", type=Path, help="rtctl TOML config (its [driver.rig])")
    pr.add_argument("--ticks", type=int, default=2000, help="ticks of I/O to time (2000)")
    pr.add_argument("--json", action="store_true", help="machine-readable output")
    for name in list(sub.choices):
        sub.choices[name].set_defaults(handler_module="rtctl.cli.offline")
    for module in (cli_service, cli_telemetry, cli_identify, cli_margins, cli_doctor, cli_jitter):
        before = set(sub.choices)
        module.add_parsers(sub)
        for name in set(sub.choices) - before:
            sub.choices[name].set_defaults(handler_module=module.__name__)
    c = sub.add_parser(
        "completion",
        help="print a shell completion script",
        description='Print the completion script: eval "$(rtctl completion bash)" in ~/.bashrc, '
        "or rtctl completion zsh > a file named _rtctl in a directory of $fpath.",
    )
    c.add_argument("shell", choices=("bash", "zsh"), help="the shell to complete in")
    c.set_defaults(handler_module="rtctl.cli.main")
    return p


_FILE_COMPLETION = {"bash": "_shtab_compgen_files", "zsh": "_files"}  # shtab.FILE


def _cmd_completion(args: argparse.Namespace) -> int:
    """The completion script of the whole parser; shtab is imported only here."""
    import shtab

    parser = _parser()
    _complete_paths(parser)
    print(shtab.complete(parser, shell=args.shell))
    return 0


def _complete_paths(parser: argparse.ArgumentParser) -> None:
    """Options and arguments that take a Path complete file names."""
    for action in parser._actions:
        if action.type is Path:
            action.complete = _FILE_COMPLETION  # type: ignore[attr-defined]
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _complete_paths(child)


HANDLERS: dict[str, Callable[[argparse.Namespace], int]] = {"completion": _cmd_completion}


_OPTION_OF_FIELD = {
    **{
        path.removeprefix("config."): "--" + opt.replace("_", "-")
        for opt, (path, _) in SIM_OPTIONS.items()
    },
    **{f: "--fault" for f in ("fault", "fault.kind", "fault.at_tick", "fault.length")},
    "fault.value_us": "--fault",
}


def _option_for(field: str) -> str:
    """' (--option)' when a CLI option sets this dotted field, so the user knows what to fix."""
    opt = _OPTION_OF_FIELD.get(field)
    return f" ({opt})" if opt else ""


def _failure(exc: RtctlError) -> tuple[str, int]:
    """What to say of an error, and the exit code: 4 when no daemon answered, else 2."""
    if isinstance(exc, ConfigError):
        return f"invalid {exc.field}{_option_for(exc.field)}: {exc.reason}", 2
    if isinstance(exc, CommandError):
        return f"the daemon refused: {exc}", 2
    return str(exc), 4 if isinstance(exc, ServiceUnavailableError) else 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code. A reader that
    closed the pipe early (``rtctl config-schema | head``) ends it quietly, as the Python
    documentation of SIGPIPE recommends: no traceback, exit 141 like a killed writer."""
    try:
        code = _run(argv)
        sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the exit's own flush must not fail again
        return _SIGPIPE_EXIT
    return code


def _run(argv: Sequence[str] | None) -> int:
    """Parse, run the chosen command, turn an RtctlError into its message and code."""
    args = _parser().parse_args(argv)
    try:
        # Only the chosen command's module is imported: talking to a daemon loads no numba.
        module = importlib.import_module(args.handler_module)
        handler: Callable[[argparse.Namespace], int] = module.HANDLERS[args.command]
        return handler(args)
    except RtctlError as exc:
        message, code = _failure(exc)
        print(f"rtctl: {message}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
