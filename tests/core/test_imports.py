"""Adapters, plugins and integrations build only on afp's public kit (issue 12, item 2).

Every ``.py`` file under ``afp_adapters/``, ``plugins/`` and ``integrations/`` is parsed with ``ast``; an import
fails the test when it names an underscore module or attribute (anyone's: private names change without notice),
any afp module other than ``afp.kit*``, ``afp.protocol`` and ``afp.testing*`` (the contract suite plugin tests
load), or another adapter's module (``afp_adapters.<other>`` from inside an adapter, any ``afp_adapters`` module
from a plugin). ``afp.errors`` is reached through ``afp.kit`` (``from afp.kit import UserError``).
String imports (``importlib.import_module("...")``, ``__import__``) with a constant name count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WALKED = ("afp_adapters", "plugins", "integrations")
ALLOWED_AFP = ("afp.kit", "afp.protocol", "afp.testing")
SKIP_DIRS = {".venv", "build", "dist", "__pycache__", ".git", "node_modules"}


def _private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _resolve_relative(module: str | None, level: int, file_module: str, is_package: bool) -> str:
    """The absolute module a ``from .x import y`` in ``file_module`` refers to."""
    parts = file_module.split(".")
    base = parts if is_package else parts[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join([*base, *([module] if module else [])])


def _module_of(path: Path, root: Path) -> tuple[str, bool]:
    """Dotted module name of a file, relative to the nearest folder that is not a package (and is-package)."""
    parts = [path.stem] if path.name != "__init__.py" else []
    parent = path.parent
    while (parent / "__init__.py").exists() and parent != root:
        parts.insert(0, parent.name)
        parent = parent.parent
    return ".".join(parts), path.name == "__init__.py"


def _afp_violation(module: str, owner: str | None) -> str | None:
    """Why importing ``module`` is not allowed for a file of adapter ``owner`` (None outside afp_adapters)."""
    top = module.split(".")[0]
    if top == "afp":
        if any(module == a or module.startswith(a + ".") for a in ALLOWED_AFP):
            return None
        if module == "afp.errors":
            return "afp.errors (import UserError/AfpError from afp.kit)"
        return f"{module} (outside afp.kit and afp.protocol)"
    if top == "afp_adapters":
        parts = module.split(".")
        if owner is not None and len(parts) >= 2 and parts[1] == owner:
            return None
        return f"{module} (another adapter's module; build on afp.kit instead)"
    return None


def import_violations(source: str, filename: str, module_name: str = "", is_package: bool = False,
                      owner: str | None = None) -> list[str]:
    """Every disallowed import in one file, as ``file:line: what``."""
    tree = ast.parse(source, filename=filename)
    found: list[str] = []

    def bad(node: ast.AST, why: str) -> None:
        found.append(f"{filename}:{getattr(node, 'lineno', 0)}: {why}")

    def check_module(node: ast.AST, module: str, names: list[str]) -> None:
        if any(_private(p) for p in module.split(".")):
            bad(node, f"underscore module {module}")
        for n in names:
            if _private(n):
                bad(node, f"underscore name {n} from {module}")
        if module in ("afp", "afp_adapters") and names:  # `from afp import x`: judge each afp.x
            for n in names:
                why = _afp_violation(f"{module}.{n}", owner)
                if why:
                    bad(node, f"import of {why}")
            return
        why = _afp_violation(module, owner)
        if why:
            bad(node, f"import of {why}")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                check_module(node, alias.name, [])
        elif isinstance(node, ast.ImportFrom):
            if node.module == "__future__":
                continue
            module = node.module or ""
            if node.level:
                module = _resolve_relative(node.module, node.level, module_name, is_package)
            check_module(node, module, [a.name for a in node.names if a.name != "*"])
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if fname in ("import_module", "__import__"):
                check_module(node, node.args[0].value, [])
    return found


def _walked_files() -> list[Path]:
    files = []
    for top in WALKED:
        base = ROOT / top
        if not base.exists():
            continue
        for path in sorted(base.rglob("*.py")):
            if not SKIP_DIRS.intersection(path.relative_to(ROOT).parts):
                files.append(path)
    return files


def _owner(path: Path) -> str | None:
    rel = path.relative_to(ROOT).parts
    return rel[1] if rel[0] == "afp_adapters" and len(rel) > 2 else None


def test_adapters_plugins_and_integrations_import_only_the_public_kit():
    files = _walked_files()
    assert any(p.relative_to(ROOT).as_posix() == "afp_adapters/act/adapter.py" for p in files)
    violations = []
    for path in files:
        rel = path.relative_to(ROOT)
        module, is_pkg = _module_of(path, ROOT)  # plugins/<dist>/ has no __init__.py: names start at the package
        violations += import_violations(path.read_text(encoding="utf-8"), rel.as_posix(), module, is_pkg, _owner(path))
    assert not violations, f"{len(violations)} imports outside the public kit:\n" + "\n".join(violations)


def test_the_walk_catches_each_kind_of_violation():
    """The checker itself: each rule fires on a line that breaks it and stays quiet on allowed imports."""
    src = "\n".join([
        "from __future__ import annotations",
        "import torch",
        "from afp.kit import AdapterBase, UserError",
        "from afp.kit.lerobot import LeRobotPolicyIO",
        "from afp.protocol import TokenGrid",
        "from afp.testing import run_contract",
        "from .capture import record",  # the adapter's own module
        "from afp.grounding import afp_loss  # BAD: afp outside the kit",
        "from afp.errors import UserError  # BAD: not through the kit",
        "from afp import get_adapter  # BAD: afp's top level",
        "import afp  # BAD: afp's top level",
        "from afp.kit.probe import _helper  # BAD: underscore name",
        "import afp_adapters.pi05.adapter  # BAD: another adapter",
        "from ..pi05 import adapter  # BAD: another adapter, relative",
        "from . import _capture  # BAD: underscore module, relative",
        "import torch._dynamo  # BAD: anyone's underscore module",
        "def f():",
        "    import importlib",
        "    importlib.import_module('afp.trainer')  # BAD: string import",
    ])
    expected = [i for i, line in enumerate(src.splitlines(), 1) if "# BAD" in line]
    got = import_violations(src, "x.py", "afp_adapters.smolvla.adapter", False, "smolvla")
    assert sorted(int(v.split(":")[1]) for v in got) == expected, got
    assert any("afp.errors" in v and "afp.kit" in v for v in got)
