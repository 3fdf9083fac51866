//! Reports over run directories: `dycot report` (one self-contained HTML page with inline SVG
//! charts) and `dycot compare` (the paper's Table 1 and Table 2/3 statistics side by side).

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::run::dir::RunFile;
use crate::run::{Candidate, Iteration, Plan, State};
use crate::run::{RunConfig, RunError};

/// Writes the HTML report of the run in `dir` to `out`.
pub fn write(dir: &Path, out: &Path) -> Result<(), RunError> {
    let (cfg, state) = load(dir)?;
    let html = html(&state, &cfg, episode_gif(dir).as_deref());
    dycot_interface::files::write_replacing(out, html.as_bytes(), 0o644)
        .map_err(|e| RunError::io(format!("writing {}", out.display()), e))
}

/// Reads a run directory's config and state (bounded, no link followed below it).
pub fn load(dir: &Path) -> Result<(RunConfig, State), RunError> {
    let cfg = RunConfig::load_in(dir)?;
    let state = RunFile::State.read_json::<State>(dir)?.ok_or_else(|| {
        RunError::Directory(format!("{} has no finished iteration yet (no state.json)", dir.display()))
    })?;
    Ok((cfg, state))
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// One named series of (x, y) points.
struct Series<'a> {
    name: &'a str,
    color: &'a str,
    points: Vec<(f64, f64)>,
}

/// A line chart as inline SVG.
fn line_chart(title: &str, x_label: &str, series: &[Series<'_>]) -> String {
    let (w, h, ml, mr, mt, mb) = (560.0, 260.0, 56.0, 120.0, 28.0, 36.0);
    let pts: Vec<(f64, f64)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let mut svg =
        format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">");
    let _ = write!(svg, "<text x=\"{ml}\" y=\"16\" font-size=\"13\" font-weight=\"bold\">{}</text>", esc(title));
    if pts.is_empty() {
        svg.push_str("<text x=\"60\" y=\"120\">no data</text></svg>");
        return svg;
    }
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let ((x0, x1), (y0, y1)) = (padded(x0, x1), padded(y0, y1));
    let (pw, ph) = (w - ml - mr, h - mt - mb);
    let sx = |x: f64| ml + (x - x0) / (x1 - x0) * pw;
    let sy = |y: f64| mt + ph - (y - y0) / (y1 - y0) * ph;
    let _ = write!(svg, "<rect x=\"{ml}\" y=\"{mt}\" width=\"{pw}\" height=\"{ph}\" fill=\"none\" stroke=\"#999\"/>");
    for (y, label) in ticks(y0, y1, pts.iter().map(|p| p.1)) {
        let _ = write!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{label}</text>", ml - 4.0, sy(y) + 4.0);
    }
    for (x, label) in ticks(x0, x1, pts.iter().map(|p| p.0)) {
        let _ = write!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{label}</text>", sx(x), h - mb + 14.0);
    }
    let _ =
        write!(svg, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>", ml + pw / 2.0, h - 4.0, esc(x_label));
    for (i, s) in series.iter().enumerate() {
        let p: Vec<String> = s
            .points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| format!("{:.1},{:.1}", sx(*x), sy(*y)))
            .collect();
        let _ = write!(
            svg,
            "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"2\" points=\"{}\"/>",
            s.color,
            p.join(" ")
        );
        for q in &p {
            let (cx, cy) = q.split_once(',').unwrap_or(("0", "0"));
            let _ = write!(svg, "<circle cx=\"{cx}\" cy=\"{cy}\" r=\"3\" fill=\"{}\"/>", s.color);
        }
        let ly = mt + 12.0 + 16.0 * i as f64;
        let _ = write!(
            svg,
            "<rect x=\"{}\" y=\"{}\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"{}\">{}</text>",
            w - mr + 8.0,
            ly - 9.0,
            s.color,
            w - mr + 22.0,
            ly,
            esc(s.name)
        );
    }
    svg.push_str("</svg>");
    svg
}

/// A range of one value is widened around it, so that it can be drawn.
fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

