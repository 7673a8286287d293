"""The speed–accuracy map (spg_jax.tradeoff): rules, Pareto front, convergence order, and one
real point run end to end through the command line in its own process."""
import json
import math

import numpy as np
import pytest

from spg_jax import cli, tradeoff


def _row(name, wall, error, knob="DX", status="completed", h=1.0):
    return {"name": name, "knob": knob, "value": name, "status": status, "wall_s": wall, "error": error,
            "spacing_mm": h, "errors": {"e": error}}


def test_recommendations_follow_the_rules():
    rows = [_row("a", 1.0, 0.20), _row("b", 2.0, 0.08), _row("c", 5.0, 0.02), _row("d", 9.0, 0.025),
            _row("e", 0.5, 0.001, status="failed")]
    rec = tradeoff.recommend(rows)
    assert rec["fast look"]["point"] == "b"       # cheapest at <= 10 %
    assert rec["design study"]["point"] == "c"    # cheapest at <= 3 % (d is slower)
    assert rec["final answer"]["point"] == "c"    # nothing reaches 1 %: the most accurate completed one
    assert "most accurate" in rec["final answer"]["rule"]
    # with a reference run (a scene without an analytic answer), a limit no point meets
    # recommends the reference settings, not the point that happens to be closest
    rows.append(_row("ref", 99.0, 0.0, knob="reference"))
    rec = tradeoff.recommend(rows)
    assert rec["design study"]["point"] == "c"
    assert rec["final answer"]["point"] == "ref" and "reference settings" in rec["final answer"]["rule"]
    # d is beaten by c; neither the failed run nor the reference is on the front
    assert tradeoff.pareto(rows) == {"a", "b", "c"}


def test_convergence_order_of_a_known_power_law():
    # e = 0.3 h^2 exactly: the observed order must be 2 to round-off, with signs kept in the table
    rows = [_row(f"h{h}", 1.0, 0.0, knob="spacing", h=h) for h in (2.0, 1.0, 0.5)]
    for r in rows:
        r["errors"] = {"e": -0.3 * r["spacing_mm"] ** 2}
    orders = tradeoff.convergence_orders(rows, "e")
    assert [o["h1_mm"] for o in orders] == [2.0, 1.0]
    assert all(abs(o["order"] - 2.0) < 1e-12 for o in orders)


def test_unknown_plan_is_refused(capsys):
    assert cli.main(["bench", "tradeoff", "no_such_scene"]) == 2
    assert "no trade-off plan" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no trade-off plan"):
        tradeoff.run_tradeoff("no_such_scene")


def test_one_point_end_to_end(tmp_path, capsys):
    """The coarsest bar-wave point (180 particles) through ``spg-jax bench tradeoff``: its own
    process, its result and report files, errors equal to the analysis' own, and a resumed
    sweep reuses it without running again."""
    out = tmp_path / "tradeoff"
    assert cli.main(["bench", "tradeoff", "bar_wave", "--only", "h4", "--out", str(out)]) == 0
    result = json.loads((out / "bar_wave" / "h4" / "result.json").read_text())
    assert result["status"] == "completed" and result["n_particles"] == 180
    assert result["peak_rss_mib"] > 50  # a JAX process: its own peak RSS, not zero
    for f in ("tradeoff.csv", "tradeoff.md", "pareto.png"):
        assert (out / "bar_wave" / f).stat().st_size > 0
    res = tradeoff.run_tradeoff("bar_wave", out_dir=out, report_only=True, progress=False)
    (row,) = res["rows"]
    assert row["errors"]["wave_speed_error"] == result["wave_speed_error"]
    # at 4 mm (two cells across the 8 mm section, 19 along) the front is dispersed but the
    # wave speed is still within 10 % of c_P: a broken run would be far off or NaN
    assert math.isfinite(row["error"]) and abs(row["errors"]["wave_speed_error"]) < 0.10
    assert res["recommended"]["fast look"]["point"] == "h4"
    assert np.isclose(row["wall_s"], result["wall_s"])
