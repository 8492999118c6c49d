"""``python -m tests.web.server_main ARGS``: exactly ``facetrack serve ARGS``.

The live-server tests (and the docker work) start the service through this module so that
they do not depend on the console script being installed.
"""

from __future__ import annotations

import sys

from service.cli import main

if __name__ == "__main__":
    sys.exit(main(["serve", *sys.argv[1:]]))
