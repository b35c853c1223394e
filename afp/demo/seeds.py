"""Across training seeds: each main measure per seed, its mean with a t-interval over seeds, and success pooled.

One fine-tune per policy is one draw of the training randomness (initial weights, batch order, dropout).
A per-seed report's intervals resample held-out episodes *given* that one run; they say nothing about where
a run with another seed would land. Here each seed's value (the per-seed report's mean) is one observation,
and the interval is Student's t over those observations: ``mean +- t(n-1) * sd / sqrt(n)`` (``t`` = 4.303 for
3 seeds, 12.71 for 2). It resamples seeds, not frames or episodes.

Closed-loop success is also compared pooled: the paired AFP-vs-direct comparison of the per-seed report
(:func:`afp.diagnose.stats.paired_success`, bootstrap + exact McNemar) run on every (training seed, scene seed)
pair at once. That pooled interval resamples rollouts, treating the seeds' rollouts as independent; the
across-seed row of the success rate is the one that accounts for seed-to-seed spread.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from afp.diagnose.stats import MIN_UNITS, decides, mean_ci, paired_success

POLICIES = ("direct", "afp")
LEVEL = 0.95


def t_interval(values: Sequence[float | None], level: float = LEVEL) -> dict[str, Any]:
    """Mean of the finite ``values`` and their Student-t interval, with ``t`` and the sample ``sd`` shown.

    ``None``/NaN values (a measure a seed could not score) are left out and counted in ``n_excluded``;
    with one value left the interval is that point and ``t`` is NaN: one seed says nothing about spread.
    """
    from scipy import stats

    vals = [float("nan") if v is None else float(v) for v in values]
    out: dict[str, Any] = mean_ci(vals, level)
    finite = [v for v in vals if math.isfinite(v)]
    n = len(finite)
    out["t"] = float(stats.t.ppf(0.5 + level / 2, n - 1)) if n >= 2 else float("nan")
    out["sd"] = float(np.std(finite, ddof=1)) if n >= 2 else float("nan")
    out["level"] = level
    return out


def _mean(*keys: str) -> Callable[[dict[str, Any], str], float | None]:
    """A getter of one per-seed value: ``diagnose[keys[0]][policy][keys[1:]...]["mean"]``."""

    def get(run: dict[str, Any], policy: str) -> float | None:
        node: Any = run["diagnose"].get(keys[0], {}).get(policy)
        for k in (*keys[1:], "mean"):
            if not isinstance(node, dict) or k not in node:
                return None
            node = node[k]
        return None if node is None else float(node)

    return get


def _success(setting: str) -> Callable[[dict[str, Any], str], float | None]:
    def get(run: dict[str, Any], policy: str) -> float | None:
        e = run["eval"].get(policy, {}).get(setting)
        return None if e is None else float(e["success_rate"])

    return get


def measures(eval_settings: Sequence[str]) -> list[tuple[str, Callable[[dict[str, Any], str], float | None], int]]:
    """(label, getter, digits) of every measure the across-seed table shows, in the headline's order."""
    rows: list[tuple[str, Callable[[dict[str, Any], str], float | None], int]] = []
    for label, m in (("Soft-IoU", "soft_iou"), ("object Soft-IoU", "object_soft_iou"), ("EMD", "emd")):
        rows += [(f"{label} {s.upper()}", _mean("results", s, m), 3) for s in ("id", "ood")]
    rows += [(f"action error {s.upper()}", _mean("results", s, "action_error"), 4) for s in ("id", "ood")]
    rows.append(("action error gap OOD-ID", _mean("gaps", "ood", "action_error"), 4))
    rows += [(f"cue share {s.upper()}", _mean("results", s, "cue_share"), 3) for s in ("id", "ood")]
    rows += [(f"success {s.upper()}", _success(s), 2) for s in eval_settings]
    return rows


