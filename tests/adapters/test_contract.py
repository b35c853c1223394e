"""The adapter contract suite (afp.testing) over every registered adapter, and proof that each check can fail.

``test_contract`` is timm's ``tests/test_models.py`` pattern: one test per (adapter, check), parametrised over
``afp.list_adapters()``; each adapter's tiny case is built once per session and shared by its checks. Select one
adapter with ``-k "[act-"`` (plain ``-k act`` also matches this module's name, *contr-act*).

The rest breaks the real ACT adapter one way at a time (a hook left behind on error, a capture that draws
random numbers, a detached capture, a pre-reduced record, an off-by-one grid, a loader that needs afp, a
protocol-v1 adapter) and checks that exactly the check for that fault fails, with a message naming it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any, Iterator

import pytest
import torch

import afp
from afp.kit import AttentionRecord, TokenGrid, forward_pre_hooks, recording
from afp.testing import CHECKS, ContractCase, contract_case, run_check
from afp_adapters.act.adapter import ACTAdapter

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def contract_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("contract")


@pytest.mark.parametrize("check", list(CHECKS))
@pytest.mark.parametrize("name", afp.list_adapters())
def test_contract(name: str, check: str, contract_dir: Path) -> None:
    result = run_check(contract_case(name, contract_dir), check)
    assert result.passed, f"{name} {check}: {result.detail}"


# -- the suite's teeth: one fault at a time in the real ACT adapter --------------------------------------------
def _qk(args: tuple, kwargs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    return kwargs.get("query", args[0] if args else None), kwargs.get("key", args[1] if len(args) > 1 else None)


class HookLeftOnError(ACTAdapter):
    """Removes an extra hook only when the block exits normally (what `finally` is for)."""

    leaked: list[Any] = []

    @contextlib.contextmanager
    def attention_capture(self, policy: Any, batch: Any, *, reference: bool = False) -> Iterator[AttentionRecord]:
        handle = policy.model.decoder.layers[0].multihead_attn.register_forward_hook(lambda *a: None)
        self.leaked.append(handle)
        with super().attention_capture(policy, batch, reference=reference) as rec:
            yield rec
        handle.remove()


class DrawsRandomNumbers(ACTAdapter):
    """Its hook draws from torch's generator, so the dropout masks after it change."""

    @contextlib.contextmanager
    def attention_capture(self, policy: Any, batch: Any, *, reference: bool = False) -> Iterator[AttentionRecord]:
        def draw(module: Any, args: tuple, kwargs: dict) -> None:
            torch.rand(1)

        with super().attention_capture(policy, batch, reference=reference) as rec, \
                forward_pre_hooks(self._decoder_cross_attn(policy), draw):
            yield rec


class DetachedCapture(ACTAdapter):
    """Records probabilities cut from the graph: the AFP loss could train nothing."""

    @staticmethod
    def attention_probs(module: Any, query: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        return ACTAdapter.attention_probs(module, query, key).detach()


class PreReduced(ACTAdapter):
    """Reduces a-bar itself and records it with rec.add: no float64 reference can be kept."""

    def attention_capture(self, policy: Any, batch: Any, *, reference: bool = False) -> Any:
        grid = self.token_grid(policy, batch)
        cols = grid.key_indices()

        def install(rec: AttentionRecord) -> Any:
            def hook(module: Any, args: tuple, kwargs: dict) -> None:
                rec.add(self.attention_probs(module, *_qk(args, kwargs))[..., cols].mean(dim=(1, 2)))

            return forward_pre_hooks(self._decoder_cross_attn(policy), hook)

        return recording(grid, reference, install)


class GridOffByOne(ACTAdapter):
    """Puts every view one key too late (as if it counted a token the encoder does not have)."""

    def token_grid(self, policy: Any, batch: Any) -> TokenGrid:
        grid = super().token_grid(policy, batch)
        return TokenGrid(tuple(dataclasses.replace(v, offset=v.offset + 1) for v in grid.views))


class LoaderNeedsAfp(ACTAdapter):
    """Names afp's own loader while claiming the host's loader manages alone."""

    def describe(self, policy: Any = None) -> Any:
        return super().describe(policy).model_copy(update={"loader": "afp.kit.lerobot:load_native_policy"})


class ProtocolV1:
    """A protocol-v1 adapter: forward returns AdapterOutput, describe a dict, no attention_capture."""

    name = "act"

    def __init__(self, inner: ACTAdapter) -> None:
        self.inner = inner

    def __getattr__(self, item: str) -> Any:
        if item in ("attention_capture", "tiny_case", "policy_loss"):
            raise AttributeError(item)
        return getattr(self.inner, item)

    def forward(self, policy: Any, batch: Any, *, capture: bool = True) -> Any:
        return self.inner.forward(policy, batch, capture=capture)

    def describe(self, policy: Any = None) -> dict[str, Any]:
        return {"policy": "ACTPolicy", "layers_counted": 2}


@pytest.fixture(scope="module")
def act_tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[ACTAdapter, Any, Path]:
    """One tiny ACT for every variant (built by the real adapter; variants share its policy I/O)."""
    base = afp.get_adapter("act")
    workdir = tmp_path_factory.mktemp("variants")
    return base, base.tiny_case(workdir), workdir


def _variant_case(kind: type, act_tiny: tuple[ACTAdapter, Any, Path]) -> ContractCase:
    base, tiny, workdir = act_tiny
    adapter = ProtocolV1(base) if kind is ProtocolV1 else kind()
    if kind is not ProtocolV1:
        adapter.io = base.io  # the processors of the shared tiny policy
    return ContractCase(adapter, workdir / kind.__name__, "act", tiny=tiny)


@pytest.mark.parametrize(("kind", "check", "says"), [
    (HookLeftOnError, "cleanup_on_error", "survive an exception after a forward pass"),
    (DrawsRandomNumbers, "loss_identity", "the action loss changes with capture on"),
    (DetachedCapture, "gradient_path", "a-bar has no autograd graph"),
    (PreReduced, "abar_reference", "recorded with add() and no reference"),
    (GridOffByOne, "token_grid", "the attention has 10 keys but the TokenGrid needs at least 11"),
    (LoaderNeedsAfp, "save_reload", "import of 'afp' is blocked"),
], ids=lambda x: x.__name__ if isinstance(x, type) else None)
def test_each_check_fails_on_its_fault(kind: type, check: str, says: str, act_tiny: Any) -> None:
    case = _variant_case(kind, act_tiny)
    try:
        result = run_check(case, check)
    finally:
        for handle in HookLeftOnError.leaked:
            handle.remove()
        HookLeftOnError.leaked.clear()
    assert not result.passed and says in result.detail, result.detail
    if check != "save_reload":  # (test_contract[act-save_reload] shows that one passing; it costs a process)
        clean = run_check(_variant_case(ACTAdapter, act_tiny), check)  # the fault, not the shared policy, failed it
        assert clean.passed, clean.detail


def test_protocol_v1_adapter_fails_only_the_v2_checks_and_says_what_to_implement(act_tiny: Any) -> None:
    case = _variant_case(ProtocolV1, act_tiny)
    assert not case.v2
    results = {c: run_check(case, c) for c in CHECKS}
    failed = {c for c, r in results.items() if not r.passed}
    assert failed == {"describe", "abar_reference", "cleanup_on_error", "save_reload"}, {
        c: r.detail for c, r in results.items()}
    assert "not afp.kit.AdapterInfo (protocol v1)" in results["describe"].detail
    for c in ("abar_reference", "cleanup_on_error", "save_reload"):
        assert "implement attention_capture(policy, batch, *, reference=False)" in results[c].detail


# -- the pytest plugin: loaded only on request ----------------------------------------------------------------
def _pytest(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "HF_HUB_OFFLINE": "1"}
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)


