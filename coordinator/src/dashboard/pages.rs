//! The dashboard's pages as HTML, and the fragments the event stream swaps
//! into them (each fragment is the inner markup of the element with its
//! id). Every piece of text from a campaign, rig or error goes through
//! [`escape`]; figures come from the report crate, drawn as in the report.

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use twintune_proto::pb;
use twintune_report::Run;
use twintune_report::live::{STYLE, cost_figure, escape, number, seconds, trial_figure};

use super::view::{CampaignView, Viewer, state_label};

/// Where a page's live updates come from.
enum Live<'a> {
    None,
    Index,
    Rigs,
    Campaign(&'a str),
}

fn html_response(status: StatusCode, body: String) -> Response {
    (
        status,
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
            // The pages are never framed by another site (clickjacking of
            // the e-stop or the cancel button).
            (header::X_FRAME_OPTIONS, "DENY"),
        ],
        body,
    )
        .into_response()
}

/// An id as one URL path segment.
pub(super) fn path_segment(id: &str) -> String {
    let mut out = String::with_capacity(id.len());
    for b in id.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

fn layout(title: &str, viewer: Option<&Viewer>, live: Live<'_>, body: &str) -> String {
    let live_src = match live {
        Live::None => String::new(),
        Live::Index => "/events?page=index".into(),
        Live::Rigs => "/events?page=rigs".into(),
        Live::Campaign(id) => format!("/events?page=campaign&id={}", path_segment(id)),
    };
    let logout = match viewer {
        Some(v) if v.tokens_on => format!(
            "<form method=\"post\" action=\"/logout\" class=\"logout\"><input type=\"hidden\" name=\"csrf\" value=\"{}\"><button>log out</button></form>",
            escape(&v.csrf)
        ),
        _ => String::new(),
    };
    format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
<title>{title} · twintune</title>\
<style>{STYLE}</style><link rel=\"stylesheet\" href=\"/static/dashboard.css\"></head>\
<body data-live=\"{live}\"><header><a class=\"brand\" href=\"/\">twintune</a>\
<nav><a href=\"/\">campaigns</a><a href=\"/rigs\">rigs</a></nav>\
<span id=\"conn\" class=\"conn\"></span>{logout}</header><main>{body}</main>\
<script src=\"/static/dashboard.js\"></script></body></html>\n",
        title = escape(title),
        live = escape(&live_src),
    )
}

pub(super) fn error_page(status: StatusCode, title: &str, message: &str) -> Response {
    let body = format!(
        "<h1>{}</h1><p class=\"na\">{}</p><p><a href=\"/\">all campaigns</a> · <a href=\"/rigs\">rigs</a></p>",
        escape(title),
        escape(message)
    );
    html_response(status, layout(title, None, Live::None, &body))
}

pub(super) fn login_page(status: StatusCode, message: Option<String>, tokens_on: bool) -> Response {
    let note = match message {
        Some(m) => format!("<p class=\"na\">{}</p>", escape(&m)),
        None => String::new(),
    };
    let body = if tokens_on {
        format!(
            "<h1>Log in</h1>{note}<p>Paste the coordinator's operator token (TWINTUNE_OPERATOR_TOKEN). It is kept in a cookie this browser sends only to this dashboard.</p>\
<form method=\"post\" action=\"/login\" class=\"login\"><input type=\"password\" name=\"token\" autocomplete=\"current-password\" required autofocus>\
<button>log in</button></form>"
        )
    } else {
        "<h1>Log in</h1><p>This coordinator runs without tokens: no login is needed. <a href=\"/\">Go to the campaigns.</a></p>".to_string()
    };
    html_response(status, layout("Log in", None, Live::None, &body))
}

/// A problem in place of a fragment (the store is away, say).
pub(super) fn problem(message: &str) -> String {
    format!("<p class=\"na\">{}</p>", escape(message))
}

fn opt_number(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), number)
}

/// Unix milliseconds as `YYYY-MM-DD HH:MM:SS` UTC.
fn utc(ms: u64) -> String {
    if ms == 0 {
        return "–".into();
    }
    let secs = ms / 1000;
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Howard Hinnant's days-to-civil.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn duration_ms(ms: u64) -> String {
    seconds(ms as f64 / 1000.0)
}

