//! Running reward modules under hard limits.
//!
//! Lifetimes, as in wasmtime's own API: a [`Sandbox`] (one per process or per service) holds
//! the wasmtime `Engine`, the limits and the epoch ticker; a [`RewardModule`] is one compiled,
//! ABI-checked module, shareable across threads; a [`RewardInstance`] is one instance with
//! its own store, memory and per-env state, owned by one env worker. After any trap an
//! instance refuses further work: make a new one from its module.

mod batch;
mod instance;

pub use batch::{InputRecords, Outputs, TransitionBatch};
pub use instance::RewardInstance;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use dycot_interface::{EnvDescriptor, TransitionFlags};
use wasmtime::{
    Config, Engine, ExternType, InstanceAllocationStrategy, InstancePre, Linker, Memory, Module, ModuleExport,
    PoolingAllocationConfig, ResourceLimiter, Store, Trap, TypedFunc, ValType, WasmBacktrace,
};

use crate::abi::{Layout, ABI_VERSION, MESSAGE_CAPACITY, REQUIRED_EXPORTS};
use crate::compile::CompiledReward;
use crate::error::{InvalidKind, RewardError, TrapKind};
use crate::snippet::LineMap;

/// Hard limits for running reward code.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Fuel (roughly, wasm instructions) allowed per transition; a batch of `n` gets
    /// `n` times this. `None` turns fuel metering off.
    pub fuel_per_transition: Option<u64>,
    /// Wall-clock backstop per call (epoch interruption). `None` turns it off.
    pub deadline: Option<Duration>,
    /// Largest linear memory a module may grow to, bytes.
    pub memory_bytes: usize,
    /// Largest native stack wasm code may use, bytes.
    pub max_wasm_stack: usize,
    /// Outputs with a larger magnitude are refused as [`InvalidKind::Magnitude`].
    pub max_abs_output: f32,
    /// Largest batch one call may carry.
    pub max_batch: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            fuel_per_transition: Some(100_000),
            deadline: Some(Duration::from_secs(2)),
            memory_bytes: crate::compile::DEFAULT_MEMORY_BYTES,
            max_wasm_stack: 512 << 10,
            max_abs_output: 1e6,
            max_batch: 1 << 16,
        }
    }
}

/// How often the epoch ticker advances.
const EPOCH_TICK: Duration = Duration::from_millis(5);
/// Fuel for instantiation and the ABI's small calls.
const SETUP_FUEL: u64 = 50_000_000;

struct Ticker {
    stop: Arc<AtomicBool>,
}

impl Drop for Ticker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// The wasmtime engine, its configuration and the limits every module runs under.
#[derive(Clone)]
pub struct Sandbox {
    engine: Engine,
    limits: Limits,
    pooling: bool,
    _ticker: Option<Arc<Ticker>>,
}

impl std::fmt::Debug for Sandbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sandbox").field("limits", &self.limits).field("pooling", &self.pooling).finish()
    }
}

/// How many instances the pooling allocator keeps slots for.
const POOL_INSTANCES: u32 = 256;
/// Bytes of each pooled memory and table kept resident between instances.
const KEEP_RESIDENT: usize = 1 << 20;

impl Sandbox {
    /// A sandbox with `limits`; uses the pooling allocator where the host allows it.
    pub fn new(limits: Limits) -> Result<Self, RewardError> {
        Self::with_pooling(limits, true)
    }

