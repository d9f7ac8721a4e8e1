"""What a policy file says: its affine layers, the activations it records, and its output map.

Each reader (files.py: torch state dicts and checkpoints, safetensors and TorchScript refusals;
sb3.py: stable-baselines3 zips; onnx_graph.py: ONNX graphs) returns a PolicyFile. A file that does not
record its activations (a state dict, a safetensors file) leaves `activations` None, and the spec
must declare them: nncert never assumes one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from nncert_cli.errors import PolicyError
from nncert_cli.policy import folds as policy_fold
from nncert_cli.policy.activations import Activation
from nncert_cli.policy.folds import Inexact
from nncert_cli.policy.network import Layer
from nncert_cli.types import Vector

__all__ = ["PolicyFile", "check_chain"]


@dataclass(frozen=True)
class PolicyFile:
    """The network read from a policy file, in its own output units.

    layers: (W, b) float64, in the order they apply.
    activations: one per hidden layer, or None when the file does not record them.
    clip: (lo, hi) the file's own saturation of the network output (an SB3 PPO policy clips its
        mean action to the action space), or None.
    kind: a short description for messages ('torch state dict', 'SB3 PPO zip', ...).
    coefficient_error: per layer (rel, bias), how far the float64 layers may be from the exact
        network the file describes (policy/folds.py: a BatchNorm or a rescaling folded in), or
        None when every layer is read exactly.
    input_offset: o, subtracted from the input before the first layer (an ONNX graph that starts
        with `Sub` of a constant, as MATLAB writes a mean): the network is layers(y - o). Kept
        apart so that make_policy folds it exactly as it folds the spec's `policy.input.offset`
        (the same network as a state dict with that offset certifies byte for byte the same).
    """

    layers: tuple[Layer, ...]
    activations: tuple[Activation, ...] | None
    clip: tuple[Vector, Vector] | None = None
    kind: str = "torch state dict"
    coefficient_error: tuple[Inexact, ...] | None = None
    batchnorm: tuple[str, ...] = ()  # the BatchNorm layers folded in, by name (for messages)
    input_offset: Vector | None = None

    @property
    def n_hidden(self) -> int:
        return len(self.layers) - 1

    def folded(self) -> PolicyFile:
        """The same network with input_offset folded into its first layer (policy_fold.before,
        its rounding bounded), for a spec whose own `policy.input` map applies before it."""
        if self.input_offset is None:
            return self
        (W, b), rest = self.layers[0], self.layers[1:]
        errors = self.coefficient_error or tuple(policy_fold.exact(layer) for layer in self.layers)
        first, err = policy_fold.before(policy_fold.shift_by(-self.input_offset), (W, b), errors[0])
        return replace(self, layers=(first, *rest), coefficient_error=(err, *errors[1:]), input_offset=None)


def check_chain(layers: list[Layer] | tuple[Layer, ...], path: Path, n_in: int, n_out: int) -> None:
    """Raise PolicyError unless the layers take n_in inputs, chain, and give n_out outputs."""
    if layers[0][0].shape[1] != n_in:
        raise PolicyError(
            f"{path}: the first layer takes {layers[0][0].shape[1]} inputs, the spec's measurement y has {n_in}"
        )
    for k in range(1, len(layers)):
        takes, gives = layers[k][0].shape[1], layers[k - 1][0].shape[0]
        if takes != gives:
            raise PolicyError(f"{path}: layer {k} takes {takes} inputs but layer {k - 1} gives {gives}")
    if layers[-1][0].shape[0] != n_out:
        raise PolicyError(
            f"{path}: the last layer gives {layers[-1][0].shape[0]} outputs, the spec's control u has {n_out}"
        )
