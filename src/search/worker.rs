//! The candidate worker: one candidate from its Code answer (or the Analysis's improved
//! reward) through sandbox checks and Repair to a usable reward or a recorded failure, as one
//! state machine ([`Step`]). Candidates of an iteration run as concurrent tasks sharing a
//! [`Ctx`].

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use dycot_engine::{Compiler, Lang, Sandbox, Snippet};
use dycot_envs::EnvDescriptor;

use super::answer::{failure_of, read_answer, Failure};
use super::prompt::{CodeJob, RepairInput, StagePrompts};
use super::{signs, structured, Attempt, Author, Candidate, FailureKind, FuzzNote, Method, Mode, Origin};
use crate::fuzz;
use crate::run::dir::RunDir;
use crate::run::{HackingPolicy, Plan, SearchConfig, SignFlip};
use dycot_llm::Stage;
use dycot_ppo::smoke::{self, CheckOptions};

use crate::controllers::ModelSelector;
use dycot_llm::{Client, Request};

/// What Repair reads about a fuzzer finding: what broke, where, and the shrunk input as named
/// fields (values that are zero are left out).
fn fuzz_diagnostic(f: &fuzz::Finding, d: &EnvDescriptor, source: &str) -> String {
    let mut s = format!("`dycot fuzz` found {} [{}]: {}", f.kind.as_str(), f.class, f.detail);
    if let Some(l) = f.line {
        if let Some(text) = source.lines().nth(l.saturating_sub(1) as usize) {
            s.push_str(&format!("\nline {l}: {}", text.trim()));
        }
    }
    let describe = |t: &dycot_engine::transition::Transition| {
        let mut parts = Vec::new();
        let named = |prefix: &str, fields: &[dycot_envs::Field], values: &[f32], parts: &mut Vec<String>| {
            for (field, v) in fields.iter().zip(values) {
                if *v != 0.0 {
                    parts.push(format!("{prefix}{} = {v}", field.name));
                }
            }
        };
        named("obs.", &d.observation, &t.obs, &mut parts);
        named("next_obs.", &d.observation, &t.next_obs, &mut parts);
        named("", &d.quantities, &t.quantities, &mut parts);
        if t.action.iter().any(|a| *a != 0.0) {
            parts.push(format!("action = {:?}", t.action));
        }
        for (on, name) in [(t.episode_start, "episode_start"), (t.terminated, "terminated"), (t.truncated, "truncated")]
        {
            if on {
                parts.push(name.to_string());
            }
        }
        if parts.is_empty() {
            "every field 0".to_string()
        } else {
            parts.join(", ")
        }
    };
    match &f.input {
        Some(fuzz::Input::One(t)) => s.push_str(&format!("\nThe transition that shows it: {}", describe(t))),
        Some(fuzz::Input::Episode(ts)) => {
            if let Some(last) = ts.last() {
                s.push_str(&format!(
                    "\nIt shows after {} transitions of one episode (it depends on the State history); the last one: {}",
                    ts.len(),
                    describe(last)
                ));
            }
        }
        None => {}
    }
    s
}

/// What candidate tasks share.
pub(super) struct Ctx {
    pub env: &'static EnvDescriptor,
    pub client: Option<Client>,
    pub compiler: Compiler,
    pub sandbox: Sandbox,
    pub prompts: PathBuf,
    pub search: SearchConfig,
    pub verbose: bool,
    pub dir: Arc<RunDir>,
    pub selector: Mutex<ModelSelector>,
    /// The Repair model of this iteration, chosen at its first repair.
    pub repair_model: Mutex<Option<String>>,
    /// The cluster fuzz passes go to (the `ray` executor with `fuzz_on_cluster`).
    pub remote_fuzz: Option<Arc<crate::executor::ray::RayExecutor>>,
}

/// Where a candidate's worker stands: the stage about to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Step {
    /// Ask the Code model (a fresh candidate).
    Code,
    /// Compile and smoke-check the last attempt; on failure, Repair call `next_repair`.
    Check {
        /// The Repair call that follows a failure.
        next_repair: u32,
    },
    /// Repair call `n` (from 0) on the last failed attempt.
    Repair {
        /// Which call.
        n: u32,
    },
    /// Repairs used up: one structured regeneration of a free-form candidate, where allowed.
    Fallback,
    /// Write the candidate's files and report it.
    Done,
}

impl Ctx {
    pub(super) fn client(&self) -> &Client {
        self.client.as_ref().expect("LLM methods have a client")
    }

