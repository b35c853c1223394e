"""``afp study``: every arm of :class:`afp.study.config.StudyConfig`, resumable, then one report.

1. Collect the fine-tuning set (with part masks when an arm needs them) and the held-out sets, as the
   demo does (same seeds, so the same layouts in every setting).
2. Derive the mask stores the arms use (:mod:`afp.study.masks`); for a ``predicted`` arm, collect the
   labelled set, train the mask predictor and predict the fine-tuning set's masks, as the demo does;
   estimate attention sinks from the direct arm when an arm is sink-aware (:mod:`afp.study.sinks`).
3. Per arm: fine-tune in segments of ``eval.eval_every`` steps (each segment resumes the last, so the
   run is one run), keep the policy saved at every segment end, and diagnose it open-loop on the held-out
   sets (convergence); roll out the final policy when ``eval.episodes > 0``.
4. ``report.json`` and ``report.html`` (:mod:`afp.study.report`).

Every step is a stage of :class:`afp.demo.stages.StageRunner`: rerunning the same command reuses what
finished, an interrupted fine-tune resumes from its last checkpoint, another config in the folder is refused.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

from afp.constants import MASK_STORE_DIRNAME
from afp.demo.pipeline import collect_stage, machine_facts, masker_train_stage, predict_stage
from afp.demo.stages import StageRunner
from afp.study.config import ArmSpec, StudyConfig


class StudyPaths:
    def __init__(self, out: Path, settings: list[str]) -> None:
        self.out = out
        self.train = out / "data" / "train_id"
        self.diag = {s: out / "data" / f"heldout_{s}" for s in settings}
        self.masks = out / "masks"
        self.arms = out / "arms"
        self.figures = out / "figures"

    def arm(self, name: str) -> Path:
        return self.arms / name


def checkpoints(cfg: StudyConfig) -> list[int]:
    """The steps at which each arm's policy is saved and evaluated (always ending at ``policy.steps``)."""
    every, total = cfg.eval.eval_every, cfg.policy.steps
    ks = list(range(every, total, every))
    return ks + [total]


def _train_set(paths: StudyPaths, arm: ArmSpec) -> Path:
    return paths.out / "data" / f"train_paste_{arm.paste:g}" if arm.paste > 0 else paths.train


def _mask_path(cfg: StudyConfig, paths: StudyPaths, arm: ArmSpec) -> str:
    return str(_train_set(paths, arm) / MASK_STORE_DIRNAME) if arm.masks == "gt" else str(paths.masks / arm.masks)


def _afp_block(cfg: StudyConfig, arm: ArmSpec, sinks: list[int]) -> dict[str, Any]:
    if arm.mode == "off":
        return {"lam": 0.0, "mode": "off", "monitor": True}
    return {"lam": cfg.policy.lam if arm.lam is None else arm.lam, "mode": arm.mode,
            "detach_normaliser": arm.detach_normaliser, "exclude_tokens": sinks if arm.sink_aware else []}


def _train_segment(cfg: StudyConfig, paths: StudyPaths, arm: ArmSpec, step: int, sinks: list[int]) -> dict[str, Any]:
    from afp.config import FinetuneConfig
    from afp.trainer import finetune

    p = cfg.policy
    run = paths.arm(arm.name) / "run"
    afp = _afp_block(cfg, arm, sinks)
    fc = FinetuneConfig(
        adapter=p.adapter, dataset=str(_train_set(paths, arm)), masks=_mask_path(cfg, paths, arm), policy=dict(p.overrides),
        output_dir=run, steps=step, batch_size=p.batch_size, seed=p.seed, log_every=p.log_every,
        save_every=cfg.eval.eval_every, keep_checkpoints=1, optim={"lr": p.lr}, afp=afp,
    )  # fmt: skip
    res = finetune(fc, resume=(run / "checkpoints").exists(), progress=False, log=lambda m: print(f"  {m}"))
    if res.interrupted or res.policy_dir is None:
        raise KeyboardInterrupt  # the trainer saved a checkpoint; rerunning the study resumes from it
    keep = paths.arm(arm.name) / "policies" / f"step_{step:07d}"
    if keep.exists():
        shutil.rmtree(keep)
    shutil.copytree(res.policy_dir, keep)
    summary = json.loads((run / "summary.json").read_text())
    return {"policy": str(keep), "steps": res.steps_done, "last": res.last, "projection_rate": summary.get("projection_rate"),
            "log": str(run / "log.jsonl"), "afp": afp, "masks": fc.masks}


def _evaluate(cfg: StudyConfig, paths: StudyPaths, arm: ArmSpec, step: int, policy: str) -> dict[str, Any]:
    from afp.diagnose.run import diagnose

    out = paths.arm(arm.name) / f"diagnose_step_{step:07d}"
    rep = diagnose(cfg.policy.adapter, {arm.name: policy}, {s: str(p) for s, p in paths.diag.items()}, out, masks="auto",
                   frames=cfg.eval.diag_frames, seed=0, n_examples=0, log=lambda m: print(f"  {m}"))
    return {"step": step, "results": rep["results"][arm.name], "gaps": rep["gaps"].get(arm.name, {})}


