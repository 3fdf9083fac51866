//! Stored rewards: in memory, and with `--data-dir` on disk per tenant, written atomically
//! (temporary file, `fsync`, rename: the metadata file last), so a killed server loses no
//! reward it answered `201` for and leaves nothing that breaks the next start.
//!
//! Layout: `<data-dir>/tenants/<tenant key>/rewards/<id>.wasm` and `<id>.json`, and the
//! tenant's own compile cache in `<data-dir>/tenants/<tenant key>/cache/`.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use dycot_engine::snippet::LineMap;
use dycot_engine::{Lang, RewardModule};
use dycot_envs::EnvDescriptor;
use serde::{Deserialize, Serialize};

/// Largest metadata file read back, bytes (the snippet is at most 256 KiB).
const MAX_META_BYTES: u64 = 2 << 20;

/// What is persisted of a reward beside its module.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Meta {
    /// Stable id: a hash of tenant, env, language and code.
    pub id: String,
    /// Env id.
    pub env: String,
    /// Language.
    pub lang: Lang,
    /// The snippet.
    pub code: String,
    /// Component names.
    pub components: Vec<String>,
    /// The `reward check` object.
    pub check: serde_json::Value,
    /// Unix seconds when stored.
    pub created: u64,
    /// Where the snippet sits in the assembled program (for trap lines).
    pub first_line: u32,
    /// Snippet lines.
    pub lines: u32,
}

/// A stored, loaded reward.
#[derive(Debug)]
pub struct Reward {
    /// Its metadata.
    pub meta: Meta,
    /// The env it is for.
    pub env: &'static EnvDescriptor,
    /// The loaded module.
    pub module: RewardModule,
}

/// The on-disk part of the store, for one tenant.
#[derive(Debug, Clone)]
pub struct TenantDir(pub PathBuf);

impl TenantDir {
    fn rewards(&self) -> PathBuf {
        self.0.join("rewards")
    }

    /// The tenant's compile cache.
    pub fn cache(&self) -> PathBuf {
        self.0.join("cache")
    }

    /// Writes a reward: module, then metadata (its presence is what makes the reward exist).
    pub fn save(&self, meta: &Meta, wasm: &[u8]) -> std::io::Result<()> {
        let dir = self.rewards();
        std::fs::create_dir_all(&dir)?;
        write_atomically(&dir, &format!("{}.wasm", meta.id), wasm)?;
        let json = serde_json::to_vec(meta).expect("metadata serialises");
        write_atomically(&dir, &format!("{}.json", meta.id), &json)
    }

    /// Removes a reward (metadata first).
    pub fn remove(&self, id: &str) -> std::io::Result<()> {
        let dir = self.rewards();
        std::fs::remove_file(dir.join(format!("{id}.json")))?;
        let _ = std::fs::remove_file(dir.join(format!("{id}.wasm")));
        Ok(())
    }

    /// Whether reward `id` is on disk (another replica sharing the volume may have removed it).
    pub fn exists(&self, id: &str) -> bool {
        valid_id(id) && self.rewards().join(format!("{id}.json")).is_file()
    }

    /// Reward `id` from disk (another replica sharing the volume may have stored it).
    pub fn load_one(&self, id: &str) -> Option<(Meta, Vec<u8>)> {
        if !valid_id(id) {
            return None;
        }
        read_entry(&self.rewards().join(format!("{id}.json"))).ok()
    }

    /// The ids on disk.
    pub fn ids(&self) -> Vec<String> {
        let Ok(rd) = std::fs::read_dir(self.rewards()) else { return Vec::new() };
        rd.flatten()
            .filter_map(|e| e.file_name().to_str()?.strip_suffix(".json").map(String::from))
            .filter(|id| valid_id(id))
            .collect()
    }

    /// Every stored reward's metadata and module bytes; unreadable or half-written entries
    /// are skipped with a warning (and stray temporary files removed).
    pub fn load_all(&self) -> Vec<(Meta, Vec<u8>)> {
        let dir = self.rewards();
        let Ok(rd) = std::fs::read_dir(&dir) else { return Vec::new() };
        let mut out = Vec::new();
        for e in rd.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.ends_with(".tmp") {
                let _ = std::fs::remove_file(&path);
                continue;
            }
            if path.extension().is_none_or(|x| x != "json") {
                continue;
            }
            match read_entry(&path) {
                Ok(entry) => out.push(entry),
                Err(why) => tracing::warn!(file = %path.display(), %why, "skipping a stored reward"),
            }
        }
        out
    }
}

/// Ids are 32 lowercase hex digits; nothing else names a file.
pub fn valid_id(id: &str) -> bool {
    id.len() == 32 && id.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

fn read_entry(path: &Path) -> Result<(Meta, Vec<u8>), String> {
    let no_follow = |p: &Path, cap: u64| {
        let dir = p.parent().unwrap_or(Path::new("."));
        let name = p.file_name().unwrap_or_default();
        dycot_spec::files::read_in(dir, name, cap).map_err(|e| e.to_string())
    };
    let meta: Meta = serde_json::from_slice(&no_follow(path, MAX_META_BYTES)?)
        .map_err(|e| dycot_spec::files::ParseError::json("reward metadata", &e).to_string())?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if meta.id != stem {
        return Err("the id does not match the file name".into());
    }
    let wasm_path = path.with_extension("wasm");
    let wasm = no_follow(&wasm_path, dycot_engine::CompileLimits::default().max_module_bytes)
        .map_err(|e| format!("module: {e}"))?;
    Ok((meta, wasm))
}

fn write_atomically(dir: &Path, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let mut f = dycot_spec::files::create_replacing(&tmp, 0o600)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, dir.join(name))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

impl Meta {
    /// The line map persisted with it.
    pub fn line_map(&self) -> LineMap {
        LineMap { first_line: self.first_line, lines: self.lines }
    }
}
