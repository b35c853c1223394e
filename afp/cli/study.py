"""``afp study``: the paper's ablations and convergence curves (and options beyond it) in one report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.options import out_option, set_option
from afp.cli.staged import run_staged


def study_cmd(
    quick: Annotated[bool, typer.Option("--quick", help="Tiny everything (3 arms, a few steps): checks the study runs, not the science.")] = False,
    out: Annotated[Optional[Path], out_option("Output folder (default runs/study, or runs/study_quick).")] = None,
    arms: Annotated[Optional[str], typer.Option("--arms", help="Comma-separated arm names to keep (of the preset's), e.g. direct,afp_gt,shuffled.")] = None,
    set_: Annotated[Optional[list[str]], set_option("Override a study field: policy.steps=2000, eval.eval_every=250.")] = None,
    fresh: Annotated[bool, typer.Option("--fresh", help="Delete --out first instead of resuming the stages finished there.")] = False,
) -> None:
    """Arms (mask source, loss design, beyond-paper options), each fine-tuned alike, evaluated at every
    saved step (convergence) and compared with the reference arm; report.html + report.json.

    Re-running the same command resumes: finished stages are reused, an interrupted fine-tune continues.
    """
    from rich.console import Console
    from rich.table import Table

    from afp.config import parse_set
    from afp.study import StudyError
    from afp.study.config import study_config

    console = Console(soft_wrap=True)
    err = Console(stderr=True, soft_wrap=True)
    overrides = parse_set(set_ or [])
    cfg = study_config(quick, overrides)
    if arms:
        want = [a.strip() for a in arms.split(",") if a.strip()]
        known = {a.name: a for a in cfg.arms}
        unknown = [a for a in want if a not in known]
        if unknown:
            raise StudyError(f"--arms: unknown arm(s) {unknown}; this preset's arms: {', '.join(known)}")
        data = cfg.model_dump(mode="json")
        data["arms"] = [known[a].model_dump(mode="json") for a in want]
        if cfg.reference not in want:
            data["reference"] = want[0]
        data["eval"]["curve_arms"] = [a for a in cfg.eval.curve_arms if a in want]  # the kept ones' curves
        cfg = type(cfg).model_validate(data)
    out = out or Path("runs") / ("study_quick" if quick else "study")

    from afp.study.pipeline import run_study

    result = run_staged("study", run_study, cfg, out, fresh=fresh, console=console, err=err)
    table = Table(title=f"afp study ({cfg.preset}) on {cfg.data.task}: final step, 95% intervals over held-out episodes")
    cols = ["arm", "masks", "mode", "lambda", "Soft-IoU OOD", "action error OOD", "gap OOD-ID"]
    for c in cols:
        table.add_column(c)
    for r in result["table"]:
        table.add_row(*(r[c] for c in cols))
    console.print(table)
    for v in result["verdicts"]:
        console.print(f"- {v}", highlight=False)
    console.print(f"stages took {result['stages_total_seconds'] / 60:.1f} min in all; report: {out / 'report.html'} (JSON: {out / 'report.json'})")


def register(app: typer.Typer) -> None:
    app.command("study")(study_cmd)
