//! Training logs in TensorBoard's event format, written as a run goes (each record flushed,
//! so TensorBoard shows a run while it runs): one log per training — `tb/` of `dycot train
//! --out DIR`, `tb/iter-KK/candidate-JJ/` of a search — with PPO's scalars under
//! Stable-Baselines3's tag names ([`dycot_ppo::UpdateLog::scalars`],
//! [`dycot_ppo::EvalPoint::scalars`]), and one of the search itself (`tb/search/`): per
//! iteration `k` the fitness of each candidate, `T_k`, `H_k`, `C_k` and the model each stage
//! chose. The record format is the `tfrecord` crate's.
//!
//! `tensorboard --logdir RUN/tb` shows every training of a run side by side.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use dycot_interface::files::Dir;
use dycot_ppo::{EvalPoint, UpdateLog};
use tfrecord::protobuf::summary::value::Value as ValueKind;
use tfrecord::protobuf::summary::Value;
use tfrecord::protobuf::summary_metadata::PluginData;
use tfrecord::protobuf::{event, DataType, Event, Summary, SummaryMetadata, TensorProto, TensorShapeProto};
use tfrecord::EventWriter;

/// What every event file's name starts with (TensorBoard reads files whose name has
/// `tfevents` in it).
pub const FILE_PREFIX: &str = "events.out.tfevents.";
/// Longest text record written; longer text is cut (at a character boundary).
pub const MAX_TEXT_BYTES: usize = 4096;

/// An event log could not be created or written.
#[derive(Debug, thiserror::Error)]
#[error("TensorBoard log in {dir}: {detail}")]
pub struct LogError {
    /// The log's directory.
    pub dir: PathBuf,
    /// What failed.
    pub detail: String,
}

/// Sees each record of a training's log as it is written.
pub type Watcher = Box<dyn FnMut(dycot_ppo::TrainEvent<'_>) + Send>;

/// One event file, appended to and flushed record by record.
pub struct EventLog {
    writer: EventWriter<BufWriter<File>>,
    dir: PathBuf,
    /// Given every update and checkpoint written (the search's event log, which the
    /// dashboard follows).
    watcher: Option<Watcher>,
}

impl std::fmt::Debug for EventLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EventLog").field("dir", &self.dir).finish_non_exhaustive()
    }
}

impl EventLog {
    /// Starts a new event file in `dir`. With `fresh`, the event files already there are
    /// removed first (a training that starts again replaces its log; a search that resumes
    /// adds a file beside its earlier ones). A link at the new file's name is not written
    /// through.
    pub fn create(dir: &Dir, fresh: bool) -> Result<Self, LogError> {
        let err = |detail: String| LogError { dir: dir.path().to_path_buf(), detail };
        if fresh {
            for name in dir.names().into_iter().filter(|n| n.starts_with(FILE_PREFIX)) {
                dir.remove(Path::new(&name)).map_err(|e| err(format!("removing the earlier {name}: {e}")))?;
            }
        }
        static SEQ: AtomicU64 = AtomicU64::new(0);
        let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let name = format!("{FILE_PREFIX}{secs}.dycot.{}.{}", std::process::id(), SEQ.fetch_add(1, Ordering::Relaxed));
        let file = dir.open_append(Path::new(&name), 0o644).map_err(|e| err(format!("creating {name}: {e}")))?;
        let writer =
            EventWriter::from_writer(BufWriter::new(file), Default::default()).map_err(|e| err(e.to_string()))?;
        let mut log = EventLog { writer, dir: dir.path().to_path_buf(), watcher: None };
        // The record TensorBoard's own writers start a file with.
        log.event(0, event::What::FileVersion("brain.Event:2".into()))?;
        Ok(log)
    }

    /// Writes one scalar per `(tag, value)` at `step` (values as `f32`, TensorBoard's type).
    pub fn scalars<S: AsRef<str>>(
        &mut self,
        step: u64,
        values: impl IntoIterator<Item = (S, f64)>,
    ) -> Result<(), LogError> {
        let value = values
            .into_iter()
            .map(|(tag, v)| Value {
                tag: tag.as_ref().to_string(),
                value: Some(ValueKind::SimpleValue(v as f32)),
                ..Default::default()
            })
            .collect();
        self.event(step, event::What::Summary(Summary { value }))
    }

