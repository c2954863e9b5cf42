//! Bearer tokens: the admin routes' (`--admin-token-file`) and, optionally, the
//! relocalization API's (`--api-token-file`). TLS stays at the ingress; a token says
//! who may call, not who may listen.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("{}: cannot read the token: {message}", .path.display())]
    Unreadable { path: PathBuf, message: String },
    #[error("{}: the token file is empty", .path.display())]
    Empty { path: PathBuf },
}

/// Why a request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("this route needs `Authorization: Bearer <token>`")]
    Missing,
    #[error("the bearer token is not this route's")]
    Wrong,
}

#[derive(Clone)]
pub struct BearerToken(String);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never in a log.
        f.write_str("BearerToken(..)")
    }
}

impl BearerToken {
    /// The file's content, trimmed; an empty or unreadable file is an error, not "no token".
    pub fn read(path: &Path) -> Result<BearerToken, TokenFileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TokenFileError::Unreadable { path: path.to_path_buf(), message: e.to_string() })?;
        let token = text.trim();
        if token.is_empty() {
            return Err(TokenFileError::Empty { path: path.to_path_buf() });
        }
        Ok(BearerToken(token.to_string()))
    }

    /// Checks an `Authorization` header value.
    pub fn check(&self, authorization: Option<&str>) -> Result<(), AuthError> {
        let given = authorization
            .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
            .map(str::trim)
            .ok_or(AuthError::Missing)?;
        if constant_time_eq(given.as_bytes(), self.0.as_bytes()) {
            Ok(())
        } else {
            Err(AuthError::Wrong)
        }
    }
}

/// Compares without an early exit, so the time taken says nothing of the token.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_token_passes() {
        let token = BearerToken("s3cret".into());
        assert_eq!(token.check(Some("Bearer s3cret")), Ok(()));
        assert_eq!(token.check(Some("Bearer s3cret ")), Ok(()));
        assert_eq!(token.check(Some("Bearer s3cre")), Err(AuthError::Wrong));
        assert_eq!(token.check(Some("Bearer s3crets")), Err(AuthError::Wrong));
        assert_eq!(token.check(Some("Basic s3cret")), Err(AuthError::Missing));
        assert_eq!(token.check(None), Err(AuthError::Missing));
        assert_eq!(format!("{token:?}"), "BearerToken(..)");
    }
}
