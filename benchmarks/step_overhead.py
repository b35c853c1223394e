"""Step time and peak memory of direct fine-tuning vs AFP weighted vs exact AFP + PCGrad vs the K-step option.

All modes run in the same process on the same batches, interleaved round-robin so that machine noise hits
them alike; the script prints medians and the ratios against direct fine-tuning. On the CPU the time is the
stepping thread's CPU time (1 torch thread: every op and the CPU autograd engine run in that thread), which
other processes on a shared machine inflate far less than wall-clock time; on CUDA it is wall-clock time. Peak memory is the CPU
resident-set peak above its level at the start of the step, sampled every millisecond, or CUDA's peak
allocation.

Expected floor of each route, stated before measuring, in units of direct fine-tuning's own phases
(F = preprocess + forward, B = one backward of the action loss; direct = F + B):

- weighted:   F + B                      (capture adds a few small matmuls; ONE backward of L_act + lam L_afp)
- pcgrad:     F + 2B                     (exact: two backward passes through the shared graph, one per loss)
- batched:    F + 2B                     (exact, ``route="batched"``: ONE backward vmapped over the two losses:
                                          the FLOPs of two passes, each kernel launched once on twice the data;
                                          it can only beat two passes where launch/dispatch overhead counts)
- kstep (K):  F + (1 + 1/K) B            (approximate PCGradSchedule: two passes every K-th step, one between)

A route's AFP backward can be cheaper than B when the attention read depends on only part of the network
(e.g. it does not reach the action head), never more than B plus the capture's own small graph; so the
floor ratio is (F + 2B) / (F + B) for exact PCGrad. The script measures F and B on the direct runs and
prints measured vs floor. ``--phases`` also times the phases of an exact PCGrad step (forward with capture,
AFP loss, action-gradient pass, AFP-gradient pass, Gramian + sync, combine) to say where time above the
floor goes; ``--profile N`` prints torch.profiler's top N operators of one PCGrad step.

    python benchmarks/step_overhead.py --adapter act [--steps 20] [--size 64] [--batch-size 8] [--every 4]
Targets (issue 17, this CPU): exact PCGrad <= 1.4x direct for the VLA builds, <= 1.7x for ACT.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import default_collate

import afp
import afp.pcgrad as pcg
from afp.data import MaskedLeRobotDataset, load_metadata
from afp.mask_store import mask_feature_key
from afp.pcgrad import PCGradSchedule
from afp.toydata import ToySpec, build_toy_dataset

# Offline tiny builds of the real architectures (no hub here); pass --policy '{}' JSON to change sizes.
TINY: dict[str, dict] = {
    "act": {},
    "smolvla": {"tiny": True},
    "pi05": {"tiny": True},
    "fastwam": {"tiny": True},
    "openvla": {"tiny": True},
    "motus": {"tiny": True},
}


def _rss_bytes() -> int:
    with open(f"/proc/{os.getpid()}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class _PeakRSS:
    """Samples the process's resident set every millisecond while a step runs (CPU peak memory)."""

    def __init__(self) -> None:
        import threading

        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.001)

    def __enter__(self) -> "_PeakRSS":
        self.base = _rss_bytes()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _clock(device: str):
    """CPU time of the stepping thread on the CPU (with 1 torch thread every op and the CPU autograd engine
    run in it), so other users of the shared 2-core machine do not inflate the numbers; wall clock on CUDA."""
    return time.perf_counter if device.startswith("cuda") else time.thread_time


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a rate k / n."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / d
    return c - h, c + h


def run_step(adapter, policy, raw, params, mode: str, lam: float, schedule=None, phases=None,
             device: str = "cpu") -> bool | None:
    """One training step of ``mode``; with ``phases`` (a dict) the phase times are added to it.

    ``mode="pcgrad_phases"`` is exact PCGrad written out from afp.pcgrad's building blocks (the same
    arithmetic as ``afp_backward``) so that each phase can be timed. Returns, for ``kstep``, whether the
    step was an exact one.
    """
    clock = _clock(device)
    t = [clock()]

    def mark(name: str) -> None:
        if phases is not None:
            _sync(device)
            t.append(clock())
            phases.setdefault(name, []).append(t[-1] - t[-2])

    masks = {c: raw[mask_feature_key(c)] for c in adapter.camera_keys(policy)}
    batch = adapter.preprocess(policy, raw)
    out = adapter.forward(policy, batch, capture=mode != "direct")
    mark("forward")
    exact = None
    if mode == "direct":
        out.action_loss.backward()
        mark("backward")
    else:
        w = afp.pool_mask_to_grid(masks, out.grid).to(out.attention.device)
        gl = afp.afp_loss(out.attention, w)
        mark("afp_loss")
        if mode == "kstep":
            schedule.backward(out.action_loss, gl, params, lam=lam)
            exact = schedule.last_exact
        elif mode == "batched":
            afp.afp_backward(out.action_loss, gl, params, lam=lam, route="batched")
        elif mode == "pcgrad_phases":
            ps = [p for _, p in params]
            g_act = pcg.take_grads(out.action_loss, ps, retain_graph=True)
            mark("grad_act")
            g_afp = pcg.take_grads(gl.loss, ps, retain_graph=False)
            mark("grad_afp")
            gram = pcg.Gram(*pcg.gramian(g_act, g_afp).tolist())
            mark("gramian")
            pcg.combine(ps, g_act, g_afp, *pcg.pcgrad_coefficients(gram, lam), consume=True)
            mark("combine")
        else:
            afp.afp_backward(out.action_loss, gl, params, lam=lam, mode=mode)
    for _, p in params:
        p.grad = None
    return exact


