"""`nncert learn` (Appendix B): least squares, bootstrap Gamma, data files, the learned spec."""

import json
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.errors import DataError
from nncert_cli.learn import (
    Trajectories,
    cartpole_episodes,
    collect_episodes,
    learn_model,
    learned_spec_dict,
    least_squares,
    policy_path_for,
    read_trajectories,
    validate_trajectories,
    write_learned_spec,
    write_trajectories,
)
from nncert_cli.loop.cartpole import linearised
from nncert_cli.spec.loader import load_spec, spec_from_dict

# A known linear system (stable, 2 states, 1 input) for the statistical tests.
A_TRUE = np.array([[0.9, 0.1], [-0.2, 0.8]])
B_TRUE = np.array([[0.0], [1.0]])


def linear_data(episodes: int, seed: int, noise: float = 0.05) -> Trajectories:
    return collect_episodes(
        lambda x, u: x @ A_TRUE.T + u @ B_TRUE.T,
        2,
        1,
        episodes=episodes,
        steps=30,
        control_scale=1.0,
        x0_range=1.0,
        seed=seed,
        process_noise=noise,
        source="linear",
    )


def test_noise_free_linear_data_give_the_system_and_no_uncertainty():
    model = learn_model(linear_data(5, seed=1, noise=0.0), bootstrap=20)
    np.testing.assert_allclose(model.A0, A_TRUE, atol=1e-12)
    np.testing.assert_allclose(model.B0, B_TRUE, atol=1e-12)
    assert model.Delta_A.max() < 1e-12 and model.Delta_B.max() < 1e-12
    assert model.residual_max.max() < 1e-12
    assert model.Gamma.shape == (2, 3)


def test_least_squares_by_hand():
    # x+ = 2 x + 3 u on two transitions: (x, u) = (1, 0) -> 2 and (0, 1) -> 3.
    traj = validate_trajectories([[[1.0], [2.0]], [[0.0], [3.0]]], [[[0.0]], [[1.0]]])
    A, B, res = least_squares(traj)
    assert A[0, 0] == pytest.approx(2.0) and B[0, 0] == pytest.approx(3.0)
    assert np.abs(res).max() < 1e-12


def test_estimate_converges_as_episodes_grow():
    errors = {}
    for N in (10, 200):
        model = learn_model(linear_data(N, seed=3), bootstrap=20, seed=3)
        errors[N] = max(np.abs(model.A0 - A_TRUE).max(), np.abs(model.B0 - B_TRUE).max())
    assert errors[200] < errors[10]
    # and the bootstrap bound shrinks with it
    small = learn_model(linear_data(10, seed=3), bootstrap=50, seed=3)
    large = learn_model(linear_data(200, seed=3), bootstrap=50, seed=3)
    assert large.Gamma.max() < small.Gamma.max()


def test_bootstrap_gamma_covers_the_true_error_in_most_trials():
    covered = []
    for seed in range(20):
        model = learn_model(linear_data(20, seed=seed), seed=seed)
        covered.append(
            bool(
                np.all(model.Delta_A >= np.abs(model.A0 - A_TRUE))
                and np.all(model.Delta_B >= np.abs(model.B0 - B_TRUE))
            )
        )
    # Empirical, not a guarantee (Section 5.2); measured 0.85-0.9 with these settings.
    assert np.mean(covered) >= 0.7


def test_same_seed_same_model_and_bootstrap_seed_matters():
    traj = linear_data(15, seed=0)
    a, b = learn_model(traj, seed=7), learn_model(traj, seed=7)
    np.testing.assert_array_equal(a.Gamma, b.Gamma)
    assert not np.array_equal(learn_model(traj, seed=8).Gamma, a.Gamma)


def test_cartpole_data_stay_near_upright_and_learn_the_linearisation():
    traj = cartpole_episodes(30, seed=0)
    assert traj.states.shape == (30, 31, 4) and traj.inputs.shape == (30, 30, 1)
    assert np.abs(traj.states[..., 2]).max() < np.radians(15)
    model = learn_model(traj, bootstrap=20)
    A, B = linearised()
    assert np.abs(model.A0 - A).max() < 2e-3 and np.abs(model.B0 - B).max() < 1e-4
    assert model.rho_A0 > 1.0  # the upright cart-pole is unstable


def test_gaussian_control_and_per_state_initial_range():
    traj = cartpole_episodes(4, 10, control="gaussian", control_scale=0.5, x0_range=[0.1, 0, 0, 0], seed=2)
    assert np.all(traj.states[:, 0, 1:] == 0) and np.abs(traj.states[:, 0, 0]).max() <= 0.1
    assert traj.info["control"] == "gaussian"


# --- the learned spec ---------------------------------------------------------------------------


