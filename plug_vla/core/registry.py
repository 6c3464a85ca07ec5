"""One generic registry for every component kind, fed by Python entry points.

Built-in components register through this repo's own ``pyproject.toml`` exactly as a third-party
package would (pytest's ``pytest11`` group is the model). Nothing is imported until a name is
looked up, so a slow or broken plugin never taxes ``import plug_vla``.
"""

from __future__ import annotations

import difflib
import os
import traceback
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

STRICT_ENV = "PLUG_VLA_STRICT_PLUGINS"


class RegistryError(LookupError):
    """Base class for every registry failure (also a LookupError for callers that catch that)."""


class UnknownComponentError(RegistryError):
    pass


class DuplicateComponentError(RegistryError):
    pass


class PluginLoadError(RegistryError):
    pass


class MissingPluginError(UnknownComponentError):
    """A saved policy's component whose distribution is not installed (or lacks it): names the
    distribution and version to install, from what the policy directory recorded."""


def strict_mode() -> bool:
    return os.environ.get(STRICT_ENV, "").strip().lower() in {"1", "true", "yes", "on"}


def did_you_mean(name: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(name, choices, n=1, cutoff=0.5)
    return f" Did you mean {close[0]!r}?" if close else ""


@dataclass
class Entry:
    """One registered name: where it came from and (once loaded) what it is."""

    name: str
    dist: str
    version: str
    value: str
    entry_point: metadata.EntryPoint | None = None
    obj: Any = None
    error: BaseException | None = None
    error_text: str = ""

    @property
    def loaded(self) -> bool:
        return self.obj is not None

    def origin(self) -> dict[str, str]:
        """What a policy directory records of this component's provider (``provided_by``)."""
        return {"dist": self.dist, "version": self.version}


@dataclass
class BrokenPlugin:
    kind: str
    name: str
    dist: str
    error: str


class Registry[T]:
    """Name -> component for one kind (``backbones``, ``heads``, ...).

    ``get`` loads only the entry asked for. Two distributions registering one name is an error
    naming both, raised when that name is looked up (other names keep working). A plugin whose
    import raises is recorded in ``broken`` and reported; in strict mode it is fatal.
    """

    def __init__(self, kind: str, group: str | None = None) -> None:
        self.kind = kind
        self.group = group or f"plug_vla.{kind}"
        self._entries: dict[str, list[Entry]] | None = None
        self._local: dict[str, Entry] = {}

    # -- discovery -------------------------------------------------------------------------
    def _discover(self) -> dict[str, list[Entry]]:
        if self._entries is None:
            found: dict[str, list[Entry]] = {}
            seen: set[tuple[str, str, str]] = set()
            for ep in metadata.entry_points(group=self.group):
                dist = getattr(ep, "dist", None)
                dname = dist.metadata["Name"] if dist is not None else "<unknown>"
                ver = dist.version if dist is not None else "?"
                key = (ep.name, dname, ep.value)
                if key in seen:  # the same distribution seen twice on sys.path
                    continue
                seen.add(key)
                found.setdefault(ep.name, []).append(Entry(ep.name, dname, ver, ep.value, ep))
            self._entries = found
        return self._entries

    def refresh(self) -> None:
        """Forget discovered entry points (after installing a package at run time)."""
        self._entries = None
        metadata.distributions.cache_clear() if hasattr(metadata.distributions, "cache_clear") else None

    def register(self, name: str, obj: T, dist: str = "<runtime>") -> T:
        """Register an object programmatically (notebooks, tests). Entry points are preferred."""
        if name in self._local or name in self._discover():
            raise DuplicateComponentError(f"{self.kind} {name!r} is already registered")
        self._local[name] = Entry(name, dist, "", repr(obj), obj=obj)
        return obj

    def names(self) -> list[str]:
        return sorted(set(self._discover()) | set(self._local))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self.names()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    # -- lookup ----------------------------------------------------------------------------
    def entry(self, name: str) -> Entry:
        if name in self._local:
            return self._local[name]
        entries = self._discover().get(name)
        if not entries:
            names = self.names()
            raise UnknownComponentError(
                f"unknown {self.kind[:-1] if self.kind.endswith('s') else self.kind} {name!r}."
                f"{did_you_mean(name, names)} Available {self.kind}: {', '.join(names) or '(none)'}"
            )
        if len(entries) > 1:
            who = " and ".join(f"{e.dist} {e.version} ({e.value})" for e in entries)
            raise DuplicateComponentError(
                f"{self.kind} {name!r} is registered by more than one distribution: {who}. "
                "Uninstall one of them or rename its entry point."
            )
        return entries[0]

    def get(self, name: str, origin: Mapping[str, Any] | None = None) -> T:
        """The component named ``name``. ``origin``: the distribution a saved policy recorded for
        it (``Entry.origin``); when the name is not registered, the error says what to install."""
        if strict_mode():
            self.check_all()
        try:
            e = self.entry(name)
        except UnknownComponentError as err:
            if not origin or not origin.get("dist"):
                raise
            raise MissingPluginError(missing_plugin_message(self.kind, name, origin, str(err))) from None
        if e.obj is None:
            self._load(e)
        if e.error is not None:
            raise PluginLoadError(
                f"{self.kind} {name!r} from {e.dist} failed to load: {type(e.error).__name__}: {e.error}"
            ) from e.error
        return e.obj

    def _load(self, e: Entry) -> None:
        if e.entry_point is None or e.obj is not None or e.error is not None:
            return
        try:
            e.obj = e.entry_point.load()
        except KeyboardInterrupt:
            raise  # the user's Ctrl-C, not the plugin's failure
        except BaseException as exc:  # noqa: BLE001 - sys.exit() at import included: a broken plugin
            e.error = exc  # must not take the others (or the command) down
            e.error_text = traceback.format_exc(limit=3)

    def load_all(self) -> list[Entry]:
        """Load every entry (for ``plug-vla list``); broken ones are kept with their error."""
        out = []
        for name in self.names():
            if name in self._local:
                out.append(self._local[name])
                continue
            for e in self._discover()[name]:
                self._load(e)
                out.append(e)
        return out

    def broken(self) -> list[BrokenPlugin]:
        return [
            BrokenPlugin(self.kind, e.name, e.dist, f"{type(e.error).__name__}: {e.error}")
            for e in self.load_all()
            if e.error is not None
        ]

    def duplicates(self) -> dict[str, list[Entry]]:
        """Names registered by more than one distribution (each lookup of them fails)."""
        return {n: es for n, es in self._discover().items() if len(es) > 1}

    def check_all(self) -> None:
        """Strict mode: any broken plugin or duplicate in this kind is fatal."""
        bad = self.broken()
        if bad:
            b = bad[0]
            raise PluginLoadError(
                f"strict plugin mode ({STRICT_ENV}=1): {self.kind} {b.name!r} from {b.dist} failed "
                f"to load: {b.error}"
            )
        for name, entries in self._discover().items():
            if len(entries) > 1:
                self.entry(name)  # raises the duplicate error


def missing_plugin_message(kind: str, name: str, origin: Mapping[str, Any], unknown: str) -> str:
    """``head 'pooled_mlp' ... install plug-vla-example==0.1.0``: the recorded provider, and whether
    another version of it is installed (which then lacks the name)."""
    dist, version = str(origin["dist"]), str(origin.get("version") or "")
    what = kind[:-1] if kind.endswith("s") else kind
    if dist.startswith("<"):  # Registry.register at run time: no distribution to install
        return (
            f"{what} {name!r} was registered at run time ({dist}) when the policy was saved; register "
            f"it again (plug_vla.core.registry.{kind.upper()}.register) before loading. {unknown}"
        )
    spec = f"{dist}=={version}" if version else dist
    try:
        installed = metadata.version(dist)
    except metadata.PackageNotFoundError:
        installed = None
    now = (
        f"{dist} {installed} is installed but does not register it"
        if installed
        else f"{dist} is not installed"
    )
    return (
        f"{what} {name!r} is not registered: the policy's {what} came from {dist} {version} and {now}; "
        f"install {spec} (pip install '{spec}'). {unknown}"
    )


KINDS = ("backbones", "heads", "embodiments", "sims", "recipes")


def check_plugins() -> None:
    """``--strict-plugins``: every kind's broken plugins and duplicate names are fatal, whatever the
    command (this loads every plugin, which a normal run never does)."""
    for kind in KINDS:
        REGISTRIES[kind].check_all()


@dataclass
class _Registries:
    by_kind: dict[str, Registry[Any]] = field(default_factory=lambda: {k: Registry(k) for k in KINDS})

    def __getitem__(self, kind: str) -> Registry[Any]:
        try:
            return self.by_kind[kind]
        except KeyError:
            raise UnknownComponentError(
                f"unknown component kind {kind!r}.{did_you_mean(kind, list(KINDS))} Kinds: {', '.join(KINDS)}"
            ) from None


REGISTRIES = _Registries()
BACKBONES: Registry[Any] = REGISTRIES["backbones"]
HEADS: Registry[Any] = REGISTRIES["heads"]
EMBODIMENTS: Registry[Any] = REGISTRIES["embodiments"]
SIMS: Registry[Any] = REGISTRIES["sims"]
RECIPES: Registry[Callable[[], Any]] = REGISTRIES["recipes"]


def registry(kind: str) -> Registry[Any]:
    return REGISTRIES[kind]
