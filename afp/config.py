"""The fine-tuning run configuration: one pydantic model, loadable from YAML, overridable with key=value.

Every field has a default that works for a small CPU run; the full config is printed at start and saved
with the run, so a run can always be reproduced from its own folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from afp.errors import UserError


class ConfigError(UserError, ValueError):
    """A config file or ``--set`` override is malformed (``afp finetune``, ``afp masker train``, ``afp demo``)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class OptimConfig(_Strict):
    name: Literal["adamw", "adam", "sgd"] = "adamw"
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    momentum: float = 0.9  # sgd only
    grad_clip: float | None = Field(10.0, description="max global grad norm; null disables clipping")


class ScheduleConfig(_Strict):
    name: Literal["constant", "cosine", "linear"] = "constant"
    warmup_steps: int = Field(0, ge=0)
    min_lr_ratio: float = Field(0.0, ge=0, le=1)


def _yaml_off(v: Any) -> Any:
    """YAML 1.1 reads a bare ``off`` as False; ``mode: off`` / ``--set amp=off`` must mean what they say."""
    return "off" if v is False else v


class AFPConfig(_Strict):
    """The grounding loss and how it is combined with the action loss."""

    lam: float = Field(0.1, ge=0, description="weight of L_AFP")
    mode: Literal["pcgrad", "weighted", "off"] = "pcgrad"
    reduction: Literal["sum", "mean"] = Field("sum", description="sum = paper's squared L2; mean = reference code")
    per_layer: bool = Field(False, description="loss per layer then averaged, instead of on the layer mean")
    eps: float = Field(0.01, ge=0, description="samples whose pooled mask sums below eps are left out")
    detach_normaliser: bool = False
    exclude_tokens: list[int] = Field(default_factory=list, description=(
        "image-token indices left out of attention and target before normalising (attention sinks; afp study sink_aware)"))
    monitor: bool = Field(False, description="mode=off: still measure L_AFP each step (no gradient), for comparisons")
    pcgrad_every: int = Field(
        1, ge=1, description="1 = exact PCGrad every step (default). K > 1 is an APPROXIMATION: the exact two-gradient "
        "step every K-th step and, between, one weighted backward with that step's coefficients (no conflict check); "
        "mode=pcgrad and grad_accum=1 only")

    @field_validator("mode", mode="before")
    @classmethod
    def _yaml_off(cls, v: Any) -> Any:
        return _yaml_off(v)

    @property
    def active(self) -> bool:
        return self.mode != "off" and self.lam > 0

    @property
    def measured(self) -> bool:
        """L_AFP is computed each step: trained on when active, only logged when monitoring."""
        return self.active or self.monitor


class LogConfig(_Strict):
    """Where log rows go besides log.jsonl and curves.png (rank 0 only; see :mod:`afp.run_log`)."""

    tensorboard: Literal["auto"] | bool = Field(
        "auto", description="TensorBoard events in <output_dir>/tensorboard; auto = when tensorboard is installed")
    wandb: bool = Field(False, description="log to Weights & Biases (needs wandb installed)")
    project: str = Field("afp", description="W&B project")
    run_name: str | None = Field(None, description="W&B run name; default: the output folder's name")


