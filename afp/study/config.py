"""What ``afp study`` runs: shared data and budget, and a list of arms that each change one thing.

An arm is the AFP run of the demo with one change: where its masks come from (ground truth, predicted by
the mask predictor, degraded, shuffled, object-weighted), how the loss is combined (PCGrad, weighted, off, lambda, detached
normaliser), or an option beyond the paper (an attention-sink-aware target). Every arm trains with the same
seed, data order and budget, and is evaluated the same way, so differences between arms are the change.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from afp.config import deep_merge
from afp.demo.config import DataPlan, MaskerPlan, PolicyPlan

MaskSource = Literal["gt", "predicted", "eroded", "dilated", "noisy", "shuffled", "object_weighted"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ArmSpec(_Strict):
    """One arm: a name, its mask source and its AFP settings (anything not given is the plain AFP run's)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    masks: MaskSource = "gt"
    mode: Literal["pcgrad", "weighted", "off"] = "pcgrad"
    lam: float | None = Field(None, ge=0, description="None: policy.lam")
    detach_normaliser: bool = False
    sink_aware: bool = Field(False, description="leave out the tokens the direct policy parks attention on (blank frames)")
    paste: float = Field(0.0, ge=0, le=1, description="distractor-paste augmentation: share of fine-tuning frames with pasted patches")
    note: str = ""

    @model_validator(mode="after")
    def _check(self) -> "ArmSpec":
        if self.paste > 0 and self.masks != "gt":
            raise ValueError(f"arm {self.name}: paste works on the ground-truth masks only (masks='gt')")
        return self


class MaskVariants(_Strict):
    """Parameters of the derived mask stores (all seeded)."""

    erode_px: int = Field(3, ge=1, description="erosion radius in pixels")
    dilate_px: int = Field(6, ge=1, description="dilation radius in pixels")
    noise_sigma: float = Field(0.25, gt=0, description="std of the Gaussian noise added per pixel (then clipped to [0, 1])")
    object_weight: float = Field(1.0, gt=0, le=1, description="weight of the task objects in the object-weighted target")
    robot_weight: float = Field(0.25, ge=0, le=1, description="weight of the robot in the object-weighted target")
    seed: int = 0


class StudyEval(_Strict):
    diag_frames: int = Field(64, ge=1, description="held-out frames per setting scored at every evaluated checkpoint")
    eval_every: int = Field(200, ge=1, description="a saved policy every this many steps is evaluated open-loop (convergence)")
    episodes: int = Field(10, ge=0, description="closed-loop rollouts per arm and setting of the final policy (0: none)")
    seed: int = 1000
    horizon: int | None = Field(None, ge=1)
    settings: list[str] = Field(default_factory=lambda: ["id", "ood"], description="rollout settings")
    sink_threshold: float = Field(2.0, gt=1, description="a sink gets more than this many times the uniform share on blank frames")
    curve_arms: list[str] = Field(default_factory=lambda: ["direct", "afp_gt"],
                                  description="arms whose saved policies are also rolled out at every earlier checkpoint")
    curve_episodes: int = Field(10, ge=0, description="rollouts per setting at each earlier checkpoint of a curve arm "
                                                      "(scene seeds eval.seed..; 0: success against step is not measured)")


def default_arms() -> list[ArmSpec]:
    A = ArmSpec
    return [
        A(name="direct", mode="off", note="no L_AFP (measured only)"),
        A(name="afp_gt", note="plain AFP: ground-truth masks, PCGrad"),
        A(name="predicted", masks="predicted", note="the full loop: masks of the mask predictor trained on data.masker_episodes"),
        A(name="weighted", mode="weighted", note="L_act + lam L_AFP, no projection"),
        A(name="lam_1", lam=1.0), A(name="lam_3", lam=3.0), A(name="lam_30", lam=30.0),
        A(name="detached", detach_normaliser=True, note="normaliser sum(a) detached"),
        A(name="eroded", masks="eroded"), A(name="dilated", masks="dilated"), A(name="noisy", masks="noisy"),
        A(name="shuffled", masks="shuffled", note="control: each frame gets a mask from another episode"),
        A(name="object_weighted", masks="object_weighted", note="beyond the paper: objects weigh more than the robot"),
        A(name="sink_aware", sink_aware=True, note="beyond the paper: sink tokens left out of the target and attention"),
        A(name="paste", paste=0.5, note="beyond the paper: random textured patches, zero mask under them, in half the frames"),
    ]  # fmt: skip


class StudyConfig(_Strict):
    preset: Literal["full", "quick"] = "full"
    data: DataPlan = Field(default_factory=DataPlan)
    masker: MaskerPlan = Field(default_factory=MaskerPlan, description="the mask predictor of a 'predicted' arm (as the demo's)")
    policy: PolicyPlan = Field(default_factory=PolicyPlan)
    eval: StudyEval = Field(default_factory=StudyEval)
    variants: MaskVariants = Field(default_factory=MaskVariants)
    arms: list[ArmSpec] = Field(default_factory=default_arms)
    reference: str = Field("afp_gt", description="the arm every other arm is compared with (paired)")

    @model_validator(mode="after")
    def _check(self) -> "StudyConfig":
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError(f"arm names repeat: {names}")
        if self.reference not in names:
            raise ValueError(f"reference arm {self.reference!r} is not among the arms {names}")
        if any(a.sink_aware for a in self.arms) and "direct" not in names:
            raise ValueError("a sink_aware arm needs the 'direct' arm (its sinks are estimated from the direct policy)")
        if self.policy.seeds is not None:
            raise ValueError("policy.seeds is an afp demo option; afp study trains every arm with one seed (policy.seed)")
        if self.policy.device != "cpu" or self.policy.num_workers != 0:
            raise ValueError("policy.device and policy.num_workers are afp demo options (its gpu preset); afp study "
                             "fine-tunes its arms here, on the CPU, in the main process")
        unknown = [a for a in self.eval.curve_arms if a not in names]
        if unknown and self.eval.curve_episodes > 0:
            raise ValueError(f"eval.curve_arms names arms that are not in the study: {unknown}; arms: {names}")
        return self

    def fingerprint(self) -> str:
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def diagnosis_settings(self) -> list[str]:
        if self.data.diag_settings is not None:
            return list(dict.fromkeys(self.data.diag_settings))
        return ["id", "ood"]


QUICK: dict[str, Any] = {
    "preset": "quick",
    "data": {"size": 64, "train_episodes": 2, "masker_episodes": 2, "diag_episodes": 1, "workers": 1},
    "masker": {"max_steps": 2, "batch_size": 2},
    "policy": {"steps": 6, "batch_size": 2, "log_every": 3,
               "overrides": {"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1,
                             "n_decoder_layers": 1, "chunk_size": 4, "n_action_steps": 4}},
    "eval": {"diag_frames": 4, "eval_every": 3, "episodes": 0, "curve_arms": ["afp_gt"], "curve_episodes": 1, "horizon": 8},
    "arms": [{"name": "direct", "mode": "off"}, {"name": "afp_gt"}, {"name": "shuffled", "masks": "shuffled"},
             {"name": "predicted", "masks": "predicted"}],
}


def study_config(quick: bool = False, overrides: dict[str, Any] | None = None) -> StudyConfig:
    """The full or quick preset with nested overrides applied on top (``arms`` replaces the list)."""
    return StudyConfig.model_validate(deep_merge(QUICK if quick else {}, overrides or {}))
