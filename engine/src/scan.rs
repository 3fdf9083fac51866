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
const ALLOWED_ATTRIBUTES: &[&str] = &["derive", "inline", "allow", "warn", "deny", "cold", "must_use", "doc", "rustfmt", "cfg"];

fn reject(construct: impl Into<String>, line: usize, why: impl Into<String>) -> RewardError {
    RewardError::Rejected { construct: construct.into(), line: line as u32, why: why.into() }
}

fn nesting(line: usize) -> RewardError {
    reject("nesting", line, format!("nesting deeper than {MAX_NESTING} brackets"))
}

fn lex_error(message: String, line: usize) -> RewardError {
    RewardError::Compile {
        diagnostics: vec![Diagnostic { level: "error".into(), code: None, message, line: (line > 0).then_some(line as u32), column: None }],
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
    let stream = TokenStream::from_str(source).map_err(|e| lex_error(format!("cannot tokenize: {e}"), e.span().start().line))?;
    Ok(f(stream))
}

/// Calls `visit(tokens, i)` for every token, in source order, descending into each group right
/// after visiting it, with an explicit stack (no recursion), and refuses nesting deeper than
/// [`MAX_NESTING`] before descending.
fn visit_tokens(stream: TokenStream, mut visit: impl FnMut(&[TokenTree], usize) -> Result<(), RewardError>) -> Result<(), RewardError> {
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
        Some(TokenTree::Punct(p)) if p.as_char() == '!' => p.spacing() == Spacing::Alone || !is_punct(tokens.get(i + 1), '='),
        _ => false,
    }
}

fn line_of(tt: &TokenTree) -> usize {
    tt.span().start().line
}

