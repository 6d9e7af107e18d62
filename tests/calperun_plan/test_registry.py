"""Planner plugins: a user's module loaded by file or module name (``calperun validate |
sweep --plugin``), its planners joining ``--planner``; clear errors naming the option."""

import sys
import textwrap

import numpy as np
import pytest

from calperun_plan import cli, registry
from calperun_plan import plan as plan_registry

PLANNER = textwrap.dedent("""
    import numpy as np
    from calperun_plan.plan import Plan, Risk, register_planner
    from calperun_plan.trajectories import Trajectory

    CALLS = []

    def stand_still(perception, risk_budget, *, candidates=None, bound="union", **unused):
        CALLS.append(risk_budget)
        n = 4 if candidates is None else candidates.n_steps
        poses = np.zeros((n + 1, 3))
        risk = Risk(0.0, np.zeros(n), 0.0, 0.0, "allocation")
        return Plan(Trajectory(poses, perception.dt, braking=True), risk, "ok", risk_budget)

    {register}
""")


@pytest.fixture
def clean_registry(monkeypatch):
    """Plugins registered in a test do not leak into the others."""
    monkeypatch.setattr(plan_registry, "_PLANNERS", dict(plan_registry._PLANNERS))
    monkeypatch.setattr(registry, "_LOADED", {})
    yield


def write(tmp_path, name, register='register_planner("still-{tag}", stand_still)'):
    path = tmp_path / f"{name}.py"
    path.write_text(PLANNER.format(register=register.format(tag=name)))
    return path


def test_a_file_plugin_registers_its_planner_once(tmp_path, clean_registry):
    path = write(tmp_path, "mine")
    assert registry.load_plugin(str(path)) == ("still-mine",)
    planner = plan_registry.get_planner("still-mine")
    assert "still-mine" in plan_registry.planner_names()
    # Idempotent: naming it again (also as a relative or Path spec) does not re-import it.
    assert registry.load_plugin(path) == ("still-mine",)
    assert plan_registry.get_planner("still-mine") is planner


def test_a_module_plugin_and_a_named_function(tmp_path, clean_registry, monkeypatch):
    write(tmp_path, "user_planners_mod", register="")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        names = registry.load_plugin("user_planners_mod:stand_still")
        assert names == ("stand_still",)
        assert plan_registry.get_planner("stand_still") is sys.modules[
            "user_planners_mod"].stand_still
    finally:
        sys.modules.pop("user_planners_mod", None)


@pytest.mark.parametrize(("spec", "words"), [
    ("{tmp}/missing.py", ["plugin", "no such file", "missing.py"]),
    ("no_such_module_anywhere", ["plugin", "no module named", "no_such_module_anywhere"]),
    ("{tmp}/silent.py", ["plugin", "registered no planner", "register_planner"]),
    ("{tmp}/silent.py:nothing", ["plugin", "no function", "nothing"]),
    ("{tmp}/silent.py:CALLS", ["plugin", "not callable", "CALLS"]),
    ("{tmp}/broken.py", ["plugin", "importing it failed", "ZeroDivisionError"]),
    ("not a module!", ["plugin", "neither a .py file nor a module name"]),
    ("", ["plugin", "must name"]),
])
def test_bad_plugins_name_the_option(tmp_path, clean_registry, spec, words):
    write(tmp_path, "silent", register="")
    (tmp_path / "broken.py").write_text("1 / 0\n")
    with pytest.raises(ValueError) as exc:
        registry.load_plugin(spec.format(tmp=tmp_path))
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))
    assert "broken" not in " ".join(m for m in sys.modules if m.startswith("calperun_plugin_"))


def test_a_plugin_that_is_not_a_string_is_a_type_error(clean_registry):
    with pytest.raises(TypeError, match="plugin"):
        registry.load_plugin(3)


