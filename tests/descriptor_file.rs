//! An env described at run time: a descriptor JSON file drives `env describe`, the prelude
//! and `reward check` (real compiles), and a hostile one is refused with the field named.

mod common;
use common::dycot;

const THERMOSTAT: &str = r#"{
  "id": "thermostat",
  "reference": "a user's own env",
  "task": "Keep the room at 21 degrees with as little heating as possible.",
  "observation": [
    {"name": "temperature", "meaning": "room temperature", "unit": "C", "range": [5.0, 35.0]},
    {"name": "outside", "meaning": "outside temperature", "unit": "C"}
  ],
  "action": {"kind": "continuous", "dims": [{"name": "heat", "meaning": "heater power share", "unit": "-", "range": [0.0, 1.0]}]},
  "quantities": [{"name": "energy_used", "meaning": "energy used this step", "unit": "kWh", "range": [0.0, 2.0]}],
  "max_episode_steps": 288,
  "fitness": "minus the mean absolute deviation from 21 C",
  "success": {"description": "mean deviation under 1 C", "fitness_threshold": -1.0},
  "builtin_reward": "-|temperature - 21| - 0.1 * energy_used"
}"#;

const REWARD: &str = r#"fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    let comfort = -(t.temperature() - 21.0).abs();
    let energy = -0.1 * t.energy_used() - 0.01 * t.action.heat();
    c.add("comfort", comfort);
    c.add("energy", energy);
    comfort + energy
}
"#;

#[test]
fn a_descriptor_file_is_an_interface_for_describe_prelude_and_check() {
    let dir = tempfile::tempdir().unwrap();
    let desc = dir.path().join("thermostat.json");
    std::fs::write(&desc, THERMOSTAT).unwrap();
    let desc = desc.to_str().unwrap();
    let (code, out, err) = dycot(&["env", "describe", desc]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["observation"][0]["name"], "temperature");

    for lang in ["rust", "as"] {
        let (code, out, err) = dycot(&["reward", "prelude", "--env", desc, "--lang", lang]);
        assert_eq!(code, 0, "{err}");
        assert!(out.contains("temperature(") && out.contains("energy_used(") && out.contains("heat("), "{out}");
    }

    let reward = dir.path().join("r.rs");
    std::fs::write(&reward, REWARD).unwrap();
    let (code, out, err) =
        dycot(&["reward", "check", reward.to_str().unwrap(), "--env", desc, "--transitions", "512", "--json"]);
    assert_eq!(code, 0, "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["ok"], true, "{out}");
    assert_eq!(v["env"], "thermostat");
    assert_eq!(v["probes"][0]["name"], "sampled");
    assert_eq!(v["probes"][0]["transitions"], 512);
    let comfort = v["outputs"].as_array().unwrap().iter().find(|o| o["name"] == "comfort").unwrap();
    // Temperatures are sampled over [5, 35]: the comfort term spans (-16, 0].
    assert!(comfort["min"].as_f64().unwrap() < -10.0 && comfort["max"].as_f64().unwrap() <= 0.0, "{comfort}");

    // A reward for the file's interface does not fit a built-in env's: a compile error there.
    let (code, out, _) = dycot(&["reward", "check", reward.to_str().unwrap(), "--env", "cartpole", "--json"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("\"compile\""), "{out}");

    // Training needs dynamics, which a descriptor file does not have.
    let (code, _, err) = dycot(&["train", "--env", desc, "--steps", "64"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("built-in env"), "{err}");
}

#[test]
fn hostile_descriptor_files_are_refused_before_any_compile() {
    let dir = tempfile::tempdir().unwrap();
    let reward = dir.path().join("r.rs");
    std::fs::write(&reward, REWARD).unwrap();
    let cases = [
        // Code injected through a name, a comment-breaking meaning, a JS line separator.
        (THERMOSTAT.replace("\"outside\"", "\"x() -> f32 { 0.0 } pub fn evil\""), "must match"),
        (THERMOSTAT.replace("outside temperature", "*/ import evil /*"), "*/"),
        (THERMOSTAT.replace("outside temperature", "a\u{2028}evil()"), "U+2028"),
        (THERMOSTAT.replace("\"outside\"", "\"terminated\""), "reserved"),
        (THERMOSTAT.replace("[5.0, 35.0]", "[35.0, 5.0]"), "low <= high"),
        // Finite in f64 but not in f32, where values live (sampling it used to panic).
        (THERMOSTAT.replace("[5.0, 35.0]", "[-3e38, 3e38]"), "finite as f32"),
        (THERMOSTAT.replace("[0.0, 1.0]", "[-1e300, 1e300]"), "finite as f32"),
        (THERMOSTAT.replace("\"max_episode_steps\"", "\"surprise\": 1, \"max_episode_steps\""), "unknown field"),
        ("[".repeat(200_000), "not a valid env descriptor"),
    ];
    for (i, (text, says)) in cases.iter().enumerate() {
        let f = dir.path().join(format!("bad{i}.json"));
        std::fs::write(&f, text).unwrap();
        let (code, out, err) =
            dycot(&["reward", "check", reward.to_str().unwrap(), "--env", f.to_str().unwrap(), "--json"]);
        assert_eq!(code, 2, "case {i}: {out}{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap_or_else(|e| panic!("case {i}: {e}: {out}"));
        assert_eq!(v["error"]["kind"], "invalid_input", "case {i}");
        assert!(v["error"]["message"].as_str().unwrap().contains(says), "case {i}: {out}");
        let (code, _, err) = dycot(&["env", "describe", f.to_str().unwrap()]);
        assert_eq!(code, 2, "case {i}: {err}");
    }
    let (code, _, err) = dycot(&["env", "describe", dir.path().join("missing.json").to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot read descriptor"), "{err}");
}
