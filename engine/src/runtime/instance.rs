//! One instance of a reward module: its store, memory and per-env state; evaluation under
//! fuel, the epoch deadline and the memory limit, output validation, and traps classified.

use super::*;

/// One instance of a reward module: store, memory and per-env state.
pub struct RewardInstance {
    pub(super) shared: Arc<Shared>,
    pub(super) store: Store<GuestState>,
    pub(super) instance: wasmtime::Instance,
    pub(super) memory: Memory,
    pub(super) compute: TypedFunc<i32, i32>,
    pub(super) reserve: TypedFunc<i32, i32>,
    pub(super) capacity: usize,
    pub(super) input_ptr: usize,
    pub(super) output_ptr: usize,
    pub(super) last_fuel: Option<u64>,
    pub(super) poisoned: Option<RewardError>,
    pub(super) coverage_memory: Option<Memory>,
}

impl RewardInstance {
    pub(super) fn new(shared: Arc<Shared>) -> Result<Self, RewardError> {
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
        let exports = &shared.exports;
        let memory = instance
            .get_module_export(&mut store, &exports.memory)
            .and_then(|e| e.into_memory())
            .ok_or_else(|| RewardError::Abi { detail: "`memory` is not a memory".into() })?;
        let typed = |store: &mut Store<GuestState>, export: &ModuleExport, name: &str| {
            instance
                .get_module_export(&mut *store, export)
                .and_then(|e| e.into_func())
                .ok_or_else(|| RewardError::Abi { detail: format!("`{name}` is not a function") })?
                .typed::<i32, i32>(&*store)
                .map_err(|e| RewardError::Abi { detail: format!("`{name}`: {e}") })
        };
        let compute = typed(&mut store, &exports.compute, "dycot_compute")?;
        let reserve = typed(&mut store, &exports.reserve, "dycot_reserve")?;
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
            last_fuel: None,
            poisoned: None,
            coverage_memory: None,
        })
    }

    pub(super) fn call<P: wasmtime::WasmParams, R: wasmtime::WasmResults>(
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

    pub(super) fn call_i32(&mut self, name: &str, args: ()) -> Result<i32, RewardError> {
        self.call::<(), i32>(name, args)
    }

    pub(super) fn arm(&mut self, fuel: u64) {
        let limits = self.shared.limits;
        if limits.fuel_per_transition.is_some() {
            self.store.set_fuel(fuel).expect("fuel is enabled");
        }
        if let Some(d) = limits.deadline {
            self.store.set_epoch_deadline(ticks(d));
        }
    }

    pub(super) fn read_bytes(&mut self, ptr: i32, len: i32, max: usize) -> Result<Vec<u8>, RewardError> {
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
    /// `edges` counters and the operands of the `cmps` comparison sites, read from its coverage
    /// memory as one slice. Fails with `abi` when the module has no such memory or it is too
    /// small for them.
    pub fn take_coverage(
        &mut self,
        edges: usize,
        cmps: &[crate::coverage::CmpType],
        out: &mut crate::coverage::Coverage,
    ) -> Result<(), RewardError> {
        use crate::coverage::{coverage_bytes, edge_offset, CmpType, COVERAGE_MEMORY};
        let memory = match self.coverage_memory {
            Some(m) => m,
            None => {
                let m = self.instance.get_memory(&mut self.store, COVERAGE_MEMORY).ok_or_else(|| RewardError::Abi {
                    detail: format!("module is not instrumented (no `{COVERAGE_MEMORY}` memory)"),
                })?;
                self.coverage_memory = Some(m);
                m
            }
        };
        let too_small = || RewardError::Abi {
            detail: format!("the coverage memory is too small for {edges} edges and {} comparisons", cmps.len()),
        };
        let bytes = coverage_bytes(edges, cmps.len()).ok_or_else(too_small)?;
        let Some(data) = memory.data_mut(&mut self.store).get_mut(..bytes) else { return Err(too_small()) };
        let word = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
        let dword = |at: usize| u64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"));
        out.edges.clear();
        out.edges.extend((0..edges).map(|i| word(edge_offset(cmps.len()) + 4 * i)));
        out.cmps.clear();
        out.cmps.extend(cmps.iter().enumerate().map(|(i, t)| {
            let at = i * crate::coverage::CMP_SITE_BYTES;
            (word(at + 16) != 0).then(|| {
                let value = |at: usize| match t {
                    CmpType::I32 => f64::from(word(at) as i32),
                    CmpType::I64 => dword(at) as i64 as f64,
                    CmpType::F32 => f64::from(f32::from_bits(word(at))),
                    CmpType::F64 => f64::from_bits(dword(at)),
                };
                (value(at), value(at + 8))
            })
        }));
        data.fill(0);
        Ok(())
    }

    /// The guest's linear memory as it is now, read-only (for inspection: what a reward left
    /// behind, or that instrumentation left it alone).
    pub fn guest_memory(&self) -> &[u8] {
        self.memory.data(&self.store)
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

    pub(super) fn records_of(&mut self, batch: &TransitionBatch) -> Result<InputRecords<'_>, RewardError> {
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
        // Linear memory starts page-aligned, so an offset's alignment is the address's.
        for (what, p) in [("input", input_ptr), ("output", output_ptr)] {
            if mem[p..].as_ptr().align_offset(std::mem::align_of::<f32>()) != 0 {
                return Err(RewardError::Abi {
                    detail: format!("guest {what} buffer at {p:#x} is not 4-byte aligned"),
                });
            }
        }
        Ok(InputRecords { instance: self, n, written: false })
    }

    pub(super) fn check_usable(&self) -> Result<(), RewardError> {
        match &self.poisoned {
            Some(e) => Err(RewardError::Misuse {
                detail: format!("this instance trapped earlier ({e}); instantiate the module again"),
            }),
            None => Ok(()),
        }
    }

    /// The `n` records of the input buffer; bounds and alignment were checked by `input_mut`,
    /// and memory cannot grow while an [`InputRecords`] borrows the instance.
    pub(super) fn input_words(&self, n: usize) -> &[f32] {
        let bytes = n * self.shared.layout.stride() * 4;
        bytemuck::cast_slice(&self.memory.data(&self.store)[self.input_ptr..self.input_ptr + bytes])
    }

    pub(super) fn input_words_mut(&mut self, n: usize) -> &mut [f32] {
        let bytes = n * self.shared.layout.stride() * 4;
        let p = self.input_ptr;
        // wasm memory is little-endian, like every host wasmtime runs on with Cranelift here.
        bytemuck::cast_slice_mut(&mut self.memory.data_mut(&mut self.store)[p..p + bytes])
    }

    /// Computes rewards for the `n` records in the input buffer, checking the outputs when
    /// `checked`.
    pub(super) fn evaluate_records(&mut self, n: usize, checked: bool) -> Result<Outputs<'_>, RewardError> {
        self.run(n)?;
        let stride = self.shared.components.len() + 1;
        let bytes = n * stride * 4;
        // `run` checked the range; `input_mut` checked the alignment of both buffers. The
        // outputs are read where the guest wrote them: memory cannot change while they borrow
        // the instance.
        let data = bytemuck::cast_slice(&self.memory.data(&self.store)[self.output_ptr..self.output_ptr + bytes]);
        let out = Outputs { data, stride };
        if checked {
            validate(&out, &self.shared.components, self.shared.limits.max_abs_output)?;
        }
        Ok(out)
    }

    /// Runs `dycot_compute` over the `n` records in the guest's input buffer.
    pub(super) fn run(&mut self, n: usize) -> Result<(), RewardError> {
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
        // The guest may have grown its memory or moved nothing; either way the output range is
        // checked again after the call.
        if self.memory.data(&self.store).get(self.output_ptr..self.output_ptr + out_bytes).is_none() {
            return Err(RewardError::Abi { detail: "guest output buffer lies outside its memory".into() });
        }
        Ok(())
    }

    pub(super) fn trapped(&mut self, e: wasmtime::Error, n: usize) -> RewardError {
        let message = self.guest_message();
        let err = classify(e, message, &self.shared, self.shared.limits, n, "computing rewards");
        self.poisoned = Some(err.clone());
        err
    }

    /// Reads the guest's panic/abort message, if it left one (`LINE\tTEXT`).
    pub(super) fn guest_message(&mut self) -> Option<(u32, String)> {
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

pub(super) fn ticks(d: Duration) -> u64 {
    (d.as_nanos() / EPOCH_TICK.as_nanos()).max(1) as u64 + 1
}

/// Checks each reward and component is finite and within `max_abs`.
pub(super) fn validate(out: &Outputs<'_>, components: &[String], max_abs: f32) -> Result<(), RewardError> {
    // Fast path: one pass over all values (NaN fails `<=`), in blocks the compiler vectorises
    // (no early exit inside a block).
    let block_ok = |b: &[f32]| b.iter().fold(true, |ok, v| ok & (v.abs() <= max_abs));
    let blocks = out.data.chunks_exact(32);
    if block_ok(blocks.remainder()) && blocks.clone().all(block_ok) {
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
pub(super) fn classify(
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
pub(super) fn pretty_name(raw: &str) -> String {
    let d = format!("{:#}", rustc_demangle::demangle(raw));
    let d = d.strip_prefix("reward::").unwrap_or(&d);
    d.strip_prefix("reward/").unwrap_or(d).to_string()
}
