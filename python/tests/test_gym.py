"""`dycot.Descriptor.from_gymnasium` and `dycot.gym.SandboxedReward` on real gymnasium envs,
one the project does not implement (Pendulum-v1) among them."""

import json
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import dycot
from dycot.gym import SandboxedReward
from conftest import UPRIGHT, dycot_bin

PENDULUM_NAMES = ["cos_theta", "sin_theta", "angular_velocity"]

# Upright and still: the pendulum's own cost, written against the derived accessors.
PENDULUM = """
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let angle = t.obs.sin_theta().atan2(t.obs.cos_theta());
    c.add("angle", -angle * angle);
    c.add("speed", -0.1 * t.obs.angular_velocity() * t.obs.angular_velocity());
    c.add("effort", -0.001 * t.action.action_0() * t.action.action_0());
    c.get("angle") + c.get("speed") + c.get("effort")
}
"""


def pendulum_descriptor():
    return dycot.Descriptor.from_gymnasium(
        gym.make("Pendulum-v1"),
        names=PENDULUM_NAMES,
        meanings={"angular_velocity": "angular velocity of the pendulum, positive = counter-clockwise"},
        units={"angular_velocity": "rad/s"},
    )


def test_a_descriptor_derived_from_pendulum():
    d = pendulum_descriptor()
    dd = d.to_dict()
    assert d.id == "pendulum_v1" and dd["reference"] == "Pendulum-v1"
    assert [f["name"] for f in dd["observation"]] == PENDULUM_NAMES
    assert dd["observation"][2]["range"] == [-8.0, 8.0] and dd["observation"][2]["unit"] == "rad/s"
    assert dd["action"]["kind"] == "continuous" and dd["action"]["dims"][0]["range"] == [-2.0, 2.0]
    assert dd["max_episode_steps"] == 200
    assert not d.built_in and d.obs_dim == 3 and d.action_dim == 1
    assert dycot.Descriptor.from_dict(dd) == d


def test_the_derived_descriptor_works_with_the_cli(tmp_path):
    d = pendulum_descriptor()
    d.save(tmp_path / "pendulum.json")
    assert dycot.Descriptor.from_file(tmp_path / "pendulum.json") == d
    (tmp_path / "r.rs").write_text(PENDULUM)
    out = subprocess.run(
        [dycot_bin(), "reward", "check", str(tmp_path / "r.rs"), "--env", str(tmp_path / "pendulum.json"), "--json"],
        capture_output=True,
        text=True,
    )
    report = json.loads(out.stdout)
    assert report["ok"], report
    local = dycot.Reward(PENDULUM, descriptor=d).check()
    assert local["ok"] and local["wasm_hash"] == report["wasm_hash"]


def test_unsupported_spaces_and_wrong_names_are_value_errors():
    env = gym.make("Pendulum-v1")
    with pytest.raises(ValueError, match="3 values"):
        dycot.Descriptor.from_gymnasium(env, names=["a", "b"])

    class DictObs(gym.Env):
        observation_space = gym.spaces.Dict({"x": gym.spaces.Discrete(2)})
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match="Dict is not supported"):
        dycot.Descriptor.from_gymnasium(DictObs(), names=["x"])


def test_the_wrapper_scores_pendulum_in_a_sync_vector_env():
    d = pendulum_descriptor()
    r = dycot.Reward(PENDULUM, descriptor=d)
    envs = gym.vector.SyncVectorEnv([lambda: SandboxedReward(gym.make("Pendulum-v1"), r) for _ in range(3)])
    obs, _ = envs.reset(seed=0)
    rng = np.random.default_rng(0)
    ended = np.zeros(3, bool)
    truncations = 0
    for _ in range(250):  # past the 200-step truncation: the autoreset path runs too
        action = rng.uniform(-2, 2, (3, 1)).astype(np.float32)
        nxt, rew, term, trunc, info = envs.step(action)
        # gymnasium's next-step autoreset: an env that ended last step is reset by this
        # step (reward 0, the wrapper not called); every other env was scored in the sandbox.
        angle = np.arctan2(obs[:, 1], obs[:, 0])
        want = -angle**2 - 0.1 * obs[:, 2] ** 2 - 0.001 * action[:, 0] ** 2
        np.testing.assert_allclose(rew[~ended], want[~ended], rtol=1e-4, atol=1e-5)
        if (~ended).any():  # a step where every env resets reports no wrapper info
            assert np.all(np.isfinite(info["env_reward"][~ended]))
            assert {k for k in info["reward_components"] if not k.startswith("_")} == {"angle", "speed", "effort"}
        ended = term | trunc
        truncations += int(trunc.sum())
        obs = nxt
    assert truncations == 3  # each env truncated at step 200 and was reset at step 201
    envs.close()


def test_the_wrapper_on_cartpole_with_quantities_and_state_reset_per_episode():
    counter = """
#[derive(Default)]
struct State { steps: f32 }
fn compute_reward(t: &Transition, s: &mut State, c: &mut Components) -> f32 {
    s.steps += 1.0;
    c.add("step_index_matches", if s.steps == t.step_index() { 1.0 } else { 0.0 });
    c.get("step_index_matches")
}
"""
    r = dycot.Reward(counter, env="cartpole")

    class Steps(gym.Wrapper):
        """Counts the steps of each episode into `info` (CartPole-v1 does not report them)."""

        def reset(self, **kw):
            self.n = 0
            return self.env.reset(**kw)

        def step(self, a):
            self.n += 1
            o, rw, te, tr, info = self.env.step(a)
            return o, rw, te, tr, dict(info, steps=self.n)

    def quantities(env, action, info):
        return [10.0 if int(action) == 1 else -10.0, float(info["steps"])]

    env = SandboxedReward(Steps(gym.make("CartPole-v1")), r, quantities=quantities)
    with pytest.raises(ValueError, match="quantities"):
        SandboxedReward(gym.make("CartPole-v1"), r)
    episodes = 0
    env.reset(seed=1)
    for _ in range(300):
        _, rew, term, trunc, info = env.step(env.action_space.sample())
        assert rew == 1.0, info  # State counted this episode's steps only
        assert info["env_reward"] == 1.0 and info["reward_components"] == {"step_index_matches": 1.0}
        if term or trunc:
            episodes += 1
            env.reset()
    assert episodes >= 3


def test_descriptors_pickle_and_names_must_be_strings():
    import copy
    import pickle

    d = pendulum_descriptor()
    assert pickle.loads(pickle.dumps(d)) == d and copy.deepcopy(d) == d
    with pytest.raises(ValueError, match="not a string"):
        dycot.Descriptor.from_gymnasium(gym.make("Pendulum-v1"), names=[1, 2, 3])


def test_the_wrapper_refuses_an_env_that_does_not_match_the_descriptor():
    r = dycot.Reward(PENDULUM, descriptor=pendulum_descriptor())
    env = SandboxedReward(gym.make("MountainCarContinuous-v0"), r)  # 2 observation values, not 3
    with pytest.raises(ValueError, match="observation has 2 values; the reward's descriptor has 3"):
        env.reset(seed=0)
    with pytest.raises(RuntimeError, match="before reset"):
        SandboxedReward(gym.make("Pendulum-v1"), r).step([0.0])
