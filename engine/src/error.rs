//! Typed failures of untrusted reward code, each precise enough for the Repair stage.

use serde::Serialize;

/// How serious a compiler diagnostic is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// The snippet does not compile.
    Error,
    /// It compiles; the compiler still points at something.
    Warning,
}

impl Level {
    /// `error` or `warning`.
    pub fn as_str(self) -> &'static str {
        match self {
            Level::Error => "error",
            Level::Warning => "warning",
        }
    }
}

/// One compiler diagnostic, mapped back to the snippet's own lines.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diagnostic {
    /// Error or warning.
    pub level: Level,
    /// Compiler code such as `E0425` or `TS2304`, when given.
    pub code: Option<String>,
    /// The compiler's message.
    pub message: String,
    /// 1-based line in the snippet; `None` when the compiler pointed into generated code.
    pub line: Option<u32>,
    /// 1-based column in the snippet, when known.
    pub column: Option<u32>,
}

impl std::fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.line {
            Some(l) => write!(f, "line {l}: ")?,
            None => write!(f, "(generated code): ")?,
        }
        write!(f, "{}", self.level.as_str())?;
        if let Some(c) = &self.code {
            write!(f, "[{c}]")?;
        }
        write!(f, ": {}", self.message)
    }
}

/// Why a module trapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrapKind {
    /// The fuel budget (instructions) for the batch ran out.
    Fuel,
    /// The wall-clock deadline passed (epoch interruption).
    Deadline,
    /// Linear memory would grow beyond the memory limit.
    Memory,
    /// Call depth exceeded the stack limit (wasm stack or the guest's shadow stack).
    StackOverflow,
    /// Guest code panicked (Rust `panic!`, failed `unwrap`, index out of range; AS `abort`).
    Panic,
    /// An `unreachable` instruction without a panic message.
    Unreachable,
    /// A load or store outside linear memory.
    OutOfBounds,
    /// Integer division by zero or overflow, or an invalid float-to-int conversion.
    Arithmetic,
    /// Any other trap.
    Other,
}

impl TrapKind {
    /// Stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            TrapKind::Fuel => "fuel",
            TrapKind::Deadline => "deadline",
            TrapKind::Memory => "memory",
            TrapKind::StackOverflow => "stack_overflow",
            TrapKind::Panic => "panic",
            TrapKind::Unreachable => "unreachable",
            TrapKind::OutOfBounds => "out_of_bounds",
            TrapKind::Arithmetic => "arithmetic",
            TrapKind::Other => "other",
        }
    }
}

/// Which kind of invalid number a reward produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InvalidKind {
    /// Not a number.
    Nan,
    /// Positive or negative infinity.
    Inf,
    /// Finite but larger in magnitude than the configured bound.
    Magnitude,
}

impl InvalidKind {
    /// Stable snake-case name (`nan`, `inf`, `magnitude`).
    pub fn as_str(self) -> &'static str {
        match self {
            InvalidKind::Nan => "nan",
            InvalidKind::Inf => "inf",
            InvalidKind::Magnitude => "magnitude",
        }
    }
}

/// Which limit stopped a compiler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum LimitResource {
    /// Its wall-clock time.
    #[serde(rename = "time")]
    Time,
    /// Its address space.
    #[serde(rename = "memory")]
    Memory,
    /// Its stack (nesting too deep).
    #[serde(rename = "stack")]
    Stack,
    /// The size of a file it wrote.
    #[serde(rename = "output size")]
    OutputSize,
    /// The size of the module it produced.
    #[serde(rename = "module size")]
    ModuleSize,
    /// The linear memory the module declares.
    #[serde(rename = "declared memory")]
    DeclaredMemory,
}

impl LimitResource {
    /// The name in messages and JSON (`time`, `output size`, …).
    pub fn as_str(self) -> &'static str {
        match self {
            LimitResource::Time => "time",
            LimitResource::Memory => "memory",
            LimitResource::Stack => "stack",
            LimitResource::OutputSize => "output size",
            LimitResource::ModuleSize => "module size",
            LimitResource::DeclaredMemory => "declared memory",
        }
    }
}

/// The class of a [`RewardError`], as its JSON `kind` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// [`RewardError::Rejected`].
    Rejected,
    /// [`RewardError::Compile`].
    Compile,
    /// [`RewardError::CompilerLimit`].
    CompilerLimit,
    /// [`RewardError::Abi`].
    Abi,
    /// [`RewardError::Trap`].
    Trap,
    /// [`RewardError::InvalidOutput`].
    InvalidOutput,
    /// [`RewardError::Toolchain`].
    Toolchain,
    /// [`RewardError::CompilerCrash`].
    CompilerCrash,
    /// [`RewardError::Jail`].
    Jail,
    /// [`RewardError::Io`].
    Io,
    /// [`RewardError::Misuse`].
    Misuse,
    /// [`RewardError::Descriptor`].
    Descriptor,
}

impl ErrorKind {
    /// Every class.
    pub const ALL: [ErrorKind; 12] = [
        ErrorKind::Rejected,
        ErrorKind::Compile,
        ErrorKind::CompilerLimit,
        ErrorKind::Abi,
        ErrorKind::Trap,
        ErrorKind::InvalidOutput,
        ErrorKind::Toolchain,
        ErrorKind::CompilerCrash,
        ErrorKind::Jail,
        ErrorKind::Io,
        ErrorKind::Misuse,
        ErrorKind::Descriptor,
    ];

