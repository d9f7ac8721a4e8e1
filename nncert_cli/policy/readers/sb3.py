"""stable-baselines3 checkpoints (.zip): the deterministic actor, read without unpickling code.

An SB3 zip holds `policy.pth` (a torch state dict, loaded with weights_only=True) and `data`, a
JSON document whose entries carry readable copies of what SB3 also pickles: policy_kwargs
(net_arch, activation_fn), the action and observation spaces (low, high, shape). The policy
class is named inside a pickle, which is read as opcodes (pickletools), never run. What
`predict(obs, deterministic=True)` computes, per policy class:

  ActorCriticPolicy (PPO, A2C):  clip(action_net(policy_net(obs)), low, high)  (the mean action)
    with gSDE and squash_output: low + (high - low) (tanh(action_net(policy_net(obs))) + 1) / 2
  SACPolicy:                     low + (high - low) (tanh(mu(latent_pi(obs))) + 1) / 2
    with gSDE: mu is followed by Hardtanh(-clip_mean, clip_mean) before the tanh
  TD3Policy (TD3, DDPG):         low + (high - low) (mu(obs) + 1) / 2, mu ending in tanh

Each becomes a PolicyFile: the rescaling is one more affine layer (policy_fold.rescale, exact
for the usual boxes, else with its rounding bounded), a Hardtanh two ReLU layers, the PPO clip
its `clip`. Anything else (another policy class, a non-Box space, an activation nncert does not
relax, an unknown policy_kwargs entry) is refused, naming what was found.
"""

from __future__ import annotations

import base64
import binascii
import json
import pickletools
import re
import zipfile
from pathlib import Path

import numpy as np

from nncert_cli.errors import PolicyError
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.activations import Activation
from nncert_cli.policy.readers.contents import PolicyFile

# activation_fn as SB3 writes it: "<class 'torch.nn.modules.activation.ReLU'>". SB3 builds it
# with no arguments, so LeakyReLU has torch's default negative_slope, 0.01.
_ACTIVATIONS = {
    "torch.nn.modules.activation.ReLU": Activation("relu"),
    "torch.nn.modules.activation.Tanh": Activation("tanh"),
    "torch.nn.modules.activation.Sigmoid": Activation("sigmoid"),
    "torch.nn.modules.activation.LeakyReLU": Activation("leaky_relu", 0.01),
    "torch.nn.modules.linear.Identity": Activation("identity"),
}
# The policy classes nncert reads, with the activation each uses when policy_kwargs names none.
_CLASSES = {
    "stable_baselines3.common.policies.ActorCriticPolicy": ("PPO / A2C", "tanh"),
    "stable_baselines3.sac.policies.SACPolicy": ("SAC", "relu"),
    "stable_baselines3.td3.policies.TD3Policy": ("TD3 / DDPG", "relu"),
}
# policy_kwargs entries that leave the deterministic actor as described above.
_HARMLESS_KWARGS = {
    "net_arch", "activation_fn", "log_std_init", "ortho_init", "n_critics", "share_features_extractor",
    "optimizer_class", "optimizer_kwargs", "normalize_images", "full_std", "use_expln", "squash_output", "use_sde",
    "clip_mean",
}  # fmt: skip
# SACPolicy's clip_mean when policy_kwargs names none (its signature's default since SB3 0.x): with
# gSDE the mean is nn.Sequential(Linear, Hardtanh(-clip_mean, clip_mean)), saved as 'actor.mu.0.*'.
SAC_CLIP_MEAN = 2.0
_BOX = re.compile(r"^<class '(gymnasium|gym)\.spaces\.box\.Box'>$")