    /// Writes `text` under `tag` at `step` for TensorBoard's text tab (at most
    /// [`MAX_TEXT_BYTES`]; TensorBoard renders it as Markdown with HTML escaped).
    pub fn text(&mut self, step: u64, tag: &str, text: &str) -> Result<(), LogError> {
        let mut end = text.len().min(MAX_TEXT_BYTES);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let tensor = TensorProto {
            dtype: DataType::DtString as i32,
            tensor_shape: Some(TensorShapeProto::default()),
            string_val: vec![text.as_bytes()[..end].to_vec()],
            ..Default::default()
        };
        let metadata = SummaryMetadata {
            plugin_data: Some(PluginData { plugin_name: "text".into(), content: Vec::new() }),
            ..Default::default()
        };
        let value = Value {
            tag: tag.into(),
            metadata: Some(metadata),
            value: Some(ValueKind::Tensor(tensor)),
            ..Default::default()
        };
        self.event(step, event::What::Summary(Summary { value: vec![value] }))
    }

    /// This log with `watcher` given every update and checkpoint before it is written.
    pub fn watched(mut self, watcher: Watcher) -> Self {
        self.watcher = Some(watcher);
        self
    }

    /// A PPO update's logger record, at its environment step.
    pub fn update(&mut self, u: &UpdateLog) -> Result<(), LogError> {
        if let Some(w) = self.watcher.as_mut() {
            w(dycot_ppo::TrainEvent::Update(u));
        }
        self.scalars(u.steps, u.scalars())
    }

    /// An evaluation checkpoint, at its environment step.
    pub fn eval(&mut self, p: &EvalPoint) -> Result<(), LogError> {
        if let Some(w) = self.watcher.as_mut() {
            w(dycot_ppo::TrainEvent::Eval(p));
        }
        self.scalars(p.steps, p.scalars())
    }

    fn event(&mut self, step: u64, what: event::What) -> Result<(), LogError> {
        let wall_time =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        let e =
            Event { wall_time, step: i64::try_from(step).unwrap_or(i64::MAX), what: Some(what), ..Default::default() };
        self.writer
            .write_event(e)
            .and_then(|_| self.writer.flush())
            .map_err(|e| LogError { dir: self.dir.clone(), detail: e.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fresh_log_replaces_earlier_files_and_a_link_is_not_written_through() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = Dir::open(tmp.path()).unwrap();
        let mut first = EventLog::create(&dir, false).unwrap();
        first.scalars(1, [("a", 1.0)]).unwrap();
        let second = EventLog::create(&dir, false).unwrap();
        drop((first, second));
        assert_eq!(dir.names().len(), 2);
        EventLog::create(&dir, true).unwrap();
        assert_eq!(dir.names().len(), 1);
        // Each record is flushed: the file holds it while the log is open.
        let mut log = EventLog::create(&dir, true).unwrap();
        let name = dir.names().pop().unwrap();
        let before = std::fs::metadata(tmp.path().join(&name)).unwrap().len();
        log.text(0, "t", &"é".repeat(5000)).unwrap();
        let after = std::fs::metadata(tmp.path().join(&name)).unwrap().len();
        assert!(after > before + MAX_TEXT_BYTES as u64 - 10 && after < before + MAX_TEXT_BYTES as u64 + 200);
        // A link named like an event file: a fresh log removes the link, not what it points to.
        let target = tmp.path().join("target");
        std::fs::write(&target, "keep").unwrap();
        std::os::unix::fs::symlink(&target, tmp.path().join(format!("{FILE_PREFIX}planted"))).unwrap();
        EventLog::create(&dir, true).unwrap();
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
        assert!(!tmp.path().join(format!("{FILE_PREFIX}planted")).exists());
    }
}
