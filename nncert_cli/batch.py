"""Many certificates (or attacks) in one run: specs, policies and manifests, on local worker
processes or a Dask cluster, resumable after an interruption.

Entries come from paths (`entries`):
    spec.yaml            certify that spec;
    policy file          (.pt, .zip, .safetensors, .npz, .onnx) certified in the loop of a base
                         spec (`base=`), its `policy.file` replaced, everything else kept;
    folder               every spec in it (*.yaml, sorted), or with a base spec every policy file
                         in it (every checkpoint of a training run);
    glob pattern         'runs/*/policy.zip', expanded here as well as by a shell;
    manifest             a YAML or JSON file {batch: [{spec: ..., policy: ..., command: ...,
                         method: ..., w: ...}, ...]}: each entry names its command (certify, the
                         default, or attack) and its options; paths relative to the manifest.
Every entry runs in a worker (`run_entry`, a plain function of a plain dict, so it pickles to a
process or to a Dask worker) and answers a plain dict: one JSON line each. Bad input in one entry
is that entry's answer (status 'error', a one-line reason), never the end of the batch.

Resuming: with a results file, each answer is appended to it as one JSON line (flushed) as soon
as it arrives; a rerun of the same batch skips the entries already there (keyed by `key`) and
reports them from the file. An interrupted run leaves at most a partial last line, ignored.

How the work runs (one entry of a small loop is ~10 ms, so start-up and per-task costs decide
whether workers pay off; docs/performance.md, "Many policies"):
  * workers persist for the whole batch and take CHUNKS of consecutive entries, not one entry
    per task: guided sizes (a fraction of what is left per worker, so the last chunks are small
    and the workers finish together), at most CHUNK_MAX entries;
  * the modules an entry needs are imported once per worker, and the first entry's spec is
    loaded once before the workers start. On Linux, when this process has a single OS thread
    (nncert's default of one BLAS thread), the workers are forked from it after those imports:
    they start with everything loaded and nothing to parse. A process with other threads (a
    BLAS thread pool, a Dask client) cannot be forked safely, so the workers are spawned and
    each imports the same modules in its initializer (in parallel);
  * each worker keeps the parsed YAML of the spec files it has read (keyed by the file's size
    and modification time, so an edited file is read again), and transfer.py's per-(plant, K)
    cache, across the entries it runs: entries sharing a spec parse it once per worker;
  * answers come back in entry order (a chunk's answers when it and every earlier chunk are
    done), so the JSON lines and the results file are the same whichever way the batch ran.
On a Dask cluster the same chunks are the tasks; an entry names files, so nothing big is sent:
each worker reads (and keeps) the specs itself, from a file system the cluster shares.
"""

from __future__ import annotations

import gc
import glob
import importlib
import json
import math
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, cast

from nncert_cli.errors import ArgumentError, FaultError, NNCertError, SpecError

__all__ = ["collect", "json_line", "run_batch", "summary"]

if TYPE_CHECKING:
    from nncert_cli.attacks.search import AttackResult


POLICY_SUFFIXES = (".pt", ".zip", ".safetensors", ".npz", ".onnx")
SPEC_SUFFIXES = (".yaml", ".yml")
COMMANDS = ("certify", "attack")
ENTRY_KEYS = {"spec", "policy", "command", "method", "w", "T", "target", "plant"}
CHUNK_MAX = 16  # entries per task at most: answers stream back at least this often per worker
# What an entry imports, by command (loaded once per worker, before its first entry).
MODULES = {
    "certify": (
        "nncert_cli.api",
        "nncert_cli.spec.loader",
        "nncert_cli.report",
        "nncert_cli.certificates.alg1",
        "nncert_cli.certificates.methods",
    ),
    "attack": (
        "nncert_cli.api",
        "nncert_cli.spec.loader",
        "nncert_cli.report",
        "nncert_cli.attacks.search",
        "nncert_cli.spec.targets",
    ),
}

