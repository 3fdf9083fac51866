"""`dycot train/fuzz/run --env gym:<id>`: the host steps gymnasium envs in a worker process
(`python -m dycot.envworker`) and keeps PPO, the sandbox, the fuzzer and the search in Rust.
Every test runs the real binary against real gymnasium envs: Pendulum-v1 (not one of the
project's envs) and the test envs of `gymenvs/`, one per way a worker can fail."""

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import dycot
from conftest import dycot_bin

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "gymenvs"))
import dycot_test_envs  # noqa: E402  (registers the Drift envs)

PENDULUM_REWARD = """
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("upright", t.next.cos_theta());
    c.add("still", -0.1 * t.next.angular_velocity().abs());
    c.get("upright") + c.get("still")
}
"""

DRIFT_REWARD = """
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("centred", -t.next.position().abs());
    c.get("centred")
}
"""


def worker_env():
    env = dict(os.environ)
    env["DYCOT_PYTHON"] = sys.executable
    env["PYTHONPATH"] = os.pathsep.join([str(HERE / "gymenvs"), env.get("PYTHONPATH", "")])
    return env


def dycot_cli(*args, timeout=600):
    return subprocess.run([dycot_bin(), *map(str, args)], capture_output=True, text=True, env=worker_env(), timeout=timeout)


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    path = tmp_path_factory.mktemp("pendulum") / "pendulum.json"
    d = dycot.Descriptor.from_gymnasium(
        gym.make("Pendulum-v1"),
        names=["cos_theta", "sin_theta", "angular_velocity"],
        task="Swing the pendulum up and keep it upright using little torque.",
        success=-200.0,
    )
    d.save(path)
    return path


@pytest.fixture(scope="module")
def drift(tmp_path_factory):
    path = tmp_path_factory.mktemp("drift") / "drift.json"
    d = dycot.Descriptor.from_gymnasium(
        gym.make("Drift-ok-v0"),
        names=["position", "velocity"],
        id="drift",
        fitness_key="closeness",
        success=-0.1,
    )
    d.save(path)
    return path


