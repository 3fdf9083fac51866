//! OpenAI-compatible servers (vLLM, llama.cpp's server, LM Studio, hosted APIs):
//! `POST /v1/chat/completions` and `GET /v1/models`. The API key comes from the config or
//! `$OPENAI_API_KEY` and is never logged or written to transcripts.

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::body::{read_capped, read_json, Source, MAX_ANSWER_BYTES};
use super::{transport_error, LlmError, Request, Response};

/// An OpenAI-compatible server.
#[derive(Clone)]
pub struct OpenAi {
    url: String,
    http: reqwest::Client,
    timeout: Duration,
    api_key: Option<String>,
}

impl std::fmt::Debug for OpenAi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The key stays out of debug output.
        f.debug_struct("OpenAi")
            .field("url", &self.url)
            .field("api_key", &self.api_key.as_ref().map(|_| "<set>"))
            .finish()
    }
}

impl OpenAi {
    /// The base URL (without `/v1`).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// A client for `url` (e.g. `http://127.0.0.1:8080`; `/v1` is appended). `api_key`
    /// defaults to `$OPENAI_API_KEY`.
    pub fn new(url: &str, api_key: Option<String>, timeout: Duration) -> Result<Self, LlmError> {
        let http = reqwest::Client::builder()
            .timeout(timeout)
            .build()
            .map_err(|e| LlmError::Config { detail: format!("HTTP client: {e}") })?;
        let api_key = api_key.or_else(|| std::env::var("OPENAI_API_KEY").ok()).filter(|k| !k.is_empty());
        let url = url.trim_end_matches('/').trim_end_matches("/v1").to_string();
        Ok(OpenAi { url, http, timeout, api_key })
    }

    fn authorized(&self, b: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.api_key {
            Some(k) => b.bearer_auth(k),
            None => b,
        }
    }

    /// One chat completion.
    pub async fn complete(&self, req: &Request) -> Result<Response, LlmError> {
        let mut body = json!({
            "model": req.model,
            "messages": req.messages,
            "temperature": req.temperature,
            "max_tokens": req.max_tokens,
            "stream": false,
        });
        if let Some(seed) = req.seed {
            body["seed"] = json!(seed);
        }
        if !req.stop.is_empty() {
            body["stop"] = json!(req.stop);
        }
        if let Some(schema) = &req.json_schema {
            body["response_format"] =
                json!({ "type": "json_schema", "json_schema": { "name": "answer", "schema": schema } });
        }
        if let Some(g) = &req.grammar {
            // llama.cpp's server accepts a GBNF grammar; other servers ignore the field.
            body["grammar"] = json!(g);
        }
        let hint = String::new();
        let t0 = Instant::now();
        let resp = self
            .authorized(self.http.post(format!("{}/v1/chat/completions", self.url)))
            .json(&body)
            .send()
            .await
            .map_err(|e| transport_error("openai", &self.url, &req.model, self.timeout, e, &hint))?;
        let status = resp.status().as_u16();
        let from = Source { backend: "openai", url: &self.url, model: &req.model, timeout: self.timeout, hint: &hint };
        let text = read_capped(resp, MAX_ANSWER_BYTES, &from).await?;
        let err_code =
            serde_json::from_str::<Value>(&text).ok().and_then(|v| v["error"]["code"].as_str().map(str::to_string));
        if status == 404 || err_code.as_deref() == Some("model_not_found") {
            return Err(LlmError::ModelNotFound {
                backend: "openai".into(),
                model: req.model.clone(),
                url: self.url.clone(),
                hint: "check the model name against `GET /v1/models` on that server".into(),
            });
        }
        if status >= 400 {
            let body = if status == 401 {
                "unauthorized: set OPENAI_API_KEY or llm.api_key".to_string()
            } else {
                text.chars().take(300).collect()
            };
            return Err(LlmError::Http {
                backend: "openai".into(),
                model: req.model.clone(),
                url: self.url.clone(),
                status,
                body,
            });
        }
        let bad = |detail: String| LlmError::BadOutput { backend: "openai".into(), model: req.model.clone(), detail };
        let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("response is not JSON ({e})")))?;
        let choice = &v["choices"][0];
        let content = choice["message"]["content"]
            .as_str()
            .ok_or_else(|| bad("response has no choices[0].message.content".into()))?;
        let text = match choice["finish_reason"].as_str() {
            Some("length") => crate::truncated::keep_whole(content, req, "openai", &req.model)?,
            _ => content.to_string(),
        };
        Ok(Response {
            text,
            prompt_tokens: v["usage"]["prompt_tokens"].as_u64().unwrap_or(0) as u32,
            completion_tokens: v["usage"]["completion_tokens"].as_u64().unwrap_or(0) as u32,
            latency_ms: t0.elapsed().as_secs_f64() * 1e3,
            backend: "openai".into(),
            model: v["model"].as_str().unwrap_or(&req.model).to_string(),
        })
    }

    /// Model ids the server lists (`/v1/models`).
    pub async fn list_models(&self) -> Result<Vec<String>, LlmError> {
        let resp = self
            .authorized(self.http.get(format!("{}/v1/models", self.url)))
            .send()
            .await
            .map_err(|e| transport_error("openai", &self.url, "-", self.timeout, e, ""))?;
        let from = Source { backend: "openai", url: &self.url, model: "-", timeout: self.timeout, hint: "" };
        let v = read_json(resp, &from).await?;
        Ok(v["data"].as_array().into_iter().flatten().filter_map(|m| m["id"].as_str().map(str::to_string)).collect())
    }
}
