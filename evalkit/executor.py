"""The one executor every parallel stage uses (generation, scoring, rendering).

Local worker processes by default (``workers=N``); Dask's distributed scheduler when a scheduler
address is given (``scheduler="tcp://host:8786"``), so a study that outgrows one machine runs the
same stages on a cluster. Work is a module-level function applied to picklable items; results come
back as they finish, each with its item's index, so a stage can write every result atomically the
moment it exists (a killed run then loses at most the items in flight).

Per-process state that is expensive to build (a renderer, a loaded model) is kept with
:func:`worker_state`, which works the same in local processes and on Dask workers.

``evalkit pipeline`` runs its stages inside :func:`shared`: every stage that asks :func:`executor`
for the same workers gets the one executor, so the worker processes start (and import torch) once
per run instead of once per stage, and what they keep in :func:`worker_state` outlives a stage.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, TypeVar

from evalkit.errors import EvalkitError

T = TypeVar("T")
R = TypeVar("R")

_STATE: dict[Any, Any] = {}
WORKER_DEATHS = 2  # pools a call may lose to dying workers before it gives up


def worker_state(key: Any, factory: Callable[[], T]) -> T:
    """The per-process object for ``key``, built by ``factory`` on first use in this process."""
    if key not in _STATE:
        _STATE[key] = factory()
    return _STATE[key]


class Progress:
    """A one-line progress bar on stderr (tqdm when the stream is a terminal, plain lines otherwise)."""

    def __init__(self, total: int, desc: str = "", enabled: bool = True):
        self.total, self.desc, self.done = total, desc, 0
        self._bar = None
        self._last = -1
        self.enabled = enabled and total > 0
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="item", leave=True, dynamic_ncols=True)

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        step = max(1, self.total // 10)  # logs: a line every 10 %, not a flood
        if self.done == self.total or self.done // step != self._last:
            self._last = self.done // step
            print(f"{self.desc}: {self.done}/{self.total}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class Executor:
    """Runs ``fn(item)`` for many items: in this process (1 worker), in local processes, or on Dask.

    ``workers``: local processes (1 = in-process, no pickling; useful for debugging).
    ``scheduler``: a Dask scheduler address; when given, ``workers`` is ignored.
    """

    workers: int = 1
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise EvalkitError(f"--workers must be at least 1, got {self.workers}")
        self._pool: ProcessPoolExecutor | None = None
        self._client = None

    # The pool (or Dask client) lives until close(), so successive imap calls reuse the workers and
    # whatever they keep in worker_state (a loaded model, a renderer) instead of starting afresh.
    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def kind(self) -> str:
        return "dask" if self.scheduler else ("local" if self.workers > 1 else "inline")

    def imap(self, fn: Callable[[T], R], items: Sequence[T] | Iterable[T], *, desc: str = "",
             progress: bool = True) -> Iterator[tuple[int, R]]:  # fmt: skip
        """Yield ``(index, fn(items[index]))`` as results finish (any order)."""
        items = list(items)
        with Progress(len(items), desc, progress) as bar:
            if not items:
                return
            if self.scheduler:
                yield from self._dask(fn, items, bar)
            elif self.workers == 1 or len(items) == 1:
                for i, item in enumerate(items):
                    yield i, fn(item)
                    bar.update()
            else:
                yield from self._local(fn, items, bar)

    def map(self, fn: Callable[[T], R], items: Sequence[T] | Iterable[T], *, desc: str = "",
            progress: bool = True) -> list[R]:  # fmt: skip
        """Results in the order of ``items``."""
        items = list(items)
        out: list[Any] = [None] * len(items)
        for i, r in self.imap(fn, items, desc=desc, progress=progress):
            out[i] = r
        return out

    def start(self) -> None:
        """Start the local worker processes now (they otherwise start with the first work item);
        returns at once, they import in the background."""
        if self.kind == "local" and self._pool is None:
            self._pool = process_pool(self.workers)
            for _ in range(self.workers):  # a task no idle worker can take starts a new process
                self._pool.submit(_started)

    def _local(self, fn, items, bar) -> Iterator[tuple[int, Any]]:
        """Items on the local workers. A worker that dies (a crash in native code, the kernel's
        out-of-memory killer) breaks the pool: a fresh one takes the items not yet done, up to
        :data:`WORKER_DEATHS` times in one call (every stage's items may run twice: each writes
        its files atomically); after that the call stops with a one-line error, its finished
        items kept."""
        todo = list(range(len(items)))
        deaths = 0
        while todo:
            if self._pool is None:
                self._pool = process_pool(self.workers)
            pending = {self._pool.submit(fn, items[i]): i for i in todo}
            try:
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        result = fut.result()  # a dead worker raises here, its item still pending
                        i = pending.pop(fut)
                        yield i, result
                        bar.update()
                todo = []
            except BrokenProcessPool as exc:
                deaths += 1
                todo = sorted(pending.values())
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
                if deaths > WORKER_DEATHS:
                    raise EvalkitError(f"a worker process died {deaths} times ({exc}); {len(items) - len(todo)} of "
                                       f"{len(items)} items finished and are kept: run the command again to go "
                                       "on") from None  # fmt: skip
                print(f"evalkit: a worker process died ({exc}); {len(todo)} items go to fresh workers",
                      file=sys.stderr, flush=True)  # fmt: skip
            finally:
                for fut in pending:
                    fut.cancel()

    def _dask(self, fn, items, bar) -> Iterator[tuple[int, Any]]:
        if self._client is None:
            try:
                from distributed import Client
            except ImportError:
                raise EvalkitError("--scheduler needs Dask: pip install 'evalkit[dask]'") from None
            try:
                self._client = Client(self.scheduler, timeout="10s")
            except OSError as exc:
                raise EvalkitError(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
        from distributed import as_completed

        futures = self._client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            yield index[fut.key], fut.result()
            bar.update()


def process_pool(workers: int) -> ProcessPoolExecutor:
    """Local worker processes, each on one thread: spawned, not forked (forking a process that
    already runs torch's thread pools can deadlock). Every pool of the project comes from here."""
    ctx = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker)


_SHARED: list[Executor] = []


@contextlib.contextmanager
def shared(workers: int, scheduler: str | None = None) -> Iterator[Executor]:
    """Within this block, :func:`executor` with these ``workers`` (and ``scheduler``) hands out this
    one executor instead of a fresh one; it closes when the block ends. Its local workers start
    at once, so their start-up overlaps whatever the caller does before the first work item."""
    with Executor(workers, scheduler) as ex:
        ex.start()
        _SHARED.append(ex)
        try:
            yield ex
        finally:
            _SHARED.remove(ex)


@contextlib.contextmanager
def executor(workers: int = 1, scheduler: str | None = None) -> Iterator[Executor]:
    """The executor a stage runs its work on: the :func:`shared` one of these ``workers`` if there is
    one (left open for the next stage), else a new one, closed when the block ends."""
    for ex in reversed(_SHARED):
        if ex.workers == workers and ex.scheduler == scheduler:
            yield ex
            return
    with Executor(workers, scheduler) as ex:
        yield ex


def _started() -> bool:
    return True


def _init_worker() -> None:
    # Each worker process uses one thread: N processes x N threads would oversubscribe the cores.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
