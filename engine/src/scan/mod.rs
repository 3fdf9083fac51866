//! Pre-compile checks on untrusted source, done on tokens rather than text.
//!
//! Rust source is tokenised with `proc-macro2`, so comments and string literals are never
//! mistaken for code, and every nested group is visited. The scan also extracts what the host
//! needs to assemble the module: the component names (string literals passed to
//! `c.add("name", …)`) and whether the snippet keeps per-env `State`.
//!
//! The scanner gives early, precise diagnostics; it is not the sandbox's boundary (the jailed
//! compiler and wasmtime are), but it holds on its own: nothing here recurses per bracket
//! (token groups are walked with an explicit stack, and nesting deeper than [`MAX_NESTING`] is
//! refused), and no scan keeps memory after it returns (see [`with_tokens`]).

use std::str::FromStr;

use proc_macro2::{Delimiter, LineColumn, Spacing, TokenStream, TokenTree};

use crate::error::{Diagnostic, RewardError};

/// What the scan learned about an accepted snippet.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SnippetInfo {
    /// Component names in order of first appearance.
    pub components: Vec<String>,
    /// The snippet defines a per-env `State` type (struct in Rust, class in AssemblyScript).
    pub has_state: bool,
}

/// Deepest bracket nesting a snippet may use (`(`, `[`, `{`, and in AssemblyScript template
/// literals and their `${…}` substitutions); deeper is refused as `nesting`.
pub const MAX_NESTING: usize = 256;

/// Most components a snippet may declare. Each costs an output word per transition (and a
/// stack slot in the Rust glue), so the table stays small next to the ABI's batch of 65 536.
pub const MAX_COMPONENTS: usize = 128;

/// Largest component-name table (`\n`-joined names), bytes: what the host reads back from
/// `dycot_component_names` at load.
pub const MAX_COMPONENT_TABLE_BYTES: usize = 64 * 1024;

/// Longest component name, characters.
pub const MAX_COMPONENT_NAME_LEN: usize = 48;

const MACRO_WHY: &str = "reward snippets need no macros; macros can assemble forbidden tokens";

/// Identifiers that are refused wherever they appear (their only uses read host files,
/// the environment, define macros, or escape the sandbox's ABI).
const BANNED_IDENTS: &[(&str, &str)] = &[
    ("include", "reads host files at compile time"),
    ("include_str", "reads host files at compile time"),
    ("include_bytes", "reads host files at compile time"),
    ("option_env", "reads the compiler's environment"),
    ("macro_rules", MACRO_WHY),
    ("asm", "inline assembly"),
    ("global_asm", "inline assembly"),
    ("unsafe", "reward code must be safe Rust"),
    ("extern", "links to or declares foreign code"),
    ("no_mangle", "overrides the module's exports"),
    ("export_name", "overrides the module's exports"),
    ("link_section", "places data in custom sections"),
    ("link_name", "links to foreign code"),
    ("proc_macro", "compiler plugins"),
];

/// Attributes a snippet may use; every other one is refused.
const ALLOWED_ATTRIBUTES: &[&str] =
    &["derive", "inline", "allow", "warn", "deny", "cold", "must_use", "doc", "rustfmt", "cfg"];

fn reject(construct: impl Into<String>, line: usize, why: impl Into<String>) -> RewardError {
    RewardError::Rejected { construct: construct.into(), line: line as u32, why: why.into() }
}

fn nesting(line: usize) -> RewardError {
    reject("nesting", line, format!("nesting deeper than {MAX_NESTING} brackets"))
}

fn lex_error(message: String, line: usize) -> RewardError {
    RewardError::Compile {
        diagnostics: vec![Diagnostic {
            level: crate::Level::Error,
            code: None,
            message,
            line: (line > 0).then_some(line as u32),
            column: None,
        }],
    }
}

/// The snippet without a leading UTF-8 byte order mark. Scanning and assembly both go through
/// this, so the assembled program (where a BOM mid-file would not compile) and the line map
/// agree with what was scanned; a BOM adds no line, so line numbers are unchanged.
pub(crate) fn strip_bom(source: &str) -> &str {
    source.strip_prefix('\u{feff}').unwrap_or(source)
}

/// Tokenises `source` with proc-macro2 and hands the tokens to `f`; the only way this module
/// tokenises. proc-macro2 (with `span-locations`) keeps every tokenised source in a
/// thread-local source map for the life of the thread (about 8 bytes per character, and its
/// 32-bit offsets wrap after 4 GiB on one thread); the guard clears that map when `f` returns
/// or unwinds, so no scan retains memory. Clearing invalidates every span, so none may escape:
/// proc-macro2's tokens, spans and errors are not `Send`, and the bounds `T: Send` and
/// `F: Send` keep them out of both the result and anything `f` captured.
fn with_tokens<T: Send, F: FnOnce(TokenStream) -> T + Send>(source: &str, f: F) -> Result<T, RewardError> {
    struct ClearSpans;
    impl Drop for ClearSpans {
        fn drop(&mut self) {
            proc_macro2::extra::invalidate_current_thread_spans();
        }
    }
    let _clear = ClearSpans;
    let stream =
        TokenStream::from_str(source).map_err(|e| lex_error(format!("cannot tokenize: {e}"), e.span().start().line))?;
    Ok(f(stream))
}

