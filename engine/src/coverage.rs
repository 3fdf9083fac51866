//! Coverage instrumentation of reward modules, for fuzzing.
//!
//! [`instrument`] rewrites a validated module so that running it also records, in a second
//! linear memory of its own ([`COVERAGE_MEMORY`], fixed size, exported) and nowhere else (the
//! guest's memory, its globals, the stack and every result stay as they were):
//! - **edges**: one `i32` hit counter per branch destination — each function's entry, each arm
//!   of an `if`/`else`, each loop head, the code after each `br_if` and after each block's
//!   `end` (where `br`/`br_table` land), and the two outcomes of each `select` (compilers
//!   turn small branches into selects). With structured control flow these are the edges of
//!   the control-flow graph in the sense of SanitizerCoverage's edge mode.
//! - **comparisons**: for each `f32`/`f64`/`i32`/`i64` comparison of two operands, the operands
//!   of its last execution, so the host can see which values the code tests against and steer
//!   inputs toward them (libFuzzer's value profile, AFL++'s CmpLog).
//!
//! The memory holds one [`CMP_SITE_BYTES`]-byte record per comparison site from offset 0
//! (operand `a` at +0, `b` at +8, each stored with its own type, and an `i32` hit flag at
//! +16), then from [`edge_offset`] the edge counters (4 bytes each), so
//! [`RewardInstance::take_coverage`](crate::RewardInstance::take_coverage) reads and clears
//! all of it as one slice. Sites beyond [`MAX_EDGES`] / [`MAX_CMPS`] are left
//! uninstrumented, so a large module costs bounded memory. Instrumentation adds instructions,
//! and so fuel: a reward that runs close to its fuel limit can run out of fuel only when
//! instrumented; callers confirm every failure on the original module.

use wasm_encoder::reencode::{Reencode, RoundtripReencoder};
use wasm_encoder::{ExportKind, Instruction, MemArg, MemoryType, ValType};
use wasmparser::{Operator, Parser, Payload};

use crate::RewardError;

/// The most edge counters one module gets.
pub const MAX_EDGES: usize = 8192;
/// The most comparison sites one module gets.
pub const MAX_CMPS: usize = 2048;
/// The export name of the coverage memory.
pub const COVERAGE_MEMORY: &str = "dycot_cov";
/// Bytes of one comparison site's record in the coverage memory.
pub const CMP_SITE_BYTES: usize = 24;
/// The most pages a coverage memory has ([`MAX_EDGES`] counters and [`MAX_CMPS`] records fit).
pub const MAX_COVERAGE_PAGES: u64 = 2;
const PAGE: usize = 65536;

/// Where the edge counters start in the coverage memory of a module with `cmps` comparison sites.
pub fn edge_offset(cmps: usize) -> usize {
    cmps * CMP_SITE_BYTES
}

/// The bytes of the coverage memory that hold records and counters (`None` past `usize`).
pub fn coverage_bytes(edges: usize, cmps: usize) -> Option<usize> {
    cmps.checked_mul(CMP_SITE_BYTES)?.checked_add(edges.checked_mul(4)?)
}

/// The value type a comparison compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CmpType {
    /// `i32`
    I32,
    /// `i64`
    I64,
    /// `f32`
    F32,
    /// `f64`
    F64,
}

impl CmpType {
    /// Index of the type's first temporary local among the four pairs appended per function.
    fn temp(self) -> u32 {
        match self {
            CmpType::I32 => 0,
            CmpType::I64 => 2,
            CmpType::F32 => 4,
            CmpType::F64 => 6,
        }
    }
}

/// A module with coverage instrumentation, and what its coverage memory holds.
#[derive(Debug, Clone)]
pub struct Instrumented {
    /// The rewritten module.
    pub wasm: Vec<u8>,
    /// Edge counters it keeps.
    pub edges: usize,
    /// The type of each comparison site whose operands it keeps.
    pub cmps: Vec<CmpType>,
}

/// What one run recorded: hit counts per edge and the last operands per comparison site
/// (widened to `f64`; `None` where the site did not run).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Coverage {
    /// Hits per edge.
    pub edges: Vec<u32>,
    /// Last operands per comparison site.
    pub cmps: Vec<Option<(f64, f64)>>,
}

fn cmp_type(op: &Operator) -> Option<CmpType> {
    use Operator::*;
    Some(match op {
        I32Eq | I32Ne | I32LtS | I32LtU | I32GtS | I32GtU | I32LeS | I32LeU | I32GeS | I32GeU => CmpType::I32,
        I64Eq | I64Ne | I64LtS | I64LtU | I64GtS | I64GtU | I64LeS | I64LeU | I64GeS | I64GeU => CmpType::I64,
        F32Eq | F32Ne | F32Lt | F32Gt | F32Le | F32Ge => CmpType::F32,
        F64Eq | F64Ne | F64Lt | F64Gt | F64Le | F64Ge => CmpType::F64,
        _ => return None,
    })
}

