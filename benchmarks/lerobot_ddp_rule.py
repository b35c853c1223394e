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

    python benchmarks/lerobot_ddp_rule.py                     # seed 0, 16 steps, batch 8 = 2 x 4
    python benchmarks/lerobot_ddp_rule.py --steps 32 --lams 0.1 300 3000 --json runs/ddp_rule.json
"""

from __future__ import annotations

import argparse
import json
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
                   params: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, int]:
    """One rank's local (g_act, g_afp, kept samples): the two gradients the plugin's forward takes."""
    masks = {c: raw[mask_feature_key(c)] for c in cameras}
    out = adapter.forward(policy, adapter.preprocess(policy, raw), capture=True)
    gl = afp_loss(out.attention, pool_mask_to_grid(masks, out.grid))
    g_act = take_grads(out.action_loss, params, retain_graph=True)
    g_afp = take_grads(gl.loss, params, retain_graph=False)
    return flat(g_act, params), flat(g_afp, params), gl.n_used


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
    rels, differ, ranks_differ, proj_glob, proj_rank, cosines = [], 0, 0, 0, 0, []
    for step in range(args.steps):
        idx = batch_indices(step, args.batch_size, len(ds), args.seed)
        part = args.batch_size // args.ranks
        parts = [part_gradients(adapter, policy, default_collate([ds[i] for i in idx[r * part:(r + 1) * part]]),
                                cameras, params) for r in range(args.ranks)]
        per_rank = [combined(a, f, lam) for a, f, _ in parts]
        g_ddp = sum(g for g, _ in per_rank) / args.ranks
        kept = sum(n for _, _, n in parts)
        g_act = sum(a for a, _, _ in parts) / args.ranks  # equal parts: the action loss is their plain mean
        g_afp = sum(f * n for _, f, n in parts) / kept if kept else torch.zeros_like(g_act)
        g_glob, proj = combined(g_act, g_afp, lam)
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
        "decision_differs": rate(differ, n), "ranks_disagree": rate(ranks_differ, n),
        "projection_rate_global": rate(proj_glob, n), "projection_rate_per_rank": rate(proj_rank, n * args.ranks),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=8, help="global batch (split into --ranks equal parts)")
    ap.add_argument("--ranks", type=int, default=2)
    ap.add_argument("--lams", type=float, nargs="+", default=[0.1, 300.0, 3000.0])
    ap.add_argument("--lr", type=float, default=0.003)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.batch_size % args.ranks:
        ap.error(f"--batch-size {args.batch_size} must be a multiple of --ranks {args.ranks}")
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="afp-ddp-rule-") as tmp:
        root = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=4, frames=16, size=48, seed=args.seed))
        rows = [run_lam(lam, args, root) for lam in args.lams]
    print(f"tiny SmolVLA, toy dataset (4 x 16 frames, seed {args.seed}), batch {args.batch_size} = "
          f"{args.ranks} x {args.batch_size // args.ranks}, {args.steps} SGD steps (lr {args.lr}) on the global rule")
    print(f"{'lam':>8} {'rel diff mean':>14} {'median':>9} {'max':>9} {'min cos':>8}  {'decision differs':>24}  "
          f"{'proj global':>12} {'proj per rank':>14}")
    for r in rows:
        d = r["decision_differs"]
        print(f"{r['lam']:>8g} {r['rel_diff_mean']:>14.2e} {r['rel_diff_median']:>9.2e} {r['rel_diff_max']:>9.2e} "
              f"{r['cosine_ddp_vs_global_min']:>8.4f}  {d['k']:>3}/{d['n']:<3} [{d['ci95'][0]:.2f}, {d['ci95'][1]:.2f}]"
              f"{'':>6}  {r['projection_rate_global']['rate']:>12.2f} {r['projection_rate_per_rank']['rate']:>14.2f}")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                         "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