class FinetuneConfig(_Strict):
    adapter: str
    dataset: str
    masks: str | None = Field("auto", description="mask store path, 'feature', 'none' or 'auto'")
    pretrained: str | None = Field(None, description="local folder or hub id; None builds a fresh policy")
    policy: dict[str, Any] = Field(default_factory=dict, description="policy config overrides for the adapter")
    episodes: list[int] | None = None
    output_dir: Path = Path("runs/finetune")
    steps: int = Field(1000, gt=0)
    batch_size: int = Field(8, gt=0, description="samples per forward pass, over all processes together")
    grad_accum: int = Field(1, ge=1, description="forward passes per optimiser step: the update of a grad_accum-times larger batch")
    seed: int = 0
    device: str = "cpu"
    amp: Literal["off", "bf16"] = Field(
        "off", description="bf16: the policy's forward runs under torch.autocast(bfloat16); losses and PCGrad stay float32")
    num_workers: int = Field(0, ge=0)
    log_every: int = Field(10, gt=0)
    save_every: int = Field(500, gt=0)
    keep_checkpoints: int = Field(2, gt=0)
    rank_trace: bool = Field(False, description="each process writes ranks/rank<R>.jsonl: its sample indices and projection decision per step")
    fsdp: bool = Field(False, description="under torchrun: shard parameters, gradients and optimiser state with FSDP2 (fully_shard); see docs/distributed.md")
    skip_nonfinite: bool = Field(
        False, description="a step whose losses or gradients are not finite is skipped (no update) and counted, "
                           "instead of stopping the run")
    max_nonfinite_in_row: int = Field(5, ge=1, description="skip_nonfinite: stop after this many skipped steps in a row")
    log: LogConfig = Field(default_factory=LogConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    afp: AFPConfig = Field(default_factory=AFPConfig)

    @field_validator("amp", mode="before")
    @classmethod
    def _amp_yaml_off(cls, v: Any) -> Any:
        return _yaml_off(v)

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        if not (v == "cpu" or v.startswith("cuda") or v == "mps"):
            raise ValueError(f"device must be cpu, cuda[:N] or mps, got {v!r}")
        return v

    @model_validator(mode="after")
    def _kstep_needs_pcgrad(self) -> "FinetuneConfig":
        if self.afp.pcgrad_every > 1 and self.afp.mode != "pcgrad":
            raise ValueError(f"afp.pcgrad_every={self.afp.pcgrad_every} applies to afp.mode=pcgrad only; "
                             "set afp.pcgrad_every=1 or afp.mode=pcgrad")
        if self.afp.pcgrad_every > 1 and self.grad_accum > 1:
            raise ValueError("afp.pcgrad_every > 1 does not combine with grad_accum > 1 (the weighted steps would "
                             "still need both gradients accumulated); set one of them to 1")
        if self.afp.pcgrad_every > 1 and self.fsdp:
            raise ValueError("afp.pcgrad_every > 1 is not implemented under fsdp=true (FSDP takes exact PCGrad "
                             "every step); set afp.pcgrad_every=1")
        if self.skip_nonfinite and self.fsdp:
            raise ValueError("skip_nonfinite=true is not implemented under fsdp=true (a non-finite step stops the "
                             "run); set skip_nonfinite=false")
        return self

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# Fields that may differ between a run and its resumption (everything else must match).
RESUMABLE_CHANGES = {"steps", "log_every", "save_every", "keep_checkpoints", "num_workers", "output_dir",
                     "rank_trace", "log", "skip_nonfinite", "max_nonfinite_in_row"}


def _parse_value(text: str) -> Any:
    """``--set`` values are YAML scalars/lists (``3``, ``1e-4``, ``true``, ``[18, 30]``, ``null``); other text stays text."""
    if not text.strip():
        return None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_set(assignments: list[str]) -> dict[str, Any]:
    """``["afp.lam=0.5", "policy.dim_model=64"]`` -> nested dict; values parsed as YAML scalars/lists."""
    out: dict[str, Any] = {}
    for item in assignments:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"--set has an empty key in {item!r}")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key.strip()}: {p!r} is not a section")
        node[parts[-1]] = _parse_value(raw)
    return out


def read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The mapping in a YAML config file; a missing file, bad YAML or a non-mapping is a :class:`ConfigError`."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} not found")
    try:
        loaded = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{p} is not valid YAML: {e}") from e
    if not isinstance(loaded, dict):
        raise ConfigError(f"config file {p} must hold a mapping of config fields, got {type(loaded).__name__}")
    return loaded


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_config(path: str | Path | None = None, *, options: dict[str, Any] | None = None,
                sets: list[str] | None = None) -> FinetuneConfig:
    """YAML file, then explicit options, then ``--set`` overrides; raises pydantic ``ValidationError``."""
    data: dict[str, Any] = read_yaml_mapping(path) if path is not None else {}
    data = deep_merge(data, {k: v for k, v in (options or {}).items() if v is not None})
    data = deep_merge(data, parse_set(sets or []))
    return FinetuneConfig.model_validate(data)


def format_validation_error(e: ValidationError, title: str = "invalid configuration:") -> str:
    """``title`` then one line per bad field: ``  afp.mode: Input should be ...``."""
    lines = [title] if title else []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "(root)"
        lines.append(f"  {loc}: {err['msg']}")
    return "\n".join(lines)
