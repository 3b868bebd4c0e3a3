"""Test setup shared by every test file: 8 fake CPU devices, XLA flags that compile fast, a
persistent compilation cache and the repo root on sys.path.

XLA reads XLA_FLAGS when the backend starts, so this must run before anything imports
jax; pytest imports conftest.py before the test modules. Subprocesses started by tests
inherit the flags through os.environ.
"""

import atexit
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

_FLAG = "--xla_force_host_platform_device_count=8"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

# Compile-time settings for every program the tests compile: the suite's time goes mostly to
# compiling tiny models that then run a step or a few. On 2 cores (2026-12-17) the whole suite
# took 662 s with XLA's defaults, 560 s with LLVM at -O0, and 468 s with XLA's older CPU loop
# emitters as well (the fusion emitters compiled the tiny train step in 5.1 s, the older ones in
# 2.4 s). The mask renderer pins LLVM's level (masks.RENDER_COMPILER_OPTIONS), so its
# execution-bound ray casts keep their speed. A setting the caller gave wins.
# (flag, whether to ask this jaxlib first: the optimisation level is long-standing, the emitter
# switch may go with the older emitters)
_COMPILE_FLAGS = (("--xla_backend_optimization_level=0", False), ("--xla_cpu_use_fusion_emitters=false", True))


def _xla_accepts(flag: str) -> bool:
    """Whether this jaxlib knows ``flag``, asked in a short subprocess: XLA aborts the process
    on an unknown flag."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flag)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0)"], env=env,
                           capture_output=True, timeout=120)
    return probe.returncode == 0


for _flag, _probe in _COMPILE_FLAGS:
    if _flag.split("=")[0] in os.environ["XLA_FLAGS"]:
        continue
    if _probe and not _xla_accepts(_flag):
        print(f"conftest: this jaxlib does not know {_flag}; compiling without it", file=sys.stderr)
        continue
    os.environ["XLA_FLAGS"] += " " + _flag

# The README's command runs the suite in two processes (pytest-xdist, `-n 2 --dist loadfile`:
# a file's tests, and its module fixtures, stay in one process). On 2 cores (2026-12-18) it
# took 736 s of pytest against 1169 s in one process; XLA compiles these tiny programs mostly on
# one thread, so one process used ~1.15 cores. Workers inherit this process's environment (the
# flags above, the cache below). Two processes on one GPU would each preallocate 75% of its
# memory, so a worker allocates on demand unless the caller said otherwise.
if os.environ.get("PYTEST_XDIST_WORKER") and not any(
        v in os.environ for v in ("XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION")):
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"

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
