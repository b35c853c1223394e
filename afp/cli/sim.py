"""``afp sim``: the simulated ID/OOD benchmark (tasks, demonstrations, closed-loop evaluation)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from afp.cli.errors import AfpTyper
from afp.cli.options import JsonOpt, adapter_option, device_option, out_option, seed_option

app = AfpTyper(
    name="sim",
    help="Simulated ID/OOD benchmark on robosuite: tasks, scripted demonstrations with ground-truth masks, rollouts.",
    no_args_is_help=True,
)

TaskOpt = Annotated[str, typer.Option("--task", "-t", help="Task name (see `afp sim tasks`).")]
SettingOpt = Annotated[str, typer.Option("--setting", help="id (training scenes) or ood (with distractors).")]
SeedOpt = Annotated[int, seed_option("First episode seed; episode i uses seed + i.")]


@app.command("tasks")
def tasks_cmd(
    as_json: JsonOpt = False,
    measure: Annotated[int, typer.Option("--measure", help="Re-measure each expert over N episodes per setting (slow).")] = 0,
    task: Annotated[Optional[str], typer.Option("--task", "-t", help="Only this task (with --measure).")] = None,
    seed: SeedOpt = 0,
    write: Annotated[Optional[Path], typer.Option("--write", help="With --measure: save the results JSON here.")] = None,
) -> None:
    """List the benchmark tasks with cameras, horizon and the scripted expert's measured success."""
    from rich.console import Console
    from rich.table import Table

    from afp.sim.tasks import TASKS, get_task, measured_expert_success

    names = list(TASKS) if task is None else [get_task(task).name]
    results = measured_expert_success()
    if measure > 0:
        from afp.sim.measure import measure_expert

        for name in names:
            results[name] = measure_expert(name, measure, seed)
            Console(stderr=True).print(f"measured {name}: {results[name]}")
        if write is not None:
            write.write_text(json.dumps(results, indent=2) + "\n")
    rows = []
    for name in names:
        t = TASKS[name]
        m = results.get(name, {})
        rows.append({
            "name": name, "title": t.title, "instruction": t.instruction, "cameras": list(t.cameras), "horizon": t.horizon,
            "init_distribution": t.init_distribution, "expert": m or None,
        })  # fmt: skip
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    table = Table(title="afp sim tasks (expert success: successes/episodes, seeds from `seed`)")
    for col in ("name", "title", "cameras", "horizon", "expert ID", "expert OOD"):
        table.add_column(col)
    for r in rows:
        m = r["expert"] or {}
        fmt = lambda s: f"{m[s]['successes']}/{m['episodes']}" if s in m else "not measured"  # noqa: E731
        table.add_row(r["name"], r["title"], ",".join(r["cameras"]), str(r["horizon"]), fmt("id"), fmt("ood"))
    Console().print(table)