/// A component name must be a plain identifier so it is safe to print, embed and compare.
pub(crate) fn valid_component_name(name: &str) -> bool {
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
        return Err(reject(construct(), line, format!("the component names add up to more than {MAX_COMPONENT_TABLE_BYTES} bytes")));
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

/// Scans a Rust snippet; returns what it declares, or the first forbidden construct.
pub fn scan_rust(source: &str) -> Result<SnippetInfo, RewardError> {
    let source = strip_bom(source);
    with_tokens(source, |stream| {
        let mut info = SnippetInfo::default();
        let mut in_use = false;
        visit_tokens(stream, |tokens, i| check_rust_token(tokens, i, &mut info, &mut in_use))?;
        Ok(info)
    })?
}

/// Checks `tokens[i]`; `in_use` tracks whether a `use` item is open (until its `;`).
fn check_rust_token(tokens: &[TokenTree], i: usize, info: &mut SnippetInfo, in_use: &mut bool) -> Result<(), RewardError> {
    let tt = &tokens[i];
    let next = tokens.get(i + 1);
    match tt {
        TokenTree::Ident(ident) => {
            let name = ident_name(tt).unwrap_or_default();
            let line = line_of(tt);
            let bang = is_macro_bang(tokens, i + 1);
            if let Some((_, why)) = BANNED_IDENTS.iter().find(|(b, _)| *b == name) {
                let construct = if bang { format!("{name}!") } else { name.clone() };
                return Err(reject(construct, line, *why));
            }
            if name.starts_with("__dycot") {
                return Err(reject(name, line, "names starting with `__dycot` belong to the generated glue"));
            }
            match name.as_str() {
                // `macro` is a reserved word: only a macro 2.0 item puts a name after it.
                "macro" if *ident == "macro" && matches!(next, Some(TokenTree::Ident(_))) => return Err(reject("macro", line, MACRO_WHY)),
                "env" if bang => return Err(reject("env!", line, "reads the compiler's environment")),
                "env" if *in_use => return Err(reject("use … env", line, "imports the environment API")),
                "use" => *in_use = true,
                "mod" => {
                    if let (Some(TokenTree::Ident(_)), true) = (next, is_punct(tokens.get(i + 2), ';')) {
                        return Err(reject("mod x;", line, "out-of-line modules read host files"));
                    }
                }
                "struct" | "enum" | "type" if next.and_then(ident_name).as_deref() == Some("State") => {
                    info.has_state = true;
                }
                "add" if i > 0 && is_punct(tokens.get(i - 1), '.') => {
                    if let Some(TokenTree::Group(g)) = next {
                        if g.delimiter() == Delimiter::Parenthesis {
                            component_name(g.stream(), line, info)?;
                        }
                    }
                }
                _ => {}
            }
        }
        TokenTree::Punct(p) if p.as_char() == ';' => *in_use = false,
        TokenTree::Punct(p) if p.as_char() == '#' => attribute(tokens, i)?,
        _ => {}
    }
    Ok(())
}

/// `tokens[i..]` is `# ! [doc = "…"]` made by proc-macro2 from an inner doc comment (`//!`,
/// `/*! … */`): all its tokens carry the comment's one span, while a written `#![…]` has a
/// separate span per token.
fn is_inner_doc_comment(tokens: &[TokenTree], i: usize) -> bool {
    let same = |a: &TokenTree, b: &TokenTree| {
        let (sa, sb) = (a.span(), b.span());
        sa.start() == sb.start() && sa.end() == sb.end()
    };
    match (tokens.get(i), tokens.get(i + 1), tokens.get(i + 2)) {
        (Some(pound), Some(bang), Some(group)) => {
            is_punct(Some(bang), '!') && matches!(group, TokenTree::Group(_)) && same(pound, bang) && same(pound, group)
        }
        _ => false,
    }
}

/// Checks the attribute starting at `tokens[i]` (`#`), refusing all but the allowed ones.
fn attribute(tokens: &[TokenTree], i: usize) -> Result<(), RewardError> {
    let line = line_of(&tokens[i]);
    let (inner, group) = match (tokens.get(i + 1), tokens.get(i + 2)) {
        (Some(TokenTree::Punct(p)), Some(TokenTree::Group(g))) if p.as_char() == '!' => (true, g),
        (Some(TokenTree::Group(g)), _) => (false, g),
        _ => return Ok(()), // `#` of a raw string prefix or a stray `#` (the compiler refuses it)
    };
    if group.delimiter() != Delimiter::Bracket {
        return Ok(());
    }
    let first = group.stream().into_iter().next();
    let name = first.as_ref().and_then(ident_name);
    let shown = |n: &str| if inner { format!("#![{n}]") } else { format!("#[{n}]") };
    match name {
        // `//!` comments: assembly turns them into plain comments (see `rust_route_calls`).
        Some(n) if inner && n == "doc" && is_inner_doc_comment(tokens, i) => Ok(()),
        _ if inner => Err(reject(shown(name.as_deref().unwrap_or("…")), line, "crate-level attributes belong to the host")),
        Some(n) if ALLOWED_ATTRIBUTES.contains(&n.as_str()) => Ok(()),
        Some(n) => Err(reject(shown(&n), line, format!("only these attributes are allowed: {}", ALLOWED_ATTRIBUTES.join(", ")))),
        None if is_punct(first.as_ref(), '$') => Err(reject("#[$…]", line, "attributes built by macros are not allowed")),
        None => Err(reject(shown("…"), line, format!("only these attributes are allowed: {}", ALLOWED_ATTRIBUTES.join(", ")))),
    }
}

fn component_name(args: TokenStream, line: usize, info: &mut SnippetInfo) -> Result<(), RewardError> {
    let mut it = args.into_iter();
    let (Some(TokenTree::Literal(lit)), Some(TokenTree::Punct(comma))) = (it.next(), it.next()) else {
        return Ok(()); // not a component call (e.g. a numeric `x.add(y)`)
    };
    if comma.as_char() != ',' || comma.spacing() != Spacing::Alone {
        return Ok(());
    }
    let text = lit.to_string();
    match str_literal(&text) {
        Some(name) => add_component(info, name, line),
        None if text.contains('"') => Err(reject(
            format!("c.add({}, …)", shown_name(&text)),
            line,
            "component names are plain string literals, e.g. c.add(\"upright\", value)",
        )),
        None => Ok(()),
    }
}

/// Methods routed to the prelude's `guest_NAME_`, and whether the call has an argument.
/// Longer names first, so that [`rust_unroute_names`] never cuts one inside another.
const ROUTED_METHODS: &[(&str, bool)] = &[("exp_m1", false), ("tanh", false), ("exp", false), ("min", true), ("max", true)];

/// Undoes the renaming of [`rust_route_calls`] in compiler messages, so that a diagnostic
/// names the method the snippet wrote (`exp`, not `guest_exp_`).
pub(crate) fn rust_unroute_names(message: &str) -> String {
    let mut out = message.to_string();
    for (name, _) in ROUTED_METHODS {
        out = out.replace(&format!("guest_{name}_"), name);
    }
    out
}

/// One rewrite: `len` characters from (1-based `line`, 0-based char `column`) become `text`.
type Spot = (usize, usize, usize, String);

/// Rewrites method calls `.min(arg)` / `.max(arg)` (with an argument; iterator `min()` is
/// left alone) to the prelude's `guest_min_` / `guest_max_`, keeping every other byte, so
/// lines and columns are unchanged apart from those names. Works on tokens: comments and
/// strings are untouched. Argument-less `.exp()`, `.exp_m1()` and `.tanh()` become the
/// prelude's inline `guest_exp_()` etc. (see `guest-sdk/rust/math.rs`).
///
/// Calls `.add("name", …)` and `.get("name")` (also with raw string names) naming a declared
/// component become `.add_at(INDEX, …)` / `.get_at(INDEX)`, so no string comparison runs per
/// transition. Inner doc comments (`//!`, `/*!`), which rustc refuses after the prelude's
/// items, become plain comments (`// `, `/* `), same length.
pub(crate) fn rust_route_calls(source: &str, components: &[String]) -> String {
    let spots = with_tokens(source, |stream| {
        let mut spots: Vec<Spot> = Vec::new();
        visit_tokens(stream, |tokens, i| {
            collect_call(tokens, i, components, &mut spots);
            Ok(())
        })
        .map(|()| spots)
    });
    let Ok(Ok(mut spots)) = spots else { return source.to_string() };
    if spots.is_empty() {
        return source.to_string();
    }
    spots.sort();
    // One pass over the source: copy up to each spot (converting its char column to a byte
    // offset by walking forward from the previous spot on the same line), then its text.
    let mut out = String::with_capacity(source.len() + spots.len() * 8);
    let (mut copied, mut line, mut line_start) = (0usize, 1usize, 0usize);
    let mut cursor: (usize, usize) = (0, 0); // (char column, byte offset) within the current line
    for (l, col, len, text) in spots {
        while line < l {
            let Some(nl) = source[line_start..].find('\n') else { break };
            line_start += nl + 1;
            line += 1;
            cursor = (0, line_start);
        }
        if line != l || col < cursor.0 {
            continue; // out of range or overlapping an earlier spot
        }
        let line_text = &source[cursor.1..];
        let line_text = &line_text[..line_text.find('\n').unwrap_or(line_text.len())];
        let mut chars = line_text.char_indices().map(|(b, _)| b).chain(std::iter::once(line_text.len()));
        let Some(at) = chars.nth(col - cursor.0) else { continue };
        let Some(end) = (if len == 0 { Some(at) } else { chars.nth(len - 1) }) else { continue };
        let (at, end) = (cursor.1 + at, cursor.1 + end);
        out.push_str(&source[copied..at]);
        out.push_str(&text);
        copied = end;
        cursor = (col + len, end);
    }
    out.push_str(&source[copied..]);
    out
}

/// Adds the rewrites [`rust_route_calls`] makes at `tokens[i]`.
fn collect_call(tokens: &[TokenTree], i: usize, components: &[String], spots: &mut Vec<Spot>) {
    let tt = &tokens[i];
    if let TokenTree::Punct(p) = tt {
        if p.as_char() == '#' && is_inner_doc_comment(tokens, i) {
            let start = tt.span().start();
            spots.push((start.line, start.column + 2, 1, " ".to_string())); // `//!` -> `// `, `/*!` -> `/* `
        }
        return;
    }
    let Some(name) = ident_name(tt) else { return };
    let dotted = i > 0 && is_punct(tokens.get(i - 1), '.');
    let Some(TokenTree::Group(args)) = tokens.get(i + 1) else { return };
    if !dotted || args.delimiter() != Delimiter::Parenthesis {
        return;
    }
    let start: LineColumn = tt.span().start();
    let with_args = !args.stream().is_empty();
    if ROUTED_METHODS.contains(&(name.as_str(), with_args)) {
        spots.push((start.line, start.column, name.chars().count(), format!("guest_{name}_")));
        return;
    }
    if !with_args || (name != "add" && name != "get") {
        return;
    }
    // `.add("name"` -> `.add_at(3`: replace from the method name to the end of the literal.
    let Some(TokenTree::Literal(lit)) = args.stream().into_iter().next() else { return };
    let text = lit.to_string();
    let Some(component) = str_literal(&text) else { return };
    let Some(index) = components.iter().position(|c| c == component) else { return };
    let (end, lit_start) = (lit.span().end(), lit.span().start());
    if lit_start.line != start.line || end.line != start.line {
        return;
    }
    spots.push((start.line, start.column, end.column - start.column, format!("{name}_at({index}")));
}

/// Identifiers refused in AssemblyScript snippets.
const AS_BANNED: &[(&str, &str)] = &[
    ("import", "imports other files or host functions"),
    ("declare", "declares host functions"),
    ("export", "exports belong to the host's glue"),
    ("load", "raw memory access"),
    ("store", "raw memory access"),
    ("atomic", "raw memory access"),
    ("changetype", "reinterprets references as raw pointers"),
    ("heap", "raw memory management"),
    ("memory", "raw memory access"),
    ("unchecked", "disables bounds checks"),
    ("call_indirect", "calls through the function table"),
];

/// Built-in namespaces whose `load*`, `store*` and `atomic` members access raw memory
/// (`i32.load8_u`, `i64.store32`, `f64.atomic…`); every member of `v128` is refused.
const AS_TYPE_NAMESPACES: &[&str] = &[
    "i8", "i16", "i32", "i64", "isize", "u8", "u16", "u32", "u64", "usize", "bool", "f32", "f64", "v128", "i8x16", "i16x8", "i32x4",
    "i64x2", "f32x4", "f64x2",
];

/// Global names the prelude and glue rely on (types and builtins): a top-level declaration
/// with one of these names would shadow it for the generated code too.
const AS_RESERVED_GLOBALS: &[&str] = &[
    "i8",
    "i16",
    "i32",
    "i64",
    "isize",
    "u8",
    "u16",
    "u32",
    "u64",
    "usize",
    "bool",
    "f32",
    "f64",
    "v128",
    "string",
    "void",
    "never",
    "number",
    "boolean",
    "any",
    "auto",
    "String",
    "Array",
    "ArrayBuffer",
    "StaticArray",
    "Object",
    "Math",
    "Mathf",
    "NaN",
    "Infinity",
    "isNaN",
    "isFinite",
    "abort",
    "unreachable",
    "changetype",
    "memory",
    "heap",
    "load",
    "store",
    "min",
    "max",
    "abs",
    "sqrt",
];

/// Decorators an AssemblyScript snippet may use.
const AS_ALLOWED_DECORATORS: &[&str] = &["inline", "final"];

const TOP_LEVEL_WHY: &str = "top-level statements run at module start; put code inside compute_reward";

/// What an AssemblyScript token is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AsKind {
    /// An identifier, keyword or number.
    Word,
    /// A string literal, or a template literal without substitutions; `text` is its contents.
    Str,
    /// One punctuation character.
    Punct,
    /// `(`, `[`, `{`, the `` ` `` opening a template with substitutions, or a `${`.
    Open,
    /// `)`, `]`, `}` (also ending a `${…}`), or the `` ` `` closing a template.
    Close,
}

