"""Layers as training leaves them: Linear without a bias, float16 / bfloat16 weights, BatchNorm1d
in eval mode folded into its Linear with the rounding of the fold bounded.

References: torch's own forward (float64 modules), and the exact network in 60-digit decimal
arithmetic (the square root of BatchNorm is irrational), against which the folded layers'
stated coefficient errors and the network's float-error bound are checked.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from decimal import Decimal, getcontext

import numpy as np
import pytest
import torch
from conftest import write_case
from policy_builders import safetensors_bytes

from nncert_cli.api import policy_network
from nncert_cli.errors import PolicyError
from nncert_cli.policy.folds import after, batch_norm, before
from nncert_cli.policy.network import make_policy
from nncert_cli.policy.readers.files import read_policy

getcontext().prec = 60


def _bn(width: int, gen: torch.Generator, *, eps: float = 1e-5, affine: bool = True) -> torch.nn.BatchNorm1d:
    bn = torch.nn.BatchNorm1d(width, eps=eps, affine=affine).double()
    bn.running_mean.copy_(torch.rand(width, generator=gen, dtype=torch.float64) * 4 - 2)
    bn.running_var.copy_(torch.rand(width, generator=gen, dtype=torch.float64) * 3 + 0.05)
    if affine:
        bn.weight.data.copy_(torch.rand(width, generator=gen, dtype=torch.float64) * 4 - 2)
        bn.bias.data.copy_(torch.rand(width, generator=gen, dtype=torch.float64) * 2 - 1)
    return bn


def bn_model(seed: int = 0) -> torch.nn.Sequential:
    """BatchNorm at the input, after a Linear (before its activation), after an activation; a
    non-default eps, an affine=False BatchNorm and a Linear without bias among them."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = torch.nn.Sequential(
        _bn(4, gen, eps=1e-3),
        torch.nn.Linear(4, 8),
        _bn(8, gen),
        torch.nn.ReLU(),
        torch.nn.Linear(8, 6, bias=False),
        torch.nn.Tanh(),
        _bn(6, gen, affine=False),
        torch.nn.Linear(6, 1),
    ).double()
    return model.eval()


EPS = [1e-3, 1e-5, 1e-5]
ACTS = ["relu", "tanh"]


def _observations(n: int = 300, scale: float = 3.0) -> np.ndarray:
    return np.random.default_rng(1).normal(size=(n, 4)) * scale


def _torch(model, y: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.tensor(y)).numpy()


def test_batchnorm_state_dict_equals_the_torch_module(tmp_path):
    model = bn_model()
    torch.save(model.state_dict(), tmp_path / "bn.pt")
    read = read_policy(tmp_path / "bn.pt", n_in=4, n_out=1, batchnorm_eps=EPS)
    assert read.batchnorm == ("0", "2", "6") and len(read.layers) == 3
    policy = make_policy(list(read.layers), activation=ACTS, coefficient_error=read.coefficient_error)
    y = _observations()
    # Both are float64 evaluations of the same map, folded (nncert) or not (torch): a few ulps
    # of values of order 1-10 apart.
    np.testing.assert_allclose(policy(y), _torch(model, y), rtol=0, atol=1e-12)
    # The eps matters: torch's default for every layer is a different network, and the test sees it.
    wrong = read_policy(tmp_path / "bn.pt", n_in=4, n_out=1, batchnorm_eps=1e-5)
    other = make_policy(list(wrong.layers), activation=ACTS, coefficient_error=wrong.coefficient_error)
    assert np.abs(other(y) - _torch(model, y)).max() > 1e-6


def test_in_memory_module_with_batchnorm_reads_its_own_eps():
    model = bn_model(3)
    net = policy_network(model)
    assert [a.name for a in net.activations] == ACTS
    policy = make_policy(list(net.layers), activation=list(net.activations), coefficient_error=net.coefficient_error)
    y = _observations()
    np.testing.assert_allclose(policy(y), _torch(model, y), rtol=0, atol=1e-12)