fn campaign_link(id: &str, text: &str) -> String {
    format!(
        "<a href=\"/campaigns/{}\">{}</a>",
        path_segment(id),
        escape(text)
    )
}

/// Evaluations, collected samples and rig trials, as far as they apply.
fn progress(s: &pb::CampaignStatus) -> String {
    let mut parts = vec![format!("{} / {} evaluations", s.evaluations, s.budget)];
    if s.failed_evaluations > 0 {
        parts.push(format!("{} failed", s.failed_evaluations));
    }
    if let Some(r) = &s.rig {
        if r.samples_wanted > 0 || r.samples_collected > 0 {
            parts.push(format!(
                "{} / {} samples",
                r.samples_collected, r.samples_wanted
            ));
        }
        parts.push(format!("{} / {} trials", r.trials_done, r.trials_planned));
    }
    parts.join(" · ")
}

pub(super) fn campaigns_table(_viewer: &Viewer, list: &[pb::CampaignStatus]) -> String {
    if list.is_empty() {
        return "<p class=\"na\">no campaign yet: submit one with <code>twintune campaign submit FILE</code></p>".into();
    }
    let mut rows: Vec<&pb::CampaignStatus> = list.iter().collect();
    rows.sort_by_key(|r| std::cmp::Reverse(r.created_unix_ms));
    let mut out = String::from(
        "<table class=\"campaigns\"><thead><tr><th>name</th><th>id</th><th>state</th><th>phase</th><th>progress</th><th>best J</th><th>created (UTC)</th></tr></thead><tbody>",
    );
    for s in rows {
        let name = if s.name.is_empty() {
            "(unnamed)"
        } else {
            &s.name
        };
        out.push_str(&format!(
            "<tr data-campaign=\"{id}\"><td>{link}</td><td><code>{id}</code></td><td class=\"state {st}\">{st}</td><td>{phase}</td><td>{progress}</td><td class=\"num\">{best}</td><td>{created}</td></tr>",
            id = escape(&s.campaign_id),
            link = campaign_link(&s.campaign_id, name),
            st = state_label(s),
            phase = escape(&s.phase),
            progress = escape(&progress(s)),
            best = escape(&opt_number(s.best_cost)),
            created = utc(s.created_unix_ms),
        ));
    }
    out.push_str("</tbody></table>");
    out
}

pub(super) fn index_page(viewer: &Viewer, list: &[pb::CampaignStatus]) -> Response {
    let body = format!(
        "<h1>Campaigns</h1><div id=\"campaigns\">{}</div>",
        campaigns_table(viewer, list)
    );
    html_response(
        StatusCode::OK,
        layout("Campaigns", Some(viewer), Live::Index, &body),
    )
}

/// The phases a campaign goes through, in order.
fn phases_of(s: &pb::CampaignStatus) -> &'static [&'static str] {
    if s.rig.is_some() {
        &[
            "collect", "train", "optimize", "validate", "refine", "confirm", "check", "done",
        ]
    } else {
        &["optimize", "done"]
    }
}

fn timeline(s: &pb::CampaignStatus) -> String {
    let phases = phases_of(s);
    let current = phases.iter().position(|p| *p == s.phase);
    let stopped = matches!(state_label(s), "failed" | "cancelled");
    let mut out = String::from("<ol class=\"timeline\">");
    for (i, p) in phases.iter().enumerate() {
        let class = match current {
            Some(c) if i < c => "done",
            Some(c) if i == c && *p == "done" => "done",
            Some(c) if i == c && stopped => "stopped",
            Some(c) if i == c => "current",
            _ => "pending",
        };
        out.push_str(&format!("<li class=\"{class}\">{p}</li>"));
    }
    out.push_str("</ol>");
    out
}

