"""bench/gelu_backward.py: the forms it times compute what the model's GELU kernels compute."""

import jax
import jax.numpy as jnp
import numpy as np

from bench import gelu_backward as gb
from mw_jax.activations import gelu_exact


def _inputs(rows=96, width=64):
    ka, kb, kg = jax.random.split(jax.random.key(0), 3)
    a = (jax.random.normal(ka, (rows, width)) * 3).astype(jnp.bfloat16)
    b = (jax.random.normal(kb, (width,)) * 0.1).astype(jnp.bfloat16)
    g = jax.random.normal(kg, (rows, width)).astype(jnp.bfloat16)
    return a, b, g, jnp.ones((rows,), jnp.bfloat16)


def test_forms_match_the_models_gelu_forward_and_backward():
    table, _ = gb.forms()
    a, b, g, ones = _inputs()
    y = a + b[None, :]
    h_ref, vjp = jax.vjp(gelu_exact, y)
    (d_ref,) = vjp(g)
    db_ref = np.sum(np.asarray(d_ref, np.float32), axis=0)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    for name, (f, _) in table.items():
        out = jax.jit(f)(a, b, g, ones)
        if name.startswith("fwd"):
            np.testing.assert_allclose(f32(out), f32(h_ref), rtol=1e-2, atol=1e-2, err_msg=name)
        elif name.startswith("bwd"):
            d, db = out if isinstance(out, tuple) else (out, None)
            np.testing.assert_allclose(f32(d), f32(d_ref), rtol=1e-2, atol=1e-2, err_msg=name)
            if db is not None:  # the column sum, a bf16 sum of 96 rows
                np.testing.assert_allclose(f32(db), db_ref, rtol=2e-2, atol=0.5, err_msg=name)


def test_shared_exp_phi_is_within_3e7_of_float64_and_main_prints_the_table(capsys):
    errs = gb.max_errors(4096)
    assert errs["Phi, erf"] < 3e-7 and errs["Phi, shared-exp"] < 3e-7, errs
    assert errs["d gelu, shared-exp"] < 3e-7, errs
    assert gb.main(["--rows", "64", "--width", "32", "--iters", "1", "--inner", "1"]) == 0
    out = capsys.readouterr().out
    assert "| bwd erf + db |" in out and "card: cpu" in out.lower()
