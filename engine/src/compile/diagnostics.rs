//! Compiler diagnostics mapped to the snippet: rustc's JSON and asc's text, host paths
//! redacted, bounded.

use std::path::Path;

use crate::error::{Diagnostic, Level};
use crate::snippet::LineMap;

/// Host paths replaced in compiler output, so diagnostics never show the host's layout.
pub(crate) struct Redactions(Vec<(String, &'static str)>);

impl Redactions {
    pub(crate) fn new(pairs: &[(&Path, &'static str)]) -> Self {
        let mut v: Vec<(String, &'static str)> = Vec::new();
        for (p, with) in pairs {
            let s = p.to_string_lossy().into_owned();
            if s.len() > 1 {
                if let Ok(real) = std::fs::canonicalize(p) {
                    let r = real.to_string_lossy().into_owned();
                    if r != s {
                        v.push((r, with));
                    }
                }
                v.push((s, with));
            }
        }
        // Longest first, so a path is never cut inside a longer one.
        v.sort_by_key(|(p, _)| std::cmp::Reverse(p.len()));
        Redactions(v)
    }

    pub(crate) fn text(&self, t: &str) -> String {
        let mut out = t.to_string();
        for (p, with) in &self.0 {
            out = out.replace(&format!("file://{p}"), with).replace(p.as_str(), with);
        }
        out
    }

    pub(crate) fn diagnostics(&self, mut d: Vec<Diagnostic>) -> Vec<Diagnostic> {
        for x in &mut d {
            x.message = self.text(&x.message);
        }
        d
    }
}

pub(crate) fn with_fallback(mut diagnostics: Vec<Diagnostic>, stderr: &str) -> Vec<Diagnostic> {
    if !diagnostics.iter().any(|d| d.level == Level::Error) {
        let text: String = stderr.lines().filter(|l| !l.trim().is_empty()).take(8).collect::<Vec<_>>().join("\n");
        diagnostics.push(Diagnostic {
            level: Level::Error,
            code: None,
            message: if text.is_empty() { "the compiler failed without a message".into() } else { text },
            line: None,
            column: None,
        });
    }
    diagnostics
}

/// Parses rustc's `--error-format=json` lines into snippet-relative diagnostics.
pub(crate) fn parse_rustc_json(stderr: &str, map: &LineMap) -> Vec<Diagnostic> {
    let mut out = Vec::new();
    for line in stderr.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let level = v["level"].as_str().unwrap_or("error");
        if !matches!(level, "error" | "warning") {
            continue;
        }
        let message = v["message"].as_str().unwrap_or("").to_string();
        if message.starts_with("aborting due to") || message.contains("previous error") {
            continue;
        }
        let code = v["code"]["code"].as_str().map(str::to_string);
        let spans = v["spans"].as_array().cloned().unwrap_or_default();
        // Prefer a span in the assembled file over one inside the standard library.
        let ours: Vec<&serde_json::Value> =
            spans.iter().filter(|s| s["file_name"].as_str() == Some("reward.rs")).collect();
        let primary = ours
            .iter()
            .find(|s| s["is_primary"].as_bool() == Some(true))
            .or(ours.first())
            .copied()
            .or_else(|| spans.iter().find(|s| s["is_primary"].as_bool() == Some(true)));
        let (mut sline, mut scol, mut label) = (None, None, None);
        if let Some(s) = primary {
            let l = s["line_start"].as_u64().unwrap_or(0) as u32;
            sline = map.to_snippet(l);
            if sline.is_some() {
                scol = s["column_start"].as_u64().map(|c| c as u32);
            }
            label = s["label"].as_str().map(str::to_string);
        }
        // Notes and help ("help: consider ...") are what a repair needs most.
        let mut extra: Vec<String> = Vec::new();
        if let Some(l) = label.filter(|l| !l.is_empty()) {
            extra.push(l);
        }
        for child in v["children"].as_array().into_iter().flatten().take(MAX_CHILD_NOTES) {
            let Some(m) = child["message"].as_str() else { continue };
            // What rustc would put in the code ("there is a method with a similar name" names
            // it only here): the fix a repair needs.
            let fixes: Vec<String> = child["spans"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|s| s["suggested_replacement"].as_str())
                .filter(|r| !r.trim().is_empty())
                .take(3)
                .map(|r| format!("`{}`", bounded(r.trim(), 120)))
                .collect();
            let level = child["level"].as_str().unwrap_or("note");
            if fixes.is_empty() {
                extra.push(format!("{level}: {}", bounded(m, 400)));
            } else {
                extra.push(format!("{level}: {}: {}", bounded(m, 400), fixes.join(" or ")));
            }
        }
        let message = if extra.is_empty() { message } else { format!("{message} ({})", extra.join("; ")) };
        let message = crate::scan::rust_unroute_names(&relocate_mentions(&message, "reward.rs:", map));
        out.push(Diagnostic {
            level: if level == "error" { Level::Error } else { Level::Warning },
            code,
            message,
            line: sline,
            column: scol,
        });
    }
    out
}

/// Adds `did you mean `…`?` to diagnostics about an unknown property or name that is within a
/// small edit distance of one of `names` (the env's accessors), as rustc does on its own;
/// asc does not, and the Repair stage needs the fix in the message.
pub(crate) fn suggest_similar(diagnostics: &mut [Diagnostic], names: &[&str]) {
    for d in diagnostics.iter_mut() {
        let unknown = ["Property '", "Cannot find name '"]
            .iter()
            .find_map(|p| d.message.split_once(p).and_then(|(_, rest)| rest.split_once('\'').map(|(n, _)| n)));
        let Some(unknown) = unknown.filter(|u| u.len() <= 64) else { continue };
        let best = names
            .iter()
            .filter(|n| **n != unknown)
            .map(|n| (edit_distance(unknown, n), *n))
            .filter(|(dist, n)| *dist <= 2.max(n.len() / 4))
            .min();
        if let Some((_, name)) = best {
            d.message.push_str(&format!(" (did you mean `{name}`?)"));
        }
    }
}

/// Levenshtein distance over bytes (names are ASCII identifiers, at most 64 bytes here).
fn edit_distance(a: &str, b: &str) -> usize {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.iter().enumerate() {
        let mut cur = vec![i + 1];
        for (j, cb) in b.iter().enumerate() {
            cur.push((prev[j] + usize::from(ca != cb)).min(prev[j + 1] + 1).min(cur[j] + 1));
        }
        prev = cur;
    }
    prev[b.len()]
}

/// Child notes of one rustc diagnostic carried into its message.
const MAX_CHILD_NOTES: usize = 6;

/// `s` cut to at most `max` characters, marked when cut.
fn bounded(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s.to_string(),
    }
}

/// Parses asc's diagnostics (`ERROR TS2304: Cannot find name 'x'.` … `reward.ts(12,5)`).
pub(crate) fn parse_asc(stderr: &str, map: &LineMap) -> Vec<Diagnostic> {
    let mut out: Vec<Diagnostic> = Vec::new();
    for line in stderr.lines() {
        let t = line.trim();
        let head = ["ERROR", "WARNING"].iter().find(|h| t.starts_with(*h));
        if let Some(h) = head {
            let rest = t[h.len()..].trim();
            let (code, message) = match rest.split_once(':') {
                Some((c, m)) if !c.contains(' ') => (Some(c.trim().to_string()), m.trim().to_string()),
                _ => (None, rest.to_string()),
            };
            out.push(Diagnostic {
                level: if *h == "ERROR" { Level::Error } else { Level::Warning },
                code,
                message,
                line: None,
                column: None,
            });
        } else if let Some(pos) = t.find("reward.ts(") {
            let inner = &t[pos + "reward.ts(".len()..];
            if let (Some(d), Some((l, c))) =
                (out.last_mut(), inner.split_once(')').and_then(|(lc, _)| lc.split_once(',')))
            {
                if d.line.is_none() {
                    let l: u32 = l.parse().unwrap_or(0);
                    d.line = map.to_snippet(l);
                    d.column = d.line.and(c.parse().ok());
                }
            }
        }
    }
    out
}

/// Rewrites `reward.rs:LINE:COL` mentions in compiler text into snippet lines.
fn relocate_mentions(text: &str, file: &str, map: &LineMap) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(pos) = rest.find(file) {
        out.push_str(&rest[..pos]);
        let after = &rest[pos + file.len()..];
        let digits = after.chars().take_while(|c| c.is_ascii_digit()).count();
        let line: Option<u32> = after[..digits].parse().ok();
        let mut tail = &after[digits..];
        if let Some(t) = tail.strip_prefix(':') {
            let d = t.chars().take_while(|c| c.is_ascii_digit()).count();
            tail = &t[d..];
        }
        match line.and_then(|l| map.to_snippet(l)) {
            Some(l) => out.push_str(&format!("line {l}")),
            None => out.push_str("generated code"),
        }
        rest = tail;
    }
    out.push_str(rest);
    out
}
