"""The campaign engine: work units on a local process pool or on Ray, streamed to disk, resumable, with progress.

Beyond the paper (tooling only: nothing here changes a number the paper's equations produce).

A *job* is a picklable object with ``setup()`` (run once in each worker: build the simulation) and
``run(unit) -> list[dict]`` (one work unit — a batch of episodes — to JSON-ready records). :func:`run_units`
runs a list of units on a :class:`Backend`:

* ``local`` — ``workers == 1``: in this process; otherwise a :class:`concurrent.futures.ProcessPoolExecutor`
  (spawn start method), at most one unit in flight per worker; a worker whose driver is gone (killed alone,
  without its process group) ends within :data:`PARENT_POLL_S`;
* ``ray`` — one Ray actor per worker (``num_cpus=1`` each; default: every CPU of the cluster), each built once
  and fed one unit at a time; the driver collects results as they complete (``ray.wait``) and writes them.
  ``ray_address=None`` starts a local Ray instance (``num_cpus=workers``), ``"auto"`` joins a running cluster,
  anything else is passed to ``ray.init(address=…)``; an already initialised Ray (``ray.is_initialized()``) is
  used as it is and left running. Ray is the optional extra ``whap-console[cluster]``.

Same answer everywhere: a unit's records are serialised to JSON text **in the worker** (floats with ``repr``, so
exact) and every caller gets them back parsed from that text, in unit order — the result of a campaign does not
depend on the backend, the number of workers, the completion order or a resume.

Resumable (:class:`BatchStore`): each completed unit is written by the driver, atomically (a temporary file
then ``os.replace``), as one JSON-lines file ``DIR/parts/unit-NNNNNN.jsonl`` the moment it arrives; the
campaign's identity (its arguments) is in ``DIR/parts/manifest.json``. Restarted with ``resume=True`` and the
same identity, only the missing units run. Since at most one unit per worker is in flight, a campaign killed
at any instant (even by SIGKILL) loses at most one unit per worker. ``DIR/parts/dispatch.log`` lists every
unit handed to a worker (one line each, before the hand-over), so that bound can be checked after a kill.

Progress (:mod:`whap_console.tools.progress`): done/total episodes, rate and ETA on stderr — labelled with the
backend and the number of workers; for Ray, the driver updates it as results come back.

Cost accounting (:class:`RunStats`): ``compute_s`` is the time spent inside ``job.run`` summed over the units
computed (measured in the workers), ``setup_s`` the workers' ``job.setup`` time, ``wall_s`` the driver's wall
time of :func:`run_units` (backend start-up included). ``overhead_fraction`` =
``(workers × wall_s − setup_s − compute_s) / compute_s``: everything a worker slot spends not computing — pool
or Ray start-up, dispatch, serialisation, writing, waiting at the end for the last units. Split out:
``startup_s`` (the workers' first units: process or actor start, imports, transport) and the steady state,
``steady_overhead_per_unit_s`` (median, over the other units, of dispatch-to-written latency minus compute)
and ``steady_overhead_fraction`` (that over the mean unit compute) — the number the unit size is chosen by.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from whap_console.core.errors import ConfigError

BACKENDS = ("local", "ray")
ROW_GROUP = 65536  #: rows per Parquet row group (units are gathered up to it: small row groups compress badly)
CLUSTER_EXTRA = "whap-console[cluster]"


class Job(Protocol):
    def setup(self) -> None: ...

    def run(self, unit: Any) -> list[dict]: ...


@dataclass(frozen=True)
class Backend:
    """Where the units run: ``kind`` ``"local"`` | ``"ray"``; ``workers`` (None: every local core, or every
    CPU of the Ray cluster); ``ray_address`` (None: start a local Ray instance; ``"auto"``: join a running one)."""

    kind: str = "local"
    workers: int | None = None
    ray_address: str | None = None

    def check(self) -> Backend:
        if self.kind not in BACKENDS:
            raise ConfigError(None, "--backend", f"unknown backend {self.kind!r}", " | ".join(BACKENDS))
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w <= 0):
            raise ConfigError(None, "--workers", f"got {w!r}", "a positive integer")
        if self.ray_address is not None and self.kind != "ray":
            raise ConfigError(None, "--ray-address", "given without --backend ray", "--backend ray")
        if self.kind == "ray":
            require_ray()
        return self


def require_ray():
    """The ``ray`` module, or a :class:`ConfigError` naming the optional extra that brings it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(None, "--backend ray", "Ray is not installed",
                          f"the optional extra: pip install '{CLUSTER_EXTRA}'") from None
    return ray


