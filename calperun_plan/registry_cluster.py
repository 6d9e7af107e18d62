"""Planner plugins on a Dask cluster: every worker imports them before its first task.

A worker process has its own planner registry, so a planner that a ``--plugin`` registered in
the client process is unknown there until the worker imports the plugin too.
:func:`install_plugins` registers a :class:`distributed.WorkerPlugin` that does so on every
worker, also on workers that join later. File plugins are sent as absolute paths: the workers
must see the same file system (a local cluster does; on a remote one, install the module).
"""

from __future__ import annotations

from pathlib import Path

from distributed.diagnostics.plugin import WorkerPlugin

from calperun_plan.registry import _split, load_plugins


def _absolute(spec: str) -> str:
    target, function = _split(spec)
    if target.endswith(".py") or "/" in target or "\\" in target:
        target = str(Path(target).resolve())
    return target if function is None else f"{target}:{function}"


class PlannerPlugins(WorkerPlugin):
    """Imports planner plugins (:func:`calperun_plan.registry.load_plugin`) on a worker."""

    name = "calperun-planner-plugins"

    def __init__(self, specs, option: str = "--plugin"):
        self.specs = tuple(_absolute(s) for s in specs)
        self.option = option

    def setup(self, worker):
        load_plugins(self.specs, self.option)


def install_plugins(client, specs, option: str = "--plugin") -> None:
    """Make every worker of ``client`` import ``specs`` (a worker's failure is raised here)."""
    if specs:
        client.register_plugin(PlannerPlugins(specs, option), name=PlannerPlugins.name)
