//! What crosses into a reward module and back: a batch of transitions in the ABI's layout,
//! the outputs read back, and the records a fuzzer writes in place.

use super::*;

/// A batch of transitions in the ABI's record layout, filled by the host.
#[derive(Debug, Clone)]
pub struct TransitionBatch {
    pub(super) layout: Layout,
    pub(super) words: Vec<f32>,
}

impl TransitionBatch {
    /// An empty batch for `layout`.
    pub fn new(layout: Layout) -> Self {
        TransitionBatch { layout, words: Vec::new() }
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.words.len() / self.layout.stride()
    }

    /// The record layout.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// No transitions yet.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// Removes all transitions, keeping the allocation.
    pub fn clear(&mut self) {
        self.words.clear();
    }

    /// The records as flat words.
    pub fn words(&self) -> &[f32] {
        &self.words
    }

    /// Appends one record already in the ABI layout (`stride` words).
    pub fn push_record(&mut self, record: &[f32]) {
        assert_eq!(record.len(), self.layout.stride(), "record does not match the layout");
        self.words.extend_from_slice(record);
    }

    /// Appends one transition.
    pub fn push(
        &mut self,
        env_index: usize,
        flags: TransitionFlags,
        obs: &[f32],
        action: &[f32],
        next_obs: &[f32],
        quantities: &[f32],
    ) {
        let (start, stride) = (self.words.len(), self.layout.stride());
        self.words.resize(start + stride, 0.0);
        self.layout.write_record(&mut self.words[start..], env_index, flags, obs, action, next_obs, quantities);
    }
}

/// Rewards and components of one evaluated batch.
#[derive(Debug, Clone, Copy)]
pub struct Outputs<'a> {
    pub(super) data: &'a [f32],
    pub(super) stride: usize,
}

impl<'a> Outputs<'a> {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.data.len() / self.stride
    }

    /// No transitions.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Reward of transition `i`.
    pub fn reward(&self, i: usize) -> f32 {
        self.data[i * self.stride]
    }

    /// Component values of transition `i`, in [`RewardModule::components`] order.
    pub fn components(&self, i: usize) -> &'a [f32] {
        &self.data[i * self.stride + 1..(i + 1) * self.stride]
    }

    /// All rewards.
    pub fn rewards(&self) -> impl Iterator<Item = f32> + 'a {
        self.data.iter().step_by(self.stride).copied()
    }
}

/// The guest's input buffer for one batch, handed out by [`RewardInstance::input_mut`]: it
/// derefs to the `n × stride` words of the batch's records, and evaluating consumes it.
///
/// The buffer is not cleared: until written it holds whatever the previous batch left, so
/// write every record. Because evaluation takes the guard by value and each guard comes from
/// a fresh `input_mut`, records can only be evaluated right after they were written for that
/// batch, once:
///
/// ```compile_fail,E0382
/// # fn f(inst: &mut dycot_engine::RewardInstance) -> Result<(), dycot_engine::RewardError> {
/// let mut records = inst.input_mut(1)?;
/// records.fill(0.0);
/// records.evaluate()?;
/// records.evaluate()?; // the guard was consumed: the records are stale
/// # Ok(()) }
/// ```
///
/// A guard that was never written to is refused with [`RewardError::Misuse`] (for `n > 0`).
#[must_use = "records are only evaluated by `InputRecords::evaluate`"]
pub struct InputRecords<'a> {
    pub(super) instance: &'a mut RewardInstance,
    pub(super) n: usize,
    pub(super) written: bool,
}

impl std::fmt::Debug for InputRecords<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InputRecords").field("records", &self.n).field("written", &self.written).finish()
    }
}

impl<'a> InputRecords<'a> {
    /// Number of records the buffer holds.
    pub fn records(&self) -> usize {
        self.n
    }

    /// Computes rewards for the records and checks every output is a usable number.
    pub fn evaluate(self) -> Result<Outputs<'a>, RewardError> {
        self.finish(true)
    }

    /// Computes rewards for the records without checking the outputs (NaN and infinities
    /// pass).
    pub fn evaluate_unchecked(self) -> Result<Outputs<'a>, RewardError> {
        self.finish(false)
    }

    pub(super) fn finish(self, checked: bool) -> Result<Outputs<'a>, RewardError> {
        let InputRecords { instance, n, written } = self;
        if !written && n > 0 {
            return Err(RewardError::Misuse {
                detail: format!("none of the {n} records was written: write them into the buffer `input_mut` returns, then evaluate it"),
            });
        }
        instance.evaluate_records(n, checked)
    }
}

impl std::ops::Deref for InputRecords<'_> {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        self.instance.input_words(self.n)
    }
}

impl std::ops::DerefMut for InputRecords<'_> {
    fn deref_mut(&mut self) -> &mut [f32] {
        self.written = true;
        self.instance.input_words_mut(self.n)
    }
}
