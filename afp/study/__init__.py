"""``afp study``: the paper's ablations (mask source, loss design) and convergence curves, plus options
beyond the paper, as arms of one resumable run with one report. See :mod:`afp.study.pipeline`."""

from afp.errors import UserError


class StudyError(UserError, ValueError):
    """A study request cannot run as asked (unknown arm option, missing part masks); the message says which."""
