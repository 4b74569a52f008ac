//! Bearer tokens per role, loaded from a file or the environment, checked in
//! constant time.

use crate::SecurityError;
use serde::Deserialize;
use std::path::Path;
use subtle::ConstantTimeEq;

/// Who a caller is, by the token it presented.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// Campaigns, models and datasets, rig listings: the people running tuning.
    Operator,
    /// The worker session only.
    Worker,
    /// The rig session only.
    Rig,
}

impl Role {
    pub const ALL: [Role; 3] = [Role::Operator, Role::Worker, Role::Rig];

    pub fn as_str(self) -> &'static str {
        match self {
            Role::Operator => "operator",
            Role::Worker => "worker",
            Role::Rig => "rig",
        }
    }

    /// The coordinator's environment variable holding this role's token.
    pub fn env_var(self) -> &'static str {
        match self {
            Role::Operator => "TWINTUNE_OPERATOR_TOKEN",
            Role::Worker => "TWINTUNE_WORKER_TOKEN",
            Role::Rig => "TWINTUNE_RIG_TOKEN",
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Shortest token accepted: 16 characters, so a guessable word is refused.
pub const MIN_TOKEN_LEN: usize = 16;

/// The tokens file: `operator = "..."`, `worker = "..."`, `rig = "..."`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensFile {
    operator: Option<String>,
    worker: Option<String>,
    rig: Option<String>,
}

/// A token, never printed.
#[derive(Clone)]
pub struct Secret(Vec<u8>);

impl Secret {
    pub fn expose(&self) -> &[u8] {
        &self.0
    }
}

impl From<&str> for Secret {
    fn from(s: &str) -> Secret {
        Secret(s.as_bytes().to_vec())
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// The coordinator's tokens, one per role. A role without a token cannot be
/// used; no token at all means authentication is off.
#[derive(Clone, Debug, Default)]
pub struct Tokens {
    tokens: Vec<(Role, Secret)>,
}

impl Tokens {
    /// No authentication: every caller is let in.
    pub fn none() -> Tokens {
        Tokens::default()
    }

    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// The roles that have a token.
    pub fn roles(&self) -> Vec<Role> {
        self.tokens.iter().map(|(r, _)| *r).collect()
    }

    /// Builds from explicit values, checking each one.
    pub fn from_pairs<'a>(
        pairs: impl IntoIterator<Item = (Role, &'a str, &'a str)>,
    ) -> Result<Tokens, SecurityError> {
        let mut tokens: Vec<(Role, Secret, String)> = Vec::new();
        for (role, value, origin) in pairs {
            check_token(value, &format!("{role} token ({origin})"))?;
            if let Some((_, _, first)) = tokens.iter().find(|(r, _, _)| *r == role) {
                return Err(SecurityError::Token {
                    origin: origin.to_string(),
                    message: format!(
                        "the {role} token is also set in {first}; set it in one place"
                    ),
                });
            }
            if let Some((other, _, o)) = tokens
                .iter()
                .find(|(_, s, _)| s.expose() == value.as_bytes())
            {
                return Err(SecurityError::Token {
                    origin: origin.to_string(),
                    message: format!(
                        "the {role} token equals the {other} token ({o}); each role needs its own"
                    ),
                });
            }
            tokens.push((role, Secret(value.as_bytes().to_vec()), origin.to_string()));
        }
        Ok(Tokens {
            tokens: tokens.into_iter().map(|(r, s, _)| (r, s)).collect(),
        })
    }

    /// Reads `file` (when given) and the `TWINTUNE_*_TOKEN` variables through
    /// `env`; a role set in both is refused rather than silently picking one.
    pub fn load(
        file: Option<&Path>,
        env: impl Fn(&str) -> Option<String>,
    ) -> Result<Tokens, SecurityError> {
        let mut pairs: Vec<(Role, String, String)> = Vec::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|e| SecurityError::Read {
                path: path.display().to_string(),
                source: e,
            })?;
            let parsed: TokensFile = toml::from_str(&text).map_err(|e| SecurityError::Token {
                origin: path.display().to_string(),
                message: e.message().to_string(),
            })?;
            let origin = path.display().to_string();
            for (role, v) in [
                (Role::Operator, parsed.operator),
                (Role::Worker, parsed.worker),
                (Role::Rig, parsed.rig),
            ] {
                if let Some(v) = v {
                    pairs.push((role, v, format!("{origin}: {role}")));
                }
            }
        }
        for role in Role::ALL {
            if let Some(v) = env(role.env_var()).filter(|v| !v.is_empty()) {
                pairs.push((role, v, role.env_var().to_string()));
            }
        }
        Tokens::from_pairs(pairs.iter().map(|(r, v, o)| (*r, v.as_str(), o.as_str())))
    }

    /// The role `presented` belongs to. Every configured token is compared in
    /// full, in constant time, so timing tells nothing about how close a
    /// guess was or which role it nearly matched.
    pub fn role_of(&self, presented: &[u8]) -> Option<Role> {
        use sha2::{Digest, Sha256};
        // Fixed-length digests: a slice comparison returns early on a length
        // mismatch, which would tell a guesser the token's length.
        let presented = Sha256::digest(presented);
        let mut found = None;
        for (role, secret) in &self.tokens {
            let expected = Sha256::digest(secret.expose());
            if bool::from(expected.as_slice().ct_eq(presented.as_slice())) {
                found = Some(*role);
            }
        }
        found
    }
}

