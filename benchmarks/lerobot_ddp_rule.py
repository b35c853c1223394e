"""How far is ``lerobot-train``'s PCGrad under DDP from ``afp finetune``'s global-batch rule?

Under DDP each rank's ``smolvla_afp`` forward runs one-sided PCGrad on its *local* batch (its own Gramian,
its own projection decision) and DDP then averages the per-rank combined gradients:

    per-rank rule:  G_ddp  = mean_r [ c_act(r) g_act(r) + c_afp(r) g_afp(r) ]
    global rule:    G_glob = c_act g_act + c_afp g_afp,   g_act = sum_r w_r g_act(r) / sum_r w_r,
                                                         g_afp = sum_r n_r g_afp(r) / sum_r n_r

(``afp finetune`` under torchrun: the gradients of the global batch, L_AFP normalised by all ranks' kept
samples ``n_r``, then one decision from their Gramian.) Both are computed here in ONE process from the same
per-half gradients: each global batch of a tiny SmolVLA is split into ``--ranks`` equal parts, each part gets
its action and AFP gradients (afp's SmolVLA adapter, the same forward the plugin runs), and the two rules
are applied to them. Measured along a short SGD trajectory that follows the global rule (so the weights
are not only the random init), per lambda: the relative difference ``|G_ddp - G_glob| / |G_glob|`` and how
often the projection decisions differ (some rank's decision != the global one), with 95% Wilson intervals.
With no projection anywhere and equal kept counts the two rules are the same linear combination.

``--lerobot-train`` instead checks the real thing once: ``torchrun --nproc-per-node 2`` (gloo) runs one
``lerobot-train`` step of a tiny ``smolvla_afp`` with ``afp_mode=pcgrad`` (SGD), each rank recording the frames
it trained on; then, in this process, the plugin's own forward on each rank's frames gives the per-rank PCGrad
gradients, and the run's weight change is compared with (a) their mean and (b) PCGrad on all the frames at once
(the global-batch rule). SmolVLA's flow-matching noise and time are drawn per frame index in every process (its
forward takes them as arguments), so the offline passes use the run's noise.

    python benchmarks/lerobot_ddp_rule.py                     # seed 0, 16 steps, batch 8 = 2 x 4
    python benchmarks/lerobot_ddp_rule.py --steps 32 --lams 0.1 300 3000 --json runs/ddp_rule.json
    python benchmarks/lerobot_ddp_rule.py --lerobot-train     # the 2-process lerobot-train check
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import default_collate

from afp.data import MaskedLeRobotDataset, batch_indices, load_metadata
from afp.diagnose.stats import wilson_interval
from afp.grounding import afp_loss, pool_mask_to_grid
from afp.mask_store import mask_feature_key
from afp.pcgrad import Gram, gramian, is_conflict, pcgrad_coefficients, take_grads
from afp.plugins import get_adapter
from afp.toydata import ToySpec, build_toy_dataset


def flat(grads: list[torch.Tensor | None], params: list[torch.Tensor]) -> torch.Tensor:
    """One float64 vector (None -> zeros)."""
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1).double() for p, g in zip(params, grads)])


def part_gradients(adapter: Any, policy: torch.nn.Module, raw: dict[str, Any], cameras: list[str],
                   params: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, int, float]:
    """One rank's local (g_act, g_afp, kept samples, action-loss weight): the two gradients the plugin's forward
    takes, and what SmolVLA's loss divides by (its valid, non-padded action entries: lerobot 0.6.1's
    ``losses.sum() / num_valid``), which is how the global batch's loss weights this part."""
    masks = {c: raw[mask_feature_key(c)] for c in cameras}
    batch = adapter.preprocess(policy, raw)
    out = adapter.forward(policy, batch, capture=True)
    gl = afp_loss(out.attention, pool_mask_to_grid(masks, out.grid))
    g_act = take_grads(out.action_loss, params, retain_graph=True)
    g_afp = take_grads(gl.loss, params, retain_graph=False)
    pad = batch.get("action_is_pad")
    weight = float((~pad).sum()) if pad is not None else float(batch["action"].shape[0] * batch["action"].shape[1])
    return flat(g_act, params), flat(g_afp, params), gl.n_used, weight


def gram_of(a: torch.Tensor, f: torch.Tensor) -> Gram:
    return Gram(*gramian([a], [f]).tolist())


