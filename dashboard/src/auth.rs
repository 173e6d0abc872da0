//! Tokens: where a request carries one, and how to compare it.
//!
//! A request presents its token as `Authorization: Bearer <token>` (scripts,
//! and the page's action buttons) or as the `token` cookie that the login
//! form sets. The cookie holds the token hex-encoded, so any token survives
//! cookie syntax. Invariants: tokens are compared in constant time; a token
//! is never logged, echoed in a response, or put in a URL.

use axum::http::HeaderMap;
use axum::http::header::{AUTHORIZATION, COOKIE, HOST, ORIGIN};
use subtle::ConstantTimeEq;

/// The cookie the login form sets.
pub const COOKIE_NAME: &str = "token";

/// Whether `given` equals `expected`, in time that depends on neither:
/// both are hashed (SHA-256) and the digests compared in constant time, so
/// not even the token's length shows (as the daemons' `Secret` does).
pub fn tokens_match(expected: &str, given: &str) -> bool {
    use sha2::{Digest, Sha256};
    let (a, b) = (
        Sha256::digest(expected.as_bytes()),
        Sha256::digest(given.as_bytes()),
    );
    a.as_slice().ct_eq(b.as_slice()).into()
}

/// The token a request carries: the bearer token if there is one, else the
/// cookie's.
pub fn request_token(headers: &HeaderMap) -> Option<String> {
    bearer(headers).or_else(|| cookie(headers))
}

/// The `Set-Cookie` value that stores `token` for the whole site. It is
/// HttpOnly (scripts cannot read it) and SameSite=Strict (another site's
/// form cannot post with it).
pub fn set_cookie(token: &str) -> String {
    format!(
        "{COOKIE_NAME}={}; Path=/; HttpOnly; SameSite=Strict",
        hex_encode(token.as_bytes())
    )
}

/// Whether a state-changing request may come from where its `Origin` says:
/// no `Origin` (a script, curl) or one whose host is the request's `Host`.
/// With the SameSite=Strict cookie this keeps other sites' pages from
/// posting to the dashboard.
pub fn same_origin(headers: &HeaderMap) -> bool {
    let Some(origin) = headers.get(ORIGIN) else {
        return true;
    };
    let host = headers.get(HOST).and_then(|h| h.to_str().ok());
    let origin_host = origin
        .to_str()
        .ok()
        .and_then(|o| o.split_once("://"))
        .map(|(_, authority)| authority);
    matches!((origin_host, host), (Some(o), Some(h)) if o.eq_ignore_ascii_case(h))
}

fn bearer(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| token.trim().to_string())
        .filter(|t| !t.is_empty())
}

fn cookie(headers: &HeaderMap) -> Option<String> {
    headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == COOKIE_NAME)
        .and_then(|(_, value)| hex_decode(value))
        .and_then(|bytes| String::from_utf8(bytes).ok())
}

fn hex_encode(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn hex_decode(text: &str) -> Option<Vec<u8>> {
    if !text.len().is_multiple_of(2) {
        return None;
    }
    (0..text.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(text.get(i..i + 2)?, 16).ok())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(name: axum::http::HeaderName, value: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(name, HeaderValue::from_str(value).expect("valid header"));
        h
    }

    #[test]
    fn tokens_match_only_when_equal() {
        assert!(tokens_match("s3cret-token", "s3cret-token"));
        assert!(!tokens_match("s3cret-token", "s3cret-tokeN"));
        assert!(!tokens_match("s3cret-token", "s3cret"));
        assert!(!tokens_match("s3cret-token", ""));
    }

    #[test]
    fn only_same_origin_posts_pass() {
        let mut h = headers(HOST, "127.0.0.1:8080");
        assert!(same_origin(&h), "no Origin: a script");
        h.insert(ORIGIN, HeaderValue::from_static("http://127.0.0.1:8080"));
        assert!(same_origin(&h));
        h.insert(ORIGIN, HeaderValue::from_static("http://evil.example"));
        assert!(!same_origin(&h));
        h.insert(ORIGIN, HeaderValue::from_static("null"));
        assert!(!same_origin(&h));
    }

    #[test]
    fn bearer_and_cookie_are_read() {
        let h = headers(AUTHORIZATION, "Bearer abc def");
        assert_eq!(request_token(&h).as_deref(), Some("abc def"));
        let cookie_value = set_cookie("a;b=c d");
        let pair = cookie_value.split(';').next().expect("a pair");
        let h = headers(COOKIE, &format!("other=1; {pair}"));
        assert_eq!(request_token(&h).as_deref(), Some("a;b=c d"));
        assert_eq!(request_token(&headers(COOKIE, "token=zz")), None);
        assert_eq!(request_token(&headers(AUTHORIZATION, "Basic abc")), None);
        assert_eq!(request_token(&HeaderMap::new()), None);
    }
}
