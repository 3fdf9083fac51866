//! Structured generation: small models fill in data, the host writes the code.
//!
//! Free-form, tiny models rarely write Rust that compiles. In structured mode the Think stage
//! returns its reward components as data under a JSON schema ([`think_schema`] → [`Plan`]),
//! and the Code stage writes one expression per component under a GBNF grammar
//! ([`code_grammar`]) whose terminals are exactly the env's accessors (from
//! [`dycot_engine::snippet::terms`], the list the guest prelude is generated from),
//! numeric literals, arithmetic and a whitelist of math methods. The host re-parses every
//! expression ([`parse_lines`]) — backends that ignore grammars cannot smuggle code in — and
//! assembles the snippet R = Σ wᵢ·rᵢ ([`assemble`]), so every accepted sample compiles.

mod expr;

pub use expr::{parse_expr, parse_expr_in, ExprError};

use std::collections::BTreeSet;
use std::fmt::Write as _;

use dycot_engine::snippet::{terms, Term};
use dycot_engine::Lang;
use dycot_envs::EnvDescriptor;

/// Most components a plan may have.
pub const MAX_COMPONENTS: usize = 4;
/// Longest expression accepted, in characters.
const MAX_EXPR_CHARS: usize = 400;
/// Deepest nesting accepted.
const MAX_DEPTH: usize = 12;
/// Methods taking no argument.
const UNARY_METHODS: [&str; 4] = ["abs", "exp", "tanh", "sqrt"];

use crate::run::{ComponentPlan, Intent, Line, Normalization, Plan};

impl Normalization {
    fn apply(self, e: &str, lang: Lang) -> String {
        match (self, lang) {
            (Normalization::None, _) => e.to_string(),
            (Normalization::Tanh, Lang::Rust) => format!("({e}).tanh()"),
            (Normalization::Exp, Lang::Rust) => format!("(1.0_f32 - (-(({e}).abs())).exp())"),
            (Normalization::Clamp, Lang::Rust) => format!("({e}).clamp(-1.0, 1.0)"),
            (Normalization::Tanh, Lang::AssemblyScript) => format!("Mathf.tanh({e})"),
            (Normalization::Exp, Lang::AssemblyScript) => format!("(<f32>1.0 - Mathf.exp(-Mathf.abs({e})))"),
            // wasm's f32.min/max keep NaN, like f32::clamp.
            (Normalization::Clamp, Lang::AssemblyScript) => format!("Mathf.min(Mathf.max({e}, <f32>-1.0), <f32>1.0)"),
        }
    }
}

/// Why a structured answer was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StructuredError {
    /// The answer is not the JSON object asked for.
    #[error("the answer is not the JSON object asked for: {0}")]
    Json(String),
    /// The plan names no usable component.
    #[error("the plan has no usable component")]
    NoComponents,
    /// A line is not `name = expression`, or names an unknown component.
    #[error("line {line}: {detail}")]
    Line {
        /// 1-based line of the answer.
        line: usize,
        /// What is wrong.
        detail: String,
    },
    /// An expression does not follow the grammar.
    #[error("component `{component}`: {detail} in `{expr}`")]
    Expr {
        /// The component.
        component: String,
        /// The expression as written.
        expr: String,
        /// What is wrong.
        detail: String,
    },
    /// A planned component has no expression.
    #[error("no expression for component `{0}`")]
    Missing(String),
}

/// The JSON schema of a structured plan for env `d` (Think; Analysis adds `reasoning`).
pub fn think_schema(d: &EnvDescriptor, with_reasoning: bool) -> serde_json::Value {
    let observables: Vec<&str> = d.accessor_names();
    let component = serde_json::json!({
        "type": "object",
        "properties": {
            "name": {"type": "string", "maxLength": 24},
            "why": {"type": "string", "maxLength": 160},
            "observables": {"type": "array", "items": {"enum": observables}, "minItems": 1, "maxItems": 3},
            "intent": {"enum": ["encourage", "discourage"]},
            "normalization": {"enum": ["none", "tanh", "exp", "clamp"]},
            "weight": {"type": "number"}
        },
        "required": ["name", "why", "observables", "intent", "normalization", "weight"]
    });
    let (first, first_len) = if with_reasoning { ("reasoning", 600) } else { ("objective", 240) };
    serde_json::json!({
        "type": "object",
        "properties": {
            first: {"type": "string", "maxLength": first_len},
            "components": {"type": "array", "items": component, "minItems": 1, "maxItems": MAX_COMPONENTS}
        },
        "required": [first, "components"]
    })
}

