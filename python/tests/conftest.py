"""Shared snippets and helpers. Every test compiles real snippets in the jail and runs them
in the sandbox; the compiled modules are cached, so a second run is faster."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

UPRIGHT = """
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("upright", 1.0 - t.next.pole_angle().abs() / 0.2095);
    c.add("force", 0.01 * t.applied_force());
    c.get("upright") + c.get("force")
}
"""

COUNTER = """
#[derive(Default)]
struct State { steps: f32 }
fn compute_reward(t: &Transition, s: &mut State, c: &mut Components) -> f32 {
    s.steps += 1.0;
    c.add("steps", s.steps);
    s.steps
}
"""


def dycot_bin() -> str:
    """The `dycot` binary of this checkout's release build (what the README's commands build)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/dycot/target"))
    exe = target / "release" / "dycot"
    if not exe.exists():
        subprocess.run(["cargo", "build", "--release", "--locked", "--bin", "dycot"], cwd=ROOT, check=True)
    return str(exe)


def cartpole_batch(n: int, seed: int = 0):
    """`n` cartpole-like transitions (obs, action, next_obs, terminated, quantities)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-0.2, 0.2, (n, 4)).astype(np.float32)
    nxt = obs + rng.uniform(-0.02, 0.02, (n, 4)).astype(np.float32)
    action = rng.integers(0, 2, n)
    q = np.stack([np.where(action == 1, 10.0, -10.0), np.arange(1, n + 1) % 500 + 1], axis=1).astype(np.float32)
    terminated = rng.random(n) < 0.05
    return obs, action, nxt, terminated, q


@pytest.fixture(scope="session")
def upright():
    import dycot

    return dycot.Reward(UPRIGHT, env="cartpole")
