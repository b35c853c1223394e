import json
import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from afp import plugins
from afp.extras import EXTRA_MODULES
from afp.hookspecs import hookimpl


def _make_dist(root: Path, dist: str, module: str, code: str, ep_name: str | None = None) -> None:
    """A real installed distribution (dist-info with an entry point in group 'afp') on a path entry."""
    (root / module).mkdir(parents=True)
    (root / module / "__init__.py").write_text(textwrap.dedent(code))
    info = root / f"{dist.replace('-', '_')}-0.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.0.1\n")
    (info / "entry_points.txt").write_text(f"[afp]\n{ep_name or module} = {module}\n")


def _list_json(extra_path: Path | None = None, env: dict | None = None) -> list[dict]:
    e = dict(os.environ)
    if extra_path is not None:
        e["PYTHONPATH"] = f"{extra_path}{os.pathsep}{e.get('PYTHONPATH', '')}"
    e.update(env or {})
    r = subprocess.run([sys.executable, "-m", "afp.cli.main", "adapters", "list", "--json"], capture_output=True,
                       text=True, env=e, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def bad_plugins(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("site")
    _make_dist(root, "afp-broken-import", "afp_broken_import", "raise RuntimeError('boom at import')\n")
    _make_dist(root, "afp-broken-register", "afp_broken_register", """
        from afp.hookspecs import hookimpl
        @hookimpl
        def register_adapters(register):
            register("half", lambda: None)
            raise ValueError("boom in register")
    """)
    _make_dist(root, "afp-dup", "afp_dup", """
        from afp.hookspecs import hookimpl
        @hookimpl
        def register_adapters(register):
            register("act", lambda: None)
    """)
    return root


def test_list_shows_builtin_act_and_the_third_party_pi0_example_with_their_distributions():
    rows = {r["name"]: r for r in _list_json()}
    assert rows["act"]["source"] == "built-in"
    assert rows["act"]["status"] == "ok"
    assert rows["act"]["version"] == "0.1.0"
    for r in rows.values():
        assert set(r) >= {"name", "status", "source", "version", "extra", "description", "error"}
    pi0 = rows["pi0"]  # plugins/afp-adapter-pi0, installed on its own (entry point group "afp")
    assert pi0["source"] == "afp-adapter-pi0" and pi0["status"] == "ok" and pi0["version"] == "0.1.0"
    assert pi0["extra"] == "lerobot" and "pi0" in pi0["description"]


@pytest.mark.parametrize(("name", "extra"), [("openvla", "openvla"), ("fastwam", "lerobot"), ("motus", "motus")])
def test_builtin_adapter_is_listed_with_its_extra(name: str, extra: str) -> None:
    spec = plugins.get_spec(name)
    assert spec.status == "ok" and spec.extra == extra


def test_broken_plugins_are_listed_as_failed_and_do_not_break_others(bad_plugins):
    rows = _list_json(bad_plugins)
    by = {r["name"]: r for r in rows}
    assert by["afp_broken_import"]["status"] == "failed"
    assert "boom at import" in by["afp_broken_import"]["error"]
    assert by["afp_broken_register"]["status"] == "failed" and "boom in register" in by["afp_broken_register"]["error"]
    assert "half" not in by  # a plugin that fails half-way registers nothing
    dup = by["afp_dup"]
    assert dup["status"] == "failed" and "registered twice" in dup["error"] and "built-in" in dup["error"]
    assert by["act"]["status"] == "ok"


def test_afp_load_plugins_restricts_third_party(bad_plugins):
    names = {r["name"] for r in _list_json(bad_plugins, env={"AFP_LOAD_PLUGINS": "pi0"})}
    assert {"act", "pi0"} <= names and not names & {"afp_broken_import", "afp_dup"}
    # Built-ins always load: the variable only restricts third-party plugins (the pi0 example is one).
    names = {r["name"] for r in _list_json(env={"AFP_LOAD_PLUGINS": ""})}
    assert "act" in names and "pi0" not in names


def test_listing_does_not_import_heavy_libraries():
    code = ("import sys; from typer.testing import CliRunner; from afp.cli.main import app; "
            "r = CliRunner().invoke(app, ['adapters', 'list', '--json']); assert r.exit_code == 0, r.output; "
            "import afp; print([m for m in ('transformers', 'lerobot', 'robosuite', 'mujoco') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_unknown_adapter_exit_code_2_lists_known_names():
    r = subprocess.run([sys.executable, "-m", "afp.cli.main", "adapters", "info", "nope"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert "unknown adapter 'nope'" in r.stderr and "act" in r.stderr
    with pytest.raises(plugins.UnknownAdapterError, match="known adapters"):
        plugins.get_adapter("nope")


def test_in_process_plugin_unavailable_extra_and_cleanup(monkeypatch):
    monkeypatch.setitem(EXTRA_MODULES, "fakeextra", ("afp_no_such_module_xyz",))
    mod = types.ModuleType("afp_test_plugin")

    @hookimpl
    def register_adapters(register):
        register("needs-extra", "afp_no_such_module_xyz:Adapter", extra="fakeextra", description="x")
        register("fine", lambda: "adapter-object", aliases=("fine-alias",))

    mod.register_adapters = register_adapters
    plugins.register_plugin(mod, source="tests", version="1")
    try:
        spec = plugins.get_spec("needs-extra")
        assert spec.status == "unavailable" and "pip install 'afp[fakeextra]'" in spec.error
        with pytest.raises(plugins.AdapterUnavailableError, match="afp\\[fakeextra\\]"):
            plugins.get_adapter("needs-extra")
        assert plugins.get_adapter("fine-alias") == "adapter-object"
        assert plugins.load_plugins() is None  # idempotent
        assert "fine" in plugins.list_adapters()
    finally:
        plugins.unregister_plugin(mod)
    assert "fine" not in plugins.list_adapters()


def test_register_validates_its_arguments():
    mod = types.ModuleType("afp_test_bad_args")

    @hookimpl
    def register_adapters(register):
        register("", lambda: None)

    mod.register_adapters = register_adapters
    plugins.register_plugin(mod, source="tests")
    try:
        failed = [s for s in plugins.adapter_specs() if s.status == "failed" and s.source == "tests"]
        assert failed and "non-empty" in failed[0].error
    finally:
        plugins.unregister_plugin(mod)
