//! Interface descriptors: the one source of truth about what an environment exposes.
//!
//! A descriptor names every observation index, every action dimension and every per-step
//! quantity a reward function may read, with its meaning and units. The guest accessors, the
//! prompts and `dycot env describe` are all generated from it. Descriptors own their data: the
//! built-in envs build theirs once, and a user's own env can be described in a JSON file
//! ([`EnvDescriptor::from_json`]), which is validated like any other untrusted input.

use serde::{Deserialize, Serialize};

use crate::error::SpecError;

/// One named value a reward function may read: an observation entry, an action dimension or
/// a per-step quantity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Field {
    /// Identifier used for the guest accessor (`snake_case`, a valid Rust and AssemblyScript
    /// method name).
    pub name: String,
    /// What the value means, written for a reader who has never seen the environment.
    pub meaning: String,
    /// Units, or "-" when dimensionless.
    pub unit: String,
    /// Documented range `[low, high]`; `None` where unbounded.
    #[serde(default)]
    pub range: Option<(f64, f64)>,
}

/// `meaning (unit, range [lo, hi])`: how accessor docs and prompts describe a value.
pub(crate) fn describe(meaning: &str, unit: &str, range: Option<(f64, f64)>) -> String {
    let range = range.map_or(String::new(), |(lo, hi)| format!(", range [{lo}, {hi}]"));
    format!("{} ({unit}{range})", meaning.replace('\n', " "))
}

impl Field {
    /// The field's meaning with unit and range, as accessor docs and prompts show it.
    pub fn doc(&self) -> String {
        describe(&self.meaning, &self.unit, self.range)
    }

    /// A field with a documented range.
    pub fn bounded(name: impl Into<String>, meaning: impl Into<String>, unit: &str, low: f64, high: f64) -> Self {
        Field { name: name.into(), meaning: meaning.into(), unit: unit.to_string(), range: Some((low, high)) }
    }

    /// A field without a documented range.
    pub fn unbounded(name: impl Into<String>, meaning: impl Into<String>, unit: &str) -> Self {
        Field { name: name.into(), meaning: meaning.into(), unit: unit.to_string(), range: None }
    }
}

/// The action layout of an environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ActionSpace {
    /// One integer action in `0..n`, passed to the env (and to reward code) as a single `f32`.
    Discrete {
        /// Number of actions.
        n: usize,
        /// Meaning of each action index.
        meanings: Vec<String>,
    },
    /// A box of continuous actions, one named field per dimension.
    Continuous {
        /// The dimensions in order; each `range` holds the bounds.
        dims: Vec<Field>,
    },
}

impl ActionSpace {
    /// Number of `f32` values one action occupies.
    pub fn dim(&self) -> usize {
        match self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::Continuous { dims } => dims.len(),
        }
    }

    /// A uniformly random action into `out` (length [`Self::dim`]): an index in `0..n`, or each
    /// dimension uniform over its range (`[-1, 1]` where it has none). What "random play" and
    /// random-policy checks mean everywhere.
    pub fn sample<R: rand::Rng + ?Sized>(&self, rng: &mut R, out: &mut [f32]) {
        match self {
            ActionSpace::Discrete { n, .. } => out[0] = rng.random_range(0..*n) as f32,
            ActionSpace::Continuous { dims } => {
                for (a, d) in out.iter_mut().zip(dims.iter()) {
                    let (lo, hi) = d.range.unwrap_or((-1.0, 1.0));
                    *a = rng.random_range(lo as f32..=hi as f32);
                }
            }
        }
    }
}

/// When an episode counts as a success (for the paper's success rate).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuccessCriterion {
    /// The criterion in words.
    pub description: String,
    /// An episode succeeds when its fitness is at least this.
    pub fitness_threshold: f64,
}

