//! Counters of the service, rendered in the Prometheus text format.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;

/// Upper bounds of the request latency histogram, seconds.
const BUCKETS: [f64; 12] = [0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0];

#[derive(Debug, Default)]
struct Inner {
    requests: BTreeMap<(String, u16), u64>,
    latency_buckets: [u64; BUCKETS.len()],
    latency_count: u64,
    latency_sum: f64,
    compiles: u64,
    compile_seconds: f64,
    cache_hits: u64,
    transitions: u64,
    traps: BTreeMap<String, u64>,
    rejected: BTreeMap<&'static str, u64>,
}

/// The service's counters.
#[derive(Debug, Default)]
pub struct Metrics(Mutex<Inner>);

impl Metrics {
    fn with(&self, f: impl FnOnce(&mut Inner)) {
        f(&mut self.0.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// One answered request on `route` (the route template, never the raw path).
    pub fn request(&self, route: &str, status: u16, seconds: f64) {
        self.with(|m| {
            *m.requests.entry((route.to_string(), status)).or_default() += 1;
            for (i, b) in BUCKETS.iter().enumerate() {
                if seconds <= *b {
                    m.latency_buckets[i] += 1;
                }
            }
            m.latency_count += 1;
            m.latency_sum += seconds;
        });
    }

    /// A compile that ran (`seconds`) or was answered from a cache.
    pub fn compile(&self, seconds: f64, cache_hit: bool) {
        self.with(|m| {
            if cache_hit {
                m.cache_hits += 1;
            } else {
                m.compiles += 1;
                m.compile_seconds += seconds;
            }
        });
    }

    /// Transitions evaluated.
    pub fn transitions(&self, n: usize) {
        self.with(|m| m.transitions += n as u64);
    }

    /// A reward failure while evaluating, by its kind (`trap:fuel`, `invalid_output`, ...).
    pub fn trap(&self, kind: String) {
        self.with(|m| *m.traps.entry(kind).or_default() += 1);
    }

    /// A request refused before it reached a handler, by reason.
    pub fn rejected(&self, reason: &'static str) {
        self.with(|m| *m.rejected.entry(reason).or_default() += 1);
    }

    /// The text format, with the job counts by state appended.
    pub fn render(&self, jobs: &BTreeMap<&'static str, u64>) -> String {
        let m = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let mut s = String::new();
        let _ = writeln!(s, "# HELP dycot_requests_total Requests answered, by route and status.");
        let _ = writeln!(s, "# TYPE dycot_requests_total counter");
        for ((route, status), n) in &m.requests {
            let _ = writeln!(s, "dycot_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}");
        }
        let _ = writeln!(s, "# HELP dycot_request_duration_seconds Request latency.");
        let _ = writeln!(s, "# TYPE dycot_request_duration_seconds histogram");
        for (b, n) in BUCKETS.iter().zip(m.latency_buckets) {
            let _ = writeln!(s, "dycot_request_duration_seconds_bucket{{le=\"{b}\"}} {n}");
        }
        let _ = writeln!(s, "dycot_request_duration_seconds_bucket{{le=\"+Inf\"}} {}", m.latency_count);
        let _ = writeln!(s, "dycot_request_duration_seconds_sum {}", m.latency_sum);
        let _ = writeln!(s, "dycot_request_duration_seconds_count {}", m.latency_count);
        let counters = [
            ("dycot_compiles_total", "Compiler runs.", m.compiles as f64),
            ("dycot_compile_seconds_total", "Seconds spent compiling.", m.compile_seconds),
            ("dycot_compile_cache_hits_total", "Compiles answered from a cache.", m.cache_hits as f64),
            ("dycot_transitions_evaluated_total", "Transitions evaluated.", m.transitions as f64),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(s, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {v}");
        }
        let _ = writeln!(s, "# HELP dycot_traps_total Reward failures while evaluating, by kind.");
        let _ = writeln!(s, "# TYPE dycot_traps_total counter");
        for (k, n) in &m.traps {
            let _ = writeln!(s, "dycot_traps_total{{kind=\"{k}\"}} {n}");
        }
        let _ = writeln!(s, "# HELP dycot_rejected_requests_total Requests refused before a handler, by reason.");
        let _ = writeln!(s, "# TYPE dycot_rejected_requests_total counter");
        for (k, n) in &m.rejected {
            let _ = writeln!(s, "dycot_rejected_requests_total{{reason=\"{k}\"}} {n}");
        }
        let _ = writeln!(s, "# HELP dycot_jobs Training jobs, by state.");
        let _ = writeln!(s, "# TYPE dycot_jobs gauge");
        for (k, n) in jobs {
            let _ = writeln!(s, "dycot_jobs{{state=\"{k}\"}} {n}");
        }
        s
    }
}
