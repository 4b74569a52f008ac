//! Which role may call which gRPC method, and the tower layer that enforces
//! it before any handler runs.

use crate::tokens::{Role, Tokens};
use std::sync::Arc;
use std::task::{Context, Poll};

/// What a method requires.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// No token: health checks, so load balancers and kubelets can probe.
    Open,
    /// A token of one of these roles.
    Roles(&'static [Role]),
}

/// The access rule for a gRPC path (`/package.Service/Method`). Anything
/// not named here, reflection included, is for operators only.
pub fn access(path: &str) -> Access {
    const OPERATOR: &[Role] = &[Role::Operator];
    let service = path.trim_start_matches('/').split('/').next().unwrap_or("");
    match (service, path.rsplit('/').next().unwrap_or("")) {
        ("grpc.health.v1.Health", _) => Access::Open,
        ("twintune.v1.WorkerService", _) => Access::Roles(&[Role::Worker]),
        ("twintune.v1.RigService", "Session") => Access::Roles(&[Role::Rig]),
        // Workers fetch the model they evaluate with, by its hash.
        ("twintune.v1.ModelService", "Download") => Access::Roles(&[Role::Operator, Role::Worker]),
        _ => Access::Roles(OPERATOR),
    }
}

/// The caller's role, put in the request's extensions for handlers that
/// want it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Caller(pub Role);

/// Decides one call: the role, or the status to answer with.
pub fn authorize(
    tokens: &Tokens,
    path: &str,
    authorization: Option<&http::HeaderValue>,
) -> Result<Option<Role>, tonic::Status> {
    let allowed = match access(path) {
        Access::Open => return Ok(None),
        Access::Roles(r) => r,
    };
    if tokens.is_empty() {
        return Ok(None);
    }
    let method = path.trim_start_matches('/');
    let Some(value) = authorization else {
        return Err(tonic::Status::unauthenticated(format!(
            "{method}: no bearer token; set TWINTUNE_TOKEN or --token-file"
        )));
    };
    let token = value.as_bytes().strip_prefix(b"Bearer ").ok_or_else(|| {
        tonic::Status::unauthenticated(format!(
            "{method}: the authorization header is not `Bearer TOKEN`"
        ))
    })?;
    let Some(role) = tokens.role_of(token) else {
        return Err(tonic::Status::unauthenticated(format!(
            "{method}: the token is not one this coordinator knows"
        )));
    };
    if !allowed.contains(&role) {
        let needs: Vec<&str> = allowed.iter().map(|r| r.as_str()).collect();
        return Err(tonic::Status::permission_denied(format!(
            "{method}: a {role} token may not call this; it needs a {} token",
            needs.join(" or ")
        )));
    }
    Ok(Some(role))
}

/// Tower layer for `tonic::transport::Server::layer`: every request passes
/// [`authorize`] or is answered with its status without reaching a service.
#[derive(Clone)]
pub struct AuthLayer {
    tokens: Arc<Tokens>,
}

