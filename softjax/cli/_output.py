"""stdout/stderr of the commands: with --json the one JSON object is the only line on stdout; everything else
(progress, library output, warnings) goes to stderr."""

from __future__ import annotations

import json
import os
import sys

__all__ = ["StdoutToStderr", "print_json", "warn"]


class StdoutToStderr:
    """While a --json command runs, everything written to stdout (Python or C libraries, fd 1) goes to stderr;
    :func:`print_json` writes the one JSON object to the real stdout (contract section 4)."""

    out = None  # file object on the real stdout while active

    def __enter__(self):
        sys.stdout.flush()
        self._py = sys.stdout
        try:
            real = self._py.fileno() == 1
        except (AttributeError, OSError, ValueError):  # replaced stdout (pytest capture, notebooks)
            real = False
        self._saved = os.dup(1)
        os.dup2(2, 1)
        sys.stdout = sys.stderr
        StdoutToStderr.out = os.fdopen(os.dup(self._saved), "w") if real else self._py
        self._own = real
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        sys.stderr.flush()
        if self._own:
            StdoutToStderr.out.close()
        StdoutToStderr.out = None
        os.dup2(self._saved, 1)
        os.close(self._saved)
        sys.stdout = self._py
        return False


def print_json(obj) -> None:
    """The --json result: the only line on stdout."""
    stream = StdoutToStderr.out or sys.stdout
    stream.write(json.dumps(obj) + "\n")
    stream.flush()


def warn(args, text: str) -> None:
    """A one-line warning on stderr, naming the command."""
    print(f"softjax {args.command}: warning: {text}", file=sys.stderr)