Entry = dict  # {"spec": str, "policy": str | None, "command": str, "method": str | None, "w": float | None, ...}


def key(entry: Entry) -> str:
    """The identity of an entry in a results file: what it runs on and what it runs."""
    parts = [entry["command"], entry["spec"], entry.get("policy") or "", entry.get("method") or ""]
    for opt in ("w", "T", "target", "plant"):
        if entry.get(opt) is not None and not (opt == "plant" and entry[opt] == "linear"):
            parts.append(f"{opt}={entry[opt]}")
    return "|".join(str(p) for p in parts)


def collect(
    paths: Iterable[str | Path], *, base: str | Path | None = None, command: str = "certify", **options
) -> list[Entry]:
    """The entries named by `paths` (see the module doc), in order, each with `command` and the
    default options (method, w, T, target) unless a manifest entry sets its own."""
    if command not in COMMANDS:
        raise ArgumentError("command", f"expected one of {', '.join(COMMANDS)}, got {command!r}")
    base_path = None if base is None else str(Path(base).resolve())
    if base_path is not None and not Path(base_path).is_file():
        raise ArgumentError("base", f"no spec file {base}")
    defaults = {"command": command, **{k: v for k, v in options.items() if v is not None}}
    entries: list[Entry] = []
    for raw in paths:
        text = str(raw)
        matches = sorted(glob.glob(text)) if any(c in text for c in "*?[") else [text]
        if not matches:
            raise SpecError(f"{text}: no file matches")
        for found in matches:
            entries.extend(_entries_of(Path(found), base_path, defaults))
    if not entries:
        raise SpecError("batch: no specs or policies found in the paths given")
    return entries


def _entries_of(path: Path, base: str | None, defaults: dict) -> list[Entry]:
    if path.is_dir():
        if base is not None:
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in POLICY_SUFFIXES and p.is_file())
            return [{**defaults, "spec": base, "policy": str(p.resolve())} for p in files]
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in SPEC_SUFFIXES and p.is_file())
        out = []
        for p in files:
            out.extend(_entries_of(p, None, defaults))
        return out
    if not path.is_file():
        raise SpecError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix in POLICY_SUFFIXES:
        if base is None:
            raise SpecError(f"{path}: a policy file needs the spec of its loop (give the base spec)")
        return [{**defaults, "spec": base, "policy": str(path.resolve())}]
    if suffix == ".json" or suffix in SPEC_SUFFIXES:
        doc = _read_manifest(path) if suffix == ".json" else _maybe_manifest(path)
        if doc is None:  # a spec
            return [{**defaults, "spec": str(path.resolve()), "policy": None}]
        return _manifest_entries(path, doc, base, defaults)
    raise SpecError(
        f"{path}: expected a spec (.yaml), a policy file ({', '.join(POLICY_SUFFIXES)}), a folder or a manifest"
    )


def _read_manifest(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SpecError(f"{path}: cannot read the manifest ({type(exc).__name__})") from None


def _maybe_manifest(path: Path):
    """The parsed manifest if the YAML file is one ({batch: [...]}), else None (a spec)."""
    from nncert_cli.spec.loader import read_spec_yaml

    try:
        raw = read_spec_yaml(path)
    except SpecError:  # unreadable: an entry whose answer names the problem, not the batch's end
        return None
    return raw if isinstance(raw, dict) and "batch" in raw else None


def _manifest_entries(path: Path, doc, base: str | None, defaults: dict) -> list[Entry]:
    if not isinstance(doc, dict) or not isinstance(doc.get("batch"), list) or set(doc) - {"batch", "spec"}:
        raise SpecError(f"{path}: a manifest is {{batch: [entries]}} (and optionally a default spec:)")
    folder = path.resolve().parent

    def resolve(p) -> str:
        if not isinstance(p, str) or not p:
            raise SpecError(f"{path}: expected a path, got {p!r:.40}")
        q = Path(p)
        return str(q if q.is_absolute() else (folder / q).resolve())

    default_spec = resolve(doc["spec"]) if "spec" in doc else base
    out = []
    for i, item in enumerate(doc["batch"]):
        where = f"{path}: batch[{i}]"
        if not isinstance(item, dict):
            raise SpecError(f"{where}: expected a mapping with spec/policy/command, got {type(item).__name__}")
        unknown = set(item) - ENTRY_KEYS
        if unknown:
            raise SpecError(
                f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))} "
                f"(known: {', '.join(sorted(ENTRY_KEYS))})"
            )
        entry = {**defaults, **{k: v for k, v in item.items() if k not in ("spec", "policy")}}
        entry["spec"] = resolve(item["spec"]) if "spec" in item else default_spec
        entry["policy"] = resolve(item["policy"]) if item.get("policy") is not None else None
        if entry["spec"] is None:
            raise SpecError(f"{where}: no spec (name one, or a default spec: at the top)")
        if entry["command"] not in COMMANDS:
            raise SpecError(f"{where}: command: expected one of {', '.join(COMMANDS)}, got {entry['command']!r}")
        out.append(entry)
    return out


