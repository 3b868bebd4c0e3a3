"""The PyTorch peer of bench/ (bench/peer_torch.py): what its GPU runs rely on, checked on CPU."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

ROOT = Path(__file__).resolve().parent.parent


def _peer():
    spec = importlib.util.spec_from_file_location("peer_torch", ROOT / "bench" / "peer_torch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _NoTruthValue:
    """Calls through like a torch.compile'd module, whose bool() raises TypeError ("does not
    support len()"): the H100 run of 2026-12-15 lost its compiled-latency row to `velocity or ...`."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a, **k):
        self.calls += 1
        return self.fn(*a, **k)

    def __len__(self):
        raise TypeError("does not support len()")


def test_sample_actions_takes_compiled_callables():
    from mw_jax.config import load_config

    peer = _peer()
    cfg = load_config("tiny")
    torch.manual_seed(0)
    model = peer.build(cfg, torch.device("cpu"), torch.float32).eval()
    obs = peer.to_device(peer.fake_obs(cfg, 2), torch.device("cpu"))
    noise = torch.randn((2, cfg.model.action_horizon, cfg.model.action_dim))
    with torch.inference_mode():
        want = model.sample_actions(obs, noise, 3)
        enc, vel = _NoTruthValue(model.encode), _NoTruthValue(model.dit)
        got = model.sample_actions(obs, noise, 3, enc, vel)
    assert enc.calls == 1 and vel.calls == 3
    np.testing.assert_array_equal(got.numpy(), want.numpy())


def test_hoisted_sampler_equals_stepwise():
    """The peer's --latency-sampler hoisted (the DiT conditioned once, as mw_jax samples)
    gives the stepwise chunk; the conditioning is computed once, the velocity once a step."""
    from mw_jax.config import load_config

    peer = _peer()
    cfg = load_config("tiny")
    torch.manual_seed(0)
    model = peer.build(cfg, torch.device("cpu"), torch.float32).eval()
    with torch.no_grad():  # adaLN-Zero: give the zero-initialised layers values, or tau cannot matter
        for p in model.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    obs = peer.to_device(peer.fake_obs(cfg, 2), torch.device("cpu"))
    noise = torch.randn((2, cfg.model.action_horizon, cfg.model.action_dim))
    with torch.inference_mode():
        want = model.sample_actions(obs, noise, 3)
        vel, cond = _NoTruthValue(model.dit), _NoTruthValue(model.dit.condition)
        got = model.sample_actions(obs, noise, 3, None, vel, cond, hoist=True)
        one_step = model.sample_actions(obs, noise, 1)
    assert cond.calls == 1 and vel.calls == 3
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-5, atol=1e-6)
    assert np.abs(got.numpy() - one_step.numpy()).max() > 1e-4
