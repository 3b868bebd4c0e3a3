"""Flow matching for action chunks (rectified-flow convention of DESIGN.md).

  x_tau = tau * noise + (1 - tau) * a        tau = 1 is pure noise, tau = 0 the data
  u     = noise - a                          the velocity target (d x_tau / d tau)

Training draws tau from {1, ..., T} / T (T = 100, "100 training diffusion steps").
Sampling integrates dx/dtau = v(x, tau) with ``num_steps`` Euler steps from tau = 1 to
tau = 0 inside ``jax.lax.fori_loop`` (one compiled body however many steps; unrolled with
``model.euler_unroll``).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def sample_tau(rng, batch_size: int, num_train_timesteps: int = 100):
    """(B,) float32 drawn uniformly from {1, ..., T} / T."""
    k = jax.random.randint(rng, (batch_size,), 1, num_train_timesteps + 1)
    return k.astype(jnp.float32) / num_train_timesteps


def interpolate(actions, noise, tau):
    """actions, noise (B, H, A), tau (B,) -> (x_tau, u) both (B, H, A)."""
    t = tau[:, None, None]
    return t * noise + (1.0 - t) * actions, noise - actions


def flow_matching_loss(velocity: Callable, actions, rng, num_train_timesteps: int = 100):
    """Mean squared error between velocity(x_tau, tau) and u = noise - a.

    velocity: (x_tau (B,H,A), tau (B,)) -> (B,H,A). Returns a float32 scalar.
    """
    k_noise, k_tau = jax.random.split(rng)
    noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
    tau = sample_tau(k_tau, actions.shape[0], num_train_timesteps)
    x_tau, u = interpolate(actions, noise, tau)
    v = velocity(x_tau, tau)
    return jnp.mean(jnp.square(v.astype(jnp.float32) - u))


def euler_taus(num_steps: int):
    """(num_steps,) float32: the tau of each Euler step, tau_k = 1 - k / num_steps."""
    return 1.0 - jnp.arange(num_steps, dtype=jnp.int32) * (1.0 / num_steps)


def euler_sample(velocity: Callable, noise, num_steps: int = 10, unroll: bool = False, per_step=None):
    """Integrate from tau = 1 (``noise``, (B,H,A)) to tau = 0 with Euler steps.

    x <- x - dt * velocity(x, tau),  tau_k = 1 - k / num_steps (:func:`euler_taus`).
    ``per_step``: a pytree whose leaves have a leading axis of ``num_steps`` (e.g. the DiT's
    conditioning, computed for every tau at once); step k then calls
    ``velocity(x, tau, per_step[k])``. ``unroll``: no loop in the program (``num_steps``
    copies of the body), the same values.
    """
    dt = 1.0 / num_steps
    batch = noise.shape[0]
    taus = euler_taus(num_steps)

    def body(k, x):
        tau = jnp.full((batch,), taus[k], jnp.float32)
        if per_step is None:
            v = velocity(x, tau)
        else:
            v = velocity(x, tau, jax.tree_util.tree_map(lambda a: a[k], per_step))
        return x - dt * v.astype(jnp.float32)

    return jax.lax.fori_loop(0, num_steps, body, noise.astype(jnp.float32), unroll=True if unroll else None)