/// A safe, distinct identifier from a model-chosen name.
fn sanitize_name(raw: &str, taken: &BTreeSet<String>) -> String {
    let mut s: String =
        raw.trim().to_ascii_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    s = s.trim_matches('_').chars().take(24).collect();
    if s.is_empty() || !s.starts_with(|c: char| c.is_ascii_lowercase()) {
        s = format!("c_{s}");
    }
    let base = s.clone();
    let mut k = 2;
    while taken.contains(&s) {
        s = format!("{base}_{k}");
        k += 1;
    }
    s
}

/// Reads a plan from a model's JSON answer, leniently: unknown observables are dropped, names
/// made identifier-safe and distinct, weights clamped to [0, 10] (non-numbers become 1), and
/// unknown intents/normalisations take the defaults (encourage, none).
pub fn parse_plan(text: &str, d: &EnvDescriptor) -> Result<Plan, StructuredError> {
    let v: serde_json::Value = serde_json::from_str(text.trim()).map_err(|e| StructuredError::Json(e.to_string()))?;
    let obj = v.as_object().ok_or_else(|| StructuredError::Json("not an object".into()))?;
    let objective =
        ["objective", "reasoning"].iter().find_map(|k| obj.get(*k).and_then(|s| s.as_str())).unwrap_or("").to_string();
    let known: BTreeSet<&str> = d.accessor_names().into_iter().collect();
    let mut taken = BTreeSet::new();
    let mut components = Vec::new();
    for c in
        obj.get("components").and_then(|c| c.as_array()).map(Vec::as_slice).unwrap_or(&[]).iter().take(MAX_COMPONENTS)
    {
        let Some(c) = c.as_object() else { continue };
        let name = sanitize_name(c.get("name").and_then(|n| n.as_str()).unwrap_or("component"), &taken);
        taken.insert(name.clone());
        let observables = c
            .get("observables")
            .and_then(|o| o.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_str()).filter(|x| known.contains(x)).map(String::from).collect())
            .unwrap_or_default();
        let intent = match c.get("intent").and_then(|s| s.as_str()) {
            Some("discourage") => Intent::Discourage,
            _ => Intent::Encourage,
        };
        let normalization = match c.get("normalization").and_then(|s| s.as_str()) {
            Some("tanh") => Normalization::Tanh,
            Some("exp") => Normalization::Exp,
            Some("clamp") => Normalization::Clamp,
            _ => Normalization::None,
        };
        let weight =
            c.get("weight").and_then(|w| w.as_f64()).filter(|w| w.is_finite()).map_or(1.0, |w| w.abs().min(10.0));
        let why = c.get("why").and_then(|s| s.as_str()).unwrap_or("").chars().take(200).collect();
        components.push(ComponentPlan { name, observables, intent, normalization, weight, why });
    }
    if components.is_empty() {
        return Err(StructuredError::NoComponents);
    }
    Ok(Plan { objective, components })
}

/// The plan as prompt text, one component per line.
pub fn describe_plan(plan: &Plan) -> String {
    let mut s = String::new();
    for c in &plan.components {
        let uses = if c.observables.is_empty() { "any value".to_string() } else { c.observables.join(", ") };
        let _ = writeln!(s, "- {} ({:?}, weight {:.2}, uses {uses}): {}", c.name, c.intent, c.weight, c.why);
    }
    s.to_lowercase()
}

/// The expression terms as prompt text, grouped into blocks of alike fields; with a plan, only
/// the values its components observe (what the grammar allows them), unless it names none.
pub fn describe_terms(d: &EnvDescriptor, plan: Option<&Plan>) -> String {
    let observed: Vec<String> =
        plan.map(|p| p.components.iter().flat_map(|c| c.observables.iter().cloned()).collect()).unwrap_or_default();
    let all_planned = plan.is_some_and(|p| p.components.iter().all(|c| !c.observables.is_empty()));
    dycot_engine::snippet::terms_summary(d, (all_planned && !observed.is_empty()).then_some(observed.as_slice()))
}

