"""The pytest side of :mod:`afp.testing`: one test item per (adapter, check), for adapters named on request.

Items sit directly under the session (there is no test file to collect them from) with node ids like
``afp.testing::afp-suite[myname-save_reload]``, so ``-k myname`` or ``-k save_reload`` select them as usual.
A failed check reports its one-line reason, not a traceback through the suite.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable

import pytest

from afp.testing.contract import CHECKS, ContractFailure, clear_cases, contract_case, run_check

#: The conftest variable a plugin's test suite may set to name its adapters.
CONFTEST_VARIABLE = "AFP_ADAPTERS"


def adapter_names(config: pytest.Config) -> list[str]:
    """Names from ``--afp-adapter``, the ``afp_adapters`` ini key and ``AFP_ADAPTERS`` in loaded conftests."""
    names: list[str] = [*config.getoption("afp_adapters", default=[]), *config.getini("afp_adapters")]
    for plugin in config.pluginmanager.get_plugins():
        value = getattr(plugin, CONFTEST_VARIABLE, None)
        if value is None or plugin is None:
            continue
        if isinstance(value, str) or not all(isinstance(v, str) for v in value):
            raise pytest.UsageError(f"{CONFTEST_VARIABLE} in {getattr(plugin, '__file__', plugin)} must be a list "
                                    f"of adapter names, got {value!r}")
        names.extend(value)
    return list(dict.fromkeys(names))


def _workdir(config: pytest.Config) -> Path:
    """One temporary folder per session for the tiny cases (removed at the end)."""
    path = Path(tempfile.mkdtemp(prefix="afp-contract-"))
    config.add_cleanup(lambda: shutil.rmtree(path, ignore_errors=True))
    config.add_cleanup(clear_cases)
    return path


def contract_items(session: pytest.Session, config: pytest.Config) -> Iterable[pytest.Item]:
    names = adapter_names(config)
    if not names:
        return []
    from afp.plugins import UnknownAdapterError, get_spec

    resolved = []
    for name in names:
        try:
            resolved.append(get_spec(name).name)  # aliases name the same adapter: one set of items
        except UnknownAdapterError as e:
            raise pytest.UsageError(f"--afp-adapter {name}: {e} (is its plugin installed in this environment?)") from e
    names = list(dict.fromkeys(resolved))
    workdir = _workdir(config)
    items = [ContractItem.from_parent(session, name=f"afp-suite[{name}-{check}]",
                                      nodeid=f"afp.testing::afp-suite[{name}-{check}]",
                                      adapter_name=name, check=check, workdir=workdir)
             for name in names for check in CHECKS]
    # Report them as collected, so the terminal's "collected / deselected / selected" counts include them.
    config.hook.pytest_collectreport(report=pytest.CollectReport("afp.testing", "passed", None, items))
    return items


class ContractItem(pytest.Item):
    """One contract check on one adapter; the tiny case is shared by all checks of the adapter."""

    def __init__(self, *, adapter_name: str, check: str, workdir: Path, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.adapter_name = adapter_name
        self.check = check
        self.workdir = workdir

    def runtest(self) -> None:
        try:
            case = contract_case(self.adapter_name, self.workdir)
        except Exception as e:  # noqa: BLE001 - an adapter that cannot be built fails its checks, one line each
            raise ContractFailure(f"adapter {self.adapter_name!r} cannot be built: {e}") from e
        result = run_check(case, self.check)
        if not result.passed:
            raise ContractFailure(f"{self.adapter_name} {self.check}: {result.detail}")

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:  # type: ignore[override]
        if isinstance(excinfo.value, ContractFailure):
            return str(excinfo.value)
        return str(super().repr_failure(excinfo, style=style))

    def reportinfo(self) -> tuple[Path, int | None, str]:
        from afp.testing import contract

        return Path(contract.__file__), None, f"afp contract: {self.adapter_name} {self.check}"
