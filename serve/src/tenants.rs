//! Tenants: who may call the service, with which token, under which quotas.
//!
//! The tenants file holds the hex SHA-256 of each token, never the token; a request's bearer
//! token is hashed and compared against every tenant's digest in constant time.

use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use dycot_interface::InvalidSettings;
use serde::{Deserialize, Serialize};

use crate::ServeError;
use sha2::{Digest, Sha256};

/// Largest tenants file read, bytes.
const MAX_FILE_BYTES: u64 = 1 << 20;
/// Most tenants in one file.
const MAX_TENANTS: usize = 10_000;

/// Per-tenant limits; every field has a default, and the server's own maxima cap them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Quotas {
    /// Sustained requests per second (token bucket rate).
    pub requests_per_second: f64,
    /// Requests allowed in a burst (token bucket size).
    pub burst: u32,
    /// Compiles of this tenant running at once.
    pub concurrent_compiles: u32,
    /// Rewards stored.
    pub max_rewards: usize,
    /// Transitions in one evaluate request.
    pub max_transitions_per_request: usize,
    /// Training jobs queued or running.
    pub max_running_jobs: usize,
    /// Environment steps of one training job.
    pub max_train_steps: u64,
    /// Fuel per transition the tenant's rewards run under.
    pub fuel_per_transition: u64,
    /// Linear memory a tenant's reward may grow to, bytes.
    pub memory_bytes: usize,
}

impl Default for Quotas {
    fn default() -> Self {
        Quotas {
            requests_per_second: 50.0,
            burst: 100,
            concurrent_compiles: 2,
            max_rewards: 1000,
            max_transitions_per_request: 65_536,
            max_running_jobs: 2,
            max_train_steps: 1_000_000,
            fuel_per_transition: 100_000,
            memory_bytes: 64 << 20,
        }
    }
}

impl Quotas {
    /// These quotas, each capped by `max` (the server's maxima).
    pub fn capped(&self, max: &Quotas) -> Quotas {
        Quotas {
            requests_per_second: self.requests_per_second.min(max.requests_per_second),
            burst: self.burst.min(max.burst),
            concurrent_compiles: self.concurrent_compiles.min(max.concurrent_compiles),
            max_rewards: self.max_rewards.min(max.max_rewards),
            max_transitions_per_request: self.max_transitions_per_request.min(max.max_transitions_per_request),
            max_running_jobs: self.max_running_jobs.min(max.max_running_jobs),
            max_train_steps: self.max_train_steps.min(max.max_train_steps),
            fuel_per_transition: self.fuel_per_transition.min(max.fuel_per_transition),
            memory_bytes: self.memory_bytes.min(max.memory_bytes),
        }
    }

    fn validate(&self, who: &str) -> Result<(), InvalidSettings> {
        let bad = |what: &str| Err(InvalidSettings::one(format!("tenant `{who}`: {what}")));
        if !(self.requests_per_second.is_finite() && self.requests_per_second > 0.0) {
            return bad("requests_per_second must be a positive number");
        }
        if self.burst == 0 || self.concurrent_compiles == 0 || self.max_transitions_per_request == 0 {
            return bad("burst, concurrent_compiles and max_transitions_per_request must be at least 1");
        }
        if self.fuel_per_transition == 0 || self.memory_bytes < 65_536 {
            return bad("fuel_per_transition must be at least 1 and memory_bytes at least 65536");
        }
        Ok(())
    }
}

/// One `[[tenant]]` table.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TenantEntry {
    /// Name, shown in logs and metrics.
    pub name: String,
    /// Hex SHA-256 of the tenant's bearer token.
    pub token_sha256: String,
    /// Quotas (defaults where absent).
    #[serde(flatten)]
    pub quotas: Quotas,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TenantsFile {
    #[serde(default)]
    tenant: Vec<TenantEntry>,
}

/// A tenant as the server runs it.
#[derive(Debug)]
pub struct Tenant {
    /// Name.
    pub name: String,
    digest: [u8; 32],
    /// Effective quotas (capped by the server's maxima).
    pub quotas: Quotas,
    bucket: Mutex<Bucket>,
}

#[derive(Debug)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

impl Tenant {
    fn new(name: String, digest: [u8; 32], quotas: Quotas) -> Tenant {
        Tenant {
            name,
            digest,
            bucket: Mutex::new(Bucket { tokens: f64::from(quotas.burst), at: Instant::now() }),
            quotas,
        }
    }

    /// Takes one request from the token bucket; `Err(seconds)` until the next is allowed.
    pub fn admit(&self) -> Result<(), f64> {
        let mut b = self.bucket.lock().unwrap_or_else(|e| e.into_inner());
        let now = Instant::now();
        let rate = self.quotas.requests_per_second;
        b.tokens = (b.tokens + now.duration_since(b.at).as_secs_f64() * rate).min(f64::from(self.quotas.burst));
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - b.tokens) / rate)
        }
    }

    /// Whether `digest` (of a presented token) is this tenant's, compared in constant time.
    pub fn matches(&self, digest: &[u8; 32]) -> bool {
        same(&self.digest, digest)
    }

    /// A short, path-safe key naming this tenant's directory in the data dir.
    pub fn key(&self) -> String {
        hex::encode(&Sha256::digest(self.name.as_bytes())[..8])
    }
}

