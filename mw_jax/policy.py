"""The assembled MotionWeave policy (paper eq. pipeline): (A, V, P) -AIMG-> (M, alpha) -HRC-> A' -DiT-> a.

  policy = MotionWeavePolicy(cfg)                    cfg: mw_jax.config.Config
  params = policy.init(rng)                          float32 pytree
  loss, metrics = policy.compute_loss(params, batch, rng)
  actions = policy.sample_actions(params, obs, rng, num_steps=10)   (B, H, action_dim)
  out = policy.infer(params, obs, rng)               {"actions", "attention" (B, H_q, N_v) or None}

All four are pure functions of their arguments (the policy object only holds the static
config), so they can be wrapped in ``jax.jit`` with any sharding.

Batch (training) = obs + targets:
  image uint8 (B,S,S,3); tokens int32 (B,L); token_mask bool (B,L); proprio f32 (B,P)
  actions f32 (B,H,A); motion_target f32 (B,H_q,N_v) = mu_h for frames t+1..t+H_q

Variants (ModelConfig switches, Table 2):
  baseline          use_aimg=False: A goes straight to the DiT as its context.
  AIMG w/o L_mot    use_aimg=True, use_hrc=False, loss.motion_weight=0.
  AIMG              use_aimg=True, use_hrc=False: without HRC the DiT reads M next to A
                    (M projected to D by ``m_to_context``): our choice, since otherwise
                    AIMG could change the actions only through the shared backbone.
  AIMG + HRC        the DiT reads A' = A - g * dA only, as the paper writes it.
The policy drops the decoder's lm_head (no logit is ever read, so it would get no
gradient); ``mw_jax.weights`` keeps it for parity and export.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mw_jax.aimg import AIMG
from mw_jax.config import Config, ModelConfig
from mw_jax.dit import ActionDiT
from mw_jax.flow import euler_sample, euler_taus, flow_matching_loss
from mw_jax.hrc import HRC
from mw_jax.losses import motion_kl_loss
from mw_jax.proprio import ProprioEncoder
from mw_jax.vision import as_dtype
from mw_jax.vlm import VLM, preprocess_images
from mw_jax.sharding import constrain

OBS_KEYS = ("image", "tokens", "token_mask", "proprio")


def policy_model_config(cfg: ModelConfig) -> ModelConfig:
    """The model config the policy builds: the decoder without its unused lm_head."""
    return dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, with_lm_head=False))


class MotionWeave(nn.Module):
    """Linen module; see the module docstring. Methods: encode, velocity, __call__."""

    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        dtype = as_dtype(c.dtype)
        self.vlm = VLM(policy_model_config(c), num_action_queries=c.aimg.num_queries)
        self.proprio = ProprioEncoder(c.proprio_width, dtype)
        if c.use_aimg:
            self.aimg = AIMG(c.aimg, dtype)
        if c.use_hrc:
            self.hrc = HRC(c.hrc, dtype)
        elif c.use_aimg:
            self.m_to_context = nn.Dense(c.decoder.hidden_size, dtype=dtype)
        self.dit = ActionDiT(c.dit, c.action_dim, c.action_horizon, dtype, c.tower_remat("dit"), c.scan_layers)

    def encode(self, obs):
        """obs -> (context (B, N_c, D), P (B, d_p), attention logits (B, H_q, N_v) or None)."""
        c = self.cfg
        pixels = preprocess_images(obs["image"], c.vision.image_size)
        out = self.vlm(pixels, obs["tokens"], obs["token_mask"])
        A = constrain(out["A"], ("batch", None, "embed"))
        V = constrain(out["V"] if c.visual_source == "decoder" else out["V_proj"], ("batch", None, "embed"))
        P = constrain(self.proprio(obs["proprio"]), ("batch", "embed"))
        if not c.use_aimg:
            return A, P, None
        M, logits, _ = self.aimg(A, V, P)
        if c.use_hrc:
            return self.hrc(M, A, P), P, logits
        context = jnp.concatenate([A, self.m_to_context(M).astype(A.dtype)], axis=1)
        return context, P, logits

    def velocity(self, x_tau, tau, context, P):
        """x_tau (B,H,A), tau (B,) -> predicted velocity (B,H,A) float32."""
        return self.dit(x_tau, tau, context, P)

    def dit_condition(self, tau, P):
        """tau (*S, B), P (B, d_p) -> the DiT's conditioning for every tau (ActionDiT.condition)."""
        return self.dit.condition(tau, P)

    def dit_denoise(self, x_tau, cond, context):
        """x_tau (B,H,A), one step's conditioning, context -> velocity (B,H,A) float32."""
        return self.dit.denoise(x_tau, cond, context)

    def __call__(self, obs, x_tau, tau):
        context, P, logits = self.encode(obs)
        return self.velocity(x_tau, tau, context, P), logits


def init_model_config(m):
    """ModelConfig -> the same with its unroll knobs at 1 / off. They change how the program
    loops, never the parameter tree or the values each layer's init draws (``nn.scan`` splits
    the params RNG per layer whatever its unroll), so this is the config to initialise with."""
    return dataclasses.replace(m, scan_unroll=1, euler_unroll=False,
                               dit=dataclasses.replace(m.dit, scan_unroll=1))


