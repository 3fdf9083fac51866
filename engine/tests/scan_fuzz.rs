//! Random token soups into both scanners: identifiers, keywords (banned ones too),
//! punctuation, unbalanced brackets, string, char, raw and template literals (complete and
//! cut off), comments, a byte order mark, and arbitrary Unicode, up to the 256 KiB snippet
//! limit. Whatever comes in, a scan returns `Ok` or `Err` and never panics, and a snippet it
//! accepts is assembled without panicking.

use dycot_engine::scan::{scan_assemblyscript, scan_rust};
use dycot_engine::snippet::{assemble_assemblyscript, assemble_rust};
use dycot_envs::cartpole;
use proptest::prelude::*;

const LIMIT: usize = 256 * 1024;

const WORDS: &[&str] = &[
    "fn",
    "let",
    "mut",
    "const",
    "static",
    "struct",
    "enum",
    "type",
    "impl",
    "trait",
    "mod",
    "use",
    "pub",
    "crate",
    "self",
    "super",
    "if",
    "else",
    "for",
    "while",
    "loop",
    "match",
    "return",
    "as",
    "in",
    "unsafe",
    "extern",
    "macro_rules",
    "macro",
    "include_str",
    "include",
    "env",
    "option_env",
    "asm",
    "State",
    "Transition",
    "Components",
    "compute_reward",
    "c",
    "t",
    "add",
    "get",
    "min",
    "max",
    "exp",
    "tanh",
    "exp_m1",
    "path",
    "doc",
    "derive",
    "inline",
    "function",
    "class",
    "let",
    "var",
    "namespace",
    "interface",
    "abstract",
    "import",
    "export",
    "declare",
    "load",
    "store",
    "memory",
    "heap",
    "i32",
    "v128",
    "load8_u",
    "atomic",
    "call_indirect",
    "abort",
    "__dycot_glue",
    "decodeUnsafe",
    "r#include_str",
    "r#macro_rules",
    "r#env",
    "String",
    "Array",
    "f32",
    "usize",
    "0",
    "1.0",
    "0x1f",
    "1e-3",
    "2_000",
];

const PUNCT: &[&str] = &[
    "(", ")", "[", "]", "{", "}", "<", ">", ".", ",", ";", ":", "::", "=", "==", "!=", "!", "#", "#!", "#[", "#![",
    "@", "$", "${", "`", "?", "+", "++", "-", "--", "*", "/", "%", "&", "|", "^", "=>", "->", "'", "\"", "r#\"", "\"#",
    "//", "//!", "///", "/*", "/*!", "*/", "\\", "\u{feff}", "\r", "\r\n", "\t", "\u{200e}", "é", "∑", "🦀",
];

fn fragment() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => prop::sample::select(WORDS).prop_map(str::to_string),
        4 => prop::sample::select(PUNCT).prop_map(str::to_string),
        2 => "[a-zA-Z_][a-zA-Z0-9_]{0,10}",
        1 => any::<char>().prop_map(|c| c.to_string()),
        1 => "\"[^\"\\\\]{0,12}\"",
        1 => "'[a-z\\\\]'",
        1 => "r#*\"[^\"]{0,8}\"#*",
        1 => "`[^`$\\\\]{0,8}(\\$\\{[a-z0-9 +]{0,6}\\}[^`$\\\\]{0,4}){0,2}`",
        1 => "//[^\n]{0,20}\n",
        1 => "/\\*[^*]{0,20}\\*/",
        1 => "c\\.add\\((r#?)?\"[a-z_ ]{0,8}\"#?, 1\\.0\\);",
        1 => " {1,4}",
        1 => "\n{1,3}",
    ]
}

/// A soup of fragments, repeated to reach sizes up to the limit, cut at a char boundary.
fn soup() -> impl Strategy<Value = String> {
    (
        prop::collection::vec(fragment(), 0..200),
        prop::collection::vec(prop::sample::select(&[" ", "", "\n"][..]), 1..8),
        1usize..1500,
    )
        .prop_map(|(frags, seps, repeat)| {
            let mut one = String::new();
            for (i, f) in frags.iter().enumerate() {
                one.push_str(f);
                one.push_str(seps[i % seps.len()]);
            }
            let mut s = String::new();
            for _ in 0..repeat {
                if s.len() + one.len() > LIMIT || one.is_empty() {
                    break;
                }
                s.push_str(&one);
            }
            s
        })
}

/// Words and punctuation neither scanner refuses on their own.
const BENIGN: &[&str] = &[
    "fn",
    "let",
    "mut",
    "const",
    "struct",
    "enum",
    "impl",
    "trait",
    "pub",
    "if",
    "else",
    "for",
    "while",
    "loop",
    "match",
    "return",
    "as",
    "in",
    "State",
    "Transition",
    "Components",
    "compute_reward",
    "c",
    "t",
    "x",
    "add",
    "get",
    "min",
    "max",
    "exp",
    "tanh",
    "abs",
    "f32",
    "usize",
    "i32",
    "0",
    "1.0",
    "2_000",
    "function",
    "class",
    "var",
    "new",
    "this",
    "true",
    "null",
    ".",
    ",",
    ";",
    ":",
    "::",
    "=",
    "==",
    "!=",
    "!",
    "?",
    "+",
    "-",
    "*",
    "%",
    "&",
    "|",
    "^",
    "=>",
    "->",
    "<",
    ">",
    "\n",
];