fn summary(viewer: &Viewer, v: &CampaignView) -> String {
    let s = &v.status;
    let name = if s.name.is_empty() {
        "(unnamed)"
    } else {
        &s.name
    };
    let mut out = format!(
        "<h1>{}</h1><dl class=\"facts\"><dt>id</dt><dd><code>{}</code></dd><dt>state</dt><dd class=\"state {st}\" id=\"state\">{st}</dd><dt>phase</dt><dd>{}</dd><dt>control law</dt><dd id=\"law\">{}</dd><dt>progress</dt><dd>{}</dd><dt>best J (simulated)</dt><dd>{}</dd><dt>updated (UTC)</dt><dd>{}</dd>",
        escape(name),
        escape(&s.campaign_id),
        escape(&s.phase),
        escape(twintune_proto::campaign_law(s)),
        escape(&progress(s)),
        escape(&opt_number(s.best_cost)),
        utc(s.updated_unix_ms),
        st = state_label(s),
    );
    if let Some(r) = &s.rig {
        out.push_str(&format!(
            "<dt>rig</dt><dd>{} (crystal {})</dd><dt>rig time</dt><dd>{} collection pulses, {} trial iterations{}</dd>",
            escape(&r.rig_id),
            escape(if r.crystal.is_empty() { "not seen yet" } else { &r.crystal }),
            r.collection_pulses,
            r.trial_iterations,
            if r.iteration_ms > 0 {
                format!(
                    " (about {} at {} ms per iteration)",
                    duration_ms((r.collection_pulses + r.trial_iterations) * r.iteration_ms),
                    r.iteration_ms
                )
            } else {
                String::new()
            }
        ));
    }
    out.push_str("</dl>");
    if !s.message.is_empty() {
        out.push_str(&format!(
            "<p class=\"note message\">{}</p>",
            escape(&s.message)
        ));
    }
    if state_label(s) == "running" {
        out.push_str(&format!(
            "<form method=\"post\" action=\"/campaigns/{}/cancel\" data-confirm=\"Cancel campaign {}? Its running work stops and it cannot be resumed.\"><input type=\"hidden\" name=\"csrf\" value=\"{}\"><button class=\"cancel\">cancel campaign</button></form>",
            path_segment(&s.campaign_id),
            escape(name),
            escape(&viewer.csrf)
        ));
    }
    out
}

/// The model's kind as the campaign trains it: "preisach, sensor",
/// "network", or "–" from a coordinator that does not say.
fn twin(r: &pb::RigProgress) -> String {
    match (r.twin.as_str(), r.sensor) {
        ("", _) => "–".into(),
        (t, true) => format!("{t}, sensor"),
        (t, false) => t.into(),
    }
}

fn model(s: &pb::CampaignStatus) -> String {
    let Some(r) = &s.rig else {
        return "<p class=\"na\">a simulation-only campaign: its plant is given, no model is trained</p>".into();
    };
    if r.model_id.is_empty() && r.teacher_forced_error_pct.is_none() {
        return "<p class=\"na\">no model yet: the rig's data is still being collected</p>".into();
    }
    let mut out = format!(
        "<table class=\"model\"><thead><tr><th>model</th><th>twin</th><th>dataset</th><th>samples</th><th>teacher-forced error (%)</th><th>free-run error (%)</th></tr></thead><tbody><tr><td>{}</td><td>{}</td><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr></tbody></table>",
        short_id(&r.model_id),
        escape(&twin(r)),
        short_id(&r.dataset_id),
        r.samples_collected,
        escape(&opt_number(r.teacher_forced_error_pct)),
        escape(&opt_number(r.free_run_error_pct)),
    );
    if !r.learning_curve.is_empty() {
        out.push_str("<table class=\"learning\"><thead><tr><th>samples</th><th>free-run error (%)</th><th>± se</th><th>gain (%)</th><th>kept</th></tr></thead><tbody>");
        for p in &r.learning_curve {
            out.push_str(&format!(
                "<tr><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td>{}</td></tr>",
                p.samples,
                escape(&number(p.free_run_error_pct)),
                escape(&number(p.free_run_error_se_pct)),
                escape(&opt_number(p.gain_pct)),
                if p.kept_earlier { "the one before" } else { "this" }
            ));
        }
        out.push_str("</tbody></table>");
    }
    if !r.sim_to_real.is_empty() {
        out.push_str("<table class=\"rounds\"><thead><tr><th>round</th><th>model</th><th>rows</th><th>free-run error (%)</th><th>predicted J</th><th>candidates</th></tr></thead><tbody>");
        for x in &r.sim_to_real {
            out.push_str(&format!(
                "<tr><td class=\"num\">{}</td><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
                x.round,
                short_id(&x.model_id),
                x.samples,
                escape(&number(x.free_run_error_pct)),
                escape(&opt_number(x.predicted_cost)),
                x.candidates
            ));
        }
        out.push_str("</tbody></table>");
    }
    out
}