fn abi(detail: impl std::fmt::Display) -> RewardError {
    RewardError::Abi { detail: format!("cannot instrument the module: {detail}") }
}

/// Where instrumentation goes: an edge point after `op` (at block depth `depth`, updated).
fn edge_after(op: &Operator, depth: &mut usize) -> bool {
    match op {
        Operator::Block { .. } => {
            *depth += 1;
            false
        }
        Operator::Loop { .. } | Operator::If { .. } => {
            *depth += 1;
            true
        }
        Operator::Else | Operator::BrIf { .. } => true,
        // The function's own `end` is not followed by code.
        Operator::End if *depth == 0 => false,
        Operator::End => {
            *depth -= 1;
            true
        }
        _ => false,
    }
}

fn is_select(op: &Operator) -> bool {
    matches!(op, Operator::Select | Operator::TypedSelect { .. } | Operator::TypedSelectMulti { .. })
}

/// The coverage memory's index and how many sites of each kind get instrumented.
struct Sites {
    memory: u32,
    edges: usize,
    max_edges: usize,
    cmps: Vec<CmpType>,
    max_cmps: usize,
}

impl Sites {
    fn arg(&self, offset: usize, align: u32) -> MemArg {
        MemArg { offset: offset as u64, align, memory_index: self.memory }
    }

    fn edge(&mut self, f: &mut wasm_encoder::Function) {
        if self.edges >= self.max_edges {
            return;
        }
        let at = self.arg(edge_offset(self.max_cmps) + 4 * self.edges, 2);
        self.edges += 1;
        for i in [
            Instruction::I32Const(0),
            Instruction::I32Const(0),
            Instruction::I32Load(at),
            Instruction::I32Const(1),
            Instruction::I32Add,
            Instruction::I32Store(at),
        ] {
            f.instruction(&i);
        }
    }

    /// Before a `select`: one edge for each operand it picks (branchless code is still two
    /// paths). The condition is kept in the first `i32` temporary.
    fn select(&mut self, temp_base: u32, f: &mut wasm_encoder::Function) {
        if self.edges + 2 > self.max_edges {
            return;
        }
        let t = temp_base + CmpType::I32.temp();
        f.instruction(&Instruction::LocalTee(t));
        f.instruction(&Instruction::If(wasm_encoder::BlockType::Empty));
        self.edge(f);
        f.instruction(&Instruction::Else);
        self.edge(f);
        f.instruction(&Instruction::End);
        f.instruction(&Instruction::LocalGet(t));
    }

    /// Before a comparison of two `t` operands: log them (temporaries from `temp_base`).
    fn cmp(&mut self, t: CmpType, temp_base: u32, f: &mut wasm_encoder::Function) {
        if self.cmps.len() >= self.max_cmps {
            return;
        }
        let site = CMP_SITE_BYTES * self.cmps.len();
        self.cmps.push(t);
        let (ta, tb) = (temp_base + t.temp(), temp_base + t.temp() + 1);
        let store = |offset: usize| match t {
            CmpType::I32 => Instruction::I32Store(self.arg(offset, 2)),
            CmpType::I64 => Instruction::I64Store(self.arg(offset, 3)),
            CmpType::F32 => Instruction::F32Store(self.arg(offset, 2)),
            CmpType::F64 => Instruction::F64Store(self.arg(offset, 3)),
        };
        for i in [
            Instruction::LocalSet(tb),
            Instruction::LocalSet(ta),
            Instruction::I32Const(0),
            Instruction::LocalGet(ta),
            store(site),
            Instruction::I32Const(0),
            Instruction::LocalGet(tb),
            store(site + 8),
            Instruction::I32Const(0),
            Instruction::I32Const(1),
            Instruction::I32Store(self.arg(site + 16, 2)),
            Instruction::LocalGet(ta),
            Instruction::LocalGet(tb),
        ] {
            f.instruction(&i);
        }
    }
}

