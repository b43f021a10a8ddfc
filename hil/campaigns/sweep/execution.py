"""Running a whole campaign: in this process, on a local process pool or on Dask.

Holds :func:`run_campaign`: it plans the batches (only the run ids missing from the
results file with ``resume``), runs them, and rewrites the Parquet file after every
completed batch, so a killed campaign loses at most the batches in flight. On Ctrl-C the
local pool stops submitting and collects the batches in flight. Also
:func:`plan_batches` and :func:`worker_environment` (single-threaded BLAS in workers).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.checks import MAX_RUNS
from hil.campaigns.sweep.results import read_results, require, results_table, write_atomic
from hil.campaigns.sweep.resume import kept_rows
from hil.campaigns.sweep.runs import one_line, run_batch
from hil.errors import BackendUnavailable, ConfigError, HilError

__all__ = [
    "SINGLE_THREAD_ENV",
    "SweepOutcome",
    "plan_batches",
    "run_campaign",
    "worker_environment",
]

log = logging.getLogger(__name__)


def plan_batches(run_ids: Sequence[int], batch_size: int) -> list[list[int]]:
    """Split run ids (in order) into batches of at most ``batch_size``.

    Raises:
        ValueError: ``batch_size < 1``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    ids = list(run_ids)
    return [ids[i : i + batch_size] for i in range(0, len(ids), batch_size)]


@dataclass(frozen=True)
class SweepOutcome:
    """What :func:`run_campaign` did.

    Attributes:
        table: the full results (``pyarrow.Table``), sorted by ``run_id``.
        path: the results file.
        n_total: runs in the campaign.
        n_skipped: runs already in the file (``resume``).
        n_run: runs executed now.
        executor: ``"inline"``, ``"process-pool(N)"``, ``"dask(ADDRESS)"`` or
            ``"nothing to run"``.
        rejected: ``resume``: why each row of the file that failed the check against
            the campaign was run again (:func:`hil.campaigns.sweep.resume.kept_rows`).
    """

    table: Any
    path: Path
    n_total: int
    n_skipped: int
    n_run: int
    executor: str
    rejected: tuple[str, ...] = ()


SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
"""Environment of local pool workers (unless already set), as Dask's nanny sets it."""