# --- one entry (runs in a worker) -----------------------------------------------------------------


def run_entry(entry: Entry) -> dict:
    """Run one entry and answer a plain dict (JSON-ready): the entry, its key, the result, or
    status 'error' with a one-line reason when its input is bad. Runs in a worker process."""
    t0 = time.perf_counter()
    out = {"key": key(entry), **{k: entry.get(k) for k in ("command", "spec", "policy", "method", "w", "plant")}}
    try:
        spec = _load(entry)
        if entry["command"] == "certify":
            out.update(_certify(spec, entry))
        else:
            out.update(_attack(spec, entry))
    except NNCertError as exc:
        out.update(status="error", reason=" ".join(str(exc).split()))
    except (ValueError, OSError) as exc:  # bad input a library call did not name: still one line
        out.update(status="error", reason=f"{type(exc).__name__}: {' '.join(str(exc).split())}")
    out["seconds"] = time.perf_counter() - t0
    out["worker"] = os.getpid()
    return out


def _load(entry: Entry):
    from nncert_cli.spec.loader import read_spec_yaml, spec_from_dict

    spec_path = Path(entry["spec"])
    if entry.get("policy") is None:
        spec = spec_from_dict(_read_yaml(spec_path, read_spec_yaml), base_dir=spec_path.parent, path=spec_path)
    else:
        raw = _read_yaml(spec_path, read_spec_yaml)
        if not isinstance(raw, dict) or not isinstance(raw.get("policy"), dict):
            raise SpecError(f"{spec_path}: the base spec needs a policy: section to put {entry['policy']} in")
        raw = {**raw, "policy": {**raw["policy"], "file": str(entry["policy"])}}
        spec = spec_from_dict(raw, base_dir=spec_path.parent, path=spec_path)
    if entry.get("w") is not None:
        spec = spec.with_w(float(entry["w"]))
    return spec


_YAML_CACHE_SIZE = 16
_yaml_cache: dict[tuple, object] = {}  # per process: parsed spec files, by path and file identity


