"""The gradients of one training step, read back from its AdamW state, for tests that compare
two train steps (sharded vs single-device, scanned vs unrolled).

After one step the parameters move by ~lr * sign(g), which hides a wrong gradient magnitude;
Adam's first moment is (1 - b1) times the clipped gradient, so it shows it, without compiling
a separate jax.grad program.
"""

import jax
import numpy as np

from mw_jax import sharding as shd


def first_moment(state):
    """Adam's mu of a :class:`mw_jax.training.TrainState` (the optimizer is clip -> adamw)."""
    return state.opt_state[1][0].mu


def assert_same_gradients(want, got):
    """Leaf by leaf, float32 sums in another order: each leaf to 1e-4 of its largest entry (1e-9
    at least: a leaf whose gradient is 0 in exact arithmetic holds float noise on both sides).
    A leaf of ``want`` that is all zero compares nothing and fails."""
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(want)[0], jax.tree_util.tree_leaves(got)):
        a, b = np.asarray(a), np.asarray(b)
        assert np.any(a), f"{shd.path_name(path)}: a zero gradient compares nothing"
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=max(1e-9, 1e-4 * float(np.max(np.abs(a)))),
                                   err_msg=shd.path_name(path))
