//! Stored rewards: in memory, and with `--data-dir` on disk per tenant, written atomically
//! (temporary file, `fsync`, rename: the metadata file last), so a killed server loses no
//! reward it answered `201` for and leaves nothing that breaks the next start.
//!
//! Layout: `<data-dir>/tenants/<tenant key>/rewards/<id>.wasm` and `<id>.json`, and the
//! tenant's own compile cache in `<data-dir>/tenants/<tenant key>/cache/`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use dycot_interface::files::{Dir, Expect, ReadError};
use sha2::{Digest, Sha256};

use dycot_engine::snippet::LineMap;
use dycot_engine::{Lang, RewardModule};
use dycot_envs::EnvDescriptor;
use serde::{Deserialize, Serialize};

/// Largest metadata file read back, bytes (the snippet is at most 256 KiB, a descriptor 1 MiB):
/// a reward whose metadata would be larger is refused, not stored unreadable.
pub const MAX_META_BYTES: u64 = 4 << 20;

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
    /// SHA-256 of the module file, hex: a module copied in from elsewhere is not loaded as
    /// this reward's (entries without it are skipped).
    #[serde(default)]
    pub wasm_sha256: String,
    /// The env's descriptor when the client described it (`"descriptor"` instead of `"env"`);
    /// validated again when read back.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub descriptor: Option<EnvDescriptor>,
}

/// The digest [`Meta::wasm_sha256`] holds.
pub fn module_digest(wasm: &[u8]) -> String {
    hex::encode(Sha256::digest(wasm))
}

/// A stored, loaded reward.
#[derive(Debug)]
pub struct Reward {
    /// Its metadata.
    pub meta: Meta,
    /// The env it is for: a built-in env's descriptor or one the client sent.
    pub env: Arc<EnvDescriptor>,
    /// The loaded module.
    pub module: RewardModule,
}

/// The on-disk part of the store, for one tenant: its `rewards/` directory held open, so no
/// link planted in the data directory (a tenant's `rewards` pointing at another's) is followed.
#[derive(Debug)]
pub struct TenantDir {
    tenant: String,
    rewards: Dir,
    cache: Dir,
}