    /// Stable snake-case name (`rejected`, `compile`, `trap`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::Rejected => "rejected",
            ErrorKind::Compile => "compile",
            ErrorKind::CompilerLimit => "compiler_limit",
            ErrorKind::Abi => "abi",
            ErrorKind::Trap => "trap",
            ErrorKind::InvalidOutput => "invalid_output",
            ErrorKind::Toolchain => "toolchain",
            ErrorKind::CompilerCrash => "compiler_crash",
            ErrorKind::Jail => "jail",
            ErrorKind::Io => "io",
            ErrorKind::Misuse => "misuse",
            ErrorKind::Descriptor => "descriptor",
        }
    }

    /// The class named `name`.
    pub fn parse(name: &str) -> Option<ErrorKind> {
        ErrorKind::ALL.into_iter().find(|k| k.as_str() == name)
    }
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Everything that can go wrong with a reward snippet, from source to output.
#[derive(Debug, Clone, PartialEq, thiserror::Error, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RewardError {
    /// A forbidden construct was found before compiling.
    #[error("line {line}: `{construct}` is not allowed in reward code ({why})")]
    Rejected {
        /// The construct, e.g. `include_str!` or `unsafe`.
        construct: String,
        /// 1-based snippet line.
        line: u32,
        /// Why it is refused.
        why: String,
    },
    /// The compiler refused the snippet.
    #[error("compile failed:\n{}", .diagnostics.iter().filter(|d| d.level == Level::Error).map(|d| d.to_string()).collect::<Vec<_>>().join("\n"))]
    Compile {
        /// Errors (and warnings) in snippet coordinates.
        diagnostics: Vec<Diagnostic>,
    },
    /// The compiler ran out of time or memory (e.g. a const-evaluation loop, a macro bomb).
    #[error("compiler {} limit exceeded ({detail})", .resource.as_str())]
    CompilerLimit {
        /// The limit.
        resource: LimitResource,
        /// The limit that was hit.
        detail: String,
    },
    /// The module does not follow the guest ABI.
    #[error("ABI violation: {detail}")]
    Abi {
        /// What is wrong (an import, a missing export, a version or layout mismatch).
        detail: String,
    },
    /// The module trapped while computing rewards.
    #[error("trap ({}): {detail}", .trap.as_str())]
    Trap {
        /// The trap class.
        trap: TrapKind,
        /// What happened, with the snippet line where known.
        detail: String,
        /// 1-based snippet line, where known.
        line: Option<u32>,
    },
    /// The module returned a value that cannot be used as a reward.
    #[error("invalid output: {value} ({what}) for transition {transition}")]
    InvalidOutput {
        /// NaN, inf or magnitude.
        invalid: InvalidKind,
        /// `reward` or the component's name.
        what: String,
        /// Index of the transition in the batch.
        transition: usize,
        /// The offending value, as text.
        value: String,
    },
    /// A toolchain is missing or broken.
    #[error("{detail}")]
    Toolchain {
        /// What is missing and how to install it.
        detail: String,
    },
    /// The compiler was killed by a signal it did not get from a limit, or left output that is
    /// not a module file of its own (a link, a hard link, a FIFO, a device, another owner's
    /// file): a compiler crash or a compromised compiler. Nothing of such output is read.
    #[error("the compiler crashed ({name}{}){}", .signal.map(|s| format!(", signal {s}")).unwrap_or_default(), if .detail.is_empty() { String::new() } else { format!(": {}", .detail) })]
    CompilerCrash {
        /// The signal number, when a signal ended it.
        signal: Option<i32>,
        /// The signal's name (`SIGSEGV`), or `bad_output` for output that is not a plain file.
        name: String,
        /// The compiler's last words, or what was wrong with its output.
        detail: String,
    },
    /// The compiler jail cannot be set up, so nothing untrusted is compiled.
    #[error("compiler jail: {detail}")]
    Jail {
        /// Why, and how to proceed.
        detail: String,
    },
    /// Host-side I/O failure (scratch directory, cache).
    #[error("I/O: {detail}")]
    Io {
        /// The failed operation.
        detail: String,
    },
    /// The env descriptor the snippet is to be built for is not usable (names, texts or sizes
    /// that the generated prelude cannot carry). Not the reward code's fault, so not for Repair.
    #[error("{detail}")]
    Descriptor {
        /// What `dycot_interface::EnvDescriptor::validate` found.
        detail: String,
    },
    /// The host used the API wrongly: a batch over the limit, a batch for another layout, an
    /// instance reused after it trapped. Not the reward code's fault, so not for Repair.
    #[error("misuse of the reward API: {detail}")]
    Misuse {
        /// What the caller did wrong and what to do instead.
        detail: String,
    },
}

impl RewardError {
    /// The failure class, as the JSON `kind` names it.
    pub fn kind(&self) -> ErrorKind {
        match self {
            RewardError::Rejected { .. } => ErrorKind::Rejected,
            RewardError::Compile { .. } => ErrorKind::Compile,
            RewardError::CompilerLimit { .. } => ErrorKind::CompilerLimit,
            RewardError::Abi { .. } => ErrorKind::Abi,
            RewardError::Trap { .. } => ErrorKind::Trap,
            RewardError::InvalidOutput { .. } => ErrorKind::InvalidOutput,
            RewardError::Toolchain { .. } => ErrorKind::Toolchain,
            RewardError::CompilerCrash { .. } => ErrorKind::CompilerCrash,
            RewardError::Jail { .. } => ErrorKind::Jail,
            RewardError::Io { .. } => ErrorKind::Io,
            RewardError::Misuse { .. } => ErrorKind::Misuse,
            RewardError::Descriptor { .. } => ErrorKind::Descriptor,
        }
    }

    /// The error as JSON, as every command and route answers it: `kind`, the variant's fields
    /// and `message`, the text a person reads.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("a reward error serialises");
        v["message"] = self.to_string().into();
        v
    }

    pub(crate) fn io(what: impl std::fmt::Display, e: std::io::Error) -> Self {
        RewardError::Io { detail: format!("{what}: {e}") }
    }
}
