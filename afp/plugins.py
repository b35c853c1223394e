"""Adapter registry backed by pluggy entry points (group ``afp``).

Plugins register *specs* (a name and a factory, which may be an ``"module:attr"`` string), so listing
adapters never imports transformers, lerobot or robosuite. A plugin that fails to import or to register
is recorded as ``failed`` and never breaks the CLI or other adapters; an adapter whose extra is missing
is ``unavailable`` with the install hint.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
import os
import sys
import threading
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import pluggy

from afp import hookspecs
from afp.errors import UserError
from afp.extras import EXTRA_MODULES, MissingExtraError, install_hint, missing_for_extra

ENTRY_POINT_GROUP = "afp"
BUILTIN_DISTRIBUTION = "afp"
ENV_LOAD_PLUGINS = "AFP_LOAD_PLUGINS"

Factory = Callable[[], Any] | str


class UnknownAdapterError(UserError, KeyError):
    """No adapter of that name; the message lists the known ones."""

    def __init__(self, name: str, known: Iterable[str]) -> None:
        self.name = name
        self.known = sorted(known)
        super().__init__(name)

    def __str__(self) -> str:
        known = ", ".join(self.known) or "(none installed)"
        return f"unknown adapter {self.name!r}; known adapters: {known}"


class AdapterUnavailableError(UserError, RuntimeError):
    """The adapter is registered but cannot be used (missing extra or failed plugin)."""


class DuplicateAdapterError(UserError, ValueError):
    """Two sources registered the same adapter name."""


@dataclass
class AdapterSpec:
    """A registered adapter: what ``afp adapters list`` shows, and how to build it."""

    name: str
    factory: Factory | None
    source: str  # "built-in" or the distribution name
    version: str
    extra: str | None = None
    description: str | None = None
    aliases: tuple[str, ...] = ()
    status: str = "ok"  # ok | unavailable | failed
    error: str | None = None
    plugin: str = ""  # entry point name

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "status": self.status,
            "source": self.source,
            "version": self.version,
            "extra": self.extra,
            "description": self.description,
            "aliases": list(self.aliases),
            "error": self.error,
        }


@dataclass
class _Registry:
    specs: dict[str, AdapterSpec] = field(default_factory=dict)
    aliases: dict[str, str] = field(default_factory=dict)
    failed_plugins: list[AdapterSpec] = field(default_factory=list)
    loaded: bool = False


pm = pluggy.PluginManager("afp")
pm.add_hookspecs(hookspecs)
_registry = _Registry()
_lock = threading.RLock()


def _dist_of(ep: md.EntryPoint) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "unknown"
    name = dist.metadata["Name"] or "unknown"
    if name == BUILTIN_DISTRIBUTION:
        return "built-in", dist.version
    return name, dist.version


def _make_register(source: str, version: str, plugin: str) -> Callable[..., None]:
    def register(
        name: str,
        factory: Factory,
        *,
        extra: str | None = None,
        description: str | None = None,
        aliases: Iterable[str] = (),
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ValueError(f"adapter name must be a non-empty string, got {name!r}")
        if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
            raise TypeError(f"adapter {name!r}: factory must be callable or 'module:attr', got {factory!r}")
        spec = AdapterSpec(name, factory, source, version, extra, description, tuple(aliases), plugin=plugin)
        missing = missing_for_extra(extra)
        if missing:
            spec.status = "unavailable"
            spec.error = f"missing {', '.join(missing)}; install with: {install_hint(extra)}"  # type: ignore[arg-type]
        for key in (name, *spec.aliases):
            owner = _registry.specs.get(key) or _registry.specs.get(_registry.aliases.get(key, ""))
            if owner is not None:
                raise DuplicateAdapterError(
                    f"adapter name {key!r} is registered twice: by {owner.source} (plugin {owner.plugin!r}) "
                    f"and by {source} (plugin {plugin!r})"
                )
        _registry.specs[name] = spec
        for a in spec.aliases:
            _registry.aliases[a] = name

    return register


def _allowed_plugins() -> set[str] | None:
    raw = os.environ.get(ENV_LOAD_PLUGINS)
    if raw is None:
        return None
    return {p.strip() for p in raw.split(",") if p.strip()}


def _register_module(module: Any, source: str, version: str, plugin: str) -> None:
    """Run one plugin's hook in isolation, so its failure is recorded, not raised."""
    snapshot = (dict(_registry.specs), dict(_registry.aliases))
    try:
        if not pm.is_registered(module):
            pm.register(module, name=f"{source}:{plugin}")
        impl = getattr(module, "register_adapters", None)
        if impl is None:
            raise AttributeError(f"plugin {plugin!r} defines no register_adapters hook")
        impl(register=_make_register(source, version, plugin))
    except Exception as e:  # noqa: BLE001 - a broken plugin must not break the host
        _registry.specs, _registry.aliases = snapshot
        detail = "".join(traceback.format_exception_only(type(e), e)).strip()
        _registry.failed_plugins.append(
            AdapterSpec(plugin, None, source, version, status="failed", error=detail, plugin=plugin)
        )


