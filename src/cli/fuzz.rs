//! `dycot fuzz`: arguments to options, a finding replayed, findings saved.

use std::path::PathBuf;
use std::process::ExitCode;

use super::train;
use anyhow::Result;
use dycot::check;
use dycot_engine::{Compiler, Lang};

pub(crate) use super::args::FuzzArgs;

/// Runs `dycot fuzz`.
pub(crate) fn fuzz_command(a: FuzzArgs) -> Result<ExitCode> {
    use dycot::fuzz;
    let usage = |kind: &str, message: String| -> Result<ExitCode> {
        if a.json {
            println!("{}", serde_json::json!({"ok": false, "error": {"kind": kind, "message": message}}));
        } else {
            eprintln!("error: {}", dycot_interface::text::escape_controls(&message, true));
        }
        Ok(ExitCode::from(2))
    };
    let d = match a.env.descriptor() {
        Ok(d) => d,
        Err(e) => return usage(e.kind, e.message),
    };
    let snippet = match check::read_snippet(&a.file, a.lang.as_deref().map(|l| Lang::parse(l).expect("clap validated")))
    {
        Ok(s) => s,
        Err(e) => return usage(e.kind, e.message),
    };
    let sandbox = dycot_ppo::smoke::default_sandbox()?;
    let compiled = match Compiler::default().compile(&snippet, d) {
        Ok(c) => c,
        Err(e) => {
            if a.json {
                println!("{}", serde_json::json!({"ok": false, "error": e.to_json()}));
            } else {
                eprintln!("error: {}", check::show(&e));
            }
            return Ok(ExitCode::from(2));
        }
    };
    let module = match sandbox.load(&compiled, d) {
        Ok(m) => m,
        Err(e) => return usage(e.kind().as_str(), e.to_string()),
    };
    let policy = match &a.policy {
        None => None,
        Some(p) => match train::policy_file(p)
            .map_err(|e| e.to_string())
            .and_then(|p| dycot_ppo::checkpoint::load(&p).map_err(|e| e.to_string()))
        {
            Ok(pol) if pol.env == d.id => Some(std::sync::Arc::new(pol)),
            Ok(pol) => return usage("usage", format!("{}: a policy for `{}`, not `{}`", p.display(), pol.env, d.id)),
            Err(e) => return usage("checkpoint", e),
        },
    };
    if let Some(path) = &a.replay {
        let text = match read_bounded(path, 64 << 20) {
            Ok(t) => t,
            Err(e) => return usage("io", e),
        };
        let input = match fuzz::read_input(&text, d) {
            Ok(i) => i,
            Err(e @ fuzz::ReplayError::Unreadable { .. }) => {
                return usage("invalid_input", format!("{}: {e}", path.display()))
            }
            Err(e) => return usage("invalid_input", e.to_string()),
        };
        return match fuzz::replay(&module, d, &input) {
            Err(e) => usage("invalid_input", e.to_string()),
            Ok(None) => {
                println!(
                    "{}",
                    if a.json {
                        serde_json::json!({"ok": true, "reproduced": false}).to_string()
                    } else {
                        "does not reproduce".into()
                    }
                );
                Ok(ExitCode::SUCCESS)
            }
            Ok(Some(why)) => {
                println!(
                    "{}",
                    if a.json {
                        serde_json::json!({"ok": false, "reproduced": true, "detail": why}).to_string()
                    } else {
                        format!("reproduces: {}", dycot_interface::text::escape_controls(&why, false))
                    }
                );
                Ok(ExitCode::FAILURE)
            }
        };
    }
    let budget = match (a.time, a.execs) {
        (_, Some(n)) => fuzz::Budget::Executions(n),
        (Some(t), None) if t.is_finite() && t > 0.0 && t <= 86_400.0 => {
            fuzz::Budget::Time(std::time::Duration::from_secs_f64(t))
        }
        (Some(t), None) => return usage("usage", format!("--time {t}: seconds between 0 and 86400")),
        (None, None) => fuzz::Budget::Time(std::time::Duration::from_secs(10)),
    };
    let guidance = if a.no_coverage { fuzz::Guidance::Random } else { fuzz::Guidance::Coverage };
    let opts = fuzz::Options {
        budget,
        seed: a.seed,
        guidance,
        hacking_probe: true,
        policy,
        stop_on_finding: false,
        ..fuzz::Options::default()
    };
    let report = match fuzz::fuzz(&sandbox, &compiled, d, &opts) {
        Ok(r) => r,
        Err(e) => return usage(e.kind().as_str(), e.to_string()),
    };
    let dir = a.corpus.clone().unwrap_or_else(|| {
        let name = a.file.file_name().map_or_else(|| "snippet".into(), |n| n.to_string_lossy().into_owned());
        PathBuf::from("runs/fuzz").join(name)
    });
    fuzz::corpus::save(&dir, &report.findings, a.corpus.is_none())?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "{} transitions in {:.1} s ({:.0}/s), {} of {} edges, {} inputs in the corpus; reference: {}",
            report.executions,
            report.seconds,
            report.executions as f64 / report.seconds.max(1e-9),
            report.coverage.edges_hit,
            report.coverage.edges_total,
            report.corpus,
            report.reference
        );
        if let Some(a) = &report.alignment {
            println!(
                "trajectory alignment: Kendall tau {:.2} between the reward's returns and the fitness over {} episodes",
                a.tau, a.episodes
            );
        }
        for f in &report.findings {
            let line = f.line.map(|l| format!(" (line {l})")).unwrap_or_default();
            println!(
                "{} [{}]{line}: {}",
                f.kind.as_str(),
                f.class,
                dycot_interface::text::escape_controls(&f.detail, false)
            );
        }
        if !report.findings.is_empty() {
            println!("findings saved in {}", dycot_interface::text::escape_controls(&dir.display().to_string(), false));
        }
    }
    Ok(if report.ok { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

/// Reads a regular file of at most `cap` bytes of UTF-8 text.
pub(crate) fn read_bounded(path: &std::path::Path, cap: u64) -> std::result::Result<String, String> {
    let bytes = dycot_interface::files::read_file(path, cap).map_err(|e| format!("{}: {e}", path.display()))?;
    String::from_utf8(bytes).map_err(|_| format!("{}: not UTF-8", path.display()))
}
