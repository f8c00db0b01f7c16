"""The co-design Pareto study (jaxfin._codesign.pareto, `jaxfin codesign --pareto`): the
front is solved from the tightest limit to the loosest, each point warm-started from the
best design evaluated before it that meets its limits (recomputed here from the histories),
and is then monotone in the training objective; the last point reproduces `run_codesign`
started by hand; the step compiles once for the whole study; the files, the `jaxfin.load`
round trip, an interrupted study's kept points, the figure's marking of infeasible points,
and the one-line errors for bad `[pareto]` / `--pareto` input (before anything is traced).

Kept cheap: the problem has the structure of examples/codesign_field.toml (n_elements = 2,
T = 8 s, 4 training samples, the same design keys, scales and constraints), so it shares the
compiled step and forward evaluation with tests/test_codesign.py and the gallery's
co-design examples (xdist group "ensemble"); a study costs a few steps per point. A new
structure (2 samples, a shorter T) would compile its own programs (~35 s of CPU).
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxfin
from jaxfin._cli import main
from jaxfin._codesign import (
    TRACES,
    Codesigner,
    ParetoPoint,
    ParetoRun,
    codesign_config_from_dict,
    pareto,
    pareto_config_from_dict,
    parse_param_box,
    parse_pareto_flag,
    run_codesign,
)
from jaxfin._io import JOB_MARKER, read_scenario_tables
from jaxfin._plot.pareto import pareto_figure

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "codesign_field.toml"
PARETO_MODULE = sys.modules["jaxfin._codesign.pareto"]  # the attribute is the function `pareto`
# A start that meets every limit below on the training set with the back-off (field
# ≈ 1.9 kV/mm, SPR margin ≈ 0.13 1/s), so that every point is training-feasible and the
# front's monotonicity is checked at every point.
START = {
    "h_p": {"low": 1.0e-4, "high": 1.0e-3, "init": 3.0e-4},
    "h_b": {"low": 3.0e-4, "high": 8.0e-4, "init": 3.4e-4},
    "mu": {"low": 0.05, "high": 2.0, "init": 0.3},
}


def _tables():
    sc, extras = read_scenario_tables(EXAMPLE, extra_tables=("design", "codesign", "uncertain"))
    return sc, extras


def _front_is_monotone_warm_started_and_reproduces_the_loop():
    sc, extras = _tables()
    table = dict(extras["codesign"], steps=6)
    front = {"limit": "field_max", "low": 2.2e6, "high": 3.0e6, "n": 3, "steps": 4}
    partial = []
    traces = TRACES["step"]
    run = pareto(sc, START, table, extras["uncertain"], front, on_point=lambda p, r: partial.append((p, r)))
    pts = run.points
    # Solved from the tightest (smallest upper limit) to the loosest, linearly spaced.
    np.testing.assert_array_equal([p.limit for p in pts], np.linspace(2.2e6, 3.0e6, 3))
    assert [p.index for p in pts] == [0, 1, 2] and [p.steps for p in pts] == [6, 4, 4]
    # Each point's field constraint has that point's limit, and its verdict follows from the
    # value (an independent comparison, not the code's flag copied).
    for p in pts:
        c = p.constraints["field"]
        assert c["limit"] == p.limit and c["satisfied"] == (c["value"] <= p.limit)
        assert p.swept_limiting == ("field" in p.limiting)
    # Warm start: point 0 at the table's init; point k at the best training design evaluated
    # before it that meets its limits with the back-off: recomputed here from the histories.
    for v in parse_param_box(START, sc):
        np.testing.assert_allclose(pts[0].initial[v.key], v.init, rtol=1e-12)
    assert pts[0].start is None
    backoff = run.config["backoff"]
    for k in (1, 2):
        evaluated = [(e["objective"], e["constraints"], e["design"]) for r in run.runs[:k] for e in r.history
                     if e["n_failed"] == 0]
        evaluated += [(r.objective["final"], {n: c["value"] for n, c in r.constraints_train.items()}, r.design)
                      for r in run.runs[:k]]
        lim = pts[k].limit
        ok = [(f, x) for f, c, x in evaluated
              if c["field"] <= lim * (1 - backoff) and c["spr_margin"] >= 0.03 + backoff * run.spr_scale]
        f_best, x_best = min(ok, key=lambda t: t[0])
        for key in x_best:
            np.testing.assert_allclose(pts[k].initial[key], x_best[key], rtol=1e-12)
        # The start's training objective, re-evaluated by the point, is that design's, and it
        # is no worse than the previous point's returned design.
        np.testing.assert_allclose(pts[k].objective["initial_train"], f_best, rtol=1e-10)
        assert f_best <= pts[k - 1].objective["train"] * (1 + 1e-12)
        st = pts[k].start
        src = run.runs[st["point"]]
        x_src = src.design if st["step"] is None else src.history[st["step"]]["design"]
        np.testing.assert_allclose([x_src[key] for key in x_best], list(x_best.values()), rtol=1e-12)
    # The front: every point training-feasible (so the check below is not vacuous), and a
    # looser limit never gives a worse training objective than a tighter one.
    assert all(p.feasible_train for p in pts), [(p.limit, p.constraints) for p in pts]
    f = np.asarray([p.objective["train"] for p in pts])
    assert np.all(f[1:] <= f[:-1] * (1 + 1e-10)), f
    # One compilation of the step for the whole study (at most the first point's; none
    # after it), and one SPR scale for every point.
    assert TRACES["step"] - traces <= 1 and run.timing["step_traces"] <= 1
    assert [p.step_traces for p in pts[1:]] == [0, 0]
    assert all(r.constraints["spr_margin"]["scale"] == run.spr_scale for r in run.runs)
    # on_point: after each point, the study so far.
    assert [len(p.points) for p, _ in partial] == [1, 2, 3] and not any(p.complete for p, _ in partial) and run.complete
    assert [r.design for _, r in partial] == [p.design for p in pts]
    # Reference: the last point is `run_codesign` at its limit, started by hand from its warm
    # start, with the study's SPR scale (the loop written out).
    design = {k: dict(v, init=pts[2].initial[f"beam.{k}" if k != "mu" else "controller.mu"]) for k, v in START.items()}
    cfg = codesign_config_from_dict(dict(table, steps=4, field_max=3.0e6))
    ref = run_codesign(Codesigner(sc, parse_param_box(design, sc), cfg, extras["uncertain"]), progress=False,
                       mu_star_ref=run.spr_scale)
    for key, v in ref.design.items():
        np.testing.assert_allclose(pts[2].design[key], v, rtol=1e-12)
    np.testing.assert_allclose(pts[2].objective["val"], ref.objective["final_val"], rtol=1e-12)
    assert pts[2].feasible == ref.feasible and pts[2].limiting == ref.limiting


def _config_file(tmp_path: Path) -> Path:
    """examples/codesign_field.toml started at START, with a [pareto] table."""
    text = EXAMPLE.read_text()
    for key, entry in START.items():
        old = f"{key} = {{ low = {entry['low']:.1e}, high = {entry['high']:.1e} }}".replace("e-0", "e-")
        if old not in text:
            old = f"{key} = {{ low = {entry['low']}, high = {entry['high']} }}"
        assert old in text, old
        text = text.replace(old, old[:-2] + f", init = {entry['init']!r} }}")
    cfg = tmp_path / "pareto.toml"
    # The swept limit is field_max, as the example's own field limit: the same constraints,
    # the same compiled step (sweeping u_max would add a constraint and compile anew).
    cfg.write_text(text + '\n[pareto]\nlimit = "field_max"\nlow = 1.0e6\nhigh = 1.5e6\nn = 5\nsteps = 2\n')
    return cfg


def _cli_files_and_load_round_trip(tmp_path, capsys):
    cfg = _config_file(tmp_path)
    out = tmp_path / "out"
    # --pareto replaces the table's limit, low, high and n; its steps (2) stay.
    rc = main(["codesign", "--config", str(cfg), "--out", str(out), "--pareto", "field_max=2.5e6:3e6:2", "--steps", "3"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "Pareto front of mean ise_theta (minimize) over field_max" in captured.out
    data = json.loads((out / "pareto.json").read_text())
    assert json.loads((out / JOB_MARKER).read_text())["command"] == "codesign --pareto"
    assert data["complete"] and data["limit"] == "field_max" and data["n_points"] == 2
    assert [p["limit"] for p in data["points"]] == [2.5e6, 3.0e6] and [p["steps"] for p in data["points"]] == [3, 2]
    assert data["n_feasible"] == sum(p["feasible"] for p in data["points"]) >= 1
    rows = list(csv.DictReader((out / "pareto.csv").open()))
    assert len(rows) == 2
    for row, p in zip(rows, data["points"]):
        assert float(row["field_max"]) == p["limit"] and float(row["objective_val"]) == p["objective"]["val"]
        assert row["feasible"] == str(p["feasible"]) and row["limiting"] == ";".join(p["limiting"])
        assert float(row["beam.h_p"]) == p["design"]["beam.h_p"] and float(row["field"]) == p["constraints"]["field"]["value"]
        # Each point's full co-design result, as `jaxfin codesign` writes it.
        point = json.loads((out / p["dir"] / "codesign.json").read_text())
        assert point["design"] == p["design"] and point["constraints"]["field"]["limit"] == p["limit"]
        assert point["objective"]["final_val"] == p["objective"]["val"] and len(point["history"]) == p["steps"]
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # jaxfin.load: the study (one row per point) and each point (a co-design result).
    r = jaxfin.load(out)
    df = r.to_pandas()
    assert r.kind == "codesign-pareto" and r.data["points"][1]["design"] == data["points"][1]["design"]
    assert list(df["field_max"]) == [2.5e6, 3.0e6]
    for col in ("objective_train", "objective_val", "field", "spr_margin", "beam.h_b", "controller.mu"):
        np.testing.assert_array_equal(df[col].to_numpy(float), [float(x[col]) for x in rows], err_msg=col)
    assert list(df["feasible"]) == [p["feasible"] for p in data["points"]]
    assert jaxfin.load(out / "point_1").kind == "codesign"
    # The directory cannot be reused by another job (here a plain co-design run) without --force.
    rc = main(["codesign", "--config", str(EXAMPLE), "--out", str(out), "--steps", "1"])
    assert rc == 2 and "holds the outputs of `jaxfin codesign --pareto" in capsys.readouterr().err


def _interrupted_study_keeps_its_finished_points(tmp_path, capsys, monkeypatch):
    """Ctrl-C during the second point: exit 130, the first point's files are there."""
    calls = []
    real = PARETO_MODULE.run_codesign

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(PARETO_MODULE, "run_codesign", interrupted)
    out = tmp_path / "stopped"
    rc = main(["codesign", "--config", str(_config_file(tmp_path)), "--out", str(out), "--steps", "2"])
    err = capsys.readouterr().err
    assert rc == 130 and "interrupted after 1/5 Pareto points" in err, err
    data = json.loads((out / "pareto.json").read_text())
    assert not data["complete"] and data["n_points"] == 1 and data["points"][0]["limit"] == 1.0e6  # the table's range
    assert (out / "point_0" / "codesign.json").exists() and not (out / "point_1").exists()
    assert len(list(csv.DictReader((out / "pareto.csv").open()))) == 1 and (out / "pareto.png").exists()
    assert len(jaxfin.load(out).to_pandas()) == 1