/// A content id cut to its first 12 characters, whole in the tooltip.
fn short_id(id: &str) -> String {
    if id.is_empty() {
        return "–".into();
    }
    let short: String = id.chars().take(12).collect();
    let more = if id.chars().count() > 12 { "…" } else { "" };
    format!(
        "<code title=\"{}\">{}{more}</code>",
        escape(id),
        escape(&short)
    )
}

fn run_of(
    label: String,
    cost: Option<f64>,
    rows: impl Iterator<Item = (f64, f64, f64, bool)>,
) -> Run {
    let mut run = Run {
        label,
        cost,
        ..Default::default()
    };
    for (r, y, u, e) in rows {
        run.reference_um.push(r);
        run.position_um.push(y);
        run.u_volts.push(u);
        run.event.push(e);
    }
    run
}

fn running(v: &CampaignView) -> String {
    if let Some(t) = &v.running {
        let run = run_of(
            format!("trial {} ({}) on rig {}", t.index, t.phase, t.rig),
            None,
            t.rows.iter().map(|r| (r.r_um, r.y_um, r.u_volts, r.event)),
        );
        let figure = trial_figure(&run).unwrap_or_else(|e| problem(&e.to_string()));
        return format!(
            "<p class=\"trace-info running\" data-rows=\"{rows}\" data-trial=\"{index}\">trial {index} ({phase}) running on rig {rig}: {rows} of {total} iterations</p>{figure}",
            rows = t.rows.len(),
            index = t.index,
            phase = escape(&t.phase),
            rig = escape(&t.rig),
            total = t.iterations,
        );
    }
    if v.status.rig.is_none() {
        return "<p class=\"na\">a simulation-only campaign runs nothing on a rig</p>".into();
    }
    match &v.last_trace {
        Some(t) => {
            let run = run_of(
                format!("trial {} ({})", t.index, t.phase),
                t.cost,
                t.trace.iter().map(|r| (r.r_um, r.y_um, r.u_volts, r.event)),
            );
            let figure = trial_figure(&run).unwrap_or_else(|e| problem(&e.to_string()));
            format!(
                "<p class=\"trace-info\" data-rows=\"{}\" data-trial=\"{}\">no trial runs now; the last one, trial {} ({}):</p>{figure}",
                t.trace.len(),
                t.index,
                t.index,
                escape(&t.phase)
            )
        }
        None => "<p class=\"na\">no trial has run on the rig yet</p>".into(),
    }
}

fn trial_state(t: &pb::Trial) -> &'static str {
    match pb::TrialState::try_from(t.state) {
        Ok(pb::TrialState::Running) => "running",
        Ok(pb::TrialState::Done) => "done",
        Ok(pb::TrialState::Failed) => "failed",
        Ok(pb::TrialState::Aborted) => "aborted",
        Ok(pb::TrialState::Pruned) => "pruned",
        _ => "unknown",
    }
}

fn trials(v: &CampaignView) -> String {
    if v.status.rig.is_none() {
        return "<p class=\"na\">a simulation-only campaign has no rig trials</p>".into();
    }
    if v.trials.is_empty() {
        return "<p class=\"na\">no rig trial yet</p>".into();
    }
    let mut out = String::from(
        "<table class=\"trials\"><thead><tr><th>#</th><th>phase</th><th>state</th><th>J</th><th>iterations</th><th>started (UTC)</th><th>took</th><th>message</th></tr></thead><tbody>",
    );
    for t in &v.trials {
        let took = if t.finished_unix_ms > t.started_unix_ms {
            duration_ms(t.finished_unix_ms - t.started_unix_ms)
        } else {
            "–".into()
        };
        let iterations = t
            .metrics
            .as_ref()
            .map_or(t.iterations_run, |m| m.iterations.max(t.iterations_run));
        out.push_str(&format!(
            "<tr data-trial=\"{i}\"><td class=\"num\">{i}</td><td>{}</td><td class=\"state {st}\">{st}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&t.phase),
            escape(&opt_number(t.cost)),
            iterations,
            utc(t.started_unix_ms),
            took,
            escape(&t.message),
            i = t.index,
            st = trial_state(t),
        ));
    }
    out.push_str("</tbody></table>");
    out
}