@contextmanager
def worker_environment() -> Iterator[None]:
    """Within the block, processes spawned get :data:`SINGLE_THREAD_ENV` (variables the
    user has set are kept); ``os.environ`` is restored afterwards.

    A run is single-threaded, but OpenBLAS starts a thread per core for the LQR design
    and lets it spin after each call: with one worker per core those threads take about
    half of the CPU (measured: 2 workers on 2 cores 1.2x faster than 1 instead of 1.9x).
    BLAS reads these variables once, when it is loaded, hence at spawn time.
    """
    added = {k: v for k, v in SINGLE_THREAD_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


def _init_pool_worker(log_level: int) -> None:
    # Ctrl-C is the parent's business: it stops submitting and collects the batches in
    # flight, so workers must not die of the SIGINT the terminal sends the whole group.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=log_level, format="%(levelname)s %(name)s: %(message)s")


def _remove_stale_temps(path: Path) -> None:
    for stale in path.parent.glob(f".{path.name}.tmp-*"):
        log.info("removing %s left by a killed sweep", stale)
        stale.unlink(missing_ok=True)


def run_campaign(
    campaign: Campaign,
    out: str | os.PathLike[str],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    keep_mcap: str | os.PathLike[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    worker_log_level: int = logging.ERROR,
) -> SweepOutcome:
    """Run a campaign and write its results to ``out`` (Parquet), after every batch.

    Args:
        campaign: the parsed campaign.
        out: results file.
        scheduler: a Dask scheduler address (``tcp://host:8786``): one task per batch on
            its workers (which must be able to import hil). None: run locally.
        workers: local processes (default: all cores); 1 runs in this process.
        batch_size: runs per task (default: the campaign's).
        resume: keep the runs already in ``out`` that pass the check against the campaign
            (:func:`~hil.campaigns.sweep.resume.kept_rows`) and run the others.
        overwrite: replace an existing ``out`` instead of refusing.
        keep_mcap: keep each run's MCAP log in this directory (on the worker's host).
        progress: called as ``progress(done, total)`` after each batch (runs).
        worker_log_level: logging level of local pool workers.

    Raises:
        ConfigError: ``out`` exists (without ``resume``/``overwrite``) or belongs to
            another campaign; more than ``checks.MAX_RUNS`` runs.
        BackendUnavailable: the Dask scheduler cannot be reached.
        HilError: a missing optional dependency, or a batch that failed.
        KeyboardInterrupt: after the batches in flight were collected and written.
    """
    path = Path(out)
    size = batch_size if batch_size is not None else campaign.batch_size
    if size < 1:
        raise ConfigError(f"batch size must be >= 1, got {size}")
    if campaign.n_runs > MAX_RUNS:
        # parse_campaign refuses these; a Campaign built by hand is checked here, before
        # the run ids are listed.
        raise ConfigError(
            f"{campaign.source}: {campaign.n_runs:,} runs, more than the {MAX_RUNS:,} a "
            "campaign may have"
        )
    require("pyarrow.parquet", "writing campaign results")
    rows: dict[int, dict[str, Any]] = {}
    rejected: list[str] = []
    _remove_stale_temps(path)
    if path.exists():
        if resume:
            table, meta = read_results(path)
            if meta.get("fingerprint") != campaign.fingerprint():
                raise ConfigError(
                    f"{path} holds the results of a different campaign (or rig); "
                    "use another --out, or --force to start again"
                )
            rows, rejected = kept_rows(campaign, table, meta)
        elif not overwrite:
            raise ConfigError(
                f"{path} exists: use --resume to continue it or --force to replace it"
            )
    n_total = campaign.n_runs
    n_skipped = len(rows)
    pending = [i for i in range(n_total) if i not in rows]
    batches = plan_batches(pending, size)
    keep = None if keep_mcap is None else str(keep_mcap)
    path.parent.mkdir(parents=True, exist_ok=True)

    def done(batch_rows: list[dict[str, Any]]) -> None:
        for r in batch_rows:
            rows[int(r["run_id"])] = r
        write_atomic(results_table(campaign, rows.values()), path)
        if progress is not None:
            progress(len(rows), n_total)

    if progress is not None:
        progress(len(rows), n_total)
    if not batches:
        executor = "nothing to run"
    elif scheduler:
        executor = f"dask({scheduler})"
        _run_dask(campaign, batches, scheduler, keep, done)
    else:
        n_workers = max(1, min(workers or os.cpu_count() or 1, len(batches) or 1))
        if n_workers == 1:
            executor = "inline"
            for batch in batches:
                done(run_batch(campaign, batch, keep))
        else:
            executor = f"process-pool({n_workers})"
            _run_pool(campaign, batches, n_workers, keep, done, worker_log_level)
    if not batches and not path.exists():
        write_atomic(results_table(campaign, rows.values()), path)
    table = results_table(campaign, rows.values())
    return SweepOutcome(
        table=table,
        path=path,
        n_total=n_total,
        n_skipped=n_skipped,
        n_run=len(pending),
        executor=executor,
        rejected=tuple(rejected),
    )


def _batch_failed(err: BaseException) -> HilError:
    if isinstance(err, HilError):
        return err
    return HilError(f"a batch failed: {one_line(err)}")


def _run_pool(
    campaign: Campaign,
    batches: list[list[int]],
    n_workers: int,
    keep: str | None,
    done: Callable[[list[dict[str, Any]]], None],
    log_level: int,
) -> None:
    # spawn: a forked child of a process with threads (rich's refresher, Dask's loop)
    # can inherit a held lock and hang.
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(
        max_workers=n_workers, mp_context=ctx, initializer=_init_pool_worker, initargs=(log_level,)
    )
    # With spawn the pool starts its processes on demand, inside submit(): all of them
    # are started by the end of this loop (there are at least n_workers batches).
    with worker_environment():
        futures = [pool.submit(run_batch, campaign, b, keep) for b in batches]
    try:
        for fut in cf.as_completed(futures):
            try:
                batch_rows = fut.result()
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as err:
                raise _batch_failed(err) from err
            done(batch_rows)
    except KeyboardInterrupt:
        log.warning("interrupted: collecting the batches in flight")
        for f in futures:
            f.cancel()
        for f in futures:
            if not f.cancelled():
                try:
                    done(f.result())
                except Exception as err:  # the interrupt wins; a failed batch is redone
                    log.warning("a batch in flight failed: %s", one_line(err))
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(
    campaign: Campaign,
    batches: list[list[int]],
    address: str,
    keep: str | None,
    done: Callable[[list[dict[str, Any]]], None],
) -> None:
    distributed = require("distributed", "--scheduler")
    try:
        client = distributed.Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as err:
        raise BackendUnavailable(
            f"cannot reach the Dask scheduler at {address}: {one_line(err)}"
        ) from err
    try:
        futures = [client.submit(run_batch, campaign, b, keep, pure=False) for b in batches]
        try:
            for fut in distributed.as_completed(futures, loop=client.loop):
                try:
                    batch_rows = fut.result()
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as err:
                    raise _batch_failed(err) from err
                done(batch_rows)
        except BaseException:
            client.cancel(futures)
            raise
    finally:
        client.close()