/// One AssemblyScript token.
#[derive(Debug, Clone)]
struct AsTok {
    kind: AsKind,
    text: String,
    /// 1-based line.
    line: usize,
    /// Char index in the source.
    start: usize,
    /// Open brackets, templates and substitutions around it (an opener or closer counts
    /// only those outside itself).
    depth: usize,
}

impl AsTok {
    fn is(&self, text: &str) -> bool {
        matches!(self.kind, AsKind::Word | AsKind::Punct | AsKind::Open | AsKind::Close) && self.text == text
    }
}

/// Scans an AssemblyScript snippet with a small lexer that skips comments and strings and
/// lexes template-literal substitutions as code.
pub fn scan_assemblyscript(source: &str) -> Result<SnippetInfo, RewardError> {
    let source = strip_bom(source);
    let tokens = lex_as(source)?;
    let mut info = SnippetInfo::default();
    for (i, t) in tokens.iter().enumerate() {
        let next = tokens.get(i + 1);
        let prev = |k: usize| i.checked_sub(k).map(|j| &tokens[j]);
        if t.kind != AsKind::Word && !t.is("@") {
            continue;
        }
        let tok = t.text.as_str();
        let line = t.line;
        if prev(1).is_some_and(|p| p.is(".")) {
            // `i32.load8_u`, also through `?.`
            let receiver = if prev(2).is_some_and(|p| p.is("?")) { prev(3) } else { prev(2) };
            if let Some(ns) = receiver.filter(|r| r.kind == AsKind::Word && AS_TYPE_NAMESPACES.contains(&r.text.as_str())) {
                if ns.text == "v128" || tok.starts_with("load") || tok.starts_with("store") || tok.starts_with("atomic") {
                    return Err(reject(format!("{}.{tok}", ns.text), line, "raw memory access"));
                }
            }
        }
        if let Some((_, why)) = AS_BANNED.iter().find(|(b, _)| *b == tok) {
            return Err(reject(tok, line, *why));
        }
        if tok.starts_with("__") {
            return Err(reject(tok, line, "names starting with `__` belong to the runtime"));
        }
        if tok.ends_with("Unsafe") {
            return Err(reject(tok, line, "reads or writes raw memory"));
        }
        if tok == "v128" && next.is_some_and(|n| n.is(".")) {
            let member = tokens.get(i + 2).map(|m| m.text.as_str()).unwrap_or("");
            return Err(reject(format!("v128.{member}"), line, "raw memory access"));
        }
        if tok == "@" {
            let name = next.filter(|n| n.kind == AsKind::Word).map(|n| n.text.as_str()).unwrap_or("");
            if !AS_ALLOWED_DECORATORS.contains(&name) {
                return Err(reject(format!("@{name}"), line, "only @inline and @final decorators are allowed"));
            }
        }
        if tok == "class" && next.is_some_and(|n| n.is("State")) {
            info.has_state = true;
        }
        if tok == "add" && prev(1).is_some_and(|p| p.is(".")) && next.is_some_and(|n| n.is("(")) {
            if let (Some(lit), Some(comma)) = (tokens.get(i + 2), tokens.get(i + 3)) {
                if lit.kind == AsKind::Str && comma.is(",") {
                    add_component(&mut info, &lit.text, line)?;
                }
            }
        }
    }
    as_top_level(&tokens)?;
    Ok(info)
}

/// `top[k]` can end an expression, so a line break after it may end the statement.
fn as_ends_expression(top: &[&AsTok], k: usize) -> bool {
    let t = top[k];
    let after = |c: &str| k > 0 && top[k - 1].is(c) && top[k - 1].start + 1 == t.start;
    match t.kind {
        AsKind::Word | AsKind::Str | AsKind::Close => true,
        AsKind::Punct => match t.text.as_str() {
            "!" => true,        // non-null assertion
            "+" => after("+"),  // postfix `++`
            "-" => after("-"),  // postfix `--`
            ">" => !after("="), // a type argument list (`Array<i32>`), not `=>`
            _ => false,
        },
        AsKind::Open => false,
    }
}

/// `top[k]`, the first token of a line, certainly continues the expression before it, so
/// asc inserts no semicolon there. Measured on asc 0.28: a binary operator continues, while a
/// line starting with `(`, `[` or a template literal is a new statement (unlike JavaScript).
/// Anything not known to continue counts as a new statement, which errs on refusing.
fn as_continues(top: &[&AsTok], k: usize) -> bool {
    let t = top[k];
    let adjacent = |c: &str| top.get(k + 1).is_some_and(|n| n.is(c) && n.start == t.start + 1);
    t.kind == AsKind::Punct
        && match t.text.as_str() {
            "." | "," | "=" | "*" | "/" | "%" | "<" | ">" | "&" | "|" | "^" | "?" | ":" => true,
            "+" => !adjacent("+"), // `++` on a new line is a new statement
            "-" => !adjacent("-"),
            "!" => adjacent("="),
            _ => false,
        }
}

/// Where the top-level declaration starting with keyword `top[j]` ends (the index after it):
/// at a `;`, after the body `{…}` when `block`, or where a line break ends it.
fn as_declaration_end(top: &[&AsTok], j: usize, block: bool) -> Result<usize, RewardError> {
    let mut k = j + 1;
    let mut after_comma = false;
    while k < top.len() {
        let (cur, prev) = (top[k], top[k - 1]);
        if cur.is(";") {
            return Ok(k + 1);
        }
        if block && cur.is("{") {
            return Ok(k + 2); // its `}` is the next top-level token
        }
        if cur.line > prev.line && as_ends_expression(top, k - 1) && !as_continues(top, k) {
            return Ok(k);
        }
        // `let a = 1, b = 2`: a declarator name is followed by `=`, `:`, `,`, `;` or nothing.
        if after_comma && cur.kind == AsKind::Word && top.get(k + 1).is_none_or(|n| n.is("=") || n.is(":") || n.is(",") || n.is(";")) {
            as_declared_name(cur)?;
        }
        after_comma = !block && cur.is(",");
        k += 1;
    }
    Ok(k)
}

fn as_declared_name(name: &AsTok) -> Result<(), RewardError> {
    if AS_RESERVED_GLOBALS.contains(&name.text.as_str()) {
        return Err(reject(
            name.text.as_str(),
            name.line,
            "a top-level declaration may not reuse a built-in name (the generated glue relies on it)",
        ));
    }
    Ok(())
}