/// Axis ticks over `lo..=hi`: five evenly spaced; each integer when the data are a few
/// integers (iterations); the value alone when the data hold a single value. A tick whose
/// label repeats the previous one's is dropped.
fn ticks(lo: f64, hi: f64, data: impl Iterator<Item = f64>) -> Vec<(f64, String)> {
    let data: Vec<f64> = data.collect();
    let first = data.first().copied().unwrap_or(lo);
    if data.iter().all(|v| *v == first) {
        return vec![(first, short(first))];
    }
    if data.iter().all(|v| v.fract() == 0.0) && hi - lo <= 10.0 {
        return (lo.ceil() as i64..=hi.floor() as i64).map(|i| (i as f64, i.to_string())).collect();
    }
    let mut out: Vec<(f64, String)> = Vec::new();
    for i in 0..=4 {
        let v = lo + (hi - lo) * f64::from(i) / 4.0;
        let label = short(v);
        if out.last().is_none_or(|(_, l)| *l != label) {
            out.push((v, label));
        }
    }
    out
}

fn short(v: f64) -> String {
    if v.abs() >= 1000.0 {
        format!("{:.0}", v)
    } else if v.abs() >= 10.0 {
        format!("{:.1}", v)
    } else {
        format!("{:.3}", v)
    }
}

fn opt(v: Option<f64>) -> String {
    v.filter(|x| x.is_finite()).map_or("–".into(), |x| format!("{x:.2}"))
}

/// Each component of a candidate with its weight and its contribution (weight × mean value at
/// the last checkpoint, signed by intent), as in the paper's Table 4.
pub fn contributions(c: &Candidate, plan: Option<&Plan>) -> Vec<(String, Option<f64>, Option<f64>)> {
    // Looked up by name (a hostile record may name very many components: no nested scans).
    let mut means = std::collections::HashMap::new();
    for (n, v) in c.train.as_ref().and_then(|t| t.curve.last()).iter().flat_map(|p| p.components.iter()) {
        means.entry(n.as_str()).or_insert(*v);
    }
    let mut planned = std::collections::HashMap::new();
    for pc in plan.iter().flat_map(|p| p.components.iter()) {
        planned.entry(pc.name.as_str()).or_insert(pc);
    }
    c.components
        .iter()
        .map(|name| {
            let mean = means.get(name.as_str()).copied();
            let w = planned.get(name.as_str()).map(|pc| {
                if pc.intent == crate::run::Intent::Discourage {
                    -pc.weight
                } else {
                    pc.weight
                }
            });
            let contrib = match (w, mean) {
                (Some(w), Some(m)) => Some(w * m),
                (None, m) => m,
                _ => None,
            };
            (name.clone(), w, contrib)
        })
        .collect()
}

/// Colours of per-candidate series.
const PALETTE: [&str; 8] = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

/// One iteration: the plan the Code stage worked from, every trained candidate's learning
/// curve, and the Analysis's reasoning.
fn iteration_section(it: &Iteration) -> String {
    let mut s = format!("<h2>Iteration {}</h2>", it.k);
    if let Some(plan) = &it.plan {
        let _ = write!(
            s,
            "<p><b>Plan</b>: {}</p><table><tr><th>component</th><th>observables</th><th>intent</th><th>normalization</th><th>weight</th><th>why</th></tr>",
            esc(&plan.objective)
        );
        for c in &plan.components {
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{:?}</td><td>{:?}</td><td>{:.2}</td><td>{}</td></tr>",
                esc(&c.name),
                esc(&c.observables.join(", ")),
                c.intent,
                c.normalization,
                c.weight,
                esc(&c.why)
            );
        }
        s.push_str("</table>");
    } else if let Some(text) = &it.analysis_content {
        let _ = write!(s, "<p><b>Plan</b> (free-form):</p><pre>{}</pre>", esc(text));
    }
    let names: Vec<String> = it.candidates.iter().map(|c| format!("candidate {}", c.index)).collect();
    let series: Vec<Series<'_>> = it
        .candidates
        .iter()
        .zip(&names)
        .filter_map(|(c, name)| {
            let t = c.train.as_ref()?;
            let points = t.curve.iter().map(|p| (p.steps as f64, p.fitness_mean)).collect();
            Some(Series { name, color: PALETTE[c.index as usize % PALETTE.len()], points })
        })
        .collect();
    if !series.is_empty() {
        s.push_str(&line_chart(
            &format!("Iteration {}: every trained candidate's fitness", it.k),
            "environment steps",
            &series,
        ));
    }
    if let Some(a) = &it.analysis {
        match (&a.plan, &a.error) {
            (Some(p), _) => {
                let _ = write!(s, "<p><b>Analysis</b> ({}): {}</p>", esc(&a.model), esc(&p.objective));
            }
            (None, Some(e)) => {
                let _ = write!(s, "<p><b>Analysis</b> ({}) failed: {}</p>", esc(&a.model), esc(e));
            }
            (None, None) => {
                let _ = write!(s, "<p><b>Analysis</b> ({}):</p><pre>{}</pre>", esc(&a.model), esc(&a.text));
            }
        }
    }
    s
}