def _rollout(cfg: StudyConfig, paths: StudyPaths, arm: ArmSpec, setting: str, policy: str,
             step: int | None = None) -> dict[str, Any]:
    """Roll out ``policy``: the final one (``step`` None, ``eval.episodes``) or an earlier checkpoint of a curve
    arm (``eval.curve_episodes``); both start at scene seed ``eval.seed``, so the curve's points share scenes."""
    from afp.sim.evaluate import evaluate_policy

    out = paths.arm(arm.name) / (f"eval_{setting}" if step is None else f"curve_step_{step:07d}_{setting}")
    episodes = cfg.eval.episodes if step is None else cfg.eval.curve_episodes
    rep = evaluate_policy(policy, cfg.data.task, setting, episodes, cfg.eval.seed, out, policy_label=arm.name,
                          adapter=cfg.policy.adapter, device="cpu", workers=cfg.data.workers, horizon=cfg.eval.horizon)
    d = asdict(rep)
    d["out"] = str(out)
    return d


def success_curve(curves: dict[str, list[dict[str, Any]]], final: dict[str, dict[str, Any]], last_step: int,
                  episodes: int) -> dict[str, list[dict[str, Any]]]:
    """Per setting, success against step: each checkpoint's curve rollouts, and for the last step (when it has
    none of its own) the final policy's first ``episodes`` rollouts (the same scene seeds); Wilson intervals."""
    from afp.diagnose.stats import wilson_interval

    out: dict[str, list[dict[str, Any]]] = {}
    for s, points in curves.items():
        rows = [{"step": p["step"], "successes": p["successes"], "episodes": p["episodes"]} for p in points]
        if s in final and last_step not in {r["step"] for r in rows}:
            oks = [bool(r["success"]) for r in sorted(final[s]["rollouts"], key=lambda r: r["episode"])[:episodes]]
            rows.append({"step": last_step, "successes": sum(oks), "episodes": len(oks)})
        for r in rows:
            r["success_rate"] = r["successes"] / r["episodes"]
            r["wilson95"] = list(wilson_interval(r["successes"], r["episodes"]))
        out[s] = rows
    return out


def _sinks(cfg: StudyConfig, paths: StudyPaths, direct_policy: str) -> dict[str, Any]:
    from afp.data import load_metadata
    from afp.plugins import get_adapter
    from afp.study.sinks import blank_attention, sink_tokens

    adapter = get_adapter(cfg.policy.adapter)
    policy = adapter.load_policy(direct_policy, load_metadata(str(paths.train)))
    att = blank_attention(adapter, policy, str(paths.train))
    tokens = sink_tokens(att, cfg.eval.sink_threshold)
    return {"tokens": tokens, "blank_attention": [float(x) for x in att], "threshold": cfg.eval.sink_threshold,
            "from": direct_policy, "note": "image-token attention of the direct policy on blank (flat grey) frames"}


def _ordered_arms(cfg: StudyConfig) -> list[ArmSpec]:
    """``direct`` first (the sink estimate needs it), then the configured order."""
    return sorted(cfg.arms, key=lambda a: a.name != "direct")


