"""What the ``calperun`` commands share: checks that name the option, input and output paths,
progress bars and deprecated option names.

Every check raises ``ValueError`` (or ``TypeError``) with a message that starts with the option
it is about; :func:`calperun_plan.cli.main` prints it as one line. Only the command being run
imports this module (``calperun --help`` imports none), so it imports the library at its top;
dask is still imported only when a cluster is asked for (in :mod:`perception.parallel`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path

from calperun_plan.chance import check_budget
from calperun_plan.conformal_sweep import guarantee_path, guarantees_from_dict
from perception.calibration import MultiClassCalibrator, PerceptionCalibrator
from perception.calibration.bundle import MULTI_FORMAT_NAME
from perception.io import open_dataset as open_store
from perception.parallel import dask_client
from perception.validation import integer, real_number


# ---------------------------------------------------------------------------------------------
# Values
def count(value, option: str, minimum: int = 0) -> int:
    """``value`` as an integer >= ``minimum`` (a frame count, a seed, an index)."""

    return integer(value, option, minimum=minimum)


def open_unit(value, option: str) -> float:
    """``value`` as a finite number strictly between 0 and 1 (a fraction, a confidence)."""

    x = real_number(value, option)
    if not 0.0 < x < 1.0:
        raise ValueError(f"{option} must lie in (0, 1), got {value}")
    return x


def budgets(values, option: str) -> tuple[float, ...]:
    """Risk budgets checked by the planners' own rule, before any work is done."""

    if not values:
        raise ValueError(f"{option} needs at least one budget")
    with library_names({"risk_budget": option}):
        return tuple(check_budget(v) for v in values)


@contextmanager
def library_names(names: dict[str, str]):
    """Prefix a library error that starts with one of ``names`` (a library argument) with the
    command-line option it came from: "risk_budget must ..." -> "--budget: risk_budget must ..."."""
    try:
        yield
    except (TypeError, ValueError) as exc:
        message = str(exc)
        for name, option in names.items():
            if message.startswith((f"{name} ", f"{name}:", f"{name}.")):
                kind = TypeError if isinstance(exc, TypeError) else ValueError
                raise kind(f"{option}: {message}") from exc
        raise


# ---------------------------------------------------------------------------------------------
# Paths
def _quoted(path) -> str:
    return repr(str(path))


def _is_writable(folder: Path) -> bool:
    """Whether files can be created in ``folder`` (a hook for the tests: root may write
    anywhere, so a read-only folder can only be imitated there)."""
    return os.access(folder, os.W_OK | os.X_OK)


def _check_parents(path: Path, option: str) -> None:
    """The nearest existing folder above ``path`` is a folder this process may write into."""
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise ValueError(f"{option} {_quoted(path)}: {_quoted(above)} is a file, not a folder")
    if not _is_writable(above):
        raise ValueError(f"{option} {_quoted(path)}: folder {_quoted(above)} is not writable")


def output_folder(path, option: str = "--out") -> Path:
    """Check, before any work, that ``path`` is or can become a folder to write into.

    Nothing is created; the command creates the folder when it writes.
    """
    if str(path) == "":  # Path("") would be the working folder
        raise ValueError(f"{option} must name a folder, got ''")
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"{option} {_quoted(path)} is a file, not a folder")
        if not _is_writable(path):
            raise ValueError(f"{option} {_quoted(path)}: folder is not writable")
        return path
    _check_parents(path, option)
    return path


def output_file(path, option: str) -> Path:
    """Check, before any work, that a file can be written at ``path`` (parents are created on
    writing)."""
    if str(path) == "":
        raise ValueError(f"{option} must name a file, got ''")
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {_quoted(path)} is a folder, not a file")
    _check_parents(path, option)
    return path


def output_store(path, option: str, *, overwrite: bool) -> Path:
    """Check, before any work, that a dataset store can be created at ``path``: it does not
    exist (unless ``overwrite``) and the folder it goes into is, or can become, writable."""
    if str(path) == "":
        raise ValueError(f"{option} must name a store, got ''")
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"{option} {_quoted(path)} already exists (add --overwrite to "
                         "replace it)")
    _check_parents(path, option)
    return path


def input_file(path, option: str) -> Path:
    """``path`` as an existing regular file."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{option} {_quoted(path)} does not exist")
    if not path.is_file():
        raise ValueError(f"{option} {_quoted(path)} is not a file")
    return path


def input_folder(path, option: str) -> Path:
    """``path`` as an existing folder."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{option} {_quoted(path)} does not exist")
    if not path.is_dir():
        raise ValueError(f"{option} {_quoted(path)} is not a folder")
    return path


def read_json(path, option: str):
    """The JSON document in file ``path``; any problem is one error naming option and path."""
    path = input_file(path, option)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{option} {_quoted(path)} is not a text (UTF-8 JSON) file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{option} {_quoted(path)} is not valid JSON: {exc}") from None