def test_learned_spec_round_trips_through_yaml_to_the_same_certificate(tmp_path, case):
    model = learn_model(cartpole_episodes(30, seed=0), bootstrap=30, seed=0)
    out = tmp_path / "learned" / "model.yaml"
    out.parent.mkdir()
    doc = write_learned_spec(model, out, template=case)
    loaded = load_spec(out)
    in_memory = spec_from_dict(learned_spec_dict(model, out.parent, case), base_dir=out.parent)
    plant = loaded.plant
    np.testing.assert_array_equal(plant.A, model.A0)
    np.testing.assert_array_equal(plant.B, model.B0)
    np.testing.assert_array_equal(plant.Gamma, model.Gamma)
    np.testing.assert_array_equal(plant.B_d, np.eye(4))
    np.testing.assert_array_equal(plant.C_a, np.vstack([np.eye(4), np.zeros((1, 4))]))
    np.testing.assert_array_equal(plant.D_au, np.vstack([np.zeros((4, 1)), np.ones((1, 1))]))
    assert doc["policy"]["file"] == "../case_policy.pt"
    assert doc["data"]["episodes"] == 30 and doc["data"]["steps"] == 30 and doc["data"]["seed"] == 0
    assert loaded.problem.limits.x[2] == load_spec(case).problem.limits.x[2]
    a, b = algorithm1(loaded.problem), algorithm1(in_memory.problem)
    assert a.certified, a.reason  # the case policy certifies against the learned model at w = 1
    assert (a.status, a.iterations) == (b.status, b.iterations)
    np.testing.assert_array_equal(a.x_bar, b.x_bar)
    # Model error costs margin: the same policy has a tighter bound against the exact model.
    assert a.x_bar[2] > algorithm1(load_spec(case).problem).x_bar[2]


def test_policy_path_is_relative_to_the_output_folder(tmp_path):
    policy = tmp_path / "policies" / "p.pt"
    assert policy_path_for(policy, tmp_path / "specs") == "../policies/p.pt"
    assert policy_path_for(policy, tmp_path) == "policies/p.pt"
    # nothing in common below the root: absolute, so the spec still finds it
    assert policy_path_for(Path("/opt/x/p.pt"), Path("/srv/out")) == "/opt/x/p.pt"


def test_template_of_another_size_is_refused(tmp_path, case):
    model = learn_model(linear_data(5, seed=0), bootstrap=5)
    with pytest.raises(DataError, match="n = 2 states"):
        learned_spec_dict(model, tmp_path, case)


# --- data files ---------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_data_files_round_trip(tmp_path, suffix):
    traj = cartpole_episodes(3, 5, seed=4)
    path = tmp_path / f"traj{suffix}"
    write_trajectories(traj, path)
    back = read_trajectories(path)
    np.testing.assert_array_equal(back.states, traj.states)
    np.testing.assert_array_equal(back.inputs, traj.inputs)
    assert back.source == path.name


def _npz(tmp_path, **arrays):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def _csv(tmp_path, text):
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    return path


GOOD_CSV_HEAD = "episode,t,x0,x1,u0\n"


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: _npz(p, states=np.zeros((2, 4, 2))), "missing array 'inputs'"),
        (lambda p: _npz(p, states=np.zeros((2, 4)), inputs=np.zeros((2, 3, 1))), r"states: expected a 3-D array"),
        (
            lambda p: _npz(p, states=np.zeros((2, 4, 2)), inputs=np.zeros((2, 4, 1))),
            r"inputs: expected shape \(2, 3, m\)",
        ),
        (
            lambda p: _npz(p, states=np.full((2, 4, 2), np.nan), inputs=np.zeros((2, 3, 1))),
            "states: non-finite value .* episode 0 at t = 0",
        ),
        (
            lambda p: _npz(p, states=np.zeros((2, 4, 2)), inputs=np.array([[[0.0]] * 3, [[0.0], [np.inf], [0.0]]])),
            "inputs: non-finite value .* episode 1 at t = 1",
        ),
        (
            lambda p: _npz(p, states=np.array([["a"] * 2] * 2)[None], inputs=np.zeros((1, 1, 1))),
            "states: expected numbers",
        ),
        (lambda p: _csv(p, "ep,t,x0,u0\n0,0,1,2\n"), "header: expected 'episode,t,x0"),
        (lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,2,3\n0,1,1,2\n"), "line 3: expected 5 columns, got 4"),
        (lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,2,3\n0,2,1,2,\n"), "episode 0: t must run 0, 1, ..., T"),
        (
            lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,2,3\n0,1,1,2,\n1,0,1,2,3\n1,1,1,2,3\n1,2,1,2,\n"),
            "episodes have different lengths",
        ),
        (lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,two,3\n0,1,1,2,\n"), "line 2, column x1: expected a number"),
        (lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,nan,3\n0,1,1,2,\n"), "states: non-finite value"),
        (lambda p: _csv(p, GOOD_CSV_HEAD + "0,0,1,2,3\n"), "at least two rows"),
        (lambda p: _csv(p, ""), "the csv is empty"),
        (lambda p: (p / "t.txt").write_text("x") and p / "t.txt", "unknown data format '.txt'"),
        (lambda p: p / "absent.npz", "data file not found"),
        (lambda p: (p / "bad.npz").write_bytes(b"not a zip") and p / "bad.npz", "not a readable .npz"),
        (lambda p: _npz(p, states=np.array([None, 1.0], dtype=object), inputs=np.zeros(1)), "object arrays"),
    ],
)
def test_bad_data_files_name_the_problem(tmp_path, make, match):
    with pytest.raises(DataError, match=match):
        read_trajectories(make(tmp_path))


def test_unexciting_data_are_refused():
    traj = validate_trajectories(np.zeros((3, 5, 2)), np.zeros((3, 4, 1)), source="flat")
    with pytest.raises(DataError, match="rank 0 < 3"):
        learn_model(traj)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"episodes": 0}, "episodes: expected a positive integer"),
        ({"steps": 2.5}, "steps: expected a positive integer"),
        ({"control": "cauchy"}, "control: expected one of uniform, gaussian"),
        ({"control_scale": -1.0}, "control_scale: expected a nonnegative"),
        ({"x0_range": [0.1, -1, 0, 0]}, "x0_range: expected nonnegative"),
    ],
)
def test_bad_simulation_options(kwargs, match):
    with pytest.raises(DataError, match=match):
        cartpole_episodes(**{"episodes": 2, **kwargs})


