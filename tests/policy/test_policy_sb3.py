"""stable-baselines3 checkpoints: nncert reads each algorithm's deterministic actor as the same
function SB3's own predict(obs, deterministic=True) computes.

The fixtures (tests/fixtures/sb3/*.zip, written by make_fixtures.py) are brief Pendulum-v1 runs
(3 observations, actions in [-2, 2]). The comparison with SB3 needs stable-baselines3 and is
skipped without it; the structure checks below it do not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from nncert_cli.policy.activations import Activation
from nncert_cli.policy.network import make_policy
from nncert_cli.policy.readers.files import read_policy
from nncert_cli.spec.loader import load_spec

FIXTURES = Path(__file__).parents[1] / "fixtures" / "sb3"
RELU, TANH = Activation("relu"), Activation("tanh")
# name: (SB3 class, hidden activations as recorded, whether a final tanh squashes the output)
ZIPS = {
    "ppo_tanh": ("PPO", (TANH, TANH), False),
    "ppo_relu": ("PPO", (RELU, RELU), False),
    "a2c_tanh": ("A2C", (TANH, TANH), False),
    "sac": ("SAC", (RELU, RELU, TANH), True),
    "td3": ("TD3", (RELU, RELU, TANH), True),
    "ddpg_tanh": ("DDPG", (TANH, TANH, TANH), True),
    "ppo_sde": ("PPO", (TANH, TANH), False),
    "ppo_squash": ("PPO", (TANH, TANH, TANH), True),
    # gSDE's mean through Hardtanh(-2, 2), written as two ReLU layers, then the tanh squashing
    "sac_sde": ("SAC", (RELU, RELU, RELU, TANH), True),
    "sac_sde_clip0": ("SAC", (RELU, RELU, TANH), True),
    "sac_box": ("SAC", (RELU, RELU, TANH), True),  # actions in [-0.5, 1.5]
    "ppo_box": ("PPO", (TANH, TANH), False),
}
BOX = {"sac_box": (-0.5, 1.5), "ppo_box": (-0.5, 1.5)}


def nncert_policy(name: str):
    read = read_policy(FIXTURES / f"{name}.zip", n_in=3, n_out=1)
    policy = make_policy(
        list(read.layers), activation=list(read.activations), clip=read.clip, coefficient_error=read.coefficient_error
    )
    return read, policy


def observations(n: int = 500, far: float = 1.0) -> np.ndarray:
    """Pendulum-like observations (cos, sin, angular velocity), times `far`."""
    rng = np.random.default_rng(0)
    return (rng.uniform(-1, 1, size=(n, 3)) * np.array([1.0, 1.0, 8.0]) * far).astype(np.float32)


@pytest.mark.parametrize("name", list(ZIPS))
def test_reading_equals_sb3_predict(name):
    sb3 = pytest.importorskip("stable_baselines3")
    algo = getattr(sb3, ZIPS[name][0])
    model = algo.load(FIXTURES / f"{name}.zip", device="cpu")
    _, policy = nncert_policy(name)
    # SB3 computes in float32 from the same weights, nncert in float64: on the observation range
    # the two agree to 1e-6. Far outside it (where the tanh squashing saturates) float32's
    # rounding grows with the inputs, so the tolerance scales with them.
    for far, atol in ((1.0, 1e-6), (40.0, 40e-6)):
        obs = observations(far=far)
        expected, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(policy(obs.astype(np.float64)), expected, rtol=0, atol=atol)


@pytest.mark.parametrize("name", list(ZIPS))
def test_zip_metadata_gives_the_activations_and_the_action_map(name):
    _, acts, squashed = ZIPS[name]
    read, _ = nncert_policy(name)
    assert read.activations == acts
    low, high = BOX.get(name, (-2.0, 2.0))
    if squashed:
        # low + (high - low) (tanh(.) + 1) / 2: W = (high - low) / 2, b = low + W (exact here).
        W, b = read.layers[-1]
        assert read.clip is None and np.array_equal(W, [[(high - low) / 2]]) and np.array_equal(b, [(high + low) / 2])
    else:
        assert np.array_equal(read.clip[0], [low]) and np.array_equal(read.clip[1], [high])


def test_spec_with_an_sb3_zip_needs_no_activation_and_keeps_the_action_clip(tmp_path):
    doc = {
        "plant": {"A": [[0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [0.0, 0.0, 0.7]], "B": [0.0, 0.0, 0.1]},
        "policy": {"file": str(FIXTURES / "ppo_tanh.zip"), "output": {"scale": 3.0, "clip": [-5.0, 4.0]}},
    }
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(doc))
    spec = load_spec(path)
    assert spec.policy.activations == (TANH, TANH)
    # predict clips to [-2, 2]; the output scale 3 maps it to [-6, 6]; the spec's clip meets it.
    lo, hi = spec.policy.clip_range
    assert np.array_equal(lo, [-5.0]) and np.array_equal(hi, [4.0])
    _, policy = nncert_policy("ppo_tanh")
    y = observations().astype(np.float64)
    # The output scale is folded into the last layer: one rounding more than scaling afterwards.
    np.testing.assert_allclose(spec.policy(y), np.clip(3.0 * policy(y), -5.0, 4.0), rtol=1e-14, atol=1e-15)


def test_shipped_tanh_cartpole_case():
    # specs/cartpole-tanh.yaml: SB3's default activation, read from the zip's own metadata, is
    # the network the state dict export holds, and the case certifies at the spec's level.
    from nncert_cli.certificates.alg1 import algorithm1

    root = Path(__file__).resolve().parents[2]
    spec = load_spec(root / "specs" / "cartpole-tanh.yaml")
    assert spec.policy.activations == (TANH, TANH)
    exported = read_policy(root / "nncert_cli" / "data" / "cartpole_tanh_policy.pt", n_in=4, n_out=1)
    zipped = read_policy(root / "nncert_cli" / "data" / "cartpole_tanh_ppo.zip", n_in=4, n_out=1)
    for (Wz, bz), (We, be) in zip(zipped.layers, exported.layers):
        assert np.array_equal(Wz, We) and np.array_equal(bz, be)  # float32 weights, both exact
    assert algorithm1(spec.problem).status == "certified"


def test_shipped_tanh_zip_equals_sb3_predict():
    sb3 = pytest.importorskip("stable_baselines3")
    root = Path(__file__).resolve().parents[2]
    model = sb3.PPO.load(root / "nncert_cli" / "data" / "cartpole_tanh_ppo.zip", device="cpu")
    read = read_policy(root / "nncert_cli" / "data" / "cartpole_tanh_ppo.zip", n_in=4, n_out=1)
    policy = make_policy(list(read.layers), activation=list(read.activations), clip=read.clip)
    obs = np.random.default_rng(1).normal(size=(500, 4)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs.astype(np.float64)), expected, rtol=0, atol=1e-6)


def _edited_zip(tmp_path, name: str, edit) -> Path:
    """A copy of fixture `name` with its `data` JSON changed by edit(dict)."""
    import json
    import zipfile

    out = tmp_path / f"{name}_edited.zip"
    with zipfile.ZipFile(FIXTURES / f"{name}.zip") as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            raw = src.read(info)
            if info.filename == "data":
                doc = json.loads(raw)
                edit(doc)
                raw = json.dumps(doc).encode()
            dst.writestr(info.filename, raw)
    return out


def test_gsde_settings_that_do_not_explain_the_weights_are_refused(tmp_path):
    from nncert_cli.errors import PolicyError

    def no_sde(doc):
        doc["use_sde"] = False
        doc["policy_kwargs"]["use_sde"] = False

    with pytest.raises(PolicyError, match=r"actor's mean is clipped \(actor.mu\), which its use_sde"):
        read_policy(_edited_zip(tmp_path, "sac_sde", no_sde), n_in=3, n_out=1)
    with pytest.raises(PolicyError, match="squash_output=True without gSDE"):
        read_policy(_edited_zip(tmp_path, "ppo_squash", no_sde), n_in=3, n_out=1)
    with pytest.raises(PolicyError, match="clip_mean 'x' is not a number"):
        read_policy(
            _edited_zip(tmp_path, "sac_sde", lambda d: d["policy_kwargs"].update(clip_mean="x")), n_in=3, n_out=1
        )


def test_sac_clip_mean_from_policy_kwargs_is_the_one_used(tmp_path):
    # A clip_mean of 1 in policy_kwargs (the weights are the same): the Hardtanh bound is read from it.
    edited = _edited_zip(tmp_path, "sac_sde", lambda d: d["policy_kwargs"].update(clip_mean=1.0))
    read = read_policy(edited, n_in=3, n_out=1)
    assert np.array_equal(read.layers[-2][1], [-1.0])  # -c of -c + relu(z + c) - relu(z - c)
    default = read_policy(FIXTURES / "sac_sde.zip", n_in=3, n_out=1)
    assert np.array_equal(default.layers[-2][1], [-2.0])