def open_dataset(path, option: str = "--dataset"):
    """:func:`perception.io.open_dataset`, its errors prefixed with the option."""

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{option} {_quoted(path)} does not exist")
    try:
        return open_store(path)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{option}: {exc}") from exc


def load_calibration(path, option: str = "--calibration"):
    """A saved :class:`perception.calibration.PerceptionCalibrator` (or
    :class:`~perception.calibration.MultiClassCalibrator` for a file of several classes);
    errors name the option."""

    state = read_json(path, option)
    try:
        if isinstance(state, dict) and state.get("format") == MULTI_FORMAT_NAME:
            return MultiClassCalibrator.from_dict(state)
        return PerceptionCalibrator.from_dict(state)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        # A JSON file that is not a saved calibration: say so in one line.
        detail = f"{type(exc).__name__}: {exc}" if isinstance(exc, KeyError | AttributeError) \
            else str(exc)
        raise ValueError(f"{option} {_quoted(path)} is not a saved calibration "
                         f"({detail})") from exc


# ---------------------------------------------------------------------------------------------
# Progress bars
def add_progress_options(parser) -> None:
    """``--progress`` / ``--no-progress``; without either, bars are drawn only when standard
    error is a terminal (a redirected log gets no carriage-return redraws)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--progress", dest="progress", action="store_true", default=None,
                       help="draw progress bars even when the output is not a terminal")
    group.add_argument("--no-progress", dest="progress", action="store_false",
                       help="no progress bars (default when standard error is not a terminal)")
    return group


def add_cluster_options(parser) -> None:
    """``--workers N`` / ``--scheduler ADDRESS``: run the per-frame work on a Dask cluster (a
    local one of N single-threaded processes on 127.0.0.1, or a running scheduler). Without
    either, everything runs serially in this process and dask is not imported."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, default=None, metavar="N",
                       help="start a local Dask cluster of N worker processes (one thread "
                            "each, on 127.0.0.1) for the per-frame work; results are "
                            "identical to the serial run")
    group.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="connect to a running Dask scheduler, e.g. tcp://10.0.0.5:8786 "
                            "(every worker must read the dataset at the same path)")


def cluster_client(args):
    """The ``perception.parallel.dask_client`` context the cluster options ask for (it yields
    None, serial, when neither is given)."""

    workers = getattr(args, "workers", None)
    if workers is not None:
        workers = count(workers, "--workers", minimum=1)
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None and not scheduler.strip():
        raise ValueError("--scheduler must be an address such as tcp://HOST:8786, got ''")
    return dask_client(workers=workers, scheduler=scheduler)


def progress_enabled(args) -> bool:
    """Whether the command draws progress bars."""
    if args.progress is not None:
        return bool(args.progress)
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


# ---------------------------------------------------------------------------------------------
# Deprecated names
class _Deprecated(argparse.Action):
    """A hidden old option name: does what the new one does, with a warning on stderr."""

    def __init__(self, option_strings, dest, *, new: str, const_value=None, nargs=None,
                 **kwargs):
        self.new = new
        self.const_value = const_value
        super().__init__(option_strings, dest, nargs=0 if const_value is not None else nargs,
                         **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: warning: {option_string} is deprecated; use {self.new}",
              file=sys.stderr)
        setattr(namespace, self.dest, self.const_value if self.const_value is not None
                else values)


def add_deprecated(group, old: str, new: str, dest: str, *, const=None, **kwargs) -> None:
    """Accept ``old`` as a hidden alias of ``new`` (storing ``const`` for a flag)."""
    group.add_argument(old, dest=dest, action=_Deprecated, new=new, const_value=const,
                       help=argparse.SUPPRESS, **kwargs)



# ---------------------------------------------------------------------------------------------
# Guarantees saved beside a calibration
def guarantee_beside(calibration, method: str, bound: str, option: str = "--calibration"):
    """The risk guarantee saved next to a calibration JSON (``X.json`` ->
    ``X.guarantee.json``, written by ``calperun validate|sweep --conformal``) for ``method``.

    Returns
    -------
    guarantee : RiskGuarantee or None
        None when there is no such file, it holds no guarantee for ``method``, or it was
        fitted with another bound.
    note : str or None
        What was loaded, or why a file there is not used.
    """

    path = guarantee_path(calibration)
    if not path.exists():
        return None, None
    data = read_json(path, option)
    try:
        guarantees = guarantees_from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{option}: {_quoted(path)} is not a saved guarantee ({exc})") from exc
    g = guarantees.get(method)
    if g is None:
        return None, f"{path} holds no guarantee for {method} (has {sorted(guarantees)})"
    fitted = g.metadata.get("bound", bound)
    if fitted != bound:
        return None, (f"{path}: the {method} guarantee was fitted with bound {fitted!r}, "
                      f"not {bound!r}; planning without it")
    return g, f"loaded guarantee {path} (delta {g.delta:g}, {method})"
