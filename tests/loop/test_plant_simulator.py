"""The user's own nonlinear simulator (`simulator: file.py:function` or `package.module:function`)."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from nncert_cli.attacks.search import attack
from nncert_cli.learn import learn_model, simulator_episodes
from nncert_cli.loop.cartpole import step as cartpole_step
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.spec.loader import load_spec

# The cart-pole of Appendix B written as a user would: x (N, 4), u (N, 1) -> x+ (N, 4).
CARTPOLE_MODULE = """
    import numpy as np
    from nncert_cli.loop.cartpole import step as _step

    def step(x, u):
        return _step(x, u[:, 0])
"""


def write_module(directory, body: str, name: str = "model.py"):
    path = directory / name
    path.write_text(textwrap.dedent(body), encoding="utf-8")
    return path


@pytest.fixture
def user_case(tmp_path, make_case):
    write_module(tmp_path, CARTPOLE_MODULE)
    return make_case(tmp_path, spec={"simulator": "model.py:step"})


def test_user_simulator_runs_the_same_loop_as_the_built_in_one(tmp_path, make_case, user_case):
    builtin = load_spec(make_case(tmp_path / "b", spec={"simulator": "cartpole"}))
    user = load_spec(user_case)
    rng = np.random.default_rng(0)
    w = 5 * builtin.scale * rng.uniform(-1, 1, (3, 300, 1))
    a = simulate(closed_loop(builtin.problem, plant="nonlinear", simulator=builtin.simulator), w)
    b = simulate(closed_loop(user.problem, plant="nonlinear", simulator=user.simulator), w)
    np.testing.assert_array_equal(a.x, b.x)  # the same arithmetic, step for step


def test_attacks_on_a_user_simulator_match_the_built_in_one(tmp_path, make_case, user_case):
    """The gradient attack on a numpy-only simulator (finite-difference Jacobians) lands where
    the torch Jacobians of the built-in one do, within the attack's own tolerance (5%)."""
    builtin = load_spec(make_case(tmp_path / "b", spec={"simulator": "cartpole"})).with_w(3.0)
    user = load_spec(user_case).with_w(3.0)
    runs = []
    for spec in (builtin, user):
        loop = closed_loop(spec.problem, plant="nonlinear", simulator=spec.simulator)
        sign = attack(spec.problem, spec.watch, "sign", T=400, loop=loop)
        best = attack(spec.problem, spec.watch, "pgd", T=400, loop=loop)
        assert best.max_deviation >= sign.max_deviation
        runs.append((sign.max_deviation, best.max_deviation))
    assert runs[0][0] == runs[1][0]
    assert runs[1][1] == pytest.approx(runs[0][1], rel=0.05)


def test_cli_attack_and_montecarlo_run_the_user_simulator(user_case, cli):
    a = cli("attack", user_case, "--plant", "nonlinear", "--T", 200, "--json")
    assert a.exit_code in (0, 1), a.output
    assert json.loads(a.stdout)["plant"] == "nonlinear"
    m = cli("montecarlo", user_case, "--plant", "nonlinear", "--steps", 2000, "--json")
    assert m.exit_code in (0, 1), m.output
    assert json.loads(m.stdout)["plant"] == "nonlinear"


def test_learn_without_data_runs_the_spec_simulator(tmp_path, user_case, cli):
    out = tmp_path / "learned.yaml"
    result = cli(
        "learn", "--template", user_case, "--episodes", 30, "--bootstrap", 5, "--x0-range", "0.05", "-o", out, "--json"
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["source"].startswith("simulator ") and doc["source"].endswith("model.py:step")
    traj = simulator_episodes(load_spec(user_case), 30, x0_range=0.05)
    np.testing.assert_array_equal(np.array(doc["A0"]), learn_model(traj, bootstrap=5).A0)
    # The episodes are the simulator's: each transition is one cart-pole step.
    np.testing.assert_allclose(
        traj.states[:, 1:], cartpole_step(traj.states[:, :-1], traj.inputs[..., 0]), rtol=0, atol=0
    )


def test_certify_never_imports_the_simulator(tmp_path, make_case, cli):
    write_module(tmp_path, "raise SystemExit('imported')\n", name="boom.py")
    case = make_case(tmp_path, spec={"simulator": "boom.py:step"})
    assert cli("certify", case, "--json").exit_code == 0
    result = cli("attack", case, "--plant", "nonlinear", "--T", 50)
    assert result.exit_code == 2 and "cannot import boom.py" in result.stderr


@pytest.mark.parametrize(
    "body, ref, message",
    [
        (None, "nothere.py:step", "file not found"),
        ("def other(x, u):\n    return x\n", "model.py:step", "has no function 'step'"),
        ("def step(x, u):\n    return x[:, :2]\n", "model.py:step", "returned shape (1, 2)"),
        ("def step(x, u):\n    return 1.0\n", "model.py:step", "returned shape ()"),
        ("def step(x, u):\n    raise ValueError('bad')\n", "model.py:step", "raised ValueError on a probe step"),
        ("def step(x, u):\n    return x * float('nan')\n", "model.py:step", "non-finite states"),
        ("import not_a_module_anywhere\n", "model.py:step", "cannot import model.py (ModuleNotFoundError"),
        (None, "not_a_package_anywhere.model:step", "cannot import not_a_package_anywhere.model"),
    ],
)
def test_bad_simulators_exit_2_with_one_line(tmp_path, make_case, cli, body, ref, message):
    if body is not None:
        write_module(tmp_path, body)
    case = make_case(tmp_path, spec={"simulator": ref})
    result = cli("attack", case, "--plant", "nonlinear", "--T", 50, "--json")
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert "\n" not in line and message in line, line


@pytest.mark.parametrize("ref", ["model.py", "step", "a.b:", ":f", "x y:step", "pkg.mod:1f"])
def test_malformed_simulator_names_are_refused_at_load(tmp_path, make_case, cli, ref):
    result = cli("certify", make_case(tmp_path, spec={"simulator": ref}))
    assert result.exit_code == 2 and "simulator: expected one of cartpole" in result.stderr


def test_a_learned_spec_keeps_the_simulator_file_and_the_initial_set(tmp_path, make_case, cli):
    write_module(tmp_path, CARTPOLE_MODULE)
    template = make_case(tmp_path, spec={"simulator": "model.py:step", "initial": {"box": {"theta": 2}}})
    out = tmp_path / "elsewhere" / "learned.yaml"
    out.parent.mkdir()
    result = cli("learn", "--template", template, "--episodes", 30, "--bootstrap", 5, "--x0-range", "0.05", "-o", out)
    assert result.exit_code == 0, result.output
    learned = load_spec(out)
    assert learned.simulator == (tmp_path / "model.py").as_posix() + ":step"
    np.testing.assert_array_equal(learned.problem.initial.radius, load_spec(template).problem.initial.radius)
    run = cli("attack", out, "--plant", "nonlinear", "--T", 100, "--json")
    assert run.exit_code in (0, 1), run.output
