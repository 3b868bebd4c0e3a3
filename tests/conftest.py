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

# LLVM at -O0 for every program the tests compile: the suite's time goes mostly to compiling tiny
# models that then run a step or a few, and at -O0 the whole suite took ~50 s less on 2 cores
# (2026-12-17). The mask renderer pins its own level (masks.RENDER_COMPILER_OPTIONS), so its
# execution-bound ray casts keep their speed. A level the caller set wins.
if "--xla_backend_optimization_level" not in os.environ["XLA_FLAGS"]:
    os.environ["XLA_FLAGS"] += " --xla_backend_optimization_level=0"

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
