"""Test setup shared by every test file: 8 fake CPU devices and the repo root on sys.path.

XLA reads XLA_FLAGS when the backend starts, so this must run before anything imports
jax; pytest imports conftest.py before the test modules. Subprocesses started by tests
inherit the flag through os.environ.
"""

import atexit
import os
import pathlib
import shutil
import sys
import tempfile

_FLAG = "--xla_force_host_platform_device_count=8"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

# One persistent XLA cache for the whole session, fresh each run: many tests (and the train.py,
# evaluate.py and export subprocesses they start) compile the same tiny programs -- the init,
# the train step -- from new Python objects, which jit's in-memory cache cannot share.
# A cache the caller set wins; tests that test a cache of their own set or drop the variable.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="mw_jax_test_xla_cache.")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))