def run_study(cfg: StudyConfig, out: Path, *, fresh: bool = False, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) every stage, then write ``report.html`` and ``report.json`` into ``out``."""
    from afp.study.masks import derive_store
    from afp.study.report import build_report

    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    from afp.atomic import atomic_write_text

    atomic_write_text(out / "study_config.json", json.dumps(cfg.model_dump(mode="json"), indent=2))
    settings = cfg.diagnosis_settings()
    paths = StudyPaths(out, settings)
    arms = _ordered_arms(cfg)
    ks = checkpoints(cfg)
    kinds = sorted({a.masks for a in arms} - {"gt", "predicted"})
    predicted = any(a.masks == "predicted" for a in arms)
    sink_arms = any(a.sink_aware for a in arms)
    pastes = sorted({a.paste for a in arms if a.paste > 0})
    rollouts = cfg.eval.settings if cfg.eval.episodes > 0 else []
    curve = {a.name for a in arms if a.name in cfg.eval.curve_arms} if cfg.eval.curve_episodes > 0 else set()
    # The curve's last point reuses the final rollouts only when there are enough of them; else it is rolled out.
    final_curve = cfg.eval.episodes < cfg.eval.curve_episodes
    curve_steps = len(ks) - 1 + int(final_curve)
    total = (1 + len(settings) + 3 * predicted + len(kinds) + len(pastes) + int(sink_arms)
             + len(arms) * (2 * len(ks) + len(rollouts)) + len(curve) * curve_steps * len(cfg.eval.settings))
    runner = StageRunner(out, cfg.fingerprint(), total, log=log)
    t0 = time.perf_counter()
    d = cfg.data
    train_parts = ("objects", "robot") if "object_weighted" in kinds else ()
    collected = {"train": runner.run("collect_train", f"collect {d.train_episodes} ID demonstrations for fine-tuning",
                                     lambda: collect_stage(d, paths.train, d.train_episodes, d.train_seed, "id", train_parts))}
    for s in settings:
        collected[f"heldout_{s}"] = runner.run(
            f"collect_heldout_{s}", f"collect {d.diag_episodes} held-out {s} episodes",
            lambda s=s: collect_stage(d, paths.diag[s], d.diag_episodes, d.diag_seed, s, ("all",)))
    masker: dict[str, Any] = {}
    if predicted:
        labelled = paths.out / "data" / "masker_labelled"
        collected["masker"] = runner.run(
            "collect_masker", f"collect {d.masker_episodes} labelled ID episodes for the masker",
            lambda: collect_stage(d, labelled, d.masker_episodes, d.masker_seed, "id"))
        masker["train"] = runner.run("masker_train", f"train the mask predictor ({cfg.masker.max_steps} steps)",
                                     lambda: masker_train_stage(cfg.masker, d.size, labelled, paths.out / "masker"))
        masker["predict"] = runner.run(
            "masks_predict", "predict the fine-tuning set's masks",
            lambda: predict_stage(masker["train"]["checkpoint"], paths.train, paths.masks / "predicted"))
    masks = {k: runner.run(f"masks_{k}", f"derive the {k} mask store",
                           lambda k=k: derive_store(paths.train, k, paths.masks / k, cfg.variants)) for k in kinds}
    from afp.study.paste import paste_dataset

    for q in pastes:
        masks[f"paste_{q:g}"] = runner.run(
            f"paste_{q:g}", f"paste random patches into {q:.0%} of the fine-tuning frames",
            lambda q=q: paste_dataset(paths.train, paths.out / "data" / f"train_paste_{q:g}", prob=q, seed=cfg.variants.seed))
    results: dict[str, Any] = {}
    sinks: dict[str, Any] = {}
    for arm in arms:
        if arm.sink_aware and not sinks:
            direct = results["direct"]["segments"][-1]["policy"]
            sinks = runner.run("sinks", "estimate attention sinks of the direct policy on blank frames",
                               lambda direct=direct: _sinks(cfg, paths, direct))
        segs, evals = [], []
        curves: dict[str, list[dict[str, Any]]] = {}
        for k in ks:
            seg = runner.run(f"train_{arm.name}_{k}", f"arm {arm.name}: fine-tune to step {k}",
                             lambda arm=arm, k=k: _train_segment(cfg, paths, arm, k, sinks.get("tokens", [])))
            segs.append(seg)
            evals.append(runner.run(f"evaluate_{arm.name}_{k}", f"arm {arm.name}: open-loop diagnosis at step {k}",
                                    lambda arm=arm, k=k, pol=seg["policy"]: _evaluate(cfg, paths, arm, k, pol)))
            if arm.name in curve and (k != ks[-1] or final_curve):  # else the final step's are the arm's own, below
                for s in cfg.eval.settings:
                    curves.setdefault(s, []).append(runner.run(
                        f"curve_{arm.name}_{s}_{k}", f"arm {arm.name}: {cfg.eval.curve_episodes} rollouts in {s} at step {k}",
                        lambda arm=arm, s=s, k=k, pol=seg["policy"]: {"step": k, **_rollout(cfg, paths, arm, s, pol, k)}))
        rolls = {s: runner.run(f"rollout_{arm.name}_{s}", f"arm {arm.name}: {cfg.eval.episodes} rollouts in {s}",
                               lambda arm=arm, s=s, pol=segs[-1]["policy"]: _rollout(cfg, paths, arm, s, pol)) for s in rollouts}
        results[arm.name] = {"spec": arm.model_dump(mode="json"), "segments": segs, "evaluations": evals, "eval": rolls}
        if arm.name in curve:
            results[arm.name]["success_curve"] = success_curve(curves, rolls, ks[-1], cfg.eval.curve_episodes)
    result = {
        "config": cfg.model_dump(mode="json"), "fingerprint": cfg.fingerprint(), "machine": machine_facts(),
        "seeds": {"train_data": d.train_seed, "heldout": d.diag_seed, "policy": cfg.policy.seed, "rollouts": cfg.eval.seed,
                  "mask_variants": cfg.variants.seed, "diagnosis_frames": 0, "bootstrap": 0},
        "collected": collected, "masker": masker, "masks": masks, "sinks": sinks, "arms": results, "checkpoints": ks,
        "stages": runner.wall_times(), "wall_seconds_this_invocation": time.perf_counter() - t0,
    }
    result["stages_total_seconds"] = float(sum(s["seconds"] for s in result["stages"]))
    return build_report(result, paths)