def test_plugin_is_not_loaded_unless_asked(tmp_path: Path) -> None:
    import importlib.metadata as md

    assert not [ep for ep in md.entry_points(group="pytest11") if ep.value.split(".")[0] in ("afp", "afp_adapters")]
    r = _pytest(["--afp-adapter", "act"], tmp_path)
    assert r.returncode == 4 and "unrecognized arguments: --afp-adapter" in r.stderr, r.stderr


def test_plugin_collects_named_adapters_and_rejects_unknown_ones(tmp_path: Path) -> None:
    # --afp-adapter plus the ini key (an alias of the same adapter: collected once)
    r = _pytest(["-p", "afp.testing", "--afp-adapter", "act", "-o", "afp_adapters=lerobot-act", "--collect-only", "-q"],
                tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    ids = [ln for ln in r.stdout.splitlines() if ln.startswith("afp.testing::")]
    assert ids == [f"afp.testing::afp-suite[act-{c}]" for c in CHECKS]
    r = _pytest(["-p", "afp.testing", "--afp-adapter", "nope", "--collect-only"], tmp_path)
    assert r.returncode == 4 and "--afp-adapter nope: unknown adapter 'nope'" in r.stderr, r.stderr


def test_plugin_from_a_conftest_runs_and_reports_a_failure_in_one_line(tmp_path: Path) -> None:
    """A plugin author's layout: conftest loads afp.testing and names the adapters; one of them is broken."""
    (tmp_path / "leaky_plugin.py").write_text(textwrap.dedent('''
        import contextlib
        from afp.hookspecs import hookimpl
        from afp_adapters.act.adapter import ACTAdapter

        class LeakyACT(ACTAdapter):
            name = "act-leaky"

            @contextlib.contextmanager
            def attention_capture(self, policy, batch, *, reference=False):
                handle = policy.model.decoder.layers[0].multihead_attn.register_forward_pre_hook(lambda *a: None)
                with super().attention_capture(policy, batch, reference=reference) as rec:
                    yield rec
                handle.remove()

        @hookimpl
        def register_adapters(register):
            register("act-leaky", LeakyACT, extra="lerobot")
    '''))
    (tmp_path / "conftest.py").write_text(textwrap.dedent('''
        import afp.plugins, leaky_plugin
        afp.plugins.register_plugin(leaky_plugin, source="tests")
        pytest_plugins = ["afp.testing"]
        AFP_ADAPTERS = ["act-leaky"]
    '''))
    r = _pytest(["--afp-adapter", "act", "-k", "cleanup_on_error", "-q"], tmp_path)
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "1 failed, 1 passed, 14 deselected" in out, out
    assert "FAILED afp.testing::afp-suite[act-leaky-cleanup_on_error]" in out
    # the failure section is the check's one-line reason, not a traceback through the suite
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("_") and "afp contract: act-leaky cleanup_on_error" in ln)
    section = "\n".join(lines[head + 1:]).lstrip()
    assert section.startswith("act-leaky cleanup_on_error: hooks or patches survive an exception after a forward "
                              "pass: module model.decoder.layers.0.multihead_attn hooks: _forward_pre_hooks"), out
    assert "Traceback" not in out
