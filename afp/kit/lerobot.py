"""Shared plumbing for adapters that wrap LeRobot policies (SmolVLA, pi0.5, ACT, FastWAM, ...).

:class:`LeRobotAdapter` is the public base of the SmolVLA and pi0.5 adapters (a third-party LeRobot policy
adapter subclasses it too): build/load/save through :class:`LeRobotPolicyIO`, cameras, delta timestamps,
preprocessing and the policy's own loss; a subclass writes the token grid, the capture and ``describe``.
Loading a pretrained base follows ``lerobot-train`` (dataset statistics, device and rename map override
the base's processors, except on resume) and checks that the checkpoint filled every tensor.

It keeps each policy's own pipeline: features come from the dataset (minus afp's mask features, which are
not policy inputs), the policy's own pre/post processors do normalisation and tokenisation, and the final
save is LeRobot's native ``save_pretrained`` layout, so ``PreTrainedPolicy.from_pretrained`` and
``make_pre_post_processors(pretrained_path=...)`` load it without afp. ``lerobot`` is imported inside
functions only.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterable, Mapping

import torch
from torch import nn

from afp.constants import MASK_PREFIX, camera_short_name, is_mask_key, mask_feature_key  # noqa: F401 (public here too)
from afp.errors import UserError
from afp.extras import require_package
from afp.kit.base import AdapterBase
from afp.kit.draws import seeded_sampling
from afp.kit.state import PolicyStates, unwrap_policy


def policy_features(dataset_features: Mapping[str, dict]) -> dict[str, Any]:
    """LeRobot policy features of a dataset, leaving afp mask features out of the policy's inputs."""
    require_package("lerobot", "lerobot")
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = {k: v for k, v in dataset_features.items() if not is_mask_key(k)}
    return dataset_to_policy_features(feats)


def set_dataset_features(cfg: Any, dataset_meta: Any, rename_map: Mapping[str, str] | None = None) -> None:
    """Point a policy config's input/output features at a dataset's (mask features left out, keys renamed)."""
    from lerobot.configs.types import FeatureType

    feats = renamed(policy_features(dataset_meta.features), rename_map)
    cfg.output_features = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in feats.items() if k not in cfg.output_features}


def make_config(policy_type: str, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> Any:
    """A ``PreTrainedConfig`` of ``policy_type`` with features from ``dataset_meta`` and overrides applied."""
    require_package("lerobot", "lerobot")
    from lerobot.policies.factory import make_policy_config

    cfg = make_policy_config(policy_type, **dict(overrides or {}))
    set_dataset_features(cfg, dataset_meta)
    return cfg


class CheckpointMismatchError(UserError, RuntimeError):
    """A checkpoint's tensors do not fill the model built from its config (missing, unexpected, wrong shape)."""


def model_file_of(path: str | Path, revision: str | None = None) -> Path:
    """The ``model.safetensors`` of a local folder, or of a hub id from the local cache (what LeRobot loaded)."""
    local = Path(path)
    if local.is_dir():
        return local / "model.safetensors"
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(str(path), "model.safetensors", revision=revision))


#: Tensor-name prefixes of the normalisers older LeRobot versions kept inside the model (now processors).
LEGACY_NORMALISER_PREFIXES = ("normalize_inputs.", "normalize_targets.", "unnormalize_outputs.")


