"""The numerical core and the MPEG-4 code import no web library."""

import subprocess
import sys

BLOCKED = ("fastapi", "starlette", "pydantic", "uvicorn", "asyncio", "websockets", "httpx")

SCRIPT = f"""
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {BLOCKED!r}:
            raise ImportError('web library imported by the core: ' + name)
        return None
sys.meta_path.insert(0, Block())
import pkgutil, importlib
import service.core, service.fap
for pkg in (service.core, service.fap):
    for m in pkgutil.iter_modules(pkg.__path__):
        importlib.import_module(pkg.__name__ + '.' + m.name)
print('ok')
"""


def test_core_and_fap_import_no_web_library():
    p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "ok"
