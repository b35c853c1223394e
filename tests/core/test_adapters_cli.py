"""``afp adapters check|info|list``: the contract table and its exit codes, the typed AdapterInfo, list's fields."""

from __future__ import annotations

import contextlib
import json
import types
from pathlib import Path
from typing import Any, Iterator

import pytest
from typer.testing import CliRunner

from afp import plugins
from afp.cli.main import app
from afp.extras import EXTRA_MODULES
from afp.hookspecs import hookimpl
from afp.protocol import AdapterInfo
from afp.testing import CHECKS

runner = CliRunner()


@contextlib.contextmanager
def registered(**factories: Any) -> Iterator[None]:
    """Adapters registered in-process through the same hook as an entry-point plugin, removed afterwards."""
    mod = types.ModuleType("afp_cli_test_plugin")

    @hookimpl
    def register_adapters(register: Any) -> None:
        for name, (factory, extra) in factories.items():
            register(name.replace("_", "-"), factory, extra=extra)

    mod.register_adapters = register_adapters
    plugins.register_plugin(mod, source="tests", version="1")
    try:
        yield
    finally:
        plugins.unregister_plugin(mod)


def _leaky_act() -> Any:
    """The real ACT adapter with one fault: an extra hook that is removed only on a normal exit."""
    from afp_adapters.act.adapter import ACTAdapter

    class LeakyACT(ACTAdapter):
        name = "act-leaky"

        @contextlib.contextmanager
        def attention_capture(self, policy: Any, batch: Any, *, reference: bool = False) -> Iterator[Any]:
            handle = policy.model.decoder.layers[0].multihead_attn.register_forward_hook(lambda *a: None)
            with super().attention_capture(policy, batch, reference=reference) as rec:
                yield rec
            handle.remove()

    return LeakyACT()


class V1Adapter:
    """A protocol-v1 adapter as documented before v2: describe() returns a plain dict."""

    name = "v1-example"

    def describe(self, policy: Any = None) -> dict[str, Any]:
        return {"policy": "example.Policy", "layers_counted": 3}


def test_check_passes_on_act_and_prints_json(tmp_path: Path) -> None:
    r = runner.invoke(app, ["adapters", "check", "act", "--json", "--check", "describe", "--check", "abar_range",
                            "--workdir", str(tmp_path)])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["adapter"] == "act" and out["passed"] is True
    assert [c["check"] for c in out["checks"]] == ["describe", "abar_range"]
    assert all(c["passed"] and c["detail"] for c in out["checks"])


def test_check_fails_with_exit_1_and_a_table_naming_the_fault(tmp_path: Path) -> None:
    with registered(act_leaky=(_leaky_act, "lerobot")):
        r = runner.invoke(app, ["adapters", "check", "act-leaky", "--check", "cleanup_on_error", "--check", "describe",
                                "--workdir", str(tmp_path)])
    assert r.exit_code == 1, r.output
    assert "FAIL" in r.stdout and "pass" in r.stdout and "act-leaky: 1/2 checks passed" in r.stdout
    assert "survive an exception" in " ".join(r.stdout.split())


def test_check_unknown_or_unavailable_adapter_is_exit_2_with_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    r = runner.invoke(app, ["adapters", "check", "nope"])
    assert r.exit_code == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "unknown adapter 'nope'" in r.stderr
    monkeypatch.setitem(EXTRA_MODULES, "fakeextra", ("afp_no_such_module_xyz",))
    with registered(needs_extra=("afp_no_such_module_xyz:Adapter", "fakeextra")):
        r = runner.invoke(app, ["adapters", "check", "needs-extra"])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "unavailable" in r.stderr and "pip install 'afp[fakeextra]'" in r.stderr
    r = runner.invoke(app, ["adapters", "check", "act", "--check", "no_such_check"])
    assert r.exit_code == 2 and "unknown check 'no_such_check'" in r.stderr and ", ".join(CHECKS) in r.stderr


def test_info_prints_the_typed_adapter_info() -> None:
    r = runner.invoke(app, ["adapters", "info", "act", "--json"])
    assert r.exit_code == 0, r.output
    info = AdapterInfo.model_validate(json.loads(r.stdout))
    assert info.name == "act" and info.protocol_version == 2 and info.checkpoint_format == "lerobot"
    assert info.loader == "lerobot.policies.act.modeling_act:ACTPolicy.from_pretrained"
    r = runner.invoke(app, ["adapters", "info", "act"])
    assert r.exit_code == 0 and "checkpoint_format: lerobot" in r.stdout and "built-in" in r.stdout


def test_info_of_a_protocol_v1_adapter_goes_through_adapter_info() -> None:
    with registered(v1_example=(V1Adapter, None)):
        r = runner.invoke(app, ["adapters", "info", "v1-example", "--json"])
    assert r.exit_code == 0, r.output
    info = AdapterInfo.model_validate(json.loads(r.stdout))
    assert info.protocol_version == 1 and info.policy_class == "example.Policy"
    assert info.attention == "not described (protocol v1 adapter)" and info.extra == {"policy": "example.Policy", "layers_counted": 3}


def test_list_json_keeps_its_fields() -> None:
    r = runner.invoke(app, ["adapters", "list", "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.stdout)
    assert {"act"} <= {row["name"] for row in rows}
    assert all(set(row) == {"name", "status", "source", "version", "extra", "description", "aliases", "error"}
               for row in rows)
