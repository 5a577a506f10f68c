"""Where the pipeline's work runs: in this process, in worker processes of this machine, or as Ray tasks.

A stage is a list of :class:`Job`: a module-level function of a folder (the root of the job's relative paths: a
run folder, or a dataset folder), with the paths it reads and the paths it writes, in the order in which they
must land (the last one marks the job as done: a model, an evaluation's episodes file, a task's dataset). A
backend changes where the jobs run, never what they write:

- :class:`SerialBackend`: one after the other, in this process;
- :class:`ProcessBackend`: ``n_jobs`` spawned worker processes of this machine, writing into the folder itself;
- :class:`RayBackend`: Ray tasks with resource requests, on a local Ray or an existing cluster. Workers need no
  shared filesystem: a worker receives the files its job reads, runs the job in a scratch folder and sends back
  what it wrote; the driver puts it in place with the rules of the local backends (a file under a temporary name,
  renamed when complete; a folder likewise; what a job removed is removed only after everything else landed).
  Checkpoints come back while a training runs (:meth:`Notify.files`), so an interrupted Ray run goes on from them
  with either backend.

Every job runs with the same number of torch threads whatever the backend (default 1): torch's float reductions
depend on it, and with it fixed the same job gives the same numbers serially, in processes and on Ray.

Why one module of this length: the three backends share one contract (the file rules above) and its tests;
kept together, a change to the contract is one diff.
"""

from __future__ import annotations

import abc
import importlib.util
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from sb3_dora.atomic import written_atomically

#: The backends of ``sb3-dora run --backend`` (``local``: serial for one job, else processes).
BACKENDS = ("local", "ray")
#: torch threads per job unless told otherwise.
DEFAULT_THREADS = 1


class Notify:
    """What a running job tells its backend: progress, and files that are ready to be sent where the run lives
    (a no-op where the job writes into the run folder itself).

    :param progress: called with a number of new progress units
    :param files: called with paths (relative to the job's root) to send now
    """

    def __init__(
        self, progress: Callable[[int], None] | None = None, files: Callable[[Sequence[str]], None] | None = None
    ) -> None:
        self._progress = progress
        self._files = files

    def progress(self, n: int) -> None:
        """Report ``n`` new progress units (transitions, ...)."""
        if self._progress is not None:
            self._progress(int(n))

    def files(self, paths: Sequence[str]) -> None:
        """Send the current state of these paths (files or folders; absent ones are removed there)."""
        if self._files is not None:
            self._files(list(paths))