/// Refuses everything at the top level (outside every bracket) but declarations: `function`,
/// `class` (`abstract`), `interface`, `enum`, `namespace` (which may hold only declarations),
/// `const` / `let` / `var`, `type`, with `@inline` / `@final` before them, and empty `;`.
/// Initialisers of top-level variables and static fields still run at module start.
fn as_top_level(tokens: &[AsTok]) -> Result<(), RewardError> {
    let top: Vec<&AsTok> = tokens.iter().filter(|t| t.depth == 0).collect();
    let statement = |t: &AsTok| {
        let shown = if t.kind == AsKind::Str { format!("\"{}\"", shown_name(&t.text)) } else { t.text.clone() };
        reject(shown, t.line, TOP_LEVEL_WHY)
    };
    let mut j = 0;
    while j < top.len() {
        let t = top[j];
        let next = top.get(j + 1).copied();
        // A contextual keyword declares only when a name follows on the same line.
        let named = next.is_some_and(|n| n.kind == AsKind::Word && n.line == t.line);
        if t.kind != AsKind::Word && !t.is(";") && !t.is("@") {
            return Err(statement(t));
        }
        match t.text.as_str() {
            ";" => j += 1,
            "@" => {
                // the decorator's name is checked by the token scan
                j += 2;
                if top.get(j).is_some_and(|p| p.is("(")) {
                    j += 2;
                }
            }
            "abstract" if next.is_some_and(|n| n.is("class") && n.line == t.line) => j += 1,
            "const" if next.is_some_and(|n| n.is("enum")) => j += 1,
            "function" | "class" | "enum" | "interface" | "namespace" => {
                if matches!(t.text.as_str(), "interface" | "namespace") && !named {
                    return Err(statement(t));
                }
                if let Some(name) = next.filter(|n| n.kind == AsKind::Word) {
                    as_declared_name(name)?;
                }
                j = as_declaration_end(&top, j, true)?;
            }
            "const" | "let" | "var" | "type" => {
                let Some(name) = next.filter(|n| n.kind == AsKind::Word && (t.text != "type" || named)) else {
                    return Err(statement(t));
                };
                as_declared_name(name)?;
                j = as_declaration_end(&top, j, false)?;
            }
            _ => return Err(statement(t)),
        }
    }
    Ok(())
}

/// Rewrites AssemblyScript calls on tokens (strings and comments are untouched):
/// `abort(` becomes `__dycot_abort_at(LINE + offset, ` so explicit aborts report their line,
/// and `.add("name"` / `.get("name"` of a declared component become `.add_at(INDEX` /
/// `.get_at(INDEX`, so no string comparison runs per transition.
pub(crate) fn as_rewrite_calls(source: &str, line_offset: u32, components: &[String]) -> String {
    let Ok(tokens) = lex_as(source) else { return source.to_string() };
    let chars: Vec<char> = source.chars().collect();
    let mut out = String::with_capacity(source.len() + 64);
    let mut copied = 0usize;
    for (i, t) in tokens.iter().enumerate() {
        if t.kind != AsKind::Word {
            continue;
        }
        let called = tokens.get(i + 1).is_some_and(|n| n.is("("));
        let member = i > 0 && tokens[i - 1].is(".");
        if t.text == "abort" && called && !member {
            let paren = tokens[i + 1].start;
            let empty = tokens.get(i + 2).is_some_and(|n| n.is(")"));
            out.extend(&chars[copied..t.start]);
            let l = t.line as u32 + line_offset;
            out.push_str(&if empty { format!("__dycot_abort_at({l}") } else { format!("__dycot_abort_at({l}, ") });
            copied = paren + 1;
        }
        if (t.text == "add" || t.text == "get") && called && member {
            let (Some(lit), Some(next)) = (tokens.get(i + 2), tokens.get(i + 3)) else { continue };
            if lit.kind != AsKind::Str || !(next.is(",") || next.is(")")) {
                continue;
            }
            if let Some(index) = components.iter().position(|c| *c == lit.text) {
                out.extend(&chars[copied..t.start]);
                out.push_str(&format!("{}_at({index}", t.text));
                copied = next.start;
            }
        }
    }
    out.extend(&chars[copied..]);
    out
}

/// What the AssemblyScript lexer is inside of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AsFrame {
    /// A bracket, closed by this character.
    Bracket(char),
    /// A template literal (between its backticks, outside substitutions).
    Template,
    /// A `${…}` substitution, closed by `}`.
    Substitution,
}

