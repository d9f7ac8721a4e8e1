"""SB3's VecNormalize in front of a policy: read from the file VecNormalize.save writes (without
unpickling anything it names) or from the spec, and certified as the clipped normalisation
followed by the network, the same function SB3's predict(normalize_obs(obs)) computes."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import yaml

from nncert_cli.errors import PolicyError
from nncert_cli.policy.network import make_policy
from nncert_cli.policy.readers.files import read_policy
from nncert_cli.policy.readers.vecnormalize import VecNormalize, in_front, read_vec_normalize
from nncert_cli.spec.loader import load_spec

sb3 = pytest.importorskip("stable_baselines3")
gym = pytest.importorskip("gymnasium")
FIXTURES = Path(__file__).parents[1] / "fixtures" / "sb3"
CLIP = 1.5  # small, so that ordinary Pendulum observations reach it


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A PPO policy trained briefly under VecNormalize(clip_obs=1.5), and both files."""
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.vec_env import VecNormalize as SB3VecNormalize

    out = tmp_path_factory.mktemp("vecnorm")
    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), clip_obs=CLIP)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [8, 8]}, seed=0)
    model.learn(64)
    model.save(out / "ppo.zip")
    env.save(out / "vecnormalize.pkl")
    return model, env, out


def _observations(n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (rng.uniform(-1, 1, size=(n, 3)) * np.array([1.0, 1.0, 8.0]) * 3).astype(np.float32)


def _policy(read, vn):
    layers, errors, acts = in_front(vn, list(read.layers), read.coefficient_error, read.activations)
    return make_policy(layers, activation=list(acts), clip=read.clip, coefficient_error=errors)


def test_file_reads_sb3_statistics_exactly(trained):
    _, env, out = trained
    vn = read_vec_normalize(out / "vecnormalize.pkl")
    assert np.array_equal(vn.mean, env.obs_rms.mean) and np.array_equal(vn.var, env.obs_rms.var)
    assert vn.epsilon == env.epsilon and vn.clip_obs == env.clip_obs == CLIP


def test_normalised_policy_equals_sb3_predict(trained):
    model, env, out = trained
    vn = read_vec_normalize(out / "vecnormalize.pkl")
    read = read_policy(out / "ppo.zip", n_in=3, n_out=1)
    policy = _policy(read, vn)
    obs = _observations()
    normalised = env.normalize_obs(obs)
    assert np.mean(np.abs(normalised) >= CLIP) > 0.3  # the clip is exercised, not only the affine part
    expected, _ = model.predict(normalised, deterministic=True)
    # SB3 casts the normalised observation to float32 (|error| <= 2^-24 * 1.5) before a network
    # whose gain is below 10 here: the two agree to 1e-6; a misplaced clip or mean is off by 1e-2.
    np.testing.assert_allclose(policy(obs.astype(np.float64)), expected, rtol=0, atol=1e-6)
    # In float64 throughout (vn's own arithmetic, then the network): a few ulps apart.
    plain = make_policy(list(read.layers), activation=list(read.activations), clip=read.clip)
    np.testing.assert_allclose(policy(obs.astype(np.float64)), plain(vn(obs.astype(np.float64))), rtol=0, atol=1e-13)


def test_spec_file_and_inline_statistics_give_the_same_policy(trained, tmp_path):
    _, env, out = trained
    base = {
        "plant": {"A": [[0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.7]], "B": [0.0, 0.0, 0.1]},
        "policy": {"file": str(out / "ppo.zip"), "vec_normalize": {"file": str(out / "vecnormalize.pkl")}},
    }
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(base))
    inline = {
        "mean": env.obs_rms.mean.tolist(),
        "var": env.obs_rms.var.tolist(),
        "epsilon": env.epsilon,
        "clip_obs": env.clip_obs,
    }
    (tmp_path / "b.yaml").write_text(yaml.safe_dump({**base, "policy": {**base["policy"], "vec_normalize": inline}}))
    a, b = load_spec(tmp_path / "a.yaml").policy, load_spec(tmp_path / "b.yaml").policy
    y = _observations().astype(np.float64)
    assert np.array_equal(a(y), b(y))
    missing = {
        **base,
        "policy": {**base["policy"], "vec_normalize": {k: v for k, v in inline.items() if k != "epsilon"}},
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(missing))
    with pytest.raises(Exception, match=r"policy.vec_normalize: add `epsilon`"):
        load_spec(tmp_path / "c.yaml")


