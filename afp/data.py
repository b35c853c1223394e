"""LeRobot v3 datasets with per-frame relevance masks, and deterministic batches for exact resume.

Masks come from a dataset feature (``observation.afp_mask.<camera>``) or a separate mask store keyed by
(episode, frame, camera). Batches are a pure function of (seed, step), so resuming at step ``k`` sees
exactly the batches an uninterrupted run would have seen, with or without worker processes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from afp.constants import MASK_STORE_DIRNAME, camera_short_name, mask_feature_key
from afp.errors import UserError
from afp.extras import require_package
from afp.mask_store import MaskStore, MaskStoreError


class DatasetError(UserError, RuntimeError):
    """The dataset (or its masks) cannot be used as asked; the message says why."""


def _brief(e: BaseException) -> str:
    """A library's exception as one short line for a message."""
    return f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"


def _repo_and_root(dataset: str) -> tuple[str, Path | None]:
    path = Path(dataset).expanduser()
    if path.exists():
        if not (path / "meta" / "info.json").exists():
            raise DatasetError(f"{path} exists but is not a LeRobot v3 dataset (no meta/info.json)")
        return f"local/{path.name}", path
    if "/" in dataset and not dataset.startswith((".", "/")):
        return dataset, None  # a hub id; LeRobot fetches it when a hub is reachable
    raise DatasetError(f"dataset {dataset!r} not found: give a local LeRobot v3 folder or a hub id 'user/name'")


def load_metadata(dataset: str) -> Any:
    """``LeRobotDatasetMetadata`` for a local folder or a hub id."""
    require_package("lerobot", "lerobot")
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    repo_id, root = _repo_and_root(dataset)
    try:
        return LeRobotDatasetMetadata(repo_id, root=root)
    except Exception as e:  # noqa: BLE001 - surface a user-level message
        raise DatasetError(f"could not read dataset metadata of {dataset!r} ({_brief(e)}); a file under meta/ may be "
                           "truncated or corrupt: re-download or re-create the dataset") from e


def resolve_mask_source(dataset: str, masks: str | None, cameras: Sequence[str], features: dict) -> MaskStore | str | None:
    """Where masks come from: a MaskStore, the string ``"feature"``, or ``None`` (no masks).

    ``masks`` is a store path, ``"feature"``, ``"none"``, or ``"auto"``/None (the dataset's own
    ``afp_masks`` store if present, else mask features if present, else none).
    """
    shorts = [camera_short_name(c) for c in cameras]
    has_features = all(mask_feature_key(c) in features for c in shorts)
    if masks == "none":
        return None
    if masks in (None, "auto"):
        root = Path(dataset)
        if (root / MASK_STORE_DIRNAME / "index.json").exists():
            masks = str(root / MASK_STORE_DIRNAME)
        elif has_features:
            return "feature"
        else:
            return None
    if masks == "feature":
        if not has_features:
            missing = [mask_feature_key(c) for c in shorts if mask_feature_key(c) not in features]
            raise DatasetError(f"dataset has no mask features {missing}; give --masks STORE or add the features")
        return "feature"
    try:
        store = MaskStore(masks)
    except MaskStoreError as e:
        raise DatasetError(str(e)) from e
    missing = [c for c in shorts if c not in store.cameras]
    if missing:
        raise DatasetError(f"mask store {masks} has no masks for cameras {missing} (has {sorted(store.cameras)})")
    return store


