//! The Rust scan: tokens from `proc-macro2`, walked without recursion; and the routing of
//! `exp`/`tanh`/`min`/`max` calls to the prelude's guest math.

use super::*;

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
fn check_rust_token(
    tokens: &[TokenTree],
    i: usize,
    info: &mut SnippetInfo,
    in_use: &mut bool,
) -> Result<(), RewardError> {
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
                "macro" if *ident == "macro" && matches!(next, Some(TokenTree::Ident(_))) => {
                    return Err(reject("macro", line, MACRO_WHY))
                }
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
        _ if inner => {
            Err(reject(shown(name.as_deref().unwrap_or("…")), line, "crate-level attributes belong to the host"))
        }
        Some(n) if ALLOWED_ATTRIBUTES.contains(&n.as_str()) => Ok(()),
        Some(n) => Err(reject(
            shown(&n),
            line,
            format!("only these attributes are allowed: {}", ALLOWED_ATTRIBUTES.join(", ")),
        )),
        None if is_punct(first.as_ref(), '$') => {
            Err(reject("#[$…]", line, "attributes built by macros are not allowed"))
        }
        None => Err(reject(
            shown("…"),
            line,
            format!("only these attributes are allowed: {}", ALLOWED_ATTRIBUTES.join(", ")),
        )),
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
const ROUTED_METHODS: &[(&str, bool)] =
    &[("exp_m1", false), ("tanh", false), ("exp", false), ("min", true), ("max", true)];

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
