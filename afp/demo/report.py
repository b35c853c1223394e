"""The demo's report: ``report.json`` (every number) and one self-contained ``report.html`` (images inline).

The verdict sentences are computed from the numbers and their intervals, never written in advance: if
the AFP run does not beat the direct run, the report says so.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from afp.atomic import atomic_write_text
from afp.demo import figures


def _fmt_ci(d: dict[str, Any] | None, digits: int = 3) -> str:
    if not d or d.get("mean") is None or d["mean"] != d["mean"]:
        return "n/a"
    return f"{d['mean']:.{digits}f} [{d['lo']:.{digits}f}, {d['hi']:.{digits}f}]"


def _fmt_rate(e: dict[str, Any]) -> str:
    lo, hi = e["wilson95"]
    return f"{e['successes']}/{e['episodes']} = {e['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def _get(d: dict[str, Any], *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def headline(result: dict[str, Any]) -> list[dict[str, str]]:
    """One row per policy: the numbers the issue asks for, formatted with their 95% intervals."""
    rows = []
    diag = result["diagnose"]["results"]
    gaps = result["diagnose"].get("gaps", {})
    for p, run in result["finetune"].items():
        rate = run.get("projection_rate")
        d = diag[p]
        row = {
            "policy": p,
            "Soft-IoU ID": _fmt_ci(d["id"]["soft_iou"]), "Soft-IoU OOD": _fmt_ci(_get(d, "ood", "soft_iou")),
            "object Soft-IoU ID": _fmt_ci(d["id"].get("object_soft_iou")),
            "object Soft-IoU OOD": _fmt_ci(_get(d, "ood", "object_soft_iou")),
            "EMD ID": _fmt_ci(d["id"]["emd"]), "EMD OOD": _fmt_ci(_get(d, "ood", "emd")),
            "object EMD ID": _fmt_ci(d["id"].get("object_emd")), "object EMD OOD": _fmt_ci(_get(d, "ood", "object_emd")),
            "action error ID": _fmt_ci(d["id"].get("action_error"), 4),
            "action error OOD": _fmt_ci(_get(d, "ood", "action_error"), 4),
            "action error gap OOD-ID": _fmt_ci(_get(gaps, p, "ood", "action_error"), 4),
            "cue share ID": _fmt_ci(d["id"].get("cue_share")), "cue share OOD": _fmt_ci(_get(d, "ood", "cue_share")),
            "distractor share OOD": _fmt_ci(_get(d, "ood", "distractor_share")),
        }  # fmt: skip
        for s, e in result["eval"][p].items():
            row[f"success {s.upper()}"] = _fmt_rate(e)
        row["PCGrad trigger rate"] = f"{rate:.2f}" if rate is not None else "-"
        row["final action loss"] = f"{run['last'].get('action_loss', float('nan')):.4f}"
        rows.append(row)
    return rows


def split_rows(result: dict[str, Any]) -> list[dict[str, str]]:
    """Per policy and held-out setting (ID, OOD and its parts): the behavioural measures and the gap to ID."""
    rows = []
    gaps = result["diagnose"].get("gaps", {})
    for p, per in result["diagnose"]["results"].items():
        for s, r in per.items():
            rows.append({"policy": p, "setting": s, "episodes": str(r.get("episodes", "-")),
                         "action error": _fmt_ci(r.get("action_error"), 4),
                         "gap to ID": _fmt_ci(_get(gaps, p, s, "action_error"), 4) if s != "id" else "-",
                         "Soft-IoU": _fmt_ci(r.get("soft_iou")), "object Soft-IoU": _fmt_ci(r.get("object_soft_iou")),
                         "cue share": _fmt_ci(r.get("cue_share")), "cue area": _fmt_ci(r.get("cue_area")),
                         "distractor share": _fmt_ci(r.get("distractor_share"))})
    return rows


def contrasts(result: dict[str, Any], a: str = "direct", b: str = "afp") -> list[dict[str, Any]]:
    """``b - a`` per measure and setting, paired on episodes (diagnosis) or scene seeds (rollouts)."""
    from afp.diagnose.run import policy_contrast
    from afp.diagnose.stats import paired_success

    diag = result["diagnose"]["results"]
    if a not in diag or b not in diag:
        return []
    out = []
    for s in diag[a]:
        for m in ("action_error", "soft_iou", "object_soft_iou", "cue_share", "distractor_share"):
            c = policy_contrast(diag, a, b, m, s)
            if c is not None and c["pairs"]:
                out.append({"measure": m, "setting": s, "kind": "difference", **c})
        if s != "id":
            c = policy_contrast(diag, a, b, "action_error", s, base="id")
            if c is not None and c["pairs"]:
                out.append({"measure": "action_error gap to id", "setting": s, "kind": "difference of gaps", **c})
    for s in result["eval"].get(a, {}):
        if s not in result["eval"].get(b, {}):
            continue
        ra = {r["seed"]: bool(r["success"]) for r in result["eval"][a][s]["rollouts"]}
        rb = {r["seed"]: bool(r["success"]) for r in result["eval"][b][s]["rollouts"]}
        ps = paired_success(ra, rb)
        out.append({"measure": "success", "setting": s, "kind": "paired success", "mean": ps["diff"], **ps})
    return out


def _contrast_rows(cs: list[dict[str, Any]]) -> list[dict[str, str]]:
    rows = []
    for c in cs:
        digits = 4 if c["measure"].startswith("action_error") else 3
        extra = (f"AFP-only {c['only_b']}, direct-only {c['only_a']}, both {c['both']}; McNemar p = {c['mcnemar_p']:.3f}"
                 if c["kind"] == "paired success" else "")
        rows.append({"measure": c["measure"], "setting": c["setting"], "AFP - direct [95%]": _fmt_ci(c, digits),
                     "pairs": str(c["pairs"]), "note": extra})
    return rows


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def _excludes_zero(d: dict[str, Any]) -> bool:
    from afp.diagnose.stats import decides

    return decides(d)


def _sign_word(d: dict[str, Any], higher: str = "higher", lower: str = "lower") -> str:
    return higher if d["mean"] > 0 else (lower if d["mean"] < 0 else "the same")


def verdicts(result: dict[str, Any]) -> list[str]:
    """Plain sentences comparing AFP with direct, each decided by its 95% interval(s)."""
    out = []
    diag = result["diagnose"]["results"]
    from afp.diagnose.stats import MIN_UNITS

    for s in ("id", "ood"):
        if s not in diag["afp"] or s not in diag["direct"]:
            continue
        a, d = diag["afp"][s]["soft_iou"], diag["direct"][s]["soft_iou"]
        if a["n"] and d["n"]:
            few = min(a.get("episodes", MIN_UNITS), d.get("episodes", MIN_UNITS)) < MIN_UNITS
            sep = not few and not _overlap((a["lo"], a["hi"]), (d["lo"], d["hi"]))
            better = "higher" if a["mean"] > d["mean"] else "lower"
            out.append(f"Grounding, {s.upper()}: AFP's Soft-IoU is {better} than direct's ({a['mean']:.3f} vs {d['mean']:.3f}); "
                       + ("the 95% intervals do not overlap." if sep else
                          f"too few held-out episodes (< {MIN_UNITS}) to separate them." if few else
                          "the 95% intervals overlap, so this sample does not separate them."))
    cs = contrasts(result)
    by = {(c["measure"], c["setting"]): c for c in cs}
    for s in diag["direct"]:
        c = by.get(("object_soft_iou", s))
        if c is not None and s in ("id", "ood"):
            out.append(f"Grounding on the task objects alone (no robot), {s.upper()}: AFP minus direct Soft-IoU = {_fmt_ci(c)}; "
                       + (f"AFP is {_sign_word(c)}." if _excludes_zero(c) else "no difference shown (the interval includes 0, or too few pairs)."))
    for s in diag["direct"]:
        c = by.get(("action_error", s))
        if c is not None:
            out.append(f"Open-loop action error, {s}: AFP minus direct = {_fmt_ci(c, 4)} (paired over {c['pairs']} episodes); "
                       + (f"AFP's error is {_sign_word(c)}." if _excludes_zero(c) else "no difference shown (the interval includes 0, or too few pairs)."))
    gaps = result["diagnose"].get("gaps", {})
    for p in ("direct", "afp"):
        for s, g in gaps.get(p, {}).items():
            ae = g.get("action_error")
            if ae is None or not ae["pairs"]:
                continue
            out.append(f"Cost of the shift for {p}, {s} minus id action error = {_fmt_ci(ae, 4)}; "
                       + ((f"the shift {'raises' if ae['mean'] > 0 else 'lowers'} its error.") if _excludes_zero(ae)
                          else "no cost shown (the interval includes 0, or too few pairs)."))
    for s in diag["direct"]:
        c = by.get(("action_error gap to id", s))
        if c is not None:
            out.append(f"Does AFP lose less under {s}? AFP's gap minus direct's = {_fmt_ci(c, 4)}; "
                       + ((f"AFP's gap is {_sign_word(c, 'larger', 'smaller')}.") if _excludes_zero(c)
                          else "no difference shown (the interval includes 0, or too few pairs)."))
    for s in diag["direct"]:
        dc, ac = diag["direct"][s].get("cue_share"), diag["afp"][s].get("cue_share")
        c = by.get(("cue_share", s))
        if dc and ac and c is not None:
            area = diag["direct"][s].get("cue_area", {}).get("mean", float("nan"))
            out.append(f"Attention on the shortcut cue, {s}: direct {dc['mean']:.3f}, AFP {ac['mean']:.3f} (uniform attention would give "
                       f"{area:.3f}); AFP minus direct = {_fmt_ci(c)}: "
                       + (f"AFP looks at the cue {'more' if c['mean'] > 0 else 'less'}." if _excludes_zero(c) else "no difference shown."))
    for c in cs:
        if c["kind"] != "paired success":
            continue
        s = c["setting"]
        a, d = result["eval"]["afp"][s], result["eval"]["direct"][s]
        out.append(f"Success, {s.upper()}: AFP {a['successes']}/{a['episodes']} vs direct {d['successes']}/{d['episodes']}; "
                   f"paired on {c['pairs']} shared scene seeds the difference is {_fmt_ci(c, 2)} (McNemar p = {c['mcnemar_p']:.3f}); "
                   + ("the interval excludes 0." if _excludes_zero(c) else "no difference shown at this number of rollouts (the interval includes 0, or too few pairs)."))
    if all(result["eval"][p][s]["successes"] == 0 for p in result["eval"] for s in result["eval"][p]):
        out.append("Neither policy solved any rollout: at this training budget the success comparison says nothing about AFP.")
    return out


def _img(path: str | Path | None, alt: str, width: str = "100%") -> str:
    if not path or not Path(path).exists():
        return f"<p class='missing'>({html.escape(alt)}: not produced)</p>"
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f"<img alt='{html.escape(alt)}' src='data:image/png;base64,{data}' style='max-width:{width}'>"


def _table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    head = "".join(f"<th>{html.escape(str(k))}</th>" for k in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in r.values()) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"



def page_start(title: str, heading: str, result: dict[str, Any], quick_note: str) -> list[str]:
    """The report page's opening parts: head with :data:`CSS`, heading, and ``quick_note`` in the --quick banner."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title><style>{CSS}</style></head><body>",
             f"<h1>{heading}</h1>"]
    if result["config"]["preset"] == "quick":
        parts.append(f"<p class='quick'><b>--quick run</b>: {quick_note}</p>")
    return parts


