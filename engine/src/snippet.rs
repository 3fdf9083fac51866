//! Snippets and their assembly into complete guest programs.
//!
//! A snippet is only the reward function (plus helpers and an optional per-env `State`).
//! The host wraps it in a prelude generated from the env's descriptor (the typed accessors)
//! and glue that implements the ABI exports, and remembers where the snippet starts so that
//! compiler diagnostics and panic locations map back to the snippet's own lines.

use dycot_interface::{ActionSpace, EnvDescriptor, Field};

use crate::abi::{Layout, ABI_VERSION, HEADER_WORDS, MESSAGE_CAPACITY};
use crate::scan::SnippetInfo;

/// The language a snippet is written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lang {
    /// Rust, compiled by rustc for `wasm32-unknown-unknown`.
    #[default]
    #[serde(alias = "rs")]
    Rust,
    /// AssemblyScript, compiled by `asc`.
    #[serde(alias = "as", alias = "ts")]
    AssemblyScript,
}

impl Lang {
    /// Picks the language from a file extension (`rs`, `ts`, `as`).
    pub fn from_extension(ext: &str) -> Option<Lang> {
        match ext {
            "rs" => Some(Lang::Rust),
            "ts" | "as" => Some(Lang::AssemblyScript),
            _ => None,
        }
    }

    /// Parses `rust` / `as` / `assemblyscript`.
    pub fn parse(s: &str) -> Option<Lang> {
        match s {
            "rust" | "rs" => Some(Lang::Rust),
            "as" | "assemblyscript" | "ts" => Some(Lang::AssemblyScript),
            _ => None,
        }
    }

    /// The file extension snippets in this language are saved with (`rs`, `ts`).
    pub fn extension(self) -> &'static str {
        match self {
            Lang::Rust => "rs",
            Lang::AssemblyScript => "ts",
        }
    }

    /// Stable lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Lang::Rust => "rust",
            Lang::AssemblyScript => "assemblyscript",
        }
    }
}

/// Untrusted reward source in one language.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Snippet {
    /// Language of `source`.
    pub lang: Lang,
    /// The code as the LLM wrote it.
    pub source: String,
}

impl Snippet {
    /// A Rust snippet.
    pub fn rust(source: impl Into<String>) -> Self {
        Snippet { lang: Lang::Rust, source: source.into() }
    }

    /// An AssemblyScript snippet.
    pub fn assemblyscript(source: impl Into<String>) -> Self {
        Snippet { lang: Lang::AssemblyScript, source: source.into() }
    }
}

/// Maps lines of an assembled program back to the snippet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LineMap {
    /// 1-based line of the assembled file where the snippet's line 1 sits.
    pub first_line: u32,
    /// Number of lines in the snippet.
    pub lines: u32,
}

impl LineMap {
    /// The snippet line for an assembled-file line, or `None` when it is generated code.
    pub fn to_snippet(&self, assembled_line: u32) -> Option<u32> {
        (assembled_line >= self.first_line && assembled_line < self.first_line + self.lines)
            .then(|| assembled_line - self.first_line + 1)
    }
}

/// A complete guest program ready for the compiler.
#[derive(Debug, Clone)]
pub struct Assembled {
    /// Full source text.
    pub source: String,
    /// Where the snippet sits in it.
    pub line_map: LineMap,
}

/// The field's doc as generated code carries it in a comment: line breaks, other control
/// characters and `*/` cannot end the comment, whatever a descriptor's text holds (descriptors
/// are validated before compiling too; this holds on its own).
fn doc(f: &Field) -> String {
    comment_safe(&f.doc())
}

fn comment_safe(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() || matches!(c, '\u{2028}' | '\u{2029}') { ' ' } else { c })
        .collect::<String>()
        .replace("*/", "* /")
}

/// The type a generated accessor belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Owner {
    Obs,
    Action,
    Transition,
}

/// What a generated accessor returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Read {
    /// Word `i` of the owner's values (observation or action).
    Value(usize),
    /// Per-step quantity `i` of the transition.
    Quantity(usize),
    /// The discrete action's index.
    ActionIndex,
    /// Shorthand on the transition for the next observation's accessor of the same name
    /// (observation word `i`).
    Next(usize),
}

/// One accessor the preludes generate, independent of the guest language.
struct Accessor<'d> {
    owner: Owner,
    name: &'d str,
    read: Read,
    doc: String,
}