def read_sb3(path: Path, zf: zipfile.ZipFile, load_state) -> PolicyFile:
    """The deterministic actor of the SB3 checkpoint `zf` (at `path`) as a PolicyFile.

    load_state(raw bytes) -> dict of tensors: the weights_only torch loader of policy_io.
    """
    names = zf.namelist()
    if "policy.pth" not in names:
        raise PolicyError(f"{path}: SB3 checkpoint without policy.pth (nothing to certify)")
    try:
        data = json.loads(zf.read("data"))
    except (KeyError, ValueError):
        raise PolicyError(f"{path}: SB3 checkpoint without a readable 'data' entry") from None
    if not isinstance(data, dict):
        raise PolicyError(f"{path}: SB3 checkpoint whose 'data' entry is not a JSON object")
    cls = _policy_class(path, data)
    algo, default_act = _CLASSES[cls]
    kwargs = _policy_kwargs(path, data)
    activation = _activation(path, kwargs, default_act)
    low, high = _action_box(path, data)
    _check_observation(path, data)
    state = load_state(zf.read("policy.pth"))
    from nncert_cli.policy.readers.state_dict import sequential_layers, to_layer

    def part(prefix: str) -> dict:
        return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}

    kind = f"SB3 {algo} zip"
    bounded = bool(np.all(np.isfinite(low)) and np.all(np.isfinite(high)))
    use_sde = data.get("use_sde") is True or kwargs.get("use_sde") == "True"
    if algo == "PPO / A2C":
        hidden = part("mlp_extractor.policy_net.")
        head = part("action_net.")
        if not head:
            raise PolicyError(f"{path}: no 'action_net' tensors in policy.pth (not an SB3 actor-critic checkpoint)")
        layers = (sequential_layers(hidden, path) if hidden else []) + [to_layer(head, "action_net", path)]
        acts = (activation,) * (len(layers) - 1)
        if kwargs.get("squash_output") == "True":
            # gSDE's mode is tanh(mean) (TanhBijector), and predict() unscales it to the action space.
            if not use_sde:
                raise PolicyError(f"{path}: the SB3 policy has squash_output=True without gSDE (SB3 refuses it too)")
            if not bounded:
                raise PolicyError(f"{path}: the SB3 action space is unbounded, but the policy squashes to it")
            return _squashed(layers, acts, low, high, kind)
        clip = None
        if bounded:
            clip = (low, high)  # predict() clips the mean action to the action space
        elif np.any(np.isfinite(low)) or np.any(np.isfinite(high)):
            raise PolicyError(f"{path}: the SB3 action space is bounded on some components only: not supported")
        return PolicyFile(tuple(layers), acts, clip, kind)

    if not bounded:
        raise PolicyError(f"{path}: the SB3 {algo} action space is unbounded, but its policy rescales to it")
    if algo == "SAC":
        hidden = part("actor.latent_pi.")
        head = part("actor.mu.")
        if not head:
            raise PolicyError(f"{path}: no 'actor.mu' tensors in policy.pth (not an SB3 SAC checkpoint)")
        layers = sequential_layers(hidden, path) if hidden else []
        acts = (activation,) * len(layers)
        clipped = "0.weight" in head  # gSDE with clip_mean > 0: nn.Sequential(Linear, Hardtanh)
        if clipped != (use_sde and _clip_mean(path, kwargs) > 0):
            raise PolicyError(
                f"{path}: the SB3 SAC actor's mean {'is' if clipped else 'is not'} clipped (actor.mu), which "
                f"its use_sde / clip_mean settings do not explain: not supported"
            )
        if clipped:
            mu = {k[2:]: v for k, v in head.items() if k.startswith("0.")}
            if set(head) != {"0.weight", "0.bias"}:
                raise PolicyError(f"{path}: unexpected tensors in the SB3 SAC actor.mu: {sorted(head)}")
            return _squashed(layers, acts, low, high, kind, mu=to_layer(mu, "actor.mu.0", path),
                             clip_mean=_clip_mean(path, kwargs))  # fmt: skip
        layers.append(to_layer(head, "actor.mu", path))
        return _squashed(layers, acts, low, high, kind)
    if use_sde:
        raise PolicyError(f"{path}: the SB3 {algo} policy records use_sde, which TD3 / DDPG do not have")
    mu = part("actor.mu.")
    if not mu:
        raise PolicyError(f"{path}: no 'actor.mu' tensors in policy.pth (not an SB3 TD3 checkpoint)")
    layers = sequential_layers(mu, path)
    # The final tanh (TD3's last module), then unscale_action as an affine layer.
    acts = (activation,) * (len(layers) - 1) + (Activation("tanh"),)
    rescale = policy_fold.rescale(low, high)
    (layer, err) = rescale.as_layer()
    errors = [policy_fold.exact(L) for L in layers] + [err]
    return PolicyFile(tuple([*layers, layer]), acts, None, kind, coefficient_error=_or_none(errors))


def _clip_mean(path: Path, kwargs: dict[str, str]) -> float:
    text = kwargs.get("clip_mean")
    if text is None:
        return SAC_CLIP_MEAN
    try:
        value = float(text)
    except ValueError:
        raise PolicyError(f"{path}: the SB3 SAC clip_mean {text!r:.30} is not a number") from None
    if not np.isfinite(value) or value < 0:
        raise PolicyError(f"{path}: the SB3 SAC clip_mean {text!r:.30} is not a number >= 0")
    return value


def _squashed(layers, acts, low, high, kind: str, *, mu=None, clip_mean: float = 0.0) -> PolicyFile:
    """low + (high - low) (tanh(v) + 1) / 2 with v the last layer's output, or, with `mu` and
    clip_mean c, v = Hardtanh(mu(h), -c, c) = -c + relu(z + c) - relu(z - c), two exact layers."""
    layers = list(layers)
    errors = [policy_fold.exact(L) for L in layers]
    acts = tuple(acts)
    if mu is not None:
        W, b = mu
        m, c = W.shape[0], float(clip_mean)
        shifted = np.concatenate([b + c, b - c])  # one rounding each (b + c is exact for most b)
        layers.append((np.vstack([W, W]), shifted))
        errors.append((0.0, 2.0 * policy_fold.U * np.abs(shifted) * (1.0 + 8.0 * policy_fold.U)))
        eye = np.eye(m)
        layers.append((np.hstack([eye, -eye]), np.full(m, -c)))
        errors.append(policy_fold.exact(layers[-1]))
        acts = (*acts, Activation("relu"))
    acts = (*acts, Activation("tanh"))
    layer, err = policy_fold.rescale(low, high).as_layer()
    return PolicyFile(tuple([*layers, layer]), acts, None, kind, coefficient_error=_or_none([*errors, err]))


