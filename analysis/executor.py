"""One interface for running an experiment's independent tasks (trials, grid points).

``executor.map(fn, tasks)`` returns ``[fn(t) for t in tasks]`` in task order, however the work was spread:

- :class:`InProcess` (the default): one after the other in this process (JAX already uses every core).
- :class:`ProcessPool`: a local pool of ``workers`` processes (``spawn``: JAX does not survive ``fork``).
- :class:`RayExecutor`: Ray tasks on a cluster (``--executor ray --address HOST:PORT``) or a local Ray
  instance (``address=None``); needs the ``ray`` extra.

``fn`` must be a module-level function and each task and result picklable (they cross process boundaries;
nothing is written to disk this way). Tasks carry their own seeds, derived from the config
(:func:`psirl.analysis.methods.trial_key`), so every executor gives the same numbers.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol

EXECUTORS = ("inprocess", "process", "ray")


class Executor(Protocol):
    name: str

    def map(self, fn: Callable, tasks: Sequence, *, on_done: Callable[[int, Any], None] | None = None) -> list:
        """``[fn(t) for t in tasks]``; ``on_done(index, result)`` is called as each task finishes."""
        ...


class InProcess:
    """Run tasks one after another in this process."""

    name = "inprocess"

    def map(self, fn, tasks, *, on_done=None) -> list:
        out = []
        for i, task in enumerate(tasks):
            out.append(fn(task))
            if on_done is not None:
                on_done(i, out[-1])
        return out


class ProcessPool:
    """Run tasks in a local pool of ``workers`` spawned processes."""

    name = "process"

    def __init__(self, workers: int = 2):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)

    def map(self, fn, tasks, *, on_done=None) -> list:
        out: list[Any] = [None] * len(tasks)
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=self.workers, mp_context=context) as pool:
            futures = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
            for future in as_completed(futures):
                i = futures[future]
                out[i] = future.result()
                if on_done is not None:
                    on_done(i, out[i])
        return out


class RayExecutor:
    """Run tasks as Ray tasks. ``address=None`` starts (or reuses) a local instance; ``num_cpus`` applies
    to a local instance only; ``cpus_per_task`` is what each task reserves."""

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, cpus_per_task: float = 1):
        try:
            import ray
        except ImportError as err:
            raise ImportError("the ray executor needs the 'ray' extra: pip install -e '.[ray]'") from err
        self._ray = ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"address": address, "ignore_reinit_error": True, "log_to_driver": True}
            if address is None and num_cpus is not None:
                kwargs["num_cpus"] = int(num_cpus)
            ray.init(**kwargs)
        self.cpus_per_task = cpus_per_task

    def map(self, fn, tasks, *, on_done=None) -> list:
        ray = self._ray
        remote = ray.remote(num_cpus=self.cpus_per_task)(fn)
        refs = [remote.remote(t) for t in tasks]
        index = {ref: i for i, ref in enumerate(refs)}
        out: list[Any] = [None] * len(tasks)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            i = index[done[0]]
            out[i] = ray.get(done[0])
            if on_done is not None:
                on_done(i, out[i])
        return out


def make_executor(name: str = "inprocess", *, address: str | None = None, workers: int = 2) -> Executor:
    """The executor called ``name`` (one of :data:`EXECUTORS`)."""
    if name == "inprocess":
        return InProcess()
    if name == "process":
        return ProcessPool(workers)
    if name == "ray":
        return RayExecutor(address)
    raise ValueError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)}")


def add_executor_arguments(parser) -> None:
    """``--executor``, ``--address``, ``--workers`` for an experiment's command line."""
    parser.add_argument("--executor", choices=EXECUTORS, default="inprocess", help="where tasks run")
    parser.add_argument("--address", default=None, help="Ray cluster address (with --executor ray)")
    parser.add_argument("--workers", type=int, default=2, help="processes (with --executor process)")


def executor_from_args(args) -> Executor:
    if args.address is not None and args.executor != "ray":
        raise ValueError("--address needs --executor ray")
    return make_executor(args.executor, address=args.address, workers=args.workers)
