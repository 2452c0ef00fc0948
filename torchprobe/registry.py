"""Name-keyed registries (cost terms, predictors): one mechanism for both; and the
plug-ins that add to them (``torchprobe --import MODULE``, entry points)."""
from __future__ import annotations

import os
from typing import Callable, Optional


def registrar(table: dict, kind: str, base: Optional[type] = None) -> Callable[[str], Callable[[type], type]]:
    """``register(name)`` class decorators that put classes into ``table`` by name.

    Registering the same class twice is a no-op; another class under a taken name
    raises ``ValueError``; with ``base``, a class that is not a subclass raises
    ``TypeError``. The class gets ``cls.name = name``.
    """

    def register(name: str) -> Callable[[type], type]:
        def deco(cls: type) -> type:
            if base is not None and not (isinstance(cls, type) and issubclass(cls, base)):
                raise TypeError(f"register_{kind.replace(' ', '_')}({name!r}): expected a {base.__name__} subclass, "
                                f"got {cls!r}")
            if name in table and table[name] is not cls:
                raise ValueError(f"{kind} {name!r} is already registered to {table[name].__name__}")
            cls.name = name
            table[name] = cls
            return cls

        return deco

    return register


# --------------------------------------------------------------------------- plug-ins

#: Entry-point group of predictor plug-ins: ``name = "module:object"``, the name
#: being the predictor's; loading it (importing the module) must register it.
PREDICTOR_GROUP = "torchprobe.predictors"


class PluginError(ImportError):
    """A plug-in module (``--import``) or entry point could not be imported: a user
    error, reported by the CLI as one line (exit code 2)."""


#: spec as given to import_plugin (module name or absolute path of a .py file) -> module name,
#: in import order: what workers must import too (see :func:`imported_plugins`)
_IMPORTED: dict[str, str] = {}


def _is_path(spec: str) -> bool:
    return spec.endswith(".py") or "/" in spec or (os.sep != "/" and os.sep in spec)


def import_plugin(spec: str):
    """Import a plug-in module: a module name found on ``sys.path`` (the current
    folder is added to it, at the end), or the path of a ``.py`` file (imported as
    the module named by its stem). Idempotent; the spec is recorded for
    :func:`imported_plugins`. Returns the module.

    Raises :class:`PluginError` (an ``ImportError``) naming the spec when the
    module, or something it imports, cannot be found, or it has a syntax error;
    other exceptions of the module's own code propagate as they are.
    """
    import importlib
    import importlib.util
    import sys

    spec = str(spec).strip()
    if not spec:
        raise PluginError("--import: expected a module name or the path of a .py file, got ''")
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    if _is_path(spec):
        path = os.path.abspath(os.path.expanduser(spec))
        name = os.path.splitext(os.path.basename(path))[0]
        if not os.path.isfile(path):
            raise PluginError(f"cannot import plug-in {spec!r}: no such file: {path}", path=path)
        if not name.isidentifier():
            raise PluginError(f"cannot import plug-in {spec!r}: {name!r} is not a valid module name")
        known = sys.modules.get(name)
        if known is not None:
            if os.path.abspath(getattr(known, "__file__", None) or "") != path:
                raise PluginError(f"cannot import plug-in {spec!r}: a module named {name!r} is already loaded "
                                  f"from {getattr(known, '__file__', None) or 'elsewhere'}; rename the file")
            _IMPORTED.setdefault(path, name)
            return known
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module
        try:
            module_spec.loader.exec_module(module)
        except BaseException as e:
            sys.modules.pop(name, None)
            if isinstance(e, (ImportError, SyntaxError)):
                raise PluginError(f"cannot import plug-in {spec!r}: {_describe(e)}", path=path) from e
            raise
        _IMPORTED.setdefault(path, name)
        return module
    try:
        module = importlib.import_module(spec)
    except (ImportError, SyntaxError) as e:
        raise PluginError(f"cannot import plug-in {spec!r}: {_describe(e)}", name=spec) from e
    _IMPORTED.setdefault(spec, spec)
    return module


def import_plugins(specs) -> list:
    """:func:`import_plugin` of each spec, in order."""
    return [import_plugin(s) for s in specs or ()]


def imported_plugins() -> tuple[str, ...]:
    """The specs imported by :func:`import_plugin` in this process (module names
    and absolute paths), in order: pass them to worker processes, which import
    them before they run anything (``torchprobe eval`` does)."""
    return tuple(_IMPORTED)


def plugin_spec_of(cls: type) -> Optional[str]:
    """The spec a worker process imports to get ``cls`` registered, or None where
    it is not needed or not possible: a torchprobe class, or one defined in
    ``__main__`` (a script or notebook; import it from a module instead)."""
    module = getattr(cls, "__module__", None) or ""
    if module == "__main__" or module == "torchprobe" or module.startswith("torchprobe."):
        return None
    for spec, name in _IMPORTED.items():
        if name == module:
            return spec
    return module


def _describe(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def _entry_points(group: str):
    """The installed entry points of ``group`` (a function of its own, so tests can
    replace it; ``importlib.metadata.entry_points`` is looked up at each call)."""
    import importlib.metadata

    return tuple(importlib.metadata.entry_points(group=group))


def entry_point_names(group: str) -> list[str]:
    """Names of the installed entry points of ``group`` (not loaded)."""
    return sorted({ep.name for ep in _entry_points(group)})


def load_entry_point(table: dict, group: str, name: str, kind: str = "plug-in",
                     register: Optional[Callable[[str], Callable[[type], type]]] = None) -> bool:
    """Make ``name`` available in ``table`` from the entry point of that name in
    ``group``, if it is not there already; returns whether ``table`` now holds it.

    Loading the entry point imports its module, which is expected to register the
    name (a ``register_...(name)`` decorator). Where the loaded object is a class
    and the name is still missing, ``register(name)(obj)`` registers it (with
    ``register``'s checks). Raises :class:`PluginError` where the entry point
    cannot be loaded or registers nothing under ``name``.
    """
    if name in table:
        return True
    matches = [ep for ep in _entry_points(group) if ep.name == name]
    if not matches:
        return False
    ep = matches[0]
    where = f"entry point {ep.name} = {ep.value!r} (group {group}"
    dist = getattr(getattr(ep, "dist", None), "name", None)
    where += f", from {dist})" if dist else ")"
    try:
        obj = ep.load()
    except (ImportError, SyntaxError, AttributeError) as e:
        raise PluginError(f"{kind} {name!r}: {where} cannot be loaded: {_describe(e)}") from e
    if name not in table and isinstance(obj, type) and register is not None:
        register(name)(obj)
    if name not in table:
        raise PluginError(f"{kind} {name!r}: {where} was loaded but registered no {kind} named {name!r}")
    return True
