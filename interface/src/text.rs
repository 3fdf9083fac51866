//! Text for a terminal from sources nobody vouches for (reward code's panic messages, trap
//! details, names read from run directories): control characters shown as escapes.

/// `s` with control characters shown as escapes (`\x1b`, `\u{202e}`), so that text from
/// reward code (a guest's panic message, a trap detail) cannot move the cursor, recolour or
/// reorder a terminal. Newlines are kept when `keep_newlines`, else shown as `\n`.
pub fn escape_controls(s: &str, keep_newlines: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        // Bidirectional marks, overrides and isolates reorder what a terminal shows; line and
        // paragraph separators break lines; zero-width characters hide text.
        let bidi = matches!(
            c,
            '\u{061c}' | '\u{200b}'..='\u{200f}' | '\u{2028}'..='\u{202e}' | '\u{2066}'..='\u{2069}' | '\u{feff}'
        );
        match c {
            '\n' if keep_newlines => out.push('\n'),
            '\n' => out.push_str("\\n"),
            '\t' => out.push('\t'),
            c if (c as u32) < 0x80 && c.is_control() => out.push_str(&format!("\\x{:02x}", c as u32)),
            c if c.is_control() || bidi => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_escaped_for_people() {
        assert_eq!(escape_controls("panicked: \u{1b}[2Jgone\r", false), "panicked: \\x1b[2Jgone\\x0d");
        assert_eq!(escape_controls("a\nb\tc", false), "a\\nb\tc");
        assert_eq!(escape_controls("a\nb", true), "a\nb");
        assert_eq!(escape_controls("x\u{9b}31m \u{202e}evil\u{7f}", true), "x\\u{9b}31m \\u{202e}evil\\x7f");
        assert_eq!(escape_controls("plain ünïcode π", false), "plain ünïcode π");
        assert_eq!(escape_controls("a\u{2028}b\u{61c}\u{200b}\u{feff}", true), "a\\u{2028}b\\u{61c}\\u{200b}\\u{feff}");
    }
}
