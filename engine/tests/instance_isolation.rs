//! Nothing of one instance reaches the next: after an instance filled its linear memory (also
//! pages it grew) with a pattern, set its globals and trapped in the middle of writing, a new
//! instance — of the same module, of another module, in the same pooling sandbox that `dycot
//! serve` shares between tenants with equal quotas — sees zeroed memory beyond its data
//! segment, its initial memory size and fresh globals. (The pooling allocator reuses memory
//! slots; wasmtime once leaked through that reuse, CVE-2022-39393.)

use dycot_engine::abi::Layout;
use dycot_engine::*;
use dycot_envs::cartpole;

const PAGE: i32 = 65536;

/// A hand-written ABI module for CartPole with one data segment (`tag` at 1024) and one
/// global. For a transition whose env index is 0, `dycot_compute` answers as its reward a
/// count of what it inherited — the global, the memory size beyond one page, and every
/// non-zero 8-byte word outside its data segment (after growing by one page, so reused pages
/// are checked too). For env index 1 it grows its memory, writes `pattern` over all of it,
/// sets the global and traps half way through a last write loop that runs out of bounds;
/// for env index 2 it does the same without the trap.
fn module(tag: &str, pattern: u8) -> Vec<u8> {
    let hash = Layout::of(&cartpole::DESCRIPTOR).hash;
    wat::parse_str(format!(
        r#"(module
          (memory (export "memory") 1)
          (global $g (mut i64) (i64.const 0))
          (data (i32.const 1024) "{tag}")
          (func (export "dycot_abi_version") (result i32) i32.const 1)
          (func (export "dycot_layout_hash") (result i64) i64.const {hash})
          (func (export "dycot_component_count") (result i32) i32.const 0)
          (func (export "dycot_component_names") (result i32) i32.const 0)
          (func (export "dycot_component_names_len") (result i32) i32.const 0)
          (func (export "dycot_reserve") (param i32) (result i32) i32.const 2048)
          (func (export "dycot_output") (result i32) i32.const 4096)
          (func (export "dycot_message") (result i32) i32.const 0)
          (func (export "dycot_message_len") (result i32) i32.const 0)
          (func (export "dycot_compute") (param $n i32) (result i32)
            (local $p i32) (local $dirty i64) (local $end i32)
            (if (f32.gt (f32.load (i32.const 2048)) (f32.const 0.5))
              (then
                (drop (memory.grow (i32.const 2)))
                (memory.fill (i32.const 8192) (i32.const {pattern})
                  (i32.sub (i32.mul (memory.size) (i32.const {PAGE})) (i32.const 8192)))
                (global.set $g (i64.const 12345))
                ;; Env index 2: stop here, without a trap (the control case).
                (if (f32.gt (f32.load (i32.const 2048)) (f32.const 1.5)) (then (return (i32.const 0))))
                (local.set $p (i32.const 8192))
                (local.set $end (i32.add (i32.mul (memory.size) (i32.const {PAGE})) (i32.const {PAGE})))
                (loop $w
                  (i64.store (local.get $p) (i64.const -1))
                  (local.set $p (i32.add (local.get $p) (i32.const 8)))
                  (br_if $w (i32.lt_u (local.get $p) (local.get $end))))
                (return (i32.const 0))))
            (local.set $dirty (i64.add (global.get $g) (i64.extend_i32_u (i32.sub (memory.size) (i32.const 1)))))
            (drop (memory.grow (i32.const 1)))
            (local.set $end (i32.mul (memory.size) (i32.const {PAGE})))
            (local.set $p (i32.const 8192))
            (block $done (loop $scan
              (br_if $done (i32.ge_u (local.get $p) (local.get $end)))
              (if (i64.ne (i64.load (local.get $p)) (i64.const 0))
                (then (local.set $dirty (i64.add (local.get $dirty) (i64.const 1)))))
              (local.set $p (i32.add (local.get $p) (i32.const 8)))
              (br $scan)))
            (f32.store (i32.const 4096) (f32.convert_i64_u (local.get $dirty)))
            (i32.const 0)))"#
    ))
    .unwrap()
}

fn sandbox() -> Sandbox {
    let limits = Limits { fuel_per_transition: Some(10_000_000), ..Limits::default() };
    let s = Sandbox::with_pooling(limits, true).unwrap();
    assert!(s.pooling(), "the pooling allocator is what this test is about");
    s
}

/// One transition of env `index` (0: check, 1: dirty up).
fn one_transition(index: f32) -> TransitionBatch {
    let layout = Layout::of(&cartpole::DESCRIPTOR);
    let mut b = TransitionBatch::new(layout);
    let mut record = vec![0.0; layout.stride()];
    record[0] = index;
    b.push_record(&record);
    b
}

/// What a fresh instance of `m` inherited (0: nothing).
fn inherited(m: &RewardModule) -> f32 {
    let mut i = m.instantiate().unwrap();
    let out = i.evaluate(&one_transition(0.0)).unwrap();
    out.reward(0)
}

/// Fills memory with the module's pattern, sets the global and traps mid-write.
fn dirty(m: &RewardModule) {
    let mut i = m.instantiate().unwrap();
    let e = i.evaluate(&one_transition(1.0)).map(|_| ()).unwrap_err();
    assert!(matches!(e, RewardError::Trap { trap: TrapKind::OutOfBounds, .. }), "{e:?}");
}

#[test]
fn a_new_instance_of_the_same_module_inherits_nothing() {
    let s = sandbox();
    for pattern in [0xAB, 0x5A, 0xFF] {
        let m = s.load_wasm(&module("first", pattern), &cartpole::DESCRIPTOR, None).unwrap();
        assert_eq!(inherited(&m), 0.0, "a fresh instance starts clean");
        dirty(&m);
        assert_eq!(inherited(&m), 0.0, "after pattern {pattern:#x}");
    }
}

#[test]
fn the_check_sees_what_an_instance_left_in_its_own_memory() {
    // The control: without a new instance the pattern, the grown pages and the global are
    // all still there, so the zeros above are the allocator's doing, not a blind check.
    let s = sandbox();
    let m = s.load_wasm(&module("control", 0xAB), &cartpole::DESCRIPTOR, None).unwrap();
    let mut i = m.instantiate().unwrap();
    i.evaluate(&one_transition(2.0)).unwrap();
    let seen = i.evaluate(&one_transition(0.0)).unwrap().reward(0);
    assert!(seen > 12345.0 + 2.0, "{seen}");
}

#[test]
fn a_new_instance_of_another_module_inherits_nothing() {
    let s = sandbox();
    let a = s.load_wasm(&module("tenant-a", 0xC3), &cartpole::DESCRIPTOR, None).unwrap();
    let b = s.load_wasm(&module("tenant-b", 0x3C), &cartpole::DESCRIPTOR, None).unwrap();
    for round in 0..8 {
        dirty(&a);
        assert_eq!(inherited(&b), 0.0, "round {round}: b after a");
        dirty(&b);
        assert_eq!(inherited(&a), 0.0, "round {round}: a after b");
    }
}

#[test]
fn many_dirty_instances_in_a_row_leave_no_trace_in_any_slot() {
    // More instances than one slot: the allocator hands out and reuses several slots.
    let s = sandbox();
    let m = s.load_wasm(&module("slots", 0x77), &cartpole::DESCRIPTOR, None).unwrap();
    let held: Vec<RewardInstance> = (0..4).map(|_| m.instantiate().unwrap()).collect();
    for _ in 0..16 {
        dirty(&m);
    }
    drop(held);
    for _ in 0..16 {
        assert_eq!(inherited(&m), 0.0);
    }
}
