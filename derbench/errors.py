"""The project's error type: bad input or a file derbench cannot use.

It is a ``ValueError`` (so callers catching that keep working); the command line prints it
as one line, ``derbench <command>: error: <message>``, and exits 2.
"""

from __future__ import annotations

__all__ = ["DerbenchError"]


class DerbenchError(ValueError):
    """Bad input, a corrupt or foreign file, or a run folder another process owns."""