@pytest.mark.xdist_group("ensemble")  # with tests/test_codesign.py and the co-design examples: one compilation
def test_pareto_front_cli_files_and_interrupt(tmp_path, capsys, monkeypatch):
    traces = TRACES["step"]
    _front_is_monotone_warm_started_and_reproduces_the_loop()
    _cli_files_and_load_round_trip(tmp_path, capsys)
    _interrupted_study_keeps_its_finished_points(tmp_path, capsys, monkeypatch)
    assert TRACES["step"] - traces <= 1  # three studies and a reference run: one compilation at most


@pytest.mark.parametrize(
    "table, error, fragment",
    [
        ({"limit": "field_mx", "low": 1e6, "high": 2e6, "n": 3}, ValueError, "pareto.limit = 'field_mx' (did you mean 'field_max'?)"),
        ({"limit": "steps", "low": 1e6, "high": 2e6, "n": 3}, ValueError, "must be one of 'field_max', 'u_max', 'mass_max'"),
        ({"limit": "field_max", "low": 3e6, "high": 2e6, "n": 3}, ValueError, "pareto: low = 3000000.0 must be < high = 2000000.0"),
        ({"limit": "field_max", "low": 2e6, "high": 2e6, "n": 3}, ValueError, "must be < high = 2000000.0"),
        ({"limit": "field_max", "low": 1e6, "high": 2e6, "n": 1}, ValueError, "pareto.n = 1: must be an integer ≥ 2"),
        ({"limit": "field_max", "low": -1e6, "high": 2e6, "n": 3}, ValueError, "pareto.low = -1000000.0: field_max must be finite and > 0 [V/m]"),
        ({"limit": "u_max", "low": 0.0, "high": 2e3, "n": 3}, ValueError, "pareto.low = 0.0: u_max must be finite and > 0 [V]"),
        ({"limit": "spr_margin_min", "low": -0.1, "high": 0.1, "n": 3}, ValueError, "spr_margin_min must be finite and ≥ 0 [1/s]"),
        ({"limit": "omega1_min", "low": 10.0, "high": float("inf"), "n": 3}, ValueError, "pareto.high = inf: omega1_min must be finite"),
        ({"limit": "field_max", "low": 1e6, "high": 2e6, "n": 3, "steps": 0}, ValueError, "pareto.steps = 0: must be an integer ≥ 1"),
        ({"limit": "field_max", "low": 1e6, "high": 2e6}, ValueError, "[pareto] needs limit, low, high and n; missing: n"),
        ({"limit": "field_max", "low": 1e6, "high": 2e6, "n": 3, "stepz": 2}, ValueError, "unknown key 'stepz' in [pareto]"),
        ({"limit": "field_max", "low": 1e6, "high": 2e6, "n": 2.5}, TypeError, "pareto.n = 2.5 has type float"),
        ({"limit": 3, "low": 1e6, "high": 2e6, "n": 2}, TypeError, "pareto.limit = 3 has type int"),
    ],
)
def test_bad_pareto_table_is_one_line_before_tracing(table, error, fragment):
    traces = dict(TRACES)
    with pytest.raises(error) as e:
        pareto_config_from_dict(table)
    assert fragment in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert TRACES == traces


