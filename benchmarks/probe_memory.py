"""Peak memory of attention capture: the SDPA values trick vs the row probe vs full eager L x L capture, on CPU.

Each layer computes its attention output and a-bar for ``--rows`` query rows over ``--cols`` image keys,
then one backward runs through everything (capture must keep gradients):

- ``eager``: the layer materialises softmax(q k^T / sqrt(d) + mask) as a [B, H, L, L] tensor (what
  ``attn_implementation="eager"`` + ``output_attentions=True`` does) and a-bar is read from its rows;
- ``probe``: the layer runs fused SDPA, and a-bar comes from :func:`afp.kit.probe.probe_attention`
  (only [B, H, rows, L]).
- ``sdpa``: the layer runs fused SDPA, and a-bar comes from :func:`afp.kit.probe.sdpa_probe_attention`
  (the values trick: SDPA itself computes the selected rows' probabilities on the image keys, no score
  matrix saved), pinned to the CPU flash kernel so a fallback to the math kernel would fail; ``sdpa_add``
  is the same with the causal mask given as an additive float mask instead of a boolean one.

A third run, ``none`` (fused attention, no capture), is the baseline both captures add to; the
capture-only ratio compares what each adds above it, and ``total / none`` is "capture memory vs direct with the
host on SDPA" (issue 17's target: <= 1.2x). Two measurements, each method in a fresh subprocess: (1) bytes autograd saves for backward (exact, from
``torch.autograd.graph.saved_tensors_hooks``, each storage counted once: the values trick saves the same keys and
an expanded identity once per column chunk), (2) peak resident memory above the process's level before
the run (``ru_maxrss``). Printed with the ratio eager / probe.

    python benchmarks/probe_memory.py [--length 600 --batch 2 --heads 8 --dim 64 --layers 12 --rows 16 --cols 512]

``--adapters smolvla,pi05,openvla,fastwam,motus`` measures the real adapters instead (issue 17's "capture memory
on top of fused attention", one run per adapter, each in a fresh subprocess): the offline tiny build of each
(built by the adapter, so SmolVLA and pi0.5 run their host attention on SDPA, as the adapters do by default),
one training forward + backward of the action loss without capture (direct) and of ``L_act + L_afp`` with the
capture (which reads the rows through SDPA, ``kernel="sdpa"``), the bytes autograd saves for backward (each
storage once, read from the autograd graph right before backward: the peak of what it holds) and their ratio;
for SmolVLA and pi0.5 also with the host on lerobot's eager attention (capture
reading eager probabilities), for comparison. Peak RSS is not measured there (both modes share a process).

    python benchmarks/probe_memory.py --adapters smolvla,pi05,openvla,fastwam,motus [--batch-size 8 --size 64]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import resource
import sys
from pathlib import Path

import torch
import torch.nn.functional as F


def _rss_now_kib() -> int:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * (resource.getpagesize() // 1024)


def _run(method: str, args: dict, queue: "mp.Queue") -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from torch.nn.attention import SDPBackend, sdpa_kernel

    from afp.kit.probe import causal_row_mask, probe_attention, sdpa_probe_attention

    torch.set_num_threads(1)
    torch.manual_seed(0)
    b, h, length, d, layers = args["batch"], args["heads"], args["length"], args["dim"], args["layers"]
    rows = torch.arange(length - args["rows"], length)  # action rows at the end, as in OpenVLA/SmolVLA
    cols = torch.arange(1, 1 + args["cols"])  # image tokens after BOS
    causal = torch.tril(torch.ones(length, length, dtype=torch.bool))
    weights = [torch.randn(3, d * h, d * h) / math.sqrt(d * h) for _ in range(layers)]
    for w in weights:
        w.requires_grad_(True)
    x0 = torch.randn(b, length, d * h)
    saved: dict[int, int] = {}  # storage address -> bytes: a tensor saved twice, or an expanded view, counts once

    def pack(t: torch.Tensor) -> torch.Tensor:
        st = t.untyped_storage()
        saved[st.data_ptr()] = max(saved.get(st.data_ptr(), 0), st.nbytes())
        return t

    base_rss = _rss_now_kib()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        x, abars = x0, []
        for w in weights:
            q, k, v = (torch.matmul(x, w[i]).view(b, length, h, d).transpose(1, 2) for i in range(3))
            if method == "eager":
                scores = (q @ k.transpose(-1, -2)) / math.sqrt(d)
                probs = torch.softmax(scores.masked_fill(~causal, float("-inf")), dim=-1)  # [B, H, L, L]
                out = probs @ v
                abars.append(probs[:, :, rows][..., cols].mean(dim=(1, 2)))
            else:
                out = F.scaled_dot_product_attention(q, k, v, is_causal=True)
                if method == "probe":
                    mask = causal_row_mask(rows, length)
                    abars.append(probe_attention(q, k, rows, cols, mask=mask).attention)
                elif method in ("sdpa", "sdpa_add"):
                    mask = causal_row_mask(rows, length)
                    if method == "sdpa_add":  # the same mask as an additive float mask (what e.g. Llama hosts pass)
                        mask = torch.zeros(mask.shape).masked_fill(~mask, float("-inf"))
                    with sdpa_kernel([SDPBackend.FLASH_ATTENTION]):  # the CPU fused kernel; no silent fallback
                        abars.append(sdpa_probe_attention(q, k, rows, cols, mask=mask).attention)
                else:  # "none": fused attention, no capture (the baseline both captures add to)
                    abars.append(out.new_ones(b, len(cols)) + 0 * out.mean())
            x = x + out.transpose(1, 2).reshape(b, length, h * d)
        abar = torch.stack(abars).mean(0)
        target = torch.softmax(torch.randn_like(abar), -1)
        loss = x.square().mean() + ((abar / abar.sum(-1, keepdim=True) - target) ** 2).sum()
    loss.backward()
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss
    queue.put({"method": method, "saved_bytes": sum(saved.values()), "peak_rss_bytes": max(0, peak_kib) * 1024,
               "abar_sum": float(abar.detach().sum())})


TINY_ADAPTERS = ("smolvla", "pi05", "openvla", "fastwam", "motus")
HOST_OPTION = ("smolvla", "pi05")  # adapters with the attention= host option (lerobot's eager vs afp's SDPA)


def _adapter_run(name: str, attention: str | None, args: dict, queue: "mp.Queue") -> None:
    """Saved-for-backward bytes of direct vs captured training passes of one adapter's tiny build."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import tempfile

    from torch.utils.data import default_collate

    import afp
    from afp.data import MaskedLeRobotDataset, load_metadata
    from afp.mask_store import mask_feature_key
    from afp.toydata import ToySpec, build_toy_dataset

    torch.set_num_threads(1)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = build_toy_dataset(Path(tmp) / "toy", ToySpec(episodes=2, frames=args["batch_size"], size=args["size"]))
        adapter = afp.get_adapter(name, **({} if attention is None else {"attention": attention}))
        meta = load_metadata(str(root))
        policy = adapter.build_policy(meta, {"tiny": True}).train()
        ds = MaskedLeRobotDataset(str(root), cameras=adapter.camera_keys(policy),
                                  delta_timestamps=adapter.delta_timestamps(policy, meta))
        raw = default_collate([ds[i] for i in range(args["batch_size"])])
    masks = {c: raw[mask_feature_key(c)] for c in adapter.camera_keys(policy)}
    batch = adapter.preprocess(policy, raw)
    host = adapter.describe(policy).extra.get("host_attention", "sdpa")
    res = {"adapter": name, "host_attention": host}
    for mode in ("direct", "capture"):
        torch.manual_seed(1)
        out = adapter.forward(policy, batch, capture=mode == "capture")
        loss = out.action_loss
        if mode == "capture":
            loss = loss + afp.afp_loss(out.attention, afp.pool_mask_to_grid(masks, out.grid)).loss
        res[mode], res[f"{mode}_nodes"] = graph_saved_bytes(loss)
        loss.backward()
        policy.zero_grad(set_to_none=True)
    res["ratio"] = res["capture"] / res["direct"]
    queue.put(res)


