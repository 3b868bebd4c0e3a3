"""Which XLA flags this jaxlib leaves at their defaults: a bool flag's default, read on any machine.

    python bench/xla_defaults.py xla_gpu_enable_dynamic_slice_fusion xla_gpu_enable_cublaslt

XLA writes, beside each module it dumps (``--xla_dump_to``), a ``*.debug_options`` file that
lists only the options that differ from XLA's own defaults. So each flag is set to ``true`` in
one child process and ``false`` in another, a tiny program is compiled on the CPU, and the value
that does *not* show up in the file is the default. The defaults are compiled into the same XLA
that the GPU plugin of the same version carries, so a CPU machine with the GPU image's jaxlib
answers for the GPU (jaxlib 0.11.2: the dynamic-slice fusion is on by default). A flag this
jaxlib does not know is reported as unknown; a flag whose two settings both show up, or neither,
as undetermined.
"""

from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
import tempfile

_PROGRAM = "import jax, jax.numpy as jnp; jax.jit(lambda x: x * 2 + 1)(jnp.ones(3)).block_until_ready()"


def dumped_options(flags: str, python: str = sys.executable) -> tuple[str | None, str]:
    """(the first module's debug_options text or None, the child's stderr tail) under XLA_FLAGS=flags."""
    with tempfile.TemporaryDirectory(prefix="mw_xla_defaults_") as d:
        env = dict(os.environ, XLA_FLAGS=f"--xla_dump_to={d} {flags}", JAX_PLATFORMS="cpu")
        r = subprocess.run([python, "-c", _PROGRAM], env=env, capture_output=True, text=True, timeout=120)
        files = sorted(glob.glob(os.path.join(d, "*.debug_options")))
        if r.returncode != 0 or not files:
            return None, r.stderr[-400:]
        with open(files[0]) as f:
            return f.read(), ""


def bool_default(flag: str, python: str = sys.executable) -> str:
    """'true', 'false', 'unknown' (this XLA rejects the flag) or 'undetermined'."""
    shown = {}
    for value in ("true", "false"):
        text, err = dumped_options(f"--{flag}={value}", python)
        if text is None:
            return "unknown" if "Unknown flag" in err else "undetermined"
        shown[value] = any(line.split(":")[0].strip() == flag for line in text.splitlines())
    if shown["true"] == shown["false"]:
        return "undetermined"
    return "false" if shown["true"] else "true"  # the value that is not listed is the default


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("flags", nargs="+", help="bool XLA flag names, with or without the leading --")
    p.add_argument("--python", default=sys.executable, help="the interpreter whose jaxlib is asked")
    a = p.parse_args(argv)
    version = subprocess.run([a.python, "-c", "import jaxlib; print(jaxlib.__version__)"],
                             capture_output=True, text=True).stdout.strip()
    print(f"jaxlib {version or '?'} ({a.python})")
    print("| flag | default |\n|---|---|")
    for flag in a.flags:
        flag = flag.lstrip("-").split("=")[0]
        print(f"| `{flag}` | {bool_default(flag, a.python)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