/// Largest episode GIF a report embeds.
pub const MAX_EPISODE_GIF_BYTES: u64 = 16 << 20;

/// The run's `best/episode.gif` (written when a best candidate's policy is known), if it is
/// there and not over [`MAX_EPISODE_GIF_BYTES`].
pub fn episode_gif(dir: &Path) -> Option<Vec<u8>> {
    dycot_interface::files::read_in(dir, RunFile::BestEpisode.rel(), MAX_EPISODE_GIF_BYTES)
        .ok()
        .filter(|b| b.starts_with(b"GIF8"))
}

/// The HTML report of a run; `episode_gif` (see [`episode_gif`]) is embedded with the best
/// reward.
pub fn html(state: &State, cfg: &RunConfig, episode_gif: Option<&[u8]>) -> String {
    let its = &state.iterations;
    let x = |it: &Iteration| f64::from(it.k);
    let best: Vec<(f64, f64)> =
        its.iter().filter_map(|it| it.best_candidate().and_then(|c| c.fitness()).map(|f| (x(it), f))).collect();
    let mean: Vec<(f64, f64)> = its
        .iter()
        .filter_map(|it| {
            let f: Vec<f64> = it.candidates.iter().filter_map(|c| c.fitness()).filter(|f| f.is_finite()).collect();
            (!f.is_empty()).then(|| (x(it), f.iter().sum::<f64>() / f.len() as f64))
        })
        .collect();
    let mut s = String::new();
    let _ = write!(
        s,
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>dycot run: {env} / {m}</title><style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:3px 8px;font-size:13px}}th{{background:#f3f3f3}}pre{{background:#f7f7f7;padding:1em;overflow:auto;font-size:12px}}.ok{{color:#070}}.bad{{color:#a00}}</style></head><body>",
        env = esc(&state.env),
        m = state.method.as_str()
    );
    let _ = write!(
        s,
        "<h1>DyCoT-RE run: {} — method {}</h1><p>rewards in {}, backend {}, {} iterations × {} candidates, {} PPO steps per candidate, seed {}; random-policy fitness {:.2}; {}</p>",
        esc(&state.env),
        state.method.as_str(),
        cfg.search.lang.as_str(),
        esc(&state.backend),
        its.len(),
        cfg.search.candidates,
        cfg.search.train_steps,
        cfg.search.seed,
        state.random_fitness,
        if state.finished { "finished" } else { "unfinished (resume with dycot run --resume)" }
    );
    s.push_str(&line_chart(
        "Fitness per iteration",
        "iteration",
        &[
            Series { name: "best", color: "#1f77b4", points: best },
            Series { name: "mean", color: "#2ca02c", points: mean },
        ],
    ));
    let temp: Vec<(f64, f64)> = its.iter().map(|it| (x(it), it.temperature)).collect();
    let ent: Vec<(f64, f64)> = its.iter().map(|it| (x(it), it.entropy)).collect();
    let conf: Vec<(f64, f64)> = its.iter().map(|it| (x(it), it.confidence.min(5.0))).collect();
    s.push_str(&line_chart(
        "Controller trace: T_k, H_k, C_k (capped at 5)",
        "iteration",
        &[
            Series { name: "temperature", color: "#d62728", points: temp },
            Series { name: "entropy", color: "#9467bd", points: ent },
            Series { name: "confidence", color: "#ff7f0e", points: conf },
        ],
    ));
    // Models per stage and iteration, with the controller numbers (Table 5).
    s.push_str("<h2>Iterations (models, controllers)</h2><table><tr><th>k</th><th>think</th><th>code</th><th>repair</th><th>analysis</th><th>T_k</th><th>H_k</th><th>C_k</th><th>best fitness</th><th>seconds</th></tr>");
    for it in its {
        let m = |st: dycot_llm::Stage| esc(it.models.get(&st).map_or("–", String::as_str));
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td><td>{}</td><td>{:.0}</td></tr>",
            it.k,
            m(dycot_llm::Stage::Think),
            m(dycot_llm::Stage::Code),
            m(dycot_llm::Stage::Repair),
            m(dycot_llm::Stage::Analysis),
            it.temperature,
            it.entropy,
            crate::controllers::show_confidence(it.confidence),
            opt(it.best_candidate().and_then(|c| c.fitness())),
            it.seconds
        );
    }
    s.push_str("</table>");
    s.push_str("<h2>Candidates</h2><table><tr><th>k</th><th>#</th><th>origin</th><th>mode</th><th>model</th><th>attempts</th><th>repaired</th><th>status</th><th>fitness</th><th>success</th><th>fuzz findings</th><th>last error</th></tr>");
    for c in its.iter().flat_map(|it| it.candidates.iter()) {
        let status = c.status();
        let class = if status == crate::run::Status::Trained { "ok" } else { "bad" };
        let err = c.attempts.iter().rev().find_map(|a| a.error.clone()).unwrap_or_default();
        let fuzz: Vec<String> = c
            .fuzz
            .iter()
            .map(|f| {
                format!(
                    "attempt {}: {} [{}]{}",
                    f.attempt + 1,
                    f.kind,
                    f.class,
                    if f.blocked { " → repair" } else { "" }
                )
            })
            .collect();
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:?}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"{class}\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            c.iteration,
            c.index,
            c.origin.as_str(),
            c.mode,
            esc(&c.model),
            c.attempts.len(),
            if c.repaired() { "yes" } else { "" },
            esc(&status.to_string()),
            opt(c.fitness()),
            opt(c.train.as_ref().map(|t| t.success_rate)),
            esc(&fuzz.join("; ")),
            esc(&err.chars().take(140).collect::<String>())
        );
    }
    s.push_str("</table>");
    for it in its {
        s.push_str(&iteration_section(it));
    }
    let outcomes = Outcomes::of(state);
    let _ = write!(
        s,
        "<p>{} candidates: {} usable ({} of them after repair), {} trained without error, {} failed the checks; the fuzzer found {} faults and sent {} attempts to Repair instead of training ({} training steps saved).</p>",
        outcomes.generated,
        outcomes.usable,
        outcomes.repaired,
        outcomes.trained,
        outcomes.failed,
        outcomes.fuzz_findings,
        outcomes.fuzz_blocked,
        outcomes.fuzz_blocked as u64 * cfg.search.train_steps
    );
    if let Some(b) = state.best() {
        let plan = its.get(b.iteration as usize).and_then(|it| it.plan.as_ref());
        let _ = write!(s, "<h2>Best reward (iteration {}, candidate {}, fitness {})</h2><table><tr><th>component</th><th>weight</th><th>contribution</th></tr>", b.iteration, b.index, opt(b.fitness()));
        for (n, w, c) in contributions(b, plan) {
            let _ = write!(s, "<tr><td>{}</td><td>{}</td><td>{}</td></tr>", esc(&n), opt(w), opt(c));
        }
        let _ = write!(s, "</table><pre>{}</pre>", esc(b.snippet.as_deref().unwrap_or("")));
        if let Some(t) = &b.train {
            let f: Vec<(f64, f64)> = t.curve.iter().map(|p| (p.steps as f64, p.fitness_mean)).collect();
            s.push_str(&line_chart(
                "Training curve of the best candidate (fitness)",
                "environment steps",
                &[Series { name: "fitness", color: "#1f77b4", points: f }],
            ));
        }
        if let Some(gif) = episode_gif {
            use base64::Engine as _;
            let _ = write!(
                s,
                "<h3>An episode of the best candidate's policy</h3><img alt=\"episode of the best policy\" src=\"data:image/gif;base64,{}\">",
                base64::engine::general_purpose::STANDARD.encode(gif)
            );
        }
    }
    s.push_str("</body></html>\n");
    s
}