def _read_yaml(path: Path, read: Callable[[Path], object]):
    """read(path), kept for the next entry of the same file (in this process) while the file is
    unchanged: its identity is its inode, size and modification and change times. The parsed
    YAML is plain data that spec_from_dict only reads; everything it names (policy and matrix
    files) is still read per entry."""
    try:
        st = path.stat()
    except OSError:
        return read(path)  # the reader names the problem
    ident = (str(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    hit = _yaml_cache.get(ident)
    if hit is None:
        hit = read(path)
        if len(_yaml_cache) >= _YAML_CACHE_SIZE:
            _yaml_cache.pop(next(iter(_yaml_cache)))
        _yaml_cache[ident] = hit
    return hit


def _certify(spec, entry: Entry) -> dict:
    """`nncert certify` through the front door, so a batch answers with its errors and numbers."""
    from nncert_cli import api
    from nncert_cli.report import certificate_dict, clean

    method = entry.get("method") or "alg1"
    result = api.certify(spec, method=method, plant=_plant(entry))
    return clean({"name": spec.name, "method": method, **certificate_dict(result.certificate, spec)})


def _plant(entry: Entry) -> str:
    from nncert_cli.certificates.methods import PLANTS

    plant = entry.get("plant") or "linear"
    if plant not in PLANTS:
        raise SpecError(f"plant: expected one of {', '.join(PLANTS)}, got {plant!r:.40}")
    return plant


def _attack(spec, entry: Entry) -> dict:
    """`nncert attack` through the front door: every limited component unless the entry names a
    target; the line reports the worst one, and every limit any target broke."""
    from nncert_cli import api
    from nncert_cli.attacks.search import T_DEFAULT
    from nncert_cli.report import clean
    from nncert_cli.spec.targets import component

    method = entry.get("method") or "sign"
    result = api.attack(
        spec, method=method, target=entry.get("target"), horizon=int(entry.get("T") or T_DEFAULT), plant=_plant(entry)
    )
    target = result.sweep.targets[result.sweep.worst]
    signal, index = component(target)
    side = {1: ":upper", -1: ":lower"}.get(target[2], "") if len(target) == 3 else ""
    unit = spec.unit_of(signal, index)
    return clean(
        {
            "name": spec.name,
            "method": method,
            "status": "broken" if result.violates else "holds",
            "target": f"{signal}[{index}]{side}",
            "max_deviation": cast("AttackResult", result.sweep.worst_result).max_deviation / unit,
            "violations": list(result.violations),
        }
    )


# --- the batch -----------------------------------------------------------------------------------


def read_results(path: str | Path) -> dict[str, dict]:
    """The answers already in a results file, by key (a partial last line is ignored)."""
    done: dict[str, dict] = {}
    p = Path(path)
    if not p.exists():
        return done
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            doc = json.loads(line)
        except json.JSONDecodeError:
            continue  # the line an interruption cut short
        if isinstance(doc, dict) and "key" in doc:
            done[doc["key"]] = doc
    return done


def run_batch(
    entries: list[Entry],
    *,
    workers: int = 1,
    scheduler: str | object | None = None,
    results: str | Path | None = None,
    on_result: Callable[[dict], None] | None = None,
    start_method: str | None = None,
) -> list[dict]:
    """Run every entry not yet in `results`; call on_result with each answer (resumed answers
    first, marked resumed: true, then the others in entry order as they are done); return all
    answers in entry order.

    workers: local processes (1: in this process); scheduler: a Dask scheduler address
    ('tcp://host:8786') or a distributed.Client, which runs the entries instead. start_method:
    how local workers start ('fork', 'spawn', 'forkserver'); default: see the module doc."""
    done = read_results(results) if results is not None else {}
    answers: dict[str, dict] = {}
    todo = []
    for entry in entries:
        k = key(entry)
        if k in answers:
            continue  # the same entry twice: run once
        if k in done:
            answers[k] = {**done[k], "resumed": True}
            if on_result:
                on_result(answers[k])
        else:
            answers[k] = None  # type: ignore[assignment]  # its place in order; recorded before the return
            todo.append(entry)
    sink = None
    if results is not None:
        sink = open(results, "a+", encoding="utf-8")  # noqa: SIM115 (closed in the finally below)
        if sink.tell() > 0:  # an interruption may have cut the last line: start on a fresh one
            sink.seek(sink.tell() - 1)
            if sink.read(1) != "\n":
                sink.write("\n")
            sink.flush()
    try:

        def record(answer: dict) -> None:
            answers[answer["key"]] = answer
            if sink is not None:
                sink.write(json_line(answer) + "\n")
                sink.flush()
            if on_result:
                on_result(answer)

        if scheduler is not None:
            _run_dask(todo, scheduler, record)
        elif workers <= 1 or len(todo) <= 1:
            for entry in todo:
                record(run_entry(entry))
        else:
            _run_local(todo, int(workers), record, start_method)
    finally:
        if sink is not None:
            sink.close()
    return [answers[key(e)] for e in _unique(entries)]


def run_chunk(entries: list[Entry]) -> list[dict]:
    """run_entry over consecutive entries: the task a worker takes (one pickled call per chunk)."""
    return [run_entry(e) for e in entries]


def chunks(entries: list[Entry], workers: int) -> list[list[Entry]]:
    """Consecutive chunks, guided: each takes 1/(2 workers) of what is left (at most CHUNK_MAX,
    at least 1), so there are few tasks, and the last ones are short and keep every worker busy
    until the end."""
    out, i, n = [], 0, len(entries)
    while i < n:
        size = max(1, min(CHUNK_MAX, math.ceil((n - i) / (2 * max(workers, 1)))))
        out.append(entries[i : i + size])
        i += size
    return out


def start_method() -> str:
    """'fork' where it is safe and cheap (Linux, this process has one OS thread: no lock of
    another thread can be inherited), else 'spawn' (a fresh interpreter per worker)."""
    if sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods():
        try:
            if len(os.listdir("/proc/self/task")) == 1:
                return "fork"
        except OSError:
            pass
    return "spawn"


def modules_for(entries: list[Entry]) -> list[str]:
    """The modules the entries' commands import (each worker loads them once, before work)."""
    out: list[str] = []
    for command in sorted({e["command"] for e in entries}):
        out.extend(m for m in MODULES.get(command, ()) if m not in out)
    return out


def warm(modules: list[str], first: Entry | None) -> None:
    """Import `modules` and load `first`'s spec (which imports what its policy file needs, e.g.
    torch for a .pt file, and keeps its parsed YAML); a bad entry is left to report itself."""
    for name in modules:
        importlib.import_module(name)
    if first is not None:
        try:
            _load(first)
        except (NNCertError, ValueError, OSError):
            pass


def _run_local(todo: list[Entry], workers: int, record: Callable[[dict], None], method: str | None) -> None:
    method = method or start_method()
    modules, first = modules_for(todo), todo[0]
    initializer: Callable[..., None]
    initargs: tuple
    if method == "fork":
        warm(modules, first)  # in this process: every forked worker starts with it done
        initializer, initargs = _one_blas_thread, ()
    else:
        initializer, initargs = _init_spawned, (modules, first)
    for stream in (sys.stdout, sys.stderr):  # nothing buffered here is written twice by a child
        stream.flush()
    parts = chunks(todo, workers)
    ctx = multiprocessing.get_context(method)
    with _pool_threads_quiet():
        _run_pool(parts, todo, workers, ctx, method, initializer, initargs, record)


def _run_pool(
    parts: list[list[Entry]],
    todo: list[Entry],
    workers: int,
    ctx: multiprocessing.context.BaseContext,
    method: str,
    initializer: Callable[..., None],
    initargs: tuple,
    record: Callable[[dict], None],
) -> None:
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(parts)), mp_context=ctx, initializer=initializer, initargs=initargs
    )
    done = 0  # entries recorded so far
    try:
        # Inherited objects frozen: the workers' garbage collections skip them, so they do not
        # write to (and copy) every page they share with this process. Not where the program
        # froze objects itself (unfreeze would undo that).
        freeze = method == "fork" and gc.get_freeze_count() == 0
        if freeze:
            gc.freeze()
        try:
            answers_in_order = pool.map(run_chunk, parts)  # submits every chunk: the workers start here
        finally:
            if freeze:
                gc.unfreeze()
        for answers in answers_in_order:  # in order, each chunk as soon as it and the earlier are done
            for answer in answers:
                record(answer)
            done += len(answers)
    except BrokenProcessPool:
        # Wait for the pool's threads to end: what they print while the pool falls apart stays
        # inside _pool_threads_quiet, and the one line below is the last word.
        pool.shutdown(wait=True, cancel_futures=True)
        raise FaultError(
            f"batch: a worker process ended abruptly (killed, e.g. out of memory, or a crash outside Python) "
            f"with entry {done + 1} of {len(todo)} ({Path(todo[done].get('policy') or todo[done]['spec']).name}) "
            "or one after it still running; the answers before it are recorded (with a results file, a rerun resumes)"
        ) from None
    except BaseException:  # an interruption: the chunks not started are dropped, not run
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


