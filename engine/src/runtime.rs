//! Running reward modules under hard limits.
//!
//! Lifetimes, as in wasmtime's own API: a [`Sandbox`] (one per process or per service) holds
//! the wasmtime `Engine`, the limits and the epoch ticker; a [`RewardModule`] is one compiled,
//! ABI-checked module, shareable across threads; a [`RewardInstance`] is one instance with
//! its own store, memory and per-env state, owned by one env worker. After any trap an
//! instance refuses further work: make a new one from its module.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use dycot_interface::{EnvDescriptor, TransitionFlags};
use wasmtime::{
    Config, Engine, ExternType, InstanceAllocationStrategy, InstancePre, Linker, Memory, Module,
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
                p.total_core_instances(POOL_INSTANCES)
                    .total_memories(POOL_INSTANCES)
                    .total_tables(POOL_INSTANCES)
                    .max_memory_size(limits.memory_bytes);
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
        let mut shared =
            Shared { pre, layout, env: Arc::new(env.clone()), components: Vec::new(), line_map, limits: self.limits };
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
            layout: self.layout,
            env: self.env.clone(),
            components: Vec::new(),
            line_map: self.line_map,
            limits: self.limits,
        }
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
}

/// A batch of transitions in the ABI's record layout, filled by the host.
#[derive(Debug, Clone)]
pub struct TransitionBatch {
    layout: Layout,
    words: Vec<f32>,
}

impl TransitionBatch {
    /// An empty batch for `layout`.
    pub fn new(layout: Layout) -> Self {
        TransitionBatch { layout, words: Vec::new() }
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.words.len() / self.layout.stride()
    }

    /// The record layout.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// No transitions yet.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// Removes all transitions, keeping the allocation.
    pub fn clear(&mut self) {
        self.words.clear();
    }

    /// The records as flat words.
    pub fn words(&self) -> &[f32] {
        &self.words
    }

    /// Appends one record already in the ABI layout (`stride` words).
    pub fn push_record(&mut self, record: &[f32]) {
        assert_eq!(record.len(), self.layout.stride(), "record does not match the layout");
        self.words.extend_from_slice(record);
    }

    /// Appends one transition.
    pub fn push(
        &mut self,
        env_index: usize,
        flags: TransitionFlags,
        obs: &[f32],
        action: &[f32],
        next_obs: &[f32],
        quantities: &[f32],
    ) {
        let (start, stride) = (self.words.len(), self.layout.stride());
        self.words.resize(start + stride, 0.0);
        self.layout.write_record(&mut self.words[start..], env_index, flags, obs, action, next_obs, quantities);
    }
}

/// Rewards and components of one evaluated batch.
#[derive(Debug, Clone, Copy)]
pub struct Outputs<'a> {
    data: &'a [f32],
    stride: usize,
}

impl<'a> Outputs<'a> {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.data.len() / self.stride
    }

    /// No transitions.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Reward of transition `i`.
    pub fn reward(&self, i: usize) -> f32 {
        self.data[i * self.stride]
    }

    /// Component values of transition `i`, in [`RewardModule::components`] order.
    pub fn components(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.stride + 1..(i + 1) * self.stride]
    }

    /// All rewards.
    pub fn rewards(&self) -> impl Iterator<Item = f32> + 'a {
        self.data.iter().step_by(self.stride).copied()
    }
}

/// One instance of a reward module: store, memory and per-env state.
pub struct RewardInstance {
    shared: Arc<Shared>,
    store: Store<GuestState>,
    instance: wasmtime::Instance,
    memory: Memory,
    compute: TypedFunc<i32, i32>,
    reserve: TypedFunc<i32, i32>,
    capacity: usize,
    input_ptr: usize,
    output_ptr: usize,
    outputs: Vec<f32>,
    last_fuel: Option<u64>,
    poisoned: Option<RewardError>,
    coverage_globals: Option<Vec<wasmtime::Global>>,
}