def across_seeds(per_seed: dict[str, dict[str, Any]], eval_settings: Sequence[str]) -> dict[str, Any]:
    """The ``seeds`` section of report.json: per measure and policy the per-seed values and their
    t-interval, AFP minus direct per seed (paired on the seed) with its t-interval, and pooled success."""
    seeds = list(per_seed)
    table: dict[str, Any] = {}
    for label, get, digits in measures(eval_settings):
        per = {p: {k: get(per_seed[k], p) for k in seeds} for p in POLICIES}
        if all(v is None for p in POLICIES for v in per[p].values()):
            continue  # e.g. cue share on a task without a cue
        diff = {k: (per["afp"][k] - per["direct"][k]) if None not in (per["afp"][k], per["direct"][k]) else None
                for k in seeds}
        table[label] = {"digits": digits,
                        **{p: {"per_seed": per[p], **t_interval(list(per[p].values()))} for p in POLICIES},
                        "afp_minus_direct": {"per_seed": diff, **t_interval(list(diff.values()))}}
    return {"training_seeds": [int(k) for k in seeds], "n": len(seeds), "level": LEVEL,
            "method": "per-seed values (each the per-seed report's mean); mean and Student-t 95% interval over "
                      "training seeds (n - 1 degrees of freedom): resamples seeds, not frames or episodes",
            "measures": table, "success_pooled": pooled_success(per_seed, eval_settings)}


def pooled_success(per_seed: dict[str, dict[str, Any]], eval_settings: Sequence[str]) -> dict[str, Any]:
    """AFP vs direct success per setting, paired on (training seed, scene seed) over all seeds at once."""
    out: dict[str, Any] = {}
    for s in eval_settings:
        pairs: dict[str, dict[tuple[str, int], bool]] = {p: {} for p in POLICIES}
        for k, run in per_seed.items():
            for p in POLICIES:
                e = run["eval"].get(p, {}).get(s)
                for r in (e or {}).get("rollouts", []):
                    pairs[p][(k, int(r["seed"]))] = bool(r["success"])
        if not pairs["direct"] or not pairs["afp"]:
            continue
        ps = paired_success(pairs["direct"], pairs["afp"])
        out[s] = {**{p: {"successes": sum(pairs[p].values()), "rollouts": len(pairs[p])} for p in POLICIES},
                  "mean": ps["diff"], **ps,
                  "method": ps["method"] + "; pooled over training seeds (resamples rollouts, not seeds)"}
    return out


def _fmt(d: dict[str, Any], digits: int) -> str:
    if d.get("mean") is None or not math.isfinite(d["mean"]):
        return "n/a"
    if d["n"] < 2:
        return f"{d['mean']:.{digits}f} (one seed)"
    return f"{d['mean']:.{digits}f} [{d['lo']:.{digits}f}, {d['hi']:.{digits}f}]"


def _fmt_pooled(c: dict[str, Any]) -> str:
    if not math.isfinite(c["lo"]):
        return "n/a"
    return f"{c['mean']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]"


def _num(v: float | None, digits: int) -> str:
    return f"{v:.{digits}f}" if v is not None and math.isfinite(v) else "n/a"


def seed_rows(section: dict[str, Any]) -> list[dict[str, str]]:
    """The across-seed table: one row per measure and policy, then AFP minus direct (paired on the seed)."""
    seeds = [str(k) for k in section["training_seeds"]]
    rows = []
    for label, m in section["measures"].items():
        for who, key in (("direct", "direct"), ("afp", "afp"), ("AFP - direct", "afp_minus_direct")):
            d = m[key]
            row = {"measure": label, "policy": who}
            row.update({f"seed {k}": _num(d["per_seed"][k], m["digits"]) for k in seeds})
            row["mean [95% t over seeds]"] = _fmt(d, m["digits"])
            rows.append(row)
    return rows


def pooled_rows(section: dict[str, Any]) -> list[dict[str, str]]:
    rows = []
    for s, c in section["success_pooled"].items():
        rows.append({"setting": s, "AFP": f"{c['afp']['successes']}/{c['afp']['rollouts']}",
                     "direct": f"{c['direct']['successes']}/{c['direct']['rollouts']}",
                     "AFP - direct [95%]": _fmt_pooled(c), "pairs": str(c["pairs"]),
                     "note": f"AFP-only {c['only_b']}, direct-only {c['only_a']}, both {c['both']}; "
                             f"McNemar p = {c['mcnemar_p']:.3f}"})
    return rows


def _overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a["lo"] <= b["hi"] and b["lo"] <= a["hi"]