@dataclass(frozen=True)
class Job:
    """One unit of work of a stage.

    :param name: what it is, for messages (``"train dora seed 0"``)
    :param fn: a module-level function called as ``fn(root, *args, notify=notify)``
    :param args: its arguments (picklable)
    :param reads: paths under the root that it reads (files or folders; absent ones are skipped)
    :param writes: paths under the root that it creates, replaces or removes, in landing order (the last marks
        it as done)
    :param units: progress units of the whole job (the bar advances by what it did not report itself)
    :param gpus: GPUs it asks for (Ray's resource request)
    """

    name: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    reads: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    units: int = 1
    gpus: float = 0.0


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` torch threads, then put the previous number back."""
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@dataclass
class Backend(abc.ABC):
    """The common part of the backends: how many torch threads each job gets.

    :param threads: torch threads per job
    """

    threads: int = DEFAULT_THREADS

    def in_parallel(self, n_jobs: int) -> bool:
        """:return: whether this many jobs run side by side or elsewhere (then they draw no progress bars of
        their own: one bar goes over the jobs)."""
        return False

    @abc.abstractmethod
    def run(self, root: str | os.PathLike, jobs: Sequence[Job], bar: tqdm | None = None) -> None:
        """Run the jobs; return when all have finished, or raise the first job's error.

        :param root: the folder the jobs' paths are relative to
        :param jobs: the jobs
        :param bar: a progress bar over the jobs' units, or None
        """


class _Progress:
    """Advance a bar by the units a job reports, and by what it left unreported when it finishes."""

    def __init__(self, jobs: Sequence[Job], bar: tqdm | None) -> None:
        self.jobs, self.bar = jobs, bar
        self.reported = [0] * len(jobs)

    def add(self, index: int, n: int) -> None:
        n = min(n, self.jobs[index].units - self.reported[index])
        self.reported[index] += n
        if self.bar is not None and n > 0:
            self.bar.update(n)

    def finish(self, index: int) -> None:
        self.add(index, self.jobs[index].units - self.reported[index])


@dataclass
class SerialBackend(Backend):
    """Every job in this process, one after the other."""

    def run(self, root: str | os.PathLike, jobs: Sequence[Job], bar: tqdm | None = None) -> None:
        progress = _Progress(jobs, bar)
        for index, job in enumerate(jobs):
            with torch_threads(self.threads):
                job.fn(Path(root), *job.args, notify=Notify(lambda n, i=index: progress.add(i, n)))
            progress.finish(index)


def _process_init(threads: int) -> None:
    torch.set_num_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt does


class JobInterrupted(Exception):
    """A job in a worker process was stopped by Ctrl-C or SIGTERM (after writing its checkpoint, if it keeps one).

    An ``Exception``, unlike the ``KeyboardInterrupt`` it replaces, so that the pool sends it back to the parent
    (which raises it there as a ``KeyboardInterrupt`` with the job's message) instead of the worker dying with it.
    """


def _process_job(root: str, job: Job, index: int, queue: Any) -> None:
    try:
        job.fn(Path(root), *job.args, notify=Notify(lambda n: queue.put((index, n))))
    except KeyboardInterrupt as stop:  # a checkpointer's TrainingInterrupted among them
        raise JobInterrupted(f"{job.name}: {stop}" if str(stop) else f"{job.name}: interrupted") from None


@dataclass
class ProcessBackend(Backend):
    """Jobs in ``n_jobs`` spawned worker processes of this machine, one process per job.

    On Ctrl-C or an error the workers are stopped with SIGTERM, which makes a training write its checkpoint.

    :param n_jobs: worker processes
    """

    n_jobs: int = 2

    def __post_init__(self) -> None:
        if int(self.n_jobs) < 1:
            raise ValueError(f"n_jobs must be at least 1, got {self.n_jobs}.")

    def in_parallel(self, n_jobs: int) -> bool:
        return min(int(self.n_jobs), n_jobs) > 1

    def run(self, root: str | os.PathLike, jobs: Sequence[Job], bar: tqdm | None = None) -> None:
        if not self.in_parallel(len(jobs)):  # one at a time: no worker process needed
            SerialBackend(self.threads).run(root, jobs, bar)
            return
        progress = _Progress(jobs, bar)
        # spawn, not fork: a forked torch or MuJoCo can hang; one process per job keeps jobs independent.
        context = multiprocessing.get_context("spawn")
        with context.Manager() as manager:
            queue = manager.Queue()

            def drain() -> None:
                while not queue.empty():
                    progress.add(*queue.get())

            n_workers = min(int(self.n_jobs), len(jobs))
            pool = context.Pool(n_workers, initializer=_process_init, initargs=(self.threads,), maxtasksperchild=1)
            try:
                results = [pool.apply_async(_process_job, (str(root), job, i, queue)) for i, job in enumerate(jobs)]
                finished = set()
                while len(finished) < len(results):
                    time.sleep(0.2)
                    drain()
                    for index, result in enumerate(results):
                        if index not in finished and result.ready():
                            try:
                                result.get()  # re-raises the job's error here
                            except JobInterrupted as stop:  # a worker alone got the signal: the run stops too
                                raise KeyboardInterrupt(str(stop)) from None
                            finished.add(index)
                            drain()
                            progress.finish(index)
                pool.close()
            except BaseException:
                # Interrupted or failed: stop every worker now (SIGTERM: a training writes its checkpoint first).
                # Unfinished work was never renamed into place; the next run goes on from what was.
                pool.terminate()
                raise
            finally:
                pool.join()


# ---------------------------------------------------------------------------------------------------- Ray


def pack(root: Path, path: str) -> dict[str, Any] | None:
    """The content of one path under ``root``, to send to another machine.

    :return: ``{"file": bytes}``, ``{"folder": {relative path: bytes}}``, or None when the path is absent
    """
    full = root / path
    if full.is_file():
        return {"file": full.read_bytes()}
    if full.is_dir():
        return {"folder": {str(p.relative_to(full)): p.read_bytes() for p in sorted(full.rglob("*")) if p.is_file()}}
    return None


def unpack(root: Path, path: str, content: dict[str, Any] | None) -> None:
    """Put one packed path under ``root`` as it was packed, atomically: a file under a temporary name, a folder
    built beside its final name and swapped in; None removes the path.

    :param root: the folder
    :param path: the path under it
    :param content: from :func:`pack`
    """
    full = root / path
    if content is None:
        if full.is_dir():
            shutil.rmtree(full)
        else:
            full.unlink(missing_ok=True)
        return
    if "file" in content:
        with written_atomically(full) as tmp:
            tmp.write_bytes(content["file"])
        return
    full.parent.mkdir(parents=True, exist_ok=True)
    # The collection's clean-up (``.tmp-NAME-PID-...``) removes such a folder left by a dead process.
    tmp = full.with_name(f".tmp-{full.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    old = full.with_name(f"{tmp.name}.old")
    try:
        tmp.mkdir()
        for relative, data in content["folder"].items():
            (tmp / relative).parent.mkdir(parents=True, exist_ok=True)
            (tmp / relative).write_bytes(data)
        if full.exists():
            os.rename(full, old)
        os.rename(tmp, full)
    finally:
        if old.exists() and not full.exists():  # the swap failed half-way: the previous folder goes back
            os.rename(old, full)
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def land(root: Path, writes: dict[str, dict[str, Any] | None]) -> None:
    """Put a job's packed writes in place in their order; removals come last, so that an interruption never
    leaves less than there was (a checkpoint is removed only after the model it led to has landed).

    :param root: the folder
    :param writes: path -> packed content (None: remove), in landing order
    """
    for path, content in writes.items():
        if content is not None:
            unpack(root, path, content)
    for path, content in writes.items():
        if content is None:
            unpack(root, path, None)


def _ray_job(job: Job, index: int, queue: Any, threads: int, *read_contents: dict[str, Any] | None) -> dict:
    """A Ray task: the job in a scratch folder holding what it reads.

    :return: its packed writes; a written path that is absent is removed at home only if home had it (the job
        received it, or sent it early: the job removed it), never because the job did not touch it
    """
    with tempfile.TemporaryDirectory(prefix="sb3-dora-") as scratch:
        root = Path(scratch)
        received = set()
        for path, content in zip(job.reads, read_contents, strict=True):
            if content is not None:
                unpack(root, path, content)
                received.add(path)

        def packed(paths: Sequence[str]) -> dict[str, dict[str, Any] | None]:
            contents = {p: pack(root, p) for p in paths}
            return {p: c for p, c in contents.items() if c is not None or p in received}

        def send(paths: Sequence[str]) -> None:
            contents = packed(paths)
            queue.put(("files", index, contents))
            received.update(p for p, c in contents.items() if c is not None)  # home has them now

        with torch_threads(threads):
            job.fn(root, *job.args, notify=Notify(lambda n: queue.put(("progress", index, n)), send))
        return packed(job.writes)


def require_ray() -> Any:
    """:return: the ``ray`` module. :raises ValueError: naming the extra that installs it, when it is missing."""
    if importlib.util.find_spec("ray") is None:
        raise ValueError('The Ray backend needs Ray, which is not installed: pip install "sb3-dora[ray]"')
    import ray

    return ray


@dataclass
class RayBackend(Backend):
    """Jobs as Ray tasks (``threads`` CPUs each, and the GPUs a job asks for), on the Ray at ``address``.

    A Ray that is already initialised in this process is used as it is; otherwise one is started (``address``
    None: a local Ray on this machine's CPUs, or ``num_cpus`` of them) and shut down at the end.

    :param address: an existing cluster's address (``"ray://head:10001"``, ``"auto"``), or None for a local Ray
    :param num_cpus: CPUs of a local Ray (default all of this machine's)
    """

    address: str | None = None
    num_cpus: int | None = None

    def __post_init__(self) -> None:
        require_ray()  # before any work, not after it

    def in_parallel(self, n_jobs: int) -> bool:
        return True

    def run(self, root: str | os.PathLike, jobs: Sequence[Job], bar: tqdm | None = None) -> None:
        if not jobs:
            return
        ray = require_ray()
        from ray.util.queue import Queue

        root = Path(root)
        started = not ray.is_initialized()
        if started:
            options = {"num_cpus": self.num_cpus} if self.address is None else {}
            sigterm = signal.getsignal(signal.SIGTERM)
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False, **options)
            if sigterm is not None and threading.current_thread() is threading.main_thread():
                # ray.init makes SIGTERM exit the process at once; the command's own handling (that of Ctrl-C:
                # cancel the tasks, land the checkpoints that came back, exit 130 with its message) stays.
                signal.signal(signal.SIGTERM, sigterm)
        try:
            self._check_resources(ray, jobs)
            self._run(ray, Queue(), root, jobs, _Progress(jobs, bar))
        finally:
            if started:
                ray.shutdown()

    def _check_resources(self, ray: Any, jobs: Sequence[Job]) -> None:
        """A job that asks for more CPUs or GPUs than any Ray node has would wait for ever. On a local Ray (no
        ``address``) that is refused before any job starts; on a cluster, whose autoscaler may add nodes, it is a
        warning."""
        asked = {"CPU": float(self.threads), "GPU": max(job.gpus for job in jobs)}
        nodes = [node.get("Resources", {}) for node in ray.nodes() if node.get("Alive", True)]
        most = {kind: max((node.get(kind, 0.0) for node in nodes), default=0.0) for kind in asked}
        short = [kind for kind, n in asked.items() if n > most[kind]]
        if not short:
            return
        where = "the local Ray" if self.address is None else f"the Ray at {self.address}"
        message = "; ".join(
            f"the jobs ask Ray for {asked[k]:g} {k}(s) each and no node of {where} has more than {most[k]:g}"
            for k in short
        )
        if self.address is None:
            raise ValueError(
                f"{message[0].upper()}{message[1:]}: train on the CPU (--device cpu), ask for fewer --threads, or "
                "give --ray-address of a cluster that has them."
            )
        warnings.warn(f"{message}: they wait until the cluster has such a node.", UserWarning, stacklevel=3)

    def _run(self, ray: Any, queue: Any, root: Path, jobs: Sequence[Job], progress: _Progress) -> None:
        shared: dict[str, Any] = {}  # one object per read path: the data go to the object store once
        for job in jobs:
            for path in job.reads:
                if path not in shared:
                    shared[path] = ray.put(pack(root, path))
        task = ray.remote(_ray_job)
        refs = {
            task.options(num_cpus=self.threads, num_gpus=job.gpus).remote(
                job, index, queue, self.threads, *(shared[p] for p in job.reads)
            ): index
            for index, job in enumerate(jobs)
        }
        done: set[int] = set()

        def drain() -> None:
            while not queue.empty():
                kind, index, payload = queue.get()
                if index in done:
                    continue  # the job's final writes have landed: an older checkpoint must not follow them
                if kind == "progress":
                    progress.add(index, payload)
                else:
                    land(root, payload)

        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                drain()
                for ref in ready:
                    index = refs[ref]
                    writes = ray.get(ref)  # re-raises the job's error here
                    land(root, writes)
                    done.add(index)
                    progress.finish(index)
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            drain()  # the checkpoints that arrived meanwhile
            raise


def make_backend(
    backend: str = "local", n_jobs: int = 1, threads: int = DEFAULT_THREADS, ray_address: str | None = None
) -> Backend:
    """The backend of a run.

    :param backend: ``"local"`` (serial for ``n_jobs`` 1, else worker processes) or ``"ray"``
    :param n_jobs: local worker processes (Ray without an address: jobs at once on the local Ray)
    :param threads: torch threads per job
    :param ray_address: the Ray cluster's address (``--ray-address``), default a local Ray
    :return: the backend
    :raises ValueError: for an unknown backend, bad numbers, or Ray missing
    """
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}: use one of {', '.join(BACKENDS)}.")
    if int(threads) < 1 or int(n_jobs) < 1:
        raise ValueError(f"n_jobs and threads must be at least 1, got n_jobs={n_jobs}, threads={threads}.")
    if backend == "ray":
        cpus = None if ray_address else int(n_jobs) * int(threads)  # a local Ray runs n_jobs jobs at once
        return RayBackend(threads=int(threads), address=ray_address, num_cpus=cpus)
    if ray_address is not None:
        raise ValueError("--ray-address needs --backend ray.")
    if int(n_jobs) == 1:
        return SerialBackend(threads=int(threads))
    return ProcessBackend(threads=int(threads), n_jobs=int(n_jobs))


__all__ = [
    "BACKENDS",
    "Backend",
    "Job",
    "JobInterrupted",
    "Notify",
    "ProcessBackend",
    "RayBackend",
    "SerialBackend",
    "make_backend",
    "torch_threads",
]
