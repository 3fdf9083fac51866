//! A single-node Ray head on this machine's loopback, for tests and benchmarks: started with
//! `ray start --head` on free ports and a private temporary directory, with token
//! authentication on and usage stats off, and stopped when dropped. Stopping is Ray's own
//! `ray stop --force`, which ends every Ray process of this user on the machine: use it where
//! no other Ray runs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::{Address, JobsClient, RayError, Token};

/// A running local head; dropping it stops Ray on this machine.
#[derive(Debug)]
pub struct LocalHead {
    ray: PathBuf,
    address: Address,
    token: Token,
    /// Ray's session files; removed after the head stopped.
    _temp: tempfile::TempDir,
}

fn free_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

impl LocalHead {
    /// Starts a head with `cpus` CPUs using the `ray` CLI at `ray`, and waits (up to
    /// `wait`) until its Jobs API answers.
    pub async fn start(ray: &Path, cpus: u32, wait: Duration) -> Result<LocalHead, RayError> {
        let failed = |detail: String| RayError::Unreachable { address: "a local head".into(), detail };
        let port = |_| free_port().map_err(|e| failed(format!("no free port: {e}")));
        let [dashboard, gcs, agent, client, metrics] = [0; 5].map(port);
        let dashboard = dashboard?.to_string();
        let token = Token::new(hex::encode(rand::random::<[u8; 16]>()));
        let address = Address::parse(&format!("127.0.0.1:{dashboard}"))?;
        let temp = tempfile::Builder::new()
            .prefix("dycot-ray-")
            .tempdir()
            .map_err(|e| failed(format!("no temporary directory: {e}")))?;
        let temp_path = temp.path().to_path_buf();
        let head = LocalHead { ray: ray.to_path_buf(), address, token, _temp: temp };
        let status = Command::new(ray)
            .args(["start", "--head", "--disable-usage-stats", "--dashboard-host", "127.0.0.1"])
            .args(["--node-ip-address", "127.0.0.1", "--num-cpus", &cpus.to_string()])
            .args(["--dashboard-port", &dashboard])
            .args(["--port", &gcs?.to_string(), "--dashboard-agent-listen-port", &agent?.to_string()])
            .args(["--ray-client-server-port", &client?.to_string(), "--metrics-export-port", &metrics?.to_string()])
            .arg("--temp-dir")
            .arg(&temp_path)
            .envs(head.env())
            .stdout(std::process::Stdio::null())
            .status()
            .map_err(|e| failed(format!("cannot run {}: {e}", ray.display())))?;
        if !status.success() {
            return Err(failed(format!("`{} start --head` failed ({status})", ray.display())));
        }
        let client = head.client()?;
        let deadline = Instant::now() + wait;
        loop {
            match client.version().await {
                Ok(_) => return Ok(head),
                Err(e) if Instant::now() >= deadline => return Err(e),
                Err(_) => tokio::time::sleep(Duration::from_millis(300)).await,
            }
        }
    }

    /// The environment a Ray process of this head needs (the token, token mode, no usage
    /// stats).
    pub fn env(&self) -> [(&'static str, String); 3] {
        [
            ("RAY_AUTH_TOKEN", self.token.0.clone()),
            ("RAY_AUTH_MODE", "token".into()),
            ("RAY_USAGE_STATS_ENABLED", "0".into()),
        ]
    }

    /// The dashboard's address.
    pub fn address(&self) -> &Address {
        &self.address
    }

    /// The head's token.
    pub fn token(&self) -> &Token {
        &self.token
    }

    /// A client of this head.
    pub fn client(&self) -> Result<JobsClient, RayError> {
        JobsClient::new(self.address.clone(), Some(self.token.clone()))
    }
}

impl Drop for LocalHead {
    fn drop(&mut self) {
        let _ = Command::new(&self.ray)
            .args(["stop", "--force"])
            .envs(self.env())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status();
    }
}
