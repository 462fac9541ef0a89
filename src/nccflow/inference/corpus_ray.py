"""The corpus run on Ray Data: :class:`nccflow.inference.corpus.FlowStatistics` in an actor pool (``pip install
'nccflow[ray]'``).

The corpus becomes a Ray dataset of ``{"id", "path"}`` rows, one per block, mapped by ``map_batches`` with an
actor pool: each actor loads the estimator once (a GPU per actor where the cluster has GPUs, else one CPU and one
torch thread), decodes its clips itself and writes their outputs and markers into the output folder, which must be
on a filesystem every node sees. The driver only lists the corpus, checks the markers and writes the table, so the
one-process run and this one share every line that computes a row.

Faults: a clip that cannot be read is a row (as in one process). A worker that dies (killed, out of memory) is
restarted, and its clip is tried once more (``max_task_retries=1``); a clip whose second try also kills its worker
is a row with status ``error`` and the run goes on (Ray Data's ``max_errored_blocks`` is lifted for the run). Each
actor holds one clip at a time, so a worker's death touches no other clip.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Iterator

from .corpus import COLUMNS, CorpusItem, FlowStatistics, _empty_row

__all__ = ["run_on_ray", "corpus_dataset"]

log = logging.getLogger("nccflow.inference.corpus")
WORKER_DIED = "WorkerDied: the worker processing this clip died twice (killed, or out of memory); rerun with " \
              "--retry-errors to try it again"


def _require_ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as e:
        from ..data.base import MissingDependencyError

        raise MissingDependencyError("--ray needs Ray Data: pip install 'nccflow[ray]'") from e
    return ray


def corpus_dataset(items: list[CorpusItem], out_dir, options: dict, actors: int, gpus_per_actor: float = 0.0,
                   cpus_per_actor: float = 1.0, fn=FlowStatistics):
    """The lazy Ray dataset of the rows of ``items``: one block per clip, ``fn`` (a callable class such as
    :class:`~nccflow.inference.corpus.FlowStatistics`, constructed with ``out_dir`` and ``options``) in a pool of
    ``actors``
    actors, each clip retried once if its worker dies. Rows have the columns of
    :data:`nccflow.inference.corpus.COLUMNS`."""
    ray = _require_ray()
    ds = ray.data.from_items([{"id": i.id, "path": i.path} for i in items], override_num_blocks=max(1, len(items)))
    threads = max(1, int(cpus_per_actor)) if not gpus_per_actor else None
    # One clip in flight per actor: Ray Data queues several by default, and a worker's death fails every task queued
    # on it, so a clip behind one that kills its worker twice would be lost with it (seen in this repository's test).
    one_at_a_time = {"max_tasks_in_flight_per_actor": 1}
    with warnings.catch_warnings():
        # Ray 2.61 deprecates remote arguments such as the retry limits in map_batches, with no named replacement yet;
        # without them a clip that kills its worker every time would be retried forever.
        warnings.filterwarnings("ignore", message=".*ray_remote_args.* is deprecated")
        return ds.map_batches(fn, fn_constructor_kwargs={"out_dir": str(out_dir), "num_threads": threads, **options},
                              batch_size=1, compute=ray.data.ActorPoolStrategy(size=actors, **one_at_a_time),
                              num_cpus=cpus_per_actor, num_gpus=gpus_per_actor, max_restarts=-1, max_task_retries=1)


def run_on_ray(items: list[CorpusItem], out_dir, options: dict, address: str | None = None,
               actors: int | None = None, fn=FlowStatistics, lost=None) -> Iterator[dict]:
    """Yield the row of every item as its clip finishes on Ray (any order); see the module docstring.

    Args:
        items: the clips to compute.
        out_dir: the corpus output folder (shared by every node).
        options: keyword arguments of :class:`~nccflow.inference.corpus.FlowStatistics` (checkpoint, formats, ...); a
            ``device`` of None means a GPU per actor where the cluster has GPUs, else the CPU.
        address: a cluster's address (``ray://host:10001``, ``host:6379``, ``auto``); None: ``ray.init()``'s
            default (``RAY_ADDRESS``, else a local instance on this machine's CPUs and GPUs). An already
            initialised Ray is used as it is and left running.
        actors: actors in the pool (default: one per GPU, else one per CPU).
        fn: the callable class (a subclass of :class:`~nccflow.inference.corpus.FlowStatistics`).
        lost: ``lost(item, message) -> row`` for a clip whose worker died on both tries (the corpus run records
            an error marker with :meth:`~nccflow.inference.corpus.FlowStatistics.record_error`); None: an error row
            only.
    """
    if not items:
        return
    ray = _require_ray()
    started = not ray.is_initialized()
    data_log = logging.getLogger("ray.data")
    level = data_log.level
    if started:  # the command's own instance: its progress bar says what Ray Data's INFO lines would
        ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        data_log.setLevel(logging.WARNING)
    context = ray.data.DataContext.get_current()
    saved = context.max_errored_blocks, context.enable_progress_bars
    try:
        resources = ray.cluster_resources()
        gpus, cpus = resources.get("GPU", 0.0), resources.get("CPU", 1.0)
        options = dict(options)
        use_gpu = gpus >= 1 and str(options.get("device") or "cuda").startswith("cuda")
        options["device"] = (options.get("device") or "cuda") if use_gpu else "cpu"
        n = actors or int(gpus if use_gpu else max(1, cpus))
        n = max(1, min(n, len(items)))
        context.max_errored_blocks = -1  # a clip that kills its worker twice is a row, not the end of the run
        context.enable_progress_bars = False  # the corpus bar counts clips
        ds = corpus_dataset(items, out_dir, options, n, gpus_per_actor=1.0 if use_gpu else 0.0,
                            cpus_per_actor=1.0, fn=fn)
        seen: set[str] = set()
        for row in ds.iter_rows():
            row = {k: _plain(row[k], t) for k, t in COLUMNS.items()}
            seen.add(row["id"])
            yield row
        for item in items:
            if item.id not in seen:
                if lost is not None:
                    yield lost(item, WORKER_DIED)
                else:
                    yield {**_empty_row(item), "status": "error", "error": WORKER_DIED}
    finally:
        context.max_errored_blocks, context.enable_progress_bars = saved
        if started:
            ray.shutdown()
            data_log.setLevel(level)


def _plain(value, kind):
    if kind is float:
        return math.nan if value is None else float(value)
    return kind(value)