impl RewardInstance {
    fn new(shared: Arc<Shared>) -> Result<Self, RewardError> {
        let limits = shared.limits;
        let mut store = Store::new(shared.pre.module().engine(), GuestState { memory_limit: limits.memory_bytes });
        store.limiter(|s| s as &mut dyn ResourceLimiter);
        if limits.fuel_per_transition.is_some() {
            store.set_fuel(SETUP_FUEL).expect("fuel is enabled");
        }
        if let Some(d) = limits.deadline {
            store.set_epoch_deadline(ticks(d));
        }
        let instance = match shared.pre.instantiate(&mut store) {
            Ok(i) => i,
            Err(e) => return Err(classify(e, None, &shared, limits, 0, "instantiating the module")),
        };
        let memory = instance
            .get_memory(&mut store, "memory")
            .ok_or_else(|| RewardError::Abi { detail: "no memory export".into() })?;
        let typed = |store: &mut Store<GuestState>, name: &str| {
            instance
                .get_typed_func::<i32, i32>(store, name)
                .map_err(|e| RewardError::Abi { detail: format!("`{name}`: {e}") })
        };
        let compute = typed(&mut store, "dycot_compute")?;
        let reserve = typed(&mut store, "dycot_reserve")?;
        Ok(RewardInstance {
            shared,
            store,
            instance,
            memory,
            compute,
            reserve,
            capacity: 0,
            input_ptr: 0,
            output_ptr: 0,
            outputs: Vec::new(),
            last_fuel: None,
            poisoned: None,
            coverage_globals: None,
        })
    }

    fn call<P: wasmtime::WasmParams, R: wasmtime::WasmResults>(
        &mut self,
        name: &str,
        args: P,
    ) -> Result<R, RewardError> {
        let f = self
            .instance
            .get_typed_func::<P, R>(&mut self.store, name)
            .map_err(|e| RewardError::Abi { detail: format!("`{name}`: {e}") })?;
        self.arm(SETUP_FUEL);
        f.call(&mut self.store, args).map_err(|e| classify(e, None, &self.shared, self.shared.limits, 0, name))
    }

    fn call_i32(&mut self, name: &str, args: ()) -> Result<i32, RewardError> {
        self.call::<(), i32>(name, args)
    }

    fn arm(&mut self, fuel: u64) {
        let limits = self.shared.limits;
        if limits.fuel_per_transition.is_some() {
            self.store.set_fuel(fuel).expect("fuel is enabled");
        }
        if let Some(d) = limits.deadline {
            self.store.set_epoch_deadline(ticks(d));
        }
    }

    fn read_bytes(&mut self, ptr: i32, len: i32, max: usize) -> Result<Vec<u8>, RewardError> {
        let (p, n) = (ptr as u32 as usize, len.max(0) as usize);
        let data = self.memory.data(&self.store);
        if n > max || p.checked_add(n).is_none_or(|end| end > data.len()) {
            return Err(RewardError::Abi { detail: format!("guest pointer {p:#x}+{n} is outside its memory") });
        }
        Ok(data[p..p + n].to_vec())
    }

    /// The module's component names.
    pub fn components(&self) -> &[String] {
        &self.shared.components
    }