/// What either scanner refuses (or must look at twice).
const HOSTILE: &[&str] = &[
    "include_str!(\"/etc/passwd\")",
    "r#include_str",
    "unsafe",
    "extern",
    "macro_rules!",
    "macro m",
    "env!",
    "::core::env!",
    "option_env",
    "asm",
    "#[path = \"x\"]",
    "#![doc = \"x\"]",
    "//! inner\n",
    "mod m;",
    "__dycot_glue",
    "load",
    "store",
    "memory",
    "heap",
    "i32.load8_u",
    "v128.any_true",
    "atomic",
    "call_indirect",
    "decodeUnsafe",
    "import",
    "export",
    "declare",
    "@external",
    "@inline",
    "/",
    "#",
    "`${ load }`",
    "\u{feff}",
    "c.add(\"two words\", 1.0);",
];

/// Tokens that lex on their own (complete literals and comments of the language), rarely one
/// that is refused, so that many scans run to the end.
fn atom(rust: bool) -> BoxedStrategy<String> {
    let literal = if rust {
        prop_oneof!["r\"[a-z_]{0,8}\"", "r#\"[a-z_\"]{0,8}\"#", "'[a-z]'", "b\"[a-z]{0,4}\""].boxed()
    } else {
        prop_oneof!["`[a-z ]{0,6}`", "`[a-z ]{0,4}\\$\\{ t \\}[a-z ]{0,4}`", "'[a-z ]{0,4}'"].boxed()
    };
    prop_oneof![
        90 => prop::sample::select(BENIGN).prop_map(str::to_string),
        2 => "\"[a-z_ ]{0,8}\"",
        3 => literal,
        1 => "//[a-z !]{0,12}\n",
        1 => "/\\*[a-z ]{0,12}\\*/",
        2 => "c\\.add\\(\"[a-z_]{1,8}\", 1\\.0\\);",
        1 => prop::sample::select(HOSTILE).prop_map(str::to_string),
    ]
    .boxed()
}

/// Balanced brackets around atoms, with random depth (sometimes past the nesting limit), so
/// scans get past the lexer into the token checks; repeated towards the size limit.
fn balanced(rust: bool) -> impl Strategy<Value = String> {
    (prop::collection::vec((atom(rust), 0u8..10), 0..400), 1usize..300).prop_map(|(steps, repeat)| {
        let mut one = String::new();
        let mut open: Vec<char> = Vec::new();
        for (atom, action) in steps {
            match action {
                0 => {
                    let (o, c) = [('(', ')'), ('[', ']'), ('{', '}')][atom.len() % 3];
                    one.push(o);
                    open.push(c);
                }
                1 => {
                    if let Some(c) = open.pop() {
                        one.push(c);
                    }
                }
                _ => {
                    one.push_str(&atom);
                    one.push(' ');
                }
            }
        }
        while let Some(c) = open.pop() {
            one.push(c);
        }
        let mut s = String::new();
        while repeat > 0 && s.len() + one.len() <= LIMIT && !one.is_empty() && s.len() < repeat * one.len() {
            s.push_str(&one);
        }
        s
    })
}

/// A soup, sometimes wrapped as the body of a reward function so scans get further in.
fn snippet(rust: bool) -> impl Strategy<Value = String> {
    (prop_oneof![1 => soup(), 3 => balanced(rust)], any::<bool>()).prop_map(move |(s, wrap)| {
        if !wrap {
            s
        } else if rust {
            format!("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n{s}\n}}\n")
        } else {
            format!("function compute_reward(t: Transition, c: Components): f32 {{\n{s}\n}}\n")
        }
    })
}

fn config() -> ProptestConfig {
    ProptestConfig { cases: 64, failure_persistence: None, max_shrink_iters: 256, ..ProptestConfig::default() }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn rust_scan_never_panics(src in snippet(true)) {
        if let Ok(info) = scan_rust(&src) {
            let _ = assemble_rust(&cartpole::DESCRIPTOR, &info, &src);
        }
    }

    #[test]
    fn assemblyscript_scan_never_panics(src in snippet(false)) {
        if let Ok(info) = scan_assemblyscript(&src) {
            let _ = assemble_assemblyscript(&cartpole::DESCRIPTOR, &info, &src);
        }
    }
}

/// A few hand-made soups at the size limit, so the largest inputs are always covered.
#[test]
fn soups_at_the_size_limit() {
    for unit in [
        "((( [[ {{ ",
        "`${ `${ \"",
        "r#\"#\" /* /* */ '",
        "c.add(r\"x\", 1.0); #![doc = \"\"] //! d\n",
        "\u{feff}é∑🦀 $ @ # !",
    ] {
        let s: String = unit.repeat(LIMIT / unit.len());
        let _ = scan_rust(&s);
        let _ = scan_assemblyscript(&s);
    }
}
