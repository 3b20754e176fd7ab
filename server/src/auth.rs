//! Bearer-token authentication for the Planner service.
//!
//! With an API key configured, every Planner call must carry
//! `authorization: Bearer <key>`; the comparison is constant-time so response
//! timing does not leak how much of a guessed key was right. The health service
//! is mounted without this interceptor so probes need no key.

use tonic::{service::Interceptor, Request, Status};

#[derive(Clone)]
pub struct ApiKeyAuth {
    /// `None`: authentication disabled.
    expected: Option<Vec<u8>>,
}

impl ApiKeyAuth {
    pub fn new(api_key: Option<&str>) -> Self {
        ApiKeyAuth { expected: api_key.filter(|k| !k.is_empty()).map(|k| k.as_bytes().to_vec()) }
    }

    pub fn enabled(&self) -> bool {
        self.expected.is_some()
    }
}

/// Compares in time that depends only on the lengths, not on where the first
/// differing byte is.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Interceptor for ApiKeyAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        let header = request.metadata().get("authorization").ok_or_else(|| {
            metrics::counter!(crate::metrics::REQUESTS_TOTAL, "code" => "Unauthenticated").increment(1);
            Status::unauthenticated("missing `authorization: Bearer <key>` metadata")
        })?;
        let presented = header.as_bytes().strip_prefix(b"Bearer ").unwrap_or(b"");
        if constant_time_eq(presented, expected) {
            Ok(request)
        } else {
            metrics::counter!(crate::metrics::REQUESTS_TOTAL, "code" => "Unauthenticated").increment(1);
            Err(Status::unauthenticated("invalid API key"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call(auth: &mut ApiKeyAuth, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        auth.call(r).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn key_is_required_when_configured() {
        let mut auth = ApiKeyAuth::new(Some("s3cret"));
        assert_eq!(call(&mut auth, Some("Bearer s3cret")), Ok(()));
        assert_eq!(call(&mut auth, Some("Bearer s3cres")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, Some("s3cret")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, None), Err(tonic::Code::Unauthenticated));
    }

    #[test]
    fn no_key_means_open() {
        let mut auth = ApiKeyAuth::new(None);
        assert!(!auth.enabled());
        assert_eq!(call(&mut auth, None), Ok(()));
        assert!(!ApiKeyAuth::new(Some("")).enabled());
    }

    #[test]
    fn constant_time_eq_is_equality() {
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"abcd"));
    }
}
