//! Text for a terminal from sources nobody vouches for (reward code's panic messages, trap
//! details, names read from run directories): control characters shown as escapes.

/// `s` with control and invisible characters shown as escapes (`\x1b`, `\u{202e}`), so that
/// text from reward code (a guest's panic message, a trap detail) cannot move the cursor,
/// recolour, reorder or hide what a terminal shows. Newlines are kept when `keep_newlines`, else shown as `\n`.
pub fn escape_controls(s: &str, keep_newlines: bool) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '\n' if keep_newlines => out.push('\n'),
            '\n' => out.push_str("\\n"),
            '\t' => out.push('\t'),
            c if (c as u32) < 0x80 && c.is_control() => out.push_str(&format!("\\x{:02x}", c as u32)),
            c if c.is_control() || invisible(c) => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    out
}

/// Format characters (Unicode category Cf: bidirectional marks and controls, zero-width and
/// invisible operators, tags), line and paragraph separators, the blank fillers and the
/// invisible modifiers (variation selectors, the combining grapheme joiner, Mongolian free
/// variation selectors, Khmer inherent vowels, the braille blank, the ideographic space): what
/// a terminal shows as nothing, or uses to reorder, break or smuggle what follows.
fn invisible(c: char) -> bool {
    matches!(
        c,
        '\u{00ad}'
            | '\u{034f}'
            | '\u{17b4}'..='\u{17b5}'
            | '\u{180b}'..='\u{180f}'
            | '\u{2800}'
            | '\u{3000}'
            | '\u{fe00}'..='\u{fe0f}'
            | '\u{e0100}'..='\u{e01ef}'
            | '\u{0600}'..='\u{0605}'
            | '\u{061c}'
            | '\u{06dd}'
            | '\u{070f}'
            | '\u{0890}'..='\u{0891}'
            | '\u{08e2}'
            | '\u{115f}'..='\u{1160}'
            | '\u{200b}'..='\u{200f}'
            | '\u{2028}'..='\u{202e}'
            | '\u{2060}'..='\u{206f}'
            | '\u{3164}'
            | '\u{feff}'
            | '\u{ffa0}'
            | '\u{fff9}'..='\u{fffb}'
            | '\u{110bd}'
            | '\u{110cd}'
            | '\u{13430}'..='\u{1343f}'
            | '\u{1bca0}'..='\u{1bca3}'
            | '\u{1d173}'..='\u{1d17a}'
            | '\u{e0001}'
            | '\u{e0020}'..='\u{e007f}'
    )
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
        assert_eq!(escape_controls("x\u{2064}\u{e0041}\u{ad}\u{3164}y", true), "x\\u{2064}\\u{e0041}\\u{ad}\\u{3164}y");
        assert_eq!(
            escape_controls("a\u{fe0f}b\u{e0100}c\u{34f}d\u{180b}e\u{2800}f\u{3000}g\u{17b4}h", true),
            "a\\u{fe0f}b\\u{e0100}c\\u{34f}d\\u{180b}e\\u{2800}f\\u{3000}g\\u{17b4}h"
        );
    }
}
