//! Bearer-token authentication: a tower layer in front of every gRPC service.
//!
//! With a token configured, every request must carry `authorization: Bearer <token>`; the only
//! exception is `grpc.health.v1.Health` (load balancers and `grpc_health_probe` must be able to
//! probe without a secret, and health discloses nothing but serving states). Server reflection is
//! *not* exempt: it discloses the API only, but nothing needs it without a token (pass the header
//! to grpcurl with `-H`). A missing or wrong token is answered UNAUTHENTICATED before any handler
//! runs, so an unauthenticated client can neither open a session nor claim an episode id.
//!
//! The comparison is constant-time: both sides are hashed with SHA-256 (so the length of the
//! presented token leaks nothing either) and the digests compared with `subtle`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::task::{Context, Poll};

use futures::future::{Either, Ready};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::codegen::http;

/// The path prefix that needs no token.
pub const EXEMPT_PREFIX: &str = "/grpc.health.v1.Health/";
/// A token shorter than this is refused at start-up: a short shared secret is guessable.
pub const MIN_TOKEN_LEN: usize = 16;
pub const AUTH_FAILURES: &str = "policystop_auth_failures_total";

#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("cannot read the auth token file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("the auth token in {path} is {len} characters long; at least {MIN_TOKEN_LEN} are required")]
    TooShort { path: PathBuf, len: usize },
    #[error("the auth token in {path} must be visible ASCII without spaces (it travels in an HTTP header)")]
    BadCharacters { path: PathBuf },
}

/// Why a request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    Missing,
    Malformed,
    Wrong,
}

impl Refusal {
    fn as_str(self) -> &'static str {
        match self {
            Refusal::Missing => "missing",
            Refusal::Malformed => "malformed",
            Refusal::Wrong => "wrong",
        }
    }

    fn message(self) -> &'static str {
        match self {
            Refusal::Missing => "missing `authorization: Bearer <token>` metadata",
            Refusal::Malformed => "the authorization metadata is not `Bearer <token>`",
            Refusal::Wrong => "invalid bearer token",
        }
    }
}

/// The configured token, kept only as its SHA-256 digest.
#[derive(Clone)]
pub struct AuthToken {
    digest: [u8; 32],
}

impl std::fmt::Debug for AuthToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("AuthToken(<redacted>)")
    }
}

impl AuthToken {
    /// Reads the token from a file: its content with surrounding whitespace trimmed.
    pub fn from_file(path: &Path) -> Result<Self, AuthError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| AuthError::Read { path: path.to_owned(), source })?;
        Self::parse(text.trim(), path)
    }

    fn parse(token: &str, path: &Path) -> Result<Self, AuthError> {
        if !token.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(AuthError::BadCharacters { path: path.to_owned() });
        }
        if token.len() < MIN_TOKEN_LEN {
            return Err(AuthError::TooShort { path: path.to_owned(), len: token.len() });
        }
        Ok(AuthToken { digest: Sha256::digest(token.as_bytes()).into() })
    }

    /// Checks an `authorization` header value (scheme `Bearer`, case-insensitive per RFC 6750).
    pub fn check(&self, header: Option<&[u8]>) -> Result<(), Refusal> {
        let value = header.ok_or(Refusal::Missing)?;
        let (scheme, rest) = value.split_at(value.iter().position(|&b| b == b' ').ok_or(Refusal::Malformed)?);
        if !scheme.eq_ignore_ascii_case(b"bearer") {
            return Err(Refusal::Malformed);
        }
        let presented = rest.trim_ascii();
        if presented.is_empty() {
            return Err(Refusal::Malformed);
        }
        let digest: [u8; 32] = Sha256::digest(presented).into();
        if bool::from(digest.ct_eq(&self.digest)) {
            Ok(())
        } else {
            Err(Refusal::Wrong)
        }
    }
}

/// Refuses requests without the right token (when one is configured).
#[derive(Debug, Clone, Default)]
pub struct AuthLayer {
    token: Option<Arc<AuthToken>>,
}

impl AuthLayer {
    pub fn new(token: Option<AuthToken>) -> Self {
        AuthLayer { token: token.map(Arc::new) }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Auth { inner, token: self.token.clone() }
    }
}

#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    token: Option<Arc<AuthToken>>,
}

