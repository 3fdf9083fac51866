"""`dycot.Reward`: compile, evaluate batches, State per slot, threads, pickling, the CLI's answer."""

import json
import pickle
import subprocess
import threading

import numpy as np
import pytest

import dycot
from conftest import COUNTER, ROOT, UPRIGHT, cartpole_batch, dycot_bin


def test_envs_and_describe():
    assert "cartpole" in dycot.envs()
    d = dycot.describe("CartPole-v1")
    assert d["id"] == "cartpole"
    assert [f["name"] for f in d["observation"]][2] == "pole_angle"
    with pytest.raises(ValueError, match="unknown env"):
        dycot.describe("no_such_env")


def test_evaluate_returns_rewards_and_components(upright):
    obs, action, nxt, term, q = cartpole_batch(64)
    rewards, parts = upright.evaluate(obs, action, nxt, term, quantities=q)
    assert rewards.dtype == np.float32 and rewards.shape == (64,)
    assert list(parts) == ["upright", "force"]
    expect_upright = 1.0 - np.abs(nxt[:, 2]) / np.float32(0.2095)
    np.testing.assert_allclose(parts["upright"], expect_upright, rtol=1e-6)
    np.testing.assert_allclose(parts["force"], 0.01 * q[:, 0], rtol=1e-6)
    np.testing.assert_allclose(rewards, parts["upright"] + parts["force"], rtol=1e-6)


def test_evaluate_equals_the_cli(tmp_path, upright):
    obs, action, nxt, term, q = cartpole_batch(32, seed=3)
    transitions = [
        {
            "obs": obs[i].tolist(),
            "action": [float(action[i])],
            "next_obs": nxt[i].tolist(),
            "terminated": bool(term[i]),
            "quantities": q[i].tolist(),
        }
        for i in range(32)
    ]
    (tmp_path / "t.json").write_text(json.dumps({"transitions": transitions}))
    (tmp_path / "r.rs").write_text(UPRIGHT)
    out = subprocess.run(
        [dycot_bin(), "reward", "eval", str(tmp_path / "r.rs"), "--env", "cartpole", "--transitions", str(tmp_path / "t.json")],
        capture_output=True,
        text=True,
        check=True,
    )
    cli = json.loads(out.stdout)
    assert cli["ok"], cli
    rewards, parts = upright.evaluate(obs, action, nxt, term, quantities=q)
    assert rewards.tolist() == cli["rewards"]  # bit-identical: the same module, the same f32s
    assert {k: v.tolist() for k, v in parts.items()} == cli["components"]


def test_state_persists_per_slot_and_resets_at_episode_start():
    r = dycot.Reward(COUNTER, env="cartpole")
    obs, action, nxt, term, q = cartpole_batch(4)
    slots = [0, 1, 0, 0]
    rewards, _ = r.evaluate(obs, action, nxt, [False] * 4, quantities=q, env_index=slots)
    assert rewards.tolist() == [1.0, 1.0, 2.0, 3.0]
    rewards, _ = r.evaluate(obs[:2], action[:2], nxt[:2], [False, False], quantities=q[:2], env_index=[0, 1])
    assert rewards.tolist() == [4.0, 2.0]
    rewards, _ = r.evaluate(obs[:1], action[:1], nxt[:1], [False], episode_start=[True], quantities=q[:1], env_index=[0])
    assert rewards.tolist() == [1.0]
    r.reset()
    rewards, _ = r.evaluate(obs[:1], action[:1], nxt[:1], [False], quantities=q[:1], env_index=[1])
    assert rewards.tolist() == [1.0]


def test_bad_arrays_are_value_errors(upright):
    obs, action, nxt, term, q = cartpole_batch(8)
    with pytest.raises(ValueError, match="obs"):
        upright.evaluate(obs[:, :3], action, nxt, term, quantities=q)
    with pytest.raises(ValueError, match="quantities"):
        upright.evaluate(obs, action, nxt, term)
    with pytest.raises(ValueError, match="discrete action"):
        upright.evaluate(obs, np.full(8, 2), nxt, term, quantities=q)
    with pytest.raises(ValueError, match="flags are 0 or 1"):
        upright.evaluate(obs, action, nxt, np.full(8, 0.5), quantities=q)
    with pytest.raises(ValueError, match="env slots"):
        upright.evaluate(obs, action, nxt, term, quantities=q, env_index=np.full(8, 5000))
    # The reward is unharmed.
    assert upright.evaluate(obs, action, nxt, term, quantities=q)[0].shape == (8,)


def test_concurrent_threads_get_the_same_answers(upright):
    obs, action, nxt, term, q = cartpole_batch(512)
    want, _ = upright.evaluate(obs, action, nxt, term, quantities=q)
    got, errors = [], []

    def worker():
        try:
            for _ in range(20):
                got.append(upright.evaluate(obs, action, nxt, term, quantities=q)[0])
        except Exception as e:  # noqa: BLE001  (reported below)
            errors.append(e)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(got) == 80 and all(np.array_equal(g, want) for g in got)


def test_pickle_recompiles_the_same_module(upright):
    copy = pickle.loads(pickle.dumps(upright))
    assert copy.wasm_hash == upright.wasm_hash and copy.components == upright.components


def test_check_matches_the_cli_report(tmp_path, upright):
    report = upright.check()
    assert report["ok"] and report["env"] == "cartpole"
    assert {p["name"] for p in report["probes"]} >= {"random_policy", "zeros", "nan_observations"}
    (tmp_path / "r.rs").write_text(UPRIGHT)
    cli = json.loads(subprocess.run([dycot_bin(), "reward", "check", str(tmp_path / "r.rs"), "--env", "cartpole", "--json"], capture_output=True, text=True, check=True).stdout)
    assert cli["wasm_hash"] == report["wasm_hash"]
    assert [o["name"] for o in cli["outputs"]] == [o["name"] for o in report["outputs"]]
    assert cli["outputs"] == report["outputs"]  # same seed, same transitions, same statistics


def test_fuzz_finds_a_planted_nan():
    code = (ROOT / "examples/rewards/planted/nan_when_falling.rs").read_text()
    report = dycot.Reward(code, env="cartpole").fuzz(seconds=30, stop_on_finding=True)
    assert report["ok"] is False
    f = next(f for f in report["findings"] if f["kind"] == "invalid_output")
    assert f["class"] == "nan" and f["shrunk"], f


def test_assemblyscript_reward():
    r = dycot.Reward(
        """
function compute_reward(t: Transition, c: Components): f32 {
  c.add("upright", 1.0 - Mathf.abs(t.pole_angle()) / 0.2095);
  return c.get("upright");
}
""",
        env="cartpole",
        lang="as",
    )
    obs, action, nxt, term, q = cartpole_batch(16)
    rewards, parts = r.evaluate(obs, action, nxt, term, quantities=q)
    np.testing.assert_allclose(rewards, 1.0 - np.abs(nxt[:, 2]) / np.float32(0.2095), rtol=1e-6)  # t.x(): the next observation's


def test_the_readme_example_runs():
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## From Python") :]
    block = section[section.index("```python\n") + len("```python\n") :]
    block = block[: block.index("```")]
    exec(compile(block, "README.md (From Python)", "exec"), {})  # noqa: S102  (our own README)
