"""Where a sweep's independent pieces of work run: local worker processes (the default) or a Ray cluster.

Both backends run `fn(shared, item)` for every item and yield `(item, result)` as each one finishes,
so the caller writes every result the moment it exists (the eval harness: one cell, one results-file
write; `opa data generate`: one shard). `shared` is what every item needs (the eval workload: scenes
and perturbations) and is shipped once: to each local worker process by its initializer, to a Ray
cluster by one `ray.put` (every task gets a reference and a worker process fetches it once).

Numbers do not depend on the backend: every piece of work runs single-threaded (BLAS and torch), and
its seeds come from the item, never from which process or node runs it.

Leaving the loop early (an error, `opa.cli.framework.Interrupted`, closing the iterator) cancels
what is pending and stops the workers before it propagates: local workers are terminated, Ray tasks
cancelled (`ray.cancel(force=True)`). A Ray worker lost mid-task (node or process death) has its task
retried by Ray (`max_retries`); the task's result still arrives once, under its one reference.
"""
from __future__ import annotations

import os
import pickle
import socket
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Optional, Tuple

BACKENDS = ("local", "ray")
# single-threaded BLAS in every worker (set before the worker starts): the same summation order on
# every run, so a seed gives bit-identical numbers whatever the backend
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# --address is checked in two steps before this process connects, since Ray's own connect can wait
# minutes (and, blocked in C++, not even see Ctrl-C): a TCP connect to HOST:PORT (a closed port fails
# at once), then a trial `ray.init` in a child process that is killed at the deadline.
CONNECT_PROBE_S = 5.0
CONNECT_DEADLINE_S = 20.0


# --- local processes ------------------------------------------------------------------------------
@dataclass
class LocalBackend:
    """`workers` spawned processes on this machine (each single-threaded)."""

    workers: int = 1
    name: str = field(default="local", init=False)

    def __enter__(self) -> "LocalBackend":
        return self

    def __exit__(self, *exc) -> bool:
        return False

    def map_unordered(self, fn: Callable[[Any, Any], Any], shared: Any, items: Iterable) -> Iterator[Tuple[Any, Any]]:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from opa.cli.framework import on_second_signal

        os.environ.update(SINGLE_THREAD_ENV)  # inherited by the spawned workers
        pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                   initializer=_init_local_worker, initargs=(shared, os.getpid()))
        unregister = on_second_signal(lambda: _kill_workers(pool, hard=True))
        try:
            futures = {pool.submit(_call_local, fn, item): item for item in items}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        except BaseException:
            # no Future.cancel() here: the pool's manager thread marks every pending future broken once
            # the workers are gone (cancelling them first makes it raise InvalidStateError, CPython 3.11)
            _kill_workers(pool)
            pool.shutdown(wait=True)
            raise
        else:
            pool.shutdown(wait=True)
        finally:
            unregister()
            del pool
            stop_resource_tracker()


_SHARED: Any = None  # a local worker's copy of `shared`, set once by its initializer


def _init_local_worker(shared: Any, parent_pid: int) -> None:
    """A worker: SIGINT ignored (a terminal's Ctrl-C reaches the whole process group; the parent
    decides and terminates the workers), and it exits by itself if the parent dies (kill -9)."""
    import signal
    import threading

    global _SHARED
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def watch_parent() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch_parent, name="opa-parent-watch", daemon=True).start()
    _SHARED = shared


def _call_local(fn, item):
    return fn(_SHARED, item)


def stop_resource_tracker() -> None:
    """Stop (and reap) multiprocessing's resource tracker once no worker needs it, so it outlives
    nothing: it would otherwise linger until the interpreter exits and then be left unreaped."""
    import gc
    from multiprocessing import resource_tracker

    gc.collect()  # the pool's queues unregister their semaphores when collected
    try:
        resource_tracker._resource_tracker._stop()
    except Exception:
        pass


