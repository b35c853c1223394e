"""How every ``afp`` command reports a mistake: one line ``error: <message>`` on stderr, exit code 2.

Commands do not catch errors themselves. :class:`AfpTyper` wraps each command it registers with
:func:`handle_user_errors`, so a :class:`~afp.errors.UserError` (and pydantic's ``ValidationError``, which is
how a bad config field shows up) raised anywhere below a command ends the same way in every command. Any other
exception is a bug in afp and keeps its traceback.
"""

from __future__ import annotations

import functools
import sys
from typing import Any, Callable, TypeVar

import typer

from afp.errors import USER_ERROR_EXIT_CODE, UserError

__all__ = ["AfpTyper", "handle_user_errors", "is_user_error", "one_line", "user_error_message"]

F = TypeVar("F", bound=Callable[..., Any])

def _validation_error_class() -> type[BaseException] | None:
    pydantic = sys.modules.get("pydantic")
    return getattr(pydantic, "ValidationError", None) if pydantic is not None else None


def is_user_error(exc: BaseException) -> bool:
    """True if ``exc`` is a mistake the user can fix (printed as one line, exit 2), False for a bug."""
    if isinstance(exc, UserError):
        return True
    validation = _validation_error_class()
    if validation is not None and isinstance(exc, validation):
        return True
    return False


def one_line(text: str) -> str:
    """Collapse a multi-line message into one line (``; `` between its non-empty lines)."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    return "; ".join(parts).replace(":;", ":")


def user_error_message(exc: BaseException) -> str:
    """The one-line message for a user error (pydantic errors list every bad field as ``loc: msg``)."""
    validation = _validation_error_class()
    if validation is not None and isinstance(exc, validation):
        from afp.config import format_validation_error

        return one_line(format_validation_error(exc))  # type: ignore[arg-type]
    if isinstance(exc, KeyError) and type(exc).__str__ is KeyError.__str__ and len(exc.args) == 1:
        return one_line(str(exc.args[0]))  # KeyError's own str() adds quotes
    return one_line(str(exc)) or type(exc).__name__


def handle_user_errors(func: F) -> F:
    """Run a command; a user error becomes ``error: <message>`` on stderr and exit code 2, nothing else changes."""
    if getattr(func, "__afp_handles_user_errors__", False):
        return func

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except Exception as e:
            if not is_user_error(e):
                raise
            typer.echo(f"error: {user_error_message(e)}", err=True)
            raise typer.Exit(USER_ERROR_EXIT_CODE) from None

    wrapper.__afp_handles_user_errors__ = True  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]


class AfpTyper(typer.Typer):
    """A ``typer.Typer`` whose commands and callbacks all report user errors through :func:`handle_user_errors`.

    Every afp sub-app and the root app are ``AfpTyper``, so no command can forget to.
    """

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("context_settings", {"help_option_names": ["-h", "--help"]})
        kwargs.setdefault("pretty_exceptions_show_locals", False)
        super().__init__(**kwargs)

    def command(self, *args: Any, **kwargs: Any) -> Callable[[F], F]:
        return _registering_handled(super().command(*args, **kwargs))

    def callback(self, *args: Any, **kwargs: Any) -> Callable[[F], F]:
        return _registering_handled(super().callback(*args, **kwargs))


def _registering_handled(register: Callable[[F], Any]) -> Callable[[F], F]:
    """A decorator that hands typer ``handle_user_errors(func)`` and gives back ``func`` itself (as typer's do)."""

    def decorator(func: F) -> F:
        register(handle_user_errors(func))
        return func

    return decorator