/// Candidate outcome counts of a run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Outcomes {
    /// Candidates generated.
    pub generated: usize,
    /// That passed the sandbox checks.
    pub usable: usize,
    /// Usable only after repair.
    pub repaired: usize,
    /// Trained without a reward failure.
    pub trained: usize,
    /// Never usable.
    pub failed: usize,
    /// Fuzzer findings on attempts that passed the smoke check.
    pub fuzz_findings: usize,
    /// Attempts the fuzzer sent to Repair instead of training.
    pub fuzz_blocked: usize,
}

impl Outcomes {
    /// Counts over every candidate of `state`.
    pub fn of(state: &State) -> Self {
        let mut o = Outcomes::default();
        for c in state
            .iterations
            .iter()
            .flat_map(|it| it.candidates.iter())
            .filter(|c| c.origin != crate::run::Origin::Builtin)
        {
            o.generated += 1;
            o.usable += usize::from(c.usable());
            o.repaired += usize::from(c.usable() && c.repaired());
            o.failed += usize::from(!c.usable());
            o.trained += usize::from(c.status() == crate::run::Status::Trained);
            o.fuzz_findings += c.fuzz.len();
            o.fuzz_blocked += c.fuzz.iter().filter(|f| f.blocked).count();
        }
        o
    }
}