def linear_rows(adapter, policy, raw, params) -> None:
    """The per-layer Gramian route's floor, from one forward: for each ``nn.Linear`` call on a trainable weight,
    the rows N (batch x tokens) and its width. ``<g1, g2> = sum((X X^T) * (d1 d2^T))`` from the inputs X and the
    two losses' output gradients d1, d2 costs about ``N^2 (in + 4 out)`` (X X^T and the 2N x 2N product of the
    stacked output gradients) and then ONE weight-gradient matmul (``(c1 d1 + c2 d2)^T X``) instead of two
    (``2 N in out``): a call saves time only where ``N (in + 4 out) < in out``. Prints those calls and the share
    of one pass's Linear weight-gradient FLOPs the route could save."""
    ids = {id(p) for _, p in params}
    rows: list[tuple[int, int, int]] = []
    hooks = [m.register_forward_hook(lambda mod, inp, out: rows.append(
        (inp[0].numel() // mod.in_features, mod.in_features, mod.out_features)))
        for m in policy.modules() if isinstance(m, torch.nn.Linear) and id(m.weight) in ids]
    try:
        with torch.no_grad():
            adapter.forward(policy, adapter.preprocess(policy, raw), capture=True)
    finally:
        for h in hooks:
            h.remove()
    total = sum(n * i * o for n, i, o in rows)
    eligible = [(n, i, o) for n, i, o in rows if n * (i + 4 * o) < i * o]
    saved = sum(n * i * o - n * n * (i + 4 * o) for n, i, o in eligible)
    in_linear = sum(i * o for _, i, o in rows) / sum(p.numel() for _, p in params)
    print(f"linear rows: {len(rows)} nn.Linear calls on trainable weights ({in_linear:.0%} of the trainable "
          f"parameters, counted once per call); N range {min((r[0] for r in rows), default=0)}-"
          f"{max((r[0] for r in rows), default=0)}; calls where the per-layer Gramian is cheaper: {len(eligible)}, "
          f"saving {saved / max(1, total):.1%} of one pass's Linear weight-gradient FLOPs")


def compare_training(adapter, policy, samples: list, args: argparse.Namespace) -> None:
    """Exact PCGrad vs PCGradSchedule(every=K) over the same N steps: final losses and projection rates."""
    initial = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    results = {}
    ks = [int(k) for k in str(args.compare_every).split(",")] if args.compare_every else [1, args.every]
    for name in ["exact" if k == 1 else f"kstep{k}" for k in ks]:  # run one K per process to run them in parallel
        policy.load_state_dict(initial)  # the same weights for both runs (the adapter's per-policy state stays)
        torch.manual_seed(0)  # the same dropout / noise draws
        pol = policy
        params = adapter.trainable_parameters(pol)
        opt = torch.optim.Adam([p for _, p in params], lr=1e-4)
        sched = PCGradSchedule(every=1 if name == "exact" else int(name[5:]))
        g = torch.Generator().manual_seed(0)
        log = {"action_loss": [], "afp_loss": [], "projected_exact": [], "projected_exact_last_half": []}
        t_run = time.thread_time()
        for _ in range(args.train):
            idx = torch.randint(len(samples), (args.batch_size,), generator=g).tolist()
            raw = default_collate([samples[i] for i in idx])
            masks = {c: raw[mask_feature_key(c)] for c in adapter.camera_keys(pol)}
            out = adapter.forward(pol, adapter.preprocess(pol, raw), capture=True)
            gl = afp.afp_loss(out.attention, afp.pool_mask_to_grid(masks, out.grid).to(out.attention.device))
            stats = sched.backward(out.action_loss, gl, params, lam=args.lam)
            opt.step()
            opt.zero_grad(set_to_none=True)
            log["action_loss"].append(float(out.action_loss.detach()))
            log["afp_loss"].append(float(gl.loss.detach()))
            if sched.last_exact:
                log["projected_exact"].append(float(stats.projected))
                if len(log["action_loss"]) > args.train // 2:
                    log["projected_exact_last_half"].append(float(stats.projected))
        last = max(1, args.train // 4)
        n_proj, n_exact = int(sum(log["projected_exact"])), len(log["projected_exact"])
        results[name] = {"action_loss_last_quarter": statistics.mean(log["action_loss"][-last:]),
                         "action_loss_last_quarter_sd": statistics.pstdev(log["action_loss"][-last:]),
                         "afp_loss_last_quarter": statistics.mean(log["afp_loss"][-last:]),
                         "afp_loss_first": log["afp_loss"][0], "action_loss_first": log["action_loss"][0],
                         "projection_rate_on_exact_steps": n_proj / n_exact, "exact_steps": n_exact,
                         "projection_rate_interval95": wilson(n_proj, n_exact),
                         "projection_rate_last_half": statistics.mean(log["projected_exact_last_half"] or [float("nan")]),
                         "thread_cpu_s": time.thread_time() - t_run}
    print(f"adapter={args.adapter}: {args.train} Adam steps (lr 1e-4, lam {args.lam}, batch {args.batch_size}, seed 0) "
          "from the same weights, same batches")
    for name, r in results.items():
        lo, hi = r["projection_rate_interval95"]
        print(f"  {name:8s} action loss (last quarter) {r['action_loss_last_quarter']:.5f} "
              f"(sd {r['action_loss_last_quarter_sd']:.5f}; first {r['action_loss_first']:.5f})   AFP loss "
              f"{r['afp_loss_last_quarter']:.6f} (first {r['afp_loss_first']:.6f})   projected on "
              f"{r['projection_rate_on_exact_steps']:.0%} [{lo:.0%}, {hi:.0%}] of {r['exact_steps']} exact steps "
              f"(last half {r['projection_rate_last_half']:.0%})   {r['thread_cpu_s']:.0f} s CPU", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--adapter", default="act")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per mode")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--policy", default="{}", help="JSON policy overrides (e.g. tiny builds)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--every", type=int, default=4, help="K of the approximate K-step option (PCGradSchedule)")
    ap.add_argument("--lam", type=float, default=1.0)
    ap.add_argument("--phases", action="store_true", help="also time the phases of an exact PCGrad step")
    ap.add_argument("--train", type=int, default=0, metavar="N",
                    help="instead of timing: N Adam steps from the same initial weights with exact PCGrad and with "
                         "the K-step option, on the same batches; prints both runs' losses and projection rates")
    ap.add_argument("--compare-every", default="", metavar="K1,K2",
                    help="with --train: the K values to run, 1 = exact PCGrad (default: 1,--every)")
    ap.add_argument("--linear-rows", action="store_true",
                    help="instead of timing: where the per-layer (activation x output-gradient) Gramian would pay")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="print torch.profiler's top N operators of one PCGrad step")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (1 is the stable choice on a shared machine: OpenMP spinning under "
                         "contention makes 2-thread timings swing by 10x)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=2, frames=args.batch_size * 2, size=args.size))
        adapter = afp.get_adapter(args.adapter)
        meta = load_metadata(str(root))
        overrides = {**TINY.get(args.adapter, {}), **json.loads(args.policy)}
        policy = adapter.build_policy(meta, overrides).to(args.device).train()
        ds = MaskedLeRobotDataset(str(root), cameras=adapter.camera_keys(policy),
                                  delta_timestamps=adapter.delta_timestamps(policy, meta))
        raw = default_collate([ds[i] for i in range(args.batch_size)])
        ds = [ds[i] for i in range(len(ds))]  # read now: the dataset folder goes away with tmp
    if args.train:
        return compare_training(adapter, policy, ds, args)
    params = adapter.trainable_parameters(policy)
    if args.linear_rows:
        return linear_rows(adapter, policy, raw, params)
    modes = ["direct", "weighted", "pcgrad", "batched", "kstep"] + (["pcgrad_phases"] if args.phases else [])
    schedule = PCGradSchedule(every=args.every)
    times: dict[str, list[float]] = {m: [] for m in modes}
    kstep_kind: list[bool] = []
    mem: dict[str, list[int]] = {m: [] for m in modes}
    phase_times: dict[str, dict[str, list[float]]] = {"direct": {}, "pcgrad_phases": {}}
    cuda = args.device.startswith("cuda")
    print(f"adapter={args.adapter} device={args.device} batch={args.batch_size} image={args.size}px "
          f"threads={torch.get_num_threads()} steps/mode={args.steps} K={args.every}")
    print("expected floors (F, B = direct's forward and backward): weighted F+B, pcgrad F+2B, "
          f"kstep F+(1+1/{args.every})B", flush=True)
    for i in range(args.warmup + args.steps):
        for m in modes:  # round-robin: noise hits every mode alike
            ph = phase_times.get(m) if i >= args.warmup else None
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
                t0 = time.perf_counter()
                kind = run_step(adapter, policy, raw, params, m, args.lam, schedule, ph, args.device)
                torch.cuda.synchronize()
                dt = time.perf_counter() - t0
                peak = torch.cuda.max_memory_allocated() - base
            else:
                with _PeakRSS() as rss:
                    t0 = time.thread_time()  # this thread's CPU time (see _clock)
                    kind = run_step(adapter, policy, raw, params, m, args.lam, schedule, ph, args.device)
                    dt = time.thread_time() - t0
                peak = max(0, rss.peak - rss.base)
            if i >= args.warmup:
                times[m].append(dt)
                mem[m].append(peak)
                if m == "kstep":
                    kstep_kind.append(bool(kind))
    med = {m: statistics.median(times[m]) for m in modes if m != "kstep"}
    k_exact = [t for t, e in zip(times["kstep"], kstep_kind) if e]
    k_weighted = [t for t, e in zip(times["kstep"], kstep_kind) if not e]
    if k_exact and k_weighted:  # robust per-kind medians, combined in the schedule's 1 : K-1 proportion
        med["kstep"] = (statistics.median(k_exact) + (args.every - 1) * statistics.median(k_weighted)) / args.every
    else:
        med["kstep"] = statistics.median(times["kstep"])
    f_dir = statistics.median(phase_times["direct"]["forward"])  # medians: robust to the shared machine's noise
    b_dir = statistics.median(phase_times["direct"]["backward"])
    direct_sum = f_dir + b_dir
    floors = {"weighted": 1.0, "pcgrad": (f_dir + 2 * b_dir) / direct_sum, "batched": (f_dir + 2 * b_dir) / direct_sum,
              "kstep": (f_dir + (1 + 1 / args.every) * b_dir) / direct_sum}
    ratios = {m: med[m] / med["direct"] for m in ("weighted", "pcgrad", "batched", "kstep")}
    res = {
        "adapter": args.adapter, "device": args.device, "batch_size": args.batch_size, "size": args.size,
        "steps": args.steps, "threads": torch.get_num_threads(), "every": args.every,
        "median_step_s": med, "direct_forward_s": f_dir, "direct_backward_s": b_dir,
        "ratio": ratios, "floor_ratio": floors,
        "ratio_weighted": ratios["weighted"], "ratio_pcgrad": ratios["pcgrad"],
        "peak_mem_bytes": {m: max(mem[m]) for m in modes}, "loadavg_1min": os.getloadavg()[0],
    }
    print(f"direct phases: forward {f_dir * 1000:.1f} ms, backward {b_dir * 1000:.1f} ms")
    for m in modes:
        if m in med:
            print(f"  {m:13s} median {med[m] * 1000:8.1f} ms   peak mem +{max(mem[m]) / 2**20:7.1f} MiB")
    target = 1.7 if args.adapter == "act" else 1.4
    print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    for m in ("weighted", "pcgrad", "batched", "kstep"):
        extra = f"  (target <= {target})" if m in ("pcgrad", "batched") else ""
        print(f"ratio {m:8s}/direct = {ratios[m]:.3f}   floor {floors[m]:.3f}{extra}")
    if args.phases:
        ph = {k: statistics.median(v) for k, v in phase_times["pcgrad_phases"].items()}
        res["pcgrad_phases_s"] = ph
        print("exact PCGrad phases (ms, median): " + ", ".join(f"{k} {v * 1000:.1f}" for k, v in ph.items()))
        print(f"  vs direct: forward+capture {ph['forward'] / f_dir:.2f}x F, grad_act {ph['grad_act'] / b_dir:.2f}x B, "
              f"grad_afp {ph['grad_afp'] / b_dir:.2f}x B; gramian + combine {(ph['gramian'] + ph['combine']) / b_dir:.2f}x B")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
        with profile(activities=acts) as prof:
            run_step(adapter, policy, raw, params, "pcgrad", args.lam, device=args.device)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
