//! Parse errors of files nobody vouches for, without the files' bytes.

use std::fmt;

/// The largest parse-error message kept, characters.
pub const MAX_ERROR_CHARS: usize = 240;

/// A parse error in a file nobody vouches for: the file, the position and what the format
/// wanted, with nothing of the file's own bytes (see [`ParseError::new`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError {
    /// The file, as named in messages.
    pub file: String,
    /// 1-based line and column, where the parser knows them.
    pub position: Option<(usize, usize)>,
    /// What was wrong, sanitised.
    pub message: String,
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.position {
            Some((line, column)) => write!(f, "{}: line {line}, column {column}: {}", self.file, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

impl std::error::Error for ParseError {}

impl ParseError {
    /// A parse error of `file` at `position` from a parser's raw `message`, which is
    /// sanitised: every quoted piece before the word `expected` (the value the parser found,
    /// the file's own bytes) becomes `…` unless it is a short lower-case identifier (an
    /// unknown key or variant name, which is what a user needs to fix a typo); what follows
    /// `expected` (what the format wanted) is kept; control characters are escaped and the
    /// message is cut at [`MAX_ERROR_CHARS`].
    pub fn new(file: impl Into<String>, position: Option<(usize, usize)>, message: &str) -> Self {
        ParseError { file: file.into(), position, message: sanitise(message) }
    }

    /// A JSON parse error of `file`.
    pub fn json(file: impl Into<String>, e: &serde_json::Error) -> Self {
        let msg = e.to_string();
        // serde_json appends " at line L column C"; the position is kept apart.
        let msg = match msg.rfind(" at line ") {
            Some(i) => &msg[..i],
            None => &msg,
        };
        let position = (e.line() > 0).then(|| (e.line(), e.column()));
        ParseError::new(file, position, msg)
    }
}

fn sanitise(message: &str) -> String {
    let names_a_key = message.starts_with("unknown field") || message.starts_with("unknown variant");
    let keep_all = message.starts_with("missing field") || message.starts_with("duplicate field");
    let mut out = String::new();
    let mut expected_seen = keep_all;
    let mut rest = message;
    while let Some(c) = rest.chars().next() {
        if !expected_seen && rest.starts_with("expected") {
            expected_seen = true;
        }
        if (c == '`' || c == '"') && !expected_seen {
            // The quoted piece, up to its closing quote (backslash escapes inside `"`).
            let body = &rest[1..];
            let mut end = body.len();
            let mut escaped = false;
            for (i, d) in body.char_indices() {
                if c == '"' && d == '\\' && !escaped {
                    escaped = true;
                    continue;
                }
                if d == c && !escaped {
                    end = i;
                    break;
                }
                escaped = false;
            }
            let quoted = &body[..end];
            let short_name = quoted.len() <= 24
                && !quoted.is_empty()
                && quoted.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
            if names_a_key && short_name {
                out.push(c);
                out.push_str(quoted);
                out.push(c);
            } else {
                out.push('…');
            }
            rest = body.get(end + c.len_utf8()..).unwrap_or("");
            continue;
        }
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
        rest = &rest[c.len_utf8()..];
        if out.chars().count() >= MAX_ERROR_CHARS {
            out.push_str(" [cut]");
            break;
        }
    }
    out
}

/// 1-based line and column of byte `offset` in `text`.
pub fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text.as_bytes()[..offset.min(text.len())];
    let line = before.iter().filter(|b| **b == b'\n').count() + 1;
    let start = before.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1);
    let column = String::from_utf8_lossy(&before[start..]).chars().count() + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_errors_keep_what_was_expected_and_drop_what_was_found() {
        let m = |s: &str| ParseError::new("f", None, s).message;
        assert_eq!(
            m("unknown field `sk-secret`, expected one of `env`, `search`"),
            "unknown field …, expected one of `env`, `search`"
        );
        assert_eq!(m("unknown field `iteratons`, expected `env`"), "unknown field `iteratons`, expected `env`");
        assert_eq!(m("invalid type: string \"pa\\\"ss\", expected u32"), "invalid type: string …, expected u32");
        assert_eq!(m("invalid value: integer `5`, expected u8"), "invalid value: integer …, expected u8");
        assert_eq!(m("missing field `env`"), "missing field `env`");
        assert!(!m("bad \u{1b}[31m").contains('\u{1b}'));
        assert!(m(&"x".repeat(10_000)).chars().count() < MAX_ERROR_CHARS + 10);
        let e = serde_json::from_str::<u32>("\"secret\"").unwrap_err();
        let m = ParseError::json("state.json", &e).to_string();
        assert_eq!(m, "state.json: line 1, column 8: invalid type: string …, expected u32");
        assert_eq!(line_column("ab\ncd", 4), (2, 2));
    }
}