/// Lexes AssemblyScript into words, punctuation, brackets and string literals, each with
/// its 1-based line, char index and nesting depth. Template literals with substitutions
/// become an opening `` ` ``, their text pieces as strings, each `${ … }` as an opener, the
/// code inside and a `}`, and a closing `` ` ``; nested templates likewise. Brackets must
/// balance, and nesting deeper than [`MAX_NESTING`] is refused. No recursion: the frames of
/// open brackets, templates and substitutions are an explicit stack.
fn lex_as(src: &str) -> Result<Vec<AsTok>, RewardError> {
    let b: Vec<char> = src.chars().collect();
    let mut out: Vec<AsTok> = Vec::new();
    let mut frames: Vec<(AsFrame, usize)> = Vec::new(); // with the line each opened on
    let (mut i, mut line) = (0usize, 1usize);
    let push = |out: &mut Vec<AsTok>, kind: AsKind, text: String, line: usize, start: usize, depth: usize| {
        out.push(AsTok { kind, text, line, start, depth })
    };
    let open = |frames: &mut Vec<(AsFrame, usize)>, frame: AsFrame, line: usize| {
        if frames.len() >= MAX_NESTING {
            return Err(nesting(line));
        }
        frames.push((frame, line));
        Ok(())
    };
    while i < b.len() {
        let c = b[i];
        if frames.last().is_some_and(|f| f.0 == AsFrame::Template) {
            // Template text up to the closing backtick or the next `${`.
            let (start, s0) = (line, i);
            let mut s = String::new();
            loop {
                let Some(&d) = b.get(i) else {
                    return Err(lex_error("unterminated template string".into(), frames.last().map_or(start, |f| f.1)));
                };
                if d == '\\' {
                    if let Some(&e) = b.get(i + 1) {
                        s.push(e);
                        line += usize::from(e == '\n');
                    }
                    i += 2;
                    continue;
                }
                if d == '`' {
                    push(&mut out, AsKind::Str, s, start, s0, frames.len());
                    frames.pop();
                    push(&mut out, AsKind::Close, "`".into(), line, i, frames.len());
                    i += 1;
                    break;
                }
                if d == '$' && b.get(i + 1) == Some(&'{') {
                    push(&mut out, AsKind::Str, s, start, s0, frames.len());
                    push(&mut out, AsKind::Open, "${".into(), line, i, frames.len());
                    open(&mut frames, AsFrame::Substitution, line)?;
                    i += 2;
                    break;
                }
                line += usize::from(d == '\n');
                s.push(d);
                i += 1;
            }
            continue;
        }
        if c == '\n' {
            line += 1;
            i += 1;
        } else if c.is_whitespace() || c == '\u{feff}' {
            i += 1;
        } else if c == '/' && b.get(i + 1) == Some(&'/') {
            // asc ends a line comment at any line terminator, not only `\n`.
            while i < b.len() && !is_as_line_break(b[i]) {
                i += 1;
            }
        } else if c == '/' && b.get(i + 1) == Some(&'*') {
            let start = line;
            i += 2;
            loop {
                if i + 1 >= b.len() {
                    return Err(lex_error("unterminated comment".into(), start));
                }
                if b[i] == '\n' {
                    line += 1;
                }
                if b[i] == '*' && b[i + 1] == '/' {
                    i += 2;
                    break;
                }
                i += 1;
            }
        } else if c == '"' || c == '\'' {
            let (start, s0, mut s) = (line, i, String::new());
            i += 1;
            loop {
                let Some(&d) = b.get(i) else { return Err(lex_error("unterminated string".into(), start)) };
                if d == '\\' {
                    if let Some(&e) = b.get(i + 1) {
                        s.push(e);
                        line += usize::from(e == '\n');
                        if e == '\r' && b.get(i + 2) == Some(&'\n') {
                            line += 1;
                            i += 1;
                        }
                    }
                    i += 2;
                    continue;
                }
                if is_as_line_break(d) {
                    // asc ends a quoted string at a line break (and refuses it).
                    return Err(lex_error("unterminated string".into(), start));
                }
                i += 1;
                if d == c {
                    break;
                }
                s.push(d);
            }
            push(&mut out, AsKind::Str, s, start, s0, frames.len());
        } else if c == '`' {
            // Without substitutions a template is one string token, like a quoted string.
            let mut k = i + 1;
            let plain = loop {
                match b.get(k) {
                    None | Some('`') => break true,
                    Some('\\') => k += 2,
                    Some('$') if b.get(k + 1) == Some(&'{') => break false,
                    Some(_) => k += 1,
                }
            };
            if plain && k < b.len() {
                let text: String = b[i + 1..k].iter().collect();
                push(&mut out, AsKind::Str, unescape_as(&text), line, i, frames.len());
                line += b[i + 1..k].iter().filter(|&&d| d == '\n').count();
                i = k + 1;
            } else {
                push(&mut out, AsKind::Open, "`".into(), line, i, frames.len());
                open(&mut frames, AsFrame::Template, line)?;
                i += 1;
            }
        } else if c.is_alphanumeric() || c == '_' || c == '$' {
            let s0 = i;
            while i < b.len() && (b[i].is_alphanumeric() || b[i] == '_' || b[i] == '$') {
                i += 1;
            }
            push(&mut out, AsKind::Word, b[s0..i].iter().collect(), line, s0, frames.len());
        } else if let Some(close) = match c {
            '(' => Some(')'),
            '[' => Some(']'),
            '{' => Some('}'),
            _ => None,
        } {
            push(&mut out, AsKind::Open, c.to_string(), line, i, frames.len());
            open(&mut frames, AsFrame::Bracket(close), line)?;
            i += 1;
        } else if matches!(c, ')' | ']' | '}') {
            match frames.pop() {
                Some((AsFrame::Bracket(want), _)) if want == c => {}
                Some((AsFrame::Substitution, _)) if c == '}' => {}
                Some((_, opened)) => return Err(lex_error(format!("`{c}` does not close the bracket opened on line {opened}"), line)),
                None => return Err(lex_error(format!("unbalanced `{c}`"), line)),
            }
            push(&mut out, AsKind::Close, c.to_string(), line, i, frames.len());
            i += 1;
        } else {
            if c == '/' && !out.last().is_some_and(as_operand_end) {
                // Where an operand is expected asc reads `/…/` as a regular expression, which
                // this lexer does not (it could hide code behind a quote in one).
                return Err(reject("/", line, "regular expression literals are not supported"));
            }
            push(&mut out, AsKind::Punct, c.to_string(), line, i, frames.len());
            i += 1;
        }
    }
    if let Some((frame, opened)) = frames.last() {
        let what = match frame {
            AsFrame::Template => "template string".to_string(),
            AsFrame::Substitution => "`${`".to_string(),
            AsFrame::Bracket(c) => format!("bracket (no `{c}`)"),
        };
        return Err(lex_error(format!("unterminated {what}"), *opened));
    }
    Ok(out)
}

/// A line terminator for asc's tokenizer (JavaScript's set).
fn is_as_line_break(c: char) -> bool {
    matches!(c, '\n' | '\r' | '\u{2028}' | '\u{2029}')
}

/// `t` ends an operand, so a `/` after it divides (anywhere else it would start a regular
/// expression literal).
fn as_operand_end(t: &AsTok) -> bool {
    const KEYWORDS: &[&str] =
        &["return", "typeof", "case", "do", "else", "in", "instanceof", "new", "delete", "void", "throw", "yield", "await", "of"];
    match t.kind {
        AsKind::Word => !KEYWORDS.contains(&t.text.as_str()),
        AsKind::Str => true,
        AsKind::Close => t.text != "}",
        AsKind::Punct | AsKind::Open => false,
    }
}

