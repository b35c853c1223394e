"""``afp sim eval`` picks its loader from the adapter's declared checkpoint format, never from a list of names:
a third-party adapter (the pi0 plugin) and a protocol-v1 adapter (``describe()`` a dict) are evaluated like ACT."""

from __future__ import annotations

import types
from typing import Any, Iterator

import pytest

from afp import plugins
from afp.hookspecs import hookimpl
from afp.protocol import AdapterInfo
from afp.sim.evaluate import EvalError, load_policy_for_eval, loader_for_adapter


class _Declares:
    """An adapter whose only trait here is what ``describe()`` declares (the capability under test)."""

    def __init__(self, name: str, fmt: str, typed: bool) -> None:
        self.name, self.fmt, self.typed = name, fmt, typed

    def describe(self, policy: Any = None) -> Any:
        if not self.typed:  # protocol v1: a plain dict, converted by afp.protocol.adapter_info
            return {"policy": "example.V1Policy", "checkpoint_format": self.fmt}
        if self.fmt == "invalid":  # a name that is not a string: no valid card can be made from it
            return {"policy": "example.Bad", "checkpoint_format": "lerobot", "name": 256}
        return AdapterInfo(name=self.name, policy_class="example.Policy", attention="-", query_rows="-", layers="-",
                           checkpoint_format=self.fmt)


@pytest.fixture(scope="module")
def example_adapters() -> Iterator[None]:
    mod = types.ModuleType("afp_test_eval_formats")

    @hookimpl
    def register_adapters(register: Any) -> None:
        register("v1-lerobot", lambda: _Declares("v1-lerobot", "lerobot", typed=False))
        register("own-format", lambda: _Declares("own-format", "openvla", typed=True))
        register("bad-card", lambda: _Declares("bad-card", "invalid", typed=True))

    mod.register_adapters = register_adapters
    plugins.register_plugin(mod, source="tests")
    yield
    plugins.unregister_plugin(mod)


def test_adapters_declaring_lerobot_checkpoints_load_with_lerobot(example_adapters) -> None:
    assert plugins.get_spec("pi0").source == "afp-adapter-pi0"  # a separately installed plugin, not a built-in
    for name in ("act", "lerobot-act", "pi0", "v1-lerobot", "lerobot"):  # "lerobot": any LeRobot checkpoint
        assert loader_for_adapter(name) is load_policy_for_eval, name


def test_other_formats_and_unknown_names_are_refused_naming_the_lerobot_adapters(example_adapters) -> None:
    with pytest.raises(EvalError) as e:
        loader_for_adapter("own-format")
    msg = str(e.value)
    assert "'own-format' saves 'openvla' checkpoints" in msg
    listed = msg.split("adapters with LeRobot checkpoints: ")[1].split(" (or")[0].split(", ")
    assert {"act", "pi0", "v1-lerobot"} <= set(listed) and "own-format" not in listed  # read from the registry
    assert "bad-card" not in listed
    with pytest.raises(EvalError, match="unknown adapter 'nope'.*adapters with LeRobot checkpoints: .*pi0"):
        loader_for_adapter("nope")
    with pytest.raises(EvalError, match="'bad-card' does not describe itself with a valid AdapterInfo.*name"):
        loader_for_adapter("bad-card")