    /// A sandbox with `limits`, with (where the host allows it) or without the pooling
    /// instance allocator.
    pub fn with_pooling(limits: Limits, want_pooling: bool) -> Result<Self, RewardError> {
        let build = |pooling: bool| {
            let mut c = Config::new();
            c.consume_fuel(limits.fuel_per_transition.is_some())
                .epoch_interruption(limits.deadline.is_some())
                .max_wasm_stack(limits.max_wasm_stack)
                .wasm_backtrace_max_frames(std::num::NonZeroUsize::new(256))
                .cranelift_opt_level(wasmtime::OptLevel::Speed);
            if pooling {
                let mut p = PoolingAllocationConfig::new();
                // Two memories per module: the guest's and, when instrumented, its coverage.
                p.total_core_instances(POOL_INSTANCES)
                    .max_memories_per_module(2)
                    .total_memories(2 * POOL_INSTANCES)
                    .total_tables(POOL_INSTANCES)
                    .max_memory_size(limits.memory_bytes);
                // A slot freed by a short-lived instance (the fuzzer makes one per batch) is
                // zeroed in place up to this size instead of given back to the kernel, so the
                // next instance does not fault its pages in again: 10 s of guided fuzzing
                // 7.8-10.5M -> 9.9-14.0M transitions (README, "The sandbox and the fuzzer").
                p.linear_memory_keep_resident(KEEP_RESIDENT).table_keep_resident(KEEP_RESIDENT);
                // Where the kernel has PAGEMAP_SCAN (Linux 6.7+), only the pages an instance
                // touched are reset, not the whole resident megabyte.
                p.pagemap_scan(wasmtime::Enabled::Auto);
                c.allocation_strategy(InstanceAllocationStrategy::Pooling(p));
            }
            Engine::new(&c)
        };
        let (engine, pooling) = match build(want_pooling) {
            Ok(e) => (e, want_pooling),
            Err(_) => (
                build(false).map_err(|e| RewardError::Abi { detail: format!("cannot configure wasmtime: {e}") })?,
                false,
            ),
        };
        let ticker = limits.deadline.map(|_| {
            let stop = Arc::new(AtomicBool::new(false));
            let (engine, flag) = (engine.clone(), stop.clone());
            std::thread::Builder::new()
                .name("dycot-epoch".into())
                .spawn(move || {
                    while !flag.load(Ordering::Relaxed) {
                        std::thread::sleep(EPOCH_TICK);
                        engine.increment_epoch();
                    }
                })
                .expect("spawn epoch ticker");
            Arc::new(Ticker { stop })
        });
        Ok(Sandbox { engine, limits, pooling, _ticker: ticker })
    }

    /// The limits modules run under.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Whether instances come from the pooling allocator.
    pub fn pooling(&self) -> bool {
        self.pooling
    }

    /// Loads a compiled snippet for env `env`, checking the ABI.
    pub fn load(&self, compiled: &CompiledReward, env: &EnvDescriptor) -> Result<RewardModule, RewardError> {
        let m = self.load_wasm(&compiled.wasm, env, Some(compiled.line_map))?;
        if m.components() != compiled.components.as_slice() {
            return Err(RewardError::Abi {
                detail: format!(
                    "module declares components {:?}, the snippet {:?}",
                    m.components(),
                    compiled.components
                ),
            });
        }
        Ok(m)
    }

    /// Loads raw wasm bytes (any producer) for env `env`, checking the ABI: no imports, the
    /// required exports with their types, the ABI version and the env's layout hash.
    pub fn load_wasm(
        &self,
        wasm: &[u8],
        env: &EnvDescriptor,
        line_map: Option<LineMap>,
    ) -> Result<RewardModule, RewardError> {
        check_memories(wasm, self.limits.memory_bytes)?;
        let module = Module::new(&self.engine, wasm)
            .map_err(|e| RewardError::Abi { detail: format!("not a valid wasm module: {e}") })?;
        if let Some(imp) = module.imports().next() {
            let what = match imp.ty() {
                ExternType::Func(_) => "function",
                ExternType::Memory(_) => "memory",
                ExternType::Table(_) => "table",
                ExternType::Global(_) => "global",
                _ => "item",
            };
            return Err(RewardError::Abi {
                detail: format!(
                    "module imports {what} `{}.{}`; reward modules may import nothing",
                    imp.module(),
                    imp.name()
                ),
            });
        }
        check_exports(&module)?;
        let pre = Linker::<GuestState>::new(&self.engine)
            .instantiate_pre(&module)
            .map_err(|e| RewardError::Abi { detail: format!("cannot pre-instantiate: {e}") })?;
        let layout = Layout::of(env);
        let exports = Exports::of(&module)?;
        let mut shared = Shared {
            pre,
            exports,
            layout,
            env: Arc::new(env.clone()),
            components: Vec::new(),
            line_map,
            limits: self.limits,
        };
        // One probe instance reads the module's declarations.
        let mut probe = RewardInstance::new(Arc::new(shared.clone_without_components()))?;
        let version = probe.call_i32("dycot_abi_version", ())?;
        if version != ABI_VERSION {
            return Err(RewardError::Abi { detail: format!("module speaks ABI v{version}, this host v{ABI_VERSION}") });
        }
        let hash: i64 = probe.call("dycot_layout_hash", ())?;
        if hash != layout.hash {
            return Err(RewardError::Abi {
                detail: format!(
                    "module was built for another env layout (hash {hash:#x}, `{}` has {:#x})",
                    env.id, layout.hash
                ),
            });
        }
        let count = probe.call_i32("dycot_component_count", ())?;
        let ptr = probe.call_i32("dycot_component_names", ())?;
        let len = probe.call_i32("dycot_component_names_len", ())?;
        let names = probe.read_bytes(ptr, len, 64 * 1024)?;
        let names = String::from_utf8(names)
            .map_err(|_| RewardError::Abi { detail: "component names are not UTF-8".into() })?;
        let components: Vec<String> =
            if names.is_empty() { Vec::new() } else { names.split('\n').map(str::to_string).collect() };
        if components.len() != count.max(0) as usize || components.iter().any(|c| !crate::scan::valid_component_name(c))
        {
            return Err(RewardError::Abi {
                detail: format!("component table is inconsistent ({count} declared, names {components:?})"),
            });
        }
        shared.components = components;
        Ok(RewardModule { shared: Arc::new(shared) })
    }
}

