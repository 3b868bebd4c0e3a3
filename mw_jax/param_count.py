"""Parameter counts of a config, by module, without allocating the parameters.

  python -m mw_jax.param_count --config configs/full.py [key=value ...]

Prints the policy's parameters by module and, for reference, the InternVL3 backbone
as a checkpoint holds it (with its lm_head, which the policy drops).
"""

from __future__ import annotations

import argparse
import math

import jax
import jax.numpy as jnp

from mw_jax.config import Config, load_config
from mw_jax.policy import MotionWeavePolicy
from mw_jax.vlm import VLM

INTERNVL3_2B = 2_090_000_000  # "about 2.09B" with an untied lm_head


def _count(tree) -> int:
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))


def policy_counts(cfg: Config) -> dict[str, int]:
    shapes = jax.eval_shape(MotionWeavePolicy(cfg).init, jax.random.PRNGKey(0))
    rows = {}
    for name, sub in shapes.items():
        if name == "vlm":
            for part, subsub in sub.items():
                rows[f"vlm.{part}"] = _count(subsub)
        else:
            rows[name] = _count(sub)
    return rows


def backbone_count(cfg: Config) -> int:
    """InternViT + projector + decoder (+ lm_head unless tied), as InternVL3 stores them."""
    m = cfg.model
    vlm = VLM(m, num_action_queries=1)
    s = m.vision.image_size
    pix = jax.ShapeDtypeStruct((1, s, s, 3), jnp.float32)
    n = m.num_visual_tokens
    tok = jax.ShapeDtypeStruct((1, n + 4), jnp.int32)
    mask = jax.ShapeDtypeStruct((1, n + 4), jnp.bool_)
    shapes = jax.eval_shape(vlm.init, jax.random.PRNGKey(0), pix, tok, mask)["params"]
    shapes = {k: v for k, v in shapes.items() if k != "action_queries"}
    return _count(shapes)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="configs/<name>.py[:variant]")
    ap.add_argument("overrides", nargs="*", help="key=value overrides")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    rows = policy_counts(cfg)
    total = sum(rows.values())
    print(f"config {cfg.name}  (use_aimg={cfg.model.use_aimg}, use_hrc={cfg.model.use_hrc})")
    print(f"{'module':<24}{'parameters':>16}")
    for k, v in rows.items():
        print(f"{k:<24}{v:>16,}")
    print(f"{'policy total':<24}{total:>16,}")
    bb = backbone_count(cfg)
    tied = cfg.model.decoder.tie_word_embeddings
    print(f"{'InternVL backbone':<24}{bb:>16,}   (vision + projector + decoder"
          f"{'' if tied else ' + untied lm_head'}, as a checkpoint stores it)")
    if cfg.name == "full":
        print(f"InternVL3-2B reference ~{INTERNVL3_2B:,}: difference {100 * (bb - INTERNVL3_2B) / INTERNVL3_2B:+.2f}%")
    return rows, bb


if __name__ == "__main__":
    main()