@dataclasses.dataclass(frozen=True)
class MotionWeavePolicy:
    cfg: Config

    @property
    def model(self) -> MotionWeave:
        return MotionWeave(self.cfg.model)

    # ------------------------------------------------------------------ init / fakes
    def init(self, rng) -> Any:
        """rng -> float32 params. Built with the latency knobs off (model.scan_unroll,
        model.dit.scan_unroll, model.euler_unroll: same parameters, see :func:`init_model_config`),
        so an unrolled config does not pay for an unrolled init program: on an H100 the full
        config's state took 112.8 s to initialise with the towers unrolled, 11.2 s scanned
        (run 33, docs/PERFORMANCE.md)."""
        obs = {k: jnp.asarray(v) for k, v in self.fake_obs(1).items()}
        m = self.cfg.model
        x = jnp.zeros((1, m.action_horizon, m.action_dim), jnp.float32)
        model = MotionWeave(init_model_config(m))
        return model.init(rng, obs, x, jnp.ones((1,), jnp.float32))["params"]

    def prompt_length(self) -> int:
        """Length L of the token sequence fake batches use (N_v image tokens + text + template)."""
        return self.cfg.model.num_visual_tokens + self.cfg.data.max_text_tokens + 8

    def fake_obs(self, batch_size: int, seed: int = 0) -> dict[str, np.ndarray]:
        """Random observations of the right shapes and dtypes (image tokens at a fixed offset)."""
        m, d = self.cfg.model, self.cfg.data
        rng = np.random.default_rng(seed)
        L, n_v = self.prompt_length(), m.num_visual_tokens
        tokens = rng.integers(7, m.decoder.vocab_size, size=(batch_size, L)).astype(np.int32)
        tokens[:, 3:3 + n_v] = m.image_token_id
        mask = np.ones((batch_size, L), bool)
        mask[:, :2] = False  # left padding
        tokens[:, :2] = 0
        return {
            "image": rng.integers(0, 256, size=(batch_size, d.image_size, d.image_size, 3)).astype(np.uint8),
            "tokens": tokens,
            "token_mask": mask,
            "proprio": rng.normal(size=(batch_size, m.proprio_dim)).astype(np.float32),
        }

    def fake_batch(self, batch_size: int, seed: int = 0) -> dict[str, np.ndarray]:
        m = self.cfg.model
        rng = np.random.default_rng(seed + 1)
        frac = rng.uniform(size=(batch_size, m.aimg.num_queries, m.num_visual_tokens)) ** 4
        mu = (frac + self.cfg.loss.mask_epsilon) / (frac + self.cfg.loss.mask_epsilon).sum(-1, keepdims=True)
        return {
            **self.fake_obs(batch_size, seed),
            "actions": rng.uniform(-1, 1, size=(batch_size, m.action_horizon, m.action_dim)).astype(np.float32),
            "motion_target": mu.astype(np.float32),
        }

    # ------------------------------------------------------------------ pure functions
    def compute_loss(self, params, batch, rng, train: bool = True):
        """-> (loss, {"loss", "act_loss", "motion_loss"}); loss = L_act + lambda * L_motion."""
        del train  # no dropout
        model = self.model
        obs = {k: batch[k] for k in OBS_KEYS}
        context, P, logits = model.apply({"params": params}, obs, method=MotionWeave.encode)

        def velocity(x_tau, tau):
            return model.apply({"params": params}, x_tau, tau, context, P, method=MotionWeave.velocity)

        act_loss = flow_matching_loss(velocity, batch["actions"].astype(jnp.float32), rng,
                                      self.cfg.loss.num_train_timesteps)
        if logits is None:
            motion_loss = jnp.zeros((), jnp.float32)
        else:
            motion_loss = motion_kl_loss(logits, batch["motion_target"])
        loss = act_loss + self.cfg.loss.motion_weight * motion_loss
        return loss, {"loss": loss, "act_loss": act_loss, "motion_loss": motion_loss}

    def infer(self, params, obs, rng, num_steps: int = 10, hoist_conditioning: bool = True):
        """obs -> {"actions" (B,H,A) float32, "attention" alpha (B,H_q,N_v) or None}.

        ``hoist_conditioning=False`` runs the DiT's whole velocity (timestep MLP and adaLN
        products included) at every step, as training does; the values are the same
        (tests/test_policy.py), the hoisted form launches fewer kernels per step."""
        m = self.cfg.model
        model = self.model
        obs = {k: obs[k] for k in OBS_KEYS}
        context, P, logits = model.apply({"params": params}, obs, method=MotionWeave.encode)
        batch = obs["proprio"].shape[0]
        noise = jax.random.normal(rng, (batch, m.action_horizon, m.action_dim), jnp.float32)
        # every step's tau is known now: condition the DiT for all of them in one pass, so a
        # step runs only the denoiser (not the timestep MLP and the blocks' adaLN products)
        if hoist_conditioning:
            taus = jnp.broadcast_to(euler_taus(num_steps)[:, None], (num_steps, batch))
            cond = model.apply({"params": params}, taus, P, method=MotionWeave.dit_condition)

            def velocity(x, tau, cond_k):
                del tau  # in cond_k
                return model.apply({"params": params}, x, cond_k, context, method=MotionWeave.dit_denoise)
        else:
            cond = None

            def velocity(x, tau):
                return model.apply({"params": params}, x, tau, context, P, method=MotionWeave.velocity)

        actions = euler_sample(velocity, noise, num_steps, unroll=m.euler_unroll, per_step=cond)
        attention = None if logits is None else jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
        return {"actions": actions, "attention": attention}

    def sample_actions(self, params, obs, rng, num_steps: int = 10, hoist_conditioning: bool = True):
        """obs -> action chunk (B, H, action_dim): VLM once, AIMG, HRC, ``num_steps`` Euler DiT steps."""
        return self.infer(params, obs, rng, num_steps, hoist_conditioning)["actions"]