def _kill_workers(pool, hard: bool = False) -> None:
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        try:
            p.kill() if hard else p.terminate()
        except Exception:
            pass
    if hard:
        return
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.kill()
            p.join(timeout=5)


# --- Ray ------------------------------------------------------------------------------------------
@dataclass
class RayBackend:
    """Every item a Ray task of `cpus_per_task` CPUs. address: a running cluster ("auto": the one
    `ray start` started on this node, or "HOST:PORT" of its head); None starts a private local Ray
    instance of `local_cpus` CPUs for this run (and stops it after). A Ray instance already
    initialised in this process (tests) is used as it is and left running."""

    address: Optional[str] = None
    local_cpus: Optional[int] = None
    cpus_per_task: float = 1.0
    max_retries: int = 3  # a task whose worker died is run again, up to this many times
    object_store_memory: Optional[int] = None  # bytes, a private local instance only
    name: str = field(default="ray", init=False)
    _depth: int = field(default=0, init=False, repr=False)
    _owned: bool = field(default=False, init=False, repr=False)
    _unregister: Callable[[], None] = field(default=lambda: None, init=False, repr=False)

    def __enter__(self) -> "RayBackend":
        """Connect (or start the local instance); nested `with` blocks share one connection. An
        unreachable --address is a ValueError within about 30 s, before the caller writes anything."""
        if self._depth == 0:
            self._connect()
        self._depth += 1
        return self

    def __exit__(self, *exc) -> bool:
        self._depth -= 1
        if self._depth == 0 and self._owned:
            import ray

            ray.shutdown()
            self._owned = False
            self._unregister()
        return False

    def _connect(self) -> None:
        import signal
        import threading

        try:
            import ray
        except ImportError:
            raise ValueError("--backend ray needs the ray package: pip install -e \".[ray]\"") from None
        if self.address is not None:  # checked even when this process is connected already
            probe_address(self.address)
            try_connect(self.address)
        if ray.is_initialized():
            return
        # ray.init replaces the driver's SIGTERM handler with its own exit; the CLI's (Interrupted:
        # keep finished work, say how to resume) must stay in charge
        main = threading.current_thread() is threading.main_thread()
        old = signal.getsignal(signal.SIGTERM) if main else None
        try:
            if self.address is not None:
                ray.init(address=self.address, log_to_driver=False)
            else:
                ray.init(address="local", num_cpus=self.local_cpus, include_dashboard=False, log_to_driver=False,
                         object_store_memory=self.object_store_memory)
        except ConnectionError as exc:
            raise ValueError(f"--address {self.address}: could not connect to a Ray cluster there ({exc}); start one "
                             "with `ray start --head` or give the address `ray start --head` printed") from None
        finally:
            if main and old is not None:
                signal.signal(signal.SIGTERM, old)
        self._owned = True
        if self.address is None:  # a private instance: a second Ctrl-C (exit at once) must not orphan it
            from opa.cli.framework import on_second_signal

            self._unregister = on_second_signal(_kill_private_instance)

    def map_unordered(self, fn: Callable[[Any, Any], Any], shared: Any, items: Iterable) -> Iterator[Tuple[Any, Any]]:
        from concurrent.futures import as_completed

        import ray

        if not ray.is_initialized():
            raise RuntimeError("RayBackend.map_unordered outside `with backend:`")
        # pickled by us: a worker unpickles its own, writable copy (ray.get of a numpy array is a
        # read-only view into the object store, which e.g. scipy's Rotation.apply refuses); in a
        # list, so each task gets the reference and a worker process fetches it only once
        box = [ray.put(pickle.dumps(shared, protocol=pickle.HIGHEST_PROTOCOL))]
        task = ray.remote(opa_task).options(num_cpus=self.cpus_per_task, max_retries=self.max_retries,
                                           runtime_env={"env_vars": dict(SINGLE_THREAD_ENV)})
        refs = {task.remote(fn, box, item): item for item in items}
        # waited on as concurrent.futures in Python, not in ray.wait: a signal arriving inside Ray's
        # C++ wait comes out as a bare KeyboardInterrupt and the CLI's Interrupted (which signal,
        # what was kept) would be lost
        futures = {ref.future(): ref for ref in refs}
        try:
            for fut in as_completed(futures):
                ref = futures.pop(fut)
                yield refs[ref], fut.result()
        except BaseException:
            for ref in futures.values():
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass
            raise


