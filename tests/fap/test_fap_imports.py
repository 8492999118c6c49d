"""The MPEG-4 package imports numpy, OpenCV, scipy and the standard library only."""

import subprocess
import sys

BLOCKER = """
import importlib.abc, sys
BLOCKED = {"fastapi", "starlette", "pydantic", "uvicorn", "websockets", "httpx", "asyncio"}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"web library {name} imported by the MPEG-4 code")
sys.meta_path.insert(0, Block())
import service.fap.faps, service.fap.fba, service.fap.fapu, service.fap.fapfile
import service.fap.player, service.fap.cli, service.fap.arith
print("ok")
"""


def test_no_web_libraries():
    out = subprocess.run([sys.executable, "-c", BLOCKER], capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
