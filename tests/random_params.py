"""Random parameters of a policy's shapes, for tests that compare two computations.

A real ``policy.init`` starts the DiT's adaLN layers and ``action_out`` and the HRC's output
projection at zero: the velocity is then exactly 0, the Euler sampler returns its noise, the
flow-matching loss does not depend on the model, and every DiT and HRC parameter upstream of
``action_out`` gets a zero gradient. Two code paths compared from a real init therefore agree
on those parts whatever they compute. These values make every output and gradient non-zero.
"""

import jax
import numpy as np


def random_params(policy, seed=0):
    """numpy float32 leaves of ``policy.init``'s shapes (no init compile, which costs ~15 s on
    2 busy cores): norm scales ~ 1 + 0.02 N(0, 1), kernels ~ N(0, 1/fan_in) and embeddings
    ~ N(0, 1/dim) so activations stay O(1), everything else ~ 0.02 N(0, 1)."""
    abstract = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)

    def fill(path, x):
        noise = rng.standard_normal(x.shape).astype(np.float32)
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "scale":
            return 1.0 + 0.02 * noise
        if name in ("kernel", "embedding") and len(x.shape) >= 2:
            fan_in = int(np.prod(x.shape[:-1])) if name == "kernel" else x.shape[-1]
            return noise / np.float32(np.sqrt(fan_in))
        return 0.02 * noise

    return jax.tree_util.tree_map_with_path(fill, abstract)
