"""afp's adapter contract suite, for afp's own tests, for plugin authors and for ``afp adapters check NAME``.

Run it on an adapter (registered through the ``afp`` entry point group, built-in or third-party)::

    pytest -p afp.testing --afp-adapter myname          # repeat --afp-adapter for several
    afp adapters check myname                           # the same checks as a pass/fail table

A plugin's test suite can instead put ``pytest_plugins = ["afp.testing"]`` in its root ``conftest.py`` and
name its adapters there (``AFP_ADAPTERS = ["myname"]``) or in its pytest configuration (``afp_adapters =
myname``). The checks themselves are plain functions in :mod:`afp.testing.contract` (``run_contract``).

Loaded only on request: afp registers no ``pytest11`` entry point, so installing afp adds nothing to other
projects' pytest runs. This module imports no pytest at import time (the CLI uses it without the dev extra);
the hooks below are plain functions that pytest finds when the module is loaded as a plugin.
"""

from __future__ import annotations

from typing import Any

from pluggy import HookimplMarker

from afp.testing.contract import (
    CHECKS,
    CheckResult,
    ContractCase,
    ContractFailure,
    clear_cases,
    contract_case,
    describe_check,
    run_check,
    run_contract,
)

__all__ = [
    "CHECKS", "CheckResult", "ContractCase", "ContractFailure", "clear_cases", "contract_case", "describe_check",
    "run_check", "run_contract",
]

_pytest_hook = HookimplMarker("pytest")  # what pytest.hookimpl is; pluggy is one of afp's own dependencies


def pytest_addoption(parser: Any) -> None:
    """``--afp-adapter NAME`` (repeatable) and the ``afp_adapters`` ini key."""
    group = parser.getgroup("afp", "afp adapter contract suite (afp.testing)")
    group.addoption("--afp-adapter", action="append", default=[], dest="afp_adapters", metavar="NAME",
                    help="run afp's adapter contract checks on this registered adapter (repeatable)")
    parser.addini("afp_adapters", "adapter names afp's contract suite checks", type="args", default=[])


@_pytest_hook(tryfirst=True)
def pytest_collection_modifyitems(session: Any, config: Any, items: list[Any]) -> None:
    """Add one test per (adapter, check), before ``-k``/``-m`` selection sees the items."""
    from afp.testing.plugin import contract_items

    items.extend(contract_items(session, config))