/// A reward module defines one memory, its `memory` export, whose initial size is within
/// `limit` bytes; the only second memory allowed is the fixed-size coverage memory
/// [`coverage::instrument`](crate::coverage::instrument) adds, so no module gets more memory
/// than the limit through a second one.
fn check_memories(wasm: &[u8], limit: usize) -> Result<(), RewardError> {
    use wasmparser::{ExternalKind, Payload};
    let abi = |detail: String| RewardError::Abi { detail };
    let invalid = |e: wasmparser::BinaryReaderError| abi(format!("not a valid wasm module: {e}"));
    let (mut memories, mut exports) = (Vec::new(), Vec::new());
    for payload in wasmparser::Parser::new(0).parse_all(wasm) {
        match payload.map_err(invalid)? {
            Payload::MemorySection(r) => {
                for m in r.into_iter().take(3) {
                    memories.push(m.map_err(invalid)?);
                }
            }
            Payload::ExportSection(r) => {
                for e in r {
                    let e = e.map_err(invalid)?;
                    if e.kind == ExternalKind::Memory {
                        exports.push((e.name.to_string(), e.index as usize));
                    }
                }
            }
            _ => {}
        }
    }
    let index_of = |name: &str| exports.iter().find(|(n, _)| n == name).map(|(_, i)| *i);
    for m in &memories {
        let page = 1u64.checked_shl(m.page_size_log2.unwrap_or(16)).unwrap_or(u64::MAX);
        let initial = m.initial.saturating_mul(page);
        if initial > limit as u64 {
            return Err(abi(format!("module declares {initial} bytes of initial memory; the limit is {limit} bytes")));
        }
    }
    match memories.len() {
        1 if index_of(crate::coverage::COVERAGE_MEMORY).is_some() => Err(abi(format!(
            "module exports its only memory as `{}`, the name of the fuzzer's coverage memory",
            crate::coverage::COVERAGE_MEMORY
        ))),
        1 => Ok(()),
        2 => {
            let cov = index_of(crate::coverage::COVERAGE_MEMORY).and_then(|i| memories.get(i).map(|m| (i, m)));
            match cov {
                Some((i, m))
                    if m.maximum == Some(m.initial)
                        && m.initial <= crate::coverage::MAX_COVERAGE_PAGES
                        && index_of("memory").is_some_and(|j| j != i) =>
                {
                    Ok(())
                }
                _ => Err(abi(format!(
                    "module defines 2 memories; the second must be the fixed-size `{}` memory of at most {} pages",
                    crate::coverage::COVERAGE_MEMORY,
                    crate::coverage::MAX_COVERAGE_PAGES
                ))),
            }
        }
        n => Err(abi(format!(
            "module defines {n}{} memories; reward modules define one",
            if n > 2 { " or more" } else { "" }
        ))),
    }
}

fn check_exports(module: &Module) -> Result<(), RewardError> {
    let missing = |name: &str, why: &str| RewardError::Abi { detail: format!("export `{name}` {why}") };
    match module.get_export("memory") {
        Some(ExternType::Memory(m)) if !m.is_64() => {}
        Some(_) => return Err(missing("memory", "must be a 32-bit memory")),
        None => return Err(missing("memory", "is missing")),
    }
    for name in REQUIRED_EXPORTS {
        let Some(ExternType::Func(f)) = module.get_export(name) else {
            return Err(missing(name, "is missing (not a function)"));
        };
        let params: Vec<ValType> = f.params().collect();
        let results: Vec<ValType> = f.results().collect();
        let want_params = matches!(*name, "dycot_reserve" | "dycot_compute") as usize;
        let result_ok = match *name {
            "dycot_layout_hash" => results.len() == 1 && results[0].is_i64(),
            _ => results.len() == 1 && results[0].is_i32(),
        };
        if params.len() != want_params || !params.iter().all(|p| p.is_i32()) || !result_ok {
            return Err(missing(name, "has the wrong signature"));
        }
    }
    Ok(())
}

