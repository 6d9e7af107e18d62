"""``calperun sweep``: realized collision rate against the risk budget, per perception method.

Every test frame of a logged (or simulated) dataset is planned under each budget with each
perception method (and with the method paper's cost maps for uncal / pw-cal); the realized
collision rate with its Clopper-Pearson interval, the mean claimed risk, the mean progress and
the fallback rate are printed, and ``sweep.png`` plus ``sweep.json`` are written under ``--out``.
The data, split and calibration options are those of ``calperun validate``.
"""

from __future__ import annotations

from pathlib import Path

from calperun_plan.commands import validate
from calperun_plan.validate import REPORT_FORMAT, REPORT_VERSION, json_safe
from perception.atomic import save_figure, write_json

DESCRIPTION = ("Plan every test frame under each risk budget with each perception method and "
               "compare the realized collision rate with the budget; writes sweep.json and "
               "sweep.png. Data, split and calibration options as in calperun validate.")


def run(args) -> int:
    report = validate.evaluate(args)
    sweep = report.sweep
    print(f"\nRisk sweep over {len(report.evaluation.frames)} test frames "
          f"({report.settings['planner']} planner, {report.settings['bound']} bound)")
    print(sweep.table())
    out = Path(args.out)
    doc = {"format": REPORT_FORMAT, "format_version": REPORT_VERSION,
           "settings": report.settings, "sweep": json_safe(sweep.summary())}
    print(f"json: {write_json(out / 'sweep.json', doc)}")
    print(f"figure: {save_figure(sweep.figure(), out / 'sweep.png')}")
    return 0


#: ``--plugin`` modules are imported before the arguments are parsed, as for validate.
before_parsing = validate.before_parsing


def add_arguments(p) -> None:
    validate.add_arguments(p, out="sweep")
