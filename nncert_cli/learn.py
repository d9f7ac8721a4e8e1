"""Learned models (Experiment II, Appendix B): from trajectories to a spec with uncertainty.

    data:       N episodes of T steps, states x[i, t] (t = 0..T) and inputs u[i, t] (t = 0..T-1)
    nominal:    (A0, B0) = argmin sum_i sum_t || x[i, t+1] - A x[i, t] - B u[i, t] ||_2^2
    bootstrap:  B resamples of the EPISODES with replacement -> (A_j, B_j), j = 1..B
    error:      Delta_A = max_j |A_j - A0|,  Delta_B = max_j |B_j - B0|   (elementwise)
    model:      x+ = A0 x + B0 u + d,   a = [x; u],   |d| <= [Delta_A Delta_B] |a|

so the learned spec has B_d = I, C_a = [I; 0], D_au = [0; I], Gamma = [Delta_A Delta_B]
(Appendix B, "Learned model for Experiment II"). The bootstrap bound is empirical: it covers the
true model error with high probability, not with certainty (Section 5.2).

Data come from the simulator a spec names (`simulator_episodes`: the built-in nonlinear
cart-pole, `cartpole_episodes`, or the user's own step), any step function (`collect_episodes`),
or a user's file (`read_trajectories`: npz or csv, format below).
Everything is validated here, once, with DataError messages that name the problem.

File formats
    npz: arrays `states` (N, T+1, n) and `inputs` (N, T, m) (a 2-D `inputs` (N, T) means m = 1).
    csv: a header `episode,t,x0,..,x{n-1},u0,..,u{m-1}`, one row per (episode, t), t = 0..T;
         the u columns of the last row of each episode (t = T) are ignored and may be empty.
"""

from __future__ import annotations

import csv
import math
import os
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from nncert_cli.errors import DataError
from nncert_cli.loop import cartpole
from nncert_cli.loop.transfer import spectral_radius
from nncert_cli.spec import loader as spec_module
from nncert_cli.spec.loader import TOP_KEYS, default_spec_path, load_spec
from nncert_cli.types import Matrix, Vector

__all__ = [
    "BOOTSTRAP",
    "CONTROLS",
    "CONTROL_SCALE",
    "EPISODES",
    "STEPS",
    "X0_RANGE",
    "learn_model",
    "read_trajectories",
    "simulator_episodes",
    "write_learned_spec",
]

EPISODES = 100  # Section 5.2: N = 100 gives a certificate close to the true model's
STEPS = 30  # Appendix B: T = 30
BOOTSTRAP = 100  # Appendix B: 100 bootstrap samples
CONTROLS = ("uniform", "gaussian")
# Defaults of the built-in cart-pole data (`cartpole_episodes` says why these values).
CONTROL_SCALE = 1.0  # random force in N: uniform in [-1, 1] N (gaussian: the standard deviation)
X0_RANGE = (0.05, 0.05, 0.01, 0.01)  # initial state uniform in [-r, r] per state (m, m/s, rad, rad/s)

PlantStep = Callable[[np.ndarray, np.ndarray], np.ndarray]  # x+ = f(x, u), no attack input


@dataclass(frozen=True)
class Trajectories:
    """N episodes: states (N, T+1, n) and inputs (N, T, m), float64, finite."""

    states: np.ndarray
    inputs: np.ndarray
    source: str  # "cartpole simulator", a file name, ...
    info: dict  # how they were generated (control, scale, x0 range, seed), for the data summary

    @property
    def episodes(self) -> int:
        return self.states.shape[0]

    @property
    def steps(self) -> int:
        return self.inputs.shape[1]

    @property
    def n(self) -> int:
        return self.states.shape[2]

    @property
    def m(self) -> int:
        return self.inputs.shape[2]


