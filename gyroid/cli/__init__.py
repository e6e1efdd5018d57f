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


INTERRUPT_EXIT = 130


def stop_on_signals() -> None:
    """SIGINT and SIGTERM end the process within milliseconds with exit 130, whatever the main thread is doing.

    A Python ``KeyboardInterrupt`` is not enough: raised inside a JAX callback or cleanup hook it is swallowed
    and the run goes on, and while the main thread sits in compiled code no Python handler runs at all. So
    the C-level handler writes to a wake-up pipe, and a watcher thread (which runs while XLA holds no GIL)
    removes this process's staging folders and temporary files (`gyroid.io.discard_pending`, after any rename
    under way) and leaves with ``os._exit(130)``. Result sets are renamed into place whole, so an
    interrupted run leaves the old set or the new one, never a mix. Called by the ``gyroid`` command only.
    """
    import os
    import signal
    import threading

    from ..io import discard_pending

    if threading.current_thread() is not threading.main_thread():
        return                          # signals reach the main thread only: nothing to install here
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)           # the watcher acts; no KeyboardInterrupt to be swallowed

    def watch():
        while True:
            got = os.read(r, 1)
            if got and got[0] in (signal.SIGINT, signal.SIGTERM):
                break
        try:
            discard_pending()
            os.write(2, b"\ninterrupted: nothing half-written is left\n")
        finally:
            os._exit(INTERRUPT_EXIT)

    threading.Thread(target=watch, name="gyroid-signals", daemon=True).start()


def main(argv=None) -> int:
    """Run ``gyroid ARGV``; returns the exit status.

    Without `argv` (the ``gyroid`` command itself), SIGINT and SIGTERM stop the run at once with exit 130
    (`stop_on_signals`), and the process ends with ``os._exit`` once the results are written and the output
    flushed: the interpreter's shutdown (JAX's teardown takes up to a second) resets the signal handlers, and
    a Ctrl-C then would kill the process with no exit status of the contract."""
    if argv is not None:
        return _run(argv)
    import os

    # BLAS on one thread, unless the user says otherwise (before numpy is loaded): gyroid's matrices are small
    # (the plateau means' covariance), and OpenBLAS's threads, idle between calls, spin on the cores XLA and
    # the next call need: the warm honest fit of the paper log took 35-78 ms with them, 17-19 ms without.
    # Not OMP_NUM_THREADS: pyarrow sizes its thread pool by it (Parquet reads would run on one thread).
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    stop_on_signals()
    code = _run(None)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):           # a closed pipe (`gyroid … | head`)
            pass
    os._exit(code)


def _run(argv) -> int:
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
        return INTERRUPT_EXIT
    except BrokenPipeError:      # `gyroid … | head`: the reader left; outputs were already written
        sys.stderr.close()
        return 0