/// Every tenant of the server.
#[derive(Debug)]
pub struct Tenants(Vec<Tenant>);

/// The hex SHA-256 of `token`, as the tenants file holds it.
pub fn hash_token(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// The SHA-256 of a presented token.
pub fn digest_of(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// Equality of two digests in time independent of where they differ.
fn same(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    std::hint::black_box(diff) == 0
}

impl Tenants {
    /// Reads a tenants file (TOML, `[[tenant]]` tables), quotas capped by `max`.
    pub fn load(path: &Path, max: &Quotas) -> Result<Tenants, ServeError> {
        let file: TenantsFile = dycot_interface::untrusted::read_toml(path, MAX_FILE_BYTES)?;
        let bad = |what: String| ServeError::Settings(InvalidSettings::one(format!("{}: {what}", path.display())));
        if file.tenant.is_empty() {
            return Err(bad("no [[tenant]] tables".into()));
        }
        if file.tenant.len() > MAX_TENANTS {
            return Err(bad(format!("more than {MAX_TENANTS} tenants")));
        }
        let mut out: Vec<Tenant> = Vec::new();
        for t in file.tenant {
            let ok_name = !t.name.is_empty()
                && t.name.len() <= 64
                && t.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
            if !ok_name {
                let shown: String = t.name.escape_debug().take(64).collect();
                return Err(bad(format!("tenant name \"{shown}\": 1 to 64 of [A-Za-z0-9-_.]")));
            }
            let digest: [u8; 32] =
                hex::decode(t.token_sha256.trim()).ok().and_then(|d| d.try_into().ok()).ok_or_else(|| {
                    bad(format!("tenant `{}`: token_sha256 must be 64 hex digits (dycot serve hash-token)", t.name))
                })?;
            t.quotas.validate(&t.name).map_err(|e| e.within(path.display()))?;
            if out.iter().any(|o| o.name == t.name) {
                return Err(bad(format!("tenant `{}` appears twice", t.name)));
            }
            if out.iter().any(|o| same(&o.digest, &digest)) {
                return Err(bad(format!("tenant `{}` has the same token as another tenant", t.name)));
            }
            out.push(Tenant::new(t.name, digest, t.quotas.capped(max)));
        }
        Ok(Tenants(out))
    }

    /// One tenant, `local`, with `token` and the server's maximal quotas.
    pub fn local(token: &str, max: &Quotas) -> Tenants {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        Tenants(vec![Tenant::new("local".into(), digest, max.clone())])
    }

    /// The tenant whose token this is. Every digest is compared, so the time taken does not
    /// tell which tenant (or how much of a digest) matched.
    pub fn authenticate(&self, token: &str) -> Option<&Tenant> {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found = None;
        for t in &self.0 {
            if same(&t.digest, &digest) {
                found = Some(t);
            }
        }
        found
    }

    /// The tenants, to run.
    pub fn into_inner(self) -> Vec<Tenant> {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_matched_by_digest_and_buckets_refill() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.toml");
        let body = format!(
            "[[tenant]]\nname = \"a\"\ntoken_sha256 = \"{}\"\nrequests_per_second = 1000000\nburst = 2\n\
             [[tenant]]\nname = \"b\"\ntoken_sha256 = \"{}\"\n",
            hash_token("ta"),
            hash_token("tb")
        );
        std::fs::write(&p, body).unwrap();
        let ts = Tenants::load(&p, &Quotas { requests_per_second: 5.0, ..Quotas::default() }).unwrap();
        assert_eq!(ts.authenticate("ta").unwrap().name, "a");
        assert_eq!(ts.authenticate("tb").unwrap().name, "b");
        assert!(ts.authenticate("tc").is_none() && ts.authenticate("").is_none());
        let a = ts.authenticate("ta").unwrap();
        assert_eq!(a.quotas.requests_per_second, 5.0, "capped by the server");
        assert!(a.admit().is_ok() && a.admit().is_ok());
        let wait = a.admit().unwrap_err();
        assert!(wait > 0.0 && wait <= 0.2, "{wait}");

        let plain_token = format!("[[tenant]]\nname = \"a\"\ntoken_sha256 = \"{}\"\ntoken = \"x\"\n", hash_token("x"));
        for (bad, why) in [
            ("[[tenant]]\nname = \"a\"\ntoken_sha256 = \"zz\"\n", "64 hex"),
            ("[[tenant]]\nname = \"a b\"\ntoken_sha256 = \"00\"\n", "tenant name"),
            (plain_token.as_str(), "unknown field"),
            ("[[tenant]]\nname = \"a\"\ntoken = \"x\"\n", "token_sha256"),
            ("", "no [[tenant]]"),
        ] {
            std::fs::write(&p, bad).unwrap();
            let e = Tenants::load(&p, &Quotas::default()).unwrap_err().to_string();
            assert!(e.contains(why), "{bad:?}: {e}");
        }
        let dup = format!(
            "[[tenant]]\nname = \"a\"\ntoken_sha256 = \"{0}\"\n[[tenant]]\nname = \"b\"\ntoken_sha256 = \"{0}\"\n",
            hash_token("same")
        );
        std::fs::write(&p, dup).unwrap();
        assert!(Tenants::load(&p, &Quotas::default()).unwrap_err().to_string().contains("same token"));
    }
}
