"""``afp demo``: the whole AFP loop on a simulated task, measured, in one command.

1. Scripted demonstrations with ground-truth relevance masks (``afp sim collect``): a small "labelled" set
   for the masker, the fine-tuning set, and held-out ID and OOD sets (same seeds, so the same layouts,
   the OOD ones with distractors) for the grounding diagnosis.
2. The mask predictor is trained briefly on the labelled set only and predicts the masks of the
   fine-tuning set, which it never saw; its quality there is scored against the ground truth. The AFP
   run trains on these predicted masks (``masks="gt"`` uses the ground truth instead, to compare).
3. The same small policy (the ACT adapter) is fine-tuned twice, same seed, same data order, same budget:
   direct (``afp.mode=off``, L_AFP only measured) and AFP + one-sided PCGrad. With several training seeds
   (``policy.seeds``), steps 3 and 4 run once per seed, into ``seed_<k>`` folders and ``_s<k>`` stages;
   data and masker are shared (they do not depend on the policy's seed).
4. Grounding diagnosis (Soft-IoU, EMD against ground-truth masks) on the held-out ID and OOD frames, and
   closed-loop rollouts of both saved policies in ID and OOD scenes (the same scene seeds for both).
5. One self-contained HTML report plus the JSON behind it (:mod:`afp.demo.report`; across seeds:
   :mod:`afp.demo.seeds`).
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np

from afp.constants import MASK_STORE_DIRNAME
from afp.demo.config import DataPlan, DemoConfig, MaskerPlan
from afp.demo.stages import DemoStateError, StageRunner

POLICIES = ("direct", "afp")
SETTINGS = ("id", "ood")


class DemoPaths:
    """Where each stage writes (all under one folder, so a report and its evidence travel together)."""

    def __init__(self, out: Path, diag_settings: tuple[str, ...] = SETTINGS, eval_settings: tuple[str, ...] = SETTINGS,
                 *, seed: int | None = None) -> None:
        """``seed``: one training seed of a several-seed demo; its runs, diagnosis, rollouts and run figures
        go to ``seed_<k>`` sub-folders (None: one seed, the layout without them)."""

        def per_seed(folder: Path) -> Path:
            return folder / f"seed_{seed}" if seed is not None else folder

        self.out = out
        self.seed = seed
        self.eval_settings = tuple(eval_settings)
        self.data = out / "data"
        self.masker_set = self.data / "masker_labelled"
        self.train_set = self.data / "train_id"
        self.diag = {s: self.data / f"heldout_{s}" for s in diag_settings}
        self.masker_run = out / "masker"
        self.predicted_masks = out / "masks_predicted"
        self.runs = {p: per_seed(out / "finetune") / p for p in POLICIES}
        self.diagnose = per_seed(out / "diagnose")
        self.evals = {(p, s): per_seed(out / "eval") / f"{p}_{s}" for p in POLICIES for s in eval_settings}
        self.figures = out / "figures"
        self.run_figures = per_seed(self.figures)  # the training curves and measures of this seed's runs

    def training_masks(self, masks: str) -> Path:
        """The mask store the fine-tunes train on (``DemoConfig.masks``): the masker's predictions or the ground truth."""
        return self.predicted_masks if masks == "predicted" else self.train_set / MASK_STORE_DIRNAME

    def for_seed(self, seed: int) -> "DemoPaths":
        """The same demo's paths for training seed ``seed`` of a several-seed run."""
        return DemoPaths(self.out, tuple(self.diag), self.eval_settings, seed=seed)


