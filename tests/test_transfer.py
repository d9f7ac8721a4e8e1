"""Transfer matrices around K, cross-checked against python-control."""

import control
import numpy as np

from nncert_cli.plant import make_plant
from nncert_cli.transfer import closed_loop_ss, loop_response, spectral_radius


def example_plant():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    A *= 0.8 / np.abs(np.linalg.eigvals(A)).max()
    return make_plant(
        A,
        rng.normal(size=(3, 1)),
        B_w=rng.normal(size=(3, 2)),
        D_w=rng.normal(size=(3, 2)),
        B_d=np.eye(3),
        C_a=np.eye(3),
        Gamma=0.01 * np.ones((3, 3)),
    )


def test_impulse_response_matches_python_control():
    plant = example_plant()
    K = np.array([[0.1, -0.2, 0.05]])
    resp = loop_response(plant, K)
    sys = closed_loop_ss(plant, K)
    assert sys.isdtime()
    assert spectral_radius(resp.A_cl) == np.abs(sys.poles()).max()
    T = 40
    out = control.impulse_response(sys, T=np.arange(T))
    y = np.asarray(out.outputs)  # (n_out, n_in, T): y[t] = D at t = 0, C A^(t-1) B after
    assert np.allclose(y[:, :, 0], resp.D)
    assert np.allclose(np.moveaxis(y[:, :, 1:], 2, 0), resp.impulse(steps=T - 1))


def test_abs_sum_is_an_upper_bound_and_nearly_tight():
    plant = example_plant()
    resp = loop_response(plant, np.zeros((1, 3)))
    truncated = np.abs(resp.D) + np.abs(resp.impulse()).sum(axis=0)
    assert np.all(resp.abs_sum >= truncated)
    assert np.allclose(resp.abs_sum, truncated, rtol=1e-6, atol=1e-12)
    # The L1 norm is the max row sum of abs(Phi).
    assert resp.l1_norm("y", "w") == resp.block("y", "w").sum(axis=1).max()


def test_rows_that_pick_a_state_reuse_its_sums_and_match_the_long_sum():
    # y[0] = x[1] picks a state (its sums are taken from the state's), y[1] mixes them: both must
    # equal the plain sum of |C_all A^t B_all| over many terms, to float error, and bound it.
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    A *= 0.7 / np.abs(np.linalg.eigvals(A)).max()
    C = np.array([[0.0, 1.0, 0.0], [0.3, -0.2, 1.0]])
    plant = make_plant(A, rng.normal(size=(3, 1)), B_w=rng.normal(size=(3, 1)), C=C, D_w=rng.normal(size=(2, 1)))
    resp = loop_response(plant, np.zeros((1, 2)))
    B_all, acc, X = resp.B_all, np.abs(resp.D).copy(), resp.B_all.copy()
    for _ in range(20 * resp.T):
        acc += np.abs(resp.C_all @ X)
        X = resp.A_cl @ X
    assert np.all(resp.abs_sum >= acc)
    np.testing.assert_allclose(resp.abs_sum, acc, rtol=1e-6, atol=1e-12)
    # Without feedthrough (every input but w) the picking row's sums are the state's, exactly.
    for inp in ("u0", "r"):
        np.testing.assert_array_equal(resp.block("y", inp)[0], resp.block("x", inp)[1])
    assert B_all.shape[1] == 1 + 1 + 0 + 3
