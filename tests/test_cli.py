"""The ``armhand`` command line: simulate on CPU MuJoCo (outputs, randomized worlds, every
config under pd_hold), export-xml, the subcommand registry and every error path. The MJX
engine of ``simulate`` is exercised by tests/test_sim_validate.py (one MJX compilation)."""

import glob
import json
import os

import mujoco
import numpy as np
import pytest

from armhand_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = sorted(glob.glob(os.path.join(ROOT, "configs", "*.yaml")))
REGRASP = os.path.join(ROOT, "configs", "ch4_regrasp.yaml")


def _simulate(tmp_path, *extra, config=REGRASP):
    return cli.main(["simulate", config, "--engine", "mujoco", "--out", str(tmp_path),
                     "--no-progress", *extra])


def test_simulate_on_mujoco_writes_metrics_trajectory_and_plots(tmp_path):
    rc = _simulate(tmp_path, "--duration", "0.05", "--worlds", "2", "--seed", "3",
                   "--set", "randomize.enabled=true", "--set", "randomize.object_mass=[0.8,1.2]",
                   "--set", "output.log_every=5")
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    traj = np.load(tmp_path / "trajectory.npz")
    for k in ("t", "object_pos", "object_quat", "q", "normal_force", "diverged"):
        assert k in traj
    T = len(traj["t"])
    assert T == 10 and traj["object_pos"].shape == (2, T, 3)
    assert traj["normal_force"].shape == (2, T, 4) and traj["diverged"].shape == (2, T)
    np.testing.assert_allclose(np.diff(traj["t"]), 0.005)
    assert m["n_worlds"] == 2 and len(m["worlds"]) == 2 and m["seed"] == 3 and m["randomized"]
    s = m["summary"]
    drift = [w["object_drift_max_m"] for w in m["worlds"]]
    assert s["n_worlds"] == 2 and s["object_drift_max_m"]["max"] == max(drift)
    # randomized object masses: the two worlds move differently
    assert abs(drift[0] - drift[1]) > 1e-9
    for png in ("object_position.png", "normal_forces.png", "joints.png"):
        assert (tmp_path / png).stat().st_size > 1000


