//! What a compiler may produce: modules above the size cap, memories above the run-time
//! limit and huge statics are refused as `compiler_limit` before anything is cached, and the
//! module cache stays within its bound.

use dycot_engine::*;
use dycot_envs::cartpole;

fn reward_using(prelude: &str, expr: &str) -> Snippet {
    Snippet::rust(format!(
        "{prelude}\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n    {expr}\n}}\n"
    ))
}

fn cache_files(dir: &std::path::Path) -> Vec<(String, u64)> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "wasm"))
                .map(|e| (e.file_name().to_string_lossy().into_owned(), e.metadata().unwrap().len()))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_large_static_is_refused_before_caching() {
    let dir = tempfile::tempdir().unwrap();
    let limits = CompileLimits { max_module_bytes: 1 << 20, ..CompileLimits::default() };
    let c = Compiler::new(Some(dir.path().to_path_buf()), limits);
    // 4 MiB of non-zero data: a module well above the 1 MiB cap.
    let s = reward_using("static BIG: [u8; 4 << 20] = [7; 4 << 20];", "BIG[t.env_index() % (4 << 20)] as f32");
    match c.compile(&s, &cartpole::DESCRIPTOR) {
        Err(RewardError::CompilerLimit { resource, detail }) => {
            assert_eq!(resource, LimitResource::ModuleSize, "{detail}")
        }
        other => panic!("expected the module size limit, got {other:?}"),
    }
    assert!(cache_files(dir.path()).is_empty(), "a refused module was cached");
}

#[test]
fn a_declared_memory_above_the_runtime_limit_is_refused() {
    let limits = CompileLimits { max_memory_bytes: 16 << 20, ..CompileLimits::default() };
    let c = Compiler::new(None, limits);
    // Zero-initialised but mutable (so no optimiser folds its reads away): a small module
    // that declares a 32 MiB memory.
    let s = reward_using(
        "static Z: std::sync::Mutex<[u8; 32 << 20]> = std::sync::Mutex::new([0; 32 << 20]);",
        "{ let mut z = Z.lock().unwrap(); z[t.env_index() % 7] += 1; z[t.env_index() % (32 << 20)] as f32 }",
    );
    match c.compile(&s, &cartpole::DESCRIPTOR) {
        Err(RewardError::CompilerLimit { resource, .. }) => {
            assert!(matches!(resource, LimitResource::DeclaredMemory | LimitResource::ModuleSize), "{resource:?}")
        }
        other => panic!("expected a compiler limit, got {other:?}"),
    }
}

#[test]
fn a_gigabyte_static_is_a_compiler_limit() {
    let c = Compiler::new(None, CompileLimits::default());
    let s = reward_using("static HUGE: [u8; 1 << 30] = [1; 1 << 30];", "HUGE[t.env_index() % (1 << 30)] as f32");
    match c.compile(&s, &cartpole::DESCRIPTOR) {
        Err(RewardError::CompilerLimit { .. }) => {}
        other => panic!("expected a compiler limit, got {other:?}"),
    }
}

#[test]
fn the_module_cache_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let probe = Compiler::new(None, CompileLimits::default());
    let one = probe.compile(&reward_using("", "0.0"), &cartpole::DESCRIPTOR).unwrap().wasm.len() as u64;
    // Room for about two modules.
    let limits = CompileLimits { cache_bytes: one * 5 / 2, ..CompileLimits::default() };
    let c = Compiler::new(Some(dir.path().to_path_buf()), limits);
    for i in 0..5 {
        c.compile(&reward_using("", &format!("{i}.0 + t.pole_angle()")), &cartpole::DESCRIPTOR).unwrap();
        let total: u64 = cache_files(dir.path()).iter().map(|f| f.1).sum();
        assert!(total <= limits.cache_bytes, "cache holds {total} bytes, bound {}", limits.cache_bytes);
    }
    // The newest module survived eviction and is a hit.
    let last = c.compile(&reward_using("", "4.0 + t.pole_angle()"), &cartpole::DESCRIPTOR).unwrap();
    assert!(last.cache_hit);
}