fn params_table(names: &[String], values: &[f64]) -> String {
    if values.is_empty() {
        return String::new();
    }
    let mut out = String::from("<table class=\"params\"><thead><tr>");
    for (i, _) in values.iter().enumerate() {
        let n = names.get(i).map_or_else(|| format!("p{i}"), |n| n.clone());
        out.push_str(&format!("<th>{}</th>", escape(&n)));
    }
    out.push_str("</tr></thead><tbody><tr>");
    for x in values {
        out.push_str(&format!("<td class=\"num\">{}</td>", escape(&number(*x))));
    }
    out.push_str("</tr></tbody></table>");
    out
}

fn results(v: &CampaignView) -> String {
    let r = &v.result;
    let mut out = String::new();
    match r.overall.as_ref().and_then(|o| o.best_cost.map(|c| (o, c))) {
        Some((o, cost)) => {
            out.push_str(&format!(
                "<h3>Simulated optimum</h3><p class=\"note\">J = {} by {} ({} optimisers){}</p>",
                escape(&number(cost)),
                escape(&o.optimizer),
                r.optimizers.len(),
                match o.best_violation {
                    Some(x) if x > 0.0 => format!(
                        "; it breaks the constraints (violation {})",
                        escape(&number(x))
                    ),
                    _ => String::new(),
                }
            ));
            out.push_str(&params_table(&r.param_names, &o.best_params));
        }
        None => out.push_str("<p class=\"na\">no evaluation has finished yet</p>"),
    }
    if let Some(rig) = &v.status.rig {
        out.push_str("<h3>On the rig</h3><table class=\"rig-results\"><tbody>");
        let row = |label: &str, value: String| {
            format!(
                "<tr><th>{}</th><td class=\"num\">{}</td></tr>",
                escape(label),
                escape(&value)
            )
        };
        out.push_str(&row("P[0] (start)", opt_number(rig.initial_cost)));
        out.push_str(&row("simulated optimum", opt_number(rig.validated_cost)));
        let final_cost = match (rig.final_cost, rig.final_cost_sd) {
            (Some(c), Some(sd)) if rig.final_runs > 1 => format!(
                "{} ± {} (mean of {} re-runs)",
                number(c),
                number(sd),
                rig.final_runs
            ),
            (c, _) => opt_number(c),
        };
        out.push_str(&row("final (confirmed)", final_cost));
        out.push_str(&row("check (random plateaus)", opt_number(rig.check_cost)));
        if let Some(runs) = model_check_runs(rig) {
            out.push_str(&row("model check", runs));
        }
        out.push_str("</tbody></table>");
        out.push_str(&params_table(&r.param_names, &rig.final_params));
    }
    out
}

/// `[rig.model_check]`'s progress on the rig; the comparison with the model
/// is the report's (the coordinator runs no model).
fn model_check_runs(rig: &pb::RigProgress) -> Option<String> {
    (rig.model_check_runs > 0).then(|| {
        format!(
            "{}/{} runs of {} controllers (the model's side: in the report)",
            rig.model_check_finished,
            rig.model_check_runs,
            rig.model_check.len()
        )
    })
}

/// The fragments of a campaign's page; the cost figure and the results
/// only when `slow` (they are read at most once a second).
pub(super) fn campaign_fragments(
    viewer: &Viewer,
    v: &CampaignView,
    slow: bool,
) -> Vec<(&'static str, String)> {
    let mut out = vec![
        ("summary", summary(viewer, v)),
        ("timeline", timeline(&v.status)),
        ("model", model(&v.status)),
        ("running", running(v)),
        ("trials", trials(v)),
    ];
    if slow {
        let cost = cost_figure(v.history.histories()).unwrap_or_else(|e| problem(&e.to_string()));
        out.push(("cost", cost));
        out.push(("results", results(v)));
    }
    out
}

