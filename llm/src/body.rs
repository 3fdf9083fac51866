//! Bounded reading of a model server's answer: the server is trusted no more than the model,
//! so an answer is read chunk by chunk up to [`MAX_ANSWER_BYTES`] and refused beyond it.

use std::time::Duration;

use crate::{transport_error, LlmError};

/// The most bytes read of one answer from a model server (a chat answer is kilobytes).
pub const MAX_ANSWER_BYTES: usize = 16 << 20;

/// Where an answer comes from, for the errors reading it gives.
pub(crate) struct Source<'a> {
    /// The backend's name.
    pub backend: &'a str,
    /// The server's base URL.
    pub url: &'a str,
    /// The model asked, or `-`.
    pub model: &'a str,
    /// The request timeout.
    pub timeout: Duration,
    /// What to do about a transport failure.
    pub hint: &'a str,
}

/// The body of `resp` as text (invalid UTF-8 replaced), at most `max` bytes: a declared or
/// streamed length beyond it is a [`LlmError::BadOutput`] without reading the rest.
pub(crate) async fn read_capped(
    mut resp: reqwest::Response,
    max: usize,
    from: &Source<'_>,
) -> Result<String, LlmError> {
    let too_large = || LlmError::BadOutput {
        backend: from.backend.into(),
        model: from.model.into(),
        detail: format!("the server's answer is larger than {} MiB; refused", max >> 20),
    };
    if resp.content_length().is_some_and(|n| n > max as u64) {
        return Err(too_large());
    }
    let mut buf = Vec::new();
    while let Some(chunk) = resp
        .chunk()
        .await
        .map_err(|e| transport_error(from.backend, from.url, from.model, from.timeout, e, from.hint))?
    {
        if buf.len() + chunk.len() > max {
            return Err(too_large());
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(String::from_utf8_lossy(&buf).into_owned())
}

/// [`read_capped`] parsed as JSON; a body that is not JSON is a [`LlmError::BadOutput`].
pub(crate) async fn read_json(resp: reqwest::Response, from: &Source<'_>) -> Result<serde_json::Value, LlmError> {
    let text = read_capped(resp, MAX_ANSWER_BYTES, from).await?;
    serde_json::from_str(&text).map_err(|e| LlmError::BadOutput {
        backend: from.backend.into(),
        model: from.model.into(),
        detail: format!("response is not JSON ({e})"),
    })
}
