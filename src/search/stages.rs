//! Step 2's Think call and step 6's Analysis call: one request each, its answer parsed into a
//! plan (structured mode) or kept as text, and its failure recorded, never raised.

use super::{extract_code, structured, Search};
use crate::run::{AnalysisOut, Candidate, Iteration, Line, Mode, Plan};

impl Search {
    pub(super) async fn think(
        &self,
        k: u32,
        model: &str,
        temperature: f64,
        mode: Mode,
    ) -> (Option<Plan>, Option<String>) {
        let client = self.ctx.client.as_ref().expect("LLM methods have a client");
        let req = match self.ctx.stage_prompts().think(k, model, temperature, mode) {
            Ok(r) => r,
            Err(e) => {
                self.dir.event("think_failed", serde_json::json!({"k": k, "error": e.to_string()}));
                return (None, None);
            }
        };
        self.say(format!("  think: {model}"));
        match client.complete(&req).await {
            Ok(r) if mode == Mode::Structured => match structured::parse_plan(&r.text, self.env) {
                Ok(plan) => {
                    self.dir.event("think", serde_json::json!({"k": k, "model": model, "components": plan.components.iter().map(|c| &c.name).collect::<Vec<_>>()}));
                    (Some(plan), Some(r.text))
                }
                Err(e) => {
                    self.say(format!("  think: unusable plan ({e}); the Code stage chooses its own components"));
                    self.dir.event("think_failed", serde_json::json!({"k": k, "model": model, "error": e.to_string()}));
                    (None, Some(r.text))
                }
            },
            Ok(r) => {
                self.dir.event("think", serde_json::json!({"k": k, "model": model, "chars": r.text.len()}));
                (None, Some(r.text))
            }
            Err(e) => {
                self.say(format!("  think failed: {e}"));
                self.dir.event("think_failed", serde_json::json!({"k": k, "model": model, "error": e.to_string()}));
                (None, None)
            }
        }
    }

    /// Step 6: the Analysis stage.
    pub(super) async fn analyse(
        &self,
        k: u32,
        best: &Candidate,
        it: &Iteration,
        model: String,
        mode: Mode,
    ) -> AnalysisOut {
        let client = self.ctx.client.as_ref().expect("dycot has a client");
        let t = best.train.as_ref().expect("best is trained");
        let mut out = AnalysisOut {
            model: model.clone(),
            text: String::new(),
            plan: None,
            improved: None,
            improved_lines: None,
            error: None,
        };
        let req = match self.ctx.stage_prompts().analysis(it, best, &model, mode, self.state.random_fitness) {
            Ok(r) => r,
            Err(e) => {
                out.error = Some(e.to_string());
                return out;
            }
        };
        self.say(format!("  analysis: {model} on candidate {} (fitness {:.1})", best.index, t.fitness));
        match client.complete(&req).await {
            Err(e) => out.error = Some(e.to_string()),
            Ok(r) => {
                out.text = r.text.clone();
                if mode == Mode::Structured {
                    match structured::parse_plan(&r.text, self.env) {
                        Ok(plan) => {
                            // The improved reward: the best candidate's formulas for the components the plan keeps.
                            let kept: Vec<Line> = best
                                .lines
                                .iter()
                                .flatten()
                                .filter(|l| plan.components.iter().any(|c| c.name == l.name))
                                .cloned()
                                .collect();
                            if !kept.is_empty() {
                                let p = Plan {
                                    objective: plan.objective.clone(),
                                    components: plan
                                        .components
                                        .iter()
                                        .filter(|c| kept.iter().any(|l| l.name == c.name))
                                        .cloned()
                                        .collect(),
                                };
                                match structured::assemble(&kept, Some(&p), best.lang, self.env) {
                                    Ok(code) => {
                                        out.improved = Some(code);
                                        out.improved_lines = Some(kept);
                                    }
                                    Err(e) => out.error = Some(e.to_string()),
                                }
                            }
                            out.plan = Some(plan);
                        }
                        Err(e) => out.error = Some(e.to_string()),
                    }
                } else {
                    out.improved = extract_code(&r.text, self.cfg.search.lang);
                }
            }
        }
        self.dir.event(
            "analysis",
            serde_json::json!({"k": k, "model": model, "error": out.error, "improved": out.improved.is_some()}),
        );
        out
    }
}