/// Everything reward code, prompts and tools need to know about one environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvDescriptor {
    /// Short identifier used on the command line (`cartpole`).
    pub id: String,
    /// The reference environment this one reproduces (`CartPole-v1`).
    pub reference: String,
    /// Natural-language task description for an LLM that has never seen the environment.
    pub task: String,
    /// Observation entries in index order.
    pub observation: Vec<Field>,
    /// Action layout.
    pub action: ActionSpace,
    /// Named per-step quantities computed by the env during `step`, in order.
    #[serde(default)]
    pub quantities: Vec<Field>,
    /// Episodes are truncated after this many steps.
    pub max_episode_steps: u32,
    /// How the task's true fitness of an episode is measured.
    pub fitness: String,
    /// For an env stepped in Python: the `info` key whose value at an episode's last step is
    /// its fitness; `None` there means the episode's return of the env's own reward. The
    /// built-in envs compute their fitness themselves and leave this `None`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fitness_key: Option<String>,
    /// The success criterion.
    pub success: SuccessCriterion,
    /// The env's built-in ("human") reward, in words.
    pub builtin_reward: String,
}

/// Largest descriptor file [`EnvDescriptor::from_json`] reads.
pub const MAX_DESCRIPTOR_BYTES: usize = 1 << 20;
/// Most observation values, action dimensions or quantities a descriptor may declare: bounds
/// the guest record (and so the sandbox's memory per transition).
pub const MAX_FIELDS: usize = 4096;
/// Most discrete actions: `reward check` probes every action under each flag combination in
/// one batch, which must stay within the sandbox's batch limit.
pub const MAX_DISCRETE_ACTIONS: usize = 4096;
/// Longest identifier (env id or field name), in bytes.
pub const MAX_NAME_BYTES: usize = 64;
/// Longest text (task, meanings, units), in bytes.
pub const MAX_TEXT_BYTES: usize = 8192;

/// Names a field may not take: keywords of Rust or AssemblyScript, and the methods the guest
/// prelude defines itself on a transition (`guest-sdk/ABI.md`).
pub const RESERVED_NAMES: &[&str] = &[
    // The prelude's own transition and value methods.
    "obs",
    "next",
    "action",
    "quantities",
    "values",
    "episode_start",
    "terminated",
    "truncated",
    "done",
    "env_index",
    "index",
    "rec",
    "v",
    "base",
    // Conversion methods every value has (`Into`, `TryInto`): as accessors they would shadow
    // the conversions the generated code relies on.
    "into",
    "try_into",
    // Rust keywords (strict and reserved).
    "as",
    "async",
    "await",
    "break",
    "const",
    "continue",
    "crate",
    "dyn",
    "else",
    "enum",
    "extern",
    "false",
    "fn",
    "for",
    "if",
    "impl",
    "in",
    "let",
    "loop",
    "match",
    "mod",
    "move",
    "mut",
    "pub",
    "ref",
    "return",
    "self",
    "static",
    "struct",
    "super",
    "trait",
    "true",
    "type",
    "unsafe",
    "use",
    "where",
    "while",
    "abstract",
    "become",
    "box",
    "do",
    "final",
    "gen",
    "macro",
    "override",
    "priv",
    "typeof",
    "unsized",
    "virtual",
    "yield",
    "try",
    "union",
    // AssemblyScript / TypeScript reserved words not listed above.
    "case",
    "catch",
    "class",
    "constructor",
    "debugger",
    "default",
    "delete",
    "export",
    "extends",
    "finally",
    "function",
    "import",
    "instanceof",
    "interface",
    "new",
    "null",
    "package",
    "private",
    "protected",
    "public",
    "switch",
    "this",
    "throw",
    "var",
    "void",
    "with",
    "declare",
    "namespace",
    "readonly",
    "get",
    "set",
    "of",
    "is",
    "keyof",
    "never",
    "unknown",
    "any",
    "undefined",
    "arguments",
    "eval",
];

impl EnvDescriptor {
    /// Number of observation values.
    pub fn obs_dim(&self) -> usize {
        self.observation.len()
    }

    /// Number of `f32` values per action.
    pub fn action_dim(&self) -> usize {
        self.action.dim()
    }

    /// Number of per-step quantities.
    pub fn quantity_dim(&self) -> usize {
        self.quantities.len()
    }

