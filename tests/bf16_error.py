"""How far a bfloat16 kernel may be from the float32 result: as far as the bfloat16 reference
kernel is, give or take.

A fused kernel in bfloat16 (cuDNN's attention) and XLA's bfloat16 attention round in different
places, so on a GPU they are not elementwise close: an element near zero differs by the
rounding of its neighbours (the first GPU run of the cuDNN checks, an H200 in the thirty-fourth
session, failed elementwise bounds of 2e-3 of a leaf's largest element on every
parametrisation). What the kernel must do is compute the same function, so each check here
measures both bfloat16 results against the float32 one and bounds the kernel's relative error,
leaf by leaf (by norm), by a multiple of the reference's plus a slack.

One kind of leaf is left out: the key bias of attention without rotary positions (the DiT's).
Its gradient is zero analytically (the softmax ignores a shift shared by every key, and q.b_k
is one), so the float32 value is rounding noise and a relative error of it measures nothing:
on an H200 (thirty-fifth session) the DiT's cuDNN key-bias gradient was 54.7 x its float32
noise off, bf16 XLA's 8.5 x. The check asserts instead that the float32 value is negligible beside the query bias's of the same layer,
so a model whose key bias did matter would not be skipped silently. (The decoder's k_proj bias
is rotated with its key, so its gradient is not zero: the rule is refused there, 0.023 beside
the q_proj bias's 0.055, and the decoder's key biases are measured like any other leaf.)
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


# a key-bias leaf's path ends with this; the same path with the query's name is its sibling
# (mw_jax.attention.MultiHeadAttention, the DiT's, which has no rotary positions)
KEY_TO_QUERY_BIAS = {"['key']['bias']": "['query']['bias']"}
NEGLIGIBLE = 1e-2  # a key-bias gradient's float32 norm, at most, beside the query bias's


def _query_sibling(keystr: str):
    """The query bias's path for a key bias's path, or None for any other leaf."""
    for key, query in KEY_TO_QUERY_BIAS.items():
        if keystr.endswith(key):
            return keystr[: -len(key)] + query
    return None


def assert_as_close_as_the_reference(got, ref, truth, what: str, factor: float = 2.0, slack: float = 0.02):
    """Each leaf of ``got`` (the kernel, bf16) is within ``factor`` x the relative error of the
    same leaf of ``ref`` (the reference kernel, bf16) from ``truth`` (float32), plus ``slack``."""
    paths = jax.tree_util.tree_leaves_with_path(truth)
    by_name = {jax.tree_util.keystr(path): t for path, t in paths}
    for (path, t), g, r in zip(paths, jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        if not np.any(np.asarray(t)) and not np.any(np.asarray(g)):
            continue  # a leaf the loss does not reach (e.g. an unused embedding)
        sibling = _query_sibling(jax.tree_util.keystr(path))
        if sibling is not None:  # a key bias: zero analytically (module docstring)
            q = float(np.linalg.norm(np.asarray(by_name[sibling], np.float32)))
            k = float(np.linalg.norm(np.asarray(t, np.float32)))
            assert k <= NEGLIGIBLE * q, (f"{what}{jax.tree_util.keystr(path)}: float32 norm {k:.3g}, "
                                         f"not negligible beside {sibling}'s {q:.3g}")
            continue
        e_got, e_ref = relative_error(g, t), relative_error(r, t)
        b = factor * e_ref + slack
        assert e_got <= b, (f"{what}{jax.tree_util.keystr(path)}: relative error {e_got:.4f} from "
                            f"float32, the bf16 reference's {e_ref:.4f} (bound {b:.4f})")
