"""The nodes' report of kernels first called while running, for /diagnostics (here, not in
`rollservo_msgs_util.ros.diagnostics`, which the launcher's monitor imports: the watch needs
the loops' kernels loaded)."""

from __future__ import annotations

from typing import Any

from rollservo_sim.loop import KernelFirstCalls


class FirstCallReport:
    """/diagnostics values of the kernels a node first called after it was ready
    (`KernelFirstCalls`, made when this is); each one is logged once, as an error."""

    def __init__(self, logger) -> None:
        self._watch = KernelFirstCalls()
        self._logger = logger
        self._logged: set[str] = set()

    def values(self) -> dict[str, Any]:
        names = self._watch.since()
        for name in names:
            if name not in self._logged:
                self._logged.add(name)
                self._logger.error(
                    f"kernel {name} called with a new signature after the "
                    "node was ready: loaded or compiled inside the loop (its "
                    "path is missing from the warm-up)"
                )
        return {"kernel_first_calls": len(names), "kernel_first_called": " ".join(names) or "none"}