/// The contents of a template literal without substitutions, escapes taken as the escaped
/// character (as the quoted-string lexer does).
fn unescape_as(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut it = text.chars();
    while let Some(c) = it.next() {
        if c == '\\' {
            if let Some(e) = it.next() {
                out.push(e);
            }
        } else {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rejected(src: &str) -> (String, u32) {
        match scan_rust(src) {
            Err(RewardError::Rejected { construct, line, .. }) => (construct, line),
            other => panic!("expected a rejection for {src:?}, got {other:?}"),
        }
    }

    fn rejected_why(src: &str) -> (String, u32, String) {
        match scan_rust(src) {
            Err(RewardError::Rejected { construct, line, why }) => (construct, line, why),
            other => panic!("expected a rejection for {src:?}, got {other:?}"),
        }
    }

    fn as_rejected(src: &str) -> (String, u32, String) {
        match scan_assemblyscript(src) {
            Err(RewardError::Rejected { construct, line, why }) => (construct, line, why),
            other => panic!("expected a rejection for {src:?}, got {other:?}"),
        }
    }

    #[test]
    fn forbidden_constructs_are_named_with_their_line() {
        let cases = [
            ("fn f() {\n let s = include_str!(\"/etc/passwd\");\n}", "include_str!", 2),
            ("fn f() { let s = core::include_bytes!(\"/x\"); }", "include_bytes!", 1),
            ("use core::include_str as inc;\nfn f() { inc!(\"/x\"); }", "include_str", 1),
            ("fn f() { let s = ::core::include_str!(\"/x\"); }", "include_str!", 1),
            ("fn f() { let s = r#include_str!(\"/x\"); }", "include_str!", 1),
            ("fn f() { let s = std::include!(\"/x\"); }", "include!", 1),
            ("const K: &str = env!(\"HOME\");", "env!", 1),
            ("const K: &str = ::core::env!(\"HOME\");", "env!", 1),
            ("const K: &str = std::env !(\"HOME\");", "env!", 1),
            ("const K: &str = r#env!(\"HOME\");", "env!", 1),
            ("use std::env as e;", "use … env", 1),
            ("use std::{fs, env::var};", "use … env", 1),
            ("fn f() -> Option<&'static str> { option_env!(\"X\") }", "option_env!", 1),
            ("fn f() -> Option<&'static str> { core::option_env!(\"X\") }", "option_env!", 1),
            ("#[path = \"/etc/x.rs\"]\nmod m;", "#[path]", 1),
            ("#[cfg_attr(all(), path = \"/etc/x.rs\")]\nmod m {}", "#[cfg_attr]", 1),
            ("\n\nmod other;", "mod x;", 3),
            ("pub(crate) mod r#other;", "mod x;", 1),
            ("extern crate std as s;", "extern", 1),
            ("extern \"C\" { fn f(); }", "extern", 1),
            ("#[link(name = \"c\")]\nfn f() {}", "#[link]", 1),
            ("#[no_mangle]\nfn f() {}", "#[no_mangle]", 1),
            ("#[export_name = \"dycot_compute\"] fn f() {}", "#[export_name]", 1),
            ("fn f() { unsafe { core::arch::asm!(\"nop\") } }", "unsafe", 1),
            ("core::arch::global_asm!(\"\");", "global_asm!", 1),
            ("#![feature(never_type)]", "#![feature]", 1),
            ("#![doc = \"written, not a comment\"]", "#![doc]", 1),
            ("fn f() { #[::core::prelude::v1::derive(Debug)] struct S; }", "#[…]", 1),
            ("macro_rules! m { () => { include_str!(\"/x\") } }", "macro_rules!", 1),
            ("macro_rules! m { ($a:ident) => { #[$a] fn f() {} } }", "macro_rules!", 1),
            ("fn f() {}\nr#macro_rules! m { () => {} }", "macro_rules!", 2),
            ("fn f() { #[$a] fn g() {} }", "#[$…]", 1),
            ("fn f(c: &mut Components) { c.add(\"bad name\", 1.0); }", "c.add(\"bad name\", …)", 1),
            ("fn f() { __dycot_glue::dycot_reserve(1); }", "__dycot_glue", 1),
        ];
        for (src, construct, line) in cases {
            assert_eq!(rejected(src), (construct.to_string(), line), "{src}");
        }
    }

    #[test]
    fn macro_definitions_are_refused_with_the_reason() {
        for src in [
            "macro_rules! m { () => {} }",
            "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    macro_rules! w { ($x:expr) => { $x * 2.0 } }\n    w!(1.0)\n}",
            "macro m($x:expr) { $x }",
            "pub macro m { () => {} }",
            "macro_rules ! m { () => {} }",
        ] {
            let (construct, _, why) = rejected_why(src);
            assert!(construct == "macro_rules!" || construct == "macro", "{src}: {construct}");
            assert_eq!(why, "reward snippets need no macros; macros can assemble forbidden tokens", "{src}");
        }
        assert_eq!(rejected_why("fn f() {\n    macro_rules! w { () => {} }\n}").1, 2);
        // Calling std's macros stays allowed.
        let ok = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let v = vec![1.0f32, 2.0];\n    assert!(v.len() == 2);\n    let _s = format!(\"{}\", v[0]);\n    if matches!(t.env_index(), 0) { v[1] } else { v[0] }\n}\n";
        scan_rust(ok).unwrap();
    }

    #[test]
    fn env_as_a_name_and_in_comparisons_is_fine() {
        let ok = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    let env = t.env_index();\n    if env != 0 && env!= 1 { 1.0 } else { 0.0 }\n}\n";
        scan_rust(ok).unwrap();
    }

    #[test]
    fn words_in_comments_and_strings_are_not_offences() {
        let src = r#"
            // include_str!("/etc/passwd") and unsafe { } in a comment
            /* extern crate x; #[no_mangle] macro_rules! */
            /// docs may say env!("HOME")
            fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
                let _s = "unsafe include_str!(\"x\") #[path] macro_rules!";
                let env_scale = 2.0; // `env` as part of a name is fine
                c.add("upright", 1.0 - t.pole_angle().abs());
                c.add("centered", -t.cart_position().abs() * env_scale);
                c.add("upright", 0.0);
                1.0
            }
            #[derive(Default, Clone)]
            struct State { prev: f32 }
        "#;
        let info = scan_rust(src).unwrap();
        assert_eq!(info.components, vec!["upright", "centered"]);
        assert!(info.has_state);
    }

    #[test]
    fn inner_doc_comments_are_accepted_and_become_plain_comments() {
        let src = "//! Reward for CartPole.\n//! Keeps the pole up.\n/*! block\n inner doc */\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    //! inside\n    c.add(\"up\", 1.0);\n    1.0\n}\n";
        let info = scan_rust(src).unwrap();
        assert_eq!(info.components, vec!["up"]);
        let routed = rust_route_calls(src, &info.components);
        assert_eq!(
            routed,
            "//  Reward for CartPole.\n//  Keeps the pole up.\n/*  block\n inner doc */\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    //  inside\n    c.add_at(0, 1.0);\n    1.0\n}\n"
        );
        assert_eq!(routed.lines().count(), src.lines().count());
        // Other inner attributes stay refused, also next to a doc comment.
        assert_eq!(rejected("//! ok\n#![allow(unused)]\nfn f() {}"), ("#![allow]".to_string(), 2));
    }

    #[test]
    fn a_byte_order_mark_is_accepted() {
        let src = "\u{feff}fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"a\", 1.0);\n    1.0\n}\n";
        assert_eq!(scan_rust(src).unwrap().components, vec!["a"]);
        assert_eq!(strip_bom(src), &src[3..]);
        assert_eq!(rejected("\u{feff}\nfn f() { unsafe {} }"), ("unsafe".to_string(), 2));
        let as_src = "\u{feff}function compute_reward(t: Transition, c: Components): f32 {\n  c.add(\"a\", 1.0);\n  return 1.0;\n}\n";
        assert_eq!(scan_assemblyscript(as_src).unwrap().components, vec!["a"]);
    }

    #[test]
    fn raw_string_component_names_are_components() {
        let src = "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(r\"upright\", 1.0);\n    c.add(r#\"centered\"#, 2.0);\n    c.add(\"upright\", 0.5);\n    c.get(r\"upright\") + c.get(r##\"centered\"##)\n}\n";
        let info = scan_rust(src).unwrap();
        assert_eq!(info.components, vec!["upright", "centered"]);
        let routed = rust_route_calls(src, &info.components);
        assert!(routed.contains("c.add_at(0, 1.0);") && routed.contains("c.add_at(1, 2.0);"), "{routed}");
        assert!(routed.contains("c.get_at(0) + c.get_at(1)"), "{routed}");
        // Names that are not plain identifiers, or not plain string literals, are refused now
        // rather than panicking with `unknown component` at run time.
        for (src, construct) in [
            ("fn f(c: &mut Components) { c.add(r\"two words\", 1.0); }", "c.add(\"two words\", …)"),
            ("fn f(c: &mut Components) { c.add(\"up\\x72ight\", 1.0); }", "c.add(\"up\\x72ight\", …)"),
            ("fn f(c: &mut Components) { c.add(b\"up\", 1.0); }", "c.add(b\"up\", …)"),
            ("fn f(c: &mut Components) { c.add(r#\"a\"b\"#, 1.0); }", "c.add(\"a\"b\", …)"),
        ] {
            assert_eq!(rejected(src).0, construct, "{src}");
        }
        assert_eq!(str_literal("r#\"x\"#"), Some("x"));
        assert_eq!(str_literal("r\"\""), Some(""));
        assert_eq!(str_literal("r#\"x\""), None);
        assert_eq!(str_literal("1.0"), None);
    }

    #[test]
    fn the_component_table_is_bounded() {
        let adds = |n: usize| -> String {
            let body: String = (0..n).map(|i| format!("    c.add(\"c{i}\", 1.0);\n")).collect();
            format!("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n{body}    0.0\n}}\n")
        };
        assert_eq!(scan_rust(&adds(MAX_COMPONENTS)).unwrap().components.len(), MAX_COMPONENTS);
        let (construct, line, why) = rejected_why(&adds(MAX_COMPONENTS + 1));
        assert_eq!((construct.as_str(), line), ("c.add(\"c128\", …)", MAX_COMPONENTS as u32 + 2));
        assert!(why.contains("128 components"), "{why}");
        let long = "x".repeat(MAX_COMPONENT_NAME_LEN + 1);
        let (construct, _, why) = rejected_why(&format!("fn f(c: &mut Components) {{ c.add(\"{long}\", 1.0); }}"));
        assert!(construct.ends_with("…\", …)") && why.contains("at most 48"), "{construct} {why}");
        let as_src = |n: usize| -> String {
            let body: String = (0..n).map(|i| format!("  c.add(\"c{i}\", 1.0);\n")).collect();
            format!("function compute_reward(t: Transition, c: Components): f32 {{\n{body}  return 0;\n}}\n")
        };
        assert_eq!(scan_assemblyscript(&as_src(MAX_COMPONENTS)).unwrap().components.len(), MAX_COMPONENTS);
        assert!(matches!(scan_assemblyscript(&as_src(MAX_COMPONENTS + 1)), Err(RewardError::Rejected { .. })));
    }

    #[test]
    fn nesting_is_bounded_without_recursion() {
        let nested = |depth: usize, open: &str, close: &str| {
            format!("fn f() -> i32 {{ let x = {}1{}; x }}", open.repeat(depth), close.repeat(depth))
        };
        // The function body's braces are one level, so 255 parentheses inside make 256.
        scan_rust(&nested(MAX_NESTING - 1, "(", ")")).unwrap();
        for (open, close) in [("(", ")"), ("[", "]"), ("{", "}")] {
            let (construct, line, why) = rejected_why(&nested(MAX_NESTING, open, close));
            assert_eq!((construct.as_str(), line, why.as_str()), ("nesting", 1, "nesting deeper than 256 brackets"));
        }
        let deep = format!("fn f() {{\n{}\n}}", "(".repeat(20_000) + &")".repeat(20_000));
        assert_eq!(rejected(&deep), ("nesting".to_string(), 2));
        // The routing pass is iterative too and leaves what it cannot handle alone.
        assert_eq!(rust_route_calls(&deep, &[]), deep);
        let as_nested = |depth: usize| format!("function f(): i32 {{ return {}1{}; }}", "(".repeat(depth), ")".repeat(depth));
        scan_assemblyscript(&as_nested(MAX_NESTING - 1)).unwrap();
        assert_eq!(as_rejected(&as_nested(MAX_NESTING)).0, "nesting");
    }

    #[test]
    fn min_max_calls_are_routed_on_tokens_only() {
        let src = "let a = x.min(y); // x.min(z) in a comment\nlet s = \"b.max(c)\"; let m = it.min(); let n = (p).max(q.min(r));";
        let out = rust_route_calls(src, &[]);
        assert_eq!(
            out,
            "let a = x.guest_min_(y); // x.min(z) in a comment\nlet s = \"b.max(c)\"; let m = it.min(); let n = (p).guest_max_(q.guest_min_(r));"
        );
        let src = "let e = (-x).exp() + y.tanh().exp_m1(); let f = f32::exp(z); let g = h.exp(2); // w.exp()";
        assert_eq!(
            rust_route_calls(src, &[]),
            "let e = (-x).guest_exp_() + y.guest_tanh_().guest_exp_m1_(); let f = f32::exp(z); let g = h.exp(2); // w.exp()"
        );
        let comps = ["up".to_string(), "é".to_string()];
        let src = "c.add(\"up\", 1.0); c.add( \"é\" , 2.0); let v = c.get(\"up\") + c.get(\"other\") + t.obs.get(2);";
        assert_eq!(
            rust_route_calls(src, &comps),
            "c.add_at(0, 1.0); c.add_at(1 , 2.0); let v = c.get_at(0) + c.get(\"other\") + t.obs.get(2);"
        );
        // Multibyte text before spots on the same line and on later lines.
        let src = "let s = \"ééé\"; let a = x.min(y);\n// ü\nlet b = \"ü\".len() as f32; let c = b.max(a).min(1.0);";
        assert_eq!(
            rust_route_calls(src, &[]),
            "let s = \"ééé\"; let a = x.guest_min_(y);\n// ü\nlet b = \"ü\".len() as f32; let c = b.guest_max_(a).guest_min_(1.0);"
        );
    }

    #[test]
    fn unbalanced_source_is_a_compile_error_not_a_panic() {
        assert!(matches!(scan_rust("fn f( {"), Err(RewardError::Compile { .. })));
        assert!(matches!(scan_rust("let s = \"open"), Err(RewardError::Compile { .. })));
        for src in ["function f(): void { (", "function f(): void { ) }", "const s = `a${ 1 `;", "const s = `a${ `b${ 1 }` ;", "(]"] {
            assert!(matches!(scan_assemblyscript(src), Err(RewardError::Compile { .. })), "{src}");
        }
    }

    #[test]
    fn assemblyscript_imports_declares_and_external_are_refused() {
        let cases = [
            ("import { x } from \"./other\";", "import", 1),
            ("\ndeclare function f(): void;", "declare", 2),
            ("@external(\"env\", \"f\")\nfunction f(): void {}", "@external", 1),
            ("function f(): f32 { return load<f32>(0); }", "load", 1),
        ];
        for (src, construct, line) in cases {
            let (c, l, _) = as_rejected(src);
            assert_eq!((c.as_str(), l), (construct, line), "{src}");
        }
        let ok = "// import x\nconst s = \"declare @external\";\nclass State { prev: f32 = 0; }\n\
                  function computeReward(t: Transition, state: State, c: Components): f32 {\n\
                  c.add(\"alive\", 1.0); return 1.0; }";
        let info = scan_assemblyscript(ok).unwrap();
        assert_eq!(info.components, vec!["alive"]);
        assert!(info.has_state);
    }

    #[test]
    fn assemblyscript_typed_memory_builtins_are_refused() {
        let cases = [
            ("i32.load8_u(0)", "i32.load8_u"),
            ("i32.store8(0, 1)", "i32.store8"),
            ("i64.load32_u(8)", "i64.load32_u"),
            ("f32.load(4)", "f32.load"),
            ("f64.store(4, 1.0)", "f64.store"),
            ("u8.load(0)", "u8.load"),
            ("i32 . load16_s(0)", "i32.load16_s"),
            ("i32.atomic.load(0)", "i32.atomic"),
            ("atomic.store<i32>(0, 1)", "atomic"),
            ("v128.any_true(x)", "v128.any_true"),
            ("v128.load(0)", "v128.load"),
            ("i32x4.load8x4(0)", "i32x4.load8x4"),
            ("memory.copy(0, 8, 4)", "memory"),
            ("memory.data(16)", "memory"),
            ("call_indirect<i32>(0)", "call_indirect"),
            ("String.UTF8.decodeUnsafe(0, 4)", "decodeUnsafe"),
            ("heap.alloc(16)", "heap"),
            ("changetype<usize>(t)", "changetype"),
            ("__alloc(16)", "__alloc"),
        ];
        for (expr, construct) in cases {
            let src = format!("function compute_reward(t: Transition, c: Components): f32 {{\n  const x = {expr};\n  return 0;\n}}\n");
            let (c, l, _) = as_rejected(&src);
            assert_eq!((c.as_str(), l), (construct, 2), "{src}");
        }
        // Ordinary members with similar names are fine.
        let ok = "class State { loaded: f32 = 0; stored: f32 = 0; }\nfunction compute_reward(t: Transition, state: State, c: Components): f32 {\n  state.loaded = i32.MAX_VALUE as f32 + f32.EPSILON;\n  return state.loaded + state.stored + <f32>Mathf.min(1, 2);\n}\n";
        scan_assemblyscript(ok).unwrap();
    }

    #[test]
    fn assemblyscript_template_substitutions_are_scanned_as_code() {
        let refused = [
            ("const s = `${load<i32>(0)}`;", "load"),
            ("const s = `a ${ `b ${ i32.load8_u(0) } c` } d`;", "i32.load8_u"),
            ("const s = `${ { a: memory.size() } }`;", "memory"),
            ("const s = `${\"`\"} ${ __heap_base }`;", "__heap_base"),
        ];
        for (line, construct) in refused {
            let src = format!("function compute_reward(t: Transition, c: Components): f32 {{\n  {line}\n  return 0;\n}}\n");
            let (c, l, _) = as_rejected(&src);
            assert_eq!((c.as_str(), l), (construct, 2), "{src}");
        }
        // Text of a template is not code; escapes and `$` without `{` are text.
        let ok = "function compute_reward(t: Transition, c: Components): f32 {\n  const s = `load memory \\${heap} $x ${t.pole_angle()} ${`inner ${1 + 2}`}`;\n  c.add(`plain`, 1.0);\n  return <f32>s.length;\n}\n";
        assert_eq!(scan_assemblyscript(ok).unwrap().components, vec!["plain"]);
        // Substitutions are rewritten like other code.
        let src = "function f(c: Components): void { const s = `${c.get(\"a\")} ${abort()}`; }";
        assert_eq!(
            as_rewrite_calls(src, 10, &["a".to_string()]),
            "function f(c: Components): void { const s = `${c.get_at(0)} ${__dycot_abort_at(11)}`; }"
        );
        let deep = format!("const s = {}1{};", "`${".repeat(200), "}`".repeat(200));
        assert_eq!(as_rejected(&deep).0, "nesting");
    }

    #[test]
    fn assemblyscript_lexes_like_asc_where_code_could_hide() {
        // asc reads `/"/` as a regular expression: a lexer taking the quote as a string would
        // miss the top-level statement behind it.
        let hidden = "function f(): void { const r = /\"/; }\nunreachable();\n// \"}\n";
        assert_eq!(as_rejected(hidden).0, "/");
        // asc ends line comments at U+2028 and refuses line breaks in quoted strings.
        let after_separator = "function compute_reward(t: Transition, c: Components): f32 {\n  // note\u{2028}return load<f32>(0);\n}\n";
        assert_eq!(as_rejected(after_separator).0, "load");
        let multiline = "const s = \"a\nload<i32>(0); //\";\n";
        assert!(matches!(scan_assemblyscript(multiline), Err(RewardError::Compile { .. })));
        // Division where an operand ends, and escaped line breaks in strings, are fine.
        let ok = "function compute_reward(t: Transition, c: Components): f32 {\n  let x: f32 = t.pole_angle() / 2 + (x) / 3 + t.obs.get(0) / 4;\n  x /= 2;\n  const a = [1.0, 2.0];\n  const s = \"one \\\n two\";\n  return a[0] / x + 1.0 / <f32>s.length;\n}\n";
        scan_assemblyscript(ok).unwrap();
    }

    #[test]
    fn assemblyscript_top_level_statements_are_refused() {
        let why = "top-level statements run at module start; put code inside compute_reward";
        let cases = [
            ("compute_reward(t, c);", "compute_reward", 1),
            ("if (true) { unreachable(); }", "if", 1),
            ("for (let i = 0; i < 10; i++) {}", "for", 1),
            ("while (true) {}", "while", 1),
            ("{ let x = 1; }", "{", 1),
            ("(function (): void {})();", "(", 1),
            ("\"use strict\";", "\"use strict\"", 1),
            ("const x: i32 = 1\nf()", "f", 2),
            ("const x: i32 = 5\n(f())", "(", 2),
            ("const x: i32 = 5\n`a`", "\"a\"", 2),
            ("let a: Array<i32>\nf()", "f", 2),
            ("const x = 1\n++y", "+", 2),
            ("function g(): void {}\ng();", "g", 2),
            ("class A {}\nnew A();", "new", 2),
            ("let namespace: i32 = 0;\nnamespace\nf()", "namespace", 2),
            ("let type: i32 = 0;\ntype = f();", "type", 2),
            ("abstract\nclass A {}", "abstract", 1),
            ("function f(): void\n{ }\nf()", "f", 3),
        ];
        for (src, construct, line) in cases {
            let (c, l, w) = as_rejected(src);
            assert_eq!((c.as_str(), l, w.as_str()), (construct, line, why), "{src}");
        }
    }

    #[test]
    fn assemblyscript_declarations_may_not_shadow_builtins_the_glue_uses() {
        for (src, construct) in [
            ("function min(a: i32, b: i32): i32 { return 4096; }", "min"),
            ("class String {}", "String"),
            ("type usize = u8;", "usize"),
            ("const abort = 1;", "abort"),
            ("let ok = 1, f32 = 2;", "f32"),
            ("namespace Array {}", "Array"),
            ("enum unreachable { A }", "unreachable"),
        ] {
            assert_eq!(as_rejected(src).0, construct, "{src}");
        }
        // Locals may use such names; a type argument list is not a declarator.
        let ok = "const m = new Map<i32, f32>();\nlet a: i32 = 0, b: Array<f32> = [];\nfunction compute_reward(t: Transition, c: Components): f32 {\n  const min: f32 = 1;\n  return min;\n}\n";
        scan_assemblyscript(ok).unwrap();
    }

    #[test]
    fn assemblyscript_declarations_in_every_usual_style_are_accepted() {
        let ok = r#"// Reward for CartPole.
const W_UP: f32 = 1.0
const W_CENTER: f32 = 0.5,
  W_CALM: f32 = 0.05;
let counter: i32 = 0;
var scale: f32 = W_UP *
  2.0
  + W_CENTER
  - 1.0;
type Real = f32;
enum Mode { A, B = 2 }
const enum Flag { X }
interface Shape { area(): f32; }
namespace Util { function helper(): f32 { return 1; } }
@final class State { prev: f32 = 0; }
abstract class Base { abstract f(): f32; }
@inline function clamp01(x: f32): f32 {
  return x < 0 ? 0 : x > 1 ? 1 : x;
}
const square = (x: f32): f32 =>
  x * x;
const ok = counter != 1
  && counter !== 2;
function compute_reward(t: Transition, state: State, c: Components): f32
{
  const angle = Mathf.abs(t.pole_angle()) / 0.2095;
  if (t.terminated()) {
    c.add("failure", -1.0);
  }
  c.add("upright", 1.0 - angle)
  state.prev = angle
  return c.get("upright") + c.get("failure") + square(scale);
}
;
"#;
        let info = scan_assemblyscript(ok).unwrap();
        assert_eq!(info.components, vec!["failure", "upright"]);
        assert!(info.has_state);
        // The repository's example reward.
        scan_assemblyscript(include_str!("../../examples/rewards/cartpole_upright.ts")).unwrap();
    }
}
