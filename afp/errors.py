"""One error root for afp.

Every error afp raises on purpose derives from :class:`AfpError`. :class:`UserError` marks a mistake the
user can fix (a wrong path, a bad option, a corrupt file): the CLI prints its message as one line on
stderr and exits with code 2, never a traceback. Anything else that escapes is a bug in afp.
Subclasses keep a builtin base too (``ValueError``, ``RuntimeError``...) so existing ``except`` clauses of
library users keep catching them.
"""

from __future__ import annotations

__all__ = ["AfpError", "OutputExistsError", "UserError", "USER_ERROR_EXIT_CODE"]

#: The exit code of every CLI command for a user mistake.
USER_ERROR_EXIT_CODE = 2


class AfpError(Exception):
    """Root of all errors afp raises deliberately."""


class UserError(AfpError):
    """A problem in the user's input or environment, with a message that names the fix (CLI exit code 2)."""


class OutputExistsError(UserError, FileExistsError):
    """An output folder that must be new already exists; the message names it and the way out."""
