"""System construction from MJCF + spec, and its errors."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from worlds import TWO_ARM_SPEC, TWO_ARM_XML

from armhand_jax import SpecError, System


def _spec_with(path, value):
    spec = copy.deepcopy(TWO_ARM_SPEC)
    node = spec
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return spec


def test_q_is_ordered_arm_then_its_fingers(two_arm):
    names = two_arm.joint_names
    assert names[:8] == ("a_j1", "a_j2", "a_j3", "a_f1_j1", "a_f1_j2", "a_f1_j3",
                         "a_f2_j1", "a_f2_j2")
    assert names[8:12] == ("b_j1", "b_j2", "b_j3", "b_j4")
    assert two_arm.n == 19 and two_arm.n_fingers == 5
    assert [f.name for f in two_arm.fingers] == ["a_index", "a_thumb", "b_f1", "b_f2", "b_f3"]
    np.testing.assert_array_equal(two_arm.arms[1].fingers[2].q_index, [16, 17, 18])


def test_qpos_scatter_leaves_object_at_reference(two_arm):
    q = jnp.arange(two_arm.n, dtype=jnp.float64) * 0.01
    qpos = two_arm.qpos(q)
    np.testing.assert_allclose(two_arm.q_from_qpos(qpos), q)
    free = qpos[19:]
    np.testing.assert_allclose(free, two_arm.mj_model.qpos0[19:])


def test_system_is_a_pytree_usable_under_jit(two_arm):
    f = jax.jit(lambda s, q: s.qpos(q).sum())
    assert float(f(two_arm, jnp.ones(two_arm.n))) == pytest.approx(
        two_arm.n + float(two_arm.mj_model.qpos0[19:].sum()))


def test_spec_from_yaml_text():
    import yaml

    s = System.from_mjcf(TWO_ARM_XML, yaml.safe_dump(TWO_ARM_SPEC))
    assert s.n == 19


def test_raises_if_joint_unknown_and_lists_closest_first():
    with pytest.raises(SpecError, match=r"unknown joint 'a_jl'.*valid joint names: 'a_j1'"):
        System.from_mjcf(TWO_ARM_XML, _spec_with(["arms", 0, "joints", 0], "a_jl"))


def test_raises_if_palm_body_unknown():
    with pytest.raises(SpecError, match="unknown body 'a_plam'.*'a_palm'"):
        System.from_mjcf(TWO_ARM_XML, _spec_with(["arms", 0, "palm"], "a_plam"))


def test_raises_if_tip_site_unknown():
    with pytest.raises(SpecError, match="unknown site 'a_f1_tp'.*'a_f1_tip'"):
        System.from_mjcf(TWO_ARM_XML, _spec_with(["arms", 0, "fingers", 0, "tip"], "a_f1_tp"))


def test_raises_if_joint_listed_twice():
    spec = _spec_with(["arms", 1, "fingers", 0, "joints"], ["a_f1_j1"])
    with pytest.raises(SpecError, match="listed twice"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_raises_if_finger_joint_does_not_descend_from_palm():
    spec = copy.deepcopy(TWO_ARM_SPEC)
    # b_f1's joints claimed by arm A's hand: they do not descend from a_palm.
    spec["arms"][1]["fingers"] = spec["arms"][1]["fingers"][1:]
    spec["arms"][0]["fingers"].append(
        {"name": "stray", "joints": ["b_f1_j1", "b_f1_j2"], "tip": "b_f1_tip"})
    with pytest.raises(SpecError, match="does not descend from its palm 'a_palm'"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_raises_if_tip_site_not_on_last_finger_body():
    spec = _spec_with(["arms", 0, "fingers", 0, "tip"], "a_f2_tip")
    with pytest.raises(SpecError, match="not on the finger's last body 'a_f1_3'"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_tip_site_on_a_rigidly_attached_child_body_is_accepted(two_arm):
    f = two_arm.fingers[4]
    assert f.tip == "b_f3_tip" and f.tip_body_id != two_arm.mj_model.jnt_bodyid[f.joint_ids[-1]]


def test_raises_if_chain_joints_out_of_order():
    spec = _spec_with(["arms", 0, "joints"], ["a_j2", "a_j1", "a_j3"])
    with pytest.raises(SpecError, match="base to tip"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_raises_on_free_joint_in_a_chain():
    spec = _spec_with(["arms", 0, "joints"], ["box_free"])
    with pytest.raises(SpecError, match="not a hinge or slide"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_raises_on_unknown_spec_key_listing_valid_keys():
    spec = _spec_with(["arms", 0, "fingerz"], [])
    with pytest.raises(SpecError, match="unknown key 'fingerz'.*'fingers'"):
        System.from_mjcf(TWO_ARM_XML, spec)


def test_raises_on_missing_arms():
    with pytest.raises(SpecError, match="missing key 'arms'"):
        System.from_mjcf(TWO_ARM_XML, {"object": "box"})


def test_raises_on_unknown_object_body():
    with pytest.raises(SpecError, match="unknown body 'bx'.*'box'"):
        System.from_mjcf(TWO_ARM_XML, _spec_with(["object"], "bx"))
