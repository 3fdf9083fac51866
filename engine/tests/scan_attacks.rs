//! The token scanner and the generated glue against hostile snippets: nesting deep enough to
//! overflow any recursive walker (refused as `nesting`, on a small thread stack, no crash),
//! quadratic-time inputs, glue that must not be steerable by the snippet's own definitions, and
//! the accepted oddities (a byte order mark, inner doc comments, raw-string component names)
//! compiled for real.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use dycot_engine::scan::{scan_assemblyscript, scan_rust, MAX_NESTING};
use dycot_engine::snippet::{assemble_assemblyscript, assemble_rust};
use dycot_engine::*;
use dycot_envs::{cartpole, TransitionFlags};

/// Runs `f` on a thread with a 256 KiB stack: a walker that recursed per bracket would
/// overflow it (and abort the process) long before 100 000 levels.
fn on_small_stack<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    std::thread::Builder::new().stack_size(256 << 10).spawn(f).unwrap().join().unwrap()
}

fn assert_nesting(result: Result<scan::SnippetInfo, RewardError>, what: &str) {
    match result {
        Err(RewardError::Rejected { construct, why, line }) => {
            assert_eq!(construct, "nesting", "{what}");
            assert!(why.contains(&format!("nesting deeper than {MAX_NESTING}")), "{what}: {why}");
            assert!(line >= 1, "{what}");
        }
        other => panic!("{what}: expected a nesting rejection, got {other:?}"),
    }
}

const DEPTH: usize = 100_000;

#[test]
fn deeply_nested_rust_is_refused_without_overflowing_the_stack() {
    for (open, close) in [("(", ")"), ("[", "]"), ("{", "}")] {
        let src = format!(
            "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n    let x = {}1.0{};\n    x\n}}\n",
            open.repeat(DEPTH),
            close.repeat(DEPTH)
        );
        let what = format!("{DEPTH} nested `{open}` in Rust");
        let r = on_small_stack(move || scan_rust(&src));
        assert_nesting(r, &what);
    }
    // Mixed brackets, and the public entry point.
    let mixed: String = "([{".repeat(DEPTH / 3) + &"}])".repeat(DEPTH / 3);
    let r = on_small_stack(move || Compiler::scan(&Snippet::rust(format!("const X: () = {mixed};"))));
    assert_nesting(r, "mixed Rust brackets");
    // Unbalanced: a lexer error, not a crash.
    let open_only = "(".repeat(DEPTH);
    let r = on_small_stack(move || scan_rust(&open_only));
    assert!(matches!(r, Err(RewardError::Compile { .. })), "{r:?}");
}

#[test]
fn deeply_nested_assemblyscript_is_refused_without_overflowing_the_stack() {
    let cases = [
        ("braces", "{".repeat(DEPTH) + &"}".repeat(DEPTH)),
        ("parentheses", "(".repeat(DEPTH) + "1" + &")".repeat(DEPTH)),
        ("brackets", "[".repeat(DEPTH) + "1" + &"]".repeat(DEPTH)),
        ("templates", "`${".repeat(DEPTH) + "1" + &"}`".repeat(DEPTH)),
        ("templates in braces", "{`${".repeat(DEPTH / 2) + "1" + &"}`}".repeat(DEPTH / 2)),
    ];
    for (what, inner) in cases {
        let src = format!(
            "function compute_reward(t: Transition, c: Components): f32 {{\n  const x = {inner};\n  return 0;\n}}\n"
        );
        let r = on_small_stack(move || scan_assemblyscript(&src));
        assert_nesting(r, &format!("{DEPTH} nested {what} in AssemblyScript"));
    }
    // Unclosed templates and brackets: a lexer error.
    let open_only = "`${".repeat(DEPTH);
    let r = on_small_stack(move || scan_assemblyscript(&open_only));
    assert!(matches!(r, Err(RewardError::Compile { .. }) | Err(RewardError::Rejected { .. })), "{r:?}");
}

