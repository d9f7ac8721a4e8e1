"""`nncert batch`: entries from paths, the same answers with 1 or 2 workers (forked or spawned)
and on a Dask cluster, answers streamed in entry order, chunks, the per-worker spec cache,
resuming after an interruption, one JSON line per result, exit codes."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from nncert_cli.batch import CHUNK_MAX, chunks, collect, key, read_results, run_batch, run_entry, start_method
from nncert_cli.errors import SpecError
from nncert_cli.spec.loader import default_spec_path

safetensors_numpy = pytest.importorskip("safetensors.numpy")


def shipped_tensors() -> dict[str, np.ndarray]:
    import torch

    sd = torch.load(default_spec_path().parent / "cartpole_policy.pt", weights_only=True)
    return {k: v.numpy().astype(np.float64) for k, v in sd.items()}


def perturbed_policies(folder: Path, count: int, rel: float = 0.05) -> list[Path]:
    """`count` random perturbations of the shipped policy (each weight times 1 + rel N(0, 1))."""
    base = shipped_tensors()
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        rng = np.random.default_rng(i)
        tensors = {k: v * (1.0 + rel * rng.standard_normal(v.shape)) for k, v in base.items()}
        path = folder / f"policy_{i:03d}.safetensors"
        safetensors_numpy.save_file(tensors, str(path))
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs")
    perturbed_policies(folder / "checkpoints", 4)
    return folder


def _comparable(answers):
    # Everything but where and how long it ran.
    return [{k: v for k, v in a.items() if k not in ("seconds", "worker", "resumed")} for a in answers]


def test_collect_a_folder_of_policies_and_refuse_what_it_cannot_place(runs, tmp_path):
    entries = collect([runs / "checkpoints"], base=default_spec_path())
    assert [Path(e["policy"]).name for e in entries] == [f"policy_{i:03d}.safetensors" for i in range(4)]
    assert all(e["command"] == "certify" and e["spec"] == str(default_spec_path().resolve()) for e in entries)
    with pytest.raises(SpecError, match="needs the spec of its loop"):
        collect([runs / "checkpoints" / "policy_000.safetensors"])
    with pytest.raises(SpecError, match="no file matches"):
        collect([str(tmp_path / "nothing*.yaml")])
    assert len(collect([str(runs / "checkpoints" / "*.safetensors")], base=default_spec_path())) == 4


def test_one_and_two_workers_and_a_dask_cluster_give_the_same_answers(runs):
    distributed = pytest.importorskip("distributed")
    entries = collect([runs / "checkpoints"], base=default_spec_path())
    one = run_batch(entries, workers=1)
    two = run_batch(entries, workers=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cl:
        with distributed.Client(cl) as client:
            dask = run_batch(entries, scheduler=client)
    assert _comparable(one) == _comparable(two) == _comparable(dask)
    # The answers are certificates of different policies, not one answer copied.
    statuses = {a["status"] for a in one}
    assert statuses <= {"certified", "not_certified", "inconclusive"}
    bounds = {a["watch"]["bound"] for a in one}
    assert len(bounds) == len(one)
    assert len({a["worker"] for a in two}) >= 1


def test_spawned_workers_give_the_same_answers_and_stream_them_in_order(runs, tmp_path):
    # Spawned workers import nncert themselves (the start a process with threads gets); two
    # methods per policy, so entries sharing a spec and a policy meet in one worker's chunk.
    entries = collect([runs / "checkpoints"], base=default_spec_path())
    entries += collect([runs / "checkpoints"], base=default_spec_path(), method="support")
    one = run_batch(entries, workers=1, results=tmp_path / "one.jsonl")
    seen: list[dict] = []
    spawned = run_batch(entries, workers=2, start_method="spawn", results=tmp_path / "two.jsonl", on_result=seen.append)
    assert _comparable(one) == _comparable(spawned)
    # Streamed in entry order: the callback and the results file, whatever finished first.
    assert [a["key"] for a in seen] == [key(e) for e in entries]
    lines = [json.loads(line) for line in (tmp_path / "two.jsonl").read_text().splitlines()]
    assert [a["key"] for a in lines] == [key(e) for e in entries]
    assert _comparable(lines) == _comparable([json.loads(x) for x in (tmp_path / "one.jsonl").read_text().splitlines()])
    assert {a["method"] for a in spawned} == {"alg1", "support"}


@pytest.mark.parametrize("count, workers", [(1, 2), (7, 2), (100, 2), (100, 5), (1000, 3), (33, 1)])
def test_chunks_cover_the_entries_in_order_and_shrink_to_one(count, workers):
    entries = [{"i": i} for i in range(count)]
    parts = chunks(entries, workers)
    assert [e for part in parts for e in part] == entries  # every entry once, in order
    sizes = [len(p) for p in parts]
    assert all(1 <= s <= CHUNK_MAX for s in sizes)
    assert sizes == sorted(sizes, reverse=True)  # guided: never a big chunk after a small one
    assert sizes[-1] == 1  # the last task is one entry: the workers finish close together
    # Few tasks: about 2 workers ln(count / (2 workers)) + count / CHUNK_MAX, far below count.
    assert len(parts) <= max(count / CHUNK_MAX + 2 * workers * (np.log(max(count, 1)) + 1), 1)
    if count >= 100:
        assert len(parts) < count / 2


def test_workers_are_forked_only_from_a_single_threaded_process():
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    try:
        assert start_method() == "spawn"  # a second thread's locks could be inherited mid-use
    finally:
        stop.set()
        thread.join()


def test_an_edited_spec_is_read_again_not_taken_from_the_cache(tmp_path, make_case):
    # The per-process YAML cache is keyed by the file's identity: a changed file is a new spec.
    import yaml

    path = Path(make_case(tmp_path))
    entry = collect([path])[0]
    first = run_entry(entry)
    assert run_entry(entry)["bounds"] == first["bounds"]  # the cached parse: the same answer
    raw = yaml.safe_load(path.read_text())
    raw["attack"]["w_inf"] = 2.0 * raw["attack"]["w_inf"]
    path.write_text(yaml.safe_dump(raw))
    again = run_entry(entry)
    assert again["w"] is None and again["status"] == first["status"] == "certified"
    # Twice the attack level: a larger bound, so the file was parsed again.
    assert again["watch"]["bound"] > first["watch"]["bound"]


def test_an_entry_equals_the_certificate_of_its_own_spec(runs, tmp_path):
    # The policy put into the base spec is the same as a spec written with that policy file.
    import yaml

    policy = runs / "checkpoints" / "policy_002.safetensors"
    raw = yaml.safe_load(default_spec_path().read_text())
    raw["policy"]["file"] = str(policy)
    spec = tmp_path / "own.yaml"
    spec.write_text(yaml.safe_dump(raw))
    via_base = run_entry(collect([policy], base=default_spec_path())[0])
    own = run_entry(collect([spec])[0])
    assert via_base["bounds"] == own["bounds"] and via_base["status"] == own["status"]


def test_resume_skips_what_is_done_and_ignores_a_cut_line(runs, tmp_path):
    entries = collect([runs / "checkpoints"], base=default_spec_path())
    results = tmp_path / "results.jsonl"
    first = run_batch(entries[:2], results=results)
    with open(results, "a") as f:
        f.write('{"key": "cut sho')  # what an interruption leaves
    seen = []
    again = run_batch(entries, results=results, on_result=seen.append)
    assert [a.get("resumed", False) for a in again] == [True, True, False, False]
    assert _comparable(again[:2]) == _comparable(first)
    assert set(read_results(results)) == {key(e) for e in entries}
    assert len(seen) == 4


def test_cli_json_lines_summary_and_exit_codes(cli, runs, tmp_path):
    manifest = tmp_path / "batch.yaml"
    manifest.write_text(
        "batch:\n"
        f"  - {{spec: {default_spec_path()}, w: 0.5}}\n"
        f"  - {{spec: {default_spec_path()}, w: 100.0}}\n"
        f"  - {{spec: {default_spec_path()}, command: attack, method: sign, w: 0.5}}\n"
    )
    res = cli("batch", str(manifest), "--json")
    lines = [json.loads(line) for line in res.stdout.splitlines()]
    assert [d["status"] for d in lines] == ["certified", "not_certified", "holds"]
    assert res.exit_code == 1  # one entry is not certified
    assert "nncert batch: 3 entries" in res.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant: [1, 2\n")
    res = cli("batch", str(bad), str(manifest), "--json")
    docs = [json.loads(line) for line in res.stdout.splitlines()]
    assert docs[0]["status"] == "error" and "malformed YAML" in docs[0]["reason"]
    assert len(docs) == 4 and res.exit_code == 2
    res = cli("batch", str(runs / "checkpoints"))
    assert res.exit_code == 2 and "Error:" in res.stderr and "\n" not in res.stderr.strip()


def _dies_on_the_third(entries):
    import os
    import time

    from nncert_cli.batch import run_entry as run

    out = []
    for e in entries:
        if e["policy"].endswith("policy_002.safetensors"):
            time.sleep(1.0)  # the other worker's entry is done by then (on a machine not overloaded)
            os._exit(9)  # what the out-of-memory killer or a crash in native code leaves
        out.append(run(e))
    return out


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork to hand the worker this function")
def test_a_worker_that_dies_is_one_fault_naming_the_entry(runs, tmp_path, monkeypatch):
    import nncert_cli.batch as batch
    from nncert_cli.errors import FaultError

    monkeypatch.setattr(batch, "CHUNK_MAX", 1)  # one entry per task: the first two are done
    monkeypatch.setattr(batch, "run_chunk", _dies_on_the_third)
    entries = collect([runs / "checkpoints"], base=default_spec_path())
    results = tmp_path / "r.jsonl"
    with pytest.raises(FaultError, match=r"worker process ended abruptly .* entry [23] of 4 \(policy_00[12]") as err:
        run_batch(entries, workers=2, start_method="fork", results=results)
    # Every entry before the one named is recorded, in order; the one that killed its worker is not.
    named = int(str(err.value).split(" entry ")[1].split(" ")[0])
    assert [a["policy"] for a in read_results(results).values()] == [e["policy"] for e in entries[: named - 1]]


def test_an_attack_whose_worst_target_has_a_side_is_one_line():
    """The batch line of an attack names the worst target with its side (an interval or a
    combination limit is attacked on each side), as `nncert attack` does."""
    spec = str(Path(__file__).resolve().parents[1] / "specs" / "acc-safe-gap.yaml")
    out = run_entry({"command": "attack", "spec": spec, "policy": None, "method": "sign", "w": 1.0, "T": 300})
    assert out["status"] in ("holds", "broken"), out
    assert out["target"].startswith(("x[", "z[")) and out["max_deviation"] > 0