@pytest.mark.parametrize(("argv", "found"), [
    (["validate", "--plugin", "a.py", "--planner", "x"], ["a.py"]),
    (["sweep", "--plugin=a.py", "--plug", "b", "--plu=c:f"], ["a.py", "b", "c:f"]),
    (["validate", "--planner", "x", "--pl", "a.py"], []),  # ambiguous: argparse's to reject
    (["validate", "--", "--plugin", "a.py"], []),
])
def test_plugins_are_found_before_parsing(argv, found):
    assert registry.plugins_in(argv) == found


# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["validate", "sweep"])
def test_the_cli_lists_a_plugin_planner_in_help(tmp_path, clean_registry, capsys, command):
    path = write(tmp_path, "helpful")
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--planner", "still-helpful", "--plugin", str(path), "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "still-helpful" in text and "--plugin FILE.py|MODULE[:FUNCTION]" in text


@pytest.mark.parametrize(("argv", "words"), [
    (["validate", "--plugin", "{tmp}/missing.py", "--simulate", "2"],
     ["--plugin", "no such file"]),
    (["sweep", "--plugin", "{tmp}/silent.py", "--simulate", "2"],
     ["--plugin", "registered no planner"]),
    (["validate", "--plugin", "{tmp}/helpful.py", "--planner", "still-other", "--simulate",
      "2"], ["--planner", "still-other"]),
])
def test_cli_plugin_errors_are_one_line(tmp_path, clean_registry, capsys, argv, words):
    write(tmp_path, "silent", register="")
    write(tmp_path, "helpful")
    argv = [a.format(tmp=tmp_path) for a in argv] + ["--out", str(tmp_path / "out")]
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"calperun {argv[0]}: error: ")
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not (tmp_path / "out").exists()


def test_a_parser_built_by_hand_loads_plugins_in_check(tmp_path, clean_registry):
    from calperun_plan.commands import validate

    path = write(tmp_path, "late")
    args = cli.build_parser(only=("validate",)).parse_args(
        ["validate", "--plugin", str(path), "--simulate", "2"])
    args.planner = "still-late"  # as a caller that sets it after parsing would
    validate.check(args)
    assert "still-late" in plan_registry.planner_names()
    args.planner = "still-nobody"
    with pytest.raises(ValueError, match="--planner"):
        validate.check(args)


def test_the_plugin_planner_is_what_validate_runs(tmp_path, clean_registry, capsys):
    path = write(tmp_path, "counted")
    out = tmp_path / "out"
    assert cli.main(["sweep", "--plugin", str(path), "--planner", "still-counted",
                     "--simulate", "2", "--methods", "uncal", "--budgets", "0.05", "0.1",
                     "--out", str(out), "--no-progress"]) == 0
    module = next(m for n, m in sys.modules.items() if n.startswith("calperun_plugin_counted"))
    # Two frames, one method, two budgets: four calls, with the budgets asked for.
    assert sorted(module.CALLS) == [0.05, 0.05, 0.1, 0.1]
    assert np.isfinite(module.CALLS).all()
    assert "still-counted planner" in capsys.readouterr().out


def test_a_plugin_planner_runs_on_cluster_workers(tmp_path, clean_registry, capsys):
    """Worker processes have their own registry: the plugin is imported there too (without
    it the workers would not know the planner's name)."""
    path = write(tmp_path, "remote")
    out = tmp_path / "out"
    assert cli.main(["sweep", "--plugin", str(path), "--planner", "still-remote",
                     "--simulate", "2", "--methods", "uncal", "--budgets", "0.05",
                     "--out", str(out), "--no-progress", "--workers", "1"]) == 0
    module = next(m for n, m in sys.modules.items() if n.startswith("calperun_plugin_remote"))
    assert module.CALLS == []  # every call ran in the worker process
    doc = __import__("json").loads((out / "sweep.json").read_text())
    row = next(r for r in doc["sweep"] if r["method"] == "uncal ROQ")
    assert row["n"] == 2 and row["mean_progress"] == 0.0 and row["fallback_rate"] == 0.0
