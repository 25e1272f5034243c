"""Where many independent tasks run: a local process pool (the default) or a Ray cluster.

A dataset's scenes and an evaluation campaign's episodes are independent, seeded tasks, so they need
nothing from a distributed engine but "run this function on each of these, on whatever processes there
are, and tell me what came back". :class:`Executor` gives exactly that, on two engines with one behaviour:

- **Per-worker state.** ``setup(*setup_args)`` runs once in each worker process before its first task (a
  renderer with its EGL context, a detector's weights) and ``fn(task)`` finds the state there. Locally it is
  the pool's initializer; on Ray a worker process is reused across tasks, so the first task it gets runs the
  setup and the later ones find it done.
- **Environment.** ``env`` (MUJOCO_GL, TWIN_PARTS_DIR, thread counts) is set in every worker before setup:
  on Ray through the job's ``runtime_env``, so workers on other machines get it too.
- **Retry once, report, never drop.** A task that raises is run once more; one that raises again comes back
  as a :class:`TaskFailure` naming its key (the seed or scene) and the error. A worker process that dies
  counts as its task raising (on Ray; a dead local pool process breaks the pool and is raised as an
  :class:`OutputError`, as before).
- **Ctrl-C** (or any exception in the caller's loop, or leaving it early) cancels the tasks not started:
  the generator's ``finally`` runs on KeyboardInterrupt and on close. Locally the tasks already running
  finish and are lost to the caller (their files, written to a temporary name and renamed, are complete or
  absent); on Ray they are cancelled too. What the caller received before stays its own.

Results come in completion order, each with its task, so that a caller can count, write and show progress
as they arrive. Ray is an optional dependency (``pip install 'twin[ray]'``): :func:`make_executor` says how to
install it when it is missing.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import pickle
import signal
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from twin.errors import ConfigError, OutputError

#: The executors ``--executor`` takes.
EXECUTORS = ("local", "ray")
#: A task is tried this many times in all (the first run and one retry) before it is reported failed.
ATTEMPTS = 2


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised on every attempt.

    Attributes:
        key: What names the task to a person (an episode's seed, a dataset scene).
        task: The task itself.
        error: ``"ExceptionType: message"`` of the last attempt.
        attempts: How often it ran.
    """

    key: Any
    task: Any
    error: str
    attempts: int

    def to_dict(self) -> dict:
        return {"key": self.key, "error": self.error, "attempts": self.attempts}


@dataclass(frozen=True)
class TaskDone:
    """A task's result (``attempts`` > 1: it raised before and the retry succeeded)."""

    key: Any
    task: Any
    result: Any
    attempts: int


Outcome = TaskDone | TaskFailure


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


# ---- worker side: the per-process state both engines share ---------------------------------------

_setup_done: set[str] = set()


def _setup_key(setup: Callable | None, setup_args: tuple) -> str:
    name = f"{getattr(setup, '__module__', '')}.{getattr(setup, '__qualname__', '')}"
    return hashlib.sha256(name.encode() + pickle.dumps(setup_args)).hexdigest()


def _setup(setup: Callable | None, setup_args: tuple, env: dict[str, str]) -> None:
    os.environ.update(env)
    if setup is not None:
        setup(*setup_args)


def _local_init(setup: Callable | None, setup_args: tuple, env: dict[str, str]) -> None:
    # Ctrl-C is the parent's to handle (it cancels what has not started); a worker interrupted mid-task
    # would only turn its task into a failure.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _setup(setup, setup_args, env)


def _call(fn: Callable, task: Any, setup: Callable | None, setup_args: tuple, env: dict[str, str]) -> Any:
    """One task in a Ray worker: the setup if this process has not run it (for these arguments), then
    ``fn(task)``. Ray reuses a worker process for many tasks, so the setup runs about once per process."""
    key = _setup_key(setup, setup_args) + _setup_key(None, tuple(sorted(env.items())))
    if key not in _setup_done:
        _setup(setup, setup_args, env)
        _setup_done.clear()  # a setup replaces the state of another one (one renderer per process)
        _setup_done.add(key)
    return fn(task)


# ---- the executors --------------------------------------------------------------------------------


