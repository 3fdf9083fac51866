"""Gymnasium envs the tests register: one that behaves, and one per way an env can fail the
env worker (it exits, hangs, answers in the wrong shape, raises, returns NaN), plus one that
exits only after 1500 steps in its process (a training's worker, not a short evaluation's)."""

import os
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

STEPS_IN_PROCESS = [0]


class Drift(gym.Env):
    """A point on a line pushed by a bounded force; fitness is its closeness to 0 at the end
    (``info['closeness']``). ``mode`` names a failure at the fifth step."""

    def __init__(self, mode: str = "ok"):
        self.mode = mode
        if mode == "helper":
            # A process the env starts (a simulator server, say); its pid goes to a file.
            import subprocess

            helper = subprocess.Popen(["sleep", "300"])
            with open(os.environ["DRIFT_HELPER_PIDS"], "a") as f:
                f.write(f"{helper.pid}\n")
        self.observation_space = spaces.Box(-5.0, 5.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.x, self.v, self.t = 0.0, 0.0, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = float(self.np_random.uniform(-2, 2)), 0.0, 0
        return np.array([self.x, self.v], np.float32), {"closeness": -abs(self.x)}

    def step(self, action):
        self.t += 1
        STEPS_IN_PROCESS[0] += 1
        if self.mode == "crash-late" and STEPS_IN_PROCESS[0] >= 1500:
            os._exit(4)
        if self.t == 5 and self.mode not in ("ok", "crash-late", "helper"):
            if self.mode == "crash":
                os._exit(3)
            if self.mode == "hang":
                time.sleep(1000)
            if self.mode == "shape":
                return np.zeros(3, np.float32), 0.0, False, False, {"closeness": 0.0}
            if self.mode == "raise":
                raise RuntimeError("the env broke \x1b[2J here")
            if self.mode == "nan":
                return np.full(2, np.nan, np.float32), 0.0, False, False, {"closeness": 0.0}
        self.v = float(np.clip(self.v + 0.1 * float(action[0]), -1, 1))
        self.x = float(np.clip(self.x + 0.1 * self.v, -5, 5))
        info = {"closeness": -abs(self.x)}
        return np.array([self.x, self.v], np.float32), -abs(self.x), False, False, info


for mode in ["ok", "crash", "hang", "shape", "raise", "nan", "crash-late", "helper"]:
    gym.register(f"Drift-{mode}-v0", entry_point=Drift, kwargs={"mode": mode}, max_episode_steps=50)