@dataclass
class RunStats:
    backend: str
    workers: int
    units_total: int
    units_resumed: int = 0
    units_computed: int = 0
    episodes_computed: int = 0
    wall_s: float = 0.0
    compute_s: float = 0.0
    setup_s: float = 0.0
    backend_start_s: float = 0.0  #: starting or joining Ray (``ray.init``) [s]
    computed_units: list[int] = field(default_factory=list)
    #: per computed unit, in completion order: driver-side latency (dispatch -> result written) minus the
    #: unit's compute and set-up time [s] — start-up for a worker's first unit, transport and bookkeeping after
    unit_overheads_s: list[float] = field(default_factory=list)
    first_unit: list[bool] = field(default_factory=list)

    @property
    def overhead_fraction(self) -> float | None:
        if self.compute_s <= 0:
            return None
        return (self.workers * self.wall_s - self.setup_s - self.compute_s) / self.compute_s

    def steady(self) -> tuple[float | None, float | None]:
        """``(median per-unit overhead [s], median per-unit compute [s])`` over units that were not a worker's
        first (start-up excluded); None when there are none."""
        import statistics

        later = [o for o, f in zip(self.unit_overheads_s, self.first_unit, strict=False) if not f]
        if not later or not self.units_computed:
            return None, None
        return statistics.median(later), self.compute_s / self.units_computed

    def as_dict(self) -> dict:
        d = asdict(self)
        per_unit, compute = self.steady()
        d.pop("unit_overheads_s")
        d.pop("first_unit")
        d["startup_s"] = round(sum(o for o, f in zip(self.unit_overheads_s, self.first_unit, strict=False) if f), 3)
        d["steady_overhead_per_unit_s"] = None if per_unit is None else round(per_unit, 5)
        d["steady_overhead_fraction"] = None if per_unit is None else round(per_unit / compute, 5)
        d["overhead_fraction"] = None if self.overhead_fraction is None else round(self.overhead_fraction, 4)
        for k in ("wall_s", "compute_s", "setup_s", "backend_start_s"):
            d[k] = round(d[k], 3)
        if self.episodes_computed and self.compute_s > 0:
            d["episodes_per_core_second"] = round(self.episodes_computed / self.compute_s, 3)
        return d


# --- the store -------------------------------------------------------------------------------------------
def _dumps(records: list[dict]) -> str:
    return "".join(json.dumps(r, allow_nan=True, separators=(",", ":")) + "\n" for r in records)


def _loads(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line]