/// One row of `dycot compare`.
#[derive(Debug, Clone, Serialize)]
pub struct CompareRow {
    /// The run directory.
    pub run: String,
    /// Env id.
    pub env: String,
    /// Method.
    pub method: String,
    /// The language the rewards were written in (`rust`, `assemblyscript`).
    pub lang: String,
    /// How Code candidates were asked for (`structured`, `free_form`; `mixed` when a resumed
    /// run changed it, `none` without Code candidates).
    pub mode: String,
    /// Table 1: final fitness of the best reward.
    pub final_fitness: Option<f64>,
    /// Table 1: first step whose evaluation met the success threshold (best reward's training).
    pub steps_to_threshold: Option<u64>,
    /// Table 1: success rate at the last checkpoint of the best reward.
    pub success_rate: Option<f64>,
    /// Table 1: early success rate (mean over the first half of the checkpoints).
    pub early_success_rate: Option<f64>,
    /// Table 1: late-stage gain, final fitness minus fitness at the middle checkpoint
    /// (index (n − 1) / 2 of n).
    pub late_stage_gain: Option<f64>,
    /// Table 2/3 over every trained candidate: average fitness.
    pub avg_fitness: Option<f64>,
    /// Maximum.
    pub max_fitness: Option<f64>,
    /// Minimum.
    pub min_fitness: Option<f64>,
    /// Population standard deviation.
    pub std_fitness: Option<f64>,
    /// Reward efficiency ratio over the trained candidates' fitness normalised per env
    /// (0 = random play, 1 = the success threshold): mean / std, with the std floored at
    /// [`EFFICIENCY_STD_FLOOR`]; `None` when the mean is not above random play (consistently
    /// failing rewards are not efficient) or fewer than two candidates trained.
    pub efficiency_ratio: Option<f64>,
    /// Candidates trained (N).
    pub n: usize,
    /// Mean fitness of random play on the evaluation seeds (what "no better than random"
    /// means for this env).
    pub random_fitness: f64,
    /// Candidate outcomes.
    pub outcomes: Outcomes,
    /// Training steps not spent on rewards the fuzzer sent to Repair: the blocked attempts
    /// times the steps per candidate (for a trap, what its training could have run before it).
    pub fuzz_steps_saved: u64,
}

