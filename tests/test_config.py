"""The YAML config system: defaults, overrides, read-only configs, serialization, errors."""

import json

import pytest
import yaml

from armhand_jax import ConfigError
from armhand_jax.config import DEFAULTS, Config, check_keys, load_config, parse_override

CONFIGS = ["ch3_dual_arm_box", "ch4_regrasp", "ch4_object_motion", "ch4_environment",
           "ch5_arm_hand"]


@pytest.mark.parametrize("name", CONFIGS)
def test_every_shipped_config_loads_with_its_chapters_controller(name):
    cfg = load_config(f"configs/{name}.yaml")
    expected = {"ch3": "parallel_force", "ch4": "object_impedance", "ch5": "wrist_impedance"}
    assert cfg.controller.name == expected[name[:3]]
    assert set(cfg) == set(DEFAULTS)


def test_defaults_are_the_thesis_noise_and_mismatch():
    cfg = load_config({})
    assert cfg.sensors.joint_std == 5e-4 and cfg.sensors.force_std == 5e-3
    assert cfg.sensors.object_pos_std == 1e-5 and cfg.sensors.object_rot_std == 0.01
    assert cfg.nominal.link_mass == 0.9 and cfg.nominal.object_mass == 0.95
    assert cfg.nominal.link_length == (1.0, 1.0, 0.95, 1.0, 1.0, 1.0, 1.05)
    assert cfg.world.params.pad.stiffness == 1000.0 and cfg.world.object == "box"


def test_world_params_are_merged_with_the_worlds_defaults():
    cfg = load_config({"world": {"name": "planar", "object": "ellipse",
                                 "params": {"pad": {"stiffness": 2000.0}}}})
    assert cfg.world.params.pad.stiffness == 2000.0
    assert cfg.world.params.pad.damping == 20.0          # default kept
    assert cfg.world.params.ellipse.semi_axes == (0.07, 0.028)
    assert cfg.world.params.object_pos == (0.0, 0.15)    # the ellipse's own default


def test_overrides_parse_values_as_yaml():
    cfg = load_config("configs/ch4_regrasp.yaml",
                      ["sensors.noise=false", "sim.timestep=2e-4", "controller=pd_hold",
                       "world.params.grasp.normal_force=[1, 2, 3, 4]",
                       "controller.params.kp=12.5", "task.note=hello world"])
    assert cfg.sensors.noise is False and cfg.sim.timestep == 2e-4
    assert cfg.world.params.grasp.normal_force == (1, 2, 3, 4)
    assert cfg.controller.params.kp == 12.5 and cfg.task.note == "hello world"


def test_controller_string_shortcut_means_name_with_empty_params():
    cfg = load_config({"controller": "object_impedance"})
    assert cfg.controller.to_dict() == {"name": "object_impedance", "params": {}}
    cfg = load_config({}, ["controller=wrist_impedance", "controller.params.k=1"])
    assert cfg.controller.to_dict() == {"name": "wrist_impedance", "params": {"k": 1}}