    /// The descriptor as pretty JSON (what `dycot env describe` prints).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("descriptor serialises")
    }

    /// Reads a descriptor from JSON (at most [`MAX_DESCRIPTOR_BYTES`], no unknown keys) and
    /// [validates](Self::validate) it.
    pub fn from_json(text: &str) -> Result<Self, SpecError> {
        if text.len() > MAX_DESCRIPTOR_BYTES {
            return Err(SpecError::TooLarge { bytes: text.len(), limit: MAX_DESCRIPTOR_BYTES });
        }
        let d: EnvDescriptor = serde_json::from_str(text).map_err(|e| SpecError::Json {
            message: crate::files::ParseError::json("the descriptor", &e).to_string(),
        })?;
        d.validate()?;
        Ok(d)
    }

    /// Reads and validates a descriptor file (see [`Self::from_json`]).
    pub fn load(path: &std::path::Path) -> Result<Self, SpecError> {
        let bytes = crate::files::read_file(path, MAX_DESCRIPTOR_BYTES as u64).map_err(|e| match e {
            crate::files::ReadError::TooLarge { len, .. } => {
                SpecError::TooLarge { bytes: len as usize, limit: MAX_DESCRIPTOR_BYTES }
            }
            e => SpecError::Io { path: path.display().to_string(), message: e.to_string() },
        })?;
        let text = String::from_utf8(bytes)
            .map_err(|e| SpecError::Json { message: format!("not UTF-8 at byte {}", e.utf8_error().valid_up_to()) })?;
        Self::from_json(&text)
    }

    /// Checks everything the sandbox, the prompts and the tools rely on: identifiers that are
    /// valid, unique and not reserved in either guest language; texts without control or
    /// line-breaking characters (they are written into generated code comments); finite ranges
    /// with `low <= high`; at least one observation; bounded sizes.
    pub fn validate(&self) -> Result<(), SpecError> {
        ident("id", &self.id, false)?;
        for (what, t) in [
            ("reference", &self.reference),
            ("task", &self.task),
            ("fitness", &self.fitness),
            ("builtin_reward", &self.builtin_reward),
            ("success.description", &self.success.description),
        ] {
            text(what, t, true)?;
        }
        if let Some(k) = &self.fitness_key {
            text("fitness_key", k, false)?;
            if k.is_empty() || k.len() > MAX_NAME_BYTES * 4 {
                return Err(SpecError::invalid("fitness_key", "must be an `info` key of 1 to 256 bytes"));
            }
        }
        if !self.success.fitness_threshold.is_finite() {
            return Err(SpecError::invalid("success.fitness_threshold", "must be a finite number"));
        }
        if self.max_episode_steps == 0 {
            return Err(SpecError::invalid("max_episode_steps", "must be at least 1"));
        }
        if self.observation.is_empty() {
            return Err(SpecError::invalid("observation", "must have at least one field"));
        }
        let mut transition_names: Vec<&str> = Vec::new();
        for (what, fields) in [("observation", &self.observation), ("quantities", &self.quantities)] {
            fields_ok(what, fields)?;
            for f in fields {
                if transition_names.contains(&f.name.as_str()) {
                    return Err(SpecError::invalid(
                        &format!("{what}.{}", f.name),
                        "is also an observation or quantity name; every name a transition reads must be unique",
                    ));
                }
                transition_names.push(&f.name);
            }
        }
        match &self.action {
            ActionSpace::Discrete { n, meanings } => {
                if *n == 0 || *n > MAX_DISCRETE_ACTIONS {
                    return Err(SpecError::invalid("action.n", &format!("must be in 1..={MAX_DISCRETE_ACTIONS}")));
                }
                if meanings.len() != *n {
                    return Err(SpecError::invalid(
                        "action.meanings",
                        &format!("has {} entries for {n} actions", meanings.len()),
                    ));
                }
                for (i, m) in meanings.iter().enumerate() {
                    text(&format!("action.meanings[{i}]"), m, false)?;
                }
            }
            ActionSpace::Continuous { dims } => {
                if dims.is_empty() {
                    return Err(SpecError::invalid("action.dims", "must have at least one dimension"));
                }
                fields_ok("action.dims", dims)?;
                let mut seen: Vec<&str> = Vec::new();
                for f in dims {
                    if seen.contains(&f.name.as_str()) {
                        return Err(SpecError::invalid(&format!("action.dims.{}", f.name), "is declared twice"));
                    }
                    seen.push(&f.name);
                }
            }
        }
        Ok(())
    }

    /// A canonical string of everything that determines the guest memory layout; modules
    /// compiled for one layout are refused by another.
    pub fn layout_signature(&self) -> String {
        let names = |fs: &[Field]| fs.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(",");
        let action = match &self.action {
            ActionSpace::Discrete { n, .. } => format!("discrete{n}"),
            ActionSpace::Continuous { dims } => format!("box[{}]", names(dims)),
        };
        format!("{}|obs[{}]|act:{}|q[{}]", self.id, names(&self.observation), action, names(&self.quantities))
    }

    /// Every name a transition reads directly (observation fields, then quantities).
    pub fn accessor_names(&self) -> Vec<&str> {
        self.observation.iter().chain(&self.quantities).map(|f| f.name.as_str()).collect()
    }
}

