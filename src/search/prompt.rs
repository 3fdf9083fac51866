//! Each stage's request: its prompt template from `prompts/` filled from the env descriptor and
//! the search's state, its answer budget, its output constraint (JSON schema or grammar) and its
//! seed. The search loop and the prompt-budget tests build requests only through these
//! functions, so what is measured is what is sent.

use std::collections::BTreeMap;
use std::path::Path;

use dycot_envs::EnvDescriptor;

use super::structured;
use super::{Candidate, Iteration, Method, Mode, SearchConfig, TrainOutcome};
use crate::run::{Line, Plan};
use dycot_engine::Lang;

use crate::prompts::{self, PromptError, Template};
use dycot_llm::{Message, Request, Stage, Tag};

/// The sampling-seed streams of a search: every stage call draws its seed from its own
/// stream, keyed by iteration `k`, candidate `j` and repair `n`, so no two calls of a run share
/// a seed however many candidates, repairs or iterations it has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeedStream {
    /// Think of iteration `k`.
    Think,
    /// Code sample `j` of iteration `k`.
    Code,
    /// Repair `n` of candidate `j` of iteration `k`.
    Repair,
    /// Analysis of iteration `k`.
    Analysis,
}

/// The seed of `stream`'s call `(k, j, n)` in a search seeded with `base`: SplitMix64 over
/// the key, so distinct keys give unrelated seeds.
pub fn stream_seed(base: u64, stream: SeedStream, k: u32, j: u32, n: u32) -> u64 {
    fn splitmix(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    [stream as u64 + 1, u64::from(k), u64::from(j), u64::from(n)]
        .into_iter()
        .fold(splitmix(base), |h, part| splitmix(h ^ part))
}

fn seed(cfg: &SearchConfig, stream: SeedStream, k: u32, j: u32, n: u32) -> Option<u64> {
    Some(stream_seed(cfg.seed, stream, k, j, n))
}

/// Longest diagnostic text (characters) a Repair prompt quotes; the rest is cut with a note
/// saying how much was left out.
pub const MAX_DIAGNOSTIC_CHARS: usize = 1500;

/// Most checkpoints an Analysis prompt lists (evenly spaced, the last always included).
pub const MAX_CHECKPOINTS: usize = 6;

/// Builds the stage requests of one search.
#[derive(Debug, Clone, Copy)]
pub struct StagePrompts<'a> {
    /// The template directory.
    pub dir: &'a Path,
    /// The env.
    pub env: &'static EnvDescriptor,
    /// Budgets and seed.
    pub search: &'a SearchConfig,
}

/// What one Code request needs.
#[derive(Debug, Clone)]
pub struct CodeJob {
    /// Iteration.
    pub k: u32,
    /// Candidate index.
    pub j: u32,
    /// Code model.
    pub model: String,
    /// Sampling temperature T_k.
    pub temperature: f64,
    /// Structured or free-form.
    pub mode: Mode,
    /// The method (which template).
    pub method: Method,
    /// Think's plan or the previous Analysis's, if any.
    pub plan: Option<Plan>,
    /// The free-form plan text (Think or Analysis answer).
    pub analysis_content: String,
    /// The best formulas so far (structured), to improve on.
    pub previous: Option<Vec<Line>>,
    /// Eureka's reward reflection.
    pub reflection: String,
}

impl CodeJob {
    /// The plan, when this job's method follows one (DyCoT).
    pub fn followed_plan(&self) -> Option<&Plan> {
        self.plan.as_ref().filter(|_| self.method == Method::Dycot)
    }
}

/// The failed attempt a Repair request is about.
#[derive(Debug, Clone)]
pub struct RepairInput<'a> {
    /// Error class (`compile_error`, `trap`, `grammar`, …).
    pub error_kind: &'a str,
    /// The diagnostic: first line the message, the rest its context.
    pub error: &'a str,
    /// The code (or answer) that failed.
    pub faulty: &'a str,
    /// Which repair this is (0 = the first).
    pub n: u32,
}