def verify_checkpoint_tensors(
    policy: nn.Module,
    path: str | Path,
    *,
    key_map: Callable[[list[str]], Iterable[tuple[str, str]]] | None = None,
    revision: str | None = None,
    n_values: int = 4,
) -> None:
    """Stop unless loading ``path`` filled every tensor of ``policy`` with the checkpoint's own values.

    lerobot's loaders do not guarantee it: ``PreTrainedPolicy.from_pretrained`` loads with ``strict=False``
    (missing tensors stay random, with a log line), and 0.6.1's ``PI05Policy.from_pretrained`` returns a
    randomly initialised model when its load raises. So this compares the checkpoint's tensor names and
    shapes (read from the safetensors header, no tensor data) with the model's ``state_dict``, then the
    values of a few small weight matrices (a load that failed anyway leaves them at their random init).
    ``key_map(names)`` yields ``(checkpoint name, model name)`` pairs for loaders that rename tensors; a
    checkpoint name it leaves out was dropped on purpose by that loader. Tied parameters the checkpoint
    stores once (safetensors keeps one name per storage) are not missing. Raises
    :class:`CheckpointMismatchError` naming the first bad tensor.
    """
    from safetensors import safe_open

    file = model_file_of(path, revision)
    if not file.exists():
        raise CheckpointMismatchError(f"{path} has no model.safetensors: nothing to load the policy's weights from")
    state = policy.state_dict()
    with safe_open(str(file), framework="pt") as f:
        names = list(f.keys())
        pairs = list(key_map(names)) if key_map is not None else [(n, n) for n in names]
        source = {model: ckpt for ckpt, model in pairs}
        shapes = {model: tuple(f.get_slice(ckpt).get_shape()) for model, ckpt in source.items()}
        unexpected = [ckpt for model, ckpt in source.items() if model not in state]
        present_ptrs = {state[k].data_ptr() for k in shapes if k in state and state[k].numel()}
        missing = [k for k in state if k not in shapes and not (state[k].numel() and state[k].data_ptr() in present_ptrs)]
        wrong = [k for k in shapes if k in state and shapes[k] != tuple(state[k].shape)]
        problems = (
            [f"missing tensor {k!r} (the model has it, the checkpoint does not)" for k in missing]
            + [f"unexpected tensor {k!r} (in the checkpoint, not in the model)" for k in unexpected]
            + [f"tensor {k!r} has shape {shapes[k]} in the checkpoint but {tuple(state[k].shape)} in the model"
               for k in wrong]
        )
        if not problems:
            mats = sorted((k for k in shapes if len(shapes[k]) >= 2), key=lambda k: torch.Size(shapes[k]).numel())
            for k in mats[:n_values]:
                got = state[k].detach().cpu()
                if not torch.equal(f.get_tensor(source[k]).to(got.dtype), got):
                    problems.append(f"tensor {k!r} does not hold the checkpoint's values (the load did not run)")
    legacy = [n for n in unexpected if n.startswith(LEGACY_NORMALISER_PREFIXES)]
    if legacy:
        raise CheckpointMismatchError(
            f"{path} is a pre-processor-pipeline LeRobot checkpoint (its weights hold normaliser buffers such as "
            f"{legacy[0]!r}); convert it once with `python -m lerobot.processor.migrate_policy_normalization "
            f"--pretrained-path {path} --output-dir <new folder>` and load the new folder"
        )
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise CheckpointMismatchError(
            f"the weights in {file} do not fill this {type(policy).__name__}: {problems[0]}{more}; the "
            "checkpoint does not match the config it ships with (use the checkpoint's own config, or re-save it)"
        )


def renamed(mapping: Mapping[str, Any], rename_map: Mapping[str, str] | None) -> dict[str, Any]:
    """``mapping`` with its keys renamed by ``rename_map`` (LeRobot's dataset-key -> policy-key map)."""
    rename_map = rename_map or {}
    return {rename_map.get(k, k): v for k, v in mapping.items()}