impl TenantDir {
    /// Opens (creating) `<data_dir>/tenants/<key>/` with its `rewards/` and `cache/`, for the
    /// tenant named `tenant`; every directory below `data_dir` must be a real directory.
    pub fn open(data_dir: &Path, key: &str, tenant: &str) -> std::io::Result<TenantDir> {
        let refuse = |e: ReadError, what: &Path| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{}: {e}", what.display()))
        };
        let root = Dir::create(data_dir)?;
        let tenants = root.sub("tenants", 0o700).map_err(|e| refuse(e, &data_dir.join("tenants")))?;
        let own = tenants.sub(key, 0o700).map_err(|e| refuse(e, &tenants.path().join(key)))?;
        let rewards = own.sub("rewards", 0o700).map_err(|e| refuse(e, &own.path().join("rewards")))?;
        let cache = own.sub("cache", 0o700).map_err(|e| refuse(e, &own.path().join("cache")))?;
        Ok(TenantDir { tenant: tenant.to_string(), rewards, cache })
    }

    /// The tenant's compile cache, as a path through the descriptor held open on it: the
    /// cache directory swapped for a link while the server runs does not redirect the
    /// compiler's cache writes.
    pub fn cache(&self) -> PathBuf {
        self.cache.held_path()
    }

    /// Writes a reward: module, then metadata (its presence is what makes the reward exist),
    /// each synced to disk before it is renamed into place.
    pub fn save(&self, meta: &Meta, wasm: &[u8]) -> std::io::Result<()> {
        self.rewards.write_durable(Path::new(&format!("{}.wasm", meta.id)), wasm, 0o600)?;
        let json = serde_json::to_vec(meta).expect("metadata serialises");
        self.rewards.write_durable(Path::new(&format!("{}.json", meta.id)), &json, 0o600)
    }

    /// Removes a reward (metadata first).
    pub fn remove(&self, id: &str) -> std::io::Result<()> {
        self.rewards.remove(Path::new(&format!("{id}.json")))?;
        let _ = self.rewards.remove(Path::new(&format!("{id}.wasm")));
        Ok(())
    }

    /// Whether reward `id` is on disk (another replica sharing the volume may have removed it).
    pub fn exists(&self, id: &str) -> bool {
        valid_id(id) && self.rewards.is_file(Path::new(&format!("{id}.json")))
    }

    /// Reward `id` from disk (another replica sharing the volume may have stored it).
    pub fn load_one(&self, id: &str) -> Option<(Meta, Vec<u8>)> {
        if !valid_id(id) {
            return None;
        }
        self.read_entry(id).ok()
    }

    /// The ids on disk.
    pub fn ids(&self) -> Vec<String> {
        self.rewards
            .names()
            .into_iter()
            .filter_map(|n| n.strip_suffix(".json").map(String::from))
            .filter(|id| valid_id(id))
            .collect()
    }

    /// Every stored reward's metadata and module bytes; unreadable, half-written or foreign
    /// entries are skipped with a warning (and stray temporary files removed).
    pub fn load_all(&self) -> Vec<(Meta, Vec<u8>)> {
        let mut out = Vec::new();
        for name in self.rewards.names() {
            if name.starts_with('.') && name.ends_with(".tmp") {
                let _ = self.rewards.remove(Path::new(&name));
                continue;
            }
            let Some(id) = name.strip_suffix(".json") else { continue };
            if !valid_id(id) {
                continue;
            }
            match self.read_entry(id) {
                Ok(entry) => out.push(entry),
                Err(why) => {
                    tracing::warn!(file = %self.rewards.path().join(&name).display(), %why, "skipping a stored reward")
                }
            }
        }
        out
    }

    /// Reads `<id>.json` and `<id>.wasm`; the metadata must be this tenant's reward of that id
    /// (its id recomputed from tenant, env, language and code), so a file copied in from
    /// another tenant's directory is not served as this tenant's.
    fn read_entry(&self, id: &str) -> Result<(Meta, Vec<u8>), SkippedEntry> {
        let skip = |why: String| SkippedEntry(why);
        let read = |name: String, cap: u64| {
            self.rewards.read(Path::new(&name), cap, Expect::default()).map_err(|e| skip(e.to_string()))
        };
        let meta: Meta = serde_json::from_slice(&read(format!("{id}.json"), MAX_META_BYTES)?)
            .map_err(|e| skip(dycot_interface::files::ParseError::json("reward metadata", &e).to_string()))?;
        if let Some(d) = &meta.descriptor {
            d.validate().map_err(|e| skip(format!("its descriptor: {e}")))?;
        }
        if meta.id != id || reward_id(&self.tenant, &meta.env_key(), meta.lang, &meta.code) != id {
            return Err(skip("the metadata is not this tenant's reward of that id".into()));
        }
        let wasm = read(format!("{id}.wasm"), dycot_engine::CompileLimits::default().max_module_bytes)
            .map_err(|SkippedEntry(e)| skip(format!("module: {e}")))?;
        if module_digest(&wasm) != meta.wasm_sha256 {
            return Err(skip("the module is not the one its metadata was stored with".into()));
        }
        Ok((meta, wasm))
    }
}

/// Why a stored entry is not served (it is skipped, and the start goes on): what was wrong.
#[derive(Debug)]
struct SkippedEntry(String);

impl std::fmt::Display for SkippedEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Ids are 32 lowercase hex digits; nothing else names a file.
pub fn valid_id(id: &str) -> bool {
    id.len() == 32 && id.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// The stable id of a reward: tenant, env (its [`Meta::env_key`]), language and code.
pub fn reward_id(tenant: &str, env: &str, lang: Lang, code: &str) -> String {
    let mut h = Sha256::new();
    for part in ["dycot-reward-v1", tenant, env, lang.as_str(), code] {
        h.update(part.as_bytes());
        h.update([0]);
    }
    hex::encode(&h.finalize()[..16])
}

/// What a reward's id says about its env: a built-in env's id, or the whole descriptor the
/// client sent (so the same code for two described envs gets two ids).
pub fn env_key(env: &EnvDescriptor, described: bool) -> String {
    if described {
        format!("descriptor:{}", env.to_json())
    } else {
        env.id.clone()
    }
}

impl Meta {
    /// Bytes its metadata file takes.
    pub fn stored_len(&self) -> u64 {
        serde_json::to_vec(self).map_or(u64::MAX, |v| v.len() as u64)
    }

    /// [`env_key`] of this reward's env.
    pub fn env_key(&self) -> String {
        match &self.descriptor {
            Some(d) => env_key(d, true),
            None => self.env.clone(),
        }
    }

    /// The descriptor of this reward's env: the one the client sent, else the built-in env's
    /// (`None` for an env this build does not have).
    pub fn env_descriptor(&self) -> Option<Arc<EnvDescriptor>> {
        match &self.descriptor {
            Some(d) => Some(Arc::new(d.clone())),
            None => dycot_envs::descriptor(&self.env).map(|d| Arc::new(d.clone())),
        }
    }

    /// The line map persisted with it.
    pub fn line_map(&self) -> LineMap {
        LineMap { first_line: self.first_line, lines: self.lines }
    }
}