@dataclass(frozen=True)
class LearnedModel:
    """The nominal model (A0, B0) and its bootstrap error bound (Delta_A, Delta_B)."""

    A0: Matrix  # n x n
    B0: Matrix  # n x m
    Delta_A: Matrix  # n x n, >= 0
    Delta_B: Matrix  # n x m, >= 0
    residual_rms: Vector  # n: root mean square of x[t+1] - A0 x[t] - B0 u[t] per state, over all transitions
    residual_max: Vector  # n: its largest absolute value per state
    episodes: int  # N
    steps: int  # T
    bootstrap: int  # number of bootstrap resamples
    seed: int | None  # seed of the bootstrap Generator
    source: str
    info: dict

    @property
    def Gamma(self) -> Matrix:
        """n x (n + m): |d| <= Gamma |[x; u]|."""
        return np.hstack([self.Delta_A, self.Delta_B])

    @property
    def n(self) -> int:
        return self.A0.shape[0]

    @property
    def m(self) -> int:
        return self.B0.shape[1]

    @property
    def rho_A0(self) -> float:
        """Spectral radius of the learned open loop (> 1: unstable, as the cart-pole is)."""
        return spectral_radius(self.A0)


# --- data ------------------------------------------------------------------------------------


def collect_episodes(
    step: PlantStep,
    n: int,
    m: int,
    *,
    episodes: int = EPISODES,
    steps: int = STEPS,
    control: str = "uniform",
    control_scale: float = 1.0,
    x0_range: float | Sequence[float] | Vector = 0.0,
    seed: int | None = 0,
    process_noise: float = 0.0,
    source: str = "simulator",
) -> Trajectories:
    """Run `step(x, u)` (x (N, n), u (N, m) -> (N, n)) for N episodes under random control.

    Initial states are uniform in [-x0_range, x0_range] (a number or one per state); controls are
    i.i.d. uniform in [-control_scale, control_scale] or gaussian with that standard deviation;
    process_noise adds i.i.d. gaussian noise of that standard deviation to every next state.
    """
    _check_count("episodes", episodes)
    _check_count("steps", steps)
    if control not in CONTROLS:
        raise DataError(f"control: expected one of {', '.join(CONTROLS)}, got {control!r}")
    for field, value in (("control_scale", control_scale), ("process_noise", process_noise)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise DataError(f"{field}: expected a nonnegative finite number, got {value!r}")
    x0_range = np.broadcast_to(np.asarray(x0_range, dtype=np.float64), (n,))
    if not np.all(np.isfinite(x0_range)) or np.any(x0_range < 0):
        raise DataError(f"x0_range: expected nonnegative finite numbers, got {x0_range.tolist()}")
    rng = np.random.default_rng(seed)
    states = np.empty((episodes, steps + 1, n))
    states[:, 0] = rng.uniform(-1.0, 1.0, (episodes, n)) * x0_range
    if control == "uniform":
        inputs = rng.uniform(-control_scale, control_scale, (episodes, steps, m))
    else:
        inputs = rng.normal(0.0, control_scale, (episodes, steps, m))
    for t in range(steps):
        states[:, t + 1] = step(states[:, t], inputs[:, t])
        if process_noise > 0:
            states[:, t + 1] += rng.normal(0.0, process_noise, (episodes, n))
    info = {
        "control": control,
        "control_scale": float(control_scale),
        "x0_range": [float(v) for v in x0_range],
        "seed": seed,
    }
    if process_noise > 0:
        info["process_noise"] = float(process_noise)
    return validate_trajectories(states, inputs, source=source, info=info)


def cartpole_episodes(
    episodes: int = EPISODES,
    steps: int = STEPS,
    *,
    control: str = "uniform",
    control_scale: float = CONTROL_SCALE,
    x0_range: float | Sequence[float] | Vector = X0_RANGE,
    seed: int | None = 0,
    params: cartpole.CartPoleParams = cartpole.CartPoleParams(),
) -> Trajectories:
    """Episodes of the nonlinear cart-pole of Appendix B under random force (N), as Section 5.2.

    What limits the model is the pole, not the force: the upright open loop is unstable (its
    fastest mode grows 8% a step, 10x in 30 steps), so gym's reset box (+-0.05 in every state)
    alone tips the pole past 20 degrees, where sin and cos are far from linear, and the bootstrap
    Gamma is too large for any certificate. The defaults start the pole within +-0.01 (rad, rad/s)
    of upright and push with a uniform random force of +-1 N, which keeps |theta| under about
    10 degrees over T = 30 steps; the cart starts in gym's +-0.05 box, because its position and
    velocity enter the dynamics linearly (more excitation there costs no linearity and pins down
    the columns of A that multiply the cart's large excursions in the certified box).
    """

    def step(x, u):
        return cartpole.step(x, u[..., 0], params)

    return collect_episodes(
        step,
        4,
        1,
        episodes=episodes,
        steps=steps,
        control=control,
        control_scale=control_scale,
        x0_range=x0_range,
        seed=seed,
        source="cartpole simulator",
    )


def simulator_episodes(
    spec,
    episodes: int = EPISODES,
    steps: int = STEPS,
    *,
    control: str = "uniform",
    control_scale: float = CONTROL_SCALE,
    x0_range: float | Sequence[float] | Vector | None = None,
    seed: int | None = 0,
) -> Trajectories:
    """Episodes of the simulator the spec names (`simulator:`, simulator.py): the built-in
    cart-pole exactly as `cartpole_episodes`, or the user's own step x+ = f(x, u), imported and
    run here. x0_range None: the cart-pole's X0_RANGE, else the spec's initial box (0 without)."""
    from nncert_cli.loop.simulators import load_step

    if spec.simulator is None:
        raise DataError(
            f"{spec.name}: the spec names no simulator: give --data FILE, or add `simulator:` to the template"
        )
    if spec.simulator == "cartpole":
        return cartpole_episodes(
            episodes,
            steps,
            control=control,
            control_scale=control_scale,
            x0_range=X0_RANGE if x0_range is None else x0_range,
            seed=seed,
        )
    n, m = spec.plant.n, spec.plant.m
    if x0_range is None:
        initial = spec.problem.initial
        x0_range = initial.radius if initial is not None else 0.0
    step = load_step(spec.simulator, n, m)
    return collect_episodes(
        step,
        n,
        m,
        episodes=episodes,
        steps=steps,
        control=control,
        control_scale=control_scale,
        x0_range=x0_range,
        seed=seed,
        source=f"simulator {spec.simulator}",
    )


def validate_trajectories(states, inputs, *, source: str = "data", info: dict | None = None) -> Trajectories:
    """Check shapes and values: states (N, T+1, n), inputs (N, T, m) or (N, T), all finite."""
    states = _float_array(f"{source}: states", states)
    inputs = _float_array(f"{source}: inputs", inputs)
    if inputs.ndim == 2:
        inputs = inputs[..., None]
    if states.ndim != 3:
        raise DataError(f"{source}: states: expected a 3-D array (episodes, T+1, n), got shape {states.shape}")
    if inputs.ndim != 3:
        raise DataError(f"{source}: inputs: expected a 3-D array (episodes, T, m), got shape {inputs.shape}")
    N, T1, n = states.shape
    if N < 1 or T1 < 2 or n < 1:
        raise DataError(f"{source}: states: expected at least 1 episode of 2 states, got shape {states.shape}")
    if inputs.shape[:2] != (N, T1 - 1) or inputs.shape[2] < 1:
        raise DataError(
            f"{source}: inputs: expected shape ({N}, {T1 - 1}, m) to match states {states.shape}, got {inputs.shape}"
        )
    for name, arr in (("states", states), ("inputs", inputs)):
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            episode, t = int(bad[0][0]), int(bad[0][1])
            raise DataError(f"{source}: {name}: non-finite value (NaN or inf) in episode {episode} at t = {t}")
    return Trajectories(states=states, inputs=inputs, source=source, info=dict(info or {}))


def read_trajectories(path: str | Path) -> Trajectories:
    """A user's trajectories from .npz (arrays `states`, `inputs`) or .csv (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"data file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".csv":
        return _read_csv(path)
    raise DataError(f"{path.name}: unknown data format {suffix or '(no suffix)'!r} (expected .npz or .csv)")


def _read_npz(path: Path) -> Trajectories:
    if not zipfile.is_zipfile(path):  # np.load would try to unpickle anything else
        raise DataError(f"{path.name}: not a readable .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as archive:  # never unpickle user files
            missing = [k for k in ("states", "inputs") if k not in archive.files]
            if missing:
                found = ", ".join(archive.files) or "none"
                raise DataError(f"{path.name}: missing array '{missing[0]}' (found: {found})")
            states, inputs = archive["states"], archive["inputs"]
    except DataError:
        raise
    except ValueError:  # object arrays need pickle
        raise DataError(
            f"{path.name}: holds object arrays, which cannot be read without unpickling (save plain float arrays)"
        ) from None
    except Exception as exc:  # a truncated or non-zip file
        raise DataError(f"{path.name}: not a readable .npz archive ({type(exc).__name__})") from None
    return validate_trajectories(states, inputs, source=path.name)


def _read_csv(path: Path) -> Trajectories:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path.name}: cannot read the csv ({type(exc).__name__})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise DataError(f"{path.name}: the csv is empty")
    header = [c.strip() for c in rows[0]]
    xs = _numbered(header, "x")
    us = _numbered(header, "u")
    expected = ["episode", "t"] + [f"x{i}" for i in range(len(xs))] + [f"u{i}" for i in range(len(us))]
    if header != expected or not xs or not us:
        raise DataError(
            f"{path.name}: header: expected 'episode,t,x0,..,x{{n-1}},u0,..,u{{m-1}}', got {','.join(header)!r}"
        )
    n, m = len(xs), len(us)
    episodes: dict[int, list[tuple[int, list[str], int]]] = {}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(f"{path.name}: line {line}: expected {len(header)} columns, got {len(row)}")
        try:
            episode, t = int(row[0]), int(row[1])
        except ValueError:
            raise DataError(
                f"{path.name}: line {line}: episode and t must be integers, got {row[0]!r}, {row[1]!r}"
            ) from None
        episodes.setdefault(episode, []).append((t, row[2:], line))
    lengths = set()
    for episode, items in episodes.items():
        times = sorted(t for t, _, _ in items)
        if times != list(range(len(times))):
            raise DataError(
                f"{path.name}: episode {episode}: t must run 0, 1, ..., T once each "
                f"(got {len(times)} rows, t from {times[0]} to {times[-1]})"
            )
        lengths.add(len(times))
    if len(lengths) != 1:
        steps = ", ".join(str(v - 1) for v in sorted(lengths))
        raise DataError(f"{path.name}: episodes have different lengths ({steps} steps): every episode needs the same T")
    T = lengths.pop() - 1
    if T < 1:
        raise DataError(f"{path.name}: each episode needs at least two rows (t = 0 and t = 1)")
    order = sorted(episodes)
    states = np.empty((len(order), T + 1, n))
    inputs = np.empty((len(order), T, m))
    for i, episode in enumerate(order):
        for t, values, line in episodes[episode]:
            states[i, t] = [_cell(path, line, header[2 + k], v) for k, v in enumerate(values[:n])]
            if t < T:
                inputs[i, t] = [_cell(path, line, header[2 + n + k], v) for k, v in enumerate(values[n:])]
    return validate_trajectories(states, inputs, source=path.name)


def write_trajectories(traj: Trajectories, path: str | Path) -> None:
    """Write trajectories in the format `read_trajectories` reads (by suffix: .npz or .csv)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        np.savez(path, states=traj.states, inputs=traj.inputs)
        return
    n, m = traj.n, traj.m
    with path.open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(["episode", "t"] + [f"x{i}" for i in range(n)] + [f"u{i}" for i in range(m)])
        for i in range(traj.episodes):
            for t in range(traj.steps + 1):
                u = [repr(float(v)) for v in traj.inputs[i, t]] if t < traj.steps else [""] * m
                out.writerow([i, t] + [repr(float(v)) for v in traj.states[i, t]] + u)


# --- regression and bootstrap ----------------------------------------------------------------


def least_squares(traj: Trajectories, episodes: np.ndarray | None = None) -> tuple[Matrix, Matrix, Matrix]:
    """(A, B, residuals) of the regression of Appendix B over the given episodes (default: all).

    Rows are the transitions (x[t], u[t]) -> x[t+1]; an episode listed twice counts twice (the
    bootstrap). residuals: (transitions, n).
    """
    idx = np.arange(traj.episodes) if episodes is None else episodes
    n = traj.n
    Z = np.concatenate([traj.states[idx, :-1], traj.inputs[idx]], axis=2).reshape(-1, n + traj.m)
    X1 = traj.states[idx, 1:].reshape(-1, n)
    theta, *_ = np.linalg.lstsq(Z, X1, rcond=None)
    return theta[:n].T.copy(), theta[n:].T.copy(), X1 - Z @ theta


def learn_model(traj: Trajectories, *, bootstrap: int = BOOTSTRAP, seed: int | None = 0) -> LearnedModel:
    """Least squares for (A0, B0) and the bootstrap bound (Delta_A, Delta_B) over `bootstrap`
    resamples of the episodes (Appendix B), drawn with np.random.default_rng(seed)."""
    _check_count("bootstrap", bootstrap)
    n, m = traj.n, traj.m
    rank = np.linalg.matrix_rank(np.concatenate([traj.states[:, :-1], traj.inputs], axis=2).reshape(-1, n + m))
    if rank < n + m:
        raise DataError(
            f"{traj.source}: the data do not excite every state and input: the regressors [x; u] "
            f"have rank {rank} < {n + m}, so (A, B) is not determined (more episodes or richer control)"
        )
    A0, B0, residuals = least_squares(traj)
    rng = np.random.default_rng(seed)
    Delta_A, Delta_B = np.zeros_like(A0), np.zeros_like(B0)
    for _ in range(bootstrap):
        A_j, B_j, _ = least_squares(traj, rng.integers(0, traj.episodes, traj.episodes))
        Delta_A = np.maximum(Delta_A, np.abs(A_j - A0))
        Delta_B = np.maximum(Delta_B, np.abs(B_j - B0))
    return LearnedModel(
        A0=A0,
        B0=B0,
        Delta_A=Delta_A,
        Delta_B=Delta_B,
        residual_rms=np.sqrt(np.mean(residuals**2, axis=0)),
        residual_max=np.abs(residuals).max(axis=0),
        episodes=traj.episodes,
        steps=traj.steps,
        bootstrap=bootstrap,
        seed=seed,
        source=traj.source,
        info=traj.info,
    )


# --- the learned spec ------------------------------------------------------------------------

# What a learned spec takes from its template: everything but the dynamics and their uncertainty.
_COPIED = ("units", "limits", "attack", "initial", "watch", "simulator", "certify")
_COPIED_PLANT = ("state_names", "C", "D_w", "B_w")
_PLANT_ORDER = ("state_names", "A", "B", "B_w", "B_d", "C", "D_w", "C_a", "D_au")


def learned_spec_dict(
    model: LearnedModel, out_dir: str | Path, template: str | Path | None = None, name: str | None = None
) -> dict:
    """The spec (as parsed YAML) of the learned model, for a file written into out_dir.

    plant: A0, B0, B_d = I, C_a = [I; 0], D_au = [0; I]; uncertainty: Gamma = [Delta_A Delta_B];
    units, limits, attack, initial, watch, simulator, certify, the policy and the plant's state_names,
    C, D_w, B_w come from the template spec (default: the shipped cart-pole spec). The policy
    path is rewritten to resolve from out_dir. The data summary goes under `data`.
    """
    template = Path(template) if template is not None else default_spec_path()
    checked = load_spec(template)  # a template must itself be a valid spec (policy included)
    raw = _template_dict(template)
    if (checked.plant.n, checked.plant.m) != (model.n, model.m):
        raise DataError(
            f"the data have n = {model.n} states and m = {model.m} inputs, the template "
            f"{template.name} has n = {checked.plant.n}, m = {checked.plant.m}"
        )
    n, m = model.n, model.m
    plant = {k: raw["plant"][k] for k in _COPIED_PLANT if k in raw["plant"]}
    for k in ("C", "D_w", "B_w"):
        # Matrices read from files, and B_w of a continuous-time template (discretised on load),
        # are written out as the numbers the template's certificate used.
        if k in plant and (isinstance(plant[k], dict) or (k == "B_w" and checked.continuous is not None)):
            plant[k] = _rows(getattr(checked.plant, k))
    plant.update(
        {
            "A": _rows(model.A0),
            "B": _rows(model.B0),
            "B_d": _rows(np.eye(n)),
            "C_a": _rows(np.vstack([np.eye(n), np.zeros((m, n))])),
            "D_au": _rows(np.vstack([np.zeros((n, m)), np.eye(m)])),
        }
    )
    plant = {k: plant[k] for k in _PLANT_ORDER if k in plant}
    policy = dict(raw["policy"])
    policy["file"] = policy_path_for(checked.policy_file, out_dir)
    vn = policy.get("vec_normalize")
    if isinstance(vn, dict) and isinstance(vn.get("file"), str):  # resolves from the spec too
        vn_file = Path(template).parent / vn["file"]
        policy["vec_normalize"] = {**vn, "file": policy_path_for(vn_file, out_dir)}
    doc = {"nncert": 1, "name": name or f"{checked.name}-learned-N{model.episodes}"}
    for key in _COPIED:
        if key in raw:
            doc[key] = raw[key]
    doc["plant"] = plant
    doc["uncertainty"] = {"Gamma": _rows(model.Gamma)}
    doc["policy"] = policy
    if checked.simulator is not None and checked.simulator.rpartition(":")[0].endswith(".py"):
        # A simulator file resolves from the spec that names it: rewrite it like the policy path.
        file, _, function = checked.simulator.rpartition(":")
        doc["simulator"] = f"{policy_path_for(Path(file), out_dir)}:{function}"
    doc["data"] = data_summary(model, template)
    # Order as in docs/spec.md, so the file reads like a hand-written spec.
    return {k: doc[k] for k in TOP_KEYS if k in doc}


def write_learned_spec(
    model: LearnedModel, path: str | Path, template: str | Path | None = None, name: str | None = None
) -> dict:
    """Write the learned spec as YAML (loadable by every command); return its dict."""
    path = Path(path)
    doc = learned_spec_dict(model, path.parent, template, name)
    header = (
        f"# Learned by `nncert learn` from {model.source}: N = {model.episodes} episodes of T = {model.steps}"
        f" steps,\n# least squares for (A, B), {model.bootstrap} bootstrap resamples of the episodes for"
        " Gamma = [Delta_A Delta_B]\n# (Appendix B of the paper): x+ = A x + B u + d, |d| <= Gamma |[x; u]|.\n"
    )
    text = header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=1000)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise DataError(f"cannot write the learned spec {path} ({exc.strerror or exc})") from None
    return doc