/// Every descriptor-named accessor, in the order the preludes define them. Both language
/// emitters and [`interface_summary`] are written from this one list.
fn accessors(d: &EnvDescriptor) -> Vec<Accessor<'_>> {
    let mut v: Vec<Accessor> = d
        .observation
        .iter()
        .enumerate()
        .map(|(i, f)| Accessor { owner: Owner::Obs, name: &f.name, read: Read::Value(i), doc: doc(f) })
        .collect();
    match &d.action {
        ActionSpace::Discrete { meanings, .. } => {
            let m: Vec<String> = meanings.iter().enumerate().map(|(i, s)| format!("{i} = {s}")).collect();
            v.push(Accessor {
                owner: Owner::Action,
                name: "index",
                read: Read::ActionIndex,
                doc: format!("The discrete action index: {}.", m.join(", ")),
            });
        }
        ActionSpace::Continuous { dims } => {
            v.extend(dims.iter().enumerate().map(|(i, f)| Accessor {
                owner: Owner::Action,
                name: &f.name,
                read: Read::Value(i),
                doc: doc(f),
            }));
        }
    }
    v.extend(d.quantities.iter().enumerate().map(|(i, f)| Accessor {
        owner: Owner::Transition,
        name: &f.name,
        read: Read::Quantity(i),
        doc: doc(f),
    }));
    v.extend(d.observation.iter().enumerate().map(|(i, f)| Accessor {
        owner: Owner::Transition,
        name: &f.name,
        read: Read::Next(i),
        doc: format!("After the step: {}", doc(f)),
    }));
    v
}

/// The Rust method for one accessor.
fn rust_accessor(a: &Accessor) -> String {
    let body = match a.read {
        Read::Value(i) => format!("f32 {{ self.v[{i}] }}"),
        Read::Quantity(i) => format!("f32 {{ self.rec[OFF_Q + {i}] }}"),
        Read::ActionIndex => "usize { self.v[0] as usize }".to_string(),
        Read::Next(_) => format!("f32 {{ self.next.{}() }}", a.name),
    };
    format!("    /// {}\n    #[inline(always)] pub fn {}(&self) -> {body}", a.doc, a.name)
}

/// The AssemblyScript method for one accessor. `this` is the address of the owner's first
/// word (the classes are `@unmanaged` views of the input record), and every named word is
/// read at a constant offset from it, so the load needs no address arithmetic.
fn as_accessor(a: &Accessor) -> String {
    let body = match a.read {
        Read::Value(i) => format!("f32 {{ return load<f32>(changetype<usize>(this), {}); }}", i * 4),
        Read::Quantity(i) => format!("f32 {{ return load<f32>(changetype<usize>(this), (<usize>OFF_Q + {i}) << 2); }}"),
        Read::ActionIndex => "i32 { return <i32>load<f32>(changetype<usize>(this), 0); }".to_string(),
        Read::Next(i) => format!("f32 {{ return load<f32>(changetype<usize>(this), (<usize>OFF_NEXT + {i}) << 2); }}"),
    };
    format!("  /** {} */\n  @inline {}(): {body}", a.doc, a.name)
}

/// The accessors of `owner`, rendered with `emit`, one per line pair.
fn emit_accessors(list: &[Accessor], owner: Owner, emit: fn(&Accessor) -> String, p: &mut String) {
    for a in list.iter().filter(|a| a.owner == owner) {
        p.push_str(&emit(a));
        p.push('\n');
    }
}

fn place(prelude: String, snippet: &str, glue: String) -> Assembled {
    let first_line = prelude.lines().count() as u32 + 1;
    let lines = snippet.lines().count().max(1) as u32;
    let mut source = prelude;
    source.push_str(snippet);
    if !snippet.ends_with('\n') {
        source.push('\n');
    }
    source.push_str(&glue);
    Assembled { source, line_map: LineMap { first_line, lines } }
}

/// The prelude a snippet for env `d` is compiled against (everything before the snippet), for
/// people and tools to read. `components` are the names the snippet would declare.
pub fn prelude(d: &EnvDescriptor, lang: Lang, components: &[String]) -> String {
    let info = SnippetInfo { components: components.to_vec(), has_state: false };
    let a = match lang {
        Lang::Rust => assemble_rust(d, &info, ""),
        Lang::AssemblyScript => assemble_assemblyscript(d, &info, ""),
    };
    a.source.lines().take(a.line_map.first_line as usize - 1).collect::<Vec<_>>().join("\n") + "\n"
}

/// The accessors a snippet for env `d` may use, one per line with meaning and units, as
/// prompts show them to the Code, Repair and Analysis models. Generated from the same
/// descriptor data as the preludes, so prompts and accessors cannot drift apart.
pub fn interface_summary(d: &EnvDescriptor) -> String {
    let mut s = String::from(
        "Observation (t.obs.NAME() before the step, t.next.NAME() after it; t.NAME() is the value after the step):\n",
    );
    s.push_str(&block_lines(&d.observation, None, "()"));
    s.push_str("Action (t.action.NAME()):\n");
    s.push_str(&action_lines(d, None));
    s.push_str("Per-step quantities computed by the environment (t.NAME()):\n");
    s.push_str(&block_lines(&d.quantities, None, "()"));
    s.push_str("Flags: t.episode_start(), t.terminated(), t.truncated(), t.done() -> bool; t.env_index() -> usize\n");
    s
}

