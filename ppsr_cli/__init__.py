"""The ``ppsr`` command line.

The top of the stack: it may import ``ppsr_core`` and ``server``; neither imports it
(``tests/test_layers.py``).

Each subcommand lives in its own module of this package and exposes
``add_arguments(parser)`` and ``run(args) -> int``. Deliberate errors (:class:`PPSRError`,
unreadable files, bad JSON) print one line on stderr and exit with code 2; never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ppsr_core.errors import PPSRError

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "register": ("ppsr_cli.register", "CT-marker registration of fiducial balls"),
    "plan": ("ppsr_cli.plan", "two-scan puncture planning"),
    "simulate": ("ppsr_cli.simulate", "dual-channel ILC learning + synchronized puncture"),
    "study": ("ppsr_cli.study", "virtual-patient study on a process pool or Ray"),
    "bench": ("ppsr_cli.bench", "speed benchmark of the learning loop"),
    "phantom": ("ppsr_cli.phantom", "write a synthetic patient's two CT series (DICOM)"),
    "serve": ("ppsr_cli.serve", "start the REST API and the supervision dashboard"),
}

EXIT_USAGE = 2


class CLIError(Exception):
    """A user-facing CLI failure: printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ppsr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ppsr`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    module = args._module
    try:
        return int(module.run(args) or 0)
    except (PPSRError, CLIError) as exc:
        msg = exc.message if isinstance(exc, PPSRError) else str(exc)
        print(f"ppsr {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"ppsr {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (``ppsr plan | head``): not an error of ours, no traceback.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
