"""``benchmarks/solver_convergence.py``: steps from recorded states against the converged one."""

import argparse

import pytest
from bench import load_benchmark


@pytest.fixture(scope="module")
def conv():
    return load_benchmark("solver_convergence")


def test_caps_parse_and_bad_ones_say_what_is_wanted(conv):
    assert conv._pair("8:16") == (8, 16)
    with pytest.raises(argparse.ArgumentTypeError, match="ITERATIONS:LS_ITERATIONS"):
        conv._pair("8")
    with pytest.raises(argparse.ArgumentTypeError, match="positive"):
        conv._pair("0:16")


def test_recorded_sliding_states_score_the_line_search_caps(conv, tmp_path, capsys):
    """On the recorded sliding pads (8 solver iterations) MuJoCo C's line search capped at 8
    is off the converged step in a third of the states; at 16 all but one agree, and that one
    is the solver's 8 iterations, equally off at 24."""
    out = tmp_path / "conv.json"
    res = conv.main(["configs/ch4_regrasp.yaml", "--set", "sim.iterations=8", "--states",
                     "tests/data/ch4_sliding_states.npz", "--mujoco", "8:8", "8:16", "8:24",
                     "100:100", "--mjx", "--json", str(out)])
    rows = {(r["iterations"], r["ls_iterations"]): r for r in res["rows"]}
    assert all(r["engine"] == "mujoco" and r["states"] == 100 for r in res["rows"])
    assert rows[(8, 8)]["above_bound"] >= 20 and rows[(8, 8)]["max"] > 0.1
    assert rows[(8, 16)]["above_bound"] == rows[(8, 24)]["above_bound"] <= 2
    assert rows[(100, 100)]["above_bound"] == 0 and rows[(100, 100)]["max"] == 0.0
    assert out.exists() and "100 states" in capsys.readouterr().out