def test_pd_hold_at_the_initial_grasp_commands_the_worlds_holding_controls(tmp_path):
    """Noise off, t = 0: q = q0, so the PD terms vanish and the command is the keyframe's
    static controls ctrl0 that the world builder computed (gravity and contact reaction)."""
    from armhand_jax import worlds
    from armhand_jax.config import load_config

    assert _simulate(tmp_path, "--duration", "0.005", "--set", "sensors.noise=false",
                     "--set", "controller=pd_hold", "--set", "output.plots=false", "--x64") == 0
    traj = np.load(tmp_path / "trajectory.npz")
    cfg = load_config(REGRASP)
    w = worlds.build(cfg.world, cfg.sim)
    np.testing.assert_allclose(traj["ctrl"][0, 0], np.asarray(w.ctrl0), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(traj["tau"][0, 0], 0.0)  # all through the motors


@pytest.mark.slow  # 21 s; bit-for-bit reproducibility of the engine stays in test_sim_rollout
def test_same_seed_gives_the_same_trajectory_file_contents(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert _simulate(d, "--duration", "0.02", "--set", "output.plots=false") == 0
    ta, tb = np.load(a / "trajectory.npz"), np.load(b / "trajectory.npz")
    for k in ta.files:
        assert np.array_equal(ta[k], tb[k]), k


# the ch4 configs in the default suite (they share the planar world); the others under
# `make test-all` (about 20 s each on 2 cores)
_PD_CONFIGS = [c if "ch4_" in os.path.basename(c) else pytest.param(c, marks=pytest.mark.slow)
               for c in CONFIGS]


@pytest.mark.parametrize("config", _PD_CONFIGS, ids=[os.path.basename(c) for c in CONFIGS])
def test_every_config_runs_under_pd_hold_and_holds_its_grasp(tmp_path, config):
    """``--set controller=pd_hold`` works for every world; the grasp holds (object within
    2 mm over 20 ms), ch4_environment's too (its surface at the rest height lies below the
    object's start, see that config's note)."""
    rc = _simulate(tmp_path, "--duration", "0.02", "--set", "controller=pd_hold", "--set",
                   "output.plots=false", config=config)
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    traj = np.load(tmp_path / "trajectory.npz")
    assert m["controller"] == "pd_hold"
    assert m["summary"]["n_diverged"] == 0
    assert all(np.all(np.isfinite(traj[k])) for k in ("q", "object_pos", "normal_force"))
    assert m["summary"]["object_drift_max_m"]["max"] < 2e-3


def test_export_xml_writes_the_world_mjcf_with_its_grasp_keyframe(tmp_path):
    out = tmp_path / "sub" / "world.xml"
    assert cli.main(["export-xml", REGRASP, "-o", str(out)]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nkey == 1 and m.nq == 21 and m.nu == 14
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "pad1") >= 0


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sets, message", [
    (["sensors.nosie=false"], r"sensors\.nosie.*'noise'"),
    (["controller=pd_hodl"], r"controller\.name.*'pd_hold'"),
    (["controller=pd_hold", "controller.params.kpp=3"], r"controller\.params\.kpp.*'kp'"),
    (["sim.timestep=-1"], r"timestep"),
    (["sim.rates.tactile=0.3"], r"sensors\.rates\.contact_force.*multiple"),
    (["randomize.friction=[2,1]"], r"randomize\.friction"),
    (["world.params.ellipse.mas=1"], r"world\.params\.ellipse\.mas"),
    (["nonsense"], r"KEY=VALUE"),
])
def test_simulate_config_errors_exit_2_naming_the_key_path(tmp_path, capsys, sets, message):
    args = []
    for s in sets:
        args += ["--set", s]
    rc = _simulate(tmp_path, "--duration", "0.01", *args)
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("armhand simulate: error:")
    import re
    assert re.search(message, err), err


@pytest.mark.parametrize("extra, message", [
    (["--worlds", "0"], "--worlds"),
    (["--duration", "-1"], "--duration"),
    (["--chunk", "0"], "--chunk"),
])
def test_simulate_rejects_bad_arguments(tmp_path, capsys, extra, message):
    assert _simulate(tmp_path, *extra) == 2
    assert message in capsys.readouterr().err


def test_missing_config_file_is_an_error_not_a_traceback(tmp_path, capsys):
    rc = cli.main(["simulate", str(tmp_path / "nope.yaml"), "--out", str(tmp_path)])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    rc = cli.main(["export-xml", str(tmp_path / "nope.yaml"), "-o", str(tmp_path / "x.xml")])
    assert rc == 2


def test_unknown_engine_and_command_are_argparse_errors(tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", REGRASP, "--engine", "bullet"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        cli.main(["simulaet", REGRASP])
    assert e.value.code == 2
    assert cli.main([]) == 2  # no command: help, status 2


def test_subcommands_can_be_registered_and_external_ones_are_dispatched(monkeypatch):
    seen = {}
    cli.register_command("hello", "say hello", lambda p: p.add_argument("--name"),
                         lambda a: seen.setdefault("name", a.name) and 0)
    try:
        assert cli.main(["hello", "--name", "arm"]) == 0 and seen["name"] == "arm"
    finally:
        cli._COMMANDS.pop("hello")
    monkeypatch.setitem(cli.EXTERNAL_COMMANDS, "echo", "json:dumps")
    monkeypatch.setattr(json, "dumps", lambda argv: seen.setdefault("argv", argv) and 7)
    assert cli.main(["echo", "a", "b"]) == 7 and seen["argv"] == ["a", "b"]
    monkeypatch.setitem(cli.EXTERNAL_COMMANDS, "ghost", "no_such_module_xyz:main")
    assert cli.main(["ghost"]) == 2
