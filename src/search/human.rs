//! Step 6's human note ([`crate::human`]): after an iteration's trainings, and before its
//! Analysis, the search asks the person steering it for a note when they asked for that
//! (`--human-feedback`, or the dashboard's button). The answer — a note, a skip, a timeout —
//! is written to `iter-KK/feedback.json` before the Analysis runs, so a resumed run reuses it
//! without asking again; the note goes into the Analysis prompt ([`super::prompt`]) and so
//! into the transcript, and into the iteration in `state.json`.

use super::{Iteration, Result, Search};
use crate::human::{NoteFrom, NoteRecord};
use crate::run::dir::RunFile;
use crate::run::RunError;

impl Search {
    /// The note on iteration `k`, for its Analysis: the one recorded in the run directory, or,
    /// when a person is to be asked, theirs (waiting for it).
    pub(super) async fn human_note(&self, k: u32, it: &Iteration) -> Result<Option<String>> {
        let file = RunFile::Feedback(k);
        let recorded = self
            .dir
            .read_json::<NoteRecord>(file)
            .map_err(|e| RunError::State(format!("{e} (delete it to be asked again)")))?;
        if let Some(r) = recorded {
            let r = r.checked(k).map_err(|e| {
                RunError::State(format!("{}: {e} (delete it to be asked again)", file.shown(self.dir.root())))
            })?;
            if r.note.is_some() {
                self.say(format!("  feedback: reusing the note on iteration {k} given before"));
            }
            self.dir.event("feedback", serde_json::json!({"k": k, "note": r.note, "from": r.from, "reused": true}));
            return Ok(r.note);
        }
        let Some(human) = self.human.as_ref().filter(|h| h.wanted()) else { return Ok(None) };
        let best = it.best_candidate().and_then(|c| c.fitness()).map_or("-".into(), |f| format!("{f:.1}"));
        let timeout = human.timeout().map(|t| t.as_secs_f64());
        self.say(format!(
            "  feedback: iteration {k} trained (best fitness {best}); waiting for a note for its Analysis{}",
            timeout.map_or(String::new(), |t| format!(" (at most {t:.0} s)"))
        ));
        self.dir.event("feedback_wait", serde_json::json!({"k": k, "timeout_s": timeout}));
        let question = format!("  your note on iteration {k} (one line; empty for none): ");
        let record = human.ask(k, &question).await;
        match (&record.note, record.from) {
            (Some(n), _) => self.say(format!("  feedback: a note of {} characters", n.chars().count())),
            (None, NoteFrom::TimedOut) => self.say("  feedback: no note within the timeout; going on"),
            (None, _) => self.say("  feedback: going on without a note"),
        }
        self.dir.write_json(&self.dir.root().join(file.rel()), &record)?;
        self.dir.event("feedback", serde_json::json!({"k": k, "note": record.note, "from": record.from}));
        Ok(record.note)
    }
}
