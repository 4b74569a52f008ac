//! A real browser for the dashboard tests: Debian's headless Chromium
//! driven over the W3C WebDriver protocol by its chromedriver (both
//! installed by `scripts/test.sh` and `.ci/run`), plus a plain HTTP/1.1
//! client for the requests a browser would not make (another origin, a bad
//! token). The WebDriver calls used are few (session, url, element, click,
//! alert, execute, screenshot), so they are spoken directly over loopback
//! JSON rather than through a client crate and its TLS stack.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::{Value, json};

use crate::{Proc, free_port, wait_until};

/// The element key of the W3C protocol.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// One HTTP response: status, headers (lowercase names) and body.
#[derive(Debug)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: String,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }
}

/// One request over a fresh connection (`Connection: close`).
pub fn http(port: u16, method: &str, path: &str, headers: &[(&str, &str)], body: &str) -> Response {
    let mut s = TcpStream::connect(("127.0.0.1", port)).expect("connecting over loopback");
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).expect("sending the request");
    // Read the head, then exactly the body its headers announce: a server
    // may keep the connection open whatever the request asked.
    let mut raw: Vec<u8> = Vec::new();
    let mut buf = [0u8; 16 * 1024];
    let head_end = loop {
        if let Some(i) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break i;
        }
        let n = s.read(&mut buf).expect("reading the response head");
        assert!(n > 0, "connection closed before a response head: {raw:?}");
        raw.extend_from_slice(&buf[..n]);
    };
    let head = String::from_utf8_lossy(&raw[..head_end]).to_string();
    let mut lines = head.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {head:?}"));
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut rest = raw[head_end + 4..].to_vec();
    let length = headers
        .iter()
        .find(|(k, _)| k == "content-length")
        .and_then(|(_, v)| v.parse::<usize>().ok());
    let chunked = headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v.contains("chunked"));
    let complete = |rest: &[u8]| match (length, chunked) {
        (Some(n), _) => rest.len() >= n,
        (None, true) => rest.windows(5).any(|w| w == b"0\r\n\r\n"),
        (None, false) => false,
    };
    while !complete(&rest) {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => rest.extend_from_slice(&buf[..n]),
            Err(e) => panic!("reading the response body: {e}"),
        }
    }
    let text = String::from_utf8_lossy(&rest).to_string();
    let body = match (length, chunked) {
        (Some(n), _) => text[..n.min(text.len())].to_string(),
        (None, true) => dechunk(&text),
        (None, false) => text,
    };
    Response {
        status,
        headers,
        body,
    }
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 || rest.len() < n {
            break;
        }
        out.push_str(&rest[..n]);
        s = rest[n..].trim_start_matches("\r\n");
    }
    out
}

/// A Chromium session; closed (and its driver stopped) when dropped.
pub struct Browser {
    port: u16,
    session: String,
    _driver: Proc,
}

fn find_program(names: &[&str]) -> String {
    for n in names {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {n}")])
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
        if let Some(p) = found {
            return p;
        }
    }
    panic!(
        "none of {names:?} is installed: the dashboard tests need Debian's chromium and chromium-driver (scripts/test.sh installs them)"
    )
}

impl Browser {
    /// Starts chromedriver on a free port and opens a headless Chromium.
    pub fn start() -> Browser {
        let chromium = find_program(&["chromium", "chromium-browser"]);
        let driver = find_program(&["chromedriver"]);
        let port = free_port();
        let proc = Proc::spawn(
            "chromedriver",
            Command::new(driver).arg(format!("--port={port}")),
        );
        wait_until("chromedriver to answer", Duration::from_secs(30), || {
            TcpStream::connect(("127.0.0.1", port)).is_ok()
                && call(port, "GET", "/status", None)["value"]["ready"] == true
        });
        let caps = json!({
            "capabilities": { "alwaysMatch": {
                "browserName": "chrome",
                "unhandledPromptBehavior": "ignore",
                "goog:chromeOptions": {
                    "binary": chromium,
                    "args": ["--headless=new", "--no-sandbox", "--disable-gpu",
                             "--disable-dev-shm-usage", "--window-size=1280,2000"],
                },
            }}
        });
        let r = call(port, "POST", "/session", Some(caps));
        let session = r["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("chromedriver opened no session: {r}"))
            .to_string();
        Browser {
            port,
            session,
            _driver: proc,
        }
    }

    fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        call(
            self.port,
            method,
            &format!("/session/{}{path}", self.session),
            body,
        )
    }

