"""`scflow` command line: one sub-command per pipeline stage, each in scflow/commands/<name>.py.

Every command module defines HELP (one line), add_arguments(parser) and run(args) -> int. Heavy imports
happen inside run(), so `scflow --help` is fast. Any ScflowError becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "models": "scflow.commands.models",
    "synth": "scflow.commands.synth",
    "train": "scflow.commands.train",
    "pretrain-flow": "scflow.commands.pretrain_flow",
    "refine": "scflow.commands.refine",
    "eval": "scflow.commands.eval",
    "demo": "scflow.commands.demo",
    "perturb": "scflow.commands.perturb",
}


def build_parser() -> argparse.ArgumentParser:
    from scflow import __version__

    parser = argparse.ArgumentParser(prog="scflow", description="SCFlow 6D object pose refinement")
    parser.add_argument("--version", action="version", version=f"scflow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    from scflow.errors import ScflowError
    from scflow.runtime import Terminated, sigterm_raises  # imports torch: after --help has been answered

    # A command sets torch's thread count (--threads); an in-process caller (tests, notebooks) gets its own back.
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        with sigterm_raises():
            return int(args._run(args) or 0)
    except ScflowError as err:
        print(f"scflow {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        term = isinstance(err, Terminated)
        note = getattr(err, "scflow_note", None)
        print(
            f"scflow {args.command}: {'terminated' if term else 'interrupted'}" + (f"; {note}" if note else ""),
            file=sys.stderr,
        )
        return 143 if term else 130
    finally:
        if threads is not None:
            torch.set_num_threads(threads)


if __name__ == "__main__":
    raise SystemExit(main())