def graph_saved_bytes(loss: torch.Tensor) -> tuple[int, int]:
    """Bytes the autograd graph of ``loss`` holds for backward, each storage once: ``(bytes, graph nodes)``.

    Read from the graph itself right before backward (every node's ``_saved_*`` tensors and custom Functions'
    ``saved_tensors``), not from ``saved_tensors_hooks``: the captures run under ``outside_checkpoint()``, whose
    own (identity) hooks would hide their tensors from an outer counting hook. Everything found is alive, so no
    freed address is mistaken for a saved one. Non-reentrant checkpoint regions hold nothing until recomputed.
    """
    storages: dict[int, int] = {}
    seen: set = set()
    stack = [loss.grad_fn]

    def add(v: object) -> None:
        for t in (v if isinstance(v, (tuple, list)) else (v,)):
            if isinstance(t, torch.Tensor):
                st = t.untyped_storage()
                storages[st.data_ptr()] = max(storages.get(st.data_ptr(), 0), st.nbytes())

    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        for name in dir(node):
            if name.startswith("_saved_"):
                try:
                    add(getattr(node, name))
                except RuntimeError:  # freed already, or not a tensor-valued field
                    pass
        if hasattr(node, "saved_tensors"):
            try:
                add(node.saved_tensors)
            except RuntimeError:
                pass
        stack.extend(nxt for nxt, _ in node.next_functions)
    return sum(storages.values()), len(seen)


