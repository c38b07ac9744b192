//! Bearer-token authentication of the learner's RPCs.
//!
//! A learner given a token refuses every call of its `Learner` service (and of server
//! reflection) that does not carry `authorization: Bearer <token>`, with UNAUTHENTICATED, and
//! counts the refusals; the gRPC health service stays open, so probes need no secret. The
//! clients (actors, `dpail status`, the evaluation reporter) attach the same token. The token
//! comes from a file (`--token-file`) or from the `DPAIL_TOKEN` environment variable.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use subtle::ConstantTimeEq;
use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The environment variable a token is read from when no file is given.
pub const TOKEN_ENV: &str = "DPAIL_TOKEN";

/// Why a token could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    #[error("reading the token file {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Empty after trimming the surrounding whitespace (a newline at the end is fine).
    #[error("the token from {from} is empty")]
    Empty { from: String },
    /// A header value holds visible ASCII only.
    #[error("the token from {from} has characters other than visible ASCII (33–126)")]
    NotVisibleAscii { from: String },
}

/// A shared secret. Its `Debug` does not print it.
#[derive(Clone)]
pub struct Token(Arc<str>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(…)")
    }
}

impl Token {
    /// A token from its text (surrounding whitespace trimmed); `from` names where it came from
    /// in errors.
    pub fn new(text: &str, from: &str) -> Result<Self, TokenError> {
        let t = text.trim();
        if t.is_empty() {
            return Err(TokenError::Empty { from: from.into() });
        }
        if !t.bytes().all(|b| (33..=126).contains(&b)) {
            return Err(TokenError::NotVisibleAscii { from: from.into() });
        }
        Ok(Self(t.into()))
    }

    pub fn from_file(path: &Path) -> Result<Self, TokenError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::new(&text, &path.display().to_string())
    }

    /// The token of `file` if given, else of `DPAIL_TOKEN` if set, else none.
    pub fn resolve(file: Option<&Path>) -> Result<Option<Self>, TokenError> {
        if let Some(p) = file {
            return Self::from_file(p).map(Some);
        }
        match std::env::var(TOKEN_ENV) {
            Ok(v) => Self::new(&v, TOKEN_ENV).map(Some),
            Err(_) => Ok(None),
        }
    }

    /// Whether `presented` (an `authorization` header's bytes) is `Bearer <this token>`, in
    /// time that does not depend on where the two differ.
    fn admits(&self, presented: &[u8]) -> bool {
        let want = format!("Bearer {}", self.0);
        bool::from(presented.ct_eq(want.as_bytes()))
    }
}

/// The server's interceptor: without a token it lets everything through; with one it refuses
/// a call without the right `authorization` header and counts it.
#[derive(Clone, Debug, Default)]
pub struct RequireToken {
    token: Option<Token>,
    refused: Arc<AtomicU64>,
}

impl RequireToken {
    pub fn new(token: Option<Token>) -> Self {
        Self::counting_into(token, Arc::default())
    }

    /// The same, counting refusals into `refused` (a counter its owner reports, e.g. the
    /// learner's status).
    pub fn counting_into(token: Option<Token>, refused: Arc<AtomicU64>) -> Self {
        Self { token, refused }
    }

    /// Calls refused so far (shared by every clone).
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }
}

impl Interceptor for RequireToken {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(req);
        };
        let presented = req.metadata().get("authorization").map(|v| v.as_bytes());
        if presented.is_some_and(|p| token.admits(p)) {
            return Ok(req);
        }
        self.refused.fetch_add(1, Ordering::Relaxed);
        Err(Status::unauthenticated(if presented.is_none() {
            "this learner needs a bearer token (--token-file or DPAIL_TOKEN)"
        } else {
            "wrong bearer token"
        }))
    }
}

/// The clients' interceptor: attaches the token, if any, to every call.
#[derive(Clone, Debug, Default)]
pub struct AttachToken {
    header: Option<MetadataValue<tonic::metadata::Ascii>>,
}

impl AttachToken {
    pub fn new(token: Option<&Token>) -> Self {
        Self {
            header: token.map(|t| {
                format!("Bearer {}", t.0)
                    .parse()
                    .expect("a token is visible ASCII, a valid header value")
            }),
        }
    }
}

impl Interceptor for AttachToken {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.header {
            req.metadata_mut().insert("authorization", h.clone());
        }
        Ok(req)
    }
}

/// A learner client that attaches `token` to every call.
pub type LearnerClient = dpail_proto::learner_client::LearnerClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, AttachToken>,
>;

pub fn learner_client(channel: tonic::transport::Channel, token: Option<&Token>) -> LearnerClient {
    dpail_proto::learner_client::LearnerClient::with_interceptor(channel, AttachToken::new(token))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call(i: &mut RequireToken, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut req = Request::new(());
        if let Some(h) = header {
            req.metadata_mut()
                .insert("authorization", h.parse().unwrap());
        }
        i.call(req).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn the_right_bearer_token_passes_and_every_other_call_is_refused_and_counted() {
        let token = Token::new("s3cret-token\n", "test").unwrap();
        let mut i = RequireToken::new(Some(token.clone()));
        assert_eq!(call(&mut i, Some("Bearer s3cret-token")), Ok(()));
        let bad = tonic::Code::Unauthenticated;
        assert_eq!(call(&mut i, None), Err(bad));
        assert_eq!(call(&mut i, Some("Bearer s3cret-tokem")), Err(bad));
        assert_eq!(call(&mut i, Some("Bearer s3cret")), Err(bad));
        assert_eq!(call(&mut i, Some("s3cret-token")), Err(bad));
        assert_eq!(i.clone().refused(), 4);
        // The client's interceptor makes the header the server admits.
        let mut req = Request::new(());
        req = AttachToken::new(Some(&token)).call(req).unwrap();
        assert_eq!(i.call(req).map(|_| ()).map_err(|s| s.code()), Ok(()));
        assert_eq!(i.refused(), 4);
        // No token configured: no check.
        assert_eq!(call(&mut RequireToken::new(None), None), Ok(()));
    }

    #[test]
    fn tokens_are_checked_when_read() {
        assert!(matches!(
            Token::new("  \n", "x"),
            Err(TokenError::Empty { .. })
        ));
        assert!(matches!(
            Token::new("two words", "x"),
            Err(TokenError::NotVisibleAscii { .. })
        ));
        let missing = Path::new("/nonexistent/dpail-token");
        let e = Token::from_file(missing).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/dpail-token"), "{e}");
        assert_eq!(format!("{:?}", Token::new("abc", "x").unwrap()), "Token(…)");
    }
}
