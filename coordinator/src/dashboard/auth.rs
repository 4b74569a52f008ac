//! Who may look and act. With tokens on, every page needs the operator
//! token: typed once into the login form and kept in a cookie (HttpOnly, so
//! no script reads it; SameSite=Strict, so no other site's request carries
//! it; Secure under TLS), or sent as `Authorization: Bearer` by a script.
//! Every POST also needs the page's CSRF value (a digest of a per-process
//! secret and the token, so another site cannot know it) and, when the
//! browser names one, an `Origin` equal to the dashboard's own: with tokens
//! off nothing changes state from another origin either.

use axum::http::{HeaderMap, StatusCode, header};
use axum::response::Response;
use sha2::{Digest, Sha256};
use twintune_security::{Role, Tokens};

use super::pages;
use super::view::Viewer;

const COOKIE: &str = "twintune_token";

pub(super) enum Access {
    Allowed(Viewer),
    /// No token presented.
    NoToken,
    /// A token that is no configured one (or not even well-formed).
    Invalid,
    /// A valid token of a role that may not use the dashboard.
    WrongRole(Role),
}

pub(super) struct Gate {
    tokens: Tokens,
    secure: bool,
    /// Per process: CSRF values from an earlier run stop working.
    key: String,
}

impl Gate {
    pub fn new(tokens: Tokens, secure: bool) -> Gate {
        let key = format!(
            "{}{}",
            uuid::Uuid::new_v4().simple(),
            uuid::Uuid::new_v4().simple()
        );
        Gate {
            tokens,
            secure,
            key,
        }
    }

    pub fn tokens_on(&self) -> bool {
        !self.tokens.is_empty()
    }

    fn csrf_for(&self, token: &[u8]) -> String {
        let mut h = Sha256::new();
        h.update(self.key.as_bytes());
        h.update(b":");
        h.update(token);
        hex::encode(h.finalize())
    }

    pub fn admit(&self, headers: &HeaderMap) -> Access {
        if self.tokens.is_empty() {
            return Access::Allowed(Viewer {
                csrf: self.csrf_for(b""),
                tokens_on: false,
            });
        }
        let token = match presented(headers) {
            Presented::None => return Access::NoToken,
            Presented::Malformed => return Access::Invalid,
            Presented::Token(t) => t,
        };
        match self.tokens.role_of(&token) {
            Some(Role::Operator) => Access::Allowed(Viewer {
                csrf: self.csrf_for(&token),
                tokens_on: true,
            }),
            Some(role) => Access::WrongRole(role),
            None => Access::Invalid,
        }
    }

    pub fn refuse(&self, denied: Access) -> Response {
        match denied {
            Access::Allowed(_) => unreachable!("refuse is called for a denied request"),
            Access::NoToken => pages::login_page(
                StatusCode::UNAUTHORIZED,
                Some("the dashboard needs the operator token".into()),
                true,
            ),
            Access::Invalid => pages::login_page(
                StatusCode::UNAUTHORIZED,
                Some("the token presented is not a valid token of this coordinator".into()),
                true,
            ),
            Access::WrongRole(role) => pages::error_page(
                StatusCode::FORBIDDEN,
                "Forbidden",
                &format!("a {role} token cannot use the dashboard; log in with the operator token"),
            ),
        }
    }

    /// A state-changing request: same origin and the page's CSRF value.
    pub fn check_post(
        &self,
        headers: &HeaderMap,
        viewer: &Viewer,
        csrf: &str,
    ) -> Result<(), Response> {
        if !same_origin(headers) {
            return Err(pages::error_page(
                StatusCode::FORBIDDEN,
                "Forbidden",
                "a request from another site is refused",
            ));
        }
        // Digests of equal length: the comparison tells nothing by its time.
        let a = Sha256::digest(csrf.as_bytes());
        let b = Sha256::digest(viewer.csrf.as_bytes());
        if !bool::from(subtle_eq(&a, &b)) {
            return Err(pages::error_page(
                StatusCode::FORBIDDEN,
                "Forbidden",
                "the form's CSRF value is missing or stale; reload the page and try again",
            ));
        }
        Ok(())
    }

    /// The cookie for a valid operator token, or why not.
    pub fn login(&self, token: &str) -> Result<String, String> {
        if self.tokens.is_empty() {
            return Ok(self.clear_cookie());
        }
        match self.tokens.role_of(token.as_bytes()) {
            Some(Role::Operator) => Ok(format!(
                "{COOKIE}={}; Path=/; HttpOnly; SameSite=Strict{}",
                hex::encode(token.as_bytes()),
                if self.secure { "; Secure" } else { "" }
            )),
            Some(role) => Err(format!(
                "that is the {role} token; the dashboard needs the operator token"
            )),
            None => Err("that is not a valid token of this coordinator".into()),
        }
    }

    pub fn clear_cookie(&self) -> String {
        format!(
            "{COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0{}",
            if self.secure { "; Secure" } else { "" }
        )
    }
}

fn subtle_eq(a: &[u8], b: &[u8]) -> subtle::Choice {
    use subtle::ConstantTimeEq;
    a.ct_eq(b)
}

enum Presented {
    None,
    Malformed,
    Token(Vec<u8>),
}

