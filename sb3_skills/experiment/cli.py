"""What every command-line tool shares: one-sentence errors instead of tracebacks; torch's CPU settings."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

import torch as th

from sb3_skills.common.errors import UserError


def run_main(main: Callable[[], None]) -> None:
    """Runs a script's ``main``; a :class:`UserError` becomes ``error: ...`` on stderr and exit code 2."""
    try:
        main()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt as err:  # its message, if any, says what was kept
        print(f"interrupted: {err}" if str(err) else "interrupted", file=sys.stderr)
        sys.exit(130)


def add_num_threads_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--num-threads",
        type=int,
        default=1,
        help="PyTorch CPU threads; <= 0 keeps torch's default (default: 1, the fastest for these small "
        "networks on a busy 2-core machine)",
    )


def configure_torch(num_threads: int) -> None:
    """``num_threads`` torch CPU threads (<= 0: torch's default), and subnormal floats flushed to zero.

    Subnormals (below 1.2e-38), which the updates' backward passes make, cost an x86 core a microcode assist
    each: flushed, an update of a SkiMo run at 175k env steps took 163 ms instead of 335 ms.
    """
    if num_threads > 0:
        th.set_num_threads(num_threads)
    th.set_flush_denormal(True)