# --- CLI ----------------------------------------------------------------------------------------


def test_cli_learn_writes_a_spec_equal_to_the_library_result(tmp_path, make_case, cli):
    case = make_case(tmp_path, spec={"simulator": "cartpole"})  # learn runs the simulator the template names
    out = tmp_path / "out.yaml"
    result = cli("learn", "--episodes", 20, "--bootstrap", 10, "--seed", 5, "--template", case, "-o", out, "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["schema"] == "nncert/learn/v1" and doc["episodes"] == 20 and doc["bootstrap"] == 10
    model = learn_model(cartpole_episodes(20, seed=5), bootstrap=10, seed=5)
    np.testing.assert_array_equal(np.array(doc["Delta_A"]), model.Delta_A)
    np.testing.assert_array_equal(load_spec(out).plant.A, model.A0)
    assert doc["policy_file"] == "case_policy.pt"
    assert "rho(A0)" not in result.stdout and result.stderr == ""  # --json: the document only
    table = cli("learn", "--episodes", 20, "--bootstrap", 10, "--seed", 5, "--template", case, "-o", out)
    assert "rho(A0)" in table.stdout and table.stderr == ""
    bisect = cli("bisect", out, "--xlim", 50, "--method", "alg1", "--json")
    assert bisect.exit_code == 0, bisect.output
    assert json.loads(bisect.stdout)["results"][0]["methods"]["alg1"]["w_star"] > 0


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_cli_learn_from_a_data_file(tmp_path, case, cli, suffix):
    data = tmp_path / f"traj{suffix}"
    traj = cartpole_episodes(8, 12, seed=1)
    write_trajectories(traj, data)
    out = tmp_path / "out.yaml"
    result = cli("learn", "--data", data, "--bootstrap", 5, "--template", case, "-o", out, "--json")
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert (doc["episodes"], doc["steps"], doc["source"]) == (8, 12, data.name)
    np.testing.assert_array_equal(load_spec(out).plant.B, learn_model(traj, bootstrap=5).B0)


def test_cli_learn_without_data_needs_a_simulator(tmp_path, case, cli):
    result = cli("learn", "--template", case, "-o", tmp_path / "out.yaml")
    assert result.exit_code == 2
    assert "names no simulator" in result.stderr and "--data" in result.stderr


@pytest.mark.parametrize(
    "args, match",
    [
        (["--data", "DATA", "--episodes", "5"], "--episodes is for the simulator"),
        (["--data", "MISSING"], "data file not found"),
        (["--episodes", "0"], "episodes: expected a positive integer"),
        (["--bootstrap", "0"], "bootstrap: expected a positive integer"),
        (["--x0-range", "1,2"], "--x0-range: expected one nonnegative number or 4"),
        (["--template", "MISSING"], "spec file not found"),
    ],
)
def test_cli_learn_bad_input_exits_2(tmp_path, make_case, cli, args, match):
    case = make_case(tmp_path, spec={"simulator": "cartpole"})
    data = tmp_path / "traj.npz"
    write_trajectories(cartpole_episodes(3, 5, seed=0), data)
    args = [str(data) if a == "DATA" else str(tmp_path / "missing.npz") if a == "MISSING" else a for a in args]
    if "--template" not in args:
        args += ["--template", str(case)]
    result = cli("learn", *args, "-o", tmp_path / "out.yaml")
    assert result.exit_code == 2, result.output
    assert match in result.stderr
    assert "Traceback" not in result.output
