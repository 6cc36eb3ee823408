"""``slam-hilbert`` command line: demo, simulate, convert, replay, batch, evaluate, render,
export.

Errors of the project (bad file, topic, config) and of the operating system are caught in
``main`` and printed as one line with exit status 1 (the traceback with ``-v``).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from ..errors import SlamHilbertError
from .parser import build_parser

log = logging.getLogger("slam_hilbert.cli")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except (SlamHilbertError, OSError) as exc:
        if args.verbose:
            log.exception("failed")
        print(f"slam-hilbert: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("slam-hilbert: interrupted", file=sys.stderr)
        return 130


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and not isinstance(exc, SlamHilbertError):
        where = f"{exc.filename}: " if exc.filename else ""
        text = f"{where}{exc.strerror or exc}"
    else:
        text = str(exc)
    return " ".join(text.split())
