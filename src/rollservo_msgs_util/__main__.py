"""``python -m rollservo_msgs_util record|replay|info|report ...``: the bag command line
(`rollservo_msgs_util.bag.cli`, also installed as ``rollservo-bag``)."""

import sys

from rollservo_msgs_util.bag.cli import main

if __name__ == "__main__":
    sys.exit(main())
