"""What ``afp demo`` runs: one pydantic model with three presets (full, ``quick`` for CI, ``long`` with seeds).

Every number the demo's science depends on lives here, is written into the report, and can be changed
with ``--set key=value``, so a reader can rerun exactly what produced a report, or vary one thing.
The full preset is sized for about 15 minutes on 2 CPU cores; ``quick`` only checks that the pipeline
runs end to end (a few episodes, a few optimiser steps), it says nothing about AFP. ``long`` is the full
preset with three training seeds and 30 rollouts per cell, at the full preset's 700 steps: 1500 steps
would not fit its 2 h on 2 cores (estimated from the full preset's stage times), and more steps did not raise success in any run so far (docs/demo.md).
With several seeds the report adds an across-seed table (:mod:`afp.demo.seeds`). ``gpu`` fine-tunes for 10k steps
on a CUDA device and does the rest here (:mod:`afp.demo.gpu`).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from afp.config import deep_merge
from afp.errors import UserError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DataPlan(_Strict):
    """Which scripted episodes are collected. Seed ranges never overlap, so no set leaks into another."""

    task: str = "lift_cue"
    size: int = Field(96, ge=32, le=256, description="square camera images, pixels")
    cameras: list[str] = Field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    train_episodes: int = Field(30, ge=1, description="ID demonstrations the policies are fine-tuned on")
    train_seed: int = 0
    masker_episodes: int = Field(8, ge=2, description="ID episodes whose ground-truth masks stand in for human labels")
    masker_seed: int = 5000
    diag_episodes: int = Field(6, ge=1, description="held-out episodes per setting for the diagnosis (intervals resample these)")
    diag_seed: int = 2000
    diag_settings: list[str] | None = Field(
        None, description="held-out settings diagnosed (None: id, ood and, where the task has a shortcut cue, ood_cue and ood_distractors)")
    workers: int = Field(2, ge=1, description="parallel simulation processes while collecting")


class MaskerPlan(_Strict):
    preset: str = "small"
    max_steps: int = Field(150, ge=1)
    batch_size: int = Field(4, ge=1)
    num_frames: int = Field(3, ge=1, description="frames per clip the temporal modules see")
    lr: float = 1e-3
    text_encoder: str = "minilm"
    seed: int = 0


class PolicyPlan(_Strict):
    """The one small policy (the ACT adapter) and the fine-tuning budget both runs share."""

    adapter: str = "act"
    steps: int = Field(700, ge=1)
    batch_size: int = Field(8, ge=1)
    lr: float = 3e-4
    seed: int = 0
    seeds: list[int] | None = Field(
        None, description="training seeds, each fine-tunes both policies (None: [seed], one run each, as before)")
    lam: float = Field(10.0, ge=0, description="L_AFP weight of the AFP run (ACT's AFP gradient is ~2% of the action gradient)")
    mode: Literal["pcgrad", "weighted"] = "pcgrad"
    overrides: dict[str, Any] = Field(default_factory=dict, description="ACT config fields (chunk_size, dim_model, ...)")
    log_every: int = Field(25, ge=1)
    device: str = Field("cpu", description="where the fine-tunes run: cpu, or cuda[:N] (the gpu preset; see docs/demo.md)")
    num_workers: int = Field(0, ge=0, description="data-loader processes of each fine-tune")

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        if not (v == "cpu" or v == "cuda" or (v.startswith("cuda:") and v[5:].isdigit())):
            raise ValueError(f"policy.device must be cpu, cuda or cuda:N, got {v!r}")
        return v

    @field_validator("seeds")
    @classmethod
    def _check_seeds(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (not v or len(set(v)) != len(v)):
            raise ValueError(f"policy.seeds must be a non-empty list of distinct seeds, got {v}")
        return v

    @model_serializer(mode="wrap")
    def _drop_defaults_added_later(self, handler: Any) -> dict[str, Any]:
        # Fields added after demos were run (unset ``seeds``, device cpu, no loader workers) are left out of
        # dumps at their defaults, so configs (and fingerprints) from before them stay the same: a resumed
        # full, quick or long demo, or an ``afp study``, is not refused as another config.
        data = handler(self)
        for key, default in (("seeds", None), ("device", "cpu"), ("num_workers", 0)):
            if data.get(key, default) == default:
                data.pop(key, None)
        return data

    def training_seeds(self) -> list[int]:
        """The seeds each policy is fine-tuned with: ``seeds``, or ``[seed]`` when it is unset."""
        return list(self.seeds) if self.seeds is not None else [self.seed]


class EvalPlan(_Strict):
    episodes: int = Field(10, ge=1, description="closed-loop rollouts per policy and setting")
    seed: int = Field(1000, description="episode i uses scene seed seed + i, the same for both policies")
    horizon: int | None = Field(None, ge=1, description="steps per rollout (None: the task's)")
    diag_frames: int = Field(96, ge=1, description="frames scored per setting by the diagnosis (spread over its episodes)")
    settings: list[str] = Field(default_factory=lambda: ["id", "ood"], description="settings the closed-loop rollouts run in")
    policy_overrides: dict[str, Any] = Field(
        default_factory=dict, description="inference-only fields of the saved policies for the rollouts "
                                          "(n_action_steps, temporal_ensemble_coeff): how chunks are executed")

    @field_validator("policy_overrides")
    @classmethod
    def _check_overrides(cls, v: dict[str, Any]) -> dict[str, Any]:
        # Checked when the config is read, not hours later when the first rollout stage starts.
        from afp.sim.evaluate import EvalError, check_inference_overrides

        try:
            return check_inference_overrides(v)
        except EvalError as e:
            raise ValueError(f"eval.policy_overrides: {e}") from e

    @model_serializer(mode="wrap")
    def _drop_empty_overrides(self, handler: Any) -> dict[str, Any]:
        # Left out of dumps while empty, so earlier demos' fingerprints (and their resumes) stay the same.
        data = handler(self)
        if not self.policy_overrides:
            data.pop("policy_overrides", None)
        return data


class DemoConfig(_Strict):
    preset: Literal["full", "quick", "long", "gpu"] = "full"
    masks: Literal["predicted", "gt"] = Field("predicted", description="masks the AFP run trains on")
    data: DataPlan = Field(default_factory=DataPlan)
    masker: MaskerPlan = Field(default_factory=MaskerPlan)
    policy: PolicyPlan = Field(default_factory=PolicyPlan)
    eval: EvalPlan = Field(default_factory=EvalPlan)

    @model_validator(mode="after")
    def _check(self) -> "DemoConfig":
        from afp.sim.scene import ALL_SETTINGS

        if not self.data.cameras:
            raise ValueError("data.cameras is empty")
        for name, vals in (("data.diag_settings", self.data.diag_settings or []), ("eval.settings", self.eval.settings)):
            bad = [v for v in vals if v not in ALL_SETTINGS]
            if bad:
                raise ValueError(f"{name}: unknown setting(s) {bad}; known: {list(ALL_SETTINGS)}")
        if self.data.diag_settings is not None and "id" not in self.data.diag_settings:
            raise ValueError("data.diag_settings must include 'id' (the gaps are measured against it)")
        if not self.eval.settings:
            raise ValueError("eval.settings is empty")
        return self

    def diagnosis_settings(self) -> list[str]:
        """The held-out settings collected and diagnosed."""
        if self.data.diag_settings is not None:
            return list(dict.fromkeys(self.data.diag_settings))
        from afp.sim.tasks import get_task, ood_splits

        return ["id", *ood_splits(get_task(self.data.task))]

    def fingerprint(self) -> str:
        """Hash of everything that changes results (a resumed demo must be the same demo)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


