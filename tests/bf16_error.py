"""How far a bfloat16 kernel may be from the float32 result: as far as the bfloat16 reference
kernel is, give or take.

A fused kernel in bfloat16 (cuDNN's attention) and XLA's bfloat16 attention round in different
places, so on a GPU they are not elementwise close: an element near zero differs by the
rounding of its neighbours (the first GPU run of the cuDNN checks, an H200 in the thirty-fourth
session, failed elementwise bounds of 2e-3 of a leaf's largest element on every
parametrisation). What the kernel must do is compute the same function, so each check here
measures both bfloat16 results against the float32 one and bounds the kernel's relative error,
leaf by leaf (by norm), by a multiple of the reference's plus a slack.
"""

import jax
import numpy as np


def relative_error(got, truth) -> float:
    """||got - truth|| / ||truth|| over all elements (float32); 0 where truth is all zero and got
    equals it."""
    got, truth = np.asarray(got, np.float32), np.asarray(truth, np.float32)
    norm = float(np.linalg.norm(truth))
    diff = float(np.linalg.norm(got - truth))
    return diff / norm if norm > 0 else diff


def assert_as_close_as_the_reference(got, ref, truth, what: str, factor: float = 2.0, slack: float = 0.02):
    """Each leaf of ``got`` (the kernel, bf16) is within ``factor`` x the relative error of the
    same leaf of ``ref`` (the reference kernel, bf16) from ``truth`` (float32), plus ``slack``."""
    paths = jax.tree_util.tree_leaves_with_path(truth)
    for (path, t), g, r in zip(paths, jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        if not np.any(np.asarray(t)) and not np.any(np.asarray(g)):
            continue  # a leaf the loss does not reach (e.g. an unused embedding)
        e_got, e_ref = relative_error(g, t), relative_error(r, t)
        b = factor * e_ref + slack
        assert e_got <= b, (f"{what}{jax.tree_util.keystr(path)}: relative error {e_got:.4f} from "
                            f"float32, the bf16 reference's {e_ref:.4f} (bound {b:.4f})")
