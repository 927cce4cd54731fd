"""The 3.2 planning problem on the planar world: the assembled planar J~ and G~ of (3.2) against
finite differences of the object pose composed through each extended finger's kinematics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armhand_jax.planner.case_study import ROWS, ch3_problem


@pytest.fixture(scope="module")
def planar():
    from armhand_jax import worlds

    w = worlds.build({"name": "planar", "object": "box"})
    return w, ch3_problem(w.system, w.meta, w.q0)


def test_initial_contact_variables_reproduce_the_worlds_grasp(planar):
    w, pr = planar
    pts = np.asarray(w.meta["contacts"]["point_object"])
    for j in range(4):
        xi = pr.xi_fixed[j]
        np.testing.assert_allclose(np.asarray(pr.charts[j].point(jnp.array([xi]))), pts[j],
                                   atol=1e-12)
    # pads along the normals: the ball angles are pi (finger z axis = -n)
    np.testing.assert_allclose(np.abs(pr.q_tilde0[pr.theta_index]), np.pi, atol=1e-6)
    assert pr.q_tilde0.shape == (20,) and np.all(pr.xi_index[:2] == -1)
    # the object seen through every finger is within a fraction of a millimetre of its pose
    err = np.asarray(pr.model.main(jnp.asarray(pr.q_tilde0), 0.0).error)
    assert np.abs(err).max() < 5e-4


def test_planar_jacobians_map_joint_rates_to_the_object_twist_through_each_finger(planar):
    """(3.2): J~_j qdot~ = G_j^T v_o,j where v_o,j is the twist of the object pose composed
    through finger j (finite differences of its position and angle about y)."""
    _, pr = planar
    q = jnp.asarray(pr.q_tilde0)
    v = jnp.asarray(np.random.default_rng(0).normal(size=q.shape[0]))
    h = 1e-6

    @jax.jit
    def quantities(q, v):
        main = pr.model.main(q, 0.0)
        pp, Rp = pr.object_poses(q + h * v)
        pm, Rm = pr.object_poses(q - h * v)
        return main.J, main.G, pp, Rp, pm, Rm

    J, G, pp, Rp, pm, Rm = quantities(q, v)
    lhs = np.asarray(J @ v).reshape(4, 3)
    for j in range(4):
        pdot = (np.asarray(pp[j]) - np.asarray(pm[j])) / (2 * h)
        Rdot = (np.asarray(Rp[j]) - np.asarray(Rm[j])) / (2 * h)
        W = Rdot @ ((np.asarray(Rp[j]) + np.asarray(Rm[j])) / 2).T
        v_o = np.array([pdot[0], pdot[2], W[0, 2]])  # v_x, v_z, omega_y
        Gj = np.asarray(G)[3 * j : 3 * j + 3, 3 * j : 3 * j + 3]
        np.testing.assert_allclose(lhs[j], Gj.T @ v_o, rtol=1e-5, atol=1e-7)
    assert np.abs(lhs).max() > 1e-2
    assert list(ROWS) == [0, 2, 4]