fn fields_ok(what: &str, fields: &[Field]) -> Result<(), SpecError> {
    if fields.len() > MAX_FIELDS {
        return Err(SpecError::invalid(what, &format!("has {} fields; at most {MAX_FIELDS}", fields.len())));
    }
    for f in fields {
        let at = format!("{what}.{}", f.name);
        ident(what, &f.name, true)?;
        text(&format!("{at}.meaning"), &f.meaning, false)?;
        text(&format!("{at}.unit"), &f.unit, false)?;
        if let Some((lo, hi)) = f.range {
            // Values are f32 in the guest and in sampling: the bounds and the width must be too.
            let (lo32, hi32) = (lo as f32, hi as f32);
            if !(lo.is_finite() && hi.is_finite() && lo <= hi && (hi32 - lo32).is_finite()) {
                return Err(SpecError::invalid(
                    &format!("{at}.range"),
                    &format!("[{lo}, {hi}] must be finite with low <= high, and its width finite as f32"),
                ));
            }
        }
    }
    Ok(())
}

/// An env id matches `[a-z][a-z0-9_-]*`, a field name `[a-z][a-z0-9_]*` and is not reserved;
/// both at most [`MAX_NAME_BYTES`].
fn ident(what: &str, name: &str, field: bool) -> Result<(), SpecError> {
    let ok_chars =
        name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || (!field && b == b'-'));
    let starts = name.bytes().next().is_some_and(|b| b.is_ascii_lowercase());
    if name.is_empty() || name.len() > MAX_NAME_BYTES || !ok_chars || !starts {
        let allowed = if field { "[a-z][a-z0-9_]*" } else { "[a-z][a-z0-9_-]*" };
        return Err(SpecError::invalid(
            &format!("{what} `{}`", name.escape_debug()),
            &format!("must match {allowed}, at most {MAX_NAME_BYTES} bytes"),
        ));
    }
    if field && (RESERVED_NAMES.contains(&name) || name.starts_with("dycot") || name.starts_with("guest_")) {
        return Err(SpecError::invalid(
            &format!("{what}.{name}"),
            "is reserved (a keyword of Rust or AssemblyScript, or a name the guest prelude defines)",
        ));
    }
    Ok(())
}

