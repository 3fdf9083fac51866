//! Where inputs come from: the dictionary (edge values, the code's constants, compared
//! operands), sampling from the descriptor's ranges, mutation of the corpus, and running a
//! batch through the (instrumented) module with its properties checked.

use super::*;

/// The float constants the module's code holds.
pub(super) fn code_constants(wasm: &[u8]) -> Vec<f32> {
    let mut out = Vec::new();
    for payload in wasmparser::Parser::new(0).parse_all(wasm) {
        let Ok(wasmparser::Payload::CodeSectionEntry(body)) = payload else { continue };
        let Ok(mut ops) = body.get_operators_reader() else { continue };
        while !ops.eof() && out.len() < MAX_DICTIONARY {
            match ops.read() {
                Ok(wasmparser::Operator::F32Const { value }) => out.push(f32::from_bits(value.bits())),
                Ok(wasmparser::Operator::F64Const { value }) => out.push(f64::from_bits(value.bits()) as f32),
                Ok(_) => {}
                Err(_) => break,
            }
        }
    }
    out.retain(|v| v.is_finite());
    out
}

impl Dictionary {
    pub(super) fn add(&mut self, v: f32) {
        if v.is_finite() && self.values.len() < MAX_DICTIONARY && self.seen.insert(v.to_bits()) {
            self.values.push(v);
        }
    }

    pub(super) fn pick(&self, rng: &mut ChaCha8Rng) -> Option<f32> {
        (!self.values.is_empty()).then(|| self.values[rng.random_range(0..self.values.len())])
    }
}

impl Exec {
    /// Reads (and clears) the coverage `inst` recorded into `scratch`.
    pub(super) fn read(&mut self, inst: &mut RewardInstance) -> bool {
        let Some(cov) = &self.cov else { return false };
        inst.take_coverage(cov.edges, &cov.cmps, &mut self.scratch).is_ok()
    }

    /// Whether `scratch` holds an edge not seen before; marks them seen when `mark`.
    pub(super) fn novel(&mut self, mark: bool) -> bool {
        let mut new = false;
        for (seen, hits) in self.seen.iter_mut().zip(&self.scratch.edges) {
            if *hits > 0 && !*seen {
                new = true;
                if mark {
                    *seen = true;
                    self.hit += 1;
                }
            }
        }
        new
    }
}

