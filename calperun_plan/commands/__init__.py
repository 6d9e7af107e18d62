"""Subcommands of the ``calperun`` CLI, one module each (see :mod:`calperun_plan.cli`)."""