def test_batchnorm_safetensors_and_sequential_prefix(tmp_path):
    model = bn_model(5)
    tensors = OrderedDict((f"actor.{k}", v) for k, v in model.state_dict().items() if "num_batches" not in k)
    (tmp_path / "bn.safetensors").write_bytes(safetensors_bytes(tensors))
    read = read_policy(tmp_path / "bn.safetensors", n_in=4, n_out=1, batchnorm_eps=EPS)
    policy = make_policy(list(read.layers), activation=ACTS, coefficient_error=read.coefficient_error)
    y = _observations()
    np.testing.assert_allclose(policy(y), _torch(model, y), rtol=0, atol=1e-12)


# ----------------------------------------------------------------- exactness of the folds
def _dec(a) -> np.ndarray:
    return np.vectorize(lambda v: Decimal(float(v)), otypes=[object])(np.asarray(a, dtype=np.float64))


def _exact_bn(mean, var, eps, gamma, beta):
    """s, t of BatchNorm in 60-digit decimals from the float64 parameters."""
    s = np.array([Decimal(float(g)) / (Decimal(float(v)) + Decimal(eps)).sqrt() for g, v in zip(gamma, var)])
    t = _dec(beta) - _dec(mean) * s
    return s, t


def _assert_within(computed: np.ndarray, exact: np.ndarray, bound: np.ndarray) -> float:
    """|computed - exact| <= bound elementwise; returns the largest used fraction of the bound."""
    diff = np.abs(_dec(computed) - exact)
    assert np.all(diff <= _dec(bound)), "a folded coefficient is outside its stated error"
    used = [float(d / Decimal(float(b))) for d, b in zip(diff.ravel(), np.asarray(bound).ravel()) if b > 0]
    return max(used, default=0.0)


@pytest.mark.parametrize("seed", range(6))
def test_folded_coefficients_are_within_their_stated_error_of_the_exact_ones(seed):
    rng = np.random.default_rng(seed)
    n_in, n_out = 5, 7
    # float32 parameters, as training leaves them; means large against the bias so that
    # t = beta - mean s cancels (the case where a relative bound on t would fail).
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32).astype(np.float64)  # noqa: E731
    W, b = f32(n_out, n_in), f32(n_out)
    mean, var = f32(n_out) * 30, np.abs(f32(n_out)) + 1e-3
    gamma, beta = f32(n_out), f32(n_out)
    eps = 1e-5
    bn = batch_norm(mean, var, eps, gamma, beta)
    s_x, t_x = _exact_bn(mean, var, eps, gamma, beta)
    _assert_within(bn.s, s_x, bn.rel * np.abs(bn.s))
    _assert_within(bn.t, t_x, bn.t_error)

    # after: BN(W x + b) = (s W) x + (s b + t)
    (W2, b2), (rel2, bias2) = after((W, b), (0.0, np.zeros(n_out)), bn)
    _assert_within(W2, s_x[:, None] * _dec(W), rel2 * np.abs(W2))
    _assert_within(b2, s_x * _dec(b) + t_x, bias2)
    assert rel2 < 1e-14 and np.all(bias2 <= 1e-13 * (np.abs(b2) + np.abs(mean * bn.s) + 1))  # not vacuous

    # before: W2' (BN(x)) + b for a BN on the Linear's input
    bn_in = batch_norm(mean[:n_in], var[:n_in], eps, gamma[:n_in], beta[:n_in])
    s_i, t_i = _exact_bn(mean[:n_in], var[:n_in], eps, gamma[:n_in], beta[:n_in])
    (W3, b3), (rel3, bias3) = before(bn_in, (W, b), (0.0, np.zeros(n_out)))
    _assert_within(W3, _dec(W) * s_i[None, :], rel3 * np.abs(W3))
    _assert_within(b3, _dec(W) @ t_i + _dec(b), bias3)


