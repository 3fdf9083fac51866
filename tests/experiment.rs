//! `dycot experiment`: the shipped smoke grid run for real on the embedded model, stopped with
//! Ctrl-C after its first cell and continued (no finished cell run again, no LLM call made
//! again), then reported; a changed grid and a damaged cell.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

mod common;
use common::dycot;

fn transcripts(cells: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(cells)
        .unwrap()
        .flatten()
        .filter_map(|e| {
            let t = std::fs::read(e.path().join("transcript.jsonl")).ok()?;
            Some((e.file_name().to_string_lossy().into_owned(), t))
        })
        .collect();
    v.sort();
    v
}

#[test]
fn the_smoke_grid_runs_stops_resumes_and_reports_beside_the_paper() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("exp");
    let out_s = out.to_str().unwrap();

    // Run 1, one cell at a time: Ctrl-C once the first cell is done.
    let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["experiment", "run", "experiments/smoke.toml", "--out", out_s, "--parallel", "1"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen = Vec::new();
    for line in BufReader::new(child.stderr.take().unwrap()).lines() {
        let line = line.unwrap();
        seen.push(line.clone());
        if line.contains(": done in") {
            // SAFETY: signalling the child this test started.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        }
    }
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(130), "{seen:#?}");
    assert!(seen.iter().any(|l| l.contains("experiment: 6 cells (0 already done), 1 at once")), "{seen:#?}");
    let first = transcripts(&out.join("cells"));
    assert!(!first.is_empty());

    // Run 2 finishes the grid: what was finished is not run again, nor asked of the model again.
    let (code, stdout, err) = dycot(&["experiment", "run", "experiments/smoke.toml", "--out", out_s]);
    assert_eq!(code, 0, "{stdout}{err}");
    let already: usize = err
        .lines()
        .find_map(|l| l.split(" cells (").nth(1)?.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("{err}"));
    assert!(already >= 1, "{err}");
    assert!(stdout.contains("6 of 6 cells finished"), "{stdout}");
    let second = transcripts(&out.join("cells"));
    for (cell, t) in &first {
        let now = &second.iter().find(|(c, _)| c == cell).unwrap().1;
        assert!(now.starts_with(t), "cell {cell}: a recorded LLM exchange changed");
    }
    let done_first: Vec<&String> =
        first.iter().map(|(c, _)| c).filter(|c| seen.iter().any(|l| l.contains(&format!("{c}: done in")))).collect();
    for cell in &done_first {
        assert!(!err.contains(&format!("{cell}: started")), "finished cell {cell} ran again: {err}");
        let before = &first.iter().find(|(c, _)| c == *cell).unwrap().1;
        assert_eq!(&second.iter().find(|(c, _)| c == *cell).unwrap().1, before);
    }

    // Run 3: nothing left to do.
    let (code, _, err) = dycot(&["experiment", "run", "experiments/smoke.toml", "--out", out_s]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("6 cells (6 already done)") && !err.contains("started"), "{err}");
    assert_eq!(transcripts(&out.join("cells")), second);

    // The report: each table beside the paper's.
    let report = out.join("report");
    for t in ["table1", "table2", "table3", "table4", "table5", "appendix_d"] {
        for ext in ["csv", "paper.csv", "md"] {
            assert!(report.join(format!("{t}.{ext}")).is_file(), "{t}.{ext}");
        }
    }
    let t1 = std::fs::read_to_string(report.join("table1.csv")).unwrap();
    assert!(t1.starts_with("env,method,seeds,final fitness"), "{t1}");
    assert!(t1.contains("cartpole,dycot,2,") && t1.contains("cartpole,zero_shot,2,"), "{t1}");
    let p1 = std::fs::read_to_string(report.join("table1.paper.csv")).unwrap();
    assert!(p1.contains("cartpole,dycot,15000,99,+3.2"), "{p1}");
    let t2 = std::fs::read_to_string(report.join("table2.csv")).unwrap();
    assert!(t2.contains("cartpole,0.60,") && t2.contains("cartpole,dynamic,"), "{t2}");
    let t5 = std::fs::read_to_string(report.join("table5.csv")).unwrap();
    assert_eq!(t5.lines().count(), 3, "two iterations of the best run: {t5}");
    let html = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(html.contains("Figure 5") && html.contains("<svg") && html.contains("The paper"));
    assert!(html.contains("SmolLM2-135M (embedded)"), "our side names its model");
    let (code, stdout, err) = dycot(&["experiment", "report", out_s]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("### Table 1") && stdout.contains("| cartpole | dycot | 2 |"), "{stdout}");

    // A grid that changes a started cell's settings is refused, naming the cell.
    let changed = tmp.path().join("changed.toml");
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/smoke.toml")).unwrap();
    std::fs::write(&changed, text.replace("train_steps = 2048", "train_steps = 4096")).unwrap();
    let (code, _, err) = dycot(&["experiment", "run", changed.to_str().unwrap(), "--out", out_s]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cell cartpole-dycot-s0: the grid now gives it other settings"), "{err}");

    // A damaged cell (its state replaced by garbage, a link for its config) is left out of the
    // report, which is still written.
    let cell = out.join("cells/cartpole-zero_shot-s1");
    std::fs::write(cell.join("state.json"), "{\"not\": \"a state\"").unwrap();
    std::fs::remove_file(cell.join("config.toml")).unwrap();
    std::os::unix::fs::symlink("/etc/passwd", cell.join("config.toml")).unwrap();
    let (code, stdout, err) = dycot(&["experiment", "report", out_s]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("not finished, left out: cartpole-zero_shot-s1"), "{stdout}");
    assert!(!stdout.contains("root:"), "{stdout}");
    let t1 = std::fs::read_to_string(report.join("table1.csv")).unwrap();
    assert!(t1.contains("cartpole,zero_shot,1,"), "{t1}");
}

#[test]
fn bad_grids_and_directories_are_explained() {
    let tmp = tempfile::tempdir().unwrap();
    let grid = tmp.path().join("g.toml");
    std::fs::write(&grid, "[grid]\nenvs = [\"pong\"]\n").unwrap();
    let (code, _, err) =
        dycot(&["experiment", "run", grid.to_str().unwrap(), "--out", tmp.path().join("o").to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("unknown env `pong`") && err.contains("g.toml"), "{err}");
    let (code, _, err) = dycot(&["experiment", "report", tmp.path().to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("grid.toml"), "{err}");
    // A directory holding someone's files is not taken over.
    std::fs::write(tmp.path().join("mine.txt"), "x").unwrap();
    std::fs::write(&grid, "[grid]\nenvs = [\"cartpole\"]\n").unwrap();
    let (code, _, err) = dycot(&["experiment", "run", grid.to_str().unwrap(), "--out", tmp.path().to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("mine.txt") || err.contains("--force") || err.contains("another"), "{err}");
}

/// A grid whose cells name the embedded model's file (`llm.model_path`) resumes them: the
/// runner names the file again (`--model-file`), since a run directory never chooses what the
/// host loads; `dycot run --resume` without it is refused with the flag to add.
#[test]
fn a_grid_naming_a_model_file_resumes_its_cells() {
    let model = dycot_llm::embedded::default_model_path();
    assert!(model.is_file(), "the bootstrap fetches {}", model.display());
    let tmp = tempfile::tempdir().unwrap();
    let grid = tmp.path().join("grid.toml");
    let m = model.display().to_string().replace('\\', "\\\\").replace('"', "\\\"");
    std::fs::write(
        &grid,
        format!(
            "[grid]\nenvs = [\"cartpole\"]\nmethods = [\"dycot\"]\nseeds = [0]\n\n[run.search]\niterations = 2\ncandidates = 1\ntrain_steps = 1024\nfuzz_seconds = 0.1\n\n[run.ppo]\nn_steps = 512\neval_freq = 1024\neval_episodes = 2\n\n[run.llm]\nmodel_path = \"{m}\"\nthreads = 1\n"
        ),
    )
    .unwrap();
    let out = tmp.path().join("exp");
    let (grid_s, out_s) = (grid.to_str().unwrap(), out.to_str().unwrap());
    let mut child = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(["experiment", "run", grid_s, "--out", out_s])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Stop the grid once its cell has started a run.
    let cell = out.join("cells").join("cartpole-dycot-s0");
    let start = std::time::Instant::now();
    while !cell.join("config.toml").is_file() && start.elapsed() < std::time::Duration::from_secs(60) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    // SAFETY: signalling the child this test started.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    assert_eq!(child.wait().unwrap().code(), Some(130));

    let cell_s = cell.to_str().unwrap();
    let (code, _, err) = dycot(&["run", "--resume", cell_s, "--quiet"]);
    assert_ne!(code, 0);
    assert!(err.contains("--model-file FILE"), "{err}");

    let (code, stdout, err) = dycot(&["experiment", "run", grid_s, "--out", out_s]);
    assert_eq!(code, 0, "{stdout}{err}");
    assert!(err.contains("cartpole-dycot-s0: started (resumed)"), "{err}");
    assert!(stdout.contains("1 of 1 cells finished"), "{stdout}");
}

/// The shipped grids load, and `paper.toml` sets the appendix's protocol: 8 candidates, 1M steps,
/// evaluation every 1000 steps with 10 episodes on the seeds [5, 10, 15, 20, 25], early stopping
/// after 5, initial temperature 0.6, Think every iteration, a training seed per iteration.
#[test]
fn the_shipped_grids_load_and_the_paper_grid_sets_the_appendix_protocol() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments");
    for name in ["smoke.toml", "laptop.toml", "paper.toml"] {
        let g = dycot::experiment::Grid::load(&root.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(!g.cells().unwrap().is_empty(), "{name}");
    }
    let paper = dycot::experiment::Grid::load(&root.join("paper.toml")).unwrap();
    let (s, p) = (&paper.run.search, &paper.run.ppo);
    assert_eq!(
        (s.candidates, s.train_steps, s.think_every_iteration, s.train_seed_per_iteration),
        (8, 1_000_000, true, true)
    );
    assert_eq!(
        (p.eval_freq, p.eval_episodes, p.eval_seeds.clone(), p.patience),
        (1_000, 10, vec![5, 10, 15, 20, 25], Some(5))
    );
    assert_eq!(s.temperature.initial, 0.6);
    assert_eq!(paper.run.llm.backend, dycot_llm::config::BackendKind::Ollama);
}
