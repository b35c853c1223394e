"""``afp adapters list --json`` shows the built-in smolvla and pi05 adapters: ok with the lerobot extra,
unavailable with the install hint without it."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from afp import plugins
from afp.cli.main import app


def _listed() -> dict[str, dict]:
    result = CliRunner().invoke(app, ["adapters", "list", "--json"])
    assert result.exit_code == 0, result.output
    return {d["name"]: d for d in json.loads(result.output)}


def test_listed_ok_with_the_lerobot_extra() -> None:
    plugins.load_plugins(reload=True)
    rows = _listed()
    for name in ("smolvla", "pi05"):
        assert rows[name]["status"] == "ok" and rows[name]["source"] == "built-in" and rows[name]["extra"] == "lerobot"
    assert type(plugins.get_adapter("smolvla")).__name__ == "SmolVLAAdapter"
    assert type(plugins.get_adapter("pi05")).__name__ == "PI05Adapter"


def test_listed_unavailable_with_the_install_hint_without_it(monkeypatch: pytest.MonkeyPatch) -> None:
    real = plugins.missing_for_extra
    monkeypatch.setattr(plugins, "missing_for_extra", lambda extra: ["lerobot"] if extra == "lerobot" else real(extra))
    try:
        plugins.load_plugins(reload=True)
        rows = _listed()
        for name in ("smolvla", "pi05"):
            assert rows[name]["status"] == "unavailable"
            assert "pip install 'afp[lerobot]'" in rows[name]["error"]
        with pytest.raises(plugins.AdapterUnavailableError, match=r"afp\[lerobot\]"):
            plugins.get_adapter("smolvla")
    finally:
        monkeypatch.undo()
        plugins.load_plugins(reload=True)