def test_float_error_bound_covers_the_exact_batchnorm_network(tmp_path):
    # The certificate's margin (twice Network.float_error) must cover the exact network (exact
    # square roots, no rounding), computed here in decimals for a few points.
    model = bn_model(7)
    torch.save(model.state_dict(), tmp_path / "bn.pt")
    read = read_policy(tmp_path / "bn.pt", n_in=4, n_out=1, batchnorm_eps=EPS)
    policy = make_policy(list(read.layers), activation=["relu", "identity"], coefficient_error=read.coefficient_error)
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    y = _observations(8)

    def exact(yk):
        def bn(h, name, eps, affine=True):
            g = sd.get(f"{name}.weight", np.ones(len(h))) if affine else np.ones(len(h))
            bb = sd.get(f"{name}.bias", np.zeros(len(h))) if affine else np.zeros(len(h))
            s, t = _exact_bn(sd[f"{name}.running_mean"], sd[f"{name}.running_var"], eps, g, bb)
            return s * h + t

        h = bn(_dec(yk), "0", 1e-3)
        h = _dec(sd["1.weight"]) @ h + _dec(sd["1.bias"])
        h = np.array([max(v, Decimal(0)) for v in bn(h, "2", 1e-5)])
        h = _dec(sd["4.weight"]) @ h  # identity instead of tanh: decimals have no tanh
        h = bn(h, "6", 1e-5, affine=False)
        return _dec(sd["7.weight"]) @ h + _dec(sd["7.bias"])

    margin = policy.float_error(np.abs(y))
    for k in range(len(y)):
        diff = abs(Decimal(float(policy(y[k : k + 1])[0, 0])) - exact(y[k])[0])
        assert diff <= Decimal(float(margin[k, 0])), (k, diff, margin[k, 0])


# ----------------------------------------------------------------- bias-less and half precision
def test_linear_without_bias_is_w_times_x_in_every_format(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 6, bias=False), torch.nn.Tanh(), torch.nn.Linear(6, 1, bias=False))
    model = model.double()
    torch.save(model.state_dict(), tmp_path / "nb.pt")
    (tmp_path / "nb.safetensors").write_bytes(safetensors_bytes(model.state_dict()))
    y = _observations()
    for name in ("nb.pt", "nb.safetensors"):
        read = read_policy(tmp_path / name, n_in=4, n_out=1)
        assert all(np.array_equal(b, np.zeros(len(b))) for _, b in read.layers)
        policy = make_policy(list(read.layers), activation="tanh")
        np.testing.assert_allclose(policy(y), _torch(model, y), rtol=0, atol=1e-13)
    net = policy_network(model)
    assert net.layers[0][1].tolist() == [0.0] * 6


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_weights_are_read_exactly(tmp_path, dtype):
    torch.manual_seed(1)
    model = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.ReLU(), torch.nn.Linear(6, 1)).to(dtype)
    state = model.state_dict()
    torch.save(state, tmp_path / "h.pt")
    (tmp_path / "h.safetensors").write_bytes(_safetensors_torch(state))
    for name in ("h.pt", "h.safetensors"):
        read = read_policy(tmp_path / name, n_in=4, n_out=1)
        for (W, b), key in zip(read.layers, ("0", "2")):
            # every half-precision value is a float64: the reading must be it, bit for bit
            assert np.array_equal(W, state[f"{key}.weight"].double().numpy()), name
            assert np.array_equal(b, state[f"{key}.bias"].double().numpy()), name
    # bfloat16 is the top half of a float32: check the decoding against its definition too
    if dtype == torch.bfloat16:
        bits = state["0.weight"].view(torch.int16).numpy().astype(np.uint16).astype(np.uint32) << 16
        assert np.array_equal(read.layers[0][0], bits.view(np.float32).astype(np.float64))


def test_in_memory_bfloat16_module_is_read_exactly():
    torch.manual_seed(2)
    model = torch.nn.Sequential(torch.nn.Linear(4, 6), torch.nn.ReLU(), torch.nn.Linear(6, 1)).to(torch.bfloat16)
    net = policy_network(model)
    assert np.array_equal(net.layers[0][0], model[0].weight.detach().double().numpy())
    assert net.coefficient_error is None  # nothing folded: the layers are the network


def _safetensors_torch(state) -> bytes:
    from safetensors.torch import save

    return save({k: v.contiguous() for k, v in state.items()})