def load_plugins(*, reload: bool = False) -> None:
    """Load every plugin once (idempotent). ``AFP_LOAD_PLUGINS`` restricts third-party plugins."""
    with _lock:
        if _registry.loaded and not reload:
            return
        if reload:
            for p in list(pm.get_plugins()):
                pm.unregister(p)
            _registry.specs.clear()
            _registry.aliases.clear()
            _registry.failed_plugins.clear()
        allowed = _allowed_plugins()
        for ep in sorted(md.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.name != "builtin", e.name)):
            source, version = _dist_of(ep)
            if source != "built-in" and allowed is not None and ep.name not in allowed and source not in allowed:
                continue
            try:
                module = ep.load()
            except Exception as e:  # noqa: BLE001
                detail = "".join(traceback.format_exception_only(type(e), e)).strip()
                _registry.failed_plugins.append(
                    AdapterSpec(ep.name, None, source, version, status="failed", error=f"import failed: {detail}", plugin=ep.name)
                )
                continue
            _register_module(module, source, version, ep.name)
        _registry.loaded = True


def register_plugin(module: Any, *, source: str = "local", version: str = "0", name: str | None = None) -> None:
    """Register an in-process plugin object (tests, notebooks) through the same path as entry points."""
    with _lock:
        load_plugins()
        _register_module(module, source, version, name or getattr(module, "__name__", repr(module)))


def unregister_plugin(module: Any) -> None:
    """Undo :func:`register_plugin`: drop the plugin and the adapters it registered."""
    with _lock:
        name = pm.get_name(module)
        if name is not None:
            pm.unregister(module)
        src_plugin = name.split(":", 1)[1] if name else None
        for key in [k for k, s in _registry.specs.items() if s.plugin == src_plugin]:
            spec = _registry.specs.pop(key)
            for a in spec.aliases:
                _registry.aliases.pop(a, None)
        _registry.failed_plugins = [s for s in _registry.failed_plugins if s.plugin != src_plugin]


def adapter_specs() -> list[AdapterSpec]:
    """All registered adapters plus failed plugins, sorted by name."""
    load_plugins()
    return sorted([*_registry.specs.values(), *_registry.failed_plugins], key=lambda s: s.name)


def list_adapters() -> list[str]:
    """Names of the adapters that are registered (any status except failed plugins)."""
    load_plugins()
    return sorted(_registry.specs)


def get_spec(name: str) -> AdapterSpec:
    load_plugins()
    key = _registry.aliases.get(name, name)
    if key not in _registry.specs:
        raise UnknownAdapterError(name, _registry.specs)
    return _registry.specs[key]


def _resolve(factory: Factory) -> Callable[[], Any]:
    if callable(factory):
        return factory
    module_name, _, attr = factory.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def get_adapter(name: str, **kwargs: Any) -> Any:
    """Build the adapter registered as ``name`` (heavy imports happen here, not at listing time)."""
    spec = get_spec(name)
    if spec.status == "unavailable":
        raise AdapterUnavailableError(f"adapter {spec.name!r} is unavailable: {spec.error}")
    try:
        factory = _resolve(spec.factory)  # type: ignore[arg-type]
        return factory(**kwargs)
    except MissingExtraError as e:
        raise AdapterUnavailableError(f"adapter {spec.name!r} is unavailable: {e}") from e
    except ModuleNotFoundError as e:
        # A module the adapter's extra provides is missing: say how to install it. Any other missing module
        # is a bug in the adapter and is re-raised as is.
        if spec.extra and e.name and e.name.split(".")[0] in EXTRA_MODULES.get(spec.extra, ()):
            raise AdapterUnavailableError(f"adapter {spec.name!r} is unavailable: {e}; install with: {install_hint(spec.extra)}") from e
        raise


def loaded_heavy_modules() -> list[str]:
    """Heavy libraries that have been imported so far (used by tests of the light-import promise)."""
    return [m for m in ("transformers", "lerobot", "robosuite", "mujoco") if m in sys.modules]