    /// Reads and clears the coverage an instrumented module
    /// ([`coverage::instrument`](crate::coverage::instrument)) recorded since the last call:
    /// `edges` counters and the operands of the `cmps` comparison sites. Fails with `abi` when
    /// the module does not export them.
    pub fn take_coverage(
        &mut self,
        edges: usize,
        cmps: &[crate::coverage::CmpType],
        out: &mut crate::coverage::Coverage,
    ) -> Result<(), RewardError> {
        use wasmtime::Val;
        if self.coverage_globals.is_none() {
            let mut names: Vec<String> = (0..edges).map(|i| format!("dycot_cov_e{i}")).collect();
            for i in 0..cmps.len() {
                names.extend([format!("dycot_cov_a{i}"), format!("dycot_cov_b{i}"), format!("dycot_cov_h{i}")]);
            }
            let mut globals = Vec::with_capacity(names.len());
            for n in &names {
                let g = self
                    .instance
                    .get_global(&mut self.store, n)
                    .ok_or_else(|| RewardError::Abi { detail: format!("module is not instrumented (no `{n}`)") })?;
                globals.push(g);
            }
            self.coverage_globals = Some(globals);
        }
        let globals = self.coverage_globals.as_ref().expect("set above");
        out.edges.clear();
        out.cmps.clear();
        let as_f64 = |v: Val| match v {
            Val::I32(x) => f64::from(x),
            Val::I64(x) => x as f64,
            Val::F32(x) => f64::from(f32::from_bits(x)),
            Val::F64(x) => f64::from_bits(x),
            _ => f64::NAN,
        };
        for g in &globals[..edges] {
            let Val::I32(hits) = g.get(&mut self.store) else { continue };
            out.edges.push(hits as u32);
            if hits != 0 {
                g.set(&mut self.store, Val::I32(0)).expect("mutable i32 global");
            }
        }
        for site in globals[edges..].chunks_exact(3) {
            let Val::I32(hit) = site[2].get(&mut self.store) else { continue };
            if hit == 0 {
                out.cmps.push(None);
                continue;
            }
            site[2].set(&mut self.store, Val::I32(0)).expect("mutable i32 global");
            let (a, b) = (site[0].get(&mut self.store), site[1].get(&mut self.store));
            out.cmps.push(Some((as_f64(a), as_f64(b))));
        }
        Ok(())
    }

    /// Fuel the last batch consumed, when fuel metering is on.
    pub fn last_fuel(&self) -> Option<u64> {
        self.last_fuel
    }

