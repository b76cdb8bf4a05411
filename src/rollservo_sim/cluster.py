"""Running simulation tasks on a Dask distributed cluster (sweeps, tuner evaluations).

A task is a plain function of picklable arguments (scenarios, plant parameters, gains)
that returns small results (metrics), so where it runs does not change what it returns.
Without a scheduler address everything runs here, as before; with one
(``tcp://host:8786``) the tasks go to that cluster's workers, which must have this package
installed (``pip install 'rollservo[dask]'``, the same version) and import it themselves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from rollservo_core.errors import ParameterError

CONNECT_TIMEOUT_S = 30.0
"""How long to wait for the scheduler, s."""


def connect(scheduler: str) -> Any:
    """A `distributed.Client` of the scheduler at `scheduler`; a clear error naming the
    address if Dask is missing or the scheduler cannot be reached."""
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - the test extra installs it
        raise ParameterError(
            "scheduler", "needs Dask distributed: pip install 'rollservo[dask]'"
        ) from exc
    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except OSError as exc:
        raise ParameterError(
            "scheduler", f"cannot reach {scheduler} within {CONNECT_TIMEOUT_S:g} s: {exc}"
        ) from exc


@contextmanager
def task_runner(
    scheduler: str | None,
) -> Iterator[Callable[[Callable[..., Any], Sequence[tuple]], list[Any]]]:
    """Yields ``run(fn, args_list)``: ``[fn(*args) for args in args_list]``, in this
    process (`scheduler` None) or as parallel tasks on the cluster (one client for the
    whole block); results in the order of `args_list`."""
    if scheduler is None:
        yield lambda fn, args_list: [fn(*args) for args in args_list]
        return
    with connect(scheduler) as client:

        def run(fn: Callable[..., Any], args_list: Sequence[tuple]) -> list[Any]:
            futures = [client.submit(fn, *args, pure=False) for args in args_list]
            return client.gather(futures)

        yield run
