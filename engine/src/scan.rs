//! Pre-compile checks on untrusted source, done on tokens rather than text.
//!
//! Rust source is tokenised with `proc-macro2`, so comments and string literals are never
//! mistaken for code, and every nested group (including `macro_rules!` bodies) is visited.
//! The scan also extracts what the host needs to assemble the module: the component names
//! (string literals passed to `c.add("name", …)`) and whether the snippet keeps per-env
//! `State`.

use std::str::FromStr;

use proc_macro2::{Delimiter, Spacing, TokenStream, TokenTree};

use crate::error::{Diagnostic, RewardError};

/// What the scan learned about an accepted snippet.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SnippetInfo {
    /// Component names in order of first appearance.
    pub components: Vec<String>,
    /// The snippet defines a per-env `State` type (struct in Rust, class in AssemblyScript).
    pub has_state: bool,
}

/// Identifiers that are refused wherever they appear (their only uses read host files,
/// the environment, or escape the sandbox's ABI).
const BANNED_IDENTS: &[(&str, &str)] = &[
    ("include", "reads host files at compile time"),
    ("include_str", "reads host files at compile time"),
    ("include_bytes", "reads host files at compile time"),
    ("option_env", "reads the compiler's environment"),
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

fn line_of(tt: &TokenTree) -> usize {
    tt.span().start().line
}

/// A component name must be a plain identifier so it is safe to print, embed and compare.
pub(crate) fn valid_component_name(name: &str) -> bool {
    let mut chars = name.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
        && name.len() <= 48
}

/// Scans a Rust snippet; returns what it declares, or the first forbidden construct.
pub fn scan_rust(source: &str) -> Result<SnippetInfo, RewardError> {
    let stream = TokenStream::from_str(source).map_err(|e| {
        let line = e.span().start().line;
        RewardError::Compile {
            diagnostics: vec![Diagnostic {
                level: "error".into(),
                code: None,
                message: format!("cannot tokenize: {e}"),
                line: (line > 0).then_some(line as u32),
                column: None,
            }],
        }
    })?;
    let mut info = SnippetInfo::default();
    let mut in_use = false;
    walk_rust(stream, &mut info, &mut in_use)?;
    Ok(info)
}

fn walk_rust(stream: TokenStream, info: &mut SnippetInfo, in_use: &mut bool) -> Result<(), RewardError> {
    let tokens: Vec<TokenTree> = stream.into_iter().collect();
    for (i, tt) in tokens.iter().enumerate() {
        let next = tokens.get(i + 1);
        match tt {
            TokenTree::Ident(_) => {
                let name = ident_name(tt).unwrap();
                let line = line_of(tt);
                if let Some((_, why)) = BANNED_IDENTS.iter().find(|(b, _)| *b == name) {
                    let construct = if is_punct(next, '!') { format!("{name}!") } else { name.clone() };
                    return Err(reject(construct, line, *why));
                }
                match name.as_str() {
                    "env" if is_punct(next, '!') => {
                        return Err(reject("env!", line, "reads the compiler's environment"))
                    }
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
            TokenTree::Punct(p) if p.as_char() == '#' => attribute(&tokens, i)?,
            TokenTree::Group(g) => walk_rust(g.stream(), info, in_use)?,
            _ => {}
        }
    }
    Ok(())
}

/// Checks the attribute starting at `tokens[i]` (`#`), refusing all but the allowed ones.
fn attribute(tokens: &[TokenTree], i: usize) -> Result<(), RewardError> {
    let line = line_of(&tokens[i]);
    let (inner, group) = match (tokens.get(i + 1), tokens.get(i + 2)) {
        (Some(TokenTree::Punct(p)), Some(TokenTree::Group(g))) if p.as_char() == '!' => (true, g),
        (Some(TokenTree::Group(g)), _) => (false, g),
        _ => return Ok(()), // `#` in a macro pattern or a raw string prefix
    };
    if group.delimiter() != Delimiter::Bracket {
        return Ok(());
    }
    let first = group.stream().into_iter().next();
    let name = first.as_ref().and_then(ident_name);
    let shown = |n: &str| if inner { format!("#![{n}]") } else { format!("#[{n}]") };
    match name {
        _ if inner => Err(reject(
            shown(name.as_deref().unwrap_or("…")),
            line,
            "crate-level attributes belong to the host",
        )),
        Some(n) if ALLOWED_ATTRIBUTES.contains(&n.as_str()) => Ok(()),
        Some(n) => Err(reject(shown(&n), line, format!("only these attributes are allowed: {}", ALLOWED_ATTRIBUTES.join(", ")))),
        None => Err(reject("#[$…]", line, "attributes built by macros are not allowed")),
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
    let Some(name) = text.strip_prefix('"').and_then(|t| t.strip_suffix('"')) else {
        return Ok(());
    };
    if !valid_component_name(name) {
        return Err(reject(
            format!("c.add(\"{name}\", …)"),
            line,
            "component names must be identifiers (letters, digits, `_`, at most 48 characters)",
        ));
    }
    if !info.components.iter().any(|c| c == name) {
        info.components.push(name.to_string());
    }
    Ok(())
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

/// Rewrites method calls `.min(arg)` / `.max(arg)` (with an argument; iterator `min()` is
/// left alone) to the prelude's `guest_min_` / `guest_max_`, keeping every other byte, so
/// lines and columns are unchanged apart from those names. Works on tokens: comments and
/// strings are untouched. Argument-less `.exp()`, `.exp_m1()` and `.tanh()` become the
/// prelude's inline `guest_exp_()` etc. (see `guest-sdk/rust/math.rs`).
///
/// Calls `.add("name", …)` and `.get("name")` naming a declared component become
/// `.add_at(INDEX, …)` / `.get_at(INDEX)`, so no string comparison runs per transition.
pub(crate) fn rust_route_calls(source: &str, components: &[String]) -> String {
    let Ok(stream) = TokenStream::from_str(source) else { return source.to_string() };
    let mut spots: Vec<(usize, usize, usize, String)> = Vec::new(); // (line, column, len, replacement)
    collect_calls(stream, components, &mut spots);
    if spots.is_empty() {
        return source.to_string();
    }
    let mut lines: Vec<String> = source.split('\n').map(str::to_string).collect();
    spots.sort();
    for (line, col, len, repl) in spots.into_iter().rev() {
        let Some(text) = lines.get_mut(line - 1) else { continue };
        // proc-macro2 columns count chars; convert to byte offsets.
        let mut idx = text.char_indices().map(|(b, _)| b).chain(std::iter::once(text.len()));
        let (Some(at), Some(end)) = (idx.nth(col), text.char_indices().map(|(b, _)| b).chain(std::iter::once(text.len())).nth(col + len)) else {
            continue;
        };
        text.replace_range(at..end, &repl);
    }
    lines.join("\n")
}

fn collect_calls(stream: TokenStream, components: &[String], spots: &mut Vec<(usize, usize, usize, String)>) {
    let tokens: Vec<TokenTree> = stream.into_iter().collect();
    for (i, tt) in tokens.iter().enumerate() {
        if let TokenTree::Group(g) = tt {
            collect_calls(g.stream(), components, spots);
            continue;
        }
        let Some(name) = ident_name(tt) else { continue };
        let dotted = i > 0 && is_punct(tokens.get(i - 1), '.');
        let Some(TokenTree::Group(args)) = tokens.get(i + 1) else { continue };
        if !dotted || args.delimiter() != Delimiter::Parenthesis {
            continue;
        }
        let start = tt.span().start();
        let with_args = !args.stream().is_empty();
        if ROUTED_METHODS.contains(&(name.as_str(), with_args)) {
            spots.push((start.line, start.column, name.len(), format!("guest_{name}_")));
            continue;
        }
        if !with_args {
            continue;
        }
        match name.as_str() {
            "add" | "get" => {
                // `.add("name"` -> `.add_at(3`: replace from the method name to the end of the literal.
                let Some(TokenTree::Literal(lit)) = args.stream().into_iter().next() else { continue };
                let text = lit.to_string();
                let Some(component) = text.strip_prefix('"').and_then(|t| t.strip_suffix('"')) else { continue };
                let Some(index) = components.iter().position(|c| c == component) else { continue };
                let (end, lit_start) = (lit.span().end(), lit.span().start());
                if lit_start.line != start.line || end.line != start.line {
                    continue;
                }
                let len = end.column - start.column;
                spots.push((start.line, start.column, len, format!("{name}_at({index}")));
            }
            _ => {}
        }
    }
}

/// Identifiers refused in AssemblyScript snippets.
const AS_BANNED: &[(&str, &str)] = &[
    ("import", "imports other files or host functions"),
    ("declare", "declares host functions"),
    ("export", "exports belong to the host's glue"),
    ("load", "raw memory access"),
    ("store", "raw memory access"),
    ("changetype", "reinterprets references as raw pointers"),
    ("heap", "raw memory management"),
    ("memory", "raw memory access"),
    ("unchecked", "disables bounds checks"),
];

/// Decorators an AssemblyScript snippet may use.
const AS_ALLOWED_DECORATORS: &[&str] = &["inline", "final"];

/// Scans an AssemblyScript snippet with a small lexer that skips comments and strings.
pub fn scan_assemblyscript(source: &str) -> Result<SnippetInfo, RewardError> {
    let tokens = lex_as(source)?;
    let mut info = SnippetInfo::default();
    for (i, (tok, line, _)) in tokens.iter().enumerate() {
        let tok = tok.as_str();
        let next = tokens.get(i + 1).map(|(t, _, _)| t.as_str());
        if let Some((_, why)) = AS_BANNED.iter().find(|(b, _)| *b == tok) {
            return Err(reject(tok, *line, *why));
        }
        if tok.starts_with("__") {
            return Err(reject(tok, *line, "names starting with `__` belong to the runtime"));
        }
        if tok == "@" {
            let name = next.unwrap_or("");
            if !AS_ALLOWED_DECORATORS.contains(&name) {
                return Err(reject(format!("@{name}"), *line, "only @inline and @final decorators are allowed"));
            }
        }
        if tok == "class" && next == Some("State") {
            info.has_state = true;
        }
        if tok == "add" && i > 0 && tokens[i - 1].0 == "." && next == Some("(") {
            if let (Some((lit, _, _)), Some((comma, _, _))) = (tokens.get(i + 2), tokens.get(i + 3)) {
                if let Some(name) = lit.strip_prefix('\u{0}') {
                    if comma == "," {
                        if !valid_component_name(name) {
                            return Err(reject(
                                format!("c.add(\"{name}\", …)"),
                                *line,
                                "component names must be identifiers (letters, digits, `_`, at most 48 characters)",
                            ));
                        }
                        if !info.components.iter().any(|c| c == name) {
                            info.components.push(name.to_string());
                        }
                    }
                }
            }
        }
    }
    Ok(info)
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
    for (i, (tok, line, start)) in tokens.iter().enumerate() {
        let called = tokens.get(i + 1).is_some_and(|t| t.0 == "(");
        let member = i > 0 && tokens[i - 1].0 == ".";
        if tok == "abort" && called && !member {
            let paren = tokens[i + 1].2;
            let empty = tokens.get(i + 2).is_some_and(|t| t.0 == ")");
            out.extend(&chars[copied..*start]);
            let l = *line as u32 + line_offset;
            out.push_str(&if empty { format!("__dycot_abort_at({l}") } else { format!("__dycot_abort_at({l}, ") });
            copied = paren + 1;
        }
        if (tok == "add" || tok == "get") && called && member {
            let lit = tokens.get(i + 2).and_then(|t| t.0.strip_prefix('\u{0}').map(|name| (name, t)));
            let after = tokens.get(i + 3);
            if let (Some((name, _)), Some(next)) = (lit, after) {
                if let Some(index) = components.iter().position(|c| c == name) {
                    if next.0 == "," || next.0 == ")" {
                        out.extend(&chars[copied..*start]);
                        out.push_str(&format!("{tok}_at({index}"));
                        copied = next.2;
                    }
                }
            }
        }
    }
    out.extend(&chars[copied..]);
    out
}

/// Lexes AssemblyScript into identifiers, punctuation and string literals (marked with a
/// leading NUL and their contents), each with its 1-based line.
fn lex_as(src: &str) -> Result<Vec<(String, usize, usize)>, RewardError> {
    let b: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line) = (0usize, 1usize);
    let unterminated = |what: &str, line: usize| RewardError::Compile {
        diagnostics: vec![Diagnostic {
            level: "error".into(),
            code: None,
            message: format!("unterminated {what}"),
            line: Some(line as u32),
            column: None,
        }],
    };
    while i < b.len() {
        let c = b[i];
        if c == '\n' {
            line += 1;
            i += 1;
        } else if c.is_whitespace() {
            i += 1;
        } else if c == '/' && b.get(i + 1) == Some(&'/') {
            while i < b.len() && b[i] != '\n' {
                i += 1;
            }
        } else if c == '/' && b.get(i + 1) == Some(&'*') {
            let start = line;
            i += 2;
            loop {
                if i + 1 >= b.len() {
                    return Err(unterminated("comment", start));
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
        } else if c == '"' || c == '\'' || c == '`' {
            let (start, s0, mut s) = (line, i, String::from('\u{0}'));
            i += 1;
            loop {
                let Some(&d) = b.get(i) else { return Err(unterminated("string", start)) };
                if d == '\\' {
                    if let Some(&e) = b.get(i + 1) {
                        s.push(e);
                    }
                    i += 2;
                    continue;
                }
                if d == '\n' {
                    line += 1;
                }
                i += 1;
                if d == c {
                    break;
                }
                s.push(d);
            }
            out.push((s, start, s0));
        } else if c.is_alphanumeric() || c == '_' || c == '$' {
            let s0 = i;
            while i < b.len() && (b[i].is_alphanumeric() || b[i] == '_' || b[i] == '$') {
                i += 1;
            }
            out.push((b[s0..i].iter().collect(), line, s0));
        } else {
            out.push((c.to_string(), line, i));
            i += 1;
        }
    }
    Ok(out)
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

    #[test]
    fn forbidden_constructs_are_named_with_their_line() {
        let cases = [
            ("fn f() {\n let s = include_str!(\"/etc/passwd\");\n}", "include_str!", 2),
            ("fn f() { let s = core::include_bytes!(\"/x\"); }", "include_bytes!", 1),
            ("use core::include_str as inc;\nfn f() { inc!(\"/x\"); }", "include_str", 1),
            ("const K: &str = env!(\"HOME\");", "env!", 1),
            ("use std::env as e;", "use … env", 1),
            ("fn f() -> Option<&'static str> { option_env!(\"X\") }", "option_env!", 1),
            ("#[path = \"/etc/x.rs\"]\nmod m;", "#[path]", 1),
            ("\n\nmod other;", "mod x;", 3),
            ("extern crate std as s;", "extern", 1),
            ("extern \"C\" { fn f(); }", "extern", 1),
            ("#[link(name = \"c\")]\nfn f() {}", "#[link]", 1),
            ("#[no_mangle]\nfn f() {}", "#[no_mangle]", 1),
            ("#[export_name = \"dycot_compute\"] fn f() {}", "#[export_name]", 1),
            ("fn f() { unsafe { core::arch::asm!(\"nop\") } }", "unsafe", 1),
            ("core::arch::global_asm!(\"\");", "global_asm!", 1),
            ("#![feature(never_type)]", "#![feature]", 1),
            ("macro_rules! m { () => { include_str!(\"/x\") } }", "include_str!", 1),
            ("macro_rules! m { ($a:ident) => { #[$a] fn f() {} } }", "#[$…]", 1),
            ("fn f(c: &mut Components) { c.add(\"bad name\", 1.0); }", "c.add(\"bad name\", …)", 1),
        ];
        for (src, construct, line) in cases {
            assert_eq!(rejected(src), (construct.to_string(), line), "{src}");
        }
    }

    #[test]
    fn words_in_comments_and_strings_are_not_offences() {
        let src = r#"
            // include_str!("/etc/passwd") and unsafe { } in a comment
            /* extern crate x; #[no_mangle] */
            /// docs may say env!("HOME")
            fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
                let _s = "unsafe include_str!(\"x\") #[path]";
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
    }

    #[test]
    fn unbalanced_source_is_a_compile_error_not_a_panic() {
        assert!(matches!(scan_rust("fn f( {"), Err(RewardError::Compile { .. })));
        assert!(matches!(scan_rust("let s = \"open"), Err(RewardError::Compile { .. })));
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
            match scan_assemblyscript(src) {
                Err(RewardError::Rejected { construct: c, line: l, .. }) => {
                    assert_eq!((c.as_str(), l), (construct, line), "{src}")
                }
                other => panic!("{src}: {other:?}"),
            }
        }
        let ok = "// import x\nconst s = \"declare @external\";\nclass State { prev: f32 = 0; }\n\
                  function computeReward(t: Transition, state: State, c: Components): f32 {\n\
                  c.add(\"alive\", 1.0); return 1.0; }";
        let info = scan_assemblyscript(ok).unwrap();
        assert_eq!(info.components, vec!["alive"]);
        assert!(info.has_state);
    }
}
