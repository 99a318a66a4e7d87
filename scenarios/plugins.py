"""Where a controller plug-in comes from: `controller.kind` names it as

* `package.module:ClassName`: a module on the import path (an installed package, or a
  folder on PYTHONPATH);
* `path/to/file.py:ClassName`: a file, relative to the folder the command runs in;
* `name`: an entry point of the group `coopcruise.controllers` that an installed package
  declares (`[project.entry-points."coopcruise.controllers"] name = "pkg.mod:Class"`).

Only the import machinery is used here (no engine): the class itself builds on
`coopcruise.agents.plugin.Controller`, and its `Params` (a pydantic model) validates
`controller.params`.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from importlib import metadata
from pathlib import Path

GROUP = "coopcruise.controllers"


class PluginError(ValueError):
    """A plug-in that cannot be had; the message is one line."""


def _module_from_file(path: Path):
    """The module of a plug-in file, loaded once per file (under a name of its own)."""
    name = "coopcruise_plugin_" + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception:
        del sys.modules[name]
        raise
    return module


def _target(kind: str) -> str:
    """`module:Class` for `kind`, an entry point's name looked up."""
    if ":" in kind:
        return kind
    found = [ep for ep in metadata.entry_points(group=GROUP) if ep.name == kind]
    if not found:
        names = sorted(ep.name for ep in metadata.entry_points(group=GROUP))
        from .schema import CONTROLLER_KINDS

        plugins = f"entry points of {GROUP}: {', '.join(names)}" if names else f"no {GROUP} entry point is installed"
        raise PluginError(f"{kind!r}: no such controller (built-in: {', '.join(CONTROLLER_KINDS)}; a plug-in is "
                          f"module:Class or file.py:Class; {plugins})")
    return found[0].value


def resolve(kind: str) -> type:
    """The controller class `kind` names (see the module docstring)."""
    where, _, name = _target(kind).rpartition(":")
    try:
        if where.endswith(".py"):
            path = Path(where).resolve()
            if not path.is_file():
                raise PluginError(f"{where}: no such file (a path relative to {Path.cwd()})")
            module = _module_from_file(path)
        else:
            module = importlib.import_module(where)
    except PluginError:
        raise
    except ModuleNotFoundError as exn:
        raise PluginError(f"{where}: no module named {exn.name!r} (install it, or put its folder on PYTHONPATH)") from None
    except Exception as exn:  # noqa: BLE001 - the plug-in's own failure on import, in one line
        raise PluginError(f"{where}: importing it failed: {type(exn).__name__}: {exn}") from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise PluginError(f"{where}: has no class {name!r}")
    if not callable(getattr(cls, "decide", None)) or not hasattr(cls, "Params"):
        raise PluginError(f"{where}:{name}: not a controller (derive it from coopcruise.agents.plugin.Controller)")
    return cls


def origin(kind: str) -> dict:
    """What the log records of a plug-in: its kind, the module and file it came from, the
    file's SHA-256 and the version of the installed distribution that holds it (if any)."""
    cls = resolve(kind)
    module = sys.modules[cls.__module__]
    file = getattr(module, "__file__", None)
    digest = hashlib.sha256(Path(file).read_bytes()).hexdigest() if file else None
    version = None
    top = cls.__module__.split(".")[0]
    for dist in metadata.packages_distributions().get(top, []):
        try:
            version = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
        break
    return {"kind": kind, "class": f"{cls.__module__}:{cls.__qualname__}", "file": file, "sha256": digest,
            "version": version}
