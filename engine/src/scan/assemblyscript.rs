//! The AssemblyScript scan: a small lexer of its own (AssemblyScript has no Rust tokenizer),
//! top-level statement checks, and the rewriting of `c.add` calls to indexed ones.

use super::*;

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
    "i8", "i16", "i32", "i64", "isize", "u8", "u16", "u32", "u64", "usize", "bool", "f32", "f64", "v128", "i8x16",
    "i16x8", "i32x4", "i64x2", "f32x4", "f64x2",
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

/// The prelude's classes that are views of the input or output record (`@unmanaged`, made by
/// the glue with `changetype`): `new` of one would be a view of nothing.
const AS_VIEWS: &[&str] = &["Obs", "Action", "Transition", "Components"];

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
            if let Some(ns) =
                receiver.filter(|r| r.kind == AsKind::Word && AS_TYPE_NAMESPACES.contains(&r.text.as_str()))
            {
                if ns.text == "v128" || tok.starts_with("load") || tok.starts_with("store") || tok.starts_with("atomic")
                {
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
        if let Some(view) = next.filter(|n| tok == "new" && AS_VIEWS.contains(&n.text.as_str())) {
            return Err(reject(
                format!("new {}", view.text),
                line,
                "the prelude's views of the record are made by the host's glue; use the ones passed in (`t`, `t.obs`, `t.next`, `t.action`, `c`)",
            ));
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
        if after_comma
            && cur.kind == AsKind::Word
            && top.get(k + 1).is_none_or(|n| n.is("=") || n.is(":") || n.is(",") || n.is(";"))
        {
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
/// `.get_at(INDEX`, so no string comparison runs per transition; `Mathf.exp(`, `Mathf.expm1(`
/// and `Mathf.tanh(` become the prelude's inline `__guest_expf(` etc.
/// (`guest-sdk/assemblyscript/math.ts`). A top-level `function compute_reward` gets `@inline`
/// (unless it has it), so the glue's loop runs the reward without a call per transition:
/// binaryen inlines a single-caller function only below a size most rewards exceed.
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
        if t.text == "function" && t.depth == 0 && tokens.get(i + 1).is_some_and(|n| n.is("compute_reward")) {
            let decorated = i >= 2 && tokens[i - 2].is("@") && tokens[i - 1].is("inline");
            if !decorated {
                out.extend(&chars[copied..t.start]);
                out.push_str("@inline ");
                copied = t.start;
            }
        }
        if t.text == "abort" && called && !member {
            let paren = tokens[i + 1].start;
            let empty = tokens.get(i + 2).is_some_and(|n| n.is(")"));
            out.extend(&chars[copied..t.start]);
            let l = t.line as u32 + line_offset;
            out.push_str(&if empty { format!("__dycot_abort_at({l}") } else { format!("__dycot_abort_at({l}, ") });
            copied = paren + 1;
        }
        if t.text == "Mathf" && !member && tokens.get(i + 1).is_some_and(|n| n.is(".")) {
            let (Some(f), Some(paren)) = (tokens.get(i + 2), tokens.get(i + 3)) else { continue };
            if f.kind == AsKind::Word && matches!(f.text.as_str(), "exp" | "expm1" | "tanh") && paren.is("(") {
                out.extend(&chars[copied..t.start]);
                out.push_str(&format!("__guest_{}f", f.text));
                copied = paren.start;
            }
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
                Some((_, opened)) => {
                    return Err(lex_error(format!("`{c}` does not close the bracket opened on line {opened}"), line))
                }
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
    const KEYWORDS: &[&str] = &[
        "return",
        "typeof",
        "case",
        "do",
        "else",
        "in",
        "instanceof",
        "new",
        "delete",
        "void",
        "throw",
        "yield",
        "await",
        "of",
    ];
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
