"""Benchmark: start-up of the command line (wall time of whole processes, medians).

    python benchmarks/bench_startup.py [--repeat 7] [--tree OLD --tree NEW]

Targets (issue 15): `nncert --help` under 0.3 s; `certify` of a safetensors policy under 0.6 s;
torch imported only to run torch (a .pt policy is read from its zip without it); scipy.optimize
only by the K search. Rows: `--help`, `certify` of the shipped cart-pole (a .pt policy), the same
certificate with the policy's weights in a .safetensors file (no torch), and the
import of the CLI with which heavy modules it loaded. A row a tree cannot run (no safetensors
reader) reads nan.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _compare import NEUTRAL_CWD, compare, env_for, median_s  # noqa: E402


def _wall(cmd: list[str], repeat: int) -> float:
    env = env_for(None)
    if subprocess.run(cmd, env=env, capture_output=True, check=False, cwd=NEUTRAL_CWD).returncode not in (0, 1):
        return float("nan")  # the command is refused by this tree (exit 2) or failed
    return median_s(lambda: subprocess.run(cmd, env=env, capture_output=True, check=False, cwd=NEUTRAL_CWD), repeat)[0]


def _safetensors_spec() -> str:
    """specs/cartpole.yaml with its policy's weights re-saved as .safetensors (same values)."""
    import tempfile

    import torch
    from safetensors.numpy import save_file

    root = Path(__file__).resolve().parents[1]
    state = torch.load(root / "nncert_cli/data/cartpole_policy.pt", weights_only=True)
    folder = Path(tempfile.mkdtemp())
    save_file({k: v.numpy() for k, v in state.items()}, str(folder / "policy.safetensors"))
    text = (root / "specs/cartpole.yaml").read_text()
    text = text.replace("file: ../nncert_cli/data/cartpole_policy.pt", "file: policy.safetensors")
    (folder / "cartpole.yaml").write_text(text)
    return str(folder / "cartpole.yaml")


def measure() -> list[tuple[str, float, str]]:
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 7
    py = sys.executable
    spec = _safetensors_spec()
    rows = [
        ("nncert --help", _wall([py, "-m", "nncert_cli", "--help"], repeat), "s"),
        ("nncert certify (shipped cart-pole, .pt policy)", _wall([py, "-m", "nncert_cli", "certify"], repeat), "s"),
        (
            "nncert certify (the same, .safetensors policy)",
            _wall([py, "-m", "nncert_cli", "certify", spec], repeat),
            "s",
        ),
    ]
    code = (
        "import sys; sys.argv=['nncert','--help']\nfrom nncert_cli.cli.main import main\n"
        "try:\n main()\nexcept SystemExit:\n pass\n"
        "print('MODULES', *(m for m in ('torch','scipy.optimize','scipy.linalg','matplotlib') if m in sys.modules))"
    )
    out = subprocess.run([py, "-c", code], env=env_for(None), capture_output=True, text=True, cwd=NEUTRAL_CWD)
    heavy = [ln for ln in out.stdout.splitlines() if ln.startswith("MODULES")][-1].split()[1:]
    rows.append(("heavy modules loaded by --help (count)", float(len(heavy)), " ".join(heavy) or "none"))
    rows.append(("read a spec YAML with two 100 x 100 matrices", _yaml_read(repeat), "s"))
    return rows


def _yaml_read(repeat: int) -> float:
    import tempfile

    import numpy as np

    from nncert_cli.spec.loader import read_spec_yaml

    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(100, 100)), rng.normal(size=(100, 100))
    text = "plant:\n  A:\n" + "".join(f"    - [{', '.join(map(repr, r))}]\n" for r in A.tolist())
    text += "  C:\n" + "".join(f"    - [{', '.join(map(repr, r))}]\n" for r in B.tolist())
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        f.write(text)
    raw = read_spec_yaml(f.name)
    assert np.array_equal(np.array(raw["plant"]["A"]), A)  # read back exactly
    return median_s(lambda: read_spec_yaml(f.name), repeat)[0]


if __name__ == "__main__":
    compare(__file__, sys.argv[1:], measure)