    pub(super) fn say(&self, msg: impl AsRef<str>) {
        if self.verbose {
            // Progress is best effort: a closed stderr (`dycot run 2>&1 | head`) must not
            // panic a worker. Messages quote reward code's panics: no raw control characters.
            let line = dycot_interface::text::escape_controls(msg.as_ref(), true);
            match self.client.as_ref().and_then(Client::progress) {
                // Above the live lines of the calls in flight.
                Some(p) => p.say(&line),
                None => {
                    use std::io::Write;
                    let _ = writeln!(std::io::stderr(), "{line}");
                }
            }
        }
    }

    pub(super) fn stage_prompts(&self) -> StagePrompts<'_> {
        StagePrompts { dir: &self.prompts, env: self.env, search: &self.search }
    }

    /// Code request of candidate `job.j`.
    fn code_request(&self, job: &CodeJob, mode: Mode) -> Result<Request, crate::prompts::PromptError> {
        self.stage_prompts().code(job, mode)
    }

    /// Compiles and smoke-checks `source` in the sandbox.
    async fn sandbox_check(self: &Arc<Self>, source: String, lang: Lang) -> Result<(String, Vec<String>), Failure> {
        let ctx = self.clone();
        let src = source.clone();
        let report = tokio::task::spawn_blocking(move || {
            let snippet = Snippet { lang, source: src };
            smoke::check(
                &ctx.compiler,
                &ctx.sandbox,
                &snippet,
                ctx.env,
                CheckOptions { transitions: ctx.search.smoke_transitions, num_envs: 8, seed: ctx.search.seed },
            )
        })
        .await
        .map_err(|e| Failure { kind: FailureKind::Host, message: e.to_string(), context: String::new() })?;
        match (report.ok, report.error) {
            (true, _) => Ok((
                report.wasm_hash.unwrap_or_default(),
                report.outputs.iter().skip(1).map(|o| o.name.clone()).collect(),
            )),
            (false, Some(e)) => Err(failure_of(&e, &source)),
            (false, None) => Err(Failure {
                kind: FailureKind::Check,
                message: "the sandbox check failed".into(),
                context: String::new(),
            }),
        }
    }

    /// Runs candidate `c` from `step` to the end. A fresh candidate starts at [`Step::Code`],
    /// the Analysis's improved reward at [`Step::Check`].
    pub(super) async fn work(self: Arc<Self>, mut c: Candidate, job: CodeJob, mut step: Step) -> Candidate {
        let repairs = if job.method == Method::Eureka { 0 } else { self.search.repair_attempts };
        loop {
            let shown = match step {
                Step::Code => Some("generating"),
                Step::Check { .. } => Some("checking"),
                Step::Repair { n } if n < repairs => Some("repairing"),
                _ => None,
            };
            if let Some(stage) = shown {
                self.stage(&c, stage);
            }
            step = match step {
                Step::Code => self.code(&mut c, &job).await,
                Step::Check { .. } if self.check_last(&mut c, job.followed_plan()).await => Step::Done,
                Step::Check { next_repair } => Step::Repair { n: next_repair },
                Step::Repair { n } if n >= repairs => Step::Fallback,
                Step::Repair { n } => self.repair(&mut c, &job, n).await,
                Step::Fallback => {
                    self.fallback(&mut c, &job).await;
                    Step::Done
                }
                Step::Done => return self.finish(c),
            };
        }
    }

    /// Records that candidate `c` enters `stage` (`generating`, `checking`, `fuzzing`,
    /// `repairing`): what the dashboard shows while it works.
    fn stage(&self, c: &Candidate, stage: &str) {
        self.dir.event(
            "candidate_stage",
            serde_json::json!({"k": c.iteration, "candidate": c.index, "stage": stage, "attempts": c.attempts.len()}),
        );
    }

    /// The Code stage: one answer, read into a snippet.
    async fn code(&self, c: &mut Candidate, job: &CodeJob) -> Step {
        let by = Author::new(Stage::Code, &job.model);
        let answer = match self.code_request(job, job.mode) {
            Ok(req) => {
                self.client().complete(&req).await.map(|r| r.text).map_err(|e| (FailureKind::Llm, e.to_string()))
            }
            Err(e) => Err((FailureKind::Prompt, e.to_string())),
        };
        let text = match answer {
            Ok(text) => text,
            Err((kind, e)) => {
                c.attempts.push(Attempt::failed(by, String::new(), kind, e));
                return Step::Done;
            }
        };
        c.lang = self.search.lang;
        match read_answer(self.env, &text, job.mode, job.plan.as_ref(), job.method, c.lang) {
            Ok((source, lines)) => {
                c.lines = lines;
                c.attempts.push(Attempt::answered(by, text, source));
                Step::Check { next_repair: 0 }
            }
            Err(f) => {
                c.attempts.push(Attempt::failed(by, text, f.kind, f.message));
                Step::Repair { n: 0 }
            }
        }
    }

    /// This iteration's Repair model: selected at the first repair, then kept.
    fn repair_model(&self, job: &CodeJob) -> String {
        let mut slot = self.repair_model.lock().unwrap_or_else(|p| p.into_inner());
        slot.get_or_insert_with(|| {
            self.selector
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .select(Stage::Repair, job.k)
                .unwrap_or_else(|_| job.model.clone())
        })
        .clone()
    }

    /// Repair call `n` on the last failed attempt: the faulty code and its typed diagnostic.
    async fn repair(&self, c: &mut Candidate, job: &CodeJob, n: u32) -> Step {
        let last = c.attempts.last().expect("a failed attempt").clone();
        let model = self.repair_model(job);
        let by = Author::new(Stage::Repair, &model);
        self.say(format!(
            "    candidate {}: {} -> repair {} with {model}",
            c.index,
            last.error_kind.as_ref().map_or("", |k| k.as_str()),
            n + 1
        ));
        self.dir.event("repair", serde_json::json!({"k": job.k, "candidate": c.index, "attempt": n + 1, "model": model, "error_kind": last.error_kind, "error": last.error}));
        let mode = c.mode;
        let faulty = match (&c.lines, mode) {
            (Some(lines), Mode::Structured) if last.error_kind != Some(FailureKind::Grammar) => {
                structured::lines_text(lines)
            }
            _ if last.source.is_empty() => last.answer.clone(),
            _ => last.source.clone(),
        };
        let (kind, error) =
            (last.error_kind.as_ref().map_or("", |k| k.as_str()), last.error.clone().unwrap_or_default());
        let input = RepairInput { error_kind: kind, error: &error, faulty: &faulty, n };
        let req = match self.stage_prompts().repair(job, c.index, mode, &model, &input) {
            Ok(r) => r,
            Err(e) => {
                c.attempts.push(Attempt::failed(by, String::new(), FailureKind::Prompt, e.to_string()));
                return Step::Fallback;
            }
        };
        let text = match self.client().complete(&req).await {
            Ok(r) => r.text,
            Err(e) => {
                c.attempts.push(Attempt::failed(by, String::new(), FailureKind::Llm, e.to_string()));
                return Step::Repair { n: n + 1 };
            }
        };
        match read_answer(self.env, &text, mode, job.plan.as_ref(), job.method, c.lang) {
            Err(f) => {
                c.attempts.push(Attempt::failed(by, text, f.kind, f.message));
                Step::Repair { n: n + 1 }
            }
            Ok((source, lines)) => {
                if lines.is_some() {
                    c.lines = lines;
                }
                c.attempts.push(Attempt::answered(by, text, source));
                Step::Check { next_repair: n + 1 }
            }
        }
    }

    /// A free-form Code candidate that repairs could not fix is asked for once more in
    /// structured mode (when `fallback_structured` allows it).
    async fn fallback(self: &Arc<Self>, c: &mut Candidate, job: &CodeJob) {
        if !(c.mode == Mode::FreeForm
            && self.search.fallback_structured
            && job.method != Method::Eureka
            && c.origin == Origin::Code)
        {
            return;
        }
        let repairs = self.search.repair_attempts;
        self.say(format!(
            "    candidate {}: still failing after {repairs} repairs, regenerating in structured mode",
            c.index
        ));
        self.dir.event("fallback_structured", serde_json::json!({"k": job.k, "candidate": c.index}));
        c.mode = Mode::Structured;
        c.origin = Origin::Fallback;
        let fallback = CodeJob { plan: None, method: Method::ZeroShot, ..job.clone() };
        let Ok(req) = self.code_request(&fallback, Mode::Structured) else { return };
        let by = Author::new(Stage::Code, &job.model);
        match self.client().complete(&req).await {
            Ok(r) => match read_answer(self.env, &r.text, Mode::Structured, None, Method::ZeroShot, c.lang) {
                Ok((source, lines)) => {
                    c.lines = lines;
                    c.attempts.push(Attempt::answered(by, r.text, source));
                    self.check_last(c, None).await;
                }
                Err(f) => c.attempts.push(Attempt::failed(by, r.text, f.kind, f.message)),
            },
            Err(e) => c.attempts.push(Attempt::failed(by, String::new(), FailureKind::Llm, e.to_string())),
        }
    }

    /// Fuzzes `source` (which passed the smoke check) for `search.fuzz_seconds`, stopping at
    /// the first finding.
    /// With a cluster for fuzz passes, the pass runs there; one that cannot (the cluster does
    /// not answer, every job failed) runs here instead.
    async fn fuzz(self: &Arc<Self>, source: String, lang: Lang) -> Vec<fuzz::Finding> {
        if let Some(ray) = &self.remote_fuzz {
            let ctx = self.clone();
            let snippet = Snippet { lang, source: source.clone() };
            let compiled = tokio::task::spawn_blocking(move || ctx.compiler.compile(&snippet, ctx.env).ok());
            if let Ok(Some(compiled)) = compiled.await {
                match ray
                    .fuzz(self.env, &compiled, self.search.fuzz_seconds, self.search.seed, self.search.alignment_floor)
                    .await
                {
                    Ok(findings) => return self.confirmed(&compiled, findings),
                    Err(e) => self.say(format!("    fuzzing on the Ray cluster failed ({e}); fuzzing here instead")),
                }
            }
        }
        let ctx = self.clone();
        tokio::task::spawn_blocking(move || {
            let compiled = ctx.compiler.compile(&Snippet { lang, source }, ctx.env).ok()?;
            let opts = fuzz::Options {
                budget: fuzz::Budget::Time(std::time::Duration::from_secs_f64(ctx.search.fuzz_seconds)),
                seed: ctx.search.seed,
                stop_on_finding: true,
                alignment_floor: ctx.search.alignment_floor,
                ..fuzz::Options::default()
            };
            fuzz::fuzz(&ctx.sandbox, &compiled, ctx.env, &opts).ok().map(|r| r.findings)
        })
        .await
        .ok()
        .flatten()
        .unwrap_or_default()
    }

    /// A cluster's findings as far as the host can confirm them: a trap or an invalid output
    /// is kept only when its input fails here too, with the host's own account of the
    /// failure; other kinds (nondeterminism, state leaks, reward hacking) are taken as
    /// reported, since one replay cannot show them.
    fn confirmed(&self, compiled: &dycot_engine::CompiledReward, findings: Vec<fuzz::Finding>) -> Vec<fuzz::Finding> {
        let Ok(module) = self.sandbox.load(compiled, self.env) else { return Vec::new() };
        findings
            .into_iter()
            .filter_map(|mut f| {
                if !matches!(f.kind, fuzz::FindingKind::Trap | fuzz::FindingKind::InvalidOutput) {
                    return Some(f);
                }
                match f.input.as_ref().map(|i| fuzz::replay(&module, self.env, i)) {
                    Some(Ok(Some(failure))) => {
                        f.detail = failure;
                        Some(f)
                    }
                    _ => {
                        self.say(format!(
                            "    a {} finding from the cluster did not reproduce here; dropped",
                            f.kind.as_str()
                        ));
                        None
                    }
                }
            })
            .collect()
    }

    /// Sandbox-checks the source of the candidate's last attempt and fuzzes it: accepts it, or
    /// records the failure (class, message, snippet line, the fuzzer's counterexample) on that
    /// attempt for the Repair prompt.
    async fn check_last(self: &Arc<Self>, c: &mut Candidate, plan: Option<&Plan>) -> bool {
        let mut source = c.attempts.last().map(|a| a.source.clone()).unwrap_or_default();
        let mut checked = self.sandbox_check(source.clone(), c.lang).await;
        c.signs = None;
        if checked.is_ok() {
            if let Some((signed, flip, module)) = self.sign_search(c, plan, &source).await {
                (source, checked, c.signs) = (signed, Ok(module), Some(flip));
            }
        }
        let checked = match checked {
            Ok(module) if self.search.fuzz_seconds > 0.0 => {
                self.stage(c, "fuzzing");
                let mut blocking = None;
                for f in self.fuzz(source.clone(), c.lang).await {
                    let blocked =
                        f.kind != fuzz::FindingKind::RewardHacking || self.search.fuzz_hacking == HackingPolicy::Repair;
                    let detail = fuzz_diagnostic(&f, self.env, &source);
                    self.dir.event("fuzz_finding", serde_json::json!({"k": c.iteration, "candidate": c.index, "kind": f.kind.as_str(), "class": f.class, "blocked": blocked}));
                    self.say(format!(
                        "    candidate {}: fuzzing found {} [{}]{}",
                        c.index,
                        f.kind.as_str(),
                        f.class,
                        if blocked { " -> repair" } else { "" }
                    ));
                    c.fuzz.push(FuzzNote {
                        attempt: c.attempts.len() - 1,
                        kind: f.kind.as_str().into(),
                        class: f.class.clone(),
                        detail: detail.clone(),
                        blocked,
                    });
                    if blocked && blocking.is_none() {
                        let kind = match f.kind {
                            fuzz::FindingKind::Trap => FailureKind::Sandbox(dycot_engine::ErrorKind::Trap),
                            fuzz::FindingKind::InvalidOutput => {
                                FailureKind::Sandbox(dycot_engine::ErrorKind::InvalidOutput)
                            }
                            fuzz::FindingKind::Nondeterminism => FailureKind::Nondeterminism,
                            fuzz::FindingKind::StateLeak => FailureKind::StateLeak,
                            fuzz::FindingKind::RewardHacking => FailureKind::RewardHacking,
                        };
                        blocking = Some(Failure { kind, message: detail, context: String::new() });
                    }
                }
                blocking.map_or(Ok(module), Err)
            }
            other => other,
        };
        match checked {
            Ok(module) => {
                c.accept(source, module);
                true
            }
            Err(f) => {
                if let Some(a) = c.attempts.last_mut() {
                    a.error_kind = Some(f.kind);
                    a.error = Some(format!("{}\n{}", f.message, f.context).trim().to_string());
                }
                false
            }
        }
    }

    /// The host's sign search on a structured candidate that passed the sandbox check
    /// (`search.sign_search`): the re-signed snippet, what changed and its check, when the
    /// search changed something and the result passes the check too.
    async fn sign_search(
        self: &Arc<Self>,
        c: &Candidate,
        plan: Option<&Plan>,
        source: &str,
    ) -> Option<(String, SignFlip, (String, Vec<String>))> {
        if !self.search.sign_search || c.mode != Mode::Structured {
            return None;
        }
        let (ctx, lang, lines, plan, src) = (self.clone(), c.lang, c.lines.clone()?, plan.cloned(), source.to_string());
        let (signed, flip) = tokio::task::spawn_blocking(move || {
            let candidate = signs::Structured { lang, lines: &lines, plan: plan.as_ref(), source: &src };
            signs::search(&ctx.compiler, &ctx.sandbox, ctx.env, candidate, ctx.search.seed)
        })
        .await
        .ok()
        .flatten()?;
        let module = self.sandbox_check(signed.clone(), lang).await.ok()?;
        self.say(format!(
            "    candidate {}: sign search reversed {} (tau {:.2} -> {:.2})",
            c.index,
            flip.flipped.join(", "),
            flip.tau_before,
            flip.tau_after
        ));
        self.dir.event("sign_search", serde_json::json!({"k": c.iteration, "candidate": c.index, "flipped": flip.flipped, "tau_before": flip.tau_before, "tau_after": flip.tau_after}));
        Some((signed, flip, module))
    }

    /// Writes the candidate's files and reports it.
    fn finish(&self, c: Candidate) -> Candidate {
        if let Ok(d) = self.dir.iter_dir(c.iteration) {
            let src = c.snippet.clone().or_else(|| c.attempts.last().map(|a| a.source.clone())).unwrap_or_default();
            let _ = self.dir.write_text(&d.join(format!("cand-{:02}.{}", c.index, c.lang.extension())), &src);
            let _ = self.dir.write_json(&d.join(format!("cand-{:02}.json", c.index)), &c);
        }
        let verdict = if c.usable() {
            format!("usable{} ({} components)", if c.repaired() { " after repair" } else { "" }, c.components.len())
        } else {
            format!(
                "unusable: {}",
                c.attempts.last().and_then(|a| a.error.clone()).unwrap_or_default().lines().next().unwrap_or("")
            )
        };
        self.say(format!("    candidate {}: {verdict}", c.index));
        self.dir.event("candidate", serde_json::json!({"k": c.iteration, "candidate": c.index, "usable": c.usable(), "repaired": c.repaired(), "attempts": c.attempts.len(), "wasm_hash": c.wasm_hash, "status": c.status().to_string()}));
        c
    }
}
