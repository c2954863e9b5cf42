//! `effloc probe`: one HTTP GET of a probe path, for a container's HEALTHCHECK and
//! docker-compose's healthcheck, so the runtime image needs no curl (one tool fewer
//! for whoever gets a shell in it). Plain HTTP/1.1 over loopback, blocking, bounded
//! by one deadline; exit 0 on a 200, 1 otherwise, with the reason on stderr.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// Why a probe did not pass.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ProbeError {
    /// The argument is not a plain-HTTP URL.
    #[error("`{0}` is not an http://host:port/path URL")]
    BadUrl(String),
    /// No answer: unresolvable, refused, or past the deadline.
    #[error("{url}: {problem}")]
    Failed {
        /// The URL probed.
        url: String,
        /// What went wrong.
        problem: String,
    },
    /// An answer other than 200.
    #[error("{url}: answered `{status_line}`")]
    NotOk {
        /// The URL probed.
        url: String,
        /// The answer's first line.
        status_line: String,
    },
}

/// `http://host:port/path` -> (host:port, path).
fn split_url(url: &str) -> Result<(String, String), ProbeError> {
    let rest = url.strip_prefix("http://").ok_or_else(|| ProbeError::BadUrl(url.to_string()))?;
    let (authority, path) = match rest.find('/') {
        Some(at) => (&rest[..at], &rest[at..]),
        None => (rest, "/"),
    };
    let printable = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_graphic());
    if !printable(authority) || !printable(path) || !authority.contains(':') {
        return Err(ProbeError::BadUrl(url.to_string()));
    }
    Ok((authority.to_string(), path.to_string()))
}

/// GETs `url`; Ok when it answers 200 within `timeout`.
pub fn probe(url: &str, timeout: Duration) -> Result<(), ProbeError> {
    let (authority, path) = split_url(url)?;
    let failed = |problem: String| ProbeError::Failed { url: url.to_string(), problem };
    let deadline = Instant::now() + timeout;
    let left = || deadline.saturating_duration_since(Instant::now()).max(Duration::from_millis(1));
    let addr: SocketAddr = authority
        .to_socket_addrs()
        .map_err(|e| failed(e.to_string()))?
        .next()
        .ok_or_else(|| failed("no address".into()))?;
    let mut stream = TcpStream::connect_timeout(&addr, left()).map_err(|e| failed(e.to_string()))?;
    stream.set_write_timeout(Some(left())).map_err(|e| failed(e.to_string()))?;
    let request = format!("GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).map_err(|e| failed(e.to_string()))?;
    // The status line is all a probe reads: at most a few hundred bytes.
    let mut head = Vec::with_capacity(256);
    let mut chunk = [0u8; 256];
    while !head.contains(&b'\n') && head.len() < 4096 {
        stream.set_read_timeout(Some(left())).map_err(|e| failed(e.to_string()))?;
        match stream.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => head.extend_from_slice(&chunk[..n]),
            Err(e) => return Err(failed(e.to_string())),
        }
    }
    let status_line = String::from_utf8_lossy(&head).lines().next().unwrap_or_default().trim().to_string();
    match status_line.split_whitespace().nth(1) {
        Some("200") => Ok(()),
        _ if status_line.is_empty() => Err(failed("closed without an answer".into())),
        _ => Err(ProbeError::NotOk { url: url.to_string(), status_line }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_split_into_address_and_path() {
        assert_eq!(split_url("http://127.0.0.1:8080/livez"), Ok(("127.0.0.1:8080".into(), "/livez".into())));
        assert_eq!(split_url("http://localhost:9090"), Ok(("localhost:9090".into(), "/".into())));
        for bad in ["https://127.0.0.1:8080/livez", "127.0.0.1:8080/livez", "http://host/livez", "http://a:1/x y"] {
            assert!(matches!(split_url(bad), Err(ProbeError::BadUrl(_))), "{bad}");
        }
    }

    #[test]
    fn a_closed_port_fails_within_the_deadline() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        drop(listener);
        let started = Instant::now();
        let error = probe(&format!("http://{addr}/livez"), Duration::from_millis(500)).unwrap_err();
        assert!(matches!(error, ProbeError::Failed { .. }), "{error}");
        assert!(started.elapsed() < Duration::from_secs(2));
    }

    #[test]
    fn a_silent_server_fails_at_the_deadline_and_a_503_is_not_ok() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let started = Instant::now();
        // Accepted by the kernel's backlog, never answered.
        let error = probe(&format!("http://{addr}/livez"), Duration::from_millis(300)).unwrap_err();
        assert!(matches!(error, ProbeError::Failed { .. }), "{error}");
        assert!(started.elapsed() < Duration::from_secs(2));
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (mut socket, _) = listener.accept().unwrap();
            let mut request = [0u8; 512];
            let _ = socket.read(&mut request);
            socket.write_all(b"HTTP/1.1 503 Service Unavailable\r\ncontent-length: 0\r\n\r\n").unwrap();
        });
        let error = probe(&format!("http://{addr}/readyz"), Duration::from_secs(2)).unwrap_err();
        assert_eq!(error.to_string(), format!("http://{addr}/readyz: answered `HTTP/1.1 503 Service Unavailable`"));
        server.join().unwrap();
    }
}