/// A one-line example answer built from the env's first observation.
pub fn example_line(d: &EnvDescriptor) -> String {
    let name = d.observation.first().map_or("x", |f| &f.name);
    format!("small_{name} = 1.0 - t.{name}().abs().min(1.0)")
}

fn gbnf_literal(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

/// The terms component `c` may read: those of its planned observables (before and after the
/// step), or every term when it names none.
fn terms_for(all: &[Term], c: Option<&ComponentPlan>) -> Vec<String> {
    let pick: Vec<String> = match c {
        Some(c) => all
            .iter()
            .filter(|t| c.observables.iter().any(|o| t.name.ends_with(&format!(".{o}()"))))
            .map(|t| gbnf_literal(&t.name))
            .collect(),
        None => Vec::new(),
    };
    if pick.is_empty() {
        all.iter().map(|t| gbnf_literal(&t.name)).collect()
    } else {
        pick
    }
}

/// The GBNF grammar of a Code answer: one `name = expression` line per component, every
/// expression reading at least one of the env's values. With a plan, exactly its components
/// in order, each restricted to the values of its planned observables; without, 1 to
/// [`MAX_COMPONENTS`] lines with names of the model's choosing over all values.
pub fn code_grammar(d: &EnvDescriptor, plan: Option<&Plan>) -> String {
    let all = terms(d);
    let mut g = String::new();
    let mut value_rules = Vec::new();
    match plan {
        Some(p) => {
            let mut lines = Vec::new();
            for (i, c) in p.components.iter().enumerate() {
                lines.push(format!("{} vexpr{i} \"\\n\"", gbnf_literal(&format!("{} = ", c.name))));
                value_rules.push((i.to_string(), terms_for(&all, Some(c))));
            }
            let _ = writeln!(g, "root ::= {}", lines.join(" "));
        }
        None => {
            let _ = writeln!(g, "root ::= line{}", " line?".repeat(MAX_COMPONENTS - 1));
            let _ = writeln!(g, "line ::= [a-z] [a-z_]{{1,20}} \" = \" vexpr0 \"\\n\"");
            value_rules.push(("0".to_string(), terms_for(&all, None)));
        }
    }
    for (i, values) in &value_rules {
        // A bounded expression that starts from one of the component's values: small models
        // otherwise wander into long constant arithmetic.
        let _ = writeln!(g, "vexpr{i} ::= vfactor{i} (\" \" op \" \" operand){{0,3}}");
        let _ = writeln!(g, "vfactor{i} ::= \"-\"? (vatom{i} | \"(\" vinner{i} \")\" method{{0,2}})");
        let _ = writeln!(g, "vinner{i} ::= (operand \" \" op \" \")? vatom{i} (\" \" op \" \" operand){{0,2}}");
        let _ = writeln!(g, "vatom{i} ::= value{i} method{{0,3}}");
        let _ = writeln!(g, "value{i} ::= {}", values.join(" | "));
    }
    let unary: Vec<String> = UNARY_METHODS.iter().map(|m| gbnf_literal(&format!(".{m}()"))).collect();
    g.push_str(&format!(
        "op ::= [-+*/]\n\
         operand ::= number | anyvalue method{{0,2}}\n\
         anyvalue ::= {}\n\
         method ::= {} | \".powi(\" [1-4] \")\" | \".min(\" number \")\" | \".max(\" number \")\" | \".clamp(\" number \", \" number \")\"\n\
         number ::= [0-9] [0-9]? \".\" [0-9] [0-9]?\n",
        terms_for(&all, None).join(" | "),
        unary.join(" | ")
    ));
    g
}

/// Parses a Code answer of `name = expression` lines. With `names`, each must appear once
/// (extra lines are errors); without, names are sanitised and at most [`MAX_COMPONENTS`]
/// lines are taken. Lines that are blank or fenced (```) are skipped.
pub fn parse_lines(text: &str, d: &EnvDescriptor, names: Option<&[String]>) -> Result<Vec<Line>, StructuredError> {
    let mut out: Vec<Line> = Vec::new();
    let mut taken = BTreeSet::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim().trim_end_matches(';');
        if line.is_empty() || line.starts_with("```") || line.starts_with("//") {
            continue;
        }
        let Some((lhs, rhs)) = line.split_once('=') else {
            return Err(StructuredError::Line {
                line: i + 1,
                detail: format!("expected `name = expression`, got `{line}`"),
            });
        };
        let lhs = lhs.trim().trim_start_matches("let ").trim();
        let name = match names {
            Some(ns) => match ns.iter().find(|n| n.as_str() == lhs) {
                Some(n) if !taken.contains(n) => n.clone(),
                Some(n) => {
                    return Err(StructuredError::Line { line: i + 1, detail: format!("component `{n}` given twice") })
                }
                None => {
                    return Err(StructuredError::Line {
                        line: i + 1,
                        detail: format!("`{lhs}` is not a planned component ({})", ns.join(", ")),
                    })
                }
            },
            None => {
                if out.len() == MAX_COMPONENTS {
                    break;
                }
                sanitize_name(lhs, &taken)
            }
        };
        let expr = rhs.split_whitespace().collect::<Vec<_>>().join(" ");
        let rust = parse_expr(&expr, d).map_err(|detail| StructuredError::Expr {
            component: name.clone(),
            expr: expr.clone(),
            detail: detail.to_string(),
        })?;
        taken.insert(name.clone());
        out.push(Line { name, expr, rust });
    }
    if let Some(ns) = names {
        if let Some(m) = ns.iter().find(|n| !taken.contains(*n)) {
            return Err(StructuredError::Missing(m.clone()));
        }
        // Keep the plan's order.
        out.sort_by_key(|l| ns.iter().position(|n| *n == l.name));
    }
    if out.is_empty() {
        return Err(StructuredError::NoComponents);
    }
    Ok(out)
}