/// Per-store host state: the memory limiter.
struct GuestState {
    memory_limit: usize,
}

/// Raised by the limiter when linear memory would grow past the limit.
#[derive(Debug)]
struct MemoryLimitExceeded {
    desired: usize,
    limit: usize,
}

impl std::fmt::Display for MemoryLimitExceeded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "linear memory would grow to {} KiB, over the {} KiB limit", self.desired >> 10, self.limit >> 10)
    }
}

impl std::error::Error for MemoryLimitExceeded {}

impl ResourceLimiter for GuestState {
    fn memory_growing(&mut self, _current: usize, desired: usize, _max: Option<usize>) -> wasmtime::Result<bool> {
        if desired > self.memory_limit {
            return Err(wasmtime::Error::new(MemoryLimitExceeded { desired, limit: self.memory_limit }));
        }
        Ok(true)
    }

    fn table_growing(&mut self, _current: usize, desired: usize, _max: Option<usize>) -> wasmtime::Result<bool> {
        Ok(desired <= 1 << 16)
    }
}

struct Shared {
    pre: InstancePre<GuestState>,
    exports: Exports,
    layout: Layout,
    env: Arc<EnvDescriptor>,
    components: Vec<String>,
    line_map: Option<LineMap>,
    limits: Limits,
}

impl Shared {
    fn clone_without_components(&self) -> Shared {
        Shared {
            pre: self.pre.clone(),
            exports: self.exports.clone(),
            layout: self.layout,
            env: self.env.clone(),
            components: Vec::new(),
            line_map: self.line_map,
            limits: self.limits,
        }
    }
}

/// The exports every instance uses, resolved once per module: an instance looks them up by
/// index, not by name.
#[derive(Clone)]
struct Exports {
    memory: ModuleExport,
    compute: ModuleExport,
    reserve: ModuleExport,
}

impl Exports {
    fn of(module: &Module) -> Result<Exports, RewardError> {
        let index = |name: &str| {
            module.get_export_index(name).ok_or_else(|| RewardError::Abi { detail: format!("no `{name}` export") })
        };
        Ok(Exports { memory: index("memory")?, compute: index("dycot_compute")?, reserve: index("dycot_reserve")? })
    }
}

/// A compiled, ABI-checked reward module; cheap to instantiate, shareable across threads.
#[derive(Clone)]
pub struct RewardModule {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for RewardModule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RewardModule")
            .field("env", &self.shared.env.id)
            .field("components", &self.shared.components)
            .finish()
    }
}

impl RewardModule {
    /// Component names, in the order outputs report them.
    pub fn components(&self) -> &[String] {
        &self.shared.components
    }

    /// The transition layout the module was built for.
    pub fn layout(&self) -> Layout {
        self.shared.layout
    }

    /// The env the module was built for.
    pub fn env(&self) -> &EnvDescriptor {
        &self.shared.env
    }

    /// A fresh instance with empty per-env state.
    pub fn instantiate(&self) -> Result<RewardInstance, RewardError> {
        RewardInstance::new(self.shared.clone())
    }

    /// Where in `batch` the evaluation that failed with `error` went wrong: the transition
    /// an invalid output names, or for a trap (which does not say where in a batch it
    /// happened) the transition a fresh instance fails at when the batch is replayed one
    /// transition per call (the instance keeps its state across calls as it does within a
    /// batch, and only the failing call traps). `None` for other errors, and for a trap the
    /// replay does not reproduce (one that depended on state from earlier batches).
    pub fn failing_transition(&self, error: &RewardError, batch: &TransitionBatch) -> Option<usize> {
        match error {
            RewardError::InvalidOutput { transition, .. } => return Some(*transition),
            RewardError::Trap { .. } => {}
            _ => return None,
        }
        let mut inst = self.instantiate().ok()?;
        let mut one = TransitionBatch::new(batch.layout());
        for (i, record) in batch.words().chunks_exact(batch.layout().stride()).enumerate() {
            one.clear();
            one.push_record(record);
            if inst.evaluate(&one).is_err() {
                return Some(i);
            }
        }
        None
    }
}
