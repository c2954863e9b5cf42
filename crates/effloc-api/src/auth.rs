//! Bearer tokens: the admin routes' (`--admin-token-file`) and, optionally, the
//! relocalization API's (`--api-token-file`). TLS stays at the ingress; a token says
//! who may call, not who may listen.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// Shorter tokens are refused at start-up: 16 random characters are out of reach of
/// guessing over the network; fewer may be a placeholder left in a Secret.
pub(crate) const MIN_TOKEN_CHARS: usize = 16;

/// Why a token file cannot be used: the server refuses to start, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    /// The file cannot be read.
    #[error("{}: cannot read the token: {message}", .path.display())]
    Unreadable {
        /// The token file.
        path: PathBuf,
        /// The system's words.
        message: String,
    },
    /// Nothing but whitespace in it.
    #[error("{}: the token file is empty", .path.display())]
    Empty {
        /// The token file.
        path: PathBuf,
    },
    /// Shorter than `MIN_TOKEN_CHARS` (16): guessable.
    #[error("{}: the token is {chars} characters; use at least {MIN_TOKEN_CHARS} (e.g. `openssl rand -hex 32`)", .path.display())]
    TooShort {
        /// The token file.
        path: PathBuf,
        /// The token's length.
        chars: usize,
    },
    /// Whitespace inside the token (two tokens in one file, most likely).
    #[error("{}: the token contains whitespace (two tokens in one file?); a token is one word", .path.display())]
    Whitespace {
        /// The token file.
        path: PathBuf,
    },
}

/// Why a request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// No `Authorization: Bearer` header.
    #[error("this route needs `Authorization: Bearer <token>`")]
    Missing,
    /// A bearer token, not the route's.
    #[error("the bearer token is not this route's")]
    Wrong,
}

/// A token, kept as its SHA-256: comparing digests takes the same time whatever the
/// given token's length or content, so timing tells a caller nothing of the token.
#[derive(Clone)]
pub struct BearerToken([u8; 32]);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never in a log.
        f.write_str("BearerToken(..)")
    }
}

impl BearerToken {
    /// The file's content, trimmed; an empty, unreadable, short or multi-word file is
    /// an error, not "no token".
    pub fn read(path: &Path) -> Result<BearerToken, TokenFileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TokenFileError::Unreadable { path: path.to_path_buf(), message: e.to_string() })?;
        BearerToken::parse(text.trim()).map_err(|problem| problem.at(path))
    }

    fn parse(token: &str) -> Result<BearerToken, TokenProblem> {
        if token.is_empty() {
            return Err(TokenProblem::Empty);
        }
        if token.chars().any(char::is_whitespace) {
            return Err(TokenProblem::Whitespace);
        }
        let chars = token.chars().count();
        if chars < MIN_TOKEN_CHARS {
            return Err(TokenProblem::TooShort(chars));
        }
        Ok(BearerToken(Sha256::digest(token.as_bytes()).into()))
    }

    /// Checks an `Authorization` header value.
    pub fn check(&self, authorization: Option<&str>) -> Result<(), AuthError> {
        let given = authorization
            .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
            .map(str::trim)
            .ok_or(AuthError::Missing)?;
        let given: [u8; 32] = Sha256::digest(given.as_bytes()).into();
        if constant_time_eq(&given, &self.0) {
            Ok(())
        } else {
            Err(AuthError::Wrong)
        }
    }
}

/// What is wrong with a token, before we know which file it came from.
enum TokenProblem {
    Empty,
    Whitespace,
    TooShort(usize),
}

impl TokenProblem {
    fn at(self, path: &Path) -> TokenFileError {
        let path = path.to_path_buf();
        match self {
            TokenProblem::Empty => TokenFileError::Empty { path },
            TokenProblem::Whitespace => TokenFileError::Whitespace { path },
            TokenProblem::TooShort(chars) => TokenFileError::TooShort { path, chars },
        }
    }
}

/// Compares two digests without an early exit.
fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_token_passes() {
        let Ok(token) = BearerToken::parse("s3cret-s3cret-s3cret") else { panic!("a good token refused") };
        assert_eq!(token.check(Some("Bearer s3cret-s3cret-s3cret")), Ok(()));
        assert_eq!(token.check(Some("Bearer s3cret-s3cret-s3cret ")), Ok(()));
        assert_eq!(token.check(Some("Bearer s3cret-s3cret-s3cre")), Err(AuthError::Wrong));
        assert_eq!(token.check(Some("Bearer s3cret-s3cret-s3crets")), Err(AuthError::Wrong));
        assert_eq!(token.check(Some("Bearer ")), Err(AuthError::Wrong));
        assert_eq!(token.check(Some("Basic s3cret-s3cret-s3cret")), Err(AuthError::Missing));
        assert_eq!(token.check(None), Err(AuthError::Missing));
        assert_eq!(format!("{token:?}"), "BearerToken(..)");
    }

    #[test]
    fn short_multi_word_and_empty_tokens_are_refused() {
        assert!(matches!(BearerToken::parse(""), Err(TokenProblem::Empty)));
        assert!(matches!(BearerToken::parse("s3cret"), Err(TokenProblem::TooShort(6))));
        assert!(matches!(BearerToken::parse("0123456789abcde"), Err(TokenProblem::TooShort(15))));
        assert!(BearerToken::parse("0123456789abcdef").is_ok());
        assert!(matches!(BearerToken::parse("first-token-0123 second-token-456"), Err(TokenProblem::Whitespace)));
        let error = TokenProblem::TooShort(6).at(Path::new("/run/secrets/api"));
        assert_eq!(
            error.to_string(),
            "/run/secrets/api: the token is 6 characters; use at least 16 (e.g. `openssl rand -hex 32`)"
        );
    }
}