    pub fn goto(&self, url: &str) {
        let r = self.cmd("POST", "/url", Some(json!({ "url": url })));
        assert!(r["value"].is_null(), "opening {url}: {r}");
    }

    /// Runs `script` (a function body) in the page; its return value.
    pub fn execute(&self, script: &str) -> Value {
        let r = self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({ "script": script, "args": [] })),
        );
        if r["value"].get("error").is_some() {
            panic!("script {script:?} failed: {r}");
        }
        r["value"].clone()
    }

    /// The attribute `name` of the first element matching `css`.
    pub fn attr(&self, css: &str, name: &str) -> Option<String> {
        let script = format!(
            "const e = document.querySelector({}); return e ? e.getAttribute({}) : null;",
            json!(css),
            json!(name)
        );
        self.execute(&script).as_str().map(str::to_string)
    }

    /// The text of the first element matching `css`.
    pub fn text(&self, css: &str) -> Option<String> {
        let script = format!(
            "const e = document.querySelector({}); return e ? e.textContent : null;",
            json!(css)
        );
        self.execute(&script).as_str().map(str::to_string)
    }

    /// Clicks the first element matching `css` as a user would. A live
    /// page may swap the element between finding and clicking it (WebDriver
    /// then answers "stale element reference"): it is found again, as a
    /// user's second click would find the new one.
    pub fn click(&self, css: &str) {
        const TRIES: usize = 5;
        for _ in 0..TRIES {
            let r = self.cmd(
                "POST",
                "/element",
                Some(json!({ "using": "css selector", "value": css })),
            );
            let id = r["value"][ELEMENT]
                .as_str()
                .unwrap_or_else(|| panic!("no element {css}: {r}"))
                .to_string();
            let r = self.cmd("POST", &format!("/element/{id}/click"), Some(json!({})));
            if r["value"]["error"] == "stale element reference" {
                continue;
            }
            assert!(
                r["value"].is_null() || r["value"]["error"] == "unexpected alert open",
                "clicking {css}: {r}"
            );
            return;
        }
        panic!("clicking {css}: the element went stale {TRIES} times in a row");
    }

    /// Accepts an open `confirm()`; false when none is open.
    pub fn accept_dialog(&self) -> bool {
        self.cmd("POST", "/alert/accept", Some(json!({})))["value"].is_null()
    }

    pub fn current_url(&self) -> String {
        self.cmd("GET", "/url", None)["value"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    }

    /// Writes a PNG of the window to `path`.
    pub fn screenshot(&self, path: &Path) {
        use base64::Engine as _;
        let r = self.cmd("GET", "/screenshot", None);
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["value"].as_str().expect("a screenshot"))
            .expect("a base64 screenshot");
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap();
        }
        std::fs::write(path, png).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            call(
                self.port,
                "DELETE",
                &format!("/session/{}", self.session),
                None,
            )
        }));
    }
}

fn call(port: u16, method: &str, path: &str, body: Option<Value>) -> Value {
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let headers: &[(&str, &str)] = if body.is_empty() {
        &[]
    } else {
        &[("Content-Type", "application/json; charset=utf-8")]
    };
    let r = http(port, method, path, headers, &body);
    serde_json::from_str(&r.body)
        .unwrap_or_else(|e| panic!("webdriver {method} {path}: {e} in {:?}", r.body))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunked_bodies_are_joined() {
        assert_eq!(
            dechunk("5\r\nhello\r\n6\r\n world\r\n0\r\n\r\n"),
            "hello world"
        );
    }
}
