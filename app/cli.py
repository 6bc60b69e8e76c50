"""``tissue-mppi`` command line: one subcommand per job; no subcommand means ``serve``.

Each subcommand is a function in its own module (``app/cmd_*.py``, ``app/serve.py``); tyro turns its
signature and docstring into flags and help.

One error path: every error a user can cause (a bad flag, a bad file, a value out of range, a device this
machine lacks, an output that cannot be written) ends as one line ``error: ...`` on stderr, naming the input
and what is allowed, with exit status 2. Ctrl-C ends with one line and status 130. Anything else is a bug:
one line and status 1. ``--debug`` (anywhere on the line) shows the traceback instead.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> "module:function"; modules import lazily so that ``--help`` stays quick
COMMANDS = {
    "serve": "app.serve:serve",
    "settle": "app.cmd_settle:settle_cmd",
    "run": "app.cmd_run:run_cmd",
    "experiment": "app.cmd_experiment:experiment_cmd",
    "sweep": "app.cmd_sweep:sweep_cmd",
    "tasks": "app.cmd_tasks:tasks_cmd",
    "demo": "app.demo:demo_cmd",
    "bench": "app.cmd_bench:bench_cmd",
}
USAGE_ERROR = 2
INTERRUPTED = 130


def _load(spec: str):
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)


def _available() -> dict:
    available = {}
    for name, spec in COMMANDS.items():
        try:
            available[name] = _load(spec)
        except ModuleNotFoundError as e:
            if not e.name or not e.name.startswith("app."):
                raise
    return available


def _help(available: dict) -> str:
    """Top-level help: tyro would mark the subcommand "(required)", but none is (the default is serve)."""
    width = max(len(n) for n in available)
    lines = [
        "usage: tissue-mppi [SUBCOMMAND] [OPTIONS] [--debug]",
        "",
        "Simulator-in-the-loop MPPI control of soft tissue. Subcommands (default: serve):",
        "",
    ]
    for name, func in available.items():
        first = (func.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        lines.append(f"  {name.ljust(width)}  {' '.join(first.split())}")
    lines += ["", "`tissue-mppi SUBCOMMAND --help` lists its options; --debug shows the traceback of an error."]
    return "\n".join(lines)


def _fail(message: str, status: int = USAGE_ERROR) -> None:
    message = " ".join(str(message).split())  # one line
    if not message.startswith("error:"):
        message = f"error: {message}"
    print(message, file=sys.stderr, flush=True)
    sys.exit(status)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if debug:
        _dispatch(argv)
        return
    try:
        _dispatch(argv)
    except KeyboardInterrupt:
        print("interrupted (Ctrl-C): stopped; nothing half-written was left", file=sys.stderr, flush=True)
        sys.exit(INTERRUPTED)
    except SystemExit as e:
        if isinstance(e.code, str):  # raise SystemExit("error: ...") in a subcommand
            _fail(e.code)
        raise
    except (ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as e:
        _fail(str(e) or type(e).__name__)  # bad input: a mesh, a scenario key, a value out of range, a path
    except OSError as e:
        _fail(f"{e.filename or 'file'}: {e.strerror or e}")
    except ModuleNotFoundError as e:  # an environment without one of the dependencies (e.g. viser for serve)
        if not e.name or e.name.split(".")[0] in ("app", "control", "sim", "bench"):
            _fail(f"internal error (ModuleNotFoundError: {e}); run again with --debug for the traceback", 1)
        _fail(f"this command needs the Python package {e.name!r}, which is not installed "
              f"(`pip install -e .` installs the project's dependencies)")  # fmt: skip
    except Exception as e:  # a bug: say so in one line; --debug shows where
        _fail(f"internal error ({type(e).__name__}: {e}); run again with --debug for the traceback", 1)


def _dispatch(argv: list[str]) -> None:
    import tyro

    from app.cli_errors import one_line_parse_errors
    from sim.warp_setup import configure_warp

    configure_warp()  # Warp's kernel cache and log level, once for every subcommand

    if argv and argv[0] in ("-h", "--help"):
        print(_help(_available()))
        return
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        raise SystemExit(f"error: unknown subcommand {argv[0]!r}; allowed: {', '.join(COMMANDS)} (default: serve)")
    if not argv or argv[0].startswith("-"):
        argv = ["serve", *argv]
    # only the chosen subcommand's module is imported: a headless job (run, experiment, sweep, bench) needs no viser
    chosen = {argv[0]: _load(COMMANDS[argv[0]])}
    with one_line_parse_errors(f"tissue-mppi {argv[0]}"):
        result = tyro.extras.subcommand_cli_from_dict(chosen, args=argv, prog="tissue-mppi")
    if isinstance(result, int):
        sys.exit(result)


if __name__ == "__main__":
    main()