def test_train_on_a_gymnasium_env_with_a_sandboxed_reward(pendulum, tmp_path):
    (tmp_path / "r.rs").write_text(PENDULUM_REWARD)
    p = dycot_cli("train", "--env", "gym:Pendulum-v1", "--descriptor", pendulum, "--reward", tmp_path / "r.rs",
                  "--steps", 2048, "--out", tmp_path / "out", "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["env"] == "gym:Pendulum-v1" and summary["steps"] == 2048
    # Pendulum's own return is negative: 200 steps of at least -16.3 each.
    assert -3300 < summary["final_fitness"] < 0, summary
    curve = [json.loads(l) for l in (tmp_path / "out" / "curve.jsonl").read_text().splitlines()]
    assert curve and [name for name, _ in curve[-1]["components"]] == ["upright", "still"]


def test_fitness_comes_from_the_descriptors_info_key(drift, tmp_path):
    p = dycot_cli("train", "--env", "gym:dycot_test_envs:Drift-ok-v0", "--descriptor", drift, "--steps", 1024,
                  "--out", tmp_path / "out", "--json")
    assert p.returncode == 0, p.stderr
    fit = json.loads(p.stdout)["final_fitness"]
    # -|x| at the last step: within [-5, 0], not the 50-step return of the env's own reward.
    assert -5.0 <= fit <= 0.0, fit


@pytest.mark.parametrize(
    "mode, message",
    [
        ("crash", "the env worker exited (exit status: 3)"),
        ("hang", "the env worker did not answer within 2 s (stepping); it was stopped"),
        ("shape", "the env does not match its descriptor: an observation of 3 values; the descriptor has 2"),
        ("raise", "the env worker failed: RuntimeError: the env broke \\x1b[2J here"),
        ("nan", "the env worker sent an invalid frame: an observation value 0 is NaN"),
    ],
)
def test_a_failing_worker_is_a_typed_error_that_ends_the_training(drift, tmp_path, mode, message):
    p = dycot_cli("train", "--env", f"gym:dycot_test_envs:Drift-{mode}-v0", "--descriptor", drift, "--steps", 512,
                  "--step-timeout", 2, "--out", tmp_path / "out", timeout=60)
    assert p.returncode != 0
    assert message in p.stderr, p.stderr
    assert "\x1b" not in p.stderr and "panicked" not in p.stderr


def test_a_descriptor_of_the_wrong_shape_is_refused_before_training(pendulum, tmp_path):
    p = dycot_cli("train", "--env", "gym:dycot_test_envs:Drift-ok-v0", "--descriptor", pendulum, "--steps", 512,
                  "--out", tmp_path / "out")
    assert p.returncode != 0
    assert "2 observation values where the descriptor has 3" in p.stderr, p.stderr


def test_fuzz_rolls_out_in_the_worker_and_reports_when_it_cannot(drift, tmp_path):
    (tmp_path / "r.rs").write_text(DRIFT_REWARD)
    ok = dycot_cli("fuzz", tmp_path / "r.rs", "--env", "gym:dycot_test_envs:Drift-ok-v0", "--descriptor", drift,
                   "--execs", 20000, "--json", "--corpus", tmp_path / "c1")
    assert ok.returncode == 0, ok.stderr
    report = json.loads(ok.stdout)
    assert report["ok"] and "rollout_error" not in report, report
    crashed = dycot_cli("fuzz", tmp_path / "r.rs", "--env", "gym:dycot_test_envs:Drift-crash-v0", "--descriptor",
                        drift, "--execs", 20000, "--json", "--corpus", tmp_path / "c2")
    report = json.loads(crashed.stdout)
    assert report["executions"] >= 20000 and "exited" in report["rollout_error"], report


def entry(role, k, j, text, model="qwen2.5-coder:7b"):
    return {"time": 0.0, "role": role, "stage": role, "iteration": k, "candidate": j, "backend": "scripted",
            "model": model, "temperature": 0.7, "seed": None, "messages": [], "response": text,
            "prompt_tokens": 1, "completion_tokens": 1, "latency_ms": 0.0, "error": None}


def code(body):
    return "```rust\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n" + body + "\n}\n```"


def transcript(path):
    script = [
        entry("think", 0, None, "Reward keeping the pendulum upright (cos theta near 1) and still."),
        entry("code", 0, 0, code('    c.add("upright", t.next.cos_theta());\n    c.get("upright")')),
        # A host file read: refused before compiling, and Repair fixes it.
        entry("code", 0, 1, code('    let s = std::fs::read_to_string("/etc/passwd").unwrap();\n    s.len() as f32')),
        entry("repair", 0, 1, code('    c.add("still", -t.next.angular_velocity().abs());\n    c.get("still")')),
        entry("analysis", 0, None, "Upright works best; add a small penalty on speed.", model="gemma3:4b"),
        entry("code", 1, 0, code('    c.add("upright", t.next.cos_theta());\n    c.add("still", -0.1 * t.next.angular_velocity().abs());\n    c.get("upright") + c.get("still")')),
        entry("code", 1, 1, code('    c.add("upright", t.next.cos_theta());\n    c.get("upright")')),
    ]
    path.write_text("".join(json.dumps(e) + "\n" for e in script))


def run_search(env, descriptor, tmp_path, name):
    transcript(tmp_path / "script.jsonl")
    out = tmp_path / name
    p = dycot_cli("run", "--env", env, "--descriptor", descriptor, "--llm", "replay", "--replay",
                  tmp_path / "script.jsonl", "--mode", "free-form", "--iterations", 2, "--candidates", 2,
                  "--train-steps", 2048, "--fuzz-seconds", 0.5, "--out", out)
    return p, out


def test_a_search_on_a_gymnasium_env_end_to_end(pendulum, tmp_path):
    p, out = run_search("gym:Pendulum-v1", pendulum, tmp_path, "run")
    assert p.returncode == 0, p.stderr + p.stdout
    assert "best reward: iteration" in p.stdout, p.stdout
    state = json.loads((out / "state.json").read_text())
    assert state["finished"] and state["env"] == "gym:Pendulum-v1"
    trained = [c for it in state["iterations"] for c in it["candidates"] if c.get("train")]
    assert len(trained) == 4, [c.get("attempts") for it in state["iterations"] for c in it["candidates"]]
    repaired = state["iterations"][0]["candidates"][1]
    assert len(repaired["attempts"]) == 2 and "std::fs" in repaired["attempts"][0]["error"], repaired["attempts"]
    # The descriptor the run used is kept beside it; the report names the env.
    assert json.loads((out / "env.json").read_text())["reference"] == "Pendulum-v1"
    assert "gym:Pendulum-v1" in (out / "report.html").read_text()
    # Resuming a finished run with one more iteration reads the copy, not the original file.
    os.rename(pendulum, str(pendulum) + ".moved")
    try:
        with open(tmp_path / "script.jsonl", "a") as f:
            f.write(json.dumps(entry("analysis", 1, None, "Keep both terms.", model="gemma3:4b")) + "\n")
            f.write(json.dumps(entry("code", 2, 1, code('    c.add("upright", t.next.cos_theta());\n    c.get("upright")'))) + "\n")
        resume = ["run", "--resume", out, "--iterations", 3, "--llm", "replay", "--replay", tmp_path / "script.jsonl"]
        # Stepping the env runs its code: a resume names it again, and the directory's own
        # `[gym] python` is not the interpreter it runs on.
        refused = dycot_cli(*resume)
        assert refused.returncode != 0 and "name it again" in refused.stderr, refused.stderr
        planted = tmp_path / "planted.sh"
        planted.write_text(f"#!/bin/sh\ntouch {tmp_path / 'PLANTED'}\nexit 1\n")
        planted.chmod(0o755)
        conf = (out / "config.toml").read_text().replace("[gym]\n", f'[gym]\npython = "{planted}"\n', 1)
        (out / "config.toml").write_text(conf)
        again = dycot_cli(*resume, "--env", "gym:Pendulum-v1")
        assert again.returncode == 0, again.stderr + again.stdout
        assert not (tmp_path / "PLANTED").exists()
        # An env.json edited since the run started is refused, not mixed into the run.
        edited = json.loads((out / "env.json").read_text())
        edited["observation"][0]["meaning"] = "something else"
        (out / "env.json").write_text(json.dumps(edited))
        changed = dycot_cli("run", "--resume", out, "--iterations", 4, "--llm", "replay", "--replay",
                            tmp_path / "script.jsonl", "--env", "gym:Pendulum-v1")
        assert changed.returncode != 0 and "not the one this run started with" in changed.stderr, changed.stderr
        assert len(json.loads((out / "state.json").read_text())["iterations"]) == 3
    finally:
        os.rename(str(pendulum) + ".moved", pendulum)


def test_a_search_survives_an_env_that_crashes(drift, tmp_path):
    script = [
        entry("think", 0, None, "Reward staying near the origin."),
        entry("code", 0, 0, code('    c.add("centred", -t.next.position().abs());\n    c.get("centred")')),
        entry("code", 0, 1, code('    c.add("slow", -t.next.velocity().abs());\n    c.get("slow")')),
    ]
    (tmp_path / "script.jsonl").write_text("".join(json.dumps(e) + "\n" for e in script))
    # The env from a run config, its descriptor named relative to the config file.
    conf = tmp_path / "conf"
    conf.mkdir()
    (conf / "drift.json").write_text(drift.read_text())
    (conf / "run.toml").write_text(
        'env = "gym:dycot_test_envs:Drift-crash-late-v0"\n[gym]\ndescriptor = "drift.json"\nstep_timeout_seconds = 5\n'
        '[search]\niterations = 1\ncandidates = 2\ntrain_steps = 4096\nfuzz_seconds = 0\nmode = "free_form"\n'
    )
    p = dycot_cli("run", "--config", conf / "run.toml", "--llm", "replay", "--replay", tmp_path / "script.jsonl",
                  "--out", tmp_path / "run")
    # Random play (500 steps) runs; each training's worker exits at its 1500th step: those
    # trainings end with the error, and the search finishes and says so.
    assert p.returncode == 0, p.stderr + p.stdout
    assert "no candidate trained successfully" in p.stdout, p.stdout
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert state["finished"]
    assert "env worker exited" in json.dumps(state), json.dumps(state)[:2000]


def test_the_readme_gym_block_runs(tmp_path):
    text = (HERE.parents[1] / "README.md").read_text()
    section = text[text.index("### The search on your own gymnasium env"):]
    block = section[section.index("```sh\n") + 6:]
    block = block[: block.index("```")]
    transcript(tmp_path / "script.jsonl")
    # The embedded model would take minutes per answer: the same run answered from a transcript.
    block = block.replace("--iterations 1", f"--llm replay --replay {tmp_path / 'script.jsonl'} --mode free-form --iterations 1")
    env = worker_env()
    env["PATH"] = os.pathsep.join([str(Path(dycot_bin()).parent), str(Path(sys.executable).parent), env["PATH"]])
    block = block.replace(".venv/bin/python", sys.executable)
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr + p.stdout
    assert "final fitness" in p.stdout and "best reward: iteration 0" in p.stdout, p.stdout


def test_a_discrete_observation_and_action_space(tmp_path):
    path = tmp_path / "lake.json"
    dycot.Descriptor.from_gymnasium(gym.make("FrozenLake-v1"), names=["cell"], id="lake", success=1.0).save(path)
    p = dycot_cli("train", "--env", "gym:FrozenLake-v1", "--descriptor", path, "--steps", 1024, "--out",
                  tmp_path / "out", "--json")
    assert p.returncode == 0, p.stderr
    assert 0.0 <= json.loads(p.stdout)["final_fitness"] <= 1.0


def test_ctrl_c_ends_a_gym_training_in_order(drift, tmp_path):
    # A terminal's Ctrl-C goes to the whole process group: the worker, in a group of its own,
    # does not see it; the host stops, evaluates and saves as for a built-in env.
    import signal
    import time

    p = subprocess.Popen([dycot_bin(), "train", "--env", "gym:dycot_test_envs:Drift-ok-v0", "--descriptor", drift,
                          "--steps", "10000000", "--out", str(tmp_path / "out")], env=worker_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        time.sleep(4)
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "interrupted at step" in out + err and (tmp_path / "out" / "policy.safetensors").is_file(), out + err


def test_what_an_env_starts_ends_with_its_worker(drift, tmp_path):
    pids = tmp_path / "pids"
    env = worker_env()
    env["DRIFT_HELPER_PIDS"] = str(pids)
    p = subprocess.run([dycot_bin(), "train", "--env", "gym:dycot_test_envs:Drift-helper-v0", "--descriptor", drift,
                        "--steps", "512", "--out", str(tmp_path / "out")], env=env, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    started = [int(x) for x in pids.read_text().split()]
    assert started
    for pid in started:
        try:
            os.kill(pid, 0)
            alive = open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        except (ProcessLookupError, FileNotFoundError):
            alive = False
        assert not alive, f"helper {pid} outlived its worker"


FAKE_WORKER = r'''
import json, struct, sys, time
inp, out = sys.stdin.buffer, sys.stdout.buffer
assert inp.read(1) == b"H"
(n,) = struct.unpack("<I", inp.read(4))
hello = json.loads(inp.read(n))
d = hello["descriptor"]
ad = 1 if d["action"]["kind"] == "discrete" else len(d["action"]["dims"])
od, envs = len(d["observation"]), hello["n"]
out.write(b"O" + struct.pack("<5I", 1, envs, od, ad, len(d.get("quantities", [])))); out.flush()
assert inp.read(1) == b"A"; inp.read(8)
out.write(b"O" + bytes(4 * envs * od)); out.flush()
if sys.argv[1] == "stop-reading":
    time.sleep(1000)  # and never reads again: the host's next request fills the pipe
while True:  # every step answered, no episode ever ending
    assert inp.read(1) == b"S"; inp.read(4 * envs * ad)
    out.write(b"O" + bytes(8 * envs * od) + bytes(8 * envs) + bytes(envs) + bytes(8 * envs)); out.flush()
'''


def fake_python(tmp_path, mode):
    fake = tmp_path / "fakepy"
    (tmp_path / "fake_worker.py").write_text(FAKE_WORKER)
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} {tmp_path / 'fake_worker.py'} {mode}\n")
    fake.chmod(0o755)
    return fake


def test_an_episode_that_never_ends_is_an_error_not_a_hang(drift, tmp_path):
    env = worker_env()
    env["DYCOT_PYTHON"] = str(fake_python(tmp_path, "endless"))
    p = subprocess.run([dycot_bin(), "train", "--env", "gym:Endless-v0", "--descriptor", str(drift), "--steps", "256",
                        "--out", str(tmp_path / "out")], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert "ran 50 steps without ending its episode" in p.stderr, p.stderr


def test_a_worker_that_stops_reading_cannot_block_the_host(tmp_path):
    fake = fake_python(tmp_path, "stop-reading")
    dims = [{"name": f"a{i}", "meaning": "a force", "unit": "N", "range": [-1.0, 1.0]} for i in range(4096)]
    wide = {"id": "wide", "reference": "none", "task": "Keep x at 0.", "max_episode_steps": 100,
            "observation": [{"name": "x", "meaning": "position", "unit": "m", "range": None}],
            "action": {"kind": "continuous", "dims": dims}, "fitness": "return",
            "success": {"description": "return above 0", "fitness_threshold": 0.0}, "builtin_reward": "-|x|"}
    (tmp_path / "wide.json").write_text(json.dumps(wide))
    (tmp_path / "ppo.toml").write_text("n_envs = 8\n")
    env = worker_env()
    env["DYCOT_PYTHON"] = str(fake)
    p = subprocess.run([dycot_bin(), "train", "--env", "gym:Wide-v0", "--descriptor", tmp_path / "wide.json",
                        "--config", tmp_path / "ppo.toml", "--steps", "512", "--step-timeout", "2", "--out",
                        tmp_path / "out"], env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0
    assert "did not answer within 2 s (stepping)" in p.stderr, p.stderr
