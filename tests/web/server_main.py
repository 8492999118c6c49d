"""Start ``facetrack serve`` for the live-server tests (``python -m tests.web.server_main``).

Installs the test doubles first only when the real tracker modules are absent; with the real
modules present this is exactly ``facetrack serve``.
"""

from __future__ import annotations

import sys

from tests.web import fakes

if __name__ == "__main__":
    fakes.install()
    from service.cli import main

    sys.exit(main(["serve", *sys.argv[1:]]))