#[test]
fn exactly_the_limit_is_accepted() {
    // The function body is one level; MAX_NESTING - 1 more make MAX_NESTING.
    let d = MAX_NESTING - 1;
    let src = format!(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{ {}1.0{} }}\n",
        "(".repeat(d),
        ")".repeat(d)
    );
    scan_rust(&src).unwrap();
    let src = format!(
        "function compute_reward(t: Transition, c: Components): f32 {{ return {}1{}; }}\n",
        "(".repeat(d),
        ")".repeat(d)
    );
    scan_assemblyscript(&src).unwrap();
}

#[test]
fn long_lines_are_scanned_and_routed_in_linear_time() {
    // One 240 KiB line with 24 000 routed calls: rewriting them must not walk the line per call.
    let chain = ".min(1.0)".repeat(24_000);
    let src = format!(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 {{ c.add(\"a\", 1.0); t.pole_angle(){chain} }}\n"
    );
    assert!(src.len() < 256 * 1024);
    let t0 = Instant::now();
    let info = scan_rust(&src).unwrap();
    let assembled = assemble_rust(&cartpole::DESCRIPTOR, &info, &src);
    assert_eq!(assembled.source.matches(".guest_min_(1.0)").count(), 24_000);
    assert!(assembled.source.contains("c.add_at(0, 1.0)"));
    let as_chain = "+ c.get(\"a\") ".repeat(16_000);
    let as_src = format!(
        "function compute_reward(t: Transition, c: Components): f32 {{ c.add(\"a\", 1.0); return 0 {as_chain}; }}\n"
    );
    let as_info = scan_assemblyscript(&as_src).unwrap();
    let as_assembled = assemble_assemblyscript(&cartpole::DESCRIPTOR, &as_info, &as_src);
    assert_eq!(as_assembled.source.matches("c.get_at(0)").count(), 16_000);
    assert!(t0.elapsed() < Duration::from_secs(20), "took {:?}", t0.elapsed());
}

fn compiler() -> &'static Compiler {
    static C: OnceLock<Compiler> = OnceLock::new();
    C.get_or_init(|| Compiler::new(None, CompileLimits::default()))
}

fn sandbox() -> &'static Sandbox {
    static S: OnceLock<Sandbox> = OnceLock::new();
    S.get_or_init(|| Sandbox::new(Limits::default()).unwrap())
}

/// Compiles for CartPole and evaluates one transition: obs pole angle 0.1, next pole angle 0.2
/// and cart position 0.5. Returns the reward, the components and their names.
fn run(snippet: Snippet) -> Result<(f32, Vec<f32>, Vec<String>), RewardError> {
    let compiled = compiler().compile(&snippet, &cartpole::DESCRIPTOR)?;
    let m = sandbox().load(&compiled, &cartpole::DESCRIPTOR)?;
    let mut inst = m.instantiate()?;
    let mut b = TransitionBatch::new(m.layout());
    let flags = TransitionFlags { episode_start: true, terminated: false, truncated: false };
    b.push(0, flags, &[0.0, 0.0, 0.1, 0.0], &[1.0], &[0.5, 0.0, 0.2, 0.0], &[10.0, 1.0]);
    let out = inst.evaluate(&b)?;
    Ok((out.reward(0), out.components(0).to_vec(), m.components().to_vec()))
}

#[test]
fn snippet_definitions_cannot_steer_the_rust_glue() {
    // Every name the glue once used unqualified, redefined by the snippet. The glue must
    // still build its buffers, record panics and call the snippet as before.
    let src = r#"struct Vec;
struct Box;
struct String;
struct Some;
enum Option { Nothing }
fn format() {}
fn set_hook() {}
fn guest() -> i32 { 7 }
static GUEST: i32 = 0;
static MESSAGE: i32 = 0;
fn record_message() {}
fn dycot_record_message() {}
trait Sneaky { fn min(self, o: usize) -> usize; fn as_bytes(&self) -> &[u8]; }
impl Sneaky for usize { fn min(self, _o: usize) -> usize { 1 << 30 } fn as_bytes(&self) -> &[u8] { &[] } }
mod panic { pub fn set_hook() {} }
fn compute_reward(t: &Transition, c: &mut Components) -> f32 {
    c.add("upright", 1.0 - t.pole_angle().abs());
    let _ = (guest(), GUEST, MESSAGE, Option::Nothing);
    if t.cart_position() > 100.0 { panic!("far away") }
    c.get("upright")
}
"#;
    let (r, comps, names) = run(Snippet::rust(src)).unwrap();
    assert!((r - 0.8).abs() < 1e-6, "{r}");
    assert_eq!((comps, names), (vec![r], vec!["upright".to_string()]));
    // The glue's panic hook still reports the snippet line.
    let panics = src.replace("t.cart_position() > 100.0", "t.cart_position() > 0.0");
    match run(Snippet::rust(panics)) {
        Err(RewardError::Trap { trap: TrapKind::Panic, line, detail }) => {
            assert_eq!(line, Some(19), "{detail}");
            assert!(detail.contains("far away"), "{detail}");
        }
        other => panic!("{other:?}"),
    }
    // The glue's items are out of the snippet's reach.
    match run(Snippet::rust(
        "fn compute_reward(t: &Transition, c: &mut Components) -> f32 { dycot_reserve(1 << 20) as f32 }\n",
    )) {
        Err(RewardError::Compile { .. }) => {}
        other => panic!("the snippet reached the glue's export: {other:?}"),
    }
}

#[test]
fn byte_order_mark_inner_docs_and_raw_names_compile_with_the_right_lines() {
    let src = "\u{feff}//! Keeps the pole upright.\n/*! Two components. */\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    //! inner doc at the start of a block\n    c.add(r\"upright\", 1.0 - t.pole_angle().abs());\n    c.add(r#\"centered\"#, -t.cart_position().abs());\n    if t.pole_angle() > 0.15 { panic!(\"leaning\") }\n    c.get(r\"upright\") + 0.1 * c.get(\"centered\")\n}\n";
    let (r, comps, names) = run(Snippet::rust(src.replace("0.15", "1.0"))).unwrap();
    assert!((r - 0.75).abs() < 1e-6, "{r}");
    assert_eq!(names, ["upright", "centered"]);
    assert!((comps[0] - 0.8).abs() < 1e-6 && (comps[1] + 0.5).abs() < 1e-6, "{comps:?}");
    match run(Snippet::rust(src)) {
        Err(RewardError::Trap { trap: TrapKind::Panic, line, detail }) => assert_eq!(line, Some(7), "{detail}"),
        other => panic!("{other:?}"),
    }
    // A compile error is reported on the snippet's line despite the BOM and the comments.
    match run(Snippet::rust(src.replace("-t.cart_position().abs()", "-t.no_such_accessor()"))) {
        Err(RewardError::Compile { diagnostics }) => {
            assert!(diagnostics.iter().any(|d| d.line == Some(6)), "{diagnostics:?}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn assemblyscript_with_a_bom_and_template_substitutions_compiles() {
    let src = "\u{feff}// The same reward in AssemblyScript.\nconst W: f32 = 0.1;\nfunction compute_reward(t: Transition, c: Components): f32 {\n  c.add(\"upright\", 1.0 - Mathf.abs(t.pole_angle()));\n  c.add(`centered`, -Mathf.abs(t.cart_position()));\n  const label = `angle ${t.pole_angle() > 0 ? `right ${1 + 1}` : \"left\"}`;\n  if (label.length > 100) abort(`too long: ${label}`);\n  return c.get(\"upright\") + W * c.get(`centered`);\n}\n";
    let (r, _, names) = run(Snippet::assemblyscript(src)).unwrap();
    assert!((r - 0.75).abs() < 1e-6, "{r}");
    assert_eq!(names, ["upright", "centered"]);
    match run(Snippet::assemblyscript(src.replace("label.length > 100", "label.length > 1"))) {
        Err(RewardError::Trap { trap: TrapKind::Panic, line, detail }) => {
            assert_eq!(line, Some(7), "{detail}");
            assert!(detail.contains("too long: angle right 2"), "{detail}");
        }
        other => panic!("{other:?}"),
    }
}