impl StagePrompts<'_> {
    /// The template role for code in the run's language: free-form AssemblyScript prompts are
    /// `<role>_as`; structured prompts (and Rust) keep their names.
    fn in_lang(&self, role: &str, mode: Mode) -> String {
        match (mode, self.search.lang) {
            (Mode::FreeForm, Lang::AssemblyScript) => format!("{role}_as"),
            _ => role.to_string(),
        }
    }

    /// Fills the template of `method` (`prompts/<method>_<role>.txt`) with `values`.
    fn render(&self, method: Method, role: &str, values: &BTreeMap<&str, String>) -> Result<String, PromptError> {
        Template::load(self.dir, method.as_str(), role)?.render(values)
    }

    /// Step 2: the Think request of iteration k.
    pub fn think(&self, k: u32, model: &str, temperature: f64, mode: Mode) -> Result<Request, PromptError> {
        let role = if mode == Mode::Structured { "think_structured" } else { "think" };
        let prompt = self.render(Method::Dycot, role, &prompts::env_values(self.env))?;
        let mut req = Request::new(Stage::Think, model, vec![Message::user(prompt)]);
        req.temperature = temperature as f32;
        req.seed = seed(self.search, SeedStream::Think, k, 0, 0);
        req.max_tokens = self.search.think_tokens;
        req.tag = Tag { iteration: Some(k), candidate: None };
        if mode == Mode::Structured {
            req.json_schema = Some(structured::think_schema(self.env, false));
        }
        Ok(req)
    }

    /// Step 3: the Code request of candidate `job.j` in `mode`.
    pub fn code(&self, job: &CodeJob, mode: Mode) -> Result<Request, PromptError> {
        let plan = job.followed_plan();
        let mut values = prompts::env_values(self.env);
        values.insert("TERMS", structured::describe_terms(self.env, plan));
        values.insert("EXAMPLE", structured::example_line(self.env));
        let (method, role) = match (job.method, mode) {
            (Method::Dycot, Mode::Structured) if plan.is_some() => (Method::Dycot, "code_structured"),
            (Method::Dycot, Mode::FreeForm) => (Method::Dycot, "code"),
            (Method::Eureka, Mode::Structured) => (Method::Eureka, "code_structured"),
            (Method::Eureka, Mode::FreeForm) => (Method::Eureka, "code"),
            (_, Mode::Structured) => (Method::ZeroShot, "code_structured"),
            (_, Mode::FreeForm) => (Method::ZeroShot, "code"),
        };
        if let Some(p) = &job.plan {
            values.insert("COMPONENTS", structured::describe_plan(p));
        }
        if let Some(p) = plan {
            let names: Vec<&str> = p.components.iter().map(|c| c.name.as_str()).collect();
            values.insert(
                "EXAMPLE",
                format!("{} = ...\n(then one line for each further component: {})", names[0], names.join(", ")),
            );
        }
        let previous = match &job.previous {
            Some(lines) if !lines.is_empty() => {
                format!("\nFormulas of the best reward so far (improve on them):\n{}", structured::lines_text(lines))
            }
            _ => String::new(),
        };
        values.insert("PREVIOUS", previous);
        values.insert("ANALYSIS_CONTENT", job.analysis_content.clone());
        values.insert("REFLECTION", job.reflection.clone());
        let role = self.in_lang(role, mode);
        let mut req = Request::new(Stage::Code, &job.model, vec![Message::user(self.render(method, &role, &values)?)]);
        req.temperature = job.temperature as f32;
        req.seed = seed(self.search, SeedStream::Code, job.k, job.j, 0);
        req.max_tokens = self.search.code_tokens;
        req.tag = Tag { iteration: Some(job.k), candidate: Some(job.j) };
        if mode == Mode::Structured {
            req.grammar = Some(structured::code_grammar(self.env, plan.filter(|_| method == Method::Dycot)));
        }
        Ok(req)
    }

    /// Step 4: the `input.n`-th Repair request of candidate `job.j`, whose last attempt was in
    /// `mode`.
    pub fn repair(
        &self,
        job: &CodeJob,
        index: u32,
        mode: Mode,
        model: &str,
        input: &RepairInput<'_>,
    ) -> Result<Request, PromptError> {
        let plan = job.followed_plan();
        let mut values = prompts::env_values(self.env);
        values.insert("TERMS", structured::describe_terms(self.env, plan));
        values.insert("ERROR_TYPE", input.error_kind.to_string());
        let (msg, context) = input.error.split_once('\n').unwrap_or((input.error, ""));
        values.insert("ERROR_MSG", bounded(msg));
        values.insert("ERROR_CONTEXT", if context.is_empty() { "(none)".into() } else { bounded(context) });
        values.insert("FAULTY_CODE", input.faulty.to_string());
        let role =
            if mode == Mode::Structured { "repair_structured".to_string() } else { self.in_lang("repair", mode) };
        let mut req =
            Request::new(Stage::Repair, model, vec![Message::user(self.render(Method::Dycot, &role, &values)?)]);
        req.temperature = job.temperature as f32;
        req.seed = seed(self.search, SeedStream::Repair, job.k, index, input.n);
        req.max_tokens = self.search.code_tokens * 2;
        req.tag = Tag { iteration: Some(job.k), candidate: Some(index) };
        if mode == Mode::Structured {
            req.grammar = Some(structured::code_grammar(self.env, plan));
        }
        Ok(req)
    }

    /// Step 6: the Analysis request on iteration `it`'s best candidate.
    pub fn analysis(
        &self,
        it: &Iteration,
        best: &Candidate,
        model: &str,
        mode: Mode,
        random_fitness: f64,
    ) -> Result<Request, PromptError> {
        let mut values = prompts::env_values(self.env);
        let t = best
            .train
            .as_ref()
            .ok_or_else(|| PromptError::Missing { template: "analysis".into(), name: "TRAINING_METRICS".into() })?;
        values.insert("TRAINING_METRICS", training_metrics(t, it));
        let mut notes = behaviour_notes(t, self.env, random_fitness);
        for f in best.fuzz.iter().filter(|f| !f.blocked) {
            notes.push_str(&format!(
                "\nThe fuzzer found {} [{}] in this reward: {}",
                f.kind,
                f.class,
                bounded(&f.detail)
            ));
        }
        if let Some(note) = &it.feedback {
            notes.push_str(&human_note(note));
        }
        values.insert("BEHAVIOR_NOTES", notes);
        let current = match (&best.lines, mode) {
            (Some(lines), Mode::Structured) => describe_lines(lines, it.plan.as_ref()),
            _ => best.snippet.clone().unwrap_or_default(),
        };
        values.insert("CURRENT_CODE", current);
        let role =
            if mode == Mode::Structured { "analysis_structured".to_string() } else { self.in_lang("analysis", mode) };
        let mut req =
            Request::new(Stage::Analysis, model, vec![Message::user(self.render(Method::Dycot, &role, &values)?)]);
        req.temperature = it.temperature as f32;
        req.seed = seed(self.search, SeedStream::Analysis, it.k, 0, 0);
        req.max_tokens = self.search.analysis_tokens;
        req.tag = Tag { iteration: Some(it.k), candidate: None };
        if mode == Mode::Structured {
            req.json_schema = Some(structured::think_schema(self.env, true));
        }
        Ok(req)
    }
}

