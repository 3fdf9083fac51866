"""`dycot.Client`: the same Reward interface against a real `dycot serve` on loopback, a
descriptor-described env included."""

import os
import re
import signal
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import dycot
from dycot.client import ServiceError
from conftest import COUNTER, UPRIGHT, cartpole_batch, dycot_bin
from test_gym import PENDULUM, pendulum_descriptor

TOKEN = "pytest-token"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    data = tmp_path_factory.mktemp("serve-data")
    env = dict(os.environ, DYCOT_SERVE_TOKEN=TOKEN)
    proc = subprocess.Popen(
        [dycot_bin(), "serve", "--listen", "127.0.0.1:0", "--data-dir", str(data)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        url = None
        for line in proc.stdout:
            m = re.search(r"listening on (http://\S+)", line)
            if m:
                url = m.group(1)
                break
        assert url, "the service did not say where it listens"
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_remote_evaluate_equals_local(service):
    client = dycot.Client(service, TOKEN)
    remote = client.Reward(UPRIGHT, env="cartpole")
    local = dycot.Reward(UPRIGHT, env="cartpole")
    assert remote.components == local.components
    assert remote.check_report["ok"]
    obs, action, nxt, term, q = cartpole_batch(300, seed=5)
    want, want_parts = local.evaluate(obs, action, nxt, term, quantities=q)
    got, got_parts = remote.evaluate(obs, action, nxt, term, quantities=q)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    assert all(np.array_equal(got_parts[k], want_parts[k]) for k in want_parts)


def test_remote_state_persists_across_calls_like_local(service):
    remote = dycot.Client(service, TOKEN).Reward(COUNTER, env="cartpole")
    obs, action, nxt, term, q = cartpole_batch(2)
    assert remote.evaluate(obs, action, nxt, [False, False], quantities=q)[0].tolist() == [1.0, 1.0]
    assert remote.evaluate(obs, action, nxt, [False, False], quantities=q)[0].tolist() == [2.0, 2.0]
    remote.reset()
    assert remote.evaluate(obs, action, nxt, [False, False], quantities=q)[0].tolist() == [1.0, 1.0]


def test_remote_errors_are_the_same_classes(service):
    client = dycot.Client(service, TOKEN)
    with pytest.raises(dycot.CompileError) as e:
        client.Reward("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    nope\n}\n", env="cartpole")
    assert e.value.line == 2
    with pytest.raises(dycot.Rejected):
        client.Reward('fn compute_reward(t: &Transition, c: &mut Components) -> f32 { include_str!("/etc/passwd").len() as f32 }', env="cartpole")
    # Passes the service's checks; panics on one magic cart position.
    trap = client.Reward(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    if t.cart_position() == 1.25 { panic!(\"magic\"); }\n    1.0\n}\n",
        env="cartpole",
    )
    obs, action, nxt, term, q = cartpole_batch(4)
    nxt[2, 0] = 1.25
    with pytest.raises(dycot.Trap) as e:
        trap.evaluate(obs, action, nxt, term, quantities=q)
    assert e.value.details["transition"] == 2
    with pytest.raises(ServiceError) as e:
        dycot.Client(service, "wrong-token").Reward(UPRIGHT, env="cartpole")
    assert e.value.status == 401


def test_a_described_env_through_the_service(service):
    client = dycot.Client(service, TOKEN)
    d = pendulum_descriptor()
    remote = client.Reward(PENDULUM, descriptor=d)
    local = dycot.Reward(PENDULUM, descriptor=d)
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
    act = rng.uniform(-2, 2, (50, 1)).astype(np.float32)
    got, _ = remote.evaluate(obs, act, obs, np.zeros(50, bool))
    assert np.array_equal(got, local.evaluate(obs, act, obs, np.zeros(50, bool))[0])
    # The id covers the descriptor: the same code for another described env is another reward.
    other = d.to_dict()
    other["observation"][2]["meaning"] = "spin"
    assert client.Reward(PENDULUM, descriptor=other).id != remote.id
    bad = d.to_dict()
    bad["observation"][0]["name"] = "Not An Identifier"
    with pytest.raises(dycot.DescriptorError):
        client.Reward(PENDULUM, descriptor=bad)


def test_client_shapes_are_checked_before_sending_and_empty_batches_work(service):
    remote = dycot.Client(service, TOKEN).Reward(UPRIGHT, env="cartpole")
    z = np.zeros((0, 4), np.float32)
    rewards, parts = remote.evaluate(z, np.zeros(0), z, np.zeros(0), quantities=np.zeros((0, 2)))
    assert rewards.shape == (0,) and all(v.shape == (0,) for v in parts.values())
    with pytest.raises(ValueError, match="`obs` has shape"):
        remote.evaluate(np.zeros((2, 5)), [0, 1], np.zeros((2, 5)), [0, 0], quantities=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="`next_obs` has shape"):
        remote.evaluate(np.zeros((1, 4)), [0], np.zeros((1, 2, 2)), [0], quantities=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="discrete action"):
        # Checked by the service: the client sends what it is given.
        try:
            remote.evaluate(np.zeros((1, 4)), [7], np.zeros((1, 4)), [0], quantities=np.zeros((1, 2)))
        except ServiceError as e:
            raise ValueError(e.details["message"]) from None