def test_infinite_clip_is_folded_into_the_first_layer():
    rng = np.random.default_rng(3)
    layers = [(rng.normal(size=(5, 3)), rng.normal(size=5)), (rng.normal(size=(1, 5)), rng.normal(size=1))]
    vn = VecNormalize(rng.normal(size=3), rng.uniform(0.1, 2, size=3), 1e-8, np.inf)
    folded, errors, acts = in_front(vn, layers, None, ("tanh",))
    assert len(folded) == 2 and acts == ("tanh",) and errors[0][0] > 0
    policy = make_policy(folded, activation=list(acts), coefficient_error=errors)
    plain = make_policy(layers, activation="tanh")
    y = rng.normal(size=(200, 3)) * 5
    np.testing.assert_allclose(policy(y), plain(vn(y)), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ what the pickle may not do
class _Payload:
    def __reduce__(self):
        import os

        return (os.system, ("touch nncert-pwned",))


def test_a_pickle_that_runs_code_is_refused_without_running_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(
        PolicyError, match=r"expected a VecNormalize saved by stable-baselines3, found (posix|os)\.system"
    ):
        read_vec_normalize(tmp_path / "evil.pkl")
    assert not (tmp_path / "nncert-pwned").exists()
    # Deeper inside a real VecNormalize state, too: the payload stays an inert record.
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.vec_env import VecNormalize as SB3VecNormalize

    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    env.clip_obs = _Payload()
    env.save(tmp_path / "inner.pkl")
    with pytest.raises(PolicyError, match="VecNormalize clip_obs is not a number"):
        read_vec_normalize(tmp_path / "inner.pkl")
    assert not (tmp_path / "nncert-pwned").exists()


def test_other_pickles_are_refused_by_name(tmp_path):
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.vec_env import VecNormalize as SB3VecNormalize

    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(PolicyError, match="found list"):
        read_vec_normalize(tmp_path / "list.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"\x80\x04not a pickle")
    with pytest.raises(PolicyError, match="not a readable VecNormalize file"):
        read_vec_normalize(tmp_path / "junk.pkl")
    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    env.obs_rms = {"state": RunningMeanStd(shape=(3,))}
    env.save(tmp_path / "dict.pkl")
    with pytest.raises(PolicyError, match="Dict observation space"):
        read_vec_normalize(tmp_path / "dict.pkl")
    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=False)
    env.save(tmp_path / "off.pkl")
    assert read_vec_normalize(tmp_path / "off.pkl") is None
    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    env.obs_rms.mean = np.array(["a", "b", "c"], dtype=object)
    env.save(tmp_path / "objects.pkl")
    with pytest.raises(PolicyError, match="array of objects"):
        read_vec_normalize(tmp_path / "objects.pkl")


def test_cli_refusals_are_one_line_exit_2(trained, tmp_path, cli):
    _, _, out = trained
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps(_Payload()))
    base = {
        "plant": {"A": [[0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.7]], "B": [0.0, 0.0, 0.1]},
        "policy": {"file": str(out / "ppo.zip")},
    }
    cases = {
        "evil": ({"file": "evil.pkl"}, "expected a VecNormalize saved by stable-baselines3"),
        "missing": ({"mean": [0, 0, 0], "var": [1, 1, 1], "clip_obs": 10}, "policy.vec_normalize: add `epsilon`"),
        "short": ({"mean": [0, 0], "var": [1, 1, 1], "epsilon": 1e-8, "clip_obs": 10}, "policy.vec_normalize.mean"),
        "negative": ({"mean": [0, 0, 0], "var": [1, -1, 1], "epsilon": 1e-8, "clip_obs": 10}, "variances >= 0"),
        "overflow": ({"mean": [1e300] * 3, "var": [0, 0, 0], "epsilon": 1e-300, "clip_obs": 10}, "overflow"),
        "both": ({"file": "evil.pkl", "epsilon": 1e-8}, "either `file` or"),
    }
    for label, (vn, expect) in cases.items():
        doc = {**base, "policy": {**base["policy"], "vec_normalize": vn}}
        (tmp_path / f"{label}.yaml").write_text(yaml.safe_dump(doc))
        result = cli("certify", tmp_path / f"{label}.yaml")
        assert result.exit_code == 2, (label, result.stderr)
        assert result.stderr.count("\n") == 1 and expect in result.stderr, (label, result.stderr)


def test_learned_spec_keeps_the_normalisation_file_reachable(tmp_path):
    from conftest import write_case
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.vec_env import VecNormalize as SB3VecNormalize

    from nncert_cli.learn import cartpole_episodes, learn_model, write_learned_spec

    env = SB3VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]), clip_obs=1e6)
    env.save(tmp_path / "vn.pkl")  # fresh statistics: mean 0, var 1, a clip far away
    case = write_case(tmp_path, spec={"policy": {"vec_normalize": {"file": "vn.pkl"}}})
    model = learn_model(cartpole_episodes(10, seed=0), bootstrap=5, seed=0)
    out = tmp_path / "learned" / "model.yaml"
    out.parent.mkdir()
    doc = write_learned_spec(model, out, template=case)
    assert doc["policy"]["vec_normalize"] == {"file": "../vn.pkl"}
    assert load_spec(out).policy.coefficient_error is not None  # the normalisation is in the policy