/// Assembles the snippet R = Σ wᵢ·rᵢ in `lang` for env `d`. With a plan, each line's
/// component takes the plan's intent, normalisation and weight; without (free-names mode),
/// weight +1 and no normalisation. Every component is bounded to [−5, 5] (NaN stays NaN, for
/// the checks). Expressions are parsed again from what the model wrote, so lines read back
/// from a run directory cannot carry anything the grammar does not allow.
pub fn assemble(lines: &[Line], plan: Option<&Plan>, lang: Lang, d: &EnvDescriptor) -> Result<String, StructuredError> {
    let mut consts = String::new();
    let mut body = String::new();
    let mut total = Vec::new();
    let mut names = BTreeSet::new();
    for (l, c) in lines.iter().zip(effective_plan(lines, plan)) {
        let name = sanitize_name(&l.name, &names);
        names.insert(name.clone());
        let code = parse_expr_in(&l.expr, d, lang).map_err(|detail| StructuredError::Expr {
            component: name.clone(),
            expr: l.expr.clone(),
            detail: detail.to_string(),
        })?;
        let (w, norm, intent) = (c.weight_used(), c.normalization, c.intent);
        let upper = name.to_ascii_uppercase();
        let value = norm.apply(&code, lang);
        // One line whatever the file said: the comment cannot end early.
        let expr = l.expr.split_whitespace().collect::<Vec<_>>().join(" ");
        match lang {
            Lang::Rust => {
                let _ = writeln!(consts, "const W_{upper}: f32 = {w:?};");
                let _ = writeln!(body, "    // {name} = {expr}");
                // f32::clamp keeps NaN (max/min would hide it from the sandbox checks).
                let _ = writeln!(body, "    let r_{name}: f32 = ({value}).clamp(-5.0, 5.0);");
                let _ = writeln!(body, "    c.add(\"{name}\", r_{name});");
            }
            Lang::AssemblyScript => {
                let _ = writeln!(body, "  const W_{upper}: f32 = {w:?};");
                let _ = writeln!(body, "  // {name} = {expr}");
                let _ = writeln!(body, "  const r_{name}: f32 = Mathf.min(Mathf.max({value}, <f32>-5.0), <f32>5.0);");
                let _ = writeln!(body, "  c.add(\"{name}\", r_{name});");
            }
        }
        let sign = if intent == Intent::Discourage { "-" } else { "" };
        total.push(format!("{sign}W_{upper} * r_{name}"));
    }
    if total.is_empty() {
        return Err(StructuredError::NoComponents);
    }
    let total = total.join(" + ").replace("+ -", "- ");
    let head = "// Assembled by the host from a structured answer: R = sum of w_i * r_i.";
    Ok(match lang {
        Lang::Rust => format!(
            "{head}\n{consts}\nfn compute_reward(t: &Transition, c: &mut Components) -> f32 {{\n{body}    {total}\n}}\n"
        ),
        Lang::AssemblyScript => format!(
            "{head}\nfunction compute_reward(t: Transition, c: Components): f32 {{\n{body}  return {total};\n}}\n"
        ),
    })
}

