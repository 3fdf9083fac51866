//! What is left of a JSON answer that its token budget cut short.
//!
//! A structured answer (a request with a JSON schema) that runs out of tokens ends inside a
//! value. Most of it is often whole: an Analysis answer cut inside its closing `reasoning`
//! string still holds every component. [`close`] ends the answer where it stopped (a string cut
//! short is closed as it is) or, failing that, after its last whole element or member, closes
//! what is open, and accepts the result only when every object in it has the members the schema
//! requires, every array its `minItems` and every enumerated value is one of the schema's;
//! anything else is `None` and the answer stays a failure.

use serde_json::Value;

use crate::{LlmError, Request};

/// Most cut points tried, from the end (each costs one parse of the prefix).
const MAX_CUTS: usize = 256;

/// Deepest nesting followed in the answer or the schema (the schemas here nest 4 deep).
const MAX_DEPTH: usize = 32;

/// The answer to a structured `req` that its budget cut short, as [`close`] leaves it, or the
/// `BadOutput` error saying it was cut when nothing whole is left. Answers to requests without
/// a schema are returned as they are.
pub fn keep_whole(text: &str, req: &Request, backend: &str, model: &str) -> Result<String, LlmError> {
    let Some(schema) = &req.json_schema else { return Ok(text.to_string()) };
    close(text, schema).ok_or_else(|| LlmError::BadOutput {
        backend: backend.into(),
        model: model.into(),
        detail: format!("output truncated at {} tokens", req.max_tokens),
    })
}

/// The longest whole-element prefix of the cut-short JSON `text`, closed, that satisfies the
/// `required` members and `minItems` of `schema`, serialised compactly; `None` when no prefix
/// does.
pub fn close(text: &str, schema: &Value) -> Option<String> {
    let mut cuts: Vec<(usize, Vec<u8>)> = Vec::new();
    let mut open: Vec<u8> = Vec::new();
    let (mut in_string, mut escaped) = (false, false);
    for (i, b) in text.bytes().enumerate() {
        if in_string {
            match b {
                _ if escaped => escaped = false,
                b'\\' => escaped = true,
                b'"' => in_string = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b'{' | b'[' if open.len() < MAX_DEPTH => open.push(if b == b'{' { b'}' } else { b']' }),
            b'{' | b'[' => return None,
            b'}' | b']' => {
                open.pop();
            }
            // Everything before a comma is whole elements (or members) of what is open.
            b',' => cuts.push((i, open.clone())),
            _ => {}
        }
    }
    // Where it stopped, a string cut short closed as it is (less a dangling backslash).
    let end = in_string.then(|| {
        let kept = if escaped { &text[..text.len() - 1] } else { text };
        (format!("{kept}\""), open.clone())
    });
    let commas = cuts.iter().rev().take(MAX_CUTS).map(|(at, open)| (text[..*at].to_string(), open.clone()));
    end.into_iter().chain(commas).find_map(|(mut closed, open)| {
        closed.extend(open.iter().rev().map(|&c| c as char));
        let value: Value = serde_json::from_str(&closed).ok()?;
        complete(&value, schema, 0).then(|| value.to_string())
    })
}

/// Whether `value` has what `schema` requires: each object its `required` members (checked
/// through `properties`), each array its `minItems` (checked through `items`), each value with
/// an `enum` one of its values.
fn complete(value: &Value, schema: &Value, depth: usize) -> bool {
    if depth > MAX_DEPTH {
        return false;
    }
    if let Some(allowed) = schema.get("enum").and_then(Value::as_array) {
        if !allowed.contains(value) {
            return false;
        }
    }
    match value {
        Value::Object(members) => {
            let required = schema.get("required").and_then(Value::as_array).map(Vec::as_slice).unwrap_or(&[]);
            let has_all = required.iter().filter_map(Value::as_str).all(|k| members.contains_key(k));
            has_all
                && members.iter().all(|(k, v)| match schema.get("properties").and_then(|p| p.get(k)) {
                    Some(s) => complete(v, s, depth + 1),
                    None => true,
                })
        }
        Value::Array(items) => {
            let min = schema.get("minItems").and_then(Value::as_u64).unwrap_or(0);
            let item = schema.get("items");
            items.len() as u64 >= min && items.iter().all(|v| item.is_none_or(|s| complete(v, s, depth + 1)))
        }
        _ => true,
    }
}

#[cfg(test)]
mod tests {
    use super::close;
    use serde_json::json;

    fn schema() -> serde_json::Value {
        let component = json!({
            "type": "object",
            "properties": {
                "name": {"type": "string"},
                "observables": {"type": "array", "minItems": 1},
                "intent": {"enum": ["encourage", "discourage"]}
            },
            "required": ["name", "observables"]
        });
        json!({
            "type": "object",
            "properties": {"components": {"type": "array", "items": component, "minItems": 1}, "reasoning": {}},
            "required": ["components", "reasoning"]
        })
    }

    #[test]
    fn an_answer_cut_in_its_last_string_keeps_it_cut_short() {
        let cut = r#"{"components": [{"name": "up", "observables": ["a", "b"]}, {"name": "still", "observables": ["c"]}], "reasoning": "keep the pole up, because"#;
        assert_eq!(
            close(cut, &schema()).as_deref(),
            Some(
                r#"{"components":[{"name":"up","observables":["a","b"]},{"name":"still","observables":["c"]}],"reasoning":"keep the pole up, because"}"#
            )
        );
        let escape = r#"{"components": [{"name": "up", "observables": ["a"]}], "reasoning": "a \"#;
        assert_eq!(
            close(escape, &schema()).as_deref(),
            Some(r#"{"components":[{"name":"up","observables":["a"]}],"reasoning":"a "}"#),
            "a dangling backslash goes"
        );
    }

    #[test]
    fn a_half_written_element_is_dropped_not_kept_without_its_required_members() {
        // Cut inside the second component: it lacks `observables`, so it goes, and so does the
        // `reasoning` the answer never reached.
        let cut = r#"{"components": [{"name": "up", "observables": ["a"]}, {"name": "half", "observ"#;
        assert_eq!(close(cut, &schema()), None, "`reasoning` is required");
        let mut lenient = schema();
        lenient["required"] = json!(["components"]);
        assert_eq!(close(cut, &lenient).as_deref(), Some(r#"{"components":[{"name":"up","observables":["a"]}]}"#));
        // Cut inside the first component's observables: the component is kept with one.
        let cut = r#"{"components": [{"name": "up", "observables": ["a", "b"#;
        assert_eq!(close(cut, &lenient).as_deref(), Some(r#"{"components":[{"name":"up","observables":["a","b"]}]}"#));
        // An enumerated value cut short is not one of the enum's: the member goes (it is not
        // required here).
        let cut = r#"{"components": [{"name": "up", "observables": ["a"]}, {"name": "x", "observables": ["b"], "intent": "enco"#;
        assert_eq!(
            close(cut, &lenient).as_deref(),
            Some(r#"{"components":[{"name":"up","observables":["a"]},{"name":"x","observables":["b"]}]}"#)
        );
    }

    #[test]
    fn nothing_whole_is_none() {
        assert_eq!(close(r#"{"components": [{"name": "up", "#, &schema()), None);
        assert_eq!(close("", &schema()), None);
        assert_eq!(close(r#"{"reasoning": "a, b, c"#, &schema()), None, "commas in strings are not cuts");
        assert_eq!(close(r#"{"components": [], "reasoning": "#, &schema()), None, "minItems");
        let deep = "[".repeat(100_000) + ",";
        assert_eq!(close(&deep, &schema()), None, "nesting is bounded");
    }
}
