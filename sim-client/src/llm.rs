//! Optional LLM phrase merging through an OpenAI-compatible chat endpoint.
//!
//! The paper merges the constructor's phrases into fluent instructions with
//! Qwen3-VL. Here a user can point `--llm-endpoint` at any OpenAI-compatible
//! server (vLLM, llama.cpp's server, Ollama, ...): we POST the phrases to
//! `{endpoint}/chat/completions` and use the reply. Without an endpoint the
//! template text is used.
//!
//! The client is a minimal blocking HTTP/1.1 client on `std::net` (plain
//! `http://` only; such servers normally run on the local network), so the
//! simulator needs no TLS stack. Every failure is reported with the endpoint and
//! the reason; falling back to the template is the caller's explicit choice.

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum LlmError {
    #[error("--llm-endpoint {0:?}: only http://host[:port][/path] URLs are supported")]
    BadUrl(String),
    #[error("LLM endpoint {endpoint}: {message}")]
    Transport { endpoint: String, message: String },
    #[error("LLM endpoint {endpoint} answered HTTP {status}: {body}")]
    Status { endpoint: String, status: u16, body: String },
    #[error("LLM endpoint {endpoint}: unexpected reply ({message}): {body}")]
    Reply { endpoint: String, message: String, body: String },
}

/// A chat-completions client.
#[derive(Debug, Clone)]
pub struct LlmClient {
    host: String,
    port: u16,
    path: String,
    url: String,
    pub model: String,
    pub timeout: Duration,
}

const SYSTEM_PROMPT: &str = "You write navigation instructions for a drone flying through city streets. \
Merge the numbered route phrases into one fluent instruction of one to four sentences. Keep every turn, \
direction, ordinal, street name, landmark and distance exactly as given, in the same order. Do not add \
facts. Reply with the instruction only.";

impl LlmClient {
    /// `endpoint` is the API base (e.g. `http://127.0.0.1:8000/v1`) or the full
    /// `.../chat/completions` URL.
    pub fn new(endpoint: &str, model: &str) -> Result<Self, LlmError> {
        let rest = endpoint.strip_prefix("http://").ok_or_else(|| LlmError::BadUrl(endpoint.to_string()))?;
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], rest[i..].trim_end_matches('/').to_string()),
            None => (rest, String::new()),
        };
        let (host, port) = match authority.rsplit_once(':') {
            Some((h, p)) => (h.to_string(), p.parse::<u16>().map_err(|_| LlmError::BadUrl(endpoint.to_string()))?),
            None => (authority.to_string(), 80),
        };
        if host.is_empty() {
            return Err(LlmError::BadUrl(endpoint.to_string()));
        }
        let path = if path.ends_with("/chat/completions") { path } else { format!("{path}/chat/completions") };
        Ok(LlmClient { url: format!("http://{host}:{port}{path}"), host, port, path, model: model.to_string(), timeout: Duration::from_secs(60) })
    }

    /// Merge phrases into one instruction.
    pub fn merge(&self, phrases: &[String]) -> Result<String, LlmError> {
        let numbered: String = phrases.iter().enumerate().map(|(k, p)| format!("{}. {p}\n", k + 1)).collect();
        let body = serde_json::json!({
            "model": self.model,
            "temperature": 0,
            "messages": [
                {"role": "system", "content": SYSTEM_PROMPT},
                {"role": "user", "content": numbered},
            ],
        })
        .to_string();
        let reply = self.post(&body)?;
        let bad = |message: &str| LlmError::Reply { endpoint: self.url.clone(), message: message.into(), body: truncate(&reply) };
        let v: serde_json::Value = serde_json::from_str(&reply).map_err(|_| bad("not JSON"))?;
        let text = v["choices"][0]["message"]["content"].as_str().ok_or_else(|| bad("no choices[0].message.content"))?;
        let text = text.trim();
        if text.is_empty() {
            return Err(bad("empty content"));
        }
        Ok(text.to_string())
    }

    fn post(&self, body: &str) -> Result<String, LlmError> {
        let transport = |e: &dyn std::fmt::Display| LlmError::Transport { endpoint: self.url.clone(), message: e.to_string() };
        let addr = (self.host.as_str(), self.port)
            .to_socket_addrs()
            .map_err(|e| transport(&e))?
            .next()
            .ok_or_else(|| transport(&"host resolves to no address"))?;
        let mut stream = TcpStream::connect_timeout(&addr, self.timeout).map_err(|e| transport(&e))?;
        stream.set_read_timeout(Some(self.timeout)).map_err(|e| transport(&e))?;
        stream.set_write_timeout(Some(self.timeout)).map_err(|e| transport(&e))?;
        let request = format!(
            "POST {} HTTP/1.1\r\nHost: {}:{}\r\nContent-Type: application/json\r\nAccept: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{}",
            self.path,
            self.host,
            self.port,
            body.len(),
            body
        );
        stream.write_all(request.as_bytes()).map_err(|e| transport(&e))?;
        let mut raw = Vec::new();
        stream.read_to_end(&mut raw).map_err(|e| transport(&e))?;
        let split = raw.windows(4).position(|w| w == b"\r\n\r\n").ok_or_else(|| transport(&"malformed HTTP response"))?;
        let head = String::from_utf8_lossy(&raw[..split]).to_string();
        let mut payload = raw[split + 4..].to_vec();
        let status: u16 = head
            .lines()
            .next()
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| transport(&"malformed HTTP status line"))?;
        if head.lines().any(|l| l.to_ascii_lowercase().starts_with("transfer-encoding:") && l.to_ascii_lowercase().contains("chunked")) {
            payload = dechunk(&payload).ok_or_else(|| transport(&"malformed chunked body"))?;
        }
        let text = String::from_utf8_lossy(&payload).to_string();
        if !(200..300).contains(&status) {
            return Err(LlmError::Status { endpoint: self.url.clone(), status, body: truncate(&text) });
        }
        Ok(text)
    }
}

