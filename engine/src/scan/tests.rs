//! The scanner's unit tests: rejections with lines, component extraction, limits.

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
    let src =
        "\u{feff}fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"a\", 1.0);\n    1.0\n}\n";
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
    let as_nested =
        |depth: usize| format!("function f(): i32 {{ return {}1{}; }}", "(".repeat(depth), ")".repeat(depth));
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
    for src in [
        "function f(): void { (",
        "function f(): void { ) }",
        "const s = `a${ 1 `;",
        "const s = `a${ `b${ 1 }` ;",
        "(]",
    ] {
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
        ("new Obs()", "new Obs"),
        ("new Components()", "new Components"),
    ];
    for (expr, construct) in cases {
        let src = format!(
            "function compute_reward(t: Transition, c: Components): f32 {{\n  const x = {expr};\n  return 0;\n}}\n"
        );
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
    // The reward function is inlined into the glue's loop, once; other functions are not.
    let src = "function helper(): f32 { return 1; }\nfunction compute_reward(t: Transition, c: Components): f32 { return helper(); }";
    assert_eq!(
        as_rewrite_calls(src, 0, &[]),
        "function helper(): f32 { return 1; }\n@inline function compute_reward(t: Transition, c: Components): f32 { return helper(); }"
    );
    let src = "@inline function compute_reward(t: Transition, c: Components): f32 { return 0; }";
    assert_eq!(as_rewrite_calls(src, 0, &[]), src);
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
    let after_separator =
        "function compute_reward(t: Transition, c: Components): f32 {\n  // note\u{2028}return load<f32>(0);\n}\n";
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
    scan_assemblyscript(include_str!("../../../examples/rewards/cartpole_upright.ts")).unwrap();
}