@app.command("collect")
def collect_cmd(
    task: TaskOpt,
    out: Annotated[Path, out_option("Dataset folder to create (LeRobot v3 + afp_masks/).")],
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Successful episodes to keep.")] = 10,
    setting: SettingOpt = "id",
    cameras: Annotated[str, typer.Option("--cameras", help="Comma-separated camera names.")] = "agentview,robot0_eye_in_hand",
    size: Annotated[int, typer.Option("--size", help="Square image size in pixels.")] = 128,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Parallel simulation processes.")] = 1,
    seed: SeedOpt = 0,
    max_attempts: Annotated[Optional[int], typer.Option("--max-attempts", help="Seeds to try at most (default 3N+10).")] = None,
    repo_id: Annotated[Optional[str], typer.Option("--repo-id", help="LeRobot repo id stored in the metadata.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out folder.")] = False,
) -> None:
    """Scripted demonstrations -> LeRobot dataset (successes only) with ground-truth masks in OUT/afp_masks.

    Re-running an interrupted command resumes: finished seeds are cached in OUT.partial/.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from afp.constants import MASK_STORE_DIRNAME
    from afp.sim.collect import CollectConfig, collect
    from afp.sim.scene import check_setting
    from afp.sim.tasks import get_task

    spec = get_task(task)
    setting = check_setting(setting)
    cams = tuple(c.strip() for c in cameras.split(",") if c.strip())
    config = CollectConfig(spec.name, episodes, setting, cams, size, seed, max_attempts)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn()) as bar:
        job = bar.add_task(f"{spec.name} ({setting})", total=episodes, info="")

        def on_attempt(s: int, ok: bool, kept: int, failed: int) -> None:
            bar.update(job, completed=kept, info=f"failures {failed}, last seed {s}")

        report = collect(config, out, workers=workers, repo_id=repo_id, overwrite=overwrite, on_attempt=on_attempt)
    typer.echo(
        f"wrote {report.episodes} episodes ({report.frames} frames) to {report.out}; "
        f"expert failures: {report.failures} of {len(report.attempted_seeds)} attempts; masks in {Path(report.out) / MASK_STORE_DIRNAME}"
    )


@app.command("eval")
def eval_cmd(
    policy: Annotated[Path, typer.Option("--policy", "-p", help="Folder written by a LeRobot policy's save_pretrained.")],
    task: TaskOpt,
    adapter: Annotated[str, adapter_option("Policy family; LeRobot checkpoints load with LeRobot.")] = "lerobot",
    setting: SettingOpt = "id",
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Rollouts.")] = 10,
    seed: SeedOpt = 1000,
    out: Annotated[Optional[Path], out_option("Results folder (default runs/sim_eval/<task>_<setting>).")] = None,
    horizon: Annotated[Optional[int], typer.Option("--horizon", help="Steps per rollout (default: the task's).")] = None,
    device: Annotated[str, device_option("torch device for the policy: cpu, cuda[:N] or mps.")] = "cpu",
    workers: Annotated[int, typer.Option("--workers", "-j", help="Parallel rollout processes (each loads the policy; same results as 1).")] = 1,
) -> None:
    """Closed-loop rollouts of a saved policy; success rate with a Wilson 95% interval, JSON + PNG strips."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from afp.sim.evaluate import RolloutResult, evaluate_policy
    from afp.sim.scene import check_setting
    from afp.sim.tasks import get_task

    spec = get_task(task)
    setting = check_setting(setting)
    out = out or Path("runs") / "sim_eval" / f"{spec.name}_{setting}"
    console = Console()
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console) as bar:
        job = bar.add_task(f"{spec.name} {setting} rollouts", total=episodes, info="")
        wins = [0, 0]

        def on_rollout(r: RolloutResult) -> None:
            wins[0] += r.success
            wins[1] += 1
            bar.console.print(f"episode {r.episode} seed {r.seed}: {'success' if r.success else 'fail'} ({r.steps} steps)")
            bar.update(job, advance=1, info=f"successes {wins[0]}/{wins[1]}")

        report = evaluate_policy(policy, spec.name, setting, episodes, seed, out, adapter=adapter, device=device,
                                 workers=workers, horizon=horizon, on_rollout=on_rollout)
    lo, hi = report.wilson95
    console.print(
        f"[bold]{spec.name} {setting}[/]: success {report.successes}/{report.episodes} = {report.success_rate:.2f} "
        f"(Wilson 95% [{lo:.2f}, {hi:.2f}]); results in {out / 'results.json'}"
    )


@app.command("render")
def render_cmd(
    out: Annotated[Path, out_option("PNG to write.")] = Path("docs/sim_tasks.png"),
    seed: SeedOpt = 0,
    camera: Annotated[str, typer.Option("--camera", help="Camera to show.")] = "agentview",
    size: Annotated[int, typer.Option("--size", help="Pixels per view.")] = 256,
) -> None:
    """Render every registered task's scene, ID and OOD side by side, into one PNG."""
    from afp.sim.gallery import task_gallery
    from afp.sim.tasks import TASKS

    path = task_gallery(out, list(TASKS), seed=seed, camera=camera, size=size)
    typer.echo(f"wrote {path}")
