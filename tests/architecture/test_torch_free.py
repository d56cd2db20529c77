"""The serving runtime and the torch-free core must import with torch unavailable."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

TORCH_FREE = [
    "slprnet.geometry",
    "slprnet.objects",
    "slprnet.scenes",
    "slprnet.pipeline",
    "slprnet.evaluation",
    "slprnet.visualize",
    "service",
]


@pytest.mark.parametrize("module", TORCH_FREE)
def test_imports_without_torch(module: str) -> None:
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"{module} is part of the architecture but does not exist")
    # A meta-path finder that refuses torch: any import of it, direct or indirect, fails loudly.
    code = (
        "import sys, importlib\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('torch is blocked in this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        f"m = importlib.import_module({module!r})\n"
        "import pkgutil\n"
        "if hasattr(m, '__path__'):\n"
        "    for info in pkgutil.walk_packages(m.__path__, m.__name__ + '.'):\n"
        "        if '.generated' in info.name or info.name.endswith('__main__'):\n"
        "            continue\n"
        "        importlib.import_module(info.name)\n"
        "assert 'torch' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