/// The `f32` values structured reward formulas may read, grouped into blocks of alike fields;
/// with `only`, just the fields of those names (the plan's observables). The same terms as
/// [`terms`], written compactly for prompts.
pub fn terms_summary(d: &EnvDescriptor, only: Option<&[String]>) -> String {
    let mut s = String::new();
    let obs = block_lines(&d.observation, only, "");
    if !obs.is_empty() {
        s.push_str("Observation values, NAME as listed: t.obs.NAME() before the step, t.NAME() after it:\n");
        s.push_str(&obs);
    }
    let act = action_lines(d, only);
    if !act.is_empty() {
        s.push_str("Action values: t.action.NAME():\n");
        s.push_str(&act);
    }
    let q = block_lines(&d.quantities, only, "");
    if !q.is_empty() {
        s.push_str("Per-step quantities: t.NAME():\n");
        s.push_str(&q);
    }
    s
}

/// One line per block of alike fields (`- hip{1..4}_angle(): …`), keeping only fields named in
/// `only` when given.
fn block_lines(fields: &[Field], only: Option<&[String]>, call: &str) -> String {
    let kept: Vec<Field> = fields.iter().filter(|f| only.is_none_or(|o| o.contains(&f.name))).cloned().collect();
    dycot_interface::blocks(&kept).iter().map(|b| format!("- {}: {}\n", b.names_with(call), b.doc())).collect()
}

fn action_lines(d: &EnvDescriptor, only: Option<&[String]>) -> String {
    match &d.action {
        ActionSpace::Discrete { .. } if only.is_some_and(|o| !o.iter().any(|n| n == "index")) => String::new(),
        ActionSpace::Discrete { .. } => {
            let a = accessors(d)
                .into_iter()
                .find(|a| a.read == Read::ActionIndex)
                .expect("discrete envs have an index accessor");
            format!("- index(): {}\n", a.doc)
        }
        ActionSpace::Continuous { dims } => block_lines(dims, only, "()"),
    }
}

/// One `f32`-valued term a Rust reward expression may read, with its meaning.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Term {
    /// How reward code writes it, e.g. `t.obs.pole_angle()` or `t.applied_force()`.
    pub name: String,
    /// The `f32` Rust expression it stands for (differs from `name` only for a discrete
    /// action index, which is converted).
    pub code: String,
    /// The `f32` AssemblyScript expression it stands for (the same accessors; a discrete
    /// action index is cast).
    pub code_as: String,
    /// What it means, with unit and range.
    pub doc: String,
}

/// Every `f32` term over the descriptor's accessors (observation before and after the step,
/// action, per-step quantities), in prelude order: the terminals of structured reward
/// expressions. Generated from the same accessor list as the preludes.
pub fn terms(d: &EnvDescriptor) -> Vec<Term> {
    let same = |name: String, doc: String| Term { code: name.clone(), code_as: name.clone(), name, doc };
    let mut out = Vec::new();
    for a in &accessors(d) {
        match (a.owner, a.read) {
            (Owner::Obs, _) => {
                out.push(same(format!("t.obs.{}()", a.name), format!("before the step: {}", a.doc)));
                out.push(same(format!("t.{}()", a.name), format!("after the step: {}", a.doc)));
            }
            (Owner::Action, Read::ActionIndex) => out.push(Term {
                name: "t.action.index()".into(),
                code: "(t.action.index() as f32)".into(),
                code_as: "(<f32>t.action.index())".into(),
                doc: a.doc.clone(),
            }),
            (Owner::Action, _) => out.push(same(format!("t.action.{}()", a.name), a.doc.clone())),
            (Owner::Transition, Read::Quantity(_)) => out.push(same(format!("t.{}()", a.name), a.doc.clone())),
            (Owner::Transition, _) => {}
        }
    }
    out
}

/// The numeric helpers every Rust prelude carries (`guest-sdk/rust/math.rs`): NaN-correct
/// `min`/`max` and inline `exp`/`exp_m1`/`tanh`, to which snippet calls are routed.
pub const GUEST_MATH: &str = include_str!("../../guest-sdk/rust/math.rs");

