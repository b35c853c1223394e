"""One CLI: the same option names everywhere, and every user mistake ends as one ``error:`` line and exit code 2."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from afp.cli.errors import AfpTyper, user_error_message
from afp.cli.main import SUBCOMMANDS, _mount, app
from afp.cli.options import ADAPTER_FLAGS, DATASET_FLAGS, OUT_FLAGS
from afp.errors import USER_ERROR_EXIT_CODE, UserError

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()


def _one_error_line(args: list[str], *expect: str) -> str:
    r = runner.invoke(app, args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == USER_ERROR_EXIT_CODE, (args, r.exit_code, r.output, r.exception)
    assert len(lines) == 1 and lines[0].startswith("error: "), (args, r.stderr)
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit), (args, r.output)
    for text in expect:
        assert text in lines[0], (args, lines[0])
    return lines[0]


def test_bad_inputs_print_one_error_line_and_exit_2(tmp_path: Path):
    existing = tmp_path / "exists"
    existing.mkdir()
    missing = str(tmp_path / "missing")
    _one_error_line(["adapters", "info", "nope"], "unknown adapter 'nope'", "known adapters:")
    _one_error_line(["sim", "tasks", "--task", "juggle"], "unknown task 'juggle'", "lift")
    _one_error_line(["sim", "collect", "--task", "lift", "--setting", "mars", "-o", missing], "setting")
    _one_error_line(["toydata", "-o", str(existing)], "already exists")
    _one_error_line(["finetune", "--config", f"{missing}.yaml"], "config file", "not found")
    _one_error_line(["masker", "train", "-o", missing], "no training data", "--dataset")
    _one_error_line(["demo", "--quick", "-o", missing, "--masks", "sam"], "--masks")
    _one_error_line(["diagnose", "-a", "act", "-p", f"a={missing}", "-d", f"id={missing}", "-o", missing],
                    "no saved policy at a=")
    _one_error_line(["diagnose", "-a", "act", "-p", f"a={existing}", "-d", "mars=sim:lift", "-o", missing],
                    "a scene setting as its label", "ood_cue", "got 'mars'")
    _one_error_line(["annotate", missing], "does not exist")


def test_config_validation_errors_are_one_line_naming_every_field(tmp_path: Path):
    line = _one_error_line(["finetune", "-a", "act", "-d", str(tmp_path), "--set", "afp.mode=up", "--set", "steps=0"],
                           "invalid configuration:", "afp.mode", "steps")
    assert "\n" not in line
    _one_error_line(["finetune", "-a", "act", "-d", str(tmp_path), "--set", "lam"], "--set expects key=value")


def test_a_bug_keeps_its_traceback_and_a_user_error_does_not():
    demo = AfpTyper()

    @demo.command("bug")
    def bug() -> None:
        raise ZeroDivisionError("a bug")

    @demo.command("mistake")
    def mistake() -> None:
        raise UserError("first line\n  second line")

    r = runner.invoke(demo, ["bug"])
    assert r.exit_code == 1 and isinstance(r.exception, ZeroDivisionError)
    r = runner.invoke(demo, ["mistake"])
    assert r.exit_code == 2 and r.stderr == "error: first line; second line\n"


def test_key_error_messages_lose_their_quotes():
    class Missing(UserError, KeyError):
        pass

    assert user_error_message(Missing("no such thing")) == "no such thing"


def _walk(t: typer.Typer):
    for info in t.registered_commands:
        yield info.callback
    if t.registered_callback is not None and t.registered_callback.callback is not None:
        yield t.registered_callback.callback
    for group in t.registered_groups:
        yield from _walk(group.typer_instance)


def test_every_command_reports_errors_the_same_way():
    callbacks = list(_walk(app))
    assert len(callbacks) >= 15
    unwrapped = [getattr(cb, "__qualname__", cb) for cb in callbacks if not getattr(cb, "__afp_handles_user_errors__", False)]
    assert not unwrapped, f"commands not registered through AfpTyper: {unwrapped}"


def _options(command, path=()):
    """(command path, option names) for every option of every command under ``command``."""
    for name, sub in (getattr(command, "commands", None) or {}).items():
        yield from _options(sub, (*path, name))
    for param in getattr(command, "params", []):
        if getattr(param, "param_type_name", "") == "option":
            yield " ".join(path), set(param.opts)


def test_shared_flags_mean_the_same_everywhere():
    cmd = typer.main.get_command(app)
    seen = list(_options(cmd))
    assert len(seen) > 60
    for long, short in (ADAPTER_FLAGS, DATASET_FLAGS, OUT_FLAGS):
        for where, opts in seen:
            if long in opts or short in opts:
                assert {long, short} <= opts, f"afp {where}: {sorted(opts)} should be {long}/{short}"
    names: dict[str, set[str]] = {}
    for where, opts in seen:
        names.setdefault(where, set()).update(opts)
    for where, want in {"finetune": {"-a", "-d", "-o", "-c", "--seed", "--device", "--set"},
                        "diagnose": {"-a", "-d", "-o", "--seed"}, "masker train": {"-d", "-o", "-c", "--set"},
                        "masks predict": {"-d", "-o", "--device"}, "sim eval": {"-a", "-o", "--seed", "--device"},
                        "demo": {"-o", "--set"}, "toydata": {"-o", "--seed"}}.items():
        assert want <= names[where], (where, sorted(want - names[where]))
    # older spellings stay accepted
    assert any(w == "finetune" and {"--out", "--output-dir"} <= o for w, o in seen)
    assert any(w == "masker train" and {"--dataset", "--data"} <= o for w, o in seen)


def test_builtin_subcommands_must_import():
    assert {c for _, c in SUBCOMMANDS} >= {"adapters", "finetune", "masker", "sim", "demo", "diagnose"}
    with pytest.raises(ModuleNotFoundError):
        _mount(AfpTyper(), [("no_such_command", "nope")])


def test_sim_task_modules_must_import(monkeypatch):
    import afp.sim.tasks as tasks

    monkeypatch.setattr(tasks, "TASK_MODULES", ("afp.sim.task_no_such_scene",))
    with pytest.raises(ModuleNotFoundError):
        tasks._register_task_modules()


# Files whose owners switch them to afp.constants at merge; everything else in afp/ already uses it.
_NOT_YET_SWITCHED = {"afp/constants.py"}


def test_contract_strings_are_spelt_once():
    """``observation.afp_mask.``, ``observation.images.`` and ``afp_masks`` live in afp.constants, not in code."""
    found = []
    for path in sorted((ROOT / "afp").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel in _NOT_YET_SWITCHED:
            continue
        tree = ast.parse(path.read_text())
        docstrings = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
                if node.value.startswith(("observation.afp_mask.", "observation.images.")) or node.value == "afp_masks":
                    found.append(f"{rel}:{node.lineno}: {node.value!r}")
    assert not found, found


def test_key_builders():
    from afp.constants import camera_short_name, image_feature_key, is_mask_key, mask_feature_key

    assert mask_feature_key("observation.images.top") == mask_feature_key("top") == "observation.afp_mask.top"
    assert image_feature_key("wrist") == "observation.images.wrist"
    assert image_feature_key("observation.images.wrist") == "observation.images.wrist"
    assert camera_short_name("observation.images.robot0_eye_in_hand") == "robot0_eye_in_hand"
    assert is_mask_key("observation.afp_mask.top") and not is_mask_key("observation.images.top")


def test_every_error_class_derives_from_user_error():
    """Every ``class ...Error`` in afp has UserError (or another afp error) among its bases, and no name repeats."""
    classes: dict[str, tuple[str, list[str]]] = {}
    for path in sorted((ROOT / "afp").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name.endswith(("Error", "Refused")):
                assert node.name not in classes, f"{node.name} defined in {classes[node.name][0]} and {rel}"
                bases = [b.id if isinstance(b, ast.Name) else ast.unparse(b) for b in node.bases]
                classes[node.name] = (rel, bases)
    good = {"UserError", "AfpError"}
    changed = True
    while changed:
        changed = False
        for name, (_, bases) in classes.items():
            if name not in good and good & set(bases):
                good.add(name)
                changed = True
    bad = sorted(f"{rel}:{name}" for name, (rel, _) in classes.items() if name not in good)
    assert not bad, bad
