"""Benchmark (not a test): the sandboxed reward from Python against the same reward in numpy
and `exec()`'d as plain Python, and the gymnasium wrapper's cost per env step.

    bash scripts/python.sh develop && .venv/bin/python examples/python/bench_reward.py [--rounds 5]

Prints one JSON object: per case min/median/max over rounds. `--mujoco` also times the wrapper
on MuJoCo's InvertedPendulum-v5 (installs `mujoco` and `imageio` into the venv on first use).
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np

import dycot
from dycot.gym import SandboxedReward

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
with open(os.path.join(ROOT, "examples", "rewards", "cartpole_upright.rs"), encoding="utf-8") as f:
    RUST = f.read()

# The same reward as the LLM-reward loops run it today: source text exec()'d in-process.
PYTHON = '''
def compute_reward(next_obs, terminated):
    upright = 1.0 - abs(next_obs[2]) / 0.2095
    centered = 0.5 * (1.0 - abs(next_obs[0]) / 2.4)
    calm = -0.05 * min(abs(next_obs[3]), 5.0)
    failure = -1.0 if terminated else 0.0
    return upright + centered + calm + failure, {"upright": upright, "centered": centered, "calm": calm, "failure": failure}
'''


def numpy_reward(next_obs, terminated):
    upright = 1.0 - np.abs(next_obs[:, 2]) / np.float32(0.2095)
    centered = 0.5 * (1.0 - np.abs(next_obs[:, 0]) / np.float32(2.4))
    calm = -0.05 * np.minimum(np.abs(next_obs[:, 3]), 5.0)
    failure = np.where(terminated, -1.0, 0.0).astype(np.float32)
    return upright + centered + calm + failure


def timed(fn, repeats):
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def stats(xs):
    return {"min": min(xs), "median": statistics.median(xs), "max": max(xs)}


def step_cost(make, reward, quantities, steps):
    """Seconds per env step: plain env vs the wrapped one, same seed and actions."""
    out = {}
    for name, wrap in (("plain", False), ("sandboxed", True)):
        env = make()
        if wrap:
            env = SandboxedReward(env, reward, quantities=quantities)
        env.reset(seed=0)
        env.action_space.seed(0)
        t = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        out[name] = (time.perf_counter() - t) / steps
        env.close()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--mujoco", action="store_true")
    a = ap.parse_args()

    n = a.batch
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.2, 0.2, (n, 4)).astype(np.float32)
    nxt = obs + rng.uniform(-0.05, 0.05, (n, 4)).astype(np.float32)
    action = rng.integers(0, 2, n)
    term = rng.random(n) < 0.02
    q = np.stack([np.where(action == 1, 10.0, -10.0), np.ones(n)], axis=1).astype(np.float32)
    r = dycot.Reward(RUST, env="cartpole")
    ns = {}
    exec(PYTHON, ns)  # noqa: S102  (the pattern this benchmark compares against)
    py_fn = ns["compute_reward"]
    rows = [(nxt[i].tolist(), bool(term[i])) for i in range(n)]

    want = numpy_reward(nxt, term)
    got, _ = r.evaluate(obs, action, nxt, term, quantities=q)
    assert np.allclose(got, want, atol=1e-5), "the three implementations must agree"

    cases = {"sandboxed_evaluate": [], "numpy": [], "exec_python_per_step": []}
    for _ in range(a.rounds):
        cases["sandboxed_evaluate"].append(timed(lambda: r.evaluate(obs, action, nxt, term, quantities=q), 50) / n)
        cases["numpy"].append(timed(lambda: numpy_reward(nxt, term), 50) / n)
        cases["exec_python_per_step"].append(timed(lambda: [py_fn(o, t) for o, t in rows], 3) / n)
    batch = {k: stats([x * 1e9 for x in v]) for k, v in cases.items()}  # ns per transition

    def cartpole_q(env, act, info):
        return [10.0 if int(act) == 1 else -10.0, 1.0]

    wrap = {}
    per = [step_cost(lambda: gym.make("CartPole-v1"), r, cartpole_q, a.steps) for _ in range(a.rounds)]
    wrap["CartPole-v1"] = {k: stats([p[k] * 1e6 for p in per]) for k in ("plain", "sandboxed")}
    if a.mujoco:
        try:
            import imageio  # noqa: F401
            import mujoco  # noqa: F401
        except ImportError:  # gymnasium[mujoco]'s packages
            subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "mujoco==3.3.7", "imageio==2.37.0"], check=True)
        make = lambda: gym.make("InvertedPendulum-v5")  # noqa: E731
        names = {"observation": ["cart_position", "pole_angle", "cart_velocity", "pole_angular_velocity"], "action": ["force"]}
        d = dycot.Descriptor.from_gymnasium(make(), names=names)
        rm = dycot.Reward(
            "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"upright\", 1.0 - t.pole_angle().abs());\n    c.get(\"upright\")\n}\n",
            descriptor=d,
        )
        per = [step_cost(make, rm, None, a.steps) for _ in range(a.rounds)]
        wrap["InvertedPendulum-v5"] = {k: stats([p[k] * 1e6 for p in per]) for k in ("plain", "sandboxed")}

    med = {k: v["median"] for k, v in batch.items()}
    print(
        json.dumps(
            {
                "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "python": platform.python_version()},
                "batch": n,
                "rounds": a.rounds,
                "ns_per_transition": batch,
                "ratios_median": {
                    "sandboxed_vs_numpy": med["sandboxed_evaluate"] / med["numpy"],
                    "exec_python_vs_sandboxed": med["exec_python_per_step"] / med["sandboxed_evaluate"],
                },
                "us_per_env_step": wrap,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
