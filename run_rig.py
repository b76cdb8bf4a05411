#!/usr/bin/env python3
"""``python run_rig.py ...`` = ``rollservo-rig ...`` (`rollservo_msgs_util.rig.launcher`):
run the hydraulic gap-control rig. Needs the package installed (README, first command)."""

import sys

try:
    from rollservo_msgs_util.rig.launcher import main
except ModuleNotFoundError as exc:
    sys.exit(
        f"run_rig.py: {exc.name} is not installed; install the package first: "
        "python -m pip install -e ."
    )

sys.exit(main())