/// The smallest spread the efficiency ratio divides by: candidates agreeing closer than 1% of
/// the way from random play to the threshold count as agreeing that closely.
pub const EFFICIENCY_STD_FLOOR: f64 = 0.01;

/// The comparison row of one run.
pub fn compare_row(dir: &Path) -> Result<CompareRow, RunError> {
    let (cfg, state) = load(dir)?;
    let fits: Vec<f64> = state
        .iterations
        .iter()
        .flat_map(|it| it.candidates.iter())
        .filter(|c| c.status() == crate::run::Status::Trained)
        .filter_map(|c| c.fitness())
        .filter(|f| f.is_finite())
        .collect();
    let n = fits.len();
    let (avg, std) = dycot_ppo::stats::mean_std(&fits).map_or((None, None), |(m, s)| (Some(m), Some(s)));
    let best = state.best();
    let curve = best.and_then(|b| b.train.as_ref()).map(|t| t.curve.clone()).unwrap_or_default();
    let half = curve.len() / 2;
    let early = (half > 0).then(|| curve[..half].iter().map(|p| p.success_rate).sum::<f64>() / half as f64);
    let late =
        (curve.len() >= 2).then(|| curve[curve.len() - 1].fitness_mean - curve[(curve.len() - 1) / 2].fitness_mean);
    let outcomes = Outcomes::of(&state);
    Ok(CompareRow {
        run: dir.display().to_string(),
        env: state.env.clone(),
        method: state.method.as_str().into(),
        lang: cfg.search.lang.as_str().into(),
        mode: code_mode(&state).into(),
        final_fitness: best.and_then(|b| b.fitness()),
        steps_to_threshold: best.and_then(|b| b.train.as_ref()).and_then(|t| t.steps_to_threshold),
        success_rate: best.and_then(|b| b.train.as_ref()).map(|t| t.success_rate),
        early_success_rate: early,
        late_stage_gain: late,
        avg_fitness: avg,
        max_fitness: fits.iter().copied().reduce(f64::max),
        min_fitness: fits.iter().copied().reduce(f64::min),
        std_fitness: std,
        efficiency_ratio: dycot_envs::descriptor(&state.env).and_then(|d| efficiency(d, state.random_fitness, &fits)),
        n,
        random_fitness: state.random_fitness,
        fuzz_steps_saved: outcomes.fuzz_blocked as u64 * cfg.search.train_steps,
        outcomes,
    })
}

/// The mode of a run's Code candidates (fallbacks and Analysis seeds do not count).
fn code_mode(state: &State) -> &'static str {
    let mut modes = state
        .iterations
        .iter()
        .flat_map(|it| &it.candidates)
        .filter(|c| c.origin == crate::run::Origin::Code)
        .map(|c| c.mode);
    match modes.next() {
        None => "none",
        Some(first) if modes.all(|m| m == first) => first.as_str(),
        Some(_) => "mixed",
    }
}

fn efficiency(d: &dycot_envs::EnvDescriptor, random_fitness: f64, fits: &[f64]) -> Option<f64> {
    // The efficiency ratio is over fitness between random play and the threshold.
    let z: Vec<f64> = fits.iter().map(|f| crate::run::normalise(d, random_fitness, *f).clamp(0.0, 1.0)).collect();
    if z.len() < 2 {
        return None;
    }
    let (mean, std) = dycot_ppo::stats::mean_std(&z)?;
    (mean > 0.0).then(|| mean / std.max(EFFICIENCY_STD_FLOOR))
}