class MaskedLeRobotDataset(Dataset):
    """A ``LeRobotDataset`` whose samples also carry ``observation.afp_mask.<camera>`` ``[1, H, W]``."""

    def __init__(
        self,
        dataset: str,
        *,
        cameras: Sequence[str],
        delta_timestamps: dict[str, list[float]] | None = None,
        masks: str | None = "auto",
        require_masks: bool = True,
        episodes: list[int] | None = None,
        video_backend: str = "pyav",
    ) -> None:
        require_package("lerobot", "lerobot")
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        repo_id, root = _repo_and_root(dataset)
        try:
            self.base = LeRobotDataset(repo_id, root=root, delta_timestamps=delta_timestamps, episodes=episodes,
                                       video_backend=video_backend)
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"could not open dataset {dataset!r} ({_brief(e)}); a parquet or video file may be "
                               "truncated or corrupt: re-download or re-create the dataset") from e
        self.cameras = [camera_short_name(c) for c in cameras]
        have = list(self.base.meta.camera_keys)
        absent = [c for c in cameras if c not in have]
        if absent:
            raise DatasetError(
                f"dataset {dataset!r} has no camera {', '.join(absent)} (it has {have or 'no cameras'}); the policy "
                "reads these cameras: choose a dataset recorded with them, or configure the policy's cameras to match")
        self.source = resolve_mask_source(dataset, masks, cameras, self.base.meta.features)
        if isinstance(self.source, MaskStore):
            try:
                lengths = self._episode_lengths(episodes)
                self.source.check_matches(lengths, cameras)
                self._check_mask_sizes(self.source, lengths)
            except MaskStoreError as e:
                raise DatasetError(str(e)) from e
        if self.source is None and require_masks:
            raise DatasetError(
                f"AFP needs relevance masks but dataset {dataset!r} has neither an '{MASK_STORE_DIRNAME}' store "
                f"nor mask features for cameras {self.cameras}. Give --masks STORE (e.g. from `afp masks predict`), "
                "or train without AFP (--set afp.mode=off)."
            )
        if len(self.base) == 0:
            raise DatasetError(f"dataset {dataset!r} has no frames")

    def _check_mask_sizes(self, store: MaskStore, lengths: dict[int, int]) -> None:
        """Every episode file's masks have the size the store's index gives their camera (headers only).

        A file written by another tool at another size would otherwise be stretched onto the image silently.
        """
        for ep in lengths:
            shapes = store.episode_shapes(ep)
            for cam in self.cameras:
                want = tuple(store.cameras[cam])
                have = tuple(shapes[cam][1:])
                if have != want:
                    raise DatasetError(
                        f"mask store {store.root}: episode {ep} camera {cam!r} holds {have[0]}x{have[1]} masks but "
                        f"the store's index gives that camera size {want[0]}x{want[1]}; the file was written by "
                        "another tool or for another dataset: rewrite it (afp masks predict --overwrite)")

    def _episode_lengths(self, episodes: list[int] | None) -> dict[int, int]:
        """``{episode_index: frames}`` of the episodes this dataset serves (all, or the ``episodes`` asked for)."""
        rows = self.base.meta.episodes
        lengths = {int(ep): int(n) for ep, n in zip(rows["episode_index"], rows["length"])}
        return {ep: n for ep, n in lengths.items() if episodes is None or ep in set(episodes)}

    @property
    def meta(self) -> Any:
        return self.base.meta

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        item = self.base[idx]
        if isinstance(self.source, MaskStore):
            ep, frame = int(item["episode_index"]), int(item["frame_index"])
            for cam in self.cameras:
                item[mask_feature_key(cam)] = self.source.get(ep, frame, cam).unsqueeze(0)
        elif self.source == "feature":
            for cam in self.cameras:
                m = item[mask_feature_key(cam)]
                if m.dim() == 4:  # observation history stacked by delta timestamps: use the current frame
                    m = m[-1]
                item[mask_feature_key(cam)] = m
        return item


def batch_indices(step: int, batch_size: int, n: int, seed: int) -> list[int]:
    """Sample indices of training step ``step``: epochs of seeded permutations, read in order."""
    if n <= 0:
        raise DatasetError("the dataset has no frames: collect or choose a dataset with episodes")
    start = step * batch_size
    out: list[int] = []
    epoch, pos = divmod(start, n)
    perm = None
    while len(out) < batch_size:
        if perm is None:
            g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
            perm = torch.randperm(n, generator=g).tolist()
        take = perm[pos : pos + batch_size - len(out)]
        out.extend(take)
        pos += len(take)
        if pos >= n:
            epoch, pos, perm = epoch + 1, 0, None
    return out