/// The component each of the lines (at most [`MAX_COMPONENTS`]) is assembled with: the plan's
/// component of that name, or, without one (free-names mode), weight +1 and no normalisation.
pub fn effective_plan(lines: &[Line], plan: Option<&Plan>) -> Vec<ComponentPlan> {
    lines
        .iter()
        .take(MAX_COMPONENTS)
        .map(|l| {
            plan.and_then(|p| p.components.iter().find(|c| c.name == l.name)).cloned().unwrap_or_else(|| {
                ComponentPlan {
                    name: l.name.clone(),
                    observables: Vec::new(),
                    intent: Intent::Encourage,
                    normalization: Normalization::None,
                    weight: 1.0,
                    why: String::new(),
                }
            })
        })
        .collect()
}

/// The lines as the model-facing text they came from (`name = expression`).
pub fn lines_text(lines: &[Line]) -> String {
    lines.iter().map(|l| format!("{} = {}\n", l.name, l.expr)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cp() -> &'static EnvDescriptor {
        dycot_envs::descriptor("cartpole").unwrap()
    }

    #[test]
    fn expressions_are_checked_and_rendered_as_typed_rust() {
        let d = cp();
        assert_eq!(parse_expr("1.0 - t.pole_angle().abs()", d).unwrap(), "1.0_f32 - t.pole_angle().abs()");
        assert_eq!(
            parse_expr("-(t.obs.cart_position() * 2).powi(2)", d).unwrap(),
            "-(t.obs.cart_position() * 2.0_f32).powi(2)"
        );
        assert_eq!(parse_expr("t.next.cart_velocity()", d).unwrap(), "t.cart_velocity()");
        assert_eq!(parse_expr("t.action.index() * 0.5", d).unwrap(), "(t.action.index() as f32) * 0.5_f32");
        let as_ = |e: &str| parse_expr_in(e, d, Lang::AssemblyScript).unwrap();
        assert_eq!(
            as_("-(t.obs.cart_position() * 2).powi(2)"),
            "-Mathf.pow((t.obs.cart_position() * <f32>2.0), <f32>2)"
        );
        assert_eq!(as_("t.action.index() * 0.5"), "(<f32>t.action.index()) * <f32>0.5");
        assert_eq!(
            as_("t.pole_angle().abs().clamp(0.1, 0.2).max(1)"),
            "Mathf.max(Mathf.min(Mathf.max(Mathf.abs(t.pole_angle()), Mathf.min(<f32>0.1, <f32>0.2)), Mathf.max(<f32>0.1, <f32>0.2)), <f32>1.0)"
        );
        for bad in [
            "std::process::exit(1)",
            "t.secret()",
            "t.pole_angle().ln()",
            "1.0; loop {}",
            "t.obs.get(9)",
            "x",
            "(1.0",
            "t.pole_angle().powi(100)",
            "",
        ] {
            assert!(parse_expr(bad, d).is_err(), "{bad} must be refused");
        }
        let deep = format!("{}1.0{}", "(".repeat(40), ")".repeat(40));
        assert!(parse_expr(&deep, d).unwrap_err().to_string().contains("deep"));
    }

    #[test]
    fn plans_are_read_leniently_and_sanitised() {
        let d = cp();
        let text = r#"{"objective":"balance","components":[
            {"name":"Upright Pole!","why":"keep it up","observables":["pole_angle","nonsense"],"intent":"encourage","normalization":"exp","weight":25},
            {"name":"upright pole","observables":[],"intent":"discourage","normalization":"weird","weight":"x"}]}"#;
        let p = parse_plan(text, d).unwrap();
        assert_eq!(p.components[0].name, "upright_pole");
        assert_eq!(p.components[0].observables, ["pole_angle"]);
        assert_eq!(p.components[0].weight, 10.0);
        assert_eq!(p.components[1].name, "upright_pole_2");
        assert_eq!(
            (p.components[1].intent, p.components[1].normalization, p.components[1].weight),
            (Intent::Discourage, Normalization::None, 1.0)
        );
        assert!(matches!(parse_plan("not json", d), Err(StructuredError::Json(_))));
        assert_eq!(parse_plan(r#"{"components":[]}"#, d), Err(StructuredError::NoComponents));
    }

    #[test]
    fn lines_follow_the_plan_and_assemble_into_a_reward() {
        let d = cp();
        let names = vec!["upright".to_string(), "centered".to_string()];
        let lines = parse_lines(
            "centered = t.cart_position().abs()\nupright = 1.0 - t.pole_angle().abs() * 5.0\n",
            d,
            Some(&names),
        )
        .unwrap();
        assert_eq!(lines[0].name, "upright", "plan order");
        assert!(
            matches!(parse_lines("upright = 1.0\n", d, Some(&names)), Err(StructuredError::Missing(m)) if m == "centered")
        );
        assert!(matches!(
            parse_lines("upright = 1.0\nspeed = 2.0\n", d, Some(&names)),
            Err(StructuredError::Line { line: 2, .. })
        ));
        let plan = Plan {
            objective: String::new(),
            components: vec![
                ComponentPlan {
                    name: "upright".into(),
                    observables: vec![],
                    intent: Intent::Encourage,
                    normalization: Normalization::Tanh,
                    weight: 2.0,
                    why: String::new(),
                },
                ComponentPlan {
                    name: "centered".into(),
                    observables: vec![],
                    intent: Intent::Discourage,
                    normalization: Normalization::None,
                    weight: 0.5,
                    why: String::new(),
                },
            ],
        };
        let src = assemble(&lines, Some(&plan), Lang::Rust, d).unwrap();
        assert!(src.contains("W_UPRIGHT * r_upright - W_CENTERED * r_centered"), "{src}");
        let ts = assemble(&lines, Some(&plan), Lang::AssemblyScript, d).unwrap();
        assert!(ts.contains("function compute_reward(t: Transition, c: Components): f32 {"), "{ts}");
        assert!(ts.contains("return W_UPRIGHT * r_upright - W_CENTERED * r_centered;"), "{ts}");
        assert!(ts.contains("Mathf.tanh(<f32>1.0 - Mathf.abs(t.pole_angle()) * <f32>5.0)"), "{ts}");
        // Lines read back from a run directory are parsed again: code cannot ride in them.
        let mut hostile = lines.clone();
        hostile[0].expr = "1.0\n  }\n  fn evil() { loop {} }\n".into();
        hostile[0].rust = "loop {}".into();
        let e = assemble(&hostile, Some(&plan), Lang::Rust, d).unwrap_err();
        assert!(matches!(e, StructuredError::Expr { .. }), "{e}");
        hostile[0].expr = "1.0\n - t.pole_angle()".into();
        let src = assemble(&hostile, Some(&plan), Lang::Rust, d).unwrap();
        assert!(src.contains("// upright = 1.0 - t.pole_angle()\n"), "{src}");
        assert!(!src.contains("loop"), "{src}");
        let free = parse_lines("Alive Bonus = 1.0\n", d, None).unwrap();
        assert_eq!(free[0].name, "alive_bonus");
    }

    #[test]
    fn the_grammar_names_every_term_and_the_fixed_components() {
        let d = cp();
        let plan = Plan {
            objective: String::new(),
            components: vec![ComponentPlan {
                name: "upright".into(),
                observables: vec!["pole_angle".into()],
                intent: Intent::Encourage,
                normalization: Normalization::None,
                weight: 1.0,
                why: String::new(),
            }],
        };
        let g = code_grammar(d, Some(&plan));
        assert!(g.starts_with("root ::= \"upright = \" vexpr0"), "{g}");
        let value0 = g.lines().find(|l| l.starts_with("value0 ::=")).unwrap();
        assert_eq!(
            value0, "value0 ::= \"t.obs.pole_angle()\" | \"t.pole_angle()\"",
            "restricted to the planned observable"
        );
        for t in terms(d) {
            assert!(g.contains(&format!("\"{}\"", t.name)), "{}", t.name);
        }
        assert!(code_grammar(d, None).contains("line ::="));
        // The example the prompt shows is itself valid.
        let ex = example_line(d);
        parse_lines(&ex, d, None).unwrap();
    }
}