class BatchStore:
    """Completed units of one campaign on disk (``directory``: ``manifest.json``, ``unit-NNNNNN.jsonl``,
    ``dispatch.log``).

    ``identity``: the campaign's defining arguments (JSON-ready). ``resume=False`` starts afresh (earlier
    units in the directory are removed); ``resume=True`` keeps them if the manifest's identity equals
    ``identity`` and raises a :class:`ConfigError` (``--resume``) naming the differing fields otherwise.

    ``prefix_key`` (e.g. ``"episodes"``, with a ``"batch_size"`` in the identity): a campaign whose units are
    batches of that many items may be resumed with another count — shortened (a killed 10,000-episode run
    reported over the episodes it finished) or extended — when both counts are multiples of the batch size:
    unit ``i`` is then the same batch in both, so the stored units that fall inside the new count are reused.
    """

    def __init__(self, directory: str | Path, identity: dict, resume: bool = False, prefix_key: str | None = None):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.identity = json.loads(json.dumps(identity))
        manifest = self.directory / "manifest.json"
        if resume and manifest.exists():
            try:
                old = json.loads(manifest.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(manifest, "--resume", f"unreadable manifest ({exc})",
                                  "a campaign's directory") from None
            diff = sorted(k for k in set(old) | set(self.identity) if old.get(k) != self.identity.get(k))
            if diff == [prefix_key] and prefix_key is not None:
                size = self.identity.get("batch_size")
                counts = (old.get(prefix_key), self.identity.get(prefix_key))
                if not (isinstance(size, int) and size > 0 and all(isinstance(c, int) and c % size == 0
                                                                   for c in counts)):
                    raise ConfigError(self.directory.parent, "--resume",
                                      f"{prefix_key} changed from {counts[0]} to {counts[1]}",
                                      f"the same {prefix_key}, or both multiples of the batch size {size}")
                tmp = manifest.with_suffix(".tmp")
                tmp.write_text(json.dumps(self.identity, indent=1, sort_keys=True) + "\n")
                os.replace(tmp, manifest)
            elif diff:
                raise ConfigError(self.directory.parent, "--resume",
                                  f"the results there are of another campaign (differs in {', '.join(diff)})",
                                  "the same arguments as the interrupted run, or no --resume")
        else:
            for p in self.directory.glob("unit-*.jsonl*"):
                p.unlink()
            (self.directory / "dispatch.log").unlink(missing_ok=True)
            tmp = manifest.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.identity, indent=1, sort_keys=True) + "\n")
            os.replace(tmp, manifest)

    def _path(self, i: int) -> Path:
        return self.directory / f"unit-{i:06d}.jsonl"

    def done(self) -> set[int]:
        return {int(p.stem.split("-")[1]) for p in self.directory.glob("unit-*.jsonl")}

    def load(self, i: int) -> str:
        return self._path(i).read_text()

    def save(self, i: int, text: str) -> None:
        path = self._path(i)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)

    def note_dispatch(self, i: int) -> None:
        with open(self.directory / "dispatch.log", "a") as f:
            f.write(f"{i}\n")

    def dispatched(self) -> list[int]:
        p = self.directory / "dispatch.log"
        return [int(x) for x in p.read_text().split()] if p.exists() else []


# --- workers -----------------------------------------------------------------------------------------------
_JOB: Any = None
_JOB_READY = False


PARENT_POLL_S = 0.5  #: [s] a pool worker checks this often that the campaign's driver is still alive


