//! No scan keeps memory. proc-macro2 (built with `span-locations`) records every tokenised
//! source in a thread-local source map for the life of the thread: without clearing it each
//! 200 KiB scan would keep its text and line table (the process grows by gigabytes over a long
//! search), and after 4 GiB of source on one thread its 32-bit offsets overflow and the scanner
//! panics. The scanner clears the map after each tokenisation (scan and assembly both).
//!
//! This file holds one test, so no other test's allocations move the resident-set numbers.

use std::time::Instant;

use dycot_engine::scan::scan_rust;
use dycot_engine::snippet::assemble_rust;
use dycot_envs::cartpole;

/// Resident set size of this process, KiB.
fn vm_rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).expect("VmRSS in /proc/self/status");
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// A 200 KiB snippet: a real reward, helpers, and long comment blocks (the source map holds
/// comments like everything else, and they tokenise fast, which keeps the test short).
fn big_snippet() -> String {
    let mut s = String::from("// A large reward snippet.\n");
    let mut i = 0;
    while s.len() < 200 * 1024 {
        s.push_str(&format!("/// Helper {i}: scales the pole angle.\nfn helper_{i}(x: f32) -> f32 {{ (x * {i}.0).min(1.0).max(-1.0) }}\n"));
        for _ in 0..24 {
            s.push_str("// ......................................................................................\n");
        }
        i += 1;
    }
    s.push_str("fn compute_reward(t: &Transition, c: &mut Components) -> f32 {\n    c.add(\"upright\", 1.0 - helper_1(t.pole_angle()).abs());\n    c.get(\"upright\")\n}\n");
    s
}

#[test]
fn repeated_scans_of_a_large_snippet_keep_memory_flat_and_never_panic() {
    let src = big_snippet();
    assert!(src.len() >= 200 * 1024 && src.len() <= 256 * 1024);
    // Without clearing, each tokenisation would keep about 230 KiB: these 2 400 scans and 800
    // assemblies would grow the process by some 700 MiB (and about 21 000 tokenisations, past
    // 4 GiB of source on the thread, would panic). About 20 s in the dev profile on 2 cores.
    let scans = 2_400;
    for _ in 0..20 {
        scan_rust(&src).unwrap();
    }
    let before = vm_rss_kib();
    let t0 = Instant::now();
    for i in 0..scans {
        let info = scan_rust(&src).unwrap_or_else(|e| panic!("scan {i}: {e}"));
        assert_eq!(info.components, ["upright"]);
        if i % 3 == 0 {
            // Assembly tokenises again (to route calls): it must not keep memory either.
            let assembled = assemble_rust(&cartpole::DESCRIPTOR, &info, &src);
            assert!(assembled.source.contains("c.add_at(0, "));
        }
        if i % 500 == 0 {
            let grown = vm_rss_kib().saturating_sub(before);
            assert!(grown < 64 * 1024, "after {i} scans the process grew by {grown} KiB");
        }
    }
    let grown = vm_rss_kib().saturating_sub(before);
    eprintln!("{scans} scans of {} KiB in {:?}; resident set grew by {grown} KiB", src.len() >> 10, t0.elapsed());
    assert!(grown < 64 * 1024, "the process grew by {grown} KiB over {scans} scans");
}
