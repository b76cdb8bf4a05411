"""``python -m rollservo_plant [--executor events|single] --ros-args --params-file ...``"""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(args: Sequence[str] | None = None) -> int:
    from rollservo_msgs_util.nodes.node_main import run_node
    from rollservo_msgs_util.nodes.plant import PlantNode

    return run_node("rollservo_plant", PlantNode, args)


if __name__ == "__main__":
    sys.exit(main())