/// A person's note ([`crate::human`]) as the Analysis reads it, among the behaviour notes:
/// cleaned and bounded again here, since a state file read back may hold anything.
pub fn human_note(note: &str) -> String {
    let note = crate::human::clean(note).unwrap_or_else(|_| {
        let cut: String = note.chars().take(crate::human::MAX_NOTE_CHARS).collect();
        crate::human::clean(&cut).ok().flatten().map(|c| c.chars().take(crate::human::MAX_NOTE_CHARS).collect())
    });
    match note {
        Some(n) => format!("\nHuman feedback from a person watching this training (take it into account):\n{n}"),
        None => String::new(),
    }
}

/// `text` up to [`MAX_DIAGNOSTIC_CHARS`], with a note of what was cut.
fn bounded(text: &str) -> String {
    match text.char_indices().nth(MAX_DIAGNOSTIC_CHARS) {
        None => text.to_string(),
        Some((at, _)) => {
            format!("{}\n[{} more characters of the diagnostic left out]", &text[..at], text[at..].chars().count())
        }
    }
}

/// Structured formulas with their plan's weights, for Analysis prompts.
fn describe_lines(lines: &[Line], plan: Option<&Plan>) -> String {
    lines
        .iter()
        .map(|l| match plan.and_then(|p| p.components.iter().find(|c| c.name == l.name)) {
            Some(c) => format!(
                "{} = {}   (intent {:?}, normalization {:?}, weight {:.2})\n",
                l.name, l.expr, c.intent, c.normalization, c.weight
            )
            .to_lowercase(),
            None => format!("{} = {}\n", l.name, l.expr),
        })
        .collect()
}

