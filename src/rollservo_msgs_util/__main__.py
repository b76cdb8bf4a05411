"""``python -m rollservo_msgs_util record|replay|info|report ...``: the bag command line
(`rollservo_msgs_util.bag_cli`, also installed as ``rollservo-bag``)."""

import sys

from rollservo_msgs_util.bag_cli import main

sys.exit(main())