QUICK: dict[str, Any] = {
    "preset": "quick",
    "data": {"size": 64, "train_episodes": 3, "masker_episodes": 2, "diag_episodes": 1, "workers": 1},
    "masker": {"max_steps": 4, "batch_size": 2},
    "policy": {"steps": 12, "batch_size": 4, "log_every": 4},
    "eval": {"episodes": 1, "horizon": 30, "diag_frames": 8},
}


LONG: dict[str, Any] = {
    "preset": "long",
    "policy": {"seeds": [0, 1, 2]},
    "eval": {"episodes": 30},
}

#: The fine-tunes on a CUDA device, everything else here: ``afp demo --preset gpu`` collects, trains the masker
#: and predicts masks on this machine, then stops before the first fine-tune with the hand-off commands
#: (:mod:`afp.demo.gpu`); once the policies are back it diagnoses and rolls out here. 10k steps is a guess
#: sized to a 10-minute device call, not a measured fit: the device script stops at its first 200 steps
#: if their rate projects past its budget, and says what rate it measured.
GPU: dict[str, Any] = {
    "preset": "gpu",
    "policy": {"steps": 10_000, "device": "cuda", "num_workers": 4, "log_every": 100},
    "eval": {"episodes": 30},
}

PRESETS: dict[str, dict[str, Any]] = {"full": {}, "quick": QUICK, "long": LONG, "gpu": GPU}


def demo_config(quick: bool = False, overrides: dict[str, Any] | None = None, *, preset: str | None = None) -> DemoConfig:
    """A preset (``quick=True`` is ``preset="quick"``; default full) with nested overrides
    (``{"policy": {"lam": 3}}``) applied on top."""
    if quick and preset not in (None, "quick"):
        raise UserError(f"--quick and --preset {preset} contradict each other; pass one of them")
    name = "quick" if quick else (preset or "full")
    if name not in PRESETS:
        raise UserError(f"unknown demo preset {name!r}; known: {', '.join(PRESETS)}")
    return DemoConfig.model_validate(deep_merge(PRESETS[name], overrides or {}))
