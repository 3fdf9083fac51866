//! Ollama's native API: `POST /api/chat` (non-streaming, `options.temperature`/`seed`/
//! `num_predict`/`stop`, `format` for a JSON schema) and `GET /api/tags`.

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::body::{read_capped, read_json, Source, MAX_ANSWER_BYTES};
use super::{transport_error, LlmError, Request, Response};

/// The default base URL.
pub const DEFAULT_URL: &str = "http://127.0.0.1:11434";

/// An Ollama server.
#[derive(Debug, Clone)]
pub struct Ollama {
    url: String,
    http: reqwest::Client,
    timeout: Duration,
}

impl Ollama {
    /// A client for the server at `url` (no trailing slash needed) with a per-request timeout.
    pub fn new(url: &str, timeout: Duration) -> Result<Self, LlmError> {
        let http = reqwest::Client::builder()
            .timeout(timeout)
            .build()
            .map_err(|e| LlmError::Config { detail: format!("HTTP client: {e}") })?;
        Ok(Ollama { url: url.trim_end_matches('/').to_string(), http, timeout })
    }

    /// The base URL.
    pub fn url(&self) -> &str {
        &self.url
    }

    fn hint(&self) -> String {
        format!(" Start it with `ollama serve` (or point --url at it; this client used {}).", self.url)
    }

    /// One chat completion.
    pub async fn complete(&self, req: &Request) -> Result<Response, LlmError> {
        let mut options = json!({ "temperature": req.temperature, "num_predict": req.max_tokens });
        if let Some(seed) = req.seed {
            options["seed"] = json!(seed);
        }
        if !req.stop.is_empty() {
            options["stop"] = json!(req.stop);
        }
        // Without it Ollama uses its default context (2048–4096 tokens) and silently drops
        // the start of longer prompts.
        if let Some(n) = req.num_ctx {
            options["num_ctx"] = json!(n);
        }
        let mut body = json!({ "model": req.model, "messages": req.messages, "stream": false, "options": options });
        if let Some(schema) = &req.json_schema {
            body["format"] = schema.clone();
        }
        let t0 = Instant::now();
        let endpoint = format!("{}/api/chat", self.url);
        let resp = self
            .http
            .post(&endpoint)
            .json(&body)
            .send()
            .await
            .map_err(|e| transport_error("ollama", &self.url, &req.model, self.timeout, e, &self.hint()))?;
        let status = resp.status().as_u16();
        let hint = self.hint();
        let from = Source { backend: "ollama", url: &self.url, model: &req.model, timeout: self.timeout, hint: &hint };
        let text = read_capped(resp, MAX_ANSWER_BYTES, &from).await?;
        if status == 404 || (status >= 400 && text.contains("not found")) {
            return Err(LlmError::ModelNotFound {
                backend: "ollama".into(),
                model: req.model.clone(),
                url: self.url.clone(),
                hint: format!("run `ollama pull {}`", req.model),
            });
        }
        if status >= 400 {
            return Err(LlmError::Http {
                backend: "ollama".into(),
                model: req.model.clone(),
                url: self.url.clone(),
                status,
                body: text.chars().take(300).collect(),
            });
        }
        let bad = |detail: String| LlmError::BadOutput { backend: "ollama".into(), model: req.model.clone(), detail };
        let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("response is not JSON ({e})")))?;
        let content = v["message"]["content"].as_str().ok_or_else(|| bad("response has no message.content".into()))?;
        if v["done"].as_bool() == Some(false) {
            return Err(bad("the server reported an unfinished answer".into()));
        }
        let text = match v["done_reason"].as_str() {
            Some("length") => crate::truncated::keep_whole(content, req, "ollama", &req.model)?,
            _ => content.to_string(),
        };
        Ok(Response {
            text,
            prompt_tokens: v["prompt_eval_count"].as_u64().unwrap_or(0) as u32,
            completion_tokens: v["eval_count"].as_u64().unwrap_or(0) as u32,
            latency_ms: t0.elapsed().as_secs_f64() * 1e3,
            backend: "ollama".into(),
            model: v["model"].as_str().unwrap_or(&req.model).to_string(),
        })
    }

    /// Names of the models the server has (`/api/tags`).
    pub async fn list_models(&self) -> Result<Vec<String>, LlmError> {
        let resp = self
            .http
            .get(format!("{}/api/tags", self.url))
            .send()
            .await
            .map_err(|e| transport_error("ollama", &self.url, "-", self.timeout, e, &self.hint()))?;
        let hint = self.hint();
        let from = Source { backend: "ollama", url: &self.url, model: "-", timeout: self.timeout, hint: &hint };
        let v = read_json(resp, &from).await?;
        Ok(v["models"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|m| m["name"].as_str().map(str::to_string))
            .collect())
    }
}