@pytest.mark.parametrize(
    "flag, fragment",
    [
        ("field_max=1e6:2e6", "--pareto 'field_max=1e6:2e6': must be LIMIT=LOW:HIGH:N (e.g. field_max=0.5e6:4e6:8)"),
        ("field_max:1e6:2e6:3", "must be LIMIT=LOW:HIGH:N"),
        ("field_max=a:2e6:3", "LOW and HIGH must be numbers"),
        ("field_max=1e6:2e6:3.5", "N = '3.5' must be an integer ≥ 2"),
    ],
)
def test_bad_pareto_flag_is_one_line(flag, fragment):
    with pytest.raises(ValueError) as e:
        parse_pareto_flag(flag)
    assert fragment in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_pareto_flag_parses_and_cli_refuses_bad_input_before_tracing(tmp_path, capsys):
    assert parse_pareto_flag("field_max=0.5e6:4e6:8") == {"limit": "field_max", "low": 0.5e6, "high": 4e6, "n": 8}
    c = pareto_config_from_dict(parse_pareto_flag("omega1_min=10:40:4"))
    np.testing.assert_array_equal(c.values(), [40.0, 30.0, 20.0, 10.0])  # a lower limit: tightest (largest) first
    traces = dict(TRACES)
    for flag, fragment in (("field_max=3e6:2e6:4", "pareto: low = 3000000.0 must be < high = 2000000.0"),
                           ("fieldmax=1e6:2e6:4", "pareto.limit = 'fieldmax'"),
                           ("field_max=1e6:2e6:1", "pareto.n = 1")):
        out = tmp_path / "never"
        rc = main(["codesign", "--config", str(EXAMPLE), "--out", str(out), "--pareto", flag])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.count("\n") == 0 and fragment in err, err
        assert not out.exists()  # refused before the output directory is made
    # A bad [pareto] table in the file is refused even when --pareto replaces it.
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text() + '\n[pareto]\nlimit = "field_max"\nlow = 1e6\nhigh = 2e6\nn = 3\nstep = 3\n')
    rc = main(["codesign", "--config", str(bad), "--out", str(tmp_path / "o"), "--pareto", "field_max=1e6:2e6:3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "unknown key 'step' in [pareto] (did you mean 'steps'?)" in err, err
    assert TRACES == traces


def test_pareto_figure_marks_infeasible_points():
    """pareto.png's panels from a hand-made study: the front joins the feasible points only,
    the infeasible one is a separate ✕, the design panel draws each variable's box coordinate."""
    box = {"beam.h_p": {"low": 1e-4, "high": 1e-3, "scale": "log", "unit": "m"},
           "controller.mu": {"low": 0.05, "high": 2.0, "scale": "linear", "unit": "1/s"}}

    def point(k, limit, f, feasible, h_p, mu):
        return ParetoPoint(index=k, limit=limit, steps=2, start=None, initial={}, design={"beam.h_p": h_p, "controller.mu": mu},
                           objective={"train": f * 1.1, "val": f, "initial_train": f, "initial_val": f}, feasible=feasible,
                           feasible_train=feasible, limiting=["field"], swept_limiting=True, constraints={}, n_failed=0,
                           time_s=1.0, step_traces=0, dir=f"point_{k}")

    pts = [point(0, 1e6, 3.0, False, 1e-4, 0.05), point(1, 2e6, 2.0, True, 10 ** -3.5, 1.025), point(2, 3e6, 1.0, True, 1e-3, 2.0)]
    run = ParetoRun(limit="field_max", constraint="field", unit="V/m", sense="<=", order="tightest to loosest",
                    pareto={"limit": "field_max", "low": 1e6, "high": 3e6, "n": 4, "steps": None}, config={},
                    design_vars=box, objective={"name": "ise_theta", "statistic": "mean", "direction": "minimize"},
                    spr_scale=0.5, points=pts, complete=False, timing={}, runs=[])
    fig = pareto_figure(run)
    a, b = fig.axes[:2]
    lines = {ln.get_label(): ln for ln in a.lines}
    np.testing.assert_array_equal(lines["validation, feasible"].get_xdata(), [2.0, 3.0])  # kV/mm
    np.testing.assert_array_equal(lines["validation, NOT feasible"].get_xdata(), [1.0])
    np.testing.assert_array_equal(lines["validation, NOT feasible"].get_ydata(), [3.0])
    front = [ln for ln in a.lines if ln.get_label().startswith("_") and ln.get_linestyle() == "-"]
    assert len(front) == 1 and list(front[0].get_xdata()) == [2.0, 3.0]
    z = {ln.get_label().split(" ")[0]: ln.get_ydata() for ln in b.lines}
    np.testing.assert_allclose(z["beam.h_p"], [0.0, 0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(z["controller.mu"], [0.0, 0.5, 1.0], atol=1e-12)
    assert "3 of 4 points" in fig._suptitle.get_text()