class LeRobotPolicyIO:
    """Builds/loads a LeRobot policy with its processors and remembers them per policy instance.

    One object can serve several policies (a weak map keeps each policy's processors), so an adapter can
    hold a single ``LeRobotPolicyIO`` and stay stateless from the trainer's point of view.
    """

    def __init__(self, policy_type: str) -> None:
        self.policy_type = policy_type
        self._processors: PolicyStates[tuple[Any, Any]] = PolicyStates("LeRobot processors")

    # -- construction ---------------------------------------------------------------------------------
    def build(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None, *, device: str | None = None,
              **policy_kwargs: Any) -> nn.Module:
        """A fresh, randomly initialised policy for the dataset's features, with new processors on ``device``."""
        require_package("lerobot", "lerobot")
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        overrides = dict(overrides or {})
        if device is not None:
            overrides["device"] = str(device)
        cfg = make_config(self.policy_type, dataset_meta, overrides)
        policy = get_policy_class(cfg.type)(config=cfg, **policy_kwargs)
        policy.to(cfg.device)
        pre, post = make_pre_post_processors(cfg, dataset_stats=dataset_meta.stats)
        self._processors.set(policy, (pre, post))
        return policy

    def load(
        self,
        path: str,
        dataset_meta: Any | None = None,
        *,
        device: str | None = None,
        resume: bool = False,
        rename_map: Mapping[str, str] | None = None,
        config_overrides: Mapping[str, Any] | None = None,
        verify: bool = True,
        key_map: Callable[[nn.Module], Callable[[list[str]], Iterable[tuple[str, str]]]] | None = None,
        revision: str | None = None,
        **kwargs: Any,
    ) -> nn.Module:
        """Load ``path`` (local folder or hub id) for fine-tuning, the way ``lerobot-train`` does.

        - ``cfg.device`` (``device``) reaches the policy config, and the preprocessor's ``device_processor``;
        - the dataset's features (keys renamed by ``rename_map``) become the policy's inputs/outputs;
        - the base's ``normalizer_processor`` and ``unnormalizer_processor`` get the dataset's statistics
          (keys renamed too: the normaliser runs after the rename step) and ``rename_observations_processor``
          the rename map, exactly the overrides ``lerobot-train`` passes to ``make_pre_post_processors``;
        - ``resume=True`` (``path`` is the run's own saved policy): its saved statistics are kept, only the
          device, features and rename map are overridden (``lerobot-train --resume`` does the same);
        - a checkpoint without saved processors gets fresh ones from its config and the dataset statistics;
        - ``verify``: the checkpoint's tensors must fill the model (:func:`verify_checkpoint_tensors`);
          ``key_map(policy)`` gives the name mapping for policies whose loader renames tensors.
        """
        require_package("lerobot", "lerobot")
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class

        cfg = PreTrainedConfig.from_pretrained(path, revision=revision)
        for k, v in dict(config_overrides or {}).items():
            setattr(cfg, k, v)
        if device is not None:
            cfg.device = str(device)
        if dataset_meta is not None:
            set_dataset_features(cfg, dataset_meta, rename_map)
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg, revision=revision, **kwargs)
        if verify:
            verify_checkpoint_tensors(policy, path, key_map=key_map(policy) if key_map else None, revision=revision)
        pre, post = finetune_processors(cfg, path, dataset_meta, resume=resume, rename_map=rename_map, revision=revision)
        self._processors.set(policy, (pre, post))
        return policy

    def processors(self, policy: nn.Module) -> tuple[Any, Any]:
        return self._processors.get(policy)

    # -- data -----------------------------------------------------------------------------------------
    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        """Which neighbouring frames the policy's training batch needs (action chunks, history)."""
        from lerobot.datasets.factory import resolve_delta_timestamps

        delta = resolve_delta_timestamps(policy.config, dataset_meta)
        if delta:
            delta = {k: v for k, v in delta.items() if not is_mask_key(k)}
        return delta or None

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        """The policy's own preprocessing (normalisation, tokenisation, device placement)."""
        pre, _ = self.processors(policy)
        batch = {k: v for k, v in batch.items() if not is_mask_key(k)}
        return pre(batch)

    # -- saving ---------------------------------------------------------------------------------------
    def save(self, policy: nn.Module, path: str | Path) -> None:
        """LeRobot's native layout: config + weights + processors, loadable without afp."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        policy.save_pretrained(path)
        pre, post = self.processors(policy)
        pre.save_pretrained(path)
        post.save_pretrained(path)


def finetune_processors(
    cfg: Any,
    path: str,
    dataset_meta: Any | None,
    *,
    resume: bool = False,
    rename_map: Mapping[str, str] | None = None,
    revision: str | None = None,
) -> tuple[Any, Any]:
    """A base checkpoint's processors for fine-tuning on ``dataset_meta``, with ``lerobot-train``'s overrides.

    The saved pipeline is kept, but its ``device_processor`` gets ``cfg.device``, the ``normalizer_processor``
    and ``unnormalizer_processor`` the dataset's statistics (not on ``resume``) and features, and the
    ``rename_observations_processor`` the rename map. A checkpoint without saved processors gets fresh ones
    from ``cfg`` and the dataset statistics. Any adapter whose loading is its own (e.g. FastWAM) calls this.
    """
    require_package("lerobot", "lerobot")
    from lerobot.policies.factory import make_pre_post_processors

    stats = renamed(dataset_meta.stats, rename_map) if dataset_meta is not None else None
    saved = saved_processor_steps(path, revision)
    if saved is None:
        pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
        if rename_map:
            step_of(pre, "rename_observations_processor").rename_map = dict(rename_map)
        return pre, post
    pre_over: dict[str, Any] = {
        "device_processor": {"device": str(cfg.device)},
        "normalizer_processor": {"features": {**cfg.input_features, **cfg.output_features},
                                 "norm_map": cfg.normalization_mapping},
        "rename_observations_processor": {"rename_map": dict(rename_map or {})},
    }
    post_over: dict[str, Any] = {
        "unnormalizer_processor": {"features": dict(cfg.output_features), "norm_map": cfg.normalization_mapping},
    }
    if stats is not None and not resume:
        pre_over["normalizer_processor"]["stats"] = stats
        post_over["unnormalizer_processor"]["stats"] = stats
    return make_pre_post_processors(
        cfg, pretrained_path=path, pretrained_revision=revision,
        preprocessor_overrides={k: v for k, v in pre_over.items() if k in saved[0]},
        postprocessor_overrides={k: v for k, v in post_over.items() if k in saved[1]},
    )


PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")


def saved_processor_steps(path: str | Path, revision: str | None = None) -> tuple[set[str], set[str]] | None:
    """Registry names of the steps in a checkpoint's saved pre- and postprocessor, or None when it has none.

    Overrides are passed only for steps that exist (LeRobot rejects an override that matches no step).
    """
    import json

    files = []
    for name in PROCESSOR_FILES:
        local = Path(path) / name
        if Path(path).is_dir():
            if not local.exists():
                return None
            files.append(local)
            continue
        try:
            from huggingface_hub import hf_hub_download

            files.append(Path(hf_hub_download(str(path), name, revision=revision)))
        except Exception:  # noqa: BLE001 - not on the hub / not cached offline: no saved processors to use
            return None
    out = []
    for file in files:
        steps = json.loads(file.read_text()).get("steps", [])
        out.append({s.get("registry_name") or s.get("class", "") for s in steps})
    return out[0], out[1]


def step_of(pipeline: Any, registry_name: str) -> Any:
    """The step of a LeRobot processor pipeline registered as ``registry_name`` (e.g. ``normalizer_processor``)."""
    for step in pipeline.steps:
        if getattr(type(step), "_registry_name", None) == registry_name:
            return step
    raise KeyError(f"the pipeline {getattr(pipeline, 'name', '')!r} has no {registry_name!r} step "
                   f"(steps: {[type(s).__name__ for s in pipeline.steps]})")


def load_native_policy(path: str | Path, device: str = "cpu") -> tuple[nn.Module, Any, Any]:
    """Load a policy saved by :meth:`LeRobotPolicyIO.save` with LeRobot alone (what inference does)."""
    require_package("lerobot", "lerobot")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    policy.eval()
    return policy, pre, post


def to_device(batch: Mapping[str, Any], device: torch.device | str) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


EMPTY_CAMERA_MARK = ".empty_camera_"


def config_flags(policy: nn.Module, *names: str) -> dict[str, bool]:
    """``{name: bool(policy.config.<name>)}``: the training switches a ``describe()`` reports in ``extra``."""
    cfg = unwrap_policy(policy).config
    return {n: bool(getattr(cfg, n)) for n in names}


#: Host attention kernels a :class:`SdpaHost` adapter can give the policies it builds or loads.
HOST_KERNELS = ("sdpa", "eager")


class HostAttentionError(UserError, ValueError):
    """An ``attention=`` option the adapter does not know."""


class SdpaHost:
    """For LeRobot VLAs that lerobot runs with eager attention: afp gives every policy the adapter builds or
    loads the kernel named by ``attention`` (``"sdpa"``, the default, or lerobot's ``"eager"``), the same for
    direct and AFP runs so their comparison is fair. Put it before :class:`LeRobotAdapter` in the bases and
    set ``sdpa_host`` to the function that switches a policy to SDPA."""

    host_label: str = "this policy"
    #: ``policy -> None``: switch a (unwrapped) policy's attention to SDPA.
    sdpa_host: Callable[[Any], Any]

    def __init__(self, layers: list[int] | None = None, *, attention: str = "sdpa") -> None:
        if attention not in HOST_KERNELS:
            raise HostAttentionError(f"attention={attention!r} is not a host kernel afp can give {self.host_label}; "
                                     f"use one of {HOST_KERNELS}")
        super().__init__(layers)  # type: ignore[call-arg]
        self.attention = attention

    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> Any:
        return self._host(super().build_policy(dataset_meta, overrides))  # type: ignore[misc]

    def load_policy(self, path: str, dataset_meta: Any | None = None, **options: Any) -> Any:
        return self._host(super().load_policy(path, dataset_meta, **options))  # type: ignore[misc]

    def _host(self, policy: Any) -> Any:
        if self.attention == "sdpa":
            self.sdpa_host(unwrap_policy(policy))
        return policy


class LeRobotAdapter(AdapterBase):
    """Protocol-v2 base for LeRobot policies; subclasses set ``name``/``policy_type`` and write the grid and capture.

    Options: ``build_policy(meta, {"device": ..., "tiny": ..., <config field>: ...})`` and
    ``load_policy(path, meta, device=..., resume=..., rename_map=..., config_overrides=...)``. The hooks
    :meth:`build_context`, :meth:`load_context`, :meth:`after_load` and :meth:`checkpoint_key_map` let a
    subclass turn afp-only options (``tiny``) into config fields and construction contexts.
    """

    name: str = ""
    policy_type: str = ""
    #: The policy's attribute holding its flow-matching model (``sample_noise``/``sample_time``), whose draws
    #: are made per sample under the trainer's seeds (:mod:`afp.kit.draws`); None: the policy draws none.
    flow_model: str | None = None

    def __init__(self, layers: list[int] | None = None) -> None:
        """``layers``: restrict a-bar to these layer indices (default: every layer whose attention is trained)."""
        require_package("lerobot", "lerobot")
        self.io = LeRobotPolicyIO(self.policy_type)
        self.layers = None if layers is None else [int(i) for i in layers]
        self.tiny_states: PolicyStates[Any] = PolicyStates("tiny build")

    # -- hooks for subclasses -------------------------------------------------------------------------
    def build_context(self, overrides: dict[str, Any]) -> tuple[dict[str, Any], ContextManager[Any], Any]:
        """``(config overrides, construction context, tiny state)`` from the build options (default: as given)."""
        return overrides, contextlib.nullcontext(), None

    def load_context(self, path: str) -> tuple[ContextManager[Any], Any]:
        """``(construction context, tiny state)`` for loading ``path`` (default: none)."""
        return contextlib.nullcontext(), None

    def tiny_build_context(
        self,
        overrides: dict[str, Any],
        spec_from: Callable[[Any], Any],
        config_overrides: Callable[[Any], Mapping[str, Any]],
        construction: Callable[[Any], ContextManager[Any]] | None = None,
    ) -> tuple[dict[str, Any], ContextManager[Any], Any]:
        """:meth:`build_context` for an adapter with an offline tiny build: pops the ``tiny`` option, turns it
        into sizes (``spec_from``), and returns their config fields (the caller's overrides win), the
        construction context (``construction(spec)``, none by default) and the sizes as the tiny state."""
        option = overrides.pop("tiny", None)
        if not option:
            return overrides, contextlib.nullcontext(), None
        spec = spec_from(option)
        ctx = construction(spec) if construction is not None else contextlib.nullcontext()
        return {**config_overrides(spec), **overrides}, ctx, spec

    def tiny_load_context(
        self, path: str, read_sizes: Callable[[str], Any], construction: Callable[[Any], ContextManager[Any]]
    ) -> tuple[ContextManager[Any], Any]:
        """:meth:`load_context` for a tiny build whose sizes are saved beside the checkpoint (``read_sizes``:
        None for a real-size one, which loads without a construction context; a hub id has no sizes)."""
        spec = read_sizes(path) if Path(path).is_dir() else None
        return (construction(spec) if spec is not None else contextlib.nullcontext()), spec

    def checkpoint_key_map(self, policy: nn.Module) -> Callable[[list[str]], Iterable[tuple[str, str]]] | None:
        """How the policy's loader renames checkpoint tensors (None: names are the state_dict's)."""
        return None

    def tiny_state(self, policy: nn.Module) -> Any:
        """The tiny build's sizes for ``policy`` (None: a real-size policy, or one this adapter did not make)."""
        return self.tiny_states.get(policy) if policy in self.tiny_states else None

    def is_tiny(self, policy: nn.Module) -> bool:
        """Whether ``policy`` is an offline tiny build (what ``describe`` reports)."""
        return self.tiny_state(policy) is not None

    # -- construction ---------------------------------------------------------------------------------
    def build_policy(self, dataset_meta: Any, overrides: Mapping[str, Any] | None = None) -> nn.Module:
        """A fresh policy for the dataset; ``overrides`` are config fields plus ``device`` and ``tiny``."""
        overrides = dict(overrides or {})
        device = overrides.pop("device", None)
        cfg_overrides, ctx, tiny = self.build_context(overrides)
        with ctx:
            policy = self.io.build(dataset_meta, cfg_overrides, device=device)
        self.tiny_states.set(policy, tiny)
        return policy

    def load_policy(self, path: str, dataset_meta: Any | None = None, **options: Any) -> nn.Module:
        """Load a pretrained policy for fine-tuning, as ``lerobot-train`` does (see :meth:`LeRobotPolicyIO.load`).

        ``device``: where the policy and the preprocessor put tensors; ``resume=True``: ``path`` is this run's
        own saved policy and its processors' statistics are kept; ``rename_map``: dataset key -> policy key.
        """
        ctx, tiny = self.load_context(path)
        with ctx:
            policy = self.io.load(path, dataset_meta, key_map=self.checkpoint_key_map, **options)
        self.tiny_states.set(policy, tiny)
        return policy

    def save_tiny_state(self, path: str, tiny: Any) -> None:
        """Write a tiny build's sizes beside its saved checkpoint (default: nothing; where the sizes are not
        recoverable from LeRobot's own files, write them so :meth:`load_context` can rebuild at that size)."""

    def save_policy(self, policy: nn.Module, path: str) -> None:
        """LeRobot's native layout (config, weights, processors); a tiny build also gets :meth:`save_tiny_state`."""
        self.io.save(unwrap_policy(policy), path)
        tiny = self.tiny_state(policy)
        if tiny is not None:
            self.save_tiny_state(path, tiny)

    # -- structure ------------------------------------------------------------------------------------
    def camera_keys(self, policy: nn.Module) -> list[str]:
        return [k for k in unwrap_policy(policy).config.image_features if EMPTY_CAMERA_MARK not in k]

    def present_cameras(self, policy: nn.Module, batch: Mapping[str, Any]) -> list[str]:
        """Cameras in the order the policy embeds them (config order, those present in the batch)."""
        keys = [k for k in self.camera_keys(policy) if k in batch]
        if not keys:
            raise ValueError(
                f"the batch has none of the policy's cameras {self.camera_keys(policy)} (batch keys: {sorted(batch)})"
            )
        return keys

    def delta_timestamps(self, policy: nn.Module, dataset_meta: Any) -> dict[str, list[float]] | None:
        return self.io.delta_timestamps(unwrap_policy(policy), dataset_meta)

    def preprocess(self, policy: nn.Module, batch: dict[str, Any]) -> dict[str, Any]:
        return self.io.preprocess(unwrap_policy(policy), batch)

    def policy_loss(self, policy: nn.Module, batch: Mapping[str, Any]) -> tuple[torch.Tensor, Mapping[str, Any]]:
        """The policy's own ``forward`` loss; afp's mask features are supervision, never policy inputs.

        A flow-matching policy's noise and time are drawn per sample under the trainer's seeds (when it opened
        them), so they do not depend on how the batch is split over processes or micro-batches.
        """
        inputs = {k: v for k, v in batch.items() if not is_mask_key(k)}
        with self.seeded_draws(policy):
            return policy.forward(inputs)

    def seeded_draws(self, policy: nn.Module) -> ContextManager[None]:
        """Per-sample seeded noise/time for ``flow_model`` (nothing for a policy without one)."""
        if self.flow_model is None:
            return contextlib.nullcontext()
        return seeded_sampling(getattr(unwrap_policy(policy), self.flow_model))

    def counted_layers(self, policy: nn.Module) -> list[int]:
        """Layer indices a-bar averages (subclasses: the layers whose attention is trained)."""
        raise NotImplementedError

    def tokens_per_side(self, policy: nn.Module) -> int:
        """Image tokens per side of each camera's square grid (subclasses with square grids write it)."""
        raise NotImplementedError

    def policy_facts(self, policy: nn.Module) -> dict[str, Any]:
        """The :class:`AdapterInfo` fields that need a built policy, for an adapter with square per-camera grids:
        ``tiny``, ``cameras``, ``tokens_per_camera``, ``trained_layers`` and ``trainable_parameters``."""
        policy = unwrap_policy(policy)
        side = self.tokens_per_side(policy)
        cams = self.camera_keys(policy)
        return {
            "tiny": self.is_tiny(policy),
            "cameras": cams,
            "tokens_per_camera": {c: f"{side}x{side}" for c in cams},
            "trained_layers": self.counted_layers(policy),
            "trainable_parameters": sum(p.numel() for _, p in self.trainable_parameters(policy)),
        }

    def select_layers(self, trained: list[int], what: str) -> list[int]:
        """``trained`` restricted to the adapter's ``layers`` option, with an error naming a layer not trained."""
        if self.layers is None:
            out = trained
        else:
            bad = sorted(set(self.layers) - set(trained))
            if bad:
                raise ValueError(f"layers {bad} have no trained {what}; trained layers are {trained}")
            out = [i for i in trained if i in set(self.layers)]
        return out

    def capture_layers(self, policy: nn.Module, what: str) -> list[int]:
        """:meth:`counted_layers`, refusing an empty set (a capture with nothing to record is a mistake)."""
        layers = self.counted_layers(policy)
        if not layers:
            raise ValueError(f"no {self.name} layer has trained {what}; nothing for AFP to ground "
                             "(unfreeze the action expert's attention)")
        return layers