def combined(a: torch.Tensor, f: torch.Tensor, lam: float) -> tuple[torch.Tensor, bool]:
    gram = gram_of(a, f)
    c_act, c_afp = pcgrad_coefficients(gram, lam, "pcgrad")
    return c_act * a + c_afp * f, is_conflict(gram)


def run_lam(lam: float, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    adapter = get_adapter("smolvla")
    meta = load_metadata(str(root))
    torch.manual_seed(args.seed)
    policy = adapter.build_policy(meta, {"tiny": True})
    policy.train()
    params = [p for _, p in adapter.trainable_parameters(policy)]
    cameras = adapter.camera_keys(policy)
    ds = MaskedLeRobotDataset(str(root), cameras=cameras, delta_timestamps=adapter.delta_timestamps(policy, meta),
                              masks="feature")
    opt = torch.optim.SGD(params, lr=args.lr)
    rels, differ, ranks_differ, proj_glob, proj_rank, cosines, weighting, own = [], 0, 0, 0, 0, [], [], []
    for step in range(args.steps):
        idx = batch_indices(step, args.batch_size, len(ds), args.seed)
        part = args.batch_size // args.ranks
        parts = [part_gradients(adapter, policy, default_collate([ds[i] for i in idx[r * part:(r + 1) * part]]),
                                cameras, params) for r in range(args.ranks)]
        per_rank = [combined(a, f, lam) for a, f, _, _ in parts]
        g_ddp = sum(g for g, _ in per_rank) / args.ranks
        # the global batch's gradients: the action loss weights each part by its valid entries, L_AFP by its
        # kept samples (afp finetune's rule when the adapter reports the loss weight)
        kept, weight = sum(p[2] for p in parts), sum(p[3] for p in parts)
        g_act = sum(a * w for a, _, _, w in parts) / weight
        g_afp = sum(f * n for _, f, n, _ in parts) / kept if kept else torch.zeros_like(g_act)
        g_glob, proj = combined(g_act, g_afp, lam)
        g_act_ddp = sum(a for a, _, _, _ in parts) / args.ranks  # lam = 0 under DDP: the plain mean over ranks
        weighting.append(float((g_act_ddp - g_act).norm() / g_act.norm()))
        # PCGrad's own share: one decision on DDP's (equally weighted) averages vs a decision per rank
        g_eq, _ = combined(g_act_ddp, sum(f for _, f, _, _ in parts) / args.ranks, lam)
        own.append(float((g_ddp - g_eq).norm() / g_eq.norm()))
        rels.append(float((g_ddp - g_glob).norm() / g_glob.norm()))
        cosines.append(float(torch.dot(g_ddp, g_glob) / (g_ddp.norm() * g_glob.norm())))
        decisions = [p for _, p in per_rank]
        differ += any(p != proj for p in decisions)
        ranks_differ += len(set(decisions)) > 1
        proj_glob += proj
        proj_rank += sum(decisions)
        # follow the global rule (afp finetune's update) so later steps see trained weights
        i = 0
        for p in params:
            p.grad = g_glob[i:i + p.numel()].view_as(p).to(p.dtype).clone()
            i += p.numel()
        opt.step()
        opt.zero_grad(set_to_none=True)
    n = args.steps

    def rate(k: int, total: int) -> dict[str, Any]:
        lo, hi = wilson_interval(k, total)
        return {"k": k, "n": total, "rate": k / total, "ci95": [lo, hi]}

    rels_sorted = sorted(rels)
    return {
        "lam": lam, "steps": n,
        "rel_diff_mean": sum(rels) / n, "rel_diff_median": rels_sorted[n // 2], "rel_diff_max": max(rels),
        "cosine_ddp_vs_global_min": min(cosines),
        "action_weighting_rel_diff_mean": sum(weighting) / n,
        "per_rank_decision_rel_diff_mean": sum(own) / n, "per_rank_decision_rel_diff_max": max(own),
        "decision_differs": rate(differ, n), "ranks_disagree": rate(ranks_differ, n),
        "projection_rate_global": rate(proj_glob, n), "projection_rate_per_rank": rate(proj_rank, n * args.ranks),
    }


def pin_noise_per_frame(record: Path | None = None) -> None:
    """SmolVLA's noise and time from the frame index (not the global generator); optionally append each
    forward's frame indices to ``record``."""
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    stock = SmolVLAPolicy.forward

    def forward(self: Any, batch: dict[str, Any], noise: Any = None, time: Any = None, **kwargs: Any) -> Any:
        idx = [int(i) for i in batch["index"]]
        if record is not None:
            with record.open("a") as f:
                f.write(json.dumps(idx) + "\n")
        gens = [torch.Generator().manual_seed(10_000 + i) for i in idx]
        shape = (self.config.chunk_size, self.config.max_action_dim)
        device = batch["action"].device
        noise = torch.stack([torch.randn(shape, generator=g) for g in gens]).to(device)
        time = torch.stack([torch.rand((), generator=g) * 0.999 + 0.001 for g in gens]).to(device)
        return stock(self, batch, noise, time, **kwargs)

    SmolVLAPolicy.forward = forward  # this process only (a benchmark run, or one torchrun rank)


def launch_rank(seen_dir: str, lerobot_args: list[str]) -> int:
    """One torchrun rank: lerobot-train's own main() with the noise pinned and the frames recorded."""
    torch.set_num_threads(1)
    pin_noise_per_frame(Path(seen_dir) / f"rank{os.environ.get('RANK', '0')}.jsonl")
    from lerobot.scripts.lerobot_train import main as lerobot_train_main

    sys.argv = ["lerobot-train", *lerobot_args]
    lerobot_train_main()
    return 0


def check_lerobot_train(args: argparse.Namespace) -> int:
    """The 2-process ``lerobot-train`` run vs the mean of per-rank PCGrad and vs the global-batch rule."""
    import lerobot_policy_afp  # noqa: F401 - registers smolvla_afp
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from safetensors.torch import load_file

    lam, lr, clip, per_rank = args.lams[-1], 0.05, 10.0, args.batch_size // args.ranks
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="afp-ddp-lerobot-") as tmp_s:
        tmp = Path(tmp_s)
        root = build_toy_dataset(tmp / "toy", ToySpec(episodes=4, frames=16, size=48, seed=args.seed))
        meta = load_metadata(str(root))
        adapter = get_adapter("smolvla")
        torch.manual_seed(args.seed)
        init, init_afp, seen = tmp / "init", tmp / "init_afp", tmp / "seen"
        adapter.save_policy(adapter.build_policy(meta, {"tiny": True}), str(init))
        shutil.copytree(init, init_afp)
        seen.mkdir()
        cfg_json = json.loads((init_afp / "config.json").read_text())
        (init_afp / "config.json").write_text(json.dumps({**cfg_json, "type": "smolvla_afp"}))
        lerobot_args = [
            f"--policy.path={init_afp}", f"--policy.afp_lam={lam}", "--policy.afp_mode=pcgrad", "--policy.device=cpu",
            "--policy.push_to_hub=false", "--dataset.repo_id=local/toy", f"--dataset.root={root}",
            "--dataset.episodes=[0]", f"--batch_size={per_rank}", "--steps=1", "--num_workers=0", "--log_freq=1",
            "--save_checkpoint=true", "--save_freq=1", "--use_policy_training_preset=false", "--optimizer.type=sgd",
            f"--optimizer.lr={lr}", f"--optimizer.grad_clip_norm={clip}", "--scheduler.type=cosine_decay_with_warmup",
            "--scheduler.num_warmup_steps=0", "--scheduler.num_decay_steps=10", f"--scheduler.peak_lr={lr}",
            f"--scheduler.decay_lr={lr}", "--wandb.enable=false", f"--output_dir={tmp / 'lerobot'}"]
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(args.ranks), "--master-port",
             str(29500 + os.getpid() % 1000), __file__, "--launch-rank", str(seen), "--", *lerobot_args],
            env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=1200)
        if proc.returncode != 0:
            print((proc.stdout + proc.stderr)[-4000:])
            return 1
        print(f"torchrun, {args.ranks} ranks (gloo), one lerobot-train step: {time.perf_counter() - t0:.0f} s")
        frames = [json.loads((seen / f"rank{r}.jsonl").read_text().splitlines()[0]) for r in range(args.ranks)]
        pin_noise_per_frame()
        cfg = PreTrainedConfig.from_pretrained(str(init_afp))
        cfg.afp_lam, cfg.device = lam, "cpu"
        policy = get_policy_class(cfg.type).from_pretrained(str(init_afp), config=cfg)
        pre, _ = make_pre_post_processors(cfg, pretrained_path=str(init_afp))
        ds = LeRobotDataset("local/toy", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta),
                            video_backend="pyav")
        named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]

        def plugin_gradient(idx: list[int]) -> tuple[torch.Tensor, dict[str, float]]:
            policy.train()
            policy.zero_grad(set_to_none=True)
            loss, info = policy.forward(pre(default_collate([ds[i] for i in idx])))
            loss.backward()
            return flat([p.grad for _, p in named], [p for _, p in named]), info

        def update(g: torch.Tensor) -> torch.Tensor:  # lerobot-train's clip_grad_norm_ then SGD
            return -lr * min(1.0, clip / (float(g.norm()) + 1e-6)) * g

        ranks = [plugin_gradient(idx) for idx in frames]
        g_glob, info_glob = plugin_gradient([i for idx in frames for i in idx])
        w0 = load_file(init / "model.safetensors")
        (ckpt,) = glob.glob(str(tmp / "lerobot" / "checkpoints" / "[0-9]*" / "pretrained_model" / "model.safetensors"))
        w1 = load_file(ckpt)
        moved = torch.cat([(w1[n] - w0[n]).reshape(-1).double() for n, _ in named])
        want_ddp = update(sum(g for g, _ in ranks) / len(ranks))
        want_glob = update(g_glob)
    for r, (idx, (_, info)) in enumerate(zip(frames, ranks)):
        print(f"rank {r}: frames {idx}, projected {info['afp_projected']:.0f}, c_act {info['afp_c_act']:.4f}")
    print(f"global batch: projected {info_glob['afp_projected']:.0f}, c_act {info_glob['afp_c_act']:.4f}")
    print(f"run's update vs mean of per-rank PCGrad: relative difference "
          f"{float((moved - want_ddp).norm() / want_ddp.norm()):.2e}")
    print(f"run's update vs global-batch PCGrad (one process on all the frames): relative difference "
          f"{float((moved - want_glob).norm() / want_glob.norm()):.2e}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--launch-rank"]:  # internal: one rank of the --lerobot-train check
        return launch_rank(argv[1], argv[3:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=8, help="global batch (split into --ranks equal parts)")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--lams", type=float, nargs="+", default=[0.1, 300.0, 3000.0])
    ap.add_argument("--lr", type=float, default=0.003)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--lerobot-train", action="store_true",
                    help="run the 2-process lerobot-train check (lam: the last of --lams) instead of the sweep")
    args = ap.parse_args(argv)
    if args.batch_size % args.ranks:
        ap.error(f"--batch-size {args.batch_size} must be a multiple of --ranks {args.ranks}")
    if args.lerobot_train:
        return check_lerobot_train(args)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="afp-ddp-rule-") as tmp:
        root = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=4, frames=16, size=48, seed=args.seed))
        rows = [run_lam(lam, args, root) for lam in args.lams]
    print(f"tiny SmolVLA, toy dataset (4 x 16 frames, seed {args.seed}), batch {args.batch_size} = "
          f"{args.ranks} x {args.batch_size // args.ranks}, {args.steps} SGD steps (lr {args.lr}) on the global rule")
    print(f"{'lam':>8} {'rel diff mean':>14} {'median':>9} {'max':>9} {'min cos':>8}  {'decision differs':>24}  "
          f"{'proj global':>12} {'proj per rank':>14} {'lam=0 part':>11} {'PCGrad part mean, max':>22}")
    for r in rows:
        d = r["decision_differs"]
        print(f"{r['lam']:>8g} {r['rel_diff_mean']:>14.2e} {r['rel_diff_median']:>9.2e} {r['rel_diff_max']:>9.2e} "
              f"{r['cosine_ddp_vs_global_min']:>8.4f}  {d['k']:>3}/{d['n']:<3} [{d['ci95'][0]:.2f}, {d['ci95'][1]:.2f}]"
              f"{'':>6}  {r['projection_rate_global']['rate']:>12.2f} {r['projection_rate_per_rank']['rate']:>14.2f}"
              f" {r['action_weighting_rel_diff_mean']:>11.2e} {r['per_rank_decision_rel_diff_mean']:>12.2e}, "
              f"{r['per_rank_decision_rel_diff_max']:.2e}")
    print("lam=0 part: |mean_r g_act(r) - g_act| / |g_act|, the difference stock DDP already has (ranks averaged "
          "with equal weights, the global loss weights them by valid action entries); PCGrad part: |G_ddp - G_eq| / "
          "|G_eq|, G_eq = one PCGrad decision on DDP's equally weighted mean gradients")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                         "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