# ----------------------------------------------------------------- refusals
def test_batchnorm_refusals(tmp_path):
    model = bn_model()
    torch.save(model.state_dict(), tmp_path / "bn.pt")
    with pytest.raises(
        PolicyError, match=r"policy.batchnorm_eps: bn.pt has BatchNorm layers \(0, 2, 6\).*add `batchnorm_eps"
    ):
        read_policy(tmp_path / "bn.pt", n_in=4, n_out=1)
    with pytest.raises(PolicyError, match="has 3 BatchNorm layers, the list gives 2"):
        read_policy(tmp_path / "bn.pt", n_in=4, n_out=1, batchnorm_eps=[1e-5, 1e-5])
    plain = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 1))
    torch.save(plain.state_dict(), tmp_path / "plain.pt")
    with pytest.raises(PolicyError, match="plain.pt has no BatchNorm layers"):
        read_policy(tmp_path / "plain.pt", n_in=4, n_out=1, batchnorm_eps=1e-5)

    class Named(torch.nn.Module):  # forward() order not recorded: before or after the activation?
        def __init__(self):
            super().__init__()
            self.fc1, self.bn1, self.out = torch.nn.Linear(4, 3), torch.nn.BatchNorm1d(3), torch.nn.Linear(3, 1)

    torch.save(Named().state_dict(), tmp_path / "named.pt")
    with pytest.raises(PolicyError, match="BatchNorm layer 'bn1' in a module whose forward"):
        read_policy(tmp_path / "named.pt", n_in=4, n_out=1, batchnorm_eps=1e-5)
    no_stats = torch.nn.Sequential(
        torch.nn.Linear(4, 3),
        torch.nn.BatchNorm1d(3, track_running_stats=False),
        torch.nn.ReLU(),
        torch.nn.Linear(3, 1),
    )
    torch.save(no_stats.state_dict(), tmp_path / "nostats.pt")
    with pytest.raises(PolicyError, match="not a Linear layer"):
        read_policy(tmp_path / "nostats.pt", n_in=4, n_out=1)
    with pytest.raises(PolicyError, match="without running statistics"):
        policy_network(no_stats.eval())
    with pytest.raises(PolicyError, match=r"training mode .*model.eval\(\)"):
        policy_network(bn_model().train())
    two = torch.nn.Sequential(torch.nn.BatchNorm1d(4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
    torch.save(two.state_dict(), tmp_path / "bnonly.pt")
    with pytest.raises(PolicyError, match="hold no Linear layer"):
        read_policy(tmp_path / "bnonly.pt", n_in=4, n_out=1, batchnorm_eps=1e-5)


def test_cli_batchnorm_without_eps_is_one_line_exit_2_and_with_it_certifies(tmp_path, cli):
    # A BatchNorm after the cart-pole's first layer, set to the identity map except for its
    # eps (mean 0, var 1 - eps, weight 1, bias 0): the certificate must equal the plain policy's.
    from conftest import relu_policy

    base = relu_policy()
    state = OrderedDict(
        [
            ("0.weight", base["0.weight"]),
            ("0.bias", base["0.bias"]),
            ("1.weight", torch.ones(8, dtype=torch.float64)),
            ("1.bias", torch.zeros(8, dtype=torch.float64)),
            ("1.running_mean", torch.zeros(8, dtype=torch.float64)),
            ("1.running_var", torch.full((8,), 0.75, dtype=torch.float64)),
            ("1.num_batches_tracked", torch.tensor(10)),
            ("3.weight", base["2.weight"]),
            ("3.bias", base["2.bias"]),
        ]
    )
    spec = write_case(tmp_path, state_dict=state, name="bn")
    result = cli("certify", spec, "--json")
    assert result.exit_code == 2 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and "add `batchnorm_eps: 1.0e-5` under `policy:`" in result.stderr
    spec = write_case(tmp_path, state_dict=state, spec={"policy": {"batchnorm_eps": 0.25}}, name="bn")
    folded = json.loads(cli("certify", spec, "--json").stdout)
    plain = json.loads(cli("certify", write_case(tmp_path, name="plain"), "--json").stdout)
    assert folded["status"] == plain["status"] == "certified"
    # s = 1 / sqrt(0.75 + 0.25) = 1 exactly, t = 0: the same layers, with a margin for the fold
    # of order 1e-14 of the layer values, amplified by the loop gains: they agree to 1e-10 relative
    # (a misread eps, s = 1 / sqrt(0.75), would move them by about 15%).
    for key in ("x", "y", "u"):
        a, b = np.array(folded["bounds"][key], dtype=float), np.array(plain["bounds"][key], dtype=float)
        np.testing.assert_allclose(a, b, rtol=1e-10)
