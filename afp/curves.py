"""Training-curve PNGs from a JSONL log (action loss, AFP loss, PCGrad cosine and projection rate)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a crash; the rest of the log is still useful
    return rows


def plot_curves(rows: Iterable[dict[str, Any]], out_png: Path, title: str = "") -> Path | None:
    """Four panels: action loss, AFP loss, gradient cosine, PCGrad projection rate. Returns the path."""
    return plot_runs({"": rows}, out_png, title)


PANELS = (
    ("action_loss", "action loss", "log"),
    ("afp_loss", "AFP loss", "log"),
    ("cosine", "cos(g_act, g_afp)", "linear"),
    ("projection_rate", "PCGrad projection rate (window)", "linear"),
)


def plot_runs(runs: Mapping[str, Iterable[dict[str, Any]]], out_png: Path, title: str = "",
              colours: Mapping[str, str] | None = None) -> Path | None:
    """The same four panels with one line per run (labelled when there is more than one run)."""
    runs = {name: [r for r in rows if "step" in r] for name, rows in runs.items()}
    if not any(runs.values()):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, (key, label, scale) in zip(axes, PANELS):
        plotted = []
        for name, rows in runs.items():
            pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float)) and r[key] == r[key]]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], lw=1.5, label=name or None,
                        color=(colours or {}).get(name))
                plotted += pts
        if plotted:
            if scale == "log" and all(p[1] > 0 for p in plotted):
                ax.set_yscale("log")
            if any(name for name in runs):
                ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes, color="grey")
        if key == "cosine":
            ax.axhline(0, color="grey", lw=0.8)
        ax.set_title(label)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
