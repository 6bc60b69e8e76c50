"""``tissue-mppi`` command line: one subcommand per job; no subcommand means ``serve``.

Each subcommand is a function in its own module (``app/cmd_*.py``, ``app/serve.py``); tyro turns its
signature and docstring into flags and help.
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
    "demo": "app.demo:demo_cmd",
    "bench": "app.cmd_bench:bench_cmd",
}


def _load(spec: str):
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)


def main(argv: list[str] | None = None) -> None:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
        argv = ["serve", *argv]
    available = {}
    for name, spec in COMMANDS.items():
        try:
            available[name] = _load(spec)
        except ModuleNotFoundError as e:
            if not e.name or not e.name.startswith("app."):
                raise
    result = tyro.extras.subcommand_cli_from_dict(available, args=argv, prog="tissue-mppi")
    if isinstance(result, int):
        sys.exit(result)


if __name__ == "__main__":
    main()