pub(super) fn campaign_page(viewer: &Viewer, v: &CampaignView) -> Response {
    let f: std::collections::HashMap<&str, String> =
        campaign_fragments(viewer, v, true).into_iter().collect();
    let section = |id: &str, title: &str| {
        format!(
            "<section><h2>{title}</h2><div id=\"{id}\">{}</div></section>",
            f.get(id).map_or("", String::as_str)
        )
    };
    let body = format!(
        "<div id=\"summary\">{}</div><section><h2>Phases</h2><div id=\"timeline\">{}</div></section>{}{}{}{}{}",
        f["summary"],
        f["timeline"],
        section("cost", "Cost evolution (Fig. 7)"),
        section("model", "Model (Table 1)"),
        section("running", "Trial on the rig (Fig. 10, 11)"),
        section("trials", "Rig trials"),
        section("results", "Results"),
    );
    let title = if v.status.name.is_empty() {
        v.status.campaign_id.as_str()
    } else {
        v.status.name.as_str()
    };
    html_response(
        StatusCode::OK,
        layout(
            title,
            Some(viewer),
            Live::Campaign(&v.status.campaign_id),
            &body,
        ),
    )
}

pub(super) fn rigs_table(viewer: &Viewer, rigs: &[pb::RigStatus]) -> String {
    if rigs.is_empty() {
        return "<p class=\"na\">no rig has registered: start one with <code>twintune rig-agent</code></p>".into();
    }
    let mut out = String::from(
        "<table class=\"rigs\"><thead><tr><th>rig</th><th>device</th><th>crystal</th><th>state</th><th>limits</th><th>position (µm)</th><th>temperature (°C)</th><th>pulses</th><th>campaign</th><th>last seen (UTC)</th><th>control</th></tr></thead><tbody>",
    );
    for r in rigs {
        let t = r.telemetry.clone().unwrap_or_default();
        let limits = r.limits.unwrap_or_default();
        let state = if r.hold.is_empty() {
            escape(&r.state)
        } else {
            format!(
                "{}<br><span class=\"hold\">{}</span>",
                escape(&r.state),
                escape(&r.hold)
            )
        };
        let control = if !r.online {
            "<span class=\"na-inline\">offline: stop it at the rig</span>".to_string()
        } else if !r.hold.is_empty() {
            "<span class=\"na-inline\">stopped; restart its agent with <code>--reset-estop</code> to go on</span>".to_string()
        } else {
            format!(
                "<form method=\"post\" action=\"/rigs/{seg}/estop\" data-confirm=\"E-STOP rig {id}? The running trial stops at once and the rig takes no job until its agent is restarted with --reset-estop.\"><input type=\"hidden\" name=\"csrf\" value=\"{csrf}\"><button class=\"estop\" data-rig=\"{id}\">E-STOP</button></form>",
                seg = path_segment(&r.rig_id),
                id = escape(&r.rig_id),
                csrf = escape(&viewer.csrf),
            )
        };
        let campaign = if r.campaign_id.is_empty() {
            "–".to_string()
        } else {
            campaign_link(&r.campaign_id, &r.campaign_id)
        };
        out.push_str(&format!(
            "<tr data-rig=\"{id}\"><td><b>{id}</b></td><td>{device}<br><small>{firmware}</small></td><td>{crystal}</td><td class=\"state\">{state}</td><td><small>{vmax} V, {interval} ms, {pulses_max} pulses/trial</small></td><td class=\"num\">{pos}</td><td class=\"num\">{temp}</td><td class=\"num\" data-pulses=\"{fired}\">{fired}</td><td>{campaign}</td><td>{seen}</td><td>{control}</td></tr>",
            id = escape(&r.rig_id),
            device = escape(&r.device_id),
            firmware = escape(&r.firmware),
            crystal = escape(&r.crystal),
            vmax = escape(&number(limits.vmax_volts)),
            interval = limits.min_interval_ms,
            pulses_max = limits.max_pulses_per_trial,
            pos = if r.telemetry.is_some() { escape(&number(t.position_um)) } else { "–".into() },
            temp = escape(&opt_number(t.temperature_c)),
            fired = t.pulses_fired,
            seen = utc(r.last_seen_unix_ms),
        ));
    }
    out.push_str("</tbody></table>");
    out
}