class StepBatches(Dataset):
    """Item ``k`` is the collated batch of training step ``first_step + k`` (for ``DataLoader(batch_size=None)``)."""

    def __init__(self, dataset: Dataset, *, batch_size: int, seed: int, first_step: int, last_step: int) -> None:
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.first_step, self.last_step = first_step, last_step

    def __len__(self) -> int:
        return max(0, self.last_step - self.first_step)

    def __getitem__(self, k: int) -> dict[str, Any]:
        idx = batch_indices(self.first_step + k, self.batch_size, len(self.dataset), self.seed)  # type: ignore[arg-type]
        return default_collate([self.dataset[i] for i in idx])


def shard_bounds(n: int, world: int, rank: int) -> tuple[int, int]:
    """``[lo, hi)`` of rank ``rank``'s contiguous share of ``n`` items (sizes differ by at most one)."""
    return n * rank // world, n * (rank + 1) // world


def step_shards(step: int, batch_size: int, n: int, seed: int, *, accum: int = 1, rank: int = 0,
                world: int = 1) -> list[list[int]]:
    """This rank's sample indices for each of the ``accum`` micro-batches of training step ``step``.

    The step's global batch is ``batch_indices(step, batch_size * accum, ...)``, the same whatever the world
    size; micro-batch ``m`` is its ``m``-th run of ``batch_size`` samples, and each rank takes a contiguous,
    disjoint share of every micro-batch. So ``accum=K`` sees exactly the samples of a ``K``-times larger
    batch, and the union over ranks is the single-process batch.
    """
    if batch_size < world:
        raise DatasetError(f"batch size {batch_size} is smaller than the {world} processes: every rank needs at "
                           f"least one sample per micro-batch; use --batch-size >= {world}")
    full = batch_indices(step, batch_size * accum, n, seed)
    out = []
    for m in range(accum):
        lo, hi = shard_bounds(batch_size, world, rank)
        out.append(full[m * batch_size + lo : m * batch_size + hi])
    return out


#: Key of a micro-batch's per-sample seeds (a list of ints), added by :class:`ShardedStepBatches`.
SAMPLE_SEEDS_KEY = "afp.sample_seeds"


def sample_seed(seed: int, step: int, position: int) -> int:
    """The seed of the sample at ``position`` of step ``step``'s global batch (in [0, 2**63))."""
    state = np.random.SeedSequence([seed & (2**64 - 1), step, position, 0x5EED]).generate_state(1, np.uint64)[0]
    return int(state) >> 1


class ShardedStepBatches(StepBatches):
    """Item ``k``: this rank's micro-batches of step ``first_step + k``, ``{"indices": [[...]], "micro": [batch]}``.

    Indices are a pure function of (seed, step, batch size, accum, rank, world), so a resume at step ``k``
    sees what an uninterrupted run would have seen.
    """

    def __init__(self, dataset: Dataset, *, batch_size: int, seed: int, first_step: int, last_step: int,
                 accum: int = 1, rank: int = 0, world: int = 1) -> None:
        super().__init__(dataset, batch_size=batch_size, seed=seed, first_step=first_step, last_step=last_step)
        self.accum, self.rank, self.world = accum, rank, world

    def __getitem__(self, k: int) -> dict[str, Any]:  # type: ignore[override]
        step = self.first_step + k
        shards = step_shards(step, self.batch_size, len(self.dataset), self.seed,  # type: ignore[arg-type]
                             accum=self.accum, rank=self.rank, world=self.world)
        micro = []
        lo, _ = shard_bounds(self.batch_size, self.world, self.rank)
        for m, idx in enumerate(shards):
            batch = default_collate([self.dataset[i] for i in idx])
            # Per-sample seeds by position in the step's global batch (see afp.kit.draws): the same whatever
            # the world size or accumulation; the trainer takes them out before the policy sees the batch.
            batch[SAMPLE_SEEDS_KEY] = [sample_seed(self.seed, step, m * self.batch_size + lo + j) for j in range(len(idx))]
            micro.append(batch)
        return {"indices": shards, "micro": micro}

