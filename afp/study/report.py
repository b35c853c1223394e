"""The study's report: ``report.json`` (every number) and one self-contained ``report.html``.

One row per arm, each measure with its 95% interval (bootstrap over held-out episodes; Wilson for
success), and the arm minus the reference arm, paired on episodes. Convergence plots: open-loop action
error (ID, OOD) of the policy saved every ``eval_every`` steps, and the training action loss.
"""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from afp.demo.report import _fmt_ci, _fmt_rate, _img, _table, page_start, write_report


def _final(arm: dict[str, Any]) -> dict[str, Any]:
    return arm["evaluations"][-1]


def _measure(arm: dict[str, Any], setting: str, m: str) -> dict[str, Any] | None:
    return _final(arm)["results"].get(setting, {}).get(m)


def arm_contrasts(result: dict[str, Any], reference: str) -> dict[str, dict[str, Any]]:
    """Per arm: arm minus reference at the final step, paired on episodes (action error, Soft-IoU per setting)."""
    from afp.diagnose.run import policy_contrast

    summaries = {name: _final(a)["results"] for name, a in result["arms"].items()}
    out: dict[str, dict[str, Any]] = {}
    for name in summaries:
        if name == reference:
            continue
        for s in summaries[reference]:
            for m in ("action_error", "soft_iou", "object_soft_iou", "cue_share"):
                c = policy_contrast(summaries, reference, name, m, s)
                if c is not None:
                    out.setdefault(name, {})[f"{m} {s}"] = c
    return out


def rows(result: dict[str, Any]) -> list[dict[str, str]]:
    ref = result["config"]["reference"]
    cons = result.get("contrasts", {})
    out = []
    for name, arm in result["arms"].items():
        spec, seg = arm["spec"], arm["segments"][-1]
        afp = seg["afp"]
        g = _final(arm).get("gaps", {}).get("ood", {}).get("action_error")
        row = {
            "arm": name, "masks": spec["masks"], "mode": afp["mode"], "lambda": f"{afp['lam']:g}",
            "detached": "yes" if afp.get("detach_normaliser") else "-",
            "sinks left out": str(len(afp.get("exclude_tokens") or [])) if spec.get("sink_aware") else "-",
            "paste": f"{spec['paste']:.0%}" if spec.get("paste") else "-",
            "final action loss": f"{seg['last'].get('action_loss', float('nan')):.4f}",
            "PCGrad rate": f"{seg['projection_rate']:.2f}" if seg.get("projection_rate") is not None else "-",
            "Soft-IoU ID": _fmt_ci(_measure(arm, "id", "soft_iou")), "Soft-IoU OOD": _fmt_ci(_measure(arm, "ood", "soft_iou")),
            "object Soft-IoU OOD": _fmt_ci(_measure(arm, "ood", "object_soft_iou")),
            "action error ID": _fmt_ci(_measure(arm, "id", "action_error"), 4),
            "action error OOD": _fmt_ci(_measure(arm, "ood", "action_error"), 4),
            "gap OOD-ID": _fmt_ci(g, 4),
            "cue share OOD": _fmt_ci(_measure(arm, "ood", "cue_share")),
        }  # fmt: skip
        for s, e in arm.get("eval", {}).items():
            row[f"success {s}"] = _fmt_rate(e)
        c = cons.get(name, {})
        row[f"action error OOD minus {ref}"] = _fmt_ci(c.get("action_error ood"), 4) if name != ref else "(reference)"
        row[f"Soft-IoU OOD minus {ref}"] = _fmt_ci(c.get("soft_iou ood")) if name != ref else "(reference)"
        out.append(row)
    return out


def _excl0(c: dict[str, Any] | None) -> bool:
    from afp.diagnose.stats import decides

    return decides(c)