def _kill_private_instance() -> None:
    """SIGKILL the processes of the Ray instance this process started and all their descendants
    (workers, agents): what a second signal does instead of `ray.shutdown()`, which needs RPCs."""
    import signal

    import ray

    node = getattr(ray._private.worker, "_global_node", None)
    if node is None:
        return
    roots = {int(info.process.pid) for infos in node.all_processes.values() for info in infos if info.process}
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    doomed, frontier = set(roots), set(roots)
    while frontier:
        frontier = {pid for pid, pp in parent.items() if pp in frontier and pid not in doomed}
        doomed |= frontier
    for pid in doomed:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


_RAY_SHARED: dict = {}  # a Ray worker's `shared`, by object id: fetched once per process and run


def opa_task(fn, box, item):
    """One item in a Ray worker process (its process title reads `ray::opa_task` while it runs)."""
    import ray

    key = box[0].hex()
    if key not in _RAY_SHARED:
        _RAY_SHARED.clear()
        _RAY_SHARED[key] = pickle.loads(ray.get(box[0]))
    return fn(_RAY_SHARED[key], item)


def probe_address(address: str) -> None:
    """A quick TCP connect to a Ray head's HOST:PORT, so a wrong --address is a clear ValueError in
    seconds (Ray's own connect retries for minutes on a closed port). "auto" is left to Ray, which
    fails at once when no cluster was started on this node."""
    parsed = split_address(address)
    if parsed is None:
        return
    host, port = parsed
    try:
        with socket.create_connection((host, port), timeout=CONNECT_PROBE_S):
            pass
    except OSError as exc:
        raise ValueError(f"--address {address}: no Ray head answers there ({exc.strerror or exc}); start one with "
                         "`ray start --head` on that node, or give the address it printed") from None


def try_connect(address: str, deadline_s: float = CONNECT_DEADLINE_S) -> None:
    """`ray.init(address)` in a child process, killed after `deadline_s`: ValueError if it does not
    connect (a port that is open but no Ray head, a firewall dropping packets, a version mismatch)."""
    import subprocess
    import sys

    code = "import sys, ray; ray.init(address=sys.argv[1], log_to_driver=False); ray.shutdown()"
    try:
        proc = subprocess.run([sys.executable, "-c", code, address], capture_output=True, text=True,
                              timeout=deadline_s)
    except subprocess.TimeoutExpired:
        raise ValueError(f"--address {address}: no Ray cluster answered within {deadline_s:.0f} s; check that "
                         "`ray start --head` runs there and the port is the one it printed") from None
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        raise ValueError(f"--address {address}: could not connect to a Ray cluster there "
                         f"({lines[-1] if lines else f'exit {proc.returncode}'}); start one with `ray start --head`")


def split_address(address: str) -> Optional[Tuple[str, int]]:
    """--address -> (host, port); None for "auto" and Ray Client's ray://...; ValueError otherwise."""
    if address == "auto" or address.startswith("ray://"):
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not host.strip("[]") or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--address {address!r}: expected 'auto' or HOST:PORT of a Ray head (e.g. 10.0.0.5:6379)")
    return host.strip("[]"), int(port)


def make_backend(backend: str, address: Optional[str], workers: int) -> Any:
    """--backend / --address / --workers -> a backend (ValueError for a bad combination)."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "local":
        if address is not None:
            raise ValueError("--address is for --backend ray (the Ray cluster to run on); drop it or add --backend ray")
        return LocalBackend(workers)
    if address is not None:
        split_address(address)  # the format now; reachability when connecting, before any work
    return RayBackend(address=address, local_cpus=workers)
