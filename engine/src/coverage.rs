//! Coverage instrumentation of reward modules, for fuzzing.
//!
//! [`instrument`] rewrites a validated module so that running it also records, in exported
//! mutable globals and nowhere else (linear memory, the stack and every result stay as they
//! were):
//! - **edges**: one `i32` hit counter per branch destination — each function's entry, each arm
//!   of an `if`/`else`, each loop head, the code after each `br_if` and after each block's
//!   `end` (where `br`/`br_table` land), and the two outcomes of each `select` (compilers
//!   turn small branches into selects). With structured control flow these are the edges of
//!   the control-flow graph in the sense of SanitizerCoverage's edge mode.
//! - **comparisons**: for each `f32`/`f64`/`i32`/`i64` comparison of two operands, the operands
//!   of its last execution, so the host can see which values the code tests against and steer
//!   inputs toward them (libFuzzer's value profile, AFL++'s CmpLog).
//!
//! The globals are exported as `dycot_cov_e{N}` and `dycot_cov_a{N}` / `dycot_cov_b{N}`;
//! [`RewardInstance::coverage`](crate::RewardInstance::coverage) reads them. Sites beyond
//! [`MAX_EDGES`] / [`MAX_CMPS`] are left uninstrumented, so a large module costs bounded
//! memory. Instrumentation adds instructions, and so fuel: a reward that runs close to its
//! fuel limit can run out of fuel only when instrumented; callers confirm every failure on the
//! original module.

use wasm_encoder::reencode::{Reencode, RoundtripReencoder};
use wasm_encoder::{ConstExpr, ExportKind, GlobalType, Instruction, ValType};
use wasmparser::{Operator, Parser, Payload};

use crate::RewardError;

/// The most edge counters one module gets.
pub const MAX_EDGES: usize = 8192;
/// The most comparison sites one module gets.
pub const MAX_CMPS: usize = 2048;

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
    fn val_type(self) -> ValType {
        match self {
            CmpType::I32 => ValType::I32,
            CmpType::I64 => ValType::I64,
            CmpType::F32 => ValType::F32,
            CmpType::F64 => ValType::F64,
        }
    }

    fn zero(self) -> ConstExpr {
        match self {
            CmpType::I32 => ConstExpr::i32_const(0),
            CmpType::I64 => ConstExpr::i64_const(0),
            CmpType::F32 => ConstExpr::f32_const(0.0.into()),
            CmpType::F64 => ConstExpr::f64_const(0.0.into()),
        }
    }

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

/// A module with coverage instrumentation, and what its globals mean.
#[derive(Debug, Clone)]
pub struct Instrumented {
    /// The rewritten module.
    pub wasm: Vec<u8>,
    /// Edge counters it exports.
    pub edges: usize,
    /// The type of each comparison site whose operands it exports.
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

/// Global indices of the instrumentation: edges after the module's own globals, then three
/// per comparison site (operand a, operand b, a hit flag).
struct Sites {
    first_edge: u32,
    first_cmp: u32,
    edges: usize,
    max_edges: usize,
    cmps: Vec<CmpType>,
    max_cmps: usize,
}

impl Sites {
    fn edge(&mut self, f: &mut wasm_encoder::Function) {
        if self.edges >= self.max_edges {
            return;
        }
        let g = self.first_edge + self.edges as u32;
        self.edges += 1;
        f.instruction(&Instruction::GlobalGet(g));
        f.instruction(&Instruction::I32Const(1));
        f.instruction(&Instruction::I32Add);
        f.instruction(&Instruction::GlobalSet(g));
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
        let g = self.first_cmp + 3 * self.cmps.len() as u32;
        self.cmps.push(t);
        let (ta, tb) = (temp_base + t.temp(), temp_base + t.temp() + 1);
        for i in [
            Instruction::LocalSet(tb),
            Instruction::LocalTee(ta),
            Instruction::GlobalSet(g),
            Instruction::LocalGet(tb),
            Instruction::GlobalSet(g + 1),
            Instruction::I32Const(1),
            Instruction::GlobalSet(g + 2),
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
    // Pass 1: the module's globals (ours are appended after them), each defined function's
    // parameter count (temporaries are numbered after parameters and locals), and how many
    // sites there are (edge globals come before comparison globals).
    let mut own_globals = 0u32;
    let mut param_counts: Vec<u32> = Vec::new();
    let mut func_params: Vec<u32> = Vec::new();
    let (mut total_edges, mut total_cmps) = (0usize, 0usize);
    for payload in Parser::new(0).parse_all(wasm) {
        match payload.map_err(abi)? {
            Payload::ImportSection(_) => return Err(abi("reward modules import nothing")),
            Payload::GlobalSection(s) => own_globals += s.count(),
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
    let edges = total_edges.min(MAX_EDGES);
    let mut sites = Sites {
        first_edge: own_globals,
        first_cmp: own_globals + edges as u32,
        edges: 0,
        max_edges: edges,
        cmps: Vec::new(),
        max_cmps: total_cmps.min(MAX_CMPS),
    };

    let mut module = wasm_encoder::Module::new();
    let mut rt = RoundtripReencoder;
    let mut globals_done = false;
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
    let globals_section =
        |reader: Option<wasmparser::GlobalSectionReader<'_>>| -> Result<wasm_encoder::GlobalSection, RewardError> {
            let mut g = wasm_encoder::GlobalSection::new();
            if let Some(r) = reader {
                RoundtripReencoder.parse_global_section(&mut g, r).map_err(abi)?;
            }
            let i32_mut = GlobalType { val_type: ValType::I32, mutable: true, shared: false };
            for _ in 0..sites.edges {
                g.global(i32_mut, &ConstExpr::i32_const(0));
            }
            for t in &sites.cmps {
                let ty = GlobalType { val_type: t.val_type(), mutable: true, shared: false };
                g.global(ty, &t.zero());
                g.global(ty, &t.zero());
                g.global(i32_mut, &ConstExpr::i32_const(0));
            }
            Ok(g)
        };
    for payload in Parser::new(0).parse_all(wasm) {
        let payload = payload.map_err(abi)?;
        match &payload {
            Payload::GlobalSection(reader) => {
                module.section(&globals_section(Some(reader.clone()))?);
                globals_done = true;
            }
            Payload::ExportSection(reader) => {
                if !globals_done {
                    module.section(&globals_section(None)?);
                    globals_done = true;
                }
                let mut e = wasm_encoder::ExportSection::new();
                rt.parse_export_section(&mut e, reader.clone()).map_err(abi)?;
                for i in 0..sites.edges {
                    e.export(&format!("dycot_cov_e{i}"), ExportKind::Global, sites.first_edge + i as u32);
                }
                for i in 0..sites.cmps.len() {
                    let g = sites.first_cmp + 3 * i as u32;
                    e.export(&format!("dycot_cov_a{i}"), ExportKind::Global, g);
                    e.export(&format!("dycot_cov_b{i}"), ExportKind::Global, g + 1);
                    e.export(&format!("dycot_cov_h{i}"), ExportKind::Global, g + 2);
                }
                module.section(&e);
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
    if !globals_done {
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