/// The rows as a text table.
pub fn compare_table(rows: &[CompareRow]) -> String {
    let mut s = format!(
        "{:<28} {:<14} {:<9} {:<10} {:>7} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8} {:>9} | {:>9} {:>9} {:>9} {:>8} {:>7} {:>4}\n",
        "run",
        "env",
        "method",
        "mode",
        "usable",
        "trained",
        "fuzz",
        "saved",
        "random",
        "final",
        "steps>=th",
        "success",
        "early",
        "late gain",
        "avg",
        "max",
        "min",
        "std",
        "eff",
        "N"
    );
    let o = |v: Option<f64>| v.filter(|x| x.is_finite()).map_or("–".to_string(), |x| format!("{x:.2}"));
    for r in rows {
        // The run's path and env come from files a run directory holds: shown escaped.
        let run = dycot_interface::text::escape_controls(&r.run, false);
        let name: String = run.chars().rev().take(28).collect::<Vec<_>>().into_iter().rev().collect();
        let env = dycot_interface::text::escape_controls(&r.env, false);
        let _ = writeln!(
            s,
            "{:<28} {:<14} {:<9} {:<10} {:>7} {:>7} {:>7} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8} {:>9} | {:>9} {:>9} {:>9} {:>8} {:>7} {:>4}",
            name,
            env,
            if r.lang == "rust" { r.method.clone() } else { format!("{}/{}", r.method, r.lang.get(..2).unwrap_or("")) },
            r.mode,
            format!("{}/{}", r.outcomes.usable, r.outcomes.generated),
            format!("{}/{}", r.outcomes.trained, r.outcomes.generated),
            format!("{}/{}", r.outcomes.fuzz_blocked, r.outcomes.fuzz_findings),
            r.fuzz_steps_saved,
            o(Some(r.random_fitness)),
            o(r.final_fitness),
            r.steps_to_threshold.map_or("–".into(), |v| v.to_string()),
            o(r.success_rate),
            o(r.early_success_rate),
            o(r.late_stage_gain),
            o(r.avg_fitness),
            o(r.max_fitness),
            o(r.min_fitness),
            o(r.std_fitness),
            o(r.efficiency_ratio),
            r.n
        );
    }
    s.push_str(
        "fuzz = attempts the fuzzer sent to Repair / its findings; saved = training steps not spent on them\neff = mean / std of the trained candidates' fitness normalised per env (0 = random play, 1 = success threshold; std at least 0.01); – when no better than random play\n",
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_axis_over_one_value_has_one_tick_and_labels_never_repeat() {
        let (lo, hi) = padded(4096.0, 4096.0);
        assert_eq!(ticks(lo, hi, [4096.0, 4096.0].into_iter()), [(4096.0, "4096".to_string())]);
        let labels: Vec<String> =
            ticks(4096.0, 4097.0, [4096.0, 4097.0].into_iter()).into_iter().map(|t| t.1).collect();
        assert_eq!(labels, ["4096", "4097"]);
        assert_eq!(ticks(0.0, 1.0, [0.0, 0.5, 1.0].into_iter()).len(), 5);
        let iterations: Vec<String> = ticks(0.0, 2.0, [0.0, 1.0, 2.0].into_iter()).into_iter().map(|t| t.1).collect();
        assert_eq!(iterations, ["0", "1", "2"], "integer axes have integer ticks");
        let svg = line_chart("t", "steps", &[Series { name: "f", color: "#000", points: vec![(4096.0, 20.0)] }]);
        assert_eq!(svg.matches(">4096<").count(), 1, "{svg}");
    }

    #[test]
    fn rewards_no_better_than_random_play_have_no_efficiency() {
        let d = dycot_envs::descriptor("cartpole").unwrap();
        // Near-zero fitness with almost no spread: consistent failure, not efficiency.
        assert_eq!(efficiency(d, 21.0, &[0.01, 0.02, 0.015]), None);
        assert_eq!(efficiency(d, 21.0, &[480.0]), None, "one candidate has no spread");
        let good = efficiency(d, 21.0, &[480.0, 475.0, 470.0]).unwrap();
        let mixed = efficiency(d, 21.0, &[480.0, 100.0, 30.0]).unwrap();
        assert!(good > mixed && mixed > 0.0, "{good} {mixed}");
        // Identical scores divide by the floor, not by zero.
        assert!(efficiency(d, 21.0, &[475.0, 475.0]).unwrap().is_finite());
    }
}
