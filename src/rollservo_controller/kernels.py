"""One step of any controller as a compiled kernel on arrays.

Each controller keeps its whole state in arrays gathered in a kernel tuple (a
``NamedTuple`` with at least the fields ``u``, ``rejected_measurements``, ``estimate`` and
``td``) and registers the function that steps one rig of it (`register_row`). Then

* `step_batch` is the controller's ``step`` for the whole batch (what the ROS node and the
  Python loop halves call), and `coast_batch` its step across a missed sample;
* `controller_row` / `coast_row` step one rig inside other compiled code: the offline
  closed loop (`rollservo_sim.compiled`) calls the very same row functions.

Row signature: ``row(kernel, i, y, x_d, applied, use_applied)`` with the measured
position y (m), the reference x_d (m) and, if ``use_applied``, the command the plant
reports it applied over the period that just ended.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numba
import numba.core.caching
import numpy as np
from numba.extending import overload

from rollservo_controller.td import engage_td_row
from rollservo_core.batch import as_batch

_ROWS: dict[type, Callable[..., Any]] = {}


def _tolerate_unimportable_cache_entries() -> None:
    """Make numba read a cache index that names a type which no longer imports as empty.

    The functions here are compiled for every kernel type they meet, a plugin's among
    them, and numba keeps one index of those per function. The cache directory is keyed
    by the installed plugins (`rollservo_core.compiled_cache_dir`), but a plugin put on
    the path after rollservo was imported (a test, a notebook), or a ``NUMBA_CACHE_DIR``
    of the user's, can leave an index naming a plugin's type that is gone; numba would
    then fail to unpickle it on every call, for our controllers too. Instead the
    function is compiled again and its index rewritten. Left alone if numba's cache
    internals change."""
    index = getattr(getattr(numba.core, "caching", None), "IndexDataCacheFile", None)
    load = getattr(index, "_load_index", None)
    if index is None or load is None or getattr(load, "tolerant", False):
        return

    def tolerant_load(self):
        try:
            return load(self)
        except (ImportError, AttributeError):  # a type of a module that is gone
            return {}

    tolerant_load.tolerant = True  # type: ignore[attr-defined]
    index._load_index = tolerant_load


_tolerate_unimportable_cache_entries()


def register_row(kernel_type: type):
    """Decorator: the compiled function that steps one rig of a `kernel_type` tuple."""

    def register(row):
        _ROWS[kernel_type] = row
        return row

    return register


def has_row(kernel_type: type) -> bool:
    """Whether a row function is registered for `kernel_type`."""
    return kernel_type in _ROWS


def controller_row(kernel, i, y, x_d, applied, use_applied):
    """Step rig `i` of `kernel` (compiled code only: resolved by the kernel's type)."""
    raise TypeError("controller_row runs inside compiled code; use step_batch")


@overload(controller_row)
def _controller_row_impl(kernel, i, y, x_d, applied, use_applied):
    row = _ROWS[kernel.instance_class]

    def impl(kernel, i, y, x_d, applied, use_applied):
        row(kernel, i, y, x_d, applied, use_applied)

    return impl


@numba.njit(cache=True)
def coast_row(kernel, i, x_d):
    """Advance rig `i` over a sample that never arrived: the plant held the last command.

    The reference smoother steps, the observer predicts one period with the held command
    and no measurement (the time update without the correction), the command stays the
    held one, and nothing is counted as a rejected measurement.
    """
    held = kernel.u[i]
    rejected = kernel.rejected_measurements[i]
    controller_row(kernel, i, math.nan, x_d, 0.0, False)
    kernel.u[i] = held
    kernel.rejected_measurements[i] = rejected


@numba.njit(cache=True)
def observe_row(kernel, i, y, x_d, applied, next_input):
    """Step rig `i` through a sample of a backlog that will not be answered (a controller
    that fell behind, `rollservo_sim.loop.ControllerLoop.catch_up`): the TD and the
    observer take the sample and the command the plant applied, and the command the
    controller then holds is `next_input`, the one the plant applied next (so the
    observer's input history is what the plant did, not what was never sent)."""
    controller_row(kernel, i, y, x_d, applied, True)
    kernel.u[i] = next_input


def engage_row(kernel, i, y):
    """Bumpless re-engagement of rig `i` after a stall: the TD's position output restarts
    at the observer's estimate z1 (without an observer: the measured position `y`) and
    rejoins the reference smoothly (`rollservo_controller.td.engage_td_row`), so the
    error accumulated in the stall is not a step for the law. A kernel without a ``td``
    field has no smoother to restart (compiled code only)."""
    raise TypeError("engage_row runs inside compiled code; use engage_batch")


@overload(engage_row)
def _engage_row_impl(kernel, i, y):
    if "td" not in kernel.fields:

        def no_smoother(kernel, i, y):
            pass

        return no_smoother

    def impl(kernel, i, y):
        out = kernel.td.out[i]
        position = kernel.estimate[i, 0] if kernel.estimate.shape[1] else y
        engage_td_row(kernel.td, i, position, out[1], out[2])

    return impl


def reference_row(kernel, i, aim):
    """Rig `i`'s reference: the TD output (x_d, x_d', x_d'', x_d''') (m, m/s, m/s^2,
    m/s^3); for a kernel without a ``td`` field, (`aim`, 0, 0, 0) (m; compiled code
    only). A tuple, not a row written through an array view: in the compiled loop a
    view per sample costs more than the copy."""
    raise TypeError("reference_row runs inside compiled code")


@overload(reference_row)
def _reference_row_impl(kernel, i, aim):
    if "td" not in kernel.fields:

        def aim_only(kernel, i, aim):
            return aim, 0.0, 0.0, 0.0

        return aim_only

    def impl(kernel, i, aim):
        out = kernel.td.out
        return out[i, 0], out[i, 1], out[i, 2], out[i, 3]

    return impl


def predict_row(kernel, i, aims, out, scratch):
    """The commands rig `i` would send over the next ``len(aims)`` samples if no
    measurement came: the row kernel stepped with no measurement (the observer's time
    update), no valve feedback and aims[m] as the aim of sample k + 1 + m, into out[m];
    then every per-rig array of the kernel is put back as it was, from the rig's rows
    saved in `scratch` (float64, `PREDICT_SCRATCH` long; compiled code only)."""
    raise TypeError("predict_row runs inside compiled code; use predict_batch")


def _array_paths(kernel_type, prefix: str = "kernel"):
    """Access paths of every array of a kernel tuple type, nested tuples included."""
    for name, field_type in zip(kernel_type.fields, kernel_type.types):
        path = f"{prefix}.{name}"
        if isinstance(field_type, numba.types.Array):
            yield path, field_type.ndim
        elif isinstance(field_type, numba.types.BaseNamedTuple):
            yield from _array_paths(field_type, path)


@overload(predict_row)
def _predict_row_impl(kernel, i, aims, out, scratch):
    # generated per kernel type: save row i of every array whose first axis is the rigs'
    # (every per-rig state is rig-major; a design array that happens to be N long is saved
    # and written back unchanged), step, put them back. Rows only: rig i's part and nothing
    # of another rig's, which a thread may be stepping meanwhile. Each array is read from
    # the tuple once (reading it at every use tripled the compile time)
    paths = list(_array_paths(kernel))
    lines = [
        "def impl(kernel, i, aims, out, scratch):",
        "    n = kernel.u.shape[0]",
        "    p = 0",
    ]
    lines += [f"    a{j} = {path}" for j, (path, _) in enumerate(paths)]
    kind = ["1d" if ndim == 1 else "nd" for _, ndim in paths]
    lines += [f"    p = _save_row_{kind[j]}(a{j}, i, n, scratch, p)" for j in range(len(paths))]
    lines += [
        "    for m in range(aims.shape[0]):",
        "        controller_row(kernel, i, math.nan, aims[m], 0.0, False)",
        "        out[m] = kernel.u[i]",
        "    p = 0",
    ]
    lines += [f"    p = _restore_row_{kind[j]}(a{j}, i, n, scratch, p)" for j in range(len(paths))]
    scope = {"math": math, "controller_row": controller_row}
    scope.update(
        {
            name: globals()[name]
            for name in ("_save_row_1d", "_restore_row_1d", "_save_row_nd", "_restore_row_nd")
        }
    )
    exec("\n".join(lines), scope)
    return scope["impl"]


@numba.njit(cache=True)
def _save_row_1d(a, i, n, buf, p):
    """Append a[i] to `buf` at `p` if a's axis has the n rigs."""
    if a.shape[0] != n:
        return p
    buf[p] = a[i]
    return p + 1


@numba.njit(cache=True)
def _restore_row_1d(a, i, n, buf, p):
    if a.shape[0] != n:
        return p
    a[i] = buf[p]
    return p + 1


@numba.njit(cache=True)
def _save_row_nd(a, i, n, buf, p):
    """Append row i of `a` (C-contiguous) to `buf` at `p` if its first axis has the n rigs."""
    if a.shape[0] != n:
        return p
    row = a[i].reshape(a[i].size)
    for q in range(row.shape[0]):
        buf[p + q] = row[q]
    return p + row.shape[0]


@numba.njit(cache=True)
def _restore_row_nd(a, i, n, buf, p):
    if a.shape[0] != n:
        return p
    row = a[i].reshape(a[i].size)
    for q in range(row.shape[0]):
        row[q] = buf[p + q]
    return p + row.shape[0]


PREDICT_SCRATCH = 4096
"""Floats `predict_row` can save for one rig (every kernel here needs well under 200)."""


@numba.njit(cache=True)
def predict_batch(kernel, aims, out):
    """`predict_row` for every rig: aims (H,) shared, out (N, H)."""
    scratch = np.empty(PREDICT_SCRATCH)
    for i in range(out.shape[0]):
        predict_row(kernel, i, aims, out[i], scratch)


@numba.njit(cache=True)
def observe_batch(kernel, y, x_d, applied, next_input):
    """`observe_row` for every rig: arrays of shape (N,)."""
    for i in range(y.shape[0]):
        observe_row(kernel, i, y[i], x_d[i], applied[i], next_input[i])


@numba.njit(cache=True)
def engage_batch(kernel, y):
    """`engage_row` for every rig: y of shape (N,)."""
    for i in range(y.shape[0]):
        engage_row(kernel, i, y[i])


@numba.njit(cache=True)
def step_batch(kernel, y, x_d, applied, use_applied):
    """One control period of every rig: y, x_d, applied of shape (N,)."""
    for i in range(y.shape[0]):
        controller_row(kernel, i, y[i], x_d[i], applied[i], use_applied)


@numba.njit(cache=True)
def coast_batch(kernel, x_d):
    """`coast_row` for every rig."""
    for i in range(x_d.shape[0]):
        coast_row(kernel, i, x_d[i])


@numba.njit(cache=True, inline="always")
def accept_measurement(y, last_y, rejected, i):
    """y if finite (kept as the last valid one), else the last valid one (counted)."""
    if math.isfinite(y):
        last_y[i] = y
    else:
        rejected[i] += 1
    return last_y[i]


@numba.njit(cache=True, inline="always")
def saturate(v):
    """(v clipped to [-1, 1], False), or (0, True) for a non-finite v."""
    if not math.isfinite(v):
        return 0.0, True
    return (1.0 if v > 1.0 else (-1.0 if v < -1.0 else v)), False


class KernelController:
    """Python face of a kernel controller: ``step`` runs `step_batch` on ``self.kernel``
    (needs ``batch``, ``u`` and ``kernel``)."""

    batch: int
    u: np.ndarray
    kernel: tuple

    def step(
        self,
        y: np.ndarray | float,
        x_d: np.ndarray | float,
        applied: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """One control period: measured position `y` (m), raw reference `x_d` (m) -> the
        normalised valve command u in [-1, 1], (N,) (a new array). `applied`: the command
        the plant reports it applied over the period that just ended, if known (used by
        the controllers that model the command delay)."""
        n = self.batch
        known = applied is not None
        step_batch(
            self.kernel,
            as_batch(y, n),
            as_batch(x_d, n),
            as_batch(applied, n) if applied is not None else np.zeros(n),
            known,
        )
        return self.u.copy()


@numba.njit(cache=True, inline="always")
def zoh_predict(ad, bd, z, u, out):
    """Time update of a discrete observer: out = Ad z + Bd u (the command held over T)."""
    for r in range(z.shape[0]):
        acc = bd[r] * u
        for col in range(z.shape[0]):
            acc += ad[r, col] * z[col]
        out[r] = acc