def _exit_with_parent(parent: int) -> None:
    """A pool worker's watchdog thread: when the driver is gone (killed without its process group: its worker is
    re-parented), the worker ends at once instead of finishing its unit and then waiting on a dead pipe."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(3)


def _local_init(job, driver: int) -> None:
    global _JOB, _JOB_READY
    _JOB, _JOB_READY = job, False
    import threading

    # the driver's PID as it handed it over: a worker still starting when the driver died is re-parented already
    threading.Thread(target=_exit_with_parent, args=(driver,), name="exit-with-driver", daemon=True).start()


def _timed_unit(job, ready: bool, i: int, unit) -> tuple[int, str, float, float]:
    """``(i, JSON-lines text, compute_s, setup_s)``; sets the job up first unless ``ready``."""
    setup_s = 0.0
    if not ready:
        t = time.perf_counter()
        job.setup()
        setup_s = time.perf_counter() - t
    t = time.perf_counter()
    text = _dumps(job.run(unit))
    compute_s = time.perf_counter() - t
    lazy = getattr(job, "pop_setup_s", None)  # a job that builds state inside run() (a sweep's points)
    if callable(lazy):
        s = float(lazy())
        compute_s, setup_s = compute_s - s, setup_s + s
    return i, text, compute_s, setup_s


def _local_unit(i: int, unit) -> tuple[int, str, float, float]:
    global _JOB_READY
    out = _timed_unit(_JOB, _JOB_READY, i, unit)
    _JOB_READY = True
    return out


class _RayWorker:
    """One Ray actor: holds the job (its simulation is built on the first unit) and runs units."""

    def __init__(self, job):
        self.job, self.ready = job, False

    def run(self, i: int, unit):
        out = _timed_unit(self.job, self.ready, i, unit)
        self.ready = True
        return out


# --- the engine --------------------------------------------------------------------------------------------
def run_units(job, units: Sequence, backend: Backend = Backend(), store: BatchStore | None = None,
              sizes: Sequence[int] | None = None, label: str = "campaign", progress: bool = True,
              on_result: Callable[[int, list[dict]], None] | None = None,
              unit_name: str = "ep",
              status: Callable[[int, list[dict]], str | None] | None = None) -> tuple[list[list[dict]], RunStats]:
    """Run every unit of ``job``; returns ``(records per unit, in unit order; stats)``.

    Args:
        job: see :class:`Job` (pickled to the workers).
        units: the work units (picklable; e.g. ``(start, stop)`` episode ranges).
        backend: where to run.
        store: write each unit as it completes and skip the units already stored (None: memory only).
        sizes: episodes per unit (for the progress bar and the episode count; default 1 each).
        label: the progress bar's name.
        progress: show the progress bar (stderr; see tools/progress.py).
        on_result: called in the driver with ``(unit index, records)`` as each unit completes or is loaded.
        unit_name: what the bar counts (``"ep"``: episodes).
        status: called in the driver with ``(unit index, records)`` for each unit as it completes or is loaded
            from a resume; the text it returns is shown after the bar (e.g. stress's contact count).
    """
    backend = backend.check()
    sizes = list(sizes) if sizes is not None else [1] * len(units)
    t0 = time.perf_counter()
    texts: dict[int, str] = {}
    resumed = store.done() & set(range(len(units))) if store else set()
    for i in sorted(resumed):
        texts[i] = store.load(i)
    todo = [i for i in range(len(units)) if i not in texts]
    t_backend = time.perf_counter()
    ray_started = bool(todo) and backend.kind == "ray" and _ray_connect(backend)
    workers = _worker_count(backend, len(todo))
    stats = RunStats(backend.kind, workers, len(units), units_resumed=len(resumed),
                     backend_start_s=time.perf_counter() - t_backend if backend.kind == "ray" and todo else 0.0)

    from whap_console.tools.progress import Progress

    bar = Progress(sum(sizes), f"{label} [{backend.kind} ×{workers}]", unit=unit_name,
                   initial=sum(sizes[i] for i in resumed), enabled=progress)

    sent: dict[int, float] = {}

    def accept(i: int, text: str, compute_s: float, setup_s: float) -> None:
        if store is not None:
            store.save(i, text)
        stats.unit_overheads_s.append(max(0.0, time.perf_counter() - sent.pop(i) - compute_s - setup_s))
        stats.first_unit.append(setup_s > 0)  # a worker's first unit (or a sweep's new point): set-up ran
        texts[i] = text
        stats.units_computed += 1
        stats.episodes_computed += sizes[i]
        stats.compute_s += compute_s
        stats.setup_s += setup_s
        stats.computed_units.append(i)
        if on_result is not None or status is not None:
            records = _loads(text)
            if on_result is not None:
                on_result(i, records)
            show(i, records)
        bar.update(sizes[i])

    def show(i: int, records: list[dict]) -> None:
        if status is not None:
            text = status(i, records)
            if text:
                bar.set_status(text)

    if on_result is not None or status is not None:
        for i in sorted(resumed):
            records = _loads(texts[i])
            if on_result is not None:
                on_result(i, records)
            show(i, records)

    def dispatch(i: int) -> None:
        if store is not None:
            store.note_dispatch(i)
        sent[i] = time.perf_counter()

    try:
        if not todo:
            pass
        elif backend.kind == "local" and workers == 1:
            ready = False
            for i in todo:
                dispatch(i)
                accept(*_timed_unit(job, ready, i, units[i]))
                ready = True
        elif backend.kind == "local":
            _run_pool(job, units, todo, workers, dispatch, accept)
        else:
            _run_ray(job, units, todo, workers, dispatch, accept)
    finally:
        bar.close()
        if ray_started:
            require_ray().shutdown()
    stats.wall_s = time.perf_counter() - t0
    return [_loads(texts[i]) for i in range(len(units))], stats


def _worker_count(backend: Backend, todo: int) -> int:
    if backend.kind == "ray":
        ray = require_ray()
        cpus = backend.workers or int(ray.cluster_resources().get("CPU", 1))
        return max(1, min(cpus, max(todo, 1)))
    return max(1, min(backend.workers or os.cpu_count() or 1, max(todo, 1)))


def _ray_connect(backend: Backend) -> bool:
    """Start or join Ray unless it is initialised already; True if this call initialised it (and so shuts it
    down at the end)."""
    ray = require_ray()
    if ray.is_initialized():
        return False
    import logging

    kwargs: dict = {"include_dashboard": False, "logging_level": logging.WARNING}
    if backend.ray_address is None:
        kwargs["num_cpus"] = backend.workers or os.cpu_count() or 1
    else:
        kwargs["address"] = backend.ray_address
    try:
        ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(None, "--ray-address", f"cannot start or join Ray ({first})",
                          "a running cluster's address, 'auto', or none (start a local instance)") from None
    return True


def _run_pool(job, units, todo, workers, dispatch, accept) -> None:
    import multiprocessing as mp

    queue = list(reversed(todo))
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_local_init,
                             initargs=(job, os.getpid())) as pool:
        running = set()

        def submit():
            i = queue.pop()
            dispatch(i)
            running.add(pool.submit(_local_unit, i, units[i]))

        while queue and len(running) < workers:
            submit()
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                running.discard(fut)
                accept(*fut.result())
                if queue:
                    submit()


def _run_ray(job, units, todo, workers: int, dispatch, accept) -> None:
    ray = require_ray()
    actor_cls = ray.remote(num_cpus=1)(_RayWorker)
    actors = [actor_cls.remote(job) for _ in range(workers)]
    queue = list(reversed(todo))
    pending: dict = {}
    try:
        def submit(actor):
            i = queue.pop()
            dispatch(i)
            pending[actor.run.remote(i, units[i])] = actor

        for a in actors:
            if queue:
                submit(a)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                actor = pending.pop(ref)
                accept(*ray.get(ref))
                if queue:
                    submit(actor)
    finally:
        for a in actors:
            ray.kill(a)


def batches(count: int, size: int) -> list[tuple[int, int]]:
    """``[(start, stop), …]`` covering ``range(count)`` in batches of ``size`` (the last may be shorter)."""
    return [(a, min(a + size, count)) for a in range(0, count, size)]


# --- Parquet --------------------------------------------------------------------------------------------
def flatten(record: dict, prefix: str = "") -> dict:
    """One flat row: nested dicts become ``a.b`` columns; lists of scalars stay lists; lists holding dicts or
    lists become JSON text; non-finite floats stay floats (Parquet doubles hold them)."""
    out: dict = {}
    for k, v in record.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            if v:
                out.update(flatten(v, key + "."))
            else:
                out[key] = None
        elif isinstance(v, (list, tuple)) and any(isinstance(x, (dict, list, tuple)) for x in v):
            out[key] = json.dumps(v)
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


def write_parquet(groups: Sequence[list[dict]], path: str | Path, extra: Callable[[int], dict] | None = None) -> Path:
    """Write the records (one list per unit, in order) as one Parquet table at ``path`` (atomically).

    Columns: the union over every record of the :func:`flatten` ed keys (a key missing in a record is null), in
    first-seen order; types inferred and promoted over all units (an all-null column of one unit takes another
    unit's type). ``extra(unit index)``: more columns for that unit's rows (e.g. a sweep's grid point).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)

    def rows(i: int) -> list[dict]:  # built per unit, twice, so that only one unit's rows are in memory
        more = extra(i) if extra else {}
        return [dict(flatten(r), **more) for r in groups[i]]

    names: dict[str, None] = {}
    for i in range(len(groups)):
        for r in rows(i):
            names.update(dict.fromkeys(r))

    def table(g: list[dict]):
        return pa.table({n: pa.array([r.get(n) for r in g]) for n in names})

    schemas = [table(rows(i)).schema for i in range(len(groups)) if groups[i]]
    if schemas:
        unified = pa.unify_schemas(schemas, promote_options="permissive")
        schema = pa.schema([f.with_type(pa.string()) if pa.types.is_null(f.type) else f for f in unified])
    else:
        schema = pa.schema([])
    tmp = path.with_name(path.name + ".tmp")
    with pq.ParquetWriter(tmp, schema, compression="zstd") as writer:
        pending: list = []
        for i in range(len(groups)):
            if groups[i]:
                pending.append(table(rows(i)).cast(schema))
            if pending and (sum(t.num_rows for t in pending) >= ROW_GROUP or i == len(groups) - 1):
                writer.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP)
                pending = []
    os.replace(tmp, path)
    return path