/// Rewrites `wasm` (a module that already passed validation and the ABI check) with edge
/// counters and comparison operand logs.
pub fn instrument(wasm: &[u8]) -> Result<Instrumented, RewardError> {
    // Pass 1: the module's memories (the coverage memory is appended after them), each
    // defined function's parameter count (temporaries are numbered after parameters and
    // locals), and how many sites there are.
    let mut memories = None;
    let mut param_counts: Vec<u32> = Vec::new();
    let mut func_params: Vec<u32> = Vec::new();
    let (mut total_edges, mut total_cmps) = (0usize, 0usize);
    for payload in Parser::new(0).parse_all(wasm) {
        match payload.map_err(abi)? {
            Payload::ImportSection(_) => return Err(abi("reward modules import nothing")),
            Payload::MemorySection(s) => memories = Some(s.count()),
            Payload::TypeSection(s) => {
                for ty in s.into_iter_err_on_gc_types() {
                    param_counts.push(ty.map_err(abi)?.params().len() as u32);
                }
            }
            Payload::FunctionSection(s) => {
                for ty in s {
                    let ty = ty.map_err(abi)? as usize;
                    func_params.push(*param_counts.get(ty).ok_or_else(|| abi("function type out of range"))?);
                }
            }
            Payload::CodeSectionEntry(body) => {
                total_edges += 1;
                let mut depth = 0;
                let mut reader = body.get_operators_reader().map_err(abi)?;
                while !reader.eof() {
                    let op = reader.read().map_err(abi)?;
                    total_cmps += cmp_type(&op).is_some() as usize;
                    total_edges += edge_after(&op, &mut depth) as usize;
                    total_edges += 2 * is_select(&op) as usize;
                }
            }
            _ => {}
        }
    }
    if memories != Some(1) {
        return Err(abi("a reward module defines exactly one memory"));
    }
    let mut sites = Sites {
        memory: 1,
        edges: 0,
        max_edges: total_edges.min(MAX_EDGES),
        cmps: Vec::new(),
        max_cmps: total_cmps.min(MAX_CMPS),
    };
    let bytes = coverage_bytes(sites.max_edges, sites.max_cmps).expect("bounded by MAX_EDGES and MAX_CMPS");
    let pages = bytes.div_ceil(PAGE).max(1) as u64;
    debug_assert!(pages <= MAX_COVERAGE_PAGES);

    let mut module = wasm_encoder::Module::new();
    let mut rt = RoundtripReencoder;
    // The code pass comes first (it decides each comparison site's type); sections are
    // assembled in module order afterwards.
    let mut bodies = Vec::new();
    let mut defined = 0usize;
    for payload in Parser::new(0).parse_all(wasm) {
        if let Payload::CodeSectionEntry(body) = payload.map_err(abi)? {
            let params = *func_params.get(defined).ok_or_else(|| abi("more bodies than functions"))?;
            defined += 1;
            bodies.push(rewrite_body(&body, params, &mut sites)?);
        }
    }
    let mut exported = false;
    for payload in Parser::new(0).parse_all(wasm) {
        let payload = payload.map_err(abi)?;
        match &payload {
            Payload::MemorySection(reader) => {
                let mut m = wasm_encoder::MemorySection::new();
                rt.parse_memory_section(&mut m, reader.clone()).map_err(abi)?;
                m.memory(MemoryType {
                    minimum: pages,
                    maximum: Some(pages),
                    memory64: false,
                    shared: false,
                    page_size_log2: None,
                });
                module.section(&m);
            }
            Payload::ExportSection(reader) => {
                let mut e = wasm_encoder::ExportSection::new();
                rt.parse_export_section(&mut e, reader.clone()).map_err(abi)?;
                e.export(COVERAGE_MEMORY, ExportKind::Memory, sites.memory);
                module.section(&e);
                exported = true;
            }
            Payload::CodeSectionStart { .. } => {
                let mut code = wasm_encoder::CodeSection::new();
                for b in &bodies {
                    code.function(b);
                }
                module.section(&code);
            }
            Payload::CodeSectionEntry(_) | Payload::Version { .. } | Payload::End(_) => {}
            other => {
                if let Some((id, range)) = other.as_section() {
                    module.section(&wasm_encoder::RawSection { id, data: &wasm[range] });
                }
            }
        }
    }
    if !exported {
        return Err(abi("the module has no export section"));
    }
    let out = module.finish();
    wasmparser::Validator::new()
        .validate_all(&out)
        .map_err(|e| abi(format!("the rewritten module is invalid: {e}")))?;
    Ok(Instrumented { wasm: out, edges: sites.edges, cmps: sites.cmps })
}

fn rewrite_body(
    body: &wasmparser::FunctionBody<'_>,
    params: u32,
    sites: &mut Sites,
) -> Result<wasm_encoder::Function, RewardError> {
    let mut locals = Vec::new();
    let mut declared: u32 = 0;
    for pair in body.get_locals_reader().map_err(abi)? {
        let (count, ty) = pair.map_err(abi)?;
        declared = declared.checked_add(count).ok_or_else(|| abi("too many locals"))?;
        locals.push((count, RoundtripReencoder.val_type(ty).map_err(abi)?));
    }
    // Two temporaries per compared type, after every parameter and declared local.
    let temp_base = params.checked_add(declared).ok_or_else(|| abi("too many locals"))?;
    for t in [ValType::I32, ValType::I64, ValType::F32, ValType::F64] {
        locals.push((2, t));
    }
    let mut f = wasm_encoder::Function::new(locals);
    sites.edge(&mut f);
    let mut depth = 0usize;
    let mut reader = body.get_operators_reader().map_err(abi)?;
    while !reader.eof() {
        let op = reader.read().map_err(abi)?;
        if let Some(t) = cmp_type(&op) {
            sites.cmp(t, temp_base, &mut f);
        }
        if is_select(&op) {
            sites.select(temp_base, &mut f);
        }
        let edge = edge_after(&op, &mut depth);
        f.instruction(&RoundtripReencoder.instruction(op).map_err(abi)?);
        if edge {
            sites.edge(&mut f);
        }
    }
    Ok(f)
}