impl<S, ReqBody, ResBody> tower::Service<http::Request<ReqBody>> for Auth<S>
where
    S: tower::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    ResBody: Default,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = Either<S::Future, Ready<Result<S::Response, S::Error>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let Some(token) = &self.token else {
            return Either::Left(self.inner.call(request));
        };
        if request.uri().path().starts_with(EXEMPT_PREFIX) {
            return Either::Left(self.inner.call(request));
        }
        let header = request.headers().get(http::header::AUTHORIZATION).map(|v| v.as_bytes());
        match token.check(header) {
            Ok(()) => Either::Left(self.inner.call(request)),
            Err(refusal) => {
                metrics::counter!(AUTH_FAILURES, "reason" => refusal.as_str()).increment(1);
                tracing::debug!(path = request.uri().path(), reason = refusal.as_str(), "request refused: UNAUTHENTICATED");
                Either::Right(futures::future::ready(Ok(tonic::Status::unauthenticated(refusal.message()).into_http())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tower::{Layer, Service, ServiceExt};

    const SECRET: &str = "correct-horse-battery-staple";

    fn token() -> AuthToken {
        AuthToken::parse(SECRET, Path::new("t")).unwrap()
    }

    #[test]
    fn accepts_only_the_right_bearer_token() {
        let t = token();
        assert_eq!(t.check(Some(format!("Bearer {SECRET}").as_bytes())), Ok(()));
        assert_eq!(t.check(Some(format!("bearer  {SECRET} ").as_bytes())), Ok(()), "scheme is case-insensitive");
        assert_eq!(t.check(None), Err(Refusal::Missing));
        assert_eq!(t.check(Some(SECRET.as_bytes())), Err(Refusal::Malformed));
        assert_eq!(t.check(Some(format!("Basic {SECRET}").as_bytes())), Err(Refusal::Malformed));
        assert_eq!(t.check(Some(b"Bearer ")), Err(Refusal::Malformed));
        assert_eq!(t.check(Some(format!("Bearer {SECRET}x").as_bytes())), Err(Refusal::Wrong));
        assert_eq!(t.check(Some(b"Bearer correct-horse-battery-stapl")), Err(Refusal::Wrong));
        assert_eq!(t.check(Some(format!("Bearer {}", SECRET.to_uppercase()).as_bytes())), Err(Refusal::Wrong));
    }

    #[test]
    fn weak_or_unusable_tokens_are_refused_and_never_printed() {
        assert!(matches!(AuthToken::parse("short", Path::new("t")), Err(AuthError::TooShort { len: 5, .. })));
        assert!(matches!(
            AuthToken::parse("has a space in it!!", Path::new("t")),
            Err(AuthError::BadCharacters { .. })
        ));
        assert!(!format!("{:?}", token()).contains(SECRET));
    }

    #[test]
    fn the_token_file_is_trimmed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, format!("{SECRET}\n")).unwrap();
        let t = AuthToken::from_file(&path).unwrap();
        assert_eq!(t.check(Some(format!("Bearer {SECRET}").as_bytes())), Ok(()));
        assert!(matches!(AuthToken::from_file(&dir.path().join("absent")), Err(AuthError::Read { .. })));
    }

    async fn status_of(layer: &AuthLayer, path: &str, header: Option<&str>) -> Option<String> {
        let inner = tower::service_fn(|_req: http::Request<()>| async {
            Ok::<_, std::convert::Infallible>(http::Response::new(String::from("inner")))
        });
        let mut service = layer.layer(inner);
        let mut request = http::Request::builder().uri(format!("http://x{path}"));
        if let Some(h) = header {
            request = request.header("authorization", h);
        }
        let response = service.ready().await.unwrap().call(request.body(()).unwrap()).await.unwrap();
        if response.body() == "inner" {
            return None;
        }
        response.headers().get("grpc-status").map(|v| v.to_str().unwrap().to_owned())
    }

    #[tokio::test]
    async fn layer_refuses_everything_but_health_without_the_token() {
        let layer = AuthLayer::new(Some(token()));
        let unauthenticated = Some(String::from("16"));
        let good = format!("Bearer {SECRET}");
        for path in [
            "/policystop.v1.PolicyStop/StopCheck",
            "/policystop.v1.PolicyStop/ListDetectors",
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            "/no.such.Service/Method",
        ] {
            assert_eq!(status_of(&layer, path, None).await, unauthenticated, "{path}");
            assert_eq!(status_of(&layer, path, Some("Bearer wrong-wrong-wrong-wrong")).await, unauthenticated);
            assert_eq!(status_of(&layer, path, Some(&good)).await, None, "{path}");
        }
        assert_eq!(status_of(&layer, "/grpc.health.v1.Health/Check", None).await, None);
        assert_eq!(status_of(&layer, "/grpc.health.v1.Health/Watch", None).await, None);
        // No token configured: everything passes.
        let open = AuthLayer::new(None);
        assert_eq!(status_of(&open, "/policystop.v1.PolicyStop/StopCheck", None).await, None);
    }
}