    /// Computes rewards for `batch` and checks every output is a usable number.
    ///
    /// Copies the batch into guest memory; [`Self::input_mut`] writes records there directly.
    pub fn evaluate(&mut self, batch: &TransitionBatch) -> Result<Outputs<'_>, RewardError> {
        self.records_of(batch)?.evaluate()
    }

    /// Computes rewards for `batch` without checking the outputs (NaN and infinities pass).
    pub fn evaluate_unchecked(&mut self, batch: &TransitionBatch) -> Result<Outputs<'_>, RewardError> {
        self.records_of(batch)?.evaluate_unchecked()
    }

    fn records_of(&mut self, batch: &TransitionBatch) -> Result<InputRecords<'_>, RewardError> {
        if batch.layout != self.shared.layout {
            return Err(RewardError::Misuse {
                detail: format!(
                    "the batch was made for layout {:?}, the module for {:?}",
                    batch.layout, self.shared.layout
                ),
            });
        }
        let mut records = self.input_mut(batch.len())?;
        records.copy_from_slice(batch.words());
        Ok(records)
    }

    /// The guest's input buffer for `n` records (`n × stride` words, the layout of
    /// [`TransitionBatch::push`]), growing the guest's buffers when needed. Write every record
    /// (e.g. with [`Layout::write_record`](crate::abi::Layout::write_record)), then call
    /// [`InputRecords::evaluate`]: this skips the copy [`Self::evaluate`] makes.
    ///
    /// Refused with [`RewardError::Misuse`] when `n` exceeds [`Limits::max_batch`] or the
    /// instance trapped earlier.
    pub fn input_mut(&mut self, n: usize) -> Result<InputRecords<'_>, RewardError> {
        self.check_usable()?;
        let limits = self.shared.limits;
        if n > limits.max_batch || n > i32::MAX as usize {
            return Err(RewardError::Misuse {
                detail: format!(
                    "a batch of {n} transitions exceeds the limit of {}",
                    limits.max_batch.min(i32::MAX as usize)
                ),
            });
        }
        if n > self.capacity {
            self.arm(SETUP_FUEL);
            let r = self.reserve.call(&mut self.store, n as i32);
            let ptr = match r {
                Ok(p) => p,
                Err(e) => return Err(self.trapped(e, 0)),
            };
            self.input_ptr = ptr as u32 as usize;
            self.output_ptr = self.call_i32("dycot_output", ())? as u32 as usize;
            self.capacity = n;
        }
        let (in_bytes, out_bytes) = (n * self.shared.layout.stride() * 4, n * (self.shared.components.len() + 1) * 4);
        let (input_ptr, output_ptr) = (self.input_ptr, self.output_ptr);
        let mem = self.memory.data(&self.store);
        let fits = |p: usize, len: usize| p.checked_add(len).is_some_and(|e| e <= mem.len());
        if !fits(input_ptr, in_bytes) || !fits(output_ptr, out_bytes) {
            return Err(RewardError::Abi { detail: "guest buffers lie outside its memory".into() });
        }
        if mem[input_ptr..].as_ptr().align_offset(std::mem::align_of::<f32>()) != 0 {
            return Err(RewardError::Abi {
                detail: format!("guest input buffer at {input_ptr:#x} is not 4-byte aligned"),
            });
        }
        Ok(InputRecords { instance: self, n, written: false })
    }

    fn check_usable(&self) -> Result<(), RewardError> {
        match &self.poisoned {
            Some(e) => Err(RewardError::Misuse {
                detail: format!("this instance trapped earlier ({e}); instantiate the module again"),
            }),
            None => Ok(()),
        }
    }

    /// The `n` records of the input buffer; bounds and alignment were checked by `input_mut`,
    /// and memory cannot grow while an [`InputRecords`] borrows the instance.
    fn input_words(&self, n: usize) -> &[f32] {
        let bytes = n * self.shared.layout.stride() * 4;
        bytemuck::cast_slice(&self.memory.data(&self.store)[self.input_ptr..self.input_ptr + bytes])
    }

    fn input_words_mut(&mut self, n: usize) -> &mut [f32] {
        let bytes = n * self.shared.layout.stride() * 4;
        let p = self.input_ptr;
        // wasm memory is little-endian, like every host wasmtime runs on with Cranelift here.
        bytemuck::cast_slice_mut(&mut self.memory.data_mut(&mut self.store)[p..p + bytes])
    }

    /// Computes rewards for the `n` records in the input buffer, checking the outputs when
    /// `checked`.
    fn evaluate_records(&mut self, n: usize, checked: bool) -> Result<Outputs<'_>, RewardError> {
        self.run(n)?;
        let out = Outputs { data: &self.outputs, stride: self.shared.components.len() + 1 };
        if checked {
            validate(&out, &self.shared.components, self.shared.limits.max_abs_output)?;
        }
        Ok(out)
    }

    /// Runs `dycot_compute` over the `n` records in the guest's input buffer.
    fn run(&mut self, n: usize) -> Result<(), RewardError> {
        self.check_usable()?;
        let limits = self.shared.limits;
        let stride_out = self.shared.components.len() + 1;
        let out_bytes = n * stride_out * 4;
        let budget = limits.fuel_per_transition.map(|f| f.saturating_mul(n as u64).saturating_add(10_000));
        self.arm(budget.unwrap_or(0));
        let rc = match self.compute.call(&mut self.store, n as i32) {
            Ok(rc) => rc,
            Err(e) => return Err(self.trapped(e, n)),
        };
        self.last_fuel = budget.map(|b| b - self.store.get_fuel().unwrap_or(0));
        if rc != 0 {
            return Err(RewardError::Abi { detail: format!("dycot_compute returned {rc}") });
        }
        let mem = self.memory.data(&self.store);
        let Some(bytes) = mem.get(self.output_ptr..self.output_ptr + out_bytes) else {
            return Err(RewardError::Abi { detail: "guest output buffer lies outside its memory".into() });
        };
        self.outputs.resize(n * stride_out, 0.0);
        bytemuck::cast_slice_mut::<f32, u8>(&mut self.outputs).copy_from_slice(bytes);
        Ok(())
    }

    fn trapped(&mut self, e: wasmtime::Error, n: usize) -> RewardError {
        let message = self.guest_message();
        let err = classify(e, message, &self.shared, self.shared.limits, n, "computing rewards");
        self.poisoned = Some(err.clone());
        err
    }

    /// Reads the guest's panic/abort message, if it left one (`LINE\tTEXT`).
    fn guest_message(&mut self) -> Option<(u32, String)> {
        self.arm(SETUP_FUEL);
        let len = self
            .instance
            .get_typed_func::<(), i32>(&mut self.store, "dycot_message_len")
            .ok()?
            .call(&mut self.store, ())
            .ok()?;
        if len <= 0 {
            return None;
        }
        let ptr = self
            .instance
            .get_typed_func::<(), i32>(&mut self.store, "dycot_message")
            .ok()?
            .call(&mut self.store, ())
            .ok()?;
        let bytes = self.read_bytes(ptr, len, MESSAGE_CAPACITY).ok()?;
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let (line, msg) = text.split_once('\t').unwrap_or(("0", &text));
        Some((line.parse().unwrap_or(0), msg.to_string()))
    }
}

