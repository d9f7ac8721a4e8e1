"""Benchmark: CROWN over one input box at widths 16-1024 (growth in width and depth).

    python benchmarks/bench_crown.py [--tree OLD --tree NEW] [--repeat 5]

Issue 15 asks CROWN at widths 256-1024 to be at least 5x auto_LiRPA on the same bounds. auto_LiRPA
is not installable beside this project's numpy 2 / torch 2.13 (PyPI has 0.3, which imports
numpy.lib.arraysetops and torch.onnx internals that no longer exist), so this compares trees of
nncert only. Random ReLU networks (weights N(0, 1/fan_in), biases 0.1 N(0, 1)), box radius 0.1
around 0, float64; rows: median seconds and the sum of the output upper bounds (same bounds).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import compare, median_s  # noqa: E402

CASES = ((4, 16, 2), (50, 256, 3), (50, 512, 3), (50, 1024, 2))


def measure() -> list[tuple[str, float, str]]:
    from nncert_cli.bounds import crown
    from nncert_cli.policy import make_policy

    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 5
    rows = []
    for p, width, depth in CASES:
        rng = np.random.default_rng(0)
        sizes = [p] + [width] * depth + [1]
        layers = [
            (rng.normal(size=(b, a)) / np.sqrt(a), rng.normal(size=b) * 0.1) for a, b in zip(sizes[:-1], sizes[1:])
        ]
        policy = make_policy(layers)
        net = getattr(policy, "network", None) or policy.relaxable_layers
        c, r = np.zeros((1, p)), np.full((1, p), 0.1)
        sec, lb = median_s(lambda: crown(net, c, r), repeat)
        rows.append((f"crown {p}-{width}x{depth}: seconds", sec, "s"))
        rows.append((f"crown {p}-{width}x{depth}: sum of upper bounds", float(lb.upper.sum()), "bound"))
    return rows


if __name__ == "__main__":
    compare(__file__, sys.argv[1:], measure)