impl AuthLayer {
    pub fn new(tokens: Tokens) -> AuthLayer {
        AuthLayer {
            tokens: Arc::new(tokens),
        }
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;
    fn layer(&self, inner: S) -> Auth<S> {
        Auth {
            inner,
            tokens: self.tokens.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Auth<S> {
    inner: S,
    tokens: Arc<Tokens>,
}

type BoxFuture<T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>;

impl<S, ReqBody, ResBody> tower::Service<http::Request<ReqBody>> for Auth<S>
where
    S: tower::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    ResBody: Default + Send + 'static,
{
    type Response = http::Response<ResBody>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<ReqBody>) -> Self::Future {
        match authorize(
            &self.tokens,
            req.uri().path(),
            req.headers().get(http::header::AUTHORIZATION),
        ) {
            Ok(role) => {
                if let Some(role) = role {
                    req.extensions_mut().insert(Caller(role));
                }
                Box::pin(self.inner.call(req))
            }
            Err(status) => {
                tracing::warn!(path = %req.uri().path(), code = ?status.code(), "call refused");
                Box::pin(std::future::ready(Ok(status.into_http())))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    const OP: &str = "operator-0123456789abcdef";
    const WK: &str = "worker-0123456789abcdef";
    const RG: &str = "rig-0123456789abcdef";

    fn tokens() -> Tokens {
        Tokens::from_pairs([
            (Role::Operator, OP, "test"),
            (Role::Worker, WK, "test"),
            (Role::Rig, RG, "test"),
        ])
        .unwrap()
    }

    fn call(path: &str, token: Option<&str>) -> Result<Option<Role>, Code> {
        let h = token.map(|t| http::HeaderValue::from_str(&format!("Bearer {t}")).unwrap());
        authorize(&tokens(), path, h.as_ref()).map_err(|s| s.code())
    }

    #[test]
    fn each_role_reaches_its_own_services_only() {
        let submit = "/twintune.v1.CampaignService/Submit";
        let session = "/twintune.v1.WorkerService/Session";
        let rig = "/twintune.v1.RigService/Session";
        assert_eq!(call(submit, Some(OP)), Ok(Some(Role::Operator)));
        assert_eq!(call(submit, Some(WK)), Err(Code::PermissionDenied));
        assert_eq!(call(submit, Some(RG)), Err(Code::PermissionDenied));
        assert_eq!(call(session, Some(WK)), Ok(Some(Role::Worker)));
        assert_eq!(call(session, Some(RG)), Err(Code::PermissionDenied));
        assert_eq!(call(session, Some(OP)), Err(Code::PermissionDenied));
        assert_eq!(call(rig, Some(RG)), Ok(Some(Role::Rig)));
        assert_eq!(call(rig, Some(WK)), Err(Code::PermissionDenied));
        assert_eq!(
            call("/twintune.v1.RigService/List", Some(OP)),
            Ok(Some(Role::Operator))
        );
        assert_eq!(
            call("/twintune.v1.RigService/List", Some(RG)),
            Err(Code::PermissionDenied)
        );
        let download = "/twintune.v1.ModelService/Download";
        assert_eq!(call(download, Some(WK)), Ok(Some(Role::Worker)));
        assert_eq!(
            call("/twintune.v1.ModelService/Upload", Some(WK)),
            Err(Code::PermissionDenied)
        );
        let reflection = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo";
        assert_eq!(call(reflection, Some(WK)), Err(Code::PermissionDenied));
    }

    #[test]
    fn no_or_wrong_token_is_unauthenticated_and_health_is_open() {
        let submit = "/twintune.v1.CampaignService/Submit";
        assert_eq!(call(submit, None), Err(Code::Unauthenticated));
        assert_eq!(
            call(submit, Some("operator-0123456789abcdeX")),
            Err(Code::Unauthenticated)
        );
        let raw = http::HeaderValue::from_static(OP);
        assert_eq!(
            authorize(&tokens(), submit, Some(&raw)).map_err(|s| s.code()),
            Err(Code::Unauthenticated)
        );
        assert_eq!(call("/grpc.health.v1.Health/Check", None), Ok(None));
    }

    #[test]
    fn without_tokens_everything_is_let_in() {
        assert_eq!(
            authorize(&Tokens::none(), "/twintune.v1.CampaignService/Submit", None).unwrap(),
            None
        );
    }

    #[test]
    fn refusals_name_the_method_and_the_role_needed() {
        let h = http::HeaderValue::from_str(&format!("Bearer {WK}")).unwrap();
        let s = authorize(&tokens(), "/twintune.v1.CampaignService/Cancel", Some(&h)).unwrap_err();
        assert!(
            s.message().contains("CampaignService/Cancel")
                && s.message().contains("a worker token")
                && s.message().contains("operator token"),
            "{}",
            s.message()
        );
    }
}