def measure_adapters(names: list[str], args: dict) -> list[dict]:
    ctx = mp.get_context("spawn")
    results = []
    for name in names:
        for attention in ((None, "eager") if name in HOST_OPTION else (None,)):
            q: mp.Queue = ctx.Queue()
            p = ctx.Process(target=_adapter_run, args=(name, attention, args, q))
            p.start()
            p.join()
            if p.exitcode != 0:
                raise RuntimeError(f"the {name} measurement failed (exit code {p.exitcode}); see its traceback above")
            r = q.get()
            results.append(r)
            print(f"  {name:8s} host {r['host_attention']:5s}  saved for backward: direct {r['direct'] / 2**20:8.3f} MiB"
                  f"   with capture {r['capture'] / 2**20:8.3f} MiB (capture alone "
                  f"{(r['capture'] - r['direct']) / 2**10:+.1f} KiB)   -> {r['ratio']:.4f}x"
                  f"{'   (target <= 1.2x)' if r['host_attention'] == 'sdpa' else ''}", flush=True)
    return results


def measure(method: str, args: dict) -> dict:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    p = ctx.Process(target=_run, args=(method, args, q))
    p.start()
    p.join()
    if p.exitcode != 0:
        raise RuntimeError(f"the {method} measurement failed (exit code {p.exitcode}); see its traceback above")
    return q.get()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length", type=int, default=600)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--layers", type=int, default=12)
    ap.add_argument("--rows", type=int, default=16)
    ap.add_argument("--cols", type=int, default=512)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--adapters", default="", help=f"comma-separated adapters (of {','.join(TINY_ADAPTERS)}): measure "
                    "their tiny builds instead of the synthetic layers")
    ap.add_argument("--batch-size", type=int, default=8, help="--adapters: batch size")
    ap.add_argument("--size", type=int, default=64, help="--adapters: image size (px)")
    args = vars(ap.parse_args())
    out_path = args.pop("json")
    names = [n for n in args.pop("adapters").split(",") if n]
    if names:
        bad = sorted(set(names) - set(TINY_ADAPTERS))
        if bad:
            ap.error(f"unknown adapters {bad}; choose from {TINY_ADAPTERS}")
        print(f"capture memory on top of the host, tiny builds, batch {args['batch_size']}, {args['size']} px, "
              "CPU, 1 thread, forward + backward (saved-for-backward bytes, each storage once)")
        results = measure_adapters(names, {"batch_size": args["batch_size"], "size": args["size"]})
        if out_path:
            out_path.write_text(json.dumps({"args": args, "adapters": results}, indent=2))
        return
    if args["cols"] + 1 > args["length"] - args["rows"]:
        ap.error("--cols must fit before the query rows (cols + 1 <= length - rows)")
    methods = ("none", "eager", "probe", "sdpa", "sdpa_add")
    res = {m: measure(m, args) for m in methods}
    ratio_saved = res["eager"]["saved_bytes"] / res["probe"]["saved_bytes"]
    ratio_rss = res["eager"]["peak_rss_bytes"] / max(1, res["probe"]["peak_rss_bytes"])
    extra = {m: res[m]["saved_bytes"] - res["none"]["saved_bytes"] for m in methods[1:]}
    ratio_capture = extra["eager"] / max(1, extra["probe"])
    vs_direct = {m: {"saved": res[m]["saved_bytes"] / res["none"]["saved_bytes"],
                     "peak_rss": res[m]["peak_rss_bytes"] / max(1, res["none"]["peak_rss_bytes"])} for m in methods[1:]}
    print(f"L={args['length']} B={args['batch']} H={args['heads']} d={args['dim']} layers={args['layers']} "
          f"rows={args['rows']} image cols={args['cols']} (CPU, 1 thread, forward + backward)")
    for m in methods:
        line = (f"  {m:6s} saved for backward {res[m]['saved_bytes'] / 2**20:8.1f} MiB   "
                f"peak RSS +{res[m]['peak_rss_bytes'] / 2**20:8.1f} MiB")
        if m != "none":
            line += (f"   vs none (direct, fused): saved {vs_direct[m]['saved']:.3f}x, "
                     f"peak RSS {vs_direct[m]['peak_rss']:.3f}x   capture alone +{extra[m] / 2**20:.1f} MiB")
        print(line)
    print(f"ratio eager/probe: saved-for-backward {ratio_saved:.2f}x, peak RSS {ratio_rss:.2f}x")
    print(f"capture alone (above 'none', fused attention without capture): eager +{extra['eager'] / 2**20:.1f} MiB, "
          f"probe +{extra['probe'] / 2**20:.1f} MiB -> {ratio_capture:.1f}x, sdpa values trick "
          f"+{extra['sdpa'] / 2**20:.1f} MiB (bool mask), +{extra['sdpa_add'] / 2**20:.1f} MiB (additive mask)")
    for m in methods[1:]:
        print(f"capture memory vs direct (target <= 1.2x): {m:8s} {vs_direct[m]['saved']:.3f}x saved for backward, "
              f"{vs_direct[m]['peak_rss']:.3f}x peak RSS")
    if out_path:
        out_path.write_text(json.dumps({"args": args, "results": res, "ratio_saved": ratio_saved,
                                        "ratio_peak_rss": ratio_rss, "ratio_capture_only": ratio_capture,
                                        "vs_direct": vs_direct}, indent=2))


if __name__ == "__main__":
    main()