/// The token of a request: `Authorization: Bearer`, else the cookie.
fn presented(headers: &HeaderMap) -> Presented {
    if let Some(b) = crate::http::bearer(headers) {
        return match b {
            Ok(t) => Presented::Token(t.as_bytes().to_vec()),
            Err(()) => Presented::Malformed,
        };
    }
    for v in headers.get_all(header::COOKIE) {
        let Ok(s) = v.to_str() else {
            return Presented::Malformed;
        };
        for pair in s.split(';') {
            if let Some((name, value)) = pair.trim().split_once('=')
                && name == COOKIE
            {
                if value.is_empty() {
                    continue;
                }
                return match hex::decode(value) {
                    Ok(t) => Presented::Token(t),
                    Err(_) => Presented::Malformed,
                };
            }
        }
    }
    Presented::None
}

/// Whether a request comes from the dashboard's own pages. A browser names
/// the page's origin on every POST (and `Sec-Fetch-Site`); a request
/// naming neither is not from a browser and cannot ride on its cookie.
pub(super) fn same_origin(headers: &HeaderMap) -> bool {
    if let Some(site) = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok())
        && !matches!(site, "same-origin" | "none")
    {
        return false;
    }
    let Some(origin) = headers.get(header::ORIGIN) else {
        return true;
    };
    let Some(host) = headers.get(header::HOST).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let Ok(origin) = origin.to_str() else {
        return false;
    };
    // "null" (a sandboxed frame, a file) is another origin too.
    origin
        .split_once("://")
        .is_some_and(|(scheme, rest)| matches!(scheme, "http" | "https") && rest == host)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(pairs: &[(&'static str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(*k, HeaderValue::from_str(v).unwrap());
        }
        h
    }

    fn gate() -> Gate {
        let tokens = Tokens::from_pairs([
            (Role::Operator, "operator-token-0123456789abcdef", "test"),
            (Role::Worker, "worker-token-0123456789abcdefgh", "test"),
        ])
        .unwrap();
        Gate::new(tokens, false)
    }

    #[test]
    fn the_operator_token_in_the_cookie_or_header_is_admitted_others_are_not() {
        let g = gate();
        let cookie = g.login("operator-token-0123456789abcdef").unwrap();
        assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"));
        let value = cookie.split(';').next().unwrap();
        assert!(matches!(
            g.admit(&headers(&[("cookie", &format!("a=b; {value}"))])),
            Access::Allowed(_)
        ));
        assert!(matches!(
            g.admit(&headers(&[(
                "authorization",
                "Bearer operator-token-0123456789abcdef"
            )])),
            Access::Allowed(_)
        ));
        assert!(matches!(g.admit(&headers(&[])), Access::NoToken));
        assert!(matches!(
            g.admit(&headers(&[("cookie", "twintune_token=zz-not-hex")])),
            Access::Invalid
        ));
        assert!(matches!(
            g.admit(&headers(&[(
                "authorization",
                "Bearer wrong-token-wrong-token"
            )])),
            Access::Invalid
        ));
        assert!(matches!(
            g.admit(&headers(&[(
                "authorization",
                "Bearer worker-token-0123456789abcdefgh"
            )])),
            Access::WrongRole(Role::Worker)
        ));
        assert!(g.login("worker-token-0123456789abcdefgh").is_err());
        assert!(g.login("nope").is_err());
    }

    #[test]
    fn a_post_needs_the_same_origin_and_the_pages_csrf_value() {
        let g = gate();
        let Access::Allowed(v) = g.admit(&headers(&[(
            "authorization",
            "Bearer operator-token-0123456789abcdef",
        )])) else {
            panic!("admitted")
        };
        let same = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://127.0.0.1:8080"),
        ]);
        assert!(g.check_post(&same, &v, &v.csrf).is_ok());
        assert!(g.check_post(&same, &v, "").is_err());
        assert!(g.check_post(&same, &v, "0000").is_err());
        let other = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://evil.example"),
        ]);
        assert!(g.check_post(&other, &v, &v.csrf).is_err());
        let null = headers(&[("host", "127.0.0.1:8080"), ("origin", "null")]);
        assert!(g.check_post(&null, &v, &v.csrf).is_err());
        let cross = headers(&[("host", "127.0.0.1:8080"), ("sec-fetch-site", "cross-site")]);
        assert!(g.check_post(&cross, &v, &v.csrf).is_err());
        // another coordinator process: another secret, another value
        let Access::Allowed(w) = gate().admit(&headers(&[(
            "authorization",
            "Bearer operator-token-0123456789abcdef",
        )])) else {
            panic!("admitted")
        };
        assert_ne!(v.csrf, w.csrf);
    }

    #[test]
    fn with_tokens_off_everyone_may_look_but_not_post_from_another_origin() {
        let g = Gate::new(Tokens::none(), false);
        let Access::Allowed(v) = g.admit(&headers(&[])) else {
            panic!("admitted")
        };
        assert!(!v.tokens_on);
        let other = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "https://evil.example"),
        ]);
        assert!(g.check_post(&other, &v, &v.csrf).is_err());
        let same = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://127.0.0.1:8080"),
        ]);
        assert!(g.check_post(&same, &v, &v.csrf).is_ok());
    }
}