impl Fuzzer<'_> {
    pub(super) fn known(&self, kind: FindingKind, class: &str) -> bool {
        self.findings.iter().any(|g| g.kind == kind && g.class == class)
    }

    pub(super) fn found(&mut self, mut f: Finding) {
        if !self.known(f.kind, &f.class) {
            f.after_executions = self.executions;
            f.after_seconds = self.start.elapsed().as_secs_f64();
            self.findings.push(f);
        }
    }

    pub(super) fn transitions(&self, records: &[f32]) -> Vec<Transition> {
        records.chunks_exact(self.layout.stride()).map(|r| Transition::from_record(&self.layout, r)).collect()
    }

    /// Confirms a failure of `inputs` (in order, in one fresh instance) on the original module,
    /// and records it shrunk.
    pub(super) fn failure(&mut self, inputs: &[Transition]) {
        let Some((i, e)) = first_failure(self.module, inputs) else {
            self.exec.unconfirmed += 1;
            return;
        };
        let (kind, class, line) = class_of(&e);
        if self.known(kind, &class) {
            return;
        }
        let t = &inputs[i];
        let input = if fails_as(self.module, std::slice::from_ref(t), &class) {
            Input::One(shrink_one(self.module, t, &class))
        } else {
            // History-dependent: the same slot's transitions up to the failure, from its last
            // episode start, cut to the shortest suffix that still fails.
            let slot: Vec<Transition> = inputs[..=i].iter().filter(|x| x.env_index == t.env_index).cloned().collect();
            let from = slot.iter().rposition(|x| x.episode_start).unwrap_or(0);
            let episode = &slot[from..];
            if fails_as(self.module, episode, &class) {
                Input::Episode(shrink_episode(self.module, episode, &class))
            } else {
                // Only the whole history, all slots, reproduces it.
                Input::Episode(inputs[..=i].to_vec())
            }
        };
        let detail = e.to_string();
        self.found(Finding {
            kind,
            class,
            detail,
            line,
            input: Some(input),
            shrunk: true,
            after_executions: 0,
            after_seconds: 0.0,
        });
    }

    /// Evaluates `records` as one batch in a fresh instance: properties, coverage, corpus.
    pub(super) fn run_fresh(&mut self, records: &[f32]) {
        let stride = self.layout.stride();
        let n = records.len() / stride;
        self.executions += n as u64;
        self.batch.clear();
        for r in records.chunks_exact(stride) {
            self.batch.push_record(r);
        }
        let Ok(mut inst) = self.exec.module.instantiate() else { return };
        let picks = [self.rng.random_range(0..n), self.rng.random_range(0..n)];
        let picked: Vec<Vec<f32>> = match inst.evaluate(&self.batch) {
            Ok(o) => picks.iter().map(|&i| [&[o.reward(i)][..], o.components(i)].concat()).collect(),
            Err(_) => {
                let ts = self.transitions(records);
                self.failure(&ts);
                return;
            }
        };
        if self.guided && self.exec.read(&mut inst) {
            self.harvest();
            if self.exec.novel(false) {
                self.triage(records);
            }
        }
        for (&i, out) in picks.iter().zip(&picked) {
            self.determinism(records, i, out);
        }
    }

    /// Adds the operands of the float comparisons in `scratch` to the dictionary.
    pub(super) fn harvest(&mut self) {
        let Some(cov) = &self.exec.cov else { return };
        for (t, c) in cov.cmps.iter().zip(&self.exec.scratch.cmps) {
            if let (CmpType::F32 | CmpType::F64, Some((a, b))) = (t, c) {
                self.dict.add(*a as f32);
                self.dict.add(*b as f32);
            }
        }
    }

    /// Each transition alone in a fresh instance: those reaching new edges join the corpus.
    /// Edges only the batch reached (through a slot's history) are marked seen after.
    pub(super) fn triage(&mut self, records: &[f32]) {
        let batch_edges = self.exec.scratch.edges.clone();
        let stride = self.layout.stride();
        for r in records.chunks_exact(stride) {
            self.batch.clear();
            self.batch.push_record(r);
            let Ok(mut inst) = self.exec.module.instantiate() else { return };
            self.executions += 1;
            if inst.evaluate(&self.batch).is_ok() && self.exec.read(&mut inst) && self.exec.novel(true) {
                if self.corpus.len() < MAX_CORPUS {
                    self.corpus.push(r.to_vec());
                } else {
                    let k = self.rng.random_range(0..MAX_CORPUS);
                    self.corpus[k] = r.to_vec();
                }
            }
        }
        self.exec.scratch.edges = batch_edges;
        self.exec.novel(true);
    }

    /// Transition `i` of a passing batch, alone in a fresh instance in another env slot: the
    /// outputs must not change (only a slot's first transition in the batch is comparable; its
    /// later ones see its own history).
    pub(super) fn determinism(&mut self, records: &[f32], i: usize, out: &[f32]) {
        let stride = self.layout.stride();
        let slot = records[i * stride];
        if records[..i * stride].chunks_exact(stride).any(|r| r[0] == slot) {
            return;
        }
        // Only the picked transition is built; its batch prefix only for a finding.
        let t = &Transition::from_record(&self.layout, &records[i * stride..(i + 1) * stride]);
        let mut moved = t.clone();
        moved.env_index = (t.env_index + 1 + self.rng.random_range(0..7)) % 64;
        self.executions += 1;
        let Ok(alone) = outputs(&self.exec.module, std::slice::from_ref(&moved)) else { return };
        if alone[0] == out {
            return;
        }
        let detail = format!(
            "outputs {out:?} in slot {} at batch position {i}, {:?} alone in slot {}",
            t.env_index, alone[0], moved.env_index
        );
        let same_slot_alone = outputs(&self.exec.module, std::slice::from_ref(t)).ok();
        let (kind, class, input) = if same_slot_alone.as_ref().is_some_and(|a| a[0] == out) {
            (FindingKind::Nondeterminism, "env_slot", Input::One(t.clone()))
        } else if same_slot_alone.as_ref().is_some_and(|a| a[0] == alone[0]) {
            (FindingKind::StateLeak, "other_slot", Input::Episode(self.transitions(&records[..(i + 1) * stride])))
        } else {
            (FindingKind::Nondeterminism, "fresh_instance", Input::One(t.clone()))
        };
        self.found(Finding {
            kind,
            class: class.into(),
            detail,
            line: None,
            input: Some(input),
            shrunk: false,
            after_executions: 0,
            after_seconds: 0.0,
        });
    }

    /// The values record word `idx` may take (see [`Self::refresh_domains`]).
    pub(super) fn domain(&self, idx: usize) -> (f32, f32) {
        let (lo, hi, _) = self.domains[idx];
        (lo, hi)
    }

    /// Recomputes every word's domain; called whenever the ranges rollouts reached change.
    pub(super) fn refresh_domains(&mut self) {
        self.domains = (0..self.layout.stride())
            .map(|idx| {
                if idx < HEADER_WORDS {
                    return (0.0, 1.0, false);
                }
                let (lo, hi) = self.computed_domain(idx);
                let discrete = matches!(self.d.action, ActionSpace::Discrete { .. })
                    && (self.layout.action_offset()..self.layout.next_obs_offset()).contains(&idx);
                (lo, hi, discrete)
            })
            .collect();
    }

    /// The values record word `idx` may take: the field's documented range, else the range
    /// rollouts reached widened by its span on each side (`[-10, 10]` before any rollout).
    /// Values outside are not inputs the env can produce, so a reward is not faulted for them.
    fn computed_domain(&self, idx: usize) -> (f32, f32) {
        let (l, d) = (&self.layout, self.d);
        let (field, seen) = if idx < l.action_offset() {
            let k = idx - l.obs_offset();
            (&d.observation[k], k)
        } else if idx < l.next_obs_offset() {
            return match &d.action {
                ActionSpace::Discrete { n, .. } => (0.0, n.saturating_sub(1) as f32),
                ActionSpace::Continuous { dims } => {
                    let (lo, hi) = dims[idx - l.action_offset()].range.unwrap_or((-1.0, 1.0));
                    (lo as f32, hi as f32)
                }
            };
        } else if idx < l.quantity_offset() {
            let k = idx - l.next_obs_offset();
            (&d.observation[k], k)
        } else {
            let k = idx - l.quantity_offset();
            (&d.quantities[k], d.obs_dim() + k)
        };
        if let Some((lo, hi)) = field.range {
            return (lo as f32, hi as f32);
        }
        match self.seen_ranges[seen] {
            (lo, hi) if lo <= hi => {
                let pad = (hi - lo).max(1.0);
                (lo - pad, hi + pad)
            }
            _ => (-10.0, 10.0),
        }
    }

    pub(super) fn discrete_action(&self, idx: usize) -> bool {
        self.domains[idx].2
    }

    /// Whether `v` is a value word `idx` may take.
    pub(super) fn in_domain(&self, idx: usize, v: f32) -> bool {
        let (lo, hi) = self.domain(idx);
        v >= lo && v <= hi && (!self.discrete_action(idx) || v.fract() == 0.0)
    }

    /// A value for record word `idx`: from the dictionary (when guided and the value is in
    /// the word's domain) or uniform over the domain.
    pub(super) fn sample_word(&mut self, idx: usize) -> f32 {
        let (lo, hi, discrete) = self.domains[idx];
        if discrete {
            return self.rng.random_range(0..=hi as u32) as f32;
        }
        if self.guided && self.rng.random_bool(0.3) {
            if let Some(v) = self.dict.pick(&mut self.rng).filter(|v| *v >= lo && *v <= hi) {
                return v;
            }
        }
        lo + (hi - lo) * self.rng.random::<f32>()
    }

    /// Appends one sampled record.
    pub(super) fn sampled(&mut self, out: &mut Vec<f32>) {
        let flags: u8 = self.rng.random_range(0..8);
        out.extend([
            self.rng.random_range(0..SLOTS) as f32,
            f32::from(flags & 1),
            f32::from((flags >> 1) & 1),
            f32::from((flags >> 2) & 1),
        ]);
        for idx in HEADER_WORDS..self.layout.stride() {
            let v = self.sample_word(idx);
            out.push(v);
        }
    }

    /// Appends one mutated corpus record: one to three fields changed (a dictionary value,
    /// doubled, negated, a flipped bit, another input's value, a small step, the other input's
    /// tail spliced in, a flag flipped), keeping every value in its domain.
    pub(super) fn mutated(&mut self, out: &mut Vec<f32>) {
        if self.corpus.is_empty() {
            return self.sampled(out);
        }
        let stride = self.layout.stride();
        let at = out.len();
        let base = self.rng.random_range(0..self.corpus.len());
        out.extend_from_slice(&self.corpus[base]);
        for _ in 0..self.rng.random_range(1..=3) {
            let k = self.rng.random_range(HEADER_WORDS..stride);
            let v = out[at + k];
            let other = self.rng.random_range(0..self.corpus.len());
            let new = match self.rng.random_range(0..9) {
                0 | 1 => self.dict.pick(&mut self.rng).unwrap_or(0.0),
                2 => v * 2.0,
                3 => -v,
                4 => f32::from_bits(v.to_bits() ^ (1 << self.rng.random_range(0..32))),
                5 => self.corpus[other][k],
                6 => v + self.rng.random_range(-1.0..1.0),
                7 => {
                    out[at + k..at + stride].copy_from_slice(&self.corpus[other][k..]);
                    continue;
                }
                _ => {
                    let flag = at + self.rng.random_range(1..HEADER_WORDS);
                    out[flag] = 1.0 - out[flag];
                    continue;
                }
            };
            if self.in_domain(k, new) {
                out[at + k] = new;
            }
        }
        if self.rng.random_bool(0.1) {
            out[at] = self.rng.random_range(0..SLOTS) as f32;
        }
    }

    /// Input-to-state: one corpus input alone; for each float comparison it ran, every field
    /// holding one operand is set to the other (and its neighbours), in one batch.
    pub(super) fn cmplog(&mut self) {
        let Some(cmps) = self.exec.cov.as_ref().map(|c| c.cmps.clone()) else { return };
        if self.corpus.is_empty() {
            return;
        }
        let base = self.corpus[self.rng.random_range(0..self.corpus.len())].clone();
        self.batch.clear();
        self.batch.push_record(&base);
        let Ok(mut inst) = self.exec.module.instantiate() else { return };
        self.executions += 1;
        if inst.evaluate(&self.batch).is_err() || !self.exec.read(&mut inst) {
            return;
        }
        let stride = self.layout.stride();
        let mut records = Vec::with_capacity(BATCH * stride);
        for (t, c) in cmps.iter().zip(&self.exec.scratch.cmps) {
            let (CmpType::F32 | CmpType::F64, Some((a, b))) = (t, c) else { continue };
            let (a, b) = (*a as f32, *b as f32);
            if a == b || !a.is_finite() || !b.is_finite() {
                continue;
            }
            for k in HEADER_WORDS..stride {
                let to = if base[k] == a {
                    b
                } else if base[k] == b {
                    a
                } else {
                    continue;
                };
                for v in [to, to.next_up(), to.next_down()] {
                    if records.len() < BATCH * stride && self.in_domain(k, v) {
                        records.extend_from_slice(&base);
                        let at = records.len() - stride + k;
                        records[at] = v;
                    }
                }
            }
        }
        if !records.is_empty() {
            self.run_fresh(&records);
        }
    }
}