fn truncate(s: &str) -> String {
    let s = s.trim();
    if s.chars().count() > 300 {
        s.chars().take(300).collect::<String>() + "..."
    } else {
        s.to_string()
    }
}

/// Decode an HTTP/1.1 chunked body.
fn dechunk(mut data: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    loop {
        let line_end = data.windows(2).position(|w| w == b"\r\n")?;
        let size_text = std::str::from_utf8(&data[..line_end]).ok()?;
        let size = usize::from_str_radix(size_text.split(';').next()?.trim(), 16).ok()?;
        data = &data[line_end + 2..];
        if size == 0 {
            return Some(out);
        }
        out.extend_from_slice(data.get(..size)?);
        data = data.get(size + 2..)?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// Serve one request with a canned response; return the request text.
    fn serve_once(response: String) -> (String, std::thread::JoinHandle<String>) {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let h = std::thread::spawn(move || {
            let (mut s, _) = listener.accept().unwrap();
            let mut buf = vec![0u8; 65536];
            let mut req = Vec::new();
            loop {
                let n = s.read(&mut buf).unwrap();
                req.extend_from_slice(&buf[..n]);
                let text = String::from_utf8_lossy(&req).to_string();
                if let Some(i) = text.find("\r\n\r\n") {
                    let len: usize = text
                        .lines()
                        .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-length:").map(|v| v.trim().parse().unwrap()))
                        .unwrap_or(0);
                    if req.len() >= i + 4 + len {
                        break;
                    }
                }
                if n == 0 {
                    break;
                }
            }
            s.write_all(response.as_bytes()).unwrap();
            String::from_utf8_lossy(&req).to_string()
        });
        (format!("http://127.0.0.1:{port}/v1"), h)
    }

    #[test]
    fn merges_through_a_chat_endpoint() {
        let body = r#"{"choices":[{"message":{"role":"assistant","content":" Turn left, then stop. "}}]}"#;
        let chunked = format!("{:x}\r\n{}\r\n0\r\n\r\n", body.len(), body);
        let (url, h) = serve_once(format!("HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n{chunked}"));
        let c = LlmClient::new(&url, "qwen").unwrap();
        let text = c.merge(&["turn left".into(), "stop".into()]).unwrap();
        assert_eq!(text, "Turn left, then stop.");
        let req = h.join().unwrap();
        assert!(req.starts_with("POST /v1/chat/completions HTTP/1.1"));
        assert!(req.contains("1. turn left") && req.contains("\"model\":\"qwen\""));
    }

    #[test]
    fn errors_name_the_endpoint_and_reason() {
        let (url, h) = serve_once("HTTP/1.1 503 Service Unavailable\r\nContent-Length: 8\r\n\r\noverload".into());
        let err = LlmClient::new(&url, "m").unwrap().merge(&["x".into()]).unwrap_err();
        h.join().unwrap();
        let msg = err.to_string();
        assert!(msg.contains("503") && msg.contains("overload") && msg.contains("127.0.0.1"), "{msg}");
        assert!(matches!(LlmClient::new("https://api.example.com/v1", "m"), Err(LlmError::BadUrl(_))));
        // Nothing listens on this port (bound then dropped).
        let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let err = LlmClient::new(&format!("http://127.0.0.1:{port}"), "m").unwrap().merge(&["x".into()]).unwrap_err();
        assert!(matches!(err, LlmError::Transport { .. }), "{err}");
    }
}
