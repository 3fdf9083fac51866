//! Structured formulas assemble into Rust and AssemblyScript that compile for every built-in
//! env's accessors and compute the same rewards on real transitions.

use dycot::run::{ComponentPlan, Intent, Normalization, Plan};
use dycot::search::structured::{assemble, parse_lines};
use dycot_engine::snippet::terms;
use dycot_engine::{CompileLimits, Compiler, Lang, Limits, Sandbox, Snippet, TransitionBatch};
use dycot_envs::{EnvDescriptor, VecEnv};
use rand::SeedableRng;

/// Answers of four `name = expression` lines that together read every term of `d`, each term
/// wrapped in a different method so every rendering rule is exercised; several answers where
/// one expression would grow past the grammar's length bound.
fn answers_reading_every_term(d: &EnvDescriptor) -> Vec<String> {
    let wraps = [
        |t: &str| format!("{t}.abs().min(2.0)"),
        |t: &str| format!("(0.5 * {t}).tanh()"),
        |t: &str| format!("{t}.clamp(-1.0, 1.0).powi(2)"),
        |t: &str| format!("-(({t}).abs() + 1.0).sqrt()"),
        |t: &str| format!("({t} / 4.0).max(-3.0).exp()"),
    ];
    let names: Vec<String> = terms(d).into_iter().map(|t| t.name).collect();
    let mut answers = Vec::new();
    for chunk in names.chunks(20) {
        let mut lines = String::new();
        for (i, group) in chunk.chunks(5).enumerate() {
            let parts: Vec<String> = group.iter().enumerate().map(|(j, t)| wraps[(i + j) % wraps.len()](t)).collect();
            lines.push_str(&format!("part_{i} = {}\n", parts.join(" + ")));
        }
        answers.push(lines);
    }
    answers
}

fn plan_for(names: &[String]) -> Plan {
    let norms = [Normalization::None, Normalization::Tanh, Normalization::Exp, Normalization::Clamp];
    Plan {
        objective: String::new(),
        components: names
            .iter()
            .enumerate()
            .map(|(i, n)| ComponentPlan {
                name: n.clone(),
                observables: vec![],
                intent: if i % 2 == 0 { Intent::Encourage } else { Intent::Discourage },
                normalization: norms[i % 4],
                weight: 0.5 + i as f64,
                why: String::new(),
            })
            .collect(),
    }
}

/// 256 transitions of random play in env `d`, 8 envs side by side.
fn random_play(d: &'static EnvDescriptor, layout: dycot_engine::abi::Layout) -> TransitionBatch {
    let n = 8;
    let mut venv = VecEnv::new(n, 7, || dycot_envs::instantiate(d));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (od, ad, qd) = (d.obs_dim(), d.action_dim(), d.quantity_dim());
    let mut batch = TransitionBatch::new(layout);
    for _ in 0..32 {
        let mut actions = vec![0f32; n * ad];
        for a in actions.chunks_mut(ad) {
            d.action.sample(&mut rng, a);
        }
        let obs = venv.obs.clone();
        venv.step(&actions).unwrap();
        for i in 0..n {
            batch.push(
                i,
                venv.flags[i],
                &obs[i * od..(i + 1) * od],
                &actions[i * ad..(i + 1) * ad],
                &venv.next_obs[i * od..(i + 1) * od],
                &venv.quantities[i * qd..(i + 1) * qd],
            );
        }
    }
    batch
}

#[test]
fn structured_formulas_compile_in_both_languages_for_every_env_and_agree() {
    if dycot_engine::toolchain::require_asc("structured_formulas_compile_in_both_languages").is_none() {
        return;
    }
    let compiler = Compiler::new(None, CompileLimits::default());
    let sandbox = Sandbox::new(Limits::default()).unwrap();
    for &d in dycot_envs::all() {
        for answer in answers_reading_every_term(d) {
            let lines = parse_lines(&answer, d, None).unwrap_or_else(|e| panic!("{}: {e}\n{answer}", d.id));
            let names: Vec<String> = lines.iter().map(|l| l.name.clone()).collect();
            let plan = plan_for(&names);
            let mut outputs = Vec::new();
            for lang in [Lang::Rust, Lang::AssemblyScript] {
                let source = assemble(&lines, Some(&plan), lang, d).unwrap();
                let compiled = compiler
                    .compile(&Snippet { lang, source: source.clone() }, d)
                    .unwrap_or_else(|e| panic!("{} {lang:?}: {e}\n{source}", d.id));
                assert_eq!(compiled.components, names, "{} {lang:?}", d.id);
                let module = sandbox.load(&compiled, d).unwrap();
                let batch = random_play(d, module.layout());
                let mut instance = module.instantiate().unwrap();
                let out = instance.evaluate(&batch).unwrap();
                let rows: Vec<Vec<f32>> =
                    (0..out.len()).map(|i| [&[out.reward(i)][..], out.components(i)].concat()).collect();
                outputs.push(rows);
            }
            let (rust, asc) = (&outputs[0], &outputs[1]);
            assert_eq!(rust.len(), 256);
            for (i, (x, y)) in rust.iter().zip(asc).enumerate() {
                for (p, q) in x.iter().zip(y) {
                    assert!(
                        (p - q).abs() <= 1e-4 * (1.0 + p.abs()),
                        "{} transition {i}: Rust {x:?} vs AssemblyScript {y:?}\n{answer}",
                        d.id
                    );
                }
            }
        }
    }
}