def data_summary(model: LearnedModel, template: Path | None = None) -> dict:
    """The `data` mapping of a learned spec: informative, not used by the certificate."""
    doc = {
        "source": model.source,
        "episodes": model.episodes,
        "steps": model.steps,
        "transitions": model.episodes * model.steps,
        "bootstrap": model.bootstrap,
        "seed": model.seed,
    }
    doc.update({k: v for k, v in model.info.items() if k != "seed"})
    if "seed" in model.info and model.info["seed"] != model.seed:
        doc["data_seed"] = model.info["seed"]
    doc.update(
        {
            "residual_rms": [float(v) for v in model.residual_rms],
            "residual_max": [float(v) for v in model.residual_max],
            "max_Delta_A": float(model.Delta_A.max()),
            "max_Delta_B": float(model.Delta_B.max()),
            "rho_A0": model.rho_A0,
        }
    )
    if template is not None:
        doc["template"] = str(template)
    return doc


def policy_path_for(policy_file: Path, out_dir: str | Path) -> str:
    """The policy path as written into a spec in out_dir: relative when the two share a folder
    below the filesystem root (so a project can move as a whole), else absolute."""
    target = Path(os.path.abspath(policy_file))
    base = Path(os.path.abspath(out_dir))
    try:
        common = Path(os.path.commonpath([target, base]))
        if common != Path(common.anchor):
            return Path(os.path.relpath(target, base)).as_posix()
    except ValueError:  # different drives (Windows)
        pass
    return target.as_posix()


def _template_dict(path: Path) -> dict:
    # Parsed exactly as load_spec parses it, so the copied sections keep their types.
    return spec_module.read_spec_yaml(path)


def _rows(M: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.atleast_2d(M)]


def _float_array(field: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{field}: expected numbers") from None
    return arr


def _numbered(header: list[str], prefix: str) -> list[str]:
    return [c for c in header if len(c) > 1 and c[0] == prefix and c[1:].isdigit()]


def _cell(path: Path, line: int, column: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise DataError(f"{path.name}: line {line}, column {column}: expected a number, got {text!r}") from None


def _check_count(field: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise DataError(f"{field}: expected a positive integer, got {value!r}")
