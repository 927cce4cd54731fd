"""``benchmarks/plot_tuning.py``: the curves it draws and the target it marks."""

import json

import numpy as np
import pytest
from bench import load_benchmark


@pytest.fixture(scope="module")
def pt():
    return load_benchmark("plot_tuning")


def _res(grad_losses, worlds=8):
    """A tuning.py result: its evaluations count world-rollouts (a gradient step is one batch
    of ``worlds``, a generation ``population`` batches)."""
    return {"worlds": worlds, "methods": {
        "gradient": {"losses": grad_losses,
                     "evaluations": [worlds * (i + 1) for i in range(len(grad_losses))]},
        "cma_es": {"losses": [50.0, 20.0, 30.0, 10.0, 12.0],
                   "evaluations": [128, 256, 384, 512, 640]},
        "random_search": {"losses": [60.0, 40.0], "evaluations": [128, 256]}}}


def test_curves_are_best_so_far_against_world_rollouts_with_the_target(pt, tmp_path):
    coll = {"note": "two runs", "a": _res([90.0, 30.0, 45.0, 8.0]), "b": _res([70.0, 80.0])}
    p = tmp_path / "raw.json"
    p.write_text(json.dumps(coll))
    one = tmp_path / "one.json"
    one.write_text(json.dumps(_res([5.0])))
    inputs = pt.load_inputs([f"{p}:a=first", f"{p}:b", f"{one}=one run"])
    assert [lab for lab, _ in inputs] == ["first", "b", "one run"]
    data = pt.curves(inputs)
    c = data["curves"]
    assert list(c) == ["first", "cma_es", "random_search", "b", "one run"]  # baselines once
    np.testing.assert_array_equal(c["first"][0], [8.0, 16.0, 24.0, 32.0])
    np.testing.assert_array_equal(c["first"][1], [90.0, 30.0, 30.0, 8.0])
    np.testing.assert_array_equal(c["cma_es"][1], [50.0, 20.0, 20.0, 10.0, 10.0])
    # CMA-ES first reaches its best (10) after 4 generations of 16 batches of 8 worlds
    assert data["target"] == {"loss": 10.0, "rollouts": 512.0, "tenth": 51.2}
    assert [lab for lab, _ in pt.load_inputs([str(p), str(one)])] == ["a", "b", "one"]
    out = tmp_path / "fig.png"
    pt.plot(data, str(out), "t")
    assert out.stat().st_size > 1000 and out.read_bytes()[:4] == b"\x89PNG"


def test_a_wrong_key_lists_the_results_there(pt, tmp_path):
    p = tmp_path / "raw.json"
    p.write_text(json.dumps({"a": _res([1.0]), "b": _res([2.0])}))
    with pytest.raises(SystemExit, match="no result 'c'; valid: a, b"):
        pt.load_inputs([f"{p}:c"])
    q = tmp_path / "other.json"
    q.write_text(json.dumps({"x": 1}))
    with pytest.raises(SystemExit, match="neither a tuning.py result"):
        pt.load_inputs([str(q)])


def test_a_dotted_key_picks_a_result_nested_deeper(pt, tmp_path):
    p = tmp_path / "raw.json"
    p.write_text(json.dumps({"damped": {"comparison": _res([3.0, 2.0]), "tune": {}},
                             "lr0.5": _res([4.0])}))
    (lab, res), = pt.load_inputs([f"{p}:damped.comparison=adam"])
    assert lab == "adam" and res["methods"]["gradient"]["losses"] == [3.0, 2.0]
    (lab, res), = pt.load_inputs([f"{p}:lr0.5"])  # a key with a dot of its own
    assert lab == "lr0.5" and res["methods"]["gradient"]["losses"] == [4.0]
    with pytest.raises(SystemExit, match="no 'comparsion' on the path"):
        pt.load_inputs([f"{p}:damped.comparsion"])
    with pytest.raises(SystemExit, match="'damped.tune' is not a tuning.py result"):
        pt.load_inputs([f"{p}:damped.tune"])