/// The guest's input buffer for one batch, handed out by [`RewardInstance::input_mut`]: it
/// derefs to the `n × stride` words of the batch's records, and evaluating consumes it.
///
/// The buffer is not cleared: until written it holds whatever the previous batch left, so
/// write every record. Because evaluation takes the guard by value and each guard comes from
/// a fresh `input_mut`, records can only be evaluated right after they were written for that
/// batch, once:
///
/// ```compile_fail,E0382
/// # fn f(inst: &mut dycot_engine::RewardInstance) -> Result<(), dycot_engine::RewardError> {
/// let mut records = inst.input_mut(1)?;
/// records.fill(0.0);
/// records.evaluate()?;
/// records.evaluate()?; // the guard was consumed: the records are stale
/// # Ok(()) }
/// ```
///
/// A guard that was never written to is refused with [`RewardError::Misuse`] (for `n > 0`).
#[must_use = "records are only evaluated by `InputRecords::evaluate`"]
pub struct InputRecords<'a> {
    instance: &'a mut RewardInstance,
    n: usize,
    written: bool,
}

impl std::fmt::Debug for InputRecords<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InputRecords").field("records", &self.n).field("written", &self.written).finish()
    }
}

impl<'a> InputRecords<'a> {
    /// Number of records the buffer holds.
    pub fn records(&self) -> usize {
        self.n
    }

    /// Computes rewards for the records and checks every output is a usable number.
    pub fn evaluate(self) -> Result<Outputs<'a>, RewardError> {
        self.finish(true)
    }

    /// Computes rewards for the records without checking the outputs (NaN and infinities
    /// pass).
    pub fn evaluate_unchecked(self) -> Result<Outputs<'a>, RewardError> {
        self.finish(false)
    }

    fn finish(self, checked: bool) -> Result<Outputs<'a>, RewardError> {
        let InputRecords { instance, n, written } = self;
        if !written && n > 0 {
            return Err(RewardError::Misuse {
                detail: format!("none of the {n} records was written: write them into the buffer `input_mut` returns, then evaluate it"),
            });
        }
        instance.evaluate_records(n, checked)
    }
}

impl std::ops::Deref for InputRecords<'_> {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        self.instance.input_words(self.n)
    }
}

impl std::ops::DerefMut for InputRecords<'_> {
    fn deref_mut(&mut self) -> &mut [f32] {
        self.written = true;
        self.instance.input_words_mut(self.n)
    }
}

fn ticks(d: Duration) -> u64 {
    (d.as_nanos() / EPOCH_TICK.as_nanos()).max(1) as u64 + 1
}

/// Checks each reward and component is finite and within `max_abs`.
fn validate(out: &Outputs<'_>, components: &[String], max_abs: f32) -> Result<(), RewardError> {
    // Fast path: one pass over all values (NaN fails `<=`).
    if out.data.iter().all(|v| v.abs() <= max_abs) {
        return Ok(());
    }
    for i in 0..out.len() {
        let check = |v: f32, what: &str| -> Result<(), RewardError> {
            let invalid = if v.is_nan() {
                InvalidKind::Nan
            } else if v.is_infinite() {
                InvalidKind::Inf
            } else if v.abs() > max_abs {
                InvalidKind::Magnitude
            } else {
                return Ok(());
            };
            Err(RewardError::InvalidOutput { invalid, what: what.to_string(), transition: i, value: format!("{v}") })
        };
        check(out.reward(i), "reward")?;
        for (v, name) in out.components(i).iter().zip(components) {
            check(*v, name)?;
        }
    }
    Ok(())
}