def verdicts(result: dict[str, Any]) -> list[str]:
    """One sentence per arm against the reference, decided by whether the paired 95% interval excludes 0."""
    ref = result["config"]["reference"]
    out = []
    for name, c in result.get("contrasts", {}).items():
        for key, label, digits in (("soft_iou ood", "OOD Soft-IoU", 3), ("action_error ood", "OOD open-loop action error", 4)):
            d = c.get(key)
            if d is None or not d.get("pairs"):
                continue
            word = ("higher" if d["mean"] > 0 else "lower") if _excl0(d) else None
            out.append(f"{name} vs {ref}, {label}: {_fmt_ci(d, digits)} (paired over {d['pairs']} episodes); "
                       + (f"{name} is {word}." if word else "no difference shown (the interval includes 0, or fewer than 3 episodes)."))
    return out


def convergence_figure(result: dict[str, Any], png: Path) -> Path | None:
    """Per arm: open-loop action error at each evaluated step (ID, OOD), the training action loss, and for the
    curve arms closed-loop success against step (Wilson intervals)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from afp.curves import read_jsonl

    curved = {n: a["success_curve"] for n, a in result["arms"].items() if a.get("success_curve")}
    fig, axes = plt.subplots(1, 4 if curved else 3, figsize=(17 if curved else 13, 3.4))
    for name, arm in result["arms"].items():
        for ax, s in zip(axes[:2], ("id", "ood")):
            pts = [(e["step"], e["results"][s]["action_error"]) for e in arm["evaluations"]
                   if s in e["results"] and "action_error" in e["results"][s]]
            if pts:
                xs = [p[0] for p in pts]
                line = ax.plot(xs, [p[1]["mean"] for p in pts], marker="o", label=name)[0]
                ax.fill_between(xs, [p[1]["lo"] for p in pts], [p[1]["hi"] for p in pts], alpha=0.15, color=line.get_color())
        log = Path(arm["segments"][-1]["log"])
        if log.exists():
            rows_ = [r for r in read_jsonl(log) if "action_loss" in r]
            axes[2].plot([r["step"] for r in rows_], [r["action_loss"] for r in rows_], label=name)
    for name, by_setting in curved.items():
        for s, pts in by_setting.items():
            xs = [p["step"] for p in pts]
            line = axes[3].plot(xs, [p["success_rate"] for p in pts], marker="o", ls="-" if s == "id" else "--",
                                label=f"{name} {s}")[0]
            axes[3].fill_between(xs, [p["wilson95"][0] for p in pts], [p["wilson95"][1] for p in pts], alpha=0.12,
                                 color=line.get_color())
    if curved:
        axes[3].set_ylim(-0.02, 1.02)
        axes[3].legend(fontsize=7)
    for ax, title in zip(axes, ("open-loop action error, ID held-out", "open-loop action error, OOD held-out",
                                "training action loss", "closed-loop success (Wilson 95%)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("fine-tuning step", fontsize=8)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def arms_figure(result: dict[str, Any], png: Path) -> Path | None:
    """Final Soft-IoU OOD and action error OOD per arm, with 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["arms"])
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 0.8 * len(names) + 4), 3.4))
    for ax, (m, title) in zip(axes, (("soft_iou", "Soft-IoU, OOD held-out"), ("action_error", "open-loop action error, OOD"))):
        vals = [_measure(result["arms"][n], "ood", m) for n in names]
        xs = [i for i, v in enumerate(vals) if v]
        ys = [vals[i]["mean"] for i in xs]
        err = [[vals[i]["mean"] - vals[i]["lo"] for i in xs], [vals[i]["hi"] - vals[i]["mean"] for i in xs]]
        ax.bar(xs, ys, yerr=err, capsize=3, color="#d0471b")
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=45, ha="right", fontsize=8)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def build_report(result: dict[str, Any], paths: Any) -> dict[str, Any]:
    result["contrasts"] = arm_contrasts(result, result["config"]["reference"])
    result["table"] = rows(result)
    result["verdicts"] = verdicts(result)
    result["figures"] = {"convergence": str(convergence_figure(result, paths.figures / "convergence.png")),
                         "arms": str(arms_figure(result, paths.figures / "arms.png"))}
    return write_report(paths.out, result, render_html)


