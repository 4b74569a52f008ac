//! The web dashboard (`--dashboard ADDR`): campaigns, rigs and trials as
//! they happen, for the control engineer watching a tuning, from this
//! coordinator's own state. Server-rendered HTML with the report's figures
//! and style; one small script swaps in fragments that a server-sent event
//! stream pushes when something changed. Nothing is fetched from elsewhere.
//!
//! - [`auth`]: the operator token (a login form, an HttpOnly SameSite=Strict
//!   cookie, or a bearer header), the CSRF check of every POST, and the
//!   same-origin check that holds with tokens off too.
//! - [`pages`]: the pages and their fragments, pure functions of what the
//!   coordinator reports.
//! - [`live`]: the event stream of one open page, and the loading of a
//!   campaign's view.
//! - [`view`]: what the pages draw (the viewer, a campaign's view), plain
//!   data that the gate, the pages and the stream share.
//!
//! Two controls change state: cancel a campaign, and e-stop a rig. The
//! e-stop only stops; nothing the browser sends starts a pulse.

mod auth;
mod live;
mod pages;
mod view;

use std::sync::Arc;

use axum::Router;
use axum::extract::{Form, Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use tokio_util::sync::CancellationToken;
use twintune_proto::ServiceError;
use twintune_store::Store;

use crate::service::{Companion, Coordinator, Slot};
use auth::{Access, Gate};
use view::Viewer;

/// Most connections the dashboard holds at once; more wait in the accept
/// queue until one closes.
pub const MAX_CONNECTIONS: usize = 1024;

/// What every handler shares.
struct Dash<S: Store> {
    slot: Slot<S>,
    gate: Gate,
    /// Ends the event streams (an open stream would hold a graceful
    /// shutdown for ever).
    stop: CancellationToken,
}

type Shared<S> = Arc<Dash<S>>;

/// A handler's answer: the page, or the error page that replaces it.
type Page = Result<Response, Response>;

impl<S: Store + Clone> Dash<S> {
    /// Lets a request in: its viewer and the serving coordinator, or the
    /// login page (no token), 401 (a token that is not valid), 403 (a token
    /// of another role) or 503 (a standby, a halted coordinator).
    fn enter(&self, headers: &HeaderMap) -> Result<(Viewer, Arc<Coordinator<S>>), Response> {
        let viewer = match self.gate.admit(headers) {
            Access::Allowed(viewer) => viewer,
            denied => return Err(self.gate.refuse(denied)),
        };
        Ok((viewer, self.coord()?.clone()))
    }

    /// A state-changing request: [`Self::enter`], then the same-origin and
    /// CSRF checks.
    fn enter_post(&self, headers: &HeaderMap, csrf: &str) -> Result<Arc<Coordinator<S>>, Response> {
        let (viewer, coord) = self.enter(headers)?;
        self.gate.check_post(headers, &viewer, csrf)?;
        Ok(coord)
    }

    /// The coordinator once it serves; a page saying why not otherwise.
    fn coord(&self) -> Result<&Arc<Coordinator<S>>, Response> {
        let unavailable =
            |why: String| pages::error_page(StatusCode::SERVICE_UNAVAILABLE, "Not serving", &why);
        match self.slot.get() {
            None => Err(unavailable(
                "this coordinator is a standby: another one holds the lease and serves the campaigns"
                    .into(),
            )),
            Some(c) => match c.halted() {
                Some(why) => Err(unavailable(format!("this coordinator stopped serving: {why}"))),
                None => Ok(c),
            },
        }
    }
}

/// A coordinator error as a page with the right status; an unknown
/// campaign or rig is named.
fn service_error(e: ServiceError) -> Response {
    if let ServiceError::NotFound { what, id } = &e {
        return pages::error_page(
            StatusCode::NOT_FOUND,
            "Not found",
            &format!("no {what} {id:?} is known to this coordinator"),
        );
    }
    let (status, title) = match &e {
        ServiceError::NotFound { .. } => unreachable!("answered above"),
        ServiceError::InvalidArgument { .. } => (StatusCode::BAD_REQUEST, "Bad request"),
        ServiceError::FailedPrecondition(_) => (StatusCode::CONFLICT, "Not possible now"),
        ServiceError::ResourceExhausted(_) | ServiceError::Unavailable(_) => {
            (StatusCode::SERVICE_UNAVAILABLE, "Unavailable")
        }
        ServiceError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "Internal error"),
    };
    pages::error_page(status, title, &e.to_string())
}

/// The dashboard on `listener`, as a companion of [`crate::serve`]: served
/// while the gRPC listener is (TLS when `tls` is given, the same
/// certificate as the gRPC listener).
pub fn companion<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    tls: Option<Arc<tokio_rustls::rustls::ServerConfig>>,
    tokens: twintune_security::Tokens,
) -> Companion<S> {
    Box::new(move |slot, stop| {
        tokio::spawn(serve_dashboard(listener, tls, slot, tokens, stop));
    })
}

/// Serves the dashboard on `listener` until `stop`.
async fn serve_dashboard<S: Store + Clone>(
    listener: tokio::net::TcpListener,
    tls: Option<Arc<tokio_rustls::rustls::ServerConfig>>,
    slot: Slot<S>,
    tokens: twintune_security::Tokens,
    stop: CancellationToken,
) {
    let state: Shared<S> = Arc::new(Dash {
        slot,
        gate: Gate::new(tokens, tls.is_some()),
        stop: stop.clone(),
    });
    crate::http::serve(
        listener,
        tls,
        router(state),
        MAX_CONNECTIONS,
        "dashboard",
        stop,
    )
    .await
}

