"""The ``platform`` package is a superset of the stdlib module (docs/ARCHITECTURE.md, the name trap)."""

from __future__ import annotations

import pickle
import subprocess
import sys
import sysconfig
from pathlib import Path

import platform
from tests.conftest import REPO_ROOT


def test_package_shadows_stdlib_and_reexports_it():
    assert Path(platform.__file__).resolve() == REPO_ROOT / "platform" / "__init__.py"
    assert Path(platform.STDLIB_PLATFORM_FILE).resolve() == Path(sysconfig.get_paths()["stdlib"]).resolve() / "platform.py"
    assert isinstance(platform.system(), str) and platform.system()
    assert platform.python_version().startswith("3.11")
    assert platform.machine()


def test_uname_pickles_into_a_process_with_the_real_stdlib_module():
    uname = platform.uname()
    assert type(uname).__module__ == "platform"
    data = pickle.dumps(uname)
    assert pickle.loads(data) == uname
    # a process started elsewhere has only the stdlib module, as Ray workers do
    code = "import pickle, sys, platform; u = pickle.loads(sys.stdin.buffer.read()); print(platform.__file__); print(u.system)"
    done = subprocess.run([sys.executable, "-c", code], input=data, capture_output=True, cwd="/", check=True)
    stdlib_file, system = done.stdout.decode().split()
    assert Path(stdlib_file).name == "platform.py" and "site-packages" not in stdlib_file
    assert system == uname.system


def test_torch_and_ray_import_under_the_shim():
    code = (
        "import platform, torch, ray, numpy; "
        "assert platform.__file__.endswith('platform/__init__.py'), platform.__file__; "
        "print(torch.__version__, ray.__version__, platform.system())"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("2.13.0")