/// Turns a wasmtime failure into a typed [`RewardError`], by root cause.
fn classify(
    e: wasmtime::Error,
    message: Option<(u32, String)>,
    shared: &Shared,
    limits: Limits,
    n: usize,
    during: &str,
) -> RewardError {
    let map_line = |l: u32| shared.line_map.and_then(|m| m.to_snippet(l));
    let depth = e.downcast_ref::<WasmBacktrace>().map(|b| b.frames().len()).unwrap_or(0);
    let func = e.downcast_ref::<WasmBacktrace>().and_then(|b| {
        b.frames().iter().find_map(|f| f.func_name().map(pretty_name)).filter(|n| !n.starts_with("dycot_"))
    });
    let in_func = func.map(|f| format!(" (in `{f}`)")).unwrap_or_default();
    let trap = |kind: TrapKind, detail: String, line: Option<u32>| RewardError::Trap { trap: kind, detail, line };
    if let Some(m) = e.downcast_ref::<MemoryLimitExceeded>() {
        return trap(TrapKind::Memory, format!("{m} while {during}{in_func}"), None);
    }
    if let Some((line, msg)) = message {
        let line = map_line(line);
        let at = line.map(|l| format!("line {l}: ")).unwrap_or_default();
        return trap(TrapKind::Panic, format!("{at}panicked: {msg}"), line);
    }
    let Some(code) = e.downcast_ref::<Trap>() else {
        let text = format!("{e:#}");
        if text.contains("growing memory") || text.contains("memory") && text.contains("limit") {
            return trap(TrapKind::Memory, format!("{text} while {during}"), None);
        }
        return trap(TrapKind::Other, format!("{text} while {during}"), None);
    };
    let per = limits.fuel_per_transition.unwrap_or(0);
    match code {
        Trap::OutOfFuel => trap(
            TrapKind::Fuel,
            format!("used the whole fuel budget ({per} per transition, {n} transitions){in_func}: an endless loop, or far too much work per step"),
            None,
        ),
        Trap::Interrupt => trap(
            TrapKind::Deadline,
            format!("ran past the {:.1} s deadline{in_func}", limits.deadline.unwrap_or_default().as_secs_f64()),
            None,
        ),
        Trap::StackOverflow => trap(TrapKind::StackOverflow, format!("call stack exhausted at depth {depth}{in_func}: unbounded recursion?"), None),
        // A Rust guest keeps large locals on a shadow stack in linear memory; running off its
        // end shows up as an out-of-bounds access deep in a recursion.
        Trap::MemoryOutOfBounds if depth >= 64 => trap(
            TrapKind::StackOverflow,
            format!("guest stack exhausted at call depth {depth}{in_func}: unbounded recursion?"),
            None,
        ),
        Trap::MemoryOutOfBounds => trap(TrapKind::OutOfBounds, format!("memory access out of bounds{in_func}"), None),
        Trap::UnreachableCodeReached => trap(TrapKind::Unreachable, format!("reached `unreachable`{in_func}"), None),
        Trap::IntegerDivisionByZero => trap(TrapKind::Arithmetic, format!("integer division by zero{in_func}"), None),
        Trap::IntegerOverflow => trap(TrapKind::Arithmetic, format!("integer overflow{in_func}"), None),
        Trap::BadConversionToInteger => trap(TrapKind::Arithmetic, format!("invalid float-to-integer conversion{in_func}"), None),
        other => trap(TrapKind::Other, format!("{other}{in_func}")
            , None),
    }
}

/// A guest function name as a reader would write it (`down`, `compiler_builtins::mem::memset`).
fn pretty_name(raw: &str) -> String {
    let d = format!("{:#}", rustc_demangle::demangle(raw));
    let d = d.strip_prefix("reward::").unwrap_or(&d);
    d.strip_prefix("reward/").unwrap_or(d).to_string()
}
