//! The corpus directory `dycot fuzz` saves its findings in.

use std::io::{Error, ErrorKind};
use std::path::Path;

use super::Finding;

/// Saves `findings` in `dir`: each as `<kind>-<class>.json`, and its input beside it as the body
/// of an evaluate request (`<kind>-<class>.request.json`). Every file is renamed into place, so
/// a link planted at one of those names is replaced, never written through. With
/// `default_place`, `dir` is `runs/fuzz/<name>` below the working directory and is created
/// without following a link at any depth.
pub fn save(dir: &Path, findings: &[Finding], default_place: bool) -> std::io::Result<()> {
    if findings.is_empty() {
        return Ok(());
    }
    let context = |what: String| move |e: Error| Error::new(e.kind(), format!("{what}: {e}"));
    if default_place {
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        dycot_interface::files::Dir::create(Path::new("runs"))
            .map_err(dycot_interface::files::ReadError::Io)
            .and_then(|runs| runs.sub("fuzz", 0o755))
            .and_then(|fuzz| fuzz.sub(&name, 0o755))
            .map_err(|e| Error::new(ErrorKind::InvalidInput, e.to_string()))
            .map_err(context(format!("creating {} (a link there is not followed)", dir.display())))?;
    }
    std::fs::create_dir_all(dir).map_err(context(format!("creating {}", dir.display())))?;
    let write = |name: &str, value: &serde_json::Value| {
        let path = dir.join(name);
        let text = serde_json::to_string_pretty(value).expect("JSON values serialise");
        dycot_interface::files::write_replacing(&path, text.as_bytes(), 0o644)
            .map_err(context(format!("writing {}", path.display())))
    };
    for f in findings {
        let name = format!("{}-{}.json", f.kind.as_str(), f.class);
        write(&name, &serde_json::to_value(f).expect("a finding serialises"))?;
        if let Some(input) = &f.input {
            let request = serde_json::json!({ "transitions": input.transitions() });
            write(&name.replace(".json", ".request.json"), &request)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fuzz::{FindingKind, Input};

    #[test]
    fn findings_are_saved_with_their_request_and_links_are_replaced() {
        let d = &*dycot_envs::cartpole::DESCRIPTOR;
        let t =
            crate::fuzz::read_input(r#"{"obs": [0, 0, 0, 0], "action": [1], "next_obs": [0, 0, 0, 0]}"#, d).unwrap();
        let f = Finding {
            kind: FindingKind::Trap,
            class: "panic".into(),
            detail: "x".into(),
            line: None,
            input: Some(t.clone()),
            shrunk: true,
            after_executions: 1,
            after_seconds: 0.0,
        };
        let tmp = tempfile::tempdir().unwrap();
        let outside = tmp.path().join("outside");
        std::fs::write(&outside, "keep").unwrap();
        let dir = tmp.path().join("corpus");
        std::fs::create_dir(&dir).unwrap();
        std::os::unix::fs::symlink(&outside, dir.join("trap-panic.json")).unwrap();
        save(&dir, std::slice::from_ref(&f), false).unwrap();
        assert_eq!(std::fs::read_to_string(&outside).unwrap(), "keep");
        let saved = std::fs::read_to_string(dir.join("trap-panic.json")).unwrap();
        assert_eq!(crate::fuzz::read_input(&saved, d).unwrap(), t);
        let request = std::fs::read_to_string(dir.join("trap-panic.request.json")).unwrap();
        assert_eq!(crate::fuzz::read_input(&request, d).unwrap().transitions(), t.transitions());
        assert!(matches!(t, Input::One(_)));
    }
}
