"""Tower-wise remat: model.vision.remat, model.decoder.remat and model.dit.remat override
model.remat for one tower each ("inherit", the default, keeps model.remat).

Structural, from the tiny policy's loss jaxpr (nothing is compiled or run): each scanned tower's
block body is wrapped in jax.checkpoint with the policy its config names, or not wrapped at all
for "none". That values and gradients do not change under a mix is checked with the other step
options in tests/test_step_options.py (its second variant puts the DiT under "full"). One test
compiles: that the recomputation survives XLA with the scans unrolled.
"""

import jax
import pytest

from mw_jax.config import ConfigError, load_config
from mw_jax.policy import MotionWeavePolicy
from mw_jax.vision import _sub_jaxprs, checkpoint_policy

# distinct layer counts, so each tower's scan is known by its length
LENGTHS = {"vision": 3, "decoder": 2, "dit": 4}
SHAPE = ["model.scan_layers=true", f"model.vision.num_layers={LENGTHS['vision']}",
         f"model.decoder.num_layers={LENGTHS['decoder']}", f"model.dit.depth={LENGTHS['dit']}"]


def _checkpoints(jaxpr):
    """The jax.checkpoint equations anywhere under ``jaxpr``."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("checkpoint", "remat2"):  # remat_p, by its name across jax versions
            out.append(eqn)
        for sub in _sub_jaxprs(eqn.params):
            out += _checkpoints(sub)
    return out


def _tower_policies(overrides):
    """{tower: None (no checkpoint) | "full" | the policy function} of the tiny policy's loss."""
    cfg = load_config("tiny", [*SHAPE, *overrides])
    policy = MotionWeavePolicy(cfg)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    batch = policy.fake_batch(2, seed=0)
    jaxpr = jax.make_jaxpr(lambda p: policy.compute_loss(p, batch, jax.random.PRNGKey(1)))(params).jaxpr
    by_length = {}
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            by_length.setdefault(eqn.params["length"], []).append(eqn)
    found = {}
    for tower, n in LENGTHS.items():
        (scan,) = by_length[n]  # one scan per tower
        cps = _checkpoints(scan.params["jaxpr"].jaxpr)
        assert len(cps) <= 1, (tower, len(cps))
        found[tower] = None if not cps else ("full" if cps[0].params["policy"] is None else cps[0].params["policy"])
    return found


def test_each_tower_gets_the_policy_its_config_names():
    dots = checkpoint_policy("dots")
    assert _tower_policies(["model.remat=dots"]) == {"vision": dots, "decoder": dots, "dit": dots}
    mixed = _tower_policies(["model.remat=dots", "model.decoder.remat=none", "model.dit.remat=full"])
    assert mixed == {"vision": dots, "decoder": None, "dit": "full"}
    only_vision = _tower_policies(["model.vision.remat=dots_attn"])  # model.remat stays "none"
    assert only_vision["decoder"] is None and only_vision["dit"] is None
    # dots_attn's policy is built anew per call, so it is told apart from "full" and "dots" only
    assert only_vision["vision"] is not None and only_vision["vision"] not in ("full", dots)


def test_tower_remat_inherits_and_is_validated_by_name():
    cfg = load_config("tiny", ["model.remat=dots", "model.dit.remat=none"])
    assert (cfg.model.vision.remat, cfg.model.decoder.remat) == ("inherit", "inherit")
    assert [cfg.model.tower_remat(t) for t in ("vision", "decoder", "dit")] == ["dots", "dots", "none"]
    for tower in ("vision", "decoder", "dit"):
        with pytest.raises(ConfigError, match=rf"model\.{tower}\.remat must be 'inherit' or one of .*got 'dot'"):
            load_config("tiny", [f"model.{tower}.remat=dot"])


def test_tower_remat_survives_a_config_derived_from_a_checkpoint():
    """--init-from derives the towers' shapes from the checkpoint's config.json; the towers'
    remat is a runtime choice and must come from the run's config, as attention_impl does."""
    from mw_jax.weights import derive_model_config, hf_config_dict

    base = load_config("tiny", ["model.vision.remat=full", "model.decoder.remat=none", "model.dit.remat=dots"]).model
    hf = hf_config_dict(base)
    hf["vision_config"]["num_hidden_layers"] = base.vision.num_layers + 1  # a shape only the dict has
    derived = derive_model_config(hf, base=base)
    assert (derived.vision.remat, derived.decoder.remat, derived.dit.remat) == ("full", "none", "dots")
    assert derived.vision.num_layers == base.vision.num_layers + 1  # the shapes did come from the dict


def test_bench_remat_items_name_tower_policies():
    from bench import train_step

    assert train_step.remat_overrides("dots") == ["model.remat=dots"]
    assert train_step.remat_overrides("dots+decoder=none+dit=full") == [
        "model.remat=dots", "model.decoder.remat=none", "model.dit.remat=full"]
    assert train_step.parse_args(["--remat", "dots,dots+decoder=none", "model.vision.remat=full"]).remat
    for argv in (["--remat", "dots+decoder"], ["--remat", "dots+projector=none"],
                 ["--remat", "dots+decoder=none", "model.decoder.remat=full"]):  # the item would win silently
        with pytest.raises(SystemExit):
            train_step.parse_args(argv)


def _compiled_dots(overrides) -> int:
    """Dot instructions in the tiny loss gradient as XLA compiles it (after CSE)."""
    cfg = load_config("tiny", [*SHAPE, *overrides])
    policy = MotionWeavePolicy(cfg)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    batch = policy.fake_batch(2, seed=0)
    grad = jax.jit(jax.grad(lambda p: policy.compute_loss(p, batch, jax.random.PRNGKey(1))[0]))
    return grad.lower(params).compile().as_text().count(" dot(")


def test_remat_still_recomputes_when_the_scans_are_unrolled():
    """With no layer loop left (scan_unroll >= the layer count) the forward and the backward
    share one computation, where XLA's CSE merged a block's recomputed forward into the
    original and so undid the policy (run 40's H100 step had the same temporaries under remat
    dots_attn and under tower-wise none mixes). The recomputed attention dots must survive."""
    unrolled = ["model.scan_unroll=64", "model.dit.scan_unroll=64"]
    none, dots = (_compiled_dots([*unrolled, f"model.remat={r}"]) for r in ("none", "dots"))
    assert dots > none, (dots, none)
    # the rolled loop (one block body a tower) never merged them: the control
    rolled_none, rolled_dots = (_compiled_dots([f"model.remat={r}"]) for r in ("none", "dots"))
    assert rolled_dots > rolled_none, (rolled_dots, rolled_none)