/// Calls `visit(tokens, i)` for every token, in source order, descending into each group right
/// after visiting it, with an explicit stack (no recursion), and refuses nesting deeper than
/// [`MAX_NESTING`] before descending.
fn visit_tokens(
    stream: TokenStream,
    mut visit: impl FnMut(&[TokenTree], usize) -> Result<(), RewardError>,
) -> Result<(), RewardError> {
    let mut stack: Vec<(Vec<TokenTree>, usize)> = vec![(stream.into_iter().collect(), 0)];
    while let Some((tokens, next)) = stack.last_mut() {
        let i = *next;
        let Some(tt) = tokens.get(i) else {
            stack.pop();
            continue;
        };
        *next += 1;
        visit(tokens, i)?;
        if let TokenTree::Group(g) = tt {
            let (inner, line) = (g.stream(), line_of(tt));
            if stack.len() > MAX_NESTING {
                return Err(nesting(line));
            }
            stack.push((inner.into_iter().collect(), 0));
        }
    }
    Ok(())
}

fn ident_name(tt: &TokenTree) -> Option<String> {
    match tt {
        TokenTree::Ident(i) => {
            let s = i.to_string();
            Some(s.strip_prefix("r#").map(str::to_string).unwrap_or(s))
        }
        _ => None,
    }
}

fn is_punct(tt: Option<&TokenTree>, c: char) -> bool {
    matches!(tt, Some(TokenTree::Punct(p)) if p.as_char() == c)
}

/// `tokens[i]` is the `!` of a macro call (not the `!` of `!=`).
fn is_macro_bang(tokens: &[TokenTree], i: usize) -> bool {
    match tokens.get(i) {
        Some(TokenTree::Punct(p)) if p.as_char() == '!' => {
            p.spacing() == Spacing::Alone || !is_punct(tokens.get(i + 1), '=')
        }
        _ => false,
    }
}

fn line_of(tt: &TokenTree) -> usize {
    tt.span().start().line
}

/// A component name must be a plain identifier so it is safe to print, embed and compare.
pub fn valid_component_name(name: &str) -> bool {
    let mut chars = name.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
        && name.len() <= MAX_COMPONENT_NAME_LEN
}

/// A name as shown in an error: at most 48 characters, control characters escaped.
fn shown_name(name: &str) -> String {
    let mut s = String::new();
    for c in name.chars().take(MAX_COMPONENT_NAME_LEN) {
        if c.is_control() {
            s.extend(c.escape_debug());
        } else {
            s.push(c);
        }
    }
    if name.chars().count() > MAX_COMPONENT_NAME_LEN {
        s.push('…');
    }
    s
}

/// Records component `name` (first appearance at `line`), refusing a name that is not an
/// identifier and a table larger than the ABI's ([`MAX_COMPONENTS`], [`MAX_COMPONENT_TABLE_BYTES`]).
fn add_component(info: &mut SnippetInfo, name: &str, line: usize) -> Result<(), RewardError> {
    let construct = || format!("c.add(\"{}\", …)", shown_name(name));
    if !valid_component_name(name) {
        return Err(reject(
            construct(),
            line,
            format!("component names must be identifiers (letters, digits, `_`, at most {MAX_COMPONENT_NAME_LEN} characters)"),
        ));
    }
    if info.components.iter().any(|c| c == name) {
        return Ok(());
    }
    if info.components.len() >= MAX_COMPONENTS {
        return Err(reject(
            construct(),
            line,
            format!("more than {MAX_COMPONENTS} components; the component table holds at most {MAX_COMPONENTS}"),
        ));
    }
    let bytes: usize = info.components.iter().map(|c| c.len() + 1).sum::<usize>() + name.len();
    if bytes > MAX_COMPONENT_TABLE_BYTES {
        return Err(reject(
            construct(),
            line,
            format!("the component names add up to more than {MAX_COMPONENT_TABLE_BYTES} bytes"),
        ));
    }
    info.components.push(name.to_string());
    Ok(())
}

/// The contents of a plain (`"x"`) or raw (`r"x"`, `r#"x"#`) string literal, as written
/// (escapes are not processed, so a name spelled with escapes fails [`valid_component_name`]);
/// `None` for any other literal.
fn str_literal(text: &str) -> Option<&str> {
    if let Some(t) = text.strip_prefix('"') {
        return t.strip_suffix('"');
    }
    let t = text.strip_prefix('r')?;
    let hashes = t.len() - t.trim_start_matches('#').len();
    let t = t[hashes..].strip_prefix('"')?;
    t.strip_suffix(&text[1..1 + hashes])?.strip_suffix('"')
}

mod assemblyscript;
mod rust;

pub(crate) use assemblyscript::as_rewrite_calls;
pub use assemblyscript::scan_assemblyscript;
pub use rust::scan_rust;
pub(crate) use rust::{rust_route_calls, rust_unroute_names};

#[cfg(test)]
mod tests;
