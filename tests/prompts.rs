//! Every template in `prompts/` renders for every env, with the descriptor's accessors in it.

use std::collections::BTreeMap;

use dycot::prompts::{default_dir, env_values, PromptError, Template};

const TEMPLATES: &[(&str, &str)] = &[
    ("dycot", "think"),
    ("dycot", "code"),
    ("dycot", "analysis"),
    ("dycot", "repair"),
    ("eureka", "code"),
    ("zero_shot", "code"),
    ("dycot", "code_as"),
    ("dycot", "analysis_as"),
    ("dycot", "repair_as"),
    ("eureka", "code_as"),
    ("zero_shot", "code_as"),
];

/// Values the loop supplies besides the env's own.
fn loop_values() -> BTreeMap<&'static str, String> {
    [
        "ANALYSIS_CONTENT",
        "TRAINING_METRICS",
        "BEHAVIOR_NOTES",
        "CURRENT_CODE",
        "ERROR_TYPE",
        "ERROR_MSG",
        "ERROR_CONTEXT",
        "FAULTY_CODE",
        "REFLECTION",
    ]
    .into_iter()
    .map(|k| (k, format!("<{k}>")))
    .collect()
}

#[test]
fn every_template_renders_for_every_env_with_its_accessors() {
    for d in dycot_envs::all() {
        let mut values = env_values(d);
        values.extend(loop_values());
        for (method, role) in TEMPLATES {
            let t = Template::load(&default_dir(), method, role).unwrap();
            let text = t.render(&values).unwrap();
            assert!(!text.contains("{{"), "{method}_{role} left a placeholder for {}", d.id);
            if text.contains("accessors") {
                // The accessor list is the descriptor's: every field, alone or in its block of
                // alike fields.
                for fields in [&d.observation, &d.quantities] {
                    let blocks = dycot_envs::blocks(fields);
                    assert_eq!(blocks.iter().map(|b| b.members.len()).sum::<usize>(), fields.len());
                    for b in &blocks {
                        let line = format!("- {}: ", b.names_with("()"));
                        assert!(text.contains(&line), "{method}_{role} lacks {line} for {}", d.id);
                    }
                }
            }
        }
    }
    let think = Template::load(&default_dir(), "dycot", "think").unwrap();
    assert_eq!(think.placeholders(), ["TASK_DESC", "SUCCESS", "OBSERVABLES"]);
}

#[test]
fn a_missing_value_or_template_is_named() {
    let t = Template::load(&default_dir(), "dycot", "repair").unwrap();
    match t.render(&BTreeMap::new()) {
        Err(PromptError::Missing { name, .. }) => assert_eq!(name, "ERROR_TYPE"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(Template::load(&default_dir(), "dycot", "dance"), Err(PromptError::Read { .. })));
}

#[test]
fn every_template_file_is_also_built_into_the_binary() {
    let empty = std::env::temp_dir().join(format!("dycot-no-prompts-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let dir = default_dir();
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().and_then(|x| x.to_str()) != Some("txt") {
            continue;
        }
        let stem = p.file_stem().unwrap().to_str().unwrap().to_string();
        let (method, role) = if let Some(r) = stem.strip_prefix("zero_shot_") {
            ("zero_shot", r)
        } else {
            stem.split_once('_').unwrap()
        };
        let built_in = Template::load(&empty, method, role).unwrap_or_else(|e| panic!("{stem} is not built in: {e}"));
        assert_eq!(built_in.text, std::fs::read_to_string(&p).unwrap());
        n += 1;
    }
    assert!(n >= 12, "{n}");
    std::fs::remove_dir_all(empty).unwrap();
}
