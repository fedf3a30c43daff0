"""The project's error type: bad input or a file derbench cannot use.

It is a ``ValueError`` (so callers catching that keep working); the command line prints it
as one line, ``derbench <command>: error: <message>``, and exits 2. :func:`quoted` is how a
refusal quotes another library's error (torch's, the optimiser's) inside its own line.
"""

from __future__ import annotations

import re

__all__ = ["DerbenchError", "quoted"]


class DerbenchError(ValueError):
    """Bad input, a corrupt or foreign file, or a run folder another process owns."""


_SENTENCE_END = re.compile(r"[.!?](?=\s)")  # (not "torch.Size": no space after its dot)


def quoted(err: BaseException, limit: int = 300) -> str:
    """``err``'s message on one line, cut only after a whole sentence: the sentences that fit
    in ``limit`` characters (at least the first, whatever its length), then " ..." when some
    were left out. (torch's state-dict errors put the reason after a line break.)"""
    text = " ".join(str(err).split()) or type(err).__name__
    if len(text) <= limit:
        return text
    ends = [m.end() for m in _SENTENCE_END.finditer(text)]
    cut = max((e for e in ends if e <= limit), default=ends[0] if ends else len(text))
    return text if cut >= len(text) else text[:cut] + " ..."