class _QuietThreads:
    """sys.stderr, less what the process pool's own threads write: when a worker is killed,
    the pool closes its pipes under the thread still feeding them, which then prints an
    OSError's traceback (a race inside concurrent.futures, harmless: the pool is broken and
    reported as such). Every other thread writes through."""

    NAMES = ("QueueFeederThread", "ExecutorManagerThread")

    def __init__(self, stream) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        if threading.current_thread().name in self.NAMES:
            return len(text)
        return self.stream.write(text)

    def __getattr__(self, name: str):
        return getattr(self.stream, name)


@contextmanager
def _pool_threads_quiet() -> Iterator[None]:
    """Silence the pool's threads on sys.stderr (and their uncaught exceptions) while it runs."""
    stderr, hook = sys.stderr, threading.excepthook

    def excepthook(args) -> None:
        if args.thread is None or args.thread.name not in _QuietThreads.NAMES:
            hook(args)

    sys.stderr, threading.excepthook = _QuietThreads(stderr), excepthook
    try:
        yield
    finally:
        sys.stderr, threading.excepthook = stderr, hook


def json_line(answer: dict) -> str:
    """One answer as one line of strict JSON (non-finite numbers as null)."""
    from nncert_cli.report import clean

    return json.dumps(clean(answer), allow_nan=False)


