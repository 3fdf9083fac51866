"""Stable-Baselines3 PPO on CartPole-v1 with its reward computed in the sandbox.

    bash scripts/python.sh develop && .venv/bin/python examples/python/sb3_ppo.py [--steps 5000]

Stable-Baselines3 pulls torch (gigabytes with its GPU libraries), so it is not part of the
test bootstrap: this example installs `stable-baselines3` into the running interpreter's
environment on first use. Every env of the vector env is wrapped by
`dycot.gym.SandboxedReward`, sharing one compiled reward (one env slot each); the script
prints the steps per second with and without the wrapper and the sandboxed reward's return.
"""

import argparse
import importlib.util
import json
import subprocess
import sys
import time

if importlib.util.find_spec("stable_baselines3") is None:
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "stable-baselines3==2.7.0"], check=True)

import gymnasium as gym  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

import dycot  # noqa: E402
from dycot.gym import SandboxedReward  # noqa: E402

REWARD = """
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("upright", 1.0 - t.pole_angle().abs() / 0.2095);
    c.add("centered", 0.5 * (1.0 - t.cart_position().abs() / 2.4));
    if t.terminated() {
        c.add("failure", -1.0);
    }
    c.get("upright") + c.get("centered") + c.get("failure")
}
"""


class StepCount(gym.Wrapper):
    """Puts the episode's step count into `info` (the `step_index` quantity cartpole declares)."""

    def reset(self, **kw):
        self.n = 0
        return self.env.reset(**kw)

    def step(self, a):
        self.n += 1
        o, r, te, tr, info = self.env.step(a)
        return o, r, te, tr, dict(info, steps=self.n)


def quantities(env, action, info):
    return [10.0 if int(action) == 1 else -10.0, float(info["steps"])]


def sandboxed(env, reward):
    return SandboxedReward(StepCount(env), reward, quantities=quantities)


def learn(steps, wrap, reward):
    kwargs = {"wrapper_class": sandboxed, "wrapper_kwargs": {"reward": reward}} if wrap else {}
    venv = make_vec_env("CartPole-v1", n_envs=4, seed=0, **kwargs)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=64, seed=0, verbose=0, device="cpu")
    t = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t), model


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5000)
    a = ap.parse_args()
    reward = dycot.Reward(REWARD, env="cartpole")
    plain_fps, _ = learn(a.steps, False, reward)
    sandboxed_fps, model = learn(a.steps, True, reward)
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=1)
    episode_return, done = 0.0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, r, te, tr, _ = env.step(action)
        episode_return, done = episode_return + r, te or tr
    print(json.dumps({"steps": a.steps, "fps_plain": plain_fps, "fps_sandboxed": sandboxed_fps, "cartpole_return_after": episode_return}))
