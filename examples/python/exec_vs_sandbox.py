"""Replacing an `exec()`-based reward evaluator (the Text2Reward / Eureka pattern) with
`dycot.Reward`, and what each catches.

    bash scripts/python.sh develop && .venv/bin/python examples/python/exec_vs_sandbox.py

Today's loops take the LLM's reward source and run it in the trainer's own interpreter:

    namespace = {"np": np}
    exec(reward_code_str, namespace)          # whatever the model wrote runs here, now
    reward = namespace["compute_dense_reward"](obs, action, next_obs)

With dycot the model writes the same function as a Rust (or AssemblyScript) snippet against
the env's typed accessors; it is compiled in a jail and runs in WebAssembly under fuel,
memory, stack and deadline limits:

    reward = dycot.Reward(reward_code_str, env="cartpole")
    rewards, components = reward.evaluate(obs, action, next_obs, terminated, quantities=q)

What changes: one batched call instead of a Python call per step; failures arrive as typed
exceptions (`dycot.Rejected`, `dycot.Trap`, `dycot.InvalidOutput`, ...) that a Repair prompt
can quote, instead of a hung trainer, a leaked file or a NaN in the return.
"""

import subprocess
import sys
import textwrap

import numpy as np

import dycot

# Three generated rewards with the classic failure modes, in both forms.
CASES = {
    "hang": (
        "def compute_dense_reward(next_obs):\n    while next_obs[0] > 0.1:\n        pass\n    return 1.0\n",
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let mut x = t.cart_position();\n    while x > 0.1 { x = x * 1.0; }\n    1.0\n}\n",
    ),
    "host file read": (
        "def compute_dense_reward(next_obs):\n    return float(len(open('/etc/passwd').read()))\n",
        'fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    std::fs::read_to_string("/etc/passwd").unwrap().len() as f32\n}\n',
    ),
    "NaN": (
        "import numpy as np\ndef compute_dense_reward(next_obs):\n    return float(np.sqrt(next_obs[2] - 1.0)) if next_obs[2] < 0 else 1.0\n",
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    if t.pole_angle() < 0.0 { (t.pole_angle() - 1.0).sqrt() } else { 1.0 }\n}\n",
    ),
}


def run_exec(code: str) -> str:
    """The exec() pattern, in a child interpreter so that a hang cannot stop this script."""
    prog = textwrap.dedent(
        f"""
        ns = {{}}
        exec({code!r}, ns)
        print(repr(ns["compute_dense_reward"]([0.5, 0.0, -0.05, 0.0])))
        """
    )
    try:
        out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=5)
    except subprocess.TimeoutExpired:
        return "the trainer hangs (killed after 5 s by this demo; in a real loop nothing kills it)"
    if out.returncode:
        return "exception: " + out.stderr.strip().splitlines()[-1]
    return "returned " + out.stdout.strip() + " (nothing noticed)"


def run_sandboxed(code: str) -> str:
    obs = np.array([[0.5, 0.0, -0.05, 0.0]], np.float32)
    try:
        r = dycot.Reward(code, env="cartpole")
        rewards, _ = r.evaluate(obs, [0], obs, [False], quantities=[[-10.0, 1.0]])
        return f"returned {rewards[0]}"
    except dycot.RewardError as e:
        return f"{type(e).__name__} ({e.kind}, line {e.line}): {e.message}"


if __name__ == "__main__":
    for name, (py, rust) in CASES.items():
        print(f"== {name}")
        print(f"   exec():       {run_exec(py)}")
        print(f"   dycot.Reward: {run_sandboxed(rust)}")
