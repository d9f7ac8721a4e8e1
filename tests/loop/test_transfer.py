"""Transfer matrices around K, cross-checked against python-control."""

import control
import numpy as np

from nncert_cli.loop.plant import make_plant
from nncert_cli.loop.transfer import closed_loop_ss, loop_response, spectral_radius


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


# A strongly non-normal stable loop (rho = 0.88, entries up to 4e4, eigenvector condition ~1e5):
# the float rounding of its powers makes a plain float64 sum of |C A^t B| fall below the exact sum
# by ~7e-8 relative, far beyond the 1e-9 of outward rounding. The entries are exact binary floats.
NON_NORMAL_A = [
    ["0x1.c345f0be3b164p+9", "-0x1.3abf288ab15e3p+14", "-0x1.b572e73e5e745p+14"],
    ["0x1.38d1116fd4adbp+10", "-0x1.b42ecf502cad0p+14", "-0x1.2f1be9d0591ebp+15"],
    ["-0x1.b39b0fcb54f9cp+9", "0x1.2fb22e5f705b3p+14", "0x1.a6159a5fea76fp+14"],
]
NON_NORMAL_B = ["0x1.1ccd2429b1116p-2", "-0x1.fbb76d9e9abbdp-3", "-0x1.6cd2b52714ef4p+0"]
NON_NORMAL_C = [
    ["-0x1.87bc0f51b91b8p-3", "-0x1.45aa3a178db2bp-6", "0x1.b0c91b5360301p+0"],
    ["0x1.3e873271a08e7p-1", "-0x1.8772a1725d428p+0", "0x1.036d7f55249b1p+1"],
]


def _exact_partial_sums(A, B, C, steps):
    """sum_{t<steps} |A^t B| and |C A^t B| in exact rational arithmetic: a LOWER bound of the
    infinite sums (every term is nonnegative), so a sound abs_sum must be >= it."""
    from fractions import Fraction

    def frac(M):
        return [[Fraction(float(v)) for v in row] for row in M]

    A, C = frac(A), frac(C)
    x = [Fraction(float(v)) for v in B]
    Sx, Sy = [Fraction(0)] * len(x), [Fraction(0)] * len(C)
    for _ in range(steps):
        y = [sum(c * v for c, v in zip(row, x)) for row in C]
        Sx = [s + abs(v) for s, v in zip(Sx, x)]
        Sy = [s + abs(v) for s, v in zip(Sy, y)]
        x = [sum(a * v for a, v in zip(row, x)) for row in A]
    return Sx, Sy


def test_abs_sum_bounds_the_exact_sum_for_a_non_normal_loop():
    # Cross-check with exact rational arithmetic: abs_sum >= the exact (partial) infinite sum.
    # Before the forward-error bound of the powers, the x sums fell ~7e-8 relative below it.
    from fractions import Fraction

    A = np.array([[float.fromhex(v) for v in row] for row in NON_NORMAL_A])
    B = np.array([[float.fromhex(v)] for v in NON_NORMAL_B])
    C = np.array([[float.fromhex(v) for v in row] for row in NON_NORMAL_C])
    plant = make_plant(A, B, B_w=B.copy(), C=C, D_w=np.zeros((2, 1)))
    resp = loop_response(plant, np.zeros((1, 2)))
    Sx, Sy = _exact_partial_sums(A, B[:, 0], C, 300)  # a lower bound at any length
    for got, exact in zip(np.concatenate([resp.block("x", "w")[:, 0], resp.block("y", "w")[:, 0]]), Sx + Sy):
        assert Fraction(float(got)) >= exact
        # The bound is not vacuous: within 1e-3 relative of the exact sum.
        assert Fraction(float(got)) <= exact * Fraction(1001, 1000)
