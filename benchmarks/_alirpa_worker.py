"""auto_LiRPA's CROWN on the networks and boxes of bench_crown.py, for its comparison column.

    PYTHON_WITH_AUTO_LIRPA benchmarks/_alirpa_worker.py CASES.npz OUT.npz REPEAT

Run by bench_crown.py with an interpreter where auto_LiRPA imports (not a dependency of nncert).
CASES.npz holds, per case i, the layers W{i}_{k}, b{i}_{k} and the boxes center{i}, radius{i};
OUT.npz gets lower{i}, upper{i} (B, m), seconds{i} and fastest{i} (the median and the least
over REPEAT calls of compute_bounds(method="CROWN"), after one untimed call). float64, one torch thread, no autograd.
"""

from __future__ import annotations

import statistics
import sys
import time
import warnings

import numpy as np


def main(cases_path: str, out_path: str, repeat: int) -> None:
    warnings.filterwarnings("ignore")
    import torch
    from auto_LiRPA import BoundedModule, BoundedTensor, PerturbationLpNorm

    torch.set_num_threads(1)
    data = np.load(cases_path)
    out = {}
    i = 0
    while f"center{i}" in data:
        mods = []
        k = 0
        while f"W{i}_{k}" in data:
            W, b = data[f"W{i}_{k}"], data[f"b{i}_{k}"]
            lin = torch.nn.Linear(W.shape[1], W.shape[0]).double()
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(W))
                lin.bias.copy_(torch.from_numpy(b))
            lin.requires_grad_(False)
            mods += [lin, torch.nn.ReLU()]
            k += 1
        net = torch.nn.Sequential(*mods[:-1]).double()
        c, r = torch.from_numpy(data[f"center{i}"]), torch.from_numpy(data[f"radius{i}"])
        model = BoundedModule(net, torch.zeros_like(c), device="cpu")
        x = BoundedTensor(c, PerturbationLpNorm(norm=np.inf, x_L=c - r, x_U=c + r))
        times = []
        with torch.no_grad():
            model.compute_bounds(x=(x,), method="CROWN")
            for _ in range(repeat):
                t = time.perf_counter()
                lb, ub = model.compute_bounds(x=(x,), method="CROWN")
                times.append(time.perf_counter() - t)
        out[f"lower{i}"], out[f"upper{i}"] = lb.numpy(), ub.numpy()
        out[f"seconds{i}"] = np.array(statistics.median(times))
        out[f"fastest{i}"] = np.array(min(times))
        i += 1
    np.savez(out_path, **out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))
