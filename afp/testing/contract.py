"""The adapter contract: what every afp adapter must do, checked on its tiny build (no pytest needed here).

``run_contract(name_or_adapter, workdir)`` builds the adapter's tiny case once (``adapter.tiny_case(workdir)``,
an :class:`afp.kit.TinyCase`) and runs every check in :data:`CHECKS` on it, returning one
:class:`CheckResult` each. The pytest plugin (:mod:`afp.testing`), afp's own test suite and
``afp adapters check NAME`` all call the same functions, so a plugin author sees exactly what afp's CI sees.

A check fails by raising :class:`ContractFailure` with a message that says what is wrong and what to change;
any other exception from the adapter is a failure too, reported with its type and message.
Protocol-v1 adapters (``forward`` returning ``AdapterOutput``, ``describe`` returning a dict) run the checks
that ``forward`` allows and fail the protocol-v2 ones with the method to implement.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import nn

from afp.kit.base import AdapterBase, batch_size_of
from afp.kit.state import unwrap_policy
from afp.kit.toy import TinyCase, toy_case
from afp.protocol import PROTOCOL_VERSION, AdapterInfo, AdapterOutput, TokenGrid, adapter_info

__all__ = [
    "CHECKS", "CheckResult", "ContractCase", "ContractFailure", "run_check", "run_contract", "contract_case",
    "clear_cases",
]

#: The seed every forward pass of the suite starts from (dropout and sampled noise repeat exactly).
SEED = 0
#: Slack on "row mass on image keys <= 1" (float32 means of probabilities).
MASS_SLACK = 1e-6
#: Largest |a-bar - float64 reference| accepted, by the dtype of the policy's parameters.
REFERENCE_TOL = {torch.float64: 1e-5, torch.float32: 1e-5, torch.bfloat16: 1e-2, torch.float16: 2e-3}
#: Wall-clock limit of the save-then-reload subprocess.
RELOAD_TIMEOUT_S = 600

V2_HINT = (
    "implement attention_capture(policy, batch, *, reference=False) returning a context manager that yields an "
    "afp.kit.AttentionRecord (subclass afp.kit.AdapterBase and record each layer with rec.add_probs or rec.add_qk "
    "inside afp.kit.recording; afp_adapters/act/adapter.py is a short example)"
)


class ContractFailure(AssertionError):
    """One contract check failed; the message names the problem and the fix."""


@dataclass
class CheckResult:
    """The outcome of one check on one adapter (what the pass/fail table and ``--json`` show)."""

    adapter: str
    check: str
    passed: bool
    detail: str
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Captured:
    """One captured forward pass of the tiny case, shared by the checks that only read it."""

    attention: torch.Tensor  # [B, N] (graph kept)
    layer_attention: torch.Tensor | None  # [L, B, N]
    grid: TokenGrid
    reference: torch.Tensor | Exception | None  # float64 [B, N] (v2), or why there is none
    n_layers: int
    loss: torch.Tensor
    source: str  # "attention_capture(reference=True)" or "forward(capture=True)"


def _fail(msg: str) -> None:
    raise ContractFailure(msg)


def _brief(e: BaseException) -> str:
    """``Type: message`` on one line, with the adapter-side frame it came from."""
    msg = " ".join(str(e).split()) or "(no message)"
    frames = [f for f in traceback.extract_tb(e.__traceback__) if "afp/testing" not in f.filename.replace("\\", "/")]
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    return f"{type(e).__name__}: {msg}{where}"


def has_attention_capture(adapter: Any) -> bool:
    """True when the adapter implements protocol v2's ``attention_capture`` (not AdapterBase's placeholder)."""
    fn = getattr(type(adapter), "attention_capture", None)
    return callable(fn) and fn is not AdapterBase.attention_capture


class ContractCase:
    """An adapter and its tiny case, built on first use and shared by every check (errors are cached too)."""

    def __init__(self, adapter: Any, workdir: str | Path, name: str | None = None, *,
                 tiny: TinyCase | None = None) -> None:
        """``tiny``: reuse a tiny case built elsewhere (by the same adapter's policy I/O) instead of building one."""
        self.adapter = adapter
        self.name = name or str(getattr(adapter, "name", "") or type(adapter).__name__)
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.v2 = has_attention_capture(adapter)
        self._tiny: TinyCase | None = tiny
        self._tiny_error: BaseException | None = None
        self._captured: Captured | None = None
        self._captured_error: BaseException | None = None

    # -- shared state -------------------------------------------------------------------------------------
    @property
    def tiny(self) -> TinyCase:
        """``adapter.tiny_case(workdir)``, or the kit's toy case with ``{"tiny": True}`` where it has none."""
        if self._tiny is None and self._tiny_error is None:
            try:
                if callable(getattr(self.adapter, "tiny_case", None)):
                    tiny = self.adapter.tiny_case(self.workdir)
                else:
                    tiny = toy_case(self.adapter, self.workdir, {"tiny": True})
                if not isinstance(tiny, TinyCase):
                    raise TypeError(f"tiny_case() must return afp.kit.TinyCase, got {type(tiny).__name__}")
                self._tiny = tiny
            except Exception as e:  # noqa: BLE001 - reported by every check that needs it
                self._tiny_error = e
        if self._tiny_error is not None:
            raise ContractFailure(f"the tiny case could not be built: {_brief(self._tiny_error)}") from self._tiny_error
        assert self._tiny is not None
        return self._tiny

    @property
    def policy(self) -> nn.Module:
        return self.tiny.policy

    @property
    def batch(self) -> dict[str, Any]:
        return self.tiny.batch

    def forward(self, capture: bool) -> AdapterOutput:
        """The trainer's call, from a fixed seed."""
        torch.manual_seed(SEED)
        with torch.enable_grad():
            return self.adapter.forward(self.policy, self.batch, capture=capture)

    def captured(self) -> Captured:
        """One capture of the tiny batch: protocol v2 with ``reference=True``, v1 through ``forward``."""
        if self._captured is None and self._captured_error is None:
            try:
                self._captured = self._capture()
            except ContractFailure as e:
                self._captured_error = e
            except Exception as e:  # noqa: BLE001
                self._captured_error = ContractFailure(f"the captured forward pass raised {_brief(e)}")
                self._captured_error.__cause__ = e
        if self._captured_error is not None:
            raise self._captured_error
        assert self._captured is not None
        return self._captured

    def _capture(self) -> Captured:
        policy, batch = self.policy, self.batch
        if not self.v2:
            out = self.forward(capture=True)
            if out.attention is None:
                _fail("forward(capture=True) returned attention=None")
            layers = None if out.layer_attention is None else out.layer_attention.detach()
            n = 0 if layers is None else int(layers.shape[0])
            return Captured(out.attention.detach(), layers, out.grid, None, n, out.action_loss.detach(),
                            "forward(capture=True)")
        torch.manual_seed(SEED)
        with torch.enable_grad():
            with self.adapter.attention_capture(unwrap_policy(policy), batch, reference=True) as rec:
                # forward(capture=False) is the policy's own loss without the adapter's capture (AdapterBase:
                # policy_loss), so exactly one capture is active: the one under test.
                loss = self.adapter.forward(policy, batch, capture=False).action_loss
        if len(rec) == 0:
            _fail("attention_capture recorded no layer during the forward pass: its hooks are not on modules that run")
        # Detached: the checks that need the graph run their own forward pass; this one is only read.
        return Captured(rec.attention.detach(), rec.layer_attention.detach(), rec.grid, _reference_or_none(rec),
                        len(rec), loss.detach(), "attention_capture(reference=True)")

    def trainable(self) -> list[tuple[str, nn.Parameter]]:
        params = list(self.adapter.trainable_parameters(self.policy))
        if not params:
            _fail("trainable_parameters(policy) is empty: nothing would be fine-tuned")
        return params


def _reference_or_none(rec: Any) -> torch.Tensor | Exception | None:
    try:
        return rec.reference_attention()
    except Exception as e:  # noqa: BLE001 - the reference check reports it
        return e  # type: ignore[return-value]


def _policy_dtype(policy: nn.Module) -> torch.dtype:
    for p in policy.parameters():
        if p.is_floating_point():
            return p.dtype
    return torch.float32


# -- the checks ---------------------------------------------------------------------------------------------
def check_describe(case: ContractCase) -> str:
    """``describe()`` and ``describe(policy)`` are valid AdapterInfo of this protocol version, JSON round-trip."""
    infos = []
    for label, pol in (("describe()", None), ("describe(policy)", case.policy)):
        got = case.adapter.describe(pol)
        if not isinstance(got, AdapterInfo):
            _fail(f"{label} returned {type(got).__name__}, not afp.kit.AdapterInfo (protocol v1): return "
                  "AdapterInfo(name=..., policy_class=..., attention=..., query_rows=..., layers=..., "
                  "checkpoint_format=..., loader=...)")
        try:
            again = AdapterInfo.model_validate(json.loads(json.dumps(got.to_dict())))
        except Exception as e:  # noqa: BLE001
            _fail(f"{label} does not survive a JSON round trip ({_brief(e)}): keep `extra` to plain JSON values")
        if again != got:
            _fail(f"{label} changes in a JSON round trip: keep `extra` to plain JSON values")
        if got.protocol_version != PROTOCOL_VERSION:
            _fail(f"{label}.protocol_version is {got.protocol_version}, afp speaks {PROTOCOL_VERSION}")
        name = getattr(case.adapter, "name", None)
        if name and got.name != name:
            _fail(f"{label}.name is {got.name!r} but the adapter's name is {name!r}")
        infos.append(got)
    info = infos[1]
    if info.cameras is not None and list(info.cameras) != list(case.adapter.camera_keys(case.policy)):
        _fail(f"describe(policy).cameras {info.cameras} != camera_keys(policy) {case.adapter.camera_keys(case.policy)}")
    if info.trainable_parameters is not None:
        n = sum(p.numel() for _, p in case.adapter.trainable_parameters(case.policy))
        if info.trainable_parameters != n:
            _fail(f"describe(policy).trainable_parameters is {info.trainable_parameters}, but "
                  f"trainable_parameters(policy) holds {n} elements")
    if info.trained_layers is not None and not info.trained_layers:
        _fail("describe(policy).trained_layers is empty: list the layers a-bar averages")
    return f"AdapterInfo v{info.protocol_version}, checkpoint_format={info.checkpoint_format}, loader={info.loader}"


def check_token_grid(case: ContractCase) -> str:
    """The grid matches the image tokens: a-bar width, cameras, each view's fit (resize and pad)."""
    cap = case.captured()
    grid = cap.grid
    expect = case.adapter.token_grid(unwrap_policy(case.policy), case.batch)
    if expect != grid:
        _fail(f"the capture's grid differs from token_grid(policy, batch): {grid.to_dict()} vs {expect.to_dict()}")
    att = cap.attention
    if att.dim() != 2 or att.shape[1] != grid.n_tokens:
        _fail(f"a-bar has shape {tuple(att.shape)} but the TokenGrid has {grid.n_tokens} image tokens "
              f"({', '.join(f'{v.camera}: {v.rows}x{v.cols}' for v in grid.views)})")
    b = batch_size_of(case.batch)
    if b is not None and att.shape[0] != b:
        _fail(f"a-bar has batch {att.shape[0]}, the batch has {b} samples")
    cameras = list(case.adapter.camera_keys(case.policy))
    notes = []
    for v in grid.views:
        if v.camera not in cameras:
            _fail(f"view {v.camera!r} is not one of camera_keys(policy) {cameras}: masks are looked up by camera key")
        raw = case.tiny.raw.get(v.camera)
        if not isinstance(raw, torch.Tensor):
            _fail(f"the raw batch has no image {v.camera!r} for view {v.camera!r}")
        h, w = (int(s) for s in raw.shape[-2:])
        out_h, out_w = v.fit.fitted_box(h, w)[:2]
        p_h, p_w = out_h / v.rows, out_w / v.cols
        if abs(p_h - p_w) / max(p_h, p_w) > 1.0 / min(v.rows, v.cols) + 1e-9:
            _fail(f"view {v.camera!r}: {v.rows}x{v.cols} tokens do not tile the fitted {out_h}x{out_w} image "
                  f"(a token would be {p_h:.1f} px high but {p_w:.1f} px wide): rows/cols or the fit are wrong")
        proc = case.batch.get(v.camera)
        ph, pw = (int(x) for x in proc.shape[-2:]) if isinstance(proc, torch.Tensor) and proc.dim() >= 3 else (h, w)
        if (ph, pw) not in {(out_h, out_w), (h, w)}:
            _fail(f"view {v.camera!r}: the processed image is {ph}x{pw}, but the fit {v.fit} turns the raw "
                  f"{h}x{w} image into {out_h}x{out_w}: the ImageFit does not describe the policy's resize/pad")
        where = ("no resize" if v.fit.resize == "none" else
                 "resized in preprocessing" if (ph, pw) == (out_h, out_w) else "resized inside the policy")
        notes.append(f"{v.camera.rsplit('.', 1)[-1]} {h}x{w}->{out_h}x{out_w} ({where}): {v.rows}x{v.cols} tokens")
    return f"{grid.n_tokens} tokens, keys within the attention's key length; " + "; ".join(notes)


def check_abar_range(case: ContractCase) -> str:
    """a-bar is finite, in [0, 1] per token, and its row mass on image keys is in (0, 1] (per layer too)."""
    cap = case.captured()
    layers = cap.layer_attention if cap.layer_attention is not None else cap.attention.unsqueeze(0)
    a = layers.detach().to(torch.float64)
    if not torch.isfinite(a).all():
        _fail("a-bar has NaN or inf values")
    lo, hi = float(a.min()), float(a.max())
    if lo < 0 or hi > 1:
        _fail(f"a-bar leaves [0, 1]: min {lo:.3g}, max {hi:.3g} (are these logits, or summed over heads?)")
    mass = a.sum(-1)  # [L, B]
    if float(mass.max()) > 1 + MASS_SLACK:
        _fail(f"a-bar's row mass on image keys is {float(mass.max()):.8f} > 1: rows are not softmax rows over keys, "
              "or image tokens are counted twice")
    if float(mass.min()) <= 0:
        _fail("a sample's a-bar is all zero: no image-key attention was recorded for it")
    return (f"{cap.n_layers} layers, values in [{lo:.2e}, {hi:.2e}], "
            f"row mass in [{float(mass.min()):.4f}, {float(mass.max()):.4f}]")


def check_abar_reference(case: ContractCase) -> str:
    """a-bar equals ``rec.reference_attention()``, the float64 a-bar from the full attention probabilities."""
    if not case.v2:
        _fail(f"protocol-v1 adapter (no float64 reference possible): {V2_HINT}")
    cap = case.captured()
    ref = cap.reference
    if isinstance(ref, Exception):
        _fail(f"no float64 reference: {ref} (record layers with rec.add_probs or rec.add_qk, not rec.add)")
    assert isinstance(ref, torch.Tensor)
    att = cap.attention.detach().to(torch.float64)
    if ref.shape != att.shape:
        _fail(f"reference shape {tuple(ref.shape)} != a-bar shape {tuple(att.shape)}")
    dtype = _policy_dtype(case.policy)
    tol = REFERENCE_TOL.get(dtype, 1e-5)
    diff = float((att - ref.to(att.device)).abs().max())
    if not diff <= tol:
        _fail(f"max |a-bar - float64 reference| = {diff:.3e} > {tol:g} ({dtype} policy): the fast reduction "
              "disagrees with the full probabilities (rows, columns or layers differ)")
    return f"max |a-bar - reference| = {diff:.2e} <= {tol:g} ({str(dtype).removeprefix('torch.')})"


def check_gradient_path(case: ContractCase) -> str:
    """The AFP loss on a-bar back-propagates to at least one trainable parameter, with finite gradients."""
    from afp.grounding import afp_loss, pool_mask_to_grid

    params = case.trainable()
    out = case.forward(capture=True)
    att = out.attention
    if att is None:
        _fail("forward(capture=True) returned attention=None")
    if not att.requires_grad:
        _fail("a-bar has no autograd graph: the capture detaches it (or reads it under no_grad / a reentrant "
              "gradient checkpoint), so the AFP loss cannot train anything")
    w = pool_mask_to_grid(case.tiny.masks, out.grid) if case.tiny.masks else None
    if w is not None and bool((w.sum(-1) > 0).any()):
        loss, what = afp_loss(att, w).loss, "afp_loss with the tiny case's masks"
    else:
        loss, what = (att * torch.linspace(0.5, 1.5, att.shape[-1], device=att.device)).sum(), "a weighted sum"
    grads = torch.autograd.grad(loss, [p for _, p in params], allow_unused=True)
    reached = [n for (n, _), g in zip(params, grads) if g is not None and bool(g.abs().sum() > 0)]
    bad = [n for (n, _), g in zip(params, grads) if g is not None and not bool(torch.isfinite(g).all())]
    if bad:
        _fail(f"the gradient of {what} is not finite for {bad[:3]}")
    if not reached:
        _fail(f"{what} on a-bar gives no non-zero gradient to any of the {len(params)} trainable parameters: "
              "the captured attention is not connected to what is trained")
    return f"{what}: non-zero gradient on {len(reached)}/{len(params)} trainable tensors (e.g. {reached[0]})"


def check_loss_identity(case: ContractCase) -> str:
    """The action loss and its gradients are bit-identical with capture on and off (same seed)."""
    params = case.trainable()
    tensors = [p for _, p in params]

    def run(capture: bool) -> tuple[torch.Tensor, tuple[torch.Tensor | None, ...]]:
        out = case.forward(capture=capture)
        loss = out.action_loss
        if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
            _fail(f"action_loss must be a scalar tensor, got {type(loss).__name__} {getattr(loss, 'shape', '')}")
        return loss.detach(), torch.autograd.grad(loss, tensors, allow_unused=True)

    on_loss, on_grads = run(True)
    off_loss, off_grads = run(False)
    if not torch.equal(on_loss, off_loss):
        _fail(f"the action loss changes with capture on: {on_loss.item()!r} vs {off_loss.item()!r} off (the capture "
              "alters the forward pass, e.g. draws random numbers or changes the attention kernel)")
    for (n, _), a, b in zip(params, on_grads, off_grads):
        if (a is None) != (b is None) or (a is not None and not torch.equal(a, b)):
            d = "one is None" if a is None or b is None else f"max diff {float((a - b).abs().max()):.3e}"
            _fail(f"the action loss's gradient on {n} differs with capture on and off ({d})")
    return f"loss {on_loss.item():.6g} and {len(params)} gradient tensors identical (torch.equal)"


class _Sentinel(Exception):
    """Raised inside the capture block by the cleanup check."""


def _state_snapshot(policy: nn.Module) -> dict[str, Any]:
    """Every hook count, instance attribute, parameter identity and class/module attribute a capture could touch."""
    import torch.nn.modules.module as module_mod

    snap: dict[str, Any] = {}
    classes: set[type] = set()
    for name, m in policy.named_modules():
        d = vars(m)
        snap[f"module {name or '<root>'} hooks"] = {k: len(v) for k, v in d.items()
                                                    if k.endswith("hooks") and isinstance(v, dict)}
        snap[f"module {name or '<root>'} attributes"] = {k: id(v) if callable(v) else "-" for k, v in d.items()}
        snap[f"module {name or '<root>'} parameters"] = {k: id(v) for k, v in m._parameters.items()}
        classes.update(c for c in type(m).__mro__ if c is not object)
    for cls in classes:
        snap[f"class {cls.__module__}.{cls.__qualname__}"] = {k: id(v) for k, v in vars(cls).items()}
    for mod_name in sorted({c.__module__ for c in classes} | {"torch.nn.functional", "torch"}):
        mod = sys.modules.get(mod_name)
        if mod is not None:
            snap[f"module-level {mod_name}"] = {k: id(v) for k, v in vars(mod).items() if callable(v)}
    snap["torch global module hooks"] = {k: len(v) for k, v in vars(module_mod).items()
                                         if k.startswith("_global_") and isinstance(v, dict)}
    return snap


def _snapshot_diff(before: Mapping[str, Any], after: Mapping[str, Any], limit: int = 4) -> list[str]:
    out = []
    for key in sorted(set(before) | set(after)):
        a, b = before.get(key, {}), after.get(key, {})
        if a == b:
            continue
        changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        out.append(f"{key}: {', '.join(changed[:4])}")
        if len(out) >= limit:
            break
    return out


def check_cleanup_on_error(case: ContractCase) -> str:
    """No hook or patch survives the capture block, after a normal exit or an exception inside it."""
    if not case.v2:
        _fail(f"protocol-v1 adapter (no capture block to test): {V2_HINT}")
    policy, batch = unwrap_policy(case.policy), case.batch
    case.forward(capture=False)  # lazy initialisation of the policy's own happens before the snapshot
    before = _state_snapshot(policy)
    active: list[str] = []
    for when in ("after a forward pass", "before any forward pass"):
        try:
            torch.manual_seed(SEED)
            with torch.enable_grad(), case.adapter.attention_capture(policy, batch):
                if when == "after a forward pass":
                    case.adapter.forward(case.policy, batch, capture=False)
                    active = _snapshot_diff(before, _state_snapshot(policy), limit=10**6)
                raise _Sentinel("raised inside the capture block by the contract suite")
        except _Sentinel:
            pass
        else:
            _fail("an exception raised inside attention_capture was swallowed: the block must re-raise it")
        left = _snapshot_diff(before, _state_snapshot(policy))
        if left:
            _fail(f"hooks or patches survive an exception {when}: {'; '.join(left)}")
    with torch.enable_grad(), case.adapter.attention_capture(policy, batch) as rec:
        torch.manual_seed(SEED)
        case.adapter.forward(case.policy, batch, capture=False)
    left = _snapshot_diff(before, _state_snapshot(policy))
    if left:
        _fail(f"hooks or patches survive a normal exit of the capture block: {'; '.join(left)}")
    n = case.captured().n_layers
    if len(rec) != n:
        _fail(f"after the exceptions a capture recorded {len(rec)} layers, the first one {n}: state leaked")
    return f"{len(active)} hook/patch sites active inside the block, none left after an exception or a normal exit"


_RELOAD_SCRIPT = textwrap.dedent(
    r'''
    import importlib, json, sys
    loader, folder, out, block = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "1"
    BLOCKED = ("afp", "afp_adapters")

    class BlockAfp:
        """Meta-path finder: the host's own loader must manage without afp installed."""

        @staticmethod
        def find_spec(name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(
                    f"import of {name!r} is blocked: describe().loader_needs_afp is False, so the loader must load "
                    "the folder without afp", name=name)
            return None

    if block:
        for m in [m for m in sys.modules if m.split(".")[0] in BLOCKED]:
            del sys.modules[m]
        sys.meta_path.insert(0, BlockAfp())
    module_name, _, attr = loader.partition(":")
    obj = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    loaded = obj(folder)
    import torch
    candidates = [loaded] + (list(loaded) if isinstance(loaded, (tuple, list)) else [])
    model = next((c for c in candidates if isinstance(c, torch.nn.Module)), None)
    if model is None:
        raise TypeError(f"the loader returned {type(loaded).__name__}, not an nn.Module (or a tuple holding one)")
    torch.save({k: v.detach().cpu().clone() for k, v in model.state_dict().items()}, out)
    print(json.dumps({"type": type(model).__module__ + "." + type(model).__qualname__,
                      "afp_modules": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)}))
    '''
)


def check_save_reload(case: ContractCase) -> str:
    """``save_policy`` then the loader ``describe(policy).loader`` names, in a fresh process, gives the same weights."""
    info = adapter_info(case.adapter, case.policy)
    if not info.loader:
        hint = f" ({V2_HINT})" if not case.v2 else ""
        _fail("describe(policy).loader is not set: name the 'module:callable' that loads a folder written by "
              f"save_policy, e.g. 'lerobot.policies.act.modeling_act:ACTPolicy.from_pretrained'{hint}")
    if ":" not in info.loader:
        _fail(f"describe(policy).loader {info.loader!r} is not 'module:callable'")
    folder = case.workdir / f"{case.name}-saved"
    case.adapter.save_policy(case.policy, str(folder))
    out = case.workdir / f"{case.name}-reloaded.pt"
    block = not info.loader_needs_afp
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    try:
        r = subprocess.run([sys.executable, "-c", _RELOAD_SCRIPT, info.loader, str(folder), str(out), str(int(block))],
                           capture_output=True, text=True, timeout=RELOAD_TIMEOUT_S, cwd=case.workdir, env=env,
                           check=False)
    except subprocess.TimeoutExpired:
        _fail(f"reloading with {info.loader} took longer than {RELOAD_TIMEOUT_S} s")
    if r.returncode != 0:
        last = [ln for ln in r.stderr.strip().splitlines() if ln.strip()][-1:] or ["(no output)"]
        blocked = " with afp blocked" if block else ""
        _fail(f"{info.loader}({folder.name}) failed in a fresh process{blocked}: {last[0]}")
    report = json.loads(r.stdout.strip().splitlines()[-1])
    if block and report["afp_modules"]:
        _fail(f"the loader imported afp modules although loader_needs_afp is False: {report['afp_modules'][:3]}")
    loaded = torch.load(out, weights_only=True)
    state_of = getattr(case.adapter, "saved_state", None)
    state = state_of(case.policy) if callable(state_of) else unwrap_policy(case.policy).state_dict()
    saved = {k: v.detach().cpu() for k, v in state.items()}
    missing, extra = sorted(set(saved) - set(loaded)), sorted(set(loaded) - set(saved))
    if missing or extra:
        _fail(f"the reloaded state_dict differs in names: missing {missing[:3]} ({len(missing)}), unexpected "
              f"{extra[:3]} ({len(extra)})")
    for k, v in saved.items():
        w = loaded[k]
        if v.shape != w.shape or v.dtype != w.dtype:
            _fail(f"reloaded {k} is {w.dtype} {tuple(w.shape)}, saved {v.dtype} {tuple(v.shape)}")
        if not torch.equal(v, w):
            diff = float((v.double() - w.double()).abs().max())
            _fail(f"reloaded {k} differs from the saved policy's (max diff {diff:.3e})")
    return (f"{info.loader} -> {report['type']}, {len(saved)} tensors equal"
            + (" (afp imports blocked)" if block else " (loader needs afp)"))


#: The contract, in the order it runs: check name -> function (its docstring says what it checks).
CHECKS: dict[str, Callable[[ContractCase], str]] = {
    "describe": check_describe,
    "token_grid": check_token_grid,
    "abar_range": check_abar_range,
    "abar_reference": check_abar_reference,
    "gradient_path": check_gradient_path,
    "loss_identity": check_loss_identity,
    "cleanup_on_error": check_cleanup_on_error,
    "save_reload": check_save_reload,
}


def describe_check(name: str) -> str:
    """The one-line description of a check (its docstring's first line)."""
    return (CHECKS[name].__doc__ or "").strip().splitlines()[0]


def run_check(case: ContractCase, check: str) -> CheckResult:
    """Run one check; every exception becomes a failed :class:`CheckResult` with a one-line reason."""
    if check not in CHECKS:
        raise KeyError(f"unknown contract check {check!r}; known: {', '.join(CHECKS)}")
    t0 = time.perf_counter()
    try:
        detail, passed = CHECKS[check](case), True
    except ContractFailure as e:
        detail, passed = str(e), False
    except Exception as e:  # noqa: BLE001 - an adapter error is a failed check, not a crash of the suite
        detail, passed = f"raised {_brief(e)}", False
    return CheckResult(case.name, check, passed, detail, round(time.perf_counter() - t0, 3))


def _resolve(name_or_adapter: Any) -> tuple[Any, str]:
    if isinstance(name_or_adapter, str):
        from afp.plugins import get_adapter, get_spec

        return get_adapter(name_or_adapter), get_spec(name_or_adapter).name
    return name_or_adapter, str(getattr(name_or_adapter, "name", "") or type(name_or_adapter).__name__)


_CASES: dict[tuple[str, str], ContractCase] = {}


def contract_case(name_or_adapter: Any, workdir: str | Path) -> ContractCase:
    """The shared :class:`ContractCase` for a registered adapter name (one tiny case per name and workdir).

    An adapter object always gets a fresh case (two objects may share a name but not behaviour).
    """
    if not isinstance(name_or_adapter, str):
        adapter, name = _resolve(name_or_adapter)
        return ContractCase(adapter, Path(workdir) / name, name)
    key = (name_or_adapter, str(workdir))
    if key not in _CASES:
        adapter, name = _resolve(name_or_adapter)
        _CASES[key] = ContractCase(adapter, Path(workdir) / name, name)
    return _CASES[key]


def clear_cases() -> None:
    """Forget the shared cases (frees their tiny policies)."""
    _CASES.clear()


def run_contract(name_or_adapter: Any, workdir: str | Path, checks: Sequence[str] | None = None) -> list[CheckResult]:
    """Every contract check (or those named) on an adapter, given by registered name or as an object.

    Raises the registry's ``UnknownAdapterError`` / ``AdapterUnavailableError`` for a name that cannot be built;
    everything the adapter itself gets wrong is a failed :class:`CheckResult`.
    """
    unknown = [c for c in checks or () if c not in CHECKS]
    if unknown:
        raise KeyError(f"unknown contract checks {unknown}; known: {', '.join(CHECKS)}")
    case = contract_case(name_or_adapter, workdir)
    return [run_check(case, c) for c in (checks or list(CHECKS))]


def results_passed(results: list[CheckResult]) -> bool:
    return bool(results) and all(r.passed for r in results)

