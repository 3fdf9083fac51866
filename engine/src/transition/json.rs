//! Reading an evaluate request's JSON straight into a [`TransitionBatch`]: no intermediate
//! value per transition, every field checked (length, finite in f32, `env_index` bound) with
//! an error naming the transition and the field.

use std::fmt;

use dycot_interface::{EnvDescriptor, TransitionFlags};
use serde::de::{self, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};

use super::TransitionError;
use crate::abi::{Layout, MAX_ENV_INDEX};
use crate::TransitionBatch;

/// An evaluate request: the batch and the optional session name.
pub struct EvalRequest {
    /// The transitions, in the module's record layout.
    pub batch: TransitionBatch,
    /// `"session"`, when given.
    pub session: Option<String>,
}

/// Parses `{"transitions": [...], "session": "..."}` for env `d` into a batch of `layout`.
pub fn parse_request(text: &str, d: &EnvDescriptor, layout: Layout) -> Result<EvalRequest, TransitionError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let req = RequestSeed { d, layout }.deserialize(&mut de).map_err(TransitionError::from_json)?;
    de.end().map_err(TransitionError::from_json)?;
    Ok(req)
}

struct RequestSeed<'a> {
    d: &'a EnvDescriptor,
    layout: Layout,
}

impl<'de> DeserializeSeed<'de> for RequestSeed<'_> {
    type Value = EvalRequest;

    fn deserialize<D: Deserializer<'de>>(self, de: D) -> Result<EvalRequest, D::Error> {
        de.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for RequestSeed<'_> {
    type Value = EvalRequest;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object with `transitions` and optionally `session`")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<EvalRequest, A::Error> {
        let mut batch = None;
        let mut session = None;
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            match key.as_ref() {
                "transitions" if batch.is_none() => {
                    batch = Some(map.next_value_seed(ListSeed { d: self.d, layout: self.layout })?);
                }
                "session" if session.is_none() => session = Some(map.next_value::<String>()?),
                "transitions" | "session" => return Err(de::Error::custom(format!("duplicate field `{key}`"))),
                other => {
                    return Err(de::Error::custom(format!(
                        "unknown field `{other}`, expected `transitions` or `session`"
                    )))
                }
            }
        }
        let batch = batch.ok_or_else(|| de::Error::missing_field("transitions"))?;
        Ok(EvalRequest { batch, session })
    }
}

struct ListSeed<'a> {
    d: &'a EnvDescriptor,
    layout: Layout,
}

impl<'de> DeserializeSeed<'de> for ListSeed<'_> {
    type Value = TransitionBatch;

    fn deserialize<D: Deserializer<'de>>(self, de: D) -> Result<TransitionBatch, D::Error> {
        de.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ListSeed<'_> {
    type Value = TransitionBatch;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of transitions")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<TransitionBatch, A::Error> {
        let mut batch = TransitionBatch::new(self.layout);
        let mut scratch = Scratch::default();
        let mut i = 0;
        while seq.next_element_seed(OneSeed { d: self.d, i, batch: &mut batch, scratch: &mut scratch })?.is_some() {
            i += 1;
        }
        Ok(batch)
    }
}

#[derive(Default)]
struct Scratch {
    obs: Vec<f32>,
    action: Vec<f32>,
    next_obs: Vec<f32>,
    quantities: Vec<f32>,
}

struct OneSeed<'a> {
    d: &'a EnvDescriptor,
    i: usize,
    batch: &'a mut TransitionBatch,
    scratch: &'a mut Scratch,
}

impl<'de> DeserializeSeed<'de> for OneSeed<'_> {
    type Value = ();

    fn deserialize<D: Deserializer<'de>>(self, de: D) -> Result<(), D::Error> {
        de.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for OneSeed<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "transition {}: an object with obs, action and next_obs", self.i)
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let (d, i, s) = (self.d, self.i, self.scratch);
        let mut seen = [false; 8];
        let mut flags = TransitionFlags::default();
        let mut env_index = 0usize;
        let fail = |msg: String| de::Error::custom(format!("transition {i}: {msg}"));
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            let slot = match key.as_ref() {
                "obs" => 0,
                "action" => 1,
                "next_obs" => 2,
                "quantities" => 3,
                "terminated" => 4,
                "truncated" => 5,
                "episode_start" => 6,
                "env_index" => 7,
                other => return Err(fail(format!("unknown field `{other}`"))),
            };
            if std::mem::replace(&mut seen[slot], true) {
                return Err(fail(format!("duplicate field `{key}`")));
            }
            match slot {
                0 => map.next_value_seed(Floats { i, name: "obs", want: d.obs_dim(), out: &mut s.obs })?,
                1 => map.next_value_seed(Floats { i, name: "action", want: d.action_dim(), out: &mut s.action })?,
                2 => map.next_value_seed(Floats { i, name: "next_obs", want: d.obs_dim(), out: &mut s.next_obs })?,
                3 => map.next_value_seed(Floats {
                    i,
                    name: "quantities",
                    want: d.quantity_dim(),
                    out: &mut s.quantities,
                })?,
                4 => flags.terminated = map.next_value()?,
                5 => flags.truncated = map.next_value()?,
                6 => flags.episode_start = map.next_value()?,
                _ => {
                    env_index = map.next_value()?;
                    if env_index > MAX_ENV_INDEX {
                        return Err(fail(format!("env_index {env_index} is above {MAX_ENV_INDEX}")));
                    }
                }
            }
        }
        for (k, name) in ["obs", "action", "next_obs"].iter().enumerate() {
            if !seen[k] {
                return Err(fail(format!("missing field `{name}`")));
            }
        }
        if !seen[3] {
            s.quantities.clear();
            s.quantities.resize(d.quantity_dim(), 0.0);
        }
        super::check_action(d, &s.action).map_err(fail)?;
        self.batch.push(env_index, flags, &s.obs, &s.action, &s.next_obs, &s.quantities);
        Ok(())
    }
}

/// A JSON array of exactly `want` numbers, each finite in f32, into `out`.
struct Floats<'a> {
    i: usize,
    name: &'static str,
    want: usize,
    out: &'a mut Vec<f32>,
}

impl<'de> DeserializeSeed<'de> for Floats<'_> {
    type Value = ();

    fn deserialize<D: Deserializer<'de>>(self, de: D) -> Result<(), D::Error> {
        de.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Floats<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "transition {}: `{}` as an array of {} numbers", self.i, self.name, self.want)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let (i, name, want) = (self.i, self.name, self.want);
        self.out.clear();
        while let Some(v) = seq.next_element::<f64>()? {
            let k = self.out.len();
            if k == want {
                return Err(de::Error::custom(format!("transition {i}: `{name}` has more than {want} values")));
            }
            let x = v as f32;
            if !x.is_finite() {
                return Err(de::Error::custom(format!("transition {i}: {name}[{k}] = {v} is not a finite f32")));
            }
            self.out.push(x);
        }
        if self.out.len() != want {
            return Err(de::Error::custom(format!(
                "transition {i}: `{name}` has {} values; the env has {want}",
                self.out.len()
            )));
        }
        Ok(())
    }
}