def test_yaml_floats_without_a_dot_are_floats(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("sim:\n  timestep: 1e-3\n  tolerance: 1E-10\n")
    cfg = load_config(p)
    assert cfg.sim.timestep == 1e-3 and cfg.sim.tolerance == 1e-10


def test_config_is_read_only():
    cfg = load_config({})
    with pytest.raises(ConfigError, match="read-only"):
        cfg.sim = 1
    with pytest.raises(ConfigError, match="read-only"):
        cfg.sim.timestep = 1.0
    with pytest.raises(ConfigError, match="read-only"):
        cfg["sim"] = {}
    assert isinstance(cfg.world.params.gravity, tuple)


def test_config_round_trips_through_yaml_and_json(tmp_path):
    cfg = load_config("configs/ch4_environment.yaml", ["sensors.noise=false"])
    again = load_config(yaml.safe_load(cfg.to_yaml()))
    assert again == cfg
    assert load_config(json.loads(cfg.to_json())) == cfg
    cfg.save(tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml") == cfg
    assert cfg.with_overrides(["sim.seed=3"]).sim.seed == 3 and cfg.sim.seed == 0


def test_get_path_reads_dotted_keys():
    cfg = load_config({})
    assert cfg.get_path("world.params.pad.rest_length") == 0.0245
    assert cfg.get_path("sim.nope", None) is None


# ---- errors --------------------------------------------------------------------------
def test_unknown_top_level_key_lists_sections_closest_first():
    with pytest.raises(ConfigError, match=r"unknown key 'sensor'; valid keys in the top level: "
                                          r"'sensors'"):
        load_config({"sensor": {}})


def test_unknown_key_at_depth_names_its_full_path():
    with pytest.raises(ConfigError, match=r"unknown key 'world\.params\.pad\.stifness'; valid "
                                          r"keys in 'world\.params\.pad': 'stiffness'"):
        load_config({}, ["world.params.pad.stifness=1"])
    with pytest.raises(ConfigError, match=r"unknown key 'sim\.timestpe'.*'timestep'"):
        load_config({"sim": {"timestpe": 1e-3}})


def test_wrong_type_says_expected_and_got():
    with pytest.raises(ConfigError, match=r"sim\.iterations: expected int, got str \('four'\)"):
        load_config({}, ["sim.iterations=four"])
    with pytest.raises(ConfigError, match=r"sensors\.noise: expected bool.*got str"):
        load_config({"sensors": {"noise": "no way"}})
    with pytest.raises(ConfigError, match=r"sim\.timestep: expected float, got bool"):
        load_config({"sim": {"timestep": True}})
    with pytest.raises(ConfigError, match=r"world\.params\.gravity: expected a list of 3"):
        load_config({"world": {"params": {"gravity": [0, -9.81]}}})
    with pytest.raises(ConfigError, match=r"world\.params\.grasp\.xi\[1\]: expected float"):
        load_config({"world": {"params": {"grasp": {"xi": [0.0, "a", 0.0, 0.0]}}}})
    with pytest.raises(ConfigError, match=r"controller\.params: expected a mapping"):
        load_config({"controller": {"name": "pd_hold", "params": 3}})


def test_bad_override_syntax_is_explained():
    with pytest.raises(ConfigError, match=r"bad override 'sensors\.noise': expected KEY=VALUE"):
        load_config({}, ["sensors.noise"])
    with pytest.raises(ConfigError, match=r"bad override 'sim\.\.timestep=1'"):
        load_config({}, ["sim..timestep=1"])
    with pytest.raises(ConfigError, match=r"bad override '=3'"):
        parse_override("=3")
    with pytest.raises(ConfigError, match=r"sim\.timestep: expected float, got mapping"):
        load_config({}, ["sim.timestep.x=1"])
    with pytest.raises(ConfigError, match=r"'sim\.timestep' is a float, not a section"):
        load_config({"sim": {"timestep": 1e-3}}, ["sim.timestep.x=1"])
    with pytest.raises(ConfigError, match=r"not valid YAML"):
        load_config({}, ["task.x=[1, 2"])


def test_unknown_world_and_object_list_the_valid_ones():
    with pytest.raises(ConfigError, match=r"world\.name: unknown world 'planr'; valid worlds: "
                                          r"'planar'"):
        load_config({}, ["world.name=planr"])
    with pytest.raises(ConfigError, match=r"world\.object: 'elipse' is not an object of world "
                                          r"'planar'; valid: 'ellipse'"):
        load_config({"world": {"object": "elipse"}})


def test_bad_values_are_refused():
    with pytest.raises(ConfigError, match=r"sim\.solver: 'newtonn'.*valid: 'newton', 'cg'"):
        load_config({}, ["sim.solver=newtonn"])
    with pytest.raises(ConfigError, match=r"sim\.timestep must be positive"):
        load_config({}, ["sim.timestep=0"])
    with pytest.raises(ConfigError, match=r"randomize\.friction: expected \[low, high\]"):
        load_config({}, ["randomize.friction=[1.2, 0.8]"])
    with pytest.raises(ConfigError, match=r"sim\.rates\.arm: expected a positive rate"):
        load_config({}, ["sim.rates.arm=-5"])


def test_missing_file_and_non_mapping_file_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must hold a mapping of sections"):
        load_config(p)


def test_check_keys_helper_for_controller_params():
    check_keys({"kp": 1}, ["kp", "kd"], "controller.params")
    with pytest.raises(ConfigError, match=r"unknown key 'controller\.params\.kpp'; valid keys "
                                          r"in 'controller\.params': 'kp', 'kd'"):
        check_keys({"kpp": 1}, ["kd", "kp"], "controller.params")


def test_missing_attribute_is_an_attribute_error_that_lists_keys():
    cfg = load_config({})
    with pytest.raises(AttributeError, match="no key 'timestpe' in 'sim'; keys:"):
        cfg.sim.timestpe
    assert isinstance(cfg, Config) and not hasattr(cfg.sim, "nope")