class Executor:
    """Runs ``fn`` over tasks on some processes; see the module docstring for the behaviour both share."""

    name = ""

    def __init__(self, workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ConfigError(f"workers must be a whole number >= 1, got {workers!r}")
        self.workers = workers

    def run(
        self,
        fn: Callable[[Any], Any],
        tasks: Iterable[Any],
        *,
        setup: Callable | None = None,
        setup_args: tuple = (),
        env: dict[str, str] | None = None,
        key: Callable[[Any], Any] = lambda task: task,
    ) -> Generator[Outcome, None, None]:
        """Yield a :class:`TaskDone` or :class:`TaskFailure` per task, in completion order.

        Args:
            fn: A module-level function (it is pickled by reference): ``fn(task) -> result``.
            tasks: The tasks (picklable).
            setup: Run once per worker process before its first task, with ``setup_args``.
            env: Environment variables set in every worker before ``setup``.
            key: Names a task in a failure report (default: the task itself).
        """
        raise NotImplementedError

    def describe(self) -> str:
        return f"{self.name} ({self.workers} workers)"

    def close(self) -> None:
        """Release what the executor started (a local Ray instance); a no-op locally."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """A spawn process pool on this machine (no EGL context may cross a fork); 1 worker: this process."""

    name = "local"

    def run(self, fn, tasks, *, setup=None, setup_args=(), env=None, key=lambda task: task):
        tasks = list(tasks)
        env = dict(env or {})
        if not tasks:
            return
        processes = min(self.workers, len(tasks))
        if processes == 1:
            yield from self._inline(fn, tasks, setup, setup_args, env, key)
            return
        # concurrent.futures rather than multiprocessing.Pool: a worker that dies (out of memory, a GL crash)
        # raises BrokenProcessPool here instead of hanging the run.
        pool = ProcessPoolExecutor(
            processes,
            mp_context=mp.get_context("spawn"),
            initializer=_local_init,
            initargs=(setup, setup_args, env),
        )
        attempts: dict[Future, tuple[Any, int]] = {}
        try:
            for task in tasks:
                attempts[pool.submit(fn, task)] = (task, 1)
            pending = set(attempts)
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    task, n = attempts.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool as exc:
                        raise OutputError(
                            f"a worker process died ({exc}); what finished is kept, re-run the same command to resume"
                        ) from exc
                    except Exception as exc:
                        if n < ATTEMPTS:
                            retry = pool.submit(fn, task)
                            attempts[retry] = (task, n + 1)
                            pending.add(retry)
                        else:
                            yield TaskFailure(key(task), task, _describe(exc), n)
                        continue
                    yield TaskDone(key(task), task, result, n)
        finally:
            # Ctrl-C, an error or the caller leaving the loop: what has not started is cancelled, what runs
            # finishes (its files are written atomically).
            pool.shutdown(wait=True, cancel_futures=True)

    @staticmethod
    def _inline(fn, tasks, setup, setup_args, env, key) -> Iterator[Outcome]:
        _setup(setup, setup_args, env)
        for task in tasks:
            for n in range(1, ATTEMPTS + 1):
                try:
                    result = fn(task)
                except Exception as exc:
                    if n == ATTEMPTS:
                        yield TaskFailure(key(task), task, _describe(exc), n)
                    continue
                yield TaskDone(key(task), task, result, n)
                break


class RayExecutor(Executor):
    """Tasks on a Ray cluster (``address``: ``auto``, ``ray://HOST:PORT``), or on a Ray started here.

    Without an address a local Ray is started with ``workers`` CPUs (and shut down by :meth:`close`); with
    one, the cluster's CPUs run the tasks. An already initialised Ray (a test's, a notebook's) is used as it
    is. Each task asks for one CPU; at most twice the cluster's CPUs are queued at a time, so that Ctrl-C has
    little to cancel and a 100k-image dataset is not 100k objects in Ray's store at once.
    """

    name = "ray"

    def __init__(self, workers: int, address: str | None = None):
        super().__init__(workers)
        self.address = address
        self._started = False

    def _connect(self, env: dict[str, str]):
        import ray

        if not ray.is_initialized():
            kwargs: dict[str, Any] = {
                "runtime_env": {"env_vars": env},
                "include_dashboard": False,
                "log_to_driver": True,
            }
            if self.address:
                kwargs["address"] = self.address
            else:
                kwargs["num_cpus"] = self.workers
            try:
                ray.init(**kwargs)
            except ConnectionError as exc:
                raise ConfigError(
                    f"cannot reach the Ray cluster at {self.address!r} ({exc}): start one with `ray start --head` "
                    "(or give --ray-address ray://HOST:PORT), or leave --ray-address out for a Ray on this machine"
                ) from exc
            self._started = True
        return ray

    def run(self, fn, tasks, *, setup=None, setup_args=(), env=None, key=lambda task: task):
        tasks = list(tasks)
        env = dict(env or {})
        if not tasks:
            return
        ray = self._connect(env)
        # max_retries=0: a retry is ours (the same rule as locally); a dead worker raises here as its task.
        remote = ray.remote(num_cpus=1, max_retries=0)(_call)
        try:
            cpus = int(ray.cluster_resources().get("CPU", self.workers))
        except Exception:  # a client connection may not answer this; the window is only a queue length
            cpus = self.workers
        window = max(2 * cpus, 4)  # enough queued that no CPU waits, few enough to cancel quickly
        queue = list(reversed(tasks))
        running: dict[Any, tuple[Any, int]] = {}

        def submit(task, n):
            running[remote.remote(fn, task, setup, setup_args, env)] = (task, n)

        try:
            while queue or running:
                while queue and len(running) < window:
                    submit(queue.pop(), 1)
                ready, _ = ray.wait(list(running), num_returns=1)
                ref = ready[0]
                task, n = running.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:
                    cause = getattr(exc, "cause", None) or exc  # a RayTaskError wraps the task's own error
                    if n < ATTEMPTS:
                        submit(task, n + 1)
                    else:
                        yield TaskFailure(key(task), task, _describe(cause), n)
                    continue
                yield TaskDone(key(task), task, result, n)
        finally:
            for ref in running:
                ray.cancel(ref)

    def describe(self) -> str:
        where = self.address or f"started here with {self.workers} CPUs"
        return f"ray ({where})"

    def close(self) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False


def make_executor(name: str, workers: int, ray_address: str | None = None) -> Executor:
    """The executor ``--executor NAME`` asks for (``ray_address`` only with ``ray``)."""
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r}: choose one of {', '.join(EXECUTORS)}")
    if name == "local":
        if ray_address:
            raise ConfigError("--ray-address is for --executor ray (the local executor runs on this machine)")
        return LocalExecutor(workers)
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        raise ConfigError(
            "--executor ray needs Ray, an optional dependency: pip install 'twin[ray]' (or pip install ray) on this "
            "machine and on every cluster node"
        ) from exc
    return RayExecutor(workers, ray_address)


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def worker_env(names: Sequence[str] = ("MUJOCO_GL", "TWIN_PARTS_DIR")) -> dict[str, str]:
    """The variables of this process that decide what a worker computes (renderer, parts catalog)."""
    return {n: os.environ[n] for n in names if n in os.environ}
