"""Every shipped spec through every command, as JSON: run it on two trees and diff the folders.

    python benchmarks/compare_results.py --tree /tmp/before --out /tmp/out-before
    python benchmarks/compare_results.py --tree . --out /tmp/out-after
    diff -r /tmp/out-before /tmp/out-after     # a move must leave this empty

Each command runs in a subprocess with the tree first on sys.path, one BLAS thread, so the two
trees see the same numbers bit for bit (a move changes no arithmetic).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

COMMANDS = {
    "certify-alg1": ["certify", "--method", "alg1", "--json"],
    "certify-support": ["certify", "--method", "support", "--json"],
    "certify-tight": ["certify", "--method", "tight", "--json"],
    "certify-lemma1": ["certify", "--method", "lemma1", "--json"],
    "attack": ["attack", "--json"],
    "montecarlo": ["montecarlo", "--json", "--steps", "2000"],
    "bisect": ["bisect", "--json", "--method", "alg1,support"],
}


def run(tree: Path, out: Path, specs: list[Path]) -> None:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    out.mkdir(parents=True, exist_ok=True)
    for spec in specs:
        for name, args in COMMANDS.items():
            cmd = [sys.executable, "-m", "nncert_cli", args[0], str(spec), *args[1:]]
            done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
            (out / f"{spec.stem}.{name}.json").write_text(f"exit {done.returncode}\n{done.stdout}")
            print(spec.stem, name, done.returncode, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, required=True, help="the source tree to run")
    parser.add_argument("--out", type=Path, required=True, help="folder for one JSON file per spec and command")
    parser.add_argument("--spec", type=Path, action="append", help="specs to run (default: the tree's specs/*.yaml)")
    args = parser.parse_args()
    specs = [p.resolve() for p in (args.spec or sorted((args.tree / "specs").glob("*.yaml")))]
    run(args.tree.resolve(), args.out, specs)


if __name__ == "__main__":
    main()
