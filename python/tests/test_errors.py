"""Each failure is its own `dycot.errors` class with kind, line, message and details, and the
interpreter (and the reward object) survive every one of them."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import dycot
from dycot import errors
from conftest import ROOT, UPRIGHT, cartpole_batch


def snippet(body: str) -> str:
    return "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n" + body + "\n}\n"


def test_a_host_file_read_is_rejected_before_compiling_or_fails_at_run_time():
    # Read at compile time: refused by the scanner, with the construct and its line.
    with pytest.raises(errors.Rejected) as e:
        dycot.Reward(snippet('    let s = include_str!("/etc/passwd");\n    s.len() as f32'), env="cartpole")
    assert e.value.kind == "rejected" and e.value.line == 2
    assert e.value.details["kind"] == "rejected" and "include_str" in e.value.details["construct"]
    assert isinstance(e.value, dycot.RewardError)
    # Read at run time: wasm has no file system, so std's call fails and the unwrap panics.
    r = dycot.Reward(snippet('    std::fs::read_to_string("/etc/passwd").unwrap().len() as f32'), env="cartpole")
    z = np.zeros((1, 4), np.float32)
    with pytest.raises(errors.Trap) as e:
        r.evaluate(z, [0], z, [False], quantities=[[10, 1]])
    assert e.value.details["trap"] == "panic" and e.value.line == 2 and "unsupported" in e.value.message.lower()


def test_a_type_error_is_a_compile_error_with_its_line():
    with pytest.raises(errors.CompileError) as e:
        dycot.Reward(snippet("    let x: f32 = 1.0;\n    x + undefined_name"), env="cartpole")
    assert e.value.line == 3
    diags = e.value.details["diagnostics"]
    assert any(d["level"] == "error" and d["line"] == 3 for d in diags), diags


def test_an_infinite_loop_traps_names_its_transition_and_the_reward_stays_usable():
    r = dycot.Reward(
        snippet("    let mut x = t.next.cart_position();\n    if x > 0.5 { loop { x = x * 1.0001 + 1.0; if x == -7.0 { break; } } }\n    c.add(\"x\", x);\n    x"),
        env="cartpole",
        limits={"fuel_per_transition": 100_000},
    )
    obs, action, nxt, term, q = cartpole_batch(8)
    nxt[:, 0] = 0.0
    nxt[5, 0] = 1.0
    with pytest.raises(errors.Trap) as e:
        r.evaluate(obs, action, nxt, term, quantities=q)
    assert e.value.details["trap"] == "fuel"
    assert e.value.details["transition"] == 5 and "transition 5" in e.value.message
    nxt[5, 0] = 0.0
    rewards, _ = r.evaluate(obs, action, nxt, term, quantities=q)
    assert rewards.tolist() == [0.0] * 8


def test_a_nan_is_an_invalid_output_naming_transition_and_output():
    r = dycot.Reward(snippet("    if t.terminated() { f32::NAN } else { 1.0 }"), env="cartpole")
    obs, action, nxt, term, q = cartpole_batch(6)
    term = [False, False, False, True, False, False]
    with pytest.raises(errors.InvalidOutput) as e:
        r.evaluate(obs, action, nxt, term, quantities=q)
    assert e.value.details["transition"] == 3 and e.value.details["invalid"] == "nan"
    assert e.value.details["what"] == "reward"


def test_a_panic_traps_with_its_snippet_line():
    r = dycot.Reward(snippet("    let v = [1.0f32, 2.0];\n    let i = if t.terminated() { 7 } else { 0 };\n    v[i]"), env="cartpole")
    obs, action, nxt, term, q = cartpole_batch(2)
    with pytest.raises(errors.Trap) as e:
        r.evaluate(obs, action, nxt, [False, True], quantities=q)
    assert e.value.details["trap"] == "panic" and e.value.line == 4
    assert e.value.details["transition"] == 1


def test_a_batch_over_the_limit_is_misuse():
    r = dycot.Reward(UPRIGHT, env="cartpole", limits={"max_batch": 4})
    obs, action, nxt, term, q = cartpole_batch(5)
    with pytest.raises(errors.Misuse, match="exceeds the limit of 4"):
        r.evaluate(obs, action, nxt, term, quantities=q)
    assert r.evaluate(obs[:4], action[:4], nxt[:4], term[:4], quantities=q[:4])[0].shape == (4,)


def test_unknown_limits_and_languages_are_value_errors():
    with pytest.raises(ValueError, match="unknown limit"):
        dycot.Reward(UPRIGHT, env="cartpole", limits={"fuel": 1})
    with pytest.raises(ValueError, match="unknown language"):
        dycot.Reward(UPRIGHT, env="cartpole", lang="python")
    with pytest.raises(ValueError, match="exactly one"):
        dycot.Reward(UPRIGHT)


def test_a_bad_descriptor_is_a_descriptor_error():
    d = dycot.describe("cartpole")
    d["observation"][0]["name"] = "fn"  # a keyword: the generated accessor could not exist
    with pytest.raises(errors.DescriptorError, match="reserved|keyword"):
        dycot.Descriptor.from_dict(d)
    d = dycot.describe("cartpole")
    d["surprise"] = 1
    with pytest.raises(errors.DescriptorError, match="surprise"):
        dycot.Descriptor.from_dict(d)
    with pytest.raises(errors.DescriptorError):
        dycot.Descriptor.from_dict({"id": float("nan")})


def test_a_missing_toolchain_is_toolchain_missing(tmp_path):
    # A fresh interpreter without `node` on PATH cannot run the AssemblyScript compiler; an
    # empty module cache means nothing is served from it.
    prog = textwrap.dedent(
        """
        import dycot
        try:
            dycot.Reward('function compute_reward(t: Transition, c: Components): f32 { return 1.0; }', env="cartpole", lang="as")
            print("NO ERROR")
        except dycot.ToolchainMissing as e:
            print("KIND", e.kind, "|", e.message)
        """
    )
    env = dict(os.environ, DYCOT_CACHE_DIR=str(tmp_path / "cache"), PATH=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.stdout.startswith("KIND toolchain |"), out.stdout + out.stderr
    assert "AssemblyScript" in out.stdout


def test_the_interpreter_survives_hostile_snippets():
    # Each in a child interpreter: it must end normally with the typed error, not crash.
    hostile = {
        "Rejected": snippet('    let _ = include_str!("/etc/shadow");\n    0.0'),
        "Rejected ": snippet("    unsafe { *(0x10 as *const f32) }"),
        "Trap": snippet("    let mut v = Vec::new();\n    loop { v.push([0u8; 65536]); }"),
        "Trap ": snippet('    std::fs::read("/etc/shadow").unwrap().len() as f32'),
    }
    for want, code in hostile.items():
        prog = textwrap.dedent(
            f"""
            import numpy as np, dycot
            try:
                r = dycot.Reward({code!r}, env="cartpole")
                z = np.zeros((1, 4), np.float32)
                r.evaluate(z, [0], z, [False], quantities=[[10, 1]])
                print("NO ERROR")
            except dycot.RewardError as e:
                print(type(e).__name__, e.kind)
            """
        )
        out = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr
        assert out.stdout.split()[0] == want.strip(), out.stdout + out.stderr


def test_guest_text_in_a_message_cannot_drive_the_terminal():
    r = dycot.Reward(snippet('    panic!("\\x1b[31mred\\x1b]0;title\\x07\\u{202e}")'), env="cartpole")
    z = np.zeros((1, 4), np.float32)
    with pytest.raises(errors.Trap) as e:
        r.evaluate(z, [0], z, [False], quantities=[[10, 1]])
    assert "\x1b" not in e.value.message and "\x07" not in e.value.message and "\u202e" not in e.value.message
    assert "\\x1b[31mred" in e.value.message and "\\u{202e}" in e.value.message


def test_inputs_that_are_not_plain_numbers_are_value_errors():
    r = dycot.Reward(UPRIGHT, env="cartpole")
    obs, action, nxt, term, q = cartpole_batch(3)
    for kwargs, match in [
        ({"env_index": [0.5, 0.7, 0.9]}, "integers"),
        ({"env_index": ["7", "7", "7"]}, "integers"),
        ({"env_index": [True, False, True]}, "integers"),
        ({"env_index": np.array([2**64 - 1] * 3, np.uint64)}, "18446744073709551615"),
    ]:
        with pytest.raises(ValueError, match=match):
            r.evaluate(obs, action, nxt, term, quantities=q, **kwargs)
    with pytest.raises(ValueError, match="numbers"):
        r.evaluate(obs.astype(str), action, nxt, term, quantities=q)
    with pytest.raises(ValueError, match="numbers"):
        r.evaluate(obs.astype(complex), action, nxt, term, quantities=q)
    huge = obs.astype(np.float64)
    huge[1, 2] = 1e300
    with pytest.raises(ValueError, match=r"obs`\[1, 2\].*too large for float32"):
        r.evaluate(huge, action, nxt, term, quantities=q)
    with pytest.raises(ValueError, match="at most 1 MiB"):
        dycot.Reward(UPRIGHT, env="cartpole", limits={"max_wasm_stack": 64 << 20})


def test_names_the_generated_code_needs_are_reserved():
    for name in ["into", "try_into"]:
        d = dycot.describe("cartpole")
        d["id"] = "mine"
        d["observation"][0]["name"] = name
        with pytest.raises(errors.DescriptorError, match="reserved"):
            dycot.Descriptor.from_dict(d)