fn router<S: Store + Clone>(state: Shared<S>) -> Router {
    Router::new()
        .route("/", get(index::<S>))
        .route("/campaigns/{id}", get(campaign::<S>))
        .route("/campaigns/{id}/cancel", post(cancel::<S>))
        .route("/rigs", get(rigs::<S>))
        .route("/rigs/{id}/estop", post(estop::<S>))
        .route("/events", get(events::<S>))
        .route("/login", get(login_form::<S>).post(login::<S>))
        .route("/logout", post(logout::<S>))
        .route("/static/dashboard.css", get(css))
        .route("/static/dashboard.js", get(js))
        .fallback(not_found)
        .with_state(state)
}

const CSS: &str = include_str!("assets/dashboard.css");
const JS: &str = include_str!("assets/dashboard.js");

async fn css() -> Response {
    asset("text/css; charset=utf-8", CSS)
}

async fn js() -> Response {
    asset("text/javascript; charset=utf-8", JS)
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn not_found(uri: axum::http::Uri) -> Response {
    pages::error_page(
        StatusCode::NOT_FOUND,
        "Not found",
        &format!("no page {}", uri.path()),
    )
}

async fn index<S: Store + Clone>(State(st): State<Shared<S>>, headers: HeaderMap) -> Page {
    let (viewer, coord) = st.enter(&headers)?;
    let list = coord.list().await.map_err(service_error)?;
    Ok(pages::index_page(&viewer, &list))
}

async fn campaign<S: Store + Clone>(
    State(st): State<Shared<S>>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> Page {
    let (viewer, coord) = st.enter(&headers)?;
    let view = view::CampaignView::load(&coord, &id)
        .await
        .map_err(service_error)?;
    Ok(pages::campaign_page(&viewer, &view))
}

async fn rigs<S: Store + Clone>(State(st): State<Shared<S>>, headers: HeaderMap) -> Page {
    let (viewer, coord) = st.enter(&headers)?;
    let rigs = coord.rigs().await.map_err(service_error)?;
    Ok(pages::rigs_page(&viewer, &rigs))
}

#[derive(Deserialize)]
struct EventsQuery {
    page: String,
    #[serde(default)]
    id: String,
}

async fn events<S: Store + Clone>(
    State(st): State<Shared<S>>,
    Query(q): Query<EventsQuery>,
    headers: HeaderMap,
) -> Page {
    let (viewer, coord) = st.enter(&headers)?;
    let page = match q.page.as_str() {
        "index" => live::Page::Index,
        "rigs" => live::Page::Rigs,
        "campaign" => {
            coord.status(&q.id).await.map_err(service_error)?;
            live::Page::Campaign(q.id)
        }
        other => {
            return Err(pages::error_page(
                StatusCode::BAD_REQUEST,
                "Bad request",
                &format!("page {other:?} has no events; use index, rigs or campaign"),
            ));
        }
    };
    Ok(live::stream(coord, page, viewer, st.stop.clone()))
}

#[derive(Deserialize)]
struct CsrfForm {
    #[serde(default)]
    csrf: String,
}

#[derive(Deserialize)]
struct EstopForm {
    #[serde(default)]
    csrf: String,
    #[serde(default)]
    reason: String,
}

async fn cancel<S: Store + Clone>(
    State(st): State<Shared<S>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    Form(form): Form<CsrfForm>,
) -> Page {
    let coord = st.enter_post(&headers, &form.csrf)?;
    coord.cancel(&id).map_err(service_error)?;
    tracing::warn!(campaign = %id, "campaign cancelled from the dashboard");
    Ok(Redirect::to(&format!("/campaigns/{}", pages::path_segment(&id))).into_response())
}

async fn estop<S: Store + Clone>(
    State(st): State<Shared<S>>,
    Path(id): Path<String>,
    headers: HeaderMap,
    Form(form): Form<EstopForm>,
) -> Page {
    let coord = st.enter_post(&headers, &form.csrf)?;
    let reason = match form.reason.trim() {
        "" => "from the dashboard".to_string(),
        r => format!(
            "from the dashboard: {}",
            r.chars().take(200).collect::<String>()
        ),
    };
    coord.estop(&id, &reason).map_err(service_error)?;
    Ok(Redirect::to("/rigs").into_response())
}

async fn login_form<S: Store + Clone>(State(st): State<Shared<S>>) -> Response {
    pages::login_page(StatusCode::OK, None, st.gate.tokens_on())
}

#[derive(Deserialize)]
struct LoginForm {
    #[serde(default)]
    token: String,
}

async fn login<S: Store + Clone>(
    State(st): State<Shared<S>>,
    headers: HeaderMap,
    Form(form): Form<LoginForm>,
) -> Response {
    if !auth::same_origin(&headers) {
        return pages::error_page(
            StatusCode::FORBIDDEN,
            "Forbidden",
            "a login from another site is refused",
        );
    }
    match st.gate.login(form.token.trim()) {
        Ok(cookie) => {
            let mut r = Redirect::to("/").into_response();
            if let Ok(v) = HeaderValue::from_str(&cookie) {
                r.headers_mut().insert(header::SET_COOKIE, v);
            }
            r
        }
        Err(why) => pages::login_page(StatusCode::UNAUTHORIZED, Some(why), true),
    }
}

async fn logout<S: Store + Clone>(State(st): State<Shared<S>>, headers: HeaderMap) -> Response {
    if !auth::same_origin(&headers) {
        return pages::error_page(
            StatusCode::FORBIDDEN,
            "Forbidden",
            "a request from another site is refused",
        );
    }
    let mut r = Redirect::to("/login").into_response();
    if let Ok(v) = HeaderValue::from_str(&st.gate.clear_cookie()) {
        r.headers_mut().insert(header::SET_COOKIE, v);
    }
    r
}
