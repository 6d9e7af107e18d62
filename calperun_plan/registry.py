"""Your planner modules, loaded by name so that their ``register_planner`` calls run.

A planner joins the registry (:func:`calperun_plan.plan.register_planner`) when the module that
defines it is imported. :func:`load_plugin` imports such a module for a program that does not
import it itself, e.g. ``calperun validate --plugin my_planner.py --planner mine``. A plugin
is named by

* a Python file, ``path/to/my_planner.py`` (imported under a private module name; it may
  import the library and anything on the path, as a script would),
* or a module, ``package.module``, imported as ``import package.module`` would,

optionally followed by ``:FUNCTION``: that function of the module is then registered under
its own name (for a module that defines a planner function but does not register it). A
plugin that registers no planner is an error, and so is one that cannot be found or fails to
import: the message names the option and the plugin. Loading is idempotent (a plugin named
twice is imported once).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

#: What each plugin registered, by its resolved spec.
_LOADED: dict[str, tuple[str, ...]] = {}


def _split(spec: str) -> tuple[str, str | None]:
    """(file or module, function or None); a drive letter's colon is not a function."""
    head, sep, tail = spec.rpartition(":")
    if sep and tail.isidentifier() and len(head) > 1:
        return head, tail
    return spec, None


def _import_file(path: Path, spec: str, option: str):
    if not path.is_file():
        raise ValueError(f"{option}: no such file {spec!r}")
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:8]
    name = f"calperun_plugin_{path.stem.replace('-', '_')}_{digest}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise ValueError(f"{option}: {spec!r} is not a Python file")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickle look the module up by name
    try:
        module_spec.loader.exec_module(module)
    except BaseException as exc:
        sys.modules.pop(name, None)
        if isinstance(exc, KeyboardInterrupt):
            raise
        raise ValueError(f"{option} {spec!r}: importing it failed: {type(exc).__name__}: "
                         f"{exc}") from exc
    return module


def _import_module(name: str, spec: str, option: str):
    if not all(part.isidentifier() for part in name.split(".")):
        raise ValueError(f"{option}: {spec!r} is neither a .py file nor a module name "
                         "(package.module)")
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and name.startswith(exc.name):
            raise ValueError(f"{option}: no module named {name!r} (is it on PYTHONPATH?)") \
                from exc
        raise ValueError(f"{option} {spec!r}: importing it failed: {exc}") from exc
    except Exception as exc:
        raise ValueError(f"{option} {spec!r}: importing it failed: {type(exc).__name__}: "
                         f"{exc}") from exc


def load_plugin(spec, option: str = "plugin") -> tuple[str, ...]:
    """Import a planner plugin and return the names of the planners it registered.

    Parameters
    ----------
    spec : str or os.PathLike
        ``path/to/file.py``, ``package.module``, either optionally with ``:FUNCTION``.
    option : str, default="plugin"
        How error messages name the argument (the CLI passes ``"--plugin"``).

    Returns
    -------
    tuple of str
        Planner names the plugin registered (or re-registered), sorted.

    Raises
    ------
    TypeError
        For a spec that is not a string or path.
    ValueError
        For a missing file, module or function, a module that fails to import, a function
        that is not callable, or a plugin that registers no planner.
    """
    from calperun_plan.plan import _PLANNERS, register_planner

    if isinstance(spec, Path):
        spec = str(spec)
    if not isinstance(spec, str):
        raise TypeError(f"{option} must be a file or module name, got {type(spec).__name__}")
    if not spec.strip():
        raise ValueError(f"{option} must name a .py file or a module, got {spec!r}")
    target, function = _split(spec)
    is_file = target.endswith(".py") or "/" in target or "\\" in target
    key = (str(Path(target).resolve()) if is_file else target) + (f":{function}" if function
                                                                 else "")
    if key in _LOADED:
        return _LOADED[key]
    before = dict(_PLANNERS)
    module = (_import_file(Path(target).resolve(), spec, option) if is_file
              else _import_module(target, spec, option))
    if function is not None:
        planner = getattr(module, function, None)
        if planner is None:
            raise ValueError(f"{option} {spec!r}: the module has no function {function!r}")
        if not callable(planner):
            raise ValueError(f"{option} {spec!r}: {function!r} is not callable")
        register_planner(function, planner)
    names = tuple(sorted(n for n, p in _PLANNERS.items() if before.get(n) is not p))
    if not names:
        raise ValueError(f"{option} {spec!r}: it registered no planner; call "
                         "calperun_plan.plan.register_planner(NAME, planner) in it, or name "
                         "its planner function as FILE.py:FUNCTION")
    _LOADED[key] = names
    return names


def load_plugins(specs, option: str = "plugin") -> tuple[str, ...]:
    """:func:`load_plugin` of every spec; the planner names they registered, in order."""
    out: list[str] = []
    for spec in specs or ():
        out.extend(n for n in load_plugin(spec, option) if n not in out)
    return tuple(out)


def plugins_in(argv, flag: str = "--plugin") -> list[str]:
    """The values of ``flag`` on a command line (``--plugin X``, ``--plugin=X`` and the
    unambiguous abbreviations argparse accepts, ``--plu`` and longer), before it is parsed."""
    out = []
    argv = list(argv)
    for i, a in enumerate(argv):
        if a == "--":
            break
        name, eq, value = a.partition("=")
        if len(name) >= 5 and flag.startswith(name):
            if eq:
                out.append(value)
            elif i + 1 < len(argv):
                out.append(argv[i + 1])
    return out