/// The AssemblyScript prelude's inline math, copied into every AssemblyScript module
/// (`guest-sdk/assemblyscript/math.ts`): the Rust prelude's algorithms, the same results.
pub const GUEST_MATH_AS: &str = include_str!("../../guest-sdk/assemblyscript/math.ts");

/// Assembles a Rust snippet for env `d`.
pub fn assemble_rust(d: &EnvDescriptor, info: &SnippetInfo, snippet: &str) -> Assembled {
    let snippet = crate::scan::strip_bom(snippet);
    let l = Layout::of(d);
    let n = info.components.len();
    let mut p = String::new();
    let w = |p: &mut String, s: &str| {
        p.push_str(s);
        p.push('\n');
    };
    w(&mut p, "#![allow(dead_code, unused_variables, unused_mut, unused_imports, unused_parens, non_snake_case, non_upper_case_globals)]");
    w(
        &mut p,
        &format!("// DyCoT guest prelude, ABI v{ABI_VERSION}, env `{}`. Generated from the env descriptor.", d.id),
    );
    w(&mut p, &format!("pub const OBS_DIM: usize = {};", l.obs_dim));
    w(&mut p, &format!("pub const ACTION_DIM: usize = {};", l.action_dim));
    w(&mut p, &format!("pub const QUANTITY_DIM: usize = {};", l.quantity_dim));
    w(&mut p, &format!("const STRIDE: usize = {};", l.stride()));
    w(&mut p, &format!("const OUT_STRIDE: usize = {};", n + 1));
    w(
        &mut p,
        &format!(
            "const OFF_OBS: usize = {}; const OFF_ACT: usize = {}; const OFF_NEXT: usize = {}; const OFF_Q: usize = {};",
            l.obs_offset(),
            l.action_offset(),
            l.next_obs_offset(),
            l.quantity_offset()
        ),
    );
    let names: Vec<String> = info.components.iter().map(|c| format!("{c:?}")).collect();
    w(&mut p, &format!("pub const COMPONENT_NAMES: [&str; {n}] = [{}];", names.join(", ")));
    w(&mut p, "pub use ::core::f32::consts::{PI, E, TAU};");
    w(&mut p, "/// An observation of the environment.");
    w(&mut p, "#[derive(::core::clone::Clone, ::core::marker::Copy)] pub struct Obs<'a> { v: &'a [f32; OBS_DIM] }");
    w(&mut p, "impl<'a> Obs<'a> {");
    w(&mut p, "    /// Observation value `i` (panics when out of range).");
    w(&mut p, "    #[inline(always)] pub fn get(&self, i: usize) -> f32 { self.v[i] }");
    w(&mut p, "    /// All observation values.");
    w(&mut p, "    #[inline(always)] pub fn values(&self) -> &'a [f32] { self.v }");
    let list = accessors(d);
    emit_accessors(&list, Owner::Obs, rust_accessor, &mut p);
    w(&mut p, "}");
    w(&mut p, "/// The action taken in the transition.");
    w(
        &mut p,
        "#[derive(::core::clone::Clone, ::core::marker::Copy)] pub struct Action<'a> { v: &'a [f32; ACTION_DIM] }",
    );
    w(&mut p, "impl<'a> Action<'a> {");
    w(&mut p, "    /// Action value `i` (panics when out of range).");
    w(&mut p, "    #[inline(always)] pub fn get(&self, i: usize) -> f32 { self.v[i] }");
    w(&mut p, "    /// All action values.");
    w(&mut p, "    #[inline(always)] pub fn values(&self) -> &'a [f32] { self.v }");
    emit_accessors(&list, Owner::Action, rust_accessor, &mut p);
    w(&mut p, "}");
    w(&mut p, "/// One environment step: the observation before it, the action, the observation after it, the env's per-step quantities and flags.");
    w(&mut p, "pub struct Transition<'a> { rec: &'a [f32; STRIDE], /// Observation before the step.\n pub obs: Obs<'a>, /// Observation after the step.\n pub next: Obs<'a>, /// The action.\n pub action: Action<'a> }");
    w(&mut p, "fn sub<const N: usize>(s: &[f32]) -> &[f32; N] { ::core::convert::TryInto::try_into(s).unwrap() }");
    w(&mut p, "impl<'a> Transition<'a> {");
    w(&mut p, "    #[inline(always)] fn new(rec: &'a [f32; STRIDE]) -> Self { Transition { rec, obs: Obs { v: sub(&rec[OFF_OBS..OFF_OBS + OBS_DIM]) }, next: Obs { v: sub(&rec[OFF_NEXT..OFF_NEXT + OBS_DIM]) }, action: Action { v: sub(&rec[OFF_ACT..OFF_ACT + ACTION_DIM]) } } }");
    w(&mut p, "    /// Which of the vectorised envs produced this transition.");
    w(&mut p, "    #[inline(always)] pub fn env_index(&self) -> usize { self.rec[0] as usize }");
    w(&mut p, "    /// This is the first transition of an episode.");
    w(&mut p, "    #[inline(always)] pub fn episode_start(&self) -> bool { self.rec[1] != 0.0 }");
    w(&mut p, "    /// The episode ended with this transition by the task's own rule.");
    w(&mut p, "    #[inline(always)] pub fn terminated(&self) -> bool { self.rec[2] != 0.0 }");
    w(&mut p, "    /// The episode was cut by the step limit with this transition.");
    w(&mut p, "    #[inline(always)] pub fn truncated(&self) -> bool { self.rec[3] != 0.0 }");
    w(&mut p, "    /// The episode ended (terminated or truncated).");
    w(&mut p, "    #[inline(always)] pub fn done(&self) -> bool { self.terminated() || self.truncated() }");
    w(&mut p, "    /// All per-step quantities in descriptor order.");
    w(&mut p, "    #[inline(always)] pub fn quantities(&self) -> &'a [f32] { &self.rec[OFF_Q..OFF_Q + QUANTITY_DIM] }");
    emit_accessors(&list, Owner::Transition, rust_accessor, &mut p);
    w(&mut p, "}");
    w(&mut p, "/// Named reward components, reported by the host (the reward itself is the return value).");
    w(&mut p, "pub struct Components { values: [f32; COMPONENT_NAMES.len()] }");
    w(&mut p, "impl Components {");
    w(&mut p, "    /// Adds `value` to component `name` (a string literal).");
    w(&mut p, "    #[inline(always)] pub fn add(&mut self, name: &str, value: f32) { match component_index(name) { ::core::option::Option::Some(i) => self.values[i] += value, ::core::option::Option::None => ::core::panic!(\"unknown component {}\", name) } }");
    w(&mut p, "    /// The current value of component `name` (0 if not added yet).");
    w(&mut p, "    #[inline(always)] pub fn get(&self, name: &str) -> f32 { match component_index(name) { ::core::option::Option::Some(i) => self.values[i], ::core::option::Option::None => 0.0 } }");
    w(&mut p, "    #[doc(hidden)] #[inline(always)] pub fn add_at(&mut self, i: usize, value: f32) { self.values[i] += value }");
    w(&mut p, "    #[doc(hidden)] #[inline(always)] pub fn get_at(&self, i: usize) -> f32 { self.values[i] }");
    w(&mut p, "}");
    // A `match` on string literals folds to a constant index once `add` is inlined.
    let arms: String = info
        .components
        .iter()
        .enumerate()
        .map(|(i, c)| format!("{c:?} => ::core::option::Option::Some({i}), "))
        .collect();
    w(&mut p, &format!("#[inline(always)] fn component_index(name: &str) -> ::core::option::Option<usize> {{ match name {{ {arms}_ => ::core::option::Option::None }} }}"));
    p.push_str(GUEST_MATH);
    w(&mut p, "// ---- reward snippet ----");
    let snippet = &crate::scan::rust_route_calls(snippet, &info.components);

    // The glue is a private module: the snippet cannot reach its statics or exports, and it
    // names everything by `::core` / `::std` paths or `super::` items the snippet cannot
    // redefine (a second definition does not compile), never by an unqualified name, so no
    // `Vec`, `Box`, `Option`, `format` or `set_hook` the snippet defines changes what it does.
    // A snippet without `State` gets no per-record state bookkeeping at all.
    let (state_decl, call, state_prep) = if info.has_state {
        (
            "type State = super::State;",
            "super::compute_reward(&t, &mut g.states[env], &mut c)",
            "let env = t.env_index();\n        if env >= g.states.len() { g.states.resize_with(env + 1, <State as ::core::default::Default>::default); }\n        if t.episode_start() { g.states[env] = <State as ::core::default::Default>::default(); }",
        )
    } else {
        (
            "#[derive(::core::default::Default)] struct State;",
            "{ let _ = &mut g.states; super::compute_reward(&t, &mut c) }",
            "",
        )
    };
    let glue = format!(
        r#"// ---- generated glue (ABI v{ABI_VERSION}) ----
mod __dycot_glue {{
{state_decl}
const STRIDE: usize = {stride};
const OUT_STRIDE: usize = {out_stride};
const NAMES: &str = {names:?};
struct Guest {{ input: ::std::vec::Vec<f32>, output: ::std::vec::Vec<f32>, states: ::std::vec::Vec<State> }}
static mut GUEST: ::core::option::Option<Guest> = ::core::option::Option::None;
static mut MESSAGE: [u8; {MESSAGE_CAPACITY}] = [0; {MESSAGE_CAPACITY}];
static mut MESSAGE_LEN: usize = 0;
fn record_message(text: &str) {{
    let bytes = text.as_bytes();
    let n = ::core::cmp::min(bytes.len(), {MESSAGE_CAPACITY});
    unsafe {{ MESSAGE[..n].copy_from_slice(&bytes[..n]); MESSAGE_LEN = n; }}
}}
fn guest() -> &'static mut Guest {{
    unsafe {{ GUEST.get_or_insert_with(|| Guest {{ input: ::std::vec::Vec::new(), output: ::std::vec::Vec::new(), states: ::std::vec::Vec::new() }}) }}
}}
#[no_mangle] extern "C" fn dycot_abi_version() -> i32 {{ {ABI_VERSION} }}
#[no_mangle] extern "C" fn dycot_layout_hash() -> i64 {{ {hash} }}
#[no_mangle] extern "C" fn dycot_component_count() -> i32 {{ {n} }}
#[no_mangle] extern "C" fn dycot_component_names() -> i32 {{ NAMES.as_ptr() as i32 }}
#[no_mangle] extern "C" fn dycot_component_names_len() -> i32 {{ NAMES.len() as i32 }}
#[no_mangle] extern "C" fn dycot_message() -> i32 {{ unsafe {{ MESSAGE.as_ptr() as i32 }} }}
#[no_mangle] extern "C" fn dycot_message_len() -> i32 {{ unsafe {{ MESSAGE_LEN as i32 }} }}
#[no_mangle] extern "C" fn dycot_reserve(capacity: i32) -> i32 {{
    static mut HOOKED: bool = false;
    unsafe {{
        if !HOOKED {{
            HOOKED = true;
            ::std::panic::set_hook(::std::boxed::Box::new(|info| {{
                let line = match info.location() {{ ::core::option::Option::Some(l) => l.line(), ::core::option::Option::None => 0 }};
                let payload = info.payload();
                let msg: ::std::string::String = if let ::core::option::Option::Some(s) = payload.downcast_ref::<&str>() {{ ::std::string::ToString::to_string(*s) }}
                    else if let ::core::option::Option::Some(s) = payload.downcast_ref::<::std::string::String>() {{ ::core::clone::Clone::clone(s) }}
                    else {{ ::std::string::ToString::to_string(info) }};
                record_message(&::std::format!("{{}}\t{{}}", line, msg));
            }}));
        }}
    }}
    let g = guest();
    let cap = ::core::cmp::max(capacity, 0) as usize;
    g.input.resize(cap * STRIDE, 0.0);
    g.output.resize(cap * OUT_STRIDE, 0.0);
    g.input.as_ptr() as i32
}}
#[no_mangle] extern "C" fn dycot_output() -> i32 {{ guest().output.as_ptr() as i32 }}
#[no_mangle] extern "C" fn dycot_compute(n: i32) -> i32 {{
    let g = guest();
    let n = ::core::cmp::max(n, 0) as usize;
    if n * STRIDE > g.input.len() {{ return -1; }}
    unsafe {{ MESSAGE_LEN = 0; }}
    for (rec, out) in g.input[..n * STRIDE].chunks_exact(STRIDE).zip(g.output.chunks_exact_mut(OUT_STRIDE)) {{
        let rec: &[f32; STRIDE] = match ::core::convert::TryInto::try_into(rec) {{ ::core::result::Result::Ok(r) => r, ::core::result::Result::Err(_) => return -1 }};
        let t = super::Transition::new(rec);
        {state_prep}
        let mut c = super::Components {{ values: [0.0; {n}] }};
        let r: f32 = {call};
        out[0] = r;
        out[1..].copy_from_slice(&c.values);
    }}
    0
}}
}}
"#,
        hash = l.hash,
        stride = l.stride(),
        out_stride = n + 1,
        names = info.components.join("\n"),
    );
    place(p, snippet, glue)
}