def _masker_line(masker: dict[str, Any], c: dict[str, Any]) -> str:
    """What the ``predicted`` arm's masks are worth: the masker's budget and its Soft-IoU against the ground truth."""
    if not masker:
        return "not trained (no predicted arm)"
    q = masker["predict"]["quality_vs_ground_truth"]
    return (f"{masker['train']['steps']} steps on {c['data']['masker_episodes']} labelled episodes; on the fine-tuning set "
            f"(never seen) Soft-IoU {_fmt_ci(q['soft_iou'])}, MAE {_fmt_ci(q['mae'])} over {q['frames']} camera frames "
            f"(95% t-interval over {q.get('episodes', '?')} episodes)")


def render_html(result: dict[str, Any]) -> str:
    c = result["config"]
    p = page_start("afp study report", "afp study: mask source, loss design, convergence", result,
                   "a few steps and episodes; it checks that the study runs end to end, its numbers say nothing about AFP.")
    p.append("<h2>Arms</h2>" + _table(result["table"]))
    p.append("<p class='note'>Every arm: the same data, seed, batches and budget; one change each. Intervals: 95% bootstrap "
             f"over held-out episodes ({c['data']['diag_episodes']} per setting), paired against the reference arm "
             f"<code>{html.escape(c['reference'])}</code>; success: Wilson.</p>")
    p.append("<ul class='verdict'>" + "".join(f"<li>{html.escape(v)}</li>" for v in result["verdicts"]) + "</ul>")
    p.append("<h2>Convergence</h2>" + _img(result["figures"]["convergence"], "convergence"))
    curve_rows = [{"arm": n, "setting": st, **{f"step {q['step']}": f"{q['successes']}/{q['episodes']} [{q['wilson95'][0]:.2f}, {q['wilson95'][1]:.2f}]"
                                                for q in pts}}
                  for n, a in result["arms"].items() for st, pts in (a.get("success_curve") or {}).items()]
    if curve_rows:
        p.append("<h3>Closed-loop success against step</h3>" + _table(curve_rows))
        last = ("the last step's are the first of the final policy's rollouts" if c["eval"]["episodes"] >= c["eval"]["curve_episodes"]
                else "the last step is rolled out for the curve too, since the final rollouts are fewer")
        p.append(f"<p class='note'>Successes/rollouts [Wilson 95%] of the policy saved at each step, on the same scene seeds "
                 f"from {c['eval']['seed']} at every step ({c['eval']['curve_episodes']} per setting; {last}).</p>")
    p.append("<h2>Final measures per arm</h2>" + _img(result["figures"]["arms"], "arms"))
    s = result["seeds"]
    setup = [{"item": "task, images", "value": f"{c['data']['task']}, {c['data']['size']} px, {', '.join(c['data']['cameras'])}"},
             {"item": "fine-tuning", "value": f"{c['policy']['steps']} steps, batch {c['policy']['batch_size']}, lr {c['policy']['lr']}, "
                                                f"lambda {c['policy']['lam']} unless the arm says otherwise; evaluated at steps {result['checkpoints']}"},
             {"item": "seeds", "value": ", ".join(f"{k} {v}" for k, v in s.items())},
             {"item": "mask variants", "value": ", ".join(f"{k} {v}" for k, v in c["variants"].items())},
             {"item": "mask predictor", "value": _masker_line(result.get("masker") or {}, c)},
             {"item": "attention sinks", "value": (f"tokens {result['sinks'].get('tokens')} (threshold {result['sinks'].get('threshold')}x uniform)"
                                                    if result.get("sinks") else "not estimated (no sink-aware arm)")},
             {"item": "machine", "value": ", ".join(f"{k} {v}" for k, v in result["machine"].items())},
             {"item": "wall time, all stages", "value": f"{result['stages_total_seconds']:.0f} s"}]
    p.append("<h2>Setup</h2>" + _table(setup))
    times = [{"stage": st["title"], "seconds": f"{st['seconds']:.1f}"} for st in result["stages"]]
    p.append("<h2>Wall time per stage</h2>" + _table(times))
    p.append(f"<p>Fingerprint <code>{result['fingerprint']}</code>; the configuration is in <code>study_config.json</code>.</p>")
    p.append("</body></html>")
    return "\n".join(p)
