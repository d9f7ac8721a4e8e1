"""A batch worker killed from outside (SIGKILL, as the out-of-memory killer does): exit code 4,
one `Error:` line on stderr and never a traceback, whenever the kill comes; the answers before
it are kept, and a rerun with the same --results file finishes the batch without duplicates."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nncert_cli.cli.exits import EXIT_FAULT
from nncert_cli.spec.loader import default_spec_path
from tests.test_batch import perturbed_policies

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the workers under /proc"),
]

REPO = Path(__file__).resolve().parents[1]
COUNT = 8


def workers_of(pid: int) -> list[int]:
    """The pool's worker processes: the children of `pid` other than multiprocessing's trackers."""
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    out = []
    for child in map(int, children):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"resource_tracker" not in cmdline:
            out.append(child)
    return out


def batch(folder: Path, results: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "nncert_cli", "batch", str(folder), "--spec", str(default_spec_path())]
    args += ["--method", "support", "--workers", "2", "--results", str(results), "--json"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("killed") / "checkpoints"
    perturbed_policies(path, COUNT)
    return path


@pytest.mark.parametrize("delay", [0.0, 0.0, 0.01, 0.05, 0.2, 0.6])
def test_a_killed_worker_is_a_fault_of_its_own_and_a_rerun_resumes(folder, tmp_path, delay):
    results = tmp_path / "r.jsonl"
    proc = batch(folder, results)
    deadline = time.monotonic() + 60
    while not workers_of(proc.pid) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.002)
    time.sleep(delay)
    victims = workers_of(proc.pid)
    assert victims, "the batch ended before a worker could be killed: give it more entries"
    os.kill(victims[0], signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_FAULT, (proc.returncode, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: batch: a worker process ended abruptly"), err
    assert "Traceback" not in err
    kept = [json.loads(line)["key"] for line in out.splitlines()]
    assert len(kept) < COUNT and kept == list(dict.fromkeys(kept))  # streamed once each

    proc = batch(folder, results)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode in (0, 1), err
    docs = [json.loads(line) for line in out.splitlines()]
    assert len(docs) == COUNT and sum(bool(d.get("resumed")) for d in docs) == len(kept)
    stored = [json.loads(line)["key"] for line in results.read_text().splitlines() if line.strip()]
    assert len(stored) == COUNT and len(set(stored)) == COUNT  # no entry twice
