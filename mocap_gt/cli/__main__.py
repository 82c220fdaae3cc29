"""``python -m mocap_gt.cli``: the same as the ``mocap-gt`` command."""
import sys

from . import main

sys.exit(main())