pub(super) fn rigs_page(viewer: &Viewer, rigs: &[pb::RigStatus]) -> Response {
    let body = format!(
        "<h1>Rigs</h1><p class=\"caption\">E-STOP stops a rig at once: the agent aborts its trial before the next pulse and sends ESTOP to the device; the campaign waits. Only restarting the agent with <code>--reset-estop</code> lets the rig fire again.</p><div id=\"rigs\">{}</div>",
        rigs_table(viewer, rigs)
    );
    html_response(
        StatusCode::OK,
        layout("Rigs", Some(viewer), Live::Rigs, &body),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_civil() {
        assert_eq!(utc(0), "–");
        assert_eq!(utc(1_000), "1970-01-01 00:00:01");
        // 2026-12-16 21:04:05 UTC
        assert_eq!(utc(1_797_455_045_000), "2026-12-16 21:04:05");
        assert_eq!(utc(951_782_400_000), "2000-02-29 00:00:00");
    }

    #[test]
    fn the_model_checks_runs_show_once_it_has_a_panel() {
        let mut rig = pb::RigProgress::default();
        assert_eq!(model_check_runs(&rig), None);
        rig.model_check = vec![pb::PanelController::default(); 3];
        rig.model_check_runs = 6;
        rig.model_check_finished = 2;
        assert_eq!(
            model_check_runs(&rig).unwrap(),
            "2/6 runs of 3 controllers (the model's side: in the report)"
        );
    }

    #[test]
    fn the_model_table_names_the_twin_the_campaign_trains() {
        let mut status = pb::CampaignStatus {
            rig: Some(pb::RigProgress {
                model_id: "m-1".into(),
                twin: "preisach".into(),
                sensor: true,
                ..Default::default()
            }),
            ..Default::default()
        };
        assert!(
            model(&status).contains("<td>preisach, sensor</td>"),
            "{}",
            model(&status)
        );
        let rig = status.rig.as_mut().unwrap();
        (rig.twin, rig.sensor) = ("network".into(), false);
        assert!(model(&status).contains("<td>network</td>"));
        // a coordinator from before the field
        status.rig.as_mut().unwrap().twin.clear();
        assert!(model(&status).contains("<td>–</td>"));
    }

    #[test]
    fn ids_become_one_path_segment() {
        assert_eq!(path_segment("abc-1_2.x"), "abc-1_2.x");
        assert_eq!(path_segment("a/b c\"<"), "a%2Fb%20c%22%3C");
    }

    #[test]
    fn campaign_names_are_escaped_in_the_list() {
        let v = Viewer {
            csrf: "x".into(),
            tokens_on: false,
        };
        let html = campaigns_table(
            &v,
            &[pb::CampaignStatus {
                campaign_id: "c1".into(),
                name: "<script>alert(1)</script>".into(),
                ..Default::default()
            }],
        );
        assert!(!html.contains("<script>"), "{html}");
        assert!(html.contains("&lt;script&gt;"));
    }

    #[test]
    fn the_estop_control_shows_only_for_a_rig_that_can_hear_it() {
        let v = Viewer {
            csrf: "tok".into(),
            tokens_on: true,
        };
        let rig = |online: bool, hold: &str| pb::RigStatus {
            rig_id: "rig-a".into(),
            online,
            hold: hold.into(),
            state: "idle".into(),
            ..Default::default()
        };
        let html = rigs_table(&v, &[rig(true, "")]);
        assert!(html.contains("action=\"/rigs/rig-a/estop\""));
        assert!(html.contains("name=\"csrf\" value=\"tok\""));
        assert!(!rigs_table(&v, &[rig(false, "")]).contains("estop\""));
        let held = rigs_table(&v, &[rig(true, "e-stopped by the operator: x")]);
        assert!(!held.contains("class=\"estop\""));
        assert!(held.contains("--reset-estop"));
    }
}