def write_report(out: Path, result: dict[str, Any], render: Any) -> dict[str, Any]:
    """``report.json`` (every number) and ``render(result)`` as ``report.html`` in ``out``, each written atomically."""
    atomic_write_text(out / "report.json", json.dumps(result, indent=2, default=str))
    atomic_write_text(out / "report.html", render(result))
    return result

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1250px;margin:2em auto;padding:0 1em;color:#222}
h1{font-size:1.6em} h2{margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:.2em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em} td,th{border:1px solid #ccc;padding:.3em .6em;text-align:left}
th{background:#f3f3f3} .note{color:#555;font-size:.92em} .verdict li{margin:.3em 0} .missing{color:#a00}
code{background:#f5f5f5;padding:0 .25em} .strip{margin:.4em 0} .quick{background:#fff3cd;padding:.6em;border:1px solid #e0c36b}
"""


def _setup_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    c = result["config"]
    col = result["collected"]
    rows = [
        {"item": "task", "value": f"{c['data']['task']} — \"{col['train']['instruction']}\""},
        {"item": "cameras, image size", "value": f"{', '.join(c['data']['cameras'])}; {c['data']['size']} px"},
        {"item": "fine-tuning set", "value": f"{col['train']['episodes']} ID episodes, {col['train']['frames']} frames, seeds {col['train']['kept_seeds'][:1]}.. (expert failures {col['train']['failures']})"},
        {"item": "masker labelled set", "value": f"{col['masker']['episodes']} ID episodes, seeds from {c['data']['masker_seed']}"},
        {"item": "held-out diagnosis sets", "value": ", ".join(f"{v['episodes']} {k.removeprefix('heldout_')}" for k, v in col.items() if k.startswith("heldout_")) + f" episodes, same seeds from {c['data']['diag_seed']} (same layouts; OOD moves the cue and adds 3-5 distractors)"},
        {"item": "masks the AFP run trains on", "value": "predicted by the masker" if c["masks"] == "predicted" else "ground truth (--masks gt)"},
        {"item": "policy", "value": f"{c['policy']['adapter']} (ACT adapter), overrides {c['policy']['overrides'] or 'none'}"},
        {"item": "fine-tuning budget (both runs)", "value": f"{c['policy']['steps']} steps, batch {c['policy']['batch_size']}, lr {c['policy']['lr']}, " + (f"training seeds {c['policy']['seeds']} (each fine-tunes both policies)" if c["policy"].get("seeds") else f"seed {c['policy']['seed']}")},
        {"item": "AFP run", "value": f"lambda {c['policy']['lam']}, mode {c['policy']['mode']}"},
        {"item": "rollouts", "value": f"{c['eval']['episodes']} per policy and setting, scene seeds {c['eval']['seed']}.. (identical for both policies), horizon {c['eval']['horizon'] or 'task default'}"
                                         + "".join(f", {k}={v}" for k, v in (c['eval'].get('policy_overrides') or {}).items())},
        {"item": "diagnosis", "value": f"{c['eval']['diag_frames']} seeded frames per setting over {c['data']['diag_episodes']} episodes; Soft-IoU, EMD (full and object-only masks), cue/distractor attention share, open-loop action error; 95% bootstrap intervals resampling episodes"},
        {"item": "machine", "value": ", ".join(f"{k} {v}" for k, v in result["machine"].items())},
    ]  # fmt: skip
    runs = [r for run in ([result] if "finetune" in result else result.get("per_seed", {}).values())
            for r in run["finetune"].values()]
    elsewhere = {json.dumps(r["device"], sort_keys=True): r["device"] for r in runs if r.get("device")}
    for d in elsewhere.values():  # the gpu preset's fine-tunes, run on a device machine (afp.demo.gpu)
        rows.append({"item": "fine-tunes trained on", "value": f"{d.get('gpu') or 'cpu'} (torch {d.get('torch')}, CUDA "
                     f"{d.get('cuda')}, {d.get('parallel_runs', 1)} runs at once); the rest on the machine above"})
    return rows


def _run_figures(run: dict[str, Any], fig: Path) -> dict[str, str]:
    """One seed's two runs: their training curves and the behavioural measures, drawn into ``fig``."""
    return {
        "curves": str(figures.curves_figure({p: Path(r["log"]) for p, r in run["finetune"].items()}, fig / "curves.png")),
        "measures": str(figures.measures_figure(run["diagnose"]["results"], fig / "measures.png")),
    }


def _fill_run(run: dict[str, Any]) -> None:
    """Add the tables and verdicts of one seed's runs (``finetune``, ``diagnose``, ``eval``) to ``run``."""
    run["headline"] = headline(run)
    run["splits"] = split_rows(run)
    run["contrasts"] = contrasts(run)
    run["verdicts"] = verdicts(run)


def build_report(result: dict[str, Any], paths: Any) -> dict[str, Any]:
    """Draw the figures, write ``report.json`` and ``report.html``; return the result with the headline.

    With several training seeds (``result["per_seed"]``) every seed gets the single-seed tables and figures,
    and ``result["seeds"]`` the across-seed table (:mod:`afp.demo.seeds`) whose verdicts lead the report.
    """
    cams = result["config"]["data"]["cameras"]
    fig = paths.figures
    predicted = Path(result["masker"]["predict"]["store"]) if result.get("masker") else None
    result["figures"] = {
        "scenes": str(figures.scenes_figure({s: paths.diag[s] for s in ("id", "ood")}, cams, fig / "scenes.png")),
        "masks": str(figures.masks_figure(paths.train_set, predicted, cams, fig / "masks.png")),
    }
    if "per_seed" not in result:
        result["figures"].update(_run_figures(result, fig))
        _fill_run(result)
        return write_report(paths.out, result, render_html)
    from afp.demo.seeds import across_seeds, seed_verdicts, seeds_figure

    for k, run in result["per_seed"].items():
        run["figures"] = _run_figures(run, paths.for_seed(int(k)).run_figures)
        _fill_run(run)
    result["seeds"] = across_seeds(result["per_seed"], list(dict.fromkeys(result["config"]["eval"]["settings"])))
    result["seeds"]["verdicts"] = result["verdicts"] = seed_verdicts(result["seeds"])
    seeds_png = seeds_figure(result["seeds"], fig / "seeds.png")
    if seeds_png is not None:
        result["figures"]["seeds"] = str(seeds_png)
    return write_report(paths.out, result, render_html)


def _headline_parts(run: dict[str, Any], title: str) -> list[str]:
    parts = [f"<h2>{html.escape(title)}</h2>" + _table(run["headline"])]
    parts.append("<p class='note'>Soft-IoU (higher is better) and EMD in token cells (lower is better) against ground-truth "
                 "masks (objects + robot; 'object': the task objects alone) on held-out frames: mean [95% interval, bootstrap over episodes]. "
                 "Action error: open-loop, lower is better. Success: successes/rollouts = rate [Wilson 95% interval]. "
                 "PCGrad trigger rate: fraction of AFP steps whose gradients conflicted and were projected.</p>")
    parts.append("<ul class='verdict'>" + "".join(f"<li>{html.escape(v)}</li>" for v in run["verdicts"]) + "</ul>")
    return parts


def _shift_parts(run: dict[str, Any], measures_png: str, suffix: str) -> list[str]:
    parts = [f"<h2>Behaviour under shift: ID, OOD and its parts{html.escape(suffix)}</h2>" + _table(run["splits"])]
    parts.append("<p class='note'>Held-out demonstrations with the same scene seeds in every setting (the same layouts). "
                 "ood_cue: the cue moved, no distractors; ood_distractors: distractors, the cue at its ID place; ood: both. "
                 "Action error: the policy's open-loop L1 on normalised actions against the scripted expert's action chunk. "
                 "Cue/distractor share: attention mass on those pixels; cue area: what uniform attention would put there. "
                 "Gap to ID: paired over episodes. Every interval resamples episodes (2000 bootstrap draws), never frames.</p>")
    parts.append(_img(measures_png, "behavioural measures"))
    parts.append(f"<h2>AFP minus direct, paired{html.escape(suffix)}</h2>" + _table(_contrast_rows(run["contrasts"])))
    return parts


def _shared_parts(result: dict[str, Any]) -> list[str]:
    """Setup, scenes and masks: what every run (and every seed) shares."""
    c = result["config"]
    parts = ["<h2>Setup</h2>" + _table(_setup_rows(result))]
    parts.append("<h2>Scenes: ID and OOD</h2>" + _img(result["figures"]["scenes"], "scenes"))
    mk = result.get("masker")
    if mk:
        q = mk["predict"]["quality_vs_ground_truth"]
        parts.append("<h2>Masks: the masker's predictions</h2>"
                     f"<p>Masker ({c['masker']['preset']} preset, {mk['train']['steps']} steps, backbone {html.escape(str(mk['train']['backbone']))}) "
                     f"trained on the {result['collected']['masker']['episodes']} labelled episodes only. On the fine-tuning set it never saw: "
                     f"Soft-IoU vs ground truth {_fmt_ci(q['soft_iou'])}, mean absolute error {_fmt_ci(q['mae'], 4)} over {q['frames']} camera frames "
                     f"(95% t-interval over {q.get('episodes', '?')} episodes). "
                     f"Prediction speed {mk['predict']['frames_per_second']:.1f} frames/s.</p>")
    parts.append(_img(result["figures"]["masks"], "masks"))
    return parts


def _run_picture_parts(run: dict[str, Any], curves_png: str, suffix: str) -> list[str]:
    """Attention overlays, training curves and rollout strips of one seed's two runs."""
    s_ = html.escape(suffix)
    parts = [f"<h2>Attention: where each policy looks{s_}</h2><p class='note'>Per camera: ground-truth mask, then the policy's "
             "image-token attention (averaged over decoder layers, heads and action queries), on the same held-out frames "
             "for both policies; ID and OOD side by side.</p>" + _img(run["diagnose"]["overlays"], "attention overlays")]
    parts.append(f"<h2>Training curves{s_}</h2>" + _img(curves_png, "curves"))
    parts.append(f"<h2>Closed-loop rollouts{s_}</h2><p class='note'>Each strip: evenly spaced agentview frames of one rollout; the bar "
                 "under it is green for success, red for failure.</p>")
    for p, per in run["eval"].items():
        for s, e in per.items():
            parts.append(f"<h3>{html.escape(p)} — {s.upper()}: {html.escape(_fmt_rate(e))}</h3>")
            for label, strip in figures.rollout_strips(e, 2):
                parts.append(f"<div class='strip'><div class='note'>{html.escape(label)}</div>{_img(strip, label)}</div>")
    return parts


def _seeds_parts(result: dict[str, Any]) -> list[str]:
    from afp.demo.seeds import pooled_rows, seed_rows
    from afp.diagnose.stats import MIN_UNITS

    sec = result["seeds"]
    parts = [f"<h2>Across {sec['n']} training seeds: direct vs AFP</h2>" + _table(seed_rows(sec))]
    parts.append("<p class='note'>Each seed fine-tunes both policies once (same data, same budget; the seed sets initial "
                 "weights and batch order). Per seed: that seed's mean, as in its headline below. Mean [95% t-interval]: "
                 "Student's t over the seeds' values (n - 1 degrees of freedom; t = 4.303 for 3 seeds, 12.71 for 2): it "
                 "resamples training seeds, not frames or episodes. 'AFP - direct': the difference per seed, paired on the "
                 "seed. Verdicts claim a difference only where the two policies' intervals do not overlap and rest on at "
                 f"least {MIN_UNITS} seeds.</p>")
    parts.append("<ul class='verdict'>" + "".join(f"<li>{html.escape(v)}</li>" for v in result["verdicts"]) + "</ul>")
    if result.get("figures", {}).get("seeds"):
        parts.append(_img(result["figures"]["seeds"], "measures across training seeds"))
    if sec["success_pooled"]:
        parts.append("<h3>Success pooled over seeds, paired</h3>" + _table(pooled_rows(sec)))
        parts.append("<p class='note'>AFP minus direct success on every (training seed, scene seed) pair both were rolled out "
                     "on: paired bootstrap interval and exact McNemar p-value on the discordant pairs. This interval resamples "
                     "rollouts and treats the seeds' rollouts as independent; the across-seed success rows above are the ones "
                     "that account for the spread between seeds.</p>")
    return parts


def _tail_parts(result: dict[str, Any]) -> list[str]:
    times = [{"stage": s["title"] + (f" (on the {s['where']}, in parallel)" if s.get("where") else ""),
              "seconds": f"{s['seconds']:.1f}"} for s in result["stages"]]
    here = " on this machine" if result.get("device_stages_seconds") else ""
    times.append({"stage": f"total (all stages{here})", "seconds": f"{result['stages_total_seconds']:.1f}"})
    return ["<h2>Wall time per stage</h2>" + _table(times),
            "<h2>Reproduce</h2><p>The full configuration is in <code>report.json</code> (<code>config</code>) and "
            f"<code>demo_config.json</code>; fingerprint <code>{result['fingerprint']}</code>. "
            "Every stage's outputs (datasets, masker, both runs with logs and checkpoints, diagnosis, rollouts) are in this folder.</p>",
            "</body></html>"]


def render_html(result: dict[str, Any]) -> str:
    parts = page_start("afp demo report", "afp demo: does AFP reduce shortcut learning here?", result,
                       "a handful of episodes and optimiser steps. It checks that the pipeline runs end to end; "
                       "its numbers say nothing about AFP.")
    if "per_seed" not in result:
        figs = result["figures"]
        parts += _headline_parts(result, "Headline: direct vs AFP")
        parts += _shift_parts(result, figs["measures"], "")
        parts += _shared_parts(result)
        parts += _run_picture_parts(result, figs["curves"], "")
    else:
        parts += _seeds_parts(result)
        parts += _shared_parts(result)
        for k, run in result["per_seed"].items():
            suffix = f" (training seed {k})"
            parts += _headline_parts(run, f"Headline: direct vs AFP{suffix}")
            parts += _shift_parts(run, run["figures"]["measures"], suffix)
            parts += _run_picture_parts(run, run["figures"]["curves"], suffix)
    parts += _tail_parts(result)
    return "\n".join(parts)