/// Token characters: visible ASCII, so it travels in an HTTP header as is.
fn check_token(value: &str, origin: &str) -> Result<(), SecurityError> {
    let bad = |message: String| {
        Err(SecurityError::Token {
            origin: origin.to_string(),
            message,
        })
    };
    if value.len() < MIN_TOKEN_LEN {
        return bad(format!(
            "is {} characters; use at least {MIN_TOKEN_LEN} (e.g. `openssl rand -hex 32`)",
            value.len()
        ));
    }
    if let Some(c) = value.chars().find(|c| !c.is_ascii_graphic()) {
        return bad(format!(
            "holds {c:?}; use visible ASCII only (no spaces or newlines)"
        ));
    }
    Ok(())
}

/// A client's token: the file named by `--token-file` (trimmed), else
/// `TWINTUNE_TOKEN`, else none.
pub fn client_token(
    file: Option<&Path>,
    env: impl Fn(&str) -> Option<String>,
) -> Result<Option<Secret>, SecurityError> {
    let (value, origin) = match file {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| SecurityError::Read {
                path: path.display().to_string(),
                source: e,
            })?;
            (text.trim().to_string(), path.display().to_string())
        }
        None => match env("TWINTUNE_TOKEN").filter(|v| !v.is_empty()) {
            Some(v) => (v, "TWINTUNE_TOKEN".to_string()),
            None => return Ok(None),
        },
    };
    check_token(&value, &format!("token ({origin})"))?;
    Ok(Some(Secret(value.into_bytes())))
}

#[cfg(test)]
mod tests {
    use super::*;

    const OP: &str = "operator-0123456789abcdef";
    const WK: &str = "worker-0123456789abcdef";

    fn env_of(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let vars: Vec<(String, String)> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| vars.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone())
    }

    #[test]
    fn each_token_maps_to_its_role_and_nothing_else_does() {
        let t = Tokens::load(
            None,
            env_of(&[
                ("TWINTUNE_OPERATOR_TOKEN", OP),
                ("TWINTUNE_WORKER_TOKEN", WK),
            ]),
        )
        .unwrap();
        assert_eq!(t.role_of(OP.as_bytes()), Some(Role::Operator));
        assert_eq!(t.role_of(WK.as_bytes()), Some(Role::Worker));
        assert_eq!(t.role_of(b"operator-0123456789abcdeX"), None);
        assert_eq!(t.role_of(b"operator-0123456789abcde"), None);
        assert_eq!(t.role_of(b""), None);
        assert_eq!(t.roles(), vec![Role::Operator, Role::Worker]);
    }

    #[test]
    fn file_and_environment_combine_but_may_not_both_set_a_role() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("tokens.toml");
        std::fs::write(&f, format!("operator = \"{OP}\"\n")).unwrap();
        let t = Tokens::load(Some(&f), env_of(&[("TWINTUNE_WORKER_TOKEN", WK)])).unwrap();
        assert_eq!(t.roles(), vec![Role::Operator, Role::Worker]);
        let e = Tokens::load(Some(&f), env_of(&[("TWINTUNE_OPERATOR_TOKEN", WK)]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("TWINTUNE_OPERATOR_TOKEN") && e.contains("tokens.toml"),
            "{e}"
        );
    }

    #[test]
    fn short_shared_or_unprintable_tokens_and_unknown_roles_are_refused() {
        let e = Tokens::load(None, env_of(&[("TWINTUNE_RIG_TOKEN", "short")]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("TWINTUNE_RIG_TOKEN") && e.contains("at least 16"),
            "{e}"
        );
        let e = Tokens::load(
            None,
            env_of(&[("TWINTUNE_OPERATOR_TOKEN", OP), ("TWINTUNE_RIG_TOKEN", OP)]),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("equals the operator token"), "{e}");
        let e = Tokens::load(
            None,
            env_of(&[("TWINTUNE_WORKER_TOKEN", "0123456789abcdef ghi")]),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("visible ASCII"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("t.toml");
        std::fs::write(&f, format!("admin = \"{OP}\"\n")).unwrap();
        let e = Tokens::load(Some(&f), env_of(&[])).unwrap_err().to_string();
        assert!(e.contains("t.toml") && e.contains("admin"), "{e}");
    }

    #[test]
    fn client_token_prefers_the_file_and_trims_its_newline() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("token");
        std::fs::write(&f, format!("{WK}\n")).unwrap();
        let from_file = client_token(Some(&f), env_of(&[("TWINTUNE_TOKEN", OP)]))
            .unwrap()
            .unwrap();
        assert_eq!(from_file.expose(), WK.as_bytes());
        let from_env = client_token(None, env_of(&[("TWINTUNE_TOKEN", OP)]))
            .unwrap()
            .unwrap();
        assert_eq!(from_env.expose(), OP.as_bytes());
        assert!(client_token(None, env_of(&[])).unwrap().is_none());
        assert!(format!("{from_env:?}").contains("***"));
        assert!(!format!("{from_env:?}").contains("operator-"));
    }
}