def seed_verdicts(section: dict[str, Any]) -> list[str]:
    """One sentence per measure, decided by the two policies' t-intervals over seeds, and where those overlap by
    the paired per-seed difference's t-interval (and pooled success)."""
    n = section["n"]
    out = []
    for label, m in section["measures"].items():
        a, d, digits = m["afp"], m["direct"], m["digits"]
        if not (math.isfinite(a["mean"]) and math.isfinite(d["mean"])):
            continue
        head = (f"{label} across {min(a['n'], d['n'])} training seeds: AFP {_fmt(a, digits)} vs direct {_fmt(d, digits)} "
                "(mean [95% t-interval over seeds]); ")
        if min(a["n"], d["n"]) < MIN_UNITS:
            out.append(head + f"no difference resolved: fewer than {MIN_UNITS} seeds with a value decide nothing.")
        elif _overlap(a, d):
            # The design pairs the policies by seed (same data order and init seed), so a difference every seed
            # shows can be resolved while seed-to-seed spread makes the two intervals overlap: say both.
            diff = m.get("afp_minus_direct")
            if diff and diff["n"] >= MIN_UNITS and math.isfinite(diff["lo"]) and (diff["lo"] > 0 or diff["hi"] < 0):
                vals = [v for v in diff["per_seed"].values() if v is not None and math.isfinite(v)]
                lower = diff["hi"] < 0
                same = sum((v < 0) if lower else (v > 0) for v in vals)
                out.append(head + f"the two intervals overlap, but paired seed by seed AFP minus direct is {_fmt(diff, digits)}, "
                           f"which excludes 0 (AFP {'lower' if lower else 'higher'} in {same} of {len(vals)} seeds).")
            else:
                out.append(head + "no difference resolved (the intervals overlap).")
        else:
            out.append(head + f"AFP's is {'higher' if a['mean'] > d['mean'] else 'lower'}; the intervals do not overlap.")
    for s, c in section["success_pooled"].items():
        out.append(f"Success, {s.upper()}, pooled over {n} training seeds: AFP {c['afp']['successes']}/{c['afp']['rollouts']} vs "
                   f"direct {c['direct']['successes']}/{c['direct']['rollouts']}; paired on {c['pairs']} (training seed, scene seed) "
                   f"pairs the difference is {_fmt_pooled(c)} (McNemar p = {c['mcnemar_p']:.3f}); "
                   + ("the interval excludes 0." if decides(c) else "no difference resolved (the interval includes 0, or too few pairs)."))
    pooled = section["success_pooled"].values()
    if pooled and all(c[p]["successes"] == 0 for c in pooled for p in POLICIES):
        out.append("Neither policy solved any rollout with any seed: the success comparison says nothing about AFP.")
    return out


#: Panels of the across-seed figure (the headline's measures; success rows are added per rollout setting).
FIGURE_MEASURES = ("Soft-IoU ID", "Soft-IoU OOD", "object Soft-IoU OOD", "action error ID", "action error OOD",
                   "action error gap OOD-ID", "cue share ID", "cue share OOD")


def seeds_figure(section: dict[str, Any], png: Path) -> Path | None:
    """One panel per main measure: each seed's direct and AFP values joined by a line (paired on the seed),
    and each policy's mean with its t-interval over seeds, so a reader sees the spread the table summarises."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = section["measures"]
    labels = [m for m in FIGURE_MEASURES if m in table] + [m for m in table if m.startswith("success ")]
    if not labels:
        return None
    cols = min(5, len(labels))
    rows = math.ceil(len(labels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.6 * rows), squeeze=False)
    colors = {"direct": "#4c72b0", "afp": "#d0471b"}
    for ax, label in zip(axes.flat, labels):
        m = table[label]
        seeds = list(m["direct"]["per_seed"])
        for k in seeds:
            ys = [m[p]["per_seed"].get(k) for p in POLICIES]
            if None not in ys:
                ax.plot([0, 1], ys, color="#999999", lw=0.8, zorder=1)
        for x, p in enumerate(POLICIES):
            vals = [v for v in m[p]["per_seed"].values() if v is not None]
            ax.scatter([x] * len(vals), vals, color=colors[p], s=14, zorder=2)
            d = m[p]
            if math.isfinite(d["mean"]):
                lo, hi = (d["lo"], d["hi"]) if math.isfinite(d["lo"]) else (d["mean"], d["mean"])
                ax.errorbar([x + 0.12], [d["mean"]], yerr=[[d["mean"] - lo], [hi - d["mean"]]], fmt="s",
                            color=colors[p], ms=4, capsize=3, zorder=3)
        ax.set_xticks([0, 1])
        ax.set_xticklabels(["direct", "AFP"], fontsize=8)
        ax.set_xlim(-0.4, 1.5)
        ax.set_title(label, fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(labels):]:
        ax.axis("off")
    fig.suptitle(f"{section['n']} training seeds: dots per seed (lines pair a seed's runs), squares mean "
                 "with 95% t-interval over seeds", fontsize=9)
    fig.tight_layout()
    out = Path(png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