/// At most [`MAX_CHECKPOINTS`] checkpoints, evenly spaced, ending with the last.
fn sampled<T>(all: &[T]) -> Vec<&T> {
    if all.len() <= MAX_CHECKPOINTS {
        return all.iter().collect();
    }
    (0..MAX_CHECKPOINTS).map(|i| &all[(i * (all.len() - 1)).div_ceil(MAX_CHECKPOINTS - 1)]).collect()
}

/// Fitness, success and per-component means at (at most [`MAX_CHECKPOINTS`]) checkpoints, and
/// every candidate's fitness, as text for Analysis.
fn training_metrics(t: &TrainOutcome, it: &Iteration) -> String {
    let mut s = String::new();
    for p in sampled(&t.curve) {
        let comps: Vec<String> = p.components.iter().map(|(n, v)| format!("{n}={v:.3}")).collect();
        s.push_str(&format!(
            "\nstep {}: fitness {:.1} ± {:.1}, success {:.0}%, shaped return {}, component means [{}]",
            p.steps,
            p.fitness_mean,
            p.fitness_std,
            p.success_rate * 100.0,
            p.shaped_return.map_or("-".into(), |r| format!("{r:.2}")),
            comps.join(", ")
        ));
    }
    let others: Vec<String> = it.candidates.iter().filter_map(|c| c.fitness().map(|f| format!("{f:.1}"))).collect();
    s.push_str(&format!("\nfitness of all candidates this iteration: [{}]", others.join(", ")));
    s
}

/// Plain-language observations about the trained behaviour.
fn behaviour_notes(t: &TrainOutcome, d: &EnvDescriptor, random: f64) -> String {
    let first = t.curve.first().map_or(t.fitness, |p| p.fitness_mean);
    let trend = if t.fitness > first * 1.05 + 1e-9 {
        "improved"
    } else if t.fitness < first * 0.95 {
        "got worse"
    } else {
        "stayed flat"
    };
    let vs = if t.fitness > random { "better" } else { "no better" };
    format!(
        "fitness {trend} over training ({first:.1} -> {:.1}); the policy is {vs} than random ({random:.1}); success threshold {} reached by {:.0}% of evaluation episodes",
        t.fitness,
        d.success.fitness_threshold,
        t.success_rate * 100.0
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_diagnostics_are_cut_with_a_note_and_checkpoints_are_sampled() {
        let long = "x".repeat(MAX_DIAGNOSTIC_CHARS + 10);
        let b = bounded(&long);
        assert!(
            b.starts_with(&"x".repeat(MAX_DIAGNOSTIC_CHARS))
                && b.ends_with("[10 more characters of the diagnostic left out]"),
            "{b}"
        );
        assert_eq!(bounded("short"), "short");
        let all: Vec<u32> = (0..20).collect();
        let s: Vec<u32> = sampled(&all).into_iter().copied().collect();
        assert_eq!(s.len(), MAX_CHECKPOINTS);
        assert_eq!((s[0], *s.last().unwrap()), (0, 19));
        assert!(s.windows(2).all(|w| w[0] < w[1]), "{s:?}");
    }

    #[test]
    fn no_two_stage_calls_share_a_seed_even_with_many_candidates() {
        let mut seen = std::collections::HashSet::new();
        for k in 0..20 {
            assert!(seen.insert(stream_seed(7, SeedStream::Think, k, 0, 0)));
            assert!(seen.insert(stream_seed(7, SeedStream::Analysis, k, 0, 0)));
            for j in 0..1000 {
                assert!(seen.insert(stream_seed(7, SeedStream::Code, k, j, 0)), "k {k} j {j}");
                for n in 0..3 {
                    assert!(seen.insert(stream_seed(7, SeedStream::Repair, k, j, n)), "k {k} j {j} n {n}");
                }
            }
        }
        assert_ne!(stream_seed(7, SeedStream::Code, 0, 0, 0), stream_seed(8, SeedStream::Code, 0, 0, 0));
    }
}
