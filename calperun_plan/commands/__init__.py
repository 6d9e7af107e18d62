"""Subcommands of the ``calperun`` CLI, one module each (see :mod:`calperun_plan.cli`).

Each module imports what its command needs at its top; :mod:`calperun_plan.cli` imports a
module only when its command is run (or its ``--help`` asked for), so the listing of
``calperun --help`` comes from :data:`SUMMARIES` alone.
"""

#: The one-line help of each command, as ``calperun --help`` lists it (one entry per module of
#: this package that does not start with an underscore).
SUMMARIES = {
    "demo": "simulate, calibrate, evaluate, plan and validate on embedded data",
    "evaluate": "compare uncalibrated, pixel-wise and object-wise calibrated perception",
    "ingest": "read real logs (nuScenes + model outputs) into a logged dataset",
    "plan": "plan one frame and show every candidate's risk",
    "simulate": "simulate BEV perception over pedestrian tracks (and cars) and write a dataset",
    "sweep": "realized collision rate vs risk budget",
    "validate": "plans vs logged ground truth: Table-1 analogue and sweep",
}
