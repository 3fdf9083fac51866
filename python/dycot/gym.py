"""A gymnasium wrapper that replaces an env's reward with a sandboxed one.

>>> import gymnasium as gym, dycot
>>> from dycot.gym import SandboxedReward
>>> d = dycot.Descriptor.from_gymnasium(gym.make("Pendulum-v1"), names=["cos_theta", "sin_theta", "angular_velocity"])
>>> r = dycot.Reward(code, descriptor=d)
>>> env = SandboxedReward(gym.make("Pendulum-v1"), r)

Each step is scored by the reward in the sandbox: the env's own reward goes into
``info["env_reward"]`` and each component into ``info["reward_components"]``. ``State`` is kept
per wrapper (each wrapper claims its own env slot of the reward) and starts over with every
episode. One ``Reward`` can serve all envs of a vector env in one process
(``gymnasium.vector.SyncVectorEnv``, Stable-Baselines3's ``DummyVecEnv`` through
``make_vec_env(..., wrapper_class=SandboxedReward, wrapper_kwargs={"reward": r})``); in
subprocess vector envs each process gets a copy of the reward (it pickles by recompiling,
from the module cache).
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import gymnasium
import numpy as np

from . import Reward

__all__ = ["SandboxedReward"]

#: ``quantities(env, action, info) -> values``: the per-step quantities a descriptor declares.
QuantityFn = Callable[[gymnasium.Env, Any, dict], Sequence[float]]


class SandboxedReward(gymnasium.Wrapper):
    """``env`` with its reward computed by ``reward`` (a :class:`dycot.Reward`).

    ``quantities`` computes the per-step quantities when the reward's descriptor declares
    any (for the built-in ``cartpole``: the applied force and the step index). A reward error
    during a step (a trap, an invalid output) propagates as its :mod:`dycot.errors` class;
    the reward stays usable.
    """

    def __init__(self, env: gymnasium.Env, reward: Reward, quantities: Optional[QuantityFn] = None):
        super().__init__(env)
        d = reward.descriptor
        if d.quantity_dim and quantities is None:
            raise ValueError(f"the reward's env `{d.id}` declares {d.quantity_dim} per-step quantities: pass quantities=fn(env, action, info)")
        self.reward_fn = reward
        self._quantities = quantities
        self._slot = reward.claim_slot()
        self._obs: Optional[np.ndarray] = None
        self._start = True
        self._dims = (d.obs_dim, d.action_dim, d.quantity_dim)

    def _flat(self, obs: Any) -> np.ndarray:
        flat = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        if flat.shape[1] != self._dims[0]:
            raise ValueError(f"the env's observation has {flat.shape[1]} values; the reward's descriptor has {self._dims[0]}")
        return flat

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._obs = self._flat(obs)
        self._start = True
        return obs, info

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        next_obs, env_reward, terminated, truncated, info = self.env.step(action)
        nxt = self._flat(next_obs)
        q = None
        if self._quantities is not None:
            q = np.asarray(self._quantities(self.env, action, info), dtype=np.float32).reshape(1, -1)
        rewards, parts = self.reward_fn.evaluate(
            self._obs,
            np.asarray(action, dtype=np.float32).reshape(1, -1),
            nxt,
            [terminated],
            truncated=[truncated],
            episode_start=[self._start],
            quantities=q,
            env_index=[self._slot],
        )
        self._obs, self._start = nxt, False
        info = dict(info)
        info["env_reward"] = env_reward
        info["reward_components"] = {k: float(v[0]) for k, v in parts.items()}
        return next_obs, float(rewards[0]), terminated, truncated, info