def _or_none(errors):
    """The coefficient errors, or None when every layer is exact (results as before)."""
    if all(rel == 0 and not np.any(bias) for rel, bias in errors):
        return None
    return tuple(errors)


def _policy_class(path: Path, data: dict) -> str:
    entry = data.get("policy_class")
    if not isinstance(entry, dict) or not isinstance(entry.get(":serialized:"), str):
        raise PolicyError(f"{path}: SB3 checkpoint without a readable policy_class in 'data'")
    name = _pickled_global(entry[":serialized:"])
    if name is None:
        raise PolicyError(f"{path}: SB3 checkpoint whose policy_class cannot be read")
    if name not in _CLASSES:
        known = ", ".join(c.rsplit(".", 1)[1] for c in _CLASSES)
        raise PolicyError(f"{path}: the SB3 policy class is {name}; nncert reads {known} (MLP policies on Box spaces)")
    return name


def _pickled_global(b64: str) -> str | None:
    """module.name of the one class a pickle refers to, from its opcodes (nothing is executed)."""
    try:
        raw = base64.b64decode(b64, validate=True)
        strings: list[str]
        strings, found = [], None
        for op, arg, _ in pickletools.genops(raw):
            if op.name in ("GLOBAL", "INST"):
                found = str(arg).replace(" ", ".")
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                found = f"{strings[-2]}.{strings[-1]}"
            elif isinstance(arg, str):
                strings.append(arg)
        return found
    except (binascii.Error, ValueError, EOFError, KeyError, IndexError, TypeError):  # malformed opcodes
        return None


def _policy_kwargs(path: Path, data: dict) -> dict[str, str]:
    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict):
        raise PolicyError(f"{path}: SB3 'data' has a policy_kwargs that is not a mapping")
    readable = {k: v for k, v in kwargs.items() if k not in (":type:", ":serialized:")}
    unknown = sorted(k for k in readable if k not in _HARMLESS_KWARGS)
    if unknown:
        raise PolicyError(
            f"{path}: the SB3 policy_kwargs has {unknown[0]!r}, which nncert does not read (not supported)"
        )
    return {k: str(v) for k, v in readable.items()}


def _activation(path: Path, kwargs: dict[str, str], default: str) -> Activation:
    text = kwargs.get("activation_fn")
    if text is None:
        return Activation(default)  # the policy class's own default (SB3's documented choice)
    match = re.fullmatch(r"<class '([\w.]+)'>", text)
    name = match[1] if match else text
    if name not in _ACTIVATIONS:
        short = name.rsplit(".", 1)[-1]
        raise PolicyError(
            f"{path}: the SB3 policy uses activation {short}; nncert relaxes ReLU, Tanh, Sigmoid, LeakyReLU, Identity"
        )
    return _ACTIVATIONS[name]


def _action_box(path: Path, data: dict) -> tuple[np.ndarray, np.ndarray]:
    space = data.get("action_space")
    if not isinstance(space, dict):
        raise PolicyError(f"{path}: SB3 checkpoint without a readable action_space in 'data'")
    kind = str(space.get(":type:", ""))
    if not _BOX.match(kind):
        found = re.sub(r"^<class '([\w.]+)'>$", r"\1", kind) or "unknown"
        raise PolicyError(f"{path}: the SB3 action space is {found}; nncert certifies continuous (Box) actions")
    low, high = _array(path, space.get("low"), "action_space.low"), _array(path, space.get("high"), "action_space.high")
    if low.shape != high.shape or np.any(low > high):
        raise PolicyError(f"{path}: the SB3 action space has inconsistent low / high")
    return low, high


def _check_observation(path: Path, data: dict) -> None:
    space = data.get("observation_space")
    if not isinstance(space, dict):
        return  # the layer chain checks the input size against the spec anyway
    kind = str(space.get(":type:", ""))
    if not _BOX.match(kind):
        found = re.sub(r"^<class '([\w.]+)'>$", r"\1", kind) or "unknown"
        raise PolicyError(f"{path}: the SB3 observation space is {found}; nncert reads flat Box observations")
    shape = str(space.get("_shape", ""))
    if not re.fullmatch(r"\[\d+\]", shape.replace(" ", "")):
        raise PolicyError(f"{path}: the SB3 observation space has shape {shape}; nncert reads flat (1-D) observations")


def _array(path: Path, text, field: str) -> np.ndarray:
    """A float32 numpy repr such as '[-1. -2.5]' or '[-inf]' as float64 (exactly the float32s)."""
    if not isinstance(text, str) or "..." in text:
        raise PolicyError(f"{path}: SB3 {field} is not readable")
    tokens = text.strip().strip("[]").split()
    try:
        values = np.array([np.float32(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise PolicyError(f"{path}: SB3 {field} is not readable ({text:.40})") from None
    if values.size == 0 or np.any(np.isnan(values)):
        raise PolicyError(f"{path}: SB3 {field} is not readable ({text:.40})")
    return values