def collect_stage(d: DataPlan, out: Path, episodes: int, seed: int, setting: str,
                  parts: tuple[str, ...] = ()) -> dict[str, Any]:
    """Collect scripted episodes of ``d.task`` into ``out`` with a progress bar (a stage of the demo and the study)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from afp.sim.collect import CollectConfig, collect

    config = CollectConfig(d.task, episodes, setting, tuple(d.cameras), d.size, seed, parts=parts)
    with Progress(TextColumn("  {task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn()) as bar:
        job = bar.add_task(f"{d.task} {setting} seeds {seed}+", total=episodes, info="")
        report = collect(config, out, workers=d.workers, overwrite=True,
                         on_attempt=lambda s, ok, kept, failed: bar.update(job, completed=kept, info=f"expert failures {failed}"))
    return {"path": str(out), "episodes": report.episodes, "frames": report.frames, "failures": report.failures,
            "kept_seeds": report.kept_seeds, "failed_seeds": report.failed_seeds, "setting": setting,
            "instruction": report.instruction}


def masker_train_stage(m: MaskerPlan, size: int, labelled: Path, run: Path) -> dict[str, Any]:
    """Train the mask predictor on the ``labelled`` episodes into ``run`` (a stage of the demo and the study;
    resumes from the last checkpoint there)."""
    from afp.masker.config import load_train_config
    from afp.masker.train import train

    tc = load_train_config(
        None, [],
        preset=m.preset, out_dir=str(run), seed=m.seed, epochs=10_000, max_steps=m.max_steps,
        batch_size=m.batch_size, lr=m.lr, lr_drop_epochs=[], save_every=10_000, val_every=10_000,
        keep_checkpoints=1, log_every=5,
        model={"num_frames": m.num_frames, "text_encoder": m.text_encoder},
        data={"root": str(labelled), "short_side": size, "crop": False, "val_fraction": 0.25,
              "clips_per_episode": 8, "speed_min": 1.0, "speed_max": 3.0},
    )  # fmt: skip
    from afp.masker.checkpoint import latest_checkpoint

    # Not `checkpoints/` existing: a kill inside the first save leaves only a temporary there.
    if run.exists() and latest_checkpoint(run) is None:
        shutil.rmtree(run)
    resume = latest_checkpoint(run) is not None
    result = train(tc, resume=resume)
    val = result.val or {}
    return {"checkpoint": str(result.checkpoint), "steps": result.steps, "backbone": result.weights_source,
            "val_soft_iou": val.get("soft_iou"), "val_mae": val.get("mae"),
            "curves": str(run / "curves.png")}


def predict_stage(checkpoint: str, dataset: Path, store: Path) -> dict[str, Any]:
    """Predict ``dataset``'s masks into ``store`` and score them against its ground truth (a stage of the
    demo and the study; a resumed prediction keeps the episodes already written)."""
    from afp.masker.predict import predict_dataset, verify_store

    res = predict_dataset(checkpoint, dataset, out=store, overwrite=False)
    # The store's frames, not this invocation's: a resumed prediction skips the episodes already written.
    # Verified before it is scored, so a store that does not match its dataset is never reported.
    frames = verify_store(store, dataset).frames
    quality = mask_quality(store, dataset / MASK_STORE_DIRNAME)
    return {"store": str(store), "frames": frames, "frames_per_second": res.frames_per_second,
            "quality_vs_ground_truth": quality}


def mask_quality(predicted: Path, truth: Path) -> dict[str, Any]:
    """Soft-IoU and mean absolute error of predicted vs ground-truth masks: the mean over episodes of each
    episode's mean over its camera frames, with a 95% t-interval over episodes (an episode's frames are not
    independent, so frames are never the unit the interval resamples)."""

    from afp.diagnose.stats import mean_ci
    from afp.mask_store import MaskStore
    from afp.metrics import soft_iou

    pred, gt = MaskStore(predicted), MaskStore(truth)
    ious, maes, frames = [], [], 0
    for ep in gt.episodes():
        want, have = gt.read_episode(ep), pred.read_episode(ep)
        ep_iou, ep_mae = [], []
        for cam, y in want.items():
            x = have[cam].float().flatten(1)
            y = y.float().flatten(1)
            ep_iou += soft_iou(x, y, rescale="none").tolist()
            ep_mae += (x - y).abs().mean(1).tolist()
        frames += len(ep_iou)
        ious.append(float(np.mean(ep_iou)))
        maes.append(float(np.mean(ep_mae)))
    return {"soft_iou": mean_ci(ious), "mae": mean_ci(maes), "frames": frames, "episodes": len(ious),
            "unit": "episode (mean over its camera frames); frames counts camera frames",
            "note": "masker never saw these episodes; ground truth from MuJoCo segmentation"}


def _afp_settings(cfg: DemoConfig, which: str) -> dict[str, Any]:
    p = cfg.policy
    return {"lam": p.lam, "mode": p.mode} if which == "afp" else {"lam": 0.0, "mode": "off", "monitor": True}


class NeedsDeviceError(DemoStateError):
    """A fine-tune stage is configured for CUDA and this machine has none: the stages before it are saved,
    and the fine-tunes are handed to a device machine (:mod:`afp.demo.gpu`)."""


def finetune_config(cfg: DemoConfig, paths: DemoPaths, which: str, masks: str, *, seed: int | None = None,
                    device: str | None = None, save_every: int | None = None) -> Any:
    """The :class:`~afp.config.FinetuneConfig` of the demo's ``which`` run (``device``: run it elsewhere than
    ``cfg.policy.device``, as the device hand-off's CPU check does; ``save_every``: another checkpoint period,
    as the device run takes, whose checkpoints would never come back)."""
    from afp.config import FinetuneConfig

    p = cfg.policy
    return FinetuneConfig(
        adapter=p.adapter, dataset=str(paths.train_set), masks=masks, policy=dict(p.overrides), output_dir=paths.runs[which],
        steps=p.steps, batch_size=p.batch_size, seed=p.seed if seed is None else seed, log_every=p.log_every,
        save_every=save_every or max(p.log_every, p.steps // 4), keep_checkpoints=1, optim={"lr": p.lr}, afp=_afp_settings(cfg, which),
        device=device or p.device, num_workers=p.num_workers,
    )  # fmt: skip


def finetune_stage(cfg: DemoConfig, paths: DemoPaths, which: str, masks: str, *, seed: int | None = None,
                   device: str | None = None, save_every: int | None = None) -> dict[str, Any]:
    """Fine-tune ``which`` into ``paths.runs[which]`` with training seed ``seed`` (None: ``cfg.policy.seed``)
    (a stage of the demo, and what the device hand-off runs there)."""
    from afp.trainer import finetune

    fc = finetune_config(cfg, paths, which, masks, seed=seed, device=device, save_every=save_every)
    if fc.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise NeedsDeviceError(
                f"the {cfg.preset} preset fine-tunes on {fc.device} and this machine has no CUDA device; the stages "
                f"before it are saved in {paths.out}. Hand the fine-tunes to a device machine: python scripts/gpu_demo.py "
                f"pack {paths.out} (it prints the device calls), then rerun this command")
    seed, out, afp = fc.seed, fc.output_dir, _afp_settings(cfg, which)
    from afp.checkpoint import has_checkpoints

    resume = has_checkpoints(out)  # not just the folder: a kill during the first save leaves only a temporary
    res = finetune(fc, resume=resume, log=lambda m: print(f"  {m}"))
    if res.interrupted or res.policy_dir is None:
        raise KeyboardInterrupt  # the trainer saved a checkpoint; rerunning the demo resumes from it
    summary = json.loads((out / "summary.json").read_text())
    return {"policy": str(res.policy_dir), "log": str(out / "log.jsonl"), "curves": str(out / "curves.png"),
            "steps": res.steps_done, "projections": res.projections,
            "projection_rate": summary.get("projection_rate"), "first": res.first, "last": res.last,
            "afp": afp, "masks": masks, "seed": seed}


def _diagnose_stage(cfg: DemoConfig, paths: DemoPaths, policies: dict[str, str]) -> dict[str, Any]:
    from afp.diagnose.run import diagnose

    report = diagnose(cfg.policy.adapter, policies, {s: str(p) for s, p in paths.diag.items()}, paths.diagnose,
                      masks="auto", frames=cfg.eval.diag_frames, seed=0, log=lambda m: print(f"  {m}"))
    return {"report": str(paths.diagnose / "report.json"), "overlays": str(paths.diagnose / "overlays.png"),
            "results": report["results"], "gaps": report["gaps"], "metrics": report["metrics"]}


def _eval_stage(cfg: DemoConfig, paths: DemoPaths, which: str, setting: str, policy_dir: str) -> dict[str, Any]:
    from afp.sim.evaluate import evaluate_policy

    out = paths.evals[(which, setting)]
    # data.workers simulation processes roll out too; the per-episode results do not depend on it.
    def show(r: Any) -> None:
        print(f"  {which} {setting} episode {r.episode} (seed {r.seed}): {'success' if r.success else 'fail'} in {r.steps} steps")

    rep = evaluate_policy(policy_dir, cfg.data.task, setting, cfg.eval.episodes, cfg.eval.seed, out, policy_label=which,
                          adapter=cfg.policy.adapter, device="cpu", workers=cfg.data.workers, horizon=cfg.eval.horizon,
                          overrides=cfg.eval.policy_overrides, on_rollout=show)
    d = asdict(rep)
    d["out"] = str(out)
    return d


def machine_facts() -> dict[str, Any]:
    import os

    import torch

    return {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "cuda": torch.cuda.is_available()}


def _seed_tag(seed: int, several: bool) -> str:
    return f"_s{seed}" if several else ""


def finetune_stages(cfg: DemoConfig) -> list[dict[str, Any]]:
    """The fine-tune stages of ``cfg``'s demo, in order: name, title, policy, seed and run folder relative to
    the demo folder (what the device hand-off runs elsewhere and records back)."""
    seeds = cfg.policy.training_seeds()
    several = len(seeds) > 1
    rel = DemoPaths(Path())
    stages = []
    for k in seeds:
        runs = (rel.for_seed(k) if several else rel).runs
        for p in POLICIES:
            stages.append({"name": f"finetune_{p}{_seed_tag(k, several)}", "policy": p, "seed": k, "several": several,
                           "title": f"fine-tune ACT {p} ({cfg.policy.steps} steps{f', seed {k}' if several else ''})",
                           "run": runs[p].as_posix(), "log": (runs[p] / "log.jsonl").as_posix()})
    return stages


def stage_names(cfg: DemoConfig) -> list[str]:
    """Every stage of ``cfg``'s demo, in the order it runs: shared data and masker, then per training seed
    both fine-tunes, the diagnosis and the rollouts (suffixed ``_s<k>`` only when there are several seeds)."""
    diag_settings, eval_settings = cfg.diagnosis_settings(), list(dict.fromkeys(cfg.eval.settings))
    names = ["collect_masker", "collect_train", *(f"collect_heldout_{s}" for s in diag_settings)]
    if cfg.masks == "predicted":
        names += ["masker_train", "masks_predict"]
    seeds = cfg.policy.training_seeds()
    for k in seeds:
        tag = _seed_tag(k, len(seeds) > 1)
        names += [f"finetune_{p}{tag}" for p in POLICIES] + [f"diagnose{tag}"]
        names += [f"eval_{p}_{s}{tag}" for p in POLICIES for s in eval_settings]
    return names


def run_demo(cfg: DemoConfig, out: Path, *, fresh: bool = False, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) every stage, then write ``report.html`` and ``report.json`` into ``out``."""
    from afp.atomic import atomic_write_text, storage_errors
    from afp.demo.report import build_report

    if out.exists() and not out.is_dir():
        raise DemoStateError(f"--out {out} is a file, not a folder; choose another --out")
    with storage_errors(out, "create the demo folder"):
        if fresh and out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
    diag_settings, eval_settings = tuple(cfg.diagnosis_settings()), tuple(dict.fromkeys(cfg.eval.settings))
    paths = DemoPaths(out, diag_settings, eval_settings)
    use_masker = cfg.masks == "predicted"
    runner = StageRunner(out, cfg.fingerprint(), len(stage_names(cfg)), log=log)  # refuses another demo's folder first
    atomic_write_text(out / "demo_config.json", json.dumps(cfg.model_dump(mode="json"), indent=2))
    t_start = time.perf_counter()
    d = cfg.data
    collected = {
        "masker": runner.run("collect_masker", f"collect {d.masker_episodes} labelled ID episodes for the masker",
                             lambda: collect_stage(cfg.data, paths.masker_set, d.masker_episodes, d.masker_seed, "id")),
        "train": runner.run("collect_train", f"collect {d.train_episodes} ID demonstrations for fine-tuning",
                            lambda: collect_stage(cfg.data, paths.train_set, d.train_episodes, d.train_seed, "id")),
    }
    for s in diag_settings:
        collected[f"heldout_{s}"] = runner.run(
            f"collect_heldout_{s}", f"collect {d.diag_episodes} held-out {s.upper()} episodes for the diagnosis",
            lambda s=s: collect_stage(cfg.data, paths.diag[s], d.diag_episodes, d.diag_seed, s, parts=("all",)))
    masker: dict[str, Any] = {}
    if use_masker:
        masker["train"] = runner.run("masker_train", f"train the mask predictor ({cfg.masker.max_steps} steps)",
                                     lambda: masker_train_stage(cfg.masker, d.size, paths.masker_set, paths.masker_run))
        masker["predict"] = runner.run("masks_predict", "predict the fine-tuning set's masks",
                                       lambda: predict_stage(masker["train"]["checkpoint"], paths.train_set, paths.predicted_masks))
    masks = str(paths.training_masks(cfg.masks))
    seeds = cfg.policy.training_seeds()
    several = len(seeds) > 1
    fine_tunes = finetune_stages(cfg)
    per_seed: dict[str, dict[str, Any]] = {}
    for k in seeds:
        sp = paths.for_seed(k) if several else paths
        tag, note = _seed_tag(k, several), (f", seed {k}" if several else "")
        runs = {r["policy"]: runner.run(r["name"], r["title"],
                                        lambda p=r["policy"], sp=sp, k=k: finetune_stage(cfg, sp, p, masks, seed=k))
                for r in fine_tunes if r["seed"] == k}
        policies = {p: runs[p]["policy"] for p in POLICIES}
        diag = runner.run(f"diagnose{tag}",
                          f"grounding and open-loop diagnosis on held-out {', '.join(diag_settings)} frames{note}",
                          lambda sp=sp, policies=policies: _diagnose_stage(cfg, sp, policies))
        evals = {p: {s: runner.run(f"eval_{p}_{s}{tag}", f"roll out {p} in {s.upper()} ({cfg.eval.episodes} episodes{note})",
                                   lambda p=p, s=s, sp=sp, policies=policies: _eval_stage(cfg, sp, p, s, policies[p]))
                     for s in eval_settings}
                 for p in POLICIES}
        per_seed[str(k)] = {"finetune": runs, "diagnose": diag, "eval": evals}
    result: dict[str, Any] = {
        "config": cfg.model_dump(mode="json"), "fingerprint": cfg.fingerprint(), "machine": machine_facts(),
        "collected": collected, "masker": masker, "masks_used": masks,
    }
    if several:
        result["per_seed"] = per_seed  # keyed by the seed as a string (JSON keys); the report adds the rest
    else:
        result.update(per_seed[str(seeds[0])])
    result["stages"] = runner.wall_times()
    result["wall_seconds_this_invocation"] = time.perf_counter() - t_start
    # Stages run elsewhere (the gpu preset's fine-tunes, in parallel on a device) are not this machine's time.
    result["stages_total_seconds"] = float(np.sum([s["seconds"] for s in result["stages"] if not s.get("where")]))
    elsewhere = [s["seconds"] for s in result["stages"] if s.get("where")]
    if elsewhere:
        result["device_stages_seconds"] = float(np.sum(elsewhere))
    return build_report(result, paths)
