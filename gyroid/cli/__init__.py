"""The ``gyroid`` command: `parser` builds the argparse tree, `commands` runs one subcommand.

Exit status (the contract, also in docs/cli.md):

====  ==========================================================================================
0     results trustworthy
1     solver failure: results written and marked
2     bad input or a meaningless request: one line naming the file, line, key or flag; nothing written
3     an adequacy check failed under ``--strict``: results written and marked
130   interrupted (SIGINT): nothing half-written
====  ==========================================================================================
"""

from __future__ import annotations

import sys

from .parser import build_parser

FLAGS = {"table_rate_accuracy_ppm": "--table-rate-accuracy", "priors": "--prior", "n_walkers": "--walkers", "n_steps": "--steps", "fix": "--fix"}
"""Library keyword → command-line flag, where the flag is not ``--`` + the keyword with dashes."""


def flag_of(option: str) -> str:
    return FLAGS.get(option, "--" + option.replace("_", "-"))


def main(argv=None) -> int:
    """Run ``gyroid ARGV``; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as done:          # --help, --version (0) or a refused option (2, one line already printed)
        return done.code if isinstance(done.code, int) else 2
    args._argv = ["gyroid", *(sys.argv[1:] if argv is None else argv)]
    from ..errors import InputError, OptionError
    from . import commands

    command = getattr(commands, "cmd_" + args.func)
    try:
        return command(args)
    except OptionError as err:
        print(err.with_flag(flag_of(err.option)), file=sys.stderr)
        return 2
    except InputError as err:
        print(str(err), file=sys.stderr)
        return 2
    except OSError as err:          # cannot write (permissions, a full disk): one line, no traceback
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        print(f"{where}cannot write the results ({err.strerror or err})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:      # `gyroid … | head`: the reader left; outputs were already written
        sys.stderr.close()
        return 0