/// Assembles an AssemblyScript snippet for env `d`. The file must be compiled as `reward.ts`
/// with `--use abort=reward/__dycot_abort`.
pub fn assemble_assemblyscript(d: &EnvDescriptor, info: &SnippetInfo, snippet: &str) -> Assembled {
    let snippet = crate::scan::strip_bom(snippet);
    let l = Layout::of(d);
    let n = info.components.len();
    let mut p = String::new();
    let w = |p: &mut String, s: &str| {
        p.push_str(s);
        p.push('\n');
    };
    w(
        &mut p,
        &format!("// DyCoT guest prelude, ABI v{ABI_VERSION}, env `{}`. Generated from the env descriptor.", d.id),
    );
    w(
        &mut p,
        &format!(
            "const OBS_DIM: i32 = {}; const ACTION_DIM: i32 = {}; const QUANTITY_DIM: i32 = {};",
            l.obs_dim, l.action_dim, l.quantity_dim
        ),
    );
    w(&mut p, &format!("const STRIDE: i32 = {}; const OUT_STRIDE: i32 = {};", l.stride(), n + 1));
    w(
        &mut p,
        &format!(
            "const OFF_OBS: i32 = {}; const OFF_ACT: i32 = {}; const OFF_NEXT: i32 = {}; const OFF_Q: i32 = {};",
            l.obs_offset(),
            l.action_offset(),
            l.next_obs_offset(),
            l.quantity_offset()
        ),
    );
    w(&mut p, &format!("const __MESSAGE: usize = memory.data({MESSAGE_CAPACITY}); let __message_len: i32 = 0;"));
    w(&mut p, &format!("function __dycot_abort(message: string | null = null, fileName: string | null = null, line: u32 = 0, column: u32 = 0): void {{ const text = line.toString() + \"\\t\" + (message == null ? \"abort\" : message!); const buf = String.UTF8.encode(text); const len = buf.byteLength < {MESSAGE_CAPACITY} ? buf.byteLength : {MESSAGE_CAPACITY}; memory.copy(__MESSAGE, changetype<usize>(buf), <usize>len); __message_len = len; unreachable(); }}"));
    w(&mut p, "function __dycot_abort_at(line: u32, message: string | null = null): void { __dycot_abort(message, null, line, 0); }");
    p.push_str(GUEST_MATH_AS);
    // The classes are views, not objects: a reference to one is the address of its words in
    // the input record (or, for `Components`, of the output record), so a read is one load at
    // a constant offset, with no field of an object to load first and to reload after every
    // store. The glue makes them with `changetype`; a snippet cannot (the scanner refuses
    // `changetype` and `new` of a view).
    w(&mut p, "@inline function __word(base: usize, i: i32): f32 { return load<f32>(base + (<usize>i << 2)); }");
    w(&mut p, "/** An observation of the environment. */");
    w(&mut p, "@final @unmanaged class Obs {");
    w(&mut p, "  /** Observation value `i` (aborts when out of range). */");
    w(&mut p, "  @inline get(i: i32): f32 { if (<u32>i >= <u32>OBS_DIM) abort(\"observation index out of range\"); return __word(changetype<usize>(this), i); }");
    let list = accessors(d);
    emit_accessors(&list, Owner::Obs, as_accessor, &mut p);
    w(&mut p, "}");
    w(&mut p, "/** The action taken in the transition. */");
    w(&mut p, "@final @unmanaged class Action {");
    w(&mut p, "  /** Action value `i` (aborts when out of range). */");
    w(&mut p, "  @inline get(i: i32): f32 { if (<u32>i >= <u32>ACTION_DIM) abort(\"action index out of range\"); return __word(changetype<usize>(this), i); }");
    emit_accessors(&list, Owner::Action, as_accessor, &mut p);
    w(&mut p, "}");
    w(
        &mut p,
        "/** One environment step: observation before, action, observation after, per-step quantities, flags. */",
    );
    w(&mut p, "@final @unmanaged class Transition {");
    w(&mut p, "  /** Observation before the step. */ @inline get obs(): Obs { return changetype<Obs>(changetype<usize>(this) + (<usize>OFF_OBS << 2)); }");
    w(&mut p, "  /** Observation after the step. */ @inline get next(): Obs { return changetype<Obs>(changetype<usize>(this) + (<usize>OFF_NEXT << 2)); }");
    w(&mut p, "  /** The action. */ @inline get action(): Action { return changetype<Action>(changetype<usize>(this) + (<usize>OFF_ACT << 2)); }");
    w(&mut p, "  /** Which of the vectorised envs produced this transition. */");
    w(&mut p, "  @inline env_index(): i32 { return <i32>load<f32>(changetype<usize>(this), 0); }");
    w(&mut p, "  /** This is the first transition of an episode. */");
    w(&mut p, "  @inline episode_start(): bool { return load<f32>(changetype<usize>(this), 4) != 0; }");
    w(&mut p, "  /** The episode ended with this transition by the task's own rule. */");
    w(&mut p, "  @inline terminated(): bool { return load<f32>(changetype<usize>(this), 8) != 0; }");
    w(&mut p, "  /** The episode was cut by the step limit with this transition. */");
    w(&mut p, "  @inline truncated(): bool { return load<f32>(changetype<usize>(this), 12) != 0; }");
    w(&mut p, "  /** The episode ended (terminated or truncated). */");
    w(&mut p, "  @inline done(): bool { return this.terminated() || this.truncated(); }");
    emit_accessors(&list, Owner::Transition, as_accessor, &mut p);
    w(&mut p, "}");
    w(&mut p, "/** Named reward components, reported by the host (the reward itself is the return value). */");
    w(&mut p, "@final @unmanaged class Components {");
    w(&mut p, "  /** Adds `value` to component `name` (a string literal). */");
    w(&mut p, "  add(name: string, value: f32): void { const i = __component_index(name); if (i < 0) abort(\"unknown component \" + name); const a = changetype<usize>(this) + (<usize>(i + 1) << 2); store<f32>(a, load<f32>(a) + value); }");
    w(&mut p, "  /** The current value of component `name` (0 if not added yet). */");
    w(
        &mut p,
        "  get(name: string): f32 { const i = __component_index(name); return i < 0 ? 0 : load<f32>(changetype<usize>(this) + (<usize>(i + 1) << 2)); }",
    );
    w(
        &mut p,
        "  @inline add_at(i: i32, value: f32): void { const a = changetype<usize>(this) + (<usize>(i + 1) << 2); store<f32>(a, load<f32>(a) + value); }",
    );
    w(&mut p, "  @inline get_at(i: i32): f32 { return load<f32>(changetype<usize>(this) + (<usize>(i + 1) << 2)); }");
    w(&mut p, "}");
    let mut idx = String::from("function __component_index(name: string): i32 {\n");
    for (i, c) in info.components.iter().enumerate() {
        idx.push_str(&format!("  if (name == {c:?}) return {i};\n"));
    }
    idx.push_str("  return -1;\n}");
    w(&mut p, &idx);
    w(&mut p, "// ---- reward snippet ----");

    let joined = info.components.join("\n");
    let bytes: Vec<String> = joined.bytes().map(|b| b.to_string()).collect();
    let names_ptr = if bytes.is_empty() { "0".to_string() } else { format!("memory.data<u8>([{}])", bytes.join(", ")) };
    let (state_decl, call, env_prep) = if info.has_state {
        (
            "const __states = new Array<State>();",
            "compute_reward(__t, __states[env], __c)",
            "const env = __t.env_index(); while (__states.length <= env) __states.push(new State()); if (__t.episode_start()) __states[env] = new State();",
        )
    } else {
        ("", "compute_reward(__t, __c)", "")
    };
    let glue = format!(
        r#"// ---- generated glue (ABI v{ABI_VERSION}) ----
{state_decl}
let __input: usize = 0;
let __output: usize = 0;
let __capacity: i32 = 0;
const __NAMES: usize = {names_ptr};
export function dycot_abi_version(): i32 {{ return {ABI_VERSION}; }}
export function dycot_layout_hash(): i64 {{ return {hash}; }}
export function dycot_component_count(): i32 {{ return {n}; }}
export function dycot_component_names(): usize {{ return __NAMES; }}
export function dycot_component_names_len(): i32 {{ return {names_len}; }}
export function dycot_message(): usize {{ return __MESSAGE; }}
export function dycot_message_len(): i32 {{ return __message_len; }}
export function dycot_reserve(capacity: i32): usize {{
  if (capacity > __capacity) {{
    if (__input != 0) {{ heap.free(__input); heap.free(__output); }}
    __input = heap.alloc(<usize>capacity * <usize>STRIDE * 4);
    __output = heap.alloc(<usize>capacity * <usize>OUT_STRIDE * 4);
    __capacity = capacity;
  }}
  return __input;
}}
export function dycot_output(): usize {{ return __output; }}
export function dycot_compute(n: i32): i32 {{
  if (n < 0 || n > __capacity) return -1;
  __message_len = 0;
  // One fill for the batch: wasmtime runs `memory.fill` as a call into the host.
  memory.fill(__output, 0, <usize>n * <usize>OUT_STRIDE * 4);
  for (let i = 0; i < n; i++) {{
    const __t = changetype<Transition>(__input + <usize>i * <usize>STRIDE * 4);
    const out = __output + <usize>i * <usize>OUT_STRIDE * 4;
    const __c = changetype<Components>(out);
    {env_prep}
    const r: f32 = {call};
    store<f32>(out, r);
  }}
  // The minimal runtime collects only when asked; here no guest frame holds a reference. Its
  // cost is the live objects (the glue's, the States) plus the batch's garbage.
  __collect();
  return 0;
}}
"#,
        hash = l.hash,
        names_len = joined.len(),
    );
    let _ = HEADER_WORDS;
    let offset = p.lines().count() as u32;
    place(p, &crate::scan::as_rewrite_calls(snippet, offset, &info.components), glue)
}