/// At most [`MAX_TEXT_BYTES`]; no control characters (newlines only where `newlines`), no
/// line or paragraph separators (they end a line comment in AssemblyScript), no bidirectional
/// overrides, and no `*/` (it would end a block comment).
fn text(what: &str, t: &str, newlines: bool) -> Result<(), SpecError> {
    if t.len() > MAX_TEXT_BYTES {
        return Err(SpecError::invalid(what, &format!("is {} bytes; at most {MAX_TEXT_BYTES}", t.len())));
    }
    let bad = t.chars().find(|&c| {
        (c.is_control() && !(newlines && c == '\n'))
            || matches!(c, '\u{2028}' | '\u{2029}' | '\u{200e}' | '\u{200f}' | '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    });
    if let Some(c) = bad {
        return Err(SpecError::invalid(what, &format!("contains the character U+{:04X}", c as u32)));
    }
    if t.contains("*/") {
        return Err(SpecError::invalid(what, "contains `*/`"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> EnvDescriptor {
        EnvDescriptor {
            id: "tiny".into(),
            reference: "none".into(),
            task: "Keep x near 0.".into(),
            observation: vec![Field::bounded("x", "position", "m", -1.0, 1.0)],
            action: ActionSpace::Discrete { n: 2, meanings: vec!["left".into(), "right".into()] },
            quantities: vec![Field::unbounded("speed", "speed", "m/s")],
            max_episode_steps: 10,
            fitness: "steps".into(),
            success: SuccessCriterion { description: "10 steps".into(), fitness_threshold: 10.0 },
            fitness_key: None,
            builtin_reward: "+1 per step".into(),
        }
    }

    #[test]
    fn a_descriptor_round_trips_through_json() {
        let d = tiny();
        assert_eq!(EnvDescriptor::from_json(&d.to_json()).unwrap(), d);
    }

    #[test]
    fn hostile_descriptors_are_refused_with_the_field_named() {
        let refuse = |edit: &dyn Fn(&mut EnvDescriptor), says: &str| {
            let mut d = tiny();
            edit(&mut d);
            let e = EnvDescriptor::from_json(&serde_json::to_string(&d).unwrap()).unwrap_err().to_string();
            assert!(e.contains(says), "{e} should say {says}");
        };
        refuse(&|d| d.observation[0].name = "x(); } fn evil() {".into(), "must match");
        refuse(&|d| d.observation[0].name = "self".into(), "reserved");
        refuse(&|d| d.observation[0].name = "terminated".into(), "reserved");
        refuse(&|d| d.observation[0].meaning = "a\nfn evil() {}".into(), "U+000A");
        refuse(&|d| d.observation[0].meaning = "a\u{2028}evil()".into(), "U+2028");
        refuse(&|d| d.observation[0].meaning = "a */ evil() /*".into(), "*/");
        refuse(&|d| d.observation[0].range = Some((1.0, -1.0)), "low <= high");
        refuse(&|d| d.observation[0].range = Some((-3e38, 3e38)), "finite as f32");
        refuse(&|d| d.quantities[0].range = Some((-1e39, 1e39)), "finite as f32");
        refuse(&|d| d.action = ActionSpace::Discrete { n: 5000, meanings: vec![String::new(); 5000] }, "1..=4096");
        refuse(&|d| d.quantities[0].name = "x".into(), "unique");
        refuse(&|d| d.action = ActionSpace::Discrete { n: 3, meanings: vec!["a".into()] }, "3 actions");
        refuse(&|d| d.action = ActionSpace::Continuous { dims: vec![] }, "at least one");
        refuse(&|d| d.observation = vec![Field::unbounded("a", "-", "-"); MAX_FIELDS + 1], "at most");
        refuse(&|d| d.observation.clear(), "at least one");
        refuse(&|d| d.max_episode_steps = 0, "at least 1");
        refuse(&|d| d.task = "x".repeat(MAX_TEXT_BYTES + 1), "at most");
        let unknown = tiny().to_json().replacen("\"id\"", "\"evil\": 1, \"id\"", 1);
        assert!(EnvDescriptor::from_json(&unknown).unwrap_err().to_string().contains("unknown field"));
        let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
        assert!(matches!(EnvDescriptor::from_json(&deep), Err(SpecError::Json { .. })));
        assert!(matches!(
            EnvDescriptor::from_json(&" ".repeat(MAX_DESCRIPTOR_BYTES + 1)),
            Err(SpecError::TooLarge { .. })
        ));
        assert!(EnvDescriptor::from_json("{\"id\": 1e999}").is_err());
    }
}
