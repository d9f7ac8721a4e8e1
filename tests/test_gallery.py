"""The gallery (docs/gallery.md): every shipped spec loads, certifies at its own level, and no
attack at that level gets past the certified bound; the shipped policies are what their
training scripts say; the models behind the specs are the ones in examples/<system>/model.py."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest
import torch

from nncert_cli.attacks.search import attack
from nncert_cli.certificates.alg1 import algorithm1
from nncert_cli.certificates.support import support_certificate
from nncert_cli.loop.simulate import closed_loop, simulate
from nncert_cli.spec.loader import load_spec
from nncert_cli.spec.targets import limited_targets, parts

ROOT = Path(__file__).resolve().parents[1]
SPECS = sorted((ROOT / "specs").glob("*.yaml"))
OURS = ("acc", "lane-keeping")  # built here with an initial set, units, continuous time
# Shipped loops whose policy does not stabilise its own equilibrium: the gallery shows what the
# attacks and Monte Carlo find there; every method must keep saying why it gives no certificate.
UNSTABLE = {"arch-docking": "the policy's linearisation at x* is unstable (rho 1.17); no certificate around x*"}


def _module(path: Path):
    spec = importlib.util.spec_from_file_location(f"_gallery_{path.parent.name}_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent))
    sys.modules.pop("model", None)  # each example's train.py imports its own model.py
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path.parent))
    return module


@pytest.mark.parametrize("path", SPECS, ids=[p.stem for p in SPECS])
def test_every_shipped_spec_certifies_soundly_at_its_level(path):
    """The first sound method (alg1, support, then any other registered) that certifies the spec
    at its own level; no attack at that level passes its bound."""
    from nncert_cli.certificates.methods import METHODS
    from nncert_cli.loop.setup import prepare

    spec = load_spec(path)
    setup = prepare(spec.problem)
    names = ["alg1", "support", *(n for n in METHODS if n not in ("alg1", "support") and not n.startswith("lemma1"))]
    if path.stem in UNSTABLE:
        for name in ("alg1", "support", "tight"):
            cert = METHODS[name](spec.problem, setup)
            assert cert.status == "inconclusive" and UNSTABLE[path.stem] in cert.reason, (name, cert.reason)
        return
    for name in names:
        cert = METHODS[name](spec.problem, setup)
        assert cert.status in ("certified", "not_certified", "inconclusive")
        if cert.certified:
            break
    else:
        pytest.fail(f"{path.name}: no method certifies it at its own level any more ({cert.reason})")
    # Each limit (each side of an interval or combination limit) against its certified bound.
    for target in limited_targets(spec.problem.limits) or [spec.watch]:
        signal, index, side = parts(target)
        for how in ("sign", "best"):
            res = attack(spec.problem, target, how, T=400)
            if side == 0:
                bound = getattr(cert, f"{signal}_bar")[index]
                assert res.max_deviation <= bound, (target, how, res.max_deviation, bound)
            else:
                lo, hi = cert.sides[signal]
                assert lo[index] <= res.max_deviation <= hi[index], (target, how, res.max_deviation)
    if spec.simulator is not None:  # the nonlinear simulator runs on the spec's loop
        loop = closed_loop(spec.problem, plant="nonlinear", simulator=spec.simulator)
        traj = simulate(loop, np.zeros((50, spec.plant.q)))
        assert np.all(np.isfinite(traj.x))


@pytest.mark.parametrize("name", OURS)
def test_our_gallery_specs_certify_with_both_box_methods(name):
    spec = load_spec(ROOT / "specs" / f"{name}.yaml")
    assert spec.continuous is not None and spec.problem.initial is not None and not spec.uniform_units
    for fn in (algorithm1, support_certificate):
        assert fn(spec.problem).certified
    # Random starts in the initial set under random attacks at the level never leave the box.
    cert = support_certificate(spec.problem)
    loop = closed_loop(spec.problem)
    rng = np.random.default_rng(0)
    lo, hi = spec.problem.initial.bounds(cert.equilibrium.x_star)
    w = rng.choice([-1.0, 1.0], (32, 400, spec.plant.q)) * spec.problem.w_bar
    traj = simulate(loop, w, x0=rng.uniform(lo, hi, (32, spec.plant.n)))
    assert np.all(np.abs(traj.x).max(axis=(0, 1)) <= cert.x_bar)
    assert np.all(np.abs(traj.u).max(axis=(0, 1)) <= cert.u_bar)


def test_acc_spec_is_the_zero_order_hold_of_its_model():
    model = _module(ROOT / "examples" / "acc" / "model.py")
    spec = load_spec(ROOT / "specs" / "acc.yaml")
    np.testing.assert_array_equal(spec.continuous["A"], model.A)
    np.testing.assert_array_equal(spec.continuous["B"], model.B)
    np.testing.assert_array_equal(spec.continuous["B_w"], model.B_W)
    np.testing.assert_array_equal(spec.plant.D_w, model.D_W)
    sysd = control.c2d(control.ss(model.A, np.hstack([model.B, model.B_W]), np.eye(3), 0), model.DT, method="zoh")
    np.testing.assert_allclose(spec.plant.A, np.asarray(sysd.A), rtol=0, atol=1e-15)
    assert spec.continuous["dt"] == model.DT
    assert spec.policy.clip_range is not None  # the actuator saturates


def test_lane_keeping_plant_file_is_its_model_and_the_simulator_agrees_for_small_angles():
    model = _module(ROOT / "examples" / "lane_keeping" / "model.py")
    spec = load_spec(ROOT / "specs" / "lane-keeping.yaml")
    A, B = model.continuous_model()
    np.testing.assert_array_equal(spec.continuous["A"], A)
    np.testing.assert_array_equal(spec.continuous["B"], B)
    # The saturating-tyre simulator is the linear ZOH model to first order: 1e-4 of the state.
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (100, 4)) * [0.01, 0.01, 1e-3, 1e-3]
    u = rng.uniform(-1e-3, 1e-3, (100, 1))
    linear = x @ spec.plant.A.T + u @ spec.plant.B.T
    step = model.step(x, u)
    assert np.abs(step - linear).max() <= 1e-4 * np.abs(linear).max()
    # ... and far from it with large slip angles (the tyres saturate).
    big = np.array([[0.0, 0.0, 0.0, 0.0]]), np.array([[0.2]])
    assert np.abs(model.step(*big) - (big[0] @ spec.plant.A.T + big[1] @ spec.plant.B.T)).max() > 0.01


@pytest.mark.parametrize("name, box", [("acc", [8.0, 4.0, 3.0]), ("lane_keeping", [1.0, 2.0, 0.2, 0.5])])
def test_shipped_policies_are_clones_of_their_lqr_gains(name, box):
    train = _module(ROOT / "examples" / name / "train.py")
    spec = load_spec(ROOT / "specs" / f"{name.replace('_', '-')}.yaml")
    K = train.lqr_gain()
    np.testing.assert_array_equal(np.asarray(train.BOX), box)
    x = np.random.default_rng(0).uniform(-1, 1, (2000, len(box))) * box
    if spec.policy.clip_range is not None:  # where the actuator does not saturate
        x = x[np.all(np.abs(x @ K.T) < 0.9 * spec.policy.clip_range[1], axis=1)]
    assert len(x) > 100
    assert np.abs(spec.policy(x) - x @ K.T).max() < 0.2  # the cloning error the training script reports


@pytest.mark.slow
@pytest.mark.parametrize("name", ["acc", "lane_keeping"])
def test_training_scripts_run(tmp_path, name):
    args = [sys.executable, str(ROOT / "examples" / name / "train.py"), "--steps", "40"]
    args += ["--out", str(tmp_path / "p.pt")] if name == "acc" else ["--out-dir", str(tmp_path)]
    out = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    state = torch.load(next(tmp_path.glob("*.pt")), weights_only=True)
    assert all(v.dtype == torch.float64 for v in state.values())


@pytest.mark.slow
def test_gallery_script_writes_a_row_per_system():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "gallery.py"), "--only", "lane-keeping", "--tol", "0.1"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    header = [c.strip() for c in next(line for line in lines if line.startswith("| system")).split("|")[1:-1]]
    row = next(line for line in lines if line.startswith("| [lane-keeping]"))
    cells = dict(zip(header, (c.strip() for c in row.split("|")[1:-1])))
    certified, breaking, gap = float(cells["support"]), float(cells["best attack breaks"]), float(cells["gap_ratio"])
    assert certified > 0 and breaking >= certified and gap == pytest.approx(breaking / certified, rel=0.02)