def _unique(entries: list[Entry]) -> list[Entry]:
    seen, out = set(), []
    for e in entries:
        k = key(e)
        if k not in seen:
            seen.add(k)
            out.append(e)
    return out


def _init_spawned(modules: list[str], first: Entry | None) -> None:
    _one_blas_thread()  # before warm imports numpy
    warm(modules, first)


def _one_blas_thread() -> None:
    # Workers share the cores: one BLAS thread each (docs/performance.md, "Threads"); the
    # variables matter only if numpy is not loaded yet in this worker, as with spawn.
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def _run_dask(todo: list[Entry], scheduler, record: Callable[[dict], None]) -> None:
    try:
        from distributed import Client
    except ImportError:
        raise ArgumentError("scheduler", "needs the distributed package (pip install 'nncert[cluster]')") from None
    client = scheduler if isinstance(scheduler, Client) else None
    own = client is None
    if own:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ArgumentError("scheduler", f"cannot reach {scheduler} ({type(exc).__name__})") from None
    client = cast(Client, client)  # (the given one, or the one made here)
    try:
        if not todo:
            return
        # Every worker imports and loads the first spec once, all at the same time, before work.
        client.run(warm, modules_for(todo), todo[0])
        slots = sum(client.nthreads().values())  # task slots: every worker's threads
        # pure=False: the same entry twice in two runs is computed again, not taken from a cache.
        futures = client.map(run_chunk, chunks(todo, max(slots, 1)), pure=False)
        for fut in futures:  # in order, each as soon as it and the earlier are done
            for answer in fut.result():
                record(answer)
    finally:
        if own:
            client.close()


def summary(answers: list[dict]) -> dict:
    """Counts by status and the throughput: {"entries", "by_status", "seconds_sum"}."""
    by_status: dict[str, int] = {}
    for a in answers:
        by_status[a.get("status", "?")] = by_status.get(a.get("status", "?"), 0) + 1
    return {
        "entries": len(answers),
        "by_status": by_status,
        "seconds_sum": sum(a.get("seconds", 0.0) for a in answers if not a.get("resumed")),
    }
