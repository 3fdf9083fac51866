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
        self._names = reward.components
        self._dims = (d.obs_dim, d.action_dim, d.quantity_dim)
        # One transition's columns, reused every step (the engine checks every value).
        od, ad, qd = self._dims
        self._obs, self._action, self._next = (np.zeros((1, n), np.float32) for n in (od, ad, od))
        self._flags = np.zeros((1, 3), np.float32)
        self._q = np.zeros((1, qd), np.float32)
        self._slot = np.array([reward.claim_slot()], np.int64)
        self._started = False

    def _put(self, dst: np.ndarray, value: Any, what: str) -> None:
        flat = np.asarray(value, dtype=np.float32).reshape(-1)
        if flat.size != dst.shape[1]:
            raise ValueError(f"the env's {what} has {flat.size} values; the reward's descriptor has {dst.shape[1]}")
        dst[0] = flat

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._put(self._obs, obs, "observation")
        self._flags[0, 0] = 1.0  # the next transition starts an episode: State starts over
        self._started = True
        return obs, info

    def step(self, action: Any):
        if not self._started:
            raise RuntimeError("step() before reset()")
        next_obs, env_reward, terminated, truncated, info = self.env.step(action)
        self._put(self._action, action, "action")
        self._put(self._next, next_obs, "observation")
        self._flags[0, 1], self._flags[0, 2] = bool(terminated), bool(truncated)
        if self._quantities is not None:
            self._put(self._q, self._quantities(self.env, action, info), "quantities")
        rewards, comps = self.reward_fn._native.evaluate(self._obs, self._action, self._next, self._flags, self._q, self._slot)
        self._obs[0] = self._next[0]
        self._flags[0, 0] = 0.0
        info = dict(info)
        info["env_reward"] = env_reward
        info["reward_components"] = {name: float(comps[k, 0]) for k, name in enumerate(self._names)}
        return next_obs, float(rewards[0]), terminated, truncated, info
